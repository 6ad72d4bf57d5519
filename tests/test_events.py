"""Level smoothing and event policies: hand-computed values and brute-force references."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from signal_oracle import cell_rise_levels, local_rise_levels

from vismem.runtime.events import BUDGET_WINDOW_S, EventPolicy, LevelSmoother, RankPolicy, ThresholdPolicy

# ---------------------------------------------------------------------------------------------
# LevelSmoother


def test_smoother_is_running_mean_by_hand() -> None:
    smoother = LevelSmoother(3)
    got = [smoother.update(s) for s in [3.0, 6.0, 9.0, 0.0, 3.0]]
    # warm-up means over what was seen, then the mean of the last three
    assert got == pytest.approx([3.0, 4.5, 6.0, 5.0, 4.0])


def test_smoother_matches_numpy_running_mean_on_long_random_input() -> None:
    rng = np.random.default_rng(0)
    scores = rng.random(5000) * 2
    window = 25
    smoother = LevelSmoother(window)
    got = np.array([smoother.update(s) for s in scores])
    want = np.array([scores[max(0, i - window + 1) : i + 1].mean() for i in range(len(scores))])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_smoother_of_one_frame_is_identity() -> None:
    smoother = LevelSmoother(1)
    scores = [0.1, 0.9, 0.3, 0.0, 1.7]
    assert [smoother.update(s) for s in scores] == scores


def test_smoother_live_window_change_and_reset() -> None:
    smoother = LevelSmoother(4)
    for s in [1.0, 2.0, 3.0, 4.0]:
        smoother.update(s)
    smoother.frames = 2  # keeps the two newest: 3, 4
    assert smoother.level == pytest.approx(3.5)
    assert smoother.update(6.0) == pytest.approx(5.0)
    smoother.reset()
    assert smoother.level is None
    assert smoother.update(2.0) == 2.0


@pytest.mark.parametrize("bad", [0, -1, 2.5, "3", True])
def test_smoother_rejects_bad_frame_counts(bad) -> None:
    with pytest.raises(ValueError, match="frames must be"):
        LevelSmoother(bad)


def test_smoother_rejects_non_finite_scores() -> None:
    with pytest.raises(ValueError, match="score must be finite"):
        LevelSmoother(3).update(float("nan"))


# ---------------------------------------------------------------------------------------------
# ThresholdPolicy


def _run(policy: EventPolicy, levels, times=None) -> list[int]:
    times = np.arange(len(levels)) / 10.0 if times is None else times
    return [i for i, (t, lv) in enumerate(zip(times, levels)) if policy.decide(i, float(t), float(lv))]


def test_policies_satisfy_the_protocol() -> None:
    assert isinstance(ThresholdPolicy(0.5), EventPolicy)
    assert isinstance(RankPolicy(1, 10), EventPolicy)


def test_threshold_only() -> None:
    policy = ThresholdPolicy(0.5)
    levels = [0.1, 0.5, 0.49, 0.8, 0.2, 0.51]
    assert _run(policy, levels) == [1, 3, 5]  # >= threshold, the boundary included
    assert policy.decide(6, 0.6, 0.9) == "threshold"
    assert policy.decide(7, 0.7, 0.1) is None


def test_threshold_min_gap_in_seconds() -> None:
    # 10 Hz, always above: with a 1 s gap the events are every 10 frames
    policy = ThresholdPolicy(0.5, min_gap_s=1.0)
    times = [i * 0.25 for i in range(20)]  # 4 Hz: exact binary fractions
    assert _run(policy, [1.0] * 20, times) == [0, 4, 8, 12, 16]


def test_threshold_min_gap_counts_only_emitted_events() -> None:
    # frame 2 is held back by the gap; frame 3 is 3 frames after the event at 0, not 1 after 2
    policy = ThresholdPolicy(0.5, min_gap_frames=3)
    assert _run(policy, [1, 0, 1, 1, 1, 0, 1, 1]) == [0, 3, 6]


def test_threshold_min_gap_in_frames_and_seconds_both_apply() -> None:
    policy = ThresholdPolicy(0.5, min_gap_s=1.0, min_gap_frames=2)
    # frames 0..9 at 0.5 s: the seconds gap (2 frames) and the frames gap (2) coincide
    assert _run(policy, [1.0] * 10, [i * 0.5 for i in range(10)]) == [0, 2, 4, 6, 8]
    policy = ThresholdPolicy(0.5, min_gap_s=1.0, min_gap_frames=3)
    # frame gap is the stricter one
    assert _run(policy, [1.0] * 10, [i * 0.5 for i in range(10)]) == [0, 3, 6, 9]
    policy = ThresholdPolicy(0.5, min_gap_s=2.0, min_gap_frames=1)
    # seconds gap is the stricter one
    assert _run(policy, [1.0] * 10, [i * 0.5 for i in range(10)]) == [0, 4, 8]


def test_budget_per_minute_constant_high_level_for_three_minutes() -> None:
    policy = ThresholdPolicy(0.5, budget_per_minute=5)
    n = 10 * 180  # 10 Hz for 3 minutes
    times = np.arange(n) / 10.0
    fired = _run(policy, [1.0] * n, times)
    event_t = times[fired]
    assert len(fired) == 15
    for minute in range(3):
        in_minute = (event_t >= 60 * minute) & (event_t < 60 * (minute + 1))
        assert in_minute.sum() == 5
    # the first five frames of each minute fire as soon as the oldest event left the window
    # (10 Hz times such as 120.1 - 60.1 are not exact in binary; 8 Hz times are)
    policy = ThresholdPolicy(0.5, budget_per_minute=5)
    n = 8 * 180
    fired = _run(policy, [1.0] * n, np.arange(n) * 0.125)
    assert fired == [0, 1, 2, 3, 4, 480, 481, 482, 483, 484, 960, 961, 962, 963, 964]
    # and no sliding window of 60 s holds more than 5 (brute force over every event as an end;
    # an earlier event counts while end - t_e < 60 s, the policy's own definition)
    for end in event_t:
        assert ((end - event_t < BUDGET_WINDOW_S) & (event_t <= end)).sum() <= 5


def test_budget_window_is_sliding_not_calendar_minutes() -> None:
    # bursts at 50-59 s and at 60-69 s: calendar minutes would allow 5 + 5 within 20 s
    policy = ThresholdPolicy(0.5, budget_per_minute=5)
    times = [50.0 + i for i in range(20)]
    fired = [t for i, t in enumerate(times) if policy.decide(i, t, 1.0)]
    assert fired == [50.0, 51.0, 52.0, 53.0, 54.0]
    # the sixth event is only allowed at >= 110 s
    assert policy.decide(20, 109.5, 1.0) is None
    assert policy.decide(21, 110.0, 1.0) == "threshold"


def test_threshold_live_tuning_by_name_and_attribute() -> None:
    policy = ThresholdPolicy(0.8, min_gap_s=0.0)
    assert policy.params() == {
        "threshold": 0.8,
        "min_gap_s": 0.0,
        "min_gap_frames": 0.0,
        "budget_per_minute": 0.0,
    }
    assert policy.decide(0, 0.0, 0.6) is None
    policy.set_param("threshold", 0.5)  # as a MAVLink PARAM_SET would
    assert policy.decide(1, 0.1, 0.6) == "threshold"
    policy.set_param("min_gap_frames", 5.0)  # REAL32 integral value
    assert policy.min_gap_frames == 5
    assert policy.decide(2, 0.2, 0.9) is None
    policy.min_gap_s = 2.0
    policy.set_param("budget_per_minute", 3.0)
    assert policy.budget_per_minute == 3
    policy.set_param("budget_per_minute", 0.0)  # 0 switches the budget off
    assert policy.budget_per_minute is None
    with pytest.raises(ValueError, match="unknown parameter 'gain'"):
        policy.set_param("gain", 1.0)
    with pytest.raises(ValueError, match="min_gap_frames must be an integer"):
        policy.set_param("min_gap_frames", 2.5)
    with pytest.raises(ValueError, match="threshold must be finite"):
        policy.threshold = float("inf")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"threshold": float("nan")}, "threshold must be finite"),
        ({"threshold": 0.5, "min_gap_s": -1.0}, "min_gap_s must be >= 0"),
        ({"threshold": 0.5, "min_gap_frames": -2}, "min_gap_frames must be >= 0"),
        ({"threshold": 0.5, "budget_per_minute": -1}, "budget_per_minute must be >= 0"),
        ({"threshold": 0.5, "budget_per_minute": 1.5}, "budget_per_minute must be an integer"),
    ],
)
def test_threshold_validation(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        ThresholdPolicy(**kwargs)


def test_nan_level_is_rejected() -> None:
    with pytest.raises(ValueError, match="NaN"):
        ThresholdPolicy(0.5).decide(0, 0.0, float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        RankPolicy(1, 5).decide(0, 0.0, float("nan"))


def test_time_going_backwards_restarts_gap_and_budget() -> None:
    policy = ThresholdPolicy(0.5, min_gap_s=10.0)
    assert policy.decide(0, 100.0, 1.0) == "threshold"
    assert policy.decide(1, 101.0, 1.0) is None
    # a looping file: t starts again at 0 - the gap is not measured across the jump
    assert policy.decide(0, 0.0, 1.0) == "threshold"


# ---------------------------------------------------------------------------------------------
# RankPolicy


def _rank_reference(levels: np.ndarray, top_k: int, window: int) -> list[bool]:
    """Brute force: frame t is an event iff #(levels in the last n ending at t that are >= its own) <= K."""
    out = []
    for t in range(len(levels)):
        past = levels[max(0, t - window + 1) : t + 1]
        out.append(int((past >= levels[t]).sum()) <= top_k)
    return out


