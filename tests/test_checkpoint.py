"""gamead/checkpoint.py: loading errors name the file, a checkpoint rebuilds the same model in both modes, the
state-dict layout of the presets stays the one older checkpoints were written with, older memory states still load."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from gamead.checkpoint import (
    REQUIRED_KEYS,
    ArrayAnchors,
    checkpoint_config,
    initialise_weights,
    load_checkpoint,
    model_from_checkpoint,
)
from gamead.config import ExperimentConfig, get_config
from gamead.model import build_model
from gamead.outputs import Memory
from gamead.testing.fakes import random_frame
from gamead.types import collate
from tests.flat_configs import BEFORE_SEEING, OLD_DEFAULTS, saved


def _small_camera() -> ExperimentConfig:
    return get_config("tiny-camera").replace(
        camera__embed_dim=32, camera__decoder__ffn_dim=64, camera__detection__bank__num_queries=16,
        camera__detection__bank__num_temporal=8, camera__detection__num_learned_points=1,
        camera__map__bank__num_queries=8, camera__map__bank__num_temporal=2,
    )  # fmt: skip


def _batch(camera: bool, seed: int = 0, first: bool = True):
    rng = np.random.default_rng(seed)
    extra = {"cameras": True, "image_size": (32, 64)} if camera else {}
    return collate([random_frame(rng, f"s{i}", 0, 4, 3, **extra) for i in range(2)], is_first=[first] * 2)


def _save(model: torch.nn.Module, cfg: ExperimentConfig, path) -> str:
    torch.save({"model": model.state_dict(), "config": cfg.to_dict(), "step": 3}, path)
    return str(path)


def test_load_checkpoint_names_the_file(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.pt: no such checkpoint"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match=r"junk\.pt: not a readable gamead checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"model": {}}, tmp_path / "partial.pt")
    with pytest.raises(ValueError, match=r"partial.pt: not a gamead checkpoint \(missing keys \['config', 'step'\]\)"):
        load_checkpoint(tmp_path / "partial.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="missing keys"):
        load_checkpoint(tmp_path / "list.pt", REQUIRED_KEYS)


def test_checkpoint_config_names_the_file() -> None:
    state = {"config": {"planner": {"num_layerz": 2}}}
    with pytest.raises(ValueError, match=r"run/checkpoint.pt: its config is not a gamead ExperimentConfig"):
        checkpoint_config(state, "run/checkpoint.pt")


def test_a_checkpoint_whose_config_has_the_flat_layout_loads(tmp_path) -> None:
    """Checkpoints written before the configs were nested hold the flat layout (tests/data/config_v1_*.json, saved by
    that code): checkpoint_config migrates it; a config that mixes both layouts is refused naming the file."""
    flat = saved("tiny_object")
    assert "top_m" in flat["modules"] and flat["modules"]["spa"] is True
    torch.manual_seed(0)
    model = build_model(get_config("tiny-object"))
    torch.save({"model": model.state_dict(), "config": flat, "step": 3}, tmp_path / "old.pt")
    again, cfg, _ = model_from_checkpoint(tmp_path / "old.pt")
    assert cfg == get_config("tiny-object").replace(**OLD_DEFAULTS)  # an old checkpoint keeps its saved values
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), model.state_dict().values()))
    mixed = {"config": {"modules": {"top_m": 4, "mrsa": {"beta": 1.0}}}}
    with pytest.raises(ValueError, match=r"run/checkpoint.pt: its config .* mixes the flat layout"):
        checkpoint_config(mixed, "run/checkpoint.pt")


@pytest.mark.parametrize("mode", ["object", "camera", "camera-stage1"])
def test_model_from_checkpoint_rebuilds_the_same_model(tmp_path, mode: str) -> None:
    cfg = get_config("tiny-object") if mode == "object" else _small_camera()
    if mode == "camera-stage1":
        cfg = cfg.replace(camera__stage=1)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    torch.manual_seed(1)  # another seed: every weight must come from the file
    again, got_cfg, state = model_from_checkpoint(_save(model, cfg, tmp_path / "ckpt.pt"))
    assert got_cfg == cfg and state["step"] == 3 and again.needs_images == (mode != "object")
    batch = _batch(mode != "object")
    with torch.no_grad():
        a, _ = model(batch)
        b, _ = again.eval()(batch)
    if a.perception is not None:
        assert torch.equal(a.perception.detection.last.anchor, b.perception.detection.last.anchor)
    if mode == "camera-stage1":
        assert a.planner is None and b.planner is None
    else:
        assert torch.equal(a.plan, b.plan)


def test_array_anchors_read_the_planner_buffers() -> None:
    model = build_model(get_config("tiny-object"))
    anchors = ArrayAnchors(model.state_dict())
    assert np.array_equal(anchors.motion, model.planner.motion_anchors.numpy())
    assert anchors.planning.shape == (3, 6, 6, 2)


# sha256 of "name shape dtype" per state-dict entry, in order, measured at the commit before the two model classes
# were merged: a checkpoint written since then loads only while these stay (or gamead/checkpoint.py maps the names).
# The tiny-camera rows are the preset before issue 30's recipe (tests/flat_configs.BEFORE_SEEING: what such a
# checkpoint's saved config builds); "-seeing" rows are the recipe as it landed (before the FFN's pre-norm, what those
# checkpoints' saved configs build), measured then; "-prenorm" rows are today's preset, measured when it took the
# pre-norm.
LAYOUTS = {
    "tiny-object": (193, "7a0ee817d1d25fc194bf4be1b21366d65da9481dd79d7c5e15b2dfca4ea8e218"),
    "paper-object": (387, "60e9f12fc212e1d74ba0fefc1a2aacb1605ced2f3faea03bf7cc3877fa18e5ed"),
    "tiny-camera": (633, "05811be030f1f30ee4d2702767bf1613b578f5603a47027fe76165590eba3a66"),
    "tiny-camera-stage1": (462, "71523d9799b0194d996e240e6c5c5354c6533afcb8ee582ccaabc8084eedae0e"),
    "tiny-camera-seeing": (611, "843efd1c44a8e51557daa634e0b67ffe0f1f5baef44318e3fcc8a3315c5ab4d8"),
    "tiny-camera-seeing-stage1": (440, "d461e2a494a8dc1d443fc8c4e017c12a24daa72aecca7864778394dd55003f2b"),
    "tiny-camera-prenorm": (619, "8fbf17bdcd1e9e9489ce0d2c451816a13545a7ab7a3f59637a46d4dafcb44202"),
    "tiny-camera-prenorm-stage1": (448, "c22a479c75178092b9920d02c33fe8e5e1566cff6ebaddcf86b4d28d222eb59c"),
}


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_state_dict_layout_is_the_one_older_checkpoints_have(name: str) -> None:
    preset = name.removesuffix("-stage1")
    cfg = get_config(preset.removesuffix("-seeing").removesuffix("-prenorm"))
    if preset == "tiny-camera":
        cfg = cfg.replace(**BEFORE_SEEING)
    elif preset == "tiny-camera-seeing":
        cfg = cfg.replace(camera__decoder__ffn_pre_norm=False)
    if name.endswith("-stage1"):
        cfg = cfg.replace(camera__stage=1)
    state = build_model(cfg).state_dict()
    text = "\n".join(f"{k} {tuple(v.shape)} {v.dtype}" for k, v in state.items())
    assert (len(state), hashlib.sha256(text.encode()).hexdigest()) == LAYOUTS[name]


def test_an_older_object_memory_state_loads_and_drives_the_same() -> None:
    """Object-mode checkpoints written before the merge hold the planner's memory state alone."""
    torch.manual_seed(0)
    model = build_model(get_config("tiny-object")).eval()
    with torch.no_grad():
        _, memory = model(_batch(False))
    old_layout = memory.planner.to_state()
    restored = model.memory_from_state(old_layout)
    assert restored.perception is None and set(memory.to_state()) == {"detection", "map", "planner"}
    second = _batch(False, seed=1, first=False)
    with torch.no_grad():
        a, _ = model(second, memory)
        b, _ = model(second, restored)
    assert torch.equal(a.plan, b.plan)


