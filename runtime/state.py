"""The memory state on disk and in the Fourier-resident form the graphs work on.

On disk (``memory.npz`` in a bundle, and every state file the runtime saves) the state is
canonical and spatial: ``memory`` (N, C, h, w) float32, ``usage`` (N,) float32 and its
complement ``usage_complement`` (N,) float32, 1 - u, which the write works on (it keeps relative
precision where u rounds to 1 in float32), plus a sha256 ``checksum`` over all three, so a
truncated or corrupted file is caught before it is used. An optional ``extra`` entry holds JSON
metadata (frames processed, tuned parameters, time...), covered by the checksum too.

Format version 2 added ``usage_complement``; a version-1 file still loads, its complement taken
as 1 - usage (all that file can tell).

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

from vismem.core.errors import StateError, VismemError
from vismem.core.files import write_atomic

STATE_FORMAT_VERSION = 2
READABLE_STATE_VERSIONS = (1, 2)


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
        return json.dumps(
            extra, sort_keys=True, separators=(",", ":"), allow_nan=False, default=_json_default
        )
    except (TypeError, ValueError, RecursionError) as error:  # RecursionError: nested too deep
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
    """Canonical memory state: memory (N, C, h, w), usage u (N,) and its complement 1 - u (N,), all float32.

    Give either: the complement is what the write keeps exact, and wherever it is given the
    usage is derived from it (1 - complement), so the two never disagree; from a usage alone
    the complement is 1 - usage (all a usage can tell, as in version-1 files).
    ``extra`` is optional JSON metadata saved and checksummed with the state (empty by default);
    it is normalised to plain JSON values (tuples become lists, numpy scalars Python numbers).
    """

    memory: np.ndarray
    usage: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    usage_complement: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.memory = np.ascontiguousarray(self.memory, dtype=np.float32)
        if self.usage_complement is None:
            if self.usage is None:
                raise StateError("memory state needs a usage or its complement")
            self.usage_complement = 1.0 - np.asarray(self.usage, dtype=np.float64)
        self.usage_complement = np.ascontiguousarray(self.usage_complement, dtype=np.float32)
        self.usage = (1.0 - self.usage_complement.astype(np.float64)).astype(np.float32)
        if self.memory.ndim != 4 or self.usage.shape != (self.memory.shape[0],):
            raise StateError(
                "memory state must be memory (N, C, h, w) and usage (N,), "
                f"got {self.memory.shape} and {self.usage.shape}"
            )
        self.extra = _normalise_extra(self.extra)

    @property
    def size(self) -> int:
        return int(self.memory.shape[0])

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        return tuple(int(v) for v in self.memory.shape[1:])  # type: ignore[return-value]

    def checksum(self) -> str:
        """sha256 over the shapes and bytes of memory, usage and its complement, then the metadata's JSON."""
        return _checksum(self.memory, self.usage, self.usage_complement, self.extra)

    def is_finite(self) -> bool:
        return bool(
            np.isfinite(self.memory).all()
            and np.isfinite(self.usage).all()
            and np.isfinite(self.usage_complement).all()
        )

    def copy(self) -> MemoryState:
        # extra is deep-copied on init
        return MemoryState(
            self.memory.copy(), extra=self.extra, usage_complement=self.usage_complement.copy()
        )


def _checksum(
    memory: np.ndarray,
    usage: np.ndarray,
    complement: np.ndarray | None,
    extra: dict[str, Any],
    version: int = STATE_FORMAT_VERSION,
) -> str:
    """The state checksum; version 1 (files from before the complement) has none of it."""
    digest = hashlib.sha256()
    digest.update(f"vismem-state-v{version}:{memory.shape}:{usage.shape}".encode())
    digest.update(memory.tobytes())
    digest.update(usage.tobytes())
    if version >= 2:
        digest.update(complement.tobytes())
    if extra:
        digest.update(b"extra:" + extra_json(extra).encode("ascii"))
    return digest.hexdigest()


def state_bytes(state: MemoryState) -> bytes:
    """The .npz encoding of a state (memory, usage, checksum, format version, and extra if any)."""
    arrays: dict[str, np.ndarray] = {
        "memory": state.memory,
        "usage": state.usage,
        "usage_complement": state.usage_complement,
        "checksum": np.array(state.checksum()),
        "format_version": np.array(STATE_FORMAT_VERSION),
    }
    if state.extra:
        arrays["extra"] = np.array(extra_json(state.extra))  # a 0-d unicode array: no pickle needed
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def save_state(path: str | os.PathLike, state: MemoryState) -> None:
    """Write a state file atomically and durably (a crash or power cut leaves the old file or the new one).

    Raises StateError for a state with non-finite values or a file the disk refuses (one line).
    """
    path = Path(path)
    if not state.is_finite():
        raise StateError(f"refusing to save a memory state with non-finite values to {path}")
    try:
        write_atomic(path, state_bytes(state), what="memory state", fsync=True)
    except VismemError as error:  # a full or read-only disk: what the checkpointer counts and logs
        raise StateError(str(error)) from None
    _fsync_directory(path.parent)  # the rename itself survives a power cut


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


