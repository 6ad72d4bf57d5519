"""Companion computers' Python stacks for the lean-install tests: find an interpreter, make a fresh venv
holding vismem's base install (what `pip install .` gives), and read back what pip put there.

Each venv is made fresh in the test's temporary folder, never cached across runs: a cached one would freeze
the newest stack at whatever numpy/onnxruntime were newest when it was made, and one keyed on the wheel's
hash would leave ~430 MB behind per source change. pip's own download cache already brings an install
from ~25 s (cold) to ~20 s, mostly unpacking OpenCV and onnxruntime.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from platforms import unavailable

PYENV_ROOT = Path(os.environ.get("PYENV_ROOT") or Path.home() / ".pyenv")
#: Seconds for one pip install: a cold install here takes ~25 s, a slow link several minutes.
PIP_TIMEOUT = 600
#: Text in pip's output that says the index could not be reached, as opposed to a resolution failure.
NETWORK_ERRORS = (
    "NewConnectionError",
    "Max retries exceeded",
    "ConnectTimeoutError",
    "Read timed out",
    "ProxyError",
    "SSLError",
    "Temporary failure in name resolution",
    "Name or service not known",
    "Network is unreachable",
    "No route to host",
    "Connection refused",
    "Connection reset",
    "connection broken",
)
#: Run inside a stack's venv: what is installed there, as JSON.
VERSIONS_PROBE = """
import importlib.metadata as metadata, importlib.util, json, sys
import cv2, numpy, onnxruntime, vismem
print(json.dumps({
    "python": "%d.%d.%d" % sys.version_info[:3], "numpy": numpy.__version__,
    "onnxruntime": onnxruntime.__version__, "opencv": cv2.__version__,
    "pymavlink": metadata.version("pymavlink"),
    "vismem": vismem.__version__, "vismem_file": vismem.__file__, "prefix": sys.prefix,
    "torch": importlib.util.find_spec("torch") is not None,
}))
"""


@dataclass(frozen=True)
class Stack:
    """A companion computer's Python, and what its lean install must resolve to.

    With neither `series` nor `at_least`, the stack is the interpreter running the tests.
    """

    name: str
    series: tuple[int, int] | None = None  # this minor series, its newest patch release
    at_least: tuple[int, int] | None = None  # the newest interpreter from this series on
    constraints: tuple[str, ...] = ()  # pip constraints: the distribution's own numpy, say
    numpy_series: str | None = None  # numpy must come from this series ("1.26")
    onnxruntime_at_most: tuple[int, int] | None = None  # the last onnxruntime release for the interpreter
    newest: bool = False  # numpy and onnxruntime must be the newest pip finds for the interpreter

    def wanted(self) -> str:
        """The interpreter asked for, in words."""
        if self.series:
            return "Python {}.{}".format(*self.series)
        if self.at_least:
            return "Python >= {}.{} (the newest)".format(*self.at_least)
        return "the interpreter running the tests"

    def interpreter(self) -> Path | None:
        """The interpreter to make the venv with: pyenv's first, then python3.X on PATH; None if absent."""
        pythons = pyenv_pythons()
        if self.series:
            matching = [version for version in pythons if version[:2] == self.series]
            if matching:
                return pythons[max(matching)]
            return _which("python{}.{}".format(*self.series))
        assert self.at_least, "the tests' own interpreter has no lookup"
        newer = [version for version in pythons if version[:2] >= self.at_least]
        if newer:
            return pythons[max(newer)]
        for minor in range(self.at_least[1] + 10, self.at_least[1] - 1, -1):
            found = _which(f"python{self.at_least[0]}.{minor}")
            if found:
                return found
        return None


def pyenv_pythons() -> dict[tuple[int, ...], Path]:
    """pyenv's final CPython releases (folders named X.Y.Z), by version."""
    found: dict[tuple[int, ...], Path] = {}
    for folder in (PYENV_ROOT / "versions").glob("*"):
        match = re.fullmatch(r"(\d+)\.(\d+)\.(\d+)", folder.name)
        if match and (folder / "bin" / "python").is_file():
            found[tuple(int(part) for part in match.groups())] = folder / "bin" / "python"
    return found


def _which(name: str) -> Path | None:
    path = shutil.which(name)
    return Path(path) if path else None


def clean_env() -> dict[str, str]:
    """The environment for a stack's processes, minus what would put the checkout or another prefix first."""
    return {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "PYTHONHOME")}


def run(command: list[str | Path], timeout: float, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run a command with a bound, capturing its output as text."""
    return subprocess.run(
        [str(part) for part in command],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env=clean_env(),
    )


def _tail(result: subprocess.CompletedProcess, lines: int = 25) -> str:
    text = (result.stdout or "") + (result.stderr or "")
    noise = "is ignored: it is neither a file nor a directory"  # pip on a missing project of a local index
    kept = [line for line in text.splitlines() if noise not in line]
    return "\n".join(kept[-lines:])


def make_venv(interpreter: Path, folder: Path) -> Path:
    """A fresh venv made by `interpreter` in `folder`; its python."""
    result = run([interpreter, "-m", "venv", folder], timeout=180)
    if result.returncode != 0:
        unavailable(f"{interpreter} cannot make a venv (python3-venv missing?):\n{_tail(result)}")
    return folder / "bin" / "python"


def pip(python: Path, *args: str | Path, timeout: float = PIP_TIMEOUT) -> subprocess.CompletedProcess:
    """pip in a venv; an unreachable index or a run past `timeout` is the network's (see unavailable)."""
    command = [python, "-m", "pip", *args, "--disable-pip-version-check", "--no-input"]
    try:
        result = run(command, timeout=timeout)
    except subprocess.TimeoutExpired:
        unavailable(f"pip {args[0]} ran past {timeout:.0f} s (a slow or unreachable index?)")
    if result.returncode != 0 and any(marker in result.stdout + result.stderr for marker in NETWORK_ERRORS):
        unavailable(f"pip {args[0]} could not reach the package index:\n{_tail(result, 8)}")
    return result


def install(python: Path, wheel: Path, constraints: tuple[str, ...], folder: Path) -> None:
    """The lean install: the wheel with its dependencies as pip resolves them, under `constraints`."""
    args: list[str | Path] = ["install", "--quiet", wheel]
    if constraints:
        constraint_file = folder / "constraints.txt"
        constraint_file.write_text("".join(f"{line}\n" for line in constraints))
        args += ["--constraint", constraint_file]
    result = pip(python, *args)
    assert result.returncode == 0, f"pip install of {wheel.name} failed:\n{_tail(result)}"
    check = pip(python, "check", timeout=120)
    assert check.returncode == 0, f"pip check in {python}:\n{_tail(check)}"


def installed_versions(python: Path, cwd: Path) -> dict:
    """What the venv's interpreter imports: python, numpy, onnxruntime, ... (from `cwd`, off the checkout)."""
    result = run([python, "-c", VERSIONS_PROBE], timeout=120, cwd=cwd)
    assert result.returncode == 0, f"the version probe failed in {python}:\n{_tail(result)}"
    return json.loads(result.stdout.strip().splitlines()[-1])


def outdated(python: Path, names: tuple[str, ...]) -> dict[str, str]:
    """Of `names`, those pip says have a newer release for this interpreter: name -> that release."""
    result = pip(python, "list", "--outdated", "--format=json", timeout=300)
    assert result.returncode == 0, f"pip list --outdated failed:\n{_tail(result)}"
    rows = json.loads(result.stdout.strip().splitlines()[-1])
    return {row["name"].lower(): row["latest_version"] for row in rows if row["name"].lower() in names}
