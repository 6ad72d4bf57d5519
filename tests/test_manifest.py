"""The manifest's schema and the graphs' tensors are checked at load: a bad bundle is one BundleError line.

Every field the runtime reads is checked for its type, a finite number, its range or its enum;
every graph's input and output names, element types and shapes are checked against what the
runtime binds when its onnxruntime session opens, before the first frame. A seeded fuzz test
applies deletions, type swaps, non-finite and huge numbers, unknown fields and swapped graphs.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from vismem.core.errors import BundleError
from vismem.runtime.bundle import MANIFEST, load_bundle, sha256_file
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.inference import FeatureExtractor
from vismem.tools.cli import main

SEED = 1406
NAN, INF = float("nan"), float("inf")


@pytest.fixture
def folder(small_bundle: Path, tmp_path: Path) -> Path:
    """A copy of the small bundle to damage."""
    return Path(shutil.copytree(small_bundle, tmp_path / "bundle"))


def _manifest(folder: Path) -> dict[str, Any]:
    return json.loads((folder / MANIFEST).read_text())


def _write(folder: Path, manifest: dict[str, Any]) -> None:
    (folder / MANIFEST).write_text(json.dumps(manifest))  # NaN and Infinity as Python's json writes them


def _set(manifest: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    """The manifest with the field at ``path`` (keys joined by /) set to ``value`` (``_DELETE``: removed)."""
    changed = copy.deepcopy(manifest)
    *parents, key = path.split("/")
    node = changed
    for part in parents:
        node = node[part]
    if value is _DELETE:
        del node[key]
    else:
        node[key] = value
    return changed


_DELETE = object()


def _one_line_bundle_error(call, what: str) -> str:
    try:
        call()
    except BundleError as error:
        message = str(error)
        assert "\n" not in message, (what, message)
        return message
    except Exception as error:  # noqa: BLE001 - the defect under test
        pytest.fail(f"{what}: {type(error).__name__} instead of a BundleError: {error}")
    pytest.fail(f"{what}: accepted")


def _open(folder: Path) -> None:
    """Everything a run does with a bundle before its first frame."""
    bundle = load_bundle(folder)
    FeatureExtractor(bundle)
    MemoryEngine(bundle, bundle.initial_state())
    MemoryEngine(bundle, bundle.initial_state(), resident="device")  # opens apply_write too


# --------------------------------------------------------------------------- the reported cases


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        ("memory/writing_rate", 1e300, "writing_rate"),
        ("memory/reading_rate", None, "reading_rate"),
        ("memory/writing_rate", "5", "writing_rate"),
        ("input/std", [NAN, 0.5, 0.5], "std"),
        ("input/mean", ["a", 0.5, 0.5], "mean"),
        ("input/mean", [None, 0.5, 0.5], "mean"),
        ("input/width", "128", "width"),
        ("input/width", None, "width"),
        ("input/width", 10**9, "width"),
        ("input/resize", "INTER_FOO", "resize"),
        ("input/resize", "WARP_FILL_OUTLIERS", "resize"),  # an OpenCV constant, but no interpolation
        ("graphs/decoder", "decoder.onnx", "graph 'decoder'"),
        ("graphs/read", ["read.onnx"], "graph 'read'"),
        ("memory/size", 1.5, "size"),
        ("memory/score/cells", 17, "cells"),  # more than the 4 x 4 feature has
        ("format_version", 5.0, "format version"),
        ("input/exposure", "auto", "exposure"),
        ("input/exposure_target", 1.5, "exposure_target"),
        ("memory/score/border", 2, "border"),  # would leave none of the 4 x 4 feature's cells
    ],
)
def test_the_reported_manifest_faults_are_one_line_at_load(
    folder: Path, path: str, value: Any, message: str
) -> None:
    _write(folder, _set(_manifest(folder), path, value))
    error = _one_line_bundle_error(lambda: load_bundle(folder), path)
    assert error.startswith(str(folder / MANIFEST)) and message in error, error


def test_a_version_6_bundle_reads_as_the_camera_exposure_and_may_not_name_one(folder: Path) -> None:
    manifest = _manifest(folder)
    assert load_bundle(folder).input.exposure == "frame_mean"  # what an export writes now
    manifest["format_version"] = 6
    del manifest["memory"]["score"]["border"]  # a version-8 field (the next test)
    _write(folder, manifest)  # version 6 with the version-7 field: refused, naming it
    assert "'exposure'" in _one_line_bundle_error(lambda: load_bundle(folder), "input/exposure")
    for key in ("exposure", "exposure_target"):
        del manifest["input"][key]
    _write(folder, manifest)
    assert load_bundle(folder).input.exposure == "none"


def test_a_version_7_bundle_scores_every_cell_and_may_not_name_a_border(folder: Path) -> None:
    manifest = _manifest(folder)
    manifest["memory"]["score"]["border"] = 1
    _write(folder, manifest)
    assert load_bundle(folder).memory.score_border == 1  # a format-8 bundle names its border
    manifest["format_version"] = 7
    _write(folder, manifest)  # version 7 with the version-8 field: refused, naming it
    assert "'border'" in _one_line_bundle_error(lambda: load_bundle(folder), "memory/score/border")
    del manifest["memory"]["score"]["border"]
    _write(folder, manifest)
    assert load_bundle(folder).memory.score_border == 0


def test_a_bad_manifest_is_rc_2_and_one_line_on_the_command_line(folder: Path, capsys) -> None:
    _write(folder, _set(_manifest(folder), "input/std", [NAN, NAN, NAN]))
    assert main(["check", "--bundle", str(folder)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vismem check: error: ") and "std" in lines[0]


# --------------------------------------------------------------------------- swapped graphs


def _tensor(name: str, element: int, shape: list[int | str]) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, element, shape)


def _fake_graph(path: Path, inputs: list[tuple], outputs: list[tuple]) -> None:
    """A graph with the given inputs and outputs ((name, element type, shape)) whose outputs are constants."""
    nodes = []
    for name, element, shape in outputs:
        concrete = [size if isinstance(size, int) else 1 for size in shape]
        dtype = helper.tensor_dtype_to_np_dtype(element)
        value = helper.make_tensor(
            f"{name}_value", element, concrete, np.zeros(concrete, dtype).ravel().tolist()
        )
        nodes.append(helper.make_node("Constant", [], [name], value=value))
    graph = helper.make_graph(
        nodes, "fake", [_tensor(*spec) for spec in inputs], [_tensor(*spec) for spec in outputs]
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=8)
    onnx.save(model, path)


def _signature(folder: Path, graph: str) -> tuple[list[tuple], list[tuple]]:
    """The (name, element type, shape) of a real graph's inputs and outputs."""
    model = onnx.load(folder / f"{graph}.onnx", load_external_data=False)

    def spec(value: onnx.ValueInfoProto) -> tuple:
        kind = value.type.tensor_type
        shape = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in kind.shape.dim]
        return value.name, kind.elem_type, shape

    return [spec(v) for v in model.graph.input], [spec(v) for v in model.graph.output]


