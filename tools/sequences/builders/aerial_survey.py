"""``aerial_survey``: a pan over new ground with small new objects, a revisit and a cut (tune).

- *Ground*: ``ground_map``: opencv-doc's aerial photos aero1/aero3 side by side (1920x720), or
  scikit-image's textures and photos tiled when they are not found (``--ground textures``).
- *Camera*: hovers over its start (frames 0-49: the known ground, for short-term learning),
  pans right 5 px/frame with a gentle vertical sway (50-249: new ground enters at the leading
  edge every frame), pans back left over the same ground (250-399: a revisit), then cuts to a
  region never seen (frame 400) and sways over it. +-2 px of random shake, mild sensor noise.
- *Labelled*: 7 small objects (about 40x40 px, one or two feature cells at 256 px input: crops
  of scikit-image's photos - a cat, a cup, a face, a rocket - and synthetic vehicles) that
  appear suddenly on the ground inside the view, on new ground, on revisited ground and in the
  new region; they stay, so later sightings are not new. Plus the cut to the new region.
- *Distractors, not labelled*: four exposure jumps (gain x1.45 / x0.6 for 15 frames, on and off
  abruptly), three bursts of strong shake (+-10 px for 10 frames) and the revisit itself.
- *Preflight*: a pan along the top of the start ground (y = 130), before the objects appear.

One random stream places the objects and makes the frames (as when ``results.md`` measured
it), so a shortened aerial_survey is not the start of the full one; the other sequences use
separate streams.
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
    expose,
    fly,
    ground_map,
    object_patches,
    paste,
    render_view,
)

FRAMES = 600

# frame -> (kind, detail); the objects are placed where the view is at that frame.
SCHEDULE: list[tuple[int, str, str]] = [
    (80, "object", "new ground"),
    (120, "exposure", "x1.45"),
    (140, "object", "new ground"),
    (170, "shake", "+-10 px"),
    (210, "object", "new ground"),
    (270, "exposure", "x0.6"),
    (300, "object", "revisited ground"),
    (330, "shake", "+-10 px"),
    (360, "object", "revisited ground"),
    (400, "cut", "to a region never seen"),
    (430, "exposure", "x1.45"),
    (450, "object", "new region"),
    (480, "shake", "+-10 px"),
    (520, "exposure", "x0.6"),
    (540, "object", "new region"),
]


def camera_path(frames: int) -> np.ndarray:
    """View centre (x, y) in map pixels for each frame (module docstring)."""
    centres = np.zeros((frames, 2))
    for i in range(frames):
        if i < 50:
            x, y = 200 + 0.4 * i, 300
        elif i < 250:
            x, y = 220 + 5 * (i - 50), 300 + 40 * np.sin((i - 50) / 40)
        elif i < 400:
            x, y = 1220 - 5 * (i - 250), 300 + 40 * np.sin((250 - 50) / 40) * (1 - (i - 250) / 150)
        else:
            x, y = 1580 + 150 * np.sin((i - 400) / 60), 590
        centres[i] = x, y
    return centres


def build(
    frames: int | None = None,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    things: bool = True,
    preflight_frames: int = 100,
) -> Footage:
    """The aerial survey (module docstring). ``things=False`` leaves the objects out and changes
    nothing else (the same shake and noise)."""
    frames = check_frames(frames, FRAMES)
    rng = np.random.default_rng(seed)
    world, source = ground_map(ground, images)
    preflight = fly(
        world,
        np.array([(200 + 5 * i, 130) for i in range(preflight_frames)]),
        np.random.default_rng([seed, 1]),
    )
    centres = camera_path(frames)
    patches = object_patches()
    gain, shake, events = distractor_arrays(frames, SCHEDULE)
    pending: dict[int, tuple[int, int, np.ndarray]] = {}
    for frame, kind, detail in SCHEDULE:
        if frame >= frames:
            continue
        if kind == "object":
            label, patch = patches[len(pending) % len(patches)]
            cx, cy = centres[frame]
            # Inside the view, away from its edges, a little ahead of the pan so it stays in sight.
            ahead = 40 if frame < 250 or frame >= 400 else -40
            ox = int(cx + ahead + rng.integers(-30, 31))
            oy = int(cy + rng.integers(-50, 51))
            pending[frame] = (ox, oy, patch)
            events.append(Event(frame, kind, True, f"{label} on {detail}", ox, oy))
        elif kind == "cut":
            events.append(Event(frame, kind, True, detail))
    events.sort(key=lambda event: event.frame)
    width, height = VIEW
    out = []
    for i in range(frames):
        if i in pending and things:
            ox, oy, patch = pending[i]
            paste(world, patch, ox, oy, 40)
        cx, cy = centres[i] + rng.uniform(-shake[i], shake[i], size=2)
        # A whole-pixel crop kept inside the map (the renderer at an integer offset is exact).
        x0 = int(np.clip(round(cx - width / 2), 0, world.shape[1] - width))
        y0 = int(np.clip(round(cy - height / 2), 0, world.shape[0] - height))
        out.append(expose(render_view(world, np.array([x0 + width / 2, y0 + height / 2])), gain[i], rng))
    return Footage(out, preflight, events, source, centres, np.zeros(frames), np.ones(frames))
