"""Camera frame -> encoder feature: the one seam every caller goes through (load, preprocess, encode).

The online loop, short-term learning, the golden records, the benchmarks, the evaluation and the
export's parity and INT8 checks all turn frames into features the same way: the bundle's
preprocessing (``runtime/preprocess.py``), then its frozen encoder graph in onnxruntime. The two
steps stay separately callable so the loop can time them apart (``preprocess_ms``, ``encoder_ms``).
"""

from __future__ import annotations

import numpy as np

from vismem.core.errors import BundleError
from vismem.runtime.bundle import Bundle
from vismem.runtime.engine import check_graph, open_placed_session, resolve_providers
from vismem.runtime.preprocess import Preprocessor


class FeatureExtractor:
    """A bundle's preprocessing and encoder graph: BGR uint8 frame -> feature (1, C, h, w) float32.

    ``int8=True`` runs the bundle's optional INT8 encoder (``vismem export --int8``) instead.
    ``preprocess`` fills one reused buffer (the per-frame path allocates nothing large);
    ``encode`` and ``extract`` return a new feature array each call, the caller's to keep.
    """

    def __init__(
        self,
        bundle: Bundle,
        providers: list[str] | None = None,
        threads: int | None = None,
        int8: bool = False,
    ) -> None:
        self.bundle = bundle
        self.providers = resolve_providers(providers)
        self.preprocessor = Preprocessor(bundle.input)
        graph = "encoder_int8" if int8 else "encoder"
        if not bundle.has_graph(graph):
            raise BundleError(
                f"{bundle.path}: has no INT8 encoder; export it with 'vismem export --int8 --calibration SRC'"
            )
        placed = open_placed_session(bundle.graph_path(graph), self.providers, threads)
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
