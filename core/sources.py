"""Frame sources behind one interface: camera index, video file, folder of images, stream URL.

``open_source(spec)`` decides the kind from ``spec`` and returns a :class:`FrameSource`:

- files and folders hand over every frame in order (optionally a ``frame_range``), so an
  evaluation or a learning run sees exactly the frames in the file; a folder skips (and counts)
  an image it cannot decode, and one above :data:`MAX_IMAGE_PIXELS`, which it refuses from the
  file's header before decoding anything (:func:`image_size`), so memory stays bounded;
- live sources (camera index, RTSP/HTTP/UDP/TCP/RTMP URL, GStreamer pipeline) always hand over
  the newest frame: a grabber thread reads continuously into a one-slot buffer, frames that are
  overwritten before the consumer takes them are counted in ``dropped``, and a source that drops
  out is reopened with exponential backoff (counted in ``reconnects``) while the consumer - and
  the memory it keeps - simply waits.

Every problem the user can fix raises :class:`~vismem.core.errors.SourceError`, one line
naming the file or URL and what was expected.
"""

from __future__ import annotations

import logging
import os
import re
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vismem.core.errors import SourceError

_LOG = logging.getLogger("vismem.sources")

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"})
URL_SCHEMES = ("rtsp://", "rtsps://", "http://", "https://", "udp://", "tcp://", "rtmp://", "rtmps://")
# Low-latency demuxing for network streams (OpenCV reads this variable at every FFmpeg open).
# Set only while a stream opens (under _env_lock, which file opens take too: "nobuffer" would
# drop a file's first packets), and only if the user has not set the variable.
FFMPEG_LOW_LATENCY_OPTIONS = "fflags;nobuffer"
_FFMPEG_ENV = "OPENCV_FFMPEG_CAPTURE_OPTIONS"
_env_lock = threading.Lock()


#: Frame rate assumed for folders and for video files that report none.
DEFAULT_FPS = 25.0
#: The largest image or video frame a source decodes (width x height): 100 megapixels, 300 MB as
#: BGR, far above any camera frame the encoder's 256 px input needs. Larger images are refused
#: from their header, before a byte of pixels is decoded.
MAX_IMAGE_PIXELS = 100_000_000
#: Undecodable images a folder names one by one in the log; the rest are only counted.
SKIPS_NAMED = 10


@dataclass
class Frame:
    """One frame: ``index`` in the source's own numbering (for files, the frame number in the
    file), ``image`` BGR uint8 (H, W, 3) (the only colour format past the sources: see
    :func:`to_bgr`), ``t`` in seconds (video time for files and folders, wall-clock time for live
    sources: what the event policy's gaps and budgets count), ``timestamp`` (time.time() when
    grabbed), ``pos_ms`` (position in a video file, if known) and ``path`` (the image file, for
    folders)."""

    index: int
    image: np.ndarray = field(repr=False)
    t: float
    timestamp: float = field(default_factory=time.time)
    pos_ms: float | None = None
    path: str | None = None


def video_time(index: int, pos_ms: float | None, fps: float | None) -> float:
    """A file's frame time in seconds: its position when the file gives one, else index / fps."""
    if pos_ms is not None and pos_ms > 0:
        return pos_ms / 1e3
    return index / (fps or DEFAULT_FPS)


