"""Hard test sequences from offline imagery, labelled by construction (docs/design.md section 7).

The offline clips (bikes.mp4, tree.avi) only have hard cuts and a hand filling the frame:
naive frame difference finds those as well as the memory. Real missions are harder. Each
sequence here is built from a fixed seed from images that ship offline (opencv-doc's aerial
photos aero1/aero3 when found, else scikit-image's textures and photos), 320x240 at 10 fps,
with its labels by the rule *interesting = a thing or a kind of ground the memory has not
seen*: the label is the frame a thing first appears or the ground changes kind. Camera
motion over known ground, exposure jumps, shake, light and shadows are recorded in the json
as unlabelled distractors. Each also has a preflight clip of the same kind of ground without
any of the labelled things (what an operator films before the mission, for ``vismem learn``).

``SEQUENCES`` (registry.py) is the one table of them, with each one's difficulty and role:
tune on aerial_survey, slow_pan and lighting_change; report on the held-out yaw_orbit,
altitude_change and hover_moving. One module per sequence documents how it is made::

    python -m vismem.tools.sequences --out runs/sequences          # all of them
    vismem learn --bundle BUNDLE --source runs/sequences/NAME.preflight.mp4 --state NAME.npz
    vismem eval --bundle BUNDLE --source runs/sequences/NAME.mp4 \\
        --labels runs/sequences/NAME.labels.txt --state NAME.npz

The frame numbers are fixed in each module's ``SCHEDULE``; ``--frames`` shortens a sequence,
keeping the events that fit.
"""

from vismem.tools.sequences.builders.aerial_survey import SCHEDULE, camera_path
from vismem.tools.sequences.common import Event, Footage, Sequence, SequenceFiles, WrittenSequence, ground_map
from vismem.tools.sequences.registry import (
    SEQUENCES,
    SequenceSpec,
    aerial_survey,
    altitude_change,
    build_sequence,
    hover_moving,
    lighting_change,
    slow_pan,
    write_sequence,
    yaw_orbit,
)

__all__ = [
    "SCHEDULE",
    "SEQUENCES",
    "Event",
    "Footage",
    "Sequence",
    "SequenceFiles",
    "SequenceSpec",
    "aerial_survey",
    "altitude_change",
    "build_sequence",
    "camera_path",
    "ground_map",
    "hover_moving",
    "lighting_change",
    "slow_pan",
    "write_sequence",
    "WrittenSequence",
    "yaw_orbit",
]
