"""Frame sources: video file, image folder, camera index, GStreamer and a real live stream.

The live tests serve bikes.mp4 with Debian's ffmpeg on 127.0.0.1 (mpegts over TCP, ffmpeg in
listen mode, so a killed server is a dropped stream and a restarted one is the stream coming
back; and over UDP, where a dead sender is silence that only the read timeout notices).
Every wait is bounded; ffmpeg is killed in fixture teardown.
"""

from __future__ import annotations

import re
import socket
import struct
import threading
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from media import Streamer, free_port, needs_ffmpeg, sample_video  # noqa: E402

from vismem.core import sources
from vismem.core.errors import SourceError, VismemError
from vismem.core.sources import (
    DEFAULT_FPS,
    MAX_IMAGE_PIXELS,
    Frame,
    LiveSource,
    image_size,
    open_source,
    source_kind,
    to_bgr,
    video_time,
)


@pytest.fixture(scope="module")
def bikes() -> Path:
    return sample_video("bikes.mp4")


def _one_line_error(excinfo: pytest.ExceptionInfo, *needles: str) -> str:
    message = str(excinfo.value)
    assert isinstance(excinfo.value, VismemError)
    assert "\n" not in message, message
    for needle in needles:
        assert needle in message, message
    return message


# ------------------------------------------------------------------------------------- kinds


@pytest.mark.parametrize(
    "spec, kind",
    [
        (0, "camera"),
        ("0", "camera"),
        ("12", "camera"),
        ("rtsp://127.0.0.1:8554/cam", "stream"),
        ("rtsps://127.0.0.1/cam", "stream"),
        ("http://127.0.0.1:8080/video.mjpg", "stream"),
        ("https://127.0.0.1/live.m3u8", "stream"),
        ("udp://127.0.0.1:5600", "stream"),
        ("tcp://127.0.0.1:5600", "stream"),
        ("rtmp://127.0.0.1/live", "stream"),
        ("udpsrc port=5600 ! decodebin ! videoconvert ! appsink", "gstreamer"),
        ("gst:v4l2src", "gstreamer"),
    ],
)
def test_source_kind(spec, kind) -> None:
    assert source_kind(spec) == kind


def test_source_kind_files_and_folders(tmp_path: Path, bikes: Path) -> None:
    assert source_kind(bikes) == "video"
    assert source_kind(str(tmp_path)) == "folder"


def test_unknown_spec_is_one_line_error(tmp_path: Path) -> None:
    missing = tmp_path / "nothing-here.mp4"
    with pytest.raises(SourceError) as excinfo:
        open_source(str(missing))
    _one_line_error(excinfo, "no such file, folder, camera index or URL", str(missing))


# -------------------------------------------------------------------------------- video file


def test_video_file_every_frame_in_order(bikes: Path) -> None:
    cap = cv2.VideoCapture(str(bikes))
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert count == 250
    with open_source(bikes) as source:
        assert not source.live and source.kind == "video"
        assert source.fps == pytest.approx(25.0)
        assert source.dropped == 0 and source.reconnects == 0
        frames = [(f.index, f.pos_ms, f.image.shape, f.image.dtype) for f in source]
    assert [f[0] for f in frames] == list(range(count))
    assert all(shape == (272, 640, 3) and dtype == np.uint8 for _, _, shape, dtype in frames)
    positions = [f[1] for f in frames]
    assert positions[0] == pytest.approx(0.0) and positions[100] == pytest.approx(4000.0)
    assert all(b > a for a, b in zip(positions, positions[1:]))


def test_frame_time_is_video_time_for_files(bikes: Path, tmp_path: Path) -> None:
    with open_source(bikes, frame_range=(0, 120)) as source:
        times = [(f.index, f.t, f.pos_ms) for f in source]
    assert times[0][1] == 0.0 and times[100][1] == pytest.approx(4.0)  # the file's position, in seconds
    assert all(t == pytest.approx(pos_ms / 1e3) for _, t, pos_ms in times[1:])
    for index, value in enumerate((10, 20, 30)):
        cv2.imwrite(str(tmp_path / f"f{index}.png"), np.full((8, 8, 3), value, np.uint8))
    with open_source(tmp_path, frame_range=(1, None)) as source:  # a folder: index / 25 fps
        assert [(f.index, f.t) for f in source] == [(1, 1 / DEFAULT_FPS), (2, 2 / DEFAULT_FPS)]
    assert video_time(50, None, 10.0) == 5.0 and video_time(50, 0.0, None) == 2.0  # no position: index / fps


