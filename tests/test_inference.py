"""The frame-to-feature seam: the bundle's preprocessing, then its encoder, in one FeatureExtractor."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vismem.core.errors import BundleError, VismemError
from vismem.runtime.bundle import load_bundle
from vismem.runtime.inference import FeatureExtractor


@pytest.fixture(scope="module")
def extractor(small_bundle) -> FeatureExtractor:
    return FeatureExtractor(load_bundle(small_bundle), threads=1)


def _frames(count: int, shape=(90, 160, 3)) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(count)]


def test_preprocess_is_the_manifest_normalisation_into_one_reused_buffer(extractor: FeatureExtractor) -> None:
    spec = extractor.bundle.input
    frame = _frames(1)[0]
    got = extractor.preprocess(frame)
    resized = cv2.resize(frame, (spec.width, spec.height), interpolation=getattr(cv2, spec.resize))
    if spec.channel_order == "RGB":
        resized = resized[:, :, ::-1]
    expected = ((resized / 255.0 - np.asarray(spec.mean)) / np.asarray(spec.std)).transpose(2, 0, 1)[None]
    assert got.shape == (1, 3, spec.height, spec.width) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-5)
    assert extractor.preprocess(_frames(2)[1]) is got  # the per-frame path allocates no new input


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