@pytest.mark.parametrize("top_k, window", [(1, 1), (1, 10), (3, 10), (5, 50), (20, 300), (7, 7)])
def test_rank_policy_equals_brute_force(top_k: int, window: int) -> None:
    rng = np.random.default_rng(top_k * 1000 + window)
    levels = rng.random(1500)
    levels[rng.integers(0, 1500, 200)] = 0.5  # plenty of ties
    policy = RankPolicy(top_k, window)
    got = [policy.decide(i, i / 10.0, lv) is not None for i, lv in enumerate(levels)]
    assert got == _rank_reference(levels, top_k, window)


def test_rank_policy_by_hand_with_conservative_ties() -> None:
    policy = RankPolicy(top_k=2, window=3)
    levels = [0.5, 0.5, 0.5, 0.9, 0.1, 0.9, 0.9]
    got = [policy.decide(i, float(i), lv) for i, lv in enumerate(levels)]
    # frame 2: three 0.5s tie, each tie counts against it -> rank 3 > 2
    # frame 6: window (0.1, 0.9, 0.9) -> rank 2 <= 2
    assert got == ["rank", "rank", None, "rank", None, "rank", "rank"]
    assert policy.rank(0.95) == 0 and policy.rank(0.9) == 2 and policy.rank(0.0) == 3


def test_rank_policy_has_no_leakage() -> None:
    rng = np.random.default_rng(7)
    levels = rng.random(600)
    first = RankPolicy(3, 40)
    before = [first.decide(i, i / 10.0, lv) for i, lv in enumerate(levels)]
    changed = levels.copy()
    changed[300:] = rng.random(300) * 5  # the future is different
    second = RankPolicy(3, 40)
    after = [second.decide(i, i / 10.0, lv) for i, lv in enumerate(changed)]
    assert after[:300] == before[:300]
    assert after[300:] != before[300:]


def test_rank_policy_k_equals_n_makes_every_frame_an_event() -> None:
    rng = np.random.default_rng(3)
    policy = RankPolicy(25, 25)
    levels = np.concatenate([rng.random(200), np.full(50, 0.3)])
    assert all(policy.decide(i, i / 10.0, lv) == "rank" for i, lv in enumerate(levels))


def test_rank_policy_gap_budget_and_min_history() -> None:
    # a rising ramp: every frame is the maximum of its window
    ramp = np.linspace(0, 1, 50)
    assert _run(RankPolicy(1, 10), ramp) == list(range(50))
    assert _run(RankPolicy(1, 10, min_gap_frames=5), ramp) == list(range(0, 50, 5))
    assert _run(RankPolicy(1, 10, min_history=10), ramp) == list(range(9, 50))
    times = np.arange(50) * 2.0  # 0.5 Hz: 100 s in all
    assert _run(RankPolicy(1, 10, budget_per_minute=2), ramp, times) == [0, 1, 30, 31]


def test_rank_policy_live_tuning_keeps_k_le_n() -> None:
    policy = RankPolicy(2, 5)
    for i, lv in enumerate([0.1, 0.2, 0.3, 0.4, 0.5]):
        policy.decide(i, float(i), lv)
    assert policy.params()["top_k"] == 2.0 and policy.params()["window"] == 5.0
    with pytest.raises(ValueError, match="top_k must be <= window"):
        policy.set_param("top_k", 6.0)
    with pytest.raises(ValueError, match="window must be >= top_k"):
        policy.set_param("window", 1.0)
    policy.set_param("window", 2.0)  # keeps the newest two levels: 0.4, 0.5
    assert policy.rank(0.45) == 1
    policy.set_param("top_k", 1.0)
    assert policy.decide(5, 5.0, 0.45) is None  # window (0.5, 0.45): rank 2 > 1
    assert policy.decide(6, 6.0, 0.46) == "rank"  # window (0.45, 0.46)


