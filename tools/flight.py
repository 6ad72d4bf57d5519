"""A survey flight's track: where the vehicle was at every frame of a constructed sequence.

The constructed sequences (``tools/sequences/``) know where their camera looked: the view's
centre in map pixels for every frame. Given the map's scale (metres per pixel), a home position
and the flight's altitude, that is a flight track in WGS84: pixel x grows east, pixel y grows
south (north up), and the metres east/north of home become degrees by the local flat-earth
conversion (the report's map uses the same Earth radius, so its metres are the track's). The
autopilot stand-in (``tools/autopilot_standin.py``) flies it and the demo (``vismem demo
--flight``) tags its events with it, like a survey drone flying a straight pattern over a field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vismem.core.errors import VismemError
from vismem.tools.report.figures import EARTH_RADIUS_M

__all__ = ["GeoPoint", "FlightTrack", "flight_track", "ZURICH_FIELD"]


@dataclass(frozen=True)
class GeoPoint:
    """A WGS84 position: degrees, and metres above mean sea level."""

    lat_deg: float
    lon_deg: float
    alt_m: float


#: Home of the demo flight: PX4 SITL's default home, a field by Zurich's Irchelpark (488 m MSL),
#: a place ground stations' users know from the simulator.
ZURICH_FIELD = GeoPoint(47.3977419, 8.5455938, 488.0)


@dataclass(frozen=True)
class FlightTrack:
    """The vehicle at every frame: time, position (WGS84), altitude and heading, one row per frame.

    ``alt_m`` is above mean sea level (as a ``Geotag``'s); ``home`` is where the flight took off
    (the first frame, on the ground below it); ``east_m`` / ``north_m`` are metres from home.
    Heading is degrees clockwise from north, in [0, 360).
    """

    t_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    heading_deg: np.ndarray
    east_m: np.ndarray
    north_m: np.ndarray
    home: GeoPoint
    fps: float

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def relative_alt_m(self) -> np.ndarray:
        """Height above home, what GLOBAL_POSITION_INT calls relative_alt."""
        return self.alt_m - self.home.alt_m

    def velocity_m_s(self, frame: int) -> tuple[float, float, float]:
        """North, east, down speed at ``frame`` (m/s): its step to the next frame (the last frame's: the
        step before it)."""
        if len(self) < 2:
            return 0.0, 0.0, 0.0
        a, b = (frame, frame + 1) if frame + 1 < len(self) else (frame - 1, frame)
        dt = float(self.t_s[b] - self.t_s[a])
        return (
            float(self.north_m[b] - self.north_m[a]) / dt,
            float(self.east_m[b] - self.east_m[a]) / dt,
            -float(self.alt_m[b] - self.alt_m[a]) / dt,
        )

    def metres_from(self, frame: int, lat_deg: float, lon_deg: float) -> float:
        """Horizontal distance in metres from the track's position at ``frame`` to (lat, lon)."""
        north = math.radians(lat_deg - float(self.lat_deg[frame])) * EARTH_RADIUS_M
        east = (
            math.radians(lon_deg - float(self.lon_deg[frame]))
            * EARTH_RADIUS_M
            * math.cos(math.radians(self.home.lat_deg))
        )
        return math.hypot(north, east)


def flight_track(
    centres_px: np.ndarray,
    metres_per_pixel: float,
    fps: float,
    altitude_m: float,
    home: GeoPoint = ZURICH_FIELD,
    heading_deg: np.ndarray | None = None,
) -> FlightTrack:
    """The track of a camera whose view centre is ``centres_px`` (N, 2: x, y map pixels) per frame.

    The vehicle starts over home (frame 0's centre) and flies ``altitude_m`` above it; frame i
    is at t = i / fps. ``heading_deg`` (N) is the sequence's own heading where it has one, else
    the direction of travel (a frame that does not move keeps the heading before it; the first
    ones that do not, the first there is).
    """
    centres = np.asarray(centres_px, dtype=np.float64)
    if centres.ndim != 2 or centres.shape[1] != 2 or len(centres) < 1 or not np.isfinite(centres).all():
        raise VismemError(f"camera centres must be (frames, 2) finite map pixels, got shape {centres.shape}")
    for name, value in (("metres_per_pixel", metres_per_pixel), ("fps", fps)):
        if not (math.isfinite(value) and value > 0):
            raise VismemError(f"{name} must be a positive number, got {value}")
    if not math.isfinite(altitude_m):
        raise VismemError(f"altitude_m must be a finite number, got {altitude_m}")
    east = (centres[:, 0] - centres[0, 0]) * metres_per_pixel
    north = -(centres[:, 1] - centres[0, 1]) * metres_per_pixel
    lat = home.lat_deg + np.degrees(north / EARTH_RADIUS_M)
    lon = home.lon_deg + np.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    if heading_deg is None:
        heading = _travel_heading(east, north)
    else:
        heading = np.asarray(heading_deg, dtype=np.float64)
        if heading.shape != (len(centres),) or not np.isfinite(heading).all():
            raise VismemError(f"heading_deg must be {len(centres)} finite degrees, got shape {heading.shape}")
    return FlightTrack(
        t_s=np.arange(len(centres)) / float(fps),
        lat_deg=lat,
        lon_deg=lon,
        alt_m=np.full(len(centres), home.alt_m + float(altitude_m)),
        heading_deg=np.mod(heading, 360.0),
        east_m=east,
        north_m=north,
        home=home,
        fps=float(fps),
    )


def _travel_heading(east: np.ndarray, north: np.ndarray, still_m: float = 1e-3) -> np.ndarray:
    """Degrees clockwise from north of each frame's step to the next; a step under ``still_m`` keeps
    the heading before it (the last frame keeps its step's)."""
    steps_e, steps_n = np.diff(east, append=east[-1:]), np.diff(north, append=north[-1:])
    if len(east) > 1:
        steps_e[-1], steps_n[-1] = steps_e[-2], steps_n[-2]
    moving = np.hypot(steps_e, steps_n) >= still_m
    raw = np.degrees(np.arctan2(steps_e, steps_n))
    if not moving.any():
        return np.zeros(len(east))
    heading = np.empty(len(east))
    current = raw[np.argmax(moving)]  # before the first move: the first heading there is
    for i in range(len(east)):
        if moving[i]:
            current = raw[i]
        heading[i] = current
    return heading
