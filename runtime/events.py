"""From raw interest scores to events: the event signal, its threshold and the policies that pick
event frames.

The online loop hands every frame's raw score and scored cells (the score map inside the score
border) to one :class:`EventDetector`, which turns them into
the *event signal* (:class:`EventSignal`, the ``level`` of the per-frame log; its kinds are
:data:`SIGNAL_KINDS`), keeps the threshold (explicit, derived from a preflight calibration, or
adapted online from the recent history: ``vismem.runtime.calibration``) and asks an
:class:`EventPolicy` whether the frame is an event. Two policies:

- :class:`ThresholdPolicy`: level >= threshold, re-armed (hysteresis) only once the level fell
  below an off-threshold, at least a minimum gap since the previous event (seconds of ``t``
  and/or frames) and at most a budget of events in any sliding 60 s window.
- :class:`RankPolicy`: the online ranking of the paper's AUC-OP metric - a frame is an event when
  its level ranks within the top K of the last n levels (the window ending at this frame; no
  later frame is ever looked at), with the same gap/budget limits.

Policies keep their tunable parameters as validated attributes, and expose them by name through
``params()`` / ``set_param()`` so a MAVLink PARAM_SET can change them live (all values travel as
floats there; integer parameters must then be integral, and 0 switches the budget off).
"""

from __future__ import annotations

import bisect
import math
import numbers
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import accumulate
from typing import Protocol, runtime_checkable

import numpy as np

from vismem.runtime.calibration import (
    DEFAULT_K,
    MAD_FLOOR,
    CellMap,
    Distribution,
    RunningDistribution,
    ScoreCalibration,
    check_runs,
    robust_threshold,
)

__all__ = [
    "LevelSmoother",
    "EventPolicy",
    "ThresholdPolicy",
    "RankPolicy",
    "BUDGET_WINDOW_S",
    "SIGNAL_KINDS",
    "MAP_SIGNAL_KINDS",
    "LOCAL_RISE_MIN_SIDE",
    "local_rises",
    "EventSignal",
    "EventDetector",
    "THRESHOLD_RULES",
    "DEFAULT_THRESHOLD_RULE",
    "POOLED_MIN_MAD_SHARE",
    "Decision",
    "DetectorParam",
    "DETECTOR_PARAMS",
    "REARM_OFF",
    "THRESHOLD_MAX",
]

BUDGET_WINDOW_S = 60.0
"""Length of the sliding window the per-minute budget is counted over, in seconds of ``t``."""


# ----------------------------------------------------------------------------------------------
# validation helpers: every message is one line naming the value at fault


