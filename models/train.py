"""Long-term learning: train the autoencoder on a large image corpus, on one CPU or many GPUs.

The paper (section V-A) trains its reconstruction model unsupervised on COCO and freezes it;
this module is that training loop. ``vismem train`` (``vismem.tools.train``) is its command line.

Read it top to bottom: the configuration, then ``train()``, the loop, then the steps it is
made of. The data (image folders, videos, COCO's layout) is ``vismem.models.train_data``, the
robot-footage augmentation ``vismem.models.augment``, the torchrun plumbing
``vismem.models.distributed`` and what a run writes beside the weights
``vismem.models.train_outputs``.

Distributed training is PyTorch DDP as ``torchrun`` launches it: the same command runs in one
process, or in N processes per machine on one or several machines (``torchrun --nproc_per_node
N ...``). Each process takes its share of every epoch through a ``DistributedSampler``;
gradients are all-reduced by DDP; only rank 0 logs, validates into the log and writes
checkpoints. Backend: NCCL on CUDA, gloo on CPU. The decoder's BatchNorm layers become
SyncBatchNorm on CUDA (PyTorch's SyncBatchNorm has no CPU kernel; on CPU each process
normalises with its own batch, and rank 0's running statistics are broadcast to all ranks, by
DDP at every step and again at each epoch's end).

Reproducible: the seed fixes the decoder's initialisation, the sample order (per epoch) and
every augmentation (drawn from (seed, epoch, sample index), so the worker count does not matter).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from vismem.core.errors import VismemError
from vismem.core.progress import ProgressBar
from vismem.models.autoencoder import Autoencoder, denormalize, normalize, read_checkpoint, write_checkpoint
from vismem.models.decoder import DEFAULT_WIDTH
from vismem.models.distributed import (
    Distributed,
    all_reduce,
    barrier,
    broadcast_buffers,
    distributed_job,
    union,
)
from vismem.models.encoders import DEFAULT_ENCODER, EncoderInfo, encoder_info
from vismem.models.train_data import MAX_CONSECUTIVE_FAILURES, TrainingData, build_training_data, scan_corpus
from vismem.models.train_outputs import checkpoint_metadata, save_preview, write_debug_record

# =========================================================================== configuration


@dataclass
class TrainConfig:
    """Everything ``vismem train`` can set; its flags and their defaults are built from these fields."""

    # data (vismem.models.train_data)
    data: list[str]  # image folders, video files, COCO roots
    out: Path  # run folder: last.pt, best.pt and their JSON
    # validation data; default: COCO's val split, else a held-out share of the data
    val: list[str] = field(default_factory=list)
    val_fraction: float = 0.05  # share of the data held out when there is no validation data
    val_limit: int | None = None  # validate on at most this many images
    frame_step: int = 10  # every K-th frame of a video
    exclude: list[str] = field(default_factory=list)  # globs of names or paths to leave out
    # model
    encoder: str = DEFAULT_ENCODER
    encoder_weights: str | None = None  # a local state dict; default: packaged or random weights
    train_encoder: bool = False  # default frozen: the memory keeps seeing the pretrained features
    decoder_width: int = DEFAULT_WIDTH
    input_width: int = 256  # 8 x 8 features: power-of-two maps keep the DFTs cheap (docs/design.md 3)
    input_height: int = 256
    # optimisation: AdamW, linear warmup, then cosine decay to lr * min_lr_ratio
    epochs: int = 10
    batch_size: int = 32  # per process
    lr: float = 1e-3
    min_lr_ratio: float = 0.1
    warmup_steps: int | None = None  # default min(500, 5 % of all steps)
    weight_decay: float = 1e-4
    encoder_lr_scale: float = 0.1  # a trained encoder moves slower than the new decoder
    # augmentation (vismem.models.augment)
    crop_scale: float = 0.25
    hflip: float = 0.5
    vflip: float = 0.0  # robot cameras are mostly upright
    blur: float = 0.3
    brightness: float = 0.3
    # machine
    workers: int = 2  # loader processes per process
    threads: int | None = None  # PyTorch's CPU threads; default PyTorch's own
    seed: int = 0
    device: str = "auto"  # auto: CUDA when present
    amp: bool = False  # bfloat16 autocast on CUDA
    # run
    resume: Path | None = None  # a checkpoint to continue from
    stop_after_epochs: int | None = None  # train this many epochs of the schedule now, the rest later
    force: bool = False  # start over in an --out that holds a checkpoint
    preview: Path | None = None  # a PNG of images above their reconstructions, after every epoch
    progress: bool = True  # the progress bar

    def architecture(self) -> dict[str, Any]:
        """The settings a resumed run must share with its checkpoint."""
        return {
            "encoder": self.encoder,
            "decoder_width": self.decoder_width,
            "train_encoder": self.train_encoder,
            "input_width": self.input_width,
            "input_height": self.input_height,
        }


@dataclass
class TrainResult:
    """Where a run ended: its progress, the loss history and the checkpoints."""

    epoch: int  # completed epochs
    step: int  # optimiser steps
    history: list[dict[str, Any]]  # one record per epoch, as in the checkpoint
    best_val_loss: float
    last: Path
    best: Path
    skipped: list[str]  # images that failed to decode


@dataclass
class Progress:
    """The part of a run a checkpoint carries on: how far it got and what it skipped."""

    epoch: int = 0
    step: int = 0
    best_val_loss: float = math.inf
    history: list[dict[str, Any]] = field(default_factory=list)
    skipped: set[str] = field(default_factory=set)

    def add_epoch(self, stats: EpochStats, val_loss: float, val_psnr: float, judge_by_val: bool) -> bool:
        """Record a finished epoch in the history; True if its loss is the best so far."""
        metric = val_loss if judge_by_val else stats.train_loss
        improved = metric < self.best_val_loss
        self.best_val_loss = min(self.best_val_loss, metric)
        self.history.append(
            {
                "epoch": self.epoch,
                "step": self.step,
                "train_loss": stats.train_loss,
                "val_loss": val_loss,
                "val_psnr": val_psnr,
                "seconds": round(stats.seconds, 2),
                "images_per_s": round(stats.images / stats.seconds, 2),
                "lr": stats.lr,
            }
        )
        return improved


@dataclass(frozen=True)
class EpochStats:
    """What one epoch of training measured, over all ranks."""

    seconds: float
    images: int  # images seen by all ranks
    train_loss: float  # mean over those images
    lr: float  # the last step's learning rate


# ================================================================================ the loop


def train(config: TrainConfig, log: Callable[[str], None] = print) -> TrainResult:
    """Train (or resume) the autoencoder as ``config`` says; under torchrun, as one rank of the job."""
    with distributed_job(config.device) as job:
        return _train(config, job, log if job.master else (lambda _: None))


def _train(config: TrainConfig, job: Distributed, log: Callable[[str], None]) -> TrainResult:
    info = _encoder_for(config)
    last_path, best_path = _prepare_run_folder(config, job)
    corpus = scan_corpus(config)
    data = build_training_data(corpus, info, config, job)
    progress = Progress(skipped=set(corpus.skipped))

    # the model (seeded), the saved state when resuming, then the optimiser over what learns
    model = _autoencoder(config)
    record = _resume(config, model, progress, log) if config.resume is not None else None
    sync_bn = _use_sync_batch_norm(model, config, job)
    model.to(job.device)
    optimizer = _optimizer(model, config, record)
    net = _data_parallel(model, job)

    final_epoch = config.epochs
    if config.stop_after_epochs is not None:
        final_epoch = min(config.epochs, progress.epoch + config.stop_after_epochs)
    _log_plan(log, config, info, model, corpus.summary, data, job, sync_bn)
    checkpoints_written, reported = 0, 0
    while progress.epoch < final_epoch:
        stats = _train_epoch(net, optimizer, data, progress, config, info, job)
        val_loss, val_psnr = evaluate(model, data.val_loader, info, job, progress.skipped)
        progress.skipped = union(progress.skipped, job)
        # best.pt: the lowest validation loss (the training loss where there is no validation data)
        improved = progress.add_epoch(stats, val_loss, val_psnr, judge_by_val=bool(data.val_set.items))
        reported = _log_epoch(log, config, progress, stats, improved, reported)
        if job.master:  # one writer; the other ranks wait at the barrier
            meta = checkpoint_metadata(
                config,
                model,
                info,
                corpus,
                job,
                progress.history,
                progress.best_val_loss,
                sorted(progress.skipped),
            )
            _write_checkpoints(model, optimizer, progress, meta, last_path, best_path if improved else None)
            checkpoints_written += 1
            if config.preview is not None:
                save_preview(model, data.preview_sets, info, config.preview)
        barrier(job)

    if job.master and config.preview is not None and checkpoints_written == 0:  # nothing left to train
        save_preview(model, data.preview_sets, info, config.preview)
    write_debug_record(model, job, progress.epoch, progress.step, checkpoints_written)
    return TrainResult(
        progress.epoch,
        progress.step,
        progress.history,
        progress.best_val_loss,
        last_path,
        best_path,
        sorted(progress.skipped),
    )


def _train_epoch(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    data: TrainingData,
    progress: Progress,
    config: TrainConfig,
    info: EncoderInfo,
    job: Distributed,
) -> EpochStats:
    """One epoch of optimiser steps, this rank's share of the training images."""
    data.set_epoch(progress.epoch)
    net.train()
    started, images_seen = time.monotonic(), 0
    loss_sum = torch.zeros(2, dtype=torch.float64, device=job.device)  # (sum of loss x batch size, images)
    steps_per_epoch, total_steps = len(data.train_loader), len(data.train_loader) * config.epochs
    lr = learning_rate(progress.step, total_steps, config)
    autocast = torch.autocast(
        device_type=job.device.type, dtype=torch.bfloat16, enabled=config.amp and job.device.type == "cuda"
    )
    bar = ProgressBar(
        steps_per_epoch, f"epoch {progress.epoch + 1}/{config.epochs}", enabled=job.master and config.progress
    )
    for images, failed in data.train_loader:
        progress.skipped.update(failed)
        if images is None:
            raise VismemError(
                f"{MAX_CONSECUTIVE_FAILURES} images in a row failed to decode (first: {failed[0]})"
            )
        x = normalize(images.to(job.device, non_blocking=True), info)
        lr = learning_rate(progress.step, total_steps, config)
        for group in optimizer.param_groups:
            group["lr"] = lr * group["lr_scale"]
        with autocast:
            reconstruction = net(x)
        # in the encoder's input space: the decoder predicts the preprocessed image, not pixels
        loss = F.mse_loss(reconstruction.float(), x)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        progress.step += 1
        count = torch.tensor(len(x), dtype=torch.float64, device=job.device)
        loss_sum += torch.stack([loss.detach().double() * len(x), count])
        images_seen += len(x) * job.world_size
        if job.master and (bar.count % 10 == 0 or bar.count + 1 == steps_per_epoch):
            bar.update(
                loss=loss.item(), lr=lr, img_s=round(images_seen / max(time.monotonic() - started, 1e-9), 1)
            )
        else:
            bar.update()
    bar.close()
    progress.epoch += 1
    # one model everywhere: rank 0's batch-norm statistics (on CPU there is no SyncBatchNorm)
    broadcast_buffers(net, job)
    seconds = time.monotonic() - started
    all_reduce(loss_sum, job)
    return EpochStats(seconds, images_seen, float(loss_sum[0] / loss_sum[1]), lr)


