"""Tests for gamead.perception.backbone: ResNet sizes, torchvision names, weight loading, frozen BN, checkpointing."""

from __future__ import annotations

import pytest
import torch

from gamead.config import BackboneConfig
from gamead.config.camera import RESNET_DEPTHS
from gamead.perception.backbone import FPN, ImageEncoder, ResNet, load_backbone_weights

# torchvision's published parameter counts minus the 1000-way classifier (fc: in_features * 1000 + 1000).
TORCHVISION_TRUNK_PARAMS = {
    18: 11_689_512 - (512 * 1000 + 1000),
    34: 21_797_672 - (512 * 1000 + 1000),
    50: 25_557_032 - (2048 * 1000 + 1000),
}


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("depth", [18, 34, 50])
def test_parameter_count_matches_torchvision(depth: int) -> None:
    assert _count(ResNet(BackboneConfig(depth=depth))) == TORCHVISION_TRUNK_PARAMS[depth]


def test_torchvision_names() -> None:
    names = set(ResNet(BackboneConfig(depth=50)).state_dict())
    for name in [
        "conv1.weight",
        "bn1.running_mean",
        "bn1.num_batches_tracked",
        "layer1.0.conv1.weight",
        "layer1.0.downsample.0.weight",
        "layer1.0.downsample.1.running_var",
        "layer3.5.conv3.weight",
        "layer4.2.bn3.bias",
    ]:
        assert name in names, name
    assert "layer1.1.downsample.0.weight" not in names
    r18 = set(ResNet(BackboneConfig(depth=18)).state_dict())
    assert "layer1.0.downsample.0.weight" not in r18  # 64 -> 64, stride 1: identity shortcut
    assert "layer2.0.downsample.1.weight" in r18 and "layer1.1.conv2.weight" in r18


def test_shapes_and_strides() -> None:
    enc = ImageEncoder(BackboneConfig(depth=18), 32).eval()
    feats = enc(torch.rand(2, 3, 3, 64, 176)).validate()
    assert feats.strides == (4, 8, 16, 32)
    assert [tuple(f.shape) for f in feats.levels] == [
        (2, 3, 32, 16, 44),
        (2, 3, 32, 8, 22),
        (2, 3, 32, 4, 11),
        (2, 3, 32, 2, 6),
    ]
    sub = ImageEncoder(BackboneConfig(depth=18, out_stages=(2, 3)), 16).eval()
    out = sub(torch.rand(1, 1, 3, 64, 64))
    assert out.strides == (8, 16) and [f.shape[-1] for f in out.levels] == [8, 4]


def test_black_images_finite() -> None:
    enc = ImageEncoder(BackboneConfig(depth=18), 16).eval()
    feats = enc(torch.zeros(1, 6, 3, 64, 176))
    assert all(torch.isfinite(f).all() for f in feats.levels)


def test_cameras_are_independent() -> None:
    """Folding cameras into the batch must not mix them: camera 1's features do not depend on camera 0's image."""
    enc = ImageEncoder(BackboneConfig(depth=18), 16).eval()
    x = torch.rand(1, 2, 3, 32, 32)
    y = x.clone()
    y[:, 0] = torch.rand(3, 32, 32)
    with torch.no_grad():
        a, b = enc(x).levels[0], enc(y).levels[0]
    torch.testing.assert_close(a[:, 1], b[:, 1])
    assert not torch.allclose(a[:, 0], b[:, 0])


def test_load_roundtrip_with_torchvision_layout(tmp_path) -> None:
    """Save a state dict under torchvision's names (with fc and a DDP prefix) and load it into a fresh model."""
    torch.manual_seed(0)
    src = ResNet(BackboneConfig(depth=18))
    with torch.no_grad():
        for p in src.parameters():
            p.normal_()
        for name, buf in src.named_buffers():
            if "running" in name:
                buf.uniform_(0.5, 1.5)
    state = {f"module.{k}": v for k, v in src.state_dict().items()}
    state["module.fc.weight"] = torch.zeros(1000, 512)
    state["module.fc.bias"] = torch.zeros(1000)
    path = tmp_path / "resnet18.pth"
    torch.save({"state_dict": state}, path)

    dst = ImageEncoder(BackboneConfig(depth=18), 16)
    report = load_backbone_weights(dst, path, strict=True)
    assert sorted(report.unexpected) == ["fc.bias", "fc.weight"]
    assert report.missing == []
    assert len(report.loaded) == len(src.state_dict())
    for name, value in src.state_dict().items():
        torch.testing.assert_close(dst.backbone.state_dict()[name], value)
    assert "unexpected 2" in report.summary()


