"""The device choices (gamead/device.py) decided per device string without a GPU, their wiring through training,
evaluation and the model, and bench/device_check.sh's CPU dry run (issue 14 section 4)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gamead import device as dev
from gamead import train as train_mod
from gamead.config import ExperimentConfig, get_config
from gamead.model import build_model, place_model
from gamead.perception.backbone import ImageEncoder
from gamead.perception.deformable import FeatureTable
from gamead.testing.fakes import random_frame, random_store
from gamead.types import collate

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("device", "enabled", "cuda"),
    [("cpu", True, False), ("cuda", True, True), ("cuda:1", True, True), ("cuda", False, False)],
)
def test_autocast_is_bf16_on_cuda_only(device: str, enabled: bool, cuda: bool) -> None:
    assert dev.autocast_settings(device, enabled) == ("cuda" if dev.is_cuda(device) else "cpu", cuda)
    if not dev.is_cuda(device):  # a CUDA context cannot be entered without a GPU (torch disables it, warning)
        ctx = dev.autocast(device, enabled)
        assert ctx.device == "cpu" and ctx.fast_dtype == torch.bfloat16 and not ctx._enabled


def test_autocast_on_cpu_changes_nothing() -> None:
    a, b = torch.randn(4, 4), torch.randn(4, 4)
    with dev.autocast("cpu", True):
        assert (a @ b).dtype == torch.float32


@pytest.mark.parametrize(
    ("device", "enabled", "want"),
    [("cpu", True, False), (torch.device("cpu"), True, False), ("cuda", True, True), ("cuda:0", False, False)],
)
def test_channels_last_is_wanted_on_cuda_only(device: str | torch.device, enabled: bool, want: bool) -> None:
    assert dev.wants_channels_last(device, enabled) is want


def test_channels_last_is_a_no_op_on_cpu() -> None:
    cfg = get_config("tiny-camera")
    model = place_model(build_model(cfg), cfg, "cpu")
    assert model.encoder.image_encoder.backbone.conv1.weight.is_contiguous()
    assert dev.memory_format_of(model.encoder.image_encoder.backbone.conv1.weight) == torch.contiguous_format


def test_channels_last_applied_when_the_device_is_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    """The decision for "cuda" converts the encoder's conv weights (the move itself is stubbed: no GPU here), the
    encoder's forward then runs NHWC and gives the same features as the NCHW encoder, which the frame's FeatureTable
    then uses without a copy."""
    cfg = get_config("tiny-camera").replace(camera__embed_dim=16, camera__image_height=32, camera__image_width=64)
    model = build_model(cfg)
    monkeypatch.setattr(type(model), "to", lambda self, *args, **kwargs: self)  # stands in for .to("cuda")
    encoder: ImageEncoder = model.encoder.image_encoder
    images = torch.rand(1, 2, 3, 32, 64)
    with torch.no_grad():
        want = encoder.eval()(images).levels
        place_model(model, cfg, "cuda")
        weight = encoder.backbone.conv1.weight
        assert weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous()
        assert dev.memory_format_of(weight) == torch.channels_last
        got = encoder(images).levels
    assert not got[0].is_contiguous()  # NHWC strides reached the FPN output
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, atol=1e-4, rtol=1e-4)  # another summation order
    table = FeatureTable.from_levels(got, groups=cfg.camera.decoder.num_groups)  # as the frame builds it
    assert table.groups == (1,) * len(got) and len(table.spans) == len(got)  # the gather reads the FPN output
    assert [t.data_ptr() for t in table.segments] == [lvl.data_ptr() for lvl in got]
    assert all(t.data_ptr() != lvl.data_ptr() for t, lvl in zip(FeatureTable.from_levels(want).segments, want))
    off = build_model(cfg.replace(camera__backbone__channels_last=False))
    monkeypatch.setattr(type(off), "to", lambda self, *args, **kwargs: self)
    place_model(off, cfg.replace(camera__backbone__channels_last=False), "cuda")
    assert off.encoder.image_encoder.backbone.conv1.weight.is_contiguous()


def test_new_fields_default_and_old_configs_load() -> None:
    cfg = ExperimentConfig()
    assert cfg.train.compile is False and cfg.camera.backbone.channels_last is True
    old = cfg.to_dict()
    del old["train"]["compile"], old["camera"]["backbone"]["channels_last"]
    assert ExperimentConfig.from_dict(old) == cfg


def test_compile_flag_is_wired_through_train(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """train.compile passes the model through torch.compile (stubbed: the CPU compile takes minutes here), off
    leaves it alone."""
    calls: list[torch.nn.Module] = []

    def fake_compile(module: torch.nn.Module, *args, **kwargs) -> torch.nn.Module:
        calls.append(module)
        return module

    monkeypatch.setattr(torch, "compile", fake_compile)
    data = random_store(tmp_path / "store", 2, num_frames=3)
    cfg = get_config("tiny-object").replace(train__steps=1, train__batch_size=1, train__checkpoint_every=10)
    train_mod.train(cfg, data, tmp_path / "off", progress=False)
    assert calls == []
    result = train_mod.train(cfg.replace(train__compile=True), data, tmp_path / "on", progress=False)
    assert len(calls) == 1 and result.step == 1
    assert json.loads((tmp_path / "on" / "config.json").read_text())["train"]["compile"] is True


def test_compile_refused_with_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(module: torch.nn.Module, *args, **kwargs) -> torch.nn.Module:
        raise RuntimeError("Dynamo is not supported on Python 3.99+")

    monkeypatch.setattr(torch, "compile", broken)
    with pytest.raises(RuntimeError, match=r"train\.compile: .*set train\.compile false"):
        dev.compile_model(torch.nn.Linear(2, 2), "cpu", True)
    module = torch.nn.Linear(2, 2)
    assert dev.compile_model(module, "cpu", False) is module


def test_train_step_uses_the_shared_autocast(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[tuple[str, bool]] = []
    real = dev.autocast

    def spy(device: str, enabled: bool = True):
        seen.append((device, enabled))
        return real(device, enabled)

    monkeypatch.setattr(train_mod, "autocast", spy)
    cfg = get_config("tiny-object")
    model = build_model(cfg)
    batch = collate([random_frame(np.random.default_rng(0))])
    batch.is_first[:] = True
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
    train_mod._step(model, optimizer, scheduler, cfg, batch, model.empty_memory(1), train_mod.Dist())
    assert seen == [("cpu", cfg.train.amp)]


@pytest.mark.slow
def test_device_check_dry_run_skips_cuda_parts() -> None:
    """On a machine without CUDA the script prints a skip line per CUDA-only part, runs its CPU smokes, exits 0 and
    leaves results/gpu.md alone."""
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present: the dry run is the CPU-only path")
    gpu_md = ROOT / "results" / "gpu.md"
    before = gpu_md.read_bytes() if gpu_md.exists() else None
    env = dict(os.environ, OMP_NUM_THREADS="1", DEVICE_CHECK_TINY="1", PYTHON=sys.executable)
    # a generous timeout: what the dry run prints is the test, not its speed (44 s idle, minutes on a loaded machine)
    done = subprocess.run(["bash", str(ROOT / "bench" / "device_check.sh")], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    for part in ("model_latency", "deformable_speed", "train_loop"):
        assert f"no CUDA device: skipping {part}" in done.stdout
        assert f"cpu smoke {part}: ok" in done.stdout
    assert (gpu_md.read_bytes() if gpu_md.exists() else None) == before
