"""Long-term learning: train the autoencoder on a large image corpus, on one CPU or many GPUs.

The paper (section V-A) trains its reconstruction model unsupervised on COCO and freezes it;
this module is that training loop. ``vismem train`` (``vismem.tools.train``) is its command line.

Read it top to bottom: configuration, data (image folders, videos, COCO's layout), the
robot-footage augmentation, then ``train()``, the loop. Distributed training is PyTorch DDP
as ``torchrun`` launches it: the same command runs in one process, or in N processes per
machine on one or several machines (``torchrun --nproc_per_node N ...``). Each process takes
its share of every epoch through a ``DistributedSampler``; gradients are all-reduced by DDP;
only rank 0 logs, validates into the log and writes checkpoints. Backend: NCCL on CUDA, gloo
on CPU. The decoder's BatchNorm layers become SyncBatchNorm on CUDA (PyTorch's SyncBatchNorm
has no CPU kernel; on CPU each process normalises with its own batch, and rank 0's running
statistics are broadcast to all ranks, by DDP at every step and again at each epoch's end).

Reproducible: the seed fixes the decoder's initialisation, the sample order (per epoch) and
every augmentation (drawn from (seed, epoch, sample index), so the worker count does not matter).
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from vismem import __version__
from vismem.core.errors import SourceError, VismemError
from vismem.core.progress import ProgressBar
from vismem.core.sources import IMAGE_EXTENSIONS, VideoFileSource
from vismem.models.autoencoder import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    Autoencoder,
    denormalize,
    normalize,
    read_checkpoint,
    write_checkpoint,
)
from vismem.models.decoder import DEFAULT_WIDTH
from vismem.models.encoders import DEFAULT_ENCODER, EncoderInfo, encoder_info

VIDEO_EXTENSIONS = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv"})
#: COCO-style splits: ROOT/train2017 (or ROOT/images/train2017) and the val folder beside it.
COCO_SPLITS = (("train2017", "val2017"), ("train2014", "val2014"))
#: A failed decode is replaced by the next sample; this many failures in a row is fatal.
MAX_CONSECUTIVE_FAILURES = 64
#: Test-only debug hook: a folder where every rank writes a hash of its final weights.
DEBUG_ENV = "VISMEM_TRAIN_DEBUG_DIR"


# =========================================================================== configuration


@dataclass
class TrainConfig:
    """Everything ``vismem train`` can set (see its ``--help``)."""

    data: list[str]
    out: Path
    val: list[str] = field(default_factory=list)
    val_fraction: float = 0.05
    val_limit: int | None = None
    frame_step: int = 10
    exclude: list[str] = field(default_factory=list)
    encoder: str = DEFAULT_ENCODER
    encoder_weights: str | None = None
    train_encoder: bool = False
    decoder_width: int = DEFAULT_WIDTH
    input_width: int = 256
    input_height: int = 256
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3
    min_lr_ratio: float = 0.1
    warmup_steps: int | None = None
    weight_decay: float = 1e-4
    encoder_lr_scale: float = 0.1
    crop_scale: float = 0.25
    hflip: float = 0.5
    vflip: float = 0.0
    blur: float = 0.3
    brightness: float = 0.3
    workers: int = 2
    threads: int | None = None
    seed: int = 0
    device: str = "auto"
    amp: bool = False
    resume: Path | None = None
    stop_after_epochs: int | None = None
    force: bool = False
    preview: Path | None = None
    progress: bool = True

    def architecture(self) -> dict[str, Any]:
        """The settings a resumed run must share with its checkpoint."""
        return {
            "encoder": self.encoder,
            "decoder_width": self.decoder_width,
            "train_encoder": self.train_encoder,
            "input_width": self.input_width,
            "input_height": self.input_height,
        }


# ==================================================================================== data


@dataclass(frozen=True)
class Item:
    """One training image: a file, or a frame of a video (its JPEG kept in memory)."""

    name: str
    blob: int = -1  # index into the dataset's blobs; -1: read ``name`` from disk


@dataclass
class Corpus:
    """The scanned data: train and validation items, video frames' JPEGs, what was skipped."""

    train: list[Item]
    val: list[Item]
    blobs: list[bytes]
    summary: str
    skipped: list[str] = field(default_factory=list)


