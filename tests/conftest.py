"""Shared fixtures: a built wheel and a torch-free environment with vismem installed from it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(command: list[str], **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(command, check=True, capture_output=True, text=True, **kwargs)


@pytest.fixture(scope="session")
def built_wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A regular (non-editable) wheel of this checkout, built from a clean copy of the sources."""
    source = tmp_path_factory.mktemp("source") / "vismem"
    shutil.copytree(
        REPO, source, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__", ".venv*")
    )
    out = tmp_path_factory.mktemp("wheel")
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(out),
            str(source),
        ]
    )
    (wheel,) = out.glob("vismem-*.whl")
    return wheel


@pytest.fixture(scope="session")
def torch_free_python(built_wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Python of a fresh virtual environment holding vismem's base install (the drone's), without torch."""
    env_dir = tmp_path_factory.mktemp("torch-free") / "venv"
    venv.EnvBuilder(with_pip=True, system_site_packages=False).create(env_dir)
    python = env_dir / ("Scripts" if os.name == "nt" else "bin") / "python"
    _run([str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", str(built_wheel)])
    probe = subprocess.run([str(python), "-c", "import torch"], capture_output=True)
    assert probe.returncode != 0, "the torch-free environment unexpectedly has torch"
    return python


@pytest.fixture(scope="session")
def default_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bundle `vismem export --out DIR` writes with every default (packaged EfficientNet-Lite0)."""
    from vismem.tools.cli import main

    out = tmp_path_factory.mktemp("bundles") / "default"
    assert main(["export", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def small_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A quick bundle for runtime tests: EfficientNet-Lite0 at 128 px (4x4 features), N = 20, default
    score mode."""
    from vismem.tools.cli import main

    out = tmp_path_factory.mktemp("bundles") / "small"
    assert main(["export", "--out", str(out), "--input-size", "128", "--memory-size", "20"]) == 0
    return out


@pytest.fixture(scope="session")
def small_score_bundles(small_bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The small bundle in each score mode, by mode (the default export is top_k_density)."""
    from vismem.tools.cli import main

    bundles = {"top_k_density": small_bundle}
    for mode in ("global", "nearest_cell"):
        out = bundles[mode] = tmp_path_factory.mktemp("bundles") / mode
        assert (
            main(["export", "--out", str(out), "--input-size", "128", "--memory-size", "20", "--score", mode])
            == 0
        )
    return bundles
