"""The distribution: one `vismem` namespace, a runtime-only base install without torch."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import vismem


def test_wheel_installs_only_the_vismem_namespace(built_wheel: Path) -> None:
    names = zipfile.ZipFile(built_wheel).namelist()
    top_level = {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")}
    assert top_level == {"vismem"}
    for subpackage in ("models", "export", "runtime", "tools"):
        assert f"vismem/{subpackage}/__init__.py" in names
    assert "vismem/models/memory.py" in names
    assert not any(name.startswith("vismem/tests/") for name in names)


def test_wheel_metadata_declares_runtime_base_and_extras(built_wheel: Path) -> None:
    with zipfile.ZipFile(built_wheel) as archive:
        (metadata_name,) = [n for n in archive.namelist() if n.endswith(".dist-info/METADATA")]
        metadata = archive.read(metadata_name).decode()
        entry_points = archive.read(metadata_name.replace("METADATA", "entry_points.txt")).decode()
    requires = [
        line.split(":", 1)[1].strip() for line in metadata.splitlines() if line.startswith("Requires-Dist:")
    ]
    base = {
        r.split(">")[0].split("=")[0].split("<")[0].strip().lower() for r in requires if "extra ==" not in r
    }
    assert base == {"numpy", "onnxruntime", "opencv-python-headless", "pymavlink", "pyserial"}
    train = [r for r in requires if 'extra == "train"' in r]
    assert any(r.startswith("torch") for r in train) and any(r.startswith("onnx") for r in train)
    assert any('extra == "dev"' in r and r.startswith("pytest") for r in requires)
    assert "vismem = vismem.tools.cli:entry" in entry_points


def test_base_install_runs_without_torch(torch_free_python: Path, tmp_path: Path) -> None:
    script = torch_free_python.parent / "vismem"
    version = subprocess.run([str(script), "--version"], capture_output=True, text=True, check=True)
    assert version.stdout.strip() == f"vismem {vismem.__version__}"
    help_text = subprocess.run([str(script), "--help"], capture_output=True, text=True, check=True).stdout
    assert "SUBCOMMAND" in help_text
    # A subcommand that needs the train extra says so in one line instead of a traceback.
    missing = subprocess.run([str(script), "ablation"], capture_output=True, text=True)
    assert missing.returncode == 2
    assert missing.stderr.strip().count("\n") == 0
    assert "pip install 'vismem[train]'" in missing.stderr
    # The runtime package imports in the drone's environment.
    for cwd in (
        tmp_path,
        Path(__file__).resolve().parents[1],
    ):  # also from the checkout: nothing may shadow the install
        subprocess.run(
            [
                str(torch_free_python),
                "-c",
                "import vismem.runtime.loop, vismem.runtime.mavlink, onnxruntime, cv2, pymavlink, serial",
            ],
            check=True,
            cwd=cwd,
        )


def test_no_generic_top_level_names_importable_from_editable_install() -> None:
    for generic in ("models", "runtime", "export", "tools"):
        probe = subprocess.run(
            [
                sys.executable,
                "-c",
                f"import importlib.util,sys; sys.exit(importlib.util.find_spec('{generic}') is not None)",
            ],
            cwd="/",
            capture_output=True,
        )
        assert probe.returncode == 0, f"a top-level module named '{generic}' is importable"
