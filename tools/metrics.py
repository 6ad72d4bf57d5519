"""Evaluation metrics of the paper (section VI-A and the traditional-metrics table), vectorised NumPy.

**AUC-OP, the area under the curve of online precision.** A sequence has N frames with
scores ``s_0 .. s_{N-1}`` (higher = more interesting) and a set of labelled (interesting)
frames. For a labelled frame ``t`` and a window length ``n`` (1 <= n <= N):

- ``K_{t,n}`` = the number of labelled frames in the window ``[t-n+1, t]`` (clipped at 0);
- the threshold is ``k = max(K_min, floor(delta * K_{t,n}))``;
- a frame ``c`` *ranks within the top k of its window* when
  ``rank_n(c) = #{j in [max(0, c-n+1), c] : s_j >= s_c} <= k``
  (the frame itself counts, so ties count against it: a constant score never ranks above
  anything; ``ties="optimistic"`` counts only strictly greater scores, which is what the
  paper's reference code does);
- the label is a *hit* at ``(n, delta)`` when some frame ``c`` in ``[t - tol, t + tol]``
  (the frame tolerance ``tol``, clipped to the sequence) ranks within the top k of its own
  window ``[c-n+1, c]``.

The online precision is ``s(n, delta) = hits / labels`` (= sum TP / (sum TP + sum FP) of the
paper, with every label needing a hit: 100% recall), plotted against ``x = n / N`` in (0, 1],
and ``AUC-OP(delta) = integral_0^1 s(x, delta) dx``. Over all lengths n = 1..N the curve is a
step function and the integral is exact: ``T(delta) = (1/N) * sum_{n=1}^{N} s(n, delta)``. On
a coarser grid of lengths (``lengths=``) the same right-endpoint rule
``sum_k s(n_k) (x_k - x_{k-1})`` with ``x_0 = 0`` is used.

**No leakage, by construction.** A frame's rank is computed only against frames *before* it
(its window ends at itself), so whether label ``t`` is a hit depends on the scores of frames
``<= t + tol`` only - changing any later score never changes it (``tests/test_metrics.py``
checks this). The tolerance is a detection up to ``tol`` frames late, still made online.

**Traditional metrics (whole sequence, offline).** ``precision`` is precision at K (K = the
number of labelled frames): the fraction of the K highest-scoring frames that are within
``tol`` of a labelled frame, each label claimed at most once (greedy, best score first). An
algorithm is perfect when its top K frames are the labels (paper VI-A). ``auc_roc`` is the
area under the ROC curve (Mann-Whitney, ties count 1/2) of the score max-pooled over
``2 tol + 1`` frames: each label is a positive scored by its best frame within ``tol``, and the
negatives are the pooled scores of frames more than ``2 tol`` from every label (so both are
maxima over equally many frames: random scores give 0.5 whatever the tolerance). Precision
with a tolerance gives random scores about ``(2 tol + 1) K / N``, as AUC-OP's tolerance does.

Cost: O(labels x N), one label at a time over contiguous rows (rank rows are shared by
neighbouring labels); 30,000 frames with 3,000 labels take about a second
(``python -m vismem.tools.metrics --bench``).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from vismem.tools.labels import read_labels

DEFAULT_DELTAS = (1.0, 2.0, 3.0, 4.0)
DEFAULT_TOLERANCE = 1
TIES = ("pessimistic", "optimistic")


class MetricError(ValueError):
    """Scores and labels that cannot be evaluated (wrong shape, out of range, not finite)."""


def as_scores(scores: Sequence[float] | np.ndarray) -> np.ndarray:
    """Scores as a finite float64 vector."""
    array = np.asarray(scores, dtype=np.float64)
    if array.ndim != 1 or array.size == 0:
        raise MetricError(f"scores must be a non-empty 1-D sequence, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = int(np.flatnonzero(~np.isfinite(array))[0])
        raise MetricError(f"score of frame {bad} is not finite ({array[bad]})")
    return array


def as_labels(labels: Iterable[int] | np.ndarray, frames: int) -> np.ndarray:
    """Labelled frame indices (sorted, unique, int64), from indices or a boolean mask of length ``frames``."""
    array = np.asarray(labels if not isinstance(labels, (set, frozenset)) else sorted(labels))
    if array.dtype == bool:
        if array.shape != (frames,):
            raise MetricError(
                f"a label mask must have one entry per frame ({frames}), got shape {array.shape}"
            )
        return np.flatnonzero(array).astype(np.int64)
    if array.size == 0:
        raise MetricError("there are no labelled frames")
    if array.ndim != 1 or not np.issubdtype(array.dtype, np.integer):
        if array.ndim == 1 and np.issubdtype(array.dtype, np.floating) and np.all(array == np.round(array)):
            array = array.astype(np.int64)
        else:
            raise MetricError("labels must be whole frame indices")
    array = np.unique(array.astype(np.int64))
    if array[0] < 0 or array[-1] >= frames:
        bad = array[0] if array[0] < 0 else array[-1]
        raise MetricError(f"labelled frame {bad} is outside the sequence (frames 0..{frames - 1})")
    return array


def _lengths(lengths: Sequence[int] | np.ndarray | None, frames: int) -> np.ndarray:
    if lengths is None:
        return np.arange(1, frames + 1, dtype=np.int64)
    array = np.unique(np.asarray(lengths, dtype=np.int64))
    if array.size == 0 or array[0] < 1 or array[-1] > frames:
        raise MetricError(f"window lengths must lie in 1..{frames}")
    return array


def grid_lengths(frames: int, resolution: int) -> np.ndarray:
    """``resolution`` window lengths evenly over (0, N]: n_k = ceil(k N / resolution), k = 1..resolution."""
    if resolution < 1:
        raise MetricError("resolution must be >= 1")
    return np.unique(np.ceil(np.arange(1, resolution + 1) * frames / resolution).astype(np.int64))


def _check(deltas: Sequence[float], tolerance: int, k_min: int, ties: str) -> np.ndarray:
    deltas_array = np.asarray(deltas, dtype=np.float64).reshape(-1)
    if deltas_array.size == 0 or np.any(~np.isfinite(deltas_array)) or np.any(deltas_array < 1):
        raise MetricError(f"every delta must be >= 1 (paper VI-A), got {list(deltas)}")
    if tolerance < 0:
        raise MetricError(f"the frame tolerance must be >= 0, got {tolerance}")
    if k_min < 1:
        raise MetricError(f"K_min must be >= 1, got {k_min}")
    if ties not in TIES:
        raise MetricError(f"ties must be one of {TIES}, got {ties!r}")
    return deltas_array


def _rank_row(
    reversed_scores: np.ndarray, frames: int, candidate: int, span: int, pessimistic: bool
) -> np.ndarray:
    """rank_n(c) for n = 1..span, int32: 1 + the frames in [c-n+1, c-1] that beat (or tie) frame c.

    Only frames before c are read: ``reversed_scores[frames - c:]`` is s[c-1], s[c-2], ..., s[0],
    then -inf padding (which never beats a finite score).
    """
    past = reversed_scores[frames - candidate : frames - candidate + span - 1]
    own = reversed_scores[frames - 1 - candidate]
    beats = past >= own if pessimistic else past > own
    rank = np.empty(span, dtype=np.int32)
    rank[0] = 1  # the frame itself
    np.cumsum(beats, dtype=np.int32, out=rank[1:])
    rank[1:] += 1
    return rank


def online_hits(
    scores: Sequence[float] | np.ndarray,
    labels: Iterable[int] | np.ndarray,
    deltas: Sequence[float] = DEFAULT_DELTAS,
    *,
    tolerance: int = DEFAULT_TOLERANCE,
    k_min: int = 1,
    lengths: Sequence[int] | np.ndarray | None = None,
    ties: str = "pessimistic",
) -> np.ndarray:
    """Whether each label is a hit: bool (labels, deltas, lengths). For tests and diagnostics."""
    scores = as_scores(scores)
    label_frames = as_labels(labels, scores.size)
    lengths_array = _lengths(lengths, scores.size)
    rows = _hit_rows(
        scores, label_frames, _check(deltas, tolerance, k_min, ties), tolerance, k_min, lengths_array, ties
    )
    return np.stack(list(rows), axis=0)


def _hit_rows(scores, label_frames, deltas, tolerance, k_min, lengths, ties):
    """For each label in order: bool (deltas, lengths), whether it is a hit."""
    frames = scores.size
    span = int(lengths[-1])  # the longest window needed
    full = lengths.size == span  # every length 1..span: no column selection needed
    reversed_scores = np.concatenate([scores[::-1], np.full(span, -np.inf)])
    labelled = np.zeros(frames + 1, dtype=np.int64)
    labelled[1:] = np.cumsum(np.isin(np.arange(frames), label_frames))  # labelled[i] = labels before frame i
    pessimistic = ties == "pessimistic"
    cache: dict[int, np.ndarray] = {}
    for label in label_frames.tolist():
        low, high = max(0, label - tolerance), min(frames - 1, label + tolerance)
        for stale in [c for c in cache if c < low]:
            del cache[stale]
        best = None
        for candidate in range(low, high + 1):
            rank = cache.get(candidate)
            if rank is None:
                rank = _rank_row(reversed_scores, frames, candidate, span, pessimistic)
                if not full:
                    rank = rank[lengths - 1]
                cache[candidate] = rank
            best = rank.copy() if best is None else np.minimum(best, rank, out=best)
        if full:  # K_{t,n} for n = 1..span by slicing: labelled[t+1] - labelled[max(t+1-n, 0)]
            before = np.zeros(span, dtype=np.float64)
            before[: label + 1] = labelled[label::-1][:span]
        else:
            before = labelled[np.maximum(label - lengths + 1, 0)].astype(np.float64)
        in_window = labelled[label + 1] - before  # K_{t,n}
        floor_hit = best <= k_min
        hits = np.empty((deltas.size, lengths.size), dtype=bool)
        for d, delta in enumerate(deltas):
            # best is a whole number, so best <= floor(delta K) exactly when best <= delta K
            # (+1e-9 guards products like 2.9999... for fractional deltas).
            np.less_equal(best, delta * in_window + 1e-9, out=hits[d])
            hits[d] |= floor_hit
        yield hits


@dataclass
class OnlinePrecision:
    """Online precision curves s(n/N, delta) and their areas (AUC-OP)."""

    deltas: list[float]
    x: np.ndarray  # n / N for each evaluated window length
    lengths: np.ndarray  # n
    curves: np.ndarray  # (deltas, lengths)
    auc: dict[float, float]
    per_label: np.ndarray  # (labels, deltas): each label's area; AUC-OP is their mean
    labels: int
    frames: int
    tolerance: int
    k_min: int
    ties: str
    label_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def as_dict(self, curve_points: int | None = 200) -> dict:
        """JSON-ready; curves thinned to about ``curve_points`` points (None: all)."""
        keep = np.arange(self.lengths.size)
        if curve_points is not None and self.lengths.size > curve_points:
            keep = np.unique(np.linspace(0, self.lengths.size - 1, curve_points).round().astype(int))
        return {
            "auc_op": {_delta_key(d): value for d, value in self.auc.items()},
            "frames": self.frames,
            "labels": self.labels,
            "tolerance": self.tolerance,
            "k_min": self.k_min,
            "ties": self.ties,
            "per_label": {
                str(int(frame)): {_delta_key(d): round(float(v), 4) for d, v in zip(self.deltas, row)}
                for frame, row in zip(self.label_frames, self.per_label)
            },
            "curves": {
                "x": [round(float(v), 6) for v in self.x[keep]],
                **{
                    _delta_key(d): [round(float(v), 6) for v in self.curves[i, keep]]
                    for i, d in enumerate(self.deltas)
                },
            },
        }


def _delta_key(delta: float) -> str:
    return f"{delta:g}"


def online_precision(
    scores: Sequence[float] | np.ndarray,
    labels: Iterable[int] | np.ndarray,
    deltas: Sequence[float] = DEFAULT_DELTAS,
    *,
    tolerance: int = DEFAULT_TOLERANCE,
    k_min: int = 1,
    lengths: Sequence[int] | np.ndarray | None = None,
    ties: str = "pessimistic",
) -> OnlinePrecision:
    """The online precision curves and AUC-OP for each delta (module docstring)."""
    scores = as_scores(scores)
    label_frames = as_labels(labels, scores.size)
    lengths_array = _lengths(lengths, scores.size)
    deltas_array = _check(deltas, tolerance, k_min, ties)
    totals = np.zeros((deltas_array.size, lengths_array.size), dtype=np.int32)
    x = lengths_array / scores.size
    widths = np.diff(np.concatenate([[0.0], x]))
    per_label = np.empty((label_frames.size, deltas_array.size))
    for row, hits in enumerate(
        _hit_rows(scores, label_frames, deltas_array, tolerance, k_min, lengths_array, ties)
    ):
        totals += hits
        per_label[row] = hits @ widths
    curves = totals / label_frames.size
    auc = {float(d): float(curves[i] @ widths) for i, d in enumerate(deltas_array)}
    return OnlinePrecision(
        [float(d) for d in deltas_array],
        x,
        lengths_array,
        curves,
        auc,
        per_label,
        int(label_frames.size),
        int(scores.size),
        tolerance,
        k_min,
        ties,
        label_frames,
    )


def auc_op(scores, labels, deltas: Sequence[float] = DEFAULT_DELTAS, **options) -> dict[float, float]:
    """AUC-OP per delta (see :func:`online_precision` for the options)."""
    return online_precision(scores, labels, deltas, **options).auc


def _near_label(label_frames: np.ndarray, frames: int, tolerance: int) -> np.ndarray:
    """Boolean mask: within ``tolerance`` frames of some label."""
    near = np.zeros(frames + 1, dtype=np.int64)
    np.add.at(near, np.maximum(label_frames - tolerance, 0), 1)
    np.add.at(near, np.minimum(label_frames + tolerance + 1, frames), -1)
    return np.cumsum(near[:frames]) > 0


def precision_at_k(scores, labels, *, tolerance: int = DEFAULT_TOLERANCE, k: int | None = None) -> float:
    """Precision of the top ``k`` frames (default k = number of labels), labels matched one-to-one
    within ``tolerance``."""
    scores = as_scores(scores)
    label_frames = as_labels(labels, scores.size)
    k = label_frames.size if k is None else int(k)
    if not 1 <= k <= scores.size:
        raise MetricError(f"k must lie in 1..{scores.size}, got {k}")
    order = np.argsort(-scores, kind="stable")[:k]
    claimed = np.zeros(label_frames.size, dtype=bool)
    hits = 0
    for frame in order:
        low = np.searchsorted(label_frames, frame - tolerance, side="left")
        high = np.searchsorted(label_frames, frame + tolerance, side="right")
        if low == high:
            continue
        free = np.flatnonzero(~claimed[low:high])
        if free.size:
            nearest = low + free[np.argmin(np.abs(label_frames[low + free] - frame))]
            claimed[nearest] = True
            hits += 1
    return hits / k


def auc_roc(scores, labels, *, tolerance: int = DEFAULT_TOLERANCE) -> float:
    """Area under the ROC curve of the score max-pooled over ``2 tol + 1`` frames (module docstring).

    Positives: the pooled score at each label (its best frame within ``tol``). Negatives: the
    pooled score at frames more than ``2 tol`` from every label, whose pools touch no label's
    band - so both sides are maxima over the same number of frames and random scores give 0.5.
    """
    scores = as_scores(scores)
    label_frames = as_labels(labels, scores.size)
    if tolerance:
        from numpy.lib.stride_tricks import sliding_window_view

        padded = np.pad(scores, tolerance, mode="edge")
        pooled = sliding_window_view(padded, 2 * tolerance + 1).max(axis=1)
    else:
        pooled = scores
    positives = pooled[label_frames]
    negatives = pooled[~_near_label(label_frames, scores.size, 2 * tolerance)]
    if negatives.size == 0:
        return math.nan
    ordered = np.sort(negatives)
    below = np.searchsorted(ordered, positives, side="left")
    equal = np.searchsorted(ordered, positives, side="right") - below
    return float((below + 0.5 * equal).sum() / (positives.size * negatives.size))


@dataclass
class Evaluation:
    """Every metric of one score sequence against one label set."""

    name: str
    online: OnlinePrecision
    precision: float
    auc_roc: float
    extra: dict = field(default_factory=dict)

    def row(self) -> dict:
        return {
            "method": self.name,
            **{f"auc_op@{_delta_key(d)}": v for d, v in self.online.auc.items()},
            "precision": self.precision,
            "auc_roc": self.auc_roc,
        }


def evaluate_scores(
    name: str,
    scores,
    labels,
    deltas: Sequence[float] = DEFAULT_DELTAS,
    *,
    tolerance: int = DEFAULT_TOLERANCE,
    k_min: int = 1,
    lengths=None,
    ties: str = "pessimistic",
) -> Evaluation:
    """AUC-OP per delta, precision at K and AUC-ROC of one method."""
    online = online_precision(
        scores, labels, deltas, tolerance=tolerance, k_min=k_min, lengths=lengths, ties=ties
    )
    return Evaluation(
        name,
        online,
        precision_at_k(scores, labels, tolerance=tolerance),
        auc_roc(scores, labels, tolerance=tolerance),
    )


def format_table(evaluations: Sequence[Evaluation]) -> str:
    """A plain-text table: one row per method, AUC-OP per delta, precision, AUC-ROC."""
    if not evaluations:
        return ""
    deltas = evaluations[0].online.deltas
    width = max(12, *(len(e.name) for e in evaluations))
    header = f"{'method':<{width}} " + " ".join(f"{'AUC-OP d=' + _delta_key(d):>12}" for d in deltas)
    header += f" {'precision':>10} {'AUC-ROC':>8}"
    lines = [header, "-" * len(header)]
    for evaluation in evaluations:
        cells = " ".join(f"{evaluation.online.auc[d]:12.3f}" for d in deltas)
        lines.append(
            f"{evaluation.name:<{width}} {cells} {evaluation.precision:10.3f} {evaluation.auc_roc:8.3f}"
        )
    return "\n".join(lines)


def format_per_label(evaluations: Sequence[Evaluation], delta: float = 2.0) -> str:
    """Each label's share of AUC-OP at ``delta`` (the area of its own hit curve), one row per method."""
    if not evaluations or delta not in evaluations[0].online.deltas:
        return ""
    column = evaluations[0].online.deltas.index(delta)
    frames = evaluations[0].online.label_frames
    width = max(12, *(len(e.name) for e in evaluations))
    lines = [f"{'per label, d=' + _delta_key(delta):<{width}} " + " ".join(f"{int(f):>6d}" for f in frames)]
    for evaluation in evaluations:
        lines.append(
            f"{evaluation.name:<{width}} "
            + " ".join(f"{v:6.2f}" for v in evaluation.online.per_label[:, column])
        )
    return "\n".join(lines)


