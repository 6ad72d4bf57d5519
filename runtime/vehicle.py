"""What the loop knows about the vehicle it flies on: the latest position, the autopilot's clock,
and the autopilot's system id, each with its age.

The MAVLink receiver thread feeds it (GLOBAL_POSITION_INT, SYSTEM_TIME, HEARTBEAT); the loop
thread asks it for a geotag when it records a frame. A position older than ``max_age_s``
(INT_GEO_AGE) tags nothing: a drone moving at 10 m/s is 10 m away from a 1 s old fix, and a
wrong position is worse than none. All times are on one monotonic clock (``clock``), so a
jump of the wall clock never makes a stale fix look fresh.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Geotag", "PositionFix", "VehicleState"]


@dataclass(frozen=True)
class PositionFix:
    """A WGS84 position as the autopilot reported it, in MAVLink's integer units."""

    lat_e7: int  # degrees * 1e7
    lon_e7: int
    alt_mm: int  # above mean sea level
    relative_alt_mm: int  # above home
    received_at: float  # on the VehicleState's clock


@dataclass(frozen=True)
class Geotag:
    """Where a frame was taken: degrees and metres, and how old the position was when tagged."""

    lat_deg: float
    lon_deg: float
    alt_m: float  # above mean sea level
    relative_alt_m: float  # above home
    age_s: float
    system_id: int | None = None  # the autopilot that reported the position

    @staticmethod
    def from_fix(fix: PositionFix, age_s: float, system_id: int | None) -> Geotag:
        return Geotag(
            fix.lat_e7 / 1e7,
            fix.lon_e7 / 1e7,
            fix.alt_mm / 1e3,
            fix.relative_alt_mm / 1e3,
            max(0.0, age_s),
            system_id,
        )


class VehicleState:
    """The latest position, autopilot time and system id; thread-safe (one writer, any readers)."""

    def __init__(self, max_age_s: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.max_age_s = float(max_age_s)
        self.clock = clock
        self._lock = threading.Lock()
        self._fix: PositionFix | None = None
        self._utc: tuple[int, float] | None = None  # (time_unix_usec, received_at)
        self._system_id: int | None = None

    # ------------------------------------------------------------------ fed by the receiver

    def update_position(
        self, lat_e7: int, lon_e7: int, alt_mm: int, relative_alt_mm: int, at: float | None = None
    ) -> None:
        """A GLOBAL_POSITION_INT from the autopilot. (0, 0) means "no fix" in MAVLink: ignored."""
        if lat_e7 == 0 and lon_e7 == 0:
            return
        fix = PositionFix(
            int(lat_e7), int(lon_e7), int(alt_mm), int(relative_alt_mm), self.clock() if at is None else at
        )
        with self._lock:
            self._fix = fix

    def update_time(self, time_unix_usec: int, at: float | None = None) -> None:
        """A SYSTEM_TIME from the autopilot (0 = the autopilot does not know the time: ignored)."""
        if time_unix_usec <= 0:
            return
        with self._lock:
            self._utc = (int(time_unix_usec), self.clock() if at is None else at)

    @property
    def system_id(self) -> int | None:
        """The autopilot's MAVLink system id, once it was heard."""
        return self._system_id

    @system_id.setter
    def system_id(self, value: int | None) -> None:
        self._system_id = None if value is None else int(value)

    # ------------------------------------------------------------------ asked by the loop

    def fix(self) -> tuple[PositionFix, float] | None:
        """The latest position and its age in seconds, however old (None: never had one)."""
        with self._lock:
            fix = self._fix
        if fix is None:
            return None
        return fix, self.clock() - fix.received_at

    def geotag(self, now: float | None = None) -> Geotag | None:
        """The position to tag a frame with: the latest one if at most ``max_age_s`` old, else None."""
        with self._lock:
            fix = self._fix
        if fix is None:
            return None
        age = (self.clock() if now is None else now) - fix.received_at
        if age > self.max_age_s:
            return None
        return Geotag.from_fix(fix, age, self._system_id)

    def utc_us(self, now: float | None = None) -> int:
        """The autopilot's UTC time in microseconds, carried forward on the monotonic clock (0 = unknown)."""
        with self._lock:
            reference = self._utc
        if reference is None:
            return 0
        return int(reference[0] + ((self.clock() if now is None else now) - reference[1]) * 1e6)
