"""The constructed test sequences (vismem.tools.sequences): labels by construction, the things
appear where and when the json says, the camera really turns, zooms and sees the light change."""

from __future__ import annotations

import json
import subprocess
import sys
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest

from vismem.core.errors import VismemError
from vismem.tools import labels as label_files
from vismem.tools import sequences
from vismem.tools.sequences.builders import hover_moving, lighting_change, slow_pan
from vismem.tools.sequences.common import VIEW, write_files

pytest.importorskip("skimage")

# name -> (frames the tests build, the labels those frames hold, distractors (frame, kind) in them)
SHORT = {
    "aerial_survey": (130, [80], {(120, "exposure")}),
    "slow_pan": (120, [100], {(40, "pan")}),
    "lighting_change": (140, [80], {(40, "illumination"), (100, "cloud")}),
    "yaw_orbit": (120, [70], {(40, "yaw"), (110, "shake")}),
    "altitude_change": (120, [100], {(40, "descent")}),
    "hover_moving": (160, [80], {(140, "vehicle-motion"), (150, "exposure")}),
}
PREFLIGHT = 12
JSON_KEYS = {
    "name", "role", "difficulty", "video", "labels", "preflight", "frames", "fps", "size", "ground",
    "seed", "label_frames", "events", "camera_centres_px", "heading_deg", "metres_per_pixel",
}  # fmt: skip


@cache
def built(name: str, things: bool = True) -> sequences.Sequence:
    return sequences.build_sequence(
        name, SHORT[name][0], ground="textures", things=things, preflight_frames=PREFLIGHT
    )


def _to_view(sequence: sequences.Sequence, frame: int, x: float, y: float) -> np.ndarray:
    """Where map point (x, y) lies in the view of ``frame`` (the nominal camera, without shake)."""
    from vismem.tools.sequences.common import view_to_map

    matrix = view_to_map(
        sequence.camera_centres_px[frame], sequence.heading_deg[frame], sequence.view_scale[frame]
    )
    return cv2.invertAffineTransform(matrix) @ np.array([x, y, 1.0])


