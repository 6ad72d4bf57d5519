"""The exported read/write graphs in onnxruntime vs the PyTorch module, for every variant and odd shapes."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from memory_oracle import OracleMemory

from vismem.core.errors import StateError
from vismem.export.memory_graphs import NEGLIGIBLE_WEIGHT, apply_write_graph, parseval_weights
from vismem.export.onnx_export import export_memory_graphs
from vismem.models.memory import (
    MemoryConfig,
    VisualMemory,
    cell_projection,
    project_cells,
)
from vismem.runtime.bundle import APPLY_WRITE, graph_signatures
from vismem.runtime.state import MemoryState, from_resident, to_resident

VARIANTS = {
    "paper": MemoryConfig(size=6),
    "cosine-read": MemoryConfig(size=6, translation_invariant_read=False),
    "softmax-write": MemoryConfig(size=6, tangent_write=False),
    "no-usage": MemoryConfig(size=6, use_usage=False),
    "top-k-density": MemoryConfig(size=6, score="top_k_density"),
    "nearest-cell": MemoryConfig(size=6, score="nearest_cell", cell_channels=3),
}


class OrtMemory:
    """Just enough of a runtime to drive the read and write graphs with numpy state, by input name."""

    def __init__(
        self, folder: Path, state: MemoryState, shape: tuple[int, int, int], config: MemoryConfig
    ) -> None:
        self.read_session = ort.InferenceSession(
            str(folder / "read.onnx"), providers=["CPUExecutionProvider"]
        )
        self.write_session = ort.InferenceSession(
            str(folder / "write.onnx"), providers=["CPUExecutionProvider"]
        )
        self.signatures = graph_signatures(config.score)
        self.projection = (
            cell_projection(shape[0], config.cells_channels(shape[0])).numpy()
            if config.score == "nearest_cell"
            else None
        )
        self.resident = to_resident(state, self.projection)
        self.shape = shape
        self.rates = _rates(config)

    def inputs(self, graph: str, x: np.ndarray) -> dict[str, np.ndarray]:
        available = {
            "feature": x[None].astype(np.float32),
            "memory_spectrum": self.resident.spectrum,
            "memory_sqnorm": self.resident.sqnorm,
            "usage_complement": self.resident.usage_complement,
            "memory_cells": self.resident.cells,
            "cell_projection": self.projection,
            **self.rates,
        }
        return {name: available[name] for name in self.signatures[graph][0]}

    def observe(self, x: np.ndarray) -> dict:
        read = dict(zip(self.signatures["read"][1], self.read_session.run(None, self.inputs("read", x))))
        written = dict(
            zip(self.signatures["write"][1], self.write_session.run(None, self.inputs("write", x)))
        )
        self.resident.apply_write(
            written["written_cubes"],
            written["written_spectra"],
            written["new_memory_sqnorm"],
            written["new_usage_complement"],
            written.get("written_cells"),
        )
        return {**read, **written}

    def state(self) -> MemoryState:
        return from_resident(self.resident, self.shape)


def _rates(config: MemoryConfig) -> dict[str, np.ndarray]:
    """The graphs' scalar rate inputs (bundle format 2) for a config."""
    return {
        "reading_rate": np.array(config.reading_rate, dtype=np.float32),
        "writing_rate": np.array(config.writing_rate, dtype=np.float32),
    }


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


CASES = [((8, 8, 8), "paper"), ((4, 6, 5), "paper"), *itertools.product([(5, 7, 3)], VARIANTS)]


