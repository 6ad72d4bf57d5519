"""``hover_moving``: a hover while vehicles drive below; only a new kind of vehicle is new (held-out).

- *Ground*: ``ground_map`` (aero or textures) around P = (1250, 420): roads and blocks of aero3,
  or gravel on the texture map.
- *Camera*: hovers over P drifting +-15 px / +-10 px, with the usual shake.
- *Labelled*: a car (44 px, seen from above) that comes out at the left of the view at frame 80
  (half of it in sight: the label) and drives right; a truck (70 px, a second kind of vehicle)
  that comes in at the top at 240. Each is labelled at its first frame only.
- *Not labelled*: the car's later motion (it stops at 140, turns and drives out of the bottom of
  the view from 180), its return from the right at 290 (the same car again), the truck driving
  through; one exposure jump (x0.65), one shake burst (+-8 px).
- *Preflight*: the same hover before the survey, with no vehicle.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from vismem.tools.sequences.common import (
    Event,
    Footage,
    car,
    check_frames,
    distractor_arrays,
    fly,
    ground_map,
    paste,
    restore,
    shoot,
    truck,
)

FRAMES = 360
START = np.array([1250.0, 420.0])


@dataclass(frozen=True)
class Track:
    """A vehicle's drive: waypoints (frame, dx, dy) relative to START, drawn from the first waypoint's
    frame until (not including) the last one's; labelled: its first frame is a label."""

    name: str
    patch: np.ndarray
    size: int
    waypoints: tuple[tuple[int, float, float], ...]
    labelled: bool
    detail: str

    def at(self, frame: int) -> tuple[np.ndarray, float] | None:
        """(map position, heading in degrees clockwise from +x) at ``frame``, or None when not drawn."""
        frames = [w[0] for w in self.waypoints]
        if not frames[0] <= frame < frames[-1]:
            return None
        k = int(np.searchsorted(frames, frame, side="right")) - 1
        (f0, x0, y0), (f1, x1, y1) = self.waypoints[k], self.waypoints[k + 1]
        t = (frame - f0) / (f1 - f0)
        position = START + np.array([x0 + t * (x1 - x0), y0 + t * (y1 - y0)])
        # Heading of this leg, or of the last moving one while the vehicle stands still.
        for (_, ax, ay), (_, bx, by) in reversed(
            list(zip(self.waypoints[: k + 1], self.waypoints[1 : k + 2]))
        ):
            if (bx, by) != (ax, ay):
                return position, float(np.degrees(np.arctan2(by - ay, bx - ax)))
        return position, 0.0


def tracks() -> list[Track]:
    """The drives of the module docstring."""
    red_car = car((30, 30, 200))
    return [
        Track(
            "car",
            red_car,
            44,
            ((80, -135, 40), (140, 85, 40), (180, 85, 40), (200, 85, 100), (220, 85, 175)),
            True,
            "a car comes out at the left and drives right, stops at 140, turns and leaves at the bottom",
        ),
        Track("truck", truck(), 70, ((240, -60, -110), (300, -60, 190)), True, "a truck comes in at the top"),
        Track("car", red_car, 44, ((290, 175, -30), (350, -175, -30)), False, "the same car comes back"),
    ]


def build(
    frames: int | None = None,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    things: bool = True,
    preflight_frames: int = 100,
) -> Footage:
    """The hover with moving vehicles (module docstring); ``things=False`` leaves the vehicles out."""
    frames = check_frames(frames, FRAMES)
    rng = np.random.default_rng(seed)
    world, source = ground_map(ground, images)
    i = np.arange(max(frames, preflight_frames), dtype=np.float64)
    drift = START + np.stack([15 * np.sin(i / 40), 10 * np.sin(i / 55)], axis=1)
    preflight = fly(world, drift[:preflight_frames], np.random.default_rng([seed, 1]))
    centres = drift[:frames]
    gain, shake, events = distractor_arrays(frames, [(150, "exposure", "x0.65"), (260, "shake", "+-8 px")])
    drives = tracks()
    for track in drives:
        first = track.waypoints[0][0]
        if first < frames:
            where = track.at(first)[0]
            kind = "vehicle" if track.labelled else "vehicle-motion"
            events.append(Event(first, kind, track.labelled, track.detail, int(where[0]), int(where[1])))
        for frame, dx, dy in track.waypoints[1:-1]:
            if frame < frames:
                where = START + (dx, dy)
                detail = f"the {track.name} changes course (not new)"
                events.append(Event(frame, "vehicle-motion", False, detail, int(where[0]), int(where[1])))
    events.sort(key=lambda event: event.frame)
    out = []
    for f in range(frames):
        drawn = []
        for track in drives if things else []:
            pose = track.at(f)
            if pose is not None:
                drawn.append(paste(world, track.patch, pose[0][0], pose[0][1], track.size, pose[1]))
        out.append(shoot(world, centres[f], rng, 0.0, 1.0, shake[f], gain[f]))
        for pasted in reversed(drawn):
            restore(world, pasted)
    return Footage(out, preflight, events, source, centres, np.zeros(frames), np.ones(frames))