def to_bgr(image: np.ndarray) -> np.ndarray:
    """Any decoded image (grey, BGRA, 16-bit) as BGR uint8 (H, W, 3), what the pipeline expects."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(image)


# ------------------------------------------------------------------------------ image headers

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: JPEG start-of-frame markers (baseline, progressive, lossless, ...): C0-CF but DHT, JPG, DAC.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_TIFF_WIDTH, _TIFF_HEIGHT = 256, 257
_SEGMENTS_READ = 4096  # JPEG segments or TIFF tags walked before giving up on a header


def image_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) from an image file's header, without decoding its pixels: PNG (IHDR),
    JPEG (the SOF segment), BMP, TIFF and BigTIFF (the first IFD), WebP (VP8, VP8L, VP8X).

    None when the file is none of those or its header is cut short (a zero-byte file, text named
    ``.jpg``). Reads a few bytes only, seeking past JPEG segments and to the TIFF directory.
    Raises OSError when the file cannot be read.
    """
    with open(path, "rb") as handle:
        head = handle.read(32)
        try:
            if head.startswith(_PNG_SIGNATURE) and head[12:16] == b"IHDR":
                return struct.unpack(">II", head[16:24])
            if head.startswith(b"\xff\xd8"):
                return _jpeg_size(handle)
            if head.startswith(b"BM") and len(head) >= 26:
                if struct.unpack("<I", head[14:18])[0] == 12:  # BITMAPCOREHEADER: 16-bit sizes
                    return struct.unpack("<HH", head[18:22])
                width, height = struct.unpack("<ii", head[18:26])
                return abs(width), abs(height)  # a negative height: rows stored top-down
            if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
                return _tiff_size(handle, head)
            if head.startswith(b"RIFF") and head[8:12] == b"WEBP":
                return _webp_size(head)
        except struct.error:  # a header cut short
            return None
    return None


def _jpeg_size(handle) -> tuple[int, int] | None:
    """Walk the JPEG segments after SOI to the first start-of-frame; None if a scan comes first."""
    handle.seek(2)
    for _ in range(_SEGMENTS_READ):
        byte = handle.read(1)
        if byte != b"\xff":
            return None
        marker = handle.read(1)
        while marker == b"\xff":  # fill bytes
            marker = handle.read(1)
        if not marker:
            return None
        code = marker[0]
        if code == 0x01 or 0xD0 <= code <= 0xD8:  # TEM, RSTn, SOI: no length
            continue
        if code in (0xD9, 0xDA):  # end of image, or a scan before any frame header
            return None
        (length,) = struct.unpack(">H", handle.read(2))
        if code in _JPEG_SOF:
            _precision, height, width = struct.unpack(">BHH", handle.read(5))
            return (width, height) if width and height else None
        if length < 2:
            return None
        handle.seek(length - 2, os.SEEK_CUR)
    return None


def _tiff_size(handle, head: bytes) -> tuple[int, int] | None:
    """ImageWidth and ImageLength from the first image file directory of a TIFF or BigTIFF."""
    order = "<" if head[:2] == b"II" else ">"
    big = head[2:4] in (b"+\x00", b"\x00+")
    if big:
        (offset,) = struct.unpack(order + "Q", head[8:16])
        count_format, entry_format, entry_size = "Q", "HHQ8s", 20
    else:
        (offset,) = struct.unpack(order + "I", head[4:8])
        count_format, entry_format, entry_size = "H", "HHI4s", 12
    handle.seek(offset)
    (count,) = struct.unpack(order + count_format, handle.read(struct.calcsize(count_format)))
    sizes: dict[int, int] = {}
    for _ in range(min(count, _SEGMENTS_READ)):
        tag, kind, _n, value = struct.unpack(order + entry_format, handle.read(entry_size))
        if tag in (_TIFF_WIDTH, _TIFF_HEIGHT):
            value_format = {3: "H", 4: "I", 16: "Q"}.get(kind)
            if value_format is None:
                return None
            sizes[tag] = struct.unpack(order + value_format, value[: struct.calcsize(value_format)])[0]
            if len(sizes) == 2:
                return sizes[_TIFF_WIDTH], sizes[_TIFF_HEIGHT]
    return None


