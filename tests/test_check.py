"""vismem check: a device that computes what the export computed passes; one that does not fails."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from vismem.core.errors import BundleError
from vismem.runtime.bundle import GOLDEN, load_bundle, sha256_file
from vismem.runtime.golden import INACTIVE


def _check(bundle: Path, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vismem.tools.cli", "check", "--bundle", str(bundle), *flags],
        capture_output=True,
        text=True,
        timeout=300,
    )


def _reseal(folder: Path) -> None:
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"][GOLDEN] = sha256_file(folder / GOLDEN)
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_the_exporting_machine_passes_with_the_versions_printed(small_bundle: Path) -> None:
    done = _check(small_bundle)
    assert done.returncode == 0, done.stdout + done.stderr
    assert (
        "PASS" in done.stdout and f"onnxruntime {ort.__version__}" in done.stdout and "numpy" in done.stdout
    )
    report = json.loads(_check(small_bundle, "--json").stdout)
    assert (
        report["passed"]
        and report["max_deviation"] <= 1e-5
        and report["providers"] == ["CPUExecutionProvider"]
    )
    assert {"encoder/feature", "read/readout", "write/new_memory_sqnorm", "step/score"} <= set(
        report["deviations"]
    )


def test_a_device_that_computes_otherwise_fails(small_bundle: Path, tmp_path: Path) -> None:
    folder = tmp_path / "bundle"
    shutil.copytree(small_bundle, folder)
    with np.load(folder / GOLDEN) as archive:
        golden = {name: archive[name] for name in archive.files}
    golden["step/score"] = golden["step/score"] * (1 + 1e-3)  # a score 1e-3 off on every frame
    golden["write/written_cubes"] = golden["write/written_cubes"][1:]  # one cube fewer rewritten
    golden["step/shifts"][3] = np.where(golden["step/shifts"][3] >= 0, (golden["step/shifts"][3] + 1) % 2, -1)
    np.savez(folder / GOLDEN, **golden)
    _reseal(folder)
    done = _check(folder)
    assert done.returncode == 1 and "FAIL" in done.stdout
    for name in ("step/score", "write/written_cubes", "step/shifts"):
        assert name in done.stdout, name


def test_a_cube_at_the_edge_of_one_read_out_only_is_not_compared(small_bundle: Path, tmp_path: Path) -> None:
    """A cube in the recorded read-out but not in the device's (or the other way) contributes nothing
    to either: its shift is not held equal; the shifts of the cubes in both still are."""
    folder = tmp_path / "bundle"
    shutil.copytree(small_bundle, folder)
    with np.load(folder / GOLDEN) as archive:
        golden = {name: archive[name] for name in archive.files}
    shifts = golden["step/shifts"]
    outside, inside = np.argwhere(shifts[:, :, 0] == INACTIVE)[0], np.argwhere(shifts[:, :, 0] != INACTIVE)[0]
    shifts[tuple(outside)] = (1, 1)  # recorded as in the read-out, where this device leaves it out
    np.savez(folder / GOLDEN, **golden)
    _reseal(folder)
    assert _check(folder).returncode == 0
    shifts[tuple(inside)] = (shifts[tuple(inside)] + 1) % 2  # a cube both read out, at another shift
    np.savez(folder / GOLDEN, **golden)
    _reseal(folder)
    done = _check(folder)
    assert done.returncode == 1 and "step/shifts: 2 of" in done.stdout, done.stdout


def test_a_bad_portability_field_is_one_line(small_bundle: Path, tmp_path: Path) -> None:
    folder = tmp_path / "bundle"
    shutil.copytree(small_bundle, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["portability"]["onnxruntime_tested"] = ["1.16.3"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    done = _check(folder)
    assert done.returncode == 2 and "onnxruntime_tested must be [oldest, newest]" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_tampered_golden_records_fail_the_hash_check(small_bundle: Path, tmp_path: Path) -> None:
    folder = tmp_path / "bundle"
    shutil.copytree(small_bundle, folder)
    (folder / GOLDEN).write_bytes((folder / GOLDEN).read_bytes()[:-10])
    done = _check(folder)
    assert done.returncode == 2 and "golden.npz: sha256 does not match" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_an_onnxruntime_older_than_the_tested_range_is_refused_in_one_line(
    small_bundle: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ort, "__version__", "1.15.1")
    with pytest.raises(BundleError, match=r"needs onnxruntime >= 1\.16\.3 .* this is 1\.15\.1: pip install"):
        load_bundle(small_bundle)
