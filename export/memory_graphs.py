"""The memory read and write steps on the Fourier-resident memory, as exportable torch modules.

``vismem.models.memory.VisualMemory`` is the reference; these modules compute the same
equations on the representation of ``vismem.runtime.state.ResidentMemory`` so that onnxruntime
never transforms the whole memory (docs/design.md section 3: ~1.9 s per read if it did):

- per frame one forward DFT of the feature x (``torch.fft.rfft2`` -> ONNX ``DFT``);
- the correlation spectra of all N cubes by one batched MatMul, then one inverse DFT of the N
  correlation surfaces; the zero shift of those surfaces is <x, M_i> (the write's cosine);
- the read-out f = sum_i r_i roll(M_i, -(a_i, b_i)) in the Fourier domain (a roll is a phase
  ramp), over the cubes with a non-negligible r_i only, then one inverse DFT of its C maps;
- the write (M_i <- (1 - w_i) M_i + w_i x) directly on the spectrum, where it is exact
  because the DFT is linear; ||M_i||^2 is updated in O(N) from <x, M_i> and ||x||^2.

The score follows the config's mode (``vismem.models.memory.frame_score``, shared with the
reference); the nearest-cell mode adds the projected memory cells and the projection as inputs
and returns the rewritten cells. The write returns only the cubes it changes (see
``NEGLIGIBLE_WEIGHT``). Input and output names: ``vismem.runtime.bundle.graph_signatures``.

Two lowerings of the DFTs (``vismem.runtime.bundle.DFT_LOWERINGS``), exported side by side:

- ``op``: ``torch.fft`` -> the ONNX ``DFT`` operator, the similarities in float64 (the CPU
  execution provider's conditioning);
- ``matmul``: both transforms as products with constant DFT matrices built in float64 numpy,
  exact for the bundle's h x w, and everything in float32: execution providers without a DFT
  kernel or float64 (OpenVINO, CUDA, TensorRT) run the whole graph.

``apply_write_graph`` builds the small graph a device-resident memory runs after each write: the
write's changed cubes (``written_spectra`` at ``written_cubes``, and ``written_cells``) scattered
into the whole memory (ONNX ``ScatterND``, exact), so the memory never leaves the device between
frames. It has no torch module: its one operator is written directly.

The reading and writing rates (gamma_r, gamma_w) are scalar float32 graph *inputs* after the
state inputs (and before the nearest-cell inputs), not constants: the runtime binds the
manifest's values and can change them between frames (MAVLink live tuning) without
re-exporting. Called from PyTorch without them, the modules use the config's rates.
"""

from __future__ import annotations

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper
from torch import nn

from vismem.models.memory import (
    NORM_EPS,
    SIMILARITY_DTYPE,
    MemoryConfig,
    addressing_weights,
    cell_projection,
    frame_score,
    project_cells,
    sharpened_softmax,
    usage_corrected,
)
from vismem.runtime.bundle import (
    APPLY_WRITE,
    DFT_LOWERINGS,
    IR_VERSION,
    NEGLIGIBLE_WEIGHT,
    OPSET,
    RATE_SHAPES,
    graph_signatures,
    tensor_specs,
)

#: The torch dtype each lowering takes the similarities and the resident spectrum in.
LOWERING_DTYPES = {"op": SIMILARITY_DTYPE, "matmul": torch.float32}


def active_cubes(weights: torch.Tensor) -> torch.Tensor:
    """Indices (k,) of the cubes whose reading weight is above ``NEGLIGIBLE_WEIGHT``, ascending."""
    return torch.nonzero(weights > NEGLIGIBLE_WEIGHT).squeeze(1)


