"""Device-resident memory: the state in onnxruntime-owned buffers, written by the apply_write graph.

On the CPU the device path runs with "device" = CPU memory onnxruntime owns, so everything but the
copy to and from a GPU is covered here: it must give what the host-resident memory gives, and the
memory must reach the host only through ``state()``. The GPU tests at the end need
onnxruntime-gpu and a working CUDA device; without them they skip, saying why.
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from vismem.core.errors import VismemError
from vismem.runtime.bundle import (
    APPLY_WRITE,
    INPUT_FIELDS_SINCE_7,
    MANIFEST,
    SCORE_FIELDS_SINCE_8,
    Bundle,
    graph_name,
    load_bundle,
)
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.inference import FeatureExtractor, feature_cosine, golden_images
from vismem.runtime.state import MemoryState
from vismem.tools.cli import main

FRAMES = 30
SEED = 2021


@pytest.fixture(scope="module")
def bundle(small_bundle: Path) -> Bundle:
    return load_bundle(small_bundle)


@pytest.fixture(scope="module")
def features(bundle: Bundle) -> np.ndarray:
    """The real feature sequence the export recorded (a pan over photos, with cuts)."""
    with np.load(bundle.path / "golden.npz") as golden:
        return golden["features"][:FRAMES]


def _engines(bundle: Bundle, lowering: str) -> tuple[MemoryEngine, MemoryEngine]:
    host = MemoryEngine(bundle, bundle.initial_state(), dft=lowering, resident="host")
    device = MemoryEngine(bundle, bundle.initial_state(), dft=lowering, resident="device")
    assert (host.residency, device.residency) == ("host", "device")
    return host, device


def _assert_same_state(first: MemoryState, second: MemoryState) -> None:
    np.testing.assert_array_equal(first.usage_complement, second.usage_complement)
    np.testing.assert_allclose(first.memory, second.memory, rtol=0, atol=1e-6)


def _assert_same_frames(host: MemoryEngine, device: MemoryEngine, features) -> None:
    for feature in features:
        expected, got = host.observe(feature), device.observe(feature)
        assert abs(got.score - expected.score) <= 1e-5
        np.testing.assert_array_equal(got.shifts, expected.shifts)
        np.testing.assert_allclose(got.written, expected.written, rtol=0, atol=1e-6)


@pytest.mark.parametrize("lowering", ["op", "matmul"])
def test_device_and_host_residency_compute_the_same_sequence(bundle, features, lowering) -> None:
    host, device = _engines(bundle, lowering)
    assert device.placement[graph_name(APPLY_WRITE, lowering)] == "all nodes on CPUExecutionProvider"
    _assert_same_frames(host, device, features)
    assert not np.array_equal(device.state().memory, bundle.initial_state().memory)  # it did learn
    _assert_same_state(host.state(), device.state())
    # The separate graphs (short-term learning's path) too.
    for feature in features[:5]:
        np.testing.assert_array_equal(device.write(feature), host.write(feature))
        assert device.read(feature).score == pytest.approx(host.read(feature).score, abs=1e-5)
    _assert_same_state(host.state(), device.state())


def test_reset_load_rates_and_checkpoints_in_device_residency(bundle, features) -> None:
    host, device = _engines(bundle, "matmul")
    _assert_same_frames(host, device, features[:10])
    checkpoint = device.state()  # mid-run, as the checkpointer takes it; the run goes on
    _assert_same_state(host.state(), checkpoint)
    for engine in (host, device):
        engine.reading_rate, engine.writing_rate = 3.0, 7.5
    _assert_same_frames(host, device, features[10:16])
    # Load a state from elsewhere: a perturbed copy of the checkpoint.
    rng = np.random.default_rng(SEED)
    other = MemoryState(
        checkpoint.memory + 0.01 * rng.standard_normal(checkpoint.memory.shape).astype(np.float32),
        usage_complement=checkpoint.usage_complement,
    )
    for engine in (host, device):
        engine.load(other)
    _assert_same_state(host.state(), device.state())
    _assert_same_frames(host, device, features[16:22])
    bound = dict(device._bound)
    for engine in (host, device):
        engine.reset()
    initial = bundle.initial_state()
    _assert_same_state(device.state(), initial)
    # A reset refills the buffers onnxruntime is bound to: the same OrtValues, no new ones.
    assert all(device._bound[name] is value for name, value in bound.items())
    assert (device.reading_rate, device.writing_rate) == (3.0, 7.5)  # the rates are kept
    _assert_same_frames(host, device, features[22:])
    _assert_same_state(host.state(), device.state())


def test_state_is_the_only_copy_of_the_memory_to_the_host(bundle, features, monkeypatch) -> None:
    """Every OrtValue turned into a numpy array is recorded (the real conversion still runs): over the
    frames none is a memory buffer; ``state()`` converts exactly the current buffers."""
    device = MemoryEngine(bundle, bundle.initial_state(), dft="matmul", resident="device")
    buffers = device._memory._buffers
    # The graphs are bound to the device buffers' fronts, not to host arrays.
    assert all(device._bound[name] is pair[0] for name, pair in buffers.items())
    assert not hasattr(device._memory, "resident")
    every_buffer = {value.data_ptr() for pair in buffers.values() for value in pair}
    assert len(every_buffer) == 2 * len(buffers)
    converted: list[int] = []
    to_numpy = ort.OrtValue.numpy

    def recording(value: ort.OrtValue) -> np.ndarray:
        converted.append(value.data_ptr())
        return to_numpy(value)

    monkeypatch.setattr(ort.OrtValue, "numpy", recording)
    fronts = set()
    for feature in features:
        device.observe(feature)
        device.read(feature)
        fronts.add(device._bound["memory_spectrum"].data_ptr())
    assert converted and not set(converted) & every_buffer
    assert len(fronts) == 2 and fronts <= every_buffer  # the state stays in its two buffers, swapped
    converted.clear()
    device.state()
    assert sorted(converted) == sorted(pair[0].data_ptr() for pair in buffers.values())


def test_a_load_failing_part_way_leaves_the_bound_memory_as_it_was(bundle, features, monkeypatch) -> None:
    """The third device buffer fails to allocate (device out of memory): the engine keeps its old
    buffers bound and its old memory, and runs on from them."""
    host, device = _engines(bundle, "matmul")
    _assert_same_frames(host, device, features[:5])
    before, bound, memory = device.state(), dict(device._bound), device._memory
    allocate = ort.OrtValue.ortvalue_from_shape_and_type
    calls = []

    def failing(*args, **kwargs):
        calls.append(args)
        if len(calls) == 3:
            raise RuntimeError("Failed to allocate memory for requested buffer")
        return allocate(*args, **kwargs)

    monkeypatch.setattr(ort.OrtValue, "ortvalue_from_shape_and_type", failing)
    with pytest.raises(RuntimeError, match="allocate"):
        device.load(bundle.initial_state())
    monkeypatch.undo()
    assert len(calls) == 3 and device._memory is memory
    assert all(device._bound[name] is value for name, value in bound.items())
    _assert_same_state(device.state(), before)
    _assert_same_frames(host, device, features[5:10])


def test_a_failing_apply_write_leaves_the_front_buffers_unchanged(bundle, features, monkeypatch) -> None:
    host, device = _engines(bundle, "matmul")
    _assert_same_frames(host, device, features[:5])
    before, fronts = device.state(), dict(device._bound)
    apply_session = device._sessions[APPLY_WRITE]

    def failing(binding) -> None:
        raise RuntimeError("apply_write failed on the device")

    monkeypatch.setattr(apply_session, "run_with_iobinding", failing)
    with pytest.raises(RuntimeError, match="apply_write failed"):
        device.observe(features[5])
    monkeypatch.undo()
    after = device.state()
    np.testing.assert_array_equal(after.memory, before.memory)
    np.testing.assert_array_equal(after.usage_complement, before.usage_complement)
    assert all(device._bound[name] is value for name, value in fronts.items())
    _assert_same_frames(host, device, features[5:10])  # the host never saw frame 5 either


def test_the_default_residency_and_a_bad_one(bundle) -> None:
    assert MemoryEngine(bundle, bundle.initial_state()).residency == "host"  # on the CPU provider
    assert MemoryEngine(bundle, bundle.initial_state(), resident="device").residency == "device"
    with pytest.raises(VismemError, match="unknown memory residency 'gpu'"):
        MemoryEngine(bundle, bundle.initial_state(), resident="gpu")


def _format_5_copy(source: Path, folder: Path) -> Path:
    """The bundle as format 5 wrote it: no apply_write graphs, no exposure or score border fields."""
    shutil.copytree(source, folder)
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["format_version"] = 5
    for key in INPUT_FIELDS_SINCE_7:
        del manifest["input"][key]
    for key in SCORE_FIELDS_SINCE_8:
        del manifest["memory"]["score"][key]
    for lowering in ("op", "matmul"):
        name = graph_name(APPLY_WRITE, lowering)
        file = manifest["graphs"].pop(name)["file"]
        del manifest["files"][file]
        (folder / file).unlink()
    (folder / MANIFEST).write_text(json.dumps(manifest))
    return folder


def test_a_format_5_bundle_loads_and_stays_host_resident_in_one_line(
    small_bundle: Path, tmp_path: Path, features, caplog
) -> None:
    old = load_bundle(_format_5_copy(small_bundle, tmp_path / "v5"))
    assert old.format_version == 5
    with caplog.at_level(logging.WARNING, logger="vismem.runtime.engine"):
        engine = MemoryEngine(old, old.initial_state(), dft="matmul", resident="device")
    assert engine.residency == "host"
    (line,) = [record.getMessage() for record in caplog.records]
    assert "apply_write_matmul" in line and "format 5" in line and "host RAM" in line and "\n" not in line
    current = MemoryEngine(load_bundle(small_bundle), old.initial_state(), dft="matmul", resident="device")
    _assert_same_frames(engine, current, features[:5])


# ------------------------------------------------------------------------------------- fp16


class _Perturbed:
    """A feature extractor whose features carry a fixed, seeded perturbation (what FP16 rounding does)."""

    def __init__(self, extractor: FeatureExtractor, scale: float) -> None:
        self.extractor, self.scale = extractor, scale
        self.noise = np.random.default_rng(SEED).standard_normal((1, *extractor.bundle.feature_shape))

    def encode(self, image: np.ndarray) -> np.ndarray:
        feature = self.extractor.encode(image)
        return (feature + self.scale * np.abs(feature).max() * self.noise).astype(np.float32)


def test_feature_cosine_against_numpy(bundle) -> None:
    extractor = FeatureExtractor(bundle)
    images = golden_images(bundle, 4)
    assert len({image.tobytes() for image in images}) == 4  # four different frames
    assert feature_cosine(extractor, FeatureExtractor(bundle), images) == pytest.approx(1.0, abs=1e-12)
    perturbed = _Perturbed(extractor, 0.05)
    expected = []
    for image in images:
        a = perturbed.encode(image).astype(np.float64).ravel()
        b = extractor.encode(image).astype(np.float64).ravel()
        expected.append(np.dot(a, b) / np.sqrt(np.dot(a, a) * np.dot(b, b)))
    got = feature_cosine(perturbed, extractor, images)
    assert got == pytest.approx(min(expected), abs=1e-12)
    assert 0.5 < got < 0.9999  # a real difference, well measured


def test_fp16_without_tensorrt_is_a_one_line_error(small_bundle: Path, bundle, capsys) -> None:
    if "TensorrtExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has TensorRT: --fp16 is allowed")
    with pytest.raises(VismemError, match="--fp16 .* needs --provider tensorrt"):
        FeatureExtractor(bundle, fp16=True)
    assert main(["check", "--bundle", str(small_bundle), "--fp16"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--fp16" in lines[0], lines


# -------------------------------------------------------------------------------------- GPU


def _no_cuda() -> str | None:
    """Why the GPU tests cannot run here, or None when CUDA works."""
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        return f"onnxruntime {ort.__version__} has no CUDAExecutionProvider (needs onnxruntime-gpu)"
    try:
        value = ort.OrtValue.ortvalue_from_numpy(np.arange(4, dtype=np.float32), "cuda", 0)
        if not np.array_equal(value.numpy(), np.arange(4, dtype=np.float32)):
            return "CUDA memory does not round-trip"
    except Exception as error:  # noqa: BLE001 - any failure means no usable device
        return f"no working CUDA device ({' '.join(str(error).split())[:120]})"
    return None


NO_CUDA = _no_cuda()
needs_cuda = pytest.mark.skipif(NO_CUDA is not None, reason=str(NO_CUDA))
GPU_PROVIDERS = [
    "cuda",
    pytest.param(
        "tensorrt",
        marks=pytest.mark.skipif(
            "TensorrtExecutionProvider" not in ort.get_available_providers(),
            reason="this onnxruntime has no TensorrtExecutionProvider",
        ),
    ),
]


def _gpu_name() -> str:
    try:
        names = subprocess.run(
            ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True, text=True
        )
        return names.stdout.strip().splitlines()[0]
    except (OSError, IndexError):
        return "unknown GPU"


@needs_cuda
@pytest.mark.parametrize("provider", GPU_PROVIDERS)
def test_gpu_matches_the_cpu_with_every_memory_node_on_the_device(bundle, features, provider) -> None:
    cpu = MemoryEngine(bundle, bundle.initial_state(), dft="matmul")
    gpu = MemoryEngine(bundle, bundle.initial_state(), [provider])
    name = gpu.providers[0]
    assert (gpu.lowering, gpu.residency) == ("matmul", "device")
    assert set(gpu.placement.values()) == {f"all nodes on {name}"}, gpu.placement
    for feature in features[:20]:
        expected, got = cpu.observe(feature), gpu.observe(feature)
        assert abs(got.score - expected.score) <= 1e-4
        np.testing.assert_array_equal(got.shifts, expected.shifts)
    np.testing.assert_allclose(gpu.state().memory, cpu.state().memory, rtol=0, atol=1e-4)


@needs_cuda
@pytest.mark.parametrize("provider", GPU_PROVIDERS)
def test_bench_on_the_gpu_reports_device_resident_memory(small_bundle: Path, provider, capsys) -> None:
    """``vismem bench --provider cuda --json`` runs, with the memory device-resident and every memory
    graph on the GPU provider (its timings are the benchmark's business, not this test's)."""
    args = ["bench", "--bundle", str(small_bundle), "--provider", provider, "--frames", "4", "--warmup", "1"]
    assert main([*args, "--learn-images", "0", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    name = result["providers"][0]
    assert name == {"cuda": "CUDAExecutionProvider", "tensorrt": "TensorrtExecutionProvider"}[provider]
    assert (result["resident"], result["dft"]) == ("device", "matmul")
    memory_graphs = {graph: where for graph, where in result["placement"].items() if graph != "encoder"}
    assert set(memory_graphs.values()) == {f"all nodes on {name}"}, result["placement"]
    assert result["frames_timed"] == 4 and result["stages_ms"]["online step"]["median"] > 0


@needs_cuda
@pytest.mark.skipif(
    "TensorrtExecutionProvider" not in ort.get_available_providers(),
    reason="this onnxruntime has no TensorrtExecutionProvider",
)
def test_tensorrt_fp16_encoder_stays_close_to_fp32(bundle) -> None:
    extractor = FeatureExtractor(bundle, ["tensorrt"], fp16=True)
    cosine = feature_cosine(extractor, FeatureExtractor(bundle), golden_images(bundle, 8))
    print(f"\n{_gpu_name()}: fp16 encoder: feature cosine {cosine:.4f} vs fp32 over 8 frames")
    assert cosine > 0.99
