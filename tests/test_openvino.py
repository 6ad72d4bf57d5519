"""OpenVINO, tested here: the encoder and the matmul memory graphs run whole on OpenVINOExecutionProvider.

``onnxruntime-openvino`` replaces the ``onnxruntime`` module, so it is installed once with
``pip install --no-deps --target`` into the test cache and imported in a subprocess with
PYTHONPATH at that folder (the venv's numpy serves both). The placement is proved two ways: the
sessions are created with CPU fallback disabled (``session.disable_cpu_ep_fallback``, which the
DFT-op graphs must fail: the control), and a profile shows every executed node on OpenVINO.
Skips only where the package cannot be installed (fails in CI).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from platforms import SetupUnavailable, cache_folder, run_setup_step, unavailable

from vismem.runtime.golden import MATMUL_SEQUENCE_TOLERANCE

RELEASE = "1.24.1"
FRAMES = 20

PROBE = r"""
import json, sys
import numpy as np
import onnxruntime as ort
from vismem.runtime.bundle import load_bundle
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.inference import FeatureExtractor

bundle = load_bundle(sys.argv[1])
frames = int(sys.argv[2])
OPENVINO = [("OpenVINOExecutionProvider", {"device_type": "CPU"})]


def strict(name, profile=False):
    options = ort.SessionOptions()
    options.add_session_config_entry("session.disable_cpu_ep_fallback", "1")
    options.enable_profiling = profile
    return ort.InferenceSession(str(bundle.graph_path(name)), options, providers=OPENVINO)


def providers_in_profile(session):
    with open(session.end_profiling()) as handle:
        events = json.load(handle)
    return sorted({
        f"{event['args'].get('provider')}:{event['args'].get('op_name')}"
        for event in events
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time")
    })


golden = dict(np.load(bundle.path / "golden.npz"))
features = golden["features"][:frames]
report = {"onnxruntime": ort.__file__, "available": ort.get_available_providers(), "placed": {}}
# Every node on OpenVINO: created without CPU fallback, then run with profiling.
ov_engine = MemoryEngine(bundle, bundle.initial_state(), ["openvino"], dft="matmul")
cpu_engine = MemoryEngine(bundle, bundle.initial_state(), ["cpu"], dft="matmul")
for name in ("encoder", "read_matmul", "write_matmul", "step_matmul"):
    session = strict(name, profile=True)
    feeds = {"image": golden["image"]} if name == "encoder" else None
    if feeds is None:
        inputs = dict(ov_engine._bound)
        inputs["feature"] = ov_engine._ortvalue(features[0], "cpu")
        feeds = {arg.name: inputs[arg.name].numpy() for arg in session.get_inputs()}
    session.run(None, feeds)
    report["placed"][name] = [session.get_providers()[0], providers_in_profile(session)]
# The online sequence on OpenVINO against the CPU provider (same matmul graphs).
ov_extractor = FeatureExtractor(bundle, ["openvino"])
cpu_extractor = FeatureExtractor(bundle, ["cpu"])
report["encoder_rel"] = float(
    np.abs(ov_extractor.encode(golden["image"]) - cpu_extractor.encode(golden["image"])).max()
    / np.abs(cpu_extractor.encode(golden["image"])).max()
)
scores, shifts_equal = [], True
for feature in features:
    got, want = ov_engine.observe(feature), cpu_engine.observe(feature)
    scores.append(abs(got.score - want.score))
    active = want.weights > 2.0**-24
    shifts_equal = shifts_equal and bool((got.shifts[active] == want.shifts[active]).all())
report["score_max_abs_diff"] = max(scores)
report["shifts_equal"] = shifts_equal
report["placement"] = {"encoder": ov_extractor.placement, **ov_engine.placement}
# The control: the DFT-op, float64 graph cannot run without the CPU provider.
try:
    strict("step")
    report["op_refused"] = False
except Exception as error:
    report["op_refused"] = "fallback to CPU EP has been explicitly disabled" in str(error)
print(json.dumps(report))
"""


def openvino_folder() -> Path:
    """onnxruntime-openvino installed once (without its dependencies) into the test cache."""
    folder = cache_folder() / f"onnxruntime-openvino-{RELEASE}"
    if (folder / ".complete").exists():
        return folder
    staging = folder.with_name(folder.name + f".partial-{os.getpid()}")
    command = [sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    command += ["--no-deps", "--target", str(staging), f"onnxruntime-openvino=={RELEASE}"]
    try:
        run_setup_step(command, 600, network=True)
    except SetupUnavailable as error:
        unavailable(str(error))
    (staging / ".complete").write_text(RELEASE)
    if folder.exists():
        subprocess.run(["rm", "-rf", str(folder)], check=True)
    staging.rename(folder)
    return folder


def with_openvino(arguments: list[str], folder: Path, cwd: Path) -> subprocess.CompletedProcess:
    """Python with onnxruntime-openvino first on the path, in ``cwd`` (where profiles are written)."""
    environment = {**os.environ, "PYTHONPATH": str(folder)}
    return subprocess.run(
        [sys.executable, *arguments], capture_output=True, text=True, env=environment, timeout=600, cwd=cwd
    )


@pytest.fixture(scope="module")
def openvino() -> Path:
    return openvino_folder()


def test_the_matmul_graphs_run_whole_on_openvino_with_cpu_parity(
    openvino: Path, small_bundle: Path, tmp_path: Path
) -> None:
    done = with_openvino(["-c", PROBE, str(small_bundle), str(FRAMES)], openvino, tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["onnxruntime"].startswith(str(openvino)), report["onnxruntime"]
    assert "OpenVINOExecutionProvider" in report["available"]
    for name, (first, nodes) in report["placed"].items():
        on_cpu = [node for node in nodes if not node.startswith("OpenVINOExecutionProvider:")]
        assert first == "OpenVINOExecutionProvider" and nodes and not on_cpu, (name, on_cpu)
    assert set(report["placement"].values()) == {"all nodes on OpenVINOExecutionProvider"}
    assert report["encoder_rel"] <= 1e-5
    # free-running float32 on another provider: within what vismem check allows the matmul sequence
    assert report["score_max_abs_diff"] <= MATMUL_SEQUENCE_TOLERANCE and report["shifts_equal"]
    assert report["op_refused"] is True


@pytest.mark.parametrize("bundle_fixture", ["small_bundle", "default_bundle"])
def test_vismem_check_passes_on_openvino_with_the_matmul_lowering(
    openvino: Path, bundle_fixture: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    bundle = request.getfixturevalue(bundle_fixture)
    arguments = ["-m", "vismem.tools.cli", "check", "--bundle", str(bundle)]
    done = with_openvino([*arguments, "--provider", "openvino", "--json"], openvino, tmp_path)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["passed"] and report["lowering"] == "matmul"  # auto: matmul off the CPU provider
    assert report["providers"][0] == "OpenVINOExecutionProvider"
