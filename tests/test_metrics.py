"""The paper's AUC-OP metric and the traditional metrics on hand-computable cases (vismem.tools.metrics)."""

from __future__ import annotations

import numpy as np
import pytest

from vismem.tools import metrics
from vismem.tools.metrics import MetricError, auc_op, auc_roc, online_hits, online_precision, precision_at_k


def brute_force_hits(scores, labels, deltas, tolerance, k_min, ties) -> np.ndarray:
    """The definition, literally, with loops: bool (labels, deltas, lengths)."""
    scores = np.asarray(scores, dtype=float)
    frames = scores.size
    labels = sorted(set(labels))
    out = np.zeros((len(labels), len(deltas), frames), dtype=bool)
    for i, t in enumerate(labels):
        for n in range(1, frames + 1):
            k_labels = sum(1 for j in labels if max(0, t - n + 1) <= j <= t)
            for d, delta in enumerate(deltas):
                k = max(k_min, int(np.floor(delta * k_labels + 1e-9)))
                for c in range(max(0, t - tolerance), min(frames - 1, t + tolerance) + 1):
                    window = scores[max(0, c - n + 1) : c + 1]
                    if ties == "pessimistic":
                        rank = int(np.sum(window >= scores[c]))
                    else:
                        rank = 1 + int(np.sum(window > scores[c]))
                    if rank <= k:
                        out[i, d, n - 1] = True
                        break
    return out


def reference_code_accuracy(scores, labels, delta, tolerance_frames_back_only=0) -> np.ndarray:
    """The paper's published evaluation (window sorted, hit if s_t >= the K-th largest), tol 0, all n."""
    scores = np.asarray(scores, dtype=float)
    frames = scores.size
    mask = np.zeros(frames, dtype=int)
    mask[labels] = 1
    curve = []
    for n in range(1, frames + 1):
        detect = 0
        for t in labels:
            k = max(1, int(mask[max(0, t - n + 1) : t + 1].sum() * delta))
            window = np.sort(scores[max(0, t - n + 1) : t + 1])[::-1]
            if window.shape[0] < k or scores[t] >= window[k - 1]:
                detect += 1
        curve.append(detect / len(labels))
    return np.asarray(curve)


# --------------------------------------------------------------------------- hand-computable


def test_perfect_predictor_scores_one() -> None:
    frames = 200
    labels = [10, 11, 50, 120, 121, 122, 199]
    scores = np.zeros(frames)
    scores[labels] = 1.0
    for tolerance in (0, 1, 2):
        result = online_precision(scores, labels, tolerance=tolerance)
        assert result.auc == {1.0: 1.0, 2.0: 1.0, 3.0: 1.0, 4.0: 1.0}
        assert np.all(result.curves == 1.0)
    assert precision_at_k(scores, labels, tolerance=0) == 1.0
    assert auc_roc(scores, labels, tolerance=0) == 1.0


def test_reversed_predictor_scores_delta_over_n() -> None:
    # One label at the last of 10 frames, scored below every other frame: its rank in the window
    # of length n is n, so it is a hit only while n <= delta; AUC-OP = delta / N.
    scores = np.ones(10)
    scores[9] = 0.0
    result = online_precision(scores, [9], tolerance=0)
    assert result.auc == pytest.approx({1.0: 0.1, 2.0: 0.2, 3.0: 0.3, 4.0: 0.4})
    np.testing.assert_array_equal(result.curves[0], [1] + [0] * 9)
    np.testing.assert_allclose(result.x, np.arange(1, 11) / 10)
    assert auc_roc(scores, [9], tolerance=0) == 0.0
    assert precision_at_k(scores, [9], tolerance=0) == 0.0


def test_reversed_predictor_on_long_sequence_is_low() -> None:
    rng = np.random.default_rng(1)
    labels = np.sort(rng.choice(1000, size=40, replace=False))
    truth = np.zeros(1000)
    truth[labels] = 1.0
    perfect = online_precision(truth + 0.01 * rng.random(1000), labels)
    reversed_ = online_precision(-truth + 0.01 * rng.random(1000), labels, tolerance=0)
    assert perfect.auc[1.0] == 1.0
    assert all(value < 0.05 for value in reversed_.auc.values())