def _reseal(folder: Path) -> None:
    """Re-hash every file into the manifest, as someone hiding a swap would."""
    manifest = _manifest(folder)
    manifest["files"] = {name: sha256_file(folder / name) for name in manifest["files"]}
    _write(folder, manifest)


def _resized(spec: tuple, sizes: dict[int, int]) -> tuple:
    name, element, shape = spec
    return name, element, [sizes.get(size, size) if isinstance(size, int) else size for size in shape]


def _another_graph(folder: Path, graph: str, change: str) -> None:
    """Replace ``graph`` by one with the real names but another element type or shape (``change``)."""
    inputs, outputs = _signature(folder, graph)
    if change == "N = 21":  # another bundle's memory size
        inputs, outputs = [_resized(s, {20: 21}) for s in inputs], [_resized(s, {20: 21}) for s in outputs]
    elif change == "float64 feature":
        inputs = [(n, TensorProto.DOUBLE if n == "feature" else e, s) for n, e, s in inputs]
    elif change == "int32 written cubes":
        outputs = [(n, TensorProto.INT32 if n == "written_cubes" else e, s) for n, e, s in outputs]
    elif change == "5 x 5 score map":
        outputs = [(n, e, [5, 5] if n == "score_map" else s) for n, e, s in outputs]
    elif change == "256 px input":
        inputs = [_resized(inputs[0], {128: 256})]
    elif change == "1280 channels":
        outputs = [_resized(outputs[0], {320: 1280})]
    _fake_graph(folder / f"{graph}.onnx", inputs, outputs)


