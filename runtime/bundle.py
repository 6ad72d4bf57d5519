"""The bundle: the directory ``vismem export`` writes and the drone loads (docs/design.md section 4).

``manifest.json`` says how to preprocess frames, the feature and memory shapes and settings,
the graphs with their input and output names, and the sha256 of every other file. Loading
checks all of it before anything runs (every field's type, range or enum, and every file's
hash), and the graphs' tensors are checked against ``tensor_specs`` when their sessions open
(``vismem.runtime.engine.check_graph``), so a bad value or a missing, truncated, tampered or
swapped file is reported as one line naming it instead of failing somewhere inside onnxruntime.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vismem.core.errors import BundleError, StateError
from vismem.core.memory_config import (
    RATE_RANGE,
    READ_VARIANTS,
    SCORE_MODES,
    WRITE_VARIANTS,
    MemoryConfig,
    max_score_border,
)
from vismem.runtime.state import MemoryState, load_state

log = logging.getLogger(__name__)

FORMAT = "vismem-bundle"
FORMAT_VERSION = 8
"""Version 8: the score section names the border of cells the local scores leave out
(``border``, ``SCORE_FIELDS_SINCE_8``); a bundle of versions 5-7 scores every cell.
Version 7: the input section names how a frame's exposure is normalised before the encoder
(``exposure``, ``exposure_target``; see ``EXPOSURE_MODES``); a version-5 or 6 bundle reads as
``CAMERA_EXPOSURE``.
Version 6: one more graph per DFT lowering, ``apply_write`` (``apply_write_matmul``), which puts a
write's changed cubes (and cells) into the full memory on the execution provider's device, so a
device-resident memory never comes to the host per frame.
Version 5: the memory graphs in two DFT lowerings (``DFT_LOWERINGS``): ``read``, ``write`` and
``step`` with the ONNX DFT operator in float64, and ``read_matmul``, ``write_matmul`` and
``step_matmul`` with the DFTs as constant-matrix products in float32 for execution providers
without DFT or float64; each graph entry names its ``lowering`` and ``dtype``, the portability
block the tolerances of each lowering, the golden records both.
Version 4: graphs every onnxruntime from 1.16 loads (IR 8, no one-sided inverse DFT); the write
carries the usage as its complement 1 - u (``usage_complement``), exact where u rounds to 1; golden
records for ``vismem check``. Version 3: the write graphs return only the cubes they change
(``written_cubes``, ``written_spectra``), which the runtime puts back in place; the read returns
``score_map``; the score mode (global, top-k density, nearest cell) is in the manifest. Version 2
made the reading and writing rates scalar graph inputs (live tuning). Older bundles must be
re-exported."""
MANIFEST = "manifest.json"
INITIAL_STATE = "memory.npz"

#: The nearest-cell score's extra inputs: the memory's projected cells and the projection.
CELL_INPUTS = ("memory_cells", "cell_projection")
CELL_PROJECTION = "cell_projection.npy"
#: 2**-24, the float32 spacing just below 1. The read-out leaves out the cubes whose reading
#: weight is at or below it; the write leaves out a cube where w ||x|| is at or below it times
#: ||M_i|| (the change would be below the cube's float32 resolution) and returns only the cubes
#: it rewrote.
NEGLIGIBLE_WEIGHT = 2.0**-24
GOLDEN = "golden.npz"  # golden inputs and outputs for ``vismem check`` (vismem.runtime.golden)
#: The graphs' IR version and opset, and the onnxruntime releases the compatibility matrix passed.
IR_VERSION = 8
OPSET = 18
ONNXRUNTIME_TESTED = ("1.16.3", "1.32.0")


#: The DFT lowerings of the memory graphs and the element type of their resident spectrum and norms.
DFT_LOWERINGS = {"op": "float64", "matmul": "float32"}
#: The memory graphs, each exported in every lowering.
MEMORY_GRAPHS = ("read", "write", "step")
#: The graph (format 6) that scatters a write's changed cubes into the whole memory, in every lowering:
#: what a device-resident memory runs after each write instead of ``ResidentMemory.apply_write``.
APPLY_WRITE = "apply_write"
#: Every graph exported in each lowering.
LOWERED_GRAPHS = (*MEMORY_GRAPHS, APPLY_WRITE)
#: The memory tensors that take the lowering's dtype (the rest are float32 or int64 in both).
LOWERED_TENSORS = (
    "memory_spectrum",
    "memory_sqnorm",
    "written_spectra",
    "new_memory_sqnorm",
    "new_memory_spectrum",
)
_ELEMENT_TYPES = {"float64": "tensor(double)", "float32": "tensor(float)"}
#: The rates' shape per lowering: OpenVINO's CPU plugin refuses a 0-d graph input (onnxruntime-openvino
#: 1.24 hands it over as shape (1,)), so the matmul graphs take them as (1,).
RATE_SHAPES = {"op": (), "matmul": (1,)}


def graph_name(graph: str, lowering: str) -> str:
    """The bundle's name of a memory graph in a lowering: 'read' (op), 'read_matmul' (matmul)."""
    return graph if lowering == "op" else f"{graph}_{lowering}"