@pytest.mark.parametrize(("shape", "variant"), CASES)
def test_graphs_follow_the_module_over_an_online_loop(tmp_path: Path, shape, variant: str) -> None:
    """Read-score-write for 30 frames: same shifts as the module, and as close to float64 truth.

    Both float32 implementations drift from the float64 oracle where the tangent makes the
    writing vector extremely sensitive (slope ~1e4 near cos = 0.99); the graphs must not
    drift more than the PyTorch reference does.
    """
    config = VARIANTS[variant]
    operators = export_memory_graphs(shape, config, tmp_path)
    assert operators["read"]["DFT"] >= 2 and operators["write"]["DFT"] >= 1
    reference = VisualMemory(shape, config, generator=torch.Generator().manual_seed(1))
    initial = MemoryState(reference.memory.numpy(), reference.usage.numpy())
    graphs = OrtMemory(tmp_path, initial, shape, config)
    oracle = OracleMemory(
        initial.memory.astype(np.float64),
        initial.usage.astype(np.float64),
        config.reading_rate,
        config.writing_rate,
        config.translation_invariant_read,
        config.tangent_write,
        config.use_usage,
    )
    rng = np.random.default_rng(2)
    base = rng.standard_normal(shape)
    for frame in range(30):
        if frame == 18:
            base = rng.standard_normal(shape)  # a new scene
        x = np.roll(
            base, (frame % shape[1], (3 * frame) % shape[2]), axis=(1, 2)
        ) + 0.2 * rng.standard_normal(shape)
        x = x.astype(np.float32)
        expected = reference.observe(torch.from_numpy(x))
        score = expected.score
        true_score, _ = oracle.observe(x.astype(np.float64))
        got = graphs.observe(x)
        np.testing.assert_array_equal(got["shifts"], expected.shifts.numpy(), err_msg=f"frame {frame}")
        if config.score == "global":  # the oracle scores the paper's way
            assert abs(float(got["score"]) - true_score) <= max(1e-5, 3 * abs(float(score) - true_score)), (
                f"frame {frame}"
            )
        else:  # free-running (memory may drift by 1e-3): a local score follows the few cells it picks
            assert abs(float(got["score"]) - float(score)) <= 1e-3, f"frame {frame}"
        state = graphs.state()
        module_error = _rel(reference.memory.numpy(), oracle.memory)
        assert _rel(state.memory, oracle.memory) <= max(1e-5, 3 * module_error), f"frame {frame}"
        assert _rel(state.memory, reference.memory.numpy()) <= 1e-3, f"frame {frame}"
        np.testing.assert_allclose(state.usage, oracle.usage, atol=1e-3)
        np.testing.assert_allclose(
            got["new_memory_sqnorm"], np.square(state.memory).sum((1, 2, 3)), rtol=1e-4
        )


def test_shifted_copy_is_recalled_only_with_translation_invariant_read(tmp_path: Path) -> None:
    shape = (16, 8, 8)
    rng = np.random.default_rng(3)
    x = rng.standard_normal(shape).astype(np.float32)
    shifted = np.roll(x, (3, 5), axis=(1, 2))
    similarity = {}
    for name in ("paper", "cosine-read"):
        folder = tmp_path / name
        folder.mkdir()
        export_memory_graphs(shape, VARIANTS[name], folder)
        reference = VisualMemory(shape, VARIANTS[name], generator=torch.Generator().manual_seed(0))
        graphs = OrtMemory(
            folder, MemoryState(reference.memory.numpy(), reference.usage.numpy()), shape, VARIANTS[name]
        )
        for _ in range(4):
            graphs.observe(x)
        got = graphs.observe(shifted)
        best = int(np.argmax(got["read_weights"]))
        similarity[name] = float(got["similarity"][best])
        if name == "paper":
            assert tuple(got["shifts"][best]) == (8 - 3, 8 - 5)  # roll(M, -(a, b)) aligns the cube with x
            np.testing.assert_allclose(got["readout"][0], shifted, atol=1e-2)
            assert float(got["score"]) < 1e-3
        else:
            assert float(got["score"]) > 0.5
    assert similarity["paper"] > 0.999 and similarity["cosine-read"] < 0.5


def test_graphs_use_only_standard_operators(tmp_path: Path) -> None:
    export_memory_graphs((8, 4, 4), VARIANTS["paper"], tmp_path)
    for name in ("read.onnx", "write.onnx"):
        model = onnx.load(str(tmp_path / name))
        assert {node.domain for node in model.graph.node} <= {"", "ai.onnx"}
        assert not any(
            initializer.data_location == onnx.TensorProto.EXTERNAL for initializer in model.graph.initializer
        )


def test_parseval_weights_give_inner_products() -> None:
    rng = np.random.default_rng(4)
    for height, width in [(8, 8), (5, 7), (3, 1), (4, 2)]:
        a, b = rng.standard_normal((2, height, width))
        fa, fb = np.fft.rfft2(a).ravel(), np.fft.rfft2(b).ravel()
        inner = (parseval_weights(height, width) * (fa.conj() * fb).real).sum() / (height * width)
        assert inner == pytest.approx(float((a * b).sum()), rel=1e-10, abs=1e-10)


