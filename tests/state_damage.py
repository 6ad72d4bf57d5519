"""Ways to damage a memory state file, for the fallback tests and the seeded state fuzz test.

Two kinds: edits of the zip container itself (a compression method zipfile does not know,
flipped bits, truncation) and archives whose members are rewritten (wrong dtype, shape or type,
edited metadata or format version), optionally resealed with a checksum recomputed the way the
state format defines it (docs/design.md section 4), so that only the edit itself is at fault.
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
from typing import Any

import numpy as np

#: Where a zip header holds its member's compression method: (signature, offset).
_METHOD_FIELDS = ((b"PK\x03\x04", 8), (b"PK\x01\x02", 10))  # local file header, central directory


def set_compression(data: bytes, method: int, first_only: bool = False) -> bytes:
    """The archive with its members' compression method (local and central headers) set to ``method``."""
    out = bytearray(data)
    for signature, offset in _METHOD_FIELDS:
        start = out.find(signature)
        while start != -1:
            out[start + offset : start + offset + 2] = struct.pack("<H", method)
            if first_only:
                break
            start = out.find(signature, start + 4)
    return bytes(out)


def read_members(data: bytes) -> dict[str, np.ndarray]:
    """Every array of a state archive, by name."""
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}


def checksum(arrays: dict[str, Any]) -> str:
    """The state checksum of these arrays as the format defines it (version from ``format_version``)."""
    memory, usage = np.asarray(arrays["memory"]), np.asarray(arrays["usage"])
    version = int(arrays.get("format_version", 2))
    digest = hashlib.sha256()
    digest.update(f"vismem-state-v{version}:{memory.shape}:{usage.shape}".encode())
    digest.update(memory.tobytes())
    digest.update(usage.tobytes())
    if version >= 2:
        digest.update(np.asarray(arrays["usage_complement"]).tobytes())
    if "extra" in arrays:
        extra = json.loads(str(arrays["extra"]))
        if extra:
            text = json.dumps(extra, sort_keys=True, separators=(",", ":"), allow_nan=False)
            digest.update(b"extra:" + text.encode("ascii"))
    return digest.hexdigest()


def rewrite(data: bytes, reseal: bool = False, **changes: Any) -> bytes:
    """The archive with members replaced (``name=array``) or deleted (``name=None``).

    ``reseal`` recomputes the checksum over the new members (where they still allow one).
    """
    arrays: dict[str, Any] = read_members(data)
    for name, value in changes.items():
        if value is None:
            arrays.pop(name, None)
        else:
            arrays[name] = value
    if reseal:
        try:
            arrays["checksum"] = np.array(checksum(arrays))
        except (KeyError, TypeError, ValueError, RecursionError):
            pass  # members no checksum can be taken over: the damage stands as it is
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()
