"""Short-term learning (paper section V-B): `vismem learn` and vismem.runtime.learning, on real footage.

bikes.mp4 (250 frames) has hard cuts at frames 30, 76, 137, 187 and 242, so frames 0-29 are
one scene and frame 100 is another.
"""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from media import sample_video
from signal_oracle import local_rise_levels

from vismem.core.errors import VismemError
from vismem.core.progress import ProgressBar
from vismem.runtime.bundle import load_bundle
from vismem.runtime.calibration import DEFAULT_K, ScoreCalibration
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.events import DEFAULT_SIGNAL_CELLS, DEFAULT_WARMUP, EventSignal
from vismem.runtime.learning import (
    EpochResult,
    LearnReport,
    calibrate,
    encode_frames,
    fold_blocks,
    improved,
    preflight_learning,
    short_term_learning,
    split_holdout,
)
from vismem.runtime.records import read_records
from vismem.runtime.state import MemoryState, load_state, save_state
from vismem.tools.cli import main as cli_main
from vismem.tools.learn import parse_frames


@pytest.fixture(scope="module")
def bundle(small_bundle: Path):
    return load_bundle(small_bundle)


@pytest.fixture(scope="module")
def video() -> Path:
    return sample_video("bikes.mp4")


@pytest.fixture(scope="module")
def segment(bundle, video) -> list[np.ndarray]:
    """Frames 0-39, every 2nd (20 images; the first scene and the start of the second)."""
    return encode_frames(bundle, video, frame_range=(0, 40), every=2)


class RecordingProgress:
    """A progress factory that records its bars instead of drawing them."""

    def __init__(self) -> None:
        self.bars: list[dict] = []

    def __call__(self, total, label):
        record = {"total": total, "label": label, "count": 0, "postfix": {}, "closed": False}
        self.bars.append(record)

        class Bar:
            def update(self, n=1, **postfix):
                record["count"] += n
                record["postfix"].update(postfix)

            def close(self):
                record["closed"] = True

        return Bar()


def learn(bundle, features, **kwargs) -> tuple[LearnReport, MemoryEngine]:
    memory = MemoryEngine(bundle, bundle.initial_state())
    return short_term_learning(bundle, memory, features, **kwargs), memory


# ------------------------------------------------------------------------------------ library


def test_encode_frames_encodes_each_selected_frame_once(bundle, video, segment) -> None:
    assert len(segment) == 20
    assert all(
        feature.shape == (1, *bundle.feature_shape) and feature.dtype == np.float32 for feature in segment
    )
    assert not np.shares_memory(segment[0], segment[1])  # copies, not the encoder's buffer
    progress = RecordingProgress()
    tail = encode_frames(bundle, video, frame_range=(30, 36), every=3, progress=progress)
    assert len(tail) == 2  # frames 30 and 33
    assert progress.bars == [{"total": 2, "label": "encoding", "count": 2, "postfix": {}, "closed": True}]
    assert len(encode_frames(bundle, video, frame_range=(0, 40), limit=3)) == 3


def test_error_falls_and_early_stopping_keeps_the_best_epoch(bundle, segment) -> None:
    progress = RecordingProgress()
    epochs: list[EpochResult] = []
    report, memory = learn(
        bundle, segment, max_epochs=20, patience=3, progress=progress, on_epoch=epochs.append
    )
    print("errors per epoch:", [f"{e:.3g}" for e in report.errors], "best", report.best_epoch)
    assert report.images == 20 and report.max_epochs == 20 and report.patience == 3
    assert report.stopped_early and report.epochs < 20
    assert report.epochs == report.best_epoch + 3  # stopped exactly `patience` epochs after the best
    assert all(np.isfinite(report.errors)) and 0 < report.errors[0] < 1
    assert report.best_error < 0.1 * report.errors[0]  # the memory learned the images
    # no later epoch beat the kept one by the rule's margin (smaller gains are not kept)
    assert not any(improved(error, report.best_error) for error in report.errors[report.best_epoch :])
    assert report.best_error <= min(report.errors[: report.best_epoch])
    assert len(report.scores) == report.epochs and report.scores[report.best_epoch - 1] < report.scores[0]
    assert [e.epoch for e in epochs] == list(range(1, report.epochs + 1))
    assert [e.best for e in epochs].count(True) >= 2 and epochs[report.best_epoch - 1].best
    assert not any(e.best for e in epochs[report.best_epoch :])
    # One bar per epoch, each over every image's write and read.
    assert [bar["label"] for bar in progress.bars] == [f"epoch {e}/20" for e in range(1, report.epochs + 1)]
    assert all(bar["count"] == bar["total"] == 40 and bar["closed"] for bar in progress.bars)
    # The engine ends holding the best epoch's memory, not the last one's: rerunning exactly
    # up to the best epoch gives the same state.
    if report.best_epoch != report.epochs:
        _, rerun = learn(bundle, segment, max_epochs=report.best_epoch, patience=report.epochs)
        learned, expected = memory.state(), rerun.state()
        np.testing.assert_allclose(
            learned.memory, expected.memory, rtol=0, atol=1e-5 * np.abs(expected.memory).max()
        )
        np.testing.assert_allclose(learned.usage, expected.usage, atol=1e-6)