def test_tolerance_accepts_a_detection_one_frame_late() -> None:
    scores = np.zeros(10)
    scores[6] = 1.0  # the peak one frame after the labelled frame 5
    late = online_precision(scores, [5], deltas=[1], tolerance=0)
    # frame 5 ties with every earlier frame (all 0): rank min(n, 6), a hit only for n = 1.
    assert late.auc[1.0] == pytest.approx(0.1)
    assert online_precision(scores, [5], deltas=[1], tolerance=1).auc[1.0] == 1.0
    assert precision_at_k(scores, [5], tolerance=1) == 1.0 and precision_at_k(scores, [5], tolerance=0) == 0.0


def test_k_in_window_counts_labels_and_delta_widens_it() -> None:
    # Labels at 2 and 3; frame 3 scores below frame 2 but above the rest.
    scores = np.array([0.0, 0.1, 0.9, 0.8, 0.2])
    hits = online_hits(scores, [2, 3], deltas=[1, 2], tolerance=0)
    # Label 3, n = 1: rank 1. n = 2: window [2, 3] has K = 2 labels, rank 2 <= 2. n = 4: still K = 2, rank 2.
    assert hits[1, 0].tolist() == [True, True, True, True, True]
    # Label 2 always ranks first.
    assert hits[0, 0].all()
    # Now frame 1 (unlabelled) beats label 3: n = 3 window [1, 3] has K = 2, rank 3 > 2 at delta 1,
    # <= 4 at delta 2.
    scores[1] = 0.85
    hits = online_hits(scores, [2, 3], deltas=[1, 2], tolerance=0)
    assert hits[1, 0].tolist() == [True, True, False, False, False]
    assert hits[1, 1].all()


def test_k_min_is_a_floor_on_the_threshold() -> None:
    scores = np.ones(10)
    scores[9] = 0.0
    assert online_precision(scores, [9], deltas=[1], tolerance=0, k_min=3).auc[1.0] == pytest.approx(0.3)


def test_constant_scores_are_not_perfect_ties_count_against() -> None:
    scores = np.zeros(100)
    labels = [20, 60]
    pessimistic = online_precision(scores, labels, tolerance=0)
    optimistic = online_precision(scores, labels, tolerance=0, ties="optimistic")
    assert pessimistic.auc[1.0] < 0.05
    assert optimistic.auc[1.0] == 1.0  # what the paper's reference code gives a constant predictor
    assert auc_roc(scores, labels, tolerance=0) == 0.5


