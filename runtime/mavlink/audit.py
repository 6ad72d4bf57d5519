"""The MAVLink link's audit trail: every parameter change, command and link event becomes an
AuditRecord in the events log, and a flood of identical ones becomes a few counted records.

The first audit of a kind is written at once. Identical ones (the same ``what`` and details:
the same command from the same source with the same result, say) that follow within
``window_s`` are only counted, and written as one record when that window ends, its details
those of the audit plus ``count`` (how many identical audits the record stands for) and
``over_s`` (from the first of them to the last). A flood of 100 commands a second thus writes
about two records a second per kind instead of a hundred lines.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["AUDIT_WINDOW_S", "AuditAggregator"]

AUDIT_WINDOW_S = 1.0


@dataclass
class _Window:
    """An audit written at ``opened``, and the identical ones counted since."""

    what: str
    details: dict[str, Any]
    opened: float
    count: int = 0
    first: float | None = None
    last: float | None = None


class AuditAggregator:
    """Writes audits through ``write(what, **details)`` (the loop's ``audit``: any thread), identical
    ones within ``window_s`` aggregated. Thread-safe; ``flush`` writes the windows that ended (the
    link calls it from its receiver thread), ``close`` writes all and stops aggregating."""

    def __init__(
        self,
        write: Callable[..., None],
        window_s: float = AUDIT_WINDOW_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._write = write
        self.window_s = window_s
        self.clock = clock
        self._windows: dict[str, _Window] = {}
        self._lock = threading.Lock()
        self._closed = False

    def audit(self, what: str, **details: Any) -> None:
        """Record one audit: written now, or counted if an identical one was written within the window."""
        now = self.clock()
        key = what + json.dumps(details, sort_keys=True, default=str)
        with self._lock:
            ended = self._take_ended(now)
            window = None if self._closed else self._windows.get(key)
            if window is not None:
                window.count += 1
                window.first = now if window.first is None else window.first
                window.last = now
            elif not self._closed:
                self._windows[key] = _Window(what, details, now)
        self._write_counted(ended)
        if window is None:
            self._write(what, **details)

    def flush(self, now: float | None = None) -> None:
        """Write the counted audits of the windows that ended."""
        with self._lock:
            ended = self._take_ended(self.clock() if now is None else now)
        self._write_counted(ended)

    def close(self) -> None:
        """Write every counted audit; from now on each audit is written as it comes."""
        with self._lock:
            ended, self._windows, self._closed = list(self._windows.values()), {}, True
        self._write_counted(ended)

    def _take_ended(self, now: float) -> list[_Window]:
        ended = [key for key, window in self._windows.items() if now - window.opened >= self.window_s]
        return [self._windows.pop(key) for key in ended]

    def _write_counted(self, windows: list[_Window]) -> None:
        for window in sorted(windows, key=lambda w: w.opened):
            if window.count:
                over = round(window.last - window.first, 3)
                self._write(window.what, **window.details, count=window.count, over_s=over)
