"""Short-term learning (paper section V-B): write known-uninteresting images into the memory.

Before a mission the operator usually knows what is *not* interesting (the hangar, the
corridor, the orchard rows). Short-term learning writes those images into the visual memory
through the bundle's exported graphs - nothing is trained, the encoder stays frozen and the
memory has no learnable parameters - so the online loop (``vismem run --state FILE``) starts
from a memory to which these scenes are already familiar, i.e. scored low.

The procedure (docs/design.md section 2), per epoch:

1. **write** every image's feature ``x`` into the memory (the ``write`` graph), in order;
2. **read** every image back (the ``read`` graph) from the memory as the epoch left it, giving the
   recalled feature ``f`` and its score.

The memory this returns is the one the mission starts from, so the error is how *that* memory
recalls each learned image, not the read straight after each write. Footage is runs of alike
frames: each goes to the cube its predecessor went to and replaces most of it (the tangent write
is sparse), so a read straight after each write recalls every frame perfectly while the end of
the epoch may have lost the early frames of a run, and learning judged that way stops too soon
(docs/results.md section 4 has the README demo's case, and why the order stays the footage's).

The epoch's **read-back error** is a relative mean squared error::

    error = mean_i ||x_i - f_i||^2 / mean_i ||x_i||^2

(mean over the learned images of the MSE between ``x`` and ``f``, divided by the mean of
``x^2`` over the same images). It is scale-free - 0 is perfect recall, 1 is as large as the
features themselves, whatever the backbone's feature magnitude - and, because the features
do not change between epochs, the denominator is a constant: stopping on it is stopping on the
plain MSE the paper uses. Dividing the sums rather than averaging per-image ratios keeps a
black frame (``x = 0``, tunnel lights off) from blowing it up. The paper measures the error
after the decoder, in image space; vismem's bundles carry no decoder graph, so the error is
measured in feature space, on the decoder's input - the same quantity the interest score is
computed on. (A bundle manifest may list a ``decoder`` graph; the runtime carries it along
unused, and the error here stays in feature space either way.) The epoch's mean interest
score of the read-backs is tracked too.

Learning stops when the error has not improved for ``patience`` epochs (3 in the paper) or
at ``max_epochs``. "Improved" means lower than the best so far by more than a relative
``tolerance`` (1e-6) and an absolute ``floor`` (1e-10: below that the recall is perfect to
float32 precision and changes are rounding noise).

The error is not monotone in the epochs - a write can move a cube that another image relied
on - so the memory is snapshotted (``MemoryEngine.state()``) whenever an epoch sets a new best,
and at the end the engine is loaded with the state at the end of the **best** epoch, not the last
one. The result - what ``memory.state()`` returns afterwards and ``vismem learn`` saves - is
therefore the memory that recalled the images best.

**Holdout and calibration.** ``vismem learn`` holds out the last part of the frames it is given
(``split_holdout``, :data:`DEFAULT_HOLDOUT` of them), learns on the rest, then runs the held-out
frames through the online step exactly as the loop would (read, score, then write, one frame at
a time, in order) and records how they scored - the raw scores and the event
signal's distribution, a :class:`~vismem.runtime.calibration.ScoreCalibration` - in the saved
state. ``vismem run`` derives its threshold from it (median + k x MAD), the same on every score
mode and scene. The held-out frames stay written into the memory, as a flight over them would
have left it. Before that, blocks of the same size before the last one are held out in turn
(``fold_blocks``, up to :data:`DEFAULT_FOLDS` blocks in all, as many as it takes to hold out
:data:`CALIBRATION_FRAMES`): for each, the frames before it are
learned, it is scored the same way and added to the calibration, and the memory goes back to
where it started, so the memory kept is the one a single holdout gives and the MAD is taken over
all the blocks.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from vismem.core.errors import SourceError, VismemError
from vismem.core.sources import open_source, source_kind
from vismem.runtime.bundle import Bundle
from vismem.runtime.calibration import ScoreCalibration
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.events import EventSignal
from vismem.runtime.inference import FeatureExtractor
from vismem.runtime.state import MemoryState

#: Relative improvement an epoch's error must beat the best by to count as an improvement.
TOLERANCE = 1e-6
#: Absolute improvement below which a change of the error is rounding noise.
FLOOR = 1e-10
#: The share of the frames given that ``vismem learn`` holds out for the calibration (the last ones).
DEFAULT_HOLDOUT = 0.2
#: Fewer held-out frames than this give no calibration (a median and MAD of a few frames say little).
MIN_HOLDOUT_FRAMES = 5
#: How many disjoint blocks of the holdout's size ``vismem learn`` holds out in turn (``fold_blocks``).
DEFAULT_FOLDS = 4
#: The held-out frames the blocks aim for: the MAD of one block of 20 varied far more from one draw of
#: a sequence to the next than that of 80 (docs/results.md section 4); a longer block needs fewer.
CALIBRATION_FRAMES = 80


class Progress(Protocol):
    def update(self, n: int = 1, **postfix: object) -> None: ...

    def close(self) -> None: ...


#: ``progress(total, label)`` -> a bar (e.g. :class:`vismem.core.progress.ProgressBar`).
ProgressFactory = Callable[[int | None, str], Progress]


@dataclass
class EpochResult:
    """One epoch of short-term learning (``epoch`` counts from 1)."""

    epoch: int
    error: float  # relative read-back MSE, see the module docstring
    score: float  # mean interest score of the read-backs
    best: bool  # this epoch set a new best error
    seconds: float


@dataclass
class LearnReport:
    """What a short-term learning run did; the engine holds the best epoch's memory."""

    epochs: int  # epochs run
    errors: list[float]  # read-back error per epoch
    scores: list[float]  # mean interest score per epoch
    best_epoch: int  # 1-based; the engine's memory is the state at the end of this epoch
    stopped_early: bool  # True: no improvement for `patience` epochs; False: the epoch limit
    images: int
    seconds: float  # learning (write + read) time
    encode_seconds: float = 0.0  # feature encoding time, if the caller fills it in
    max_epochs: int = 0
    patience: int = 0
    epoch_seconds: list[float] = field(default_factory=list)

    @property
    def best_error(self) -> float:
        return self.errors[self.best_epoch - 1]

    @property
    def reason(self) -> str:
        """Why learning stopped, in words."""
        if self.stopped_early:
            return f"early stop: no improvement for {self.patience} epoch{'s' if self.patience != 1 else ''}"
        return f"epoch limit ({self.max_epochs}) reached"


