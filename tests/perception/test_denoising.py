"""Sparse4D v3's denoising groups (perception/denoising.py): the attention mask's structure, the noisy queries'
layout and noise bands, the loss's known values, eval mode and the off switch leaving everything as it was, and a
short fit whose denoising terms must fall."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gamead.config import DenoiseConfig, DetectionLossConfig, ExperimentConfig, get_config
from gamead.losses import compute_losses
from gamead.model import build_model
from gamead.outputs import DecoderPrediction, DenoiseOutput
from gamead.perception import denoising, sparse_perception
from gamead.perception.deformable import FeatureTable
from gamead.perception.detection_loss import DetectionTargets
from gamead.perception.instance_bank import ANCHOR_DIM, AnchorIndex
from gamead.perception.sparse_decoder import FrameContext, SparseDecoder, joint_attention_mask
from gamead.perception.topology_anchoring import run_anchored_heads
from gamead.testing.fakes import random_frame
from gamead.testing.fit import loss_history
from gamead.types import Batch, collate

SMALL = {
    "camera__embed_dim": 32, "camera__decoder__ffn_dim": 64, "camera__detection__bank__num_queries": 16,
    "camera__detection__bank__num_temporal": 8, "camera__detection__num_learned_points": 1,
    "camera__map__bank__num_queries": 8, "camera__map__bank__num_temporal": 2,
}  # fmt: skip
IMAGE = (32, 64)
ON = DenoiseConfig()


def _cfg(denoise: DenoiseConfig | None = ON) -> ExperimentConfig:
    return get_config("tiny-camera").replace(**SMALL, camera__stage=1, camera__detection__denoise=denoise)


def _batch(seed: int = 0) -> Batch:
    rng = np.random.default_rng(seed)
    frames = [random_frame(rng, f"s{i}", 0, 6, 3, cameras=True, depth=True, image_size=IMAGE) for i in range(2)]
    return collate(frames, is_first=[True] * 2)


def _targets(counts: list[int], n_all: int = 5) -> DetectionTargets:
    """Targets of len(counts) frames: frame b's first counts[b] of n_all boxes are real, box i at x = 10 b + i."""
    b = len(counts)
    anchor = torch.zeros(b, n_all, ANCHOR_DIM)
    anchor[..., AnchorIndex.X] = torch.arange(n_all, dtype=torch.float32) + 10 * torch.arange(b)[:, None]
    anchor[..., AnchorIndex.COS_YAW] = 1.0
    label = torch.arange(n_all).expand(b, n_all) % 3
    mask = torch.arange(n_all)[None] < torch.tensor(counts)[:, None]
    return DetectionTargets(anchor, label.clone(), mask)


def test_the_joint_mask_hides_denoising_queries_from_real_ones_and_groups_from_each_other() -> None:
    groups, per_group, q = 3, 2, 4
    mask = joint_attention_mask(q, denoising.group_attention_mask(groups, per_group))  # True = may not attend
    assert mask.shape == (q + groups * per_group,) * 2 and mask.dtype == torch.bool
    assert not mask[:q, :q].any()  # real queries see each other
    assert mask[:q, q:].all() and mask[q:, :q].all()  # and never a denoising query, nor it them (Sparse4D v3)
    group = torch.arange(groups * per_group) // per_group
    assert torch.equal(mask[q:, q:], group[:, None] != group[None])  # each group sees itself only
    assert not mask.all(1).any()  # every row keeps a key


def test_denoising_queries_copy_each_target_within_their_noise_bands() -> None:
    torch.manual_seed(0)
    cfg = DenoiseConfig(groups=4, max_gt=3, position_noise=2.0, shape_noise=0.5)
    dn = denoising.make_denoising_queries(_targets([2, 5]), cfg)
    assert dn is not None
    n = 3  # frame 1's five targets capped at max_gt; frame 0 pads its third row
    assert (dn.groups, dn.per_group) == (4, 2 * n) and dn.anchor.shape == (2, 4 * 2 * n, ANCHOR_DIM)
    per = dn.positive.view(2, 4, 2, n)  # (B, G, positive / negative, N)
    assert per[:, :, 0].tolist() == [[[True, True, False]] * 4, [[True, True, True]] * 4] and not per[:, :, 1].any()
    assert dn.valid.view(2, 4, 2, n)[0, :, :, 2].logical_not().all() and dn.valid[1].all()
    assert torch.equal(dn.target.view(2, 4, 2, n, ANCHOR_DIM)[1, 2, 1, :, AnchorIndex.X], torch.tensor([10.0, 11, 12]))
    assert dn.label.view(2, 4, 2, n)[1, 0, 0].tolist() == [0, 1, 2]
    scale = denoising.noise_scale(cfg)
    noise = (dn.anchor - dn.target).abs() / scale.clamp_min(1e-9)  # in units of the column's scale
    real = scale > 0
    assert (noise[dn.positive][:, real] <= 1).all()
    negative = dn.valid & ~dn.positive
    assert ((noise[negative][:, real] >= 1) & (noise[negative][:, real] <= 2)).all()
    assert (dn.anchor - dn.target)[..., AnchorIndex.VZ].abs().max() == 0  # vz: no noise
    only_positive = denoising.make_denoising_queries(_targets([2, 5]), DenoiseConfig(groups=2, negatives=False))
    assert only_positive is not None and only_positive.per_group == 5 and only_positive.positive.sum() == 2 * 7
    assert denoising.make_denoising_queries(_targets([0, 0]), cfg) is None