def test_the_kept_memory_is_judged_by_its_own_recall_of_every_frame(bundle, video) -> None:
    """Footage is runs of alike frames: each write mostly replaces its predecessor's cube, so a read
    straight after each write recalls every frame while the epoch's end has lost early ones. The
    error is the end-of-epoch memory's recall, and learning goes on until that memory knows every
    learned frame (judged straight after each write: frame 2 left at 0.10, the mean 0.027)."""
    features = encode_frames(bundle, video, frame_range=(0, 16))
    report, memory = learn(bundle, features)
    recalled = [memory.read(x) for x in features]
    scores = np.array([read.score for read in recalled])
    print("recall scores:", np.round(scores, 4), "epochs", report.epochs, "best", report.best_epoch)
    assert scores.max() < 0.06 and scores.mean() < 0.015
    squared = np.mean(
        [np.mean(np.square(x - read.readout, dtype=np.float64)) for x, read in zip(features, recalled)]
    )
    energy = np.mean([np.mean(np.square(x, dtype=np.float64)) for x in features])
    assert report.best_error == pytest.approx(squared / energy, rel=1e-6)
    assert report.scores[report.best_epoch - 1] == pytest.approx(scores.mean(), rel=1e-5, abs=1e-9)


def test_patience(bundle, segment) -> None:
    impatient, _ = learn(bundle, segment, max_epochs=20, patience=1)
    patient, _ = learn(bundle, segment, max_epochs=20, patience=3)
    assert impatient.stopped_early and impatient.epochs == impatient.best_epoch + 1
    assert impatient.epochs <= patient.epochs
    assert impatient.errors == patient.errors[: impatient.epochs]  # same trajectory, cut earlier
    limited, _ = learn(bundle, segment[:4], max_epochs=2, patience=3)
    assert limited.epochs == 2 and not limited.stopped_early and "epoch limit" in limited.reason


def test_improvement_needs_more_than_rounding_noise() -> None:
    assert improved(0.5, float("inf"))
    assert improved(0.4, 0.5) and not improved(0.5, 0.5) and not improved(0.6, 0.5)
    assert not improved(0.5 * (1 - 1e-8), 0.5)  # below the relative tolerance
    assert not improved(1e-14, 5e-14)  # both are perfect recall: no improvement


def test_bad_arguments(bundle, segment) -> None:
    memory = MemoryEngine(bundle, bundle.initial_state())
    with pytest.raises(VismemError, match="epoch limit"):
        short_term_learning(bundle, memory, segment, max_epochs=0)
    with pytest.raises(VismemError, match="patience"):
        short_term_learning(bundle, memory, segment, patience=0)
    with pytest.raises(VismemError, match="at least one image"):
        short_term_learning(bundle, memory, [])
    with pytest.raises(VismemError, match="shape"):
        short_term_learning(bundle, memory, [np.zeros((1, 3, 4, 4), np.float32)])


