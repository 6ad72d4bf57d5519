"""Memory state files: checksummed, atomic, and exact through the Fourier-resident form."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vismem.core.errors import StateError
from vismem.runtime.state import (
    MemoryState,
    from_resident,
    load_state,
    save_state,
    to_resident,
)


def _state(seed: int = 0, shape: tuple[int, ...] = (7, 5, 8, 6)) -> MemoryState:
    rng = np.random.default_rng(seed)
    return MemoryState(
        rng.standard_normal(shape).astype(np.float32), rng.uniform(0, 1, shape[0]).astype(np.float32)
    )


def test_save_load_round_trip_is_bit_exact(tmp_path: Path) -> None:
    state = _state()
    save_state(tmp_path / "s.npz", state)
    loaded = load_state(tmp_path / "s.npz")
    np.testing.assert_array_equal(loaded.memory, state.memory)
    np.testing.assert_array_equal(loaded.usage, state.usage)
    assert [p.name for p in tmp_path.iterdir()] == ["s.npz"]  # no temporary file left behind


@pytest.mark.parametrize("shape", [(4, 16, 8, 8), (3, 5, 7, 3), (2, 3, 1, 1), (5, 2, 6, 9)])
def test_resident_round_trip_is_exact(shape: tuple[int, ...]) -> None:
    state = _state(1, shape)
    size, channels, height, width = shape
    resident = to_resident(state)
    assert resident.spectrum.shape == (height * (width // 2 + 1), size, 2 * channels)
    back = from_resident(resident, (channels, height, width))
    assert np.abs(back.memory - state.memory).max() <= 1e-5 * np.abs(state.memory).max()
    # The graphs carry 1 - u; the usage comes back as 1 - that, within one float32 step.
    np.testing.assert_array_equal(back.usage_complement, state.usage_complement)
    np.testing.assert_allclose(back.usage, state.usage, rtol=0, atol=2**-24)
    # The layout really is the 2-D DFT over (h, w), frequency-major, real parts then imaginary.
    spectrum = np.fft.rfft2(state.memory.astype(np.float64))  # (N, C, h, w//2+1)
    k = 1 % resident.spectrum.shape[0]
    row, col = divmod(k, width // 2 + 1)
    np.testing.assert_allclose(resident.spectrum[k, :, :channels], spectrum[:, :, row, col].real, atol=1e-4)
    np.testing.assert_allclose(resident.spectrum[k, :, channels:], spectrum[:, :, row, col].imag, atol=1e-4)
    np.testing.assert_allclose(
        resident.sqnorm, np.square(state.memory.astype(np.float64)).sum((1, 2, 3)), rtol=1e-6
    )


def test_a_file_the_disk_refuses_is_one_line_state_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(StateError) as info:
        save_state(blocker / "s.npz", _state())
    message = str(info.value)
    assert message.startswith(f"cannot write memory state {blocker / 's.npz'}: ") and "\n" not in message


def test_truncated_file_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "s.npz"
    save_state(path, _state())
    path.write_bytes(path.read_bytes()[:-200])
    with pytest.raises(StateError, match=r"s\.npz: unreadable memory state"):
        load_state(path)


def test_flipped_byte_is_caught_by_the_checksum(tmp_path: Path) -> None:
    path = tmp_path / "s.npz"
    state = _state()
    # Write an archive whose arrays are intact but whose memory differs from its checksum.
    good = state.checksum()
    state.memory[0, 0, 0, 0] += 1.0
    np.savez(
        path, memory=state.memory, usage=state.usage, checksum=np.array(good), format_version=np.array(1)
    )
    with pytest.raises(StateError, match="checksum mismatch"):
        load_state(path)


def test_other_files_and_missing_files_are_reported(tmp_path: Path) -> None:
    with pytest.raises(StateError, match="not found"):
        load_state(tmp_path / "absent.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(StateError, match="unreadable"):
        load_state(tmp_path / "text.npz")
    np.savez(tmp_path / "other.npz", weights=np.zeros(3))
    with pytest.raises(StateError, match="missing checksum, format_version, memory, usage"):
        load_state(tmp_path / "other.npz")


def test_non_finite_state_is_never_saved(tmp_path: Path) -> None:
    state = _state()
    save_state(tmp_path / "s.npz", state)
    state.memory[1, 2, 3, 4] = np.nan
    with pytest.raises(StateError, match="non-finite"):
        save_state(tmp_path / "s.npz", state)
    np.testing.assert_array_equal(np.isfinite(load_state(tmp_path / "s.npz").memory), True)  # old copy intact


def test_shapes_are_checked() -> None:
    with pytest.raises(StateError, match=r"usage \(N,\)"):
        MemoryState(np.zeros((3, 2, 4, 4), np.float32), np.zeros(4, np.float32))


def test_extra_metadata_round_trips_and_is_checksummed(tmp_path: Path) -> None:
    plain = _state()
    state = MemoryState(
        plain.memory, plain.usage, {"frames": 42, "tuned": {"threshold": np.float32(0.5)}, "seq": (1, 2)}
    )
    assert state.extra == {"frames": 42, "tuned": {"threshold": 0.5}, "seq": [1, 2]}  # plain JSON values
    assert state.checksum() != plain.checksum()
    save_state(tmp_path / "s.npz", state)
    loaded = load_state(tmp_path / "s.npz")
    assert loaded.extra == state.extra and loaded.checksum() == state.checksum()
    assert loaded.copy().extra == state.extra and loaded.copy().extra is not loaded.extra
    # Changing only the metadata inside an intact archive is caught like changed memory.
    with np.load(tmp_path / "s.npz") as archive:
        arrays = dict(archive)
    arrays["extra"] = np.array('{"frames":43,"seq":[1,2],"tuned":{"threshold":0.5}}')
    np.savez(tmp_path / "t.npz", **arrays)
    with pytest.raises(StateError, match="checksum mismatch"):
        load_state(tmp_path / "t.npz")
    arrays["extra"] = np.array("{not json")
    np.savez(tmp_path / "u.npz", **arrays)
    with pytest.raises(StateError, match=r"u\.npz: unreadable memory state metadata"):
        load_state(tmp_path / "u.npz")


def test_version_1_files_still_load_with_the_complement_taken_from_usage(tmp_path: Path) -> None:
    state = _state()
    assert state.extra == {}
    save_state(tmp_path / "s.npz", state)
    with np.load(tmp_path / "s.npz") as archive:
        assert sorted(archive.files) == ["checksum", "format_version", "memory", "usage", "usage_complement"]
        assert int(archive["format_version"]) == 2
    # A file written before metadata existed: the original version-1 layout and checksum.
    import hashlib

    digest = hashlib.sha256()
    digest.update(f"vismem-state-v1:{state.memory.shape}:{state.usage.shape}".encode())
    digest.update(state.memory.tobytes())
    digest.update(state.usage.tobytes())
    np.savez(
        tmp_path / "old.npz",
        memory=state.memory,
        usage=state.usage,
        checksum=np.array(digest.hexdigest()),
        format_version=np.array(1),
    )
    old = load_state(tmp_path / "old.npz")
    assert old.extra == {}
    np.testing.assert_array_equal(
        old.usage_complement, (1.0 - state.usage.astype(np.float64)).astype(np.float32)
    )


def test_the_complement_keeps_what_usage_rounds_away(tmp_path: Path) -> None:
    """u = 1 - 1e-9 is 1.0 in float32; its complement survives a save and load exactly."""
    state = _state()
    complement = np.full(state.size, 1e-9, np.float32)
    save_state(
        tmp_path / "s.npz",
        MemoryState(state.memory, np.ones(state.size, np.float32), usage_complement=complement),
    )
    loaded = load_state(tmp_path / "s.npz")
    np.testing.assert_array_equal(loaded.usage, np.ones(state.size, np.float32))
    np.testing.assert_array_equal(loaded.usage_complement, complement)
    # The complement is covered by the checksum like the rest.
    with np.load(tmp_path / "s.npz") as archive:
        arrays = {name: archive[name] for name in archive.files}
    arrays["usage_complement"] = np.full(state.size, 2e-9, np.float32)
    np.savez(tmp_path / "tampered.npz", **arrays)
    with pytest.raises(StateError, match="checksum"):
        load_state(tmp_path / "tampered.npz")


def test_bad_extra_metadata_is_refused() -> None:
    plain = _state()
    with pytest.raises(StateError, match="must be a dict"):
        MemoryState(plain.memory, plain.usage, ["frames", 1])  # type: ignore[arg-type]
    with pytest.raises(StateError, match="JSON-serialisable"):
        MemoryState(plain.memory, plain.usage, {"value": float("nan")})


def test_an_unknown_compression_method_is_a_state_error(tmp_path: Path) -> None:
    """zipfile raises NotImplementedError for a method it does not know: one flipped bit in a header."""
    from state_damage import set_compression

    path = tmp_path / "s.npz"
    save_state(path, _state())
    path.write_bytes(set_compression(path.read_bytes(), 99))
    with pytest.raises(StateError, match=r"s\.npz: unreadable memory state .*compression") as info:
        load_state(path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("member", "value", "message"),
    [
        ("format_version", np.array([2, 2]), "format_version must be an integer"),
        ("format_version", np.array("2"), "format_version must be an integer"),
        ("format_version", np.array(2.0), "format_version must be an integer"),
        ("format_version", np.array(True), "format_version must be an integer"),
        ("format_version", np.array(2**40), "format version 1099511627776"),
        ("checksum", np.array([1, 2, 3]), "checksum must be a string"),
        ("memory", np.zeros((7, 5, 8, 6), np.float64), "must be float32"),
        ("memory", np.zeros((7, 5, 8), np.float32), r"memory \(N, C, h, w\)"),
        ("memory", np.array("memory"), "must be float32"),
        ("usage", np.zeros((7, 1), np.float32), r"usage \(N,\)"),
        ("usage_complement", np.zeros(6, np.float32), "usage_complement"),
        ("extra", np.array(["{}", "{}"]), "extra"),
        ("extra", np.array("[" * 100000), "extra"),
    ],
)
def test_wrong_types_and_shapes_are_state_errors(tmp_path: Path, member: str, value, message: str) -> None:
    """A member of the wrong type, dtype or shape, even under a matching checksum, is one StateError line."""
    from state_damage import rewrite

    path = tmp_path / "s.npz"
    save_state(path, MemoryState(_state().memory, _state().usage, {"frames": 3}))
    path.write_bytes(rewrite(path.read_bytes(), reseal=member != "checksum", **{member: value}))
    with pytest.raises(StateError, match=message) as info:
        load_state(path)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_an_archive_that_is_not_a_zip_of_arrays_is_a_state_error(tmp_path: Path) -> None:
    np.save(tmp_path / "plain.npy", np.zeros(3, np.float32))  # np.load would hand back an array
    with pytest.raises(StateError, match="unreadable memory state"):
        load_state(tmp_path / "plain.npy")
    (tmp_path / "folder.npz").mkdir()
    with pytest.raises(StateError, match="unreadable memory state"):
        load_state(tmp_path / "folder.npz")
