"""The one table of constructed sequences: name -> builder, difficulty, role (docs/design.md section 7).

Roles split tuning from reporting: thresholds, flags and defaults are chosen on the "tune"
sequences only (aerial_survey, slow_pan, lighting_change); the "held-out" ones (yaw_orbit,
altitude_change, hover_moving) are for reporting, never for choosing settings.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from vismem.core.errors import VismemError
from vismem.tools.sequences.builders import aerial_survey as aerial_survey_flight
from vismem.tools.sequences.builders import altitude_change as altitude_change_flight
from vismem.tools.sequences.builders import hover_moving as hover_moving_flight
from vismem.tools.sequences.builders import lighting_change as lighting_change_flight
from vismem.tools.sequences.builders import slow_pan as slow_pan_flight
from vismem.tools.sequences.builders import yaw_orbit as yaw_orbit_flight
from vismem.tools.sequences.common import Builder, Sequence, WrittenSequence, labels_of, write_files

ROLES = ("tune", "held-out")


@dataclass(frozen=True)
class SequenceSpec:
    builder: Builder
    difficulty: str
    role: str
    full_frames: int


SEQUENCES: dict[str, SequenceSpec] = {
    "aerial_survey": SequenceSpec(
        aerial_survey_flight.build,
        "a pan over new ground with small objects appearing, a revisit, a cut, exposure jumps, shake",
        "tune",
        aerial_survey_flight.FRAMES,
    ),
    "slow_pan": SequenceSpec(
        slow_pan_flight.build,
        "a slow pan where more of the same ground keeps coming, then a different kind of ground; "
        "small objects",
        "tune",
        slow_pan_flight.FRAMES,
    ),
    "lighting_change": SequenceSpec(
        lighting_change_flight.build,
        "a hover while the light drifts (x0.55 and back, warmer) and cloud shadows cross; objects appear",
        "tune",
        lighting_change_flight.FRAMES,
    ),
    "yaw_orbit": SequenceSpec(
        yaw_orbit_flight.build,
        "a full 360 deg yaw and heading sway over known ground; objects appear while it turns",
        "held-out",
        yaw_orbit_flight.FRAMES,
    ),
    "altitude_change": SequenceSpec(
        altitude_change_flight.build,
        "a descent to half and a climb to 1.8x the altitude over known ground; objects appear",
        "held-out",
        altitude_change_flight.FRAMES,
    ),
    "hover_moving": SequenceSpec(
        hover_moving_flight.build,
        "a hover while a car drives, stops, leaves and returns (only its first sighting is new); "
        "a truck later",
        "held-out",
        hover_moving_flight.FRAMES,
    ),
}
assert all(spec.role in ROLES for spec in SEQUENCES.values())


def spec_of(name: str) -> SequenceSpec:
    if name not in SEQUENCES:
        raise VismemError(f"unknown sequence {name!r}; known: {', '.join(SEQUENCES)}")
    return SEQUENCES[name]


def build_sequence(
    name: str,
    frames: int | None = None,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    things: bool = True,
    preflight_frames: int = 100,
) -> Sequence:
    """Build the sequence ``name`` (``frames`` shortens it; ``things=False``: without the labelled
    things, everything else the same)."""
    spec = spec_of(name)
    footage = spec.builder(frames, ground, images, seed, things, preflight_frames)
    return Sequence(
        name=name,
        role=spec.role,
        difficulty=spec.difficulty,
        seed=seed,
        frames=footage.frames,
        preflight=footage.preflight,
        label_frames=labels_of(footage.events),
        events=footage.events,
        ground=footage.ground,
        camera_centres_px=footage.camera_centres_px,
        heading_deg=footage.heading_deg,
        view_scale=footage.view_scale,
    )


def write_sequence(
    out_dir: str | os.PathLike,
    name: str = "aerial_survey",
    frames: int | None = None,
    ground: str = "auto",
    images: str | os.PathLike | None = None,
    seed: int = 0,
    preflight_frames: int = 100,
) -> WrittenSequence:
    """Build ``name`` and write NAME.mp4, NAME.labels.txt, NAME.preflight.mp4 and NAME.json into
    ``out_dir``; returns the sequence and the paths written."""
    sequence = build_sequence(name, frames, ground, images, seed, preflight_frames=preflight_frames)
    return WrittenSequence(sequence, write_files(sequence, out_dir))


def _named_builder(name: str):
    def build(
        frames: int | None = None,
        ground: str = "auto",
        images: str | os.PathLike | None = None,
        seed: int = 0,
        things: bool = True,
        preflight_frames: int = 100,
    ) -> Sequence:
        return build_sequence(name, frames, ground, images, seed, things, preflight_frames)

    build.__name__ = build.__qualname__ = name
    build.__doc__ = f"The {name} sequence ({SEQUENCES[name].role}): {SEQUENCES[name].difficulty}."
    return build


aerial_survey = _named_builder("aerial_survey")
slow_pan = _named_builder("slow_pan")
lighting_change = _named_builder("lighting_change")
yaw_orbit = _named_builder("yaw_orbit")
altitude_change = _named_builder("altitude_change")
hover_moving = _named_builder("hover_moving")