def graph_lowering(name: str) -> tuple[str, str] | None:
    """(memory graph, lowering) a bundle graph name stands for, or None for the other graphs."""
    for lowering in DFT_LOWERINGS:
        for graph in LOWERED_GRAPHS:
            if graph_name(graph, lowering) == name:
                return graph, lowering
    return None


def graph_signatures(score: str = "global") -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
    """Graph name -> (input names, output names) the runtime relies on, for a bundle's score mode.

    The read returns the score and its per-cell map (``score_map``, h x w); the writes return
    only the cubes they change (``written_cubes`` indices, ``written_spectra``) for the runtime
    to put in place. The nearest-cell mode adds ``CELL_INPUTS`` and ``written_cells``.
    """
    cells = score == "nearest_cell"
    extra_inputs = CELL_INPUTS if cells else ()
    read = (
        ("feature", "memory_spectrum", "memory_sqnorm", "reading_rate", *extra_inputs),
        ("readout", "similarity", "shifts", "read_weights", "score", "score_map"),
    )
    write = (
        ("feature", "memory_spectrum", "memory_sqnorm", "usage_complement", "writing_rate", *extra_inputs),
        (
            "written_cubes",
            "written_spectra",
            "new_memory_sqnorm",
            "new_usage_complement",
            "write_weights",
            *(("written_cells",) if cells else ()),
        ),
    )
    # The online loop's fused read-score-write: the state, both rates; the read's and write's outputs.
    step = (
        (
            "feature",
            "memory_spectrum",
            "memory_sqnorm",
            "usage_complement",
            "reading_rate",
            "writing_rate",
            *extra_inputs,
        ),
        read[1] + write[1],
    )
    # A write's changed cubes (and cells) scattered into the whole memory, as a new tensor.
    apply_write = (
        (
            "memory_spectrum",
            "written_cubes",
            "written_spectra",
            *(("memory_cells", "written_cells") if cells else ()),
        ),
        ("new_memory_spectrum", *(("new_memory_cells",) if cells else ())),
    )
    return {
        "encoder": (("image",), ("feature",)),
        "read": read,
        "write": write,
        "step": step,
        APPLY_WRITE: apply_write,
    }


#: The graphs a bundle of each readable format version lists.
_FORMAT_GRAPHS = {
    5: ("encoder", *(graph_name(graph, lowering) for lowering in DFT_LOWERINGS for graph in MEMORY_GRAPHS)),
    6: ("encoder", *(graph_name(graph, lowering) for lowering in DFT_LOWERINGS for graph in LOWERED_GRAPHS)),
}
_FORMAT_GRAPHS[7] = _FORMAT_GRAPHS[8] = _FORMAT_GRAPHS[6]
REQUIRED_GRAPHS = _FORMAT_GRAPHS[FORMAT_VERSION]
#: Bundle formats this vismem loads: a version-5 bundle has no ``apply_write`` graphs, so its memory
#: stays in host RAM (``vismem.runtime.engine.MemoryEngine``).
READABLE_FORMAT_VERSIONS = tuple(_FORMAT_GRAPHS)


@dataclass(frozen=True)
class TensorSpec:
    """A graph input or output as the runtime binds it: name, onnxruntime element type and shape."""

    name: str
    element_type: str  # as onnxruntime's NodeArg.type says it: "tensor(float)", "tensor(double)", ...
    shape: tuple[int | None, ...]  # None: any size (how many cubes a write rewrites)

    def fits(self, element_type: str, shape: list[int | str | None] | None) -> bool:
        """Whether a graph's declared tensor is this one: same element type and rank, every fixed size
        equal; a size the graph leaves symbolic (a name or None) fits any."""
        if element_type != self.element_type or shape is None or len(shape) != len(self.shape):
            return False
        return all(
            want is None or not isinstance(have, int) or have == want for want, have in zip(self.shape, shape)
        )

    def __str__(self) -> str:
        return f"{self.element_type} {shape_text(self.shape)}"


