"""Persistent memory: resume from a state file, checkpoint it safely, stop cleanly on signals.

``--state FILE`` keeps two copies of the memory next to each other:

* ``FILE``       the latest checkpoint;
* ``FILE.prev``  the checkpoint before it (the previous good copy).

A checkpoint first makes ``FILE.prev`` the current ``FILE`` (a hard link, or a copy where the
file system has none, put in place with ``os.replace``), then writes the new ``FILE`` through
``save_state`` (temporary file, fsync, rename). At every instant both names hold a complete,
checksummed state, so a crash, a power cut or SIGKILL at any point loses at most the checkpoint
being written. Temporary files (``.FILE.<random>.tmp-<pid>``, ``.FILE.prev.tmp-<pid>``) are never read.

On start, ``StateStore.resume`` takes ``FILE`` if it verifies (checksum) and fits the bundle
(N, C, h, w); else ``FILE.prev``; else the bundle's initial memory, and says which in one line.
A bad ``FILE`` is never continued from and never overwritten: it is renamed aside for inspection,
to ``FILE.corrupt-<timestamp>`` (anything ``load_state`` refuses: a container zipfile or numpy
cannot read, members of the wrong type, dtype or shape, a checksum mismatch, non-finite values)
or ``FILE.mismatch-<timestamp>`` (a sound state whose shape belongs to another bundle).

``Checkpointer`` saves every T seconds from the loop itself (no thread), and ``SignalHandlers``
turns SIGINT and SIGTERM into a stop request so the loop ends its frame and makes its final
checkpoint outside the signal handler.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from vismem.core.errors import StateError
from vismem.runtime.state import MemoryState, _fsync_directory, load_state, save_state

PREVIOUS_SUFFIX = ".prev"
CORRUPT_TAG = "corrupt"  # unreadable, truncated, checksum mismatch, non-finite
MISMATCH_TAG = "mismatch"  # a sound state of another shape (another bundle's memory)

_LOG = logging.getLogger("vismem.runtime.persistence")


def previous_path(path: str | os.PathLike) -> Path:
    """Where the previous good copy of state file ``path`` lives: ``path`` + ``.prev``."""
    path = Path(path)
    return path.with_name(path.name + PREVIOUS_SUFFIX)


@dataclass(frozen=True)
class _FileIdentity:
    """What a file we wrote looked like, to recognise it later without re-reading it."""

    inode: int
    device: int
    size: int
    mtime_ns: int

    @classmethod
    def of(cls, path: Path) -> _FileIdentity | None:
        try:
            info = path.stat()
        except OSError:
            return None
        return cls(info.st_ino, info.st_dev, info.st_size, info.st_mtime_ns)


@dataclass(frozen=True)
class Resumed:
    """What ``StateStore.resume_record`` found: the state to start from and where it came from."""

    state: MemoryState
    origin: Path | None  # the state file resumed from; None: the bundle's initial memory
    problems: tuple[str, ...]  # why each state file before it was unusable (and where it was kept)
    message: str  # one line saying all of it


class StateStore:
    """One state file ``path`` and its previous good copy ``path.prev``, for one bundle.

    ``bundle`` needs ``initial_state()`` and ``check_state(state, origin)`` (a runtime ``Bundle``).
    """

    def __init__(self, path: str | os.PathLike, bundle: Any, log: logging.Logger | None = None) -> None:
        self.path = Path(path)
        self.prev_path = previous_path(self.path)
        self.bundle = bundle
        self.log = log if log is not None else _LOG
        # The identity of the file at ``path`` as we last wrote or verified it: a ``path`` that
        # still looks like that is known good, anything else is verified before it becomes .prev.
        self._known_good: _FileIdentity | None = None

    # -- resume ---------------------------------------------------------------------------

    def resume(self) -> tuple[MemoryState, str]:
        """The state to start from and a one-line message saying where it came from (``resume_record``)."""
        resumed = self.resume_record()
        return resumed.state, resumed.message

    def resume_record(self) -> Resumed:
        """The state to start from, the file it came from and why the files before it were skipped.

        Order: ``path``, then ``path.prev``, then the bundle's initial memory. A bad state file
        (whatever ``load_state`` refuses, or a state of another shape) is logged as a WARNING, set
        aside and skipped, never raised; only a bad bundle raises.
        """
        self._remove_stale_temporaries()
        notes: list[str] = []
        problems: list[str] = []
        if not self.path.exists():
            if not self.prev_path.exists():
                state = self.bundle.initial_state()
                message = f"no state file yet at {self.path}: starting from the bundle's initial memory"
                return self._report(Resumed(state, None, (), message))
            notes.append(f"{self.path} is missing")
        for candidate in (self.path, self.prev_path):
            if not candidate.exists():
                continue
            state, problem = self._try_load(candidate)
            if state is not None:
                if candidate == self.path:
                    self._known_good = _FileIdentity.of(candidate)
                where = (
                    f"resumed from {candidate} (checkpoint of {_mtime_text(candidate)}{_frames_text(state)})"
                )
                return self._report(Resumed(state, candidate, tuple(problems), "; ".join([*notes, where])))
            notes.append(problem)
            problems.append(problem)
        state = self.bundle.initial_state()
        message = "; ".join([*notes, "starting from the bundle's initial memory"])
        return self._report(Resumed(state, None, tuple(problems), message))

    def _try_load(self, candidate: Path) -> tuple[MemoryState | None, str]:
        """Load and check one state file; on failure warn, set it aside and say why."""
        try:
            state = load_state(candidate)
        except StateError as error:
            reason, tag = str(error), CORRUPT_TAG
        else:
            try:
                self.bundle.check_state(state, candidate)
                return state, ""
            except StateError as error:
                reason, tag = str(error), MISMATCH_TAG
        self.log.warning("unusable memory state %s: %s", candidate, reason)
        aside = self._set_aside(candidate, tag)
        kept = f"kept as {aside}" if aside is not None else "could not be moved aside"
        return None, f"{reason} ({kept})"

    def _set_aside(self, candidate: Path, tag: str) -> Path | None:
        """Rename a bad state file out of the way (``<name>.<tag>-<timestamp>``) for inspection."""
        stamp = time.strftime("%Y%m%dT%H%M%S")
        target = candidate.with_name(f"{candidate.name}.{tag}-{stamp}")
        number = 1
        while target.exists():
            number += 1
            target = candidate.with_name(f"{candidate.name}.{tag}-{stamp}-{number}")
        try:
            os.replace(candidate, target)
        except OSError as error:
            self.log.warning("could not move the unusable memory state %s aside: %s", candidate, error)
            return None
        _fsync_directory(candidate.parent)
        self.log.warning("moved the unusable memory state %s aside to %s", candidate, target)
        return target

    def _report(self, resumed: Resumed) -> Resumed:
        self.log.info("%s", resumed.message)
        return resumed

    def _remove_stale_temporaries(self) -> None:
        """Delete temporary files a killed writer left behind (only those whose process is gone)."""
        if os.name != "posix":
            return
        for name in (self.path.name, self.prev_path.name):
            for leftover in self.path.parent.glob(f".{name}.*tmp-*"):  # .NAME.tmp-PID, .NAME.XXXX.tmp-PID
                pid_text = leftover.name.rsplit("-", 1)[-1]
                if not pid_text.isdigit() or _process_alive(int(pid_text)):
                    continue
                try:
                    leftover.unlink()
                    self.log.info("removed %s, left by an interrupted checkpoint", leftover)
                except OSError:
                    pass

    # -- save -----------------------------------------------------------------------------

    def save(self, state: MemoryState, extra: dict[str, Any] | None = None) -> None:
        """Checkpoint ``state`` (with ``extra`` metadata replacing ``state.extra`` if given).

        The current file becomes ``.prev`` only if it is good: one we wrote (same identity) or one
        that verifies now. A bad one found here is set aside, not kept as the previous copy.
        Raises StateError (non-finite or wrong-shaped state) or OSError (disk); files then stay
        as they were (both remain complete).
        """
        if extra is not None:
            state = MemoryState(state.memory, state.usage, extra, state.usage_complement)
        self.bundle.check_state(state, self.path)
        if self.path.exists():
            if self._known_good is not None and _FileIdentity.of(self.path) == self._known_good:
                good = True
            else:
                loaded, problem = self._try_load(self.path)
                good = loaded is not None
                if not good:
                    self.log.warning("not keeping %s as the previous copy: %s", self.path, problem)
            if good:
                self._keep_previous()
        self._known_good = None
        save_state(self.path, state)
        self._known_good = _FileIdentity.of(self.path)

    def _keep_previous(self) -> None:
        """Make ``path.prev`` the current ``path`` atomically; ``path`` itself stays in place."""
        temporary = self.prev_path.with_name(f".{self.prev_path.name}.tmp-{os.getpid()}")
        try:
            if temporary.exists():
                temporary.unlink()
            try:
                os.link(self.path, temporary)  # no copying: the next save replaces path's inode
            except OSError:
                with open(self.path, "rb") as source, open(temporary, "wb") as target:
                    shutil.copyfileobj(source, target, 1 << 20)
                    target.flush()
                    os.fsync(target.fileno())
            os.replace(temporary, self.prev_path)
        finally:
            if temporary.exists():
                temporary.unlink()
        _fsync_directory(self.path.parent)


class Checkpointer:
    """Saves ``get_state()`` through a StateStore every ``interval_s`` seconds, and at the end.

    The loop calls ``maybe_save()`` each frame (one clock read when not due) and ``final_save()``
    on exit. A failed save (full disk, non-finite memory) is logged and counted, not raised: the
    files on disk stay complete, and the loop keeps flying. ``interval_s`` 0 saves at every call,
    ``math.inf`` only at the end. ``get_extra`` (optional) gives the metadata saved with each
    checkpoint (by convention ``"frames"``: frames processed, which ``resume`` reports; tuned
    parameters, time...).
    """

    def __init__(
        self,
        store: StateStore,
        get_state: Callable[[], MemoryState],
        interval_s: float,
        get_extra: Callable[[], dict[str, Any]] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not interval_s >= 0:
            raise ValueError(f"checkpoint interval must be >= 0 seconds, got {interval_s!r}")
        self.store = store
        self.get_state = get_state
        self.get_extra = get_extra
        self.interval_s = float(interval_s)
        self.clock = clock
        self.saves = 0
        self.failures = 0
        self.last_save_time: float | None = None  # clock() time of the last successful save
        self.last_save_duration_s: float | None = None
        self.last_error: str | None = None
        self._next_due = clock() + self.interval_s

    def maybe_save(self, now: float | None = None) -> bool:
        """Save if ``interval_s`` has passed since the last attempt; True if a save succeeded."""
        now = self.clock() if now is None else now
        if now < self._next_due:
            return False
        return self._save(now)

    def final_save(self, now: float | None = None) -> bool:
        """The checkpoint on exit, due or not; True if it succeeded."""
        return self._save(self.clock() if now is None else now)

    def _save(self, now: float) -> bool:
        self._next_due = now + self.interval_s if math.isfinite(self.interval_s) else math.inf
        started = time.perf_counter()
        try:
            extra = self.get_extra() if self.get_extra is not None else None
            self.store.save(self.get_state(), extra)
        except (StateError, OSError) as error:
            self.failures += 1
            self.last_error = str(error)
            self.store.log.error("checkpoint to %s failed: %s", self.store.path, error)
            return False
        self.saves += 1
        self.last_save_time = now
        self.last_save_duration_s = time.perf_counter() - started
        self.last_error = None
        return True


#: The signals that stop a run cleanly: Ctrl-C, a service manager's stop, and the hangup of an SSH
#: session that drops (SIGHUP does not exist on Windows).
STOP_SIGNALS: tuple[int, ...] = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)


class SignalHandlers:
    """Stop-signal handlers (:data:`STOP_SIGNALS`) that only request a stop; ``uninstall()``
    restores the previous ones.

    The handler sets ``stop_requested`` (and ``signal_name``) and calls ``on_stop``; it does no I/O,
    so the loop finishes its frame and saves outside it. A second SIGINT while stopping raises
    KeyboardInterrupt, so a person can still force a hung exit (the state files stay complete,
    as every write is atomic). A SIGHUP that is ignored when they are installed (``nohup``) stays
    ignored: whoever started the run asked it to outlive the terminal. Use as a context manager
    or call ``uninstall()``.
    """

    def __init__(
        self, on_stop: Callable[[], None] | None = None, signals: tuple[int, ...] | None = None
    ) -> None:
        self.on_stop = on_stop
        self.signals = signals if signals is not None else STOP_SIGNALS
        self.stop_requested = threading.Event()
        self.signal_name: str | None = None
        self._previous: dict[int, Any] = {}

    def install(self) -> SignalHandlers:
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("signal handlers can only be installed from the main thread")
        for number in self.signals:
            if number == getattr(signal, "SIGHUP", None) and signal.getsignal(number) == signal.SIG_IGN:
                continue  # nohup
            self._previous[number] = signal.signal(number, self._handle)
        return self

    def uninstall(self) -> None:
        """Put back the handlers that were there before (idempotent)."""
        while self._previous:
            number, previous = self._previous.popitem()
            signal.signal(number, previous if previous is not None else signal.SIG_DFL)

    def _handle(self, number: int, frame: FrameType | None) -> None:
        if self.stop_requested.is_set() and number == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(number).name
        self.stop_requested.set()
        if self.on_stop is not None:
            self.on_stop()

    def __bool__(self) -> bool:
        return self.stop_requested.is_set()

    def __enter__(self) -> SignalHandlers:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.uninstall()


def install_signal_handlers(on_stop: Callable[[], None] | None = None) -> SignalHandlers:
    """Make SIGINT, SIGTERM and SIGHUP request a clean stop (main thread only); see SignalHandlers."""
    return SignalHandlers(on_stop).install()


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists, owned by someone else
    return True


def _mtime_text(path: Path) -> str:
    try:
        return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(path.stat().st_mtime))
    except OSError:
        return "unknown time"


def _frames_text(state: MemoryState) -> str:
    frames = state.extra.get("frames")
    return f", {frames} frames" if isinstance(frames, int) and not isinstance(frames, bool) else ""
