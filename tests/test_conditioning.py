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

#: Lowering -> (least fraction of frames within 1e-3 of the oracle, largest |d score|).
#: op (float64 similarities, the CPU default): measured 100 % and 6.1e-4 on bikes.mp4.
#: matmul (float32 end to end): a float32 cosine near 1 is off by up to 8e-7 (a sum of C h w
#: products; 1 - s is 1e-2 - 1e-3 where cubes compete), which the tangent turns into up to 7e-5 in
#: the weights, and the float32 resident state alone (the float64 steps rounded to float32 after
#: every write) already gives 99.6 % and 4.3e-3 on bikes.mp4. Measured 98.0 % and 2.9e-2 there
#: (tree.avi 98.5 %, 1.3e-3; vtest.avi 100 %, 4.9e-6): the same events, but not the op bounds,
#: which is why auto keeps the DFT-op graphs on the CPU although the matmul step is faster there.
BOUNDS = {"op": (0.99, 1e-2), "matmul": (0.97, 5e-2)}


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