def shape_text(shape: tuple | list | None) -> str:
    """[1, 320, 4, 4], with '?' for a size left open."""
    if shape is None:
        return "[unknown rank]"
    return "[" + ", ".join(str(size) if isinstance(size, int) else "?" for size in shape) + "]"


def tensor_specs(
    input_size: tuple[int, int],
    feature_shape: tuple[int, int, int],
    size: int,
    cell_channels: int,
    lowering: str = "op",
) -> dict[str, TensorSpec]:
    """Every tensor a bundle's graphs exchange with the runtime, by name (one name, one meaning).

    ``LOWERED_TENSORS`` take the element type of the graphs' DFT ``lowering``.

    ``input_size`` is (height, width); the memory's spectrum is (K, N, 2C) with K = h (w // 2 + 1)
    (``ResidentMemory``); the nearest-cell cells are (N, h w, c) with c = ``cell_channels``.
    """
    (height, width), (channels, rows, cols) = input_size, feature_shape
    frequencies, cells = rows * (cols // 2 + 1), rows * cols
    single, double, integer = "tensor(float)", "tensor(double)", "tensor(int64)"
    shapes = {
        "image": (single, (1, 3, height, width)),
        "feature": (single, (1, channels, rows, cols)),
        "memory_spectrum": (double, (frequencies, size, 2 * channels)),
        "memory_sqnorm": (double, (size,)),
        "usage_complement": (single, (size,)),
        "reading_rate": (single, ()),
        "writing_rate": (single, ()),
        "memory_cells": (single, (size, cells, cell_channels)),
        "cell_projection": (single, (channels, cell_channels)),
        "readout": (single, (1, channels, rows, cols)),
        "similarity": (single, (size,)),
        "shifts": (integer, (size, 2)),
        "read_weights": (single, (size,)),
        "score": (single, ()),
        "score_map": (single, (rows, cols)),
        "written_cubes": (integer, (None,)),
        "written_spectra": (double, (frequencies, None, 2 * channels)),
        "new_memory_sqnorm": (double, (size,)),
        "new_usage_complement": (single, (size,)),
        "write_weights": (single, (size,)),
        "written_cells": (single, (None, cells, cell_channels)),
        "new_memory_spectrum": (double, (frequencies, size, 2 * channels)),
        "new_memory_cells": (single, (size, cells, cell_channels)),
    }
    lowered = _ELEMENT_TYPES[DFT_LOWERINGS[lowering]]
    shapes.update({rate: (single, RATE_SHAPES[lowering]) for rate in ("reading_rate", "writing_rate")})
    return {
        name: TensorSpec(name, lowered if name in LOWERED_TENSORS else kind, shape)
        for name, (kind, shape) in shapes.items()
    }


REPRESENTATION = "rfft2-frequency-major"  # see vismem.runtime.state.ResidentMemory


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


#: How a frame's exposure is normalised before the encoder -> what it does. ``frame_mean`` scales the
#: resized frame by one gain so that its mean pixel is ``exposure_target``: a camera's gain or
#: exposure change is then no change to the memory (a whole-frame brightness step is not a new thing).
EXPOSURE_MODES = {
    "none": "the frame as the camera gives it",
    "frame_mean": "the frame scaled by one gain to a fixed mean pixel",
}
DEFAULT_EXPOSURE = "frame_mean"  # what 'vismem export' writes
CAMERA_EXPOSURE = "none"  # what bundles before format 7 did
#: The ImageNet images' mean luminance, the level the backbones were trained at.
DEFAULT_EXPOSURE_TARGET = 0.45
#: The most ``frame_mean`` scales a frame up or down: a black frame stays dark rather than becoming
#: amplified sensor noise.
MAX_EXPOSURE_GAIN = 4.0
EXPOSURE_TARGET_RANGE = (0.05, 0.95)
INPUT_FIELDS_SINCE_7 = ("exposure", "exposure_target")


@dataclass(frozen=True)
class InputSpec:
    """How a BGR camera frame becomes the encoder's input tensor."""

    width: int
    height: int
    channel_order: str  # "RGB" or "BGR": the order the encoder expects
    mean: tuple[float, float, float]  # on the 0..1 scale, in channel_order
    std: tuple[float, float, float]
    resize: str  # an OpenCV interpolation name, e.g. "INTER_AREA"
    exposure: str = CAMERA_EXPOSURE  # an EXPOSURE_MODES name
    #: the mean pixel, on the 0..1 scale, that ``frame_mean`` scales a frame to
    exposure_target: float = DEFAULT_EXPOSURE_TARGET


@dataclass(frozen=True)
class Portability:
    """Where the bundle's graphs are known to compute alike, and what ``vismem check`` holds a device to."""

    ir_version: int
    onnxruntime_oldest: str
    onnxruntime_newest: str
    tolerance: float  # a graph's float outputs on the golden inputs, relative
    sequence_tolerance: float  # the scores of the free-running golden sequence, relative
    #: lowering -> (tolerance, sequence_tolerance) its memory graphs are held to.
    lowering_tolerances: dict[str, tuple[float, float]]

    def tolerances(self, lowering: str) -> tuple[float, float]:
        """(tolerance, sequence_tolerance) for the memory graphs of ``lowering``."""
        return self.lowering_tolerances[lowering]


def release(version: str) -> tuple[int, ...]:
    """'1.16.3' -> (1, 16, 3); local or pre-release suffixes ('1.20.0+cu118', '1.19.0.dev1') are ignored."""
    parts = []
    for part in version.split("+")[0].split(".")[:3]:
        digits = part[: len(part) - len(part.lstrip("0123456789"))]
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


@dataclass(frozen=True)
class Bundle:
    """A verified bundle: its folder, parsed manifest and the pieces the runtime needs."""

    path: Path
    manifest: dict[str, Any]
    input: InputSpec
    feature_shape: tuple[int, int, int]
    memory: MemoryConfig
    event_threshold: float  # the manifest's suggested level threshold for its score mode (not the run's)
    portability: Portability

    @property
    def score_key(self) -> str:
        """The score's scale (``MemoryConfig.score_key``), which a calibration or a tuned threshold
        must match."""
        return self.memory.score_key(self.feature_shape[0])

    def scored_cells(self, score_map: np.ndarray) -> np.ndarray:
        """The cells of a read's (h, w) score map inside the score border (``MemoryConfig.scored_cells``:
        those the local scores average over; every cell for the global score): what a per-cell event
        signal looks at."""
        rows, cols = self.memory.scored_cells(*np.shape(score_map))
        return np.asarray(score_map)[rows, cols]

    @property
    def signatures(self) -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
        """The graphs' input and output names for this bundle's score mode."""
        return graph_signatures(self.memory.score)

    def cell_projection(self) -> np.ndarray | None:
        """The nearest-cell score's projection (C, c) float32, or None in the other score modes."""
        if self.memory.score != "nearest_cell":
            return None
        path = self.path / CELL_PROJECTION
        try:
            projection = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise BundleError(f"{path}: unreadable cell projection ({error})") from None
        expected = (self.feature_shape[0], self.memory.cell_channels)
        if projection.dtype != np.float32 or projection.shape != expected:
            raise BundleError(
                f"{path}: cell projection must be float32 {expected}, "
                f"got {projection.dtype} {projection.shape}"
            )
        return projection

    def graph_tensors(self, name: str) -> tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]:
        """The inputs and outputs graph ``name`` must have for this bundle, in order."""
        inputs, outputs = self.signatures[SAME_SIGNATURE.get(name, name)]
        memory_graph = graph_lowering(name)
        specs = tensor_specs(
            (self.input.height, self.input.width),
            self.feature_shape,
            self.memory.size,
            self.memory.cell_channels,
            memory_graph[1] if memory_graph else "op",
        )
        return tuple(specs[n] for n in inputs), tuple(specs[n] for n in outputs)

    def graph_path(self, name: str) -> Path:
        return self.path / self.manifest["graphs"][name]["file"]

    def has_graph(self, name: str) -> bool:
        return name in self.manifest["graphs"]

    @property
    def format_version(self) -> int:
        """The manifest's format version (one of ``READABLE_FORMAT_VERSIONS``, checked at load)."""
        return int(self.manifest["format_version"])

    def initial_state(self) -> MemoryState:
        """The memory the bundle starts from (already checksum-verified by ``load_state``)."""
        try:
            state = load_state(self.path / INITIAL_STATE)
        except StateError as error:
            raise BundleError(str(error)) from None
        self.check_state(state, self.path / INITIAL_STATE)
        return state

    def check_state(self, state: MemoryState, origin: Path | str) -> None:
        """A state belongs to this bundle only if N and (C, h, w) match."""
        expected = (self.memory.size, *self.feature_shape)
        if (state.size, *state.feature_shape) != expected:
            raise StateError(
                f"{origin}: memory state has shape {(state.size, *state.feature_shape)}, "
                f"the bundle {self.path} needs (N, C, h, w) = {expected}"
            )