def test_learned_scene_becomes_uninteresting_and_another_scene_does_not(bundle, video, tmp_path) -> None:
    features = encode_frames(bundle, video, frame_range=(0, 30))
    report, memory = learn(bundle, features, max_epochs=8, patience=3)
    path = tmp_path / "learned.npz"
    save_state(path, memory.state())
    learned_state = load_state(path)
    bundle.check_state(learned_state, path)  # fits the bundle

    (other,) = encode_frames(bundle, video, frame_range=(100, 101))
    # What `run` does with the state: a fresh engine, reading (scoring) only.
    learned = MemoryEngine(bundle, learned_state)
    initial = MemoryEngine(bundle, bundle.initial_state())
    probes = [0, 10, 20, 29]
    learned_scores = [learned.read(features[i]).score for i in probes]
    initial_scores = [initial.read(features[i]).score for i in probes]
    other_learned, other_initial = learned.read(other).score, initial.read(other).score
    print(f"{report.epochs} epochs, errors {[f'{e:.3g}' for e in report.errors]}")
    print(f"learned frames {probes}: {learned_scores} (initial memory {initial_scores})")
    print(f"frame 100: {other_learned:.3f} (initial memory {other_initial:.3f})")
    for after, before in zip(learned_scores, initial_scores):
        assert after < 0.5 * before  # learning made the scene uninteresting
    # A different scene stays interesting: well above every learned frame (N = 20 cubes hold 30
    # images, so not every one is recalled exactly).
    assert other_learned > 2 * max(learned_scores)
    assert other_learned > 0.5 * other_initial


# --------------------------------------------------------------------------------- command line


def test_cli_learns_a_video_range(small_bundle, video, tmp_path, capsys) -> None:
    out = tmp_path / "sub" / "learned.npz"
    args = ["learn", "--bundle", str(small_bundle), "--source", str(video), "--frames", ":30", "--every", "3"]
    assert cli_main([*args, "--state", str(out), "--epochs", "6"]) == 0
    stdout = capsys.readouterr().out
    state = load_state(out)
    load_bundle(small_bundle).check_state(state, out)
    assert "starting from the bundle's initial memory" in stdout
    assert "encoded 10 images" in stdout
    epoch_lines = [line for line in stdout.splitlines() if line.startswith("epoch ")]
    assert (
        epoch_lines
        and epoch_lines[0].startswith("epoch 1/6: read-back error ")
        and "(best)" in epoch_lines[0]
    )
    assert all("mean score" in line for line in epoch_lines) and len(epoch_lines) <= 6
    assert "learned 10 images in" in stdout and "best epoch" in stdout
    assert ("early stop" in stdout) != ("epoch limit" in stdout)
    assert stdout.rstrip().endswith(f"wrote state {out}")

    # An existing state of this bundle is the starting point, unless --fresh.
    assert cli_main([*args, "--state", str(out), "--epochs", "2", "--quiet"]) == 0
    quiet = capsys.readouterr().out
    assert "epoch 1/" not in quiet and "learned 10 images" in quiet and "wrote state" in quiet
    assert cli_main([*args, "--state", str(out), "--epochs", "1"]) == 0
    assert f"starting from the existing state {out}" in capsys.readouterr().out
    assert cli_main([*args, "--state", str(out), "--epochs", "1", "--fresh"]) == 0
    assert "starting from the bundle's initial memory" in capsys.readouterr().out


