"""The frame-to-feature seam: the bundle's preprocessing, then its encoder, in one FeatureExtractor."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from vismem.core.errors import BundleError, VismemError
from vismem.runtime.bundle import MAX_EXPOSURE_GAIN, Bundle, load_bundle
from vismem.runtime.inference import FeatureExtractor


@pytest.fixture(scope="module")
def extractor(small_bundle) -> FeatureExtractor:
    return FeatureExtractor(load_bundle(small_bundle), threads=1)


def _frames(count: int, shape=(90, 160, 3)) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(count)]


@pytest.mark.parametrize(
    ("exposure", "brightness"), [("frame_mean", 1.0), ("frame_mean", 0.3), ("none", 1.0)]
)
def test_preprocess_is_the_manifest_normalisation_into_one_reused_buffer(
    extractor: FeatureExtractor, exposure: str, brightness: float
) -> None:
    assert extractor.bundle.input.exposure == "frame_mean"  # what an export writes
    extractor = FeatureExtractor(_with_exposure(extractor.bundle, exposure), threads=1)
    spec = extractor.bundle.input
    frame = (_frames(1)[0] * brightness).astype(np.uint8)  # 0.3: brightened past white (not clipped)
    got = extractor.preprocess(frame)
    resized = cv2.resize(frame, (spec.width, spec.height), interpolation=getattr(cv2, spec.resize))
    if spec.channel_order == "RGB":
        resized = resized[:, :, ::-1]
    if exposure == "frame_mean":  # the mean pixel to the target
        resized = resized * (spec.exposure_target * 255.0 / resized.mean())
    expected = ((resized / 255.0 - np.asarray(spec.mean)) / np.asarray(spec.std)).transpose(2, 0, 1)[None]
    assert got.shape == (1, 3, spec.height, spec.width) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-5)
    assert extractor.preprocess(_frames(2)[1]) is got  # the per-frame path allocates no new input


def _scene(shape=(120, 160, 3)) -> np.ndarray:
    """A real photo (scikit-image's coffee) at a camera's size, BGR uint8, mean pixel ~ 0.4."""
    from skimage import data

    return np.ascontiguousarray(
        cv2.resize(data.coffee(), shape[1::-1], interpolation=cv2.INTER_AREA)[:, :, ::-1]
    )


@pytest.mark.parametrize("gain", [0.5, 0.7])
def test_frame_mean_exposure_makes_a_camera_gain_change_no_change_to_the_feature(
    extractor: FeatureExtractor, gain: float
) -> None:
    frame = _scene()
    darker = (frame * gain + 0.5).astype(np.uint8)  # a camera gain below 1 clips nothing
    same = _cosine(extractor(frame), extractor(darker))
    camera = FeatureExtractor(_with_exposure(extractor.bundle, "none"), threads=1)
    moved = _cosine(camera(frame), camera(darker))
    assert same > 0.995, same  # only the darker frame's uint8 rounding differs
    assert moved < same - 0.005, (moved, same)  # the camera's own exposure moves the feature


def test_frame_mean_exposure_leaves_a_black_frame_black_and_finite(extractor: FeatureExtractor) -> None:
    spec = extractor.bundle.input
    black = np.zeros((90, 160, 3), np.uint8)
    np.testing.assert_allclose(extractor.preprocess(black)[0, :, 0, 0], -np.asarray(spec.mean) / spec.std)
    dim = np.full((90, 160, 3), 10, np.uint8)  # gain capped at MAX_EXPOSURE_GAIN, not 0.45 * 255 / 10
    expected = (10 * MAX_EXPOSURE_GAIN / 255.0 - np.asarray(spec.mean)) / np.asarray(spec.std)
    np.testing.assert_allclose(extractor.preprocess(dim)[0, :, 0, 0], expected, rtol=1e-5)
    assert np.isfinite(extractor.extract(black)).all()


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(np.float64).ravel(), b.astype(np.float64).ravel()
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def _with_exposure(bundle: Bundle, exposure: str) -> Bundle:
    return dataclasses.replace(bundle, input=dataclasses.replace(bundle.input, exposure=exposure))


def test_extract_gives_each_frame_a_feature_of_its_own(extractor: FeatureExtractor) -> None:
    frames = _frames(3)
    features = [extractor.extract(frame) for frame in frames]
    shape = (1, *extractor.bundle.feature_shape)
    assert all(feature.shape == shape and feature.dtype == np.float32 for feature in features)
    assert not np.array_equal(features[0], features[1]) and not np.array_equal(features[1], features[2])
    for frame, feature in zip(frames, features):  # later frames did not overwrite earlier features
        np.testing.assert_array_equal(extractor(frame), feature)
        np.testing.assert_array_equal(extractor.encode(extractor.preprocess(frame)), feature)
    assert not np.shares_memory(features[0], features[1])


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((40, 50), np.uint8),
        np.zeros((40, 50, 4), np.uint8),
        np.zeros((40, 50, 3), np.float32),
        np.zeros((0, 50, 3), np.uint8),
    ],
)
def test_frames_are_bgr_uint8_by_contract(extractor: FeatureExtractor, image: np.ndarray) -> None:
    with pytest.raises(VismemError) as info:
        extractor.extract(image)
    message = str(info.value)
    assert "BGR uint8 (H, W, 3)" in message and str(image.shape) in message and "\n" not in message


def test_a_bundle_without_an_int8_encoder_says_how_to_get_one(small_bundle) -> None:
    with pytest.raises(BundleError, match="has no INT8 encoder.*--int8"):
        FeatureExtractor(load_bundle(small_bundle), int8=True)