@pytest.mark.parametrize(
    "args, message",
    [
        ((0, 10), "top_k must be >= 1"),
        ((1, 0), "window must be >= 1"),
        ((11, 10), "top_k must be <= window"),
        ((1.5, 10), "top_k must be an integer"),
    ],
)
def test_rank_policy_validation(args, message) -> None:
    with pytest.raises(ValueError, match=message):
        RankPolicy(*args)


def test_rank_policy_is_fast_for_large_windows() -> None:
    import time

    rng = np.random.default_rng(1)
    levels = rng.random(20000)
    policy = RankPolicy(50, 5000)
    start = time.perf_counter()
    for i, lv in enumerate(levels):
        policy.decide(i, i / 30.0, lv)
    per_frame_us = (time.perf_counter() - start) / len(levels) * 1e6
    assert per_frame_us < 200  # a few microseconds in practice


# ---------------------------------------------------------------------------------------------
# EventSignal and EventDetector

from vismem.core.errors import StateError  # noqa: E402
from vismem.runtime.calibration import (  # noqa: E402
    CALIBRATION_KEY,
    DEFAULT_K,
    MAD_FLOOR,
    MAX_KEPT_CELL_VALUES,
    MAX_KEPT_SCORES,
    Distribution,
    RunningDistribution,
    ScoreCalibration,
)
from vismem.runtime.events import (  # noqa: E402
    DETECTOR_PARAMS,
    POOLED_MIN_MAD_SHARE,
    EventDetector,
    EventSignal,
)
from vismem.runtime.loop import LoopOptions, build_detector  # noqa: E402


def _quiet(n: int, seed: int = 0, level: float = 0.1, spread: float = 0.01) -> list[float]:
    return list(level + spread * np.random.default_rng(seed).standard_normal(n))


def _detect(detector: EventDetector, scores, fps: float = 10.0) -> tuple[list[int], list[float]]:
    events, levels = [], []
    for i, score in enumerate(scores):
        decision = detector.update(i, i / fps, float(score))
        levels.append(decision.signal)
        if decision.event:
            events.append(i)
    return events, levels


def test_signals_against_numpy() -> None:
    scores = np.array(_quiet(300, seed=3, spread=0.2))
    previous = np.concatenate([[np.nan], scores[:-1]])
    want = {
        "score": scores,
        "mean": np.array([scores[max(0, i - 2) : i + 1].mean() for i in range(300)]),
        "max": np.array([scores[max(0, i - 2) : i + 1].max() for i in range(300)]),
        "min": np.array([scores[max(0, i - 2) : i + 1].min() for i in range(300)]),
        "rise": np.nan_to_num(scores - previous, nan=0.0),
        "onset": np.array([0.0] + [scores[i] - np.median(scores[max(0, i - 20) : i]) for i in range(1, 300)]),
    }
    mads = [
        np.median(np.abs(scores[max(0, i - 20) : i] - np.median(scores[max(0, i - 20) : i])))
        for i in range(1, 300)
    ]
    want["zscore"] = np.concatenate([[0.0], (want["onset"][1:]) / np.maximum(mads, MAD_FLOOR)])
    for kind, expected in want.items():
        got = EventSignal(kind, 3, 20).replay(scores)
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12, err_msg=kind)


def _maps(n: int, seed: int = 0, shape: tuple[int, int] = (6, 6)) -> np.ndarray:
    return 0.1 + 0.05 * np.random.default_rng(seed).random((n, *shape))


def test_cell_rise_is_the_mean_of_the_largest_cell_rises() -> None:
    """Against float64 by hand: 0 on the first frame, then the mean of the C largest per-cell rises
    (C capped at the cells there are); a new map shape starts afresh; no map is a one-cell map."""
    maps = _maps(40, seed=5)
    maps[20, 2, 3] += 0.6  # a thing lights up one cell
    scores = maps.reshape(40, -1).max(1)
    for cells in (1, 3, 36, 50):
        want = cell_rise_levels(maps, cells)
        signal = EventSignal("cell_rise", cells=cells)
        got = [signal.update(score, cell_map) for score, cell_map in zip(scores, maps)]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, err_msg=str(cells))
        assert signal.replay(scores, list(maps)) == got  # replay is a fresh signal, this one untouched
    signal = EventSignal("cell_rise", cells=3)
    assert (signal.name, signal.uses_cells, EventSignal("rise").uses_cells) == ("cell_rise3", True, False)
    levels = signal.replay(scores, list(maps))
    assert int(np.argmax(levels)) == 20  # the frame the cell lit up
    # without maps each score is a one-cell map: the rise of the score
    assert signal.replay(scores) == pytest.approx(EventSignal("rise").replay(scores), abs=1e-15)
    signal.update(0.2, maps[0])
    assert signal.update(0.2, maps[1, :4, :4]) == 0.0  # another shape: no previous frame to rise from
    signal.reset()
    assert signal.update(0.2, maps[2]) == 0.0
    with pytest.raises(ValueError, match="scored cells must be finite"):
        signal.update(0.2, np.full((6, 6), np.nan))
    with pytest.raises(ValueError, match="40 scores but 3 score maps"):
        signal.replay(scores, list(maps[:3]))
    with pytest.raises(ValueError, match="cells must be >= 1"):
        EventSignal("cell_rise", cells=0)


