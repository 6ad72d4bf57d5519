"""Parity of the exported graphs with PyTorch, checked at every export before a bundle is written.

- Encoder: onnxruntime vs the torch encoder on random inputs and on real frames.
- Memory: a 50-frame online loop (read, score, write) through the runtime's ``MemoryEngine``
  on the exported graphs (read + write with the memory on the host, and the fused step with the
  memory device-resident, the ``apply_write`` graph scattering the written cubes), in each DFT
  lowering (the matmul lowering's float32 held to the same bounds, reported in
  ``ParityReport.matmul``) vs ``vismem.models.memory.VisualMemory``,
  fed the same features, the reference stepping from the graphs' state at every frame: |score
  difference|, memory and usage relative error, argmax shifts. The free-running divergence is
  reported beside them.

Argmax shifts are compared exactly, except where the reference's two candidate correlation
values are closer than float32 can tell apart (a genuine near-tie; both choices are correct).
Such frames are counted in the report and their scores are left out of the score bound.
The usage correction (eq. writing-update) has a discontinuity of the same kind: whether
w_i < u_i decides between writing into that cube or spreading the write over the others. Both
sides decide it on the complements 1 - w_i and 1 - u_i, which keep their relative precision as
w and u approach 1; frames where those are closer than float32 can tell (relative) are counted
as usage near-ties, and there the graphs' write must match the reference's write with either
outcome of that branch.

- Apply-write: the ``apply_write`` graph of each lowering against numpy's index assignment on
  random memories, for none, one, some and all cubes written: bit for bit (it only moves values).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from vismem.models.memory import (
    MemoryConfig,
    VisualMemory,
    addressing_weights,
    cross_correlation,
    cube_cosine,
    usage_corrected,
)
from vismem.runtime.bundle import APPLY_WRITE, DFT_LOWERINGS, Bundle, graph_name
from vismem.runtime.engine import MemoryEngine, open_session
from vismem.runtime.inference import FeatureExtractor
from vismem.runtime.state import MemoryState

SCORE_TOLERANCE = 1e-4
LOOP_FRAMES = 50  # the online loop checked at export, recorded as the golden sequence too
MEMORY_TOLERANCE = 1e-3
ENCODER_TOLERANCE = 1e-3  # max |difference| relative to max |reference feature|
#: Relative gap between two correlation peaks below which the argmax is a float32 coin toss.
TIE_TOLERANCE = 1e-5
#: Relative gap of 1 - w_i and 1 - u_i below which the usage correction's branch is a float32 coin toss.
USAGE_TIE_TOLERANCE = 1e-5


@dataclass
class ParityReport:
    """The numbers that go into the manifest; ``passed`` says whether all bounds hold."""

    encoder_max_abs_diff: float = 0.0
    encoder_max_rel_diff: float = 0.0
    encoder_min_cosine: float = 1.0
    encoder_inputs: int = 0
    loop_frames: int = 0
    score_max_abs_diff: float = 0.0
    memory_max_rel_error: float = 0.0
    usage_max_abs_error: float = 0.0
    shift_mismatches: int = 0
    shift_near_ties: int = 0
    usage_near_ties: int = 0
    free_running_score_max_abs_diff: float = 0.0
    free_running_memory_rel_error: float = 0.0
    #: Values of the apply_write graph's output that differ from numpy's index assignment (must be 0).
    apply_write_mismatches: int = 0
    #: The matmul lowering's memory loop (its own report, same bounds); None before it ran.
    matmul: ParityReport | None = None
    tolerances: dict = field(
        default_factory=lambda: {
            "score_abs": SCORE_TOLERANCE,
            "memory_rel": MEMORY_TOLERANCE,
            "encoder_rel": ENCODER_TOLERANCE,
            "shift_tie_rel": TIE_TOLERANCE,
            "usage_tie_rel": USAGE_TIE_TOLERANCE,
        }
    )

    @property
    def failures(self) -> list[str]:
        problems = []
        if self.encoder_max_rel_diff > ENCODER_TOLERANCE:
            problems.append(
                f"encoder differs by {self.encoder_max_rel_diff:.2e} (relative) > {ENCODER_TOLERANCE:g}"
            )
        if self.score_max_abs_diff > SCORE_TOLERANCE:
            problems.append(f"score differs by {self.score_max_abs_diff:.2e} > {SCORE_TOLERANCE:g}")
        if self.memory_max_rel_error > MEMORY_TOLERANCE:
            problems.append(f"memory relative error {self.memory_max_rel_error:.2e} > {MEMORY_TOLERANCE:g}")
        if self.shift_mismatches:
            problems.append(f"{self.shift_mismatches} argmax shifts differ")
        if self.apply_write_mismatches:
            problems.append(f"apply_write changes {self.apply_write_mismatches} values it should copy")
        if self.matmul is not None:
            problems += [f"matmul lowering: {problem}" for problem in self.matmul.failures]
        return problems

    @property
    def passed(self) -> bool:
        return not self.failures

    def as_dict(self) -> dict:
        record = {**asdict(self), "passed": self.passed}
        if self.matmul is not None:
            record["matmul"] = {key: record["matmul"][key] for key in LOOP_FIELDS}
        return record


#: The fields of a memory-loop check (what the matmul lowering's report keeps).
LOOP_FIELDS = (
    "loop_frames",
    "score_max_abs_diff",
    "memory_max_rel_error",
    "usage_max_abs_error",
    "shift_mismatches",
    "shift_near_ties",
    "usage_near_ties",
    "free_running_score_max_abs_diff",
    "free_running_memory_rel_error",
    "apply_write_mismatches",
)


def check_encoder(
    encoder: nn.Module, extractor: FeatureExtractor, images: list[np.ndarray], report: ParityReport
) -> None:
    """Compare torch and onnxruntime features on the given preprocessed images (1, 3, H, W)."""
    for image in images:
        with torch.no_grad():
            expected = encoder(torch.from_numpy(image)).numpy()
        got = extractor.encode(image)
        difference = float(np.abs(got - expected).max())
        scale = float(np.abs(expected).max()) or 1.0
        cosine = float(
            np.dot(got.ravel(), expected.ravel()) / (np.linalg.norm(got) * np.linalg.norm(expected) + 1e-30)
        )
        report.encoder_max_abs_diff = max(report.encoder_max_abs_diff, difference)
        report.encoder_max_rel_diff = max(report.encoder_max_rel_diff, difference / scale)
        report.encoder_min_cosine = min(report.encoder_min_cosine, cosine)
        report.encoder_inputs += 1


def _relative_error(got: np.ndarray, expected: np.ndarray) -> float:
    return float(np.linalg.norm(got - expected) / max(np.linalg.norm(expected), 1e-30))


def _reference(bundle: Bundle, config: MemoryConfig, state: MemoryState) -> VisualMemory:
    memory = VisualMemory(bundle.feature_shape, config)
    _assign(memory, state)
    return memory


def _assign(memory: VisualMemory, state: MemoryState) -> None:
    memory.assign(torch.from_numpy(state.memory), usage_complement=torch.from_numpy(state.usage_complement))


def _write_with_flipped_branch(
    reference: VisualMemory,
    x: torch.Tensor,
    plain: tuple[torch.Tensor, torch.Tensor],
    ambiguous: torch.Tensor,
) -> tuple[np.ndarray, np.ndarray]:
    """The reference's write of x had the ambiguous w_i < u_i comparisons gone the other way."""
    unused = reference.usage_complement
    weights, complement = usage_corrected(*plain, unused, flipped=ambiguous)
    memory = complement[:, None, None, None] * reference.memory + weights[:, None, None, None] * x
    return memory.numpy(), (1.0 - complement * unused).numpy()


