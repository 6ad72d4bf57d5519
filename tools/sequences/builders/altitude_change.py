"""``altitude_change``: a descent and a climb over known ground, new things appear (held-out).

- *Ground*: ``ground_map`` (aero or textures) around P = (1100, 360): on the texture map all of
  it gravel, whatever the altitude.
- *Camera*: hovers over P at view scale 1 (frames 0-39: the known ground), descends to scale 0.5
  (the ground twice as large, 40-159), hovers low (160-199), climbs to scale 1.8 (200-319: more
  of the same ground comes in at the edges, smaller) and hovers high (320-359), drifting +-20 px
  sideways. The zoom is not labelled. Zoomed-out views are blurred as a lens would, not aliased.
- *Labelled*: four small objects (40 map px: 80 view px low, 22 high) appearing on the ground
  inside the view at 100 (descending), 180 (low), 260 (climbing) and 340 (high); they stay.
- *Distractors*: the descent and the climb, two shake bursts (+-8 px), one exposure jump (x0.65).
- *Preflight*: a pan at scale 1 across the same ground (x 900 -> 1300), before the survey.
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
    ramp,
    shoot,
)

FRAMES = 360
START = np.array([1100.0, 360.0])
LOW, HIGH = 0.5, 1.8
SCHEDULE: list[tuple[int, str, str]] = [
    (40, "descent", f"view scale 1 -> {LOW} over 120 frames"),
    (100, "object", "during the descent"),
    (130, "shake", "+-8 px"),
    (180, "object", "low hover"),
    (200, "climb", f"view scale {LOW} -> {HIGH} over 120 frames"),
    (230, "exposure", "x0.65"),
    (260, "object", "during the climb"),
    (290, "shake", "+-8 px"),
    (340, "object", "high hover"),
]


def camera_path(frames: int) -> tuple[np.ndarray, np.ndarray]:
    """View centres (map px) and view scales (map px per view px) per frame (module docstring)."""
    i = np.arange(frames, dtype=np.float64)
    scale = np.where(i < 200, ramp(i, 40, 160, 1.0, LOW), ramp(i, 200, 320, LOW, HIGH))
    centres = np.stack([START[0] + 20 * np.sin(i / 50), np.full(frames, START[1])], axis=1)
    return centres, scale


def build(
    frames: int | None = None,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    things: bool = True,
    preflight_frames: int = 100,
) -> Footage:
    """The altitude change (module docstring); ``things=False`` leaves the objects out, nothing else."""
    frames = check_frames(frames, FRAMES)
    rng, place = np.random.default_rng(seed), np.random.default_rng([seed, 2])  # frames, where things go
    world, source = ground_map(ground, images)
    track = np.stack([np.linspace(900, 1300, preflight_frames), np.full(preflight_frames, 300.0)], axis=1)
    preflight = fly(world, track, np.random.default_rng([seed, 1]))
    centres, scales = camera_path(frames)
    gain, shake, events = distractor_arrays(frames, SCHEDULE)
    patches = object_patches()
    pending: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for frame, kind, detail in SCHEDULE:
        if frame >= frames:
            continue
        if kind in ("descent", "climb"):
            events.append(Event(frame, kind, False, detail))
        elif kind == "object":
            label, patch = patches[(len(pending) + 2) % len(patches)]
            # Near the centre, so the object stays in sight while the view shrinks.
            u, v = 160 + place.integers(-50, 51), 120 + place.integers(-35, 36)
            where = map_point(centres[frame], 0.0, scales[frame], u, v)
            pending[frame] = (where, patch)
            events.append(Event(frame, kind, True, f"{label} {detail}", int(where[0]), int(where[1])))
    events.sort(key=lambda event: event.frame)
    out = []
    for i in range(frames):
        if i in pending and things:
            where, patch = pending[i]
            paste(world, patch, where[0], where[1], 40)
        out.append(shoot(world, centres[i], rng, 0.0, scales[i], shake[i] * scales[i], gain[i]))
    return Footage(out, preflight, events, source, centres, np.zeros(frames), scales)
