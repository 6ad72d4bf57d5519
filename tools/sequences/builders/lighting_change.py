"""``lighting_change``: the light drifts and cloud shadows cross a hover, new things appear (tune).

- *Ground*: ``ground_map`` (aero or textures) around P = (360, 400): grass on the texture map.
- *Camera*: a hover over P with a slow drift (+-30 px in x, +-15 px in y over the sequence).
- *Illumination* (not labelled): the gain drifts smoothly 1 -> 0.55 (frames 40-200: haze, the
  evening) and back up to 1.15 (200-359), warmer as it darkens (blue x0.9, red x1.08 at the
  darkest). Two cloud shadows (soft ellipses 300x220 px, half the light at their core) cross
  the view left to right (7.75 px/frame), over frames 100-179 and 250-329.
- *Labelled*: four small objects (40 px) appearing inside the view at 80, 150 (under the first
  shadow), 220 and 300 (under the second); they stay.
- *Distractors*: the drift, the shadows, one shake burst (+-8 px).
- *Preflight*: a slow pan over the same kind of ground above P (y = 200, x 200 -> 500) at
  steady light, before the survey.
"""

from __future__ import annotations

import os

import numpy as np

from vismem.tools.sequences.common import (
    VIEW,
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
START = np.array([360.0, 400.0])
DARKEST = 0.55
CLOUDS = ((100, 180), (250, 330))  # frames each shadow crosses the view
SCHEDULE: list[tuple[int, str, str]] = [
    (40, "illumination", f"gain drifts 1 -> {DARKEST} (frames 40-200) -> 1.15 (200-359), warmer when dark"),
    (80, "object", "in steady drift"),
    (100, "cloud", "shadow crosses the view left to right in 80 frames"),
    (150, "object", "under a cloud shadow"),
    (190, "shake", "+-8 px"),
    (220, "object", "in the dim light"),
    (250, "cloud", "shadow crosses the view left to right in 80 frames"),
    (300, "object", "under a cloud shadow"),
]


def illumination(frames: int) -> np.ndarray:
    """Per-frame, per-channel (B, G, R) gain of the drift (module docstring)."""
    i = np.arange(frames)
    level = np.where(i < 200, ramp(i, 40, 200, 1.0, DARKEST), ramp(i, 200, 359, DARKEST, 1.15))
    dark = np.clip((1.0 - level) / (1.0 - DARKEST), 0.0, 1.0)  # 0 at full light, 1 at the darkest
    colour = np.stack([1 - 0.10 * dark, np.ones(frames), 1 + 0.08 * dark], axis=1)
    return level[:, None] * colour


def cloud_shadow(frame: int) -> np.ndarray | None:
    """The light left by the cloud shadows at ``frame`` (H x W x 1, 0.5..1), or None when clear."""
    for start, stop in CLOUDS:
        if start <= frame < stop:
            cx = -150 + (frame - start) * (VIEW[0] + 300) / (stop - start)  # from off the left edge
            u, v = np.meshgrid(np.arange(VIEW[0]), np.arange(VIEW[1]))
            r2 = ((u - cx) / 150.0) ** 2 + ((v - 110.0) / 110.0) ** 2
            return (1.0 - 0.5 * np.exp(-np.maximum(r2 - 0.3, 0.0) * 3.0))[:, :, None].astype(np.float32)
    return None


def build(
    frames: int | None = None,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    things: bool = True,
    preflight_frames: int = 100,
) -> Footage:
    """The lighting change (module docstring); ``things=False`` leaves the objects out, nothing else."""
    frames = check_frames(frames, FRAMES)
    rng, place = np.random.default_rng(seed), np.random.default_rng([seed, 2])  # frames, where things go
    world, source = ground_map(ground, images)
    track = np.stack([np.linspace(200, 500, preflight_frames), np.full(preflight_frames, 200.0)], axis=1)
    preflight = fly(world, track, np.random.default_rng([seed, 1]))
    i = np.arange(frames)
    centres = START + np.stack([30 * np.sin(2 * np.pi * i / 360), 15 * np.sin(2 * np.pi * i / 240)], axis=1)
    light = illumination(frames)
    _, shake, events = distractor_arrays(frames, SCHEDULE)
    patches = object_patches()
    pending: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for frame, kind, detail in SCHEDULE:
        if frame >= frames:
            continue
        if kind in ("illumination", "cloud"):
            events.append(Event(frame, kind, False, detail))
        elif kind == "object":
            label, patch = patches[(len(pending) + 4) % len(patches)]
            u, v = 160 + place.integers(-90, 91), 120 + place.integers(-60, 61)
            where = map_point(centres[frame], 0.0, 1.0, u, v)
            pending[frame] = (where, patch)
            events.append(Event(frame, kind, True, f"{label} {detail}", int(where[0]), int(where[1])))
    events.sort(key=lambda event: event.frame)
    out = []
    for f in range(frames):
        if f in pending and things:
            where, patch = pending[f]
            paste(world, patch, where[0], where[1], 40)
        shadow = cloud_shadow(f)
        gain = light[f] if shadow is None else light[f] * shadow
        out.append(shoot(world, centres[f], rng, 0.0, 1.0, shake[f], gain))
    return Footage(out, preflight, events, source, centres, np.zeros(frames), np.ones(frames))