def check_memory_loop(
    bundle: Bundle,
    config: MemoryConfig,
    state: MemoryState,
    features: list[np.ndarray],
    report: ParityReport,
    fused: bool = False,
    lowering: str = "op",
    resident: str = "host",
) -> None:
    """Run the online loop on both implementations from ``state`` and record the differences.

    ``lowering`` chooses the graphs (``vismem.runtime.bundle.DFT_LOWERINGS``), ``resident`` where
    the engine keeps the memory (``vismem.runtime.engine.RESIDENCIES``).

    Each frame starts the reference from the graphs' current state, so the bounds measure what
    the graphs compute per frame. Left to run freely, two float32 implementations drift apart
    wherever the tangent makes the writing vector ill-conditioned (two cubes with cos ~ 0.999
    swap the write on a rounding difference); that drift is reported, not bounded.
    """
    reference = _reference(bundle, config, state)
    free_running = _reference(bundle, config, state)
    engine = MemoryEngine(bundle, state, dft=lowering, resident=resident)
    # The graphs' spatial state (an inverse DFT of the whole memory, the loop's largest cost at
    # large N) is taken once per frame, after the write: it is where the next frame starts.
    current = engine.state()
    for feature in features:
        x = torch.from_numpy(feature[0])
        _assign(reference, current)
        # What the read sees, before the write.
        correlation = cross_correlation(x, reference.memory).flatten(1)
        alternative = _flipped_usage_write(reference, config, x)
        expected = reference.observe(x)
        free_score = free_running.observe(x).score
        if fused:
            got = engine.observe(feature)
        else:
            got = engine.read(feature)
            engine.write(feature)
        report.loop_frames += 1
        _compare_reads(report, got, expected, correlation, bundle.feature_shape[2])
        current = engine.state()
        _compare_states(report, current, reference, free_running, alternative)
        report.free_running_score_max_abs_diff = max(
            report.free_running_score_max_abs_diff, abs(got.score - float(free_score))
        )


