"""Run records: one writer, one reader, units in the names, a schema on every line."""

from __future__ import annotations

import json

import pytest

from vismem.core.errors import VismemError
from vismem.runtime.records import (
    SCHEMA_VERSION,
    AuditRecord,
    EventRecord,
    FrameRecord,
    MessageRecord,
    RecordLog,
    RunLayout,
    next_image_index,
    read_records,
    unused_path,
)
from vismem.runtime.vehicle import Geotag, VehicleState


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_every_kind_round_trips_through_the_writer_and_reader(tmp_path):
    geotag = Geotag(47.3977419, 8.5455938, 488.1, 12.5, 0.2, 1)
    written = [
        FrameRecord(0, 0.04, 0.31, 0.31, False, {"encoder": 2.5, "total": 3.1}, geotag),
        EventRecord(
            1, 0.08, 0.62, 0.55, "level 0.55 >= 0.40", 1.7e9, "frame_000001.jpg", 1.7e9 - 0.5, geotag
        ),
        AuditRecord("param", 1, 1.7e9, {"name": "INT_THRESHOLD", "value": 0.5, "previous": 0.4}),
        MessageRecord(
            1.7e9, [{"msg": "NAMED_VALUE_INT", "name": "INT_FRAME", "value": 1}], frame=1, image_index=0
        ),
    ]
    with RecordLog(tmp_path / "run.jsonl") as log:
        for record in written:
            log.write(record)
    lines = [json.loads(line) for line in (tmp_path / "run.jsonl").read_text().splitlines()]
    assert [line["kind"] for line in lines] == ["frame", "event", "audit", "mavlink"]
    assert all(line["schema"] == SCHEMA_VERSION for line in lines)
    assert lines[0]["geotag"]["lat_deg"] == 47.3977419 and lines[0]["t_s"] == 0.04
    read = read_records(tmp_path / "run.jsonl")
    assert read.records == written and read.skipped == 0
    assert read.frames == written[:1] and read.events == written[1:2]
    assert read.audits == written[2:3] and read.messages == written[3:]


def test_a_torn_line_and_a_bad_record_are_skipped_and_counted(tmp_path):
    path = tmp_path / "frames.jsonl"
    with RecordLog(path) as log:
        log.write(FrameRecord(0, 0.0, 0.1, 0.1, False))
    good = path.read_text()
    escape = {
        "schema": SCHEMA_VERSION,
        "kind": "event",
        "frame": 3,
        "t_s": 0.1,
        "score": 1.0,
        "level": 1.0,
        "reason": "x",
        "wall_time_s": 1.0,
        "image": "../../etc/passwd",
    }
    text = good + json.dumps(escape) + "\n" + json.dumps({"schema": 1, "kind": "frame", "frame": "7"}) + "\n"
    path.write_text(text + good.strip()[:20])
    read = read_records(path)
    assert read.records == [FrameRecord(0, 0.0, 0.1, 0.1, False)]
    assert read.skipped == 3  # the image outside the events folder, the string frame, the torn line


def test_a_restart_appends_after_a_torn_line_and_loses_no_record(tmp_path):
    path = tmp_path / "events.jsonl"
    first = [FrameRecord(0, 0.0, 0.1, 0.1, False), FrameRecord(1, 0.04, 0.2, 0.2, False)]
    with RecordLog(path, append=True) as log:
        for record in first:
            log.write(record)
    with open(path, "a") as crashed:
        crashed.write('{"schema":1,"kind":"frame","fra')  # power lost mid-line
    second = [FrameRecord(0, 10.0, 0.3, 0.3, True)]
    with RecordLog(path, append=True) as log:
        for record in second:
            log.write(record)
    read = read_records(path)
    assert read.records == first + second and read.skipped == 1  # the torn line, and only it


