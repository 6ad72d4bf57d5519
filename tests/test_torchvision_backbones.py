"""Tests for the torchvision-compatible backbones (VGG-16, ResNet-18, MobileNetV3-Small).

The architectures were checked once against the real torchvision 0.28 (identical state-dict
keys in order, identical leaf modules, bit-identical random init for the same seed and
identical features/logits for the same weights); these tests pin what that check found.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from vismem.models.torchvision_backbones import (
    BACKBONES,
    FEATURE_CHANNELS,
    FEATURE_STRIDE,
    PREPROCESS_CHANNEL_ORDER,
    PREPROCESS_MEAN,
    PREPROCESS_STD,
    BackboneFeatures,
    build_backbone,
    build_model,
    resnet18,
)

NAMES = ("vgg16", "resnet18", "mobilenet_v3_small")

#: Parameter counts of torchvision's classifiers (1000 classes).
TORCHVISION_PARAMS = {"vgg16": 138_357_544, "resnet18": 11_689_512, "mobilenet_v3_small": 2_542_856}

#: A few key names of torchvision's state dicts (checked against torchvision 0.28).
TORCHVISION_KEYS = {
    "vgg16": ["features.0.weight", "features.28.weight", "features.28.bias", "classifier.6.bias"],
    "resnet18": [
        "conv1.weight",
        "bn1.num_batches_tracked",
        "layer2.0.downsample.0.weight",
        "layer4.1.bn2.running_var",
        "fc.weight",
    ],
    "mobilenet_v3_small": [
        "features.0.0.weight",
        "features.1.block.1.fc1.weight",
        "features.4.block.2.fc2.bias",
        "features.12.0.weight",
        "features.12.1.running_mean",
        "classifier.3.weight",
    ],
}

#: Side of the square test input: VGG-16 is the slow one on a CPU.
INPUT_SIDE = {"vgg16": 64, "resnet18": 256, "mobilenet_v3_small": 256}


@pytest.fixture(scope="module")
def models() -> dict[str, nn.Module]:
    """One full classifier per backbone, seeded, in eval mode."""
    out = {}
    for name in NAMES:
        torch.manual_seed(0)
        out[name] = build_model(name).eval()
    return out


def _features(model: nn.Module, name: str, x: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return BACKBONES[name].cut(model).eval()(x)


def _input(side: int, width: int | None = None) -> torch.Tensor:
    generator = torch.Generator().manual_seed(1)
    return torch.randn(1, 3, side, width or side, generator=generator)


def test_preprocessing_constants() -> None:
    assert PREPROCESS_CHANNEL_ORDER == "RGB"
    assert PREPROCESS_MEAN == (0.485, 0.456, 0.406)
    assert PREPROCESS_STD == (0.229, 0.224, 0.225)
    assert FEATURE_CHANNELS == {"vgg16": 512, "resnet18": 512, "mobilenet_v3_small": 576}
    assert FEATURE_STRIDE == 32


@pytest.mark.parametrize("name", NAMES)
def test_feature_shape_channels_stride(models: dict[str, nn.Module], name: str) -> None:
    side = INPUT_SIDE[name]
    cut = BACKBONES[name].cut(models[name])
    assert isinstance(cut, BackboneFeatures)
    assert cut.out_channels == BACKBONES[name].channels == FEATURE_CHANNELS[name]
    assert cut.stride == BACKBONES[name].stride == FEATURE_STRIDE
    y = _features(models[name], name, _input(side))
    assert y.shape == (1, FEATURE_CHANNELS[name], side // 32, side // 32)
    assert torch.isfinite(y).all()
    # Non-square input: the stride holds per axis.
    y = _features(models[name], name, _input(64, 96))
    assert y.shape == (1, FEATURE_CHANNELS[name], 2, 3)


@pytest.mark.parametrize("name", NAMES)
def test_parameter_count_matches_torchvision(models: dict[str, nn.Module], name: str) -> None:
    assert sum(p.numel() for p in models[name].parameters()) == TORCHVISION_PARAMS[name]


@pytest.mark.parametrize("name", NAMES)
def test_torchvision_key_names(models: dict[str, nn.Module], name: str) -> None:
    keys = models[name].state_dict().keys()
    for key in TORCHVISION_KEYS[name]:
        assert key in keys
    # The extractor keeps the torchvision names of the parts it keeps and drops the head.
    cut_keys = set(BACKBONES[name].cut(models[name]).state_dict())
    assert cut_keys < set(keys)
    head = {"vgg16": "classifier.", "resnet18": "fc.", "mobilenet_v3_small": "classifier."}[name]
    assert not any(k.startswith(head) for k in cut_keys)


@pytest.mark.parametrize("name", ["resnet18", "mobilenet_v3_small"])
def test_random_init_is_seeded(models: dict[str, nn.Module], name: str) -> None:
    torch.manual_seed(0)
    again = build_model(name).state_dict()
    for key, value in models[name].state_dict().items():
        assert torch.equal(value, again[key]), key
    torch.manual_seed(1)
    other = build_model(name).state_dict()
    conv = TORCHVISION_KEYS[name][0]
    assert not torch.equal(other[conv], again[conv])
    # torchvision's init: zero-mean He-normal convolutions (fan_out), unit batch norm.
    weight = again[conv]
    fan_out = weight.shape[0] * weight[0, 0].numel()
    assert abs(weight.std().item() - (2.0 / fan_out) ** 0.5) < 0.1 * (2.0 / fan_out) ** 0.5


@pytest.mark.parametrize(
    ("name", "wrap"), [("vgg16", None), ("resnet18", "state_dict"), ("mobilenet_v3_small", "model")]
)
def test_state_dict_round_trips_through_file(
    models: dict[str, nn.Module], name: str, wrap: str | None, tmp_path: Path
) -> None:
    state = models[name].state_dict()
    path = tmp_path / f"{name}.pth"
    torch.save(state if wrap is None else {wrap: state, "epoch": torch.tensor(3)}, path)
    torch.manual_seed(123)  # a different random init, overwritten by the strict load
    backbone = build_backbone(name, weights=path)
    assert not backbone.training
    x = _input(INPUT_SIDE[name])
    with torch.no_grad():
        assert torch.equal(backbone(x), _features(models[name], name, x))
    loaded = backbone.state_dict()
    for key, value in loaded.items():
        assert torch.equal(value, state[key]), key


def test_file_without_num_batches_tracked_loads(models: dict[str, nn.Module], tmp_path: Path) -> None:
    """Old torchvision checkpoints lack the BN counters; PyTorch fills them in."""
    state = {
        k: v for k, v in models["resnet18"].state_dict().items() if not k.endswith("num_batches_tracked")
    }
    path = tmp_path / "resnet18-old.pth"
    torch.save(state, path)
    backbone = build_backbone("resnet18", path)
    assert torch.equal(backbone.state_dict()["layer4.1.bn2.running_var"], state["layer4.1.bn2.running_var"])


def _one_line_value_error(name: str, path: Path) -> str:
    with pytest.raises(ValueError) as info:
        build_backbone(name, weights=path)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message
    return message


def test_wrong_architecture_file(models: dict[str, nn.Module], tmp_path: Path) -> None:
    path = tmp_path / "resnet18-weights.pth"
    torch.save(models["resnet18"].state_dict(), path)
    message = _one_line_value_error("vgg16", path)
    assert "missing keys" in message and "features.0.weight" in message
    assert "unexpected keys" in message and "conv1.weight" in message
    assert "more)" in message  # only a few keys are named
    assert len(message) < 600


def test_wrong_shapes_file(tmp_path: Path) -> None:
    torch.manual_seed(0)
    path = tmp_path / "resnet18-10classes.pth"
    torch.save(resnet18(num_classes=10).state_dict(), path)
    message = _one_line_value_error("resnet18", path)
    assert "shape" in message and "fc.weight" in message and "(10, 512)" in message


def test_truncated_file(models: dict[str, nn.Module], tmp_path: Path) -> None:
    full = tmp_path / "full.pth"
    torch.save(models["mobilenet_v3_small"].state_dict(), full)
    path = tmp_path / "truncated.pth"
    path.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    message = _one_line_value_error("mobilenet_v3_small", path)
    assert "cannot read" in message


def test_not_a_state_dict(tmp_path: Path) -> None:
    path = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], path)
    assert "no state dict" in _one_line_value_error("resnet18", path)


def test_missing_file_and_unknown_name(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="weights file not found"):
        build_backbone("resnet18", tmp_path / "nope.pth")
    with pytest.raises(ValueError, match="unknown backbone"):
        build_backbone("resnet50", None)