@pytest.mark.parametrize(
    ("graph", "change", "message"),
    [
        ("read", "write.onnx", "graph 'read' has inputs"),
        ("step", "read.onnx", "graph 'step' has inputs"),
        ("read", "N = 21", "input 'memory_spectrum'"),
        ("step", "N = 21", "input 'memory_spectrum'"),
        ("read", "float64 feature", "input 'feature'"),
        ("write", "int32 written cubes", "output 'written_cubes'"),
        ("step", "5 x 5 score map", "output 'score_map'"),
        ("encoder", "256 px input", "input 'image'"),
        ("encoder", "1280 channels", "output 'feature'"),
        ("apply_write", "N = 21", "input 'memory_spectrum'"),
        ("apply_write", "read.onnx", "graph 'apply_write' has inputs"),
    ],
)
def test_a_swapped_graph_is_refused_before_the_first_frame(
    folder: Path, graph: str, change: str, message: str
) -> None:
    """Another graph of this bundle, or another bundle's, with every hash resealed: refused in one line."""
    if change.endswith(".onnx"):
        shutil.copyfile(folder / change, folder / f"{graph}.onnx")
    else:
        _another_graph(folder, graph, change)
    _reseal(folder)
    load_bundle(folder)  # every hash matches: only the graph itself can tell
    error = _one_line_bundle_error(lambda: _open(folder), f"{graph}: {change}")
    assert message in error and str(folder / f"{graph}.onnx") in error, error


def test_a_swapped_graph_is_rc_2_and_one_line_for_run(folder: Path, capsys) -> None:
    from media import sample_video

    shutil.copyfile(folder / "write.onnx", folder / "read.onnx")
    shutil.copyfile(folder / "write.onnx", folder / "step.onnx")
    _reseal(folder)
    argv = ["run", "--bundle", str(folder), "--source", str(sample_video("bikes.mp4")), "--max-frames", "2"]
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vismem run: error: ") and "read.onnx" in lines[0], lines


# --------------------------------------------------------------------------- the seeded fuzz test

#: Fields the runtime reads, by kind, and values each kind must refuse.
INTEGERS = (
    "input/width",
    "input/height",
    "feature/channels",
    "feature/height",
    "feature/width",
    "memory/size",
    "memory/score/cells",
    "portability/ir_version",
)
RATES = ("memory/reading_rate", "memory/writing_rate")
FRACTIONS = (
    "memory/score/event_threshold",
    "portability/golden/tolerance",
    "portability/golden/sequence_tolerance",
)
TRIPLES = ("input/mean", "input/std")
ENUMS = (
    "format",
    "input/channel_order",
    "input/resize",
    "memory/read",
    "memory/write",
    "memory/representation",
    "memory/score/mode",
    "portability/golden/file",
)
SECTIONS = (
    "input",
    "feature",
    "memory",
    "memory/score",
    "portability",
    "portability/golden",
    "graphs",
    "files",
    "graphs/encoder",
    "graphs/read",
    "graphs/write",
    "graphs/step",
)
GRAPHS = (
    "encoder",
    "read",
    "write",
    "step",
    "apply_write",
    "read_matmul",
    "write_matmul",
    "step_matmul",
    "apply_write_matmul",
)
LOWERED_GRAPHS = GRAPHS[1:]
TYPE_SWAPS = ("5", None, True, [], {}, [[0.5], [0.5], [0.5]])


