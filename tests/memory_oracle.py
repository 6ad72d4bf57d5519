"""An independent NumPy float64 oracle of the visual memory (Wang et al., T-RO 2021, sec. IV).

Written from the paper's equations and ``docs/design.md`` section 2 only - it deliberately shares
no code with ``vismem.models.memory`` and imports neither torch nor vismem. In particular the
translation-invariant read is computed by brute force over every circular shift with
``np.roll`` (O(c h^2 w^2)), NOT by FFT as eq. (cross-correlation) suggests, so that it is
independent of the module's FFT path.

Notation (paper): memory M (n, c, h, w), usage u (n,), feature x (c, h, w),
gamma_r = reading rate, gamma_w = writing rate, sigma = softmax.

Equations implemented (labels as in ``paper/interestingness-tro2021.tex``):

- eq:cosine            D_i(x, M) = sum(x * M_i) / (||x||_F ||M_i||_F)
- eq:writing-vector    w = sigma(gamma_w * tan(pi/2 * D(x, M(t-1))))
                       (ablation, sec. VII-A: w = sigma(gamma_w * D), no tangent)
- eq:writing-update    w_i <- unitnorm(w_i * (1 - u_i)) where w_i < u_i, else w_i
                       (u is the usage *before* this write; "unitnorm" = divide by the sum of
                       the corrected vector; docs/design.md: if that sum is ~0 (<= 1e-12) keep w)
- eq:memory-usage      u(t) = (1 - w(t)) * u(t-1) + w(t),  u(0) = 0
- eq:writing           M_i(t) = (1 - w_i(t)) M_i(t-1) + w_i(t) x(t)
- eq:cross-correlation S_i = max_{(a,b)} cos(x, M_i^{(a,b)}),
                       M_i^{(a,b)} = roll(M_i, shift=(-a, -b), axis=(h, w)), i.e.
                       M_i^{(a,b)}[c, p, q] = M_i[c, (p + a) % h, (q + b) % w]
- (argmax)             (a_i, b_i) = first maximiser in row-major order (index a * w + b)
- eq:reading-vector    r = sigma(gamma_r * tan(pi/2 * S))
- eq:reading           f = sum_i r_i M_i^{(a_i, b_i)}
- WOTI read ablation   S_i = D_i (plain cosine), (a_i, b_i) = (0, 0)
- interest score       1 - mean_c cos(x_c, f_c), cosine over the h*w cells (docs/design.md section 2)
- density map          1 - cos over channels at every cell (paper VI-F, docs/design.md section 2)

Numerics (docs/design.md section 2): D and S are clipped to [-1 + 1e-6, 1 - 1e-6] before the tangent,
and every norm below 1e-8 is taken as 1e-8 (a black frame must give finite results).
"""

from __future__ import annotations

import numpy as np

CLIP = 1e-6
NORM_EPS = 1e-8
RENORM_MIN = 1e-12


def guarded_norm(values: np.ndarray, axis=None) -> np.ndarray:
    """Frobenius / vector norm with the docs/design.md epsilon guard: max(||.||, 1e-8)."""
    return np.maximum(np.sqrt(np.sum(np.square(values), axis=axis)), NORM_EPS)


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    """eq:cosine for two arrays of the same shape, over all their elements."""
    return float(np.sum(a * b) / (guarded_norm(a) * guarded_norm(b)))


def softmax(logits: np.ndarray) -> np.ndarray:
    """sigma(.), the softmax (max-subtracted for stability; the value is unchanged)."""
    z = logits - np.max(logits)
    e = np.exp(z)
    return e / np.sum(e)


def tangent_map(similarity: np.ndarray) -> np.ndarray:
    """tan(pi/2 * clip(s, -1 + 1e-6, 1 - 1e-6)), the sparsifying map of eqs. writing/reading-vector."""
    return np.tan(np.pi / 2 * np.clip(similarity, -1.0 + CLIP, 1.0 - CLIP))


def shifted(cube: np.ndarray, a: int, b: int) -> np.ndarray:
    """M^{(a,b)}: roll(M, shift=(-a, -b)) over (h, w), so that out[c, p, q] = M[c, p + a, q + b]."""
    return np.roll(cube, shift=(-a, -b), axis=(1, 2))


