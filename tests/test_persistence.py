"""Persistent memory: resume order, previous good copy, corrupt files set aside, checkpoints, signals."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vismem.core.errors import BundleError, StateError
from vismem.core.memory_config import MemoryConfig
from vismem.runtime.bundle import (
    INITIAL_STATE,
    Bundle,
    InputSpec,
    Portability,
    load_bundle,
)
from vismem.runtime.persistence import (
    Checkpointer,
    SignalHandlers,
    StateStore,
    install_signal_handlers,
    previous_path,
)
from vismem.runtime.state import MemoryState, load_state, save_state

SIZE, FEATURE = 4, (3, 5, 6)
REPO = Path(__file__).resolve().parents[1]


def _bundle(folder: Path, size: int = SIZE, feature: tuple[int, int, int] = FEATURE) -> Bundle:
    """A real Bundle object over a folder holding only the initial memory (no graphs needed here)."""
    folder.mkdir(parents=True, exist_ok=True)
    save_state(
        folder / INITIAL_STATE,
        MemoryState(np.zeros((size, *feature), np.float32), np.zeros(size, np.float32)),
    )
    return Bundle(
        path=folder,
        manifest={},
        input=InputSpec(32, 32, "RGB", (0.5, 0.5, 0.5), (0.25, 0.25, 0.25), "INTER_AREA"),
        feature_shape=feature,
        memory=MemoryConfig(size, 0.5, 0.5),
        event_threshold=0.25,
        portability=Portability(
            8, "1.16.3", "1.32.0", 1e-5, 1e-4, {"op": (1e-5, 1e-4), "matmul": (1e-4, 1e-3)}
        ),
    )


def _state(value: float, size: int = SIZE, feature: tuple[int, int, int] = FEATURE) -> MemoryState:
    rng = np.random.default_rng(int(value * 1000))
    memory = (value + rng.standard_normal((size, *feature))).astype(np.float32)
    return MemoryState(memory, np.full(size, value, np.float32))


def _same(a: MemoryState, b: MemoryState) -> bool:
    return bool(
        np.array_equal(a.memory, b.memory) and np.array_equal(a.usage, b.usage) and a.extra == b.extra
    )


@pytest.fixture
def bundle(tmp_path: Path) -> Bundle:
    return _bundle(tmp_path / "bundle")


@pytest.fixture
def store(tmp_path: Path, bundle: Bundle) -> StateStore:
    return StateStore(tmp_path / "run" / "state.npz", bundle)


@pytest.fixture(autouse=True)
def _run_folder(tmp_path: Path) -> None:
    (tmp_path / "run").mkdir()


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_no_state_file_starts_from_the_initial_memory(store: StateStore, bundle: Bundle) -> None:
    state, message = store.resume()
    assert _same(state, bundle.initial_state())
    assert "no state file yet" in message and "initial memory" in message and str(store.path) in message
    assert _names(store.path.parent) == []  # resuming writes nothing


def test_save_then_resume_gives_back_arrays_and_extra(store: StateStore, bundle: Bundle) -> None:
    extra = {"frames": 1234, "tuned": {"threshold": np.float32(0.25), "rates": (0.5, 0.75)}, "time": 1.5e9}
    store.save(_state(1.0), extra)
    state, message = StateStore(store.path, bundle).resume()
    np.testing.assert_array_equal(state.memory, _state(1.0).memory)
    np.testing.assert_array_equal(state.usage, _state(1.0).usage)
    assert state.extra == {"frames": 1234, "tuned": {"threshold": 0.25, "rates": [0.5, 0.75]}, "time": 1.5e9}
    assert f"resumed from {store.path}" in message and "1234 frames" in message
    assert _names(store.path.parent) == ["state.npz"]  # first save: nothing to keep as .prev yet


def test_two_saves_keep_the_previous_good_copy(store: StateStore) -> None:
    store.save(_state(1.0), {"frames": 1})
    store.save(_state(2.0), {"frames": 2})
    assert _names(store.path.parent) == ["state.npz", "state.npz.prev"]
    assert load_state(store.prev_path).extra == {"frames": 1}
    np.testing.assert_array_equal(load_state(store.prev_path).memory, _state(1.0).memory)
    np.testing.assert_array_equal(load_state(store.path).memory, _state(2.0).memory)
    store.save(_state(3.0), {"frames": 3})
    assert load_state(store.prev_path).extra == {"frames": 2} and load_state(store.path).extra == {
        "frames": 3
    }


def test_truncated_state_falls_back_to_the_previous_copy(
    store: StateStore, bundle: Bundle, caplog: pytest.LogCaptureFixture
) -> None:
    store.save(_state(1.0), {"frames": 10})
    store.save(_state(2.0), {"frames": 20})
    store.path.write_bytes(store.path.read_bytes()[:-100])
    with caplog.at_level(logging.WARNING):
        state, message = StateStore(store.path, bundle).resume()
    assert state.extra == {"frames": 10}
    np.testing.assert_array_equal(state.memory, _state(1.0).memory)
    assert any(r.levelno == logging.WARNING and str(store.path) in r.getMessage() for r in caplog.records)
    assert "unreadable" in message and f"resumed from {store.prev_path}" in message and "kept as" in message
    (aside,) = store.path.parent.glob("state.npz.corrupt-*")
    assert str(aside) in message
    assert not store.path.exists() and store.prev_path.exists()
    # The next checkpoint neither overwrites the damaged file nor loses the copy we resumed from.
    resumed = StateStore(store.path, bundle)
    resumed.save(_state(3.0), {"frames": 30})
    assert load_state(store.prev_path).extra == {"frames": 10} and aside.exists()


def test_flipped_byte_is_caught_and_both_bad_means_initial_memory(
    store: StateStore, bundle: Bundle, caplog: pytest.LogCaptureFixture
) -> None:
    store.save(_state(1.0))
    store.save(_state(2.0))
    for path in (store.path, store.prev_path):  # damage the arrays inside an intact zip: checksum only
        with np.load(path) as archive:
            arrays = dict(archive)
        arrays["memory"][0, 0, 0, 0] += 1.0
        np.savez(path.with_suffix(".tmp.npz"), **arrays)
        os.replace(path.with_suffix(".tmp.npz"), path)
    store.prev_path.write_bytes(b"")  # and make .prev an empty file
    with caplog.at_level(logging.WARNING):
        state, message = StateStore(store.path, bundle).resume()
    assert _same(state, bundle.initial_state())
    assert "checksum mismatch" in message and "unreadable" in message
    assert message.endswith("starting from the bundle's initial memory")
    assert len(list(store.path.parent.glob("state.npz.corrupt-*"))) == 1
    assert len(list(store.path.parent.glob("state.npz.prev.corrupt-*"))) == 1
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) >= 2


def test_state_of_another_bundle_falls_back_and_says_why(
    tmp_path: Path, store: StateStore, bundle: Bundle
) -> None:
    other = StateStore(store.path, _bundle(tmp_path / "other", size=SIZE + 2))
    other.save(_state(1.0, size=SIZE + 2), {"frames": 5})
    state, message = store.resume()
    assert _same(state, bundle.initial_state())
    assert "memory state has shape (6, 3, 5, 6)" in message and "(4, 3, 5, 6)" in message
    (aside,) = store.path.parent.glob("state.npz.mismatch-*")
    assert load_state(aside).extra == {"frames": 5}  # the other bundle's memory is kept intact


def test_missing_state_with_a_previous_copy_resumes_from_it(store: StateStore, bundle: Bundle) -> None:
    store.save(_state(1.0), {"frames": 1})
    store.save(_state(2.0), {"frames": 2})
    store.path.unlink()
    state, message = StateStore(store.path, bundle).resume()
    assert (
        state.extra == {"frames": 1} and "missing" in message and f"resumed from {store.prev_path}" in message
    )


def test_crash_before_the_rename_leaves_the_state_intact(
    store: StateStore, bundle: Bundle, monkeypatch: pytest.MonkeyPatch
) -> None:
    store.save(_state(1.0), {"frames": 1})
    store.save(_state(2.0), {"frames": 2})
    real_replace = os.replace

    def killed_before_rename(source: str | os.PathLike, target: str | os.PathLike) -> None:
        if Path(target) == store.path:
            raise KeyboardInterrupt("killed between fsync and rename")
        real_replace(source, target)

    monkeypatch.setattr(os, "replace", killed_before_rename)
    with pytest.raises(KeyboardInterrupt):
        store.save(_state(3.0), {"frames": 3})
    monkeypatch.undo()
    assert load_state(store.path).extra == {"frames": 2}  # the old checkpoint, complete
    assert load_state(store.prev_path).extra == {"frames": 2}
    # A writer killed mid-write (SIGKILL: no cleanup) leaves a partial temporary file behind:
    # it is never read, and resume clears it once its process is gone.
    (store.path.parent / ".state.npz.tmp-999999999").write_bytes(store.path.read_bytes()[:50])
    (store.path.parent / ".state.npz.k3x_9q.tmp-999999999").write_bytes(b"PK")  # write_atomic's name
    state, message = StateStore(store.path, bundle).resume()
    assert state.extra == {"frames": 2} and f"resumed from {store.path}" in message
    assert _names(store.path.parent) == ["state.npz", "state.npz.prev"]
    alive = store.path.parent / f".state.npz.k3x_9q.tmp-{os.getpid()}"  # its writer still runs: kept
    alive.write_bytes(b"PK")
    StateStore(store.path, bundle).resume()
    assert alive.exists()


def test_a_bad_state_found_at_save_time_is_not_kept_as_previous(store: StateStore, bundle: Bundle) -> None:
    store.save(_state(1.0), {"frames": 1})
    store.save(_state(2.0), {"frames": 2})
    store.path.write_bytes(b"garbage from elsewhere")  # replaced behind our back
    store.save(_state(3.0), {"frames": 3})
    assert load_state(store.prev_path).extra == {"frames": 1}  # the last good copy survives
    assert load_state(store.path).extra == {"frames": 3}
    (aside,) = store.path.parent.glob("state.npz.corrupt-*")
    assert aside.read_bytes() == b"garbage from elsewhere"


def test_a_good_state_from_outside_becomes_previous(store: StateStore, bundle: Bundle) -> None:
    save_state(store.path, _state(7.0, size=SIZE))  # e.g. copied in from another flight
    store.save(_state(8.0))
    np.testing.assert_array_equal(load_state(store.prev_path).memory, _state(7.0).memory)


def test_unsaveable_states_are_refused_and_leave_the_files(store: StateStore) -> None:
    store.save(_state(1.0), {"frames": 1})
    bad = _state(2.0)
    bad.memory[0, 0, 0, 0] = np.inf
    with pytest.raises(StateError, match="non-finite"):
        store.save(bad)
    with pytest.raises(StateError, match="needs"):
        store.save(_state(2.0, size=SIZE + 1))
    with pytest.raises(StateError, match="JSON-serialisable"):
        store.save(_state(2.0), {"when": object()})
    assert load_state(store.path).extra == {"frames": 1}


def test_a_bad_bundle_still_raises(tmp_path: Path, bundle: Bundle) -> None:
    (bundle.path / INITIAL_STATE).write_bytes(b"truncated")
    with pytest.raises(BundleError):
        StateStore(tmp_path / "run" / "state.npz", bundle).resume()


class _FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_checkpointer_saves_only_when_due(store: StateStore) -> None:
    clock, frames = _FakeClock(), [0]
    checkpointer = Checkpointer(
        store,
        lambda: _state(float(frames[0])),
        interval_s=5.0,
        get_extra=lambda: {"frames": frames[0]},
        clock=clock,
    )
    done = []
    for step in range(1, 23):  # 22 frames, 0.5 s apart: 11 s
        clock.now += 0.5
        frames[0] = step
        done.append(checkpointer.maybe_save())
    assert [i + 1 for i, saved in enumerate(done) if saved] == [10, 20]  # at 105 s and 110 s
    assert checkpointer.saves == 2 and checkpointer.last_save_time == 110.0
    assert checkpointer.last_save_duration_s is not None and checkpointer.last_save_duration_s >= 0
    assert load_state(store.path).extra == {"frames": 20} and load_state(store.prev_path).extra == {
        "frames": 10
    }
    assert checkpointer.final_save()  # on exit, due or not
    assert checkpointer.saves == 3 and load_state(store.path).extra == {"frames": 22}


def test_checkpointer_reports_failures_and_keeps_going(
    store: StateStore, caplog: pytest.LogCaptureFixture
) -> None:
    clock = _FakeClock()
    poisoned = MemoryState(np.full((SIZE, *FEATURE), np.nan, np.float32), np.zeros(SIZE))
    states = iter([_state(1.0), poisoned, _state(3.0)])
    checkpointer = Checkpointer(store, lambda: next(states), interval_s=1.0, clock=clock)
    results = []
    for _ in range(3):
        clock.now += 1.0
        with caplog.at_level(logging.ERROR):
            results.append(checkpointer.maybe_save())
    assert results == [True, False, True]
    assert checkpointer.saves == 2 and checkpointer.failures == 1 and checkpointer.last_error is None
    assert any("non-finite" in r.getMessage() for r in caplog.records if r.levelno == logging.ERROR)
    with pytest.raises(ValueError):
        Checkpointer(store, lambda: _state(1.0), interval_s=-1.0)


def test_checkpointer_counts_a_disk_that_refuses_the_file(tmp_path: Path, bundle: Bundle) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the run folder should be")
    store = StateStore(blocker / "state.npz", bundle)
    checkpointer = Checkpointer(store, lambda: _state(1.0), interval_s=0.0)
    assert checkpointer.maybe_save() is False  # logged and counted; the loop keeps flying
    assert checkpointer.failures == 1 and str(blocker / "state.npz") in checkpointer.last_error


def _wait_for(flag: SignalHandlers, seconds: float = 5.0) -> None:
    deadline = time.monotonic() + seconds
    while not flag and time.monotonic() < deadline:
        time.sleep(0.001)


def test_sigterm_and_sigint_request_a_stop_and_handlers_are_restored() -> None:
    before = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}
    calls: list[str] = []
    handlers = install_signal_handlers(lambda: calls.append("stop"))
    try:
        assert signal.getsignal(signal.SIGTERM) == handlers._handle
        os.kill(os.getpid(), signal.SIGTERM)
        _wait_for(handlers)
        assert handlers.stop_requested.is_set() and handlers.signal_name == "SIGTERM" and calls == ["stop"]
    finally:
        handlers.uninstall()
    assert {number: signal.getsignal(number) for number in before} == before
    handlers.uninstall()  # idempotent

    with SignalHandlers() as handlers:
        handlers.install()
        os.kill(os.getpid(), signal.SIGINT)  # the first Ctrl-C asks for a clean stop...
        _wait_for(handlers)
        assert handlers and handlers.signal_name == "SIGINT"
        with pytest.raises(KeyboardInterrupt):  # ...a second one forces the exit
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
    assert {number: signal.getsignal(number) for number in before} == before


def test_signal_handlers_need_the_main_thread() -> None:
    import threading

    errors: list[BaseException] = []
    thread = threading.Thread(target=lambda: _catch(errors, install_signal_handlers))
    thread.start()
    thread.join()
    assert len(errors) == 1 and isinstance(errors[0], RuntimeError)


def _catch(errors: list[BaseException], function) -> None:
    try:
        function()
    except BaseException as error:  # noqa: BLE001 - handed back to the test
        errors.append(error)


WRITER = """
import signal, sys, time
import numpy as np
sys.path.insert(0, {tests!r})
from test_persistence import _bundle, _state
from vismem.runtime.persistence import Checkpointer, StateStore

