"""The paper's memory ablations (section VII-A to VII-C): the qualitative claims our reproduction confirms."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vismem.tools import memory_ablation


@pytest.fixture(scope="module")
def curves() -> dict:
    return memory_ablation.run_experiments(seed=0)


def _pair(curves: dict, experiment: str) -> list[dict]:
    return list(curves[experiment].values())


def test_schedule_writes_f1_then_f2_five_times_each(curves: dict) -> None:
    for experiment in curves.values():
        for curve in experiment.values():
            assert curve["written"] == ["f1"] * 5 + ["f2"] * 5
            assert len(curve["f1"]) == len(curve["f2"]) == 10


def test_both_writing_vectors_learn_f1_before_f2_is_written(curves: dict) -> None:
    for curve in _pair(curves, "writing_protocol"):
        assert curve["f1"][4] > 0.99  # f1 recalled after its five writes
        assert curve["f2"][4] < 0.2  # f2, never written, is not


def test_tangent_write_keeps_f1_while_learning_f2_softmax_forgets(curves: dict) -> None:
    tangent, softmax = _pair(curves, "writing_protocol")
    assert min(tangent["f1"][5:]) > 0.99 and tangent["f2"][-1] > 0.99
    # softmax(gamma * D) touches every cube: f1 decays with each write of f2 and f2 is learned more slowly.
    assert all(later < earlier for earlier, later in zip(softmax["f1"][4:], softmax["f1"][5:]))
    assert softmax["f1"][-1] < 0.7 and softmax["f2"][-1] < tangent["f2"][-1] - 0.05


def test_small_capacity_forgets_f1_large_capacity_does_not(curves: dict) -> None:
    small, large = _pair(curves, "memory_capacity")
    assert small["f1"][4] > 0.99 and large["f1"][4] > 0.99
    assert small["f1"][-1] < 0.8  # overwritten by f2
    assert large["f1"][-1] > 0.99
    assert small["f2"][-1] > 0.99 and large["f2"][-1] > 0.99


def test_usage_vector_stops_small_memory_forgetting(curves: dict) -> None:
    without_usage, with_usage = _pair(curves, "usage_vector")
    assert without_usage["f1"][-1] < 0.8
    assert min(with_usage["f1"][4:]) > 0.99 and with_usage["f2"][-1] > 0.99


def test_script_writes_plots_and_curves(tmp_path: Path) -> None:
    assert memory_ablation.main(["--out", str(tmp_path)]) == 0
    for name in ("writing_protocol", "memory_capacity", "usage_vector"):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    saved = json.loads((tmp_path / "ablation.json").read_text())
    assert set(saved) == {"writing_protocol", "memory_capacity", "usage_vector"}
