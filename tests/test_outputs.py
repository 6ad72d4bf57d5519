"""Run outputs: JSON Lines logs, density overlays, event JPEGs, annotated video, latency summary."""

from __future__ import annotations

import errno
import json
import math
import os

import cv2
import numpy as np
import pytest

from vismem.core.errors import VismemError
from vismem.runtime.outputs import (
    AnnotatedVideoWriter,
    JsonlLog,
    LatencyStats,
    OutputHealth,
    density_overlay,
    draw_level_bar,
    format_summary,
    save_event_jpeg,
    video_is_readable,
)

# ---------------------------------------------------------------------------------------------
# JSON Lines


def test_jsonl_round_trip_with_numpy_values(tmp_path) -> None:
    path = tmp_path / "logs" / "run.jsonl"  # parent folder is created
    records = [
        {
            "frame": np.int64(0),
            "t": np.float32(0.5),
            "score": np.float64(0.125),
            "level": 0.125,
            "event": False,
        },
        {
            "frame": 1,
            "t": 1.0,
            "score": np.float32(0.75),
            "event": np.bool_(True),
            "reason": "threshold",
            "latency_ms": {"encoder": np.float64(4.5), "read": 1.25},
            "shape": (np.int32(7), 7),
            "density_max": np.array(0.5),
            "vec": np.array([1, 2, 3], dtype=np.uint8),
            "bad": float("nan"),
            "path": tmp_path / "x.jpg",
        },
    ]
    with JsonlLog(path) as log:
        for record in records:
            log.write(record)
        assert log.lines == 2
    lines = path.read_text(encoding="utf-8").splitlines()
    assert len(lines) == 2
    first, second = (json.loads(line) for line in lines)
    assert first == {"frame": 0, "t": 0.5, "score": 0.125, "level": 0.125, "event": False}
    assert isinstance(first["frame"], int)
    assert second["score"] == float(np.float32(0.75))
    assert second["event"] is True
    assert second["latency_ms"] == {"encoder": 4.5, "read": 1.25}
    assert second["shape"] == [7, 7]
    assert second["density_max"] == 0.5
    assert second["vec"] == [1, 2, 3]
    assert second["bad"] is None  # NaN is not JSON: written as null
    assert second["path"] == str(tmp_path / "x.jpg")


def test_jsonl_flushes_every_line_and_append_mode(tmp_path) -> None:
    path = tmp_path / "run.jsonl"
    log = JsonlLog(path)
    log.write({"frame": 0})
    # readable before close: a crash now loses nothing already written
    assert path.read_text() == '{"frame":0}\n'
    log.close()
    assert log.closed
    with JsonlLog(path, append=True) as log:
        log.write({"frame": 1})
    assert [json.loads(x)["frame"] for x in path.read_text().splitlines()] == [0, 1]
    with JsonlLog(path) as log:  # write mode starts afresh
        log.write({"frame": 2})
    assert path.read_text() == '{"frame":2}\n'


def test_jsonl_unencodable_record_leaves_no_partial_line(tmp_path) -> None:
    path = tmp_path / "run.jsonl"
    with JsonlLog(path) as log:
        log.write({"frame": 0})
        with pytest.raises(TypeError, match="cannot write a object"):
            log.write({"frame": 1, "thing": object()})
        log.write({"frame": 2})
    assert [json.loads(x)["frame"] for x in path.read_text().splitlines()] == [0, 2]


