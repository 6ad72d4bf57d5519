"""`vismem run`: the online loop end to end - sources, events, checkpoints, crashes, bad input."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from media import Streamer, free_port, needs_ffmpeg, sample_video
from signal_oracle import local_rise_levels

from vismem.core.errors import VismemError
from vismem.core.sources import open_source
from vismem.export import parity
from vismem.runtime import loop as loop_module
from vismem.runtime.bundle import load_bundle
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.inference import FeatureExtractor
from vismem.runtime.loop import LoopOptions, OnlineLoop
from vismem.runtime.outputs import video_is_readable
from vismem.runtime.persistence import StateStore
from vismem.runtime.records import FrameRecord, MessageRecord, RecordLog, read_records
from vismem.runtime.state import load_state
from vismem.tools.cli import main

CUTS = (30, 76, 137, 187, 242)  # the hard cuts of bikes.mp4


def _vismem(*args: str, python: str = sys.executable, **kwargs) -> subprocess.CompletedProcess:
    command = [python, "-c", "from vismem.tools.cli import entry; raise SystemExit(entry())", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=240, **kwargs)


def _frames(log: Path) -> list[FrameRecord]:
    read = read_records(log)
    assert read.skipped == 0
    return read.frames


def test_run_finds_the_scene_cuts_and_writes_every_output(small_bundle: Path, tmp_path: Path) -> None:
    bikes = sample_video("bikes.mp4")
    result = _vismem(
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        str(bikes),
        "--log",
        str(tmp_path / "frames.jsonl"),
        "--events",
        str(tmp_path / "events"),
        "--video",
        str(tmp_path / "annotated.mp4"),
        "--state",
        str(tmp_path / "state.npz"),
        "--max-frames",
        "160",
        "--smooth",
        "1",
    )
    # --smooth 1: this small memory (N = 20, 4 x 4 cells) recalls a new scene after one write - the
    # float64 equations agree (score 0.83 at the cut, 0.05 a frame later) - so a 3-frame mean
    # dilutes the cut at 137 below the threshold; the raw score is what shows the cuts here.
    assert result.returncode == 0, result.stderr
    frames = _frames(tmp_path / "frames.jsonl")
    assert [row.frame for row in frames] == list(range(160))  # a file gives every frame, in order
    assert {"preprocess", "encoder", "memory", "total"} <= set(frames[0].latency_ms)
    assert frames[40].t_s == pytest.approx(
        40 / 25, abs=1e-3
    )  # bikes.mp4 is 25 FPS: video time, not wall time
    events = read_records(tmp_path / "events" / "events.jsonl").events
    event_frames = [event.frame for event in events]
    assert event_frames == [row.frame for row in frames if row.event]
    for cut in CUTS[:3]:
        assert any(cut <= frame <= cut + 2 for frame in event_frames), f"cut {cut} missed: {event_frames}"
    assert len(event_frames) <= 6  # the repeats in between are not interesting
    for event in events:
        assert event.image == f"frame_{event.frame:06d}.jpg" and (tmp_path / "events" / event.image).is_file()
        assert event.reason and event.geotag is None  # no MAVLink: no position, so no geotag
    assert (tmp_path / "annotated.mp4").stat().st_size > 10_000
    assert load_state(tmp_path / "state.npz").extra["frames"] == 160
    assert "FPS" in result.stdout and "encoder" in result.stdout and "events" in result.stdout


def test_loop_scores_equal_the_parity_loop(small_bundle: Path) -> None:
    """The loop's scores are the graphs' scores, and the graphs pass export parity on these frames."""
    bundle = load_bundle(small_bundle)
    loop = OnlineLoop(bundle, options=LoopOptions(signal="score"))
    extractor = FeatureExtractor(bundle)
    separate = MemoryEngine(bundle, bundle.initial_state())
    features = []
    with open_source(sample_video("bikes.mp4"), frame_range=(20, 50)) as source:
        for frame in source:
            result = loop.process(frame)
            feature = extractor(frame.image)
            features.append(feature)
            expected = separate.read(feature)
            separate.write(feature)
            assert result.score == pytest.approx(
                expected.score, abs=1e-4
            )  # fused step vs read + write graphs
            assert result.level == result.score  # window 1
    report = parity.ParityReport()
    parity.check_memory_loop(bundle, bundle.memory, bundle.initial_state(), features, report, fused=True)
    assert report.passed, report.failures


def test_score_map_is_one_minus_cosine_per_cell_of_the_feature_and_its_recall(small_bundle: Path) -> None:
    """The paper's density map (VI-F), as the read graph returns it for the saved frames' overlay."""
    bundle = load_bundle(small_bundle)
    engine = MemoryEngine(bundle, bundle.initial_state())
    x = np.random.default_rng(0).standard_normal((1, *bundle.feature_shape)).astype(np.float32)
    read = engine.read(x)
    feature, recall = x[0].astype(np.float64), read.readout[0].astype(np.float64)
    expected = 1.0 - (feature * recall).sum(0) / (
        np.linalg.norm(feature, axis=0) * np.linalg.norm(recall, axis=0)
    )
    assert read.score_map.shape == bundle.feature_shape[1:]
    np.testing.assert_allclose(read.score_map, expected, atol=1e-5)


def test_rank_policy_and_no_online_ablation(small_bundle: Path, tmp_path: Path) -> None:
    bikes = sample_video("bikes.mp4")
    assert (
        main(
            [
                "run",
                "--bundle",
                str(small_bundle),
                "--source",
                str(bikes),
                "--policy",
                "rank",
                "--rank-k",
                "1",
                "--rank-window",
                "40",
                "--min-gap",
                "0",
                "--max-frames",
                "80",
                "--log",
                str(tmp_path / "rank.jsonl"),
                "--quiet",
            ]
        )
        == 0
    )
    rows = _frames(tmp_path / "rank.jsonl")
    levels = np.array([row.level for row in rows])
    for index, row in enumerate(rows):  # an event iff no frame of the window so far is at least as high
        window = levels[max(0, index - 39) : index + 1]
        assert row.event == bool((window >= levels[index]).sum() <= 1)
    assert (
        main(
            [
                "run",
                "--bundle",
                str(small_bundle),
                "--source",
                str(bikes),
                "--no-online",
                "--max-frames",
                "40",
                "--log",
                str(tmp_path / "frozen.jsonl"),
                "--state",
                str(tmp_path / "frozen.npz"),
                "--quiet",
            ]
        )
        == 0
    )
    online = [row.score for row in rows[:40]]
    frozen = [row.score for row in _frames(tmp_path / "frozen.jsonl")]
    assert np.mean(frozen[5:29]) > 2 * np.mean(
        online[5:29]
    )  # without writes the scene never becomes familiar


def test_resume_continues_the_memory(small_bundle: Path, tmp_path: Path) -> None:
    bikes, state = str(sample_video("bikes.mp4")), str(tmp_path / "state.npz")
    first = _vismem(
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        bikes,
        "--state",
        state,
        "--max-frames",
        "25",
        "--log",
        str(tmp_path / "first.jsonl"),
    )
    assert first.returncode == 0 and "no state file yet" in first.stdout
    second = _vismem(
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        bikes,
        "--state",
        state,
        "--max-frames",
        "25",
        "--log",
        str(tmp_path / "second.jsonl"),
    )
    assert second.returncode == 0 and "25 frames" in second.stdout and "resumed" in second.stdout.lower()
    # The same 25 frames again: the memory remembers them, so the first frame is no longer new.
    assert _frames(tmp_path / "second.jsonl")[0].score < 0.5 * _frames(tmp_path / "first.jsonl")[0].score


def _file_size_limit(limit_bytes: int):
    """A full disk without root: the child may not grow any file past ``limit_bytes`` (EFBIG)."""
    resource = pytest.importorskip("resource")

    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails instead of killing the process
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return apply


def _listed_outputs(stdout: str) -> list[str]:
    lines = stdout.splitlines()
    start = lines.index("  outputs") + 1
    names = []
    for line in lines[start:]:
        if not line.startswith("    "):
            break
        names.append(line.split()[0])
    return names


def test_a_full_disk_never_stops_the_run_and_the_last_line_says_what_was_not_saved(
    small_bundle: Path, tmp_path: Path
) -> None:
    events_dir = tmp_path / "events"
    result = _vismem(
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        str(sample_video("bikes.mp4")),
        "--log",
        str(tmp_path / "frames.jsonl"),
        "--events",
        str(events_dir),
        "--video",
        str(tmp_path / "annotated.mp4"),
        "--state",
        str(tmp_path / "state.npz"),
        "--max-frames",
        "160",
        "--smooth",
        "1",
        "--threads",
        "1",
        preexec_fn=_file_size_limit(16_000),  # room for half the frame log; no JPEG, video or state fits
        env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"},
    )
    assert result.returncode == 1, result.stderr  # scored to the end, but not everything was saved
    assert "Traceback" not in result.stderr and "160 in" in result.stdout
    logged = read_records(tmp_path / "frames.jsonl")
    assert logged.skipped == 0  # every failed line was cut back off: no torn line
    assert 40 < len(logged.frames) < 160 and [row.frame for row in logged.frames] == list(
        range(len(logged.frames))
    )
    events = read_records(events_dir / "events.jsonl").events
    assert any(137 <= event.frame <= 139 for event in events)  # events after the disk filled are still found
    assert all(event.image is None for event in events) and not list(events_dir.glob("*.jpg"))
    assert not list(events_dir.glob(".*")) and not list(tmp_path.glob(".*"))  # no temporaries left
    assert not (tmp_path / "state.npz").exists()
    assert _listed_outputs(result.stdout) == ["log", "events"]  # never "state", nor the unreadable video
    assert "write failures" in result.stdout and "File too large" in result.stdout
    last = result.stdout.strip().splitlines()[-1]
    assert last.startswith("vismem run: NOT EVERYTHING SAVED, exit status 1: frame log lost ")
    assert "event images never written" in last and "video never written" in last
    assert last.endswith(f"memory state never saved to {tmp_path / 'state.npz'}")


def test_a_failed_exit_checkpoint_is_a_nonzero_exit_that_says_how_old_the_state_is(
    small_bundle: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    saves = []
    real_save = StateStore.save

    def save(store, state, extra=None):  # the disk fills after the third checkpoint
        saves.append(extra["frames"])
        if len(saves) > 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_save(store, state, extra)

    monkeypatch.setattr(StateStore, "save", save)
    state = tmp_path / "state.npz"
    args = ["run", "--bundle", str(small_bundle), "--source", str(sample_video("bikes.mp4")), "--quiet"]
    assert main([*args, "--state", str(state), "--checkpoint-every", "0", "--max-frames", "10"]) == 1
    out = capsys.readouterr().out
    assert load_state(state).extra["frames"] == saves[2] < 10
    assert _listed_outputs(out) == ["state"]  # on disk, if stale
    assert "memory state: 8 of 11 checkpoints failed (last: [Errno 28] No space left on device)" in out
    assert out.strip().splitlines()[-1] == (
        f"vismem run: NOT EVERYTHING SAVED, exit status 1: memory state {state} learned {saves[2]} of 10 "
        "frames (the exit checkpoint failed)"
    )


def test_a_disk_that_fills_and_frees_mid_run_loses_no_log_line(
    small_bundle: Path, tmp_path: Path, monkeypatch
) -> None:
    """Frames 10-19 meet a full disk: scoring goes on, their events have no picture, and every
    log line waiting in the buffer is written once there is room again."""
    events_dir, log = tmp_path / "events", tmp_path / "frames.jsonl"
    full = {"now": False}
    real_write, real_save = os.write, loop_module.save_event_jpeg

    def write(descriptor, data):
        if full["now"] and os.fstat(descriptor).st_ino in {
            log.stat().st_ino,
            (events_dir / "events.jsonl").stat().st_ino,
        }:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(descriptor, data)

    def save(path, *args, **kwargs):
        if full["now"]:
            raise VismemError(f"cannot write event frame {path}: No space left on device")
        return real_save(path, *args, **kwargs)

    monkeypatch.setattr(os, "write", write)
    monkeypatch.setattr(loop_module, "save_event_jpeg", save)
    options = LoopOptions(
        threshold=0.0, min_gap_s=0.0, signal="score", rearm=None, log_path=log, events_dir=events_dir
    )
    loop = OnlineLoop(small_bundle, options=options)
    with open_source(sample_video("bikes.mp4"), frame_range=(0, 40)) as source:
        for frame in source:
            full["now"] = 10 <= frame.index < 20
            if frame.index == 20:
                time.sleep(1.1)  # past the first backoff: the next event's picture is tried again
            assert loop.process(frame).event  # threshold 0: every frame is an event
    loop.close()
    assert loop.frames == 40
    assert [row.frame for row in _frames(log)] == list(range(40))
    events = read_records(events_dir / "events.jsonl").events
    assert [event.frame for event in events] == list(range(40))
    pictured = {event.frame for event in events if event.image}
    assert pictured >= set(range(10)) | set(range(20, 40)) and not pictured & set(range(10, 20))
    assert {path.name for path in events_dir.glob("*.jpg")} == {f"frame_{i:06d}.jpg" for i in pictured}
    health = loop.output_health()
    assert health["log"].lost == 0 and health["log"].failures >= 1 and health["log"].written == 40
    assert health["images"].lost == 10 and health["images"].written == 30
    assert health["images"].problem() == "event images lost 10 images"


def test_a_restart_keeps_every_line_and_continues_the_image_numbering(
    small_bundle: Path, tmp_path: Path
) -> None:
    log, events_dir, video = tmp_path / "frames.jsonl", tmp_path / "events", tmp_path / "annotated.mp4"
    args = [
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        str(sample_video("bikes.mp4")),
        "--log",
        str(log),
        "--events",
        str(events_dir),
        "--video",
        str(video),
        "--max-frames",
        "30",
        "--event-signal",
        "score",  # the fresh memory's first frames score high: events to number
        "--threshold",
        "0.4",
        "--quiet",
    ]
    assert main(args) == 0
    first = read_records(log).records
    first_events = read_records(events_dir / "events.jsonl").records
    assert len(first) == 30 and first_events
    with RecordLog(events_dir / "events.jsonl", append=True) as events:  # what the MAVLink link sent
        for index in range(5):
            events.write(
                MessageRecord(1.0, [{"msg": "CAMERA_IMAGE_CAPTURED"}], frame=index, image_index=index)
            )
    with open(log, "a") as crashed:
        crashed.write('{"schema":1,"kind":"frame","frame":30,"t_')  # killed mid-line
    restarted = OnlineLoop(small_bundle, options=LoopOptions(events_dir=events_dir))
    assert restarted.first_image_index == 5  # the camera protocol's image indices only grow
    restarted.close()
    assert main(args) == 0
    again = read_records(log)
    assert again.records[:30] == first and len(again.frames) == 60 and again.skipped == 1
    assert read_records(events_dir / "events.jsonl").records[: len(first_events)] == first_events
    assert video_is_readable(video) and video_is_readable(tmp_path / "annotated.1.mp4")


def _start_run(bundle: Path, tmp_path: Path, *extra: str) -> subprocess.Popen:
    bikes = str(sample_video("bikes.mp4"))
    command = [
        sys.executable,
        "-c",
        "from vismem.tools.cli import entry; raise SystemExit(entry())",
        "run",
        "--bundle",
        str(bundle),
        "--source",
        bikes,
        "--state",
        str(tmp_path / "state.npz"),
        "--checkpoint-every",
        "0.2",
        "--log",
        str(tmp_path / "frames.jsonl"),
        "--threads",
        "1",
        *extra,
    ]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_checkpoint(tmp_path: Path, process: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and process.poll() is None:
        log = tmp_path / "frames.jsonl"
        if (tmp_path / "state.npz").exists() and log.exists() and len(log.read_text().splitlines()) > 40:
            return
        time.sleep(0.1)
    pytest.fail(f"no checkpoint within {timeout} s (rc={process.poll()})")


def test_sigkill_mid_run_resumes_from_the_last_checkpoint(small_bundle: Path, tmp_path: Path) -> None:
    process = _start_run(small_bundle, tmp_path)
    _wait_for_checkpoint(tmp_path, process)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=10)
    saved = load_state(tmp_path / "state.npz")  # complete and verified despite the kill
    assert saved.extra["frames"] > 0
    resumed = _vismem(
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        str(sample_video("bikes.mp4")),
        "--state",
        str(tmp_path / "state.npz"),
        "--max-frames",
        "5",
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"{saved.extra['frames']} frames" in resumed.stdout


def test_sigterm_saves_and_summarises(small_bundle: Path, tmp_path: Path) -> None:
    process = _start_run(small_bundle, tmp_path, "--checkpoint-every", "1000")
    _wait_for_checkpoint_or_frames = time.monotonic() + 60
    while time.monotonic() < _wait_for_checkpoint_or_frames:
        log = tmp_path / "frames.jsonl"
        if log.exists() and len(log.read_text().splitlines()) > 30:
            break
        time.sleep(0.1)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=30)
    assert process.returncode == 0, stderr
    assert "stopping on SIGTERM" in stdout and "summary" in stdout
    frames_logged = len((tmp_path / "frames.jsonl").read_text().splitlines())
    assert (
        load_state(tmp_path / "state.npz").extra["frames"] == frames_logged
    )  # the exit checkpoint is current


def test_corrupted_state_falls_back_and_says_so(small_bundle: Path, tmp_path: Path) -> None:
    state = tmp_path / "state.npz"
    state.write_bytes(b"PK\x03\x04 this is not a memory state")
    result = _vismem(
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        str(sample_video("bikes.mp4")),
        "--state",
        str(state),
        "--max-frames",
        "3",
    )
    assert result.returncode == 0, result.stderr
    assert "initial memory" in result.stdout
    assert list(tmp_path.glob("state.npz.corrupt-*")), "the damaged file is kept aside for inspection"
    assert load_state(state).extra["frames"] == 3


def test_bad_bundle_and_source_are_one_line_errors(small_bundle: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(small_bundle, broken)
    (broken / "step.onnx").write_bytes(b"garbage")
    for args, needle in [
        (
            ["--bundle", str(broken), "--source", str(sample_video("bikes.mp4"))],
            "step.onnx: sha256 does not match",
        ),
        (["--bundle", str(tmp_path / "absent"), "--source", "0"], "bundle folder not found"),
        (["--bundle", str(small_bundle), "--source", str(tmp_path / "nothing.mp4")], "no such file"),
        (
            ["--bundle", str(small_bundle), "--source", str(sample_video("bikes.mp4")), "--smooth", "0"],
            "--smooth must be",
        ),
    ]:
        result = _vismem("run", *args)
        assert result.returncode == 2, result.stderr
        assert (
            needle in result.stderr
            and result.stderr.strip().count("\n") == 0
            and "Traceback" not in result.stderr
        )


def test_run_without_torch(torch_free_python: Path, small_bundle: Path, tmp_path: Path) -> None:
    """The drone's environment: base install only, no torch anywhere."""
    script = torch_free_python.parent / "vismem"
    result = subprocess.run(
        [
            str(script),
            "run",
            "--bundle",
            str(small_bundle),
            "--source",
            str(sample_video("bikes.mp4")),
            "--max-frames",
            "40",
            "--log",
            str(tmp_path / "frames.jsonl"),
            "--state",
            str(tmp_path / "state.npz"),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert result.returncode == 0, result.stderr
    assert len(_frames(tmp_path / "frames.jsonl")) == 40
    probe = subprocess.run([str(torch_free_python), "-c", "import torch"], capture_output=True)
    assert probe.returncode != 0


@needs_ffmpeg
def test_live_stream_drop_out_keeps_the_memory(small_bundle: Path, tmp_path: Path) -> None:
    port = free_port()
    streamer = Streamer(sample_video("bikes.mp4"), f"tcp://127.0.0.1:{port}?listen=1")
    streamer.start()
    command = [
        sys.executable,
        "-c",
        "from vismem.tools.cli import entry; raise SystemExit(entry())",
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        f"tcp://127.0.0.1:{port}",
        "--max-frames",
        "60",
        "--log",
        str(tmp_path / "frames.jsonl"),
    ]
    time.sleep(1.0)  # ffmpeg listening
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
            (tmp_path / "frames.jsonl").exists()
            and len((tmp_path / "frames.jsonl").read_text().splitlines()) >= 20
        ):
            time.sleep(0.1)
        streamer.stop()  # the stream drops out
        time.sleep(2.0)
        before = len((tmp_path / "frames.jsonl").read_text().splitlines())
        assert process.poll() is None, "the loop must wait for the stream, not exit"
        streamer.start()  # and comes back
        stdout, stderr = process.communicate(timeout=90)
    finally:
        streamer.stop()
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, stderr
    rows = _frames(tmp_path / "frames.jsonl")
    assert len(rows) == 60 and before < 60
    indices = [row.frame for row in rows]
    assert indices == sorted(indices) and len(set(indices)) == 60  # live indices keep counting across the gap


def test_run_and_eval_share_the_detector_flags() -> None:
    """One set of detector flags (tools.run.add_detector_arguments): run and eval parse them alike
    into the loop's options; run's old --signal is gone (eval's --signal scores score or level)."""
    from vismem.tools import evaluate
    from vismem.tools import run as run_tool

    detector = ["--event-signal", "zscore", "--threshold-k", "3.5", "--rearm", "0.2", "--min-gap", "2"]
    detector += ["--threshold-rule", "raise"]
    run_args = run_tool.build_parser().parse_args(
        ["--bundle", "b", "--source", "0", *detector, "--budget", "5"]
    )
    eval_args = evaluate.build_parser().parse_args(["--signal", "level", *detector, "--budget", "5"])
    options = run_tool.loop_options(run_args)
    assert (options.signal, options.threshold_k, options.rearm, options.min_gap_s) == (
        "zscore",
        3.5,
        0.2,
        2.0,
    )
    assert options.budget_per_minute == 5 and options.threshold is None and options.threshold_rule == "raise"
    assert run_tool.detector_options(eval_args) == run_tool.detector_options(run_args)
    assert eval_args.signal == "level"
    defaults = run_tool.detector_options(evaluate.build_parser().parse_args([]))
    assert defaults == LoopOptions()
    with pytest.raises(VismemError, match="unrecognized arguments: --signal rise"):
        run_tool.build_parser().parse_args(["--bundle", "b", "--source", "0", "--signal", "rise"])


def test_a_fixed_threshold_survives_a_resume(small_bundle: Path, tmp_path: Path) -> None:
    """The saved INT_THR_K is restored before INT_THRESHOLD and would derive the threshold again:
    --threshold wins over it, on the first run and on the one that resumes the state."""
    from vismem.tools.run import build_parser, run_session

    bikes, state = str(sample_video("bikes.mp4")), tmp_path / "state.npz"
    flags = ["--bundle", str(small_bundle), "--source", bikes, "--state", str(state), "--max-frames", "6"]
    for attempt in ("first", "resumed"):
        printed: list[str] = []
        outcome = run_session(
            build_parser().parse_args([*flags, "--threshold", "0.4"]), bikes, printed.append
        )
        detector = outcome.loop.detector
        assert (detector.threshold, detector.threshold_source) == (0.4, "explicit"), (attempt, printed)
        assert "threshold 0.4" in "\n".join(printed) and "(--threshold)" in "\n".join(printed)
        assert load_state(state).extra["params"]["INT_THRESHOLD"] == pytest.approx(0.4)
    # --threshold-k wins over the saved fixed threshold: the threshold is derived again
    outcome = run_session(build_parser().parse_args([*flags, "--threshold-k", "8"]), bikes, lambda line: None)
    assert outcome.loop.detector.threshold_source == "adaptive" and outcome.loop.detector.k == 8.0


def test_a_calibration_of_another_score_scale_is_not_used(small_bundle: Path) -> None:
    """A calibration records the score key it was measured on: another mode, number of cells or border
    puts the score on another scale (a border of 1 about a third lower), so its threshold is not used;
    states from before the key recorded the mode alone, which matches no local-mode bundle's key."""
    from dataclasses import replace

    from vismem.runtime.calibration import CALIBRATION_KEY, ScoreCalibration

    bundle = load_bundle(small_bundle)
    channels = bundle.feature_shape[0]
    assert bundle.score_key == bundle.memory.score_key(channels)
    held_out = [0.1, 0.12, 0.11, 0.13, 0.1, 0.12]
    others = [
        replace(bundle.memory, score_border=1 - bundle.memory.score_border),
        replace(bundle.memory, score_cells=bundle.memory.score_cells + 1),
        replace(bundle.memory, score="global", score_border=0),
        replace(bundle.memory, score="nearest_cell"),
    ]
    keys = {config.score_key(channels) for config in others}
    assert len(keys) == len(others) and bundle.score_key not in keys
    for key in keys:
        loop = OnlineLoop(
            bundle, options=LoopOptions(calibration=ScoreCalibration.of(key, "rise", held_out, held_out))
        )
        assert loop.detector.calibration is None and loop.detector.threshold_source == "adaptive", key
    same = ScoreCalibration.of(bundle.score_key, "rise", held_out, held_out)
    assert OnlineLoop(bundle, options=LoopOptions(calibration=same)).detector.calibration == same
    # an entry from before the key: its mode alone, read back but matching no local-mode key
    legacy = {name: value for name, value in same.to_extra().items() if name != "score_key"}
    legacy["score_mode"] = bundle.memory.score
    older = ScoreCalibration.from_extra({CALIBRATION_KEY: legacy})
    assert older is not None and older.score_key == bundle.memory.score
    assert OnlineLoop(bundle, options=LoopOptions(calibration=older)).detector.calibration is None


def test_a_global_calibration_from_before_the_key_is_still_used(small_score_bundles: dict[str, Path]) -> None:
    """The global score has no cells or border: its key is its mode, so an older state's entry fits."""
    from vismem.runtime.calibration import CALIBRATION_KEY, ScoreCalibration

    bundle = load_bundle(small_score_bundles["global"])
    assert bundle.score_key == "global"
    held_out = [0.01, 0.012, 0.011, 0.013, 0.01, 0.012]
    entry = ScoreCalibration.of("global", "rise", held_out, held_out).to_extra()
    entry["score_mode"] = entry.pop("score_key")
    older = ScoreCalibration.from_extra({CALIBRATION_KEY: entry})
    assert OnlineLoop(bundle, options=LoopOptions(calibration=older)).detector.calibration == older


def test_a_memory_reset_drops_the_calibration_and_the_policy_state(small_bundle: Path) -> None:
    """The calibration was measured on the learned memory, gone after MAV_CMD_USER_1: the threshold
    adapts online again (warm-up included), the policy is armed with no gap history, and the
    checkpoints carry no calibration."""
    from vismem.runtime.calibration import CALIBRATION_KEY, ScoreCalibration
    from vismem.runtime.mavlink_params import LiveParameters
    from vismem.tools.run import checkpoint_extra

    bundle = load_bundle(small_bundle)
    held_out = [0.1, 0.12, 0.11, 0.13, 0.1, 0.12]
    calibration = ScoreCalibration.of(bundle.score_key, "score", held_out, held_out)
    options = LoopOptions(signal="score", smoothing_frames=1, calibration=calibration, min_gap_s=100.0)
    loop = OnlineLoop(bundle, options=options)
    params = LiveParameters(loop)
    assert loop.detector.threshold_source == "calibration"
    assert checkpoint_extra(loop, params)[CALIBRATION_KEY] == calibration.to_extra()
    source = open_source(str(sample_video("bikes.mp4")))
    try:
        frames = [next(iter(source)) for _ in range(3)]
    finally:
        source.close()
    events = [loop.process(frame).event for frame in frames]
    assert events[0]  # the first frame of a new scene is above the calm calibration
    loop.reset_memory()
    assert loop.detector.calibration is None and loop.options.calibration is None
    assert loop.detector.threshold_source == "adaptive" and loop.detector.threshold is None  # warm-up
    # a fresh policy: armed, and no 100 s gap left over from the event at frame 0
    assert loop.detector.policy.armed and loop.detector.policy.decide(3, frames[2].t + 0.1, 1e3)
    assert CALIBRATION_KEY not in checkpoint_extra(loop, params)


def test_the_loops_event_signal_is_over_the_scored_cells_of_each_read(small_bundle: Path) -> None:
    """The default event signal, by hand from what the loop read: the mean of the 4 largest local
    rises of the cells inside the score border (here a border of 1 on the 4x4 map: its inner 2x2,
    too small for sides), 0 first."""
    from dataclasses import replace

    bundle = load_bundle(small_bundle)
    # the border of the signal only: the graphs were exported with border 0 and score every cell
    bundle = replace(bundle, memory=replace(bundle.memory, score_border=1))

    class Recorder:
        def __init__(self) -> None:
            self.maps: list[np.ndarray] = []
            self.levels: list[float] = []

        def on_frame(self, result) -> None:
            self.maps.append(np.array(result.score_map, dtype=np.float64))
            self.levels.append(result.level)

    recorder = Recorder()
    loop = OnlineLoop(bundle, options=LoopOptions())
    loop.listeners.append(recorder)
    assert loop.detector.signal.name == "local_rise4"
    source = open_source(str(sample_video()))
    try:
        for frame, _ in zip(source, range(40)):
            loop.process(frame)
    finally:
        source.close()
        loop.close()
    inner = np.array(recorder.maps)[:, 1:3, 1:3]
    want = local_rise_levels(inner, 4)
    np.testing.assert_allclose(recorder.levels, want, rtol=1e-12, atol=1e-12)
    every_cell = local_rise_levels(np.array(recorder.maps), 4)
    assert not np.allclose(recorder.levels, every_cell)  # the border cells were left out
