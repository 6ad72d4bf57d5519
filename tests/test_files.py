"""The one atomic-write helper: whole files or none, one-line errors, readable permissions."""

from __future__ import annotations

import os
import stat

import pytest

from vismem.core.errors import VismemError
from vismem.core.files import write_atomic


def test_bytes_and_writer_function_replace_the_file_whole(tmp_path):
    target = tmp_path / "sub" / "out.bin"
    write_atomic(target, b"first")
    write_atomic(target, lambda temporary: temporary.write_bytes(b"second"), fsync=True)
    assert target.read_bytes() == b"second"
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.bin"]  # no temporary left
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask


def test_a_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")

    def broken(temporary):
        temporary.write_bytes(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(VismemError, match=r"^cannot write report file .*out.bin: No space left on device$"):
        write_atomic(target, broken, what="report file")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]