def parseval_weights(height: int, width: int) -> np.ndarray:
    """Weight of each half-spectrum frequency (K,) in inner products: rfft2 drops the mirrored columns.

    Column 0 and, for even widths, the Nyquist column stand for themselves; every other column
    also stands for its complex-conjugate mirror, so it counts twice.
    """
    column = np.full(width // 2 + 1, 2.0)
    column[0] = 1.0
    if width % 2 == 0:
        column[-1] = 1.0
    return np.tile(column, height)


def phase_table(height: int, width: int) -> np.ndarray:
    """(h*w, K, 2): cos and sin of the phase ramp exp(+2 pi j (k a / h + l b / w)) for every shift (a, b).

    Multiplying a spectrum by the ramp of shift (a, b) is roll(M, -(a, b)) in space.
    """
    half = width // 2 + 1
    shift_rows, shift_cols = np.divmod(np.arange(height * width), width)
    freq_rows, freq_cols = np.divmod(np.arange(height * half), half)
    # Integer products reduced modulo the size first keep the angles small and exact.
    turns = (np.outer(shift_rows, freq_rows) % height) / height + (
        np.outer(shift_cols, freq_cols) % width
    ) / width
    angle = 2.0 * np.pi * turns
    return np.stack((np.cos(angle), np.sin(angle)), axis=-1)


def forward_dft_matrix(height: int, width: int) -> np.ndarray:
    """(h*w, 2K) float64: x (C, h*w) times it is rfft2(x), real parts in columns :K, imaginary in K:."""
    phases = phase_table(height, width)  # exp(+j theta); the forward transform takes exp(-j theta)
    return np.concatenate((phases[..., 0], -phases[..., 1]), axis=1)


def inverse_dft_matrix(height: int, width: int) -> np.ndarray:
    """(2K, h*w) float64: [Re | Im] of B half spectra (B, 2K) times it is irfft2, (B, h*w).

    x = 1/(h w) sum_k c_k Re(X_k exp(+j theta)), c_k the Hermitian (Parseval) weights: each
    half-spectrum column but 0 and Nyquist also stands for its mirrored conjugate.
    """
    phases = phase_table(height, width)
    weights = parseval_weights(height, width)[:, None] / (height * width)
    return np.concatenate((weights * phases[..., 0].T, -weights * phases[..., 1].T), axis=0)


class FourierMemorySteps(nn.Module):
    """Shared pieces of the read and write graphs for one feature shape and memory config."""

    def __init__(
        self, feature_shape: tuple[int, int, int], config: MemoryConfig, lowering: str = "op"
    ) -> None:
        super().__init__()
        if lowering not in DFT_LOWERINGS:
            raise ValueError(f"unknown DFT lowering {lowering!r}; choose from {', '.join(DFT_LOWERINGS)}")
        self.channels, self.height, self.width = feature_shape
        self.config = config
        self.lowering = lowering
        self.dtype = LOWERING_DTYPES[lowering]
        self.frequencies = self.height * (self.width // 2 + 1)
        # Column w - l holds the conjugate of column l of a real signal's spectrum (l > w // 2).
        mirror = [self.width - column for column in range(self.width // 2 + 1, self.width)]
        self.register_buffer("mirror_columns", torch.tensor(mirror, dtype=torch.int64))
        self.register_buffer(
            "parseval", torch.tensor(parseval_weights(self.height, self.width), dtype=self.dtype)
        )
        if config.translation_invariant_read:
            # (K, 2, h*w): gathered by shift into the read-out's (K, 2, k) coefficients with no
            # transpose before the float64 MatMul (onnxruntime < 1.28 fuses that pair into a
            # FusedMatMul that has no float64 kernel).
            phases = torch.tensor(phase_table(self.height, self.width), dtype=self.dtype)
            self.register_buffer("phases", phases.permute(1, 2, 0).contiguous())
        if lowering == "matmul":  # built in float64, rounded once to float32
            for name, matrix in (
                ("forward_matrix", forward_dft_matrix(self.height, self.width)),
                ("inverse_matrix", inverse_dft_matrix(self.height, self.width)),
            ):
                self.register_buffer(name, torch.tensor(matrix.astype(np.float32)))

    def feature_spectrum(self, x: torch.Tensor) -> torch.Tensor:
        """rfft2 of x (C, h, w), packed like the memory: (K, 2C), real parts then imaginary, in the
        lowering's dtype."""
        if self.lowering == "matmul":
            packed = torch.matmul(x.reshape(self.channels, -1), self.forward_matrix)  # (C, 2K)
            return (
                packed.reshape(self.channels, 2, self.frequencies)
                .permute(2, 1, 0)
                .reshape(self.frequencies, 2 * self.channels)
            )
        spectrum = torch.view_as_real(torch.fft.rfft2(x))  # (C, h, w//2+1, 2)
        spectrum = spectrum.reshape(self.channels, self.frequencies, 2).permute(1, 2, 0)  # (K, 2, C)
        return spectrum.reshape(self.frequencies, 2 * self.channels).to(self.dtype)

    def inverse(self, real: torch.Tensor, imag: torch.Tensor) -> torch.Tensor:
        """irfft2 of B half spectra given as (B, K) real and imaginary parts -> (B, h, w).

        Written as two full complex inverse transforms (``DFT`` with ``inverse=1``, never with
        ``onesided=1``: onnxruntime 1.18-1.24 refuse that pair and 1.26 computes it with other
        shapes). After the inverse over h, every row is the half spectrum of a real signal, so
        its missing columns are the conjugates of the columns mirrored about 0; the real part of
        the full inverse over w is then exactly irfft2.
        """
        if self.lowering == "matmul":
            flat = torch.matmul(torch.cat((real, imag), dim=1), self.inverse_matrix)  # (B, h*w)
            return flat.reshape(real.shape[0], self.height, self.width)
        half = (real.shape[0], self.height, self.width // 2 + 1)
        rows = torch.view_as_real(
            torch.fft.ifft(torch.complex(real.reshape(half), imag.reshape(half)), dim=1)
        )
        mirrored = rows.index_select(2, self.mirror_columns)  # (B, h, w - w//2 - 1, 2)
        full_real = torch.cat((rows[..., 0], mirrored[..., 0]), dim=2)
        full_imag = torch.cat((rows[..., 1], -mirrored[..., 1]), dim=2)
        return torch.view_as_real(torch.fft.ifft(torch.complex(full_real, full_imag), dim=2))[..., 0]

    def inner_products(self, spectrum: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """<x, M_i> for every cube (N,) by Parseval on the half spectra."""
        real = torch.matmul(memory, spectrum.unsqueeze(-1)).squeeze(-1)  # (K, N): Re sum_c conj(X) M
        return torch.matmul(self.parseval, real) / (self.height * self.width)

    def norms(self, x: torch.Tensor, sqnorm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Epsilon-guarded ||x|| and ||M_i|| (N,), in the lowering's dtype."""
        x_norm = torch.linalg.vector_norm(x.to(self.dtype).flatten(), dim=0).clamp_min(NORM_EPS)
        return x_norm, sqnorm.clamp_min(0.0).sqrt().clamp_min(NORM_EPS)

    def read(
        self,
        x: torch.Tensor,
        memory: torch.Tensor,
        sqnorm: torch.Tensor,
        reading_rate=None,
        cells=None,
        projection=None,
    ):
        """Eqs. (reading), (reading-vector), (cross-correlation), the interest score and its per-cell map."""
        return self._read(x, self.feature_spectrum(x), memory, sqnorm, reading_rate, cells, projection)[:6]

    def _read(
        self,
        x: torch.Tensor,
        spectrum: torch.Tensor,
        memory: torch.Tensor,
        sqnorm: torch.Tensor,
        reading_rate=None,
        cells=None,
        projection=None,
    ):
        """The read, also returning <x, M_i> (N,), which the write of the same frame needs."""
        if reading_rate is None:
            reading_rate = self.config.reading_rate
        channels = self.channels
        x_norm, cube_norms = self.norms(x, sqnorm)
        size = memory.shape[1]
        if self.config.translation_invariant_read:
            real, imag = spectrum[:, :channels], spectrum[:, channels:]
            # Columns: Re and Im of sum_c conj(X_c) M_i,c, for all cubes in one batched MatMul.
            conjugate = torch.stack((spectrum, torch.cat((-imag, real), dim=-1)), dim=-1)  # (K, 2C, 2)
            cross = torch.matmul(memory, conjugate)  # (K, N, 2)
            correlation = self.inverse(
                cross[..., 0].transpose(0, 1), cross[..., 1].transpose(0, 1)
            )  # (N, h, w)
            flat = correlation.reshape(size, -1)
            inner = flat[:, 0]  # zero shift: <x, M_i>
            best, flat_index = torch.max(flat, dim=1)
            similarity = best / (x_norm * cube_norms)
            weights = sharpened_softmax(similarity, reading_rate, tangent=True)
            active = active_cubes(weights)
            coefficients = self.phases.index_select(2, flat_index[active]) * weights[active]  # (K, 2, k)
            mixed = torch.matmul(coefficients, memory.index_select(1, active))  # (K, 2, 2C)
            readout_real = mixed[:, 0, :channels] - mixed[:, 1, channels:]
            readout_imag = mixed[:, 0, channels:] + mixed[:, 1, :channels]
            shifts = torch.stack((flat_index // self.width, flat_index % self.width), dim=1)
        else:
            inner = self.inner_products(spectrum, memory)
            similarity = inner / (x_norm * cube_norms)
            weights = sharpened_softmax(similarity, reading_rate, tangent=True)
            active = active_cubes(weights)
            mixed = torch.matmul(weights[active], memory.index_select(1, active))  # (K, 2C)
            readout_real, readout_imag = mixed[:, :channels], mixed[:, channels:]
            shifts = torch.zeros(size, 2, dtype=torch.int64)
        # The read-out, score and map need no more than float32 (they feed nothing back).
        readout = self.inverse(
            readout_real.transpose(0, 1).to(x.dtype), readout_imag.transpose(0, 1).to(x.dtype)
        )
        score, score_map = frame_score(x, readout, self.config, cells, projection)
        return readout, similarity.to(x.dtype), shifts, weights.to(x.dtype), score, score_map, inner

    def write(
        self,
        x: torch.Tensor,
        memory: torch.Tensor,
        sqnorm: torch.Tensor,
        usage_complement: torch.Tensor,
        writing_rate=None,
        cells=None,
        projection=None,
    ):
        """Eqs. (writing), (writing-vector), (cosine), (memory-usage), (writing-update)."""
        spectrum = self.feature_spectrum(x)
        return self._write(
            x,
            spectrum,
            self.inner_products(spectrum, memory),
            memory,
            sqnorm,
            usage_complement,
            writing_rate,
            cells,
            projection,
        )

    def step(
        self,
        x: torch.Tensor,
        memory: torch.Tensor,
        sqnorm: torch.Tensor,
        usage_complement: torch.Tensor,
        reading_rate=None,
        writing_rate=None,
        cells=None,
        projection=None,
    ):
        """Online learning in one pass: read and score, then write, sharing the DFT of x and <x, M_i>."""
        spectrum = self.feature_spectrum(x)
        *read, inner = self._read(x, spectrum, memory, sqnorm, reading_rate, cells, projection)
        written = self._write(
            x, spectrum, inner, memory, sqnorm, usage_complement, writing_rate, cells, projection
        )
        return (*read, *written)

    def _write(
        self,
        x,
        spectrum,
        inner,
        memory,
        sqnorm,
        usage_complement,
        writing_rate=None,
        cells=None,
        projection=None,
    ):
        if writing_rate is None:
            writing_rate = self.config.writing_rate
        x_norm, cube_norms = self.norms(x, sqnorm)
        cosine = inner / (x_norm * cube_norms)
        weights, complement = addressing_weights(cosine, writing_rate, self.config.tangent_write)
        if self.config.use_usage:
            weights, complement = usage_corrected(weights, complement, usage_complement.to(self.dtype))
        # 1 - u' = (1 - w)(1 - u): exact in complements, where u itself rounds to 1 in float32.
        new_usage_complement = (complement * usage_complement.to(self.dtype)).to(usage_complement.dtype)
        # Only the active cubes are rewritten (the graph returns them and the runtime puts them back
        # in place). ||M_i'||^2 = (1-w)^2 ||M_i||^2 + 2 w (1-w) <x, M_i> + w^2 ||x||^2,
        # in the lowering's dtype.
        # A cube is rewritten where w ||x|| is above 2^-24 ||M_i||: where the change w (x - M_i) is
        # one that float32 could hold (a fixed cut-off on w would skip writes into small cubes,
        # e.g. the initial random ones, that a large feature still moves).
        applied = weights * x_norm > NEGLIGIBLE_WEIGHT * cube_norms
        active = torch.nonzero(applied).squeeze(1)
        cubes = (
            memory.index_select(1, active) * complement[active][None, :, None]
            + weights[active][None, :, None] * spectrum[:, None, :]
        )
        rewritten = (
            complement * complement * sqnorm
            + 2.0 * weights * complement * inner
            + weights * weights * torch.square(x_norm)
        ).clamp_min(0.0)
        new_sqnorm = torch.where(applied, rewritten, sqnorm)
        if self.config.score != "nearest_cell":
            return active, cubes, new_sqnorm, new_usage_complement, weights.to(x.dtype)
        # The projected memory cells of the nearest-cell score take the same (linear) update.
        keep, take = complement[active].to(cells.dtype), weights[active].to(cells.dtype)
        written_cells = cells.index_select(0, active) * keep[:, None, None] + take[
            :, None, None
        ] * project_cells(x[None], projection)
        return active, cubes, new_sqnorm, new_usage_complement, weights.to(x.dtype), written_cells


class ReadGraph(nn.Module):
    """read.onnx: (feature (1, C, h, w), memory_spectrum, memory_sqnorm, reading_rate ()) -> readout,
    S, shifts, r, score."""

    def __init__(self, steps: FourierMemorySteps) -> None:
        super().__init__()
        self.steps = steps

    def forward(
        self,
        feature: torch.Tensor,
        memory_spectrum: torch.Tensor,
        memory_sqnorm: torch.Tensor,
        reading_rate: torch.Tensor | None = None,
        memory_cells: torch.Tensor | None = None,
        cell_projection: torch.Tensor | None = None,
    ):
        readout, *rest = self.steps.read(
            feature[0], memory_spectrum, memory_sqnorm, reading_rate, memory_cells, cell_projection
        )
        return (readout.unsqueeze(0), *rest)


class StepGraph(nn.Module):
    """step.onnx: read, score and write of one frame (the online loop's hot path) in one graph."""

    def __init__(self, steps: FourierMemorySteps) -> None:
        super().__init__()
        self.steps = steps

    def forward(
        self,
        feature: torch.Tensor,
        memory_spectrum: torch.Tensor,
        memory_sqnorm: torch.Tensor,
        usage_complement: torch.Tensor,
        reading_rate: torch.Tensor | None = None,
        writing_rate: torch.Tensor | None = None,
        memory_cells: torch.Tensor | None = None,
        cell_projection: torch.Tensor | None = None,
    ):
        readout, *rest = self.steps.step(
            feature[0],
            memory_spectrum,
            memory_sqnorm,
            usage_complement,
            reading_rate,
            writing_rate,
            memory_cells,
            cell_projection,
        )
        return (readout.unsqueeze(0), *rest)


class WriteGraph(nn.Module):
    """write.onnx: (feature, memory_spectrum, memory_sqnorm, usage_complement, writing_rate ()) -> new
    state, writing vector."""

    def __init__(self, steps: FourierMemorySteps) -> None:
        super().__init__()
        self.steps = steps

    def forward(
        self,
        feature: torch.Tensor,
        memory_spectrum: torch.Tensor,
        memory_sqnorm: torch.Tensor,
        usage_complement: torch.Tensor,
        writing_rate: torch.Tensor | None = None,
        memory_cells: torch.Tensor | None = None,
        cell_projection: torch.Tensor | None = None,
    ):
        return self.steps.write(
            feature[0],
            memory_spectrum,
            memory_sqnorm,
            usage_complement,
            writing_rate,
            memory_cells,
            cell_projection,
        )


def example_inputs(
    feature_shape: tuple[int, int, int], config: MemoryConfig, seed: int = 0, lowering: str = "op"
) -> dict[str, torch.Tensor]:
    """Representative inputs for tracing the graphs (values matter only for the exporter's checks)."""
    generator = torch.Generator().manual_seed(seed)
    channels, height, width = feature_shape
    frequencies = height * (width // 2 + 1)
    size, reading_rate, writing_rate = config.size, config.reading_rate, config.writing_rate
    projection = cell_projection(channels, config.cells_channels(channels))
    return {
        "memory_cells": torch.randn(size, height * width, projection.shape[1], generator=generator),
        "cell_projection": projection,
        "feature": torch.randn(1, channels, height, width, generator=generator),
        "memory_spectrum": torch.randn(
            frequencies, size, 2 * channels, generator=generator, dtype=SIMILARITY_DTYPE
        ).to(LOWERING_DTYPES[lowering]),
        "memory_sqnorm": (torch.rand(size, generator=generator, dtype=torch.float64) + 1.0).to(
            LOWERING_DTYPES[lowering]
        ),
        "usage_complement": 1.0 - torch.rand(size, generator=generator) * 0.5,
        "reading_rate": torch.tensor(float(reading_rate), dtype=torch.float32).reshape(RATE_SHAPES[lowering]),
        "writing_rate": torch.tensor(float(writing_rate), dtype=torch.float32).reshape(RATE_SHAPES[lowering]),
    }


#: onnxruntime's element type names -> ONNX's, for the graph written without the exporter.
_ONNX_TYPES = {
    "tensor(float)": TensorProto.FLOAT,
    "tensor(double)": TensorProto.DOUBLE,
    "tensor(int64)": TensorProto.INT64,
}


def apply_write_graph(
    feature_shape: tuple[int, int, int], config: MemoryConfig, lowering: str = "op"
) -> onnx.ModelProto:
    """apply_write.onnx: (memory_spectrum (K, N, 2C), written_cubes (k,), written_spectra (K, k, 2C)
    [, memory_cells (N, h w, c), written_cells (k, h w, c)]) -> the memory with those cubes replaced.

    The spectrum's cubes are its second axis, so the ScatterND indices (K, k, 2) pair every
    frequency with every written cube; the cells' cubes are their first axis (indices (k, 1)).
    Tensor types and shapes come from ``vismem.runtime.bundle.tensor_specs``; the number of
    written cubes is the symbolic size ``written``.
    """
    channels, height, width = feature_shape
    frequencies = height * (width // 2 + 1)
    specs = tensor_specs((1, 1), feature_shape, config.size, config.cells_channels(channels), lowering)
    inputs, outputs = graph_signatures(config.score)[APPLY_WRITE]

    def value_info(name: str) -> onnx.ValueInfoProto:
        spec = specs[name]
        shape = ["written" if size is None else size for size in spec.shape]
        return helper.make_tensor_value_info(name, _ONNX_TYPES[spec.element_type], shape)

    def constant(name: str, values: np.ndarray) -> onnx.NodeProto:
        return helper.make_node("Constant", [], [name], value=onnx.numpy_helper.from_array(values, name))

    nodes = [
        constant("frequency_index", np.arange(frequencies, dtype=np.int64).reshape(frequencies, 1, 1)),
        constant("frequency_count", np.array([frequencies], dtype=np.int64)),
        constant("one", np.array([1], dtype=np.int64)),
        constant("spectrum_axes", np.array([0, 2], dtype=np.int64)),
        helper.make_node("Shape", ["written_cubes"], ["cube_count"]),
        helper.make_node("Concat", ["frequency_count", "cube_count", "one"], ["index_shape"], axis=0),
        helper.make_node("Unsqueeze", ["written_cubes", "spectrum_axes"], ["cube_index"]),
        helper.make_node("Expand", ["frequency_index", "index_shape"], ["frequency_indices"]),
        helper.make_node("Expand", ["cube_index", "index_shape"], ["cube_indices"]),
        helper.make_node("Concat", ["frequency_indices", "cube_indices"], ["spectrum_indices"], axis=2),
        helper.make_node(
            "ScatterND", ["memory_spectrum", "spectrum_indices", "written_spectra"], ["new_memory_spectrum"]
        ),
    ]
    if config.score == "nearest_cell":
        nodes += [
            helper.make_node("Unsqueeze", ["written_cubes", "one"], ["cell_indices"]),
            helper.make_node(
                "ScatterND", ["memory_cells", "cell_indices", "written_cells"], ["new_memory_cells"]
            ),
        ]
    graph = helper.make_graph(
        nodes, APPLY_WRITE, [value_info(name) for name in inputs], [value_info(name) for name in outputs]
    )
    # The bundle writer checks it once written, as it does every graph.
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], ir_version=IR_VERSION)
