"""The exported memory follows the paper's equations in float64 over whole real clips.

Free-running (never re-synchronised) on the default bundle, in each DFT lowering: the frames
above the event threshold are those of the float64 oracle, features perturbed by relative 1e-5
(another CPU's float32 encoder) change no such frame, and the scores stay within the lowering's
bounds (``BOUNDS``).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conditioning import CLIPS, deviation

from vismem.runtime.bundle import load_bundle

#: Lowering -> (least fraction of frames within 1e-3 of the oracle, largest |d score|). op
#: (float64 similarities) is the CPU default; matmul (float32 end to end) keeps the same event
#: frames but drifts where cubes compete, hence its wider bounds (bikes.mp4, whose cuts make
#: cubes compete most, is its worst clip). The measured figures per clip, and where the float32
#: lowering loses accuracy, are in docs/results.md ("Per execution provider and DFT lowering");
#: this test prints them (-s).
BOUNDS = {"op": (0.99, 1e-2), "matmul": (0.94, 5e-2)}


@pytest.mark.parametrize("lowering", list(BOUNDS))
@pytest.mark.parametrize("clip", CLIPS)
def test_free_running_graphs_follow_the_float64_equations(
    default_bundle: Path, clip: str, lowering: str
) -> None:
    result = deviation(load_bundle(default_bundle), clip, lowering)
    print(result.line())
    least_within_1e3, largest = BOUNDS[lowering]
    assert result.within_1e3 >= least_within_1e3, result.line()
    assert result.max_abs <= largest, result.line()
    assert result.event_frames_differ == 0, result.line()
    assert result.perturbed_event_frames_differ == 0, result.line()


def test_the_fourier_oracle_reads_like_the_brute_force_oracle() -> None:
    import numpy as np
    from memory_oracle import FourierOracleMemory, OracleMemory

    rng = np.random.default_rng(3)
    memory, x = rng.standard_normal((5, 3, 4, 6)), rng.standard_normal((3, 4, 6))
    memory[2] = np.roll(x, (1, 2), axis=(1, 2)) + 0.1 * rng.standard_normal(x.shape)
    want, got = OracleMemory(memory).read(x), FourierOracleMemory(memory).read(x)
    np.testing.assert_array_equal(got["shifts"], want["shifts"])
    for key in ("S", "r", "f"):
        np.testing.assert_allclose(got[key], want[key], rtol=1e-12, atol=1e-12)