def _as_feature(feature: np.ndarray, shape: tuple[int, int, int], position: int) -> np.ndarray:
    array = np.asarray(feature, dtype=np.float32)
    if array.shape == shape:
        array = array[None]
    if array.shape != (1, *shape):
        expected = (1, *shape)
        raise VismemError(f"feature {position} has shape {array.shape}, the bundle's features are {expected}")
    return np.ascontiguousarray(array)


def improved(error: float, best: float, tolerance: float = TOLERANCE, floor: float = FLOOR) -> bool:
    """Whether ``error`` beats ``best`` by more than the relative tolerance and the absolute floor."""
    if not math.isfinite(best):
        return math.isfinite(error)
    return error < best - max(tolerance * abs(best), floor)


def short_term_learning(
    bundle: Bundle,
    memory: MemoryEngine,
    features: list[np.ndarray],
    max_epochs: int = 20,
    patience: int = 3,
    progress: ProgressFactory | None = None,
    *,
    on_epoch: Callable[[EpochResult], None] | None = None,
    tolerance: float = TOLERANCE,
    floor: float = FLOOR,
) -> LearnReport:
    """Write every feature, then read every one back, for epochs, until the read-back error stops
    improving.

    ``features`` are the frozen encoder's outputs, (1, C, h, w) or (C, h, w) each, in the order
    they are written. ``memory`` starts from whatever it holds (the bundle's initial memory or an
    earlier learned state) and ends holding the best epoch's memory (module docstring).
    ``progress(total, label)``, if given, makes one bar per epoch over its writes and reads;
    ``on_epoch`` is called after each epoch with its :class:`EpochResult` (the command line prints it).
    """
    if max_epochs < 1:
        raise VismemError(f"the epoch limit must be >= 1, got {max_epochs}")
    if patience < 1:
        raise VismemError(f"patience must be >= 1 epoch, got {patience}")
    if not features:
        raise VismemError("short-term learning needs at least one image")
    shape = tuple(bundle.feature_shape)
    batch = [_as_feature(feature, shape, position) for position, feature in enumerate(features)]
    # The denominator is the same every epoch: the features are fixed.
    energy = float(np.mean([np.mean(np.square(x, dtype=np.float64)) for x in batch]))
    energy = max(energy, 1e-30)

    start = time.perf_counter()
    report = LearnReport(
        epochs=0,
        errors=[],
        scores=[],
        best_epoch=0,
        stopped_early=False,
        images=len(batch),
        seconds=0.0,
        max_epochs=max_epochs,
        patience=patience,
    )
    best_error = math.inf
    best_state: MemoryState | None = None
    stale = 0
    for epoch in range(1, max_epochs + 1):
        epoch_start = time.perf_counter()
        # one bar step per write and per read
        bar = progress(2 * len(batch), f"epoch {epoch}/{max_epochs}") if progress is not None else None
        error, score = _epoch(memory, batch, energy, bar)
        if not math.isfinite(error):
            raise VismemError(
                f"epoch {epoch}: the read-back error is not finite ({error}); the memory diverged"
            )
        is_best = improved(error, best_error, tolerance, floor)
        if is_best:
            best_error, report.best_epoch, stale = error, epoch, 0
            best_state = memory.state()
        else:
            stale += 1
        report.errors.append(error)
        report.scores.append(score)
        report.epoch_seconds.append(time.perf_counter() - epoch_start)
        if on_epoch is not None:
            on_epoch(EpochResult(epoch, error, score, is_best, report.epoch_seconds[-1]))
        if stale >= patience:
            report.stopped_early = True
            break
    report.epochs = len(report.errors)
    if best_state is not None and report.best_epoch != report.epochs:
        memory.load(best_state)  # the memory at the end of the best epoch, not the last one
    report.seconds = time.perf_counter() - start
    return report


