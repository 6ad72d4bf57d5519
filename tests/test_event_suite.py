"""``vismem eval --sequences DIR`` on a tiny sequence set: the table is the per-sequence numbers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vismem.core.errors import VismemError
from vismem.tools import evaluate, event_suite, sequences
from vismem.tools.cli import main as cli

#: The held-out sequences of the suite, at 120 frames, with their labelled frames.
HELD_OUT = {"hover_moving": [80], "yaw_orbit": [70]}
LABELS = {"aerial_survey": [80], **HELD_OUT}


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
    # Two held-out sequences, so that their mean is not either row.
    for name, labels in HELD_OUT.items():
        held = sequences.write_sequence(folder, name, frames=120, ground="textures", preflight_frames=40)
        assert held.sequence.role == "held-out" and held.sequence.label_frames == labels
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
        ("yaw_orbit", "held-out", "top-2 density"),
        ("yaw_orbit", "held-out", "top-2 density + preflight"),
        ("yaw_orbit", "held-out", "frame difference"),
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
        assert metrics["frames"] == 120 and metrics["labels"] == LABELS[row["sequence"]]
    held = json.loads((out / "hover_moving" / "metrics.json").read_text())
    preflight = held["preflight"]["top-2 density + preflight"]
    # 40 frames of footage: the first 32 learned, the last 8 held out for the threshold's calibration,
    # with the three blocks of 8 before them in turn
    assert (preflight["images"], preflight["held_out"], preflight["folds"]) == (32, 32, 4)
    assert not json.loads((out / "aerial_survey" / "metrics.json").read_text())["preflight"]


def test_held_out_mean_and_notes(suite) -> None:
    """Each mean row against the mean of the two held-out sequences' rows, by hand."""
    _, result, _ = suite
    means = result["held_out_mean"]
    assert [row["method"] for row in means] == [
        "top-2 density",
        "top-2 density + preflight",
        "frame difference",
    ]
    for mean in means:
        hover, yaw = (
            next(row for row in result["rows"] if row["sequence"] == name and row["method"] == mean["method"])
            for name in HELD_OUT
        )
        assert mean["sequences"] == 2 and (mean["sequence"], mean["role"]) == ("mean", "held-out")
        for delta in ("1", "2", "3"):
            assert mean["auc_op"][delta] == pytest.approx((hover["auc_op"][delta] + yaw["auc_op"][delta]) / 2)
        for key in ("found", "things", "false_per_minute", "events"):
            assert mean[key] == pytest.approx((hover[key] + yaw[key]) / 2), key
        delays = [
            row["median_delay_frames"] for row in (hover, yaw) if row["median_delay_frames"] is not None
        ]
        if delays:
            assert mean["median_delay_frames"] == pytest.approx(sum(delays) / len(delays))
        else:
            assert mean["median_delay_frames"] is None
    # the one tune sequence (aerial_survey, counted as tune): its means are its own rows
    tune_rows = [row for row in result["rows"] if row["role"] == "tune"]
    assert [row["method"] for row in result["tune_mean"]] == [row["method"] for row in tune_rows]
    for mean, row in zip(result["tune_mean"], tune_rows):
        assert (mean["sequence"], mean["role"], mean["sequences"]) == ("mean", "tune", 1)
        assert (mean["found"], mean["things"], mean["false_per_minute"]) == (
            row["found"],
            row["things"],
            row["false_per_minute"],
        )
    notes = " ".join(result["notes"])
    assert "aerial_survey: no role" in notes and "aerial_survey: no preflight" in notes
    assert "hover_moving" not in notes and "yaw_orbit" not in notes


def test_several_draws_pool_their_means(suite, small_bundle: Path, tmp_path: Path) -> None:
    """Two folders (draws at seeds 0 and 1): rows named FOLDER/NAME, each written under OUT/FOLDER/NAME;
    the seed-0 draw's rows are the single-folder suite's, and the held-out mean is over both draws."""
    _, single, _ = suite
    for seed in (0, 1):
        sequences.write_sequence(
            tmp_path / f"seed{seed}",
            "hover_moving",
            frames=120,
            ground="textures",
            seed=seed,
            preflight_frames=40,
        )
    out = tmp_path / "out"
    given = [str(tmp_path / "seed0"), str(tmp_path / "seed1")]
    common = ["--bundle", str(small_bundle), "--learn-epochs", "3", "--no-plots"]
    assert cli(["eval", "--sequences", *given, *common, "--out", str(out)]) == 0
    result = json.loads((out / "suite.json").read_text())
    rows = {(row["sequence"], row["method"]): row for row in result["rows"]}
    assert {name for name, _ in rows} == {"seed0/hover_moving", "seed1/hover_moving"}
    for draw in ("seed0", "seed1"):
        assert (out / draw / "hover_moving" / "metrics.json").is_file()
    for row in single["rows"]:
        if row["sequence"] == "hover_moving":
            assert rows["seed0/hover_moving", row["method"]] == {**row, "sequence": "seed0/hover_moving"}
    for mean in result["held_out_mean"]:
        pair = [rows[f"seed{seed}/hover_moving", mean["method"]] for seed in (0, 1)]
        assert mean["sequences"] == 2
        for key in ("found", "things", "false_per_minute"):
            assert mean[key] == pytest.approx((pair[0][key] + pair[1][key]) / 2), key
    assert "**seed1/hover_moving**" in (out / "suite.md").read_text()
    (tmp_path / "other").mkdir()
    with pytest.raises(VismemError, match="folders named seed0 more than once"):
        event_suite.read_draws([tmp_path / "seed0", tmp_path / "other" / ".." / "seed0"])


def test_found_cell_of_a_mean_row_has_two_decimals_and_the_share() -> None:
    row = event_suite.SuiteRow("mean", "held-out", "ours", {}, 7 / 3, 10 / 3, 0.0, None, None, 3.0, 3)
    assert event_suite.found_cell(row) == "2.33/3.33 (70%)"
    one = event_suite.SuiteRow("yaw_orbit", "held-out", "ours", {}, 2.0, 3.0, 0.0, None, None, 3.0)
    assert event_suite.found_cell(one) == "2/3"
    none = event_suite.SuiteRow("mean", "held-out", "ours", {}, 0.0, 0.0, 0.0, None, None, 0.0, 2)
    assert event_suite.found_cell(none) == "0.00/0.00"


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
    means = result["tune_mean"] + result["held_out_mean"]
    assert len(body) == len(result["rows"]) + len(means)
    for cells, row in zip(body, result["rows"] + means):
        bold = row["role"] == "held-out"
        mean_name = f"mean of {row['sequences']} {row['role']}"
        assert cells[0].startswith("**") == bold and (row["sequence"] in cells[0] or mean_name in cells[0])
        assert cells[2] == row["method"]
        assert [float(c) for c in cells[3:6]] == [round(row["auc_op"][d], 3) for d in ("1", "2", "3")]
        assert cells[6] == event_suite.found_cell(event_suite.SuiteRow(**row))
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