def test_denoise_loss_known_values() -> None:
    """A positive predicted exactly costs no box loss; the box term is the weighted L1 of the positives only."""
    loss = DetectionLossConfig(cls_weight=1.0, box_weight=1.0, code_weights=(1.0,) * 10 + (0.0,))
    target = torch.zeros(1, 3, ANCHOR_DIM)
    pred_anchor = target.clone()
    pred_anchor[0, 1, AnchorIndex.X] = 3.0  # a negative far off: no box loss
    pred_anchor[0, 0, AnchorIndex.Y] = 0.5  # the positive 0.5 m off
    logits = torch.full((1, 3, 4), -20.0)
    logits[0, 0, 2] = 20.0  # the positive's class, sure
    out = DenoiseOutput(
        layers=[DecoderPrediction(pred_anchor, logits)],
        target=target,
        label=torch.tensor([[2, 2, 0]]),
        positive=torch.tensor([[True, False, False]]),
        valid=torch.tensor([[True, True, False]]),
    )
    terms = denoising.denoise_loss(out, loss, DenoiseConfig(weight=2.0))
    assert terms.box.item() == pytest.approx(2.0 * 0.5)
    assert 0 <= terms.cls.item() < 1e-6
    logits[0, 1, 0] = 20.0  # the negative now claims a class: background costs
    assert denoising.denoise_loss(out, loss, DenoiseConfig()).cls.item() > 1.0
    logits[0, 2, 0] = 50.0  # padding is not supervised
    before = denoising.denoise_loss(out, loss, DenoiseConfig()).cls.item()
    logits[0, 2, 0] = -50.0
    assert denoising.denoise_loss(out, loss, DenoiseConfig()).cls.item() == pytest.approx(before)


def _heads(model: torch.nn.Module, batch: Batch, extra: tuple[torch.Tensor, torch.Tensor] | None):
    """The detection and map heads of `model` run on `batch` with extra detection queries."""
    encoder = model.encoder
    features = encoder.image_encoder(batch.images)
    table = FeatureTable.from_levels(features.levels, groups=encoder.cfg.decoder.num_groups)
    ctx = FrameContext.from_batch(batch, table)
    return run_anchored_heads(encoder.detection, encoder.online_map, encoder.rta, ctx, detection_extra=extra)


def test_real_queries_and_other_groups_never_see_a_group() -> None:
    """Moving group 1's anchors changes neither the real queries' outputs (equal to a run without denoising) nor
    group 0's predictions; within group 1 they change."""
    torch.manual_seed(0)
    cfg = _cfg()
    model = build_model(cfg).eval()  # the heads' decoding is the same in both modes; eval keeps BN fixed
    batch = _batch()
    dn = denoising.make_denoising_queries(DetectionTargets.from_batch(batch, 1, 30.0), cfg.camera.detection.denoise)
    assert dn is not None and dn.groups == 5
    moved = dn.anchor.clone()
    group1 = slice(dn.per_group, 2 * dn.per_group)
    moved[:, group1, : AnchorIndex.Z + 1] += 3.0
    with torch.no_grad():
        alone = _heads(model, batch, None)
        first = _heads(model, batch, (dn.anchor, dn.group_mask))
        second = _heads(model, batch, (moved, dn.group_mask))
    assert alone.detection_extra is None and first.detection_extra is not None and second.detection_extra is not None
    for layer_alone, layer_dn in zip(alone.detection.layers, first.detection.layers, strict=True):
        assert torch.allclose(layer_alone.anchor, layer_dn.anchor, atol=1e-5)
        assert torch.allclose(layer_alone.cls_logits, layer_dn.cls_logits, atol=1e-5)
    assert torch.allclose(alone.detection_memory.feature, first.detection_memory.feature, atol=1e-5)
    assert torch.equal(alone.detection.track_id, first.detection.track_id)
    group0 = slice(0, dn.per_group)
    a, b = first.detection_extra[-1], second.detection_extra[-1]
    assert torch.allclose(a.cls_logits[:, group0], b.cls_logits[:, group0], atol=1e-5)
    assert torch.allclose(a.anchor[:, group0], b.anchor[:, group0], atol=1e-5)
    assert not torch.allclose(a.cls_logits[:, group1], b.cls_logits[:, group1], atol=1e-4)


