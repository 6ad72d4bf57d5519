"""An emulated arm64 Python (the Raspberry Pi 5 / Jetson CPU) for tests: a Debian arm64 tree run by qemu-user.

The tree (``mmdebstrap --variant=extract``: python3 and the C++ runtime, no package scripts run) and a
``pip install --target`` folder of the aarch64 wheels of vismem's base install are built once into a cache
folder named by a hash of the recipe, so a changed recipe builds afresh and an unchanged one is reused.
Python runs as ``qemu-aarch64 -L ROOT ROOT/usr/bin/python3`` with no binfmt registration, so the emulated
program must not start subprocesses of its own.

Where the tools cannot be had (no apt-get or root for qemu-user and mmdebstrap, no network) the test
skips, saying why; with ``CI=true`` it fails instead, so CI never passes by skipping.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from platforms import (
    APT_TIMEOUT,
    SetupUnavailable,
    cache_folder,
    run_setup_step,
    unavailable,
)

SUITE = "trixie"
DEBIAN_PACKAGES = ("base-files", "python3", "libgomp1", "libstdc++6")
#: The base install's dependencies, pinned to the versions the x86 side runs where it has them, so a
#: comparison of the two runs differs by the architecture only.
WHEELS = ("onnxruntime", "numpy", "opencv-python-headless", "pymavlink", "pyserial")
PLATFORMS = ("manylinux_2_28_aarch64", "manylinux2014_aarch64")
#: qemu's default CPU ("max") has SVE, which sends onnxruntime's kernels down a path about 10x slower
#: under emulation; a Cortex-A76 is the Raspberry Pi 5's core.
QEMU_CPU = "cortex-a76"
#: qemu passes the host's /proc/cpuinfo through, and onnxruntime segfaults parsing an x86 one; with
#: ``-L ROOT`` qemu opens ROOT/proc/cpuinfo instead: a Cortex-A76 like the Pi 5's.
CPUINFO = (
    "processor\t: 0\nBogoMIPS\t: 108.00\n"
    "Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc "
    "dcpop asimddp\nCPU implementer\t: 0x41\nCPU architecture: 8\nCPU variant\t: 0x4\nCPU part\t: 0xd0b\n"
    "CPU revision\t: 1\n\n"
)
#: Bumped whenever the way the cache folder is built changes.
BUILD_FORMAT = 1
#: Seconds allowed to each set-up step.
BOOTSTRAP_TIMEOUT, PIP_TIMEOUT, COMPILE_TIMEOUT = 300, 300, 300


def _qemu() -> str | None:
    return shutil.which("qemu-aarch64") or shutil.which("qemu-aarch64-static")


def apt_install(packages: dict[str, str]) -> None:
    """Install the Debian packages (``{command: package}``) whose command is missing; time-bounded."""
    missing = sorted({package for command, package in packages.items() if shutil.which(command) is None})
    if not missing:
        return
    hint = f"apt-get install {' '.join(missing)}"
    if shutil.which("apt-get") is None:
        raise SetupUnavailable(f"{', '.join(missing)} missing and no apt-get here ({hint})")
    if os.geteuid() != 0:
        raise SetupUnavailable(f"{', '.join(missing)} missing and not root to install them ({hint})")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    run_setup_step(["apt-get", "update", "-qq"], APT_TIMEOUT, network=True, env=env)
    install = ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *missing]
    run_setup_step(install, APT_TIMEOUT, network=True, env=env)


def _pins() -> list[str]:
    """The wheels to fetch, pinned to this environment's versions where it has the package."""
    pins = []
    for name in WHEELS:
        try:
            pins.append(f"{name}=={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            pins.append(name)
    return pins


def recipe() -> dict:
    """Everything that decides the contents of the cache folder; its hash names the folder."""
    return {
        "format": BUILD_FORMAT,
        "suite": SUITE,
        "debian": list(DEBIAN_PACKAGES),
        "wheels": _pins(),
        "platforms": list(PLATFORMS),
        "cpuinfo": CPUINFO,
    }


@dataclass(frozen=True)
class Arm64Python:
    """The emulated interpreter: ``command()`` runs python3 of the arm64 tree under qemu-aarch64."""

    folder: Path
    qemu: str
    #: PYTHONPATH entries, first wins: installed projects, then the aarch64 wheels' site folder.
    path: tuple[Path, ...] = ()

    @property
    def root(self) -> Path:
        return self.folder / "root"

    @property
    def site(self) -> Path:
        return self.folder / "site"

    def command(self, *args: str) -> list[str]:
        """The argv that runs ``python3 ARGS`` on the arm64 tree."""
        return [self.qemu, "-cpu", QEMU_CPU, "-L", str(self.root), str(self.root / "usr/bin/python3"), *args]

    def env(self) -> dict[str, str]:
        """A clean environment: nothing of the host's Python (virtualenv, PYTHONPATH) leaks in."""
        keep = {name: os.environ[name] for name in ("PATH", "HOME", "TMPDIR") if name in os.environ}
        path = os.pathsep.join(str(p) for p in (*self.path, self.site))
        # The cache is built once and then only read: no stray bytecode from test runs lands in it.
        return {**keep, "LANG": "C.UTF-8", "PYTHONPATH": path, "PYTHONDONTWRITEBYTECODE": "1"}

    def run(self, *args: str, timeout: float, cwd: Path | None = None) -> subprocess.CompletedProcess:
        """Run ``python3 ARGS`` emulated, capturing its output."""
        return subprocess.run(
            self.command(*args), capture_output=True, text=True, timeout=timeout, cwd=cwd, env=self.env()
        )

    def compile(
        self,
        folder: Path,
        timeout: float = COMPILE_TIMEOUT,
        *,
        strip: Path | None = None,
        final: Path | None = None,
    ) -> None:
        """Byte-compile a folder with the arm64 python: the host python's bytecode does not serve the tree's,
        and with PYTHONDONTWRITEBYTECODE (set on some machines) every start-up would compile every import
        again (6-9 s a run). One process (-j 1): workers would be subprocesses, which need binfmt."""
        rename = ["-s", str(strip), "-p", str(final)] if strip and final else []
        # pymavlink's MAVLink 1 dialects (tens of MB of generated source) are never imported: MAVLink 2 only.
        run_setup_step(
            self.command(
                "-m", "compileall", "-q", "-j", "1", *rename, "-x", r"pymavlink/dialects/v10/", str(folder)
            ),
            timeout,
            env=self.env(),
        )

    def with_wheel(self, wheel: Path, target: Path) -> Arm64Python:
        """This interpreter with a pure-python wheel (no dependencies) installed into ``target`` too."""
        run_setup_step(
            [
                sys.executable,
                "-m",
                "pip",
                "install",
                "--quiet",
                "--no-deps",
                "--no-compile",
                "--target",
                str(target),
                str(wheel),
            ],
            PIP_TIMEOUT,
        )
        self.compile(target)
        return replace(self, path=(target, *self.path))


def _python_version(root: Path) -> str:
    """The X.Y of the tree's python3 (its symlink names it: python3 -> python3.13)."""
    name = os.readlink(root / "usr/bin/python3")
    return name.removeprefix("python")


def _build(folder: Path, final: Path, qemu: str) -> None:
    """Build the arm64 tree and the aarch64 site folder into ``folder`` (later renamed to ``final``)."""
    root, wheels, site = folder / "root", folder / "wheels", folder / "site"
    debian = ",".join(DEBIAN_PACKAGES)
    bootstrap = ["mmdebstrap", "--quiet", "--arch=arm64", "--variant=extract", f"--include={debian}"]
    run_setup_step([*bootstrap, SUITE, str(root)], BOOTSTRAP_TIMEOUT, network=True)
    (root / "proc").mkdir(exist_ok=True)
    (root / "proc" / "cpuinfo").write_text(CPUINFO)
    platform = [option for name in PLATFORMS for option in ("--platform", name)]
    target = [
        *platform,
        "--python-version",
        _python_version(root),
        "--implementation",
        "cp",
        "--only-binary=:all:",
    ]
    pip = [sys.executable, "-m", "pip"]
    run_setup_step(
        [*pip, "download", "--quiet", *target, "--dest", str(wheels), *_pins()], PIP_TIMEOUT, network=True
    )
    # The platform flags make pip accept aarch64 wheels; --ignore-requires-python, their cp313 metadata.
    run_setup_step(
        [
            *pip,
            "install",
            "--quiet",
            "--no-deps",
            "--no-compile",
            "--ignore-requires-python",
            *target,
            "--target",
            str(site),
            *map(str, sorted(wheels.glob("*.whl"))),
        ],
        PIP_TIMEOUT,
    )
    shutil.rmtree(wheels)
    arm = Arm64Python(folder, qemu)
    arm.compile(root / "usr/lib", strip=folder, final=final)
    arm.compile(site, strip=folder, final=final)
    (folder / "recipe.json").write_text(json.dumps(recipe(), indent=1) + "\n")


def _remove_stale_partials(cache: Path) -> None:
    """Delete partial builds whose builder process is gone (interrupted: never reused, only removed)."""
    for partial in cache.glob("arm64-*.partial-*"):
        pid = partial.name.rsplit("-", 1)[-1]
        try:
            os.kill(int(pid), 0)
        except (ValueError, ProcessLookupError):
            shutil.rmtree(partial, ignore_errors=True)
        except PermissionError:
            pass  # alive, someone else's


def arm64_python() -> Arm64Python:
    """The emulated arm64 python with the base install's aarch64 wheels: built, or reused from the cache.

    Skips (fails in CI) if qemu-user, mmdebstrap or the network cannot be had.
    """
    started = time.monotonic()
    try:
        apt_install({"qemu-aarch64": "qemu-user", "mmdebstrap": "mmdebstrap"})
        qemu = _qemu()
        if qemu is None:
            raise SetupUnavailable("no qemu-aarch64 after installing qemu-user")
        digest = hashlib.sha256(json.dumps(recipe(), sort_keys=True).encode()).hexdigest()[:16]
        cache = cache_folder()
        final = cache / f"arm64-{digest}"
        if not final.is_dir():
            cache.mkdir(parents=True, exist_ok=True)
            _remove_stale_partials(cache)
            partial = cache / f"{final.name}.partial-{os.getpid()}"
            shutil.rmtree(partial, ignore_errors=True)
            partial.mkdir()
            try:
                _build(partial, final, qemu)
                try:
                    partial.rename(final)  # atomic: the folder exists only once complete
                except OSError:
                    if not final.is_dir():  # not a concurrent build that finished first
                        raise
            finally:
                shutil.rmtree(partial, ignore_errors=True)
            print(f"\narm64: built {final} in {time.monotonic() - started:.0f} s")
    except SetupUnavailable as error:
        unavailable(str(error))
    return Arm64Python(final, qemu)
