"""Per-stage latency of a bundle in onnxruntime: preprocess, encoder, memory read, write, fused step.

``vismem bench --bundle DIR [--threads 2] [--frames 200]`` runs the online loop's stages on
real-looking input (a pan over a photo, or the frames of ``--source``) and prints median, p90
and p99 per stage, as JSON with ``--json``. Torch-free: it measures what the drone runs.
``read``/``write`` are the separate graphs (short-term learning uses them); ``step`` is the
fused read-score-write graph the online loop runs. Each frame is written twice (by ``write``
and by ``step``), which changes what is timed only through the memory's contents.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import onnxruntime as ort

from vismem.runtime.bundle import load_bundle
from vismem.runtime.engine import EncoderEngine, MemoryEngine
from vismem.runtime.errors import VismemError
from vismem.runtime.preprocess import Preprocessor


def synthetic_frames(count: int, width: int = 640, height: int = 360, seed: int = 0) -> list[np.ndarray]:
    """A textured scene panned sideways: frames differ like real footage, without needing media."""
    rng = np.random.default_rng(seed)
    scene = rng.integers(0, 255, size=(height // 8, (width + 4 * count) // 8, 3), dtype=np.uint8)
    import cv2

    scene = cv2.resize(scene, (scene.shape[1] * 8, height), interpolation=cv2.INTER_CUBIC)
    return [np.ascontiguousarray(scene[:, 4 * i : 4 * i + width]) for i in range(count)]


def percentiles(samples_ms: list[float]) -> dict[str, float]:
    values = np.asarray(samples_ms)
    return {
        "median": float(np.median(values)),
        "p90": float(np.percentile(values, 90)),
        "p99": float(np.percentile(values, 99)),
        "mean": float(values.mean()),
    }


def benchmark(bundle_dir: str, frames: list[np.ndarray], threads: int, warmup: int = 10, providers=None) -> dict:
    """Time each stage over ``frames`` (after ``warmup`` frames); returns the stats and the setup."""
    bundle = load_bundle(bundle_dir)
    preprocess = Preprocessor(bundle.input)
    encoder = EncoderEngine(bundle, providers, threads)
    memory = MemoryEngine(bundle, bundle.initial_state(), providers, threads)
    stages: dict[str, list[float]] = {"preprocess": [], "encoder": [], "read": [], "write": [], "read+write": [], "step": []}
    for index, frame in enumerate(frames):
        start = time.perf_counter()
        image = preprocess(frame)
        prepared = time.perf_counter()
        feature = encoder(image)
        encoded = time.perf_counter()
        memory.read(feature)
        read = time.perf_counter()
        memory.write(feature)
        written = time.perf_counter()
        memory.observe(feature)
        stepped = time.perf_counter()
        if index >= warmup:
            stages["preprocess"].append(1e3 * (prepared - start))
            stages["encoder"].append(1e3 * (encoded - prepared))
            stages["read"].append(1e3 * (read - encoded))
            stages["write"].append(1e3 * (written - read))
            stages["read+write"].append(1e3 * (written - encoded))
            stages["step"].append(1e3 * (stepped - written))
    return {
        "bundle": str(bundle_dir),
        "backbone": bundle.manifest["backbone"]["name"],
        "input": f"{bundle.input.width}x{bundle.input.height}",
        "feature_shape": list(bundle.feature_shape),
        "memory_size": bundle.memory.size,
        "threads": threads,
        "providers": memory.providers,
        "frames_timed": len(frames) - warmup,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, onnxruntime {ort.__version__}",
        "stages_ms": {name: percentiles(samples) for name, samples in stages.items()},
    }


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Benchmark a bundle and print the per-stage table."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", required=True, help="bundle folder written by 'vismem export'")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default 2)")
    parser.add_argument("--frames", type=int, default=200, help="frames to time (default 200)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed frames first (default 10)")
    parser.add_argument("--provider", action="append", help="execution provider: cpu (default), cuda, tensorrt")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.warmup < 0:
        raise VismemError("--frames must be >= 1 and --warmup >= 0")
    result = benchmark(args.bundle, synthetic_frames(args.frames + args.warmup), args.threads, args.warmup, args.provider)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"{result['backbone']} {result['input']} -> feature {tuple(result['feature_shape'])}, N={result['memory_size']}, "
        f"{result['threads']} threads, {result['providers'][0]}, {result['frames_timed']} frames"
    )
    print(f"machine: {result['machine']}")
    print(f"{'stage':12s} {'median':>8s} {'p90':>8s} {'p99':>8s}  (ms)")
    for name, stats in result["stages_ms"].items():
        print(f"{name:12s} {stats['median']:8.2f} {stats['p90']:8.2f} {stats['p99']:8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