def _webp_size(head: bytes) -> tuple[int, int] | None:
    chunk = head[12:16]
    if chunk == b"VP8 " and head[23:26] == b"\x9d\x01\x2a":  # lossy: the key frame's start code
        width, height = struct.unpack("<HH", head[26:30])
        return width & 0x3FFF, height & 0x3FFF
    if chunk == b"VP8L" and head[20] == 0x2F:  # lossless: 14-bit width - 1 and height - 1
        (bits,) = struct.unpack("<I", head[21:25])
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":  # extended: 24-bit canvas width - 1 and height - 1
        return int.from_bytes(head[24:27], "little") + 1, int.from_bytes(head[27:30], "little") + 1
    return None


def image_problem(path: str | os.PathLike) -> str | None:
    """Why the image at ``path`` must not be decoded (unreadable, not an image, above
    :data:`MAX_IMAGE_PIXELS`), from its header; None if it may be."""
    try:
        size = image_size(path)
    except OSError as error:
        return f"cannot be read ({error.strerror or error})"
    if size is None:
        return "is not a PNG, JPEG, BMP, TIFF or WebP image (or its header is cut short)"
    width, height = size
    if width * height > MAX_IMAGE_PIXELS:
        return f"is {width}x{height}, above the {MAX_IMAGE_PIXELS / 1e6:g}-megapixel limit"
    return None


class FrameSource:
    """Iterate for frames; ``close()`` (or a ``with`` block) releases the device or file.

    Files and folders end after their last frame; live sources run until ``close()``."""

    kind: str = "source"
    live: bool = False

    def __init__(self, name: str) -> None:
        self.name = name
        self._closed = False

    @property
    def dropped(self) -> int:
        """Stale frames a live source overwrote before they were taken (0 for files)."""
        return 0

    @property
    def reconnects(self) -> int:
        """Reopen attempts after the first open (0 for files)."""
        return 0

    @property
    def skipped(self) -> int:
        """Images a folder left out, undecodable or too large (0 for other sources)."""
        return 0

    @property
    def fps(self) -> float | None:
        """Nominal frame rate, if the source reports one."""
        return None

    def read(self, timeout: float | None = None) -> Frame | None:
        """The next frame, or None at the end, after ``close()``, or (live) after ``timeout`` s."""
        raise NotImplementedError

    def close(self) -> None:
        self._closed = True

    def __iter__(self) -> Iterator[Frame]:
        return self

    def __next__(self) -> Frame:
        frame = self.read(None)
        if frame is None:
            raise StopIteration
        return frame

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}>"


# --------------------------------------------------------------------------- files and folders


def _check_range(frame_range: tuple[int, int | None] | None) -> tuple[int, int | None]:
    if frame_range is None:
        return 0, None
    start, stop = frame_range
    if start < 0 or (stop is not None and stop <= start):
        raise SourceError(
            f"frame range must be [start, stop) with 0 <= start < stop, got {list(frame_range)}"
        )
    return int(start), None if stop is None else int(stop)


def _natural_key(path: Path) -> list[object]:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


