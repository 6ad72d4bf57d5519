"""The visual memory of Wang et al. (T-RO 2021, section IV) as a PyTorch module.

This is the reference implementation of the algorithm in the toolkit: the ONNX graphs in
``vismem.export`` are checked against it, and it is itself checked against an independent
NumPy oracle in the tests. It keeps the memory in its canonical spatial form
``memory`` (N, C, h, w) with the usage vector ``usage`` (N,).

Details the paper leaves open follow ``DESIGN.md`` section 2: similarities are clipped
before the tangent (float32 pi/2 is slightly above pi/2), every norm is guarded by an epsilon
(a black frame must give a finite score), and the usage-corrected writing vector falls back to
the plain one when the correction would leave nothing to normalise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

#: Similarities are clipped to [-1 + SIMILARITY_CLIP, 1 - SIMILARITY_CLIP] before tan(pi/2 * .).
SIMILARITY_CLIP = 1e-6
#: Norms below this count as zero (black frames, empty cubes).
NORM_EPS = 1e-8
#: A usage-corrected writing vector summing to less than this falls back to the plain one.
USAGE_SUM_EPS = 1e-12


@dataclass(frozen=True)
class MemoryConfig:
    """Hyper-parameters and ablation switches of the visual memory.

    ``translation_invariant_read=False`` is the paper's WOTI ablation (plain cosine read),
    ``tangent_write=False`` the softmax(gamma * D) writing vector of section VII-A, and
    ``use_usage=False`` drops the usage correction of eq. (writing-update).
    """

    size: int = 100
    reading_rate: float = 5.0
    writing_rate: float = 5.0
    translation_invariant_read: bool = True
    tangent_write: bool = True
    use_usage: bool = True

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"memory size N must be >= 1, got {self.size}")
        if not self.reading_rate > 0 or not self.writing_rate > 0:
            raise ValueError(
                f"reading and writing rates must be > 0, got gamma_r={self.reading_rate}, "
                f"gamma_w={self.writing_rate}"
            )


@dataclass
class ReadResult:
    """What a memory read gives back for one frame."""

    readout: torch.Tensor  # f: (C, h, w), the recalled feature aligned with x
    similarity: torch.Tensor  # S: (N,), best cosine of x with each (shifted) cube
    shifts: torch.Tensor  # (N, 2) int64, (a_i, b_i): f uses roll(M_i, -(a_i, b_i))
    weights: torch.Tensor  # r: (N,), the reading vector


def sharpened_softmax(similarity: torch.Tensor, rate: float, tangent: bool = True) -> torch.Tensor:
    """softmax(rate * tan(pi/2 * s)) - the paper's sparse addressing; softmax(rate * s) if not tangent."""
    if tangent:
        clipped = similarity.clamp(-1.0 + SIMILARITY_CLIP, 1.0 - SIMILARITY_CLIP)
        logits = rate * torch.tan((math.pi / 2) * clipped)
    else:
        logits = rate * similarity
    return torch.softmax(logits, dim=-1)


def usage_corrected(weights: torch.Tensor, usage: torch.Tensor) -> torch.Tensor:
    """Eq. (writing-update): where w_i < u_i, w_i <- w_i (1 - u_i), renormalised to sum 1.

    If the corrected weights sum to (almost) nothing - every cube fully used - the plain
    writing vector is kept, as the paper says. Written without Python branching so the
    exported graphs use this very function.
    """
    corrected = torch.where(weights < usage, weights * (1.0 - usage), weights)
    total = corrected.sum()
    return torch.where(total > USAGE_SUM_EPS, corrected / total.clamp_min(USAGE_SUM_EPS), weights)


