"""What an operator sees: the event stream of the online loop scored against the labels.

AUC-OP (``vismem.tools.metrics``) ranks scores; an operator sees only the events the loop's
policy fires. These metrics score those events, given the event frames, the labelled frames,
the frame rate and the number of frames evaluated:

- **Labelled things.** A run of consecutive labelled frames is one thing, first seen at its
  first frame ``a`` (a label file's ``A-B`` range, or two neighbouring labels such as a hand's
  first fingertip and the hand, is one thing, not two).
- **Found within N.** An event at frame ``e`` can find a thing first seen at ``a`` when
  ``a - tol <= e <= a + N`` (``N`` = ``within``, default 3; ``tol`` = ``early``, the eval's
  frame tolerance, default 1: an event one frame before the label counts, as AUC-OP's tolerance
  accepts it). Each event finds at most one thing and each thing is found at most once; the
  pairing is a maximum matching, made greedily in time order (each event takes the earliest
  thing it can still find - optimal here because every window has the same length).
- **Repeats and false events.** An event that finds nothing is a *repeat* when it lies inside
  ``[a - tol, b + N]`` (``b`` = the thing's last frame) of a thing already found - the same
  thing seen again, not a false alarm; repeats are counted apart. Every other event that finds
  nothing is false: outside every thing's span, or late in the span of a thing never found (after
  its find window, so it is neither a find nor a repeat of one). False events per minute divide
  by the video's length, ``frames / fps / 60``.
- **Delay.** Per found thing ``e - a`` in frames (negative down to ``-tol``) and seconds
  (``/ fps``); the table gives the median.

**The matched-rate baseline.** Frame difference has no threshold of its own, so it is given the
method's event rate: its scores become the loop's own event signal (``runtime.loop.event_signal``
of the method's ``LoopOptions``) and go through the loop's detector at a fixed threshold - the same
hysteresis (``rearm``), minimum gap and budget - the threshold searched over the sorted values of
that signal at or above its median (below it the hysteresis rarely re-arms) so that it fires as
many events as the method did
(:func:`matched_rate`). The count is not exactly monotone in the threshold (a new early event's
gap can suppress a later one), so the search is a bisection that keeps whichever neighbouring
threshold comes closest to the method's count (a tie: the one with at least as many events).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vismem.runtime.events import EventDetector, EventSignal, ThresholdPolicy
from vismem.runtime.loop import LoopOptions, build_detector, event_signal
from vismem.tools.metrics import MetricError

DEFAULT_WITHIN = 3


def labelled_things(label_frames: Sequence[int] | np.ndarray) -> list[tuple[int, int]]:
    """Runs of consecutive labelled frames as (first, last), in order."""
    frames = np.unique(np.asarray(label_frames, dtype=np.int64))
    if frames.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(frames) > 1)
    firsts = np.concatenate([[frames[0]], frames[breaks + 1]])
    lasts = np.concatenate([frames[breaks], [frames[-1]]])
    return [(int(a), int(b)) for a, b in zip(firsts, lasts)]


@dataclass(frozen=True)
class EventStream:
    """One event stream against the labelled things (module docstring for every rule)."""

    name: str
    frames: int
    fps: float
    within: int
    early: int
    events: tuple[int, ...]
    things: tuple[int, ...]  # first frame of each labelled thing
    found: tuple[tuple[int, int], ...]  # (thing's first frame, the event that found it)
    false_events: tuple[int, ...]
    repeats: int
    threshold: float | None = None  # the level threshold the events came from, where there is one

    @property
    def minutes(self) -> float:
        return self.frames / self.fps / 60.0

    @property
    def false_per_minute(self) -> float:
        return len(self.false_events) / self.minutes

    @property
    def delays_frames(self) -> list[int]:
        return [event - first for first, event in self.found]

    @property
    def median_delay_frames(self) -> float | None:
        return float(np.median(self.delays_frames)) if self.found else None

    @property
    def median_delay_s(self) -> float | None:
        delay = self.median_delay_frames
        return None if delay is None else delay / self.fps

    def row(self) -> dict:
        """JSON-ready: the table's numbers and the frames behind them."""
        return {
            "method": self.name,
            "events": len(self.events),
            "things": len(self.things),
            "found": len(self.found),
            "false_events": len(self.false_events),
            "repeats": self.repeats,
            "false_per_minute": round(self.false_per_minute, 4),
            "median_delay_frames": self.median_delay_frames,
            "median_delay_s": None if self.median_delay_s is None else round(self.median_delay_s, 4),
            "threshold": self.threshold,
            "found_by": {str(first): event for first, event in self.found},
            "delays_frames": self.delays_frames,
            "false_event_frames": list(self.false_events),
            "event_frames": list(self.events),
        }


