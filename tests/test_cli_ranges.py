"""The command line under bad input and a hostile environment: every numeric flag of every
subcommand range-checked in one line, outputs that point at the wrong kind of thing, a full disk
under ``vismem learn``, and SIGHUP (an SSH session dropping) saving like SIGTERM."""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from media import sample_video

from vismem.core.errors import VismemError
from vismem.runtime.events import EventDetector, ThresholdPolicy
from vismem.runtime.mavlink_params import LiveParameters
from vismem.runtime.persistence import STOP_SIGNALS, install_signal_handlers
from vismem.runtime.state import load_state
from vismem.tools import run as run_cli
from vismem.tools.cli import NumberRange, main

VISMEM = [sys.executable, "-c", "from vismem.tools.cli import entry; raise SystemExit(entry())"]
RUN = ["run", "--bundle", "no-bundle", "--source", "no-source"]
LEARN = ["learn", "--bundle", "no-bundle", "--source", "no-source", "--state", "out.npz"]
EVAL = ["eval", "--bundle", "no-bundle", "--source", "no-source", "--labels", "no-labels"]
TRAIN = ["train", "--data", "no-data", "--out", "no-out"]
EXPORT = ["export", "--out", "no-out"]
CHECK = ["check", "--bundle", "no-bundle"]
BENCH = ["bench", "--bundle", "no-bundle"]

