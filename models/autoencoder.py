"""The long-term reconstruction model (paper section V-A, fig. 2a) and its checkpoint format.

``Autoencoder`` = a registered encoder (``vismem.models.encoders``) + a ``Decoder`` of five
upsampling blocks, trained with the MSE between the decoder's output and the encoder's
preprocessed input. The encoder is frozen by default (decoder-only training on a pretrained
backbone: its ImageNet features stay exactly what the memory and the exported encoder see);
``train_encoder=True`` trains it too.

A training checkpoint is two files written side by side by ``vismem train``:

- ``NAME.pt``: ``torch.save`` of a dict of tensors and plain values only (so
  ``torch.load(path, weights_only=True)`` reads it): ``format``, ``format_version``,
  ``model`` (the autoencoder's state dict: ``encoder.*`` and ``decoder.*``), ``optimizer``,
  ``epoch`` (completed epochs), ``step``, ``best_val_loss`` and ``config`` (the JSON below, as a
  string, so the ``.pt`` alone is enough);
- ``NAME.json``: the model and training configuration, the epoch/step and losses.

``is_training_checkpoint`` tells such a file from a plain backbone state dict and
``load_autoencoder`` rebuilds the model from it, e.g. for ``vismem export --checkpoint``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vismem.core.files import write_atomic
from vismem.models.decoder import DEFAULT_WIDTH, Decoder
from vismem.models.encoders import DEFAULT_ENCODER, EncoderInfo, build_encoder, encoder_info

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "Autoencoder",
    "denormalize",
    "is_training_checkpoint",
    "load_autoencoder",
    "normalize",
    "read_checkpoint",
    "write_checkpoint",
]

CHECKPOINT_FORMAT = "vismem-train-checkpoint"
CHECKPOINT_VERSION = 1


def _stats(info: EncoderInfo, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mean = torch.tensor(info.mean, dtype=torch.float32, device=like.device).view(1, 3, 1, 1)
    std = torch.tensor(info.std, dtype=torch.float32, device=like.device).view(1, 3, 1, 1)
    return mean, std


def normalize(images: torch.Tensor, info: EncoderInfo) -> torch.Tensor:
    """uint8 (B, 3, H, W) in the encoder's channel order -> its float32 input: /255, (x - mean) / std."""
    mean, std = _stats(info, images)
    return (images.float() / 255.0 - mean) / std


def denormalize(tensor: torch.Tensor, info: EncoderInfo) -> torch.Tensor:
    """Inverse of ``normalize``: float 0..1 pixels (B, 3, H, W), clipped."""
    mean, std = _stats(info, tensor)
    return (tensor.float() * std + mean).clamp(0.0, 1.0)


class Autoencoder(nn.Module):
    """Encoder + decoder; ``forward(x)`` reconstructs the preprocessed image ``x``."""

    def __init__(
        self,
        encoder_name: str = DEFAULT_ENCODER,
        encoder_weights: str | Path | None = None,
        decoder_width: int = DEFAULT_WIDTH,
        train_encoder: bool = False,
    ) -> None:
        super().__init__()
        self.info = encoder_info(encoder_name)
        self.train_encoder = train_encoder
        self.encoder = build_encoder(encoder_name, encoder_weights)
        self.decoder = Decoder(self.info.channels, self.info.stride, decoder_width)
        if train_encoder:
            self._unfreeze_used_encoder_parameters()
        self.train()

    def _unfreeze_used_encoder_parameters(self) -> None:
        """Trainable encoder: only parameters that reach the feature (a cut classifier keeps its
        unused head, which would leave DDP waiting for gradients that never come)."""
        for parameter in self.encoder.parameters():
            parameter.requires_grad_(True)
        self.encoder.eval()  # probe without touching the batch-norm statistics
        size = 2 * self.info.stride
        self.encoder(torch.zeros(1, 3, size, size)).sum().backward()
        for parameter in self.encoder.parameters():
            parameter.requires_grad_(parameter.grad is not None)
            parameter.grad = None

    def train(self, mode: bool = True) -> Autoencoder:
        super().train(mode)
        if not self.train_encoder:
            self.encoder.eval()  # a frozen encoder keeps its batch-norm statistics
        return self

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        with torch.set_grad_enabled(self.train_encoder and torch.is_grad_enabled()):
            return self.encoder(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encode(x))

    def model_config(self) -> dict[str, Any]:
        return {
            "encoder": self.info.name,
            "decoder_width": self.decoder.width,
            "train_encoder": self.train_encoder,
        }


# ------------------------------------------------------------------------------- checkpoints


def write_checkpoint(path: Path, payload: dict[str, Any], config: dict[str, Any]) -> None:
    """``path`` (.pt) and its ``.json`` beside it, each replaced atomically and flushed to the disk
    (a power cut during a long run leaves the previous checkpoint, never half a file)."""
    text = json.dumps(config, indent=2, sort_keys=True) + "\n"
    record = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **payload, "config": text}
    write_atomic(path, lambda target: torch.save(record, target), what="checkpoint", fsync=True)
    write_atomic(path.with_suffix(".json"), text.encode(), what="checkpoint config", fsync=True)


def _sidecar_config(path: Path) -> dict[str, Any] | None:
    sidecar = path.with_suffix(".json")
    if sidecar == path or not sidecar.is_file():
        return None
    try:
        config = json.loads(sidecar.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return config if isinstance(config, dict) and config.get("format") == CHECKPOINT_FORMAT else None


def is_training_checkpoint(path: str | Path) -> bool:
    """True for a ``vismem train`` checkpoint (its JSON beside it, or its keys in the file)."""
    path = Path(path)
    if _sidecar_config(path) is not None:
        return True
    try:  # memory-mapped: a large backbone state dict is not read just to be told apart
        record = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # not ours to judge here: the backbone loader reports unreadable files
        return False
    return isinstance(record, Mapping) and record.get("format") == CHECKPOINT_FORMAT


def read_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(record, config) of a training checkpoint; ValueError naming the file if it is not one."""
    path = Path(path)
    try:
        record = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:
        detail = (str(error).strip().splitlines() or [""])[0][:200]
        raise ValueError(f"cannot read checkpoint {path}: {type(error).__name__}: {detail}") from None
    if not isinstance(record, Mapping) or record.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a vismem training checkpoint")
    if record.get("format_version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format version {record.get('format_version')!r}, "
            f"this vismem reads {CHECKPOINT_VERSION}"
        )
    config = json.loads(record["config"])
    return dict(record), config


def load_autoencoder(path: str | Path) -> tuple[Autoencoder, dict[str, Any]]:
    """The autoencoder of a training checkpoint (CPU, eval mode) and the checkpoint's config."""
    record, config = read_checkpoint(path)
    model_config = config["model"]
    model = Autoencoder(
        model_config["encoder"], None, model_config["decoder_width"], model_config["train_encoder"]
    )
    try:
        model.load_state_dict(record["model"], strict=True)
    except RuntimeError as error:
        detail = " ".join(str(error).split())[:300]
        raise ValueError(f"checkpoint {path} does not match its own model config: {detail}") from None
    return model.eval(), config
