"""The lean install (`pip install .`) on each companion computer's Python runs `vismem run` on the sample
clip with the reference's events and scores.

Stacks: Python 3.10 with numpy 1.26 (Ubuntu 22.04 / JetPack 6) and whatever onnxruntime pip resolves for
it, the newest Python with the newest numpy and onnxruntime, and the interpreter running the tests
(conftest's torch-free venv). The reference is the same command in the test environment (torch, editable).
A missing interpreter or an unreachable index skips, except under CI=true, where it fails.
"""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from media import sample_video
from platforms import unavailable
from stacks import Stack, install, installed_versions, make_venv, outdated, run

from vismem.runtime.bundle import ONNXRUNTIME_TESTED, release
from vismem.runtime.records import FrameRecord, read_records

#: Largest |score| or |level| difference allowed from the reference, per frame. Scores are float32 graph
#: outputs in [0, ~1.1]; export parity bounds ONNX against PyTorch at ~1e-5, and onnxruntime releases may
#: reorder float32 reductions (MLAS kernels), so 10x that. Measured: 0 (bit-identical) for onnxruntime
#: 1.23 / 1.32 under numpy 1.26 / 2.x, with the same OpenCV decode.
SCORE_TOLERANCE = 1e-4
RUN_TIMEOUT = 300  # the whole clip (250 frames) takes ~5 s at ~50 FPS

STACKS = (
    Stack(
        "py310-numpy126",
        series=(3, 10),
        constraints=("numpy==1.26.*",),
        numpy_series="1.26",
        onnxruntime_at_most=(1, 23),
    ),
    Stack("newest", at_least=(3, 13), newest=True),
    Stack("tests-python"),
)


@dataclass(frozen=True)
class ClipRun:
    """What one `vismem run` over the sample clip wrote: the per-frame log and the event frames."""

    rows: list[FrameRecord]
    events: list[int]
    stderr: str


@dataclass(frozen=True)
class Installed:
    """A stack with its venv's python."""

    stack: Stack
    python: Path


def vismem_run(vismem: list[str | Path], bundle: Path, out: Path) -> ClipRun:
    """`vismem run` over the whole of bikes.mp4 with `vismem` (a command prefix), from `out`."""
    out.mkdir(parents=True, exist_ok=True)
    result = run(
        [
            *vismem,
            "run",
            "--bundle",
            bundle,
            "--source",
            sample_video("bikes.mp4"),
            "--log",
            out / "frames.jsonl",
            "--events",
            out / "events",
            "--quiet",
        ],
        timeout=RUN_TIMEOUT,
        cwd=out,
    )
    assert result.returncode == 0, f"{vismem[0]} run failed:\n{result.stderr[-3000:]}"
    assert "Traceback" not in result.stderr, result.stderr
    rows = read_records(out / "frames.jsonl").frames
    events = read_records(out / "events" / "events.jsonl").events
    for event in events:
        assert event.image and (out / "events" / event.image).is_file(), (
            f"no JPEG for the event at frame {event.frame}"
        )
    return ClipRun(rows, [event.frame for event in events], result.stderr)


