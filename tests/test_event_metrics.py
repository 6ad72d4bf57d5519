"""The event-stream metrics (vismem.tools.event_metrics) on hand-made series whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from vismem.runtime.events import ThresholdPolicy
from vismem.runtime.loop import LoopOptions
from vismem.tools.event_metrics import (
    event_stream,
    format_event_table,
    labelled_things,
    matched_rate,
    policy_events,
    signal_levels,
)
from vismem.tools.metrics import MetricError

FPS = 10.0


def test_runs_of_consecutive_labels_are_one_thing() -> None:
    assert labelled_things([31, 5, 6, 7, 20, 30]) == [(5, 7), (20, 20), (30, 31)]
    assert labelled_things([]) == []


def test_found_false_repeats_and_delays_by_hand() -> None:
    # 600 frames at 10 fps = 1 minute. Things: 10, 50-51, 90. Windows to find: [a-1, a+3];
    # an event outside every [a-1, b+3] is false.
    events = [9, 12, 52, 54, 55, 93, 95, 200, 300]
    stream = event_stream("ours", events, [10, 50, 51, 90], FPS, 600, within=3, early=1)
    assert stream.things == (10, 50, 90)
    assert stream.found == ((10, 9), (50, 52), (90, 93))  # 9: one frame early counts
    assert stream.repeats == 2  # 12 (thing 10 already found), 54 (within 51 + 3)
    assert stream.false_events == (55, 95, 200, 300)
    assert stream.minutes == pytest.approx(1.0)
    assert stream.false_per_minute == pytest.approx(4.0)
    assert stream.delays_frames == [-1, 2, 3]
    assert stream.median_delay_frames == 2.0 and stream.median_delay_s == pytest.approx(0.2)
    row = stream.row()
    assert (row["found"], row["things"], row["false_events"], row["events"]) == (3, 3, 4, 9)
    assert row["found_by"] == {"10": 9, "50": 52, "90": 93}
    # Two minutes of video halve the rate; no early tolerance makes frame 9 a false event.
    assert event_stream("ours", events, [10, 50, 51, 90], FPS, 1200).false_per_minute == pytest.approx(2.0)
    strict = event_stream("ours", events, [10, 50, 51, 90], FPS, 600, within=3, early=0)
    assert strict.found == ((10, 12), (50, 52), (90, 93)) and 9 in strict.false_events


def test_each_event_finds_one_thing_and_the_matching_is_maximal() -> None:
    # Things at 10 and 12. Event 12 could find either; giving it to 12 (nearest) would leave
    # event 14 nothing (10's window ends at 13). The matching finds both.
    stream = event_stream("ours", [12, 14], [10, 12], FPS, 100, within=3, early=0)
    assert stream.found == ((10, 12), (12, 14)) and not stream.false_events
    # One event, two things in its window: it finds one of them.
    one = event_stream("ours", [12], [10, 12], FPS, 100, within=3, early=0)
    assert len(one.found) == 1 and one.repeats == 0 and not one.false_events


def test_no_events_and_bad_input() -> None:
    stream = event_stream("ours", [], [10], FPS, 100)
    assert stream.found == () and stream.false_per_minute == 0.0 and stream.median_delay_frames is None
    assert "0/1" in format_event_table([stream])
    with pytest.raises(MetricError, match="outside"):
        event_stream("ours", [100], [10], FPS, 100)
    with pytest.raises(MetricError, match="frame rate"):
        event_stream("ours", [1], [10], 0.0, 100)
    with pytest.raises(MetricError, match="no labelled"):
        event_stream("ours", [1], [], FPS, 100)


def _peaks() -> np.ndarray:
    scores = np.zeros(100)
    scores[[10, 30, 35, 60, 80]] = [5.0, 4.0, 4.5, 3.0, 2.0]
    return scores


def test_policy_replay_is_the_loops_threshold_policy() -> None:
    scores, times = _peaks(), np.arange(100) / FPS
    options = LoopOptions(signal="score", threshold=0.5, min_gap_s=1.0, rearm=None)
    # Level >= 4: frames 10, 30, 35; 35 is 0.5 s after 30, inside the 1 s gap.
    assert policy_events(scores, times, options, 4.0) == [10, 30]
    policy = ThresholdPolicy(4.0, min_gap_s=1.0)
    assert [i for i in range(100) if policy.decide(i, times[i], scores[i])] == [10, 30]
    # The smoothing is the loop's: a mean of two frames halves a one-frame peak and spreads it.
    smooth = LoopOptions(signal="mean", smoothing_frames=2, threshold=0.5, min_gap_s=0.0, rearm=None)
    np.testing.assert_allclose(signal_levels(scores, smooth)[[10, 11, 12]], [2.5, 2.5, 0.0])
    assert policy_events(signal_levels(scores, smooth), times, smooth, 2.5) == [10, 11]


def test_policy_replay_keeps_the_methods_hysteresis() -> None:
    # A plateau of 4 at frames 10-29 and a dip to 3 at 20: without hysteresis (and no gap) every
    # frame >= 3.5 fires; with rearm 0.5 the policy re-arms only below median 0 + 0.5 x 3.5 = 1.75,
    # so the plateau is one event, and a later peak after a fall to 0 is the second.
    scores, times = np.zeros(100), np.arange(100) / FPS
    scores[10:30], scores[20], scores[60] = 4.0, 3.0, 4.0
    off = LoopOptions(signal="score", min_gap_s=0.0, rearm=None)
    assert policy_events(scores, times, off, 3.5) == [*range(10, 20), *range(21, 30), 60]
    on = LoopOptions(signal="score", min_gap_s=0.0, rearm=0.5)
    assert policy_events(scores, times, on, 3.5) == [10, 60]
    # The median is of the levels so far: after 10 zeros it is 0; a re-arm level of 1.75 < 3.
    assert matched_rate(scores, times, on, 2).events == (10, 60)


def test_a_late_event_for_a_thing_never_found_is_false_not_a_repeat() -> None:
    # Thing 10-20: found only by an event in [9, 13]. Event 18 is in its span but late, and the
    # thing was never found: false. Thing 50-60 found at 51: event 58 is a repeat of it.
    stream = event_stream("ours", [18, 51, 58], [*range(10, 21), *range(50, 61)], FPS, 600, within=3)
    assert stream.found == ((50, 51),)
    assert stream.false_events == (18,) and stream.repeats == 1


def test_matched_rate_fires_as_many_events_as_the_method() -> None:
    scores, times = _peaks(), np.arange(100) / FPS
    options = LoopOptions(signal="score", threshold=0.5, min_gap_s=1.0, rearm=None)
    # Events by threshold: 5 -> 1, 4.5 -> 2 (10, 35), 4 -> 2 (10, 30), 3 -> 3, 2 -> 4, 0 -> 10
    # (every frame passes; the 1 s gap lets one in every 10 frames).
    three = matched_rate(scores, times, options, 3)
    assert three.threshold == 3.0 and three.events == (10, 30, 60) and three.exact
    two = matched_rate(scores, times, options, 2)  # the highest threshold that gives 2
    assert two.threshold == 4.5 and two.events == (10, 35)
    assert matched_rate(scores, times, options, 1).events == (10,)
    # 7 cannot be had (4 or 10): equally far, the one with at least as many events.
    seven = matched_rate(scores, times, options, 7)
    assert seven.threshold == 0.0 and len(seven.events) == 10 and not seven.exact
    assert matched_rate(scores, times, options, 50).events == tuple(range(0, 100, 10))
    none = matched_rate(scores, times, options, 0)
    assert none.threshold is None and none.events == ()


def test_matched_rate_keeps_the_budget() -> None:
    scores, times = _peaks(), np.arange(100) / FPS
    budget = LoopOptions(signal="score", threshold=0.5, min_gap_s=1.0, budget_per_minute=2, rearm=None)
    capped = matched_rate(scores, times, budget, 3)
    assert len(capped.events) == 2 and not capped.exact
    with pytest.raises(MetricError, match="frame times"):
        matched_rate(scores, times[:50], budget, 3)