def max_shift_cosine(x: np.ndarray, memory: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """S (n,) and the shifts (a_i, b_i) (n, 2) of eq:cross-correlation, by brute force.

    For every circular shift (a, b), visited in row-major order (index a * w + b), all cubes are
    rolled with np.roll and their cosine with x is taken (eq:cosine); S_i is the maximum over
    the h*w shifts and (a_i, b_i) the first maximiser (np.argmax returns the first maximum).
    """
    _, h, w = x.shape
    norms = guarded_norm(x) * guarded_norm(memory.reshape(memory.shape[0], -1), axis=1)
    table = np.empty((memory.shape[0], h * w))
    for a in range(h):
        for b in range(w):
            rolled = np.roll(memory, shift=(-a, -b), axis=(2, 3))  # M_i^{(a,b)} for every i
            table[:, a * w + b] = np.sum(rolled * x[None], axis=(1, 2, 3)) / norms
    flat = np.argmax(table, axis=1)
    shifts = np.stack((flat // w, flat % w), axis=1).astype(np.int64)
    return table[np.arange(memory.shape[0]), flat], shifts


def spatial_score(x: np.ndarray, f: np.ndarray) -> float:
    """Interest score: 1 - mean over channels c of cos(x_c, f_c), each cosine over h*w cells."""
    cosines = [cosine(x[c], f[c]) for c in range(x.shape[0])]
    return 1.0 - float(np.mean(cosines))


def density(x: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Per-cell novelty map: 1 - cos over the channel vector at each of the h*w cells."""
    inner = np.sum(x * f, axis=0)
    return 1.0 - inner / (guarded_norm(x, axis=0) * guarded_norm(f, axis=0))


class OracleMemory:
    """Float64 visual memory: state ``memory`` (n, c, h, w) and ``usage`` (n,).

    ``read`` returns a dict with S, shifts, r, f; ``write`` returns the writing vector w and
    updates memory and usage in place; ``score`` is the interest score.
    """

    def __init__(
        self,
        memory,
        usage=None,
        reading_rate: float = 5.0,
        writing_rate: float = 5.0,
        translation_invariant_read: bool = True,
        tangent_write: bool = True,
        use_usage: bool = True,
    ) -> None:
        self.memory = np.array(memory, dtype=np.float64, copy=True)
        n = self.memory.shape[0]
        # eq:memory-usage, t = 0: u = 0
        self.usage = np.zeros(n) if usage is None else np.array(usage, dtype=np.float64, copy=True)
        self.reading_rate = float(reading_rate)
        self.writing_rate = float(writing_rate)
        self.translation_invariant_read = bool(translation_invariant_read)
        self.tangent_write = bool(tangent_write)
        self.use_usage = bool(use_usage)

    # ---------------------------------------------------------------- read
    def read(self, x) -> dict:
        x = np.asarray(x, dtype=np.float64)
        n = self.memory.shape[0]
        if self.translation_invariant_read:
            # eq:cross-correlation (max over all circular shifts) and its argmax
            similarity, shifts = max_shift_cosine(x, self.memory)
        else:
            # WOTI ablation: plain eq:cosine, no shift
            similarity = np.array([cosine(x, self.memory[i]) for i in range(n)])
            shifts = np.zeros((n, 2), dtype=np.int64)
        # eq:reading-vector
        weights = softmax(self.reading_rate * tangent_map(similarity))
        # eq:reading: f = sum_i r_i M_i^{(a_i, b_i)}
        readout = np.zeros_like(x)
        for i in range(n):
            readout += weights[i] * shifted(self.memory[i], shifts[i, 0], shifts[i, 1])
        return {"S": similarity, "shifts": shifts, "r": weights, "f": readout}

    # --------------------------------------------------------------- write
    def writing_weights(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        n = self.memory.shape[0]
        # eq:cosine, D_i = cos(x, M_i(t-1))
        d = np.array([cosine(x, self.memory[i]) for i in range(n)])
        # eq:writing-vector (or the no-tangent ablation softmax(gamma_w * D))
        if self.tangent_write:
            w = softmax(self.writing_rate * tangent_map(d))
        else:
            w = softmax(self.writing_rate * d)
        if self.use_usage:
            # eq:writing-update with u = u(t-1)
            corrected = w.copy()
            for i in range(n):
                if w[i] < self.usage[i]:
                    corrected[i] = w[i] * (1.0 - self.usage[i])
            total = float(np.sum(corrected))
            if total > RENORM_MIN:
                w = corrected / total  # unitnorm
            # else: keep the original w (docs/design.md)
        return w

    def write(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        w = self.writing_weights(x)
        # eq:memory-usage
        self.usage = w + (1.0 - w) * self.usage
        # eq:writing
        for i in range(self.memory.shape[0]):
            self.memory[i] = (1.0 - w[i]) * self.memory[i] + w[i] * x
        return w

    # --------------------------------------------------------------- score
    @staticmethod
    def score(x, readout) -> float:
        return spatial_score(np.asarray(x, dtype=np.float64), np.asarray(readout, dtype=np.float64))

    def observe(self, x) -> tuple[float, dict]:
        """Online learning step (paper V-C): read, score, then write."""
        result = self.read(x)
        value = self.score(x, result["f"])
        self.write(x)
        return value, result


class FourierOracleMemory(OracleMemory):
    """The same float64 oracle with eq:cross-correlation computed by FFT, for long sequences.

    Brute force costs O(c h^2 w^2) per cube per frame (a quarter second a frame at the default
    bundle's N = 100, 320 x 8 x 8); here the correlation of every shift comes from one float64
    FFT as the paper writes it, and the first maximiser in row-major order is taken as before.
    The tests check it against the brute-force read on random inputs.
    """

    def read(self, x) -> dict:
        if not self.translation_invariant_read:
            return super().read(x)
        x = np.asarray(x, dtype=np.float64)
        n, _, h, w = self.memory.shape
        spectrum = np.sum(np.conj(np.fft.fft2(x))[None] * np.fft.fft2(self.memory), axis=1)
        table = np.real(np.fft.ifft2(spectrum)).reshape(n, h * w)
        table /= (guarded_norm(x) * guarded_norm(self.memory.reshape(n, -1), axis=1))[:, None]
        flat = np.argmax(table, axis=1)
        shifts = np.stack((flat // w, flat % w), axis=1).astype(np.int64)
        similarity = table[np.arange(n), flat]
        weights = softmax(self.reading_rate * tangent_map(similarity))
        readout = np.zeros_like(x)
        for i in np.flatnonzero(weights > 0):
            readout += weights[i] * shifted(self.memory[i], shifts[i, 0], shifts[i, 1])
        return {"S": similarity, "shifts": shifts, "r": weights, "f": readout}
