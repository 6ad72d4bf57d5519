"""``yaw_orbit``: the camera turns a full circle over known ground, new things appear (held-out).

- *Ground*: ``ground_map`` (aero or textures), around P = (420, 330): on the texture map all
  of it grass, so every view, turned or not, is the same kind of ground.
- *Camera*: hovers over P at heading 0 (frames 0-39: the known ground), then yaws 1.5 deg/frame
  through 360 deg while orbiting a 60 px circle that starts and ends at P (40-279), then sways
  its heading +-35 deg over P (280-359). Rotated known ground is not new: the yaw is not labelled.
- *Labelled*: four small objects (40 px) appearing on the ground inside the view at 70, 150, 230
  and 320; they stay.
- *Distractors*: the yaw and the sway, two shake bursts (+-8 px, 10 frames), one exposure jump.
- *Preflight*: a hover over P at heading 0 drifting +-40 px, before the survey (no rotation:
  the memory meets the turned ground first in the survey).
"""

from __future__ import annotations

import os

import numpy as np

from vismem.tools.sequences.common import (
    Event,
    Footage,
    check_frames,
    distractor_arrays,
    fly,
    ground_map,
    map_point,
    object_patches,
    paste,
    shoot,
)

FRAMES = 360
START = np.array([420.0, 330.0])
ORBIT_PX = 60.0
YAW_START, YAW_STOP = 40, 280
SCHEDULE: list[tuple[int, str, str]] = [
    (40, "yaw", "360 deg at 1.5 deg/frame, orbiting a 60 px circle over known ground"),
    (70, "object", "during the yaw"),
    (110, "shake", "+-8 px"),
    (150, "object", "during the yaw"),
    (190, "exposure", "x1.4"),
    (230, "object", "during the yaw"),
    (260, "shake", "+-8 px"),
    (280, "yaw", "heading sways +-35 deg over the start"),
    (320, "object", "during the sway"),
]


def camera_path(frames: int) -> tuple[np.ndarray, np.ndarray]:
    """View centres (map px) and headings (deg) per frame (module docstring)."""
    i = np.arange(frames, dtype=np.float64)
    heading = np.where(
        i < YAW_START,
        0.0,
        np.where(i < YAW_STOP, 1.5 * (i - YAW_START), 360.0 + 35.0 * np.sin((i - YAW_STOP) / 12)),
    )
    orbit = np.radians(np.clip(heading, 0.0, 360.0))
    centres = START + ORBIT_PX * np.stack([np.sin(orbit), 1 - np.cos(orbit)], axis=1)
    return centres, heading


def build(
    frames: int | None = None,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    things: bool = True,
    preflight_frames: int = 100,
) -> Footage:
    """The yaw orbit (module docstring); ``things=False`` leaves the objects out, nothing else."""
    frames = check_frames(frames, FRAMES)
    rng, place = np.random.default_rng(seed), np.random.default_rng([seed, 2])  # frames, where things go
    world, source = ground_map(ground, images)
    drift = np.arange(preflight_frames) / 15
    preflight = fly(
        world,
        START + 40 * np.stack([np.sin(drift), np.sin(drift / 1.7)], axis=1),
        np.random.default_rng([seed, 1]),
    )
    centres, headings = camera_path(frames)
    gain, shake, events = distractor_arrays(frames, SCHEDULE)
    patches = object_patches()
    pending: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
    for frame, kind, detail in SCHEDULE:
        if frame >= frames:
            continue
        if kind == "yaw":
            events.append(Event(frame, kind, False, detail))
        elif kind == "object":
            label, patch = patches[len(pending)]
            u, v = 160 + place.integers(-60, 61), 120 + place.integers(-40, 41)
            where = map_point(centres[frame], headings[frame], 1.0, u, v)
            pending[frame] = (where, patch, float(place.uniform(0, 360)))
            events.append(Event(frame, kind, True, f"{label} {detail}", int(where[0]), int(where[1])))
    events.sort(key=lambda event: event.frame)
    out = []
    for i in range(frames):
        if i in pending and things:
            where, patch, angle = pending[i]
            paste(world, patch, where[0], where[1], 40, angle_deg=angle)
        out.append(shoot(world, centres[i], rng, headings[i], 1.0, shake[i], gain[i]))
    return Footage(out, preflight, events, source, centres, headings, np.ones(frames))