def _excluded(path: Path, patterns: list[str]) -> bool:
    return any(fnmatch.fnmatch(path.name, p) or fnmatch.fnmatch(str(path), p) for p in patterns)


def _check_readable(path: Path, flag: str) -> None:
    if not path.exists():
        raise VismemError(f"{flag} {path}: not found")
    if not os.access(path, os.R_OK | (os.X_OK if path.is_dir() else 0)):
        raise VismemError(f"{flag} {path}: not readable (permission denied)")


def _walk(root: Path, patterns: list[str]) -> tuple[list[Path], list[Path], list[str]]:
    """Images and videos under ``root`` (recursive, sorted) and the folders that could not be read."""
    images, videos, unreadable = [], [], []
    for folder, subfolders, files in os.walk(root, onerror=lambda error: unreadable.append(str(error.filename))):
        subfolders.sort()
        for name in sorted(files):
            path = Path(folder) / name
            suffix = path.suffix.lower()
            if _excluded(path, patterns):
                continue
            if suffix in IMAGE_EXTENSIONS:
                images.append(path)
            elif suffix in VIDEO_EXTENSIONS:
                videos.append(path)
    return images, videos, unreadable


def _coco_split(root: Path) -> tuple[Path, Path | None] | None:
    for base in (root, root / "images"):
        for train, val in COCO_SPLITS:
            if (base / train).is_dir():
                return base / train, (base / val) if (base / val).is_dir() else None
    return None


def _video_frames(path: Path, step: int, max_side: int, blobs: list[bytes]) -> list[Item]:
    """Every ``step``-th frame of a video, downscaled to ``max_side`` and kept as JPEG bytes."""
    items = []
    with VideoFileSource(path) as source:
        for frame in source:
            if frame.index % step:
                continue
            image = frame.image
            scale = max_side / max(image.shape[:2])
            if scale < 1:
                image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
            if ok:
                blobs.append(encoded.tobytes())
                items.append(Item(f"{path}@{frame.index}", len(blobs) - 1))
    return items


def _scan(paths: list[str], flag: str, config: TrainConfig, blobs: list[bytes], coco: bool) -> tuple[list[Item], list[Item], list[str], list[str]]:
    """(items, COCO val items, description parts, skipped videos) of the ``flag`` paths."""
    items: list[Item] = []
    coco_val: list[Item] = []
    parts: list[str] = []
    skipped: list[str] = []
    max_side = max(320, 2 * max(config.input_width, config.input_height))
    for text in paths:
        root = Path(text)
        _check_readable(root, flag)
        split = _coco_split(root) if coco and root.is_dir() else None
        if split is not None:
            train_dir, val_dir = split
            found = _walk(train_dir, config.exclude)[0]
            items += [Item(str(p)) for p in found]
            val_found = _walk(val_dir, config.exclude)[0] if val_dir else []
            coco_val += [Item(str(p)) for p in val_found]
            parts.append(f"{len(found)} images in {train_dir}" + (f", {len(val_found)} in {val_dir}" if val_dir else ""))
            if not found:
                raise VismemError(f"{flag} {root}: COCO layout but no images in {train_dir}")
            continue
        if root.is_dir():
            images, videos, unreadable = _walk(root, config.exclude)
            if unreadable and not images and not videos:
                raise VismemError(f"{flag} {root}: cannot list {unreadable[0]} (permission denied?)")
        else:
            suffix = root.suffix.lower()
            if suffix not in IMAGE_EXTENSIONS | VIDEO_EXTENSIONS:
                raise VismemError(f"{flag} {root}: not an image folder, image or video file ({suffix or 'no extension'})")
            images, videos = ([root], []) if suffix in IMAGE_EXTENSIONS else ([], [root])
        frames = 0
        for video in videos:
            try:
                found = _video_frames(video, config.frame_step, max_side, blobs)
            except SourceError as error:
                if not root.is_dir():
                    raise VismemError(f"{flag} {root}: {error}") from None
                skipped.append(str(video))
                continue
            frames += len(found)
            items += found
        items += [Item(str(p)) for p in images]
        if not images and not frames:
            kinds = ", ".join(sorted(IMAGE_EXTENSIONS | VIDEO_EXTENSIONS))
            raise VismemError(f"{flag} {root}: no images or video frames found (looked for {kinds}, recursively)")
        described = f"{len(images)} images"
        if videos:
            described += f" + {frames} frames (1 in {config.frame_step}) of {len(videos)} video(s)"
        parts.append(f"{described} in {root}")
    return items, coco_val, parts, skipped


