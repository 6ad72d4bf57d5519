"""Tests of vismem.models.memory.VisualMemory against the independent NumPy oracle
(tests/memory_oracle.py, float64, brute-force shifts) and behaviour tests from the paper
(Wang et al., T-RO 2021, section IV; docs/design.md section 2)."""

from __future__ import annotations

import importlib.util
import itertools
import math
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from vismem.models.memory import MemoryConfig, ReadResult, VisualMemory, density_map  # noqa: E402


def _load_oracle():
    # pytest runs with --import-mode=importlib, so tests/ is not on sys.path: load by file.
    name = "vismem_tests_memory_oracle"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("memory_oracle.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


oracle_lib = _load_oracle()
OracleMemory = oracle_lib.OracleMemory


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # the tensors here are tiny; intra-op threads only add contention on small CI machines
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


ABLATIONS = list(itertools.product([True, False], repeat=3))  # (translation_invariant, tangent, usage)


def ablation_id(flags):
    ti, tan, use = flags
    return f"{'TI' if ti else 'COS'}-{'tan' if tan else 'notan'}-{'usage' if use else 'nousage'}"


def make_pair(shape, config, seed):
    gen = torch.Generator().manual_seed(seed)
    module = VisualMemory(shape, config, generator=gen)
    oracle = OracleMemory(
        module.memory.detach().double().numpy(),
        module.usage.detach().double().numpy(),
        reading_rate=config.reading_rate,
        writing_rate=config.writing_rate,
        translation_invariant_read=config.translation_invariant_read,
        tangent_write=config.tangent_write,
        use_usage=config.use_usage,
    )
    return module, oracle


def rel_err(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def as_np(t):
    return t.detach().double().numpy()


def t32(a):
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


# --------------------------------------------------------------------------- oracle self-checks


def test_oracle_shift_convention_by_index():
    """M^{(a,b)}[c, p, q] = M[c, (p + a) % h, (q + b) % w], checked element by element."""
    rng = np.random.default_rng(0)
    cube = rng.standard_normal((2, 5, 7))
    for a, b in [(0, 0), (1, 0), (0, 3), (4, 6), (2, 5)]:
        out = oracle_lib.shifted(cube, a, b)
        for c in range(2):
            for p in range(5):
                for q in range(7):
                    assert out[c, p, q] == cube[c, (p + a) % 5, (q + b) % 7]


def test_oracle_finds_known_shift():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((3, 5, 6))
    other = rng.standard_normal((3, 5, 6))
    # cube 0 is x displaced so that M^{(2,4)} == x; cube 1 is unrelated
    memory = np.stack([np.roll(x, shift=(2, 4), axis=(1, 2)), other])
    s, shifts = oracle_lib.max_shift_cosine(x, memory)
    assert s[0] == pytest.approx(1.0, abs=1e-12)
    assert tuple(shifts[0]) == (2, 4)
    assert s[1] < 0.6
    result = OracleMemory(memory).read(x)
    assert result["r"][0] > 0.999999
    np.testing.assert_allclose(result["f"], x, atol=1e-5)


def test_oracle_usage_update_by_hand():
    """eq:writing-update / eq:memory-usage on a 2-cube memory with hand-computed numbers."""
    x = np.array([[[1.0, 0.0]]])  # (1, 1, 2)
    memory = np.array([[[[1.0, 0.0]]], [[[0.0, 1.0]]]])  # D = [1, 0]
    oracle = OracleMemory(memory, usage=[0.9, 0.1], writing_rate=1.0, tangent_write=False)
    e = math.exp(1.0)
    w0 = np.array([e, 1.0]) / (e + 1.0)  # softmax(1 * D) = [0.731, 0.269]
    # w0[0] = 0.731 < u0 = 0.9 -> 0.731 * 0.1; w0[1] = 0.269 >= 0.1 -> kept
    corrected = np.array([w0[0] * 0.1, w0[1]])
    expected_w = corrected / corrected.sum()
    w = oracle.write(x)
    np.testing.assert_allclose(w, expected_w, rtol=1e-12)
    np.testing.assert_allclose(oracle.usage, expected_w + (1 - expected_w) * np.array([0.9, 0.1]), rtol=1e-12)
    np.testing.assert_allclose(oracle.memory[1, 0, 0], [expected_w[1], 1 - expected_w[1]], rtol=1e-12)


# --------------------------------------------------------------------------- module vs oracle

SHAPES = [(8, 4, 4), (5, 7, 3), (16, 5, 9), (3, 1, 1)]


def _input_stream(shape, rng):
    """Six inputs mixing the regimes: random, shifted near-copy, exact repeat, non-negative."""
    _, h, w = shape
    a = rng.standard_normal(shape)
    b = rng.standard_normal(shape)
    c = np.maximum(rng.standard_normal(shape), 0.0) + 0.01
    return [
        a,
        np.roll(a, shift=(1 % h, 2 % w), axis=(1, 2)) + 0.05 * rng.standard_normal(shape),
        b,
        b.copy(),
        c,
        np.roll(c, shift=(h // 2, w - 1), axis=(1, 2)),
    ]


# Two tiers. float64: the module run in double precision (``module.double()``) over the whole
# stream, state accumulating, must agree with the oracle to ~1e-9 - this pins the algorithm.
# float32 (the deployed precision): the oracle is re-synchronised to the module's state before
# every step and single-step outputs are compared; the tolerances are looser for r and w because
# softmax(gamma * tan(pi/2 * S)) amplifies float32 rounding of S near 1 (d/dS ~ gamma * pi/2 /
# cos^2(pi/2 * S), ~200 at S = 0.87), so r and w carry ~1e-5 errors where two cubes compete.
TOLERANCES = {
    "float64": dict(S=1e-10, r=1e-9, f=1e-9, score=1e-9, w=1e-9, usage=1e-9, memory=1e-9),
    "float32": dict(S=1e-5, r=1e-4, f=1e-4, score=1e-5, w=1e-4, usage=1e-4, memory=1e-5),
}


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("flags", ABLATIONS, ids=[ablation_id(f) for f in ABLATIONS])
@pytest.mark.parametrize("size", [1, 3, 20])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_matches_oracle(shape, size, flags, precision):
    ti, tangent, usage = flags
    tol = TOLERANCES[precision]
    config = MemoryConfig(size=size, translation_invariant_read=ti, tangent_write=tangent, use_usage=usage)
    seed = 1000 * SHAPES.index(shape) + 10 * size + ABLATIONS.index(flags)
    module, oracle = make_pair(shape, config, seed=seed)
    dtype = torch.float64 if precision == "float64" else torch.float32
    module.to(dtype)
    rng = np.random.default_rng(seed)
    for step, x in enumerate(_input_stream(shape, rng)):
        if precision == "float32":
            x = x.astype(np.float32)
            oracle.memory = as_np(module.memory)
            oracle.usage = 1.0 - as_np(module.usage_complement)  # the module's state is 1 - u
        x64 = x.astype(np.float64)  # the oracle sees exactly what the module sees
        xt = torch.from_numpy(np.ascontiguousarray(x)).to(dtype)
        got = module.read(xt)
        want = oracle.read(x64)
        assert isinstance(got, ReadResult)
        assert got.similarity.shape == (size,) and got.shifts.shape == (size, 2)
        assert got.weights.shape == (size,) and got.readout.shape == shape
        assert got.readout.dtype == dtype
        np.testing.assert_allclose(
            as_np(got.similarity), want["S"], rtol=0, atol=tol["S"], err_msg=f"S, step {step}"
        )
        np.testing.assert_array_equal(got.shifts.numpy(), want["shifts"], err_msg=f"shifts, step {step}")
        np.testing.assert_allclose(
            as_np(got.weights), want["r"], rtol=0, atol=tol["r"], err_msg=f"r, step {step}"
        )
        assert rel_err(as_np(got.readout), want["f"]) <= tol["f"], f"f, step {step}"

        score = float(module.score(xt, got.readout))
        assert score == pytest.approx(oracle.score(x64, want["f"]), abs=tol["score"])
        dmap = as_np(density_map(xt, got.readout))
        np.testing.assert_allclose(dmap, oracle_lib.density(x64, want["f"]), rtol=0, atol=10 * tol["score"])

        w_got = as_np(module.write(xt))
        w_want = oracle.write(x64)
        np.testing.assert_allclose(w_got, w_want, rtol=0, atol=tol["w"], err_msg=f"w, step {step}")
        np.testing.assert_allclose(
            as_np(module.usage), oracle.usage, rtol=0, atol=tol["usage"], err_msg=f"usage, step {step}"
        )
        assert rel_err(as_np(module.memory), oracle.memory) <= tol["memory"], f"memory, step {step}"


@pytest.mark.parametrize("size", [3, 8])
def test_usage_correction_matches_oracle_with_random_usage(size):
    """eq:writing-update on arbitrary usage vectors, including the all-used fallback."""
    shape = (6, 4, 5)
    module, _ = make_pair(shape, MemoryConfig(size=size), seed=11)
    rng = np.random.default_rng(11)
    x = rng.standard_normal(shape).astype(np.float32)
    # make some cubes similar to x so that w is not flat
    module.memory[0] = t32(0.5 * x + 0.5 * module.memory[0].numpy())
    for trial in range(6):
        usage = rng.uniform(0, 1, size) if trial < 5 else np.ones(size)
        module.assign(module.memory.clone(), t32(usage))
        oracle = OracleMemory(as_np(module.memory), usage)
        w_got = as_np(module.writing_vectors(t32(x))[0])
        w_want = oracle.writing_weights(x.astype(np.float64))
        np.testing.assert_allclose(w_got, w_want, atol=1e-6)
        assert w_got.sum() == pytest.approx(1.0, abs=1e-5)
    # all cubes fully used: every w_i < u_i = 1, the corrected vector is 0 -> keep plain softmax
    plain = OracleMemory(as_np(module.memory)).writing_weights(x.astype(np.float64))  # u = 0
    np.testing.assert_allclose(w_got, plain, atol=1e-6)


def _correlated_sequence(shape, frames, seed, nonneg):
    """A slowly drifting base feature plus noise, circular shifts at frames 12 and 24 and a
    scene change at frame 35 (a new base)."""
    rng = np.random.default_rng(seed)
    _, h, w = shape
    base = rng.standard_normal(shape)
    shift = (0, 0)
    out = []
    for t in range(frames):
        base = base + 0.05 * rng.standard_normal(shape)
        if t in (12, 24):
            shift = ((shift[0] + int(rng.integers(1, h))) % h, (shift[1] + int(rng.integers(1, w))) % w)
        if t == 35:
            base = rng.standard_normal(shape)
        x = np.roll(base, shift, axis=(1, 2)) + 0.1 * rng.standard_normal(shape)
        if nonneg:
            x = np.maximum(x, 0.0)  # like post-ReLU encoder features
        out.append(x.astype(np.float32))
    return out


ONLINE_CONFIGS = {
    "default": MemoryConfig(size=10),
    "small": MemoryConfig(size=3),
    "notan": MemoryConfig(size=10, tangent_write=False),
    "nousage": MemoryConfig(size=10, use_usage=False),
    "cosread": MemoryConfig(size=10, translation_invariant_read=False),
}


@pytest.mark.parametrize("nonneg", [False, True], ids=["signed", "relu"])
@pytest.mark.parametrize("name", list(ONLINE_CONFIGS))
def test_online_sequence_matches_oracle(name, nonneg):
    config = ONLINE_CONFIGS[name]
    shape = (16, 6, 8)
    module, oracle = make_pair(shape, config, seed=5)
    frames = _correlated_sequence(shape, 50, seed=6, nonneg=nonneg)
    scores = []
    for t, x in enumerate(frames):
        result = module.observe(t32(x))
        score = result.score
        want_score, want = oracle.observe(x.astype(np.float64))
        scores.append(want_score)
        assert abs(float(score) - want_score) <= 1e-5, f"frame {t}: {float(score)} vs {want_score}"
        np.testing.assert_array_equal(result.shifts.numpy(), want["shifts"], err_msg=f"frame {t}")
        assert rel_err(as_np(module.memory), oracle.memory) <= 1e-4, f"memory, frame {t}"
        assert rel_err(as_np(module.usage), oracle.usage) <= 1e-4, f"usage, frame {t}"
    # the sequence is meaningful: the scene change stands out against the frames before it
    assert scores[35] > 3 * max(scores[30:35])
    assert scores[0] > 0.4


# --------------------------------------------------------------------------- behaviour


def _written(shape, config, seed, writes):
    gen = torch.Generator().manual_seed(seed)
    module = VisualMemory(shape, config, generator=gen)
    x = torch.randn(shape, generator=gen)
    for _ in range(writes):
        module.write(x)
    return module, x


def test_shifted_copy_is_recalled():
    shape = (8, 6, 7)
    module, x = _written(shape, MemoryConfig(size=5), seed=21, writes=40)
    shift = (2, 3)
    xs = torch.roll(x, shifts=shift, dims=(1, 2))
    result = module.read(xs)
    best = int(result.similarity.argmax())
    assert float(result.similarity[best]) >= 0.999
    # f[p] = M[p + a]: aligning M (~x) with roll(x, +s) needs a = -s mod (h, w)
    assert tuple(result.shifts[best].tolist()) == ((-shift[0]) % 6, (-shift[1]) % 7)
    # readout is the reading-weighted sum of the correctly shifted cubes (eq. reading)
    expected = sum(
        result.weights[i] * torch.roll(module.memory[i], shifts=(-int(a), -int(b)), dims=(1, 2))
        for i, (a, b) in enumerate(result.shifts.tolist())
    )
    torch.testing.assert_close(result.readout, expected, atol=1e-5, rtol=1e-5)
    a, b = result.shifts[best].tolist()
    best_cube = torch.roll(module.memory[best], shifts=(-a, -b), dims=(1, 2))
    assert rel_err(result.readout.numpy(), best_cube.numpy()) < 0.05
    # after 40 writes the memory holds x: the readout is the shifted copy itself
    assert rel_err(result.readout.numpy(), xs.numpy()) < 0.05
    assert float(module.score(xs, result.readout)) < 1e-3


def test_cosine_read_ablation_does_not_recall_shifted_copy():
    shape = (8, 6, 7)
    module, x = _written(shape, MemoryConfig(size=5), seed=21, writes=40)
    plain = VisualMemory(shape, MemoryConfig(size=5, translation_invariant_read=False))
    plain.load_state_dict(module.state_dict())
    xs = torch.roll(x, shifts=(2, 3), dims=(1, 2))
    # the unshifted copy is recalled by the plain read too, so the ablation itself works ...
    same = plain.read(x)
    assert float(same.similarity.max()) >= 0.999
    assert float(plain.score(x, same.readout)) < 1e-3
    # ... but the shifted copy is not
    cos_result = plain.read(xs)
    ti_result = module.read(xs)
    assert float(cos_result.similarity.max()) < 0.5
    assert torch.all(cos_result.shifts == 0)
    cos_score = float(plain.score(xs, cos_result.readout))
    ti_score = float(module.score(xs, ti_result.readout))
    assert cos_score > 0.3
    assert cos_score > ti_score + 0.3


@pytest.mark.parametrize(
    "config, live_above, final_below",
    [
        (MemoryConfig(size=10), 0.0, 1e-6),
        (MemoryConfig(size=10, writing_rate=1.0), 0.0, 1e-6),
        (MemoryConfig(size=10, tangent_write=False), 1e-3, 1e-4),
    ],
    ids=["tan-gw5", "tan-gw1", "notan-gw5"],
)
def test_repeated_frame_loses_interest(config, live_above, final_below):
    """Read-score-write of the same frame, again and again (paper VII-B, losing interest)."""
    shape = (16, 5, 6)
    gen = torch.Generator().manual_seed(31)
    module = VisualMemory(shape, config, generator=gen)
    x = torch.relu(torch.randn(shape, generator=gen))
    scores = [float(module.observe(x).score) for _ in range(40)]
    assert scores[0] > 0.5
    # strictly decreasing while the frame is still interesting (the tangent write learns the
    # frame exactly within a few steps; without it the score decays geometrically and
    # float32 noise appears around 1e-4)
    live = [s for s in scores if s > live_above]
    assert len(live) >= 2
    for earlier, later in zip(live, live[1:]):
        assert later < earlier, scores
    assert scores[1] < 0.2 * scores[0]
    assert max(scores[-5:]) < final_below
    assert all(s < scores[0] for s in scores[1:])


def test_new_frame_scores_higher_than_repeated():
    shape = (16, 5, 6)
    gen = torch.Generator().manual_seed(41)
    module = VisualMemory(shape, MemoryConfig(size=10), generator=gen)
    x = torch.relu(torch.randn(shape, generator=gen))
    y = torch.relu(torch.randn(shape, generator=gen))
    for _ in range(10):
        module.observe(x)
    repeated = float(module.score(x, module.read(x).readout))
    new = float(module.score(y, module.read(y).readout))
    assert repeated < 0.05
    assert new > repeated + 0.2


def _finite(module):
    return bool(torch.isfinite(module.memory).all()) and bool(torch.isfinite(module.usage).all())


@pytest.mark.parametrize("flags", ABLATIONS, ids=[ablation_id(f) for f in ABLATIONS])
def test_black_and_constant_frames_stay_finite(flags):
    ti, tangent, usage = flags
    config = MemoryConfig(size=4, translation_invariant_read=ti, tangent_write=tangent, use_usage=usage)
    shape = (6, 4, 5)
    module, oracle = make_pair(shape, config, seed=51)
    black = np.zeros(shape, dtype=np.float32)
    constant = np.full(shape, 3.0, dtype=np.float32)

    result = module.observe(t32(black))
    score = result.score
    want_score, _ = oracle.observe(black.astype(np.float64))
    # cos(0, f) = 0 with guarded norms, so a black frame scores exactly 1
    assert float(score) == pytest.approx(1.0, abs=1e-6) and want_score == pytest.approx(1.0, abs=1e-12)
    assert torch.isfinite(result.readout).all() and torch.isfinite(result.similarity).all()
    assert _finite(module)

    # a constant frame: every shift ties, so the argmax is decided by rounding noise and the
    # shifts are not compared; S, r and the write do not depend on the tie-break. The readout
    # (and hence the score) does, so it is checked against eq. reading with the module's shifts.
    memory_before = oracle.memory.copy()
    result = module.observe(t32(constant))
    score = result.score
    want_score, want = oracle.observe(constant.astype(np.float64))
    np.testing.assert_allclose(as_np(result.similarity), want["S"], atol=1e-5)
    np.testing.assert_allclose(as_np(result.weights), want["r"], atol=1e-5)
    c64 = constant.astype(np.float64)
    for i, (a, b) in enumerate(result.shifts.tolist()):
        # the module's shift is a maximiser: its cosine equals S_i
        assert oracle_lib.cosine(c64, oracle_lib.shifted(memory_before[i], a, b)) == pytest.approx(
            want["S"][i], abs=1e-5
        )
    f_same_shifts = sum(
        want["r"][i] * oracle_lib.shifted(memory_before[i], a, b)
        for i, (a, b) in enumerate(result.shifts.tolist())
    )
    assert rel_err(as_np(result.readout), f_same_shifts) <= 1e-4
    assert math.isfinite(float(score))
    assert float(score) == pytest.approx(oracle_lib.spatial_score(c64, f_same_shifts), abs=1e-5)
    assert 0.0 <= float(score) <= 2.0 and 0.0 <= want_score <= 2.0
    assert _finite(module)
    assert rel_err(as_np(module.memory), oracle.memory) <= 1e-5
    np.testing.assert_allclose(as_np(module.usage), oracle.usage, atol=1e-5)

    # many black frames drive the memory towards 0 (norms below the epsilon)
    for _ in range(400):
        module.write(t32(black))
    assert _finite(module)
    assert float(module.memory.abs().max()) < 1e-8
    for frame in (black, constant):
        result = module.observe(t32(frame))
        score = result.score
        assert math.isfinite(float(score)) and 0.0 <= float(score) <= 2.0
        assert torch.isfinite(result.readout).all() and torch.isfinite(result.weights).all()
        assert float(result.weights.sum()) == pytest.approx(1.0, abs=1e-5)
        assert _finite(module)
    assert float(module.usage.min()) >= 0.0 and float(module.usage.max()) <= 1.0 + 1e-6


@pytest.mark.parametrize("use_usage", [True, False])
def test_usage_bounded_and_write_weights_normalised(use_usage):
    shape = (8, 4, 5)
    gen = torch.Generator().manual_seed(61)
    module = VisualMemory(shape, MemoryConfig(size=8, use_usage=use_usage), generator=gen)
    rng = np.random.default_rng(61)
    previous = rng.standard_normal(shape)
    max_usage = 0.0
    for t in range(400):
        kind = t % 5
        if kind == 0:
            x = rng.standard_normal(shape)
        elif kind == 1:
            x = previous  # exact repeat
        elif kind == 2:
            x = np.roll(previous, shift=(int(rng.integers(4)), int(rng.integers(5))), axis=(1, 2))
        elif kind == 3:
            x = np.maximum(previous + 0.1 * rng.standard_normal(shape), 0.0)
        else:
            x = np.zeros(shape) if t % 50 == 4 else rng.standard_normal(shape) * 10.0
        previous = x
        w = module.write(t32(x))
        assert w.shape == (8,)
        assert float(w.sum()) == pytest.approx(1.0, abs=1e-5), t
        assert float(w.min()) >= 0.0 and float(w.max()) <= 1.0 + 1e-6
        assert float(module.usage.min()) >= 0.0, t
        assert float(module.usage.max()) <= 1.0 + 1e-6, t
        max_usage = max(max_usage, float(module.usage.max()))
    assert max_usage > 0.5  # usage actually accumulates


def test_wrong_feature_shape_raises():
    module = VisualMemory((8, 5, 4), MemoryConfig(size=3), generator=torch.Generator().manual_seed(0))
    for bad in [(8, 4, 5), (1, 8, 5, 4), (8, 5), (7, 5, 4)]:
        x = torch.zeros(bad)
        for call in (module.read, module.write, module.writing_vectors, module.observe):
            with pytest.raises(ValueError):
                call(x)
    before = module.memory.clone()
    with pytest.raises(ValueError):
        module.write(torch.ones(8, 4, 5))
    assert torch.equal(module.memory, before) and torch.all(module.usage == 0)


@pytest.mark.parametrize(
    "kwargs",
    [{"size": 0}, {"size": -2}, {"reading_rate": 0.0}, {"writing_rate": -1.0}],
    ids=["size0", "size-2", "gamma_r0", "gamma_w-1"],
)
def test_invalid_config_raises(kwargs):
    with pytest.raises(ValueError):
        MemoryConfig(**kwargs)


def test_defaults_follow_paper():
    config = MemoryConfig()
    assert (config.size, config.reading_rate, config.writing_rate) == (100, 5.0, 5.0)
    module = VisualMemory((4, 3, 3), MemoryConfig(size=7), generator=torch.Generator().manual_seed(0))
    assert module.memory.shape == (7, 4, 3, 3) and torch.all(module.usage == 0)
    bound = math.sqrt(6.0 / 36)
    assert float(module.memory.abs().max()) <= bound and float(module.memory.std()) > 0.3 * bound


# ------------------------------------------------------------------ local score modes


def test_top_k_mean_and_the_local_modes_on_a_hand_made_case() -> None:
    from vismem.models.memory import frame_score, interest_score, top_k_mean

    assert float(top_k_mean(torch.tensor([[0.1, 0.9], [0.5, 0.3]]), 2)) == pytest.approx(0.7)
    assert float(top_k_mean(torch.tensor([1.0, 2.0]), 5)) == pytest.approx(1.5)
    rng = np.random.default_rng(20)
    x = torch.from_numpy(rng.standard_normal((6, 3, 4)))
    recall = x.clone()
    recall[:, 1, 2] = -x[:, 1, 2]  # one cell recalled exactly wrong: density 2 there, 0 elsewhere
    for mode, expected in (("top_k_density", 1.0), ("global", None)):
        score, score_map = frame_score(x, recall, MemoryConfig(score=mode, score_cells=2))
        assert float(score_map[1, 2]) == pytest.approx(2.0) and float(score_map.abs().sum()) == pytest.approx(
            2.0
        )
        if expected is not None:
            assert float(score) == pytest.approx(expected)  # mean of the two most novel cells: (2 + 0) / 2
        else:
            assert float(score) == pytest.approx(float(interest_score(x, recall)))


def test_local_scores_leave_the_border_cells_out_and_keep_them_in_the_map() -> None:
    """score_border B: the top-k mean over the map's inner (h - 2B) x (w - 2B) cells, as numpy takes it;
    a novel edge cell stays in the map but not in the score; a border that leaves no cell is refused."""
    from vismem.models.memory import frame_score

    rng = np.random.default_rng(21)
    x = torch.from_numpy(rng.standard_normal((6, 5, 6)))
    recall = x + 0.3 * torch.from_numpy(rng.standard_normal((6, 5, 6)))
    recall[:, 0, 3] = -x[:, 0, 3]  # the most novel cell sits on the top edge
    for border in (0, 1, 2):
        config = MemoryConfig(score="top_k_density", score_cells=3, score_border=border)
        score, score_map = frame_score(x, recall, config)
        inner = score_map.numpy()[border : 5 - border, border : 6 - border]
        assert float(score) == pytest.approx(np.sort(inner.ravel())[-3:].mean())
        assert float(score_map[0, 3]) == pytest.approx(2.0)  # the map keeps every cell
    assert float(frame_score(x, recall, MemoryConfig(score="top_k_density", score_cells=1))[0]) == (
        pytest.approx(2.0)
    )
    inner = MemoryConfig(score="top_k_density", score_cells=1, score_border=1)
    assert float(frame_score(x, recall, inner)[0]) < 2.0  # the novel edge cell is not scored
    # nearest_cell: the same border on its novelty map (every cell of x is a memory cell but one)
    cells = x.reshape(6, -1).T[None].float()  # (1, h w, C): the memory holds x's own cells
    cells[0, 3] = -cells[0, 3]  # so cell (0, 3) of x is the only novel one
    nearest = MemoryConfig(score="nearest_cell", score_cells=1, cell_channels=6, score_border=1)
    projection = torch.eye(6)
    score, novelty = frame_score(x.float(), recall.float(), nearest, cells, projection)
    assert float(score) == pytest.approx(0.0, abs=1e-5)  # every inner cell is in the memory
    every = MemoryConfig(score="nearest_cell", score_cells=1, cell_channels=6)
    edge = float(novelty[0, 3])
    assert edge > 0.1 and float(novelty.max()) == edge  # the one novel cell, on the edge
    assert float(frame_score(x.float(), recall.float(), every, cells, projection)[0]) == pytest.approx(edge)
    with pytest.raises(ValueError, match="a score border is for the local score modes, not global"):
        MemoryConfig(score="global", score_border=1)
    with pytest.raises(ValueError, match="score border 3 leaves no cell of the 5x6 feature map"):
        frame_score(x, recall, MemoryConfig(score="top_k_density", score_border=3))
    with pytest.raises(ValueError, match="score border must be >= 0"):
        MemoryConfig(score_border=-1)


def test_nearest_cell_finds_known_cells_wherever_they_sit() -> None:
    """A frame made of memory cells from other cubes and positions is known; a new cell is not."""
    from vismem.models.memory import (
        cell_projection,
        nearest_cell_novelty,
        project_cells,
    )

    rng = np.random.default_rng(21)
    memory = torch.from_numpy(rng.standard_normal((3, 16, 4, 4)).astype(np.float32))
    identity = cell_projection(16, 64)
    assert torch.equal(identity, torch.eye(16))  # c >= C: no projection
    cells = project_cells(memory, identity)
    known = torch.roll(torch.flip(memory[2], dims=(1,)), 2, dims=2)
    assert float(nearest_cell_novelty(project_cells(known[None], identity)[0], cells).abs().max()) < 1e-5
    novel = known.clone()
    novel[:, 0, 0] = torch.from_numpy(rng.standard_normal(16).astype(np.float32))
    novelty = nearest_cell_novelty(project_cells(novel[None], identity)[0], cells).reshape(4, 4)
    brute = max(
        float(torch.nn.functional.cosine_similarity(novel[:, 0, 0], memory[i, :, a, b], dim=0))
        for i in range(3)
        for a in range(4)
        for b in range(4)
    )
    assert float(novelty[0, 0]) == pytest.approx(1.0 - brute, abs=1e-5)
    assert float(novelty.flatten()[1:].abs().max()) < 1e-5
    module = VisualMemory((16, 4, 4), MemoryConfig(size=3, score="nearest_cell", score_cells=1))
    module.memory.copy_(memory)
    assert float(module.score(novel, module.read(novel).readout)) == pytest.approx(1.0 - brute, abs=1e-5)


def test_cell_projection_is_orthonormal_and_fixed() -> None:
    from vismem.models.memory import cell_projection

    projection = cell_projection(320, 64)
    assert projection.shape == (320, 64) and projection.dtype == torch.float32
    torch.testing.assert_close(projection.T @ projection, torch.eye(64), atol=1e-5, rtol=0)
    assert torch.equal(projection, cell_projection(320, 64))  # the bundle and the reference agree
    config = MemoryConfig(score="nearest_cell", cell_channels=64)
    assert (config.cells_channels(320), config.cells_channels(16)) == (64, 16)  # at most the feature's C
    assert torch.equal(cell_projection(16, config.cells_channels(16)), torch.eye(16))
    assert config.variant_name(320).endswith("(64 ch)") and "ch)" not in config.variant_name(16)
    with pytest.raises(ValueError, match="score mode"):
        MemoryConfig(score="loudest")