#: What a manifest may say, written once: beyond these a value is damage or a mistake (a rate of
#: 1e300 is inf in float32; a 10^9-pixel-wide input is no camera's), refused at load in one line.
MAX_INPUT_SIDE = 4096  # encoder input width and height in pixels (a 4096 x 4096 input is 200 MB)
MAX_FEATURE_CHANNELS = 16384
MAX_MEMORY_SIZE = 65536  # N, the memory's cubes
MEAN_RANGE = (0.0, 1.0)  # per channel, on the 0..1 pixel scale
STD_RANGE = (1e-3, 10.0)
MAX_IR_VERSION = 99
#: OpenCV's interpolation names (``cv2.INTER_*``) the preprocessing may resize with.
RESIZE_METHODS = (
    "INTER_NEAREST",
    "INTER_LINEAR",
    "INTER_CUBIC",
    "INTER_AREA",
    "INTER_LANCZOS4",
    "INTER_LINEAR_EXACT",
    "INTER_NEAREST_EXACT",
)
#: Graphs the runtime may run besides REQUIRED_GRAPHS, and whose signature they share.
SAME_SIGNATURE = {
    "encoder_int8": "encoder",
    **{graph_name(graph, "matmul"): graph for graph in LOWERED_GRAPHS},
}
_SHA256 = re.compile(r"[0-9a-f]{64}")


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class _Section:
    """One JSON object of a manifest under check: typed, range-checked reads naming ``where`` and the key.

    ``strict`` refuses keys beyond ``required`` and ``optional`` (in the sections the runtime
    interprets, an unknown key is a typo or another format, not something to ignore).
    """

    def __init__(
        self,
        value: Any,
        where: str,
        required: tuple[str, ...] = (),
        optional: tuple[str, ...] = (),
        strict: bool = True,
    ) -> None:
        if not isinstance(value, dict):
            raise BundleError(f"{where} must be a JSON object, got {_shown(value)}")
        missing = [key for key in required if key not in value]
        if missing:
            raise BundleError(f"{where}: missing {', '.join(repr(key) for key in missing)}")
        unknown = sorted(set(value) - set(required) - set(optional)) if strict else []
        if unknown:
            raise BundleError(
                f"{where}: unknown field {', '.join(repr(key) for key in unknown)} "
                f"(this vismem knows {', '.join(repr(key) for key in (*required, *optional))})"
            )
        self.value = value
        self.where = where

    def __contains__(self, key: str) -> bool:
        return key in self.value

    def _refuse(self, key: str, expected: str) -> BundleError:
        return BundleError(f"{self.where}: {key!r} must be {expected}, got {_shown(self.value.get(key))}")

    def integer(self, key: str, low: int, high: int) -> int:
        value = self.value.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
            raise self._refuse(key, f"an integer in [{low}, {high}]")
        return value

    def number(
        self, key: str, low: float, high: float, low_open: bool = False, high_open: bool = False
    ) -> float:
        """A finite number in the interval (open at either end as asked)."""
        return _number(
            self.value.get(key), low, high, low_open, high_open, lambda expected: self._refuse(key, expected)
        )

    def numbers(self, key: str, count: int, low: float, high: float) -> tuple[float, ...]:
        values = self.value.get(key)
        expected = f"{count} finite numbers in [{low:g}, {high:g}]"
        if not isinstance(values, list) or len(values) != count:
            raise self._refuse(key, expected)
        return tuple(
            _number(value, low, high, False, False, lambda _: self._refuse(key, expected)) for value in values
        )

    def string(self, key: str, choices: tuple[str, ...] | None = None) -> str:
        value = self.value.get(key)
        if choices is not None and value not in choices:
            raise self._refuse(key, f"one of {', '.join(choices)}")
        if not isinstance(value, str) or not value:
            raise self._refuse(key, "a non-empty string")
        return value

    def strings(self, key: str) -> tuple[str, ...]:
        values = self.value.get(key)
        if not isinstance(values, list) or not all(isinstance(value, str) for value in values):
            raise self._refuse(key, "a list of strings")
        return tuple(values)

    def boolean(self, key: str) -> bool:
        value = self.value.get(key)
        if not isinstance(value, bool):
            raise self._refuse(key, "true or false")
        return value

    def section(
        self, key: str, required: tuple[str, ...] = (), optional: tuple[str, ...] = (), strict: bool = True
    ) -> _Section:
        return _Section(self.value.get(key), f"{self.where} {key}", required, optional, strict)

    def typed(self, key: str, kind: type, name: str) -> None:
        """An informational field the runtime carries along: only its JSON type is checked, if present."""
        if key in self.value and (
            not isinstance(self.value[key], kind) or isinstance(self.value[key], bool) and kind is int
        ):
            raise self._refuse(key, name)


