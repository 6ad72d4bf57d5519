"""``vismem bench``: every stage, the memory footprint, learning throughput and --compare."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from vismem.runtime.bundle import load_bundle
from vismem.runtime.inference import FeatureExtractor
from vismem.tools import bench
from vismem.tools.cli import main

EXPECTED_STAGES = {
    "decode",
    "preprocess",
    "encoder",
    "read",
    "write",
    "read+write",
    "step",
    "score",
    "online step",
    "mavlink",
    "total",
}


def _bench_json(capsys, *args: str) -> dict:
    assert main(["bench", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_bench_json_has_every_stage(small_bundle, capsys) -> None:
    result = _bench_json(
        capsys,
        "--bundle",
        str(small_bundle),
        "--frames",
        "4",
        "--warmup",
        "1",
        "--learn-images",
        "3",
        "--learn-epochs",
        "1",
        "--threads",
        "1",
    )
    assert set(result["stages_ms"]) == EXPECTED_STAGES
    for name, stats in result["stages_ms"].items():
        assert stats is not None, f"{name}: {result['mavlink_note']}"
        assert {"median", "p90", "p99"} <= set(stats) and stats["median"] >= 0
    assert result["frames_timed"] == 4 and result["warmup"] == 1 and result["threads"] == 1
    assert result["providers"][-1] == "CPUExecutionProvider"
    assert result["memory_size"] == 20 and result["feature_shape"] == [320, 4, 4]
    assert result["memory_footprint"]["after_loop"]["peak_rss_mib"] > 10
    learning = result["learning"]
    assert learning["images"] == 3 and learning["epochs"] == 1 and learning["learn_images_per_s"] > 0
    assert "compare" not in result


def test_bench_table_on_synthetic_frames(small_bundle, capsys) -> None:
    assert (
        main(
            [
                "bench",
                "--bundle",
                str(small_bundle),
                "--frames",
                "3",
                "--warmup",
                "0",
                "--source",
                "synthetic",
                "--learn-images",
                "0",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    for name in EXPECTED_STAGES:
        assert any(line.startswith(name + " ") for line in out.splitlines()), name
    assert "machine:" in out and "threads" in out and "CPUExecutionProvider" in out
    assert "RSS" in out and "short-term learning" not in out


def test_bench_compare(small_bundle, capsys) -> None:
    pytest.importorskip("torch")
    result = _bench_json(
        capsys,
        "--bundle",
        str(small_bundle),
        "--frames",
        "3",
        "--warmup",
        "1",
        "--source",
        "synthetic",
        "--learn-images",
        "0",
        "--compare",
    )
    compare = result["compare"]
    assert set(compare["ratio"]) == {"preprocess", "encoder", "step", "online step"}
    assert all(ratio > 0 for ratio in compare["ratio"].values())
    assert compare["stages_ms"]["online step"]["median"] > 0


def test_profile_runs_each_frame_not_the_last_one_over_and_over(small_bundle) -> None:
    images, features = bench.profile_inputs(load_bundle(small_bundle), 3, 1, "synthetic")
    assert len(images) == len(features) == 3
    for earlier, later in ((images[0], images[1]), (images[1], images[2]), (features[0], features[2])):
        assert not np.shares_memory(earlier, later) and not np.array_equal(earlier, later)
    feed = bench.FrameFeed("synthetic", 3)
    extractor = FeatureExtractor(load_bundle(small_bundle), threads=1)
    for (frame, _), image, feature in zip(feed, images, features):  # each input is its own frame's
        np.testing.assert_array_equal(extractor.preprocess(frame), image)
        np.testing.assert_array_equal(extractor.encode(image), feature)


def test_bench_stays_torch_free() -> None:
    code = (
        "import sys, vismem.tools.bench; "
        "assert not any(m == 'torch' or m.startswith('torch.') for m in sys.modules), 'bench imported torch'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_compare_without_torch_is_one_line(monkeypatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_torch(name, *args, **kwargs):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_torch)
    with pytest.raises(bench.VismemError, match="--compare needs torch"):
        bench._torch()


def _short_bench(capsys, small_bundle, *args: str) -> dict:
    return _bench_json(
        capsys,
        "--bundle",
        str(small_bundle),
        "--frames",
        "3",
        "--warmup",
        "1",
        "--source",
        "synthetic",
        "--learn-images",
        "2",
        "--learn-epochs",
        "1",
        *args,
    )


def test_bench_times_the_device_resident_memory_it_is_asked_for(small_bundle, capsys) -> None:
    """--resident device on the CPU: the loop's own engine keeps the memory in onnxruntime's buffers and
    runs apply_write, which the placement lists; every stage has its rows."""
    result = _short_bench(capsys, small_bundle, "--resident", "device", "--dft", "matmul")
    assert result["resident"] == "device" and result["dft"] == "matmul"
    assert result["placement"]["apply_write_matmul"] == "all nodes on CPUExecutionProvider"
    assert all(result["stages_ms"][name]["median"] > 0 for name in ("step", "online step", "read+write"))
    assert result["learning"]["learn_images_per_s"] > 0
    assert _short_bench(capsys, small_bundle)["resident"] == "host"  # the CPU provider's default


def test_bench_with_a_gpu_provider(small_bundle, capsys) -> None:
    """--provider cuda: on a GPU the rows are CUDA's with the memory on the device; without one the
    provider is skipped with a warning and the rows are the CPU's."""
    import onnxruntime as ort

    result = _short_bench(capsys, small_bundle, "--provider", "cuda")
    assert result["stages_ms"]["online step"]["median"] > 0
    if "CUDAExecutionProvider" in ort.get_available_providers():
        assert result["providers"][0] == "CUDAExecutionProvider"
        assert (result["dft"], result["resident"]) == ("matmul", "device")
    else:
        assert result["providers"] == ["CPUExecutionProvider"]
        assert (result["dft"], result["resident"]) == ("op", "host")


def test_bench_fp16_without_tensorrt_is_one_line(small_bundle, capsys) -> None:
    import onnxruntime as ort

    if "TensorrtExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has TensorRT")
    argv = ["bench", "--bundle", str(small_bundle), "--frames", "1", "--source", "synthetic", "--fp16"]
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "needs --provider tensorrt" in lines[0], lines