# (argv, the error line's message): each is refused while the flags parse, before anything opens
REFUSED = [
    (RUN + ["--checkpoint-every", "-1"], "--checkpoint-every must be >= 0, got -1"),
    (RUN + ["--checkpoint-every", "nan"], "--checkpoint-every must be a finite number, got nan"),
    (RUN + ["--checkpoint-every", "inf"], "--checkpoint-every must be a finite number, got inf"),
    (RUN + ["--budget", "-1"], "--budget must be >= 0 and <= 1000, got -1"),
    (RUN + ["--budget", "1.5"], "argument --budget: invalid int value: '1.5'"),
    (RUN + ["--min-gap", "nan"], "--min-gap must be a finite number, got nan"),
    (RUN + ["--min-gap", "-0.5"], "--min-gap must be >= 0 and <= 3600, got -0.5"),
    (RUN + ["--threshold", "nan"], "--threshold must be a finite number, got nan"),
    (RUN + ["--threshold", "5000"], "--threshold must be >= 0 and <= 1000, got 5000"),
    (RUN + ["--smooth", "0"], "--smooth must be >= 1, got 0"),
    (RUN + ["--window", "-3"], "--smooth must be >= 1, got -3"),
    (RUN + ["--rank-k", "0"], "--rank-k must be >= 1, got 0"),
    (RUN + ["--rank-window", "0"], "--rank-window must be >= 1, got 0"),
    (RUN + ["--threads", "0"], "--threads must be >= 1 and <= 1024, got 0"),
    (RUN + ["--max-frames", "-1"], "--max-frames must be >= 1, got -1"),
    (RUN + ["--score-rate", "99"], "--score-rate must be >= 0 and <= 5, got 99"),
    (RUN + ["--geotag-max-age", "0"], "--geotag-max-age must be >= 0.1 and <= 10, got 0"),
    (RUN + ["--mavlink-sysid", "0"], "--mavlink-sysid must be >= 1 and <= 255, got 0"),
    (RUN + ["--mavlink-sysid", "256"], "--mavlink-sysid must be >= 1 and <= 255, got 256"),
    (RUN + ["--wait-for-source", "-1"], "--wait-for-source must be >= 0, got -1"),
    (LEARN + ["--every", "0"], "--every must be >= 1, got 0"),
    (LEARN + ["--limit", "0"], "--limit must be >= 1, got 0"),
    (LEARN + ["--epochs", "-1"], "--epochs must be >= 1, got -1"),
    (LEARN + ["--patience", "0"], "--patience must be >= 1, got 0"),
    (LEARN + ["--calibration-folds", "0"], "--calibration-folds must be >= 1, got 0"),
    (LEARN + ["--threads", "0"], "--threads must be >= 1 and <= 1024, got 0"),
    (EVAL + ["--learn-epochs", "0"], "--learn-epochs must be >= 1, got 0"),
    (EVAL + ["--delta", "1", "nan"], "--delta must be a finite number, got nan"),
    (EVAL + ["--delta", "0"], "--delta must be > 0, got 0"),
    (EVAL + ["--tolerance", "-1"], "--tolerance must be >= 0, got -1"),
    (EVAL + ["--k-min", "0"], "--k-min must be >= 1, got 0"),
    (EVAL + ["--smooth", "0"], "--smooth must be >= 1, got 0"),
    (EVAL + ["--threshold", "inf"], "--threshold must be a finite number, got inf"),
    (EVAL + ["--min-gap", "-1"], "--min-gap must be >= 0 and <= 3600, got -1"),
    (EVAL + ["--seed", "-1"], "--seed must be >= 0 and <= 4294967295, got -1"),
    (EVAL + ["--max-frames", "0"], "--max-frames must be >= 1, got 0"),
    (EVAL + ["--threads", "0"], "--threads must be >= 1 and <= 1024, got 0"),
    (BENCH + ["--threads", "0"], "--threads must be >= 1 and <= 1024, got 0"),
    (BENCH + ["--frames", "0"], "--frames must be >= 1, got 0"),
    (BENCH + ["--warmup", "-1"], "--warmup must be >= 0, got -1"),
    (BENCH + ["--learn-images", "-1"], "--learn-images must be >= 0, got -1"),
    (BENCH + ["--learn-epochs", "0"], "--learn-epochs must be >= 1, got 0"),
    (EXPORT + ["--memory-size", "100000"], "--memory-size must be >= 1 and <= 10000, got 100000"),
    (EXPORT + ["--reading-rate", "nan"], "--reading-rate must be a finite number, got nan"),
    (EXPORT + ["--writing-rate", "1e300"], "--writing-rate must be >= 0.1 and <= 100, got 1e300"),
    (EXPORT + ["--reading-rate", "0"], "--reading-rate must be >= 0.1 and <= 100, got 0"),
    (EXPORT + ["--seed", "-1"], "--seed must be >= 0 and <= 4294967295, got -1"),
    (TRAIN + ["--epochs", "0"], "--epochs must be >= 1, got 0"),
    (TRAIN + ["--batch-size", "0"], "--batch-size must be >= 1, got 0"),
    (TRAIN + ["--lr", "nan"], "--lr must be a finite number, got nan"),
    (TRAIN + ["--lr", "0"], "--lr must be > 0, got 0"),
    (TRAIN + ["--val-fraction", "1"], "--val-fraction must be >= 0 and < 1, got 1"),
    (TRAIN + ["--val-limit", "0"], "--val-limit must be >= 1, got 0"),
    (TRAIN + ["--frame-step", "0"], "--frame-step must be >= 1, got 0"),
    (TRAIN + ["--warmup-steps", "-1"], "--warmup-steps must be >= 0, got -1"),
    (TRAIN + ["--weight-decay", "-1"], "--weight-decay must be >= 0, got -1"),
    (TRAIN + ["--encoder-lr-scale", "inf"], "--encoder-lr-scale must be a finite number, got inf"),
    (TRAIN + ["--crop-scale", "0"], "--crop-scale must be > 0 and <= 1, got 0"),
    (TRAIN + ["--hflip", "2"], "--hflip must be >= 0 and <= 1, got 2"),
    (TRAIN + ["--brightness", "1e9"], "--brightness must be >= 0 and <= 5, got 1e9"),
    (TRAIN + ["--workers", "-1"], "--workers must be >= 0 and <= 256, got -1"),
    (TRAIN + ["--threads", "0"], "--threads must be >= 1 and <= 1024, got 0"),
    (TRAIN + ["--seed", "-5"], "--seed must be >= 0 and <= 4294967295, got -5"),
    (TRAIN + ["--decoder-width", "0"], "--decoder-width must be >= 1 and <= 4096, got 0"),
    (TRAIN + ["--stop-after-epochs", "0"], "--stop-after-epochs must be >= 1, got 0"),
    (CHECK + ["--tolerance", "0"], "--tolerance must be > 0 and < 1, got 0"),
    (CHECK + ["--tolerance", "nan"], "--tolerance must be a finite number, got nan"),
    (CHECK + ["--sequence-tolerance", "1"], "--sequence-tolerance must be > 0 and < 1, got 1"),
    (["demo", "--threads", "0"], "--threads must be >= 1 and <= 1024, got 0"),
    (["report", "run", "--bogus"], "unrecognized arguments: --bogus"),
]