def cube_cosine(x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
    """D_i = cos(x, M_i) over all C*h*w values (eq. cosine), for every cube at once."""
    inner = torch.einsum("chw,nchw->n", x, memory)
    return inner / (_norm(x.flatten()) * _norm(memory.flatten(1), dim=1))


def cross_correlation(x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
    """g_i[a, b] = <x, roll(M_i, -(a, b))>, the circular cross-correlation of eq. (cross-correlation).

    Computed by FFT: IDFT(sum_c conj(DFT x_c) * DFT M_i,c). Shape (N, h, w).
    """
    height, width = x.shape[-2:]
    x_hat = torch.fft.rfft2(x)
    memory_hat = torch.fft.rfft2(memory)
    spectrum = (x_hat.conj().unsqueeze(0) * memory_hat).sum(dim=1)
    return torch.fft.irfft2(spectrum, s=(height, width))


def align_cubes(memory: torch.Tensor, shifts: torch.Tensor) -> torch.Tensor:
    """roll(M_i, -(a_i, b_i)) for every cube i, by one gather (no loop over cubes)."""
    size, _, height, width = memory.shape
    rows = (torch.arange(height, device=memory.device)[None, :] + shifts[:, :1]) % height
    cols = (torch.arange(width, device=memory.device)[None, :] + shifts[:, 1:]) % width
    cube = torch.arange(size, device=memory.device)[:, None, None]
    # (N, h, w, C) after advanced indexing on dims 0, 2, 3; back to (N, C, h, w).
    aligned = memory.permute(0, 2, 3, 1)[cube, rows[:, :, None], cols[:, None, :]]
    return aligned.permute(0, 3, 1, 2)


def interest_score(x: torch.Tensor, readout: torch.Tensor) -> torch.Tensor:
    """1 - mean over channels of cos(x_c, f_c), the cosine taken over the h*w cells."""
    inner = (x * readout).flatten(1).sum(dim=1)
    cosine = inner / (_norm(x.flatten(1), dim=1) * _norm(readout.flatten(1), dim=1))
    return 1.0 - cosine.mean()


def density_map(x: torch.Tensor, readout: torch.Tensor) -> torch.Tensor:
    """Per-cell novelty (paper VI-F): 1 - cosine over channels at each of the h*w cells."""
    inner = (x * readout).sum(dim=0)
    return 1.0 - inner / (_norm(x, dim=0) * _norm(readout, dim=0))


def _norm(tensor: torch.Tensor, dim: int | None = None) -> torch.Tensor:
    norm = torch.linalg.vector_norm(tensor) if dim is None else torch.linalg.vector_norm(tensor, dim=dim)
    return norm.clamp_min(NORM_EPS)


class VisualMemory(nn.Module):
    """The memory M (N, C, h, w) and usage u (N,), with the paper's read, write and score.

    Online learning calls ``read`` then ``score`` then ``write`` for each frame (no leakage
    from the frame into its own score); short-term learning writes then reads.
    """

    memory: torch.Tensor
    usage: torch.Tensor

    def __init__(
        self,
        feature_shape: tuple[int, int, int],
        config: MemoryConfig | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.config = config or MemoryConfig()
        channels, height, width = (int(v) for v in feature_shape)
        if min(channels, height, width) < 1:
            raise ValueError(f"feature shape must be positive (C, h, w), got {feature_shape}")
        self.feature_shape = (channels, height, width)
        self.register_buffer("memory", torch.empty(self.config.size, channels, height, width))
        self.register_buffer("usage", torch.zeros(self.config.size))
        self.reset(generator)

    @torch.no_grad()
    def reset(self, generator: torch.Generator | None = None) -> None:
        """Random memory (Kaiming-uniform over each cube's C*h*w fan-in, as the reference code) and zero usage."""
        fan_in = self.memory[0].numel()
        bound = math.sqrt(6.0 / fan_in)
        self.memory.uniform_(-bound, bound, generator=generator)
        self.usage.zero_()

    def _check(self, x: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape) != self.feature_shape:
            raise ValueError(f"feature must have shape {self.feature_shape} (C, h, w), got {tuple(x.shape)}")
        return x.to(self.memory.dtype)

    @torch.no_grad()
    def read(self, x: torch.Tensor) -> ReadResult:
        """Recall the memory for feature x (eqs. reading, reading-vector, cross-correlation)."""
        x = self._check(x)
        memory = self.memory
        if self.config.translation_invariant_read:
            correlation = cross_correlation(x, memory)  # (N, h, w)
            best, flat_index = correlation.flatten(1).max(dim=1)
            width = correlation.shape[-1]
            shifts = torch.stack((flat_index // width, flat_index % width), dim=1)
            similarity = best / (_norm(x.flatten()) * _norm(memory.flatten(1), dim=1))
            aligned = align_cubes(memory, shifts)
        else:
            similarity = cube_cosine(x, memory)
            shifts = torch.zeros(memory.shape[0], 2, dtype=torch.long, device=memory.device)
            aligned = memory
        weights = sharpened_softmax(similarity, self.config.reading_rate, tangent=True)
        readout = torch.einsum("n,nchw->chw", weights, aligned)
        return ReadResult(readout=readout, similarity=similarity, shifts=shifts, weights=weights)

    @torch.no_grad()
    def writing_weights(self, x: torch.Tensor) -> torch.Tensor:
        """The writing vector w (eqs. writing-vector, writing-update) for x, without writing."""
        x = self._check(x)
        similarity = cube_cosine(x, self.memory)
        weights = sharpened_softmax(similarity, self.config.writing_rate, tangent=self.config.tangent_write)
        if self.config.use_usage:
            weights = usage_corrected(weights, self.usage)
        return weights

    @torch.no_grad()
    def write(self, x: torch.Tensor) -> torch.Tensor:
        """Write x into the memory (eqs. writing, memory-usage); returns the writing vector used."""
        x = self._check(x)
        weights = self.writing_weights(x)
        self.usage.mul_(1.0 - weights).add_(weights)
        self.memory.mul_((1.0 - weights)[:, None, None, None]).add_(weights[:, None, None, None] * x)
        return weights

    @staticmethod
    def score(x: torch.Tensor, readout: torch.Tensor) -> torch.Tensor:
        """Interest of a frame: 1 - mean over channels of the spatial cosine of x and its recall."""
        return interest_score(x, readout)

    @torch.no_grad()
    def observe(self, x: torch.Tensor) -> tuple[torch.Tensor, ReadResult]:
        """One step of online learning: read, score, then write (paper section V-C)."""
        result = self.read(x)
        score = interest_score(self._check(x), result.readout)
        self.write(x)
        return score, result
