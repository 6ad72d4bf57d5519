"""The training data: image folders, videos and COCO's layout -> items -> batches for each rank.

``scan_corpus`` finds the images (every ``frame_step``-th frame of a video is kept in memory
as JPEG) and splits off the validation images; ``FrameDataset`` decodes, augments and orders
the channels as the encoder expects; ``build_training_data`` makes the loaders, each rank
taking its share of every epoch through a ``DistributedSampler``.
"""

from __future__ import annotations

import fnmatch
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset

from vismem.core.errors import SourceError, VismemError
from vismem.core.sources import IMAGE_EXTENSIONS, VideoFileSource
from vismem.models.augment import Augment, resize_frame
from vismem.models.distributed import Distributed
from vismem.models.encoders import EncoderInfo

if TYPE_CHECKING:  # the config lives with the loop that reads it; at run time only its fields are read
    from vismem.models.train import TrainConfig

VIDEO_EXTENSIONS = frozenset(
    {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv"}
)
#: COCO-style splits: ROOT/train2017 (or ROOT/images/train2017) and the val folder beside it.
COCO_SPLITS = (("train2017", "val2017"), ("train2014", "val2014"))
#: A failed decode is replaced by the next sample; this many failures in a row is fatal.
MAX_CONSECUTIVE_FAILURES = 64
#: Images decoded before training starts, to fail early on data that is all unreadable.
PROBE_IMAGES = 16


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


# ================================================================================ scanning


@dataclass
class _Scanned:
    """What one ``--data`` or ``--val`` list holds."""

    items: list[Item] = field(default_factory=list)
    coco_val: list[Item] = field(default_factory=list)  # COCO's val split found beside a train split
    parts: list[str] = field(default_factory=list)  # one description per path, for the log
    skipped: list[str] = field(default_factory=list)  # videos in folders that could not be opened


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
    for folder, subfolders, files in os.walk(
        root, onerror=lambda error: unreadable.append(str(error.filename))
    ):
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


def _scan_coco(
    root: Path, train_dir: Path, val_dir: Path | None, flag: str, exclude: list[str], scanned: _Scanned
) -> None:
    """A COCO root: its train split's images, and its val split's as the validation images."""
    found = _walk(train_dir, exclude)[0]
    scanned.items += [Item(str(p)) for p in found]
    val_found = _walk(val_dir, exclude)[0] if val_dir else []
    scanned.coco_val += [Item(str(p)) for p in val_found]
    scanned.parts.append(
        f"{len(found)} images in {train_dir}" + (f", {len(val_found)} in {val_dir}" if val_dir else "")
    )
    if not found:
        raise VismemError(f"{flag} {root}: COCO layout but no images in {train_dir}")


def _images_and_videos(root: Path, flag: str, exclude: list[str]) -> tuple[list[Path], list[Path]]:
    """The images and videos a folder (recursively) or a single file stands for."""
    if root.is_dir():
        images, videos, unreadable = _walk(root, exclude)
        if unreadable and not images and not videos:
            raise VismemError(f"{flag} {root}: cannot list {unreadable[0]} (permission denied?)")
        return images, videos
    suffix = root.suffix.lower()
    if suffix not in IMAGE_EXTENSIONS | VIDEO_EXTENSIONS:
        raise VismemError(
            f"{flag} {root}: not an image folder, image or video file ({suffix or 'no extension'})"
        )
    return ([root], []) if suffix in IMAGE_EXTENSIONS else ([], [root])


def _scan_files(root: Path, flag: str, config: TrainConfig, blobs: list[bytes], scanned: _Scanned) -> None:
    """A folder or file: its video frames, then its images. A broken video in a folder is skipped."""
    images, videos = _images_and_videos(root, flag, config.exclude)
    max_side = max(320, 2 * max(config.input_width, config.input_height))
    frames = 0
    for video in videos:
        try:
            found = _video_frames(video, config.frame_step, max_side, blobs)
        except SourceError as error:
            if not root.is_dir():
                raise VismemError(f"{flag} {root}: {error}") from None
            scanned.skipped.append(str(video))
            continue
        frames += len(found)
        scanned.items += found
    scanned.items += [Item(str(p)) for p in images]
    if not images and not frames:
        kinds = ", ".join(sorted(IMAGE_EXTENSIONS | VIDEO_EXTENSIONS))
        raise VismemError(f"{flag} {root}: no images or video frames found (looked for {kinds}, recursively)")
    described = f"{len(images)} images"
    if videos:
        described += f" + {frames} frames (1 in {config.frame_step}) of {len(videos)} video(s)"
    scanned.parts.append(f"{described} in {root}")


def _scan(paths: list[str], flag: str, config: TrainConfig, blobs: list[bytes], coco: bool) -> _Scanned:
    """Everything the ``flag`` paths hold; ``coco``: a COCO root's val split is kept apart."""
    scanned = _Scanned()
    for text in paths:
        root = Path(text)
        _check_readable(root, flag)
        split = _coco_split(root) if coco and root.is_dir() else None
        if split is not None:
            _scan_coco(root, *split, flag, config.exclude, scanned)
        else:
            _scan_files(root, flag, config, blobs, scanned)
    return scanned


def _hold_out(items: list[Item], config: TrainConfig, parts: list[str]) -> tuple[list[Item], list[Item]]:
    """(train, val): ``val_fraction`` of the items, chosen by the seed, at least one each."""
    if len(items) < 2:
        raise VismemError(
            f"--data {config.data[0]}: only {len(items)} image; need 2 or more "
            "(one is held out for validation)"
        )
    order = np.random.default_rng(config.seed).permutation(len(items))
    held = max(1, int(round(len(items) * config.val_fraction)))
    held = min(held, len(items) - 1)
    parts.append(f"validation: {held} held out ({config.val_fraction:.0%})")
    return [items[i] for i in sorted(order[held:])], [items[i] for i in sorted(order[:held])]


def scan_corpus(config: TrainConfig) -> Corpus:
    """Find the training and validation images; one-line VismemError for empty or unreadable data.

    Validation comes from ``--val``, else COCO's val split, else ``val_fraction`` held out.
    """
    if not config.data:
        raise VismemError("--data: give at least one image folder, video file or COCO root")
    blobs: list[bytes] = []
    scanned = _scan(config.data, "--data", config, blobs, coco=True)
    parts, skipped = scanned.parts, scanned.skipped
    if config.val:
        validation = _scan(config.val, "--val", config, blobs, coco=False)
        skipped += validation.skipped
        parts.append("validation: " + "; ".join(validation.parts))
        train, val = scanned.items, validation.items
    elif scanned.coco_val:
        train, val = scanned.items, scanned.coco_val
        parts.append(f"validation: the COCO val split ({len(val)} images)")
    elif config.val_fraction > 0:
        train, val = _hold_out(scanned.items, config, parts)
    else:
        train, val = scanned.items, []
        parts.append("no validation split")
    if config.val_limit is not None and len(val) > config.val_limit:
        keep = np.random.default_rng(config.seed + 1).permutation(len(val))[: config.val_limit]
        val = [val[i] for i in sorted(keep)]
        parts.append(f"validation limited to {len(val)}")
    return Corpus(train, val, blobs, "; ".join(parts), skipped)


# ================================================================================= samples


class FrameDataset(Dataset):
    """Items -> (uint8 tensor (3, H, W) in the encoder's channel order, names that failed to decode).

    An image that fails to decode is replaced by the next one in the list (so every batch is
    full and DDP ranks stay in step) and its name is returned for counting.
    """

    def __init__(
        self,
        items: list[Item],
        blobs: list[bytes],
        info: EncoderInfo,
        width: int,
        height: int,
        augment: Augment | None = None,
        seed: int = 0,
    ) -> None:
        self.items, self.blobs, self.info = items, blobs, info
        self.width, self.height, self.augment, self.seed = width, height, augment, seed
        self.epoch = 0  # the trainer sets it: augmentation is drawn from (seed, epoch, index)

    def __len__(self) -> int:
        return len(self.items)

    def decode(self, index: int) -> np.ndarray | None:
        """The BGR image of item ``index``, None if it cannot be decoded."""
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
            image = self.augment(
                image, np.random.default_rng([self.seed, self.epoch, index]), self.width, self.height
            )
        else:
            image = resize_frame(image, self.width, self.height)
        if self.info.channel_order == "RGB":
            image = image[:, :, ::-1]
        return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))), failed


