"""``python -m vismem.tools.event_sweep``: the preflight and online pass, its --scores cache, the
candidates matched by the event-stream rule, and bad input in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from media import sample_video

from vismem.runtime.calibration import ScoreCalibration
from vismem.tools import event_sweep
from vismem.tools.event_metrics import event_stream
from vismem.tools.labels import write_labels

PROG = "python -m vismem.tools.event_sweep"


def _args(small_bundle: Path, labels: Path, *more: str) -> list[str]:
    return [
        "--bundle",
        str(small_bundle),
        "--source",
        str(sample_video("bikes.mp4")),
        "--labels",
        str(labels),
        *more,
    ]


@pytest.fixture()
def labels(tmp_path: Path) -> Path:
    path = tmp_path / "bikes.labels.txt"
    write_labels(path, [30], comment="the first cut of bikes.mp4")
    return path


def test_the_pass_calibrates_caches_and_replays_the_same_rows(small_bundle, labels, tmp_path, capsys) -> None:
    scores, rows_json = tmp_path / "scores.json", tmp_path / "rows.json"
    argv = _args(small_bundle, labels, "--preflight", ":30", "--max-frames", "40", "--scores", str(scores))
    assert event_sweep.cli_main([*argv, "--json", str(rows_json)]) == 0
    first = json.loads(rows_json.read_text())
    scored = event_sweep.Scored.read(scores)
    assert len(scored.scores) == len(scored.times) == len(scored.difference) == 40
    # preflight_learning's split: 30 frames, the last 6 held out for the calibration, and in turn
    # the three blocks of 6 before them
    assert scored.calibration is not None and scored.calibration.frames == 24
    assert scored.calibration.runs == (6, 6, 6, 6)
    assert "calibration: 24 held-out frames" in capsys.readouterr().out
    # with a calibration, each threshold rule is a candidate mode
    assert {row["mode"] for row in first["rows"]} == {"bundle", "pooled", "raise", "adaptive"}
    # every candidate signal is swept, the per-cell ones over the cells the pass logged
    assert {row["signal"] for row in first["rows"]} == {c.signal(20).name for c in event_sweep.SIGNALS}
    assert len(scored.cells) == 40 and np.shape(scored.cells[0]) == (4, 4)
    # Every row's counts are the event-stream rule's over its own replayed events.
    fps = 1.0 / event_sweep.frame_step(scored.times)
    for row in first["rows"]:
        kind = row["signal"]
        match = next(candidate for candidate in event_sweep.SIGNALS if candidate.signal(20).name == kind)
        signal = match.signal(20)
        _, events = event_sweep.replay(
            scored, signal, row["mode"], row["k"], row["rearm"], event_sweep.LoopOptions.min_gap_s
        )
        stream = event_stream(kind, events, [30], fps, 40, within=3)
        assert (row["found"], row["false"], row["events"], row["labels"]) == (
            len(stream.found),
            len(stream.false_events),
            len(events),
            1,
        )
    # The cache is replayed: the same rows without the online pass.
    rows_json.unlink()
    assert event_sweep.cli_main([*argv, "--json", str(rows_json)]) == 0
    assert json.loads(rows_json.read_text()) == first


def test_a_scores_file_round_trips() -> None:
    calibration = ScoreCalibration.of(
        "global", "rise", [0.1, 0.2, 0.15, 0.3, 0.12], [0.0, 0.1, -0.05, 0.15, -0.18]
    )
    scored = event_sweep.Scored([0.1, 0.5], [0.0, 0.1], [0.0, 3.0], calibration, 0.4)
    assert event_sweep.Scored.read_json(scored.to_json(), "x.json") == scored


@pytest.mark.parametrize(
    "content, words",
    [
        ("not json", "cannot read it as JSON"),
        ("[1, 2]", "expected a JSON object"),
        (
            '{"times": [0.0], "difference": [0.0], "bundle_threshold": 0.4}',
            "'scores' must be a list of numbers",
        ),
        ('{"scores": [0.1], "times": [], "difference": [0.0], "bundle_threshold": 0.4}', "equally long"),
        ('{"scores": [0.1], "times": [0.0], "difference": [0.0]}', "'bundle_threshold' must be a number"),
    ],
)
def test_a_bad_scores_file_is_one_line(small_bundle, labels, tmp_path, capsys, content, words) -> None:
    scores = tmp_path / "scores.json"
    scores.write_text(content)
    assert event_sweep.cli_main(_args(small_bundle, labels, "--scores", str(scores))) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert (
        len(lines) == 1 and lines[0].startswith(f"{PROG}: error: --scores {scores}: ") and words in lines[0]
    )


@pytest.mark.parametrize(
    "flag, value", [("--holdout", "1.5"), ("--holdout", "nan"), ("--min-gap", "-1"), ("--min-gap", "1e9")]
)
def test_out_of_range_numbers_are_one_line(small_bundle, labels, capsys, flag, value) -> None:
    assert event_sweep.cli_main(_args(small_bundle, labels, flag, value)) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0], lines


def test_labels_beyond_the_frames_are_one_line(small_bundle, tmp_path, capsys) -> None:
    scores = tmp_path / "scores.json"
    scored = event_sweep.Scored([0.1] * 5, [0.1 * i for i in range(5)], [0.0] * 5, None, 0.4)
    scores.write_text(json.dumps(scored.to_json()))
    far = tmp_path / "far.txt"
    write_labels(far, [50])
    assert event_sweep.cli_main(_args(small_bundle, far, "--scores", str(scores))) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"{PROG}: error: {far}: ")
