"""Camera frame -> encoder input, exactly as the bundle's manifest says (docs/design.md section 4)."""

from __future__ import annotations

import cv2
import numpy as np

from vismem.core.errors import VismemError
from vismem.runtime.bundle import EXPOSURE_MODES, MAX_EXPOSURE_GAIN, InputSpec


def exposure_gain(resized: np.ndarray, spec: InputSpec) -> float:
    """The one gain ``spec.exposure`` applies to a resized uint8 frame: 1 for ``none``; for
    ``frame_mean`` the gain that brings the frame's mean pixel to ``spec.exposure_target``, within
    [1 / MAX_EXPOSURE_GAIN, MAX_EXPOSURE_GAIN] (a black frame is not amplified into noise).
    Pixels the gain takes above 255 are kept, not clipped at white: clipping them lost a thing and
    added false events on the tune sequences (docs/results.md section 4)."""
    if spec.exposure != "frame_mean":
        return 1.0
    mean = float(np.mean(cv2.mean(resized)[:3]))  # over all pixels and channels, on 0..255
    gain = spec.exposure_target * 255.0 / max(mean, 1e-6)
    return min(max(gain, 1.0 / MAX_EXPOSURE_GAIN), MAX_EXPOSURE_GAIN)


class Preprocessor:
    """BGR uint8 frame (H, W, 3) -> (1, 3, H, W) float32: resize, channel order, exposure gain, /255,
    (x - mean) / std.

    The exposure gain (``exposure_gain``) folds into the per-channel scale, so it costs one mean of
    the resized frame. Holds its output buffer, so the per-frame path allocates nothing large.
    """

    def __init__(self, spec: InputSpec) -> None:
        self.spec = spec
        try:
            self.interpolation = int(getattr(cv2, spec.resize))
        except AttributeError:
            raise VismemError(
                f"unknown resize method {spec.resize!r} in the bundle manifest (an OpenCV INTER_* name)"
            ) from None
        # (x / 255 - mean) / std == x * scale + offset, per channel.
        std = np.asarray(spec.std, dtype=np.float32)
        self.scale = (1.0 / (255.0 * std)).astype(np.float32)
        self.offset = (-np.asarray(spec.mean, dtype=np.float32) / std).astype(np.float32)
        if spec.exposure not in EXPOSURE_MODES:
            raise VismemError(
                f"unknown exposure mode {spec.exposure!r} in the bundle manifest "
                f"(one of {', '.join(EXPOSURE_MODES)})"
            )
        self.output = np.empty((1, 3, spec.height, spec.width), dtype=np.float32)

    def __call__(self, frame_bgr: np.ndarray) -> np.ndarray:
        """The encoder input for one frame (the same buffer each call: copy it to keep it).

        The frame is BGR uint8 (H, W, 3), as every source hands it over (``core.sources.to_bgr``
        converts grey, BGRA and 16-bit images once, where they are decoded).
        """
        shape, dtype = frame_bgr.shape, frame_bgr.dtype
        if dtype != np.uint8 or len(shape) != 3 or shape[2] != 3 or not frame_bgr.size:
            raise VismemError(
                f"a frame must be BGR uint8 (H, W, 3), got {dtype} {shape}; "
                "convert it with vismem.core.sources.to_bgr"
            )
        resized = cv2.resize(frame_bgr, (self.spec.width, self.spec.height), interpolation=self.interpolation)
        if self.spec.channel_order == "RGB":
            resized = cv2.cvtColor(resized, cv2.COLOR_BGR2RGB)
        scale = self.scale * np.float32(exposure_gain(resized, self.spec))
        for channel in range(3):
            np.multiply(resized[:, :, channel], scale[channel], out=self.output[0, channel], casting="unsafe")
            self.output[0, channel] += self.offset[channel]
        return self.output