@pytest.mark.parametrize(
    ("argv", "message"), REFUSED, ids=[" ".join(argv[0:1] + argv[-2:]) for argv, _ in REFUSED]
)
def test_every_numeric_flag_is_range_checked_in_one_line(argv: list[str], message: str, capsys) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    error = captured.err.strip()
    assert error == f"vismem {argv[0]}: error: {message} (see --help)"
    assert captured.out == ""


def test_number_ranges_say_what_they_take() -> None:
    assert NumberRange(int, 1)("7") == 7 and NumberRange(float, 0, 1)("0.25") == 0.25
    half_open = NumberRange(float, 0, 1, open_high=True)
    assert half_open.accepts(0.0) and not half_open.accepts(1.0) and half_open.describe() == ">= 0 and < 1"
    assert (
        NumberRange(float, None, 100).describe() == "<= 100"
        and NumberRange(float).describe() == "a finite number"
    )
    for text in ("nan", "-inf", "1e400"):
        with pytest.raises(argparse.ArgumentTypeError, match="must be a finite number"):
            NumberRange(float)(text)


def test_the_flags_of_live_parameters_take_the_parameters_ranges() -> None:
    """A value a ground station's PARAM_SET would be refused is refused as a flag, and the other way round."""
    detector = EventDetector(ThresholdPolicy(0.0, min_gap_s=1.0), threshold=0.4)
    loop = SimpleNamespace(
        detector=detector, memory=SimpleNamespace(writing_rate=5.0, reading_rate=5.0), vehicle=None
    )
    params = LiveParameters(loop)
    flags = {
        "INT_THRESHOLD": run_cli.THRESHOLD,
        "INT_THR_K": run_cli.THRESHOLD_K,
        "INT_REARM": run_cli.REARM,
        "INT_MIN_GAP": run_cli.MIN_GAP_S,
        "INT_BUDGET": run_cli.BUDGET,
        "INT_STREAM_HZ": run_cli.SCORE_RATE_HZ,
        "INT_GEO_AGE": run_cli.GEOTAG_MAX_AGE_S,
    }
    for name, flag in flags.items():
        for value in (flag.low, flag.high):
            assert params.check(name, value) is None, (name, value)
        step = 1 if flag.kind is int else 1e-6
        for value in (flag.low - step, flag.high + step):
            assert params.check(name, value) is not None and not flag.accepts(value), (name, value)


def _run_args(tmp_path: Path, *extra: str) -> argparse.Namespace:
    return run_cli.build_parser().parse_args(["--bundle", "b", "--source", "s", *extra])


def test_outputs_that_point_at_the_wrong_kind_of_thing_are_one_line(tmp_path: Path) -> None:
    a_file = tmp_path / "notes.txt"
    a_file.write_text("not a folder")
    for extra, message in [
        (["--events", str(a_file)], f"--events {a_file} is a file; give a folder"),
        (
            ["--events", str(a_file / "events")],
            f"--events {a_file / 'events'}: {a_file} is a file, not a folder",
        ),
        (["--log", str(tmp_path)], f"--log {tmp_path} is a folder; give a file name"),
        (["--video", str(tmp_path)], f"--video {tmp_path} is a folder"),
        (["--state", str(tmp_path)], f"--state {tmp_path} is a folder"),
        (["--log", str(a_file / "frames.jsonl")], f"--log {a_file / 'frames.jsonl'}: {a_file} is a file"),
    ]:
        with pytest.raises(VismemError, match="^" + re.escape(message)):
            run_cli.loop_options(_run_args(tmp_path, *extra))
    run_cli.loop_options(_run_args(tmp_path, "--events", str(tmp_path / "new" / "events")))  # may be made