class FolderSource(FrameSource):
    """The images of one folder in natural order (frame2 before frame10); index = position.

    An image that cannot be decoded (zero bytes, text named ``.jpg``, a float TIFF) or is larger
    than :data:`MAX_IMAGE_PIXELS` (refused from its header) is skipped: logged (the first
    :data:`SKIPS_NAMED` by name), counted in ``skipped``, and its index left out, so the frames
    after it keep their positions (and their labels).
    """

    kind = "folder"

    def __init__(self, folder: Path, frame_range: tuple[int, int | None] | None = None) -> None:
        super().__init__(str(folder))
        files = sorted(
            (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
            key=_natural_key,
        )
        if not files:
            raise SourceError(f"no images ({', '.join(sorted(IMAGE_EXTENSIONS))}) in folder {folder}")
        start, stop = _check_range(frame_range)
        self._files = files
        self._skipped = 0
        self._counted = False
        self._next = start
        self._stop = len(files) if stop is None else min(stop, len(files))
        if start >= len(files):
            raise SourceError(
                f"frame range starts at {start} but folder {folder} has only {len(files)} images"
            )

    def __len__(self) -> int:
        return len(self._files)

    @property
    def skipped(self) -> int:
        """Images left out so far: undecodable, or above the pixel limit."""
        return self._skipped

    def read(self, timeout: float | None = None) -> Frame | None:
        while not self._closed and self._next < self._stop:
            index, path = self._next, self._files[self._next]
            self._next += 1
            image, problem = _decode_image(path)
            if image is not None:
                return Frame(index, image, video_time(index, None, None), path=str(path))
            self._skip(path, problem)
        if self._skipped and not self._counted:
            self._counted = True  # said once, at the end
            _LOG.warning(
                "folder %s: %d of %d images skipped (unreadable, or above the %g-megapixel limit)",
                self.name,
                self._skipped,
                len(self._files),
                MAX_IMAGE_PIXELS / 1e6,
            )
        return None

    def _skip(self, path: Path, problem: str) -> None:
        self._skipped += 1
        if self._skipped <= SKIPS_NAMED:
            more = "; further ones are only counted" if self._skipped == SKIPS_NAMED else ""
            _LOG.warning("skipping image %s: it %s%s", path, problem, more)


def _decode_image(path: Path) -> tuple[np.ndarray | None, str]:
    """The image as BGR uint8, or None and why not (its header is checked before decoding)."""
    problem = image_problem(path)
    if problem is not None:
        return None, problem
    try:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    except cv2.error:
        image = None
    if image is None:
        return None, f"could not be decoded as a {path.suffix} image"
    return to_bgr(image), ""


class VideoFileSource(FrameSource):
    """Every frame of a video file in order (cv2.VideoCapture); index = frame number in the file."""

    kind = "video"

    def __init__(self, path: Path, frame_range: tuple[int, int | None] | None = None) -> None:
        super().__init__(str(path))
        start, self._stop = _check_range(frame_range)
        with _env_lock:  # never open a file while a stream open has set the low-latency options
            self._cap = cv2.VideoCapture(str(path))
        if not self._cap.isOpened():
            self._cap.release()
            raise SourceError(
                f"could not decode video file {path}: OpenCV cannot open it as a video "
                "(corrupt or unsupported)"
            )
        width, height = (
            int(self._cap.get(p) or 0) for p in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT)
        )
        if width * height > MAX_IMAGE_PIXELS:  # refused from the container's header, before decoding
            self._cap.release()
            raise SourceError(
                f"video file {path} is {width}x{height}, above the {MAX_IMAGE_PIXELS / 1e6:g}-megapixel limit"
            )
        self._fps = self._cap.get(cv2.CAP_PROP_FPS) or None
        self._count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        seeked = start == 0 or (
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, start)
            and int(self._cap.get(cv2.CAP_PROP_POS_FRAMES)) == start
        )
        if not seeked:
            # Seeking is not exact for every container: reopen and skip by decoding.
            self._cap.release()
            with _env_lock:
                self._cap = cv2.VideoCapture(str(path))
            for _ in range(start):
                if not self._cap.grab():
                    break
        self._next = start
        # Decode the first frame now, so an undecodable file fails at open and not mid-run.
        self._pending = self._decode()
        if self._pending is None:
            self.close()
            if start > 0:
                raise SourceError(
                    f"frame range starts at {start} but video file {path} has no frame there "
                    f"({self._count} frames)"
                )
            raise SourceError(f"could not decode video file {path}: it opened but yielded no frame")

    @property
    def fps(self) -> float | None:
        return self._fps

    @property
    def frame_count(self) -> int:
        """Frame count the container reports (may be 0 or approximate for some formats)."""
        return self._count

    def _decode(self) -> Frame | None:
        if self._stop is not None and self._next >= self._stop:
            return None
        ok, image = self._cap.read()
        if not ok or image is None:
            return None
        pos = self._cap.get(cv2.CAP_PROP_POS_MSEC)
        pos_ms = float(pos) if pos >= 0 else None
        frame = Frame(self._next, to_bgr(image), video_time(self._next, pos_ms, self._fps), pos_ms=pos_ms)
        self._next += 1
        return frame

    def read(self, timeout: float | None = None) -> Frame | None:
        if self._closed:
            return None
        if self._pending is not None:
            frame, self._pending = self._pending, None
            return frame
        # A frame that fails to decode after the first ends the file cleanly (truncated tail).
        return self._decode()

    def close(self) -> None:
        super().close()
        self._cap.release()


