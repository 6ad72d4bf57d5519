"""What every constructed sequence shares: ground maps, things, the camera, the record and the writer.

Coordinates: a *map* is a BGR image of the ground; the camera sees a 320x240 *view* of it,
centred at a point of the map (map pixels), turned by a heading (degrees clockwise from map
up) and scaled by ``view_scale`` map pixels per view pixel (2 = twice the altitude of 1).
Things are pasted onto the map, so they turn and shrink with the ground.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from vismem.core.errors import VismemError
from vismem.core.files import write_atomic

VIEW = (320, 240)  # width, height of the output frames
FPS = 10.0
MIN_FRAMES = 60
PREFLIGHT_FRAMES = 100
#: Nominal ground sample distance of every map (the flight track is this times the camera centres).
METRES_PER_PIXEL = 0.2
NOISE_SIGMA = 2.0  # sensor noise, grey levels
SHAKE_PX = 2.0  # the camera's usual jitter (+- px), not part of camera_centres_px
OPENCV_DOC_DATA = "usr/share/doc/opencv-doc/examples/data"
AERO = ("aero1.jpg", "aero3.jpg")
GROUNDS = ("auto", "aero", "textures")


@dataclass(frozen=True)
class Event:
    """One constructed event: labelled (a new thing, new ground) or a distractor (exposure, shake...)."""

    frame: int
    kind: str  # "object", "vehicle", "cut", "ground" (labelled) / "exposure", "shake", "yaw"... (not)
    labelled: bool
    detail: str
    x: int | None = None  # the thing's centre (or the ground boundary) in map pixels
    y: int | None = None


@dataclass(frozen=True)
class Footage:
    """What a builder makes: the frames, the preflight clip, the events and the camera per frame."""

    frames: list[np.ndarray]
    preflight: list[np.ndarray]
    events: list[Event]
    ground: str
    camera_centres_px: np.ndarray  # (frames, 2): nominal view centre (x, y) in map pixels
    heading_deg: np.ndarray  # (frames,)
    view_scale: np.ndarray  # (frames,): map pixels per view pixel


@dataclass(frozen=True)
class Sequence:
    """A labelled test sequence (docs/design.md section 7) with its registry entry."""

    name: str
    role: str  # "tune" or "held-out"
    difficulty: str
    seed: int
    frames: list[np.ndarray]
    preflight: list[np.ndarray]
    label_frames: list[int]
    events: list[Event]
    ground: str
    camera_centres_px: np.ndarray
    heading_deg: np.ndarray
    view_scale: np.ndarray
    metres_per_pixel: float = METRES_PER_PIXEL
    fps: float = FPS


def check_frames(frames: int | None, full: int) -> int:
    """The sequence length: ``full`` when None, else ``frames`` if it is within MIN_FRAMES..full."""
    if frames is None:
        return full
    if not MIN_FRAMES <= frames <= full:
        raise VismemError(f"the sequence has {MIN_FRAMES} to {full} frames, got {frames}")
    return int(frames)


def labels_of(events: list[Event]) -> list[int]:
    return sorted(event.frame for event in events if event.labelled)


# ------------------------------------------------------------------------------ ground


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


def skimage_image(name: str) -> np.ndarray:
    """A scikit-image sample image that ships with the package (no download), as BGR uint8."""
    return _skimage_image(name).copy()


@functools.lru_cache(maxsize=16)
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


def _resize_height(image: np.ndarray, height: int) -> np.ndarray:
    width = round(image.shape[1] * height / image.shape[0])
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def ground_map(ground: str = "auto", images: str | os.PathLike | None = None) -> tuple[np.ndarray, str]:
    """The map the camera flies over (BGR, 1920x720) and what it was made of."""
    if ground not in GROUNDS:
        raise VismemError(f"ground must be one of {', '.join(GROUNDS)}, got {ground!r}")
    aero = find_aero(images) if ground in ("auto", "aero") else None
    if ground == "aero" and aero is None:
        raise VismemError(
            "aero1.jpg/aero3.jpg not found: apt-get download opencv-doc && dpkg-deb -x "
            "opencv-doc_*.deb ~/.cache/vismem/opencv-doc (or --images DIR, or --ground textures)"
        )
    world, source = _ground_map(tuple(aero) if aero is not None else None)
    return world.copy(), source


@functools.lru_cache(maxsize=2)
def _ground_map(aero: tuple[Path, ...] | None) -> tuple[np.ndarray, str]:
    if aero is not None:
        tiles = [cv2.imread(str(path)) for path in aero]
        if any(tile is None for tile in tiles):
            raise VismemError(f"cannot read the aerial photos {', '.join(map(str, aero))}")
        source = "opencv-doc " + " + ".join(path.name for path in aero)
    else:
        tiles = [skimage_image(name) for name in ("grass", "gravel", "coffee", "brick", "rocket", "chelsea")]
        source = "scikit-image grass, gravel, coffee, brick, rocket, chelsea"
    strip = np.concatenate([_resize_height(tile, 480) for tile in tiles], axis=1)
    strip = cv2.resize(strip, (round(strip.shape[1] * 1.5), 720), interpolation=cv2.INTER_CUBIC)
    if strip.shape[1] < 1920:
        strip = np.concatenate([strip, strip[:, ::-1]], axis=1)
    return np.ascontiguousarray(strip[:, :1920]), source


def texture_band(name: str, width: int, height: int, scale: float = 1.0) -> np.ndarray:
    """A ``height`` x ``width`` band of one scikit-image texture, tiled mirrored (no seams)."""
    tile = skimage_image(name)
    tile = cv2.resize(tile, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    tile = np.concatenate([tile, tile[:, ::-1]], axis=1)
    tile = np.concatenate([tile, tile[::-1]], axis=0)
    reps = (-(-height // tile.shape[0]), -(-width // tile.shape[1]), 1)
    return np.ascontiguousarray(np.tile(tile, reps)[:height, :width])


def join_grounds(left: np.ndarray, right: np.ndarray, blend_px: int = 16) -> np.ndarray:
    """Two grounds side by side, cross-faded over ``blend_px`` columns at the boundary (x = left width)."""
    out = np.concatenate([left, right], axis=1).astype(np.float32)
    x = left.shape[1]
    ramp = np.linspace(0.0, 1.0, 2 * blend_px, dtype=np.float32)[None, :, None]
    near = np.concatenate([left[:, x - blend_px :], left[:, x - blend_px :][:, ::-1]], axis=1)
    far = np.concatenate([right[:, :blend_px][:, ::-1], right[:, :blend_px]], axis=1)
    out[:, x - blend_px : x + blend_px] = (1 - ramp) * near + ramp * far
    return out.astype(np.uint8)


# ------------------------------------------------------------------------------ things


def _vehicle(colour: tuple[int, int, int], length: int = 48, width: int = 28, cab: int = 20) -> np.ndarray:
    vehicle = np.zeros((width, length, 3), np.uint8)
    vehicle[:] = colour
    cv2.rectangle(vehicle, (10, 5), (10 + cab, width - 6), (235, 235, 235), -1)  # windscreen / cab
    cv2.rectangle(vehicle, (0, 0), (length - 1, width - 1), (20, 20, 20), 2)
    return vehicle


def truck() -> np.ndarray:
    """A long truck seen from above (cab at the right, the driving direction): a second vehicle kind."""
    body = np.zeros((30, 96, 3), np.uint8)
    body[:] = (40, 200, 240)  # yellow trailer
    cv2.rectangle(body, (0, 0), (70, 29), (30, 30, 30), 2)
    for x in range(8, 70, 12):
        cv2.line(body, (x, 3), (x, 26), (20, 140, 180), 2)  # ribs of the trailer roof
    cv2.rectangle(body, (74, 3), (95, 26), (200, 60, 30), -1)  # blue cab
    cv2.rectangle(body, (86, 6), (93, 23), (235, 235, 235), -1)  # windscreen
    return body


def object_patches() -> list[tuple[str, np.ndarray]]:
    """Small BGR patches: crops of sample photos (cat, cup, face, rocket) and synthetic vehicles/tarps."""
    patches: list[tuple[str, np.ndarray]] = []
    for label, name, (y0, y1, x0, x1) in (
        ("cat", "chelsea", (20, 250, 80, 330)),
        ("cup", "coffee", (20, 330, 160, 470)),
        ("face", "astronaut", (30, 230, 150, 330)),
        ("rocket", "rocket", (100, 400, 260, 420)),
    ):
        try:
            patches.append((label, skimage_image(name)[y0:y1, x0:x1]))
        except VismemError:
            pass
    colours = [(30, 30, 200), (0, 140, 255), (200, 120, 20), (40, 200, 240), (180, 40, 160)]
    while len(patches) < 7:
        patches.append((f"vehicle-{len(patches)}", _vehicle(colours[len(patches) % len(colours)])))
    return patches


def car(colour: tuple[int, int, int] = (30, 30, 200)) -> np.ndarray:
    """A car seen from above, driving towards +x (its cab at the front)."""
    return _vehicle(colour)[:, ::-1].copy()


def paste(
    target: np.ndarray, patch: np.ndarray, cx: float, cy: float, size: int, angle_deg: float = 0.0
) -> tuple[int, int, np.ndarray]:
    """Paste ``patch`` scaled to ``size`` px (longest side), centred at (cx, cy), turned by ``angle_deg``
    (clockwise) with feathered elliptic edges. Returns (y0, x0, the pixels it covered) for ``restore``."""
    scale = size / max(patch.shape[:2])
    patch = cv2.resize(
        patch,
        (max(2, round(patch.shape[1] * scale)), max(2, round(patch.shape[0] * scale))),
        interpolation=cv2.INTER_AREA,
    )
    h, w = patch.shape[:2]
    alpha = np.zeros((h, w), np.float32)
    cv2.ellipse(alpha, (w // 2, h // 2), (max(1, w // 2 - 1), max(1, h // 2 - 1)), 0, 0, 360, 1.0, -1)
    if angle_deg:
        side = int(np.ceil(np.hypot(h, w))) | 1
        turn = cv2.getRotationMatrix2D((w / 2, h / 2), -angle_deg, 1.0)
        turn[:, 2] += (side - w) / 2, (side - h) / 2
        patch = cv2.warpAffine(patch, turn, (side, side), flags=cv2.INTER_LINEAR)
        alpha = cv2.warpAffine(alpha, turn, (side, side), flags=cv2.INTER_LINEAR)
        h = w = side
    alpha = cv2.GaussianBlur(alpha, (5, 5), 0)[:, :, None]
    y0, x0 = int(cy) - h // 2, int(cx) - w // 2
    if y0 < 0 or x0 < 0 or y0 + h > target.shape[0] or x0 + w > target.shape[1]:
        raise VismemError(f"a {w}x{h} px thing at ({cx:.0f}, {cy:.0f}) does not fit on the map")
    covered = target[y0 : y0 + h, x0 : x0 + w].copy()
    region = covered.astype(np.float32)
    target[y0 : y0 + h, x0 : x0 + w] = (alpha * patch + (1 - alpha) * region).astype(np.uint8)
    return y0, x0, covered


def restore(target: np.ndarray, pasted: tuple[int, int, np.ndarray]) -> None:
    """Undo a ``paste`` (for things that move: drawn for one frame only)."""
    y0, x0, covered = pasted
    target[y0 : y0 + covered.shape[0], x0 : x0 + covered.shape[1]] = covered


# ------------------------------------------------------------------------------ camera


def view_to_map(centre: np.ndarray, heading_deg: float, scale: float) -> np.ndarray:
    """The 2x3 affine matrix taking view pixels (u, v) to map pixels for this camera pose."""
    theta = np.radians(heading_deg)
    rotation = scale * np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    offset = np.asarray(centre, np.float64) - rotation @ np.array([VIEW[0] / 2, VIEW[1] / 2])
    return np.concatenate([rotation, offset[:, None]], axis=1)


def map_point(centre: np.ndarray, heading_deg: float, scale: float, u: float, v: float) -> np.ndarray:
    """The map point that view pixel (u, v) shows."""
    return view_to_map(centre, heading_deg, scale) @ np.array([u, v, 1.0])


def render_view(
    world: np.ndarray, centre: np.ndarray, heading_deg: float = 0.0, scale: float = 1.0
) -> np.ndarray:
    """The camera's view of ``world`` (BGR uint8, VIEW size): an affine warp, anti-aliased when zoomed out."""
    matrix = view_to_map(centre, heading_deg, scale)
    if scale > 1.0:
        # Blur only the footprint (with a margin) so a climb does not alias the ground.
        corners = matrix @ np.array([[0, VIEW[0], 0, VIEW[0]], [0, 0, VIEW[1], VIEW[1]], [1, 1, 1, 1]])
        x0, y0 = np.maximum(np.floor(corners.min(axis=1)).astype(int) - 8, 0)
        x1, y1 = np.ceil(corners.max(axis=1)).astype(int) + 8
        sigma = 0.5 * np.sqrt(scale**2 - 1)
        world = cv2.GaussianBlur(world[y0:y1, x0:x1], (0, 0), sigma)
        matrix = matrix - np.array([[0, 0, x0], [0, 0, y0]])
    return cv2.warpAffine(
        world,
        matrix,
        VIEW,
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REFLECT101,
    )


