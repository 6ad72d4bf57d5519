"""The bundle: the directory ``vismem export`` writes and the drone loads (docs/design.md section 4).

``manifest.json`` says how to preprocess frames, the feature and memory shapes and settings,
the graphs with their input and output names, and the sha256 of every other file. Loading
checks all of it before anything runs, so a missing, truncated or tampered file is reported
as one line naming it instead of failing somewhere inside onnxruntime.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vismem.core.errors import BundleError, StateError
from vismem.core.memory_config import READ_VARIANTS, SCORE_MODES, WRITE_VARIANTS, MemoryConfig
from vismem.runtime.state import MemoryState, load_state

log = logging.getLogger(__name__)

FORMAT = "vismem-bundle"
FORMAT_VERSION = 4
"""Version 4: graphs every onnxruntime from 1.16 loads (IR 8, no one-sided inverse DFT); the write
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
    return {"encoder": (("image",), ("feature",)), "read": read, "write": write, "step": step}


REQUIRED_GRAPHS = ("encoder", "read", "write", "step")
REPRESENTATION = "rfft2-frequency-major"  # see vismem.runtime.state.ResidentMemory


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class InputSpec:
    """How a BGR camera frame becomes the encoder's input tensor."""

    width: int
    height: int
    channel_order: str  # "RGB" or "BGR": the order the encoder expects
    mean: tuple[float, float, float]  # on the 0..1 scale, in channel_order
    std: tuple[float, float, float]
    resize: str  # an OpenCV interpolation name, e.g. "INTER_AREA"


@dataclass(frozen=True)
class Portability:
    """Where the bundle's graphs are known to compute alike, and what ``vismem check`` holds a device to."""

    ir_version: int
    onnxruntime_oldest: str
    onnxruntime_newest: str
    tolerance: float  # a graph's float outputs on the golden inputs, relative
    sequence_tolerance: float  # the scores of the free-running golden sequence, relative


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
    event_threshold: float  # the level threshold the export suggests for its score mode
    portability: Portability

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

    def graph_path(self, name: str) -> Path:
        return self.path / self.manifest["graphs"][name]["file"]

    def has_graph(self, name: str) -> bool:
        return name in self.manifest["graphs"]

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


