"""The visual memory of Wang et al. (T-RO 2021, section IV) as a PyTorch module.

This is the reference implementation of the algorithm in the toolkit: the ONNX graphs in
``vismem.export`` are checked against it, and it is itself checked against an independent
NumPy oracle in the tests. It keeps the memory in its canonical spatial form
``memory`` (N, C, h, w) with the usage vector ``usage`` (N,).

Details the paper leaves open follow ``docs/design.md`` section 2: similarities are clipped
before the tangent (it stays finite), every norm is guarded by an epsilon
(a black frame must give a finite score), and the usage-corrected writing vector falls back to
the plain one when the correction would leave nothing to normalise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from vismem.core.memory_config import SCORE_MODES, MemoryConfig

__all__ = ["MemoryConfig", "SCORE_MODES", "ReadResult", "VisualMemory"]

#: Similarities are clipped to [-1 + SIMILARITY_CLIP, 1 - SIMILARITY_CLIP] before tan(pi/2 * .),
#: which keeps the tangent finite (a frame identical to a cube would give +inf).
SIMILARITY_CLIP = 1e-6
#: The precision of the similarities and the addressing weights (the state stays float32): the
#: tangent makes the weights 10^3 - 10^4 times as sensitive as the cosines where two cubes compete,
#: and a float32 sum over C*h*w products is off by ~1e-6 - enough to steer a free-running memory
#: away from the paper's equations. Sums of float32 values taken in float64 are exact to ~1e-16.
SIMILARITY_DTYPE = torch.float64
#: Norms below this count as zero (black frames, empty cubes).
NORM_EPS = 1e-8
#: A usage-corrected writing vector summing to less than this falls back to the plain one.
USAGE_SUM_EPS = 1e-12


@dataclass
class ReadResult:
    """What a memory read gives back for one frame (``score``: set by ``observe``)."""

    readout: torch.Tensor  # f: (C, h, w), the recalled feature aligned with x
    similarity: torch.Tensor  # S: (N,), best cosine of x with each (shifted) cube
    shifts: torch.Tensor  # (N, 2) int64, (a_i, b_i): f uses roll(M_i, -(a_i, b_i))
    weights: torch.Tensor  # r: (N,), the reading vector
    score: torch.Tensor | None = None  # the frame's interest, from the read before the write


def addressing_logits(
    similarity: torch.Tensor, rate: float | torch.Tensor, tangent: bool = True
) -> torch.Tensor:
    """rate * tan(pi/2 * s) (eqs. writing-vector, reading-vector); rate * s without the tangent.

    The tangent is taken as cot(pi/2 (1 - s)), which stays finite and exact as s approaches 1 (a
    recalled scene); s arrives in ``SIMILARITY_DTYPE``, so 1 - s loses nothing.
    """
    if not tangent:  # section VII-A ablation: softmax(gamma * D)
        return rate * similarity
    return rate * half_pi_cotangent((1.0 - similarity).clamp(SIMILARITY_CLIP, 2.0 - SIMILARITY_CLIP))


def sharpened_softmax(
    similarity: torch.Tensor, rate: float | torch.Tensor, tangent: bool = True
) -> torch.Tensor:
    """softmax(rate * tan(pi/2 * s)) - the paper's sparse addressing (the reading vector)."""
    logits = addressing_logits(similarity, rate, tangent)
    exponent = torch.exp(logits - logits.amax(dim=0))
    return exponent / exponent.sum(dim=0)