def _epoch(memory: MemoryEngine, batch: list[np.ndarray], energy: float, bar) -> tuple[float, float]:
    """One pass (module docstring): write each feature in order, then read each back from the memory
    as the pass left it; the relative read-back error and the mean score."""
    try:
        for x in batch:
            memory.write(x)
            if bar is not None:
                bar.update()
        squared = 0.0
        score_sum = 0.0
        for x in batch:
            recalled = memory.read(x)
            squared += float(np.mean(np.square(x - recalled.readout, dtype=np.float64)))
            score_sum += recalled.score
            if bar is not None:
                bar.update()
        error = squared / len(batch) / energy
        if bar is not None:
            bar.update(0, error=error)
    finally:
        if bar is not None:
            bar.close()
    return error, score_sum / len(batch)


def _expected_count(
    source, frame_range: tuple[int, int | None] | None, every: int, limit: int | None
) -> int | None:
    """How many images the source will give (for the progress bar), if it can be known."""
    total = len(source) if hasattr(source, "__len__") else getattr(source, "frame_count", 0)
    if not total:
        return limit
    start, stop = frame_range if frame_range is not None else (0, None)
    frames = max(0, min(total, stop if stop is not None else total) - start)
    count = -(-frames // every)
    return min(count, limit) if limit is not None else count


def encode_frames(
    bundle: Bundle,
    source_spec: str | int | os.PathLike,
    frame_range: tuple[int, int | None] | None = None,
    every: int = 1,
    extractor: FeatureExtractor | None = None,
    progress: ProgressFactory | None = None,
    *,
    limit: int | None = None,
) -> list[np.ndarray]:
    """The frozen encoder's feature (1, C, h, w) of every ``every``-th frame of a source.

    Each image is encoded once here and the features are kept in memory (C*h*w*4 bytes each,
    e.g. 20 KiB at 128 px), since learning writes them again every epoch. ``source_spec`` is
    anything :func:`~vismem.core.sources.open_source` takes; ``frame_range`` = [start,
    stop) selects frames of a file or folder, and ``every`` counts from its first frame. A live
    source (camera, stream) never ends, so it needs ``limit`` (the number of images to take);
    ``limit`` caps files too. The feature extractor is made from the bundle unless given.
    """
    if every < 1:
        raise VismemError(f"--every must be >= 1, got {every}")
    if limit is not None and limit < 1:
        raise VismemError(f"the image limit must be >= 1, got {limit}")
    if source_kind(source_spec) not in ("folder", "video") and limit is None:
        raise SourceError(f"{source_spec} is a live source and never ends: give the number of images to take")
    extractor = extractor if extractor is not None else FeatureExtractor(bundle)
    source = open_source(source_spec, frame_range=frame_range)
    features: list[np.ndarray] = []
    bar = None
    try:
        if progress is not None:
            bar = progress(_expected_count(source, frame_range, every, limit), "encoding")
        for position, frame in enumerate(source):
            if position % every:
                continue
            features.append(extractor.extract(frame.image))
            if bar is not None:
                bar.update()
            if limit is not None and len(features) >= limit:
                break
    finally:
        if bar is not None:
            bar.close()
        source.close()
    if not features:
        raise SourceError(f"no images to learn from in {source_spec}")
    return features


def holdout_size(frames: int, fraction: float = DEFAULT_HOLDOUT) -> int:
    """How many of ``frames`` frames are held out: ``round(fraction * frames)``, or 0 where that is
    fewer than MIN_HOLDOUT_FRAMES or leaves nothing to learn on."""
    if not 0.0 <= fraction < 1.0:
        raise VismemError(f"the holdout must be a fraction in [0, 1), got {fraction}")
    held = round(fraction * frames)
    return 0 if held < MIN_HOLDOUT_FRAMES or held >= frames else held


def split_holdout(features: list[np.ndarray], fraction: float = DEFAULT_HOLDOUT) -> tuple[list, list]:
    """(frames to learn on, frames held out): the last :func:`holdout_size` of them."""
    held = holdout_size(len(features), fraction)
    if not held:
        return list(features), []
    return list(features[:-held]), list(features[-held:])


def _held_out_run(
    bundle: Bundle, memory: MemoryEngine, features: list[np.ndarray]
) -> tuple[list[float], list[np.ndarray]]:
    """Each of ``features`` through the online step, in order (read, score, then write, as the loop
    does): their raw scores and scored cells; the memory keeps the writes."""
    shape = tuple(bundle.feature_shape)
    scores: list[float] = []
    cells: list[np.ndarray] = []
    for position, x in enumerate(features):
        read = memory.observe(_as_feature(x, shape, position))
        scores.append(float(read.score))
        cells.append(bundle.scored_cells(read.score_map))
    return scores, cells


def _calibration_of(
    bundle: Bundle, runs: list[tuple[list[float], list[np.ndarray]]], signal: EventSignal | None
) -> ScoreCalibration:
    """One calibration of several held-out runs (scores and scored cells each), the signal replayed
    afresh at the start of each (``EventSignal.calibration_levels``)."""
    scores = [score for run_scores, _ in runs for score in run_scores]
    cells = [frame for _, run_cells in runs for frame in run_cells]
    lengths = [len(run_scores) for run_scores, _ in runs]
    signal = signal or EventSignal()
    levels = signal.calibration_levels(scores, cells, lengths)
    if not levels:
        raise VismemError(
            f"the {signal.name} signal compares a frame with the one before: a calibration needs at "
            f"least 2 held-out frames in a row, got runs of {lengths}"
        )
    return ScoreCalibration.of(bundle.score_key, signal.name, scores, levels, cells, lengths)


def calibrate(
    bundle: Bundle, memory: MemoryEngine, features: list[np.ndarray], signal: EventSignal | None = None
) -> ScoreCalibration:
    """Run ``features`` through the online step (read, score, then write, in order, as the loop does)
    and record their score distribution and that of the event ``signal`` (the loop's default if
    None); the memory keeps the writes."""
    if not features:
        raise VismemError("a calibration needs at least one held-out frame")
    return _calibration_of(bundle, [_held_out_run(bundle, memory, features)], signal)


def fold_blocks(frames: int, fraction: float = DEFAULT_HOLDOUT, folds: int = DEFAULT_FOLDS) -> list[range]:
    """The held-out blocks of a preflight of ``frames`` frames, in order: disjoint runs of
    ``split_holdout``'s size, the last one ending at the last frame, each with at least as many
    frames before it to learn on; up to ``folds`` of them, and no more than it takes to hold out
    :data:`CALIBRATION_FRAMES` (the last one always; none where ``split_holdout`` holds nothing out)."""
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 1:
        raise VismemError(f"the calibration folds must be a whole number >= 1, got {folds!r}")
    held = holdout_size(frames, fraction)
    if not held:
        return []
    count = max(1, min(folds, frames // held - 1, math.ceil(CALIBRATION_FRAMES / held)))
    return [range(frames - held * (count - i), frames - held * (count - i - 1)) for i in range(count)]


@dataclass
class PreflightLearning:
    """Short-term learning on preflight footage: what was learned and, from the held-out frames,
    the score calibration the run's threshold comes from (None when too few frames were held out)."""

    report: LearnReport
    calibration: ScoreCalibration | None
    fold_seconds: float = 0.0  # learning and scoring the blocks before the last

    @property
    def held_out(self) -> int:
        """Frames held out, over all blocks (0: none)."""
        return self.calibration.frames if self.calibration is not None else 0

    @property
    def folds(self) -> int:
        """Held-out blocks (0: none held out)."""
        if self.calibration is None:
            return 0
        return len(self.calibration.runs) or 1


def preflight_learning(
    bundle: Bundle,
    memory: MemoryEngine,
    features: list[np.ndarray],
    holdout: float = DEFAULT_HOLDOUT,
    signal: EventSignal | None = None,
    folds: int = DEFAULT_FOLDS,
    **learning: Any,
) -> PreflightLearning:
    """``vismem learn``'s preflight step: learn the first frames of ``features`` (paper V-B;
    ``learning`` goes to :func:`short_term_learning`), then run the last ``holdout`` of them
    through the online step and record their distribution, with that of the blocks before them
    (``folds`` in all, :func:`fold_blocks`), each scored the same way after learning the frames
    before it from the same start, then undone.

    Why: the threshold is median + k x MAD of the held-out frames' signal, and the MAD of one short
    block varies far more from one draw of a sequence to the next than the flight's own spread
    does; more blocks give a steadier MAD. Each block is learned on what came before it alone, as a
    flight meets its frames. The memory kept is the one a single block gives."""
    learn, held_out = split_holdout(features, holdout)
    blocks = fold_blocks(len(features), holdout, folds)  # none where nothing is held out
    runs: list[tuple[list[float], list[np.ndarray]]] = []
    began = time.perf_counter()
    if len(blocks) > 1:
        start = memory.checkpoint()  # exact in every lowering, unlike state() and load()
        quiet = {key: value for key, value in learning.items() if key not in ("progress", "on_epoch")}
        for block in blocks[:-1]:
            try:
                short_term_learning(bundle, memory, features[: block.start], **quiet)
                runs.append(_held_out_run(bundle, memory, features[block.start : block.stop]))
            finally:
                memory.restore(start)
    fold_seconds = time.perf_counter() - began
    report = short_term_learning(bundle, memory, learn, **learning)
    calibration = None
    if held_out:
        runs.append(_held_out_run(bundle, memory, held_out))
        calibration = _calibration_of(bundle, runs, signal)
    return PreflightLearning(report, calibration, fold_seconds)