def test_cli_learns_a_folder_and_replaces_an_unusable_state(small_bundle, video, tmp_path, capsys) -> None:
    folder = tmp_path / "uninteresting"
    folder.mkdir()
    capture = cv2.VideoCapture(str(video))
    for index in range(4):
        ok, image = capture.read()
        assert ok
        cv2.imwrite(str(folder / f"frame{index}.png"), image)
    capture.release()
    out = tmp_path / "learned.npz"
    save_state(
        out, MemoryState(np.zeros((3, 2, 2, 2), np.float32), np.zeros(3, np.float32))
    )  # another bundle's
    argv = [
        "learn",
        "--bundle",
        str(small_bundle),
        "--source",
        str(folder),
        "--state",
        str(out),
        "--epochs",
        "2",
    ]
    assert cli_main(argv) == 0
    captured = capsys.readouterr()
    assert "is not usable" in captured.err and "starting from the bundle's initial memory" in captured.out
    assert "encoded 4 images" in captured.out
    load_bundle(small_bundle).check_state(load_state(out), out)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"--bundle": "missing-bundle"}, "bundle folder not found"),
        ({"--source": "no-such-video.mp4"}, "no such file"),
        ({"--source": "empty"}, "no images"),
        ({"--source": "broken.mp4"}, "could not decode"),
        ({"--frames": "30"}, "START:STOP"),
        ({"--frames": "a:b"}, "whole frame numbers"),
        ({"--frames": "20:10"}, "START < STOP"),
        ({"--frames": "5000:"}, "no frame there"),
        ({"--epochs": "0"}, "--epochs must be >= 1"),
        ({"--every": "0"}, "--every must be >= 1"),
        ({"--epochs": "many"}, "invalid int"),
        ({"--state": None}, "required: --state"),
        ({"--state": "."}, "is a folder"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(small_bundle, video, tmp_path, capsys, change, message) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "broken.mp4").write_bytes(b"not a video at all")
    options = {"--bundle": str(small_bundle), "--source": str(video), "--state": "out.npz", "--frames": ":4"}
    options.update(change)
    argv = ["learn"]
    for flag, value in options.items():
        if value is not None:
            path_like = flag in ("--bundle", "--source", "--state") and value not in (
                str(small_bundle),
                str(video),
            )
            argv += [flag, str(tmp_path / value) if path_like else value]
    assert cli_main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vismem learn: error: ") and message in lines[0], (
        captured.err
    )
    assert not (tmp_path / "out.npz").exists()


def test_parse_frames() -> None:
    assert parse_frames(":150") == (0, 150)
    assert parse_frames("30:") == (30, None)
    assert parse_frames("30:76") == (30, 76)
    assert parse_frames(":") == (0, None)
    for bad in ("150", "x:", "-1:5", "5:5", "1.5:3"):
        with pytest.raises(VismemError):
            parse_frames(bad)