def _number(value: Any, low: float, high: float, low_open: bool, high_open: bool, refuse) -> float:
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise refuse(f"a finite number in {interval}")
    number = float(value) if abs(value) < 1e308 or isinstance(value, float) else math.inf
    above = number > low if low_open else number >= low
    below = number < high if high_open else number <= high
    if not (math.isfinite(number) and above and below):
        raise refuse(f"a finite number in {interval}")
    return number


def _input_spec(spec: _Section) -> InputSpec:
    """The input section: how a camera frame becomes the encoder's input."""
    spec.typed("layout", str, "a string")
    return InputSpec(
        width=spec.integer("width", 1, MAX_INPUT_SIDE),
        height=spec.integer("height", 1, MAX_INPUT_SIDE),
        channel_order=spec.string("channel_order", ("RGB", "BGR")),
        mean=spec.numbers("mean", 3, *MEAN_RANGE),  # type: ignore[arg-type]
        std=spec.numbers("std", 3, *STD_RANGE),  # type: ignore[arg-type]
        resize=spec.string("resize", RESIZE_METHODS),
        # format 7 requires both fields and 5-6 refuse them; without them, InputSpec's defaults
        **(
            {
                "exposure": spec.string("exposure", tuple(EXPOSURE_MODES)),
                "exposure_target": spec.number("exposure_target", *EXPOSURE_TARGET_RANGE),
            }
            if "exposure" in spec
            else {}
        ),
    )