def scan_corpus(config: TrainConfig) -> Corpus:
    """Find the training and validation images; one-line VismemError for empty or unreadable data."""
    if not config.data:
        raise VismemError("--data: give at least one image folder, video file or COCO root")
    blobs: list[bytes] = []
    items, coco_val, parts, skipped = _scan(config.data, "--data", config, blobs, coco=True)
    if config.val:
        val, _, val_parts, val_skipped = _scan(config.val, "--val", config, blobs, coco=False)
        skipped += val_skipped
        parts.append("validation: " + "; ".join(val_parts))
        train = items
    elif coco_val:
        val, train = coco_val, items
        parts.append(f"validation: the COCO val split ({len(val)} images)")
    elif config.val_fraction > 0:
        if len(items) < 2:
            raise VismemError(f"--data {config.data[0]}: only {len(items)} image; need 2 or more (one is held out for validation)")
        order = np.random.default_rng(config.seed).permutation(len(items))
        held = max(1, int(round(len(items) * config.val_fraction)))
        held = min(held, len(items) - 1)
        val = [items[i] for i in sorted(order[:held])]
        train = [items[i] for i in sorted(order[held:])]
        parts.append(f"validation: {held} held out ({config.val_fraction:.0%})")
    else:
        val, train = [], items
        parts.append("no validation split")
    if config.val_limit is not None and len(val) > config.val_limit:
        keep = np.random.default_rng(config.seed + 1).permutation(len(val))[: config.val_limit]
        val = [val[i] for i in sorted(keep)]
        parts.append(f"validation limited to {len(val)}")
    return Corpus(train, val, blobs, "; ".join(parts), skipped)


def _motion_kernel(length: int, angle: float) -> np.ndarray:
    kernel = np.zeros((length, length), np.float32)
    centre = (length - 1) / 2
    dx, dy = math.cos(angle) * centre, math.sin(angle) * centre
    cv2.line(kernel, (round(centre - dx), round(centre - dy)), (round(centre + dx), round(centre + dy)), 1.0, 1)
    return kernel / max(kernel.sum(), 1.0)


@dataclass(frozen=True)
class Augment:
    """Robot-footage augmentation: random resized crop, flips, motion blur, brightness.

    The crop keeps between ``crop_scale`` and all of the frame's area with an aspect ratio
    within 3:4..4:3 of the frame's own, then is resized to the input size the way the runtime
    resizes a whole frame (so the aspect distortion at deploy time is seen in training).
    """

    crop_scale: float = 0.25
    hflip: float = 0.5
    vflip: float = 0.0
    blur: float = 0.3
    brightness: float = 0.3

    def __call__(self, image: np.ndarray, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        h0, w0 = image.shape[:2]
        for _ in range(10):
            area = h0 * w0 * rng.uniform(self.crop_scale, 1.0)
            ratio = (w0 / h0) * math.exp(rng.uniform(math.log(3 / 4), math.log(4 / 3)))
            cw, ch = int(round(math.sqrt(area * ratio))), int(round(math.sqrt(area / ratio)))
            if 0 < cw <= w0 and 0 < ch <= h0:
                x, y = int(rng.integers(0, w0 - cw + 1)), int(rng.integers(0, h0 - ch + 1))
                image = image[y : y + ch, x : x + cw]
                break
        image = _resize(image, width, height)
        if rng.random() < self.hflip:
            image = image[:, ::-1]
        if rng.random() < self.vflip:
            image = image[::-1]
        if rng.random() < self.blur:
            longest = max(3, int(round(0.06 * max(width, height))))
            length = int(rng.integers(3, longest + 1)) | 1
            image = cv2.filter2D(np.ascontiguousarray(image), -1, _motion_kernel(length, rng.uniform(0, math.pi)))
        if self.brightness > 0:
            gain = math.exp(rng.uniform(-self.brightness, self.brightness))
            image = cv2.convertScaleAbs(np.ascontiguousarray(image), alpha=gain, beta=0.0)
        return image


def _resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """What the runtime does to a frame: the whole image to width x height (INTER_AREA)."""
    if image.shape[1] == width and image.shape[0] == height:
        return image
    shrinking = image.shape[1] >= width and image.shape[0] >= height
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


class FrameDataset(Dataset):
    """Items -> (uint8 tensor (3, H, W) in the encoder's channel order, names that failed to decode).

    An image that fails to decode is replaced by the next one in the list (so every batch is
    full and DDP ranks stay in step) and its name is returned for counting.
    """

    def __init__(self, items: list[Item], blobs: list[bytes], info: EncoderInfo, width: int, height: int,
                 augment: Augment | None = None, seed: int = 0) -> None:
        self.items, self.blobs, self.info = items, blobs, info
        self.width, self.height, self.augment, self.seed = width, height, augment, seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.items)

    def decode(self, index: int) -> np.ndarray | None:
        item = self.items[index]
        try:
            if item.blob >= 0:
                return cv2.imdecode(np.frombuffer(self.blobs[item.blob], np.uint8), cv2.IMREAD_COLOR)
            return cv2.imread(item.name, cv2.IMREAD_COLOR)
        except cv2.error:
            return None

    def __getitem__(self, index: int) -> tuple[torch.Tensor | None, list[str]]:
        failed: list[str] = []
        for attempt in range(min(MAX_CONSECUTIVE_FAILURES, len(self.items))):
            image = self.decode((index + attempt) % len(self.items))
            if image is not None and image.size:
                break
            failed.append(self.items[(index + attempt) % len(self.items)].name)
        else:
            return None, failed
        if self.augment is not None:
            image = self.augment(image, np.random.default_rng([self.seed, self.epoch, index]), self.width, self.height)
        else:
            image = _resize(image, self.width, self.height)
        if self.info.channel_order == "RGB":
            image = image[:, :, ::-1]
        return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))), failed


