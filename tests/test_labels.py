"""The committed label files (data/labels/) parse and lie within their clips' frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest

from vismem.core.errors import VismemError
from vismem.tools.labels import read_labels
from vismem.tools.samples import find_video

LABELS = Path(__file__).resolve().parents[1] / "data" / "labels"
CLIPS = {"bikes": "bikes.mp4", "tree": "tree.avi", "vtest": "vtest.avi"}
OPENCV_DOC = {"tree.avi", "vtest.avi"}


def _frame_count(path: Path) -> int:
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.grab():
        count += 1
    capture.release()
    return count


@pytest.mark.parametrize("name", sorted(CLIPS))
def test_label_file_parses_with_a_header(name: str) -> None:
    path = LABELS / f"{name}.txt"
    frames = read_labels(path)
    assert frames.size >= 1 and frames.min() >= 0
    header = [line for line in path.read_text().splitlines() if line.startswith("#")]
    assert any("Labelled by watching" in line for line in header), (
        "the header must say how the frames were labelled"
    )


@pytest.mark.parametrize("name", sorted(CLIPS))
def test_labels_lie_within_the_clip(name: str) -> None:
    clip = CLIPS[name]
    try:
        video = find_video(clip)
    except VismemError as error:
        if clip in OPENCV_DOC:
            pytest.skip(f"{clip} is not in the local opencv-doc cache: {error}")
        raise
    frames = read_labels(LABELS / f"{name}.txt")
    count = _frame_count(video)
    assert count > 0
    assert frames.max() < count, f"{name}: label {frames.max()} past the clip's last frame {count - 1}"