@pytest.fixture(scope="module")
def reference(small_bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> ClipRun:
    """The run in the test environment itself: what every stack must reproduce."""
    entry = "from vismem.tools.cli import entry; raise SystemExit(entry())"
    clip = vismem_run([sys.executable, "-c", entry], small_bundle, tmp_path_factory.mktemp("reference"))
    assert [row.frame for row in clip.rows] == list(range(len(clip.rows))) and len(clip.rows) >= 240
    # Several events, so that matching them means something (which cuts they find is test_run's business).
    assert len(clip.events) >= 3, clip.events
    print(f"\n[reference] python {sys.version.split()[0]}: {len(clip.rows)} frames, events at {clip.events}")
    return clip


@pytest.fixture(scope="session", params=STACKS, ids=[stack.name for stack in STACKS])
def installed(
    request: pytest.FixtureRequest, built_wheel: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Installed]:
    """A fresh venv of the stack's interpreter holding the lean install of this checkout's wheel.

    Session-scoped only so that it comes before the bundle export: a missing interpreter skips at once.
    """
    stack: Stack = request.param
    if not (stack.series or stack.at_least):
        yield Installed(stack, request.getfixturevalue("torch_free_python"))
        return
    interpreter = stack.interpreter()
    if interpreter is None:
        unavailable(f"{stack.wanted()} not found (pyenv install it, or put python3.X on PATH)")
    folder = tmp_path_factory.mktemp(f"stack-{stack.name}")
    try:
        python = make_venv(interpreter, folder / "venv")
        install(python, built_wheel, stack.constraints, folder)
        yield Installed(stack, python)
    finally:
        shutil.rmtree(folder, ignore_errors=True)  # ~430 MB each


def _expect_versions(stack: Stack, versions: dict) -> None:
    """The interpreter and the resolved numpy / onnxruntime are the ones the stack stands for."""
    python = release(versions["python"])[:2]
    if stack.series:
        assert python == stack.series, versions
    elif stack.at_least:
        assert python >= stack.at_least, versions
    else:
        assert python == sys.version_info[:2], versions
    if stack.numpy_series:
        assert release(versions["numpy"])[:2] == release(stack.numpy_series), versions
    if stack.onnxruntime_at_most:
        assert release(versions["onnxruntime"])[:2] <= stack.onnxruntime_at_most, versions
    assert release(versions["onnxruntime"]) >= release(ONNXRUNTIME_TESTED[0]), (
        versions
    )  # pyproject.toml's floor


def _max_difference(reference: ClipRun, clip: ClipRun, key: str) -> float:
    return max(
        abs(getattr(ours, key) - getattr(theirs, key)) for ours, theirs in zip(clip.rows, reference.rows)
    )


def test_lean_install_runs_the_clip_like_the_reference(
    installed: Installed,
    small_bundle: Path,
    reference: ClipRun,
    tmp_path: Path,
    record_property: Callable[[str, object], None],
) -> None:
    """Same events and scores as the reference, from the versions the stack stands for, without torch."""
    stack, python = installed.stack, installed.python
    versions = installed_versions(python, cwd=tmp_path)
    assert not versions["torch"], f"torch is importable in the lean install of {stack.name}"
    assert Path(versions["vismem_file"]).is_relative_to(versions["prefix"]), versions  # not the checkout's
    _expect_versions(stack, versions)
    if stack.newest:
        stale = outdated(python, ("numpy", "onnxruntime"))
        assert not stale, f"pip finds newer releases than it installed for {stack.name}: {stale}"

    clip = vismem_run([python.parent / "vismem"], small_bundle, tmp_path / "run")
    assert [row.frame for row in clip.rows] == [row.frame for row in reference.rows]
    score, level = _max_difference(reference, clip, "score"), _max_difference(reference, clip, "level")
    summary = {key: versions[key] for key in ("python", "numpy", "onnxruntime", "opencv", "pymavlink")}
    record_property(
        "stack",
        json.dumps(
            {
                "name": stack.name,
                **summary,
                "events": clip.events,
                "max_score_diff": score,
                "max_level_diff": level,
            }
        ),
    )
    print(
        f"\n[{stack.name}] "
        + ", ".join(f"{key} {value}" for key, value in summary.items())
        + f": events at {clip.events}; max |score diff| {score:.1e}, max |level diff| {level:.1e}"
    )
    warnings = [line for line in clip.stderr.splitlines() if "Warning" in line]
    if warnings:
        print(f"[{stack.name}] stderr warnings: " + " | ".join(warnings))

    assert clip.events == reference.events
    assert [row.event for row in clip.rows] == [row.event for row in reference.rows]
    assert score <= SCORE_TOLERANCE and level <= SCORE_TOLERANCE, (score, level)
