"""The planner's instance queue (motion_planner.py point 2, PlannerMemory): each agent's temporal attention reads its
own history, found by track id; known cases with hand-made tokens, empty queues, queue length, reset, state."""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
import pytest
import torch

from gamead.config import get_config
from gamead.model import build_model
from gamead.outputs import ObjectTokens, PlannerMemory
from gamead.planning.motion_planner import AgentHistory, MotionPlanner, agent_history
from gamead.testing.fakes import random_frame
from gamead.types import Batch, collate

C = get_config("tiny-object").planner.embed_dim


def _planner(**planner: object) -> MotionPlanner:
    torch.manual_seed(0)
    cfg = get_config("tiny-object").replace(planner__num_layers=2, **{f"planner__{k}": v for k, v in planner.items()})
    return build_model(cfg).planner.eval()


def _tokens(ids: list[int], seed: int, conf: list[float] | None = None) -> ObjectTokens:
    """One slot of agents with track ids `ids` (-1: padding), random features, spread out ahead of the ego."""
    g = torch.Generator().manual_seed(seed)
    n = len(ids)
    track_id = torch.tensor(ids, dtype=torch.int64).view(1, n)
    mask = track_id >= 0
    confidence = torch.tensor(conf if conf is not None else [1.0] * n).view(1, n) * mask
    return ObjectTokens(
        agent_feat=torch.randn(1, n, C, generator=g) * mask[..., None],
        agent_pos=torch.stack([10.0 + 5.0 * torch.arange(n), torch.full((n,), 3.0)], -1)[None],
        agent_yaw=torch.zeros(1, n),
        agent_velocity=torch.zeros(1, n, 2),
        agent_size=torch.tensor([4.0, 2.0]).expand(1, n, 2),
        agent_class=torch.zeros(1, n, dtype=torch.int64),
        agent_track_id=track_id,
        agent_confidence=confidence,
        agent_mask=mask,
        map_feat=torch.randn(1, 2, C, generator=g),
        map_centre=torch.tensor([[[5.0, 0.0], [20.0, -3.0]]]),
        map_mask=torch.ones(1, 2, dtype=torch.bool),
    )


def _batch(index: int) -> Batch:
    """One slot's frame `index` of a sequence (is_first only for index 0), the ego standing at the same pose."""
    batch = collate([random_frame(np.random.default_rng(0), "s", 0, 3, 2)], is_first=[index == 0])
    batch.timestamp = batch.timestamp + 0.5 * index
    return batch


def _run(planner: MotionPlanner, tokens: ObjectTokens, index: int, memory: PlannerMemory | None = None):
    with torch.no_grad():
        return planner(tokens, _batch(index), memory)


def _rows(memory: PlannerMemory, order: list[int]) -> PlannerMemory:
    """The memory with its agent slots reordered (or some replaced) along N'."""
    idx = torch.tensor(order)
    return dataclasses.replace(
        memory,
        queue_feat=memory.queue_feat[:, idx],
        queue_pos=memory.queue_pos[:, idx],
        queue_valid=memory.queue_valid[:, idx],
        track_id=memory.track_id[:, idx],
    )


def test_an_agent_attends_to_its_own_previous_feature_only() -> None:
    planner = _planner()
    _, memory = _run(planner, _tokens([3, 7, 9], seed=0), 0)
    now = _tokens([12, 7], seed=1)  # id 7 is the second agent now, a new agent (12) is first
    found = agent_history(memory, now.agent_track_id, _batch(1).ego_pose)
    assert torch.equal(found.feat[0, 1], memory.queue_feat[0, 1]) and found.valid[0, 1, 0]
    assert not found.valid[0, 0].any()
    ref, _ = _run(planner, now, 1, memory)
    # the memory's slots in another order, and the other agents' previous features swapped: nothing changes
    for other in (_rows(memory, [2, 0, 1]), dataclasses.replace(memory, queue_feat=memory.queue_feat[:, [2, 1, 0]])):
        out, _ = _run(planner, now, 1, other)
        assert torch.equal(out.final.motion, ref.final.motion) and torch.equal(out.plan, ref.plan)
    # id 7's previous feature changed: its motion changes
    feat = memory.queue_feat.clone()
    feat[0, 1, 0] = torch.randn(C)
    out, _ = _run(planner, now, 1, dataclasses.replace(memory, queue_feat=feat))
    assert not torch.allclose(out.final.motion[0, 1], ref.final.motion[0, 1])
    # nor is the ego's previous feature a key for the agents (the plan queries alone read it)
    out, _ = _run(planner, now, 1, dataclasses.replace(memory, ego_feat=torch.randn(1, C)))
    assert torch.equal(out.final.motion, ref.final.motion)


