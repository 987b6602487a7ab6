"""The whole model: gradients everywhere, empty inputs, module switches, config round trip (object mode); one model,
one output type and the losses by the outputs present (both modes)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from gamead.config import ExperimentConfig, ModulesConfig, MRSAConfig, RCESConfig, SPAConfig, get_config
from gamead.losses import compute_losses
from gamead.model import GameAD, build_model
from gamead.outputs import Memory, Outputs
from gamead.perception.sparse_perception import SparsePerception
from gamead.planning.equilibrium import RiskConsistentEquilibrium
from gamead.planning.object_encoder import ObjectEncoder
from gamead.planning.payload_adapter import StrategicPayloadAdapter
from gamead.planning.sparse_attention import MinimaxRiskSparseAttention, PlainCrossAttention
from gamead.testing.fakes import random_frame
from gamead.types import PLAN_STEPS, collate, empty_frame

SWITCHES = ("spa", "mrsa", "rces")


def _cfg(*off: str) -> ExperimentConfig:
    """tiny-object with the modules `off` switched off."""
    return get_config("tiny-object").replace(**{f"modules__{name}": None for name in off})


def _batch(seed: int = 0, agents: int = 5, maps: int = 3, b: int = 2):
    rng = np.random.default_rng(seed)
    return collate([random_frame(rng, f"s{i}", 0, agents, maps) for i in range(b)])


@pytest.mark.parametrize("off", [None, "spa", "mrsa", "rces", "all"])
def test_every_parameter_gets_a_gradient(off: str | None) -> None:
    torch.manual_seed(0)
    cfg = _cfg(*(SWITCHES if off == "all" else (off,) if off else ()))
    model = build_model(cfg)
    batch = _batch()
    out, memory = model(batch)
    batch2 = _batch(1)
    batch2.is_first[:] = False
    batch2.command = batch.command  # same command: RCES uses its history
    out, _ = model(batch2, memory)
    compute_losses(out, batch2, cfg).total.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert missing == []
    assert any(p.grad.abs().sum() > 0 for p in model.parameters())


@pytest.mark.parametrize("agents,maps", [(0, 0), (0, 3), (4, 0)])
def test_no_nan_with_empty_scenes(agents: int, maps: int) -> None:
    torch.manual_seed(0)
    cfg = _cfg()
    model = build_model(cfg)
    frames = [empty_frame("a"), empty_frame("b")] if agents == maps == 0 else None
    batch = collate(frames) if frames else _batch(agents=agents, maps=maps)
    out, memory = model(batch)
    out, memory = model(batch, memory)
    loss = compute_losses(out, batch, cfg)
    loss.total.backward()
    assert torch.isfinite(loss.total)
    assert out.plan.shape == (2, PLAN_STEPS, 2) and torch.isfinite(out.plan).all()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def _module_types(model: torch.nn.Module) -> set[type]:
    return {type(m) for m in model.modules()}


def test_module_switches_change_the_module_set() -> None:
    full = _module_types(build_model(_cfg()))
    assert {StrategicPayloadAdapter, MinimaxRiskSparseAttention, RiskConsistentEquilibrium} <= full
    assert PlainCrossAttention not in full
    base = _module_types(build_model(_cfg("spa", "mrsa", "rces")))
    assert PlainCrossAttention in base
    assert not {StrategicPayloadAdapter, MinimaxRiskSparseAttention, RiskConsistentEquilibrium} & base
    assert StrategicPayloadAdapter not in _module_types(build_model(_cfg("spa")))
    no_mrsa = _module_types(build_model(_cfg("mrsa")))
    assert MinimaxRiskSparseAttention not in no_mrsa and PlainCrossAttention in no_mrsa
    assert RiskConsistentEquilibrium not in _module_types(build_model(_cfg("rces")))
    assert ModulesConfig().baseline() == ModulesConfig(spa=None, mrsa=None, rces=None, rta=None)


def test_baseline_has_fewer_parameters_and_same_shapes() -> None:
    full, base = build_model(_cfg()), build_model(_cfg("spa", "mrsa", "rces"))
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(base) < count(full)
    batch = _batch()
    a, _ = full(batch)
    b, _ = base(batch)
    assert a.planner.final.plan.shape == b.planner.final.plan.shape
    assert a.planner.final.motion.shape == b.planner.final.motion.shape


@pytest.mark.parametrize("name", ["tiny-object", "paper-object"])
def test_config_json_round_trip(name: str) -> None:
    cfg = get_config(name)
    again = ExperimentConfig.from_json(cfg.to_json())
    assert again == cfg
    assert json.loads(again.to_json()) == cfg.to_dict()


def test_config_rejects_unknown_fields_and_names() -> None:
    data = get_config("tiny-object").to_dict()
    data["planner"]["num_layerz"] = 2
    with pytest.raises(ValueError, match=r"config\.planner: unknown field"):
        ExperimentConfig.from_dict(data)
    with pytest.raises(ValueError, match="unknown preset"):
        get_config("no-such-preset")


def _small_camera(stage: int = 2) -> ExperimentConfig:
    cfg = get_config("tiny-camera")
    return cfg.replace(
        camera__embed_dim=32, camera__decoder__ffn_dim=64, camera__detection__bank__num_queries=16,
        camera__detection__bank__num_temporal=8, camera__detection__num_learned_points=1,
        camera__map__bank__num_queries=8, camera__map__bank__num_temporal=2, camera__stage=stage,
    )  # fmt: skip


@pytest.mark.parametrize("mode", ["object", "camera", "camera-stage1"])
def test_one_model_one_output_type_losses_by_the_outputs_present(mode: str) -> None:
    """Both encoders behind one GameAD: one Outputs and one Memory type; the loss terms follow the outputs."""
    torch.manual_seed(0)
    cfg = _cfg() if mode == "object" else _small_camera(1 if mode == "camera-stage1" else 2)
    model = build_model(cfg)
    assert isinstance(model, GameAD)
    assert isinstance(model.encoder, ObjectEncoder if mode == "object" else SparsePerception)
    rng = np.random.default_rng(0)
    extra = {} if mode == "object" else {"cameras": True, "image_size": (32, 64)}
    batch = collate([random_frame(rng, f"s{i}", 0, 4, 3, **extra) for i in range(2)])
    out, memory = model(batch)
    assert isinstance(out, Outputs) and isinstance(memory, Memory)
    assert (out.perception is None) == (memory.perception is None) == (mode == "object")
    assert (out.planner is None) == (memory.planner is None) == (out.tokens is None) == (mode == "camera-stage1")
    terms = compute_losses(out, batch, cfg).scalars()
    planner_terms = {"motion_cls", "motion_reg", "plan_cls", "plan_reg", "ego_status"}
    if cfg.modules.spa is not None:
        planner_terms.add("spa_anchor")  # SPA's refined anchors are supervised
    perception_terms = {"det_cls", "det_box", "det_centerness", "det_yawness", "map_cls", "map_reg", "depth",
                        "aux_heatmap", "aux_offset", "aux_depth"}  # fmt: skip
    expected = {"total"} | (planner_terms if out.planner else set()) | (perception_terms if out.perception else set())
    assert set(terms) == expected
    assert list(terms)[-1] == "total"


def test_losses_refuse_outputs_without_terms() -> None:
    batch = collate([empty_frame("a")])
    with pytest.raises(ValueError, match="neither perception nor planner"):
        compute_losses(Outputs(None, None, None), batch, _cfg())


def test_parameter_groups_hold_every_parameter_once() -> None:
    for cfg in (_cfg(), _small_camera()):
        model = build_model(cfg)
        groups = model.parameter_groups(1e-3)
        ids = [id(p) for g in groups for p in g["params"]]
        assert len(ids) == len(set(ids)) == len(list(model.parameters())) and groups[0]["lr"] == 1e-3
        assert len(groups) == (1 if cfg.mode == "object" else 2)


IDENTITY_AT_INIT = {
    "spa": {"modules__spa": SPAConfig()},
    "mrsa_beta0": {"modules__mrsa": MRSAConfig(beta=0.0, top_m=64)},
    "rces": {"modules__rces": RCESConfig(consistency_weight=0.0)},
}


@pytest.mark.parametrize("module", sorted(IDENTITY_AT_INIT))
def test_a_module_starts_as_the_baseline(module: str) -> None:
    """The model with one module on equals the same model with the module bypassed (the baseline holding the very
    same shared weights) at initialisation, over two frames so that RCES has history to fuse."""
    base_cfg = _cfg(*SWITCHES)
    cfg = base_cfg.replace(**IDENTITY_AT_INIT[module])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    baseline = build_model(base_cfg).eval()
    shared = {k: v for k, v in model.state_dict().items() if k in baseline.state_dict()}
    baseline.load_state_dict(shared, strict=True)  # every baseline weight comes from the model
    assert len(shared) < len(model.state_dict()) or module == "mrsa_beta0"  # the module holds weights of its own
    first, second = _batch(0), _batch(0)
    second.is_first[:] = False  # the same keyframe again: the chosen plan matches a candidate at distance 0
    with torch.no_grad():
        mem_m, mem_b = None, None
        for batch in (first, second):
            out_m, mem_m = model(batch, mem_m)
            out_b, mem_b = baseline(batch, mem_b)
            torch.testing.assert_close(out_m.planner.plan, out_b.planner.plan)
            torch.testing.assert_close(out_m.planner.final.plan_score, out_b.planner.final.plan_score)
            torch.testing.assert_close(out_m.planner.command_scores, out_b.planner.command_scores)


def test_spa_anchor_term_is_present_only_with_spa_and_falls_in_training() -> None:
    torch.manual_seed(0)
    batch = _batch(0)
    assert compute_losses(build_model(_cfg("spa"))(batch)[0], batch, _cfg("spa")).spa_anchor is None
    cfg = _cfg()
    model = build_model(cfg)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    history = []
    for _ in range(30):
        terms = compute_losses(model(batch)[0], batch, cfg)
        assert terms.spa_anchor is not None and torch.isfinite(terms.spa_anchor)
        assert "spa_anchor" in terms.scalars()
        history.append(float(terms.spa_anchor))
        optimiser.zero_grad()
        terms.total.backward()
        optimiser.step()
    assert history[-1] < 0.8 * history[0]