def test_load_reports_missing_and_rejects_shape_mismatch(tmp_path) -> None:
    src = ResNet(BackboneConfig(depth=18)).state_dict()
    partial = {k: v for k, v in src.items() if not k.startswith("layer4")}
    path = tmp_path / "partial.pth"
    torch.save(partial, path)
    model = ResNet(BackboneConfig(depth=18))
    report = load_backbone_weights(model, path)
    assert report.missing and all(n.startswith("layer4") for n in report.missing)
    with pytest.raises(ValueError, match="lacks"):
        load_backbone_weights(model, path, strict=True)

    wrong = tmp_path / "r50.pth"
    torch.save(ResNet(BackboneConfig(depth=50)).state_dict(), wrong)
    with pytest.raises(ValueError, match=r"layer1\.0\.conv1\.weight"):
        load_backbone_weights(model, wrong)
    with pytest.raises(FileNotFoundError, match=r"nope\.pth"):
        load_backbone_weights(model, tmp_path / "nope.pth")
    bad = tmp_path / "bad.pth"
    torch.save([1, 2, 3], bad)
    with pytest.raises(ValueError, match=r"bad\.pth"):
        load_backbone_weights(model, bad)


def test_frozen_bn_keeps_statistics_and_gets_no_grad() -> None:
    model = ResNet(BackboneConfig(depth=18, frozen_bn=True)).train()
    before = model.bn1.running_mean.clone()
    out = model(torch.rand(2, 3, 32, 32))
    assert not model.bn1.training and not model.layer3[0].bn2.training
    assert model.conv1.training  # only the norms are held in eval
    torch.testing.assert_close(model.bn1.running_mean, before)
    sum(o.sum() for o in out).backward()
    assert model.bn1.weight.grad is None and model.layer2[0].downsample[1].bias.grad is None
    assert model.conv1.weight.grad is not None

    free = ResNet(BackboneConfig(depth=18)).train()
    free(torch.rand(2, 3, 32, 32))
    assert not torch.allclose(free.bn1.running_mean, before)


def test_frozen_stages() -> None:
    model = ResNet(BackboneConfig(depth=18, frozen_stages=1))
    assert not model.conv1.weight.requires_grad and not model.layer1[0].conv1.weight.requires_grad
    assert model.layer2[0].conv1.weight.requires_grad
    model.train()
    assert not model.layer1.training and model.layer2.training


def test_checkpointing_gives_same_gradients() -> None:
    torch.manual_seed(0)
    x = torch.rand(2, 3, 32, 32)
    plain = ImageEncoder(BackboneConfig(depth=18, frozen_bn=True), 8)
    ckpt = ImageEncoder(BackboneConfig(depth=18, frozen_bn=True, grad_checkpoint=True), 8)
    ckpt.load_state_dict(plain.state_dict())
    grads = []
    for model in (plain, ckpt):
        model.train()
        sum(f.square().mean() for f in model(x[:, None]).levels).backward()
        grads.append(model.backbone.layer2[0].conv1.weight.grad.clone())
    torch.testing.assert_close(grads[0], grads[1])


def test_fpn_top_down_known_values() -> None:
    """With identity laterals and output convs, level 0 = its input + the nearest-upsampled coarser levels."""
    fpn = FPN([1, 1], 1)
    with torch.no_grad():
        for conv in fpn.lateral_convs:
            conv.weight.fill_(1.0)
            conv.bias.zero_()
        for conv in fpn.fpn_convs:
            conv.weight.zero_()
            conv.weight[0, 0, 1, 1] = 1.0
            conv.bias.zero_()
    fine = torch.zeros(1, 1, 2, 2)
    coarse = torch.tensor([[[[3.0]]]])
    out = fpn([fine, coarse])
    torch.testing.assert_close(out[0], torch.full((1, 1, 2, 2), 3.0))
    torch.testing.assert_close(out[1], coarse)


def test_bad_config_and_input() -> None:
    with pytest.raises(ValueError, match="depth"):
        BackboneConfig(depth=101)
    assert set(RESNET_DEPTHS) == set(TORCHVISION_TRUNK_PARAMS)  # every depth the config accepts is built above
    with pytest.raises(ValueError, match="out_stages"):
        BackboneConfig(out_stages=(3, 2))
    with pytest.raises(ValueError, match=r"\(B, V, 3, H, W\)"):
        ImageEncoder(BackboneConfig(depth=18), 8)(torch.rand(1, 3, 32, 32))