def test_local_rise_against_float64_by_hand() -> None:
    """The default signal, against the cell-by-cell oracle, on maps where a thing lights up a middle
    cell, a thing an edge cell, new ground a whole side, and a shake moves a bright cell over."""
    maps = _maps(40, seed=7)
    maps[10, 2, 3] += 0.6  # a thing in the middle
    maps[15, 0, 2] += 0.6  # a thing on the top side
    maps[20, :, 5] += 0.6  # new ground along the right side
    maps[25, 3, 3] += 0.7  # a bright cell ...
    maps[26, 3, 4] += 0.7  # ... that a shake moves one cell over
    scores = maps.reshape(40, -1).max(1)
    for cells in (1, 4, 36, 50):
        signal = EventSignal("local_rise", cells=cells)
        got = [signal.update(score, cell_map) for score, cell_map in zip(scores, maps)]
        np.testing.assert_allclose(got, local_rise_levels(maps, cells), rtol=1e-12, atol=1e-12)
        assert signal.replay(scores, list(maps)) == got
    signal = EventSignal()
    assert (signal.kind, signal.name, signal.uses_cells) == ("local_rise", "local_rise4", True)
    ones = EventSignal("local_rise", cells=1).replay(scores, list(maps))
    plain = EventSignal("cell_rise", cells=1).replay(scores, list(maps))
    for frame in (10, 15):  # a thing keeps its rise, in the middle as on a side
        assert ones[frame] == pytest.approx(plain[frame], abs=0.06) and ones[frame] > 0.5
    assert plain[20] > 0.5 and ones[20] < 0.06  # a whole side coming in is the view moving
    assert plain[26] > 0.5 and ones[26] < 0.06  # content moved in from a neighbour is no rise
    # maps of other shapes, with sides (3 rows and columns or more) and without
    for shape in ((3, 3), (3, 6), (6, 3), (2, 2), (2, 6), (6, 1)):
        other = _maps(30, seed=9, shape=shape)
        other[12, shape[0] // 2, shape[1] // 2] += 0.5
        other[20, 0, :] += 0.5
        got = EventSignal("local_rise", cells=2).replay(list(other.reshape(30, -1).max(1)), list(other))
        np.testing.assert_allclose(
            got, local_rise_levels(other, 2), rtol=1e-12, atol=1e-12, err_msg=str(shape)
        )
    # a whole side coming in: no rise where the map has sides (3 x 3), a rise where it has none (2 x 3)
    for rows, rise in ((3, 0.0), (2, 0.5)):
        flat, top = np.full((rows, 3), 0.1), np.full((rows, 3), 0.1)
        top[0] += 0.5
        assert EventSignal("local_rise", cells=1).replay([0.1, 0.6], [flat, top])[1] == pytest.approx(rise)
    # a 1-D map is one row; no map is a one-cell map, whose local rise is the rise of the score
    row = maps[:, 2, :]
    np.testing.assert_allclose(
        EventSignal("local_rise", cells=2).replay(list(scores), list(row)),
        local_rise_levels(row[:, None, :], 2),
        rtol=1e-12,
        atol=1e-12,
    )
    assert signal.replay(scores) == pytest.approx(EventSignal("rise").replay(scores), abs=1e-15)
    with pytest.raises(ValueError, match="must be a 2-D map, got 3 dimensions"):
        signal.update(0.2, np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="scored cells must be numbers"):
        signal.update(0.2, [["a"]])


def test_a_cell_signal_pools_the_calibrations_cell_maps() -> None:
    """The pooled rule replays the held-out frames' kept cells through the run's cell signal; a
    calibration that kept no cells is the raise rule (its distribution) or, of another signal, none."""
    held_maps = _maps(20, seed=1)
    held = list(held_maps.reshape(20, -1).max(1))
    signal = EventSignal("cell_rise")
    reference = np.asarray(signal.calibration_levels(held, list(held_maps)))
    assert reference.tolist() == signal.replay(held, list(held_maps))[1:]  # frame 0's 0 is no level
    calibration = ScoreCalibration.of("k", signal.name, held, list(reference), list(held_maps))
    assert len(calibration.cell_maps) == 20 and np.shape(calibration.cell_maps[0]) == (6, 6)
    detector = EventDetector(ThresholdPolicy(0.0), EventSignal("cell_rise"), k=10.0, calibration=calibration)
    assert detector.threshold == pytest.approx(_robust(reference, 10.0), rel=1e-6)
    flight = _maps(60, seed=2)
    flight[30, 1, 1] += 0.8
    events = [
        i
        for i, cell_map in enumerate(flight)
        if detector.update(i, i / 10, float(cell_map.max()), cell_map).event
    ]
    assert events == [30]
    # another cell count replays the kept cells; without them only the same signal's distribution is used
    other = EventDetector(ThresholdPolicy(0.0), EventSignal("cell_rise", cells=1), calibration=calibration)
    assert other.threshold_source == "calibration"
    no_cells = replace(calibration, cell_maps=())
    same = EventDetector(ThresholdPolicy(0.0), EventSignal("cell_rise"), k=10.0, calibration=no_cells)
    assert same.threshold == pytest.approx(calibration.signal_distribution.threshold(10.0))
    assert (
        EventDetector(
            ThresholdPolicy(0.0), EventSignal("cell_rise", cells=1), calibration=no_cells
        ).threshold_source
        == "adaptive"
    )


def test_a_cell_rise_calibration_is_replayed_through_the_local_rise() -> None:
    """A state learned when cell_rise was the default kept its held-out frames' scored cells: the
    default detector replays them through local_rise and derives its threshold from that."""
    held_maps = _maps(20, seed=8)
    held = list(held_maps.reshape(20, -1).max(1))
    former = EventSignal("cell_rise", cells=3)
    saved = ScoreCalibration.of(
        "key", former.name, held, former.calibration_levels(held, list(held_maps)), list(held_maps)
    )
    calibration = ScoreCalibration.from_extra(json.loads(json.dumps({CALIBRATION_KEY: saved.to_extra()})))
    detector = build_detector(LoopOptions(calibration=calibration), "key")
    assert (detector.signal.name, detector.threshold_source) == ("local_rise4", "calibration")
    kept = np.array(calibration.cell_maps, dtype=np.float64)
    want = _robust(np.array(local_rise_levels(kept, 4)[1:]), DEFAULT_K)
    assert detector.threshold == pytest.approx(want, rel=1e-9)
    assert want != pytest.approx(calibration.signal_distribution.threshold(DEFAULT_K))  # not cell_rise's


def test_a_calibrations_cell_maps_round_trip_and_bad_ones_are_one_line() -> None:
    held_maps = _maps(8, seed=3, shape=(3, 4))
    held = list(held_maps.reshape(8, -1).mean(1))
    calibration = ScoreCalibration.of(
        "k",
        "cell_rise3",
        held,
        EventSignal("cell_rise", cells=3).calibration_levels(held, list(held_maps)),
        list(held_maps),
    )
    extra = json.loads(json.dumps({CALIBRATION_KEY: calibration.to_extra()}))
    assert ScoreCalibration.from_extra(extra) == calibration
    np.testing.assert_array_equal(np.array(calibration.cell_maps), held_maps.astype(np.float32))
    assert calibration.to_extra()["cell_maps"][0][0][0] == float(str(np.float32(held_maps[0, 0, 0])))
    with pytest.raises(ValueError, match="8 held-out scores but 3 cell maps"):
        ScoreCalibration.of("k", "cell_rise3", held, held, list(held_maps[:3]))
    legacy = {CALIBRATION_KEY: {k: v for k, v in calibration.to_extra().items() if k != "cell_maps"}}
    assert ScoreCalibration.from_extra(legacy).cell_maps == ()  # a state from before the cells
    for bad, message in (
        ([[[0.1, np.nan]]] * 8, "finite"),
        ([[[0.1, 0.2]], [[0.1]]], "one shape"),
        ([[[0.1]]] * 9, "at most 8 maps"),
        ([[0.1, 0.2]], "2-D"),
        ("cells", "at most 8 maps"),
        ([[[True, 0.1]]], "numbers only"),
        ([[["0.1"]]], "numbers only"),
        ([[[0.1, 0.2], [0.1]]], "each row as long"),
        ([[[1e40]]], "float32"),
    ):
        damaged = json.loads(json.dumps({CALIBRATION_KEY: calibration.to_extra()}))
        damaged[CALIBRATION_KEY]["cell_maps"] = bad
        with pytest.raises(StateError, match=message) as error:
            ScoreCalibration.from_extra(damaged)
        assert "\n" not in str(error.value)
    # a long holdout keeps the last frames' cells, at most MAX_KEPT_CELL_VALUES values and never more
    # frames than the scores kept; the replay pairs them with the last scores
    many = _maps(3000, seed=4, shape=(6, 6))
    scores = list(many.reshape(3000, -1).max(1))
    kept = ScoreCalibration.of("k", "cell_rise3", scores, scores, list(many))
    assert len(kept.cell_maps) == MAX_KEPT_CELL_VALUES // 36 and len(kept.scores) == MAX_KEPT_SCORES
    np.testing.assert_array_equal(np.array(kept.cell_maps[-1]), many[-1].astype(np.float32))
    small = _maps(3000, seed=5, shape=(2, 2))
    scores = list(small.reshape(3000, -1).max(1))
    kept = ScoreCalibration.of("k", "other", scores, scores, list(small))
    assert len(kept.cell_maps) == len(kept.scores) == MAX_KEPT_SCORES  # 2000 maps, not 5000
    assert ScoreCalibration.from_extra(json.loads(json.dumps({CALIBRATION_KEY: kept.to_extra()}))) == kept
    detector = EventDetector(
        ThresholdPolicy(0.0), EventSignal("cell_rise", cells=2), k=10.0, calibration=kept
    )
    by_hand = cell_rise_levels(small[-MAX_KEPT_SCORES:].astype(np.float32).astype(np.float64), 2)[1:]
    assert detector.threshold == pytest.approx(_robust(np.array(by_hand), 10.0), rel=1e-9)


def test_a_calibration_of_several_runs_replays_each_afresh() -> None:
    """The folds of ``vismem learn`` are runs of consecutive frames: a per-cell signal starts again
    at each (its first frame is 0, never a rise from the last frame of the run before), in the
    calibration, in its JSON round trip and when another signal replays its kept cells."""
    maps = _maps(15, seed=11).astype(np.float32).astype(np.float64)  # as a calibration keeps them
    scores = list(maps.reshape(15, -1).max(1))
    runs = (5, 4, 6)
    signal = EventSignal()
    levels = signal.replay(scores, list(maps), runs)
    by_hand = (
        local_rise_levels(maps[:5], 4) + local_rise_levels(maps[5:9], 4) + local_rise_levels(maps[9:], 4)
    )
    np.testing.assert_allclose(levels, by_hand, rtol=1e-9, atol=1e-12)
    assert levels != pytest.approx(signal.replay(scores, list(maps)))  # not one run
    # each run's first frame reads 0, no level: the calibration leaves those out
    measured = [level for i, level in enumerate(by_hand) if i not in (0, 5, 9)]
    np.testing.assert_allclose(signal.calibration_levels(scores, list(maps), runs), measured, rtol=1e-9)
    levels = signal.calibration_levels(scores, list(maps), runs)
    calibration = ScoreCalibration.of("key", signal.name, scores, levels, list(maps), runs)
    assert calibration.runs == runs and calibration.kept_runs(15) == runs
    assert calibration.kept_runs(12) == (2, 4, 6) and calibration.kept_runs(6) == (6,)
    extra = json.loads(json.dumps({CALIBRATION_KEY: calibration.to_extra()}))
    assert ScoreCalibration.from_extra(extra) == calibration
    detector = build_detector(LoopOptions(calibration=calibration), "key")
    assert detector.threshold == pytest.approx(_robust(np.array(measured), DEFAULT_K), rel=1e-9)
    assert "over 15 held-out preflight frames" in detector.describe()
    # another signal replays the kept cells run by run
    other = EventDetector(ThresholdPolicy(0.0), EventSignal("cell_rise", cells=2), calibration=calibration)
    cells = np.array(calibration.cell_maps, dtype=np.float64)
    want = (
        cell_rise_levels(cells[:5], 2)[1:]
        + cell_rise_levels(cells[5:9], 2)[1:]
        + cell_rise_levels(cells[9:], 2)[1:]
    )
    assert other.threshold == pytest.approx(_robust(np.array(want), DEFAULT_K), rel=1e-9)
    # one run is stored as none, and a state from before the runs is one run
    single = ScoreCalibration.of(
        "key", signal.name, scores, signal.replay(scores, list(maps)), list(maps), [15]
    )
    assert single.runs == () and single.kept_runs(15) == (15,)
    legacy = {CALIBRATION_KEY: {k: v for k, v in single.to_extra().items() if k != "runs"}}
    assert ScoreCalibration.from_extra(legacy) == single
    with pytest.raises(ValueError, match="runs must add up to the 15 held-out frames, got 14"):
        signal.replay(scores, list(maps), (5, 9))
    with pytest.raises(ValueError, match="add up to the 15 held-out frames, got 14"):
        ScoreCalibration.of("key", signal.name, scores, levels, list(maps), (5, 9))
    with pytest.raises(ValueError, match="add up to the 15 held-out frames, got 3"):
        ScoreCalibration.of("key", signal.name, scores, levels, list(maps), (3,))  # one run is checked too
    with pytest.raises(ValueError, match="positive"):
        signal.replay(scores, list(maps), (16, -1))
    # a signal that does not compare with earlier frames keeps every frame's level
    assert EventSignal("score").calibration_levels(scores, runs=runs) == pytest.approx(scores)
    too_many = json.loads(json.dumps(extra))
    too_many[CALIBRATION_KEY]["scores"] *= 2
    with pytest.raises(StateError, match="30 scores kept for 15 held-out frames"):
        ScoreCalibration.from_extra(too_many)
    for bad, message in (
        ([3], "add up to the 15 held-out frames, got 3"),
        ([5, 4, 5], "add up to the 15"),
        ([5, 0, 10], "positive"),
        ([5, 4.5, 5.5], "positive"),
        ("5,10", "list"),
        ([True, 14], "positive"),
    ):
        damaged = json.loads(json.dumps(extra))
        damaged[CALIBRATION_KEY]["runs"] = bad
        with pytest.raises(StateError, match=message) as error:
            ScoreCalibration.from_extra(damaged)
        assert "\n" not in str(error.value)


def test_a_calibration_the_signal_cannot_replay_is_not_used_and_said(caplog) -> None:
    """A state from before the per-cell signal: its calibration of the rise kept no score maps, so
    the default signal cannot be replayed over it; the run adapts online and says why."""
    held = _quiet(20, seed=2)
    old = ScoreCalibration.of("key", "rise", held, EventSignal("rise").calibration_levels(held))
    with caplog.at_level("WARNING"):
        detector = build_detector(LoopOptions(calibration=old), "key")
    assert detector.calibration == old and detector.threshold_source == "adaptive"
    assert "the preflight calibration of rise cannot be replayed through it" in detector.describe()
    assert (
        f"calibration of the rise signal kept too little to replay through the {EventSignal().name} signal"
        in caplog.text
    )
    caplog.clear()
    with caplog.at_level("WARNING"):
        rise = build_detector(LoopOptions(calibration=old, signal="rise"), "key")
    assert rise.threshold_source == "calibration" and caplog.text == ""


def test_running_distribution_matches_numpy() -> None:
    values = np.random.default_rng(1).random(500)
    running = RunningDistribution(37)
    for i, value in enumerate(values):
        running.add(value)
        window = values[max(0, i - 36) : i + 1]
        assert running.median() == pytest.approx(np.median(window), abs=1e-15)
        assert running.mad() == pytest.approx(np.median(np.abs(window - np.median(window))), abs=1e-15)


def test_running_distribution_pools_a_fixed_reference_with_its_window() -> None:
    rng = np.random.default_rng(2)
    reference, values = rng.random(20), rng.random(300)
    running = RunningDistribution(50, reference)
    assert len(running) == 0 and running.size == 20
    assert running.median() == pytest.approx(np.median(reference), abs=1e-15)
    for i, value in enumerate(values):
        running.add(value)
        pooled = np.concatenate([reference, values[max(0, i - 49) : i + 1]])
        assert len(running) == min(i + 1, 50) and running.size == pooled.size
        assert running.median() == pytest.approx(np.median(pooled), abs=1e-15)
        assert running.mad() == pytest.approx(np.median(np.abs(pooled - np.median(pooled))), abs=1e-15)
    running.clear()
    assert running.size == 0 and running.reference == ()
    with pytest.raises(ValueError, match="finite"):
        RunningDistribution(5, [0.1, float("nan")])


def test_a_spike_fires_on_its_frame_not_later() -> None:
    scores = _quiet(60)
    scores[40] = 0.6
    for kind in ("rise", "score", "max", "onset", "zscore"):
        events, _ = _detect(EventDetector(ThresholdPolicy(0.0), EventSignal(kind, 3, 20)), scores)
        assert events == [40], kind
    # the causal mean it replaces reaches a spike's height late and lower: with the same rule it
    # fires on frame 40 only because the spike is far above the noise, and a 3-frame step of the
    # same height would have reached the mean's full level only on frame 42
    mean = EventSignal("mean", 3).replay(scores)
    assert mean[40] == pytest.approx(np.mean(scores[38:41]))


def test_hysteresis_stops_a_second_event_on_one_plateau() -> None:
    scores = _quiet(40) + [0.6] * 30 + [0.58, 0.62] * 10 + _quiet(30, seed=1)
    with_hysteresis = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), threshold=0.4, rearm=0.5)
    assert _detect(with_hysteresis, scores)[0] == [40]  # one event for the whole plateau (5 s)
    without = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), threshold=0.4, rearm=None)
    # without hysteresis the plateau fires again every min gap (0 here: every frame)
    assert len(_detect(without, scores)[0]) > 1
    # after the level fell below the off-threshold the detector is armed again
    again = scores + [0.6] * 5
    rearmed = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), threshold=0.4)
    assert _detect(rearmed, again)[0] == [40, 120]
    # the derived threshold with the same hysteresis: one event for the plateau too
    assert _detect(EventDetector(ThresholdPolicy(0.0), EventSignal("score")), scores)[0] == [40]