def _feature_shape(feature: _Section, input_spec: InputSpec) -> tuple[int, int, int]:
    """(C, h, w): the encoder's output, no larger than its input."""
    return (
        feature.integer("channels", 1, MAX_FEATURE_CHANNELS),
        feature.integer("height", 1, input_spec.height),
        feature.integer("width", 1, input_spec.width),
    )


_SCORE_FIELDS = ("mode", "cells", "event_threshold")
#: The cells next to the map's edges the local scores leave out (``MemoryConfig.score_border``):
#: required from format 8 on; earlier bundles scored every cell.
SCORE_FIELDS_SINCE_8 = ("border",)


def _score_fields(version: int) -> tuple[str, ...]:
    """The score section's required fields in a bundle of ``version``."""
    return _SCORE_FIELDS + (SCORE_FIELDS_SINCE_8 if version >= 8 else ())


def _score_spec(
    score: _Section, feature_shape: tuple[int, int, int], version: int
) -> tuple[dict[str, Any], float]:
    """The score section: the MemoryConfig fields it sets, and the suggested event threshold."""
    mode = score.string("mode", tuple(SCORE_MODES))
    channels, height, width = feature_shape
    fields: dict[str, Any] = {"score": mode, "score_cells": score.integer("cells", 1, height * width)}
    if version >= 8:
        fields["score_border"] = score.integer("border", 0, max_score_border(height, width))
    required = _score_fields(version)
    if mode == "nearest_cell":
        score = _Section(score.value, score.where, (*required, "cell_channels"), ("projection", "note"))
        fields["cell_channels"] = score.integer("cell_channels", 1, channels)
        if "projection" in score:
            score.string("projection", (CELL_PROJECTION,))
        score.typed("note", str, "a string")
    threshold = score.number("event_threshold", 0.0, 2.0, low_open=True)
    return fields, threshold


def _memory_config(
    memory: _Section, feature_shape: tuple[int, int, int], version: int
) -> tuple[MemoryConfig, float]:
    """The manifest's memory section as the MemoryConfig it was exported from, and its event threshold."""
    read = memory.string("read", tuple(READ_VARIANTS))
    write = memory.string("write", tuple(WRITE_VARIANTS))
    memory.string("representation", (REPRESENTATION,))
    memory.typed("initialisation", str, "a string")
    score = memory.section("score", _score_fields(version), ("cell_channels", "projection", "note"))
    fields, threshold = _score_spec(score, feature_shape, version)
    try:
        config = MemoryConfig(
            size=memory.integer("size", 1, MAX_MEMORY_SIZE),
            reading_rate=memory.number("reading_rate", *RATE_RANGE),
            writing_rate=memory.number("writing_rate", *RATE_RANGE),
            translation_invariant_read=READ_VARIANTS[read],
            tangent_write=WRITE_VARIANTS[write],
            use_usage=memory.boolean("usage"),
            **fields,
        )
    except ValueError as error:
        raise BundleError(f"{memory.where}: {error}") from None
    return config, threshold