def event_stream(
    name: str,
    event_frames: Sequence[int] | np.ndarray,
    label_frames: Sequence[int] | np.ndarray,
    fps: float,
    frames: int,
    *,
    within: int = DEFAULT_WITHIN,
    early: int = 1,
    threshold: float | None = None,
) -> EventStream:
    """Match the events to the labelled things: found, repeated and false events (module docstring)."""
    if not (math.isfinite(fps) and fps > 0):
        raise MetricError(f"the frame rate must be > 0, got {fps}")
    if frames < 1 or within < 0 or early < 0:
        raise MetricError(f"need frames >= 1, within >= 0 and early >= 0, got {frames}, {within}, {early}")
    events = sorted(int(e) for e in event_frames)
    if events and (events[0] < 0 or events[-1] >= frames):
        raise MetricError(f"event frame outside the {frames} frames evaluated: {events[0]}..{events[-1]}")
    things = labelled_things(label_frames)
    if not things:
        raise MetricError("there are no labelled frames")
    taken = [False] * len(things)
    found: list[tuple[int, int]] = []
    false_events: list[int] = []
    repeats = 0
    for event in events:
        free = next(
            (i for i, (a, _) in enumerate(things) if not taken[i] and a - early <= event <= a + within), None
        )
        if free is not None:
            taken[free] = True
            found.append((things[free][0], event))
        elif any(taken[i] and a - early <= event <= b + within for i, (a, b) in enumerate(things)):
            repeats += 1
        else:
            false_events.append(event)
    found.sort()
    return EventStream(
        name,
        frames,
        float(fps),
        within,
        early,
        tuple(events),
        tuple(a for a, _ in things),
        tuple(found),
        tuple(false_events),
        repeats,
        threshold,
    )


# ------------------------------------------------------------------ the matched-rate baseline


def signal_levels(
    scores: Sequence[float] | np.ndarray, options: LoopOptions, cells: Sequence[np.ndarray] | None = None
) -> np.ndarray:
    """The event signal the loop would compute from these raw scores and each frame's scored
    ``cells`` (``runtime.loop.event_signal``). A series without cells (a baseline: frame difference,
    random) is one cell per frame, its value, so a per-cell signal is its rise."""
    levels = event_signal(options).replay([float(score) for score in scores], cells)
    return np.asarray(levels, dtype=np.float64)


def policy_events(levels: np.ndarray, times: np.ndarray, options: LoopOptions, threshold: float) -> list[int]:
    """The frames the loop's detector fires on for these levels at a fixed ``threshold``: its
    threshold policy with the options' hysteresis (re-armed below median + rearm x (threshold -
    median), the median of the levels so far), minimum gap and budget."""
    policy = ThresholdPolicy(
        threshold, min_gap_s=options.min_gap_s, budget_per_minute=options.budget_per_minute
    )
    detector = EventDetector(
        policy,
        EventSignal("score"),  # the levels are the signal already
        threshold=threshold,
        rearm=options.rearm,
        history=options.history_frames,
        warmup=options.warmup_frames,
    )
    return [
        i
        for i, (t, level) in enumerate(zip(times, levels))
        if detector.update(i, float(t), float(level)).event
    ]