def test_memory_from_state_checks_the_model() -> None:
    torch.manual_seed(0)
    full = build_model(get_config("tiny-object"))
    _, memory = full(_batch(False))
    state = memory.to_state()
    no_rces = build_model(get_config("tiny-object").replace(modules__rces=None))
    with pytest.raises(ValueError, match="RCES is off"):
        no_rces.memory_from_state(state)
    stage1 = build_model(_small_camera().replace(camera__stage=1))
    with pytest.raises(ValueError, match="no planner"):
        stage1.memory_from_state(state)
    assert Memory.from_state(Memory().to_state()) == Memory()


def test_initialise_weights_needs_the_encoder_tensors(tmp_path) -> None:
    """Stage 2 starts from stage 1's encoder; a checkpoint of the other mode is refused naming the missing tensors."""
    torch.manual_seed(0)
    camera = build_model(_small_camera())
    object_ckpt = _save(build_model(get_config("tiny-object")), get_config("tiny-object"), tmp_path / "obj.pt")
    with pytest.raises(ValueError, match=r"obj.pt: lacks encoder tensors .* first: \['encoder.image_encoder"):
        initialise_weights(camera, object_ckpt)
    with pytest.raises(FileNotFoundError, match="--init: no such checkpoint"):
        initialise_weights(camera, tmp_path / "nope.pt")
    assert initialise_weights(camera, None) == []


def test_a_pickled_checkpoint_is_refused_in_one_line(tmp_path) -> None:
    import collections

    path = tmp_path / "pickled.pt"
    torch.save({"model": {}, "config": {}, "step": 1, "extra": collections.deque([1])}, path)
    with pytest.raises(ValueError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert "\n" not in message and "weights_only=False" not in message
    assert (
        message == f"{path}: not a readable gamead checkpoint (it holds pickled Python objects; a gamead "
        "checkpoint holds only tensors and plain values)"
    )