def test_image_numbering_continues_after_the_highest_index_logged(tmp_path):
    path = tmp_path / "events.jsonl"
    assert next_image_index(path) == 0  # no log yet
    with RecordLog(path) as log:
        log.write(AuditRecord("link", -1, 1.0, {"state": "up"}))
        log.write(MessageRecord(1.0, [], frame=3))  # a frame's messages without a capture
        assert next_image_index(path) == 0
        for frame, index in ((5, 0), (9, 2), (12, 1)):  # a re-sent capture comes later
            log.write(MessageRecord(2.0, [{"msg": "CAMERA_IMAGE_CAPTURED"}], frame=frame, image_index=index))
    with open(path, "a") as crashed:
        crashed.write('{"schema":1,"kind":"mavlink","image_index":7')  # a torn line does not count
    assert next_image_index(path) == 3


def test_a_video_that_cannot_be_appended_to_gets_the_next_free_name(tmp_path):
    video = tmp_path / "annotated.mp4"
    assert unused_path(video) == video
    video.write_bytes(b"run 1")
    assert unused_path(video) == tmp_path / "annotated.1.mp4"
    (tmp_path / "annotated.1.mp4").write_bytes(b"run 2")
    assert unused_path(video) == tmp_path / "annotated.2.mp4"


def test_newer_and_foreign_logs_are_refused_in_one_line(tmp_path):
    newer = tmp_path / "newer.jsonl"
    newer.write_text(json.dumps({"schema": SCHEMA_VERSION + 1, "kind": "frame"}) + "\n")
    with pytest.raises(
        VismemError, match=rf"newer.jsonl line 1: run-record schema {SCHEMA_VERSION + 1} is newer"
    ):
        read_records(newer)
    foreign = tmp_path / "foreign.jsonl"
    foreign.write_text(json.dumps({"frame": 1, "t": 0.0}) + "\n")
    with pytest.raises(VismemError, match=r"foreign.jsonl line 1: not a vismem run log"):
        read_records(foreign)
    with pytest.raises(VismemError, match=r"cannot read run log .*missing.jsonl"):
        read_records(tmp_path / "missing.jsonl")


def test_run_layout_names_every_output_once(tmp_path):
    layout = RunLayout(tmp_path)
    assert layout.frames_log == tmp_path / "frames.jsonl"
    assert layout.events_log == tmp_path / "events" / "events.jsonl"
    assert layout.report_file("html") == tmp_path / "report.html"


def test_vehicle_state_geotags_only_fresh_positions_in_degrees_and_metres():
    clock = Clock()
    vehicle = VehicleState(max_age_s=1.0, clock=clock)
    assert vehicle.geotag() is None and vehicle.fix() is None and vehicle.utc_us() == 0
    vehicle.system_id = 7
    vehicle.update_position(473977419, 85455938, 488100, 12500)
    vehicle.update_time(1_700_000_000_000_000)
    clock.now += 0.5
    assert vehicle.geotag() == Geotag(47.3977419, 8.5455938, 488.1, 12.5, 0.5, 7)
    assert vehicle.utc_us() == 1_700_000_000_500_000
    clock.now += 0.6
    assert vehicle.geotag() is None  # 1.1 s old
    fix, age = vehicle.fix()
    assert fix.lat_e7 == 473977419 and age == pytest.approx(1.1)
    vehicle.update_position(0, 0, 0, 0)  # MAVLink's "no fix": the last real one stays
    assert vehicle.fix()[0].lat_e7 == 473977419


def test_a_log_this_vismem_cannot_read_is_set_aside_not_appended_to(tmp_path):
    from vismem.runtime.records import set_aside_unreadable

    old = tmp_path / "events.jsonl"
    old.write_text(json.dumps({"frame": 3, "reason": "level 0.5", "image": "frame_000003.jpg"}) + "\n")
    aside = set_aside_unreadable(old)
    assert aside is not None and not old.exists() and aside.read_text().startswith('{"frame": 3')
    with RecordLog(old, append=True) as log:
        log.write(FrameRecord(0, 0.0, 0.1, 0.1, False))
    assert set_aside_unreadable(old) is None  # readable now: stays where it is
    assert read_records(old).frames == [FrameRecord(0, 0.0, 0.1, 0.1, False)]
