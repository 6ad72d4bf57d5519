"""Files that readers see whole or not at all: the one atomic-write helper every layer uses.

A ground station polling the events folder, a browser opening the report, or the next run
resuming a checkpoint must never see half a file. Each write goes to a temporary file in the
same folder (so the rename cannot cross file systems), is optionally flushed to the disk, and
replaces the target with ``os.replace``: a crash leaves the old file or the new one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from vismem.core.errors import VismemError


def _process_umask() -> int:
    """The process's umask. Reading it means setting it for a moment, which another thread writing
    a file at that moment would see: so it is read once, at import, and never again."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _process_umask()


def write_atomic(
    path: str | os.PathLike[str],
    data: bytes | Callable[[Path], None],
    what: str = "file",
    fsync: bool = False,
) -> Path:
    """Write ``data`` (bytes, or a function that writes the temporary path it is given) to ``path``.

    ``fsync`` flushes the file to the disk before the rename (checkpoints, memory states: what
    must survive a power cut). The file gets the usual umask permissions, not mkstemp's 0600,
    so a team can read what a run wrote. An OSError becomes one line naming ``what`` and the path.
    The temporary file, ``.NAME.<random>.tmp-<pid>``, names its writer, so one that a killed
    process left behind can be told from one being written (the state store clears those).
    """
    path = Path(path)
    temporary: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        suffix = f".tmp-{os.getpid()}"
        handle, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
        os.close(handle)
        temporary = Path(name)
        if callable(data):
            data(temporary)
        else:
            temporary.write_bytes(data)
        if fsync:
            with open(temporary, "rb+") as written:
                os.fsync(written.fileno())
        os.chmod(temporary, 0o666 & ~_UMASK)
        os.replace(temporary, path)
        temporary = None
    except OSError as error:
        raise VismemError(f"cannot write {what} {path}: {error.strerror or error}") from None
    finally:
        if temporary is not None and temporary.exists():
            temporary.unlink()
    return path