def _motion(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The similarity transform taking frame a's pixels to frame b's, measured from ORB matches."""
    orb = cv2.ORB_create(1500)
    ka, da = orb.detectAndCompute(cv2.cvtColor(a, cv2.COLOR_BGR2GRAY), None)
    kb, db = orb.detectAndCompute(cv2.cvtColor(b, cv2.COLOR_BGR2GRAY), None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
    src = np.float32([ka[m.queryIdx].pt for m in matches])
    dst = np.float32([kb[m.trainIdx].pt for m in matches])
    matrix, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=2.0)
    assert matrix is not None and inliers.sum() > 40
    return matrix


def test_registry_splits_tuning_from_reporting() -> None:
    roles = {name: spec.role for name, spec in sequences.SEQUENCES.items()}
    assert roles == {
        "aerial_survey": "tune",
        "slow_pan": "tune",
        "lighting_change": "tune",
        "yaw_orbit": "held-out",
        "altitude_change": "held-out",
        "hover_moving": "held-out",
    }
    assert all(spec.difficulty for spec in sequences.SEQUENCES.values())
    assert sequences.yaw_orbit(60, ground="textures", preflight_frames=1).role == "held-out"
    with pytest.raises(VismemError, match="unknown sequence 'nope'"):
        sequences.build_sequence("nope")
    with pytest.raises(VismemError, match="60 to 360 frames, got 20"):
        sequences.build_sequence("yaw_orbit", 20)


@pytest.mark.parametrize("name", list(SHORT))
def test_same_seed_same_frames(name: str) -> None:
    first = built(name)
    # A shortened sequence is the start of the longer one (aerial_survey: one random stream for
    # the placements and the frames, so only the full length repeats).
    frames = SHORT[name][0] if name == "aerial_survey" else 60
    again = sequences.build_sequence(name, frames, ground="textures", preflight_frames=PREFLIGHT)
    assert len(again.frames) == frames and again.frames[0].shape == (240, 320, 3)
    assert all(np.array_equal(x, y) for x, y in zip(first.frames, again.frames))
    assert all(np.array_equal(x, y) for x, y in zip(first.preflight, again.preflight, strict=True))
    assert again.events == [e for e in first.events if e.frame < frames]


@pytest.mark.parametrize("name", list(SHORT))
def test_labels_are_where_constructed(name: str) -> None:
    frames, labels, distractors = SHORT[name]
    sequence = built(name)
    assert sequence.label_frames == labels
    assert sorted(e.frame for e in sequence.events if e.labelled) == labels
    unlabelled = {(e.frame, e.kind) for e in sequence.events if not e.labelled}
    assert distractors <= unlabelled
    assert [e.frame for e in sequence.events] == sorted(e.frame for e in sequence.events)
    assert len(sequence.camera_centres_px) == len(sequence.heading_deg) == len(sequence.view_scale) == frames


@pytest.mark.parametrize("name", list(SHORT))
def test_a_thing_appears_at_its_label_frame_and_only_there(name: str) -> None:
    sequence, bare = built(name), built(name, things=False)
    label = sequence.label_frames[0]
    thing = next(e for e in sequence.events if e.frame == label and e.labelled)
    assert all(np.array_equal(a, b) for a, b in zip(sequence.frames[:label], bare.frames[:label]))
    difference = np.abs(sequence.frames[label].astype(np.int16) - bare.frames[label]).max(axis=2)
    ys, xs = np.nonzero(difference > 30)
    scale = sequence.view_scale[label]
    size = (70 if "truck" in thing.detail else 44 if thing.kind == "vehicle" else 40) / scale
    assert ys.size > 0.2 * size**2
    assert xs.max() - xs.min() <= 1.45 * size + 6 and ys.max() - ys.min() <= 1.45 * size + 6
    u, v = _to_view(sequence, label, thing.x, thing.y)
    # A vehicle comes out at the edge of the view (half of it in sight); a still object lies inside.
    tolerance = size / 2 + 3 if thing.kind == "vehicle" else 6
    assert abs(xs.mean() - u) < tolerance and abs(ys.mean() - v) < tolerance


@pytest.mark.parametrize("name", list(SHORT))
def test_preflight_holds_none_of_the_labelled_things(name: str) -> None:
    sequence, bare = built(name), built(name, things=False)
    assert len(sequence.preflight) == PREFLIGHT
    assert all(np.array_equal(a, b) for a, b in zip(sequence.preflight, bare.preflight))
    # The same kind of ground as the sequence's start (mean colour within a few grey levels).
    start = np.mean([f.mean(axis=(0, 1)) for f in sequence.frames[:10]], axis=0)
    preflight = np.mean([f.mean(axis=(0, 1)) for f in sequence.preflight], axis=0)
    assert np.abs(start - preflight).max() < 20


@pytest.mark.parametrize("name", ["yaw_orbit", "hover_moving"])
def test_written_files_and_json(name: str, tmp_path: Path) -> None:
    sequence = built(name)
    files = write_files(sequence, tmp_path)
    assert files.json == tmp_path / f"{name}.json"
    on_disk = json.loads(files.json.read_text())
    assert JSON_KEYS <= set(on_disk)
    assert (on_disk["video"], on_disk["labels"], on_disk["preflight"]) == tuple(
        str(path) for path in (files.video, files.labels, files.preflight)
    )
    assert on_disk["role"] == sequence.role and on_disk["size"] == list(VIEW) and on_disk["fps"] == 10.0
    assert len(on_disk["camera_centres_px"]) == len(on_disk["heading_deg"]) == len(sequence.frames)
    assert on_disk["camera_centres_px"][50] == pytest.approx(
        sequence.camera_centres_px[50].tolist(), abs=0.01
    )
    assert set(on_disk["events"][0]) == {"frame", "kind", "labelled", "detail", "x", "y"}
    assert label_files.read_labels(on_disk["labels"]).tolist() == sequence.label_frames
    for video, count in ((on_disk["video"], len(sequence.frames)), (on_disk["preflight"], PREFLIGHT)):
        capture = cv2.VideoCapture(video)
        assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == count
        ok, image = capture.read()
        capture.release()
        assert ok and image.shape == (240, 320, 3)


def test_aerial_survey_keeps_its_frames_and_exposure_jump() -> None:
    sequence = built("aerial_survey")
    centre = sequences.camera_path(130)[80]
    assert sequence.camera_centres_px[80].tolist() == centre.tolist()
    # The exposure jump changes the whole frame.
    assert sequence.frames[120].mean() > 1.2 * sequence.frames[119].mean()


def test_yaw_orbit_turns_the_view() -> None:
    sequence = built("yaw_orbit")
    assert sequence.heading_deg[104] - sequence.heading_deg[100] == pytest.approx(6.0)
    matrix = _motion(sequence.frames[100], sequence.frames[104])
    # A heading turned clockwise turns the ground counter-clockwise in the view.
    assert np.degrees(np.arctan2(matrix[1, 0], matrix[0, 0])) == pytest.approx(-6.0, abs=0.7)
    assert np.hypot(matrix[0, 0], matrix[1, 0]) == pytest.approx(1.0, abs=0.02)


def test_altitude_change_zooms_in() -> None:
    sequence = built("altitude_change")
    s60, s95 = sequence.view_scale[60], sequence.view_scale[95]
    assert s95 < 0.85 * s60
    matrix = _motion(sequence.frames[60], sequence.frames[95])
    assert np.hypot(matrix[0, 0], matrix[1, 0]) == pytest.approx(s60 / s95, rel=0.03)
    assert abs(np.degrees(np.arctan2(matrix[1, 0], matrix[0, 0]))) < 0.7


def test_lighting_drifts_and_a_cloud_shadow_passes() -> None:
    sequence = built("lighting_change")
    light = lighting_change.illumination(140)
    green = [f[:, :, 1].astype(np.float64) for f in sequence.frames]
    assert green[95].mean() / green[30].mean() == pytest.approx(light[95, 1] / light[30, 1], rel=0.03)
    assert light[95, 1] < 0.9 and light[95, 0] < light[95, 2]  # darker and warmer
    shadow = lighting_change.cloud_shadow(130)[:, :, 0]
    assert lighting_change.cloud_shadow(99) is None
    core = shadow < 0.6
    measured = green[130][core].mean() / green[99][core].mean()
    assert measured == pytest.approx(light[130, 1] / light[99, 1] * shadow[core].mean(), rel=0.05)


def test_slow_pan_changes_kind_of_ground_where_labelled() -> None:
    world, _ = slow_pan.pan_map("textures")
    grass = slow_pan.texture_band("grass", slow_pan.BOUNDARY, slow_pan.HEIGHT)
    gravel = slow_pan.texture_band("gravel", slow_pan.WIDTH - slow_pan.BOUNDARY, slow_pan.HEIGHT)
    assert np.array_equal(world[:, : slow_pan.BOUNDARY - 16], grass[:, :-16])
    assert np.array_equal(world[:, slow_pan.BOUNDARY + 16 :], gravel[:, 16:])
    sequence = sequences.build_sequence("slow_pan", 340, ground="textures", preflight_frames=1)
    assert sequence.label_frames == [100, 170, 250, 334]
    change = next(e for e in sequence.events if e.kind == "ground")
    right_edge = sequence.camera_centres_px[:, 0] + VIEW[0] / 2 - change.x
    assert right_edge[333] < slow_pan.CELL_PX <= right_edge[334]
    # The pan keeps bringing new ground of the first kind: none of those frames is labelled.
    assert sequence.camera_centres_px[333, 0] - sequence.camera_centres_px[40, 0] > 800


def test_hover_moving_car_drives_and_only_new_kinds_are_labelled() -> None:
    sequence, bare = built("hover_moving"), built("hover_moving", things=False)

    def centroid(frame: int) -> np.ndarray:
        difference = np.abs(sequence.frames[frame].astype(np.int16) - bare.frames[frame]).max(axis=2)
        ys, xs = np.nonzero(difference > 30)
        return np.array([xs.mean(), ys.mean()])

    # It drives right at 220 px / 60 frames on the map (the view drifts a little meanwhile).
    drives = hover_moving.tracks()
    assert drives[0].at(110)[0] - drives[0].at(90)[0] == pytest.approx([20 * 220 / 60, 0.0])
    expected = _to_view(sequence, 110, *drives[0].at(110)[0]) - _to_view(sequence, 90, *drives[0].at(90)[0])
    assert centroid(110) - centroid(90) == pytest.approx(expected, abs=3)
    assert (
        np.abs(sequence.frames[145].astype(np.int16) - bare.frames[145]).max() > 100
    )  # stopped, still there
    labelled = [t for t in drives if t.labelled]
    assert [t.name for t in labelled] == ["car", "truck"]
    again = next(t for t in drives if not t.labelled)
    assert again.patch is labelled[0].patch and again.waypoints[0][0] > labelled[0].waypoints[-1][0]
    assert drives[0].at(160)[1] == pytest.approx(0.0) and drives[0].at(190)[1] == pytest.approx(90.0)


def test_command_line_writes_the_four_files(tmp_path: Path) -> None:
    from vismem.tools.sequences.cli import main

    args = ["--out", str(tmp_path), "--name", "altitude_change", "--frames", "60", "--ground", "textures"]
    assert main([*args, "--preflight-frames", "2"]) == 0
    names = sorted(path.name for path in tmp_path.iterdir())
    assert names == [
        "altitude_change.json",
        "altitude_change.labels.txt",
        "altitude_change.mp4",
        "altitude_change.preflight.mp4",
    ]
    assert json.loads((tmp_path / "altitude_change.json").read_text())["role"] == "held-out"
    result = subprocess.run(
        [sys.executable, "-m", "vismem.tools.sequences", "--help"], capture_output=True, text=True, check=True
    )
    assert "yaw_orbit        held-out" in result.stdout
