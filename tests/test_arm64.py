"""The lean runtime on arm64 (Raspberry Pi 5 / Jetson CPU), emulated by qemu-user, scores as it does on x86.

The default bundle (256 px, N = 100: what a drone flies) runs at about 2.5-4 s a frame under qemu
against about 1 s for the small test bundle (128 px, N = 20); its 20 frames fit the few minutes this
test is allowed, and only it raises events beyond the clip's start here (the small bundle's level stays
under the threshold when the hand enters), so it is the one compared.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest
from arm64 import Arm64Python, arm64_python
from platforms import opencv_doc_clip

from vismem.runtime.records import FrameRecord, read_records

#: tree.avi frames: the tree in wind (0-9), then the hand entering at the top right (labelled at 53-54).
FRAMES = (*range(0, 10), *range(50, 60))
TOLERANCE = 1e-4
RUN_TIMEOUT = 300  # 20 frames at up to ~5 s each under emulation, plus start-up
THREADS = min(4, os.cpu_count() or 1)  # the Pi 5 has 4 cores; both runs use the same count


@pytest.fixture(scope="module")
def arm64(built_wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Arm64Python:
    """The emulated arm64 python with this checkout's wheel installed next to the aarch64 wheels."""
    started = time.monotonic()
    python = arm64_python().with_wheel(built_wheel, tmp_path_factory.mktemp("arm64-vismem"))
    print(f"\narm64: set-up {time.monotonic() - started:.1f} s")
    return python


@pytest.fixture(scope="module")
def tree_frames(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An image folder of the chosen tree.avi frames as PNG: lossless, both sides decode the same pixels."""
    folder = tmp_path_factory.mktemp("tree-frames")
    capture = cv2.VideoCapture(str(opencv_doc_clip("tree.avi")))
    index = 0
    while index <= max(FRAMES):
        ok, image = capture.read()
        assert ok, f"tree.avi ended at frame {index}"
        if index in FRAMES:
            cv2.imwrite(str(folder / f"frame_{index:03d}.png"), image)
        index += 1
    capture.release()
    return folder


def _run_args(bundle: Path, source: Path, out: Path) -> list[str]:
    # --min-gap 0: the folder plays at 25 fps, so the default 1 s gap would allow only frame 0's event.
    return [
        "-m",
        "vismem.tools.cli",
        "run",
        "--bundle",
        str(bundle),
        "--source",
        str(source),
        "--log",
        str(out / "frames.jsonl"),
        "--events",
        str(out / "events"),
        "--max-frames",
        str(len(FRAMES)),
        "--min-gap",
        "0",
        "--threads",
        str(THREADS),
        "--quiet",
    ]


def _results(out: Path) -> tuple[list[FrameRecord], list[int]]:
    frames = read_records(out / "frames.jsonl").frames
    events = [event.frame for event in read_records(out / "events" / "events.jsonl").events]
    return frames, events


def test_arm64_scores_match_x86(
    arm64: Arm64Python, default_bundle: Path, tree_frames: Path, tmp_path: Path
) -> None:
    probe = arm64.run(
        "-c",
        "import platform, onnxruntime, vismem; print(platform.machine(), "
        "onnxruntime.__version__, vismem.__file__)",
        timeout=120,
        cwd=tmp_path,
    )
    assert probe.returncode == 0, probe.stderr
    machine, ort_version, vismem_file = probe.stdout.split()
    assert machine == "aarch64"
    assert Path(vismem_file).is_relative_to(arm64.path[0]), vismem_file  # the wheel, not the checkout

    x86, arm = tmp_path / "x86", tmp_path / "arm64"
    x86_run = subprocess.run(
        [sys.executable, *_run_args(default_bundle, tree_frames, x86)],
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT,
        cwd=tmp_path,
    )
    assert x86_run.returncode == 0, x86_run.stderr
    started = time.monotonic()
    arm_run = arm64.run(*_run_args(default_bundle, tree_frames, arm), timeout=RUN_TIMEOUT, cwd=tmp_path)
    seconds = time.monotonic() - started
    assert arm_run.returncode == 0, arm_run.stderr

    (x86_frames, x86_events), (arm_frames, arm_events) = _results(x86), _results(arm)
    indices = list(range(len(FRAMES)))
    assert [row.frame for row in arm_frames] == [row.frame for row in x86_frames] == indices
    differences = [abs(a.score - b.score) for a, b in zip(arm_frames, x86_frames)]
    print(
        f"\narm64 ({machine}, onnxruntime {ort_version}, {THREADS} threads): max |score diff| "
        f"{max(differences):.2e}, {seconds / len(FRAMES):.2f} s/frame ({seconds:.0f} s with start-up), "
        f"events at {arm_events}"
    )
    worst = max(range(len(FRAMES)), key=differences.__getitem__)
    assert differences[worst] <= TOLERANCE, f"frame {worst}: {arm_frames[worst]} vs x86 {x86_frames[worst]}"
    assert [row.event for row in arm_frames] == [row.event for row in x86_frames]
    assert arm_events == x86_events
    assert any(frame > 1 for frame in x86_events), f"no event when the hand enters: {x86_events}"