#: The members a state archive may hold (``NAME.npy`` inside the zip); others are ignored.
STATE_MEMBERS = ("memory", "usage", "usage_complement", "checksum", "format_version", "extra")


def load_state(path: str | os.PathLike) -> MemoryState:
    """Read and verify a state file; any damage raises StateError naming the file (one line).

    Damage means anything: a container zipfile or numpy cannot read, a member of the wrong type,
    dtype or shape, a checksum mismatch, non-finite values. Callers fall back on StateError alone
    (``StateStore.resume``): no other exception leaves this function for a file's content.
    """
    path = Path(path)
    arrays = _read_members(path)
    missing = {"memory", "usage", "checksum", "format_version"} - set(arrays)
    if missing:
        raise StateError(f"{path}: not a vismem memory state (missing {', '.join(sorted(missing))})")
    version = _format_version(arrays["format_version"], path)
    if version >= 2 and "usage_complement" not in arrays:
        raise StateError(f"{path}: not a vismem memory state (version {version} without usage_complement)")
    memory, usage = arrays["memory"], arrays["usage"]
    complement = arrays["usage_complement"] if version >= 2 else None
    _check_arrays(memory, usage, complement, path)
    stored = _text_member(arrays["checksum"], "checksum", path)
    extra = _read_extra(arrays["extra"], path) if "extra" in arrays else {}
    try:
        computed = _checksum(memory, usage, complement, extra, version)
    except StateError as error:  # metadata no canonical JSON can be made of (NaN, ...)
        raise StateError(f"{path}: {error}") from None
    if computed != stored:
        raise StateError(f"{path}: checksum mismatch (the memory state is corrupted)")
    state = MemoryState(memory, usage, extra, complement)
    if complement is not None and not np.array_equal(state.usage, usage):
        raise StateError(f"{path}: usage is not 1 - usage_complement (the memory state is corrupted)")
    if not state.is_finite():
        raise StateError(f"{path}: memory state holds non-finite values")
    return state


def _read_members(path: Path) -> dict[str, np.ndarray]:
    """The state members of the zip archive at ``path``, read whole (no pickles)."""
    try:
        with zipfile.ZipFile(path) as archive:
            arrays = {}
            for info in archive.infolist():
                name = info.filename.removesuffix(".npy")
                if name in STATE_MEMBERS and info.filename.endswith(".npy"):
                    with archive.open(info) as member:
                        arrays[name] = np.lib.format.read_array(member, allow_pickle=False)
            return arrays
    except FileNotFoundError:
        raise StateError(f"{path}: memory state file not found") from None
    except Exception as error:  # noqa: BLE001 - zipfile, zlib and numpy raise many types for damage
        # (BadZipFile, NotImplementedError for an unknown compression method, zlib.error, ValueError,
        # EOFError, OSError, RuntimeError for encryption, MemoryError for a shape flipped huge...)
        detail = " ".join(str(error).split())[:200] or type(error).__name__
        raise StateError(f"{path}: unreadable memory state (truncated or corrupted: {detail})") from None


def _format_version(raw: np.ndarray, path: Path) -> int:
    """The format version member: a 0-d integer array of a version this vismem reads."""
    if raw.ndim != 0 or raw.dtype.kind not in "iu":
        raise StateError(f"{path}: format_version must be an integer, got {raw.dtype} {raw.shape}")
    version = int(raw)
    if version not in READABLE_STATE_VERSIONS:
        readable = " and ".join(map(str, READABLE_STATE_VERSIONS))
        raise StateError(f"{path}: state format version {version}, this vismem reads versions {readable}")
    return version


def _check_arrays(memory: np.ndarray, usage: np.ndarray, complement: np.ndarray | None, path: Path) -> None:
    """memory (N, C, h, w), usage (N,) and its complement (N,), all float32."""
    arrays = {
        "memory": memory,
        "usage": usage,
        **({} if complement is None else {"usage_complement": complement}),
    }
    wrong = {name: str(array.dtype) for name, array in arrays.items() if array.dtype != np.float32}
    if wrong:
        raise StateError(f"{path}: memory, usage and usage_complement must be float32, got {wrong}")
    size = memory.shape[0] if memory.ndim else -1
    if memory.ndim != 4 or usage.shape != (size,) or (complement is not None and complement.shape != (size,)):
        shapes = ", ".join(f"{name} {array.shape}" for name, array in arrays.items())
        raise StateError(
            f"{path}: memory state must be memory (N, C, h, w), usage (N,) and usage_complement (N,), "
            f"got {shapes}"
        )


def _text_member(raw: np.ndarray, name: str, path: Path) -> str:
    """A 0-d unicode member (the checksum, the metadata's JSON)."""
    if raw.ndim != 0 or raw.dtype.kind != "U":
        raise StateError(f"{path}: memory state {name} must be a string, got {raw.dtype} {raw.shape}")
    return str(raw[()])