def test_gap_and_budget_still_hold() -> None:
    scores = []
    for _ in range(200):
        scores += _quiet(4, seed=len(scores)) + [0.9]  # a spike every 5 frames (0.5 s at 10 fps)
    gap = EventDetector(ThresholdPolicy(0.0, min_gap_s=2.0), EventSignal("rise"))
    events, _ = _detect(gap, scores)
    assert len(events) > 10 and min(np.diff(events)) >= 20  # 2 s = 20 frames
    budget = EventDetector(ThresholdPolicy(0.0, budget_per_minute=3), EventSignal("rise"))
    events, _ = _detect(budget, scores)
    frames = np.array(events)  # 600 frames = 60 s
    assert all(((frames > f - 600) & (frames <= f)).sum() <= 3 for f in frames) and len(events) == 3 * 2


def test_calibrated_threshold_is_median_plus_k_mad_of_the_held_out_signal() -> None:
    held_out = _quiet(40, seed=5, spread=0.03)
    signal = EventSignal("rise")
    calibration = ScoreCalibration.of(
        "top_k_density", signal.name, held_out, signal.calibration_levels(held_out)
    )
    levels = np.diff(np.asarray(held_out, dtype=np.float64))  # no rise at the first frame
    want = np.median(levels) + 4.0 * np.median(np.abs(levels - np.median(levels)))
    detector = EventDetector(ThresholdPolicy(0.0), EventSignal("rise"), k=4.0, calibration=calibration)
    assert detector.threshold_source == "calibration" and detector.threshold == pytest.approx(want, rel=1e-12)
    # another signal replays the kept scores: its own distribution
    other = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), k=4.0, calibration=calibration)
    scores = np.asarray(held_out)
    assert other.threshold == pytest.approx(
        np.median(scores) + 4 * np.median(np.abs(scores - np.median(scores)))
    )
    assert "held-out preflight frames" in detector.describe() and "40" in detector.describe()


