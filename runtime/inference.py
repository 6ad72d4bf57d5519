"""Camera frame -> encoder feature: the one seam every caller goes through (load, preprocess, encode).

The online loop, short-term learning, the golden records, the benchmarks, the evaluation and the
export's parity and INT8 checks all turn frames into features the same way: the bundle's
preprocessing (``runtime/preprocess.py``), then its frozen encoder graph in onnxruntime. The two
steps stay separately callable so the loop can time them apart (``preprocess_ms``, ``encoder_ms``).

On TensorRT the encoder can run in FP16 (``fp16=True``, TensorRT's ``trt_fp16_enable``); how far its
features are from the FP32 encoder's is measured at start (``fp16_cosine_line``).
"""

from __future__ import annotations

import numpy as np

from vismem.core.errors import BundleError, VismemError
from vismem.runtime.bundle import GOLDEN, Bundle
from vismem.runtime.engine import FP16_OPTIONS, check_graph, open_placed_session, resolve_providers
from vismem.runtime.preprocess import Preprocessor


class FeatureExtractor:
    """A bundle's preprocessing and encoder graph: BGR uint8 frame -> feature (1, C, h, w) float32.

    ``int8=True`` runs the bundle's optional INT8 encoder (``vismem export --int8``) instead;
    ``fp16=True`` builds the TensorRT engine of the encoder in FP16 (TensorRT provider only: else a
    one-line VismemError, since nothing else would run it in FP16).
    ``preprocess`` fills one reused buffer (the per-frame path allocates nothing large);
    ``encode`` and ``extract`` return a new feature array each call, the caller's to keep.
    """

    def __init__(
        self,
        bundle: Bundle,
        providers: list[str] | None = None,
        threads: int | None = None,
        int8: bool = False,
        fp16: bool = False,
    ) -> None:
        self.bundle = bundle
        self.providers = resolve_providers(providers)
        if fp16 and self.providers[0] != "TensorrtExecutionProvider":
            raise VismemError(
                "--fp16 runs the encoder in FP16 on TensorRT: it needs --provider tensorrt and an "
                "onnxruntime with TensorrtExecutionProvider "
                f"(this run's first provider is {self.providers[0]})"
            )
        self.fp16 = fp16
        self.preprocessor = Preprocessor(bundle.input)
        graph = "encoder_int8" if int8 else "encoder"
        if not bundle.has_graph(graph):
            raise BundleError(
                f"{bundle.path}: has no INT8 encoder; export it with 'vismem export --int8 --calibration SRC'"
            )
        options = FP16_OPTIONS if fp16 else None
        placed = open_placed_session(bundle.graph_path(graph), self.providers, threads, options)
        self.session, self.placement = placed.session, placed.placement  # where its nodes run
        check_graph(bundle, graph, self.session)  # image (1, 3, H, W) -> feature (1, C, h, w), float32

    def preprocess(self, image_bgr: np.ndarray) -> np.ndarray:
        """The encoder input (1, 3, H, W) float32 of one frame, in a buffer the next call overwrites.

        Encode it before preprocessing the next frame, or ``.copy()`` it to keep several.
        """
        return self.preprocessor(image_bgr)

    def encode(self, image: np.ndarray) -> np.ndarray:
        """The feature (1, C, h, w) float32 of a preprocessed image (1, 3, H, W): a new array."""
        return self.session.run(["feature"], {"image": image})[0]

    def extract(self, image_bgr: np.ndarray) -> np.ndarray:
        """The feature (1, C, h, w) float32 of one BGR uint8 frame (H, W, 3): a new array."""
        return self.encode(self.preprocess(image_bgr))

    __call__ = extract


def feature_cosine(test: FeatureExtractor, reference: FeatureExtractor, images: list[np.ndarray]) -> float:
    """The smallest cosine, over preprocessed images (1, 3, H, W), between the features of two encoders
    (an FP16 one and the FP32 one), taken in float64."""
    worst = 1.0
    for image in images:
        got = test.encode(image).astype(np.float64).ravel()
        expected = reference.encode(image).astype(np.float64).ravel()
        scale = np.linalg.norm(got) * np.linalg.norm(expected)
        worst = min(worst, float(got @ expected / scale) if scale > 0 else 0.0)
    return worst


def golden_images(bundle: Bundle, count: int) -> list[np.ndarray]:
    """``count`` encoder inputs from the bundle's golden image (the real frame it recorded): the image
    and its copies rolled sideways by multiples of 1/count of its width."""
    path = bundle.path / GOLDEN
    try:
        with np.load(path, allow_pickle=False) as archive:
            image = archive["image"]
    except (OSError, KeyError, ValueError) as error:
        raise BundleError(f"{path}: unreadable golden image ({error})") from None
    width = image.shape[-1]
    return [np.ascontiguousarray(np.roll(image, index * width // count, axis=-1)) for index in range(count)]


def fp16_cosine_line(extractor: FeatureExtractor, threads: int | None = None, frames: int = 8) -> str:
    """'fp16 encoder: feature cosine 0.9998 vs fp32 over 8 frames': the FP16 encoder against the FP32
    encoder on the CPU provider, on the bundle's golden frames."""
    reference = FeatureExtractor(extractor.bundle, ["cpu"], threads)
    cosine = feature_cosine(extractor, reference, golden_images(extractor.bundle, frames))
    return f"fp16 encoder: feature cosine {cosine:.4f} vs fp32 over {frames} frames"