def _read_extra(raw: np.ndarray, path: Path) -> dict[str, Any]:
    """The metadata entry of a state file: a 0-d unicode array holding a JSON object."""
    text = _text_member(raw, "metadata (extra)", path)
    try:
        extra = json.loads(text)
    except (ValueError, RecursionError) as error:  # RecursionError: brackets nested too deep
        detail = " ".join(str(error).split())[:200]
        raise StateError(f"{path}: unreadable memory state metadata (extra: {detail})") from None
    if not isinstance(extra, dict):
        raise StateError(
            f"{path}: memory state metadata (extra) must be a JSON object, got {type(extra).__name__}"
        )
    return extra


@dataclass
class ResidentMemory:
    """The memory as the graphs hold it between frames.

    ``spectrum`` (K, N, 2C) in the graphs' lowering's dtype (float64 for the DFT-op graphs, float32
    for the matmul graphs an accelerator runs whole), with K = h * (w // 2 + 1) (the similarities are taken in
    float64, and a float64 resident memory saves them a cast of the whole memory every frame;
    on disk the state is float32): ``spectrum[k, i, c]`` and
    ``spectrum[k, i, C + c]`` are the real and imaginary parts of rfft2(M_i,c) at frequency k
    (row-major over h, w // 2 + 1). With frequency first, both memory contractions of a read
    are batched matrix products. ``sqnorm`` (N,), in the same dtype, holds ||M_i||^2, updated by the write
    graph's float64 recurrence and recomputed here at every conversion. ``usage_complement`` (N,) is
    1 - u as in MemoryState.
    ``cells`` (N, h*w, c), only for the nearest-cell score: every memory cell (a C-vector)
    projected to c channels, derived from the spatial memory here and kept up to date by the
    write graph.
    """

    spectrum: np.ndarray
    sqnorm: np.ndarray
    usage_complement: np.ndarray
    cells: np.ndarray | None = None

    def apply_write(
        self,
        cubes: np.ndarray,
        spectra: np.ndarray,
        sqnorm: np.ndarray,
        usage_complement: np.ndarray,
        cells: np.ndarray | None = None,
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
            or usage_complement.shape != (size,)
            or (len(cubes) and not (0 <= cubes.min() and cubes.max() < size))
            or (self.cells is None) != (cells is None)
            or (cells is not None and cells.shape != (len(cubes), *self.cells.shape[1:]))
        ):
            raise StateError(
                f"write result does not fit the memory {self.spectrum.shape}: cubes {cubes.shape}, "
                f"spectra {spectra.shape}, sqnorm {sqnorm.shape}, usage_complement {usage_complement.shape}, "
                f"cells {None if cells is None else cells.shape}"
            )
        self.spectrum[:, cubes, :] = spectra
        if cells is not None:
            self.cells[cubes] = cells
        self.sqnorm[...] = sqnorm
        self.usage_complement[...] = usage_complement


def to_resident(
    state: MemoryState, projection: np.ndarray | None = None, dtype: np.dtype | type = np.float64
) -> ResidentMemory:
    """Canonical spatial state -> the graphs' Fourier-resident form (computed in float64, kept in ``dtype``).

    With the nearest-cell score's ``projection`` (C, c), also the memory's projected cells.
    """
    memory = state.memory.astype(np.float64)
    size, channels = memory.shape[:2]
    spectrum = np.fft.rfft2(memory).reshape(size, channels, -1).transpose(2, 0, 1)  # (K, N, C)
    packed = np.concatenate((spectrum.real, spectrum.imag), axis=-1)
    sqnorm = np.square(memory).reshape(size, -1).sum(axis=1)
    cells = None
    if projection is not None:
        cells = np.ascontiguousarray(
            memory.reshape(size, channels, -1).transpose(0, 2, 1) @ projection, dtype=np.float32
        )
    return ResidentMemory(
        spectrum=np.ascontiguousarray(packed, dtype=dtype),
        sqnorm=np.ascontiguousarray(sqnorm, dtype=dtype),
        usage_complement=state.usage_complement.copy(),
        cells=cells,
    )


def from_resident(resident: ResidentMemory, feature_shape: tuple[int, int, int]) -> MemoryState:
    """The graphs' Fourier-resident form -> canonical spatial state (inverse of ``to_resident``)."""
    channels, height, width = feature_shape
    packed = np.asarray(resident.spectrum, dtype=np.float64)
    frequencies, size, doubled = packed.shape
    if doubled != 2 * channels or frequencies != height * (width // 2 + 1):
        raise StateError(
            f"resident memory of shape {packed.shape} does not fit feature shape {feature_shape}"
        )
    spectrum = (packed[..., :channels] + 1j * packed[..., channels:]).transpose(1, 2, 0)
    spectrum = spectrum.reshape(size, channels, height, width // 2 + 1)
    memory = np.fft.irfft2(spectrum, s=(height, width))
    complement = np.asarray(resident.usage_complement, dtype=np.float32).copy()
    return MemoryState(memory.astype(np.float32), usage_complement=complement)