def _flipped_usage_write(
    reference: VisualMemory, config: MemoryConfig, x: torch.Tensor
) -> tuple[np.ndarray, np.ndarray] | None:
    """The write with its near-tied w_i < u_i comparisons flipped, if any can flip (else None)."""
    plain = addressing_weights(cube_cosine(x, reference.memory), config.writing_rate, config.tangent_write)
    plain = (plain[0].float(), plain[1].float())
    # Only a branch whose two outcomes differ (w_i u_i not negligible) can flip the write.
    unused = reference.usage_complement
    gap = (plain[1] - unused).abs() / torch.maximum(plain[1], unused).clamp_min(1e-30)
    ambiguous = (gap <= USAGE_TIE_TOLERANCE) & (plain[0] * (1.0 - unused) > 1e-3)
    if config.use_usage and bool(ambiguous.any()):
        return _write_with_flipped_branch(reference, x, plain, ambiguous)
    return None


def _compare_reads(report: ParityReport, got, expected, correlation: torch.Tensor, width: int) -> None:
    """Shifts must agree, unless the two maximisers are tied to float32 rounding; then the scores."""
    mismatch = np.flatnonzero((got.shifts != expected.shifts.numpy()).any(axis=1))
    tied = True
    for cube in mismatch:
        mine = int(got.shifts[cube, 0]) * width + int(got.shifts[cube, 1])
        peak = correlation[cube].abs().max().clamp_min(1e-30)
        gap = float((correlation[cube].max() - correlation[cube, mine]) / peak)
        tied = tied and gap <= TIE_TOLERANCE
    if len(mismatch) and tied:
        report.shift_near_ties += 1
    elif len(mismatch):
        report.shift_mismatches += 1
    else:
        report.score_max_abs_diff = max(report.score_max_abs_diff, abs(got.score - float(expected.score)))


def _compare_states(
    report: ParityReport,
    current: MemoryState,
    reference: VisualMemory,
    free_running: VisualMemory,
    alternative: tuple[np.ndarray, np.ndarray] | None,
) -> None:
    """The graphs' memory and usage after the write against the reference's (or its flipped write)."""
    memory_error = _relative_error(current.memory, reference.memory.numpy())
    usage_error = float(np.abs(current.usage - reference.usage.numpy()).max())
    if alternative is not None:
        report.usage_near_ties += 1
        other_memory, other_usage = alternative
        memory_error = min(memory_error, _relative_error(current.memory, other_memory))
        usage_error = min(usage_error, float(np.abs(current.usage - other_usage).max()))
    report.memory_max_rel_error = max(report.memory_max_rel_error, memory_error)
    report.usage_max_abs_error = max(report.usage_max_abs_error, usage_error)
    report.free_running_memory_rel_error = max(
        report.free_running_memory_rel_error, _relative_error(current.memory, free_running.memory.numpy())
    )