def test_learning_stays_torch_free() -> None:
    code = (
        "import sys, vismem.tools.learn, vismem.runtime.learning, vismem.core.progress; "
        "bad = [m for m in sys.modules"
        " if m.split('.')[0] == 'torch' or m.startswith(('vismem.models', 'vismem.export'))]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------------------------ progress


def test_progress_bar_on_a_terminal_redraws_in_place_and_erases_itself() -> None:
    stream = io.StringIO()
    bar = ProgressBar(4, "epoch 1/3", stream=stream, tty=True, refresh=0)
    for _ in range(4):
        bar.update(error=0.5)
    bar.close()
    text = stream.getvalue()
    assert "\n" not in text and text.count("\r") >= 5
    assert "epoch 1/3 [" in text and "4/4" in text and "error=0.5" in text
    assert text.endswith("\r") and text.rstrip("\r").split("\r")[-1].strip() == ""


def test_progress_bar_in_a_log_writes_periodic_lines_only_for_long_jobs() -> None:
    quick = io.StringIO()
    bar = ProgressBar(3, "encoding", stream=quick, tty=False)
    for _ in range(3):
        bar.update()
    bar.close()
    assert quick.getvalue() == ""  # finished before the first interval: nothing in the log
    slow = io.StringIO()
    bar = ProgressBar(None, "encoding", stream=slow, tty=False, interval=0)
    bar.update()
    bar.update(2)
    bar.close()
    lines = slow.getvalue().splitlines()
    assert "\r" not in slow.getvalue() and len(lines) == 3 and lines[-1].startswith("encoding 3 ")
    silent = io.StringIO()
    bar = ProgressBar(2, "x", stream=silent, tty=True, enabled=False)
    bar.update()
    bar.close()
    assert silent.getvalue() == ""


# ------------------------------------------------------------------------------------ calibration


def test_a_calibration_needs_two_frames_in_a_row(bundle, video) -> None:
    """The default signal compares a frame with the one before: one held-out frame gives no level,
    and the calibration says so in one line."""
    memory = MemoryEngine(bundle, bundle.initial_state())
    features = encode_frames(bundle, video, frame_range=(0, 1))
    with pytest.raises(VismemError, match="at least 2 held-out frames in a row, got runs of \\[1\\]"):
        calibrate(bundle, memory, features)


def test_split_holdout() -> None:
    features = [np.full((1, 1), i) for i in range(30)]
    learn_on, held = split_holdout(features, 0.2)
    assert [int(x[0, 0]) for x in held] == list(range(24, 30)) and len(learn_on) == 24
    assert split_holdout(features[:10], 0.2) == (features[:10], [])  # 2 held out: too few to calibrate
    assert split_holdout(features, 0.0)[1] == []
    with pytest.raises(VismemError, match="holdout"):
        split_holdout(features, 1.0)


def test_fold_blocks() -> None:
    """Disjoint blocks of split_holdout's size, in order, the last one split_holdout's own, each with
    at least a block's worth of frames before it to learn on, as many as 80 held-out frames take."""
    assert fold_blocks(100) == [range(20, 40), range(40, 60), range(60, 80), range(80, 100)]
    assert fold_blocks(100, 0.2, 2) == [range(60, 80), range(80, 100)]
    assert fold_blocks(100, 0.2, 1) == [range(80, 100)]
    assert fold_blocks(100, 0.3) == [range(40, 70), range(70, 100)]  # as many as fit
    assert fold_blocks(100, 0.6) == [range(40, 100)]  # the last block always
    assert fold_blocks(150) == [range(60, 90), range(90, 120), range(120, 150)]  # 80 frames in 3 blocks
    assert fold_blocks(912) == [range(730, 912)]  # one block of 182 holds out enough
    assert fold_blocks(27) == [range(7, 12), range(12, 17), range(17, 22), range(22, 27)]
    features = [np.full((1, 1), i) for i in range(27)]
    assert [int(x[0, 0]) for x in split_holdout(features)[1]] == list(fold_blocks(27)[-1])
    assert fold_blocks(10) == [] and fold_blocks(100, 0.0) == []  # nothing held out
    for bad in (0, -1, 2.5, True):
        with pytest.raises(VismemError, match="calibration folds must be a whole number >= 1"):
            fold_blocks(100, 0.2, bad)


@pytest.mark.parametrize("dft", ["op", "matmul"])
def test_calibration_folds_keep_the_memory_of_one_block(bundle, video, dft) -> None:
    """The blocks before the last are scored after learning the frames before each, from the memory
    preflight_learning started from, and undone: the memory kept is the one a single block gives,
    bit for bit in both DFT lowerings (the matmul one's float32 spectrum does not survive a trip
    through the spatial state), and the calibration's last run is that block's; learning that
    continues a state starts each fold there."""
    features = encode_frames(bundle, video, frame_range=(0, 30))
    start = MemoryEngine(bundle, bundle.initial_state(), dft=dft)
    short_term_learning(bundle, start, encode_frames(bundle, video, frame_range=(100, 110)), max_epochs=2)
    earlier = start.checkpoint()
    one = MemoryEngine(bundle, bundle.initial_state(), dft=dft)
    one.restore(earlier)
    single = preflight_learning(bundle, one, features, folds=1, max_epochs=3)
    many = MemoryEngine(bundle, bundle.initial_state(), dft=dft)
    many.restore(earlier)
    four = preflight_learning(bundle, many, features, folds=4, max_epochs=3)
    np.testing.assert_array_equal(many.state().memory, one.state().memory)
    np.testing.assert_array_equal(many.state().usage_complement, one.state().usage_complement)
    assert (single.folds, single.held_out, single.calibration.runs) == (1, 6, ())
    assert (four.folds, four.held_out, four.calibration.runs) == (4, 24, (6,) * 4)
    assert four.calibration.scores[-6:] == single.calibration.scores
    assert four.fold_seconds > 0 and single.fold_seconds < four.fold_seconds
    # the first block, by hand: frames 0-5 learned from the earlier state, then 6-11 read before write
    by_hand = MemoryEngine(bundle, bundle.initial_state(), dft=dft)
    by_hand.restore(earlier)
    short_term_learning(bundle, by_hand, features[:6], max_epochs=3)
    scores = [by_hand.observe(x).score for x in features[6:12]]
    np.testing.assert_allclose(four.calibration.scores[:6], scores, rtol=1e-6, atol=1e-7)


def test_learn_calibrates_on_held_out_frames_and_the_run_derives_its_threshold(
    small_bundle, bundle, video, tmp_path, capsys
) -> None:
    """`vismem learn` on bikes frames :30 holds out 24-29 and, in turn, the three blocks of 6 before
    them, each after learning the frames before it, calibrates on all 24 (a real state file with
    its checksum), and `vismem run` from that state derives median + k MAD from it: no event at
    frame 0 (the scene preflight covered), the cut at frame 30 is one."""
    state_path = tmp_path / "learned.npz"
    learn_args = ["learn", "--bundle", str(small_bundle), "--source", str(video), "--frames", ":30"]
    assert cli_main([*learn_args, "--state", str(state_path), "--quiet"]) == 0
    assert "calibrated on 24 held-out frames in 4 folds" in capsys.readouterr().out
    state = load_state(state_path)  # checksum verified
    calibration = ScoreCalibration.from_extra(state.extra)
    assert calibration is not None and calibration.frames == 24 and calibration.signal == EventSignal().name
    assert calibration.runs == (6, 6, 6, 6)

    # The same by hand: each block of 6 from frame 6 on, read before write after learning the
    # frames before it from the initial memory; the memory kept is the last block's.
    features = encode_frames(bundle, video, frame_range=(0, 30))
    reads = []
    for start in range(6, 30, 6):
        memory = MemoryEngine(bundle, bundle.initial_state())
        short_term_learning(bundle, memory, features[:start])
        reads.append([memory.observe(x) for x in features[start : start + 6]])
    scores = np.array([read.score for block in reads for read in block], dtype=np.float64)
    np.testing.assert_allclose(calibration.scores, scores, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(state.memory, memory.state().memory, rtol=1e-5, atol=1e-6)  # writes kept
    # the default signal, local_rise: the mean of the 4 largest local rises (every cell of the 4x4
    # map is scored at 128 px), none at each block's first frame (nothing before it to rise from);
    # the kept maps are those cells
    maps = np.array(calibration.cell_maps, dtype=np.float64)
    np.testing.assert_allclose(
        maps, [read.score_map for block in reads for read in block], rtol=1e-5, atol=1e-6
    )
    rises = np.concatenate(
        [local_rise_levels(maps[i : i + 6], DEFAULT_SIGNAL_CELLS)[1:] for i in range(0, 24, 6)]
    )
    assert calibration.signal_distribution.frames == 20
    want = np.median(rises) + DEFAULT_K * np.median(np.abs(rises - np.median(rises)))
    assert calibration.signal_distribution.threshold(DEFAULT_K) == pytest.approx(want, rel=1e-12)

    log = tmp_path / "frames.jsonl"
    run_args = ["run", "--bundle", str(small_bundle), "--source", str(video), "--state", str(state_path)]
    assert cli_main([*run_args, "--max-frames", "41", "--log", str(log), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert f"threshold {want:.4g} = median {np.median(rises):.4g} + {DEFAULT_K:g} x MAD" in printed
    assert "over 24 held-out preflight frames, pooled with the last 100 frames" in printed
    events = [record.frame for record in read_records(log).frames if record.event]
    assert 0 not in events and 30 in events
    # the checkpoints keep the calibration, and no derived threshold is saved as a fixed one
    resumed = load_state(state_path)
    assert ScoreCalibration.from_extra(resumed.extra) == calibration
    assert (
        "INT_THRESHOLD" not in resumed.extra["params"] and resumed.extra["params"]["INT_THR_K"] == DEFAULT_K
    )


def test_learning_on_keeps_tuned_params_and_says_when_a_calibration_goes(
    small_bundle, video, tmp_path, capsys
) -> None:
    """Continuing from a state a run saved: its live-tuned params stay; an earlier calibration that
    --holdout 0 drops, or a new one replaces, is said in one line (one block held out:
    --calibration-folds 1)."""
    state_path = tmp_path / "learned.npz"
    args = ["learn", "--bundle", str(small_bundle), "--source", str(video), "--frames", ":30"]
    args += ["--state", str(state_path), "--epochs", "1", "--quiet", "--calibration-folds", "1"]
    assert cli_main(args) == 0
    capsys.readouterr()
    learned = load_state(state_path)
    tuned = {"INT_THR_K": 4.5, "INT_REARM": 0.7}  # as a run saves PARAM_SETs (EXTRA_KEY)
    save_state(
        state_path,
        MemoryState(
            learned.memory,
            extra={**learned.extra, "params": tuned},
            usage_complement=learned.usage_complement,
        ),
    )

    assert cli_main([*args, "--holdout", "0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    dropped = [line for line in lines if "earlier calibration" in line]
    assert dropped == [
        "dropping the earlier calibration (6 held-out frames): this run calibrates on no held-out frames"
    ]
    state = load_state(state_path)
    assert state.extra["params"] == tuned and ScoreCalibration.from_extra(state.extra) is None

    assert cli_main(args) == 0  # no calibration before: nothing to say about one
    assert not [line for line in capsys.readouterr().out.splitlines() if "earlier calibration" in line]
    assert cli_main(args) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "earlier calibration" in line]
    assert lines == [
        "replacing the earlier calibration (6 held-out frames) with this run's (6 held-out frames)"
    ]
    state = load_state(state_path)
    assert state.extra["params"] == tuned and ScoreCalibration.from_extra(state.extra).frames == 6


def test_learning_on_leaves_out_a_threshold_tuned_for_another_score(
    small_bundle, video, tmp_path, capsys
) -> None:
    """A state saved under another score key (here from before the key: the mode alone) keeps its
    other tuned params, but its fixed INT_THRESHOLD is on another scale: the learned state, saved
    under this bundle's key, must not carry it on as if it were this score's."""
    state_path = tmp_path / "learned.npz"
    args = ["learn", "--bundle", str(small_bundle), "--source", str(video), "--frames", ":30"]
    args += ["--state", str(state_path), "--epochs", "1", "--quiet"]
    assert cli_main(args) == 0
    learned = load_state(state_path)
    bundle = load_bundle(small_bundle)
    assert learned.extra["score"] == bundle.score_key != bundle.memory.score
    tuned = {"INT_THRESHOLD": 0.3, "INT_REARM": 0.7}
    save_state(
        state_path,
        MemoryState(
            learned.memory,
            extra={**learned.extra, "score": bundle.memory.score, "params": tuned},
            usage_complement=learned.usage_complement,
        ),
    )
    capsys.readouterr()
    assert cli_main(args) == 0
    out = capsys.readouterr().out
    assert (
        f"INT_THRESHOLD was tuned for the {bundle.memory.score} score, this bundle scores {bundle.score_key}"
        in out
    )
    state = load_state(state_path)
    assert state.extra["score"] == bundle.score_key and state.extra["params"] == {"INT_REARM": 0.7}
    assert state.extra["signal"] == "rise"  # kept with them: tuned before the signal was recorded


def test_the_demo_steps_give_the_five_cuts_of_bikes(
    default_bundle: Path, video: Path, tmp_path: Path
) -> None:
    """What the README's demo prints, with the default bundle and detector: learn frames 0-29, then
    run the whole clip from that state. The flight starts on the learned frames (their rise is ~0,
    the pooled threshold's MAD floor holds) and fires on each hard cut and nothing else."""
    state = tmp_path / "state.npz"
    learn_args = ["learn", "--bundle", str(default_bundle), "--source", str(video), "--frames", ":30"]
    assert cli_main([*learn_args, "--state", str(state), "--fresh", "--quiet"]) == 0
    log = tmp_path / "frames.jsonl"
    run_args = ["run", "--bundle", str(default_bundle), "--source", str(video), "--state", str(state)]
    assert cli_main([*run_args, "--log", str(log), "--quiet"]) == 0
    events = [record.frame for record in read_records(log).frames if record.event]
    assert events == [30, 76, 137, 187, 242]


def test_a_run_without_calibration_adapts_online(small_bundle, video, tmp_path, capsys) -> None:
    log = tmp_path / "frames.jsonl"
    args = ["run", "--bundle", str(small_bundle), "--source", str(video), "--max-frames", "41"]
    assert cli_main([*args, "--log", str(log), "--quiet"]) == 0
    assert f"threshold adaptive: median + {DEFAULT_K:g} x MAD" in capsys.readouterr().out
    frames = read_records(log).frames
    assert not any(record.event for record in frames[:DEFAULT_WARMUP])
    assert any(record.event for record in frames)