def learning_rate(step: int, total: int, config: TrainConfig) -> float:
    """Linear warmup, then cosine decay to ``lr * min_lr_ratio`` at the last step."""
    warmup = config.warmup_steps if config.warmup_steps is not None else min(500, max(1, total // 20))
    if step < warmup:
        return config.lr * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    low = config.lr * config.min_lr_ratio
    return low + 0.5 * (1.0 + math.cos(math.pi * progress)) * (config.lr - low)


@torch.no_grad()
def evaluate(
    model: nn.Module, loader: DataLoader, info: EncoderInfo, job: Distributed, failed: set[str] | None = None
) -> tuple[float, float]:
    """(MSE in the encoder's input space, PSNR in dB on 0..1 pixels) over the whole validation split;
    names of images that failed to decode are added to ``failed``."""
    model.eval()
    # (squared error, squared error in 0..1 pixels, values compared)
    sums = torch.zeros(3, dtype=torch.float64, device=job.device)
    for images, names in loader:
        if failed is not None:
            failed.update(names)
        if images is None:
            continue
        x = normalize(images.to(job.device), info)
        reconstruction = model(x).float()
        pixels = (denormalize(reconstruction, info) - images.to(job.device).float() / 255.0).square().sum()
        sums += torch.stack(
            [
                (reconstruction - x).square().sum().double(),
                pixels.double(),
                torch.tensor(x.numel(), dtype=torch.float64, device=job.device),
            ]
        )
    all_reduce(sums, job)
    model.train()
    if sums[2] == 0:
        return math.nan, math.nan
    mse, pixel_mse = float(sums[0] / sums[2]), float(sums[1] / sums[2])
    return mse, 10.0 * math.log10(1.0 / max(pixel_mse, 1e-12))


def _log_epoch(
    log: Callable[[str], None],
    config: TrainConfig,
    progress: Progress,
    stats: EpochStats,
    improved: bool,
    reported: int,
) -> int:
    """The epoch's line, and a line when more images failed to decode than ``reported``; the new count."""
    last = progress.history[-1]
    log(
        f"epoch {progress.epoch}/{config.epochs}: train loss {stats.train_loss:.4f}, "
        f"val loss {last['val_loss']:.4f} (PSNR {last['val_psnr']:.2f} dB){' *best*' if improved else ''}, "
        f"{stats.images / stats.seconds:.1f} img/s, {stats.seconds:.0f}s"
    )
    if len(progress.skipped) > reported:
        example = sorted(progress.skipped)[0]
        log(
            f"skipped {len(progress.skipped)} image(s) that failed to decode (counted, not fatal), "
            f"e.g. {example}"
        )
    return max(reported, len(progress.skipped))


def _write_checkpoints(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    progress: Progress,
    meta: dict[str, Any],
    last: Path,
    best: Path | None,
) -> None:
    """last.pt, and best.pt when given: everything a resumed run needs (``vismem.models.autoencoder``)."""
    payload = {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "epoch": progress.epoch,
        "step": progress.step,
        "best_val_loss": progress.best_val_loss,
        "history": progress.history,
    }
    write_checkpoint(last, payload, meta)
    if best is not None:
        write_checkpoint(best, payload, meta)


# ========================================================================= set-up steps


def _encoder_for(config: TrainConfig) -> EncoderInfo:
    """The encoder's record; the input size checked against its stride."""
    info = encoder_info(config.encoder)
    if config.threads:
        torch.set_num_threads(config.threads)
    try:
        info.feature_shape(config.input_width, config.input_height)
    except ValueError as error:
        raise VismemError(f"--input-size: {error}") from None
    return info


def _prepare_run_folder(config: TrainConfig, job: Distributed) -> tuple[Path, Path]:
    """(last.pt, best.pt) in ``--out``; a checkpoint there is only continued (--resume) or replaced
    (--force)."""
    last_path, best_path = config.out / "last.pt", config.out / "best.pt"
    resume = config.resume
    if resume is not None and not resume.is_file():
        raise VismemError(f"--resume {resume}: no checkpoint there")
    if resume is None and last_path.exists() and not config.force:
        raise VismemError(
            f"--out {config.out}: holds a checkpoint already; pass --resume to continue "
            "or --force to start over"
        )
    if resume is None and config.force and job.master:  # start over: no stale best.pt from an older run
        for stale in (last_path, best_path, last_path.with_suffix(".json"), best_path.with_suffix(".json")):
            stale.unlink(missing_ok=True)
    return last_path, best_path


def _autoencoder(config: TrainConfig) -> Autoencoder:
    """The model, initialised from the seed (every rank builds the same one)."""
    torch.manual_seed(config.seed)
    try:
        return Autoencoder(config.encoder, config.encoder_weights, config.decoder_width, config.train_encoder)
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        raise VismemError(str(error)) from None


def _resume(
    config: TrainConfig, model: Autoencoder, progress: Progress, log: Callable[[str], None]
) -> dict[str, Any]:
    """Load ``--resume``'s weights and progress into ``model`` and ``progress``; its record, for the
    optimiser."""
    resume = config.resume
    try:
        record, saved = read_checkpoint(resume)
    except ValueError as error:
        raise VismemError(f"--resume: {error}") from None
    if saved["architecture"] != config.architecture():
        now = config.architecture()
        differ = {k: (v, now.get(k)) for k, v in saved["architecture"].items() if now.get(k) != v}
        raise VismemError(f"--resume {resume}: trained with other settings (checkpoint, now): {differ}")
    model.load_state_dict(record["model"])
    progress.epoch, progress.step = record["epoch"], record["step"]
    progress.best_val_loss, progress.history = record["best_val_loss"], list(record["history"])
    progress.skipped |= set(saved.get("data", {}).get("skipped", []))
    log(f"resuming from {resume}: epoch {progress.epoch}, step {progress.step}")
    return record


def _use_sync_batch_norm(model: Autoencoder, config: TrainConfig, job: Distributed) -> bool:
    """On CUDA under DDP: batch statistics over the whole job, not one GPU's share of the batch."""
    sync_bn = job.initialised and job.device.type == "cuda"
    if sync_bn:
        model.decoder = nn.SyncBatchNorm.convert_sync_batchnorm(model.decoder)
        if config.train_encoder:
            model.encoder = nn.SyncBatchNorm.convert_sync_batchnorm(model.encoder)
    return sync_bn


def _optimizer(model: Autoencoder, config: TrainConfig, record: dict[str, Any] | None) -> torch.optim.AdamW:
    """AdamW over the decoder (and the trainable encoder at ``encoder_lr_scale``), resumed from ``record``."""
    groups = [{"params": list(model.decoder.parameters()), "lr_scale": 1.0}]
    if config.train_encoder:
        encoder = [p for p in model.encoder.parameters() if p.requires_grad]
        groups.append({"params": encoder, "lr_scale": config.encoder_lr_scale})
    optimizer = torch.optim.AdamW(groups, lr=config.lr, weight_decay=config.weight_decay)
    if record is not None:
        optimizer.load_state_dict(record["optimizer"])
    return optimizer


def _data_parallel(model: Autoencoder, job: Distributed) -> nn.Module:
    """The model as the steps call it: wrapped in DDP (gradients all-reduced) under torchrun."""
    if not job.initialised:
        return model
    return DistributedDataParallel(model, device_ids=[job.local_rank] if job.device.type == "cuda" else None)


def _log_plan(
    log: Callable[[str], None],
    config: TrainConfig,
    info: EncoderInfo,
    model: Autoencoder,
    summary: str,
    data: TrainingData,
    job: Distributed,
    sync_bn: bool,
) -> None:
    """The three lines a run starts with: the data, the model, the schedule."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    log(f"data: {summary}")
    log(
        f"model: {info.name} encoder ({'trained' if config.train_encoder else 'frozen'}) + decoder, "
        f"{trainable / 1e6:.2f}M trainable parameters; input {config.input_width}x{config.input_height}"
    )
    log(
        f"training: {len(data.train_set)} images, {len(data.train_loader)} steps/epoch "
        f"x {config.epochs} epochs, "
        f"batch {config.batch_size} x {job.world_size} process(es) on {job.device.type}"
        + (" with SyncBatchNorm" if sync_bn else "")
    )