def expose(view: np.ndarray, gain: np.ndarray | float, rng: np.random.Generator) -> np.ndarray:
    """Camera response: gain (scalar, per channel or per pixel), sensor noise, clipped to uint8."""
    image = view.astype(np.float32) * gain
    image += rng.normal(0.0, NOISE_SIGMA, size=image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def shoot(
    world: np.ndarray,
    centre: np.ndarray,
    rng: np.random.Generator,
    heading_deg: float = 0.0,
    scale: float = 1.0,
    shake_px: float = SHAKE_PX,
    gain: np.ndarray | float = 1.0,
) -> np.ndarray:
    """One frame: the view at ``centre`` moved by +-``shake_px`` of random shake, then exposed."""
    jitter = rng.uniform(-shake_px, shake_px, size=2)
    return expose(render_view(world, np.asarray(centre) + jitter, heading_deg, scale), gain, rng)


def fly(
    world: np.ndarray,
    centres: np.ndarray,
    rng: np.random.Generator,
    headings: np.ndarray | None = None,
    scales: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Frames along a camera path with the usual shake and noise (the preflight clips)."""
    headings = np.zeros(len(centres)) if headings is None else headings
    scales = np.ones(len(centres)) if scales is None else scales
    return [shoot(world, c, rng, h, s) for c, h, s in zip(centres, headings, scales)]


def ramp(i: np.ndarray, start: int, stop: int, a: float, b: float) -> np.ndarray:
    """``a`` before ``start``, ``b`` after ``stop``, a smooth (cosine) change in between."""
    t = np.clip((np.asarray(i, np.float64) - start) / (stop - start), 0.0, 1.0)
    return a + (b - a) * (1 - np.cos(np.pi * t)) / 2


def distractor_arrays(
    frames: int, schedule: list[tuple[int, str, str]], length: int = 15, shake_length: int = 10
) -> tuple[np.ndarray, np.ndarray, list[Event]]:
    """Per-frame gain and shake from the schedule's "exposure" (detail "x1.45") and "shake"
    (detail "+-10 px") entries, and their unlabelled events; other kinds are ignored."""
    gain, shake = np.ones(frames), np.full(frames, SHAKE_PX)
    events = []
    for frame, kind, detail in schedule:
        if frame >= frames:
            continue
        if kind == "exposure":
            gain[frame : frame + length] = float(detail[1:])
            events.append(Event(frame, kind, False, f"gain {detail} for {length} frames"))
        elif kind == "shake":
            shake[frame : frame + shake_length] = float(detail[2:].split()[0])
            events.append(Event(frame, kind, False, f"shake {detail} for {shake_length} frames"))
    return gain, shake, events


# ------------------------------------------------------------------------------ writer


def _write_video(path: Path, images: list[np.ndarray]) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, VIEW)
    if not writer.isOpened():
        raise VismemError(f"OpenCV cannot write {path} (no mp4v encoder)")
    for image in images:
        writer.write(image)
    writer.release()


@dataclass(frozen=True)
class SequenceFiles:
    """Where ``write_files`` wrote a sequence."""

    video: Path
    labels: Path
    preflight: Path
    json: Path


@dataclass(frozen=True)
class WrittenSequence:
    """A built sequence (the typed record) and the files it was written to."""

    sequence: Sequence
    files: SequenceFiles


def write_files(sequence: Sequence, out_dir: str | os.PathLike, comment: str = "") -> SequenceFiles:
    """Write NAME.mp4, NAME.labels.txt, NAME.preflight.mp4 and NAME.json; returns their paths."""
    from vismem.tools.labels import write_labels

    folder = Path(out_dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise VismemError(f"cannot create the output folder {folder}: {error.strerror or error}") from None
    name = sequence.name
    video, preflight = folder / f"{name}.mp4", folder / f"{name}.preflight.mp4"
    labels_path = folder / f"{name}.labels.txt"
    _write_video(video, sequence.frames)
    _write_video(preflight, sequence.preflight)
    header = (
        f"{name}.mp4 ({len(sequence.frames)} frames, {VIEW[0]}x{VIEW[1]}, {FPS:g} fps), labelled by "
        f"construction ({sequence.role} sequence): {sequence.difficulty}\n"
        f"ground: {sequence.ground}; seed {sequence.seed}; made by python -m vismem.tools.sequences\n"
        f"preflight footage (same ground, none of the labelled things): {preflight.name}"
    )
    write_labels(labels_path, sequence.label_frames, comment=header + ("\n" + comment if comment else ""))
    meta = {
        "name": name,
        "role": sequence.role,
        "difficulty": sequence.difficulty,
        "video": str(video),
        "labels": str(labels_path),
        "preflight": str(preflight),
        "preflight_frames": len(sequence.preflight),
        "frames": len(sequence.frames),
        "fps": sequence.fps,
        "size": list(VIEW),
        "ground": sequence.ground,
        "seed": sequence.seed,
        "label_frames": sequence.label_frames,
        "events": [asdict(event) for event in sequence.events],
        "camera_centres_px": np.round(sequence.camera_centres_px, 2).tolist(),
        "heading_deg": np.round(sequence.heading_deg, 3).tolist(),
        "view_scale": np.round(sequence.view_scale, 4).tolist(),
        "metres_per_pixel": sequence.metres_per_pixel,
    }
    json_path = folder / f"{name}.json"
    write_atomic(json_path, (json.dumps(meta, indent=2) + "\n").encode(), what="sequence json")
    return SequenceFiles(video, labels_path, preflight, json_path)


Builder = Callable[..., Footage]