def test_a_calibrated_detector_can_fire_on_frame_0_only_above_the_calibration() -> None:
    held_out = _quiet(40, seed=5, spread=0.03)
    calibration = ScoreCalibration.of("top_k_density", "score", held_out, held_out)
    calm = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), calibration=calibration)
    assert _detect(calm, [0.1] + _quiet(10))[0] == []
    new_scene = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), calibration=calibration)
    assert _detect(new_scene, [0.9] + _quiet(10))[0] == [0]  # a calibration: no warm-up needed


def test_online_adaptation_without_calibration() -> None:
    scores = [0.9] + _quiet(99, spread=0.01) + [0.5] + _quiet(50, seed=2, spread=0.01)
    detector = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), k=6.0, warmup=10)
    assert detector.threshold is None and detector.threshold_source == "adaptive"
    events, levels = _detect(detector, scores)
    assert events == [100]  # frame 0 is in the warm-up; the quiet frames stay below median + 6 MAD
    past = np.asarray(levels[-100:])
    assert detector.threshold == pytest.approx(
        np.median(past) + 6 * np.median(np.abs(past - np.median(past)))
    )
    # a scene ten times louder: the same rule, the same single event
    loud = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), k=6.0, warmup=10)
    assert _detect(loud, [10 * s for s in scores])[0] == [100]
    # a flat history does not put the threshold on the median
    flat = EventDetector(ThresholdPolicy(0.0), EventSignal("score"))
    assert _detect(flat, [0.2] * 50)[0] == []


