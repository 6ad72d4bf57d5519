"""Optional INT8 encoder: onnxruntime static quantization (QDQ), calibrated on the user's frames.

Never the default: on x86 without VNNI it gave no speed-up (docs/design.md section 3); on ARM or a
Jetson it may. The report says what it bought on this machine - median latency of both
encoders and the cosine between their features - so the user can decide with numbers.
"""

from __future__ import annotations

import multiprocessing
import time
from pathlib import Path

import numpy as np
from onnxruntime.quantization import (
    CalibrationDataReader,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process

from vismem.core.errors import VismemError
from vismem.runtime.bundle import Bundle
from vismem.runtime.engine import open_session
from vismem.runtime.inference import FeatureExtractor


class _FrameReader(CalibrationDataReader):
    """Feeds preprocessed calibration frames to the quantizer, one at a time."""

    def __init__(self, images: list[np.ndarray]) -> None:
        self._images = iter(images)

    def get_next(self) -> dict[str, np.ndarray] | None:
        image = next(self._images, None)
        return None if image is None else {"image": image}


def _quantize_in_child(source: str, target: str, calibration: list[np.ndarray]) -> str | None:
    """Static QDQ quantization (per-channel INT8 weights, UINT8 activations); an error message or None."""
    prepared = Path(target).with_suffix(".prep.onnx")
    try:
        quant_pre_process(source, str(prepared), skip_symbolic_shape=True)
        quantize_static(
            str(prepared),
            target,
            _FrameReader(calibration),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
        )
    except Exception as error:  # onnxruntime.quantization raises assorted types
        return " ".join(str(error).split())[:300]
    finally:
        prepared.unlink(missing_ok=True)
    return None


def _median_ms(session, image: np.ndarray, runs: int = 30) -> float:
    for _ in range(3):
        session.run(None, {"image": image})
    samples = []
    for _ in range(runs):
        start = time.perf_counter()
        session.run(None, {"image": image})
        samples.append(1e3 * (time.perf_counter() - start))
    return float(np.median(samples))


def quantize_encoder(
    bundle: Bundle, out_path: Path, frames_bgr: list[np.ndarray], threads: int | None = 2
) -> dict:
    """Write an INT8 copy of the bundle's encoder; returns speed and feature-agreement numbers."""
    if len(frames_bgr) < 2:
        raise VismemError("INT8 calibration needs at least 2 frames")
    fp32 = FeatureExtractor(bundle, ["cpu"], threads)
    images = [fp32.preprocess(frame).copy() for frame in frames_bgr]  # the buffer is reused
    held_out = images[1::4] or images[-1:]
    calibration = [image for index, image in enumerate(images) if index % 4 != 1] or images
    # The quantizer opens onnxruntime sessions of its own, which cannot be created once the
    # process uses onnxruntime's global thread pool (vismem.runtime.engine): a fresh interpreter.
    context = multiprocessing.get_context("spawn")
    with context.Pool(1) as pool:
        failure = pool.apply(
            _quantize_in_child, (str(bundle.graph_path("encoder")), str(out_path), calibration)
        )
    if failure:
        raise VismemError(f"INT8 quantization of {bundle.graph_path('encoder')} failed: {failure}")
    int8 = open_session(out_path, fp32.providers, threads)
    cosines = []
    for image in held_out:
        a = fp32.encode(image).ravel()
        b = int8.run(None, {"image": image})[0].ravel()
        cosines.append(float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-30)))
    return {
        "calibration_frames": len(calibration),
        "held_out_frames": len(held_out),
        "feature_cosine_min": min(cosines),
        "feature_cosine_mean": float(np.mean(cosines)),
        "fp32_median_ms": _median_ms(fp32.session, images[0]),
        "int8_median_ms": _median_ms(int8, images[0]),
        "threads": threads,
        "note": "not used by default; 'vismem run --int8' picks it",
    }