def test_video_file_frame_range(bikes: Path) -> None:
    with open_source(bikes) as source:
        reference = {f.index: f.image for f in source if 98 <= f.index < 112}
    with open_source(bikes, frame_range=(100, 110)) as source:
        frames = list(source)
    assert [f.index for f in frames] == list(range(100, 110))
    for frame in frames:  # the seek lands on the right frames, not just the right count
        assert np.array_equal(frame.image, reference[frame.index])
    with open_source(bikes, frame_range=(245, None)) as source:
        assert [f.index for f in source] == [245, 246, 247, 248, 249]
    with pytest.raises(SourceError) as excinfo:
        open_source(bikes, frame_range=(300, None))
    _one_line_error(excinfo, str(bikes), "300")
    with pytest.raises(SourceError):
        open_source(bikes, frame_range=(5, 5))


def test_corrupt_video_file_names_it(tmp_path: Path) -> None:
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(np.random.default_rng(0).integers(0, 256, 64 * 1024, dtype=np.uint8).tobytes())
    with pytest.raises(SourceError) as excinfo:
        open_source(corrupt)
    _one_line_error(excinfo, str(corrupt), "could not decode")


def test_truncated_mp4_fails_at_open_naming_it(tmp_path: Path, bikes: Path) -> None:
    truncated = tmp_path / "truncated.mp4"  # bikes.mp4 keeps its index (moov) at the end
    truncated.write_bytes(bikes.read_bytes()[: bikes.stat().st_size // 2])
    with pytest.raises(SourceError) as excinfo:
        open_source(truncated)
    _one_line_error(excinfo, str(truncated), "could not decode")


def test_truncated_tail_ends_the_file_cleanly(tmp_path: Path) -> None:
    full, cut = tmp_path / "full.avi", tmp_path / "cut.avi"
    writer = cv2.VideoWriter(str(full), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    assert writer.isOpened()
    for i in range(40):
        writer.write(np.full((48, 64, 3), i * 5, np.uint8))
    writer.release()
    cut.write_bytes(full.read_bytes()[: full.stat().st_size * 6 // 10])
    with open_source(full) as source:
        assert [f.index for f in source] == list(range(40))
    with open_source(cut) as source:  # frames decode up to the cut, then the file ends
        frames = list(source)
    assert 0 < len(frames) < 40 and [f.index for f in frames] == list(range(len(frames)))
    assert all(abs(int(f.image[0, 0, 0]) - 5 * f.index) <= 3 for f in frames)


def test_to_bgr_converts_grey_bgra_and_16_bit() -> None:
    grey = np.full((4, 5), 7, np.uint8)
    assert to_bgr(grey).shape == (4, 5, 3) and (to_bgr(grey) == 7).all()
    bgra = np.zeros((4, 5, 4), np.uint8)
    bgra[..., 2] = 200
    out = to_bgr(bgra)
    assert out.shape == (4, 5, 3) and (out[..., 2] == 200).all()
    deep = np.full((4, 5, 3), 0xFF00, np.uint16)
    assert to_bgr(deep).dtype == np.uint8 and (to_bgr(deep) == 0xFF).all()


# ------------------------------------------------------------------------------------ folder


def _solid(value: int, shape=(24, 32)) -> np.ndarray:
    image = np.zeros((*shape, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = value, 255 - value, value // 2
    return image


def test_folder_natural_order_and_content(tmp_path: Path) -> None:
    for name, value in {"frame10.png": 100, "frame2.png": 20, "frame1.jpg": 10, "frame03.png": 30}.items():
        assert cv2.imwrite(str(tmp_path / name), _solid(value))
    (tmp_path / "frame03.png").rename(tmp_path / "frame03.PNG")  # extensions match in any case
    cv2.imwrite(str(tmp_path / "grey5.png"), np.full((24, 32), 77, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "sub.png").mkdir()
    with open_source(tmp_path) as source:
        assert source.kind == "folder" and not source.live and source.fps is None
        frames = list(source)
    names = [Path(f.path).name for f in frames]
    assert names == ["frame1.jpg", "frame2.png", "frame03.PNG", "frame10.png", "grey5.png"]
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert all(f.image.shape == (24, 32, 3) and f.image.dtype == np.uint8 for f in frames)
    assert np.array_equal(frames[1].image, _solid(20))  # PNG: exact
    assert np.array_equal(frames[3].image, _solid(100))
    assert np.abs(frames[0].image.astype(int) - _solid(10)).max() <= 8  # JPEG: close
    assert (frames[4].image == 77).all()
    with open_source(tmp_path, frame_range=(1, 3)) as source:
        assert [Path(f.path).name for f in source] == ["frame2.png", "frame03.PNG"]


def test_folder_skips_and_counts_undecodable_images(tmp_path: Path, caplog) -> None:
    cv2.imwrite(str(tmp_path / "a1.png"), _solid(1))
    (tmp_path / "a2.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not really a png")
    (tmp_path / "a3.jpg").write_bytes(b"")  # zero bytes
    (tmp_path / "a4.jpg").write_text("a text file named .jpg\n")
    assert cv2.imwrite(str(tmp_path / "a5.tif"), np.full((8, 8, 3), 0.5, np.float32))  # a float TIFF
    cv2.imwrite(str(tmp_path / "a6.png"), _solid(6))
    caplog.set_level("WARNING", logger="vismem.sources")
    with open_source(tmp_path) as source:
        frames = list(source)  # the run goes on past them
        assert source.skipped == 4
    assert [f.index for f in frames] == [0, 5]  # the frames after them keep their positions
    assert np.array_equal(frames[1].image, _solid(6))
    logged = caplog.text
    for name in ("a2.png", "a3.jpg", "a4.jpg", "a5.tif"):
        assert f"skipping image {tmp_path / name}" in logged
    assert f"folder {tmp_path}: 4 of 6 images skipped" in logged
    with open_source(tmp_path, frame_range=(1, 5)) as source:  # nothing decodable in the range
        assert list(source) == [] and source.skipped == 4


def _png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR chunk (with its CRC) claiming width x height, then a tiny IDAT."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))


def test_an_image_above_the_pixel_limit_is_refused_from_its_header(
    tmp_path: Path, monkeypatch, caplog
) -> None:
    cv2.imwrite(str(tmp_path / "b1.png"), _solid(1))
    (tmp_path / "b2.png").write_bytes(_png_header(20000, 20000))  # 400 megapixels: 1.2 GB decoded
    cv2.imwrite(str(tmp_path / "b3.png"), _solid(3))
    decoded: list[str] = []
    imread = cv2.imread
    monkeypatch.setattr(
        cv2, "imread", lambda path, *flags: decoded.append(Path(path).name) or imread(path, *flags)
    )
    caplog.set_level("WARNING", logger="vismem.sources")
    with open_source(tmp_path) as source:
        assert [f.index for f in source] == [0, 2] and source.skipped == 1
    assert decoded == ["b1.png", "b3.png"]  # never handed to the decoder
    assert "20000x20000, above the 100-megapixel limit" in caplog.text
    assert MAX_IMAGE_PIXELS == 100_000_000


def test_a_video_above_the_pixel_limit_is_refused_at_open(bikes: Path, monkeypatch) -> None:
    monkeypatch.setattr(sources, "MAX_IMAGE_PIXELS", 640 * 272 - 1)  # bikes.mp4 is 640x272
    with pytest.raises(SourceError) as excinfo:
        open_source(bikes)
    _one_line_error(excinfo, str(bikes), "is 640x272, above the 0.174079-megapixel limit")


def test_image_size_reads_every_format_from_its_header(tmp_path: Path) -> None:
    image = np.random.default_rng(0).integers(0, 255, (23, 37, 3), dtype=np.uint8)
    written = {
        "p.png": [],
        "j.jpg": [],
        "progressive.jpg": [cv2.IMWRITE_JPEG_PROGRESSIVE, 1],
        "b.bmp": [],
        "t.tif": [],
        "lossy.webp": [cv2.IMWRITE_WEBP_QUALITY, 80],
        "lossless.webp": [cv2.IMWRITE_WEBP_QUALITY, 101],
    }
    for name, params in written.items():
        assert cv2.imwrite(str(tmp_path / name), image, params), name
        assert image_size(tmp_path / name) == (37, 23), name
    # a JPEG with an APP segment (EXIF-like) before its frame header
    jpeg = (tmp_path / "j.jpg").read_bytes()
    app = b"\xff\xe1" + struct.pack(">H", 2 + 1000) + b"Exif\0\0" + bytes(994)
    (tmp_path / "app.jpg").write_bytes(jpeg[:2] + app + jpeg[2:])
    assert image_size(tmp_path / "app.jpg") == (37, 23)
    # a big-endian TIFF and a BigTIFF, by hand: just the header and the first directory
    big_endian = b"MM\x00*" + struct.pack(">IH", 8, 2)
    big_endian += struct.pack(">HHIHH", 256, 3, 1, 640, 0) + struct.pack(">HHII", 257, 4, 1, 480)
    (tmp_path / "m.tif").write_bytes(big_endian + b"\0" * 8)
    assert image_size(tmp_path / "m.tif") == (640, 480)
    bigtiff = b"II+\x00" + struct.pack("<HHQQ", 8, 0, 16, 2)
    bigtiff += struct.pack("<HHQQ", 256, 16, 1, 70000) + struct.pack("<HHQQ", 257, 3, 1, 9)
    (tmp_path / "big.tif").write_bytes(bigtiff)
    assert image_size(tmp_path / "big.tif") == (70000, 9)
    (tmp_path / "png_header.png").write_bytes(_png_header(20000, 20000))
    assert image_size(tmp_path / "png_header.png") == (20000, 20000)
    for name, data in {
        "empty.jpg": b"",
        "text.jpg": b"just text, no JPEG",
        "cut.jpg": jpeg[:40],
        "cut.png": b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR\0\0",
        "cut.tif": b"II*\x00" + struct.pack("<I", 4096),
    }.items():
        (tmp_path / name).write_bytes(data)
        assert image_size(tmp_path / name) is None, name


def test_empty_folder(tmp_path: Path) -> None:
    with pytest.raises(SourceError) as excinfo:
        open_source(tmp_path)
    _one_line_error(excinfo, str(tmp_path), "no images")
    (tmp_path / "readme.txt").write_text("still no images")
    with pytest.raises(SourceError):
        open_source(tmp_path)


# ------------------------------------------------------------------------ camera, GStreamer


def test_missing_camera_index_is_one_line_error() -> None:
    start = time.monotonic()
    with pytest.raises(SourceError) as excinfo:
        open_source(97, open_timeout=5.0)
    assert time.monotonic() - start < 8.0
    _one_line_error(excinfo, "camera index 97")
    with pytest.raises(SourceError):
        open_source("97", frame_range=(0, 10))


def _opencv_has_gstreamer() -> bool:
    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("GStreamer:"):
            return "YES" in line
    return False


@pytest.mark.skipif(_opencv_has_gstreamer(), reason="this OpenCV build has GStreamer")
def test_gstreamer_unavailable_is_clear() -> None:
    pipeline = "videotestsrc num-buffers=10 ! videoconvert ! appsink"
    for spec in (pipeline, "gst:" + pipeline):
        with pytest.raises(SourceError) as excinfo:
            open_source(spec)
        _one_line_error(excinfo, "GStreamer is not available in this OpenCV build", pipeline)


@pytest.mark.skipif(not _opencv_has_gstreamer(), reason="this OpenCV build has no GStreamer")
def test_gstreamer_test_pipeline() -> None:
    pipeline = (
        "videotestsrc is-live=true ! video/x-raw,width=64,height=48 ! videoconvert ! "
        "appsink drop=true max-buffers=1"
    )
    with open_source(pipeline, open_timeout=10.0) as source:
        frame = source.read(timeout=10.0)
        assert frame is not None and frame.image.shape == (48, 64, 3)


# ------------------------------------------------------------------------------- live stream


@pytest.fixture
def tcp_stream(bikes: Path):
    port = free_port()
    streamer = Streamer(bikes, f"tcp://127.0.0.1:{port}?listen=1")
    streamer.url = f"tcp://127.0.0.1:{port}"
    streamer.start()
    try:
        yield streamer
    finally:
        streamer.stop()


def _open_live(url: str, **options) -> LiveSource:
    # wait_for_stream: ffmpeg may not be listening yet; the first open is retried like a drop-out.
    options = {
        "backoff_initial": 0.1,
        "backoff_max": 0.4,
        "wait_for_stream": True,
        "io_timeout": 3.0,
        **options,
    }
    source = open_source(url, **options)
    assert isinstance(source, LiveSource) and source.live and source.kind == "stream"
    return source


def _wait_until(condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


@needs_ffmpeg
def test_live_stream_newest_frame_policy(tcp_stream: Streamer) -> None:
    source = _open_live(tcp_stream.url)
    try:
        first = source.read(timeout=15.0)
        assert (
            isinstance(first, Frame) and first.image.shape == (272, 640, 3) and first.image.dtype == np.uint8
        )
        assert source.fps == pytest.approx(25.0)
        indices = [first.index]
        for _ in range(5):
            frame = source.read(timeout=5.0)
            assert frame is not None
            indices.append(frame.index)
        assert all(b > a for a, b in zip(indices, indices[1:]))  # never the same frame twice
        started = time.monotonic()
        source.read(timeout=0.0)  # a zero timeout never blocks
        assert time.monotonic() - started < 0.1
        # A slow consumer: the grabber keeps reading and keeps only the newest frame.
        dropped_before = source.dropped
        time.sleep(1.0)  # ~25 frames at 25 fps
        frame = source.read(timeout=5.0)
        assert frame is not None
        assert frame.index - indices[-1] >= 10, (indices[-1], frame.index)
        assert source.dropped - dropped_before >= 9
        assert time.time() - frame.timestamp < 0.5  # it is fresh, not a backlog
        assert frame.t == frame.timestamp  # live: wall-clock time
        # Iteration runs until close(), which stops the grabber promptly.
        seen: list[int] = []
        consumer = threading.Thread(target=lambda: seen.extend(f.index for f in source), daemon=True)
        consumer.start()
        assert _wait_until(lambda: len(seen) >= 3, 5.0)
        started = time.monotonic()
        source.close()
        consumer.join(3.0)
        assert not consumer.is_alive() and not source.running
        assert time.monotonic() - started < 2.5
        assert all(b > a for a, b in zip(seen, seen[1:]))
        assert source.read(timeout=1.0) is None
    finally:
        source.close()


@needs_ffmpeg
def test_live_stream_drops_out_and_comes_back(tcp_stream: Streamer, caplog) -> None:
    caplog.set_level("WARNING", logger="vismem.sources")
    source = _open_live(tcp_stream.url)
    try:
        frame = source.read(timeout=15.0)
        assert frame is not None
        assert _wait_until(lambda: source.read(timeout=0.5) is not None, 5.0)
        tcp_stream.stop()  # the stream drops out
        reconnects_before = source.reconnects
        # The consumer keeps a heartbeat with short timeouts while the grabber reconnects.
        last = frame.index
        deadline = time.monotonic() + 10.0
        while source.reconnects < reconnects_before + 3 and time.monotonic() < deadline:
            late = source.read(timeout=0.2)  # frames still in flight before the drop
            if late is not None:
                last = late.index
        assert source.reconnects >= reconnects_before + 3
        assert source.read(timeout=0.3) is None and source.running
        # the operator is told, once
        assert caplog.text.count(f"stream {tcp_stream.url} dropped out: reconnecting") == 1
        assert "is back" not in caplog.text
        tcp_stream.start()  # the stream comes back on the same address
        back = source.read(timeout=20.0)
        assert back is not None and back.index > last
        assert back.image.shape == (272, 640, 3)
        assert source.read(timeout=5.0) is not None
        assert re.search(rf"stream {re.escape(tcp_stream.url)} is back after \d+\.\d s", caplog.text)
    finally:
        started = time.monotonic()
        source.close()
        assert not source.running and time.monotonic() - started < 2.5


@needs_ffmpeg
def test_live_stream_gives_up(tcp_stream: Streamer) -> None:
    source = _open_live(tcp_stream.url, give_up_after=1.0)
    try:
        assert source.read(timeout=15.0) is not None
        tcp_stream.stop()
        with pytest.raises(SourceError) as excinfo:
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                source.read(timeout=0.5)
        _one_line_error(excinfo, tcp_stream.url, "gave up")
        assert _wait_until(lambda: not source.running, 2.0)
    finally:
        source.close()


def test_stream_not_running_is_one_line_error() -> None:
    url = f"tcp://127.0.0.1:{free_port()}"
    start = time.monotonic()
    with pytest.raises(SourceError) as excinfo:
        open_source(url, io_timeout=2.0, open_timeout=5.0)
    assert time.monotonic() - start < 6.0
    _one_line_error(excinfo, url)


def test_wait_for_source_retries_then_one_line_error(caplog) -> None:
    url = f"tcp://127.0.0.1:{free_port()}"  # nothing listening: every open is refused
    caplog.set_level("WARNING", logger="vismem.sources")
    start = time.monotonic()
    with pytest.raises(SourceError) as excinfo:
        open_source(url, wait_for_source=1.5, io_timeout=1.0, backoff_initial=0.1, backoff_max=0.4)
    waited = time.monotonic() - start
    assert 1.5 <= waited < 6.0
    _one_line_error(excinfo, url, "could not be opened within 1.5 s")
    assert f"stream {url} could not be opened; retrying for up to 1.5 s" in caplog.text
    with pytest.raises(SourceError) as excinfo:
        open_source(97, wait_for_source=0.5, backoff_initial=0.1)
    _one_line_error(excinfo, "camera index 97 could not be opened within 0.5 s")


@needs_ffmpeg
def test_wait_for_source_opens_a_stream_that_comes_up_late(bikes: Path) -> None:
    port = free_port()
    streamer = Streamer(bikes, f"tcp://127.0.0.1:{port}?listen=1")
    late = threading.Timer(2.0, streamer.start)  # the camera boots after vismem starts
    late.start()
    source = None
    try:
        start = time.monotonic()
        source = open_source(
            f"tcp://127.0.0.1:{port}",
            wait_for_source=30.0,
            io_timeout=3.0,
            backoff_initial=0.2,
            backoff_max=0.5,
        )
        assert time.monotonic() - start >= 1.9 and source.reconnects >= 1
        assert source.read(timeout=10.0) is not None
    finally:
        late.cancel()
        late.join()
        if source is not None:
            source.close()
        streamer.stop()


@needs_ffmpeg
def test_udp_stream_silent_dropout_and_return(bikes: Path) -> None:
    # Over UDP a dead sender is silence: only the read/open timeouts notice it.
    port = free_port(socket.SOCK_DGRAM)
    streamer = Streamer(bikes, f"udp://127.0.0.1:{port}?pkt_size=1316")
    streamer.start()
    source = None
    try:
        source = _open_live(f"udp://127.0.0.1:{port}", io_timeout=2.0)
        last = source.read(timeout=15.0)
        assert last is not None
        streamer.stop()
        before = source.reconnects
        deadline = time.monotonic() + 10.0
        while source.reconnects < before + 1 and time.monotonic() < deadline:
            late = source.read(timeout=0.2)  # frames still in flight before the sender died
            last = late or last
        assert source.reconnects >= before + 1 and source.running
        streamer.start()
        back = source.read(timeout=20.0)
        assert back is not None and back.index > last.index
    finally:
        if source is not None:
            source.close()
        streamer.stop()
