"""Free-running float32 graphs against the float64 oracle on real clips (the conditioning targets).

The numbers: ``pytest tests/test_conditioning.py -s`` prints one line per clip.
The graphs run exactly as ``vismem run`` does (``MemoryEngine.observe``, fused step) from the
bundle's initial memory; the oracle (``memory_oracle.FourierOracleMemory``, float64) steps the
paper's equations on the same encoder features from the same initial memory. Neither is ever
re-synchronised to the other.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from media import sample_video
from memory_oracle import FourierOracleMemory, density
from platforms import opencv_doc_clip

from vismem.core.sources import VideoFileSource
from vismem.runtime.bundle import Bundle, load_bundle
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.events import LevelSmoother
from vismem.runtime.inference import FeatureExtractor

CLIPS = ("bikes.mp4", "tree.avi", "vtest.avi")
PERTURBATION = 1e-5  # relative feature noise: what another CPU's float32 encoder gives


def clip_features(bundle: Bundle, clip: str, frames: int | None = None) -> np.ndarray:
    """Encoder features (F, 1, C, h, w) of a sample clip's frames, as the run computes them."""
    extractor = FeatureExtractor(bundle)
    features = []
    path = sample_video(clip) if clip == "bikes.mp4" else opencv_doc_clip(clip)
    with VideoFileSource(path, (0, frames)) as source:
        for frame in source:
            features.append(extractor(frame.image))
    return np.concatenate(features)[:, None]


def graph_scores(bundle: Bundle, features: np.ndarray, lowering: str) -> np.ndarray:
    """Per-frame scores of the bundle's fused step in one DFT lowering, free-running from its initial
    memory."""
    engine = MemoryEngine(bundle, bundle.initial_state(), dft=lowering)
    return np.array([engine.observe(feature).score for feature in features])


def oracle_scores(bundle: Bundle, features: np.ndarray) -> np.ndarray:
    """Per-frame scores of the float64 oracle in the bundle's score mode (global or top-k density, the
    map's border cells left out as the bundle says)."""
    spec, state = bundle.memory, bundle.initial_state()
    oracle = FourierOracleMemory(
        state.memory,
        state.usage,
        spec.reading_rate,
        spec.writing_rate,
        spec.translation_invariant_read,
        spec.tangent_write,
        spec.use_usage,
    )
    scores = []
    for feature in features:
        x = feature[0].astype(np.float64)
        readout = oracle.read(x)["f"]
        if spec.score == "top_k_density":
            inside = density(x, readout)[spec.scored_cells(*x.shape[1:])]
            scores.append(float(np.sort(inside.ravel())[-spec.score_cells :].mean()))
        elif spec.score == "global":
            scores.append(oracle.score(x, readout))
        else:
            raise ValueError(f"the float64 oracle has no {spec.score} score")
        oracle.write(x)
    return np.array(scores)


def levels(scores: np.ndarray, window: int = 3) -> np.ndarray:
    """The smoothed level the event policy thresholds, as the run computes it."""
    smoother = LevelSmoother(window)
    return np.array([smoother.update(float(score)) for score in scores])


@dataclass
class Deviation:
    """How far the graphs' scores are from the oracle's over one clip."""

    clip: str
    lowering: str
    frames: int
    within_1e4: float  # fraction of frames with |d score| <= 1e-4
    within_1e3: float  # fraction of frames with |d score| <= 1e-3
    max_abs: float
    event_frames_differ: int  # frames above the event threshold in one and not the other
    perturbed_event_frames_differ: int  # the same, graphs on perturbed features vs unperturbed

    def line(self) -> str:
        return (
            f"{self.clip} ({self.lowering} DFT lowering): {self.frames} frames, "
            f"{100 * self.within_1e4:.1f}% within 1e-4, {100 * self.within_1e3:.1f}% within 1e-3, "
            f"max |d score| {self.max_abs:.2e}, event frames differing: {self.event_frames_differ} (oracle), "
            f"{self.perturbed_event_frames_differ} (1e-5 perturbed features)"
        )


@functools.lru_cache(maxsize=len(CLIPS))
def clip_reference(bundle_path: Path, clip: str, frames: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A clip's features and the float64 oracle's scores on them, computed once for every lowering."""
    bundle = load_bundle(bundle_path)
    features = clip_features(bundle, clip, frames)
    return features, oracle_scores(bundle, features)


def deviation(
    bundle: Bundle, clip: str, lowering: str, frames: int | None = None, seed: int = 0
) -> Deviation:
    features, want = clip_reference(bundle.path, clip, frames)
    got = graph_scores(bundle, features, lowering)
    rng = np.random.default_rng(seed)
    noisy = (features * (1.0 + PERTURBATION * rng.standard_normal(features.shape))).astype(np.float32)
    perturbed = graph_scores(bundle, noisy, lowering)
    threshold = bundle.event_threshold
    above, oracle_above, perturbed_above = (levels(s) >= threshold for s in (got, want, perturbed))
    difference = np.abs(got - want)
    return Deviation(
        clip,
        lowering,
        len(features),
        float(np.mean(difference <= 1e-4)),
        float(np.mean(difference <= 1e-3)),
        float(difference.max()),
        int(np.sum(above != oracle_above)),
        int(np.sum(above != perturbed_above)),
    )