def addressing_weights(
    similarity: torch.Tensor, rate: float | torch.Tensor, tangent: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """The sharpened softmax and its complement 1 - softmax, each to its own relative precision (the
    writing vector)."""
    logits = addressing_logits(similarity, rate, tangent)
    return normalised_with_complement(torch.exp(logits - logits.amax(dim=0)))


#: Halvings of the angle before the Taylor series of tan (``half_pi_cotangent``).
_TAN_HALVINGS = 5


def half_pi_cotangent(dissimilarity: torch.Tensor) -> torch.Tensor:
    """cot(pi/2 * d) for d in (0, 2) from + - * / alone: relative error ~1e-15 for d <= 1 in float64.

    onnxruntime has no float64 Tan, Sin or Cos (some releases not even Cos), and the tangent of
    a float32 argument would lose what the float64 similarities gained. So: tan of the angle
    divided by 2^5 (at most pi/64 for d <= 1) by its Taylor series, doubled back up to the half
    angle (tan 2x = 2 tan x / (1 - tan^2 x)), then cot a = (1 - t^2) / (2t) with t = tan(a / 2),
    which stays finite at a = pi/2 and goes to -inf as d -> 2. For d in (1, 2) - similarities
    below 0, whose weights vanish - the series is good to ~1e-8.
    """
    x = dissimilarity * (math.pi / 2 ** (_TAN_HALVINGS + 1))
    square = x * x
    # tan x = x + x^3/3 + 2x^5/15 + 17x^7/315 + 62x^9/2835 + 1382x^11/155925
    # (next term < 1e-17 for x <= pi/64)
    series = 1382.0 / 155925.0
    for coefficient in (62.0 / 2835.0, 17.0 / 315.0, 2.0 / 15.0, 1.0 / 3.0, 1.0):
        series = series * square + coefficient
    tangent = x * series
    for _ in range(_TAN_HALVINGS - 1):
        tangent = 2.0 * tangent / (1.0 - tangent * tangent)
    return (1.0 - tangent * tangent) / (2.0 * tangent)


def normalised_with_complement(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """values / sum and 1 - that, the largest share's complement taken as the others' sum.

    Only the largest share can approach 1, and its complement by subtraction keeps no relative
    precision (1 - w is 0 or 6e-8 in float32 when w is within 1e-7 of 1).
    """
    # Reductions name their axis: onnxruntime 1.16-1.17 fail on a ReduceSum without axes.
    total = values.sum(dim=0)
    share = values / total
    largest = torch.arange(values.shape[0], device=values.device) == torch.argmax(values)
    others = torch.where(largest, torch.zeros_like(values), values).sum(dim=0) / total
    return share, torch.where(largest, others.expand_as(share), 1.0 - share)


def usage_corrected(
    weights: torch.Tensor,
    complement: torch.Tensor,
    usage_complement: torch.Tensor,
    flipped: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. (writing-update) in complements: where w_i < u_i, w_i <- w_i (1 - u_i), renormalised.

    ``complement`` is 1 - w and ``usage_complement`` 1 - u: the test w_i < u_i becomes
    1 - w_i > 1 - u_i, decided on values that keep their relative precision as w and u approach
    1. If the corrected weights sum to (almost) nothing - every cube fully used - the plain
    writing vector is kept, as the paper says. Returns the weights and their complements.
    ``flipped`` (bool, N) turns those comparisons the other way (parity's near-ties).
    Written without Python branching so the exported graphs use this very function.
    """
    less = complement > usage_complement
    corrected = torch.where(less if flipped is None else less ^ flipped, weights * usage_complement, weights)
    share, share_complement = normalised_with_complement(corrected)
    usable = corrected.sum(dim=0) > USAGE_SUM_EPS
    return torch.where(usable, share, weights), torch.where(usable, share_complement, complement)


def cube_cosine(x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
    """D_i = cos(x, M_i) over all C*h*w values (eq. cosine), for every cube at once, in
    ``SIMILARITY_DTYPE``."""
    x, memory = x.to(SIMILARITY_DTYPE), memory.to(SIMILARITY_DTYPE)
    inner = torch.einsum("chw,nchw->n", x, memory)
    return inner / (_norm(x.flatten()) * _norm(memory.flatten(1), dim=1))


def cross_correlation(x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
    """g_i[a, b] = <x, roll(M_i, -(a, b))>, the circular cross-correlation of eq. (cross-correlation).

    Computed by FFT: IDFT(sum_c conj(DFT x_c) * DFT M_i,c). Shape (N, h, w), in ``SIMILARITY_DTYPE``.
    """
    x, memory = x.to(SIMILARITY_DTYPE), memory.to(SIMILARITY_DTYPE)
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
    return 1.0 - cosine.mean(dim=0)


def density_map(x: torch.Tensor, readout: torch.Tensor) -> torch.Tensor:
    """Per-cell novelty (paper VI-F): 1 - cosine over channels at each of the h*w cells."""
    inner = (x * readout).sum(dim=0)
    return 1.0 - inner / (_norm(x, dim=0) * _norm(readout, dim=0))


def top_k_mean(values: torch.Tensor, k: int) -> torch.Tensor:
    """Mean of the k largest entries (all of them if there are fewer)."""
    flat = values.flatten()
    return torch.topk(flat, min(int(k), flat.shape[0])).values.mean(dim=0)


def cell_projection(channels: int, cell_channels: int, seed: int = 0) -> torch.Tensor:
    """(C, c): fixed random orthonormal columns for the nearest-cell score; the identity if c >= C.

    Random orthonormal projections keep cosines close (Johnson-Lindenstrauss), and the memory
    write is linear, so projected memory cells can be updated exactly like the cubes.
    """
    if cell_channels >= channels:
        return torch.eye(channels)
    generator = torch.Generator().manual_seed(seed)
    basis, _ = torch.linalg.qr(torch.randn(channels, cell_channels, generator=generator, dtype=torch.float64))
    return basis.float()


def project_cells(cubes: torch.Tensor, projection: torch.Tensor) -> torch.Tensor:
    """The cells of cubes (n, C, h, w) as projected vectors (n, h*w, c)."""
    return torch.matmul(cubes.flatten(2).transpose(1, 2), projection)


def nearest_cell_novelty(cells: torch.Tensor, memory_cells: torch.Tensor) -> torch.Tensor:
    """1 - the best cosine of each of the feature's cells (h*w, c) over all memory cells (N, h*w, c)."""
    unit = cells / _norm(cells, dim=1)[:, None]
    bank = memory_cells.reshape(-1, memory_cells.shape[-1])
    cosine = torch.matmul(unit, bank.transpose(0, 1)) / _norm(bank, dim=1)[None, :]
    return 1.0 - torch.max(cosine, dim=1).values


def frame_score(
    x: torch.Tensor,
    readout: torch.Tensor,
    config: MemoryConfig,
    memory_cells: torch.Tensor | None = None,
    projection: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The frame's interest score in the config's mode, and its per-cell map (h, w) for the saved frames.

    The map is what the score summarises: the density map (paper VI-F) for ``global`` and
    ``top_k_density``, the nearest-cell novelty for ``nearest_cell`` (which needs the memory's
    projected cells and the projection). The local modes average the map's most novel cells
    inside its ``score_border`` (``MemoryConfig.scored_cells``); the map keeps every cell.
    """
    if config.score == "global":
        return interest_score(x, readout), density_map(x, readout)
    if config.score == "nearest_cell":
        novelty = nearest_cell_novelty(project_cells(x[None], projection)[0], memory_cells)
        local_map = novelty.reshape(x.shape[1:])
    else:
        local_map = density_map(x, readout)
    rows, cols = config.scored_cells(*local_map.shape)
    return top_k_mean(local_map[rows, cols], config.score_cells), local_map


def _norm(tensor: torch.Tensor, dim: int | None = None) -> torch.Tensor:
    # Every reduction names its axis: onnxruntime 1.16-1.17 fail on reductions without axes.
    norm = (
        torch.linalg.vector_norm(tensor.flatten(), dim=0)
        if dim is None
        else torch.linalg.vector_norm(tensor, dim=dim)
    )
    return norm.clamp_min(NORM_EPS)


class VisualMemory(nn.Module):
    """The memory M (N, C, h, w) and usage u (N,), with the paper's read, write and score.

    Online learning calls ``read`` then ``score`` then ``write`` for each frame (no leakage
    from the frame into its own score); short-term learning writes every image, then reads them
    all back.

    ``usage_complement`` (1 - u) is the state the write works on: its update
    1 - u' = (1 - w)(1 - u) is exact in float32 where u itself rounds to 1, and the usage
    correction compares it with 1 - w. ``usage`` is derived from it.
    """

    memory: torch.Tensor
    usage_complement: torch.Tensor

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
        self.register_buffer("usage_complement", torch.ones(self.config.size))
        if self.config.score == "nearest_cell":
            projection = cell_projection(channels, self.config.cells_channels(channels))
            self.register_buffer("projection", projection)
        self.reset(generator)

    @torch.no_grad()
    def reset(self, generator: torch.Generator | None = None) -> None:
        """Random memory (Kaiming-uniform over each cube's C*h*w fan-in, as the reference code) and zero
        usage."""
        fan_in = self.memory[0].numel()
        bound = math.sqrt(6.0 / fan_in)
        self.memory.uniform_(-bound, bound, generator=generator)
        self.usage_complement.fill_(1.0)

    @property
    def usage(self) -> torch.Tensor:
        """u (N,), as 1 - the complement the write keeps (a new tensor)."""
        return 1.0 - self.usage_complement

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
            norms = _norm(x.flatten().to(SIMILARITY_DTYPE)) * _norm(
                memory.flatten(1).to(SIMILARITY_DTYPE), dim=1
            )
            similarity = best / norms
            aligned = align_cubes(memory, shifts)
        else:
            similarity = cube_cosine(x, memory)
            shifts = torch.zeros(memory.shape[0], 2, dtype=torch.long, device=memory.device)
            aligned = memory
        weights = sharpened_softmax(similarity, self.config.reading_rate, tangent=True).to(memory.dtype)
        similarity = similarity.to(memory.dtype)
        readout = torch.einsum("n,nchw->chw", weights, aligned)
        return ReadResult(readout=readout, similarity=similarity, shifts=shifts, weights=weights)

    @torch.no_grad()
    def assign(
        self,
        memory: torch.Tensor,
        usage: torch.Tensor | None = None,
        usage_complement: torch.Tensor | None = None,
    ) -> None:
        """Set the state from the usage's complement, or from a usage alone (its complement taken as
        1 - it)."""
        self.memory.copy_(memory)
        self.usage_complement.copy_(
            1.0 - usage.to(self.usage_complement.dtype) if usage_complement is None else usage_complement
        )

    @torch.no_grad()
    def writing_vectors(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The writing vector w (eqs. writing-vector, writing-update) and its complement 1 - w, each to
        its own relative precision, without writing."""
        x = self._check(x)
        weights, complement = addressing_weights(
            cube_cosine(x, self.memory), self.config.writing_rate, self.config.tangent_write
        )
        if self.config.use_usage:
            weights, complement = usage_corrected(
                weights, complement, self.usage_complement.to(SIMILARITY_DTYPE)
            )
        return weights.to(self.memory.dtype), complement.to(self.memory.dtype)

    @torch.no_grad()
    def write(self, x: torch.Tensor) -> torch.Tensor:
        """Write x into the memory (eqs. writing, memory-usage); returns the writing vector used."""
        x = self._check(x)
        weights, complement = self.writing_vectors(x)
        self.usage_complement.mul_(complement)
        self.memory.mul_(complement[:, None, None, None]).add_(weights[:, None, None, None] * x)
        return weights

    @torch.no_grad()
    def score(self, x: torch.Tensor, readout: torch.Tensor) -> torch.Tensor:
        """Interest of a frame in the config's score mode (the paper's: 1 - mean over channels of
        cos(x_c, f_c))."""
        return self.score_and_map(x, readout)[0]

    @torch.no_grad()
    def score_and_map(self, x: torch.Tensor, readout: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The score and its per-cell map (h, w), against the memory as it is now."""
        x = self._check(x)
        if self.config.score == "nearest_cell":
            return frame_score(
                x, readout, self.config, project_cells(self.memory, self.projection), self.projection
            )
        return frame_score(x, readout, self.config)

    @torch.no_grad()
    def observe(self, x: torch.Tensor) -> ReadResult:
        """One step of online learning: read and score, then write (paper section V-C); the read, scored."""
        result = self.read(x)
        result.score = self.score(x, result.readout)
        self.write(x)
        return result