def test_eval_mode_adds_no_queries_and_equals_denoising_off() -> None:
    torch.manual_seed(0)
    model = build_model(_cfg()).eval()
    off = build_model(_cfg(None)).eval()
    off.load_state_dict(model.state_dict())
    batch = _batch()
    with torch.no_grad():
        out, memory = model(batch)
        ref, ref_memory = off(batch)
    assert out.perception.denoise is None
    assert out.perception.detection.feature.shape[1] == 16
    for got, want in zip(out.perception.detection.layers, ref.perception.detection.layers, strict=True):
        assert torch.equal(got.anchor, want.anchor) and torch.equal(got.cls_logits, want.cls_logits)
    assert torch.equal(memory.perception.detection.feature, ref_memory.perception.detection.feature)
    assert torch.equal(out.perception.detection.track_id, ref.perception.detection.track_id)
    assert "det_dn_cls" not in compute_losses(out, batch, _cfg()).scalars()


def test_training_with_denoising_off_never_builds_a_denoising_query(monkeypatch) -> None:
    """The off switch leaves the path as it was: no noisy query is drawn or decoded, no term is added, and the global
    generator is where a run that never heard of denoising leaves it."""

    def refuse(*args, **kwargs):
        raise AssertionError("denoising used while off")

    monkeypatch.setattr(sparse_perception, "make_denoising_queries", refuse)
    monkeypatch.setattr(SparseDecoder, "_extra_queries", refuse)
    torch.manual_seed(0)
    model = build_model(_cfg(None)).train()
    out, _ = model(_batch())
    terms = compute_losses(out, _batch(), _cfg(None)).scalars()
    assert out.perception.denoise is None and not {"det_dn_cls", "det_dn_box"} & set(terms)
    torch.manual_seed(1)
    model(_batch())
    after_off = torch.get_rng_state()
    torch.manual_seed(1)
    with torch.no_grad():
        model.eval()(_batch())  # eval mode draws nothing: the same state as the training forward left
    assert torch.equal(after_off, torch.get_rng_state())


def test_training_with_denoising_adds_its_terms_and_every_parameter_learns() -> None:
    torch.manual_seed(0)
    cfg = _cfg()
    model = build_model(cfg).train()
    batch = _batch()
    out, _ = model(batch)
    dn = out.perception.denoise
    assert dn is not None and len(dn.layers) == cfg.camera.decoder.num_layers
    assert out.perception.detection.feature.shape[1] == 16  # the head's output holds the real queries only
    terms = compute_losses(out, batch, cfg)
    scalars = terms.scalars()
    assert {"det_dn_cls", "det_dn_box"} <= set(scalars) and all(np.isfinite(list(scalars.values())))
    terms.total.backward()
    tokens = ("encoder.agent_proj.", "encoder.map_proj.", "encoder.ego_proj.")  # stage 1 builds no planner tokens
    missing = [n for n, p in model.named_parameters() if p.grad is None and not n.startswith(tokens)]
    assert not missing, missing


def test_denoising_terms_fall_in_a_short_fit() -> None:
    """A fixed pair of frames, 25 steps: both denoising terms fall."""
    torch.manual_seed(0)
    cfg = _cfg(DenoiseConfig(groups=3))
    model = build_model(cfg).train()
    history = loss_history(model, _batch(3), cfg, ("det_dn_cls", "det_dn_box"))
    assert set(history[0]) == {"det_dn_cls", "det_dn_box"}
    for key in history[0]:
        first, last = np.mean([h[key] for h in history[:3]]), np.mean([h[key] for h in history[-3:]])
        assert np.isfinite(last) and last < 0.8 * first, (key, first, last)


def test_denoise_config_is_checked_and_round_trips() -> None:
    with pytest.raises(ValueError, match="groups and max_gt"):
        DenoiseConfig(groups=0)
    with pytest.raises(ValueError, match="position_noise"):
        DenoiseConfig(shape_noise=-1.0)
    cfg = _cfg(DenoiseConfig(groups=2, negatives=False))
    again = ExperimentConfig.from_dict(cfg.to_dict())
    assert again == cfg and again.camera.detection.denoise == DenoiseConfig(groups=2, negatives=False)
    data = get_config("tiny-camera").to_dict()
    assert data["camera"]["detection"]["denoise"] is None  # off by default, in every preset
    del data["camera"]["detection"]["denoise"]  # a config saved before the field: off
    assert ExperimentConfig.from_dict(data).camera.detection.denoise is None
