"""Every onnxruntime release a companion computer may carry loads the bundles and computes alike.

Each release is installed into its own ``pip install --target`` folder (with ``numpy<2`` where it
needs it) and ``vismem check`` runs there on the default bundle and on one bundle per score mode:
the golden outputs the newest release recorded at export must be reproduced: each graph on
recorded inputs within relative 1e-5, the scores of the 50-frame free-running sequence within
1e-4, shifts and written cubes equal.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from platforms import cache_folder, unavailable

from vismem.runtime.bundle import ONNXRUNTIME_TESTED

RELEASES = (
    "1.16.3",
    "1.17.3",
    "1.18.1",
    "1.20.1",
    "1.22.1",
    "1.24.4",
    "1.26.0",
    "1.28.0",
    ONNXRUNTIME_TESTED[1],
)
NUMPY_1 = ("1.16", "1.17", "1.18")  # built against numpy 1.x


def onnxruntime_folder(release: str) -> Path:
    """A folder holding onnxruntime ``release`` (and numpy 1.x where it needs it), installed once."""
    folder = cache_folder() / f"onnxruntime-{release}"
    if (folder / ".complete").exists():
        return folder
    staging = folder.with_name(folder.name + f".partial-{os.getpid()}")
    numpy = ["numpy<2"] if release.startswith(NUMPY_1) else []
    command = [
        sys.executable,
        "-m",
        "pip",
        "install",
        "--quiet",
        "--disable-pip-version-check",
        "--no-deps",
        "--target",
        str(staging),
        f"onnxruntime=={release}",
        *numpy,
    ]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired:
        unavailable(f"pip install onnxruntime=={release} timed out")
    if done.returncode != 0:
        unavailable(f"pip install onnxruntime=={release} failed: {done.stderr.strip()[-300:]}")
    (staging / ".complete").write_text(release)
    if folder.exists():
        subprocess.run(["rm", "-rf", str(folder)], check=True)
    staging.rename(folder)
    return folder


def check_with(release: str, bundle: Path) -> dict:
    """``vismem check --json`` on ``bundle`` with onnxruntime ``release`` first on the path."""
    environment = {**os.environ, "PYTHONPATH": str(onnxruntime_folder(release))}
    done = subprocess.run(
        [sys.executable, "-m", "vismem.tools.cli", "check", "--bundle", str(bundle), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
        env=environment,
    )
    assert done.stdout.strip(), (
        f"onnxruntime {release}: no report (rc {done.returncode}): {done.stderr.strip()[-500:]}"
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("release", RELEASES)
def test_every_release_reproduces_the_export(
    release: str, default_bundle: Path, small_score_bundles: dict
) -> None:
    for name, bundle in {"default": default_bundle, **small_score_bundles}.items():
        report = check_with(release, bundle)
        assert report["versions"]["onnxruntime"] == release, report["versions"]
        print(
            f"onnxruntime {release} numpy {report['versions']['numpy']} {name}: "
            f"max deviation {report['max_deviation']:.1e}, failures {report['failures']}"
        )
        assert report["passed"], f"onnxruntime {release}, {name} bundle: {report}"