# --------------------------------------------------------------------------------- live sources


class LiveSource(FrameSource):
    """A live capture read by a grabber thread into a one-slot buffer (newest frame wins).

    ``opener()`` returns an opened cv2.VideoCapture or None. When reads fail the thread reopens
    with exponential backoff (``backoff_initial`` doubling up to ``backoff_max``) and gives up
    after ``give_up_after`` seconds without a frame (None = never); the consumer then gets a
    SourceError. A drop-out and the return are each logged as a warning. The first open is
    retried the same way for ``wait_for_source`` seconds (0: one try), and its first frame must
    then arrive within ``open_timeout``; with ``wait_for_stream`` it is retried for ever.
    """

    live = True

    def __init__(
        self,
        name: str,
        kind: str,
        opener: Callable[[], cv2.VideoCapture | None],
        *,
        backoff_initial: float = 0.5,
        backoff_max: float = 5.0,
        give_up_after: float | None = None,
        wait_for_stream: bool = False,
        open_timeout: float = 10.0,
        wait_for_source: float = 0.0,
    ) -> None:
        super().__init__(name)
        self.kind = kind
        self._opener = opener
        self._backoff_initial = backoff_initial
        self._backoff_max = backoff_max
        self._give_up_after = give_up_after
        self._wait_for_stream = wait_for_stream
        self._wait_for_source = wait_for_source
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._slot: Frame | None = None
        self._taken = -1  # index of the last frame handed over
        self._grabbed = 0
        self._dropped = 0
        self._reconnects = 0
        self._fps: float | None = None
        self._error: SourceError | None = None
        self._started = False  # a first frame arrived
        self._dropped_out_at: float | None = None  # monotonic time of the last drop-out, until it is back
        self._thread = threading.Thread(target=self._run, name=f"vismem-grabber {name}", daemon=True)
        self._thread.start()
        if wait_for_stream:
            return
        with self._cond:
            self._cond.wait_for(
                lambda: self._started or self._error is not None, timeout=wait_for_source + open_timeout
            )
            error, started = self._error, self._started
        if not started:
            self.close()
            waited = wait_for_source + open_timeout
            raise error or SourceError(f"{_LABELS[kind]} {name} gave no frame within {waited:g} s")

    @property
    def dropped(self) -> int:
        with self._cond:
            return self._dropped

    @property
    def reconnects(self) -> int:
        with self._cond:
            return self._reconnects

    @property
    def fps(self) -> float | None:
        return self._fps

    def _run(self) -> None:
        delay = self._backoff_initial
        down_since = time.monotonic()
        attempts = 0
        try:
            while not self._stop.is_set():
                if attempts:
                    with self._cond:
                        self._reconnects += 1
                attempts += 1
                opened, got = self._attempt()
                if got:
                    delay, down_since = self._backoff_initial, time.monotonic()
                if self._stop.is_set():
                    break
                if got:
                    self._dropped_out_at = down_since
                    _LOG.warning("%s %s dropped out: reconnecting", _LABELS[self.kind], self.name)
                wait = delay
                if not self._started and not self._wait_for_stream:
                    wait = min(delay, self._first_open_left(opened, attempts, down_since))
                if self._give_up_after is not None and time.monotonic() - down_since > self._give_up_after:
                    raise SourceError(
                        f"{_LABELS[self.kind]} {self.name} gave no frame for {self._give_up_after:g} s;"
                        " gave up reconnecting"
                    )
                self._stop.wait(wait)
                delay = min(delay * 2, self._backoff_max)
        except SourceError as exc:
            self._fail(exc)
        except Exception as exc:  # noqa: BLE001 - any grabber crash must reach the consumer
            message = f"{_LABELS[self.kind]} {self.name}: frame grabber failed: {type(exc).__name__}: {exc}"
            self._fail(SourceError(" ".join(message.split())))

    def _attempt(self) -> tuple[bool, bool]:
        """Open once and read until the capture fails: (whether it opened, whether frames came)."""
        try:
            cap = self._opener()
        except cv2.error:  # a backend that throws on open is just a failed open
            cap = None
        if cap is None:
            return False, False
        try:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # not every backend supports it
            self._fps = cap.get(cv2.CAP_PROP_FPS) or self._fps
            return True, self._pump(cap)
        finally:
            cap.release()

    def _first_open_left(self, opened: bool, attempts: int, since: float) -> float:
        """Seconds left to retry a first open that failed; the one-line error once none are."""
        what = "opened but gave no frame" if opened else "could not be opened"
        left = self._wait_for_source - (time.monotonic() - since)
        if left <= 0:
            within = f" within {self._wait_for_source:g} s" if self._wait_for_source > 0 else ""
            raise SourceError(f"{_LABELS[self.kind]} {self.name} {what}{within}: {_HINTS[self.kind]}")
        if attempts == 1:
            _LOG.warning(
                "%s %s %s; retrying for up to %g s",
                _LABELS[self.kind],
                self.name,
                what,
                self._wait_for_source,
            )
        return left

    def _fail(self, error: SourceError) -> None:
        with self._cond:
            self._error = error
            self._cond.notify_all()

    def _pump(self, cap: cv2.VideoCapture) -> bool:
        """Read until the capture fails or close(); True if at least one frame arrived."""
        got = False
        while not self._stop.is_set():
            ok, image = cap.read()
            if not ok or image is None:
                break
            if not got and self._dropped_out_at is not None:
                _LOG.warning(
                    "%s %s is back after %.1f s without frames",
                    _LABELS[self.kind],
                    self.name,
                    time.monotonic() - self._dropped_out_at,
                )
                self._dropped_out_at = None
            got = True
            now = time.time()
            frame = Frame(self._grabbed, to_bgr(image), now, timestamp=now)
            with self._cond:
                if self._slot is not None and self._slot.index > self._taken:
                    self._dropped += 1
                self._slot = frame
                self._grabbed += 1
                self._started = True
                self._cond.notify_all()
        return got

    def read(self, timeout: float | None = None) -> Frame | None:
        """The newest frame not yet handed over; None on timeout or after close()."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                if self._closed:
                    return None
                if self._slot is not None and self._slot.index > self._taken:
                    self._taken = self._slot.index
                    return self._slot
                if self._error is not None:
                    raise self._error
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining if remaining is not None else 0.5)

    @property
    def running(self) -> bool:
        """Whether the grabber thread is still alive."""
        return self._thread.is_alive()

    def close(self, timeout: float = 2.0) -> None:
        """Stop the grabber thread; waits up to ``timeout`` s for it (a read blocked inside
        OpenCV returns within the capture's read timeout, and the thread then releases it)."""
        self._stop.set()
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)


