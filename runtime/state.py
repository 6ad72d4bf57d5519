"""The memory state on disk and in the Fourier-resident form the graphs work on.

On disk (``memory.npz`` in a bundle, and every state file the runtime saves) the state is
canonical and spatial: ``memory`` (N, C, h, w) float32 and ``usage`` (N,) float32, plus a
sha256 ``checksum`` over both, so a truncated or corrupted file is caught before it is used.
An optional ``extra`` entry holds JSON metadata (frames processed, tuned parameters, time...);
it is covered by the checksum too. A state without metadata is written exactly as before (no
``extra`` entry, the same checksum), so files with and without it stay format version 1 and
files from before ``extra`` existed still load.

In the graphs the memory lives in the Fourier domain (``rfft2`` over h, w), split into real and
imaginary float32 tensors: the write is linear, so it stays exact there, and a read then costs
one forward DFT of the frame's feature instead of a DFT of the whole memory.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vismem.runtime.errors import StateError

STATE_FORMAT_VERSION = 1


def _json_default(value: Any) -> Any:
    """Let numpy scalars and arrays (e.g. tuned parameters) into the metadata as plain JSON."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def extra_json(extra: dict[str, Any]) -> str:
    """The canonical JSON text of a state's metadata (sorted keys, no spaces, ASCII, no NaN)."""
    try:
        return json.dumps(extra, sort_keys=True, separators=(",", ":"), allow_nan=False, default=_json_default)
    except (TypeError, ValueError) as error:
        raise StateError(f"memory state metadata (extra) must be JSON-serialisable: {error}") from None


def _normalise_extra(extra: Any) -> dict[str, Any]:
    """A plain-JSON deep copy of the metadata, so what is checksummed is what a reload gives back."""
    if extra is None:
        return {}
    if not isinstance(extra, dict):
        raise StateError(f"memory state metadata (extra) must be a dict, got {type(extra).__name__}")
    return json.loads(extra_json(extra)) if extra else {}


@dataclass
class MemoryState:
    """Canonical memory state: memory (N, C, h, w) and usage (N,), both float32.

    ``extra`` is optional JSON metadata saved and checksummed with the state (empty by default);
    it is normalised to plain JSON values (tuples become lists, numpy scalars Python numbers).
    """

    memory: np.ndarray
    usage: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.memory = np.ascontiguousarray(self.memory, dtype=np.float32)
        self.usage = np.ascontiguousarray(self.usage, dtype=np.float32)
        if self.memory.ndim != 4 or self.usage.shape != (self.memory.shape[0],):
            raise StateError(
                f"memory state must be memory (N, C, h, w) and usage (N,), got {self.memory.shape} and {self.usage.shape}"
            )
        self.extra = _normalise_extra(self.extra)

    @property
    def size(self) -> int:
        return int(self.memory.shape[0])

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        return tuple(int(v) for v in self.memory.shape[1:])  # type: ignore[return-value]

    def checksum(self) -> str:
        """sha256 over the shapes and bytes of memory and usage, then the metadata's JSON if any.

        Without metadata this is the original version-1 checksum, so older files still verify.
        """
        digest = hashlib.sha256()
        digest.update(f"vismem-state-v{STATE_FORMAT_VERSION}:{self.memory.shape}:{self.usage.shape}".encode())
        digest.update(self.memory.tobytes())
        digest.update(self.usage.tobytes())
        if self.extra:
            digest.update(b"extra:" + extra_json(self.extra).encode("ascii"))
        return digest.hexdigest()

    def is_finite(self) -> bool:
        return bool(np.isfinite(self.memory).all() and np.isfinite(self.usage).all())

    def copy(self) -> "MemoryState":
        return MemoryState(self.memory.copy(), self.usage.copy(), self.extra)  # extra is deep-copied on init


def state_bytes(state: MemoryState) -> bytes:
    """The .npz encoding of a state (memory, usage, checksum, format version, and extra if any)."""
    arrays: dict[str, np.ndarray] = {
        "memory": state.memory,
        "usage": state.usage,
        "checksum": np.array(state.checksum()),
        "format_version": np.array(STATE_FORMAT_VERSION),
    }
    if state.extra:
        arrays["extra"] = np.array(extra_json(state.extra))  # a 0-d unicode array: no pickle needed
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def save_state(path: str | os.PathLike, state: MemoryState) -> None:
    """Write a state file atomically: temporary file, fsync, rename (a crash leaves the old file or the new one)."""
    path = Path(path)
    if not state.is_finite():
        raise StateError(f"refusing to save a memory state with non-finite values to {path}")
    temporary = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(temporary, "wb") as handle:
            handle.write(state_bytes(state))
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()
    _fsync_directory(path.parent)