def test_jsonl_unwritable_path_is_one_line_error(tmp_path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(VismemError) as info:
        JsonlLog(blocker / "run.jsonl")
    assert str(blocker / "run.jsonl") in str(info.value) and "\n" not in str(info.value)


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class FullDisk:
    """``os.write`` for one file that fails with ENOSPC while ``full`` (after ``room`` more bytes)."""

    def __init__(self, monkeypatch, path) -> None:
        self.path, self.full, self.room = path, False, 0
        self._write = os.write
        monkeypatch.setattr(os, "write", self)

    def __call__(self, descriptor: int, data) -> int:
        if not self.full or os.fstat(descriptor).st_ino != self.path.stat().st_ino:
            return self._write(descriptor, data)
        if self.room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        written = self._write(descriptor, bytes(data[: self.room]))  # a short write, then nothing
        self.room -= written
        return written


def _frames_in(path) -> list[int]:
    return [json.loads(line)["frame"] for line in path.read_text().splitlines()]


def test_jsonl_full_disk_keeps_the_lines_and_writes_them_in_order_once_there_is_room(
    tmp_path, monkeypatch
) -> None:
    path, clock = tmp_path / "run.jsonl", Clock()
    log = JsonlLog(path, max_unwritten=3, what="frame log", clock=clock)
    disk = FullDisk(monkeypatch, path)
    assert log.write({"frame": 0})
    disk.full, disk.room = True, 5  # the next line gets 5 bytes in, then the disk is full
    assert not log.write({"frame": 1})  # never raises: the line waits
    assert path.read_text() == '{"frame":0}\n'  # the 5 bytes were cut back off: no torn line
    assert log.unwritten == 1 and log.health.failures == 1
    assert not log.write({"frame": 2}) and log.health.failures == 1  # backing off: not even tried
    clock.now += 1.0
    assert not log.write({"frame": 3}) and log.health.failures == 2  # tried again, still full
    clock.now += 1.0  # the wait doubled to 2 s: not due yet
    assert not log.write({"frame": 4}) and log.health.failures == 2
    assert log.unwritten == 3 and log.health.lost == 1  # the buffer holds 3: frame 1 is given up
    disk.full = False
    clock.now += 1.0
    assert log.write({"frame": 5})  # due again: everything waiting goes out, in order
    assert _frames_in(path) == [0, 3, 4, 5]
    assert (log.lines, log.health.lost, log.unwritten) == (4, 2, 0)
    assert log.health.problem() == "frame log lost 2 lines"
    assert "2 failed writes, 2 lines lost" in log.health.report()
    log.close()


def test_jsonl_close_makes_a_last_try_and_counts_what_is_left(tmp_path, monkeypatch) -> None:
    path, clock = tmp_path / "run.jsonl", Clock()
    log = JsonlLog(path, clock=clock)
    disk = FullDisk(monkeypatch, path)
    disk.full = True
    for frame in range(3):
        log.write({"frame": frame})
    disk.full = False
    log.close()  # the backoff has not passed, but closing tries anyway
    assert _frames_in(path) == [0, 1, 2] and log.health.lost == 0
    assert log.health.problem() is None and "all lines written on a later try" in log.health.report()
    still_full = JsonlLog(tmp_path / "full.jsonl", clock=clock)
    FullDisk(monkeypatch, tmp_path / "full.jsonl").full = True
    still_full.write({"frame": 0})
    still_full.close()
    assert still_full.health.lost == 1 and still_full.health.problem() == "log never written"


def test_jsonl_append_after_a_torn_line_starts_on_a_fresh_line(tmp_path) -> None:
    path = tmp_path / "run.jsonl"
    path.write_text('{"frame":0}\n{"frame":1,"t":0.0')  # a crash mid-line
    with JsonlLog(path, append=True) as log:
        log.write({"frame": 2})
        log.write({"frame": 3})
    assert path.read_text().splitlines() == [
        '{"frame":0}',
        '{"frame":1,"t":0.0',
        '{"frame":2}',
        '{"frame":3}',
    ]
    with JsonlLog(path, append=True) as log:  # ends on a newline: nothing added
        log.write({"frame": 4})
    assert path.read_text().endswith('{"frame":3}\n{"frame":4}\n')


def test_output_health_backs_off_doubling_and_resets_on_success(tmp_path) -> None:
    clock = Clock()
    health = OutputHealth("event images", tmp_path, "images", retry_first_s=1.0, retry_max_s=4.0, clock=clock)
    waits = []
    for _ in range(4):
        health.failed("cannot write event frame x.jpg: No space left on device", lost=1)
        start = clock.now
        while not health.due():
            clock.now += 0.5
        waits.append(clock.now - start)
    assert waits == [1.0, 2.0, 4.0, 4.0]  # doubling, capped
    health.succeeded()
    assert health.due() and (health.written, health.lost, health.failures) == (1, 4, 4)
    health.failed("again")
    clock.now += 1.0
    assert health.due()  # the wait started over from 1 s
    assert health.problem() == "event images lost 4 images" and health.saved
    never = OutputHealth("video", tmp_path / "none.mp4", "frames")
    assert not never.saved and never.problem() is None
    never.failed("cannot open video", lost=3)
    assert not never.saved and never.problem() == "video never written"


# ---------------------------------------------------------------------------------------------
# density overlay and level bar


def test_density_overlay_hot_cell_is_red_at_its_location() -> None:
    image = np.full((64, 96, 3), 128, np.uint8)
    density = np.zeros((4, 6), np.float32)
    density[1, 4] = 1.5  # row 1 -> y 16..31, column 4 -> x 64..79
    out = density_overlay(image, density)
    assert out.shape == (64, 96, 3) and out.dtype == np.uint8
    b, g, r = (int(v) for v in out[24, 72])
    assert r > b + 40 and r > g + 40  # red-ish at the hot cell
    b, g, r = (int(v) for v in out[56, 8])
    assert b > r + 40  # blue-ish far from it
    assert not np.shares_memory(out, image) and (image == 128).all()  # the frame is not modified


def test_density_overlay_fixed_scale_and_constant_map() -> None:
    image = np.full((32, 32, 3), 100, np.uint8)
    flat = density_overlay(image, np.full((8, 8), 0.7, np.float32))
    blue = density_overlay(image, np.zeros((8, 8), np.float32), vmax=2.0)
    np.testing.assert_array_equal(flat, blue)  # normalised constant map = bottom of the scale
    # JET(0) is BGR (128, 0, 0): 0.55 * 100 + 0.45 * 128 = 112.6, 0.55 * 100 = 55
    np.testing.assert_allclose(flat[0, 0], [113, 55, 55], atol=1)
    half = density_overlay(image, np.full((8, 8), 1.0, np.float32), vmax=2.0)
    assert not np.array_equal(half, blue)
    with pytest.raises(ValueError, match="density map must be"):
        density_overlay(image, np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="must be uint8"):
        density_overlay(image.astype(np.float32), np.zeros((2, 2)))


def test_images_are_bgr_uint8_by_contract() -> None:
    grey = np.zeros((8, 8), np.uint8)  # the sources convert grey, BGRA and 16-bit frames: nothing here does
    with pytest.raises(ValueError, match=r"\(H, W, 3\) BGR"):
        density_overlay(grey, np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\) BGR"):
        draw_level_bar(np.zeros((8, 8, 4), np.uint8), 0.5)


def test_level_bar_colours_height_and_threshold_tick() -> None:
    image = np.zeros((100, 200, 3), np.uint8)
    out = draw_level_bar(image, 0.5, threshold=0.8, event=True)
    assert out.shape == image.shape and (image == 0).all()  # a copy
    column = out[:, -1]
    np.testing.assert_array_equal(column[99], [0, 0, 255])  # bottom: red (event)
    np.testing.assert_array_equal(column[51], [0, 0, 255])  # half way up: still filled
    np.testing.assert_array_equal(column[30], [40, 40, 40])  # above the level: the dark track
    tick_row = int(round(0.2 * 99))
    np.testing.assert_array_equal(column[tick_row], [255, 255, 255])  # threshold tick
    red_rows = np.where((column == [0, 0, 255]).all(axis=1))[0]
    assert red_rows.min() == 50 and red_rows.max() == 99  # height = level * H
    # not an event: green below the threshold, yellow at or above it
    green = draw_level_bar(image, 0.3, threshold=0.8, event=False)
    np.testing.assert_array_equal(green[99, -1], [0, 200, 0])
    yellow = draw_level_bar(image, 0.9, threshold=0.8, event=False)
    np.testing.assert_array_equal(yellow[99, -1], [0, 215, 255])
    # levels outside [0, 1] are clipped; the text is drawn left of the bar
    full = draw_level_bar(image, 3.0, threshold=None, event=False)
    assert (full[:, -1] == [0, 200, 0]).all()
    assert full[:, :-6].any()  # the level text, left of the 6 px bar
    empty = draw_level_bar(image, -1.0, threshold=None, event=False)
    assert (empty[:, -1] == [40, 40, 40]).all()


# ---------------------------------------------------------------------------------------------
# event JPEG


def test_save_event_jpeg_is_readable_with_the_right_size(tmp_path) -> None:
    yy, xx = np.mgrid[0:72, 0:120]
    image = np.stack([xx * 2, yy * 3, (xx + yy)], axis=-1).astype(np.uint8)  # smooth: JPEG keeps it
    density = np.zeros((3, 5), np.float32)
    density[0, 0] = 1.0
    path = save_event_jpeg(tmp_path / "events" / "frame_000042.jpg", image, density, quality=95)
    assert path == tmp_path / "events" / "frame_000042.jpg"
    back = cv2.imread(str(path))
    assert back is not None and back.shape == (72, 240, 3)  # the frame, then the frame under its map
    assert not list((tmp_path / "events").glob(".*"))  # no temporary left behind
    plain = save_event_jpeg(tmp_path / "plain.jpeg", image, None)
    assert cv2.imread(str(plain)).shape == (72, 120, 3)


def test_event_jpeg_shows_the_frame_left_and_its_density_map_right(tmp_path) -> None:
    # a textured frame with a small bright "object": the left half must keep it as it was
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:96, 0:128]
    image = np.stack([xx * 1.5, yy * 2.0, 80 + 40 * np.sin(xx / 9.0)], axis=-1)
    image = np.clip(image + rng.normal(0, 3, image.shape), 0, 255).astype(np.uint8)
    image[28:44, 72:88] = (250, 250, 250)
    density = np.zeros((4, 4), np.float32)
    density[1, 2] = 1.5  # the cell over the object (rows 24-47, columns 64-95) is the novel one
    path = save_event_jpeg(tmp_path / "frame_000007.jpg", image, density, quality=95)
    back = cv2.imread(str(path)).astype(np.float32)
    assert back.shape == (96, 256, 3)
    left, right = back[:, :128], back[:, 128:]
    assert np.abs(left - image).mean() < 3.0  # the frame itself, within JPEG error
    assert np.abs(left - image).max() < 40
    overlay = density_overlay(image, density).astype(np.float32)
    assert np.abs(right - overlay).mean() < 3.0  # the right half is the map over the frame
    assert np.abs(right - image).mean() > 20  # and not the plain frame: the colours are there
    # what the right half adds to the frame is the colour map: red over the object, blue elsewhere
    heat = (right - 0.55 * image) / 0.45
    assert heat[36, 80, 2] > 100 > heat[36, 80, 0] and heat[8, 8, 0] > 100 > heat[8, 8, 2]


