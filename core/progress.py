"""A tiny text progress bar for long runtime jobs (short-term learning, encoding a folder).

No tqdm: it is not a runtime dependency. The bar writes to stderr (so stdout stays clean for
results and pipes):

- on a terminal it redraws one line in place with carriage returns (at most every
  ``refresh`` seconds) and erases it on ``close()``, so lines printed afterwards start clean;
- otherwise (a log file, a pipe, systemd's journal) carriage returns would pile up, so it
  writes a plain line at most every ``interval`` seconds, and a final line on ``close()`` only
  if it wrote one before: a job that ends quickly leaves nothing in the log.

Usage::

    bar = ProgressBar(len(items), "encoding")
    for item in items:
        ...
        bar.update(error=0.01)   # keyword arguments are shown after the count
    bar.close()

``ProgressBar`` itself fits the ``progress`` argument of the runtime's long jobs: a callable
``progress(total, label)`` returning an object with ``update(n=1, **postfix)`` and ``close()``.
"""

from __future__ import annotations

import sys
import time
from typing import IO, Any

WIDTH = 24  # characters of the bar itself


def _format_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _format_seconds(seconds: float) -> str:
    seconds = max(0.0, seconds)
    if seconds < 60:
        return f"{seconds:.1f}s"
    minutes, seconds = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes}:{seconds:02d}"


class ProgressBar:
    """Progress of ``total`` steps (None if unknown) under ``label``; see the module docstring.

    ``stream`` defaults to ``sys.stderr``; ``tty`` overrides the terminal detection;
    ``enabled=False`` makes every call a no-op (``--quiet``).
    """

    def __init__(
        self,
        total: int | None,
        label: str = "",
        *,
        stream: IO[str] | None = None,
        tty: bool | None = None,
        enabled: bool = True,
        interval: float = 10.0,
        refresh: float = 0.1,
    ) -> None:
        self.total = None if total is None else max(0, int(total))
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            try:
                tty = bool(isatty()) if isatty is not None else False
            except (OSError, ValueError):  # a closed or detached stream
                tty = False
        self.tty = tty
        self.enabled = enabled
        self.interval = interval
        self.refresh = refresh
        self.count = 0
        self.postfix: dict[str, Any] = {}
        self.start = time.monotonic()
        self._last_draw = float("-inf") if tty else self.start
        self._drawn_width = 0
        self._lines = 0  # plain lines written (non-terminal mode)
        self._closed = False

    # ------------------------------------------------------------------------------- text

    def text(self) -> str:
        """The current progress as one line (without the carriage return)."""
        elapsed = time.monotonic() - self.start
        parts = [self.label] if self.label else []
        if self.total:
            fraction = min(1.0, self.count / self.total)
            filled = int(round(fraction * WIDTH))
            parts.append(f"[{'#' * filled}{'.' * (WIDTH - filled)}] {self.count}/{self.total}")
            rest = ""
            if 0 < self.count < self.total:
                rest = f" <{_format_seconds(elapsed * (self.total - self.count) / self.count)}"
            parts.append(f"{100 * fraction:3.0f}% {_format_seconds(elapsed)}{rest}")
        else:
            parts.append(f"{self.count} {_format_seconds(elapsed)}")
        if self.postfix:
            parts.append(" ".join(f"{key}={_format_value(value)}" for key, value in self.postfix.items()))
        return " ".join(parts)

    # ------------------------------------------------------------------------------ updates

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Advance by ``n`` steps; keyword arguments replace the values shown after the count."""
        if self._closed:
            return
        self.count += n
        if postfix:
            self.postfix.update(postfix)
        if not self.enabled:
            return
        now = time.monotonic()
        finished = self.total is not None and self.count >= self.total
        if self.tty:
            if finished or now - self._last_draw >= self.refresh:
                self._draw()
                self._last_draw = now
        elif now - self._last_draw >= self.interval:
            self._line()
            self._last_draw = now

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # a closed stream must never stop the job
            self.enabled = False

    def _draw(self) -> None:
        line = self.text()
        padding = " " * max(0, self._drawn_width - len(line))
        self._write(f"\r{line}{padding}")
        self._drawn_width = len(line)

    def _line(self) -> None:
        self._write(self.text() + "\n")
        self._lines += 1

    def close(self) -> None:
        """Finish: erase the terminal line, or write a last plain line if any were written."""
        if self._closed:
            return
        self._closed = True
        if not self.enabled:
            return
        if self.tty:
            if self._drawn_width:
                self._write("\r" + " " * self._drawn_width + "\r")
        elif self._lines:
            self._line()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
