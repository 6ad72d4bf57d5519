"""``vismem eval`` end to end on bikes.mp4 with the small bundles (global and local score modes), the
label format."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from media import sample_video

from vismem.core.errors import VismemError
from vismem.core.sources import open_source
from vismem.runtime.bundle import load_bundle
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.events import EventSignal
from vismem.runtime.loop import LoopOptions, OnlineLoop
from vismem.tools import evaluate, event_metrics, metrics
from vismem.tools import labels as label_files
from vismem.tools.cli import main as cli

BIKES_CUTS = [30, 76, 137, 187, 242]
PNG = b"\x89PNG\r\n\x1a\n"


def _labels(tmp_path: Path) -> Path:
    path = tmp_path / "bikes.labels.txt"
    path.write_text("# bikes.mp4: the hard cuts\n30\n76  # the street\n\n137\n187\n242\n")
    return path


def _valid_png(path: Path, min_width: int) -> None:
    assert path.read_bytes()[:8] == PNG
    image = cv2.imread(str(path))
    assert image is not None and image.shape[1] >= min_width and image.std() > 5  # decodes, not blank


@pytest.fixture(scope="module")
def bikes_eval(
    small_score_bundles: dict[str, Path], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict, str]:
    out = tmp_path_factory.mktemp("eval")
    labels = _labels(out)
    printed: list[str] = []
    args = evaluate.build_parser().parse_args(
        [
            "--bundle",
            str(small_score_bundles["global"]),
            "--bundle",
            str(small_score_bundles["top_k_density"]),
            "--bundle",
            str(small_score_bundles["nearest_cell"]),
            "--source",
            str(sample_video()),
            "--labels",
            str(labels),
            "--out",
            str(out / "run"),
            "--no-online",
            "--learn-frames",
            ":30",
            "--learn-epochs",
            "4",
            "--no-short-term",
            # a signal of the raw score alone (the default, local_rise, needs the score maps, which
            # scores.csv does not hold), so that the tests can replay the loop's detector from the CSV
            "--event-signal",
            "rise",
            "--threshold-k",
            "7",
        ]
    )
    result = evaluate.run_evaluation(args, out=printed.append)
    return out / "run", result, "\n".join(printed)


def test_table_has_our_method_ablations_local_modes_and_both_baselines(bikes_eval) -> None:
    out, result, printed = bikes_eval
    names = [row["method"] for row in result["methods"]]
    nearest = "nearest cell top-2 (64 ch)"
    assert names == [
        "ours",
        "ours w/o online",
        "ours w/o short-term",
        "top-2 density",
        "top-2 density w/o online",
        "top-2 density w/o short-term",
        nearest,
        f"{nearest} w/o online",
        f"{nearest} w/o short-term",
        "frame difference",
        "random",
    ]
    for name in names:
        assert name in printed
    assert result["frames"] == 250 and result["labels"] == BIKES_CUTS
    for row in result["methods"]:
        for key in ("auc_op@1", "auc_op@2", "auc_op@3", "auc_op@4", "precision", "auc_roc"):
            assert 0.0 <= row[key] <= 1.0, (row["method"], key)
        assert len(row["curves"]["x"]) == 200 and row["curves"]["x"][-1] == 1.0
    saved = json.loads((out / "metrics.json").read_text())
    assert [row["method"] for row in saved["methods"]] == names
    assert saved["short_term"]["ours"]["images"] == 30
    # The same learning and writes: only the score differs, so the local rows' scores differ from ours.
    with open(out / "scores.csv", newline="") as handle:
        columns = list(zip(*csv.reader(handle)))
    scores = {column[0]: np.array(column[1:], dtype=float) for column in columns}
    assert min(np.abs(scores["ours"] - scores[name]).max() for name in ("top-2 density", nearest)) > 0.01


def test_the_method_finds_the_cuts_and_frame_difference_does_too(bikes_eval) -> None:
    _, result, _ = bikes_eval
    rows = {row["method"]: row for row in result["methods"]}
    # docs/design.md section 7: the cuts are easy, for the memory and for frame difference alike.
    assert rows["ours"]["auc_op@2"] > 0.9
    assert rows["frame difference"]["auc_op@2"] > 0.9
    assert rows["ours"]["auc_op@2"] > rows["random"]["auc_op@2"] + 0.2
    assert result["events"]["ours"], "the threshold policy fired no event on the cuts"


def test_pngs_and_scores_csv_are_written(bikes_eval) -> None:
    out, _, _ = bikes_eval
    _valid_png(out / "online_precision.png", 600)
    _valid_png(out / "timeline.png", 800)
    lines = (out / "scores.csv").read_text().splitlines()
    assert lines[0].split(",")[:3] == ["frame", "label", "ours"]
    assert len(lines) == 251
    assert [int(line.split(",")[0]) for line in lines[1:] if line.split(",")[1] == "1"] == BIKES_CUTS


def test_vismem_eval_command_no_online_without_plots(small_bundle: Path, tmp_path: Path, capsys) -> None:
    labels = _labels(tmp_path)
    code = cli(
        [
            "eval",
            "--bundle",
            str(small_bundle),
            "--source",
            str(sample_video()),
            "--labels",
            str(labels),
            "--out",
            str(tmp_path / "out"),
            "--no-online",
            "--no-plots",
            "--max-frames",
            "100",
            "--signal",
            "level",
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "top-2 density w/o online" in printed and "frame difference" in printed and "random" in printed
    assert "labelled frame(s) past frame 99 dropped" in printed
    result = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert result["frames"] == 100 and result["labels"] == [30, 76]
    assert not (tmp_path / "out" / "timeline.png").exists()
    # --signal level: every row, ablation and baselines too, is ranked on the loop's event signal,
    # not on a running mean: the default local_rise of the memory's scored cells for the bundle's rows
    # (by hand: the loop again, and the read-only memory of the ablation), the rise of the score for
    # the baselines, which have no cells
    with open(tmp_path / "out" / "scores.csv", newline="") as handle:
        columns = {column[0]: np.array(column[1:], dtype=float) for column in zip(*csv.reader(handle))}
    rows = {row["method"]: row for row in result["methods"]}
    bundle = load_bundle(small_bundle)
    loop, frozen = OnlineLoop(bundle), MemoryEngine(bundle, bundle.initial_state())
    source = open_source(str(sample_video()))
    loop_levels, frozen_cells = [], []
    for frame, _ in zip(source, range(100)):
        loop_levels.append(loop.process(frame).level)
        frozen_cells.append(bundle.scored_cells(frozen.read(loop.recent_features[-1]).score_map))
    source.close()
    loop.close()
    frozen_levels = EventSignal().replay(list(columns["top-2 density w/o online"]), frozen_cells)
    assert not np.allclose(frozen_levels, EventSignal("rise").replay(columns["top-2 density w/o online"]))
    by_hand = {
        "top-2 density": loop_levels,
        "top-2 density w/o online": frozen_levels,
        "frame difference": EventSignal("rise").replay(columns["frame difference"]),
        "random": EventSignal("rise").replay(columns["random"]),
    }
    for name, levels in by_hand.items():
        want = metrics.evaluate_scores(name, np.asarray(levels), np.array([30, 76]), tolerance=1).auc_roc
        assert rows[name]["auc_roc"] == pytest.approx(want, abs=1e-9), name


def test_usage_errors_are_one_line(small_bundle: Path, tmp_path: Path, capsys) -> None:
    labels = _labels(tmp_path)
    code = cli(
        [
            "eval",
            "--bundle",
            str(small_bundle),
            "--source",
            str(sample_video()),
            "--labels",
            str(labels),
            "--no-short-term",
            "--no-plots",
        ]
    )
    assert code == 2 and "--learn-frames or --state" in capsys.readouterr().err
    bad = tmp_path / "bad.txt"
    bad.write_text("30\nthirty\n")
    code = cli(
        [
            "eval",
            "--bundle",
            str(small_bundle),
            "--source",
            str(sample_video()),
            "--labels",
            str(bad),
            "--no-plots",
        ]
    )
    assert code == 2 and "line 2" in capsys.readouterr().err


# ------------------------------------------------------------------------------ label files


def test_label_format_comments_blank_lines_and_ranges(tmp_path: Path) -> None:
    text = "# header\n\n10\n  12 # trailing comment\n20-22\n10\n"
    np.testing.assert_array_equal(label_files.parse_labels(text), [10, 12, 20, 21, 22])
    path = tmp_path / "labels.txt"
    label_files.write_labels(path, [5, 3, 3], comment="made by a test\nsecond line")
    assert path.read_text() == "# made by a test\n# second line\n3\n5\n"
    np.testing.assert_array_equal(label_files.read_labels(path), [3, 5])
    for bad in ("", "# only comments\n", "-3\n", "1.5\n", "9-4\n"):
        with pytest.raises(VismemError):
            label_files.parse_labels(bad)


def test_frame_difference_is_mean_absolute_difference() -> None:
    a = np.zeros((4, 4, 3), np.uint8)
    b = a.copy()
    b[0, 0] = 255
    assert evaluate.frame_difference(None, a) == 0.0
    assert evaluate.frame_difference(a, b) == pytest.approx(255 * 3 / 48)


def test_base_install_evaluates_without_matplotlib(
    torch_free_python: Path, small_bundle: Path, tmp_path: Path
) -> None:
    import subprocess

    script = torch_free_python.parent / "vismem"
    labels = _labels(tmp_path)
    common = [
        str(script),
        "eval",
        "--bundle",
        str(small_bundle),
        "--source",
        str(sample_video()),
        "--labels",
        str(labels),
        "--out",
        str(tmp_path / "out"),
        "--max-frames",
        "80",
    ]
    missing = subprocess.run(common, capture_output=True, text=True)
    assert missing.returncode == 2 and missing.stderr.strip().count("\n") == 0
    assert "matplotlib" in missing.stderr and "--no-plots" in missing.stderr
    done = subprocess.run([*common, "--no-plots"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "frame difference" in done.stdout and (tmp_path / "out" / "metrics.json").is_file()


# ------------------------------------------------------------------------------ event stream


def test_event_stream_rows_are_the_loops_events_against_the_labels(bikes_eval) -> None:
    out, result, printed = bikes_eval
    stream = result["event_stream"]
    assert (stream["within_frames"], stream["early_frames"], stream["fps"]) == (3, 1, 25.0)
    runs = ["ours", "top-2 density", "nearest cell top-2 (64 ch)"]
    names = [row["method"] for row in stream["rows"]]
    assert names == runs + [evaluate.matched_baseline_name(name) for name in runs]
    assert stream["table"] in printed
    rows = {row["method"]: row for row in stream["rows"]}
    for name in runs:
        assert stream["policies"][name]["policy"] == "threshold"
        policy = stream["policies"][name]
        assert (policy["signal"], policy["threshold_source"], policy["min_gap_s"], policy["rule"]) == (
            "rise",
            "adaptive",
            1.0,
            "pooled",
        )
        assert result["settings"]["threshold_rule"] == "pooled"
        # The rows are the metric of the events the loop fired, at the run's settings.
        threshold = result["settings"]["thresholds"][name]
        assert policy["threshold"] == threshold and threshold is not None and threshold > 0.0  # not 0.0
        expected = event_metrics.event_stream(
            name, result["events"][name], BIKES_CUTS, 25.0, 250, threshold=threshold
        )
        assert rows[name] == expected.row()
    assert rows["ours"]["found"] >= 3, rows["ours"]  # the cuts are easy (test above)


def test_loop_events_replay_and_frame_difference_matches_their_rate(bikes_eval) -> None:
    out, result, _ = bikes_eval
    with open(out / "scores.csv", newline="") as handle:
        columns = list(zip(*csv.reader(handle)))
    scores = {column[0]: np.array(column[1:], dtype=float) for column in columns}
    times = np.arange(250) / 25.0
    # the fixture's settings: no calibration, the online threshold
    options = LoopOptions(min_gap_s=1.0, signal="rise", threshold_k=7.0)
    # The loop's events are its own detector on the same raw scores (here as the CSV has them).
    replayed = event_metrics.detector_events(scores["ours"], times, options, "global")
    assert replayed == result["events"]["ours"]
    baseline = {row["method"]: row for row in result["event_stream"]["rows"]}[
        evaluate.matched_baseline_name("ours")
    ]
    matched = event_metrics.matched_rate(
        scores["frame difference"], times, options, len(result["events"]["ours"])
    )
    assert baseline["event_frames"] == list(matched.events)
    assert baseline["threshold"] == pytest.approx(matched.threshold, rel=1e-5)
    assert abs(baseline["events"] - len(result["events"]["ours"])) <= 1


def test_preflight_rows_learn_the_footage_first(small_bundle: Path, tmp_path: Path) -> None:
    labels = _labels(tmp_path)
    printed: list[str] = []
    args = evaluate.build_parser().parse_args(
        [
            "--bundle",
            str(small_bundle),
            "--source",
            str(sample_video()),
            "--labels",
            str(labels),
            "--out",
            str(tmp_path / "out"),
            "--preflight",
            f"{sample_video()}:0:30",
            "--learn-epochs",
            "3",
            "--max-frames",
            "100",
            "--no-plots",
        ]
    )
    outcome = evaluate.evaluate_video(args, out=printed.append)
    name, twin = "top-2 density", evaluate.preflighted_name("top-2 density")
    assert outcome.run_names == [name, twin]
    methods = [row["method"] for row in outcome.result["methods"]]
    assert methods == [name, twin, "frame difference", "random"]
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    # 30 frames: the first 24 learned, the last 20 % (6) held out for the threshold's calibration,
    # and in turn the three blocks of 6 before them (each after learning the frames before it)
    preflight = saved["preflight"][twin]
    assert preflight["images"] == 24 and (preflight["held_out"], preflight["folds"]) == (24, 4)
    assert preflight["frames"] == [0, 30] and preflight["fold_seconds"] > 0
    assert name not in saved["preflight"]
    line = next(line for line in printed if line.startswith(f"{twin}: preflight learning on "))
    assert "; calibrated on 24 held-out frames in 4 folds (" in line
    # The same frames, a memory that has seen the first 30: those frames score lower after preflight.
    with open(tmp_path / "out" / "scores.csv", newline="") as handle:
        columns = {column[0]: np.array(column[1:], dtype=float) for column in zip(*csv.reader(handle))}
    assert columns[twin][1:30].mean() < columns[name][1:30].mean()
    stream_names = [stream.name for stream in outcome.streams]
    assert stream_names == [
        name,
        twin,
        evaluate.matched_baseline_name(name),
        evaluate.matched_baseline_name(twin),
    ]


def test_preflight_footage_forms(tmp_path: Path) -> None:
    video = str(sample_video())
    assert evaluate.parse_preflight(video) == evaluate.PreflightFootage(video, None)
    assert evaluate.parse_preflight(f"{video}:10:") == evaluate.PreflightFootage(video, (10, None))
    assert evaluate.parse_preflight(video, (0, 40)).frames == (0, 40)
    with pytest.raises(VismemError, match="already names frames"):
        evaluate.parse_preflight(f"{video}:0:30", (0, 40))
    with pytest.raises(VismemError, match="no such video"):
        evaluate.parse_preflight(str(tmp_path / "missing.mp4:0:30"))
    odd = tmp_path / "a:1:2"  # a file whose own name looks like a range is taken as it is
    odd.write_bytes(b"")
    assert evaluate.parse_preflight(str(odd)) == evaluate.PreflightFootage(str(odd), None)


def test_detector_flags_reach_the_loop_and_its_events(small_bundle: Path, tmp_path: Path) -> None:
    """eval takes run's detector flags (tools.run.add_detector_arguments): the run's loop gets them,
    and its events are that detector replayed over the logged scores."""
    args = evaluate.build_parser().parse_args(
        [
            "--bundle",
            str(small_bundle),
            "--source",
            str(sample_video()),
            "--labels",
            str(_labels(tmp_path)),
            "--out",
            str(tmp_path / "out"),
            "--max-frames",
            "80",
            "--no-plots",
            "--event-signal",
            "max",
            "--smooth",
            "2",
            "--threshold-k",
            "2.5",
            "--rearm",
            "0.25",
            "--min-gap",
            "0.4",
            "--budget",
            "7",
        ]
    )
    outcome = evaluate.evaluate_video(args, out=lambda line: None)
    policy = outcome.result["event_stream"]["policies"]["top-2 density"]
    assert policy["signal"] == "max2" and policy["k"] == 2.5 and policy["rearm"] == 0.25
    assert policy["min_gap_s"] == 0.4 and policy["budget_per_minute"] == 7
    with open(tmp_path / "out" / "scores.csv", newline="") as handle:
        columns = {column[0]: np.array(column[1:], dtype=float) for column in zip(*csv.reader(handle))}
    options = LoopOptions(
        signal="max", smoothing_frames=2, threshold_k=2.5, rearm=0.25, min_gap_s=0.4, budget_per_minute=7
    )
    times = np.arange(80) / 25.0
    key = load_bundle(small_bundle).score_key
    expected = event_metrics.detector_events(columns["top-2 density"], times, options, key)
    assert outcome.result["events"]["top-2 density"] == expected
    default = event_metrics.detector_events(columns["top-2 density"], times, LoopOptions(signal="rise"), key)
    assert expected != default  # the flags changed what fired