def _finite_float(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return out


def _non_negative_float(name: str, value: float) -> float:
    out = _finite_float(name, value)
    if out < 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return out


def _int(name: str, value: int, minimum: int) -> int:
    """An integer >= minimum; integral floats (a MAVLink REAL32 such as 5.0) are accepted."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if isinstance(value, numbers.Integral):
        value = int(value)
    elif isinstance(value, numbers.Real):
        as_float = float(value)
        if not math.isfinite(as_float) or as_float != int(as_float):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        value = int(as_float)
    else:
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def _budget(value: int | None) -> int | None:
    """None or 0 means no budget; otherwise a positive integer."""
    if value is None:
        return None
    out = _int("budget_per_minute", value, 0)
    return out or None


def _level(level: float) -> float:
    out = float(level)
    if math.isnan(out):
        raise ValueError("level must not be NaN (the scorer must return a finite score)")
    return out


# ----------------------------------------------------------------------------------------------


class LevelSmoother:
    """Running mean of the last ``frames`` raw scores; ``frames=1`` passes scores through unchanged.

    Smoothing keeps one noisy frame from firing an event and one dip from ending an episode.
    During warm-up (fewer than ``frames`` scores seen) the mean is over the scores seen so far.
    O(1) per frame: a running sum, recomputed exactly from the window every ``frames`` frames so
    floating-point drift cannot accumulate over a long mission.
    """

    def __init__(self, frames: int) -> None:
        self._frames = _int("frames", frames, 1)
        self._values: deque[float] = deque()
        self._sum = 0.0
        self._since_resum = 0

    @property
    def frames(self) -> int:
        return self._frames

    @frames.setter
    def frames(self, value: int) -> None:
        """Change the smoothing live; fewer frames drop the oldest scores at once."""
        self._frames = _int("frames", value, 1)
        while len(self._values) > self._frames:
            self._values.popleft()
        self._resum()

    def __len__(self) -> int:
        return len(self._values)

    @property
    def level(self) -> float | None:
        """The current level (None before the first score)."""
        return self._sum / len(self._values) if self._values else None

    def update(self, score: float) -> float:
        """Add one raw score and return the smoothed level."""
        value = _finite_float("score", score)
        if self._frames == 1:
            self._values.clear()
            self._values.append(value)
            self._sum = value
            return value
        self._values.append(value)
        self._sum += value
        if len(self._values) > self._frames:
            self._sum -= self._values.popleft()
        self._since_resum += 1
        if self._since_resum >= self._frames:
            self._resum()
        return self._sum / len(self._values)

    __call__ = update

    def reset(self) -> None:
        """Forget all scores (e.g. after the memory was reset)."""
        self._values.clear()
        self._sum = 0.0
        self._since_resum = 0

    def _resum(self) -> None:
        self._sum = math.fsum(self._values)
        self._since_resum = 0


# ----------------------------------------------------------------------------------------------


@runtime_checkable
class EventPolicy(Protocol):
    """Decides, frame by frame and online, whether a frame is an event.

    ``decide`` is called once per frame, in order, and returns the reason (``"threshold"``,
    ``"rank"``) or None. ``params()`` / ``set_param()`` expose the tunable parameters by name as
    floats for live tuning (MAVLink PARAM_SET); attributes of the same names may be set directly.
    """

    def decide(self, frame_index: int, t: float, level: float) -> str | None: ...

    def params(self) -> dict[str, float]: ...

    def set_param(self, name: str, value: float) -> None: ...

    def reset(self) -> None: ...


class _Gate:
    """The limits both policies share: minimum gap (seconds and frames) and a sliding-window budget.

    Only emitted events count: a candidate suppressed by the gap or the budget does not restart
    the gap. If ``t`` or ``frame_index`` ever goes backwards (a looping file, a restarted source)
    the history is cleared, since gaps measured across that jump would be meaningless.
    """

    def __init__(self, min_gap_s: float, min_gap_frames: int, budget_per_minute: int | None) -> None:
        self.min_gap_s = min_gap_s
        self.min_gap_frames = min_gap_frames
        self.budget_per_minute = budget_per_minute
        self._last_t: float | None = None
        self._last_frame: int | None = None
        self._seen_t: float | None = None
        self._seen_frame: int | None = None
        self._event_times: deque[float] = deque()

    # validated attributes -------------------------------------------------------------------
    @property
    def min_gap_s(self) -> float:
        return self._min_gap_s

    @min_gap_s.setter
    def min_gap_s(self, value: float) -> None:
        self._min_gap_s = _non_negative_float("min_gap_s", value)

    @property
    def min_gap_frames(self) -> int:
        return self._min_gap_frames

    @min_gap_frames.setter
    def min_gap_frames(self, value: int) -> None:
        self._min_gap_frames = _int("min_gap_frames", value, 0)

    @property
    def budget_per_minute(self) -> int | None:
        return self._budget

    @budget_per_minute.setter
    def budget_per_minute(self, value: int | None) -> None:
        self._budget = _budget(value)

    # -----------------------------------------------------------------------------------------
    def observe(self, frame_index: int, t: float) -> None:
        """Record the frame's position; clear the history if time or frame index went backwards."""
        if (self._seen_t is not None and t < self._seen_t) or (
            self._seen_frame is not None and frame_index < self._seen_frame
        ):
            self.reset()
        self._seen_t, self._seen_frame = t, frame_index
        while self._event_times and t - self._event_times[0] >= BUDGET_WINDOW_S:
            self._event_times.popleft()

    def allows(self, frame_index: int, t: float) -> bool:
        if self._last_t is not None:
            if self._min_gap_s > 0 and t - self._last_t < self._min_gap_s:
                return False
            if self._min_gap_frames > 0 and frame_index - self._last_frame < self._min_gap_frames:  # type: ignore[operator]
                return False
        if self._budget is not None and len(self._event_times) >= self._budget:
            return False
        return True

    def fire(self, frame_index: int, t: float) -> None:
        self._last_t, self._last_frame = t, frame_index
        self._event_times.append(t)

    def reset(self) -> None:
        self._last_t = self._last_frame = None
        self._seen_t = self._seen_frame = None
        self._event_times.clear()

    def params(self) -> dict[str, float]:
        return {
            "min_gap_s": float(self._min_gap_s),
            "min_gap_frames": float(self._min_gap_frames),
            "budget_per_minute": float(self._budget or 0),
        }


def _position(frame_index: int, t: float) -> tuple[int, float]:
    return _int("frame_index", frame_index, 0), _finite_float("t", t)


class ThresholdPolicy:
    """Event when level >= threshold, with optional hysteresis, a minimum gap and a per-minute budget.

    ``min_gap_s`` (seconds of ``t``) and ``min_gap_frames`` both have to have passed since the
    last event (0 disables either); ``budget_per_minute`` caps the events in any sliding 60 s
    window of ``t`` - an event exactly 60 s ago no longer counts (None or 0: no budget).
    With an ``off_threshold`` (hysteresis) the policy fires once per excursion: after an event it
    is disarmed until the level falls below ``off_threshold``, so one plateau above the threshold
    is one event however long it lasts. Only an emitted event disarms: a crossing the gap or the
    budget held back fires as soon as they allow, if the level is still up. None: no hysteresis
    (every frame at or above the threshold is a candidate).
    """

    reason = "threshold"

    def __init__(
        self,
        threshold: float,
        min_gap_s: float = 0.0,
        min_gap_frames: int = 0,
        budget_per_minute: int | None = None,
        off_threshold: float | None = None,
    ) -> None:
        self.threshold = threshold
        self.off_threshold = off_threshold
        self._armed = True
        self._gate = _Gate(min_gap_s, min_gap_frames, budget_per_minute)

    @property
    def threshold(self) -> float:
        return self._threshold

    @threshold.setter
    def threshold(self, value: float) -> None:
        self._threshold = _finite_float("threshold", value)

    @property
    def off_threshold(self) -> float | None:
        return self._off

    @off_threshold.setter
    def off_threshold(self, value: float | None) -> None:
        self._off = None if value is None else _finite_float("off_threshold", value)

    @property
    def armed(self) -> bool:
        """Whether the next crossing can fire (always, without hysteresis)."""
        return self._armed or self._off is None

    min_gap_s = property(
        lambda self: self._gate.min_gap_s, lambda self, v: setattr(self._gate, "min_gap_s", v)
    )
    min_gap_frames = property(
        lambda self: self._gate.min_gap_frames, lambda self, v: setattr(self._gate, "min_gap_frames", v)
    )
    budget_per_minute = property(
        lambda self: self._gate.budget_per_minute, lambda self, v: setattr(self._gate, "budget_per_minute", v)
    )

    def decide(
        self, frame_index: int, t: float, level: float, confirm: Callable[[], bool] | None = None
    ) -> str | None:
        """Return ``"threshold"`` when this frame is an event, else None.

        ``confirm()`` is asked only for a frame that would fire; False makes it no event, as if its
        level had stayed below the threshold for the gap, the budget and the hysteresis.
        """
        frame_index, t = _position(frame_index, t)
        level = _level(level)
        self._gate.observe(frame_index, t)
        if self._off is not None and level < self._off:
            self._armed = True
        if (
            level >= self._threshold
            and self.armed
            and self._gate.allows(frame_index, t)
            and (confirm is None or confirm())
        ):
            self._gate.fire(frame_index, t)
            self._armed = False
            return self.reason
        return None

    def skip(self, frame_index: int, t: float, level: float) -> None:
        """A frame that cannot be an event (the detector's warm-up): time and re-arming still count."""
        frame_index, t = _position(frame_index, t)
        self._gate.observe(frame_index, t)
        if self._off is not None and _level(level) < self._off:
            self._armed = True

    def params(self) -> dict[str, float]:
        """The tunable parameters by name, as floats (budget 0 = off)."""
        return {"threshold": self._threshold, **self._gate.params()}

    def set_param(self, name: str, value: float) -> None:
        """Set one parameter by name (validated; an unknown name is a ValueError)."""
        if name not in self.params():
            raise ValueError(
                f"unknown parameter {name!r} for ThresholdPolicy; known: {', '.join(self.params())}"
            )
        setattr(self, name, value)

    def reset(self) -> None:
        """Forget past events (gap and budget start afresh; armed again)."""
        self._gate.reset()
        self._armed = True

    def __repr__(self) -> str:
        return f"ThresholdPolicy({', '.join(f'{k}={v:g}' for k, v in self.params().items())})"


class RankPolicy:
    """Online ranking as in the paper's AUC-OP: event when the level is in the top K of the last n.

    The window is the ``window`` most recent levels ending at this frame (fewer during warm-up:
    the frames seen so far, so the first frame is always in its own top K); no later frame is
    ever used, so past decisions never depend on the future.

    Ties are handled conservatively: the frame's rank is the number of levels in the window that
    are >= its own (itself included), so a frame tied with others ranks below all of them, and an
    event needs ``rank <= top_k``. A flat signal therefore gives events only while the window
    holds at most K frames - except K = n, where every frame is an event.

    ``min_history`` holds events back until that many frames were seen (1: no hold-off).
    The same minimum gap and budget as :class:`ThresholdPolicy` apply on top.
    Cost per frame: O(log n) search plus an O(n) memmove in a sorted list - microseconds for n
    of a few thousand.
    """

    reason = "rank"

    def __init__(
        self,
        top_k: int,
        window: int,
        min_gap_s: float = 0.0,
        min_gap_frames: int = 0,
        budget_per_minute: int | None = None,
        min_history: int = 1,
    ) -> None:
        top_k = _int("top_k", top_k, 1)
        window = _int("window", window, 1)
        if top_k > window:
            raise ValueError(f"top_k must be <= window, got top_k={top_k} and window={window}")
        self._top_k, self._window = top_k, window
        self.min_history = min_history
        self._gate = _Gate(min_gap_s, min_gap_frames, budget_per_minute)
        self._recent: deque[float] = deque()
        self._sorted: list[float] = []
        self._seen = 0
        self._last_frame: int | None = None

    # validated attributes -------------------------------------------------------------------
    @property
    def top_k(self) -> int:
        return self._top_k

    @top_k.setter
    def top_k(self, value: int) -> None:
        value = _int("top_k", value, 1)
        if value > self._window:
            raise ValueError(f"top_k must be <= window, got top_k={value} and window={self._window}")
        self._top_k = value

    @property
    def window(self) -> int:
        return self._window

    @window.setter
    def window(self, value: int) -> None:
        """Change n live; a smaller window drops the oldest levels at once."""
        value = _int("window", value, 1)
        if value < self._top_k:
            raise ValueError(f"window must be >= top_k, got window={value} and top_k={self._top_k}")
        self._window = value
        while len(self._recent) > value:
            self._drop_oldest()

    @property
    def min_history(self) -> int:
        return self._min_history

    @min_history.setter
    def min_history(self, value: int) -> None:
        self._min_history = _int("min_history", value, 1)

    min_gap_s = property(
        lambda self: self._gate.min_gap_s, lambda self, v: setattr(self._gate, "min_gap_s", v)
    )
    min_gap_frames = property(
        lambda self: self._gate.min_gap_frames, lambda self, v: setattr(self._gate, "min_gap_frames", v)
    )
    budget_per_minute = property(
        lambda self: self._gate.budget_per_minute, lambda self, v: setattr(self._gate, "budget_per_minute", v)
    )

    # -----------------------------------------------------------------------------------------
    def rank(self, level: float) -> int:
        """Conservative rank the level would have in the current window (ties count against it)."""
        return len(self._sorted) - bisect.bisect_left(self._sorted, level)

    def decide(self, frame_index: int, t: float, level: float) -> str | None:
        """Add this frame's level to the window; return ``"rank"`` when it is an event, else None."""
        frame_index, t = _position(frame_index, t)
        level = _level(level)
        if self._last_frame is not None and frame_index < self._last_frame:
            self._clear_window()  # the source restarted: the old window is another sequence
        self._last_frame = frame_index
        self._gate.observe(frame_index, t)
        self._recent.append(level)
        bisect.insort(self._sorted, level)
        if len(self._recent) > self._window:
            self._drop_oldest()
        self._seen += 1
        if self._seen < self._min_history or self.rank(level) > self._top_k:
            return None
        if not self._gate.allows(frame_index, t):
            return None
        self._gate.fire(frame_index, t)
        return self.reason

    def params(self) -> dict[str, float]:
        """The tunable parameters by name, as floats (budget 0 = off)."""
        return {
            "top_k": float(self._top_k),
            "window": float(self._window),
            "min_history": float(self._min_history),
            **self._gate.params(),
        }

    def set_param(self, name: str, value: float) -> None:
        """Set one parameter by name (validated; top_k <= window must keep holding)."""
        if name not in self.params():
            raise ValueError(f"unknown parameter {name!r} for RankPolicy; known: {', '.join(self.params())}")
        setattr(self, name, value)

    def reset(self) -> None:
        """Forget the window and past events."""
        self._clear_window()
        self._gate.reset()
        self._last_frame = None

    def _clear_window(self) -> None:
        self._recent.clear()
        self._sorted.clear()
        self._seen = 0

    def _drop_oldest(self) -> None:
        old = self._recent.popleft()
        del self._sorted[bisect.bisect_left(self._sorted, old)]

    def __repr__(self) -> str:
        return f"RankPolicy({', '.join(f'{k}={v:g}' for k, v in self.params().items())})"


# ----------------------------------------------------------------------------------------------
# the event signal and the detector the loop uses

#: The event signals by kind: how a frame's raw score becomes the level the policy thresholds.
SIGNAL_KINDS: dict[str, str] = {
    "score": "the raw score itself",
    "mean": "the mean of the last K scores (a step reaches its height only K - 1 frames late)",
    "max": "the largest of the last K scores (rises on the frame the score does, falls K - 1 frames late)",
    "min": "the smallest of the last K scores (a debounce: above a threshold after K frames above it)",
    "zscore": "(score - median) / MAD of the scores of the previous H frames (robust z-score)",
    "onset": "score - median of the scores of the previous H frames (the rise above the recent baseline)",
    "rise": "score - the previous frame's score (the rise from one frame to the next)",
    "cell_rise": "the mean of the C largest rises of a scored cell of the score map from the previous "
    "frame (a new thing lights up its own cells; the top cells' mean may move elsewhere)",
    "local_rise": "the mean of the C largest local rises of the scored cells: a cell's score less the "
    "highest of its 3x3 neighbourhood the frame before, less the positive part of the median local rise "
    "of its side of the scored cells where it is on one, on maps of at least 3x3 (a shake moves content "
    "by part of a cell; a camera move brings new ground in along a whole side; a new thing lights up a "
    "few cells of its own)",
}
#: The kinds computed from the per-cell score map (a frame given without one counts as a one-cell
#: map of its score: ``cell_rise`` and ``local_rise`` are then ``rise``).
MAP_SIGNAL_KINDS = ("cell_rise", "local_rise")
#: The event signal the loop uses unless told otherwise (docs/results.md: chosen by measurement), and
#: the K of the kinds that have one (``mean``, ``max``, ``min``).
DEFAULT_SIGNAL = "local_rise"
DEFAULT_SIGNAL_FRAMES = 3
#: The C of ``cell_rise`` and ``local_rise``: the mean of this many cells' rises (chosen on the tune
#: sequences with the default signal).
DEFAULT_SIGNAL_CELLS = 4
#: ``local_rise`` takes a side's median rise off only where a side has this many cells or more (the
#: scored cells at least this many rows and columns): on a smaller map every cell is on a side.
LOCAL_RISE_MIN_SIDE = 3
#: Frames of history the robust z-score and the online threshold look back over.
DEFAULT_HISTORY = 100
#: Without a calibration, no event before this many frames of history (the online threshold's warm-up).
DEFAULT_WARMUP = 10
#: Hysteresis: re-arm once the level is below median + DEFAULT_REARM x (threshold - median).
DEFAULT_REARM = 0.5
#: The rearm value that means no hysteresis where a number must stand for it (INT_REARM, --rearm).
REARM_OFF = -1.0
#: The largest threshold one may fix (--threshold, INT_THRESHOLD), for every signal kind.
THRESHOLD_MAX = 1000.0
#: The pooled rule's MAD is at least this share of the held-out frames' MAD. At 1 the flight can show
#: that uninteresting frames vary more than the preflight's did, never less: a calm stretch, or the
#: frames the memory learned (a take-off over the preflight scene, rising by ~0), would otherwise
#: pull the threshold down onto the flight's own small rises. Chosen on the tune sequences
#: (docs/results.md section 4: 0.5 found a few more things at twice the false events).
POOLED_MIN_MAD_SHARE = 1.0
#: How a preflight calibration and the recent history make the derived threshold (--threshold-rule);
#: without a calibration both are the recent history's median + k x MAD after the warm-up.
THRESHOLD_RULES = {
    "pooled": "median + k x MAD of the held-out preflight frames' signal and the recent frames' "
    f"together, the MAD at least {POOLED_MIN_MAD_SHARE:g} x the held-out one",
    "raise": "median + k x MAD of the held-out preflight frames' signal, raised to the same rule over the "
    "recent frames where that is higher",
}
#: The rule the loop uses unless told otherwise (docs/results.md: chosen on the tune sequences).
DEFAULT_THRESHOLD_RULE = "pooled"


def _cell_map_of(score: float, cells: np.ndarray | CellMap | None) -> np.ndarray:
    """A frame's scored cells as a 2-D float64 map (no cells: the score as a one-cell map)."""
    try:
        current = np.array([[score]] if cells is None else cells, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"the scored cells must be numbers, got {type(cells).__name__}") from None
    if current.ndim > 2:
        raise ValueError(f"the scored cells must be a 2-D map, got {current.ndim} dimensions")
    current = current.reshape((1,) * (2 - current.ndim) + current.shape)
    if current.size == 0 or not np.all(np.isfinite(current)):
        raise ValueError(
            f"the scored cells must be finite numbers, at least one: got {current.size} values, "
            f"{int(np.sum(~np.isfinite(current)))} not finite"
        )
    return current


def _median(values: np.ndarray) -> float:
    """The median of a few values (np.median's, without its overhead on a side of a small map)."""
    ordered = np.sort(values)
    middle = ordered.size // 2
    return float(ordered[middle] if ordered.size % 2 else (ordered[middle - 1] + ordered[middle]) / 2)


#: The four sides of a 2-D map: the first and last row, the first and last column.
_SIDES = (np.s_[0, :], np.s_[-1, :], np.s_[:, 0], np.s_[:, -1])


def local_rises(previous: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Each scored cell's local rise (``local_rise``, :data:`SIGNAL_KINDS`), two 2-D maps of one shape.

    A cell's rise is over the highest cell of its 3x3 neighbourhood in ``previous`` (the cells
    there are): content that a shake or the camera moved in from a neighbouring cell is no rise.
    Where the map has at least :data:`LOCAL_RISE_MIN_SIDE` rows and columns, a cell on a side (the
    first or last row or column) loses the positive part of that side's median rise (a corner the
    larger of its two): new ground coming in along the whole side is the view moving, while a
    thing at the edge lights up a few of its cells and keeps its rise.
    """
    previous, current = np.asarray(previous, np.float64), np.asarray(current, np.float64)
    if current.ndim != 2 or previous.shape != current.shape:
        raise ValueError(
            f"local rises need two 2-D maps of one shape, got {previous.shape} and {current.shape}"
        )
    rows, columns = current.shape
    across = previous.copy()  # the 3x3 maximum, separably: along each row, then down each column
    np.maximum(across[:, 1:], previous[:, :-1], out=across[:, 1:])
    np.maximum(across[:, :-1], previous[:, 1:], out=across[:, :-1])
    highest = across.copy()
    np.maximum(highest[1:], across[:-1], out=highest[1:])
    np.maximum(highest[:-1], across[1:], out=highest[:-1])
    rises = current - highest
    if min(rows, columns) < LOCAL_RISE_MIN_SIDE:
        return rises
    medians = [max(0.0, _median(rises[side])) for side in _SIDES]
    taken = np.zeros_like(rises)
    for side, median in zip(_SIDES, medians):
        np.maximum(taken[side], median, out=taken[side])
    return rises - taken


class EventSignal:
    """The event signal of one kind (:data:`SIGNAL_KINDS`): ``update(score, cells)`` -> the frame's level.

    ``frames`` is the K of ``mean``, ``max`` and ``min`` (1: those three are the raw score; the
    other kinds ignore it); ``history`` the H of ``zscore`` and ``onset``, whose first frame (no
    history yet) reads 0, as do those of ``rise`` and the per-cell kinds; ``cells`` the C of the
    per-cell kinds (:data:`MAP_SIGNAL_KINDS`). These take the frame's scored cells (the score map
    inside the bundle's score border, ``Bundle.scored_cells``, a 2-D map); where a frame has none
    its score is a one-cell map, and a frame whose map has another shape than the previous one's
    reads 0.
    Causal: a frame's level depends on it and earlier scores only.
    """

    def __init__(
        self,
        kind: str = DEFAULT_SIGNAL,
        frames: int = DEFAULT_SIGNAL_FRAMES,
        history: int = DEFAULT_HISTORY,
        cells: int = DEFAULT_SIGNAL_CELLS,
    ) -> None:
        if kind not in SIGNAL_KINDS:
            raise ValueError(f"event signal must be one of {', '.join(SIGNAL_KINDS)}, got {kind!r}")
        self.kind = kind
        self._frames = _int("frames", frames, 1)
        self._history = _int("history", history, 2)
        self._cells = _int("cells", cells, 1)
        self._mean = LevelSmoother(self._frames)
        self._recent: deque[float] = deque(maxlen=self._frames)
        self._past = RunningDistribution(self._history)
        self._previous_cells: np.ndarray | None = None
        self._before_last: np.ndarray | None = None  # the map the last frame's level compared with

    @property
    def frames(self) -> int:
        return self._frames

    @property
    def history(self) -> int:
        return self._history

    @property
    def cells(self) -> int:
        return self._cells

    @property
    def compares_earlier(self) -> bool:
        """Whether a frame's level compares it with earlier ones, so the first frame's 0 is no level
        at all (``rise``, ``zscore``, ``onset`` and the per-cell kinds)."""
        return self.kind in ("rise", "zscore", "onset", *MAP_SIGNAL_KINDS)

    @property
    def uses_cells(self) -> bool:
        """Whether the level comes from the per-cell score map (:data:`MAP_SIGNAL_KINDS`)."""
        return self.kind in MAP_SIGNAL_KINDS

    @property
    def name(self) -> str:
        """The kind with its window, as a calibration records it: "max2", "mean3", "zscore100",
        "cell_rise3", "local_rise4", "score"."""
        if self.kind in ("zscore", "onset"):
            return f"{self.kind}{self._history}"
        if self.kind == "rise":
            return "rise"
        if self.uses_cells:
            return f"{self.kind}{self._cells}"
        return "score" if self.kind == "score" or self._frames == 1 else f"{self.kind}{self._frames}"

    def update(self, score: float, cells: np.ndarray | CellMap | None = None) -> float:
        """Add one raw score (and the frame's scored cells) and return the frame's level."""
        value = _finite_float("score", score)
        if self.uses_cells:
            return self._map_rise(value, cells)
        if self.kind == "mean":
            return self._mean.update(value)
        if self.kind in ("zscore", "onset"):
            level = 0.0
            if len(self._past):
                median = self._past.median()
                level = value - median
                if self.kind == "zscore":
                    level /= max(self._past.mad(), MAD_FLOOR * max(1.0, abs(median)))
            self._past.add(value)
            return level
        if self.kind == "rise":
            level = value - self._recent[-1] if self._recent else 0.0
            self._recent.append(value)
            return level
        self._recent.append(value)
        if self.kind == "max":
            return max(self._recent)
        if self.kind == "min":
            return min(self._recent)
        return value

    def _map_rise(self, score: float, cells: np.ndarray | CellMap | None) -> float:
        """``cell_rise`` or ``local_rise`` of this frame's scored cells (its score: a one-cell map)."""
        current = _cell_map_of(score, cells)
        self._before_last = self._previous_cells
        self._previous_cells = current
        return self._rise_level(self._before_last, current)

    def relevel_lower(self, cells: np.ndarray) -> float:
        """The level the last frame would have had with each of its scored cells at the lower of its
        own and ``cells`` (a map of its shape), against the same earlier frame (a per-cell kind only;
        the signal is not changed)."""
        own = self._previous_cells
        if not self.uses_cells or own is None:
            raise ValueError(f"the {self.kind} event signal has no score map to relevel")
        lower = np.asarray(cells, np.float64)
        if lower.shape != own.shape:
            raise ValueError(f"the turned recall gave a {lower.shape} map for {own.shape} cells")
        return self._rise_level(self._before_last, np.minimum(own, lower))

    def _rise_level(self, previous: np.ndarray | None, current: np.ndarray) -> float:
        if previous is None or previous.shape != current.shape:
            return 0.0
        rises = current - previous if self.kind == "cell_rise" else local_rises(previous, current)
        flat = rises.ravel()
        top = min(self._cells, flat.size)
        return float(np.partition(flat, flat.size - top)[-top:].mean())

    def replay(
        self,
        scores: Sequence[float],
        cells: Sequence[np.ndarray | CellMap] | None = None,
        runs: Sequence[int] = (),
    ) -> list[float]:
        """The levels a fresh signal of these settings gives ``scores`` (with each frame's scored
        ``cells`` where given), starting afresh at each of the ``runs`` of consecutive frames (their
        lengths; none: one run); this one is not touched."""
        if cells is not None and len(cells) != len(scores):
            raise ValueError(f"{len(scores)} scores but {len(cells)} score maps")
        check_runs(runs, len(scores))
        levels: list[float] = []
        start = 0
        for length in runs or (len(scores),):
            fresh = EventSignal(self.kind, self._frames, self._history, self._cells)
            stop = start + length
            if cells is None:
                levels += [fresh.update(score) for score in scores[start:stop]]
            else:
                levels += [fresh.update(s, c) for s, c in zip(scores[start:stop], cells[start:stop])]
            start = stop
        return levels

    def calibration_levels(
        self,
        scores: Sequence[float],
        cells: Sequence[np.ndarray | CellMap] | None = None,
        runs: Sequence[int] = (),
    ) -> list[float]:
        """The levels a threshold is calibrated on: :meth:`replay`'s, less the first frame of each
        run where that frame has nothing earlier to compare with (:attr:`compares_earlier`): its 0
        is not a measurement, and a calibration of several short runs would count one per run."""
        levels = self.replay(scores, cells, runs)
        if not self.compares_earlier:
            return levels
        firsts = set(accumulate(runs or (len(scores),), initial=0))
        return [level for position, level in enumerate(levels) if position not in firsts]

    def reset(self) -> None:
        """Forget all scores (after the memory was reset)."""
        self._mean.reset()
        self._recent.clear()
        self._past.clear()
        self._previous_cells = None
        self._before_last = None


@dataclass(frozen=True)
class Decision:
    """What the detector made of one frame: its event signal (the log's ``level``), the reason the
    policy fired (None: not an event) and the threshold in effect (None: rank policy or warm-up);
    ``recalled``: the level the turned recall gave a frame that would have fired (None: not asked),
    which vetoed it if below the threshold."""

    signal: float
    reason: str | None
    threshold: float | None = None
    recalled: float | None = None

    @property
    def event(self) -> bool:
        return self.reason is not None


@dataclass(frozen=True)
class DetectorParam:
    """One live-tunable parameter of the detector: the ground station's name, the detector's
    attribute, its closed range, and whether it only exists with the threshold policy."""

    name: str
    attribute: str
    minimum: float
    maximum: float
    description: str
    integral: bool = False
    threshold_only: bool = False
    off: float | None = None  # where the attribute may be None ("off"): the number that stands for it

    def attribute_value(self, number: float) -> float | int | None:
        """The attribute's value for a number (a flag's, a PARAM_SET's): integral as int; where the
        parameter can be off, any negative number is off (None)."""
        if self.off is not None and number < 0:
            return None
        return int(number) if self.integral else number

    def number(self, value: float | None) -> float:
        """The number a value travels as: None as ``off`` (or, without one, the maximum: nothing
        fires while the online threshold warms up)."""
        if value is None:
            return self.maximum if self.off is None else self.off
        return float(value)


#: The detector's live parameters, written once: MAVLink (``runtime.mavlink_params``) and the
#: ``vismem run`` flags take names and ranges from here. INT_THR_K comes before INT_THRESHOLD:
#: setting k derives the threshold again, so a restore in this order keeps a fixed threshold.
#: INT_THRESHOLD's range fits every signal kind (a z-score threshold is median + k MAD of
#: z-scores, several units; a score's is below 2).
DETECTOR_PARAMS: tuple[DetectorParam, ...] = (
    DetectorParam(
        "INT_THR_K", "k", 0.0, 100.0, "threshold = median + k x MAD (derives it again)", threshold_only=True
    ),
    DetectorParam(
        "INT_THRESHOLD",
        "threshold",
        0.0,
        THRESHOLD_MAX,
        "event threshold on the signal (fixes it)",
        threshold_only=True,
    ),
    DetectorParam(
        "INT_REARM",
        "rearm",
        REARM_OFF,
        1.0,
        f"re-arm below median + this x (threshold - median), {REARM_OFF:g} = no hysteresis",
        threshold_only=True,
        off=REARM_OFF,
    ),
    DetectorParam("INT_MIN_GAP", "min_gap_s", 0.0, 3600.0, "minimum seconds between events"),
    DetectorParam(
        "INT_BUDGET", "budget_per_minute", 0.0, 1000.0, "events per minute, 0 = no budget", integral=True
    ),
)


class EventDetector:
    """The loop's one event detector: raw score -> event signal -> threshold -> policy -> Decision.

    With a :class:`ThresholdPolicy` the threshold is an explicit value if one was given
    (``threshold = ...``: ``--threshold``, INT_THRESHOLD, a restored parameter). Otherwise it is
    median + k x MAD of the event signal (:data:`THRESHOLD_RULES`). With a
    :class:`ScoreCalibration` (replayed through this signal if it recorded another one) and the
    ``pooled`` rule, of the held-out preflight frames' signal and that of the last ``history``
    frames before this one, taken together: the calibration alone at the first frame, the
    flight's own spread more and more (a preflight hover scores calmer than a survey), and more
    values than the few held-out frames give a steadier MAD, never below
    :data:`POOLED_MIN_MAD_SHARE` of the held-out frames' MAD. The ``raise`` rule takes the
    calibration's threshold, raised to the history's once ``warmup`` frames were seen (also what
    ``pooled`` does with a calibration that kept no scores). Without a calibration, the history's
    alone, and no event before ``warmup``.
    Setting ``k`` drops an explicit threshold (the rule derives it again). Hysteresis: after an
    event the policy re-arms only once the signal falls below median + rearm x (threshold -
    median) (``rearm`` None: no hysteresis). A :class:`RankPolicy` gets the signal as it is.
    """

    def __init__(
        self,
        policy: EventPolicy,
        signal: EventSignal | None = None,
        *,
        threshold: float | None = None,
        k: float = DEFAULT_K,
        rearm: float | None = DEFAULT_REARM,
        calibration: ScoreCalibration | None = None,
        history: int = DEFAULT_HISTORY,
        warmup: int = DEFAULT_WARMUP,
        rule: str = DEFAULT_THRESHOLD_RULE,
    ) -> None:
        if rule not in THRESHOLD_RULES:
            raise ValueError(f"threshold rule must be one of {', '.join(THRESHOLD_RULES)}, got {rule!r}")
        self._rule = rule
        self.policy = policy
        self.signal = signal or EventSignal()
        self.k = k
        self.rearm = rearm
        self._past = RunningDistribution(_int("history", history, 2))
        self.warmup = _int("warmup", warmup, 1)
        if self.warmup > self._past.window:
            raise ValueError(
                f"warmup must be at most history ({self._past.window} frames), got {self.warmup}: "
                "without a calibration no event would ever fire"
            )
        self.calibration = calibration
        replayed = self._replayed(calibration)
        self._reference = self._reference_of(calibration, replayed)
        if rule == "pooled" and self._reference is not None and replayed is not None:
            self._past.reference = replayed
        self._explicit: float | None = None
        self.threshold_origin = ""
        if threshold is not None:
            self.set_threshold(threshold, "given")

    def _reference_of(
        self, calibration: ScoreCalibration | None, replayed: list[float] | None
    ) -> Distribution | None:
        """The calibration's distribution of this detector's signal (of the ``replayed`` levels if it
        recorded another signal)."""
        if calibration is None:
            return None
        if calibration.signal == self.signal.name:
            return calibration.signal_distribution
        return Distribution.of(replayed) if replayed is not None else None

    def _replayed(self, calibration: ScoreCalibration | None) -> list[float] | None:
        """The calibration's held-out frames through this signal: their kept scores, and their kept
        scored cells where the signal needs them (None: the calibration kept too little)."""
        if calibration is None or not calibration.scores:
            return None
        if not self.signal.uses_cells:
            scores = calibration.scores
            levels = self.signal.calibration_levels(scores, runs=calibration.kept_runs(len(scores)))
        else:
            kept = len(calibration.cell_maps)
            if not kept:
                return None
            levels = self.signal.calibration_levels(
                calibration.scores[-kept:], calibration.cell_maps, calibration.kept_runs(kept)
            )
        return levels or None

    # -- parameters ------------------------------------------------------------------------
    @property
    def rule(self) -> str:
        """How a calibration and the history make the threshold (:data:`THRESHOLD_RULES`; fixed)."""
        return self._rule

    @property
    def _pooled(self) -> bool:
        """Whether the history holds the calibration's values (the ``pooled`` rule with kept scores)."""
        return bool(self._past.reference)

    @property
    def uses_threshold(self) -> bool:
        return isinstance(self.policy, ThresholdPolicy)

    @property
    def threshold_source(self) -> str | None:
        """ "explicit", "calibration" or "adaptive" (None with the rank policy)."""
        if not self.uses_threshold:
            return None
        if self._explicit is not None:
            return "explicit"
        return "calibration" if self._reference is not None else "adaptive"

    @property
    def threshold(self) -> float | None:
        """The threshold the next frame is held to (None during the online warm-up, or rank policy)."""
        return self._threshold_and_baseline()[0]

    @threshold.setter
    def threshold(self, value: float | None) -> None:
        self.set_threshold(value, "set")

    def set_threshold(self, value: float | None, origin: str) -> None:
        """Fix the threshold (``origin`` says who: "--threshold", "INT_THRESHOLD"); None derives it again."""
        self._explicit = None if value is None else _finite_float("threshold", value)
        self.threshold_origin = origin if value is not None else ""

    @property
    def k(self) -> float:
        return self._k

    @k.setter
    def k(self, value: float) -> None:
        self._k = _non_negative_float("k", value)
        self._explicit = None

    @property
    def rearm(self) -> float | None:
        return self._rearm

    @rearm.setter
    def rearm(self, value: float | None) -> None:
        if value is not None:
            value = _non_negative_float("rearm", value)
            if value > 1:
                raise ValueError(f"rearm must be in [0, 1], got {value!r}")
        self._rearm = value

    min_gap_s = property(
        lambda self: self.policy.min_gap_s, lambda self, v: setattr(self.policy, "min_gap_s", v)
    )
    budget_per_minute = property(
        lambda self: self.policy.budget_per_minute or 0,  # 0: no budget, as the policy takes it
        lambda self, v: setattr(self.policy, "budget_per_minute", v),
    )

    # -- frames ----------------------------------------------------------------------------
    def _threshold_and_baseline(self) -> tuple[float | None, float | None]:
        if not self.uses_threshold:
            return None, None
        reference, past = self._reference, self._past
        if self._explicit is not None:
            baseline = reference.median if reference else (past.median() if len(past) else self._explicit)
            return self._explicit, baseline
        if self._pooled:
            median, mad = self._pooled_median_and_mad()
            return robust_threshold(median, mad, self._k), median
        online = None
        if len(past) >= self.warmup:
            median = past.median()
            online = (robust_threshold(median, past.mad(median), self._k), median)
        if reference is not None:
            calibrated = (reference.threshold(self._k), reference.median)
            return max(calibrated, online) if online is not None else calibrated
        return online if online is not None else (None, None)

    def _pooled_median_and_mad(self) -> tuple[float, float]:
        """The pooled rule's median and MAD (the MAD floored at POOLED_MIN_MAD_SHARE of the held-out one)."""
        median = self._past.median()
        return median, max(self._past.mad(median), POOLED_MIN_MAD_SHARE * self._reference.mad)

    def update(
        self,
        frame_index: int,
        t: float,
        score: float,
        cells: np.ndarray | CellMap | None = None,
        recall: Callable[[], np.ndarray] | None = None,
    ) -> Decision:
        """One frame, in order (with its scored cells, which the per-cell signals need): its event signal,
        and whether the policy makes it an event.

        ``recall()``, asked only when the threshold policy would fire on a per-cell signal, gives each
        scored cell's novelty when the frame is read turned (the loop's turned recall): the frame fires
        only if its level, each cell at the lower of the two, still reaches the threshold. The level
        logged and learned by the threshold stays the frame's own.
        """
        level = self.signal.update(score, cells)
        threshold, baseline = self._threshold_and_baseline()
        recalled: list[float] = []
        if not self.uses_threshold:
            reason = self.policy.decide(frame_index, t, level)
        elif threshold is None:
            self.policy.skip(frame_index, t, level)
            reason = None
        else:
            self.policy.threshold = threshold
            if self._rearm is None:
                self.policy.off_threshold = None
            else:
                self.policy.off_threshold = min(threshold, baseline + self._rearm * (threshold - baseline))
            confirm = None
            if recall is not None and self.signal.uses_cells:

                def confirm() -> bool:
                    recalled.append(self.signal.relevel_lower(recall()))
                    return recalled[0] >= threshold

            reason = self.policy.decide(frame_index, t, level, confirm)
        self._past.add(level)
        return Decision(level, reason, threshold, recalled[0] if recalled else None)

    def reset(self) -> None:
        """Start afresh (the memory was reset to the bundle's initial one): the signal's history,
        the calibration (measured on the memory that is gone: the threshold adapts online again,
        warm-up included) and the policy's state (armed, no gap or budget history). An explicit
        threshold stays: it was set by hand."""
        self.signal.reset()
        self._past.clear()
        self.calibration = None
        self._reference = None
        self.policy.reset()

    def describe(self) -> str:
        """Where the threshold comes from, in one line (``vismem run`` prints it)."""
        signal = f"the {self.signal.name} signal"
        if not self.uses_threshold:
            return f"events: {self.policy!r} on {signal}"
        source = self.threshold_source
        if source == "explicit":
            return f"threshold {self._explicit:.4g} on {signal} ({self.threshold_origin})"
        if source == "calibration" and self._pooled:
            median, mad = self._pooled_median_and_mad()
            threshold = robust_threshold(median, mad, self._k)
            return (
                f"threshold {threshold:.4g} = median {median:.4g} + {self._k:g} x "
                f"MAD {mad:.4g} of {signal} over {self.calibration.frames} held-out preflight frames, "
                f"pooled with the last {self._past.window} frames as they come (the MAD at least "
                f"{POOLED_MIN_MAD_SHARE:g} x the held-out one)"
            )
        if source == "calibration":
            ref = self._reference
            return (
                f"threshold {ref.threshold(self._k):.4g} = median {ref.median:.4g} + {self._k:g} x MAD "
                f"{ref.mad:.4g} of {signal} from {self.calibration.frames} held-out preflight frames "
                f"(raised to median + {self._k:g} x MAD of the last {self._past.window} frames where that "
                "is higher)"
            )
        if self.calibration is None:
            why = "no preflight calibration: 'vismem learn' records one"
        else:
            why = f"the preflight calibration of {self.calibration.signal} cannot be replayed through it"
        return (
            f"threshold adaptive: median + {self._k:g} x MAD of {signal} over the last {self._past.window} "
            f"frames, no events in the first {self.warmup} ({why})"
        )

    def __repr__(self) -> str:
        return (
            f"EventDetector({self.signal.name}, {self.policy!r}, k={self._k:g}, rearm={self._rearm}, "
            f"rule={self.rule})"
        )
