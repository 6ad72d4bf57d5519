"""torchvision ImageNet backbones (VGG-16, ResNet-18, MobileNetV3-Small) in plain torch.

torchvision cannot be installed next to every torch build (its compiled ops must match
torch exactly), yet its ImageNet classifiers are the standard encoders for the visual
memory. This module re-implements the three architectures with module and parameter
names identical to torchvision's, so an official torchvision state dict (e.g.
``vgg16-397923af.pth``, ``resnet18-f37072fd.pth``, ``mobilenet_v3_small-047dcff4.pth``)
loads with ``strict=True`` into the full classifier. Nothing is downloaded: pretrained
weights come only from a local file; without one the models use torchvision's own
random initialisation (deterministic under ``torch.manual_seed``).

``build_backbone(name, weights)`` returns the feature extractor, the classifier cut at

* ``vgg16``: ``features`` up to and including pool5 -- 512 channels, stride 32;
* ``resnet18``: ``conv1`` ... ``layer4`` (no avgpool/fc) -- 512 channels, stride 32;
* ``mobilenet_v3_small``: ``features`` -- 576 channels, stride 32.

The extractor's state dict keys are the torchvision keys of the parts it keeps
(``features.28.weight``, ``layer4.1.bn2.running_var``, ...).

Preprocessing expected by the ImageNet weights: RGB channel order, pixel values scaled to
0..1, then ``(x - PREPROCESS_MEAN) / PREPROCESS_STD`` per channel. Input sides should be
multiples of 32: VGG's max pools floor odd sizes while the padded stride-2 convolutions of
ResNet/MobileNet round them up.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

__all__ = [
    "BACKBONES",
    "FEATURE_CHANNELS",
    "FEATURE_STRIDE",
    "MOBILENET_V3_BN_EPS",
    "MOBILENET_V3_BN_MOMENTUM",
    "NUM_CLASSES",
    "PREPROCESS_CHANNEL_ORDER",
    "PREPROCESS_MEAN",
    "PREPROCESS_STD",
    "BackboneFeatures",
    "BackboneSpec",
    "MobileNetV3",
    "ResNet",
    "VGG",
    "build_backbone",
    "build_model",
    "load_weights",
    "mobilenet_v3_small",
    "mobilenet_v3_small_features",
    "resnet18",
    "resnet18_features",
    "vgg16",
    "vgg16_features",
]

# --- preprocessing the ImageNet weights expect -----------------------------------
#: Channel order of the input tensor.
PREPROCESS_CHANNEL_ORDER = "RGB"
#: Per-channel mean, for pixels already scaled to 0..1.
PREPROCESS_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
#: Per-channel standard deviation, for pixels already scaled to 0..1.
PREPROCESS_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)

# --- architecture constants ------------------------------------------------------
NUM_CLASSES = 1000
#: Channels of each backbone's feature map.
FEATURE_CHANNELS: dict[str, int] = {"vgg16": 512, "resnet18": 512, "mobilenet_v3_small": 576}
#: Input pixels per feature cell, the same for all three backbones.
FEATURE_STRIDE = 32
#: MobileNetV3 batch norm (TF-style): eps 1e-3 and momentum 0.01.
MOBILENET_V3_BN_EPS = 1e-3
MOBILENET_V3_BN_MOMENTUM = 0.01


# =================================================================================
# VGG-16
# =================================================================================
# Configuration "D" of Simonyan & Zisserman: conv widths, "M" = 2x2 max pool.
_VGG16_CFG: tuple[int | str, ...] = (
    64,
    64,
    "M",
    128,
    128,
    "M",
    256,
    256,
    256,
    "M",
    512,
    512,
    512,
    "M",
    512,
    512,
    512,
    "M",
)


def _vgg_features(cfg: Iterable[int | str]) -> nn.Sequential:
    """3x3 convolutions (padding 1) each followed by ReLU, with 2x2 max pools ("M")."""
    layers: list[nn.Module] = []
    channels = 3
    for item in cfg:
        if item == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            width = int(item)
            layers.append(nn.Conv2d(channels, width, kernel_size=3, padding=1))
            layers.append(nn.ReLU(inplace=True))
            channels = width
    return nn.Sequential(*layers)


class VGG(nn.Module):
    """VGG classifier with torchvision's layout: ``features``, ``avgpool`` (7x7), ``classifier``."""

    def __init__(self, features: nn.Sequential, num_classes: int = NUM_CLASSES, dropout: float = 0.5) -> None:
        super().__init__()
        self.features = features
        self.avgpool = nn.AdaptiveAvgPool2d((7, 7))
        self.classifier = nn.Sequential(
            nn.Linear(512 * 7 * 7, 4096),
            nn.ReLU(True),
            nn.Dropout(p=dropout),
            nn.Linear(4096, 4096),
            nn.ReLU(True),
            nn.Dropout(p=dropout),
            nn.Linear(4096, num_classes),
        )
        # torchvision's scheme: He-normal (fan_out) convs, N(0, 0.01) linears, zero biases.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, 0.01)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet logits (B, num_classes)."""
        x = self.avgpool(self.features(x))
        return self.classifier(torch.flatten(x, 1))