def test_fused_step_equals_read_then_write(tmp_path: Path) -> None:
    shape = (12, 6, 5)
    config = VARIANTS["paper"]
    export_memory_graphs(shape, config, tmp_path)
    reference = VisualMemory(shape, config, generator=torch.Generator().manual_seed(5))
    graphs = OrtMemory(
        tmp_path, MemoryState(reference.memory.numpy(), reference.usage.numpy()), shape, config
    )
    step = ort.InferenceSession(str(tmp_path / "step.onnx"), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(6)
    base = rng.standard_normal(shape)
    for frame in range(10):
        x = (np.roll(base, (frame, 2 * frame), axis=(1, 2)) + 0.1 * rng.standard_normal(shape)).astype(
            np.float32
        )
        before = graphs.resident  # read before graphs.observe updates it in place
        fused = dict(
            zip(
                graph_signatures()["step"][1],
                step.run(
                    None,
                    {
                        "feature": x[None],
                        "memory_spectrum": before.spectrum,
                        "memory_sqnorm": before.sqnorm,
                        "usage_complement": before.usage_complement,
                        **_rates(config),
                    },
                ),
            )
        )
        separate = graphs.observe(x)
        for name, value in separate.items():
            np.testing.assert_allclose(
                fused[name], value, rtol=1e-5, atol=1e-5, err_msg=f"{name}, frame {frame}"
            )


def test_rates_are_graph_inputs_that_match_the_module_at_any_value(tmp_path: Path) -> None:
    """gamma_r and gamma_w are inputs (bundle format 2): other values than the exported ones give the
    module's results with those rates, so the runtime can tune them live without re-exporting."""
    shape = (6, 5, 4)
    config = VARIANTS["paper"]
    export_memory_graphs(shape, config, tmp_path)
    step = ort.InferenceSession(str(tmp_path / "step.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in step.get_inputs()][-2:] == ["reading_rate", "writing_rate"]
    assert all(i.shape == [] for i in step.get_inputs()[-2:])
    rng = np.random.default_rng(7)
    x = rng.standard_normal(shape).astype(np.float32)
    writes = {}
    for rates in ((5.0, 5.0), (0.5, 20.0), (12.0, 1.0)):
        tuned = MemoryConfig(size=config.size, reading_rate=rates[0], writing_rate=rates[1])
        reference = VisualMemory(shape, tuned, generator=torch.Generator().manual_seed(8))
        resident = to_resident(MemoryState(reference.memory.numpy(), reference.usage.numpy()))
        got = dict(
            zip(
                graph_signatures()["step"][1],
                step.run(
                    None,
                    {
                        "feature": x[None],
                        "memory_spectrum": resident.spectrum,
                        "memory_sqnorm": resident.sqnorm,
                        "usage_complement": resident.usage_complement,
                        **_rates(tuned),
                    },
                ),
            )
        )
        read = reference.read(torch.from_numpy(x))
        np.testing.assert_allclose(got["read_weights"], read.weights.numpy(), rtol=1e-4, atol=1e-6)
        reference.write(torch.from_numpy(x))
        np.testing.assert_allclose(
            1.0 - got["new_usage_complement"], reference.usage.numpy(), rtol=1e-4, atol=1e-6
        )
        writes[rates] = got["write_weights"]
    assert np.abs(writes[(0.5, 20.0)] - writes[(12.0, 1.0)]).max() > 1e-3  # the rate really changes the write


def test_write_returns_only_the_cubes_it_changes(tmp_path: Path) -> None:
    """A sharp writing vector rewrites one cube: the graph returns that cube alone, every other cube
    stays bit for bit as it was, and the result equals the module's dense write."""
    shape = (16, 8, 8)
    config = MemoryConfig(size=8)
    export_memory_graphs(shape, config, tmp_path)
    reference = VisualMemory(shape, config, generator=torch.Generator().manual_seed(9))
    rng = np.random.default_rng(10)
    x = rng.standard_normal(shape).astype(np.float32)
    reference.memory[3] = torch.from_numpy(x + 0.01 * rng.standard_normal(shape).astype(np.float32))
    graphs = OrtMemory(
        tmp_path, MemoryState(reference.memory.numpy(), reference.usage.numpy()), shape, config
    )
    before = graphs.resident.spectrum.copy()
    got = graphs.observe(x)
    expected = reference.write(torch.from_numpy(x)).numpy()
    assert got["written_cubes"].tolist() == np.flatnonzero(expected > NEGLIGIBLE_WEIGHT).tolist() == [3]
    assert got["written_spectra"].shape == (8 * 5, 1, 32)
    untouched = [cube for cube in range(8) if cube != 3]
    np.testing.assert_array_equal(graphs.resident.spectrum[:, untouched], before[:, untouched])
    assert _rel(graphs.state().memory, reference.memory.numpy()) <= 1e-5
    np.testing.assert_allclose(
        got["new_memory_sqnorm"], np.square(graphs.state().memory).sum((1, 2, 3)), rtol=1e-4
    )


def test_a_write_result_that_does_not_fit_changes_nothing() -> None:
    rng = np.random.default_rng(11)
    resident = to_resident(MemoryState(rng.standard_normal((4, 3, 4, 4)), np.zeros(4)))
    before = (resident.spectrum.copy(), resident.sqnorm.copy(), resident.usage_complement.copy())
    cubes = np.array([1, 7])  # 7 is not a cube of a 4-cube memory
    spectra = np.zeros((resident.spectrum.shape[0], 2, 6), dtype=np.float32)
    with pytest.raises(StateError, match="does not fit"):
        resident.apply_write(cubes, spectra, np.ones(4, np.float32), np.ones(4, np.float32))
    with pytest.raises(StateError, match="does not fit"):
        resident.apply_write(cubes[:1], spectra, np.ones(4, np.float32), np.ones(4, np.float32))
    for kept, original in zip((resident.spectrum, resident.sqnorm, resident.usage_complement), before):
        np.testing.assert_array_equal(kept, original)


def test_nearest_cell_graphs_track_the_memory_cells_and_learn_a_new_object(tmp_path: Path) -> None:
    """The nearest-cell read scores a new cell as novel; the writes keep the projected cells equal to
    the projection of the memory they hold, and a repeated object stops being novel."""
    shape = (16, 4, 4)
    config = MemoryConfig(size=4, score="nearest_cell", score_cells=1, cell_channels=8)
    export_memory_graphs(shape, config, tmp_path)
    reference = VisualMemory(shape, config, generator=torch.Generator().manual_seed(12))
    graphs = OrtMemory(
        tmp_path, MemoryState(reference.memory.numpy(), reference.usage.numpy()), shape, config
    )
    rng = np.random.default_rng(13)
    scene = rng.standard_normal(shape).astype(np.float32)
    for _ in range(8):
        graphs.observe(scene)
    assert float(graphs.observe(np.roll(scene, (1, 2), axis=(1, 2)))["score"]) < 0.05  # known ground, shifted
    with_object = scene.copy()
    with_object[:, 2, 1] = 3.0 * rng.standard_normal(16)
    first = graphs.observe(with_object)
    assert float(first["score"]) > 0.3 and np.unravel_index(np.argmax(first["score_map"]), (4, 4)) == (2, 1)
    for _ in range(8):
        got = graphs.observe(with_object)
    assert float(got["score"]) < 0.05
    derived = project_cells(
        torch.from_numpy(graphs.state().memory), torch.from_numpy(graphs.projection)
    ).numpy()
    np.testing.assert_allclose(graphs.resident.cells, derived, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("lowering", ["op", "matmul"])
@pytest.mark.parametrize("variant", ["paper", "nearest-cell"])
def test_apply_write_graph_puts_the_written_cubes_in_place(lowering: str, variant: str) -> None:
    """apply_write against numpy's index assignment, bit for bit, for no, one, some and every cube, on an
    odd feature shape (5 x 3: K = 10); the inputs and outputs are the signature's."""
    config, shape = VARIANTS[variant], (4, 5, 3)
    model = apply_write_graph(shape, config, lowering)
    onnx.checker.check_model(model)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    inputs, outputs = graph_signatures(config.score)[APPLY_WRITE]
    assert tuple(arg.name for arg in session.get_inputs()) == inputs
    assert tuple(arg.name for arg in session.get_outputs()) == outputs
    dtype = np.float64 if lowering == "op" else np.float32
    rng = np.random.default_rng(7)
    frequencies, cells = 5 * (3 // 2 + 1), (config.size, 15, config.cell_channels)
    for cubes in ([], [4], [0, 2, 5], list(range(config.size))):
        cubes = np.array(cubes, dtype=np.int64)
        feeds = {
            "memory_spectrum": rng.standard_normal((frequencies, config.size, 8)).astype(dtype),
            "written_cubes": cubes,
            "written_spectra": rng.standard_normal((frequencies, len(cubes), 8)).astype(dtype),
            "memory_cells": rng.standard_normal(cells).astype(np.float32),
            "written_cells": rng.standard_normal((len(cubes), *cells[1:])).astype(np.float32),
        }
        got = dict(zip(outputs, session.run(None, {name: feeds[name] for name in inputs})))
        spectrum = feeds["memory_spectrum"].copy()
        spectrum[:, cubes] = feeds["written_spectra"]
        np.testing.assert_array_equal(got["new_memory_spectrum"], spectrum)
        assert got["new_memory_spectrum"].dtype == dtype
        if "new_memory_cells" in got:
            memory_cells = feeds["memory_cells"].copy()
            memory_cells[cubes] = feeds["written_cells"]
            np.testing.assert_array_equal(got["new_memory_cells"], memory_cells)