def collate(samples: list[tuple[torch.Tensor | None, list[str]]]) -> tuple[torch.Tensor | None, list[str]]:
    """A batch and the names that failed to decode; no batch (None) if a sample found no image."""
    failed = [name for _, names in samples for name in names]
    if any(image is None for image, _ in samples):
        return None, failed
    return torch.stack([image for image, _ in samples]), failed


def _worker_init(_: int) -> None:
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


# ================================================================================= loaders


@dataclass
class TrainingData:
    """The datasets and loaders of one rank."""

    train_set: FrameDataset  # augmented
    val_set: FrameDataset  # resized only
    sampler: DistributedSampler  # this rank's share of each epoch, reshuffled by ``set_epoch``
    train_loader: DataLoader
    val_loader: DataLoader  # this rank's share of the validation images
    preview_sets: list[FrameDataset]  # held-out images first, then training images, not augmented

    def set_epoch(self, epoch: int) -> None:
        """Shuffle and augment as epoch ``epoch`` of the run (the same on every rank)."""
        self.sampler.set_epoch(epoch)
        self.train_set.epoch = epoch


def build_training_data(
    corpus: Corpus, info: EncoderInfo, config: TrainConfig, job: Distributed
) -> TrainingData:
    """Datasets and loaders for this rank; one line naming the data if no image decodes."""
    size = (config.input_width, config.input_height)
    augment = Augment(
        crop_scale=config.crop_scale,
        hflip=config.hflip,
        vflip=config.vflip,
        blur=config.blur,
        brightness=config.brightness,
    )
    train_set = FrameDataset(corpus.train, corpus.blobs, info, *size, augment, config.seed)
    val_set = FrameDataset(corpus.val, corpus.blobs, info, *size)
    probe = [train_set.decode(i) for i in range(min(PROBE_IMAGES, len(train_set)))]
    if all(image is None for image in probe):
        raise VismemError(
            f"--data {config.data[0]}: none of the first {len(probe)} images can be decoded "
            f"(first: {corpus.train[0].name})"
        )
    sampler = DistributedSampler(train_set, job.world_size, job.rank, shuffle=True, seed=config.seed)
    per_rank = len(sampler)
    loader_options = dict(
        num_workers=config.workers,
        collate_fn=collate,
        pin_memory=job.device.type == "cuda",
        worker_init_fn=_worker_init if config.workers else None,
    )
    train_loader = DataLoader(
        train_set,
        batch_size=config.batch_size,
        sampler=sampler,
        drop_last=per_rank >= config.batch_size,
        **loader_options,
    )
    val_shard = Subset(val_set, range(job.rank, len(val_set), job.world_size))
    val_loader = DataLoader(val_shard, batch_size=config.batch_size, shuffle=False, **loader_options)
    preview_sets = [val_set] * bool(val_set.items) + [FrameDataset(corpus.train, corpus.blobs, info, *size)]
    return TrainingData(train_set, val_set, sampler, train_loader, val_loader, preview_sets)