def test_auc_roc_and_precision_hand_values() -> None:
    scores = np.array([0.1, 0.4, 0.35, 0.8])
    assert auc_roc(scores, [2, 3], tolerance=0) == pytest.approx(0.75)  # the textbook example
    assert precision_at_k(scores, [2, 3], tolerance=0) == pytest.approx(0.5)  # top 2: frames 3 and 1
    # One-to-one: two top frames next to one label claim it once.
    scores = np.array([0.0, 0.9, 1.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    assert precision_at_k(scores, [1, 7], tolerance=1) == pytest.approx(0.5)


# --------------------------------------------------------------------------- the definition


@pytest.mark.parametrize("ties", metrics.TIES)
@pytest.mark.parametrize("tolerance", [0, 1, 2])
def test_vectorised_matches_the_definition_with_loops(ties: str, tolerance: int) -> None:
    rng = np.random.default_rng(tolerance + 10 * len(ties))
    for trial in range(4):
        frames = int(rng.integers(5, 40))
        scores = rng.integers(0, 4, size=frames).astype(float)  # many ties on purpose
        labels = np.unique(rng.choice(frames, size=int(rng.integers(1, 6))))
        deltas = [1, 1.5, 2, 4]
        for k_min in (1, 2):
            fast = online_hits(scores, labels, deltas, tolerance=tolerance, k_min=k_min, ties=ties)
            slow = brute_force_hits(scores, labels, deltas, tolerance, k_min, ties)
            np.testing.assert_array_equal(fast, slow, err_msg=f"trial {trial}, k_min {k_min}")


def test_matches_the_papers_reference_evaluation() -> None:
    rng = np.random.default_rng(3)
    scores = rng.random(120)
    labels = np.sort(rng.choice(120, size=9, replace=False))
    for delta in (1, 2, 3, 4):
        ours = online_precision(scores, labels, deltas=[delta], tolerance=0, ties="optimistic")
        np.testing.assert_allclose(ours.curves[0], reference_code_accuracy(scores, labels, delta))


def test_auc_is_the_exact_integral_of_the_step_curve() -> None:
    rng = np.random.default_rng(4)
    scores, labels = rng.random(300), rng.choice(300, size=12, replace=False)
    result = online_precision(scores, labels)
    np.testing.assert_allclose([result.auc[d] for d in result.deltas], result.curves.mean(axis=1))
    # A coarse grid approximates it; the grid of every length is exact.
    coarse = online_precision(scores, labels, lengths=metrics.grid_lengths(300, 100))
    every = online_precision(scores, labels, lengths=metrics.grid_lengths(300, 300))
    assert every.auc == result.auc
    for delta in result.deltas:
        assert abs(coarse.auc[delta] - result.auc[delta]) < 0.02
    # AUC-OP grows with delta.
    values = [result.auc[d] for d in result.deltas]
    assert values == sorted(values)


# --------------------------------------------------------------------------- no leakage


@pytest.mark.parametrize("tolerance", [0, 1, 3])
def test_changing_future_scores_never_changes_a_past_hit(tolerance: int) -> None:
    rng = np.random.default_rng(5)
    frames = 150
    scores = rng.random(frames)
    labels = np.sort(rng.choice(frames, size=15, replace=False))
    before = online_hits(scores, labels, tolerance=tolerance)
    for i, t in enumerate(labels):
        cut = min(frames, t + tolerance + 1)
        for future in (np.full(frames - cut, 1e9), np.full(frames - cut, -1e9), rng.random(frames - cut)):
            changed = scores.copy()
            changed[cut:] = future
            after = online_hits(changed, labels, tolerance=tolerance)
            np.testing.assert_array_equal(after[i], before[i], err_msg=f"label {t}")


def test_hits_depend_on_the_past_window() -> None:
    # The window matters: a label that wins over 5 frames but loses over 50 is a hit only for short windows.
    scores = np.concatenate([np.full(40, 10.0), np.zeros(9), [1.0]])
    hits = online_hits(scores, [49], deltas=[1], tolerance=0)[0, 0]
    assert hits[:10].all() and not hits[10:].any()


# --------------------------------------------------------------------------- input checks


def test_bad_inputs_are_one_line_errors() -> None:
    with pytest.raises(MetricError, match="outside the sequence"):
        auc_op(np.zeros(5), [5])
    with pytest.raises(MetricError, match="not finite"):
        auc_op([0.0, float("nan"), 1.0], [1])
    with pytest.raises(MetricError, match="no labelled frames"):
        auc_op(np.zeros(5), [])
    with pytest.raises(MetricError, match="delta"):
        auc_op(np.zeros(5), [1], deltas=[0.5])
    with pytest.raises(MetricError, match="tolerance"):
        auc_op(np.zeros(5), [1], tolerance=-1)


def test_boolean_mask_labels_and_table() -> None:
    scores = np.array([0.0, 1.0, 0.0, 0.0, 2.0])
    mask = np.array([False, True, False, False, True])
    evaluation = metrics.evaluate_scores("ours", scores, mask, tolerance=0)
    assert evaluation.online.labels == 2 and evaluation.online.auc[1.0] == 1.0
    table = metrics.format_table([evaluation])
    assert "ours" in table and "AUC-OP d=2" in table and "AUC-ROC" in table
    data = evaluation.online.as_dict()
    assert data["auc_op"]["1"] == 1.0 and len(data["curves"]["x"]) == 5


def test_per_label_areas_average_to_auc_and_random_auc_roc_is_half() -> None:
    rng = np.random.default_rng(6)
    scores, labels = rng.random(400), np.sort(rng.choice(400, size=10, replace=False))
    result = online_precision(scores, labels)
    np.testing.assert_allclose(result.per_label.mean(axis=0), [result.auc[d] for d in result.deltas])
    assert result.as_dict()["per_label"][str(labels[0])]["2"] == pytest.approx(
        result.per_label[0, 1], abs=1e-4
    )
    assert "per label, d=2" in metrics.format_per_label([metrics.evaluate_scores("x", scores, labels)])
    # Tolerance pools both sides of AUC-ROC equally: random scores stay at 0.5.
    many = rng.random(20000)
    marks = np.sort(rng.choice(np.arange(10, 19990, 20), size=400, replace=False))
    for tolerance in (0, 1, 3):
        assert abs(auc_roc(many, marks, tolerance=tolerance) - 0.5) < 0.04
