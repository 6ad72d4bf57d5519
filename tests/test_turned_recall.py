"""The turned recall (``LoopOptions.turned_recall``): a frame about to fire is read turned against the
memory as it was before the frame's write, and a scene the memory recalls turned does not fire."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data

from vismem.core.sources import Frame
from vismem.runtime.bundle import load_bundle
from vismem.runtime.engine import MemoryEngine, ReadResult
from vismem.runtime.loop import TURNED_RECALL, LoopOptions, OnlineLoop
from vismem.tools.cli import main


def _bgr(image: np.ndarray, size: int = 256) -> np.ndarray:
    return cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2BGR), (size, size), interpolation=cv2.INTER_AREA)


def test_before_write_reads_the_memory_the_frame_was_read_against(small_bundle: Path) -> None:
    """What ``before_write`` reads is the memory before this frame's write, exactly; after ``observe``
    the write has happened, and the read handed over is the one returned."""
    bundle = load_bundle(small_bundle)
    engine = MemoryEngine(bundle, bundle.initial_state(), threads=1)
    rng = np.random.default_rng(11)
    shape = (1, *bundle.feature_shape)
    probe = rng.standard_normal(shape).astype(np.float32)
    for _ in range(3):
        engine.observe(rng.standard_normal(shape).astype(np.float32))
    feature = rng.standard_normal(shape).astype(np.float32)
    expected = engine.read(probe)
    handed: list[tuple[ReadResult, ReadResult]] = []
    returned = engine.observe(feature, before_write=lambda read: handed.append((read, engine.read(probe))))
    (read, inside) = handed[0]
    assert read is returned and read.written is not None
    np.testing.assert_array_equal(inside.score_map, expected.score_map)
    assert inside.score == expected.score
    after = engine.read(probe)
    assert not np.array_equal(after.similarity, expected.similarity)  # the frame was written after it


def test_a_scene_turned_by_half_a_turn_does_not_fire_and_a_new_one_does(small_bundle: Path) -> None:
    """A learned scene seen again turned by 180 degrees fires without the turned recall (the memory
    recalls under translation only) and not with it; a scene the memory has not seen fires with it;
    the memory learns the same either way, and the recall costs time only at frames about to fire."""
    ground = _bgr(data.astronaut())
    new = _bgr(data.coffee())
    frames = [ground] * 12 + [np.ascontiguousarray(ground[::-1, ::-1])] + [ground] * 12 + [new]
    results, memories = {}, {}
    for recall in TURNED_RECALL:
        loop = OnlineLoop(small_bundle, options=LoopOptions(threshold=0.05, turned_recall=recall), threads=1)
        assert loop.turns() == TURNED_RECALL[recall]
        results[recall] = [loop.process(Frame(i, image, i / 10)) for i, image in enumerate(frames)]
        memories[recall] = loop.memory.state()
    plain = results["off"]
    assert [r.frame.index for r in plain if r.event] == [12, 25]
    assert "recall_ms" not in plain[12].latency_ms
    for recall in ("half", "quarters"):
        turned = results[recall]
        assert [r.frame.index for r in turned if r.event] == [25], recall
        assert [r.level for r in plain] == [r.level for r in turned]  # the logged level is the frame's own
        asked = [r.frame.index for r in turned if r.latency_ms["recall_ms"] > 0]
        assert asked == [12, 25]  # only frames at the threshold, armed and out of the gap
        np.testing.assert_array_equal(memories["off"].memory, memories[recall].memory)
        np.testing.assert_array_equal(memories["off"].usage, memories[recall].usage)


def test_the_turned_recall_is_a_run_flag(small_bundle: Path, tmp_path: Path, capsys) -> None:
    """``vismem run --turned-recall quarters`` says so in one line and runs; an oblong input turns by
    half a turn only."""
    folder = tmp_path / "frames"
    folder.mkdir()
    for index, image in enumerate([_bgr(data.astronaut(), 160)] * 6):
        cv2.imwrite(str(folder / f"{index:03d}.png"), image)
    run = ["run", "--bundle", str(small_bundle), "--source", str(folder), "--turned-recall", "quarters"]
    assert main(run) == 0
    assert (
        "turned recall: a frame about to fire is read turned too (90, 180, 270 degrees)"
        in capsys.readouterr().out
    )
    oblong = tmp_path / "oblong"
    assert main(["export", "--out", str(oblong), "--input-size", "96x64", "--memory-size", "4"]) == 0
    loop = OnlineLoop(oblong, options=LoopOptions(turned_recall="quarters"), threads=1)
    assert loop.turns() == (2,) and loop.describe_turns() == "180 degrees"
    image = loop.extractor.preprocess(_bgr(data.astronaut(), 160))
    cells = loop.turned_cells(image)
    assert (
        cells.shape
        == loop.bundle.scored_cells(loop.memory.read(loop.extractor.encode(image)).score_map).shape
    )
    rank = OnlineLoop(small_bundle, options=LoopOptions(policy="rank", turned_recall="half"), threads=1)
    assert rank.describe_turns().endswith("not used: it needs the threshold policy and a per-cell signal")
    with pytest.raises(ValueError, match="turned recall must be one of off, half, quarters, got 'sideways'"):
        OnlineLoop(small_bundle, options=LoopOptions(turned_recall="sideways"))