def _candidates(manifest: dict[str, Any]) -> list[tuple[str, str, Any]]:
    """(what, path, value): every change the schema must refuse."""
    out: list[tuple[str, str, Any]] = []

    def add(path: str, *values: Any) -> None:
        out.extend((f"{path} = {value!r:.60}", path, value) for value in values)

    for path in INTEGERS:
        add(path, *TYPE_SWAPS, 1.5, 8.0, 0, -3, 10**12, 2**63, NAN, INF)
    for path in RATES:
        add(path, *TYPE_SWAPS, NAN, INF, -INF, 1e300, 1e39, -5.0, 0.0, 1e-300, 1e6)
    for path in FRACTIONS:
        add(path, *TYPE_SWAPS, NAN, INF, -INF, 0.0, -0.5, 5.0, 1e300)
    for path in TRIPLES:
        add(path, *TYPE_SWAPS, [NAN] * 3, [INF] * 3, ["a"] * 3, [None] * 3, [0.5] * 2, [0.5] * 4)
        add(path, [1e300] * 3, [-1.0] * 3, [0.0, 0.5, 0.5] if path == "input/std" else [7.0] * 3)
    for path in ENUMS:
        add(path, 3, None, [], "", "INTER_MAX" if path == "input/resize" else "something-else")
    add("format_version", 4, 9, "8", 8.0, None, True)
    add("memory/score/border", *TYPE_SWAPS, 1.5, -1, 2, 10**12, NAN, INF)
    add("input/exposure", 3, None, [], "", "auto")
    add("input/exposure_target", *TYPE_SWAPS, NAN, INF, 0.0, -0.5, 1.5)
    for graph in LOWERED_GRAPHS:  # the lowering and dtype a memory graph declares are its own
        add(f"graphs/{graph}/lowering", None, "fft", "op" if graph.endswith("_matmul") else "matmul")
        add(f"graphs/{graph}/dtype", None, "float16", "float64" if graph.endswith("_matmul") else "float32")
    for lowering in ("op", "matmul"):
        add(f"portability/lowerings/{lowering}/tolerance", None, "1e-5", NAN, 0.0, 1.0, -1e-5)
        add(f"portability/lowerings/{lowering}/dtype", None, "float16")
    add("memory/usage", "true", 1, None, [])
    add("portability/onnxruntime_tested", ["1.16.3"], "1.16.3", [1, 2], None, ["a", "b"], [])
    for path in SECTIONS:
        add(path, [], "x", None, 1)
    for graph in GRAPHS:
        add(f"graphs/{graph}/file", None, 1, "/etc/passwd", "../read.onnx", "missing.onnx", "")
        add(
            f"graphs/{graph}/inputs",
            None,
            "feature",
            [1, 2],
            [],
            [*manifest["graphs"][graph]["inputs"], "extra"],
        )
        add(f"graphs/{graph}/outputs", None, manifest["graphs"][graph]["outputs"][:-1])
    add("graphs/decoder", "decoder.onnx", [], {"inputs": ["feature"]}, {"file": 3})
    add("files/read.onnx", None, 3, "abc", "0" * 64, "A" * 64)
    for section in ("input", "feature", "memory", "memory/score", "portability", "portability/golden"):
        add(f"{section}/writting_rate", 5.0)  # a field no vismem knows: a typo, not a setting
    required = [
        *INTEGERS,
        *RATES,
        *FRACTIONS,
        *TRIPLES,
        *ENUMS,
        *SECTIONS,
        "format_version",
        "input/exposure",  # required from format 7 on
        "input/exposure_target",
        "memory/score/border",  # required from format 8 on
        "memory/usage",
        "portability/onnxruntime_tested",
        *(f"graphs/{graph}/{key}" for graph in GRAPHS for key in ("file", "inputs", "outputs")),
        *(f"graphs/{graph}/{key}" for graph in LOWERED_GRAPHS for key in ("lowering", "dtype")),
        "portability/lowerings",
        *(
            f"portability/lowerings/{lowering}/{key}"
            for lowering in ("op", "matmul")
            for key in ("dtype", "tolerance", "sequence_tolerance")
        ),
        "files/read.onnx",
    ]
    out.extend((f"{path} deleted", path, _DELETE) for path in required)
    read, write = manifest["graphs"]["read"], manifest["graphs"]["write"]
    out.append(("graphs read and write swapped", "graphs/read", write))
    out.append(("graphs read and write swapped", "graphs/write", read))
    return out


def test_every_manifest_fault_is_one_bundle_error_line(folder: Path) -> None:
    """Every single fault, then seeded random pairs of them: always one BundleError line, no traceback."""
    manifest = _manifest(folder)
    candidates = _candidates(manifest)
    rng = np.random.default_rng(SEED)
    cases = [(what, [(path, value)]) for what, path, value in candidates]
    for _ in range(60):
        first, second = (candidates[int(i)] for i in rng.choice(len(candidates), 2, replace=False))
        cases.append((f"{first[0]} and {second[0]}", [first[1:], second[1:]]))
    assert len(cases) >= 200
    for what, changes in cases:
        changed = manifest
        for path, value in changes:
            try:
                changed = _set(changed, path, value)
            except (KeyError, TypeError):
                pass  # the first change removed what the second would edit
        _write(folder, changed)
        _one_line_bundle_error(lambda: load_bundle(folder), what)
    _write(folder, manifest)
    load_bundle(folder)  # the untouched manifest still loads


def test_fields_the_runtime_does_not_read_are_carried_along(folder: Path) -> None:
    """Informational fields may go; graphs and top-level fields a later vismem adds are kept."""
    manifest = _manifest(folder)
    for path in ("created", "vismem_version", "backbone", "parity", "opset", "input/layout"):
        manifest = _set(manifest, path, _DELETE)
    manifest["graphs"]["encoder"]["operators"] = {}
    manifest["future"] = {"anything": [1, 2]}
    manifest["graphs"]["decoder"] = {"file": "encoder.onnx", "inputs": ["feature"], "outputs": ["image"]}
    _write(folder, manifest)
    bundle = load_bundle(folder)
    assert bundle.manifest["future"] == {"anything": [1, 2]} and bundle.has_graph("decoder")