def _fsync_directory(directory: Path) -> None:
    try:
        descriptor = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def load_state(path: str | os.PathLike) -> MemoryState:
    """Read and verify a state file; any damage raises StateError naming the file."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            missing = {"memory", "usage", "checksum", "format_version"} - set(archive.files)
            if missing:
                raise StateError(f"{path}: not a vismem memory state (missing {', '.join(sorted(missing))})")
            version = int(archive["format_version"])
            if version != STATE_FORMAT_VERSION:
                raise StateError(f"{path}: state format version {version}, this vismem reads {STATE_FORMAT_VERSION}")
            memory, usage, stored = archive["memory"], archive["usage"], str(archive["checksum"])
            extra = _read_extra(archive["extra"], path) if "extra" in archive.files else {}
    except StateError:
        raise
    except FileNotFoundError:
        raise StateError(f"{path}: memory state file not found") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as error:
        raise StateError(f"{path}: unreadable memory state (truncated or corrupted: {error})") from None
    if memory.dtype != np.float32 or usage.dtype != np.float32:
        raise StateError(f"{path}: memory and usage must be float32, got {memory.dtype} and {usage.dtype}")
    state = MemoryState(memory, usage, extra)
    if state.checksum() != stored:
        raise StateError(f"{path}: checksum mismatch (the memory state is corrupted)")
    if not state.is_finite():
        raise StateError(f"{path}: memory state holds non-finite values")
    return state


def _read_extra(raw: np.ndarray, path: Path) -> dict[str, Any]:
    """The metadata entry of a state file: a 0-d unicode array holding a JSON object."""
    if raw.ndim != 0 or raw.dtype.kind != "U":
        raise StateError(f"{path}: memory state metadata (extra) must be a JSON string, got {raw.dtype} {raw.shape}")
    try:
        extra = json.loads(str(raw[()]))
    except ValueError as error:
        raise StateError(f"{path}: unreadable memory state metadata (extra: {error})") from None
    if not isinstance(extra, dict):
        raise StateError(f"{path}: memory state metadata (extra) must be a JSON object, got {type(extra).__name__}")
    return extra


@dataclass
class ResidentMemory:
    """The memory as the graphs hold it between frames.

    ``spectrum`` (K, N, 2C) float32 with K = h * (w // 2 + 1): ``spectrum[k, i, c]`` and
    ``spectrum[k, i, C + c]`` are the real and imaginary parts of rfft2(M_i,c) at frequency k
    (row-major over h, w // 2 + 1). With frequency first, both memory contractions of a read
    are batched matrix products. ``sqnorm`` (N,) holds ||M_i||^2, kept up to date by the write
    graph and recomputed exactly here at every conversion. ``usage`` (N,) as in MemoryState.
    ``cells`` (N, h*w, c), only for the nearest-cell score: every memory cell (a C-vector)
    projected to c channels, derived from the spatial memory here and kept up to date by the
    write graph.
    """

    spectrum: np.ndarray
    sqnorm: np.ndarray
    usage: np.ndarray
    cells: np.ndarray | None = None

    def apply_write(
        self, cubes: np.ndarray, spectra: np.ndarray, sqnorm: np.ndarray, usage: np.ndarray, cells: np.ndarray | None = None
    ) -> None:
        """Put a write graph's result in place: the rewritten cubes' spectra, then all norms and usage.

        The write graphs return only the cubes they changed (``written_cubes`` (k,) indices,
        ``written_spectra`` (K, k, 2C)), so a frame moves k cubes instead of the whole memory.
        The arrays are updated in place: buffers bound to onnxruntime stay valid. Shapes are
        checked first, so a bad result changes nothing.
        """
        cubes = np.asarray(cubes)
        frequencies, size, doubled = self.spectrum.shape
        if (
            cubes.ndim != 1
            or spectra.shape != (frequencies, len(cubes), doubled)
            or sqnorm.shape != (size,)
            or usage.shape != (size,)
            or (len(cubes) and not (0 <= cubes.min() and cubes.max() < size))
            or (self.cells is None) != (cells is None)
            or (cells is not None and cells.shape != (len(cubes), *self.cells.shape[1:]))
        ):
            raise StateError(
                f"write result does not fit the memory {self.spectrum.shape}: cubes {cubes.shape}, spectra {spectra.shape}, "
                f"sqnorm {sqnorm.shape}, usage {usage.shape}, cells {None if cells is None else cells.shape}"
            )
        self.spectrum[:, cubes, :] = spectra
        if cells is not None:
            self.cells[cubes] = cells
        self.sqnorm[...] = sqnorm
        self.usage[...] = usage


def to_resident(state: MemoryState, projection: np.ndarray | None = None) -> ResidentMemory:
    """Canonical spatial state -> the graphs' Fourier-resident form (computed in float64).

    With the nearest-cell score's ``projection`` (C, c), also the memory's projected cells.
    """
    memory = state.memory.astype(np.float64)
    size, channels = memory.shape[:2]
    spectrum = np.fft.rfft2(memory).reshape(size, channels, -1).transpose(2, 0, 1)  # (K, N, C)
    packed = np.concatenate((spectrum.real, spectrum.imag), axis=-1)
    sqnorm = np.square(memory).reshape(size, -1).sum(axis=1)
    cells = None
    if projection is not None:
        cells = np.ascontiguousarray(memory.reshape(size, channels, -1).transpose(0, 2, 1) @ projection, dtype=np.float32)
    return ResidentMemory(
        spectrum=np.ascontiguousarray(packed, dtype=np.float32),
        sqnorm=sqnorm.astype(np.float32),
        usage=state.usage.copy(),
        cells=cells,
    )


def from_resident(resident: ResidentMemory, feature_shape: tuple[int, int, int]) -> MemoryState:
    """The graphs' Fourier-resident form -> canonical spatial state (inverse of ``to_resident``)."""
    channels, height, width = feature_shape
    packed = np.asarray(resident.spectrum, dtype=np.float64)
    frequencies, size, doubled = packed.shape
    if doubled != 2 * channels or frequencies != height * (width // 2 + 1):
        raise StateError(f"resident memory of shape {packed.shape} does not fit feature shape {feature_shape}")
    spectrum = (packed[..., :channels] + 1j * packed[..., channels:]).transpose(1, 2, 0)
    spectrum = spectrum.reshape(size, channels, height, width // 2 + 1)
    memory = np.fft.irfft2(spectrum, s=(height, width))
    return MemoryState(memory.astype(np.float32), np.asarray(resident.usage, dtype=np.float32).copy())
