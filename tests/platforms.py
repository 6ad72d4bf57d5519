"""What the platform tests share: the CI rule, the test cache, set-up steps and opencv-doc's clips.

A platform test (onnxruntime releases, Python stacks, arm64) sets up what it needs once into a
cache folder. Where a tool, an interpreter or the network cannot be had, it skips - except in CI
(CI=true), where that fails: CI must prove every platform.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import NoReturn

import pytest

#: Seconds allowed to one apt step.
APT_TIMEOUT = 300


class SetupUnavailable(Exception):
    """A tool or the network needed to build the arm64 tree cannot be had on this machine."""


def in_ci() -> bool:
    """Whether this runs in CI, where a platform that cannot be set up fails the test rather than skips it."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def unavailable(reason: str) -> NoReturn:
    """Skip the test for a missing tool, interpreter or network; fail it in CI."""
    if in_ci():
        pytest.fail(f"set-up failed in CI: {reason}", pytrace=False)
    pytest.skip(f"set-up unavailable: {reason}")


def cache_folder() -> Path:
    """$VISMEM_TEST_CACHE, else ~/.cache/vismem-tests."""
    return Path(os.environ.get("VISMEM_TEST_CACHE") or Path.home() / ".cache" / "vismem-tests").expanduser()


def run_setup_step(command: list[str], timeout: float, *, network: bool = False, **kwargs) -> str:
    """Run a set-up step; a failure of a network step is SetupUnavailable, of any other a RuntimeError."""
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=timeout, **kwargs)
    except subprocess.TimeoutExpired as error:
        message = f"{' '.join(command[:4])} ... timed out after {timeout:.0f} s"
        raise (SetupUnavailable if network else RuntimeError)(message) from error
    except OSError as error:
        raise SetupUnavailable(f"{command[0]}: {error}") from error
    if result.returncode != 0:
        tail = (result.stderr or result.stdout).strip().splitlines()[-5:]
        message = f"{' '.join(command[:4])} ... exited {result.returncode}: " + " | ".join(tail)
        raise (SetupUnavailable if network else RuntimeError)(message)
    return result.stdout


def opencv_doc_clip(name: str) -> Path:
    """A clip of Debian's opencv-doc: vismem's own lookup first, else extracted once into the test cache.

    Only the one clip is kept from the 96 MB package; skips (fails in CI) if it cannot be downloaded.
    """
    from vismem.core.errors import VismemError
    from vismem.tools.samples import OPENCV_DOC_DATA, opencv_doc_video

    try:
        return opencv_doc_video(name)
    except VismemError:
        pass
    cached = cache_folder() / "opencv-doc" / name
    if cached.is_file():
        return cached
    try:
        if shutil.which("apt-get") is None or shutil.which("dpkg-deb") is None:
            raise SetupUnavailable(f"{name} not found and no apt-get/dpkg-deb to fetch opencv-doc")
        cached.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cached.parent) as scratch:
            try:
                run_setup_step(
                    ["apt-get", "download", "-qq", "opencv-doc"], APT_TIMEOUT, network=True, cwd=scratch
                )
            except SetupUnavailable:  # no package lists yet
                if os.geteuid() != 0:
                    raise
                run_setup_step(["apt-get", "update", "-qq"], APT_TIMEOUT, network=True)
                run_setup_step(
                    ["apt-get", "download", "-qq", "opencv-doc"], APT_TIMEOUT, network=True, cwd=scratch
                )
            (deb,) = Path(scratch).glob("opencv-doc_*.deb")
            member = f"./{OPENCV_DOC_DATA / name}"
            tar = subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE)
            run_setup_step(["tar", "-x", "-C", scratch, member], APT_TIMEOUT, stdin=tar.stdout)
            tar.stdout.close()
            tar.wait(timeout=APT_TIMEOUT)
            os.replace(Path(scratch) / member, cached)  # atomic: a partial clip is never reused
    except SetupUnavailable as error:
        unavailable(str(error))
    return cached