def _portability_spec(portability: _Section) -> Portability:
    tested = portability.value.get("onnxruntime_tested")
    if (
        not isinstance(tested, list)
        or len(tested) != 2
        or not all(isinstance(v, str) and len(release(v)) >= 2 for v in tested)
    ):
        raise BundleError(
            f"{portability.where}: onnxruntime_tested must be [oldest, newest] release strings, "
            f"got {_shown(tested)}"
        )
    golden = portability.section(
        "golden", ("file", "tolerance", "sequence_tolerance"), ("frames", "recorded_with")
    )
    golden.string("file", (GOLDEN,))
    golden.typed("frames", int, "an integer")
    golden.typed("recorded_with", dict, "a JSON object")
    tolerances = [
        golden.number(key, 0.0, 1.0, low_open=True, high_open=True)
        for key in ("tolerance", "sequence_tolerance")
    ]
    lowerings = portability.section("lowerings", tuple(DFT_LOWERINGS))
    lowering_tolerances = {}
    for lowering, dtype in DFT_LOWERINGS.items():
        entry = lowerings.section(lowering, ("dtype", "tolerance", "sequence_tolerance"), ("parity",))
        entry.string("dtype", (dtype,))
        entry.typed("parity", dict, "a JSON object")
        lowering_tolerances[lowering] = tuple(
            entry.number(key, 0.0, 1.0, low_open=True, high_open=True)
            for key in ("tolerance", "sequence_tolerance")
        )
    return Portability(
        portability.integer("ir_version", 1, MAX_IR_VERSION), *tested, *tolerances, lowering_tolerances
    )


def _check_graphs(graphs: _Section, score: str, where: str, version: int = FORMAT_VERSION) -> None:
    """Every graph entry names a file; those the runtime runs have the inputs and outputs it binds."""
    for name in _FORMAT_GRAPHS[version]:
        if name not in graphs:
            raise BundleError(f"{where}: no '{name}' graph listed")
    signatures = graph_signatures(score)
    for name in graphs.value:
        graph = f"{where} graph '{name}'"
        entry = _Section(graphs.value[name], graph, ("file",), strict=False)
        _check_file_name(entry.string("file"), graph)
        expected = signatures.get(SAME_SIGNATURE.get(name, name))
        if expected is None:  # graphs this version does not run (e.g. a decoder) are carried along
            for key in ("inputs", "outputs"):
                if key in entry:
                    entry.strings(key)
            continue
        memory_graph = graph_lowering(name)
        lowered = ("lowering", "dtype") if memory_graph else ()
        entry = _Section(graphs.value[name], graph, ("file", "inputs", "outputs", *lowered), ("operators",))
        entry.typed("operators", dict, "a JSON object")
        if memory_graph:
            entry.string("lowering", (memory_graph[1],))
            entry.string("dtype", (DFT_LOWERINGS[memory_graph[1]],))
        if (entry.strings("inputs"), entry.strings("outputs")) != expected:
            raise BundleError(
                f"{graph}: has inputs {entry.value['inputs']} and outputs {entry.value['outputs']}, "
                f"expected {list(expected[0])} and {list(expected[1])}"
            )


def _check_file_name(name: str, where: str) -> None:
    if Path(name).is_absolute() or ".." in Path(name).parts:
        raise BundleError(f"{where}: file name {name!r} points outside the bundle")


def _check_files(files: _Section) -> None:
    """The sha256 of every file, by its name inside the bundle."""
    for name, digest in files.value.items():
        _check_file_name(name, files.where)
        if not isinstance(digest, str) or not _SHA256.fullmatch(digest):
            raise BundleError(
                f"{files.where}: the sha256 of {name!r} must be 64 hex digits, got {_shown(digest)}"
            )


#: The manifest's top level: what the runtime reads, and what it carries along (type-checked only).
_TOP_REQUIRED = ("format", "format_version", "input", "feature", "memory", "portability", "graphs", "files")
_TOP_INFORMATIONAL = {
    "vismem_version": (str, "a string"),
    "created": (str, "a string"),
    "backbone": (dict, "a JSON object"),
    "opset": (int, "an integer"),
    "parity": (dict, "a JSON object"),
    "int8": (dict, "a JSON object"),
    "training": (dict, "a JSON object"),
}


