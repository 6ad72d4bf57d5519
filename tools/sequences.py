"""Harder test sequences, labelled by construction (docs/design.md section 7).

The offline clips (bikes.mp4, tree.avi) only have hard cuts and a hand filling the frame:
naive frame difference finds those as well as the memory. Real missions are harder: a moving
camera that keeps bringing new ground in, small new things on the ground, revisits of ground
already seen, exposure jumps and shake. ``aerial_survey`` builds such a sequence from offline
photos and writes it with its labels:

    python -m vismem.tools.sequences --out runs/sequences
    vismem eval --bundle BUNDLE --source runs/sequences/aerial_survey.mp4 \\
        --labels runs/sequences/aerial_survey.labels.txt --learn-frames :40 --no-short-term

**How it is made** (all from a fixed seed; ``aerial_survey.json`` lists every event):

- *Ground*: the aerial photos ``aero1.jpg`` and ``aero3.jpg`` of Debian's ``opencv-doc``
  (``apt-get download opencv-doc && dpkg-deb -x opencv-doc_*.deb ~/.cache/vismem/opencv-doc``;
  found there, in ``/usr/share/doc/opencv-doc/examples/data``, or in ``--images DIR``), side by
  side and scaled 1.5x into a 1920x720 map. Without them (``--ground textures``, or when they
  are not found) scikit-image's sample photos and textures are tiled instead.
- *Camera*: a 320x240 view (10 fps) that hovers over its start (frames 0-49: the known
  ground, for short-term learning), pans right 5 px/frame with a gentle vertical sway (50-249:
  new ground enters at the leading edge every frame), pans back left over the same ground
  (250-399: a revisit), then cuts to a region never seen (frame 400) and sways over it.
  Every frame has +-2 px of random shake and mild sensor noise.
- *Interesting, labelled*: 7 small objects (about 40x40 px, one or two feature cells at 256 px
  input: crops of scikit-image's photos - a cat, a cup, a face, a rocket - and synthetic
  vehicles and tarps) that appear suddenly on the ground inside the view, on new ground, on
  revisited ground and in the new region; they stay, so later sightings are not new. Plus the
  cut to the new region. The label is the frame the thing first appears.
- *Distractors, not labelled*: four exposure jumps (gain x1.45 / x0.6 for 15 frames, on and
  off abruptly), three bursts of strong shake (+-10 px for 10 frames) and the revisit itself.

The frame numbers are fixed (``SCHEDULE``); ``--frames`` shortens the sequence, keeping the
events that fit.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from vismem.core.errors import VismemError

VIEW = (320, 240)  # width, height of the output frames
FPS = 10.0
FRAMES = 600
OPENCV_DOC_DATA = "usr/share/doc/opencv-doc/examples/data"
AERO = ("aero1.jpg", "aero3.jpg")


@dataclass(frozen=True)
class Event:
    frame: int
    kind: str  # "object", "cut" (labelled) / "exposure", "shake" (distractors)
    labelled: bool
    detail: str
    x: int | None = None  # object centre in map pixels
    y: int | None = None


def _candidates(images: str | os.PathLike | None) -> list[Path]:
    places = []
    if images:
        places.append(Path(images))
    if os.environ.get("VISMEM_OPENCV_DATA"):
        places.append(Path(os.environ["VISMEM_OPENCV_DATA"]))
    places += [Path("/") / OPENCV_DOC_DATA, Path.home() / ".cache/vismem/opencv-doc" / OPENCV_DOC_DATA]
    return places


def find_aero(images: str | os.PathLike | None = None) -> list[Path] | None:
    """Paths of aero1.jpg and aero3.jpg from opencv-doc, or None if not found."""
    for folder in _candidates(images):
        paths = [folder / name for name in AERO]
        if all(path.is_file() for path in paths):
            return paths
    return None


def _skimage_image(name: str) -> np.ndarray:
    try:
        from skimage import data
    except ModuleNotFoundError:
        raise VismemError(
            "the texture ground and the objects need scikit-image (pip install scikit-image, "
            "in the dev extra)"
        ) from None
    image = getattr(data, name)()
    if image.ndim == 2:
        image = np.stack([image] * 3, axis=2)
    return cv2.cvtColor(image[:, :, :3].astype(np.uint8), cv2.COLOR_RGB2BGR)


def ground_map(ground: str = "auto", images: str | os.PathLike | None = None) -> tuple[np.ndarray, str]:
    """The map the camera flies over (BGR, 720 rows) and what it was made of."""
    aero = find_aero(images) if ground in ("auto", "aero") else None
    if ground == "aero" and aero is None:
        raise VismemError(
            "aero1.jpg/aero3.jpg not found: apt-get download opencv-doc && dpkg-deb -x "
            "opencv-doc_*.deb ~/.cache/vismem/opencv-doc (or --images DIR, or --ground textures)"
        )
    if aero is not None:
        tiles = [cv2.imread(str(path)) for path in aero]
        source = "opencv-doc " + " + ".join(path.name for path in aero)
    else:
        tiles = [_skimage_image(name) for name in ("grass", "gravel", "coffee", "brick", "rocket", "chelsea")]
        source = "scikit-image grass, gravel, coffee, brick, rocket, chelsea"
    height = 480
    tiles = [
        cv2.resize(
            tile, (round(tile.shape[1] * height / tile.shape[0]), height), interpolation=cv2.INTER_AREA
        )
        for tile in tiles
    ]
    strip = np.concatenate(tiles, axis=1)
    strip = cv2.resize(strip, (round(strip.shape[1] * 1.5), 720), interpolation=cv2.INTER_CUBIC)
    if strip.shape[1] < 1920:
        strip = np.concatenate([strip, strip[:, ::-1]], axis=1)
    return np.ascontiguousarray(strip[:, :1920]), source


def _objects(rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
    """Small BGR patches with an alpha mask: crops of sample photos and synthetic vehicles/tarps."""
    patches: list[tuple[str, np.ndarray]] = []

    def crop(name: str, box: tuple[int, int, int, int]) -> np.ndarray | None:
        try:
            image = _skimage_image(name)
        except VismemError:
            return None
        y0, y1, x0, x1 = box
        return image[y0:y1, x0:x1]

    for label, name, box in (
        ("cat", "chelsea", (20, 250, 80, 330)),
        ("cup", "coffee", (20, 330, 160, 470)),
        ("face", "astronaut", (30, 230, 150, 330)),
        ("rocket", "rocket", (100, 400, 260, 420)),
    ):
        image = crop(name, box)
        if image is not None:
            patches.append((label, image))
    colours = [(30, 30, 200), (0, 140, 255), (200, 120, 20), (40, 200, 240), (180, 40, 160)]
    while len(patches) < 7:
        colour = colours[len(patches) % len(colours)]
        vehicle = np.zeros((28, 48, 3), np.uint8)
        vehicle[:] = colour
        cv2.rectangle(vehicle, (10, 5), (30, 22), (235, 235, 235), -1)  # windscreen / cab
        cv2.rectangle(vehicle, (0, 0), (47, 27), (20, 20, 20), 2)
        patches.append((f"vehicle-{len(patches)}", vehicle))
    return patches


def _paste(target: np.ndarray, patch: np.ndarray, cx: int, cy: int, size: int) -> None:
    """Paste ``patch`` scaled to ``size`` px (longest side) centred at (cx, cy), with feathered edges."""
    scale = size / max(patch.shape[:2])
    patch = cv2.resize(
        patch,
        (max(2, round(patch.shape[1] * scale)), max(2, round(patch.shape[0] * scale))),
        interpolation=cv2.INTER_AREA,
    )
    h, w = patch.shape[:2]
    alpha = np.zeros((h, w), np.float32)
    cv2.ellipse(alpha, (w // 2, h // 2), (max(1, w // 2 - 1), max(1, h // 2 - 1)), 0, 0, 360, 1.0, -1)
    alpha = cv2.GaussianBlur(alpha, (5, 5), 0)[:, :, None]
    y0, x0 = cy - h // 2, cx - w // 2
    region = target[y0 : y0 + h, x0 : x0 + w].astype(np.float32)
    target[y0 : y0 + h, x0 : x0 + w] = (alpha * patch + (1 - alpha) * region).astype(np.uint8)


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
EXPOSURE_FRAMES = 15
SHAKE_FRAMES = 10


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


def aerial_survey(
    frames: int = FRAMES,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    objects: bool = True,
):
    """Frames (BGR uint8, 320x240), labels (frame indices), the event list and the ground's source.

    ``objects=False`` leaves the objects out and changes nothing else (the same shake and noise).
    """
    if not 60 <= frames <= FRAMES:
        raise VismemError(f"the sequence has 60 to {FRAMES} frames, got {frames}")
    rng = np.random.default_rng(seed)
    world, source = ground_map(ground, images)
    centres = camera_path(frames)
    patches = _objects(rng)
    width, height = VIEW
    events: list[Event] = []
    gain = np.ones(frames)
    shake = np.full(frames, 2.0)
    pending: dict[int, tuple[int, int, str, np.ndarray]] = {}
    next_object = 0
    for frame, kind, detail in SCHEDULE:
        if frame >= frames:
            continue
        if kind == "object":
            label, patch = patches[next_object % len(patches)]
            next_object += 1
            cx, cy = centres[frame]
            # Inside the view, away from its edges, a little ahead of the pan so it stays in sight.
            ahead = 40 if frame < 250 or frame >= 400 else -40
            ox = int(cx + ahead + rng.integers(-30, 31))
            oy = int(cy + rng.integers(-50, 51))
            pending[frame] = (ox, oy, label, patch)
            events.append(Event(frame, kind, True, f"{label} on {detail}", ox, oy))
        elif kind == "cut":
            events.append(Event(frame, kind, True, detail))
        elif kind == "exposure":
            factor = float(detail[1:])
            gain[frame : frame + EXPOSURE_FRAMES] = factor
            events.append(Event(frame, kind, False, f"gain {detail} for {EXPOSURE_FRAMES} frames"))
        else:
            shake[frame : frame + SHAKE_FRAMES] = 10.0
            events.append(Event(frame, kind, False, f"shake {detail} for {SHAKE_FRAMES} frames"))
    out = []
    for i in range(frames):
        if i in pending and objects:
            ox, oy, _, patch = pending[i]
            _paste(world, patch, ox, oy, 40)
        jitter = rng.uniform(-shake[i], shake[i], size=2)
        cx, cy = centres[i] + jitter
        x0 = int(np.clip(round(cx - width / 2), 0, world.shape[1] - width))
        y0 = int(np.clip(round(cy - height / 2), 0, world.shape[0] - height))
        view = world[y0 : y0 + height, x0 : x0 + width].astype(np.float32) * gain[i]
        view += rng.normal(0.0, 2.0, size=view.shape)
        out.append(np.clip(view, 0, 255).astype(np.uint8))
    labels = sorted(event.frame for event in events if event.labelled)
    return out, labels, events, source


def write_sequence(
    out_dir: str | os.PathLike,
    frames: int = FRAMES,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    name: str = "aerial_survey",
) -> dict:
    """Write NAME.mp4, NAME.labels.txt and NAME.json into ``out_dir``; returns their paths and the events."""
    from vismem.tools.labels import write_labels

    images_out, labels, events, source = aerial_survey(frames, ground, images, seed)
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    video = folder / f"{name}.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), FPS, VIEW)
    if not writer.isOpened():
        raise VismemError(f"OpenCV cannot write {video} (no mp4v encoder)")
    for image in images_out:
        writer.write(image)
    writer.release()
    labels_path = folder / f"{name}.labels.txt"
    write_labels(
        labels_path,
        labels,
        comment=(
            f"{name}.mp4 ({len(images_out)} frames, {VIEW[0]}x{VIEW[1]}, {FPS:g} fps), "
            "labelled by construction:\n"
            "the frame each small object first appears, and the cut to an unseen region.\n"
            f"ground: {source}; seed {seed}; made by python -m vismem.tools.sequences\n"
            "frames 0-49 hover over the start ground (for --learn-frames :40)"
        ),
    )
    meta = {
        "video": str(video),
        "labels": str(labels_path),
        "frames": len(images_out),
        "fps": FPS,
        "size": list(VIEW),
        "ground": source,
        "seed": seed,
        "label_frames": labels,
        "events": [asdict(event) for event in events],
    }
    (folder / f"{name}.json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Write a hard labelled test sequence (aerial survey).",
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--out", type=Path, default=Path("runs/sequences"), help="output folder (default runs/sequences)"
    )
    parser.add_argument(
        "--frames", type=int, default=FRAMES, help=f"sequence length, 60..{FRAMES} (default {FRAMES})"
    )
    parser.add_argument(
        "--ground",
        choices=("auto", "aero", "textures"),
        default="auto",
        help="aerial photos of opencv-doc (aero), scikit-image textures, or aero if found (auto)",
    )
    parser.add_argument("--images", help="folder holding aero1.jpg and aero3.jpg")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    meta = write_sequence(args.out, args.frames, args.ground, args.images, args.seed)
    print(
        f"wrote {meta['video']} ({meta['frames']} frames, ground: {meta['ground']}) and {meta['labels']} "
        f"(labels {meta['label_frames']})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
