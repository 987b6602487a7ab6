"""The motion/planning head: post-processing known cases, memory handling, shapes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gamead.config import PlannerConfig, get_config
from gamead.model import build_model
from gamead.outputs import LayerPrediction, ObjectTokens, PlannerMemory
from gamead.planning.motion_planner import constant_velocity_motion, ego_motion_from_history, topk_mask
from gamead.planning.plan_selection import COLLISION_PENALTY, plan_collisions, select_plan, worst_case_risk
from gamead.planning.risk import risk_matrix
from gamead.testing.fakes import random_frame
from gamead.types import EgoStatusIndex, collate

CFG = PlannerConfig()


def _tokens(pos: list[list[float]], yaw: list[float], size=(4.0, 2.0), conf: list[float] | None = None) -> ObjectTokens:
    n = len(pos)
    p = torch.tensor(pos, dtype=torch.float32).view(1, n, 2)
    mask = torch.ones(1, n, dtype=torch.bool)
    return ObjectTokens(
        agent_feat=torch.zeros(1, n, 8),
        agent_pos=p,
        agent_yaw=torch.tensor(yaw).view(1, n),
        agent_velocity=torch.zeros(1, n, 2),
        agent_size=torch.tensor(size).expand(1, n, 2),
        agent_class=torch.zeros(1, n, dtype=torch.long),
        agent_track_id=torch.arange(n)[None],
        agent_confidence=torch.tensor(conf if conf is not None else [1.0] * n).view(1, n),
        agent_mask=mask,
        map_feat=torch.zeros(1, 0, 8),
        map_centre=torch.zeros(1, 0, 2),
        map_mask=torch.zeros(1, 0, dtype=torch.bool),
    )


def _pred(plans: torch.Tensor, scores: torch.Tensor, tokens: ObjectTokens) -> LayerPrediction:
    """18 plans (P, T, 2) and scores (P,); agents stand still (every motion mode at the current position)."""
    n = tokens.agent_pos.shape[1]
    motion = tokens.agent_pos[:, :, None, None].expand(1, n, 6, 12, 2).clone()
    return LayerPrediction(motion, torch.zeros(1, n, 6), plans[None], plans[None], scores[None])


def _straight(speed: float) -> torch.Tensor:
    t = 0.5 * torch.arange(1, 7, dtype=torch.float32)
    return torch.stack([speed * t, torch.zeros_like(t)], -1)  # (T, 2)


def test_rescoring_skips_colliding_mode_and_keeps_command() -> None:
    plans = torch.stack([_straight(s) for s in (0, 2, 4, 6, 8, 10)] * 3)  # (18, T, 2)
    scores = torch.zeros(18)
    scores[6 + 5] = 5.0  # LEFT block: the fastest mode scores best
    scores[6 + 2] = 3.0
    tokens = _tokens([[22.0, 0.0]], [0.0])  # a standing car 22 m ahead: modes >= 8 m/s reach it
    pred = _pred(plans, scores, tokens)
    got_plans, got_scores, idx = select_plan(pred, tokens, torch.tensor([1]), CFG)
    assert torch.equal(got_plans[0], plans[6:12])
    assert got_scores[0, 5] == COLLISION_PENALTY and got_scores[0, 4] == COLLISION_PENALTY
    assert int(idx) == 2
    # a low-confidence agent does not count
    weak = _tokens([[22.0, 0.0]], [0.0], conf=[0.3])
    _, _, idx = select_plan(_pred(plans, scores, weak), weak, torch.tensor([1]), CFG)
    assert int(idx) == 5
    # rescoring off: the best-scoring mode as it is, even though it collides
    _, got_scores, idx = select_plan(pred, tokens, torch.tensor([1]), dataclasses.replace(CFG, rescore=False))
    assert int(idx) == 5 and torch.equal(got_scores[0], scores[6:12])


def test_rescoring_keeps_scores_when_every_mode_collides() -> None:
    plans = torch.stack([_straight(s) for s in (1, 2, 3, 4, 5, 6)] * 3)
    scores = torch.arange(18, dtype=torch.float32)
    tokens = _tokens([[0.5, 0.0]], [0.0])  # on top of the ego
    _, got_scores, idx = select_plan(_pred(plans, scores, tokens), tokens, torch.tensor([2]), CFG)
    assert torch.equal(got_scores[0], scores[12:])
    assert int(idx) == 5


def test_risk_aware_choice_prefers_the_mode_that_stays_back() -> None:
    # A car stands 40 m ahead (beyond every plan's 3 s reach, so rescoring sees no collision). Without the risk
    # term the fastest mode (10 m/s, ends 10 m short of it) scores best; with it, that mode's larger minimax risk
    # (closer and closing) costs more than its 0.5 logit lead, and a slower mode is chosen.
    plans = torch.stack([_straight(s) for s in (0, 2, 4, 6, 8, 10)] * 3)
    scores = torch.zeros(18)
    scores[6:12] = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.5, 1.0])
    tokens = _tokens([[40.0, 0.0]], [0.0])
    pred = _pred(plans, scores, tokens)
    risk = worst_case_risk(plans[None, 6:12], pred, tokens)[0]  # (modes,)
    expected = risk_matrix(plans[None, 6:12], pred.motion, tokens.agent_pos, tokens.agent_confidence,
                           tokens.agent_mask)[0, :, 0]  # fmt: skip
    assert torch.allclose(risk, expected) and bool((risk[1:] > risk[:-1]).all())  # faster = riskier, in (0, 1]
    assert int(select_plan(pred, tokens, torch.tensor([1]), CFG)[2]) == 5
    strong = dataclasses.replace(CFG, risk_select=100.0)
    _, got, idx = select_plan(pred, tokens, torch.tensor([1]), strong)
    assert int(idx) < 5
    assert torch.allclose(got[0], scores[6:12] - 100.0 * risk)
    # no agents: the term is 0 and the choice is the plain one
    empty = dataclasses.replace(tokens, agent_pos=torch.zeros(1, 0, 2), agent_yaw=torch.zeros(1, 0),
                                agent_velocity=torch.zeros(1, 0, 2), agent_size=torch.zeros(1, 0, 2),
                                agent_class=torch.zeros(1, 0, dtype=torch.long),
                                agent_track_id=torch.zeros(1, 0, dtype=torch.long),
                                agent_confidence=torch.zeros(1, 0), agent_mask=torch.zeros(1, 0, dtype=torch.bool),
                                agent_feat=torch.zeros(1, 0, 8))  # fmt: skip
    pred_empty = _pred(plans, scores, empty)
    assert torch.equal(worst_case_risk(plans[None, 6:12], pred_empty, empty), torch.zeros(1, 6))
    assert int(select_plan(pred_empty, empty, torch.tensor([1]), strong)[2]) == 5


def test_risk_select_must_not_be_negative() -> None:
    with pytest.raises(ValueError, match="risk_select"):
        PlannerConfig(risk_select=-1.0)
    with pytest.raises(ValueError, match="risk_select"):
        PlannerConfig(risk_select=float("nan"))


def test_rescoring_uses_the_forward_shift() -> None:
    # The ego box is 4.08 * 1.1 = 4.488 m long (front 2.244 m ahead of its centre). Standing plans head straight
    # ahead; a 1 m agent whose rear edge is 2.6 m ahead is hit only when the box centre sits 0.5 m ahead.
    plans = torch.zeros(18, 6, 2)
    tokens = _tokens([[3.1, 0.0]], [0.0], size=(1.0, 1.0))
    pred = _pred(plans, torch.zeros(18), tokens)
    assert plan_collisions(plans[None, :6], pred, tokens, CFG).all()
    assert not plan_collisions(plans[None, :6], pred, tokens, dataclasses.replace(CFG, ego_forward_shift=0.0)).any()


def test_topk_mask() -> None:
    score = torch.tensor([[0.1, 0.9, 0.5, 0.7]])
    mask = torch.tensor([[True, False, True, True]])
    assert topk_mask(score, mask, 2).tolist() == [[False, False, True, True]]
    assert topk_mask(score, mask, 4).tolist() == mask.tolist()


def test_ego_motion_from_history_known_values() -> None:
    rng = np.random.default_rng(0)
    frame = random_frame(rng, "s", 0, 0, 0)
    frame.ego_history = np.array([[-20.0, 0.0], [-15.0, 0.0], [-10.0, 0.0], [-5.0, 0.0]])
    batch = collate([frame])
    status = ego_motion_from_history(batch)
    assert float(status[0, EgoStatusIndex.VEL_X]) == pytest.approx(10.0)
    assert float(status[0, EgoStatusIndex.VEL_Y]) == pytest.approx(0.0)
    assert float(status[0, EgoStatusIndex.RATE_Z]) == pytest.approx(0.0)
    batch.ego_history_mask[:] = False
    assert float(ego_motion_from_history(batch).abs().sum()) == 0.0


def _batch(seed: int):
    rng = np.random.default_rng(seed)
    return collate([random_frame(rng, f"s{i}", 0, 4, 2) for i in range(2)])


def test_memory_carries_and_resets_per_slot() -> None:
    torch.manual_seed(0)
    model = build_model(get_config("tiny-object")).eval()
    first = _batch(0)
    _, memory = model(first)
    assert memory.perception is None
    assert memory.planner.ego_valid.all() and memory.planner.queue_feat.shape[:3] == (2, 4, 4)
    second = _batch(1)
    second.command = first.command
    second.is_first = torch.tensor([False, True])
    with torch.no_grad():
        carried, _ = model(second, memory)
        fresh, _ = model(second, None)
    # slot 1 starts a new scene: identical to no memory; slot 0 carries its history: different
    assert torch.allclose(carried.planner.final.plan[1], fresh.planner.final.plan[1])
    assert not torch.allclose(carried.planner.final.plan[0], fresh.planner.final.plan[0])


def test_memory_state_round_trip() -> None:
    model = build_model(get_config("tiny-object"))
    _, full = model(_batch(0))
    again = model.memory_from_state(full.to_state()).planner
    memory = full.planner
    for name in ("queue_feat", "queue_pos", "queue_valid", "track_id", "ego_feat", "ego_valid", "ego_pose"):
        assert torch.equal(getattr(again, name), getattr(memory, name))
    assert torch.equal(again.plan.plans, memory.plan.plans)
    reset = memory.reset(torch.tensor([True, False]))
    assert reset.ego_valid.tolist() == [False, True] and not reset.queue_valid[0].any()
    assert PlannerMemory.empty(3, 8, "cpu", queue_length=4).validate().queue_feat.shape == (3, 0, 4, 8)


def test_output_shapes() -> None:
    cfg = get_config("tiny-object")
    model = build_model(cfg)
    out = model(_batch(0))[0].planner
    assert out.final.motion.shape == (2, 4, 6, 12, 2) and out.final.motion_score.shape == (2, 4, 6)
    assert out.final.plan.shape == (2, 18, 6, 2) and out.final.plan_score.shape == (2, 18)
    assert out.command_plans.shape == (2, 6, 6, 2) and out.plan.shape == (2, 6, 2)
    assert out.ego_status.shape == (2, 10) and out.attention.shape == (2, 18, 4) and out.risk.shape == (2, 18, 4)
    assert torch.equal(out.chosen_index // 6, _batch(0).command)


def test_consistency_term_steers_only_the_choice() -> None:
    plans = torch.stack([_straight(s) for s in (1, 2, 3, 4, 5, 6)] * 3)
    scores = torch.zeros(18)
    scores[12 + 1] = 1.0
    tokens = _tokens([[0.0, 40.0]], [0.0])  # far to the side: nothing collides
    pred = _pred(plans, scores, tokens)
    consistency = torch.zeros(1, 18)
    consistency[0, 12 + 4] = 2.0  # RCES: mode 4 of STRAIGHT matches the history
    _, got, idx = select_plan(pred, tokens, torch.tensor([2]), CFG, consistency)
    assert int(idx) == 4 and float(got[0, 4]) == 2.0
    assert torch.equal(pred.plan_score[0], scores)  # the supervised scores are untouched
    assert int(select_plan(pred, tokens, torch.tensor([2]), CFG)[2]) == 1


def test_constant_velocity_motion_known_values() -> None:
    pos = torch.tensor([[[10.0, 2.0], [0.0, -5.0]]])
    vel = torch.tensor([[[-4.0, 0.0], [0.0, 2.0]]])
    motion = constant_velocity_motion(pos, vel, 3, dt=0.5)
    assert motion.shape == (1, 2, 1, 3, 2)
    assert motion[0, 0, 0].tolist() == [[8.0, 2.0], [6.0, 2.0], [4.0, 2.0]]
    assert motion[0, 1, 0].tolist() == [[0.0, -4.0], [0.0, -3.0], [0.0, -2.0]]


def test_cv_motion_seeds_layer_zero_risk() -> None:
    """With MRSAConfig.cv_motion the first risk matrix sees the agents' velocities; off, their class anchors."""
    cfg = get_config("tiny-object").replace(modules__spa=None, modules__rces=None)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    torch.manual_seed(0)
    cv = build_model(cfg.replace(modules__mrsa__cv_motion=True)).eval()
    assert cv.planner.cv_motion and not model.planner.cv_motion
    batch = _batch(0)
    with torch.no_grad():
        tokens = model.encoder(batch, None)[0]
        risk_anchor = model(batch)[0].planner.risk
        risk_cv = cv(batch)[0].planner.risk  # tiny-object has one layer: its risk is layer 0's
        rollout = constant_velocity_motion(tokens.agent_pos, tokens.agent_velocity, cfg.planner.motion_steps)
        expected = risk_matrix(
            model.planner.plan_anchors.flatten(0, 1)[None].expand(batch.batch_size, -1, -1, -1),
            rollout, tokens.agent_pos, tokens.agent_confidence, tokens.agent_mask, cfg.modules.mrsa.risk,
        )  # fmt: skip
    torch.testing.assert_close(risk_cv, expected)
    assert not torch.allclose(risk_cv, risk_anchor)