def test_a_new_track_has_an_empty_queue() -> None:
    planner = _planner()
    _, memory = _run(planner, _tokens([3, 7, 9], seed=0), 0)
    now = _tokens([20, 21, -1], seed=1)  # two new tracks and padding
    no_history = dataclasses.replace(memory, queue_valid=torch.zeros_like(memory.queue_valid))
    new, _ = _run(planner, now, 1, memory)
    ref, _ = _run(planner, now, 1, no_history)
    assert torch.equal(new.final.motion, ref.final.motion) and torch.equal(new.plan, ref.plan)
    # exactly no-op: the agent temporal attention adds 0 (MaskedAttention alone would add its null key's value)
    layer = planner.layers[0]
    found = agent_history(memory, now.agent_track_id, _batch(1).ego_pose)
    query = torch.randn(1, 3, C)
    assert torch.equal(layer._own_history(query, found.feat, found), torch.zeros(1, 3, C))
    assert torch.equal(layer._own_history(torch.zeros(1, 0, C), found.feat[:, :0], _empty(found)), torch.zeros(1, 0, C))


def _empty(found: AgentHistory) -> AgentHistory:
    return AgentHistory(found.feat[:, :0], found.pos[:, :0], found.valid[:, :0])


@pytest.mark.parametrize("ids", [[20, 21], [7, 21]], ids=["new", "seen"])
def test_values_and_gradients_are_finite(ids: list[int]) -> None:
    planner = _planner().train()
    with torch.no_grad():
        _, memory = planner(_tokens([3, 7, 9], seed=0), _batch(0))
    now = _tokens(ids, seed=1)
    now.agent_feat.requires_grad_(True)
    out, _ = planner(now, _batch(1), memory)
    (out.final.motion.sum() + out.final.plan.sum()).backward()
    assert torch.isfinite(out.final.motion).all() and torch.isfinite(now.agent_feat.grad).all()
    grads = [p.grad for p in planner.layers[0].agent_temporal.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads) == (7 in ids)  # only a seen track trains the temporal attention


def test_queue_keeps_the_last_frames_of_confident_agents() -> None:
    planner = _planner(temporal_queue=2)
    memory, newest = None, []
    for index in range(4):
        # agent 7 confident; agent 8 at exactly the threshold (not queued); agent 9 just above it
        _, memory = _run(planner, _tokens([7, 8, 9], seed=index, conf=[1.0, 0.2, 0.21]), index, memory)
        newest.append(memory.queue_feat[0, 0, 0])
        expected = [True, index >= 1]
        assert memory.queue_feat.shape == (1, 3, 2, C) and memory.queue_valid[0, 0].tolist() == expected
        assert not memory.queue_valid[0, 1].any() and memory.queue_valid[0, 2].tolist() == expected
    assert torch.equal(memory.queue_feat[0, 0], torch.stack(newest[-1:-3:-1]))  # frames 3 and 2; 1 and 0 dropped
    assert not memory.queue_feat[0, 1].any()  # nothing stale kept for an agent never queued
    # an agent that disappears for a frame starts over (the queue follows the current frame's agents)
    _, memory = _run(planner, _tokens([9], seed=5), 4, memory)
    _, memory = _run(planner, _tokens([7, 9], seed=6), 5, memory)
    assert memory.queue_valid[0].tolist() == [[True, False], [True, True]]


def test_no_queue_means_no_agent_history() -> None:
    planner = _planner(temporal_queue=0)
    _, memory = _run(planner, _tokens([3, 7], seed=0), 0)
    assert memory.queue_feat.shape == (1, 2, 0, C)
    out, memory = _run(planner, _tokens([7], seed=1), 1, memory)
    assert torch.isfinite(out.plan).all() and memory.queue_valid.shape == (1, 1, 0)


def test_queued_positions_move_with_the_ego() -> None:
    """An agent standing still in the global frame keeps its global place: the queue is warped by the ego motion."""
    memory = PlannerMemory.empty(1, 4, "cpu", queue_length=1)
    memory = dataclasses.replace(
        memory,
        queue_feat=torch.ones(1, 1, 1, 4),
        queue_pos=torch.tensor([[[[10.0, 2.0]]]]),
        queue_valid=torch.ones(1, 1, 1, dtype=torch.bool),
        track_id=torch.tensor([[5]]),
    )
    ids = torch.tensor([[5]])
    ahead = agent_history(memory, ids, torch.tensor([[5.0, 0.0, 0.0]]))  # the ego drove 5 m forward
    torch.testing.assert_close(ahead.pos[0, 0, 0], torch.tensor([5.0, 2.0]))
    turned = agent_history(memory, ids, torch.tensor([[0.0, 0.0, math.pi / 2]]))  # the ego turned left
    torch.testing.assert_close(turned.pos[0, 0, 0], torch.tensor([2.0, -10.0]), atol=1e-5, rtol=0)