def detector_events(
    scores: Sequence[float] | np.ndarray,
    times: np.ndarray,
    options: LoopOptions,
    score_key: str,
    cells: Sequence[np.ndarray] | None = None,
) -> list[int]:
    """The frames the loop's own event detector (``build_detector``: signal, threshold rule,
    calibration, gap, budget) fires on for these raw scores, and each frame's scored ``cells``
    (``Bundle.scored_cells``), which a per-cell signal (``local_rise``, ``cell_rise``) needs."""
    detector = build_detector(options, score_key)
    if detector.signal.uses_cells and cells is None:
        raise MetricError(
            f"the {detector.signal.name} signal needs each frame's scored cells, not the scores alone"
        )
    per_frame = [None] * len(scores) if cells is None else cells
    return [
        i
        for i, (t, score, frame_cells) in enumerate(zip(times, scores, per_frame))
        if detector.update(i, float(t), float(score), frame_cells).event
    ]


@dataclass(frozen=True)
class MatchedRate:
    """A baseline thresholded to the method's number of events."""

    target: int  # the method's events
    threshold: float | None  # None: the method fired nothing, so neither does the baseline
    events: tuple[int, ...]

    @property
    def exact(self) -> bool:
        return len(self.events) == self.target


def matched_rate(
    scores: Sequence[float] | np.ndarray,
    times: Sequence[float] | np.ndarray,
    options: LoopOptions,
    target: int,
) -> MatchedRate:
    """The fixed threshold on the event signal of ``scores`` at which the loop's policy (``options``:
    signal, minimum gap, budget) fires ``target`` events, or as near as it gets (module docstring)."""
    levels = signal_levels(scores, options)
    times = np.asarray(times, dtype=np.float64)
    if levels.size != times.size:
        raise MetricError(f"{levels.size} scores but {times.size} frame times")
    if target <= 0:
        return MatchedRate(0, None, ())
    # ascending: a higher threshold, (about) fewer events. Only from the median up: below it the
    # re-arm level (median + rearm x (threshold - median)) is below the median too, the policy
    # rarely re-arms, and the count falls again - no event threshold lies there.
    values = np.unique(levels[levels >= np.median(levels)])
    counts: dict[int, list[int]] = {}

    def fired(index: int) -> list[int]:
        if index not in counts:
            counts[index] = policy_events(levels, times, options, float(values[index]))
        return counts[index]

    low, high = 0, values.size - 1  # invariant (where monotone): len(fired(low)) >= target
    if len(fired(low)) <= target:
        high = low
    while low < high:
        middle = (low + high + 1) // 2
        if len(fired(middle)) >= target:
            low = middle
        else:
            high = middle - 1
    best = low
    if low + 1 < values.size and abs(len(fired(low + 1)) - target) < abs(len(fired(low)) - target):
        best = low + 1
    return MatchedRate(target, float(values[best]), tuple(fired(best)))


# ------------------------------------------------------------------------------------ table


def format_event_table(streams: Sequence[EventStream]) -> str:
    """Plain text: one row per stream - events, things found within N, false per minute, delay."""
    if not streams:
        return ""
    within = streams[0].within
    width = max(12, *(len(s.name) for s in streams))
    header = (
        f"{'event stream':<{width}} {'events':>7} {f'found <={within} fr':>13} {'false':>6} "
        f"{'false/min':>10} {'median delay':>16}"
    )
    lines = [header, "-" * len(header)]
    for stream in streams:
        delay = (
            "-"
            if stream.median_delay_frames is None
            else f"{stream.median_delay_frames:g} fr {stream.median_delay_s:.2f} s"
        )
        found = f"{len(stream.found)}/{len(stream.things)}"
        lines.append(
            f"{stream.name:<{width}} {len(stream.events):7d} {found:>13} {len(stream.false_events):6d} "
            f"{stream.false_per_minute:10.2f} {delay:>16}"
        )
    return "\n".join(lines)