def parse_manifest(
    manifest: dict[str, Any], where: str
) -> tuple[InputSpec, tuple[int, int, int], MemoryConfig, float, Portability]:
    """Validate every field of the manifest (types, finite numbers, ranges, enums); returns its typed parts.

    Unknown fields inside the sections the runtime interprets are refused; unknown top-level
    fields and graphs are carried along (``Bundle.manifest``).
    """
    if not isinstance(manifest, dict):
        raise BundleError(f"{where}: manifest must be a JSON object")
    if manifest.get("format") != FORMAT:
        raise BundleError(f"{where}: not a vismem bundle manifest (format {_shown(manifest.get('format'))})")
    version = manifest.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version not in READABLE_FORMAT_VERSIONS:
        hint = ""
        if isinstance(version, int) and not isinstance(version, bool) and version < FORMAT_VERSION:
            hint = " (an older bundle: re-export it with 'vismem export --out DIR --force')"
        readable = " and ".join(map(str, READABLE_FORMAT_VERSIONS))
        raise BundleError(
            f"{where}: bundle format version {_shown(version)}, this vismem reads versions {readable}{hint}"
        )
    top = _Section(manifest, where, _TOP_REQUIRED, strict=False)
    for key, (kind, name) in _TOP_INFORMATIONAL.items():
        top.typed(key, kind, name)
    if "backbone" in top:
        top.section("backbone", ("name",), strict=False).string("name")
    input_spec = _input_spec(
        top.section(
            "input",
            ("width", "height", "channel_order", "mean", "std", "resize")
            + (INPUT_FIELDS_SINCE_7 if version >= 7 else ()),
            ("layout",),
        )
    )
    feature_shape = _feature_shape(top.section("feature", ("channels", "height", "width")), input_spec)
    memory_config, event_threshold = _memory_config(
        top.section(
            "memory",
            ("size", "reading_rate", "writing_rate", "read", "write", "usage", "representation", "score"),
            ("initialisation",),
        ),
        feature_shape,
        version,
    )
    _check_graphs(top.section("graphs", strict=False), memory_config.score, where, version)
    _check_files(top.section("files", strict=False))
    portability = _portability_spec(
        top.section("portability", ("ir_version", "onnxruntime_tested", "golden", "lowerings"))
    )
    return input_spec, feature_shape, memory_config, event_threshold, portability


def load_bundle(path: str | Path, golden: bool = True) -> Bundle:
    """Open a bundle folder, verifying manifest, graph signatures and every file's sha256.

    ``golden=False`` is for the export, which loads its bundle before it records the golden outputs.
    """
    path = Path(path)
    manifest_path = path / MANIFEST
    if not path.is_dir():
        raise BundleError(f"{path}: bundle folder not found")
    try:
        manifest = json.loads(manifest_path.read_text())
    except FileNotFoundError:
        raise BundleError(f"{manifest_path}: missing (not a vismem bundle?)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise BundleError(f"{manifest_path}: unreadable manifest ({error})") from None
    input_spec, feature_shape, memory_config, event_threshold, portability = parse_manifest(
        manifest, str(manifest_path)
    )
    _check_onnxruntime(path, portability)
    listed = manifest["files"]
    needed = {graph["file"] for graph in manifest["graphs"].values()} | {
        INITIAL_STATE,
        *((GOLDEN,) if golden else ()),
    }
    if memory_config.score == "nearest_cell":
        needed.add(CELL_PROJECTION)
    for name in sorted(needed - set(listed)):
        raise BundleError(f"{manifest_path}: no checksum listed for {name}")
    for name, expected in sorted(listed.items()):  # names and digests checked by parse_manifest
        file_path = path / name
        if not file_path.is_file():
            raise BundleError(f"{file_path}: missing from the bundle")
        if sha256_file(file_path) != expected:
            raise BundleError(f"{file_path}: sha256 does not match the manifest (truncated or modified)")
    return Bundle(
        path=path,
        manifest=manifest,
        input=input_spec,
        feature_shape=feature_shape,
        memory=memory_config,
        event_threshold=event_threshold,
        portability=portability,
    )


def _check_onnxruntime(path: Path, portability: Portability) -> None:
    """Refuse, in one line, an onnxruntime older than the releases the bundle's graphs were tested on."""
    import onnxruntime  # the runtime's own dependency; imported here so parsing a manifest needs none

    oldest, newest = portability.onnxruntime_oldest, portability.onnxruntime_newest
    if release(onnxruntime.__version__) < release(oldest):
        raise BundleError(
            f"{path}: needs onnxruntime >= {oldest} (its graphs are tested on {oldest} to {newest}), "
            f"this is {onnxruntime.__version__}: pip install 'onnxruntime>={oldest}'"
        )
    if release(onnxruntime.__version__)[:2] > release(newest)[:2]:
        log.info(
            "onnxruntime %s is newer than the releases %s was tested on (%s to %s); "
            "'vismem check' tells whether it reproduces the export",
            onnxruntime.__version__,
            path,
            oldest,
            newest,
        )
