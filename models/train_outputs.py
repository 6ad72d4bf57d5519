"""What a training run writes beside the weights: the checkpoint's record, the preview, a debug digest.

The checkpoint files themselves (``NAME.pt`` and ``NAME.json``) are written by
``vismem.models.autoencoder.write_checkpoint``; ``checkpoint_metadata`` is the JSON they carry.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch
from torch import nn

from vismem import __version__
from vismem.core.errors import VismemError
from vismem.models.autoencoder import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    Autoencoder,
    denormalize,
    normalize,
)
from vismem.models.distributed import Distributed, backend
from vismem.models.encoders import EncoderInfo
from vismem.models.train_data import Corpus, FrameDataset

if TYPE_CHECKING:  # the config lives with the loop that reads it
    from vismem.models.train import TrainConfig

#: Test-only debug hook: a folder where every rank writes a hash of its final weights.
DEBUG_ENV = "VISMEM_TRAIN_DEBUG_DIR"


def checkpoint_metadata(
    config: TrainConfig,
    model: Autoencoder,
    info: EncoderInfo,
    corpus: Corpus,
    job: Distributed,
    history: list[dict[str, Any]],
    best_val: float,
    skipped: list[str],
) -> dict[str, Any]:
    """The JSON of a checkpoint: model, input, every training setting, the data and the history."""
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()}
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "vismem_version": __version__,
        "model": {**model.model_config(), "encoder_weights": config.encoder_weights},
        "architecture": config.architecture(),
        "input": {
            "width": config.input_width,
            "height": config.input_height,
            "channel_order": info.channel_order,
            "mean": list(info.mean),
            "std": list(info.std),
            "decoder_output": "the encoder's preprocessed input: pixels / 255, then (x - mean) / std",
        },
        "training": {**settings, "world_size": job.world_size, "device": job.device.type},
        "data": {
            "summary": corpus.summary,
            "train_items": len(corpus.train),
            "val_items": len(corpus.val),
            "skipped": skipped,
        },
        "progress": {
            "epoch": history[-1]["epoch"],
            "step": history[-1]["step"],
            "train_loss": history[-1]["train_loss"],
            "val_loss": history[-1]["val_loss"],
            "best_val_loss": best_val,
        },
        "history": history,
    }


@torch.no_grad()
def save_preview(
    model: Autoencoder, datasets: list[FrameDataset], info: EncoderInfo, path: Path, count: int = 8
) -> Path:
    """A PNG: for each dataset, a row of ``count`` of its images (spread evenly over it) above their
    reconstructions."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    rows = []
    for dataset in datasets:
        picks = sorted({int(i) for i in np.linspace(0, len(dataset) - 1, min(count, len(dataset)))})
        samples = [dataset[i][0] for i in picks]
        images = torch.stack([s for s in samples if s is not None])
        reconstruction = denormalize(model(normalize(images.to(device), info)), info).cpu()
        for batch in (images.float() / 255.0, reconstruction):
            rows.append(_tile_row(batch, count))
    model.train(was_training)
    grid = (np.concatenate(rows, axis=0) * 255.0).round().astype(np.uint8)
    if info.channel_order == "RGB":
        grid = grid[:, :, ::-1]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(grid)):
        raise VismemError(f"--preview {path}: cannot write the PNG")
    return path


def _tile_row(batch: torch.Tensor, count: int) -> np.ndarray:
    """(B, 3, H, W) 0..1 pixels -> one row of ``count`` tiles with a white 2 px border (blank tiles
    pad it)."""
    tiles = [
        np.pad(tile.permute(1, 2, 0).numpy(), ((2, 2), (2, 2), (0, 0)), constant_values=1.0) for tile in batch
    ]
    tiles += [np.ones_like(tiles[0])] * (count - len(tiles))
    return np.concatenate(tiles, axis=1)


def state_digest(model: nn.Module) -> str:
    """sha256 over every parameter and buffer (name, dtype, shape, bytes) of ``model``."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(
            tensor.numpy().tobytes() if tensor.dtype != torch.bfloat16 else tensor.float().numpy().tobytes()
        )
    return digest.hexdigest()


def write_debug_record(model: nn.Module, job: Distributed, epoch: int, step: int, checkpoints: int) -> None:
    """With ``DEBUG_ENV`` set: this rank's progress and weight digest as ``rankN.json`` (tests compare
    ranks)."""
    folder = os.environ.get(DEBUG_ENV)
    if not folder:
        return
    record = {
        "rank": job.rank,
        "world_size": job.world_size,
        "epoch": epoch,
        "step": step,
        "checkpoints_written": checkpoints,
        "sha256": state_digest(model),
        "backend": backend(job),
    }
    Path(folder).mkdir(parents=True, exist_ok=True)
    (Path(folder) / f"rank{job.rank}.json").write_text(json.dumps(record))