def test_the_raise_rule_raises_a_calm_calibration() -> None:
    calm = _quiet(40, spread=0.001)
    calibration = ScoreCalibration.of("top_k_density", "score", calm, calm)
    flight = _quiet(200, seed=4, spread=0.05)
    detector = EventDetector(
        ThresholdPolicy(0.0), EventSignal("score"), k=6.0, calibration=calibration, rule="raise"
    )
    _detect(detector, flight)
    past = np.asarray(flight[-100:])
    online = np.median(past) + 6 * np.median(np.abs(past - np.median(past)))
    assert detector.threshold == pytest.approx(max(online, calibration.signal_distribution.threshold(6.0)))
    assert detector.threshold > calibration.signal_distribution.threshold(6.0)


def _robust(values: np.ndarray, k: float) -> float:
    """The float64 oracle of the threshold rule: median + k MAD."""
    median = np.median(values)
    return float(median + k * np.median(np.abs(values - median)))


def test_the_pooled_rule_is_median_plus_k_mad_of_held_out_and_history_together() -> None:
    held_out = _quiet(20, seed=3, spread=0.02)
    calibration = ScoreCalibration.of(
        "top_k_density", "rise", held_out, EventSignal("rise").calibration_levels(held_out)
    )
    flight = _quiet(30, seed=4, spread=0.02) + [0.9] + _quiet(150, seed=6, spread=0.02)
    detector = EventDetector(ThresholdPolicy(0.0), EventSignal("rise"), k=7.0, calibration=calibration)
    assert detector.rule == "pooled" and detector.threshold_source == "calibration"
    reference = np.diff(np.asarray(held_out, dtype=np.float64))  # no rise at the first frame
    held_mad = np.median(np.abs(reference - np.median(reference)))
    assert detector.threshold == pytest.approx(_robust(reference, 7.0), rel=1e-12)  # frame 0: held-out only
    levels = np.asarray(EventSignal("rise").replay(flight))
    for index, score in enumerate(flight):
        decision = detector.update(index, index / 10, score)
        seen = levels[max(0, index - 100) : index]  # the frames before this one, at most 100
        pooled = np.concatenate([reference, seen])
        median = np.median(pooled)
        mad = max(np.median(np.abs(pooled - median)), POOLED_MIN_MAD_SHARE * held_mad)
        assert decision.threshold == pytest.approx(median + 7.0 * mad, rel=1e-12)
        assert decision.event == (index == 30)
    assert "pooled with the last 100 frames" in detector.describe()


def test_the_pooled_rule_keeps_the_held_out_mad_over_learned_frames() -> None:
    """A flight that starts on the frames the memory learned rises by ~0: the pooled MAD would go to
    the floor and any noise would fire; it stays at the held-out MAD, and a thing still fires."""
    held_out = _quiet(6, seed=3, spread=0.05)
    calibration = ScoreCalibration.of(
        "top_k_density", "rise", held_out, EventSignal("rise").calibration_levels(held_out)
    )
    learned = [1e-7 * (1 + (i % 3)) for i in range(30)]  # ~0, as replayed learned frames score
    noise = list(0.05 + 0.01 * np.random.default_rng(8).random(20))
    flight = learned + noise + [0.9] + noise
    detector = EventDetector(ThresholdPolicy(0.0), EventSignal("rise"), k=7.0, calibration=calibration)
    events, _ = _detect(detector, flight)
    assert events == [50]
    floor = POOLED_MIN_MAD_SHARE * calibration.signal_distribution.mad
    assert POOLED_MIN_MAD_SHARE == 1.0 and detector.threshold >= 7.0 * floor
    assert "the MAD at least 1 x the held-out one" in detector.describe()


def test_the_pooled_rule_without_kept_scores_is_the_raise_rule() -> None:
    calm = _quiet(40, spread=0.001)
    distribution_only = replace(ScoreCalibration.of("top_k_density", "score", calm, calm), scores=())
    flight = _quiet(200, seed=4, spread=0.05)
    pooled = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), calibration=distribution_only)
    raised = EventDetector(
        ThresholdPolicy(0.0), EventSignal("score"), calibration=distribution_only, rule="raise"
    )
    assert _detect(pooled, flight) == _detect(raised, flight) and pooled.threshold == raised.threshold
    with pytest.raises(ValueError, match="threshold rule must be one of pooled, raise"):
        EventDetector(ThresholdPolicy(0.0), rule="max")


def test_explicit_threshold_and_k_and_rearm_live() -> None:
    detector = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), k=6.0)
    _detect(detector, _quiet(30))
    detector.set_threshold(0.3, "INT_THRESHOLD")
    assert detector.threshold == 0.3 and detector.threshold_source == "explicit"
    assert "0.3" in detector.describe() and "INT_THRESHOLD" in detector.describe()
    detector.k = 3.0  # derives the threshold again
    assert detector.threshold_source == "adaptive" and detector.threshold < 0.3
    detector.rearm = 0.25
    assert detector.rearm == 0.25
    for bad in ("rearm", "k"):
        with pytest.raises(ValueError):
            setattr(detector, bad, -1.0)
    with pytest.raises(ValueError):
        detector.rearm = 1.5


def test_detector_params_table() -> None:
    names = [param.name for param in DETECTOR_PARAMS]
    assert len(set(names)) == len(names) and all(
        len(name) <= 16 and name.startswith("INT_") for name in names
    )
    detector = EventDetector(ThresholdPolicy(0.0), EventSignal("score"))
    for param in DETECTOR_PARAMS:
        assert hasattr(detector, param.attribute), param
    # the one table: MAVLink's ranges and the vismem run flags' ranges are its ranges
    from vismem.runtime.mavlink_params import PARAM_RANGES
    from vismem.tools import run

    flags = {
        "INT_THR_K": run.THRESHOLD_K,
        "INT_THRESHOLD": run.THRESHOLD,
        "INT_REARM": run.REARM,
        "INT_MIN_GAP": run.MIN_GAP_S,
        "INT_BUDGET": run.BUDGET,
    }
    assert set(flags) == set(names)
    for param in DETECTOR_PARAMS:
        assert PARAM_RANGES[param.name] == (param.minimum, param.maximum), param
        assert (flags[param.name].low, flags[param.name].high) == (param.minimum, param.maximum), param
    # a z-score threshold (several units) fits the range
    assert run.THRESHOLD("6.5") == 6.5


