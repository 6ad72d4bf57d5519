"""The decoder of the long-term autoencoder: feature map -> image (paper section V-A).

The paper concatenates 5 deconvolutional blocks after the encoder (as in FCN). Every
registered encoder has stride 32, so five x2 upsamplings bring its (C, H/32, W/32) feature map
back to the (3, H, W) input resolution. Each block is

    ConvTranspose2d(k=4, s=2, p=1)  (exactly doubles h and w)
    -> BatchNorm -> ReLU -> Conv2d 3x3 -> BatchNorm -> ReLU

and a final 3x3 convolution maps to 3 channels, without an activation: the decoder predicts
the encoder's *preprocessed* input (pixels / 255, then (x - mean) / std, in the encoder's
channel order), so the reconstruction loss is taken where the encoder reads its input, and
``denormalize`` turns a prediction back into 0..1 pixels.

Channel widths halve block by block down to ``width`` (default 16: 256-128-64-32-16). The
decoder is fully convolutional, so one trained on 160 px images runs on 256 px features too.
Under DDP the trainer converts its BatchNorm layers to SyncBatchNorm (CUDA); ``export``
traces it in eval mode.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["DEFAULT_WIDTH", "Decoder", "decoder_widths"]

#: Channels of the last (full-resolution) block; earlier blocks double it.
DEFAULT_WIDTH = 16


def decoder_widths(stride: int, width: int = DEFAULT_WIDTH) -> list[int]:
    """Output channels of each upsampling block for an encoder of ``stride`` (a power of two)."""
    if stride < 2 or stride & (stride - 1):
        raise ValueError(f"the decoder needs an encoder stride that is a power of two >= 2, got {stride}")
    if width < 1:
        raise ValueError(f"decoder width must be >= 1, got {width}")
    blocks = int(math.log2(stride))
    return [width * 2 ** (blocks - 1 - i) for i in range(blocks)]


class UpBlock(nn.Sequential):
    """x2 deconvolution, then a 3x3 refinement; BatchNorm + ReLU after each."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(
            nn.ConvTranspose2d(in_channels, out_channels, kernel_size=4, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, kernel_size=3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class Decoder(nn.Module):
    """(B, channels, h, w) feature -> (B, 3, h * stride, w * stride) preprocessed image."""

    def __init__(self, channels: int, stride: int = 32, width: int = DEFAULT_WIDTH) -> None:
        super().__init__()
        self.channels, self.stride, self.width = channels, stride, width
        widths = decoder_widths(stride, width)
        blocks, previous = [], channels
        for out in widths:
            blocks.append(UpBlock(previous, out))
            previous = out
        self.blocks = nn.Sequential(*blocks)
        self.head = nn.Conv2d(previous, 3, kernel_size=3, padding=1)
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
        nn.init.normal_(self.head.weight, 0.0, 1e-3)  # start near the mean image: a small, stable first loss
        nn.init.zeros_(self.head.bias)

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return self.head(self.blocks(feature))
