"""``vismem eval --sequences DIR`` on a tiny sequence set: the table is the per-sequence numbers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vismem.core.errors import VismemError
from vismem.tools import evaluate, event_suite, sequences
from vismem.tools.cli import main as cli


@pytest.fixture(scope="module")
def suite(small_bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, str]:
    root = tmp_path_factory.mktemp("suite")
    folder = root / "sequences"
    # A json of the older kind (no role, no preflight) and a held-out one with its preflight clip.
    sequences.write_sequence(folder, "aerial_survey", frames=120, ground="textures", preflight_frames=40)
    legacy = json.loads((folder / "aerial_survey.json").read_text())
    for key in ("role", "preflight"):
        legacy.pop(key)
    (folder / "aerial_survey.json").write_text(json.dumps(legacy))
    held = sequences.write_sequence(
        folder, "hover_moving", frames=120, ground="textures", preflight_frames=40
    )
    assert held["role"] == "held-out" and held["label_frames"] == [80]
    out = root / "out"
    code = cli(
        [
            "eval",
            "--sequences",
            str(folder),
            "--bundle",
            str(small_bundle),
            "--out",
            str(out),
            "--learn-epochs",
            "3",
            "--no-plots",
        ]
    )
    assert code == 0
    return out, json.loads((out / "suite.json").read_text()), (out / "suite.md").read_text()


def test_rows_are_the_per_sequence_metrics(suite) -> None:
    out, result, _ = suite
    keys = [(row["sequence"], row["role"], row["method"]) for row in result["rows"]]
    assert keys == [
        ("aerial_survey", "tune", "top-2 density"),
        ("aerial_survey", "tune", "frame difference"),
        ("hover_moving", "held-out", "top-2 density"),
        ("hover_moving", "held-out", "top-2 density + preflight"),
        ("hover_moving", "held-out", "frame difference"),
    ]
    for row in result["rows"]:
        metrics = json.loads((out / row["sequence"] / "metrics.json").read_text())
        method = next(m for m in metrics["methods"] if m["method"] == row["method"])
        assert row["auc_op"] == {d: method[f"auc_op@{d}"] for d in ("1", "2", "3")}
        stream_name = row["method"]
        if row["method"] == "frame difference":  # at the first run's event rate
            stream_name = "frame difference @ top-2 density rate"
        stream = next(s for s in metrics["event_stream"]["rows"] if s["method"] == stream_name)
        assert (row["found"], row["things"], row["events"]) == (
            stream["found"],
            stream["things"],
            stream["events"],
        )
        assert row["false_per_minute"] == pytest.approx(stream["false_per_minute"], abs=1e-4)
        assert row["median_delay_frames"] == stream["median_delay_frames"]
        assert metrics["frames"] == 120 and metrics["labels"] == [80]
    held = json.loads((out / "hover_moving" / "metrics.json").read_text())
    preflight = held["preflight"]["top-2 density + preflight"]
    # 40 frames of footage: the first 32 learned, the last 8 held out for the threshold's calibration.
    assert (preflight["images"], preflight["held_out"]) == (32, 8)
    assert not json.loads((out / "aerial_survey" / "metrics.json").read_text())["preflight"]


def test_held_out_mean_and_notes(suite) -> None:
    _, result, _ = suite
    held = [row for row in result["rows"] if row["role"] == "held-out"]
    means = result["held_out_mean"]
    assert [row["method"] for row in means] == [row["method"] for row in held]
    for mean, row in zip(means, held):  # one held-out sequence: its mean is itself
        assert mean["sequences"] == 1 and mean["auc_op"] == row["auc_op"] and mean["found"] == row["found"]
        assert mean["false_per_minute"] == pytest.approx(row["false_per_minute"])
    notes = " ".join(result["notes"])
    assert "aerial_survey: no role" in notes and "aerial_survey: no preflight" in notes
    assert "hover_moving" not in notes


def test_markdown_table_shows_the_same_numbers(suite) -> None:
    _, result, table = suite
    lines = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line]
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    assert header == [
        "sequence",
        "role",
        "method",
        "AUC-OP d=1",
        "AUC-OP d=2",
        "AUC-OP d=3",
        "found within 3",
        "false/min",
        "median delay",
    ]
    body = [[cell.strip() for cell in line.strip("|").split("|")] for line in lines[1:]]
    assert len(body) == len(result["rows"]) + len(result["held_out_mean"])
    for cells, row in zip(body, result["rows"] + result["held_out_mean"]):
        bold = row["role"] == "held-out"
        assert cells[0].startswith("**") == bold and (row["sequence"] in cells[0] or "mean of 1" in cells[0])
        assert cells[2] == row["method"]
        assert [float(c) for c in cells[3:6]] == [round(row["auc_op"][d], 3) for d in ("1", "2", "3")]
        assert cells[6] == f"{row['found']:g}/{row['things']:g}"
        assert float(cells[7]) == round(row["false_per_minute"], 2)
        if row["median_delay_frames"] is None:
            assert cells[8] == "-"
        else:
            assert cells[8].startswith(f"{row['median_delay_frames']:g} fr")
    assert "note: aerial_survey: no role" in table


def test_bad_sequence_folders_are_one_line(tmp_path: Path, small_bundle: Path) -> None:
    with pytest.raises(VismemError, match="no \\*.json"):
        event_suite.read_sequences(tmp_path)
    (tmp_path / "x.json").write_text(json.dumps({"video": "gone.mp4", "labels": "gone.txt"}))
    with pytest.raises(VismemError, match="video gone.mp4 not found"):
        event_suite.read_sequences(tmp_path)
    (tmp_path / "x.json").write_text(json.dumps({"video": str(tmp_path / "x.json"), "role": "final"}))
    with pytest.raises(VismemError, match="role must be one of"):
        event_suite.read_sequences(tmp_path)
    given = ["--sequences", str(tmp_path), "--bundle", str(small_bundle), "--source", "a.mp4"]
    with pytest.raises(VismemError, match="drop --source"):
        evaluate.check_mode(evaluate.build_parser().parse_args(given))
