"""Golden records: what the exporting machine's onnxruntime computed, for any device to reproduce.

At export the bundle records one preprocessed image and a short online sequence of real
features with every graph's outputs (``golden.npz``). ``vismem check`` runs the same inputs
through the graphs with the installed onnxruntime and execution provider and compares: float
outputs within a relative tolerance of their scale (``TOLERANCE`` for each graph on recorded
inputs, ``SEQUENCE_TOLERANCE`` for the scores of the free-running sequence), integer outputs
(argmax shifts of the cubes that take part in both read-outs, the cubes a write rewrites) equal.
It is the first command to run on a drone after copying a bundle: a device that passes computes
what the export computed. The memory graphs are recorded in every DFT lowering (keys named by
the bundle's graph, ``read/...`` and ``read_matmul/...``); a check runs the lowering its
execution provider would run (``vismem.runtime.engine.resolve_lowering``), held to that
lowering's tolerances from the manifest.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field

import numpy as np
import onnxruntime as ort

from vismem.core.errors import BundleError
from vismem.runtime.bundle import DFT_LOWERINGS, GOLDEN, MEMORY_GRAPHS, NEGLIGIBLE_WEIGHT, Bundle, graph_name
from vismem.runtime.engine import MemoryEngine, resolve_lowering, resolve_providers
from vismem.runtime.inference import FeatureExtractor

#: Relative deviation (max |got - recorded| / max |recorded|) a device may show on a graph's float
#: outputs for recorded inputs (measured: <= 2e-7 on onnxruntime 1.16-1.32).
TOLERANCE = 1e-5
#: The same for the scores of the 50-frame free-running sequence, where each frame starts from
#: the state the device itself computed: a 1e-7 difference in a kernel grows where two cubes
#: compete, as the float64 equations do under 1e-7 feature noise (1.3e-4 on bikes.mp4); measured
#: 2.1e-5 between onnxruntime 1.16-1.18 and 1.32, far below the 1e-3 an event could notice.
SEQUENCE_TOLERANCE = 1e-4
#: The float32 matmul lowering on another execution provider than the one that recorded it: measured
#: OpenVINO 1.24.1 against the CPU provider's records, <= 3e-6 on recorded inputs; on the
#: free-running sequence's score maps 1.2e-3 for a 128 px bundle and 3.5e-3 for the default bundle
#: (float32 rounding grown where cubes compete; the lowering itself is within 2e-2 of the float64
#: equations on real clips, docs/results.md section 3).
MATMUL_TOLERANCE = 1e-4
MATMUL_SEQUENCE_TOLERANCE = 1e-2
#: lowering -> (tolerance, sequence_tolerance), written into the manifest's portability block.
LOWERING_TOLERANCES = {
    "op": (TOLERANCE, SEQUENCE_TOLERANCE),
    "matmul": (MATMUL_TOLERANCE, MATMUL_SEQUENCE_TOLERANCE),
}
#: The encoder's limit when it runs in FP16 on TensorRT (``vismem check --fp16``): FP16 keeps 11
#: significant bits (a relative 4.9e-4 per rounding), grown through the encoder's layers; the memory's
#: cosine similarities are what a feature error of this size moves. A bound, not yet a measurement.
FP16_ENCODER_TOLERANCE = 1e-2
#: The shift the sequence records for a cube outside the read-out (reading weight <= NEGLIGIBLE_WEIGHT).
INACTIVE = -1
#: Too large to keep (every cube of a dense first write): checked through the norms they give
#: (``new_memory_sqnorm``) and the frames after them.
UNRECORDED = ("written_spectra", "written_cells")


def record(bundle: Bundle, frame_bgr: np.ndarray, features: np.ndarray) -> dict[str, np.ndarray]:
    """Run every graph on the golden inputs with this onnxruntime; the arrays ``golden.npz`` holds.

    The encoder's input is ``frame_bgr`` (BGR uint8 (H, W, 3)) preprocessed; ``features`` (F, 1,
    C, h, w) are the online sequence the memory graphs run on.
    """
    extractor = FeatureExtractor(bundle)
    image = extractor.preprocess(frame_bgr).copy()
    arrays = {"image": image, "encoder/feature": extractor.encode(image), "features": features}
    for lowering in DFT_LOWERINGS:
        arrays.update(_memory_outputs(bundle, features, lowering=lowering))
    return arrays


def _memory_outputs(
    bundle: Bundle, features: np.ndarray, providers: list[str] | None = None, lowering: str = "op"
) -> dict[str, np.ndarray]:
    """Single read and write shots from the initial memory, then the free-running online sequence.

    Over the sequence only what the loop reports is kept (scores, score maps, the shifts of the
    cubes in the read-out): where two cubes compete the addressing weights move 10^2 times more
    than the scores. The single write shot checks the written cubes exactly.
    """
    engine = MemoryEngine(bundle, bundle.initial_state(), providers, dft=lowering)
    outputs: dict[str, np.ndarray] = {}
    for graph in ("read", "write"):  # single shots from the initial memory
        for name, value in engine.run_graph(graph, features[0]).items():
            if name not in UNRECORDED:
                outputs[f"{graph_name(graph, lowering)}/{name}"] = value
    steps: dict[str, list[np.ndarray]] = {"score": [], "score_map": [], "shifts": []}
    for feature in features:
        read = engine.observe(feature)
        steps["score"].append(np.float32(read.score))
        steps["score_map"].append(read.score_map)
        # Shifts matter only for the cubes in the read-out; elsewhere a near-tie may go either way.
        steps["shifts"].append(np.where((read.weights > NEGLIGIBLE_WEIGHT)[:, None], read.shifts, INACTIVE))
    step = graph_name("step", lowering)
    outputs.update({f"{step}/{name}": np.stack(values) for name, values in steps.items()})
    return outputs


@dataclass
class CheckReport:
    """The outcome of ``vismem check``: per-output deviations and the software they came from."""

    deviations: dict[str, float] = field(default_factory=dict)  # float outputs: relative deviation
    limits: dict[str, float] = field(default_factory=dict)  # the tolerance each of them is held to
    mismatches: list[str] = field(default_factory=list)  # integer outputs that differ
    versions: dict[str, str] = field(default_factory=dict)
    providers: list[str] = field(default_factory=list)
    lowering: str = "op"  # the memory graphs' DFT lowering that was checked

    @property
    def failures(self) -> list[str]:
        over = [
            f"{name}: {value:.1e} > {self.limits[name]:g}"
            for name, value in self.deviations.items()
            if not value <= self.limits[name]
        ]
        return over + self.mismatches

    @property
    def passed(self) -> bool:
        return not self.failures

    @property
    def max_deviation(self) -> float:
        return max(self.deviations.values(), default=0.0)


def software_versions() -> dict[str, str]:
    """The onnxruntime, numpy and Python that compute here, and the CPU architecture."""
    return {
        "onnxruntime": ort.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }


def check(
    bundle: Bundle,
    providers: list[str] | None = None,
    tolerance: float | None = None,
    sequence_tolerance: float | None = None,
    dft: str | None = None,
    fp16: bool = False,
) -> CheckReport:
    """Reproduce the bundle's golden records here, to the tolerances its manifest records unless given.

    The encoder and the memory graphs of one lowering (``dft``: op, matmul or auto) are checked;
    ``fp16``: the encoder's TensorRT engine in FP16, held to ``FP16_ENCODER_TOLERANCE``.
    """
    lowering = resolve_lowering(dft, resolve_providers(providers))
    memory_tolerance, memory_sequence_tolerance = bundle.portability.tolerances(lowering)
    limits = {
        "encoder": (FP16_ENCODER_TOLERANCE if fp16 else bundle.portability.tolerance)
        if tolerance is None
        else tolerance,
        "graph": memory_tolerance if tolerance is None else tolerance,
        "sequence": memory_sequence_tolerance if sequence_tolerance is None else sequence_tolerance,
    }
    path = bundle.path / GOLDEN
    try:
        with np.load(path, allow_pickle=False) as archive:
            golden = {name: archive[name] for name in archive.files}
    except (OSError, ValueError) as error:
        raise BundleError(f"{path}: unreadable golden records ({error})") from None
    extractor = FeatureExtractor(bundle, providers, fp16=fp16)
    got = {
        "encoder/feature": extractor.encode(golden["image"]),
        **_memory_outputs(bundle, golden["features"], providers, lowering),
    }
    checked = {"encoder", *(graph_name(graph, lowering) for graph in MEMORY_GRAPHS)}
    report = CheckReport(versions=software_versions(), providers=extractor.providers, lowering=lowering)
    for name, expected in sorted(golden.items()):
        graph = name.split("/")[0]
        if name in ("image", "features") or graph not in checked:
            continue
        actual = got.get(name)
        if name == f"{graph_name('step', lowering)}/shifts":
            actual, expected = _in_both_read_outs(actual, expected)
        _compare(report, name, actual, expected)
        if name in report.deviations:
            kind = (
                "encoder"
                if graph == "encoder"
                else "sequence"
                if graph == graph_name("step", lowering)
                else "graph"
            )
            report.limits[name] = limits[kind]
    return report


def _in_both_read_outs(
    actual: np.ndarray | None, expected: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray]:
    """The sequence's shifts with every cube outside either read-out marked INACTIVE in both: a cube
    at the edge (weight ~ 2^-24) may be in one device's read-out and not the other's, and contributes
    nothing to either. Shapes that differ are left for ``_compare`` to report."""
    if actual is None or actual.shape != expected.shape:
        return actual, expected
    outside = (actual == INACTIVE) | (expected == INACTIVE)
    return np.where(outside, INACTIVE, actual), np.where(outside, INACTIVE, expected)


def _compare(report: CheckReport, name: str, actual: np.ndarray | None, expected: np.ndarray) -> None:
    """One recorded output: integers equal, floats as their deviation relative to their scale."""
    if actual is None or actual.shape != expected.shape:
        report.mismatches.append(
            f"{name}: shape {None if actual is None else actual.shape}, recorded {expected.shape}"
        )
    elif expected.dtype.kind in "biu":
        if not np.array_equal(actual, expected):
            report.mismatches.append(
                f"{name}: {int(np.sum(actual != expected))} of {expected.size} values differ"
            )
    else:
        scale = max(float(np.abs(expected).max(initial=0.0)), 1e-12)
        report.deviations[name] = float(np.abs(actual.astype(np.float64) - expected).max(initial=0.0) / scale)