_LABELS = {"camera": "camera index", "stream": "stream", "gstreamer": "GStreamer pipeline"}
_HINTS = {
    "camera": "no camera at that index (check the index and that the device is connected)",
    "stream": "check the URL and that the stream is running",
    "gstreamer": "check the pipeline (it must end in appsink)",
}


def _opened(cap: cv2.VideoCapture) -> cv2.VideoCapture | None:
    if cap.isOpened():
        return cap
    cap.release()
    return None


def _open_stream(url: str, io_timeout: float) -> cv2.VideoCapture | None:
    msec = int(io_timeout * 1000)
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, msec, cv2.CAP_PROP_READ_TIMEOUT_MSEC, msec]
    with _env_lock:
        ours = _FFMPEG_ENV not in os.environ
        if ours:
            os.environ[_FFMPEG_ENV] = FFMPEG_LOW_LATENCY_OPTIONS
        try:
            cap = cv2.VideoCapture(url, cv2.CAP_FFMPEG, params)
        finally:
            if ours:
                os.environ.pop(_FFMPEG_ENV, None)
    return _opened(cap)


def gstreamer_available() -> bool:
    """Whether this OpenCV build can open GStreamer pipelines."""
    registry = getattr(cv2, "videoio_registry", None)
    if registry is not None and hasattr(registry, "hasBackend"):
        return bool(registry.hasBackend(cv2.CAP_GSTREAMER))
    return bool(re.search(r"GStreamer:\s*YES", cv2.getBuildInformation()))