def test_rearm_off_round_trips_through_the_parameter_number() -> None:
    rearm = next(param for param in DETECTOR_PARAMS if param.name == "INT_REARM")
    detector = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), rearm=None)
    saved = rearm.number(detector.rearm)
    assert saved == -1.0 and rearm.minimum <= saved <= rearm.maximum
    detector.rearm = 0.5
    detector.rearm = rearm.attribute_value(saved)
    assert detector.rearm is None
    assert rearm.attribute_value(0.0) == 0.0 and rearm.number(0.25) == 0.25


def test_rank_policy_gets_the_signal() -> None:
    scores = _quiet(50)
    scores[30] = 0.8
    detector = EventDetector(RankPolicy(1, 20, min_history=10), EventSignal("rise"))
    events, levels = _detect(detector, scores)
    assert 30 in events and detector.threshold is None and detector.threshold_source is None
    assert levels == pytest.approx(EventSignal("rise").replay(scores))


def test_distribution_round_trip_and_validation() -> None:
    values = _quiet(25, seed=9)
    distribution = Distribution.of(values)
    assert distribution.median == pytest.approx(np.median(values))
    assert distribution.quantiles["0.9"] == pytest.approx(np.quantile(values, 0.9))
    calibration = ScoreCalibration.of("global", "rise", values, EventSignal("rise").replay(values))
    assert ScoreCalibration.from_extra({"calibration": calibration.to_extra()}) == calibration
    assert ScoreCalibration.from_extra({}) is None
    from vismem.core.errors import StateError

    broken = calibration.to_extra() | {"score": {"median": "x"}}
    with pytest.raises(StateError, match="calibration is unusable"):
        ScoreCalibration.from_extra({"calibration": broken})


def test_a_warmup_longer_than_the_history_is_refused() -> None:
    with pytest.raises(ValueError, match="warmup must be at most history"):
        EventDetector(ThresholdPolicy(0.0), EventSignal("score"), history=20, warmup=21)
    assert EventDetector(ThresholdPolicy(0.0), EventSignal("score"), history=20, warmup=20).warmup == 20


def test_a_detector_reset_forgets_the_calibration_and_the_policy() -> None:
    held_out = _quiet(40, seed=5, spread=0.01)
    calibration = ScoreCalibration.of("top_k_density", "score", held_out, held_out)
    detector = EventDetector(
        ThresholdPolicy(0.0, min_gap_s=100.0), EventSignal("score"), calibration=calibration
    )
    assert _detect(detector, [0.9, 0.1, 0.9])[0] == [0]  # the gap holds the second back
    detector.reset()
    assert detector.calibration is None and detector.threshold_source == "adaptive"
    assert _detect(detector, [0.9] + _quiet(9))[0] == []  # the online warm-up again
    explicit = EventDetector(ThresholdPolicy(0.0, min_gap_s=100.0), EventSignal("score"), threshold=0.5)
    assert _detect(explicit, [0.9])[0] == [0]
    explicit.reset()
    assert explicit.threshold == 0.5 and _detect(explicit, [0.9])[0] == [0]  # no gap left over


def test_a_crossing_the_confirmation_refuses_is_no_event_and_leaves_the_policy_armed() -> None:
    """``confirm`` is asked only for a frame that would fire; a refusal neither disarms the hysteresis
    nor starts the gap, so the next frame that is confirmed fires."""
    asked: list[int] = []

    def refuse_first(frame: int) -> bool:
        asked.append(frame)
        return frame != 1

    policy = ThresholdPolicy(0.5, min_gap_s=10.0, off_threshold=0.2)
    fired = [
        policy.decide(i, float(i), level, lambda i=i: refuse_first(i))
        for i, level in enumerate([0.1, 0.9, 0.9, 0.9, 0.1, 0.9])
    ]
    assert fired == [None, None, "threshold", None, None, None]
    assert asked == [1, 2]  # below the threshold, disarmed or in the gap: never asked


def test_the_turned_recall_vetoes_a_frame_the_memory_recalls_turned() -> None:
    """The detector asks ``recall`` only when the threshold policy would fire on a per-cell signal; the
    frame fires only if its level, each cell at the lower of its own and the recalled novelty, still
    reaches the threshold (the float64 oracle of local_rise over that map); the logged level is the
    frame's own."""
    maps = _maps(6, seed=3)
    maps[3, 2, 2] += 0.8  # a thing lights up a middle cell at frame 3
    maps[5, 1, 4] += 0.8  # and another at frame 5
    scores = maps.reshape(6, -1).max(1)
    seen = maps[3].copy()
    seen[2, 2] = maps[2, 2, 2]  # read turned, frame 3's thing is one the memory has seen
    recalled = {3: seen, 5: maps[5] + 0.1}  # frame 5's thing is new under every turn
    asked: list[int] = []

    def recall(frame: int) -> np.ndarray:
        asked.append(frame)
        return recalled[frame]

    detector = EventDetector(ThresholdPolicy(0.0), EventSignal("local_rise", cells=1), threshold=0.4)
    decisions = [
        detector.update(i, float(i), score, cell_map, lambda i=i: recall(i))
        for i, (score, cell_map) in enumerate(zip(scores, maps))
    ]
    own = local_rise_levels(maps, 1)
    assert [d.signal for d in decisions] == pytest.approx(own, abs=1e-12)
    assert [d.event for d in decisions] == [False, False, False, False, False, True]
    assert asked == [3, 5]
    assert decisions[3].recalled == pytest.approx(
        local_rise_levels(np.stack([maps[2], seen]), 1)[1], abs=1e-12
    )
    assert decisions[3].recalled < 0.4 <= decisions[3].signal
    assert decisions[5].recalled == pytest.approx(own[5], abs=1e-12)  # its own map is the lower one
    assert decisions[4].recalled is None
    # the signal itself is untouched: the next frame compares with frame 3's own map
    assert EventSignal("local_rise", cells=1).replay(list(scores), list(maps)) == pytest.approx(
        own, abs=1e-12
    )
    # a recalled map of another shape is a clear error, not a broadcast
    wrong = EventDetector(ThresholdPolicy(0.0), EventSignal("local_rise", cells=1), threshold=0.4)
    for i in range(3):
        wrong.update(i, float(i), scores[i], maps[i])
    with pytest.raises(ValueError, match="turned recall gave a \\(2, 2\\) map"):
        wrong.update(3, 3.0, scores[3], maps[3], lambda: np.zeros((2, 2)))
    # a signal without a map is never rechecked
    plain = EventDetector(ThresholdPolicy(0.0), EventSignal("score"), threshold=0.4)
    assert plain.update(0, 0.0, 0.9, None, lambda: pytest.fail("asked")).event