def check_apply_write(bundle: Bundle, lowering: str, report: ParityReport, seed: int = 0) -> None:
    """The apply_write graph against numpy's ``memory[:, cubes] = spectra`` (and cells), exactly."""
    session = open_session(
        bundle.graph_path(graph_name(APPLY_WRITE, lowering)), ["CPUExecutionProvider"], None
    )
    rng = np.random.default_rng(seed)
    channels, height, width = bundle.feature_shape
    size, frequencies = bundle.memory.size, height * (width // 2 + 1)
    dtype = np.dtype(DFT_LOWERINGS[lowering])
    cells = (size, height * width, bundle.memory.cells_channels(channels))
    for count in (0, 1, max(1, size // 3), size):
        cubes = np.sort(rng.choice(size, count, replace=False)).astype(np.int64)
        feeds = {
            "memory_spectrum": rng.standard_normal((frequencies, size, 2 * channels)).astype(dtype),
            "written_cubes": cubes,
            "written_spectra": rng.standard_normal((frequencies, count, 2 * channels)).astype(dtype),
        }
        expected = [feeds["memory_spectrum"].copy()]
        expected[0][:, cubes] = feeds["written_spectra"]
        if bundle.memory.score == "nearest_cell":
            feeds["memory_cells"] = rng.standard_normal(cells).astype(np.float32)
            feeds["written_cells"] = rng.standard_normal((count, *cells[1:])).astype(np.float32)
            expected.append(feeds["memory_cells"].copy())
            expected[1][cubes] = feeds["written_cells"]
        got = session.run(None, {arg.name: feeds[arg.name] for arg in session.get_inputs()})
        report.apply_write_mismatches += sum(int(np.sum(a != b)) for a, b in zip(got, expected))


def pan_sequence(images_bgr: list[np.ndarray], frames: int) -> list[np.ndarray]:
    """A camera pan over real photos: sliding crops, one photo after another (hard cuts between them).

    Correlated like real footage (each frame shifts the previous one), with scene changes.
    """
    per_image = max(1, frames // max(1, len(images_bgr)))
    sequence: list[np.ndarray] = []
    for image in images_bgr:
        height, width = image.shape[:2]
        crop_w, crop_h = int(width * 0.7), int(height * 0.7)
        for step in range(per_image):
            if len(sequence) == frames:
                break
            left = int((width - crop_w) * step / max(1, per_image - 1))
            top = int((height - crop_h) * (0.5 + 0.5 * np.sin(step / 5.0)) / 2)
            sequence.append(image[top : top + crop_h, left : left + crop_w])
    while len(sequence) < frames:
        sequence.append(sequence[len(sequence) % len(sequence)])
    return [np.ascontiguousarray(frame) for frame in sequence[:frames]]


def run_parity(
    bundle: Bundle,
    encoder: nn.Module,
    config: MemoryConfig,
    state: MemoryState,
    real_frames_bgr: list[np.ndarray],
    loop_frames: int = LOOP_FRAMES,
    seed: int = 0,
) -> tuple[ParityReport, np.ndarray]:
    """All parity checks for a freshly exported (not yet published) bundle folder.

    Returns the report and the online loop's features (F, 1, C, h, w), which the export also
    records as the golden sequence.
    """
    report = ParityReport()
    extractor = FeatureExtractor(bundle)
    rng = np.random.default_rng(seed)
    shape = (1, 3, bundle.input.height, bundle.input.width)
    random_images = [rng.standard_normal(shape).astype(np.float32) for _ in range(2)]
    real_images = [extractor.preprocess(frame).copy() for frame in real_frames_bgr]  # the buffer is reused
    check_encoder(encoder, extractor, random_images + real_images, report)
    frames = pan_sequence(real_frames_bgr, loop_frames)
    features = np.stack([extractor.extract(frame) for frame in frames])
    report.matmul = ParityReport()
    for lowering, loop_report in (("op", report), ("matmul", report.matmul)):
        check_apply_write(bundle, lowering, loop_report, seed)
        for fused, resident in ((False, "host"), (True, "device")):
            check_memory_loop(bundle, config, state, list(features), loop_report, fused, lowering, resident)
    return report, features
