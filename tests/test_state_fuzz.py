"""Seeded fuzzing of a real state file: whatever the damage, a clean fallback or one StateError line.

Each case damages a checkpoint written by StateStore (random bit flips, truncations, an unknown
compression method, members rewritten with the wrong dtype, shape or type, edited metadata and
format versions, with and without a resealed checksum) and checks two things: ``load_state``
gives the state back unchanged or raises a one-line StateError naming the file (never another
exception), and ``StateStore.resume`` either resumes from the file or sets it aside and resumes
from ``STATE.prev``, as for a checksum failure.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from state_damage import read_members, rewrite, set_compression
from test_persistence import FEATURE, SIZE, _bundle, _same, _state

from vismem.core.errors import StateError
from vismem.runtime.persistence import StateStore
from vismem.runtime.state import load_state

SEED = 1405
FLIPS, TRUNCATIONS, METHODS, REWRITES = 110, 30, 12, 90


def _wrong_values(rng: np.random.Generator, arrays: dict[str, np.ndarray]) -> list[tuple[str, object]]:
    """Member replacements of the wrong dtype, shape or type (and a few right ones, for reseal)."""
    memory, usage = arrays["memory"], arrays["usage"]
    extra = json.loads(str(arrays["extra"]))
    return [
        ("memory", memory.astype(np.float64)),
        ("memory", memory.astype(np.float16)),
        ("memory", memory.astype(">f4")),
        ("memory", memory[0]),
        ("memory", memory[:, :, :, :, None]),
        ("memory", memory[:1]),
        ("memory", memory.reshape(-1)),
        ("memory", np.array("memory")),
        ("memory", np.zeros((0, 3, 5, 6), np.float32)),
        ("memory", np.full_like(memory, np.nan)),
        ("memory", np.asfortranarray(memory)),
        ("usage", usage.astype(np.int32)),
        ("usage", usage[:-1]),
        ("usage", usage[:, None]),
        ("usage", np.array(0.5, np.float32)),
        ("usage", np.ones_like(usage) * 2),
        ("usage_complement", arrays["usage_complement"].astype(np.float64)),
        ("usage_complement", arrays["usage_complement"][::-1].copy()),
        ("usage_complement", np.zeros(usage.size + 1, np.float32)),
        ("usage_complement", np.array(["a", "b"])),
        ("usage_complement", None),
        ("checksum", np.array([1, 2, 3])),
        ("checksum", np.array(b"\x00" * 64)),
        ("checksum", np.array("0" * 64)),
        ("checksum", np.array(str(arrays["checksum"]).upper())),
        ("checksum", None),
        ("format_version", np.array([2, 2])),
        ("format_version", np.array(2.0)),
        ("format_version", np.array("2")),
        ("format_version", np.array(True)),
        ("format_version", np.array(3)),
        ("format_version", np.array(-1)),
        ("format_version", np.array(1)),  # a version-1 file keeps no complement: its checksum differs
        ("format_version", np.array(2**62)),
        ("format_version", np.array(2, np.uint8)),
        ("format_version", np.zeros((2, 2), np.int64)),
        ("format_version", None),
        ("extra", np.array("{not json")),
        ("extra", np.array("[1, 2]")),
        ("extra", np.array('"text"')),
        ("extra", np.array("[" * 50000)),
        ("extra", np.array('{"frames": NaN}')),
        ("extra", np.array('{"frames": 1e999}')),
        ("extra", np.array('{"frames": ' + "9" * 5000 + "}")),
        ("extra", np.array(json.dumps({**extra, "frames": "many"}))),
        ("extra", np.array(json.dumps({**extra, "frames": int(rng.integers(1, 10**6))}))),
        ("extra", np.array([json.dumps(extra)] * 2)),
        ("extra", np.array(7)),
        ("extra", np.array(json.dumps(extra).encode())),
        ("extra", None),
        ("unknown", np.zeros(3)),  # a member this vismem does not know: ignored
    ]


def _cases(original: bytes, seed: int) -> list[tuple[str, bytes, bool]]:
    """(what was done, the damaged bytes, whether the result may be a different valid state)."""
    rng = np.random.default_rng(seed)
    cases: list[tuple[str, bytes, bool]] = []
    for _ in range(FLIPS):
        damaged = bytearray(original)
        positions = rng.integers(0, len(damaged), size=int(rng.integers(1, 4)))
        for position in positions:
            damaged[position] ^= 1 << int(rng.integers(0, 8))
        cases.append((f"bit flips at {positions.tolist()}", bytes(damaged), False))
    for _ in range(TRUNCATIONS):
        length = int(rng.integers(0, len(original)))
        cases.append((f"truncated to {length} bytes", original[:length], False))
    for method in [*rng.integers(1, 2**16, size=METHODS - 4), 1, 12, 14, 99]:
        first_only = bool(rng.integers(0, 2))
        damaged = set_compression(original, int(method), first_only=first_only)
        cases.append((f"compression method {method} (first only: {first_only})", damaged, False))
    choices = _wrong_values(rng, read_members(original))
    for index in range(REWRITES):
        member, value = choices[index % len(choices)]
        reseal = bool(index // len(choices) % 2 == 0) and member != "checksum"
        damaged = rewrite(original, reseal=reseal, **{member: value})
        cases.append((f"{member} rewritten as {_describe(value)} (resealed: {reseal})", damaged, reseal))
    return cases


def _describe(value: object) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} {value.shape}"
    return "deleted" if value is None else type(value).__name__


def test_every_damaged_state_loads_unchanged_or_is_one_state_error_line(tmp_path: Path) -> None:
    bundle = _bundle(tmp_path / "bundle")
    run = tmp_path / "run"
    source = StateStore(run / "state.npz", bundle)
    previous, current = _state(1.0), _state(2.0)
    source.save(previous, {"frames": 10, "params": {"INT_THRESHOLD": 0.3}})
    source.save(current, {"frames": 20, "params": {"INT_THRESHOLD": 0.4}})
    original, previous_bytes = source.path.read_bytes(), source.prev_path.read_bytes()
    expected = load_state(source.path)
    cases = _cases(original, SEED)
    assert len(cases) >= 200
    started = time.perf_counter()
    outcomes = {"unchanged": 0, "edited": 0, "fell back": 0}
    for number, (what, damaged, may_differ) in enumerate(cases):
        case = tmp_path / f"case{number}"
        case.mkdir()
        path = case / "state.npz"
        path.write_bytes(damaged)
        (case / "state.npz.prev").write_bytes(previous_bytes)
        try:
            loaded = load_state(path)
        except StateError as error:
            loaded, message = None, str(error)
            assert message.startswith(f"{path}: ") and "\n" not in message, (what, message)
        except Exception as error:  # noqa: BLE001 - the defect under test
            pytest.fail(f"case {number} ({what}): {type(error).__name__}: {error}")
        if loaded is not None and not may_differ:
            assert _same(loaded, expected), f"case {number} ({what}) loaded another state"
        usable = loaded is not None and (loaded.size, *loaded.feature_shape) == (SIZE, *FEATURE)

        state, message = StateStore(path, bundle).resume()
        assert "\n" not in message, (what, message)
        if usable:
            assert _same(state, loaded) and f"resumed from {path}" in message, (what, message)
            outcomes["unchanged" if _same(loaded, expected) else "edited"] += 1
        else:
            assert state.extra["frames"] == 10 and _same(state, load_state(case / "state.npz.prev"))
            assert f"resumed from {case / 'state.npz.prev'}" in message, (what, message)
            (aside,) = [p for p in case.iterdir() if ".corrupt-" in p.name or ".mismatch-" in p.name]
            assert aside.read_bytes() == damaged and str(aside) in message and not path.exists()
            outcomes["fell back"] += 1
        shutil.rmtree(case)
    elapsed = time.perf_counter() - started
    print(f"{len(cases)} damaged states in {elapsed:.2f} s: {outcomes}")
    assert outcomes["fell back"] >= len(cases) // 2 and outcomes["edited"] >= 1


def test_the_cases_are_reproducible() -> None:
    """Seeded: the same seed damages the same bytes the same way."""
    original = rewrite(_sample_archive())
    first, second = _cases(original, SEED), _cases(original, SEED)
    assert [(what, data) for what, data, _ in first] == [(what, data) for what, data, _ in second]


def _sample_archive() -> bytes:
    import io

    buffer = io.BytesIO()
    state = _state(3.0)
    np.savez(
        buffer,
        memory=state.memory,
        usage=state.usage,
        usage_complement=state.usage_complement,
        checksum=np.array(state.checksum()),
        format_version=np.array(2),
        extra=np.array("{}"),
    )
    return buffer.getvalue()
