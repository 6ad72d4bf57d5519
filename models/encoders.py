"""The encoder registry: frozen backbones by name, each cut at a stated layer.

Every entry says where the network is cut, the feature map it gives (channels, stride), the
preprocessing its weights expect, and where pretrained weights come from. ``vismem export``
and training look encoders up here and nowhere else.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from vismem.models import efficientnet_lite, torchvision_backbones


@dataclass(frozen=True)
class EncoderInfo:
    """What an encoder is: its cut layer, feature map and expected preprocessing."""

    name: str
    layer: str
    channels: int
    stride: int
    channel_order: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    pretrained: str

    def feature_shape(self, width: int, height: int) -> tuple[int, int, int]:
        """(C, h, w) for an input of ``width`` x ``height``; both must be multiples of the stride."""
        for label, value in (("width", width), ("height", height)):
            if value < self.stride or value % self.stride:
                raise ValueError(
                    f"input {label} {value} is not a positive multiple of the "
                    f"{self.name} stride {self.stride}"
                )
        return self.channels, height // self.stride, width // self.stride


_IMAGENET = dict(
    channel_order=torchvision_backbones.PREPROCESS_CHANNEL_ORDER,
    mean=torchvision_backbones.PREPROCESS_MEAN,
    std=torchvision_backbones.PREPROCESS_STD,
    pretrained="random initialisation unless a local torchvision ImageNet state dict is given",
)

ENCODERS: dict[str, EncoderInfo] = {
    "efficientnet_lite0": EncoderInfo(
        name="efficientnet_lite0",
        layer="output of the last MBConv block (before the 1x1 head conv)",
        channels=efficientnet_lite.FEATURE_LAYERS["blocks"],
        stride=efficientnet_lite.FEATURE_STRIDE,
        channel_order=efficientnet_lite.PREPROCESS_CHANNEL_ORDER,
        mean=efficientnet_lite.PREPROCESS_MEAN,
        std=efficientnet_lite.PREPROCESS_STD,
        pretrained=f"ImageNet weights from the PyPI package {efficientnet_lite.WEIGHTS_PACKAGE}",
    ),
    "vgg16": EncoderInfo(
        name="vgg16", layer="features up to pool5 (as in the paper)", channels=512, stride=32, **_IMAGENET
    ),
    "resnet18": EncoderInfo(
        name="resnet18", layer="layer4 (no avgpool/fc)", channels=512, stride=32, **_IMAGENET
    ),
    "mobilenet_v3_small": EncoderInfo(
        name="mobilenet_v3_small",
        layer="features (up to the 576-channel 1x1 conv)",
        channels=576,
        stride=32,
        **_IMAGENET,
    ),
}
DEFAULT_ENCODER = "efficientnet_lite0"


class EfficientNetLite0Blocks(nn.Module):
    """EfficientNet-Lite0 cut after its last MBConv block: (B, 3, H, W) -> (B, 320, H/32, W/32)."""

    def __init__(self, model: efficientnet_lite.EfficientNetLite0) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.model.forward_features(image, layer="blocks")


def encoder_info(name: str) -> EncoderInfo:
    """Registry entry for ``name``; unknown names get one line listing the known ones."""
    try:
        return ENCODERS[name]
    except KeyError:
        raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(sorted(ENCODERS))}") from None


def build_encoder(name: str = DEFAULT_ENCODER, weights: str | Path | None = None) -> nn.Module:
    """The frozen feature extractor ``name`` in eval mode.

    ``weights``: a local state dict of the full classifier (torchvision naming, or the
    EfficientNet-Lite0 naming for that backbone), loaded strictly. Without it,
    EfficientNet-Lite0 takes its packaged ImageNet weights and the others stay at random
    initialisation (seed with ``torch.manual_seed``).
    """
    encoder_info(name)
    if name == "efficientnet_lite0":
        if weights is None:
            model = efficientnet_lite.load_pretrained_efficientnet_lite0()
        else:
            model = torchvision_backbones.load_weights(efficientnet_lite.EfficientNetLite0(), weights, name)
        encoder: nn.Module = EfficientNetLite0Blocks(model)
    else:
        encoder = torchvision_backbones.build_backbone(name, weights)
    for parameter in encoder.parameters():
        parameter.requires_grad_(False)
    return encoder.eval()