def benchmark(
    frames: int = 30_000, label_fraction: float = 0.1, tolerance: int = DEFAULT_TOLERANCE, seed: int = 0
) -> dict:
    """Time AUC-OP (all window lengths, delta 1-4) on random scores and runs of labels."""
    rng = np.random.default_rng(seed)
    scores = rng.random(frames)
    starts = rng.choice(frames, size=max(1, int(frames * label_fraction / 5)), replace=False)
    labels = np.unique(np.clip((starts[:, None] + np.arange(5)[None, :]).ravel(), 0, frames - 1))
    began = time.perf_counter()
    result = online_precision(scores, labels, tolerance=tolerance)
    seconds = time.perf_counter() - began
    return {
        "frames": frames,
        "labels": int(labels.size),
        "tolerance": tolerance,
        "seconds": round(seconds, 3),
        "auc_op": {_delta_key(d): round(v, 4) for d, v in result.auc.items()},
    }


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """``python -m vismem.tools.metrics`` scores a file, or ``--bench`` times the metric."""
    parser = argparse.ArgumentParser(
        prog=prog, description="AUC-OP, precision and AUC-ROC of a score file against a label file."
    )
    parser.add_argument("--scores", help="text file: one score per line (frame 0 first)")
    parser.add_argument(
        "--labels", help="label file (see vismem.tools.labels: frame indices, one per line, '#' comments)"
    )
    parser.add_argument(
        "--tolerance", type=int, default=DEFAULT_TOLERANCE, help="frame tolerance (default 1)"
    )
    parser.add_argument(
        "--bench", action="store_true", help="time the metric on 30,000 random frames instead"
    )
    parser.add_argument("--frames", type=int, default=30_000, help="--bench: sequence length (default 30000)")
    args = parser.parse_args(argv)
    if args.bench:
        result = benchmark(args.frames, tolerance=args.tolerance)
        print(
            f"AUC-OP over all {result['frames']} window lengths, {result['labels']} labels, delta 1-4, "
            f"tolerance {result['tolerance']}: {result['seconds']:.2f} s  {result['auc_op']}"
        )
        return 0
    if not args.scores or not args.labels:
        parser.error("give --scores and --labels, or --bench")
    scores = np.loadtxt(args.scores, dtype=np.float64, ndmin=1)
    print(
        format_table([evaluate_scores("scores", scores, read_labels(args.labels), tolerance=args.tolerance)])
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