# ---------------------------------------------------------------------------------- open_source


def source_kind(spec: str | int | os.PathLike) -> str:
    """Which kind ``spec`` names: 'camera', 'folder', 'video', 'stream' or 'gstreamer'."""
    if isinstance(spec, int) and not isinstance(spec, bool):
        return "camera"
    text = os.fspath(spec)
    if text.strip().isdigit():
        return "camera"
    if text.startswith("gst:") or " ! " in text:
        return "gstreamer"
    if text.lower().startswith(URL_SCHEMES):
        return "stream"
    path = Path(text).expanduser()
    if path.is_dir():
        return "folder"
    if path.is_file():
        return "video"
    raise SourceError(f"no such file, folder, camera index or URL: {text}")


def open_source(
    spec: str | int | os.PathLike,
    *,
    frame_range: tuple[int, int | None] | None = None,
    backoff_initial: float = 0.5,
    backoff_max: float = 5.0,
    give_up_after: float | None = None,
    wait_for_stream: bool = False,
    open_timeout: float = 10.0,
    io_timeout: float = 5.0,
    wait_for_source: float = 0.0,
) -> FrameSource:
    """Open a camera index, video file, image folder, stream URL or GStreamer pipeline.

    ``frame_range`` = [start, stop) selects frames of a file or folder. For live sources,
    ``backoff_*`` and ``give_up_after`` control reconnection, ``wait_for_stream`` lets the first
    open be retried like a drop-out instead of failing, ``wait_for_source`` retries a failing first
    open for that many seconds only (a camera still booting; then the one-line error),
    ``open_timeout`` bounds the wait for the first frame once open, and ``io_timeout`` bounds
    each FFmpeg open/read of a network stream. Files and folders open at once or fail.
    """
    kind = source_kind(spec)
    text = os.fspath(spec) if not isinstance(spec, int) else str(spec)
    if kind == "folder":
        return FolderSource(Path(text).expanduser(), frame_range)
    if kind == "video":
        return VideoFileSource(Path(text).expanduser(), frame_range)
    if frame_range is not None:
        raise SourceError(f"frame range applies to files and folders, not to the live {_LABELS[kind]} {text}")
    if kind == "camera":
        index = int(text)
        opener: Callable[[], cv2.VideoCapture | None] = lambda: _opened(cv2.VideoCapture(index))
    elif kind == "stream":
        opener = lambda: _open_stream(text, io_timeout)
    else:
        if not gstreamer_available():
            raise SourceError(
                f"GStreamer is not available in this OpenCV build (cv2 {cv2.__version__}); "
                f"cannot open pipeline {text}"
            )
        pipeline = text[4:].strip() if text.startswith("gst:") else text
        opener = lambda: _opened(cv2.VideoCapture(pipeline, cv2.CAP_GSTREAMER))
    return LiveSource(
        text,
        kind,
        opener,
        backoff_initial=backoff_initial,
        backoff_max=backoff_max,
        give_up_after=give_up_after,
        wait_for_stream=wait_for_stream,
        open_timeout=open_timeout,
        wait_for_source=wait_for_source,
    )