def _require(mapping: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(mapping, dict) or key not in mapping:
        raise BundleError(f"{where}: missing '{key}'")
    value = mapping[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind in (int, float, (int, float)):
        raise BundleError(f"{where}: '{key}' must be {getattr(kind, '__name__', kind)}, got {value!r}")
    return value


def _score_spec(score: dict[str, Any], where: str) -> tuple[dict[str, Any], float]:
    """The score section: the MemoryConfig fields it sets, and the suggested event threshold."""
    mode = _require(score, "mode", str, where)
    if mode not in SCORE_MODES:
        raise BundleError(f"{where}: unknown score mode {mode!r}; this vismem knows {', '.join(SCORE_MODES)}")
    cells = _require(score, "cells", int, where)
    fields: dict[str, Any] = {"score": mode, "score_cells": cells}
    if mode == "nearest_cell":
        fields["cell_channels"] = _require(score, "cell_channels", int, where)
    if cells < 1 or fields.get("cell_channels", 1) < 1:
        raise BundleError(
            f"{where}: score cells and cell_channels must be >= 1, "
            f"got {cells} and {fields.get('cell_channels')}"
        )
    threshold = float(_require(score, "event_threshold", (int, float), where))
    if not 0.0 < threshold <= 2.0:
        raise BundleError(f"{where}: event_threshold must be in (0, 2], got {threshold}")
    return fields, threshold


def _memory_config(memory: dict[str, Any], where: str) -> tuple[MemoryConfig, float]:
    """The manifest's memory section as the MemoryConfig it was exported from, and its event threshold."""
    number = (int, float)
    read = _require(memory, "read", str, where)
    write = _require(memory, "write", str, where)
    if read not in READ_VARIANTS or write not in WRITE_VARIANTS:
        raise BundleError(f"{where}: unknown memory variant read={read!r} write={write!r}")
    representation = _require(memory, "representation", str, where)
    if representation != REPRESENTATION:
        raise BundleError(f"{where}: memory representation {representation!r}, expected {REPRESENTATION!r}")
    score, threshold = _score_spec(_require(memory, "score", dict, where), f"{where} score")
    try:
        config = MemoryConfig(
            size=_require(memory, "size", int, where),
            reading_rate=float(_require(memory, "reading_rate", number, where)),
            writing_rate=float(_require(memory, "writing_rate", number, where)),
            translation_invariant_read=READ_VARIANTS[read],
            tangent_write=WRITE_VARIANTS[write],
            use_usage=_require(memory, "usage", bool, where),
            **score,
        )
    except ValueError as error:
        raise BundleError(f"{where}: {error}") from None
    return config, threshold


def _portability_spec(manifest: dict[str, Any], where: str) -> Portability:
    portability = _require(manifest, "portability", dict, where)
    where = f"{where} portability"
    tested = _require(portability, "onnxruntime_tested", list, where)
    if len(tested) != 2 or not all(isinstance(v, str) and len(release(v)) >= 2 for v in tested):
        raise BundleError(
            f"{where}: onnxruntime_tested must be [oldest, newest] release strings, got {tested!r}"
        )
    golden = _require(portability, "golden", dict, where)
    tolerances = [
        float(_require(golden, key, (int, float), f"{where} golden"))
        for key in ("tolerance", "sequence_tolerance")
    ]
    if not all(0.0 < value < 1.0 for value in tolerances):
        raise BundleError(f"{where} golden: tolerances must be in (0, 1), got {tolerances}")
    if _require(golden, "file", str, f"{where} golden") != GOLDEN:
        raise BundleError(f"{where} golden: file must be {GOLDEN!r}")
    return Portability(_require(portability, "ir_version", int, where), *tested, *tolerances)


def parse_manifest(
    manifest: dict[str, Any], where: str
) -> tuple[InputSpec, tuple[int, int, int], MemoryConfig, float, Portability]:
    """Validate the manifest's structure and values; returns its typed parts."""
    if manifest.get("format") != FORMAT:
        raise BundleError(f"{where}: not a vismem bundle manifest (format {manifest.get('format')!r})")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        hint = ""
        if isinstance(version, int) and not isinstance(version, bool) and version < FORMAT_VERSION:
            hint = " (an older bundle: re-export it with 'vismem export --out DIR --force')"
        raise BundleError(
            f"{where}: bundle format version {version!r}, this vismem reads version {FORMAT_VERSION}{hint}"
        )
    spec = _require(manifest, "input", dict, where)
    input_spec = InputSpec(
        width=_require(spec, "width", int, f"{where} input"),
        height=_require(spec, "height", int, f"{where} input"),
        channel_order=_require(spec, "channel_order", str, f"{where} input"),
        mean=tuple(float(v) for v in _require(spec, "mean", list, f"{where} input")),  # type: ignore[arg-type]
        std=tuple(float(v) for v in _require(spec, "std", list, f"{where} input")),  # type: ignore[arg-type]
        resize=_require(spec, "resize", str, f"{where} input"),
    )
    if input_spec.width < 1 or input_spec.height < 1:
        raise BundleError(f"{where}: input size must be positive, got {input_spec.width}x{input_spec.height}")
    if input_spec.channel_order not in ("RGB", "BGR"):
        raise BundleError(
            f"{where}: input channel_order must be RGB or BGR, got {input_spec.channel_order!r}"
        )
    if len(input_spec.mean) != 3 or len(input_spec.std) != 3 or min(input_spec.std) <= 0:
        raise BundleError(f"{where}: input mean and std must be 3 values each, std > 0")
    feature = _require(manifest, "feature", dict, where)
    feature_shape = tuple(
        _require(feature, key, int, f"{where} feature") for key in ("channels", "height", "width")
    )
    if min(feature_shape) < 1:
        raise BundleError(f"{where}: feature shape must be positive, got {feature_shape}")
    memory_config, event_threshold = _memory_config(
        _require(manifest, "memory", dict, where), f"{where} memory"
    )
    graphs = _require(manifest, "graphs", dict, where)
    for name in REQUIRED_GRAPHS:
        if name not in graphs:
            raise BundleError(f"{where}: no '{name}' graph listed")
    signatures = graph_signatures(memory_config.score)
    for name, graph in graphs.items():
        if name not in signatures:
            continue  # graphs this version does not use (e.g. a decoder) are carried along
        inputs, outputs = signatures[name]
        _require(graph, "file", str, f"{where} graph {name}")
        if tuple(graph.get("inputs", ())) != inputs or tuple(graph.get("outputs", ())) != outputs:
            raise BundleError(
                f"{where}: graph '{name}' has inputs {graph.get('inputs')} "
                f"and outputs {graph.get('outputs')}, "
                f"expected {list(inputs)} and {list(outputs)}"
            )
    _require(manifest, "files", dict, where)
    return input_spec, feature_shape, memory_config, event_threshold, _portability_spec(manifest, where)  # type: ignore[return-value]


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
    if not isinstance(manifest, dict):
        raise BundleError(f"{manifest_path}: manifest must be a JSON object")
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
    for name, expected in sorted(listed.items()):
        file_path = path / name
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise BundleError(f"{manifest_path}: file name {name!r} points outside the bundle")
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