def test_events_pointing_at_a_file_is_one_line_before_the_camera_opens(
    small_bundle: Path, tmp_path: Path
) -> None:
    a_file = tmp_path / "events"
    a_file.write_text("a file where the events folder should go")
    result = subprocess.run(
        [*VISMEM, "run", "--bundle", str(small_bundle), "--source", "97", "--events", str(a_file)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip() == (
        f"vismem run: error: --events {a_file} is a file; give a folder for events.jsonl and the event frames"
    )


def _limit_file_size(limit: int):
    def limit_in_child() -> None:
        signal.signal(
            signal.SIGXFSZ, signal.SIG_IGN
        )  # a write past the limit fails (EFBIG) instead of killing
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return limit_in_child


def test_learn_onto_a_full_disk_is_one_line_and_keeps_the_earlier_state(
    small_bundle: Path, tmp_path: Path
) -> None:
    state = tmp_path / "mission.npz"
    shutil.copyfile(
        small_bundle / "memory.npz", state
    )  # an earlier state of this bundle, learning continues it
    before = state.read_bytes()
    assert len(before) > 64_000
    result = subprocess.run(
        [*VISMEM, "learn", "--bundle", str(small_bundle), "--source", str(sample_video("bikes.mp4"))]
        + ["--frames", ":6", "--epochs", "2", "--state", str(state), "--quiet", "--threads", "1"],
        capture_output=True,
        text=True,
        timeout=180,
        preexec_fn=_limit_file_size(64_000),  # the disk fills up while it learns: the state cannot be written
    )
    assert result.returncode == 2, result.stderr
    error = result.stderr.strip()
    assert "\n" not in error and "Traceback" not in error
    assert error == f"vismem learn: error: cannot write memory state {state}: File too large"
    assert state.read_bytes() == before  # the earlier state is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mission.npz"]  # no temporary file left


def test_sighup_requests_a_stop_and_nohup_is_respected() -> None:
    assert signal.SIGHUP in STOP_SIGNALS
    previous = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    try:
        with install_signal_handlers() as handlers:
            os.kill(os.getpid(), signal.SIGHUP)
            assert handlers.stop_requested.wait(2.0) and handlers.signal_name == "SIGHUP"
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_DFL  # put back
        signal.signal(signal.SIGHUP, signal.SIG_IGN)  # started under nohup
        with install_signal_handlers() as handlers:
            assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGHUP)
            time.sleep(0.1)
            assert not handlers.stop_requested.is_set()
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, previous)


def test_sighup_saves_like_sigterm(small_bundle: Path, tmp_path: Path) -> None:
    log, state = tmp_path / "frames.jsonl", tmp_path / "state.npz"
    command = [*VISMEM, "run", "--bundle", str(small_bundle), "--source", str(sample_video("bikes.mp4"))]
    command += ["--state", str(state), "--checkpoint-every", "1000", "--log", str(log), "--threads", "1"]
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # A login shell's default, even when the tests themselves run under nohup (SIGHUP ignored).
        preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 180  # generous: a loaded CI machine starts slowly
        while time.monotonic() < deadline and process.poll() is None:
            if log.exists() and len(log.read_text().splitlines()) > 20:
                break
            time.sleep(0.1)
        assert process.poll() is None, process.communicate()[1]
        assert log.exists() and len(log.read_text().splitlines()) > 20, "the run never got going"
        process.send_signal(signal.SIGHUP)  # the SSH session drops (the loop is running: handlers are in)
        stdout, stderr = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(10)
    assert process.returncode == 0, stderr
    assert "stopping on SIGHUP" in stdout and "summary" in stdout
    assert load_state(state).extra["frames"] == len(log.read_text().splitlines())  # saved at exit, current