def test_matching_stays_within_a_slot_and_ignores_padding() -> None:
    memory = PlannerMemory.empty(2, 2, "cpu", queue_length=1)
    memory = dataclasses.replace(
        memory,
        queue_feat=torch.tensor([[[[1.0, 1.0]], [[2.0, 2.0]]], [[[3.0, 3.0]], [[0.0, 0.0]]]]),  # (2, 2, 1, 2)
        queue_pos=torch.zeros(2, 2, 1, 2),
        queue_valid=torch.tensor([[[True], [True]], [[True], [False]]]),
        track_id=torch.tensor([[7, 4], [4, -1]]),  # slot 1 has one agent and padding
    )
    found = agent_history(memory, torch.tensor([[4, -1], [7, 4]]), torch.zeros(2, 3))
    assert found.feat[..., 0, 0].tolist() == [[2.0, 0.0], [0.0, 3.0]]  # slot 1's 7 is not slot 0's 7
    assert found.valid[..., 0].tolist() == [[True, False], [False, True]]  # padding (-1) matches nothing


def _two_slots(tokens: ObjectTokens) -> ObjectTokens:
    return ObjectTokens(**{f.name: torch.cat([getattr(tokens, f.name)] * 2) for f in dataclasses.fields(ObjectTokens)
                           if f.name != "ego_feat"})  # fmt: skip


def _two_slot_batch(index: int, is_first: list[bool]) -> Batch:
    frame = random_frame(np.random.default_rng(0), "s", 0, 3, 2)
    batch = collate([frame, frame], is_first=is_first)
    batch.timestamp = batch.timestamp + 0.5 * index
    return batch


def test_is_first_resets_its_slot_only() -> None:
    planner = _planner()
    with torch.no_grad():
        _, memory = planner(_two_slots(_tokens([3, 7, 9], seed=0)), _two_slot_batch(0, [True, True]))
        now = _two_slots(_tokens([7, 9], seed=1))
        carried, _ = planner(now, _two_slot_batch(1, [True, False]), memory)
        fresh, _ = planner(now, _two_slot_batch(1, [True, True]), None)
    reset = memory.reset(torch.tensor([True, False]))
    assert not reset.queue_valid[0].any() and (reset.track_id[0] == -1).all() and reset.ego_valid.tolist() == [0, 1]
    assert torch.equal(reset.queue_valid[1], memory.queue_valid[1])
    assert torch.equal(reset.track_id[1], memory.track_id[1])
    torch.testing.assert_close(carried.final.motion[0], fresh.final.motion[0])  # slot 0 starts over
    assert not torch.allclose(carried.final.motion[1], fresh.final.motion[1])  # slot 1 reads its agents' queues


def test_memory_state_round_trips_through_weights_only_load() -> None:
    planner = _planner()
    _, memory = _run(planner, _tokens([3, 7, 9], seed=0), 0)
    _, memory = _run(planner, _tokens([7, 9], seed=1), 1, memory)
    buffer = io.BytesIO()
    torch.save(memory.to_state(), buffer)
    buffer.seek(0)
    again = PlannerMemory.from_state(torch.load(buffer, weights_only=True))
    for field in dataclasses.fields(PlannerMemory):
        if field.name != "plan":
            assert torch.equal(getattr(again, field.name), getattr(memory, field.name)), field.name
    assert torch.equal(again.plan.plans, memory.plan.plans)
    now = _tokens([9, 7, 1], seed=2)
    assert torch.equal(_run(planner, now, 2, again)[0].plan, _run(planner, now, 2, memory)[0].plan)


def test_a_state_from_before_the_queue_loads_with_an_empty_queue() -> None:
    planner = _planner()
    old = {
        "agent_feat": torch.randn(1, 3, C),
        "agent_mask": torch.ones(1, 3, dtype=torch.bool),
        "ego_feat": torch.randn(1, C),
        "ego_valid": torch.ones(1, dtype=torch.bool),
        "plan": None,
    }
    memory = PlannerMemory.from_state(old)
    assert memory.queue_feat.shape == (1, 0, 0, C) and torch.equal(memory.ego_feat, old["ego_feat"])
    out, memory = _run(planner, _tokens([3, 7], seed=1), 1, memory)
    assert torch.isfinite(out.plan).all() and memory.queue_valid.tolist() == [[[True], [True]]]
    with pytest.raises(ValueError, match="track_id"):
        dataclasses.replace(memory, track_id=torch.zeros(1, 5, dtype=torch.int64)).validate()
