"""Label files: the frames a person marked interesting, for ``vismem eval`` and the metrics.

Plain text, one labelled (interesting) frame per line, as a 0-based
frame index in decode order (the first frame of the video is 0: the ``frame`` field of
``vismem run --log``). ``#`` starts a comment, whole-line or after the index; blank lines are
ignored; ``A-B`` labels the frames A to B inclusive. For example::

    # bikes.mp4: the hard cuts to a new scene
    30
    76   # the street
    137
    185-187
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vismem.core.errors import VismemError

__all__ = ["parse_labels", "read_labels", "write_labels"]


def parse_labels(text: str, origin: str = "labels") -> np.ndarray:
    """The labelled frames of a label file's text (the format above), sorted and unique."""
    frames: list[int] = []
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        match = re.fullmatch(r"(\d+)\s*-\s*(\d+)", line)
        if match and int(match[2]) >= int(match[1]):
            frames.extend(range(int(match[1]), int(match[2]) + 1))
        elif re.fullmatch(r"[+-]?\d+", line):
            frames.append(int(line))
        else:
            raise VismemError(
                f"{origin} line {number}: expected a frame index or A-B range, got {raw.strip()!r}"
            )
        if frames and min(frames) < 0:
            raise VismemError(f"{origin} line {number}: frame indices start at 0, got {raw.strip()!r}")
    if not frames:
        raise VismemError(f"{origin}: no labelled frames (one frame index per line; '#' starts a comment)")
    return np.unique(np.asarray(frames, dtype=np.int64))


def read_labels(path: str | os.PathLike) -> np.ndarray:
    """Read a label file (the format above)."""
    try:
        text = Path(path).read_text()
    except OSError as error:
        raise VismemError(f"cannot read the label file {path}: {error.strerror or error}") from None
    return parse_labels(text, str(path))


def write_labels(path: str | os.PathLike, frames: Sequence[int], comment: str = "") -> None:
    """Write a label file: an optional comment block, then one frame index per line."""
    lines = [f"# {line}".rstrip() for line in comment.splitlines()] if comment else []
    lines += [str(int(frame)) for frame in sorted(set(int(f) for f in frames))]
    Path(path).write_text("\n".join(lines) + "\n")
