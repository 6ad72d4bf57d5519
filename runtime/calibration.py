"""Score calibration on held-out preflight footage, and the threshold rule derived from it.

Each score mode (and each scene) puts the interest score on its own scale, so a fixed threshold
per mode fires too often on one scene and too rarely on the next. ``vismem learn`` therefore holds
out the last part of the preflight footage, learns on the rest, runs the held-out frames through
the online step (read before write, as the loop does) and records how they scored: a
:class:`ScoreCalibration`, saved in the memory state's ``extra`` under :data:`CALIBRATION_KEY` and
read back by ``vismem run``. The run's threshold is then

    threshold = median + k * MAD

of the event signal (MAD: the median absolute deviation from the median, unscaled), which is
scale-free across score modes and scenes. By default the values are the held-out frames' signal
pooled with the recent history (:class:`RunningDistribution`: the last ``history`` signal values
before the frame, with the held-out ones as its fixed ``reference``): a few held-out frames alone
give a noisy MAD, and the flight's own spread counts as soon as it is seen. Without a calibration the
recent history is the whole rule (``runtime.events.EventDetector``, which also keeps the former
rule, the calibration's threshold raised by the history's). ``k`` is :data:`DEFAULT_K`, chosen by
measurement on the labelled tune sequences (``vismem eval --sequences``; docs/results.md section 4).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np

from vismem.core.errors import StateError

__all__ = [
    "CALIBRATION_KEY",
    "DEFAULT_K",
    "MAD_FLOOR",
    "QUANTILES",
    "MAX_KEPT_SCORES",
    "MAX_KEPT_CELL_VALUES",
    "Distribution",
    "ScoreCalibration",
    "RunningDistribution",
    "robust_threshold",
    "read_cell_maps",
    "check_runs",
    "CellMap",
]

#: Where the calibration lives in a memory state's ``extra`` metadata.
CALIBRATION_KEY = "calibration"
#: The multiple of the MAD above the median that a frame's signal must reach to be an event.
DEFAULT_K = 10.5
#: Smallest MAD the rule uses, relative to max(1, |median|): a flat history (a still test pattern)
#: must not put the threshold on the median itself, where every frame would fire.
MAD_FLOOR = 1e-6
#: The quantiles a calibration records (besides median, MAD and maximum), for the record and review.
QUANTILES = (0.05, 0.25, 0.75, 0.9, 0.95, 0.99)
#: At most this many held-out raw scores are kept in the state (the last ones): the run replays them
#: through its own event signal when its settings differ from the ones calibrated.
MAX_KEPT_SCORES = 2000
#: At most this many held-out cell values are kept (the scored cells of the last frames, as many
#: frames as fit): what a run replays a per-cell event signal (``local_rise``, ``cell_rise``) over.
MAX_KEPT_CELL_VALUES = 20_000


def robust_threshold(median: float, mad: float, k: float) -> float:
    """The threshold rule: median + k * MAD, the MAD floored at MAD_FLOOR * max(1, |median|)."""
    return float(median + k * max(mad, MAD_FLOOR * max(1.0, abs(median))))


@dataclass(frozen=True)
class Distribution:
    """Median, MAD, quantiles and maximum of one series of values (held-out scores or signals)."""

    frames: int
    median: float
    mad: float
    maximum: float
    quantiles: dict[str, float] = field(default_factory=dict)  # "0.95" -> value

    @classmethod
    def of(cls, values: Iterable[float]) -> Distribution:
        """The distribution of ``values`` (finite numbers, at least one), computed in float64."""
        array = np.asarray(list(values), dtype=np.float64)
        if array.size == 0 or not np.all(np.isfinite(array)):
            raise ValueError("a distribution needs at least one value, all finite")
        median = float(np.median(array))
        return cls(
            frames=int(array.size),
            median=median,
            mad=float(np.median(np.abs(array - median))),
            maximum=float(array.max()),
            quantiles={f"{q:g}": float(np.quantile(array, q)) for q in QUANTILES},
        )

    def threshold(self, k: float) -> float:
        """median + k * MAD (``robust_threshold``)."""
        return robust_threshold(self.median, self.mad, k)

    @classmethod
    def from_dict(cls, data: Any) -> Distribution:
        if not isinstance(data, dict):
            raise ValueError("a distribution must be an object")
        numbers = {name: data.get(name) for name in ("median", "mad", "maximum")}
        for name, value in numbers.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if numbers["mad"] < 0:
            raise ValueError(f"mad must be >= 0, got {numbers['mad']!r}")
        frames = data.get("frames")
        if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
            raise ValueError(f"frames must be a positive integer, got {frames!r}")
        quantiles = data.get("quantiles", {})
        if not isinstance(quantiles, dict) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in quantiles.values()
        ):
            raise ValueError("quantiles must map names to numbers")
        return cls(frames, *(float(numbers[n]) for n in ("median", "mad", "maximum")), dict(quantiles))


#: One frame's scored cells as a calibration keeps them: rows of float32 values (as Python floats).
CellMap = tuple[tuple[float, ...], ...]


def _cell_map(cells: Any) -> CellMap:
    return tuple(tuple(row) for row in np.asarray(cells, dtype=np.float32).tolist())


@dataclass(frozen=True)
class ScoreCalibration:
    """How held-out preflight frames scored online: the raw score's distribution and the event
    signal's (``signal`` names the signal and its settings, ``EventSignal.name``).

    ``scores`` are the held-out raw scores themselves (the last MAX_KEPT_SCORES), in order, so a
    run whose event signal differs from ``signal`` replays them through its own; ``cell_maps`` the
    scored cells of the last of those frames (``Bundle.scored_cells``, as many as
    MAX_KEPT_CELL_VALUES allows), for a per-cell signal. ``runs`` are the lengths of the held-out
    runs of consecutive frames, in order, over all of them (each fold of ``vismem learn`` is one;
    empty: one run): a signal that compares a frame with the one before starts afresh at each.
    """

    score_key: str  # the scale it was measured on (``Bundle.score_key``)
    signal: str
    score: Distribution
    signal_distribution: Distribution
    scores: tuple[float, ...] = ()
    cell_maps: tuple[CellMap, ...] = ()  # the scored cells of the last frames, rows of float32 values
    runs: tuple[int, ...] = ()  # lengths of the runs of consecutive held-out frames (empty: one run)

    def __post_init__(self) -> None:
        check_runs(self.runs, self.score.frames)
        if len(self.runs) == 1:  # one run is no runs: the form every older state has
            object.__setattr__(self, "runs", ())

    @property
    def frames(self) -> int:
        return self.score.frames

    def kept_runs(self, kept: int) -> tuple[int, ...]:
        """The run lengths over the last ``kept`` held-out frames (what ``scores`` or ``cell_maps``
        keep): the first runs cut or dropped."""
        out: list[int] = []
        for length in reversed(self.runs or (self.frames,)):
            if kept <= 0:
                break
            out.append(min(length, kept))
            kept -= length
        return tuple(reversed(out))

    @classmethod
    def of(
        cls,
        score_key: str,
        signal: str,
        scores: Sequence[float],
        signals: Sequence[float],
        cell_maps: Sequence[np.ndarray] = (),
        runs: Sequence[int] = (),
    ) -> ScoreCalibration:
        """The calibration of held-out frames' raw ``scores`` and event ``signals`` (one each per
        frame), with their scored ``cell_maps`` where given, in ``runs`` of consecutive frames."""
        kept_scores = list(scores)[-MAX_KEPT_SCORES:]
        maps = list(cell_maps)
        if maps:  # the last frames' cells, never more frames than scores kept
            if len(maps) != len(scores):
                raise ValueError(f"{len(scores)} held-out scores but {len(maps)} cell maps, not one each")
            per_map = max(1, int(np.size(maps[-1])))
            maps = maps[-min(len(kept_scores), max(1, MAX_KEPT_CELL_VALUES // per_map)) :]
        return cls(
            score_key,
            signal,
            Distribution.of(scores),
            Distribution.of(signals),
            tuple(float(s) for s in kept_scores),
            tuple(_cell_map(m) for m in maps),
            tuple(runs),
        )

    def to_extra(self) -> dict[str, Any]:
        """The JSON object stored under ``extra[CALIBRATION_KEY]``."""
        return dict(self._extra)

    @cached_property
    def _extra(self) -> dict[str, Any]:
        """``to_extra``'s object, built once: a run saves it with every checkpoint, and the cell maps'
        shortest decimals cost tens of ms for a long holdout."""
        data = asdict(replace(self, cell_maps=()))
        data["scores"] = list(self.scores)
        data["runs"] = list(self.runs)
        # float32 values at their shortest decimals (they read back as the same float32)
        data["cell_maps"] = [[[float(str(np.float32(v))) for v in row] for row in m] for m in self.cell_maps]
        return data

    @classmethod
    def from_extra(cls, extra: Any) -> ScoreCalibration | None:
        """The calibration in a state's ``extra`` metadata; None if it holds none.

        A malformed entry is a StateError naming what is wrong (the caller decides whether to go
        on without it)."""
        if not isinstance(extra, dict) or CALIBRATION_KEY not in extra:
            return None
        data = extra[CALIBRATION_KEY]
        try:
            if not isinstance(data, dict):
                raise ValueError("it must be an object")
            # states from before the score key recorded the mode alone: no local-mode bundle's key
            key = data.get("score_key", data.get("score_mode"))
            if not isinstance(key, str) or not isinstance(data.get("signal"), str):
                raise ValueError("score_key and signal must be strings")
            scores = data.get("scores", [])
            if not isinstance(scores, list) or not all(
                isinstance(s, (int, float)) and not isinstance(s, bool) and math.isfinite(s) for s in scores
            ):
                raise ValueError("scores must be a list of finite numbers")
            frames = Distribution.from_dict(data.get("score")).frames
            if len(scores) > frames:
                raise ValueError(f"{len(scores)} scores kept for {frames} held-out frames")
            return cls(
                key,
                data["signal"],
                Distribution.from_dict(data.get("score")),
                Distribution.from_dict(data.get("signal_distribution")),
                tuple(float(s) for s in scores),
                read_cell_maps(data.get("cell_maps", []), len(scores)),
                read_runs(data.get("runs", [])),
            )
        except ValueError as error:
            raise StateError(f"the state's score calibration is unusable: {error}") from None


def check_runs(runs: Sequence[int], frames: int) -> None:
    """Run lengths must be positive whole numbers that add up to ``frames`` (none: one run);
    anything else is a one-line ValueError."""
    if not runs:
        return
    if not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in runs):
        shown = f"{list(runs)[:8]!r}"[:-1] + (", ...]" if len(runs) > 8 else "]")
        raise ValueError(f"runs must be positive whole numbers, got {shown}")
    if sum(runs) != frames:
        raise ValueError(f"runs must add up to the {frames} held-out frames, got {sum(runs)}")


def read_runs(data: Any) -> tuple[int, ...]:
    """Run lengths read back from JSON: a list (its values are checked by the calibration,
    :func:`check_runs`)."""
    if not isinstance(data, list):
        raise ValueError(f"runs must be a list of positive whole numbers, got {data!r}")
    return tuple(data)


def read_cell_maps(data: Any, frames: int) -> tuple[CellMap, ...]:
    """Cell maps read back from JSON: a list of at most ``frames`` equal-shaped 2-D lists of finite
    numbers (a calibration's, or a logged pass's); anything else is a one-line ValueError."""
    if not isinstance(data, list) or len(data) > frames:
        raise ValueError(f"cell_maps must be a list of at most {frames} maps (one per score)")
    maps = []
    for entry in data:
        rows = entry if isinstance(entry, list) else None
        if not rows or not all(isinstance(row, list) and row for row in rows):
            raise ValueError("cell_maps must hold non-empty 2-D lists of numbers")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for row in rows for v in row):
            raise ValueError("cell_maps must hold numbers only")
        try:
            cells = np.array(rows, dtype=np.float64)
        except ValueError:
            raise ValueError("cell_maps must hold 2-D lists of numbers, each row as long") from None
        if not np.all(np.abs(cells) <= np.finfo(np.float32).max):  # NaN fails the comparison too
            raise ValueError("cell_maps must hold finite numbers within float32's range")
        if maps and cells.shape != maps[0].shape:
            raise ValueError(f"cell_maps must all have one shape, got {maps[0].shape} and {cells.shape}")
        maps.append(cells)
    return tuple(_cell_map(cells) for cells in maps)


class RunningDistribution:
    """Median and MAD of the last ``window`` values, online, pooled with a fixed ``reference``
    (the held-out preflight frames' signal; none: the rule without a calibration).

    A sorted copy of the values gives the median in O(1) after an O(n) insertion; the MAD, asked
    for once per frame, costs one O(n) pass - microseconds for a few hundred values. ``len`` counts
    the recent values only (the warm-up counts flight frames).
    """

    def __init__(self, window: int, reference: Iterable[float] = ()) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"history must be a whole number of frames >= 1, got {window!r}")
        self._window = window
        self._recent: deque[float] = deque()
        self._sorted: list[float] = []
        self._reference: tuple[float, ...] = ()
        self.reference = reference

    @property
    def reference(self) -> tuple[float, ...]:
        """The fixed values pooled with the window (they never drop out)."""
        return self._reference

    @reference.setter
    def reference(self, values: Iterable[float]) -> None:
        values = tuple(float(v) for v in values)
        if not all(math.isfinite(v) for v in values):
            raise ValueError("reference values must be finite")
        self._reference = values
        self._sorted = sorted(values + tuple(self._recent))

    @property
    def size(self) -> int:
        """How many values the median and MAD are taken over (reference and window)."""
        return len(self._sorted)

    @property
    def window(self) -> int:
        return self._window

    @window.setter
    def window(self, value: int) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"history must be a whole number of frames >= 1, got {value!r}")
        self._window = value
        while len(self._recent) > value:
            self._drop_oldest()

    def __len__(self) -> int:
        return len(self._recent)

    def add(self, value: float) -> None:
        self._recent.append(float(value))
        bisect.insort(self._sorted, float(value))
        if len(self._recent) > self._window:
            self._drop_oldest()

    def median(self) -> float:
        """The median of the reference and the window (the mean of the two middle values for an
        even count)."""
        if not self._sorted:
            raise ValueError("no values yet")
        middle = len(self._sorted) // 2
        if len(self._sorted) % 2:
            return self._sorted[middle]
        return 0.5 * (self._sorted[middle - 1] + self._sorted[middle])

    def mad(self, median: float | None = None) -> float:
        """The median absolute deviation about ``median`` (this distribution's, unless given)."""
        centre = self.median() if median is None else median
        return float(np.median(np.abs(np.asarray(self._sorted) - centre)))

    def threshold(self, k: float) -> float:
        """median + k * MAD of the reference and the window (``robust_threshold``)."""
        median = self.median()
        return robust_threshold(median, self.mad(median), k)

    def clear(self) -> None:
        """Forget the window and the reference."""
        self._recent.clear()
        self._sorted.clear()
        self._reference = ()

    def _drop_oldest(self) -> None:
        old = self._recent.popleft()
        del self._sorted[bisect.bisect_left(self._sorted, old)]