def collate(samples: list[tuple[torch.Tensor | None, list[str]]]) -> tuple[torch.Tensor | None, list[str]]:
    failed = [name for _, names in samples for name in names]
    if any(image is None for image, _ in samples):
        return None, failed
    return torch.stack([image for image, _ in samples]), failed


def _worker_init(_: int) -> None:
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


# ============================================================================ distributed


@dataclass(frozen=True)
class Distributed:
    """This process's place in the job: rank, world size and device (one process: 0 of 1)."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")
    initialised: bool = False

    @property
    def master(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str = "auto") -> Distributed:
    """Join the torchrun job if there is one (its RANK/WORLD_SIZE/LOCAL_RANK variables)."""
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if use_cuda and not torch.cuda.is_available():
        raise VismemError("--device cuda: no CUDA device is available")
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return Distributed(device=torch.device("cuda" if use_cuda else "cpu"))
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    where = torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(where)
    dist.init_process_group(backend="nccl" if use_cuda else "gloo", device_id=where if use_cuda else None)
    return Distributed(dist.get_rank(), local_rank, dist.get_world_size(), where, True)


def _all_reduce(tensor: torch.Tensor, job: Distributed) -> torch.Tensor:
    if job.initialised:
        dist.all_reduce(tensor)
    return tensor


def _union(names: set[str], job: Distributed) -> set[str]:
    if not job.initialised:
        return names
    gathered: list[Any] = [None] * job.world_size
    dist.all_gather_object(gathered, sorted(names))
    return {name for part in gathered for name in part}


# ================================================================================ the loop


def learning_rate(step: int, total: int, config: TrainConfig) -> float:
    """Linear warmup, then cosine decay to ``lr * min_lr_ratio`` at the last step."""
    warmup = config.warmup_steps if config.warmup_steps is not None else min(500, max(1, total // 20))
    if step < warmup:
        return config.lr * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    low = config.lr * config.min_lr_ratio
    return low + 0.5 * (1.0 + math.cos(math.pi * progress)) * (config.lr - low)


@dataclass
class TrainResult:
    epoch: int
    step: int
    history: list[dict[str, Any]]
    best_val_loss: float
    last: Path
    best: Path
    skipped: list[str]


def train(config: TrainConfig, log: Callable[[str], None] = print) -> TrainResult:
    """Train (or resume) the autoencoder as ``config`` says; under torchrun, as one rank of the job."""
    job = setup_distributed(config.device)
    try:
        return _train(config, job, log if job.master else (lambda _: None))
    finally:
        if job.initialised:
            dist.destroy_process_group()


def _train(config: TrainConfig, job: Distributed, log: Callable[[str], None]) -> TrainResult:
    info = encoder_info(config.encoder)
    if config.threads:
        torch.set_num_threads(config.threads)
    try:
        info.feature_shape(config.input_width, config.input_height)
    except ValueError as error:
        raise VismemError(f"--input-size: {error}") from None
    last_path, best_path = config.out / "last.pt", config.out / "best.pt"
    resume = config.resume
    if resume is not None and not resume.is_file():
        raise VismemError(f"--resume {resume}: no checkpoint there")
    if resume is None and last_path.exists() and not config.force:
        raise VismemError(f"--out {config.out}: holds a checkpoint already; pass --resume to continue or --force to start over")

    if resume is None and config.force and job.master:  # start over: no stale best.pt from an older run
        for stale in (last_path, best_path, last_path.with_suffix(".json"), best_path.with_suffix(".json")):
            stale.unlink(missing_ok=True)

    # ---- data
    corpus = scan_corpus(config)
    augment = Augment(config.crop_scale, config.hflip, config.vflip, config.blur, config.brightness)
    train_set = FrameDataset(corpus.train, corpus.blobs, info, config.input_width, config.input_height, augment, config.seed)
    val_set = FrameDataset(corpus.val, corpus.blobs, info, config.input_width, config.input_height)
    probe = [train_set.decode(i) for i in range(min(16, len(train_set)))]
    if all(image is None for image in probe):
        raise VismemError(f"--data {config.data[0]}: none of the first {len(probe)} images can be decoded (first: {corpus.train[0].name})")
    sampler = DistributedSampler(train_set, job.world_size, job.rank, shuffle=True, seed=config.seed)
    per_rank = len(sampler)
    loader_options = dict(num_workers=config.workers, collate_fn=collate, pin_memory=job.device.type == "cuda",
                          worker_init_fn=_worker_init if config.workers else None)
    train_loader = DataLoader(train_set, batch_size=config.batch_size, sampler=sampler,
                              drop_last=per_rank >= config.batch_size, **loader_options)
    val_shard = torch.utils.data.Subset(val_set, range(job.rank, len(val_set), job.world_size))
    val_loader = DataLoader(val_shard, batch_size=config.batch_size, shuffle=False, **loader_options)

    # ---- model, optimiser, resume
    torch.manual_seed(config.seed)
    try:
        model = Autoencoder(config.encoder, config.encoder_weights, config.decoder_width, config.train_encoder)
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        raise VismemError(str(error)) from None
    epoch, step, best_val, history, skipped = 0, 0, math.inf, [], set(corpus.skipped)
    record = None
    if resume is not None:
        try:
            record, saved = read_checkpoint(resume)
        except ValueError as error:
            raise VismemError(f"--resume: {error}") from None
        if saved["architecture"] != config.architecture():
            now = config.architecture()
            differ = {k: (v, now.get(k)) for k, v in saved["architecture"].items() if now.get(k) != v}
            raise VismemError(f"--resume {resume}: trained with other settings (checkpoint, now): {differ}")
        model.load_state_dict(record["model"])
        epoch, step, best_val, history = record["epoch"], record["step"], record["best_val_loss"], list(record["history"])
        skipped |= set(saved.get("data", {}).get("skipped", []))
        log(f"resuming from {resume}: epoch {epoch}, step {step}")
    sync_bn = job.initialised and job.device.type == "cuda"
    if sync_bn:  # batch statistics over the whole job, not one GPU's share of the batch
        model.decoder = nn.SyncBatchNorm.convert_sync_batchnorm(model.decoder)
        if config.train_encoder:
            model.encoder = nn.SyncBatchNorm.convert_sync_batchnorm(model.encoder)
    model.to(job.device)
    groups = [{"params": list(model.decoder.parameters()), "lr_scale": 1.0}]
    if config.train_encoder:
        groups.append({"params": [p for p in model.encoder.parameters() if p.requires_grad], "lr_scale": config.encoder_lr_scale})
    optimizer = torch.optim.AdamW(groups, lr=config.lr, weight_decay=config.weight_decay)
    if record is not None:
        optimizer.load_state_dict(record["optimizer"])
    net = DistributedDataParallel(model, device_ids=[job.local_rank] if job.device.type == "cuda" else None) if job.initialised else model
    # preview: held-out images first, then training images (without augmentation)
    preview_sets = [val_set] * bool(val_set.items) + [FrameDataset(corpus.train, corpus.blobs, info, config.input_width, config.input_height)]

    steps_per_epoch = len(train_loader)
    total_steps = steps_per_epoch * config.epochs
    final_epoch = config.epochs if config.stop_after_epochs is None else min(config.epochs, epoch + config.stop_after_epochs)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    log(f"data: {corpus.summary}")
    log(f"model: {info.name} encoder ({'trained' if config.train_encoder else 'frozen'}) + decoder, "
        f"{trainable / 1e6:.2f}M trainable parameters; input {config.input_width}x{config.input_height}")
    log(f"training: {len(train_set)} images, {steps_per_epoch} steps/epoch x {config.epochs} epochs, batch "
        f"{config.batch_size} x {job.world_size} process(es) on {job.device.type}" + (" with SyncBatchNorm" if sync_bn else ""))
    checkpoints_written, reported = 0, 0
    autocast = torch.autocast(device_type=job.device.type, dtype=torch.bfloat16, enabled=config.amp and job.device.type == "cuda")

    while epoch < final_epoch:
        sampler.set_epoch(epoch)
        train_set.epoch = epoch
        net.train()
        started, loss_sum, images_seen = time.monotonic(), torch.zeros(2, dtype=torch.float64, device=job.device), 0
        bar = ProgressBar(steps_per_epoch, f"epoch {epoch + 1}/{config.epochs}", enabled=job.master and config.progress)
        for images, failed in train_loader:
            skipped.update(failed)
            if images is None:
                raise VismemError(f"{MAX_CONSECUTIVE_FAILURES} images in a row failed to decode (first: {failed[0]})")
            x = normalize(images.to(job.device, non_blocking=True), info)
            lr = learning_rate(step, total_steps, config)
            for group in optimizer.param_groups:
                group["lr"] = lr * group["lr_scale"]
            with autocast:
                reconstruction = net(x)
            loss = F.mse_loss(reconstruction.float(), x)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            loss_sum += torch.stack([loss.detach().double() * len(x), torch.tensor(len(x), dtype=torch.float64, device=job.device)])
            images_seen += len(x) * job.world_size
            if job.master and (bar.count % 10 == 0 or bar.count + 1 == steps_per_epoch):
                bar.update(loss=loss.item(), lr=lr, img_s=round(images_seen / max(time.monotonic() - started, 1e-9), 1))
            else:
                bar.update()
        bar.close()
        epoch += 1
        if job.initialised:  # one model everywhere: rank 0's batch-norm statistics (CPU: no SyncBatchNorm)
            for buffer in model.buffers():
                dist.broadcast(buffer, 0)
        seconds = time.monotonic() - started
        _all_reduce(loss_sum, job)
        train_loss = float(loss_sum[0] / loss_sum[1])
        val_loss, val_psnr = evaluate(model, val_loader, info, job, skipped)
        skipped = _union(skipped, job)
        metric = val_loss if val_set.items else train_loss
        improved = metric < best_val
        best_val = min(best_val, metric)
        history.append({"epoch": epoch, "step": step, "train_loss": train_loss, "val_loss": val_loss,
                        "val_psnr": val_psnr, "seconds": round(seconds, 2), "images_per_s": round(images_seen / seconds, 2),
                        "lr": lr})
        log(f"epoch {epoch}/{config.epochs}: train loss {train_loss:.4f}, val loss {val_loss:.4f} "
            f"(PSNR {val_psnr:.2f} dB){' *best*' if improved else ''}, {images_seen / seconds:.1f} img/s, {seconds:.0f}s")
        if len(skipped) > reported:
            reported = len(skipped)
            log(f"skipped {len(skipped)} image(s) that failed to decode (counted, not fatal), e.g. {sorted(skipped)[0]}")
        if job.master:
            payload = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "epoch": epoch, "step": step,
                       "best_val_loss": best_val, "history": history}
            meta = _checkpoint_config(config, model, info, corpus, job, history, best_val, sorted(skipped))
            write_checkpoint(last_path, payload, meta)
            checkpoints_written += 1
            if improved:
                write_checkpoint(best_path, payload, meta)
            if config.preview is not None:
                save_preview(model, preview_sets, info, config.preview)
        if job.initialised:
            dist.barrier()

    if job.master and config.preview is not None and checkpoints_written == 0:  # nothing left to train: preview only
        save_preview(model, preview_sets, info, config.preview)
    _debug_dump(model, job, epoch, step, checkpoints_written)
    return TrainResult(epoch, step, history, best_val, last_path, best_path, sorted(skipped))


@torch.no_grad()
def evaluate(model: nn.Module, loader: DataLoader, info: EncoderInfo, job: Distributed,
             failed: set[str] | None = None) -> tuple[float, float]:
    """(MSE in the encoder's input space, PSNR in dB on 0..1 pixels) over the whole validation split;
    names of images that failed to decode are added to ``failed``."""
    model.eval()
    sums = torch.zeros(3, dtype=torch.float64, device=job.device)
    for images, names in loader:
        if failed is not None:
            failed.update(names)
        if images is None:
            continue
        x = normalize(images.to(job.device), info)
        reconstruction = model(x).float()
        pixels = (denormalize(reconstruction, info) - images.to(job.device).float() / 255.0).square().sum()
        sums += torch.stack([(reconstruction - x).square().sum().double(), pixels.double(), torch.tensor(x.numel(), dtype=torch.float64, device=job.device)])
    _all_reduce(sums, job)
    model.train()
    if sums[2] == 0:
        return math.nan, math.nan
    mse, pixel_mse = float(sums[0] / sums[2]), float(sums[1] / sums[2])
    return mse, 10.0 * math.log10(1.0 / max(pixel_mse, 1e-12))


def _checkpoint_config(config: TrainConfig, model: Autoencoder, info: EncoderInfo, corpus: Corpus, job: Distributed,
                       history: list[dict[str, Any]], best_val: float, skipped: list[str]) -> dict[str, Any]:
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()}
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "vismem_version": __version__,
        "model": {**model.model_config(), "encoder_weights": config.encoder_weights},
        "architecture": config.architecture(),
        "input": {"width": config.input_width, "height": config.input_height, "channel_order": info.channel_order,
                  "mean": list(info.mean), "std": list(info.std),
                  "decoder_output": "the encoder's preprocessed input: pixels / 255, then (x - mean) / std"},
        "training": {**settings, "world_size": job.world_size, "device": job.device.type},
        "data": {"summary": corpus.summary, "train_items": len(corpus.train), "val_items": len(corpus.val), "skipped": skipped},
        "progress": {"epoch": history[-1]["epoch"], "step": history[-1]["step"], "train_loss": history[-1]["train_loss"],
                     "val_loss": history[-1]["val_loss"], "best_val_loss": best_val},
        "history": history,
    }


def state_digest(model: nn.Module) -> str:
    """sha256 over every parameter and buffer (name, dtype, shape, bytes) of ``model``."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(tensor.numpy().tobytes() if tensor.dtype != torch.bfloat16 else tensor.float().numpy().tobytes())
    return digest.hexdigest()


def _debug_dump(model: nn.Module, job: Distributed, epoch: int, step: int, checkpoints: int) -> None:
    folder = os.environ.get(DEBUG_ENV)
    if not folder:
        return
    record = {"rank": job.rank, "world_size": job.world_size, "epoch": epoch, "step": step,
              "checkpoints_written": checkpoints, "sha256": state_digest(model),
              "backend": dist.get_backend() if job.initialised else None}
    Path(folder).mkdir(parents=True, exist_ok=True)
    (Path(folder) / f"rank{job.rank}.json").write_text(json.dumps(record))


# ================================================================================= preview


@torch.no_grad()
def save_preview(model: Autoencoder, datasets: list[FrameDataset], info: EncoderInfo, path: Path, count: int = 8) -> Path:
    """A PNG: for each dataset, a row of ``count`` of its images (spread evenly over it) above their reconstructions."""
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
            tiles = [np.pad(tile.permute(1, 2, 0).numpy(), ((2, 2), (2, 2), (0, 0)), constant_values=1.0) for tile in batch]
            tiles += [np.ones_like(tiles[0])] * (count - len(tiles))
            rows.append(np.concatenate(tiles, axis=1))
    model.train(was_training)
    grid = (np.concatenate(rows, axis=0) * 255.0).round().astype(np.uint8)
    if info.channel_order == "RGB":
        grid = grid[:, :, ::-1]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(grid)):
        raise VismemError(f"--preview {path}: cannot write the PNG")
    return path