bundle = _bundle(__import__("pathlib").Path({bundle!r}))
store = StateStore({state!r}, bundle)
frames = 0
checkpointer = Checkpointer(store, lambda: _state(float(frames % 50)), {interval!r},
                            get_extra=lambda: {{"frames": frames, "value": float(frames % 50)}})
while True:
    frames += 1
    if checkpointer.maybe_save():
        print(frames, flush=True)
    time.sleep(0.001)
"""


@pytest.mark.parametrize("interval", [0.05, 0.0])
def test_sigkill_never_corrupts_the_state(tmp_path: Path, bundle: Bundle, interval: float) -> None:
    state_path = tmp_path / "run" / "state.npz"
    script = tmp_path / "writer.py"
    script.write_text(
        WRITER.format(
            tests=str(REPO / "tests"),
            bundle=str(tmp_path / "writer-bundle"),
            state=str(state_path),
            interval=interval,
        )
    )
    log = tmp_path / "saved.txt"
    with open(log, "w") as out:
        process = subprocess.Popen(
            [sys.executable, str(script)], stdout=out, stderr=subprocess.PIPE, cwd=tmp_path
        )
    try:
        deadline = time.monotonic() + 30
        while not log.read_text().strip() and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.01)
        if not log.read_text().strip():
            pytest.fail(
                process.stderr.read().decode() if process.poll() is not None else "no checkpoint in 30 s"
            )
        time.sleep(1.0)
        assert process.poll() is None, process.stderr.read().decode()
        process.send_signal(signal.SIGKILL)
        process.wait(10)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        process.stderr.close()
    saved = [int(line) for line in log.read_text().split()]
    assert len(saved) >= 5 and saved[0] > 0

    state, message = StateStore(state_path, bundle).resume()
    frames = state.extra["frames"]
    # The last completed checkpoint, or the one whose rename landed just before the kill.
    assert frames >= saved[-1] > 0 and f"resumed from {state_path}" in message, message
    assert not list(state_path.parent.glob("*corrupt*"))
    expected = _state(float(frames % 50))
    np.testing.assert_array_equal(state.memory, expected.memory)  # the arrays of that very frame
    assert state.extra["value"] == float(frames % 50)
    previous = load_state(state_path.with_name("state.npz.prev"))
    assert (
        0 < previous.extra["frames"] <= frames
    )  # equal if killed after keeping .prev, before the new rename
    assert not [
        p for p in state_path.parent.iterdir() if ".tmp-" in p.name
    ]  # the killed writer's leftovers are gone


def test_an_unknown_compression_method_falls_back_like_a_checksum_failure(
    store: StateStore, bundle: Bundle
) -> None:
    """The state file is set aside and STATE.prev is resumed from, with one line saying why."""
    from state_damage import rewrite, set_compression

    store.save(_state(1.0), {"frames": 1})
    store.save(_state(2.0), {"frames": 2})
    store.path.write_bytes(set_compression(store.path.read_bytes(), 99))
    state, message = StateStore(store.path, bundle).resume()
    assert state.extra == {"frames": 1} and f"resumed from {store.prev_path}" in message
    assert "compression" in message and "\n" not in message
    (aside,) = store.path.parent.glob("state.npz.corrupt-*")
    assert str(aside) in message and not store.path.exists()
    # A format_version that is an array, under a matching checksum: the same fallback.
    store.save(_state(3.0), {"frames": 3})
    store.path.write_bytes(rewrite(store.path.read_bytes(), reseal=True, format_version=np.array([2, 2])))
    state, message = StateStore(store.path, bundle).resume()
    assert state.extra == {"frames": 1} and "format_version must be an integer" in message


def test_run_and_learn_fall_back_from_a_state_with_an_unknown_compression_method(
    small_bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """The reported crash: `vismem run` and `vismem learn` set the file aside and resume from STATE.prev."""
    from media import sample_video
    from state_damage import set_compression

    from vismem.tools.cli import main

    state = tmp_path / "run" / "flight.npz"
    run = ["run", "--bundle", str(small_bundle), "--source", str(sample_video("bikes.mp4"))]
    run += ["--state", str(state), "--max-frames", "3", "--checkpoint-every", "0", "--quiet"]
    assert main(run) == 0
    assert state.exists() and previous_path(state).exists()
    capsys.readouterr()
    state.write_bytes(set_compression(state.read_bytes(), 99))
    assert main(run) == 0
    captured = capsys.readouterr()
    assert f"resumed from {previous_path(state)}" in captured.out and "compression" in captured.out
    assert "Traceback" not in captured.err and len(list(state.parent.glob("flight.npz.corrupt-*"))) == 1
    assert load_state(state).extra["frames"] == 3  # and checkpointed again

    state.write_bytes(set_compression(state.read_bytes(), 99))
    learn = ["learn", "--bundle", str(small_bundle), "--source", str(sample_video("bikes.mp4"))]
    assert main([*learn, "--frames", ":4", "--state", str(state), "--epochs", "1", "--quiet"]) == 0
    captured = capsys.readouterr()
    (warning,) = captured.err.strip().splitlines()
    assert (
        warning.startswith("vismem learn: warning: an existing state is not usable: ")
        and "compression" in warning
    )
    assert len(list(state.parent.glob("flight.npz.corrupt-*"))) == 2
    load_bundle(small_bundle).check_state(load_state(state), state)
