"""Recorded runs read back through the one reader: ``vismem eval --run``, ``vismem bench --run``
and the demo's list of interesting frames. The run folders are small and hand-written with the
record writer, so every number checked is known in advance."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from vismem.runtime.records import AuditRecord, EventRecord, FrameRecord, RecordLog, RunLayout
from vismem.tools import demo, metrics
from vismem.tools.cli import main as cli

LABELS = (10, 25)


def _scores(frames: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A score that peaks on the labelled frames, and a level that peaks three frames late."""
    index = np.arange(frames)
    score = 0.1 + 0.001 * index
    level = score.copy()
    for frame in (f for f in LABELS if f + 3 < frames):
        score[frame] = 0.9
        level[frame + 3] = 0.8
    return score, level


def _write_run(
    root: Path, frames: int = 40, skip: int | None = None, latency: dict | None = None
) -> RunLayout:
    layout = RunLayout(root)
    score, level = _scores(frames)
    with RecordLog(layout.frames_log) as log:
        for i in range(frames):
            if i != skip:
                log.write(
                    FrameRecord(
                        i,
                        i / 25,
                        float(score[i]),
                        float(level[i]),
                        bool(i in LABELS),
                        latency if latency is not None else {"preprocess": float(i), "total": 10.0 + i},
                    )
                )
    return layout


def _labels(tmp_path: Path) -> Path:
    path = tmp_path / "labels.txt"
    path.write_text("# the two labelled frames\n10\n25\n")
    return path


def test_eval_run_scores_the_recorded_scores(tmp_path: Path, capsys) -> None:
    layout = _write_run(tmp_path / "run")
    out = tmp_path / "eval"
    labels = str(_labels(tmp_path))
    assert cli(["eval", "--run", str(layout.root), "--labels", labels, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "recorded run" in printed and "random" in printed and "40 frames, 2 labelled" in printed
    result = json.loads((out / "metrics.json").read_text())
    assert result["frames"] == 40 and result["labels"] == [10, 25]
    assert result["frames_log"] == str(layout.frames_log)
    recorded, random = result["methods"]
    assert (recorded["method"], recorded["kind"], random["method"]) == ("recorded run", "method", "random")
    # the scores peak exactly on the labels: every metric is perfect, as the metrics compute it themselves
    assert recorded["precision"] == 1.0 and recorded["auc_roc"] == 1.0
    expected = metrics.evaluate_scores("x", _scores()[0], np.array(LABELS))
    auc = [recorded[f"auc_op@{d:g}"] for d in (1, 2, 3, 4)]
    assert auc == pytest.approx(list(expected.online.auc.values()))
    assert recorded["precision"] > random["precision"] and recorded["auc_roc"] > random["auc_roc"]
    with open(out / "scores.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [float(row["recorded run"]) for row in rows] == pytest.approx(_scores()[0].tolist(), rel=1e-5)
    assert [int(row["label"]) for row in rows if row["label"] == "1"] == [1, 1]
    assert (out / "online_precision.png").stat().st_size > 1000


def test_eval_run_level_is_the_recorded_level(tmp_path: Path, capsys) -> None:
    layout = _write_run(tmp_path / "run")
    out = tmp_path / "eval"
    assert (
        cli(
            [
                "eval",
                "--run",
                str(layout.root),
                "--labels",
                str(_labels(tmp_path)),
                "--out",
                str(out),
                "--signal",
                "level",
                "--tolerance",
                "0",
                "--no-plots",
            ]
        )
        == 0
    )
    recorded = json.loads((out / "metrics.json").read_text())["methods"][0]
    expected = metrics.evaluate_scores("x", _scores()[1], np.array(LABELS), tolerance=0)
    # three frames late, no tolerance: no hit in the top 2
    assert recorded["precision"] == expected.precision == 0.0
    assert recorded["auc_roc"] == pytest.approx(expected.auc_roc)
    assert not (out / "online_precision.png").exists()


def test_eval_run_errors_are_one_line(tmp_path: Path, capsys) -> None:
    labels = str(_labels(tmp_path))
    gap = _write_run(tmp_path / "gap", skip=5)
    assert cli(["eval", "--run", str(gap.root), "--labels", labels, "--no-plots"]) == 2
    assert f"{gap.frames_log}: frame 5 is missing" in capsys.readouterr().err
    assert cli(["eval", "--run", str(gap.root), "--bundle", "b", "--labels", labels]) == 2
    assert "--bundle run bundles and cannot go with it" in capsys.readouterr().err
    assert cli(["eval", "--labels", labels]) == 2
    assert "give --bundle DIR and --source VIDEO (or --run RUN_DIR" in capsys.readouterr().err
    old = tmp_path / "old"
    old.mkdir()
    (old / "frames.jsonl").write_text('{"frame": 0, "t": 0.0, "score": 0.5}\n')
    assert cli(["eval", "--run", str(old), "--labels", labels, "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "line 1: not a vismem run log" in err and len(err.strip().splitlines()) == 1


def test_bench_run_prints_the_recorded_stages(tmp_path: Path, capsys) -> None:
    layout = _write_run(tmp_path / "run", frames=10)
    assert cli(["bench", "--run", str(layout.root)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"recorded run: {layout.frames_log}, 10 frames")
    assert lines[1].split() == ["stage", "median", "p90", "max", "(ms)"]
    assert lines[2].split() == ["preprocess", "4.50", "8.10", "9.00"]  # 0..9 ms
    assert lines[3].split() == ["total", "14.50", "18.10", "19.00"]
    assert cli(["bench", "--run", str(layout.root), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 10 and result["skipped_lines"] == 0
    assert result["stages_ms"]["total"]["median"] == 14.5 and result["stages_ms"]["total"]["max"] == 19.0
    assert result["stages_ms"]["preprocess"]["p90"] == pytest.approx(8.1)


def test_bench_run_errors_are_one_line(tmp_path: Path, capsys) -> None:
    bad = _write_run(tmp_path / "bad", frames=3, latency={"total": "fast"})
    assert cli(["bench", "--run", str(bad.root)]) == 2
    assert "frame 0: latency_ms['total'] is 'fast', not milliseconds" in capsys.readouterr().err
    assert cli(["bench", "--run", str(bad.root), "--bundle", "b"]) == 2
    assert "takes no --bundle" in capsys.readouterr().err
    assert cli(["bench", "--run", str(tmp_path / "nowhere")]) == 2
    assert "cannot read run log" in capsys.readouterr().err


def test_demo_lists_the_events_the_log_records(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path / "run")
    assert demo.event_frames(layout) == []  # no events log (the run stopped before its first frame)
    with RecordLog(layout.events_log) as log:
        log.write(AuditRecord("link", -1, 1.8e9, {"state": "autopilot heard"}))
        log.write(EventRecord(30, 1.2, 0.9, 0.6, "level 0.60 >= 0.40", 1.8e9, "frame_000030.jpg"))
        log.write(EventRecord(101, 4.04, 0.8, 0.5, "level 0.50 >= 0.40", 1.8e9 + 3, None))  # its JPEG failed
    assert demo.event_frames(layout) == [30, 101]