def test_plan_queries_attend_to_the_ego_history_only() -> None:
    """REFERENCE section 1: temporal attention to the instance's own history. The plan queries' keys are the ego's
    previous chosen plan query, not every previous-frame agent feature."""
    torch.manual_seed(0)
    model = build_model(get_config("tiny-object")).eval()
    seen = []
    layer = model.planner.layers[0]
    handle = layer.plan_temporal.register_forward_hook(lambda mod, args, out: seen.append(args))
    with torch.no_grad():
        _, memory = model(_batch(0))
        second = _batch(0)
        second.is_first[:] = False
        model(second, memory)
    handle.remove()
    _, key, _, key_mask = seen[-1]
    torch.testing.assert_close(key, memory.planner.ego_feat[:, None])
    assert torch.equal(key_mask, memory.planner.ego_valid[:, None])


def test_rescoring_checks_the_most_likely_motion_modes() -> None:
    # A car 10 m ahead and 6 m to the left: standing in its most likely motion mode, cutting across the lane at 2 m/s
    # in its second (its box, 4 m along its motion, reaches the ego's lane from t = 1.5 s and sits on x = 9..11 m).
    plans = torch.stack([_straight(s) for s in (0, 2, 4, 6, 8, 10)] * 3)  # (18, T, 2)
    tokens = _tokens([[10.0, 6.0]], [0.0], size=(4.0, 2.0))  # 6 m to the left, beside the lane
    pred = _pred(plans, torch.zeros(18), tokens)
    t = 0.5 * torch.arange(1, 13, dtype=torch.float32)
    pred.motion[0, 0, 1] = torch.stack([torch.full_like(t, 10.0), 6.0 - 2.0 * t], -1)  # mode 1: cuts across
    pred.motion_score[0, 0] = torch.tensor([2.0, 1.0, 0.0, 0.0, 0.0, 0.0])  # mode 0 (standing) most likely
    one = plan_collisions(plans[None, :6], pred, tokens, dataclasses.replace(CFG, rescore_motion_modes=1))[0]
    two = plan_collisions(plans[None, :6], pred, tokens, dataclasses.replace(CFG, rescore_motion_modes=2))[0]
    assert not one.any()  # the standing car 6 m to the side meets no plan
    # the ego box (4.49 m, centre 0.5 m ahead) meets it at 2-3 s only at 4 and 6 m/s: 8 and 10 m/s are past, 0-2 short
    assert two.tolist() == [False, False, True, True, False, False]
    assert bool((two | ~one).all())  # more modes checked never unflag a plan
    assert torch.equal(plan_collisions(plans[None, :6], pred, tokens, CFG)[0], two)  # the default (3) sees it too
    every = plan_collisions(plans[None, :6], pred, tokens, dataclasses.replace(CFG, rescore_motion_modes=6))
    more = plan_collisions(plans[None, :6], pred, tokens, dataclasses.replace(CFG, rescore_motion_modes=9))
    assert torch.equal(every, more)  # beyond the agent's modes: all of them
    with pytest.raises(ValueError, match="rescore_motion_modes"):
        PlannerConfig(rescore_motion_modes=0)