def vgg16(num_classes: int = NUM_CLASSES) -> VGG:
    """VGG-16 (no batch norm), randomly initialised like ``torchvision.models.vgg16()``."""
    return VGG(_vgg_features(_VGG16_CFG), num_classes=num_classes)


# =================================================================================
# ResNet-18
# =================================================================================
def _conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 conv-BN layers with an identity (or 1x1 conv-BN ``downsample``) shortcut."""

    def __init__(
        self, in_channels: int, channels: int, stride: int = 1, downsample: nn.Module | None = None
    ) -> None:
        super().__init__()
        self.conv1 = _conv3x3(in_channels, channels, stride)
        self.bn1 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(channels, channels)
        self.bn2 = nn.BatchNorm2d(channels)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + shortcut)


class ResNet(nn.Module):
    """ResNet classifier with torchvision's layout (``conv1`` ... ``layer4``, ``avgpool``, ``fc``)."""

    def __init__(self, layers: tuple[int, int, int, int], num_classes: int = NUM_CLASSES) -> None:
        super().__init__()
        self._in_channels = 64
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(64, layers[0])
        self.layer2 = self._make_layer(128, layers[1], stride=2)
        self.layer3 = self._make_layer(256, layers[2], stride=2)
        self.layer4 = self._make_layer(512, layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(512, num_classes)
        # torchvision's scheme: He-normal (fan_out) convs, unit BN; fc keeps PyTorch's default.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, channels: int, blocks: int, stride: int = 1) -> nn.Sequential:
        """One stage: a (possibly strided) first block, then ``blocks - 1`` identity blocks."""
        downsample = None
        if stride != 1 or self._in_channels != channels:
            downsample = nn.Sequential(
                nn.Conv2d(self._in_channels, channels, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(channels),
            )
        stage = [BasicBlock(self._in_channels, channels, stride, downsample)]
        self._in_channels = channels
        stage += [BasicBlock(channels, channels) for _ in range(1, blocks)]
        return nn.Sequential(*stage)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet logits (B, num_classes)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


def resnet18(num_classes: int = NUM_CLASSES) -> ResNet:
    """ResNet-18, randomly initialised like ``torchvision.models.resnet18()``."""
    return ResNet((2, 2, 2, 2), num_classes=num_classes)


# =================================================================================
# MobileNetV3-Small
# =================================================================================
def _make_divisible(value: float, divisor: int = 8) -> int:
    """Round ``value`` to a multiple of ``divisor`` (>= divisor), never going below 90 % of it."""
    rounded = max(divisor, int(value + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * value:
        rounded += divisor
    return rounded


def _mbv3_bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=MOBILENET_V3_BN_EPS, momentum=MOBILENET_V3_BN_MOMENTUM)


class _ConvBNAct(nn.Sequential):
    """Conv (no bias, "same" padding) -> BN -> optional activation; children named 0, 1, 2."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        groups: int = 1,
        activation: Callable[..., nn.Module] | None = nn.ReLU,
    ) -> None:
        layers: list[nn.Module] = [
            nn.Conv2d(
                in_channels,
                out_channels,
                kernel_size,
                stride,
                padding=(kernel_size - 1) // 2,
                groups=groups,
                bias=False,
            ),
            _mbv3_bn(out_channels),
        ]
        if activation is not None:
            layers.append(activation(inplace=True))
        super().__init__(*layers)
        self.out_channels = out_channels


class SqueezeExcitation(nn.Module):
    """Channel attention: global pool -> 1x1 conv -> ReLU -> 1x1 conv -> hardsigmoid gate."""

    def __init__(self, channels: int, squeeze_channels: int) -> None:
        super().__init__()
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc1 = nn.Conv2d(channels, squeeze_channels, 1)
        self.fc2 = nn.Conv2d(squeeze_channels, channels, 1)
        self.activation = nn.ReLU()
        self.scale_activation = nn.Hardsigmoid()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.activation(self.fc1(self.avgpool(x)))
        return self.scale_activation(self.fc2(scale)) * x


@dataclass(frozen=True)
class _BneckConfig:
    """One inverted-residual block of the MobileNetV3 table (channels before rounding)."""

    in_channels: int
    kernel: int
    expanded_channels: int
    out_channels: int
    use_se: bool
    hardswish: bool
    stride: int


# Table 2 of Howard et al. 2019 (MobileNetV3-Small), as in torchvision (width 1.0).
_MBV3_SMALL_BNECKS: tuple[_BneckConfig, ...] = (
    _BneckConfig(16, 3, 16, 16, True, False, 2),
    _BneckConfig(16, 3, 72, 24, False, False, 2),
    _BneckConfig(24, 3, 88, 24, False, False, 1),
    _BneckConfig(24, 5, 96, 40, True, True, 2),
    _BneckConfig(40, 5, 240, 40, True, True, 1),
    _BneckConfig(40, 5, 240, 40, True, True, 1),
    _BneckConfig(40, 5, 120, 48, True, True, 1),
    _BneckConfig(48, 5, 144, 48, True, True, 1),
    _BneckConfig(48, 5, 288, 96, True, True, 2),
    _BneckConfig(96, 5, 576, 96, True, True, 1),
    _BneckConfig(96, 5, 576, 96, True, True, 1),
)
_MBV3_SMALL_LAST_CHANNEL = 1024


class InvertedResidual(nn.Module):
    """[1x1 expand] -> depthwise kxk -> [squeeze-excitation] -> 1x1 project (+ identity)."""

    def __init__(self, cfg: _BneckConfig) -> None:
        super().__init__()
        cin = _make_divisible(cfg.in_channels)
        mid = _make_divisible(cfg.expanded_channels)
        cout = _make_divisible(cfg.out_channels)
        act = nn.Hardswish if cfg.hardswish else nn.ReLU
        self.use_res_connect = cfg.stride == 1 and cin == cout
        layers: list[nn.Module] = []
        if mid != cin:
            layers.append(_ConvBNAct(cin, mid, kernel_size=1, activation=act))
        layers.append(
            _ConvBNAct(mid, mid, kernel_size=cfg.kernel, stride=cfg.stride, groups=mid, activation=act)
        )
        if cfg.use_se:
            layers.append(SqueezeExcitation(mid, _make_divisible(mid // 4)))
        layers.append(_ConvBNAct(mid, cout, kernel_size=1, activation=None))
        self.block = nn.Sequential(*layers)
        self.out_channels = cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return y + x if self.use_res_connect else y


class MobileNetV3(nn.Module):
    """MobileNetV3 classifier with torchvision's layout: ``features``, ``avgpool``, ``classifier``."""

    def __init__(
        self,
        bnecks: tuple[_BneckConfig, ...],
        last_channel: int,
        num_classes: int = NUM_CLASSES,
        dropout: float = 0.2,
    ) -> None:
        super().__init__()
        stem = _make_divisible(bnecks[0].in_channels)
        layers: list[nn.Module] = [_ConvBNAct(3, stem, kernel_size=3, stride=2, activation=nn.Hardswish)]
        layers += [InvertedResidual(cfg) for cfg in bnecks]
        last_in = _make_divisible(bnecks[-1].out_channels)
        last_out = 6 * last_in
        layers.append(_ConvBNAct(last_in, last_out, kernel_size=1, activation=nn.Hardswish))
        self.features = nn.Sequential(*layers)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.classifier = nn.Sequential(
            nn.Linear(last_out, last_channel),
            nn.Hardswish(inplace=True),
            nn.Dropout(p=dropout, inplace=True),
            nn.Linear(last_channel, num_classes),
        )
        # torchvision's scheme: He-normal (fan_out) convs, N(0, 0.01) linears, zero biases.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, 0.01)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet logits (B, num_classes)."""
        x = torch.flatten(self.avgpool(self.features(x)), 1)
        return self.classifier(x)


def mobilenet_v3_small(num_classes: int = NUM_CLASSES) -> MobileNetV3:
    """MobileNetV3-Small (width 1.0), randomly initialised like torchvision's."""
    return MobileNetV3(_MBV3_SMALL_BNECKS, _make_divisible(_MBV3_SMALL_LAST_CHANNEL), num_classes=num_classes)


# =================================================================================
# Feature cuts
# =================================================================================
class BackboneFeatures(nn.Module):
    """The convolutional part of a classifier: (B, 3, H, W) -> (B, C, H/32, W/32).

    Holds the kept submodules under their torchvision names (so its state dict keys are
    the classifier's, minus the head) and applies them in order.
    """

    def __init__(self, name: str, parts: Mapping[str, nn.Module], out_channels: int, stride: int) -> None:
        super().__init__()
        for key, module in parts.items():
            self.add_module(key, module)
        self.name = name
        self.out_channels = out_channels
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for module in self.children():
            x = module(x)
        return x


def vgg16_features(model: VGG) -> BackboneFeatures:
    """VGG-16 cut after pool5 (``features.30``): 512 channels, stride 32."""
    return BackboneFeatures("vgg16", {"features": model.features}, FEATURE_CHANNELS["vgg16"], FEATURE_STRIDE)


def resnet18_features(model: ResNet) -> BackboneFeatures:
    """ResNet-18 cut after ``layer4`` (no avgpool/fc): 512 channels, stride 32."""
    keep = ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4")
    parts = OrderedDict((key, getattr(model, key)) for key in keep)
    return BackboneFeatures("resnet18", parts, FEATURE_CHANNELS["resnet18"], FEATURE_STRIDE)


def mobilenet_v3_small_features(model: MobileNetV3) -> BackboneFeatures:
    """MobileNetV3-Small ``features`` (up to the 576-channel 1x1 conv): stride 32."""
    return BackboneFeatures(
        "mobilenet_v3_small",
        {"features": model.features},
        FEATURE_CHANNELS["mobilenet_v3_small"],
        FEATURE_STRIDE,
    )


@dataclass(frozen=True)
class BackboneSpec:
    """How to build one backbone: full classifier, its feature cut, and the official weights file."""

    build: Callable[[], nn.Module]
    cut: Callable[[nn.Module], BackboneFeatures]
    channels: int
    stride: int
    torchvision_file: str


#: The supported backbones by torchvision name.
BACKBONES: dict[str, BackboneSpec] = {
    "vgg16": BackboneSpec(vgg16, vgg16_features, 512, FEATURE_STRIDE, "vgg16-397923af.pth"),
    "resnet18": BackboneSpec(resnet18, resnet18_features, 512, FEATURE_STRIDE, "resnet18-f37072fd.pth"),
    "mobilenet_v3_small": BackboneSpec(
        mobilenet_v3_small,
        mobilenet_v3_small_features,
        576,
        FEATURE_STRIDE,
        "mobilenet_v3_small-047dcff4.pth",
    ),
}


# =================================================================================
# Loading
# =================================================================================
_MAX_NAMED_KEYS = 3


def _few(keys: list[str]) -> str:
    """At most ``_MAX_NAMED_KEYS`` names, then a count of the rest."""
    shown = ", ".join(keys[:_MAX_NAMED_KEYS])
    rest = len(keys) - _MAX_NAMED_KEYS
    return f"{shown} (+{rest} more)" if rest > 0 else shown


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Tensors of a weights file: a plain state dict or one under 'state_dict' / 'model'."""
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, pickle with non-tensor objects, ...
        detail = (str(err).strip().splitlines() or [""])[0][:200]
        raise ValueError(f"cannot read weights file {path}: {type(err).__name__}: {detail}") from None
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"weights file {path} holds no state dict of tensors (got {type(obj).__name__})")
    return dict(obj)


def load_weights(model: nn.Module, weights: str | Path, name: str = "model") -> nn.Module:
    """Load a local torchvision state dict into ``model`` with ``strict=True``.

    Any mismatch is reported as a one-line ``ValueError`` naming the file and a few of the
    missing / unexpected / wrongly shaped keys, instead of torch's multi-line error.
    """
    path = Path(weights)
    state = _read_state_dict(path)
    expected = model.state_dict()
    # BatchNorm fills in a missing num_batches_tracked itself (old torchvision files lack it).
    missing = [k for k in expected if k not in state and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in state if k not in expected]
    wrong_shape = [
        f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    ]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys: {_few(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys: {_few(unexpected)}")
    if wrong_shape:
        problems.append(f"{len(wrong_shape)} shape mismatches (file vs model): {_few(wrong_shape)}")
    if problems:
        raise ValueError(f"weights file {path} does not match {name}: " + "; ".join(problems))
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:  # anything the checks above did not foresee
        detail = " ".join(str(err).split())[:300]
        raise ValueError(f"weights file {path} does not match {name}: {detail}") from None
    return model


def _spec(name: str) -> BackboneSpec:
    try:
        return BACKBONES[name]
    except KeyError:
        raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(BACKBONES)}") from None


def build_model(name: str, weights: str | Path | None = None) -> nn.Module:
    """Full torchvision-named classifier ``name``; local ``weights`` loaded strictly if given."""
    model = _spec(name).build()
    if weights is not None:
        load_weights(model, weights, f"torchvision {name}")
    return model


def build_backbone(name: str, weights: str | Path | None = None) -> BackboneFeatures:
    """Feature extractor of backbone ``name``, (B, 3, H, W) -> (B, C, H/32, W/32), in eval mode.

    ``weights`` is a local torchvision ImageNet state dict (e.g. ``resnet18-f37072fd.pth``)
    loaded with ``strict=True`` into the full classifier before cutting it; ``None`` keeps
    torchvision's random initialisation (seed it with ``torch.manual_seed``). Eval mode
    freezes batch-norm statistics; call ``.train()`` to fine-tune.
    """
    spec = _spec(name)
    return spec.cut(build_model(name, weights)).eval()
