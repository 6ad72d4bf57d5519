"""``slow_pan``: more of the same ground keeps coming, then a different kind of ground (tune).

- *Ground*: a 2000x480 map of two kinds side by side, cross-faded over 32 px at x = 1200: on the
  texture map grass then gravel (scikit-image, tiled mirrored); with opencv-doc's aerial photos,
  the town of aero1/aero3 then scikit-image's gravel (a quarry).
- *Camera*: hovers at x = 200 (frames 0-39: the known ground), then pans right 3 px/frame with a
  +-30 px vertical sway: new ground of the same kind enters every frame (not labelled).
- *Labelled*: the change of ground, at the first frame where the new kind fills a column of
  feature cells (40 px, an eighth of the view: one cell at 256 px input); three small objects
  (30 px) on the first ground at 100, 170 and 250 and one on the new ground at 375.
- *Distractors*: the pan, one exposure jump (x1.35), two shake bursts (+-8 px).
- *Preflight*: a pan over the first ground (x 200 -> 500), before the survey.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from vismem.core.errors import VismemError
from vismem.tools.sequences.common import (
    GROUNDS,
    VIEW,
    Event,
    Footage,
    check_frames,
    distractor_arrays,
    find_aero,
    fly,
    ground_map,
    join_grounds,
    map_point,
    object_patches,
    paste,
    shoot,
    texture_band,
)

FRAMES = 400
HEIGHT, BOUNDARY, WIDTH = 480, 1200, 2000
CELL_PX = 40  # how much of the new ground must be in view for the label
PAN_START, PAN_PX = 40, 3.0
SCHEDULE: list[tuple[int, str, str]] = [
    (40, "pan", f"{PAN_PX:g} px/frame over more of the same ground"),
    (100, "object", "on the first ground"),
    (130, "exposure", "x1.35"),
    (170, "object", "on the first ground"),
    (210, "shake", "+-8 px"),
    (250, "object", "on the first ground"),
    (300, "shake", "+-8 px"),
    (375, "object", "on the new ground"),
]


def pan_map(ground: str = "auto", images: str | os.PathLike | None = None) -> tuple[np.ndarray, str]:
    """The two-kind map (module docstring) and what it was made of."""
    if ground not in GROUNDS:
        raise VismemError(f"ground must be one of {', '.join(GROUNDS)}, got {ground!r}")
    if ground == "textures" or (ground == "auto" and find_aero(images) is None):
        first, source = texture_band("grass", BOUNDARY, HEIGHT), "scikit-image grass then gravel"
    else:
        town, source = ground_map("aero", images)  # says what is missing
        size = (round(town.shape[1] * HEIGHT / town.shape[0]), HEIGHT)
        first = np.ascontiguousarray(cv2.resize(town, size, interpolation=cv2.INTER_AREA)[:, :BOUNDARY])
        source += " then scikit-image gravel"
    return join_grounds(first, texture_band("gravel", WIDTH - BOUNDARY, HEIGHT)), source


def camera_path(frames: int) -> np.ndarray:
    """View centres (map px) per frame (module docstring)."""
    i = np.arange(frames, dtype=np.float64)
    moving = np.maximum(i - PAN_START, 0.0)
    return np.stack([200 + PAN_PX * moving, 240 + 30 * np.sin(moving / 50)], axis=1)


def ground_change_frame(centres: np.ndarray) -> int | None:
    """The first frame whose view shows ``CELL_PX`` columns of the new ground (None: none does)."""
    shown = np.nonzero(centres[:, 0] + VIEW[0] / 2 - BOUNDARY >= CELL_PX)[0]
    return int(shown[0]) if shown.size else None


def build(
    frames: int | None = None,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    things: bool = True,
    preflight_frames: int = 100,
) -> Footage:
    """The slow pan (module docstring); ``things=False`` leaves the objects out, nothing else."""
    frames = check_frames(frames, FRAMES)
    rng, place = np.random.default_rng(seed), np.random.default_rng([seed, 2])  # frames, where things go
    world, source = pan_map(ground, images)
    track = np.stack([np.linspace(200, 500, preflight_frames), np.full(preflight_frames, 240.0)], axis=1)
    preflight = fly(world, track, np.random.default_rng([seed, 1]))
    centres = camera_path(frames)
    gain, shake, events = distractor_arrays(frames, SCHEDULE)
    change = ground_change_frame(centres)
    if change is not None:
        events.append(
            Event(change, "ground", True, f"{CELL_PX} px of a new kind of ground in view", BOUNDARY)
        )
    patches = object_patches()
    pending: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for frame, kind, detail in SCHEDULE:
        if frame >= frames:
            continue
        if kind == "pan":
            events.append(Event(frame, kind, False, detail))
        elif kind == "object":
            label, patch = patches[(len(pending) + 1) % len(patches)]
            # Ahead of the pan so it stays in sight for a while.
            u, v = 160 + place.integers(60, 101), 120 + place.integers(-60, 61)
            where = map_point(centres[frame], 0.0, 1.0, u, v)
            pending[frame] = (where, patch)
            events.append(Event(frame, kind, True, f"{label} {detail}", int(where[0]), int(where[1])))
    events.sort(key=lambda event: event.frame)
    out = []
    for i in range(frames):
        if i in pending and things:
            where, patch = pending[i]
            paste(world, patch, where[0], where[1], 30)
        out.append(shoot(world, centres[i], rng, 0.0, 1.0, shake[i], gain[i]))
    return Footage(out, preflight, events, source, centres, np.zeros(frames), np.ones(frames))
