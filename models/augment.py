"""Augmentation for robot footage: random resized crop, flips, motion blur, brightness.

Every draw comes from the generator the caller passes (the dataset seeds one per sample from
(seed, epoch, index)), so a run is reproducible whatever the number of loader workers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

#: Crops keep an aspect ratio within this factor of the frame's own (3:4 .. 4:3).
ASPECT_RANGE = (3 / 4, 4 / 3)
#: Tries at drawing a crop that fits in the frame before the whole frame is kept.
CROP_ATTEMPTS = 10
#: The longest motion-blur streak, as a share of the input's longer side.
MAX_BLUR_SHARE = 0.06


def resize_frame(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """What the runtime does to a frame: the whole image to width x height (INTER_AREA when shrinking)."""
    if image.shape[1] == width and image.shape[0] == height:
        return image
    shrinking = image.shape[1] >= width and image.shape[0] >= height
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


def motion_kernel(length: int, angle: float) -> np.ndarray:
    """A ``length`` x ``length`` kernel averaging along a line at ``angle`` (radians) through its centre."""
    kernel = np.zeros((length, length), np.float32)
    centre = (length - 1) / 2
    dx, dy = math.cos(angle) * centre, math.sin(angle) * centre
    cv2.line(
        kernel, (round(centre - dx), round(centre - dy)), (round(centre + dx), round(centre + dy)), 1.0, 1
    )
    return kernel / max(kernel.sum(), 1.0)


@dataclass(frozen=True)
class Augment:
    """Robot-footage augmentation; the settings are ``TrainConfig``'s fields of the same names.

    The crop keeps between ``crop_scale`` and all of the frame's area with an aspect ratio
    within 3:4..4:3 of the frame's own, then is resized to the input size the way the runtime
    resizes a whole frame (so the aspect distortion at deploy time is seen in training).
    Flips and blur happen with the probabilities ``hflip``, ``vflip`` and ``blur``; the
    brightness gain is drawn from exp(+-``brightness``).
    """

    crop_scale: float
    hflip: float
    vflip: float
    blur: float
    brightness: float

    def __call__(self, image: np.ndarray, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        image = resize_frame(self._random_crop(image, rng), width, height)
        if rng.random() < self.hflip:
            image = image[:, ::-1]
        if rng.random() < self.vflip:
            image = image[::-1]
        if rng.random() < self.blur:
            image = self._motion_blur(image, rng, max(width, height))
        if self.brightness > 0:
            gain = math.exp(rng.uniform(-self.brightness, self.brightness))
            image = cv2.convertScaleAbs(np.ascontiguousarray(image), alpha=gain, beta=0.0)
        return image

    def _random_crop(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        h0, w0 = image.shape[:2]
        low, high = math.log(ASPECT_RANGE[0]), math.log(ASPECT_RANGE[1])
        for _ in range(CROP_ATTEMPTS):
            area = h0 * w0 * rng.uniform(self.crop_scale, 1.0)
            ratio = (w0 / h0) * math.exp(rng.uniform(low, high))
            cw, ch = int(round(math.sqrt(area * ratio))), int(round(math.sqrt(area / ratio)))
            if 0 < cw <= w0 and 0 < ch <= h0:
                x, y = int(rng.integers(0, w0 - cw + 1)), int(rng.integers(0, h0 - ch + 1))
                return image[y : y + ch, x : x + cw]
        return image

    @staticmethod
    def _motion_blur(image: np.ndarray, rng: np.random.Generator, side: int) -> np.ndarray:
        longest = max(3, int(round(MAX_BLUR_SHARE * side)))
        length = int(rng.integers(3, longest + 1)) | 1  # odd: the streak has a centre pixel
        kernel = motion_kernel(length, rng.uniform(0, math.pi))
        return cv2.filter2D(np.ascontiguousarray(image), -1, kernel)