def test_save_event_jpeg_unwritable_path_is_one_line_vismem_error(tmp_path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    target = blocker / "events" / "frame.jpg"
    with pytest.raises(VismemError) as info:
        save_event_jpeg(target, np.zeros((8, 8, 3), np.uint8), np.zeros((2, 2)))
    message = str(info.value)
    assert str(target) in message and "\n" not in message
    with pytest.raises(VismemError, match=r"\.jpg or \.jpeg"):
        save_event_jpeg(tmp_path / "frame.png", np.zeros((8, 8, 3), np.uint8), None)
    with pytest.raises(ValueError, match="quality"):
        save_event_jpeg(tmp_path / "frame.jpg", np.zeros((8, 8, 3), np.uint8), None, quality=0)


# ---------------------------------------------------------------------------------------------
# annotated video


def test_annotated_video_has_every_frame_with_the_bar(tmp_path) -> None:
    path = tmp_path / "video" / "run.mp4"
    levels = [0.1, 0.4, 0.9, 0.95, 0.2, 0.6, 0.7]
    with AnnotatedVideoWriter(path, fps=10, frame_size=(96, 64)) as video:
        for i, level in enumerate(levels):
            frame = np.full((64, 96, 3), 20 * i, np.uint8)
            video.write(frame, level, threshold=0.5, event=level > 0.85)
        video.write_raw(np.zeros((32, 48, 3), np.uint8))  # another size: resized, not dropped
        assert video.frames_written == len(levels) + 1
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    assert len(frames) == len(levels) + 1
    assert frames[0].shape == (64, 96, 3)
    # frame 2 is an event: the bottom of the right edge is red after mp4v compression
    b, g, r = (int(v) for v in frames[2][60, 93])
    assert r > 150 and b < 100 and g < 100


def test_a_video_cut_short_is_found_unreadable(tmp_path) -> None:
    path = tmp_path / "run.mp4"
    with AnnotatedVideoWriter(path, fps=10, frame_size=(64, 48)) as video:
        for level in (0.1, 0.5, 0.9):
            video.write(np.full((48, 64, 3), 90, np.uint8), level)
    assert video_is_readable(path)
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # what a full disk leaves
    assert not video_is_readable(cut) and not video_is_readable(tmp_path / "absent.mp4")


def test_annotated_video_errors(tmp_path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(VismemError) as info:
        AnnotatedVideoWriter(blocker / "run.mp4", 10, (64, 48))
    assert str(blocker / "run.mp4") in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(ValueError, match="fps"):
        AnnotatedVideoWriter(tmp_path / "run.mp4", 0, (64, 48))
    with pytest.raises(ValueError, match="frame_size"):
        AnnotatedVideoWriter(tmp_path / "run.mp4", 10, (0, 48))


# ---------------------------------------------------------------------------------------------
# latency statistics and summary


def test_latency_percentiles_equal_numpy() -> None:
    stats = LatencyStats()
    encoder = [float(v) for v in range(1, 101)]  # 1..100 ms
    read = [2.0, 4.0, 4.0, 10.0]
    for ms in encoder:
        stats.add("encoder", ms)
    for ms in read:
        stats.add("read", ms)
    table = stats.percentiles()
    assert list(table) == ["encoder", "read"]
    assert table["encoder"] == {
        "p50": 50.5,
        "p90": pytest.approx(90.1),
        "p99": pytest.approx(99.01),
        "max": 100.0,
        "mean": 50.5,
    }
    for name, data in (("encoder", encoder), ("read", read)):
        row = table[name]
        p50, p90, p99 = np.percentile(data, [50, 90, 99])
        assert row["p50"] == pytest.approx(p50) and row["p90"] == pytest.approx(p90)
        assert row["p99"] == pytest.approx(p99)
        assert row["max"] == max(data) and row["mean"] == pytest.approx(np.mean(data))
    assert table["read"]["p50"] == 4.0 and table["read"]["mean"] == 5.0
    assert stats.counts() == {"encoder": 100, "read": 4}
    with pytest.raises(ValueError, match="finite"):
        stats.add("read", float("nan"))


def test_latency_ring_keeps_the_most_recent_samples_and_times_blocks() -> None:
    stats = LatencyStats(max_samples=3000)
    for ms in range(5000):
        stats.add("loop", float(ms))
    assert stats.counts() == {"loop": 5000}
    assert sorted(stats.values("loop")) == [float(v) for v in range(2000, 5000)]
    assert stats.percentiles()["loop"]["p50"] == pytest.approx(np.percentile(np.arange(2000, 5000), 50))
    with stats.time("block"):
        sum(range(1000))
    (elapsed,) = stats.values("block")
    assert 0 <= elapsed < 1000


def test_summary_mentions_fps_stages_drops_events_and_outputs() -> None:
    stats = LatencyStats()
    for ms in (4.0, 5.0, 6.0):
        stats.add("encoder", ms)
        stats.add("memory_read", ms / 2)
    text = format_summary(
        frames=250,
        elapsed_s=10.0,
        stats=stats,
        dropped=5,
        events=3,
        outputs={"log": "/tmp/run.jsonl", "events": "/tmp/events"},
    )
    assert "25.00 FPS" in text
    assert "encoder" in text and "memory_read" in text
    assert "p50" in text and "p99" in text
    assert "dropped   5 (2.0% of 255 captured)" in text
    assert "events    3" in text
    assert "/tmp/run.jsonl" in text and "/tmp/events" in text
    encoder_line = next(line for line in text.splitlines() if line.strip().startswith("encoder"))
    assert encoder_line.split()[1:] == ["5.00", "5.80", "5.98", "6.00", "5.00", "3"]
    empty = format_summary(0, 0.0, LatencyStats(), 0, 0, {})
    assert "FPS n/a" in empty and "no stages recorded" in empty and not math.isnan(len(empty))


def test_summary_lists_write_failures() -> None:
    failures = ["frame log: 2 failed writes, 85 lines lost (last: cannot write to log x: File too large)"]
    text = format_summary(10, 1.0, LatencyStats(), 0, 0, {"log": "/tmp/run.jsonl"}, failures)
    lines = text.splitlines()
    assert lines[-2:] == ["  write failures", f"    {failures[0]}"]
    assert "write failures" not in format_summary(10, 1.0, LatencyStats(), 0, 0, {})
