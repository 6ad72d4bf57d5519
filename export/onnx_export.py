"""Torch modules -> ONNX files with the dynamo exporter, checked for what the runtime needs.

The dynamo exporter is the one that turns ``torch.fft`` into the standard ONNX ``DFT`` operator
(the legacy exporter refuses ``fft_rfft2``). Every written graph is checked: valid ONNX, only
standard-domain operators (no custom ops a drone's onnxruntime would lack), and exactly the
input and output names the bundle manifest promises.
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from collections import Counter
from pathlib import Path

import onnx
import torch
from torch import nn

from vismem.export.memory_graphs import (
    FourierMemorySteps,
    ReadGraph,
    StepGraph,
    WriteGraph,
    example_inputs,
)
from vismem.models.memory import MemoryConfig
from vismem.runtime.bundle import (
    DFT_LOWERINGS,
    IR_VERSION,
    MEMORY_GRAPHS,
    OPSET,
    graph_name,
    graph_signatures,
)

#: The opset the dynamo exporter produces natively (a request for an older one silently gives 18).
#: 17 is the first with ``DFT``; every onnxruntime from 1.16 on implements 18.
DEFAULT_OPSET = OPSET
# IR_VERSION (runtime.bundle) is written into every graph: the one opset 18 needs, which
# onnxruntime 1.16 reads (the exporter writes IR 10, which releases before 1.18 refuse).

STANDARD_DOMAINS = {"", "ai.onnx"}


class ExportError(RuntimeError):
    """An export that did not produce a graph the runtime can use."""


def export_graph(
    module: nn.Module,
    inputs: tuple[torch.Tensor, ...],
    input_names: tuple[str, ...],
    output_names: tuple[str, ...],
    path: Path,
    opset: int = DEFAULT_OPSET,
    rewrite=None,
) -> dict[str, int]:
    """Export ``module`` to one self-contained ONNX file; returns its operator counts.

    ``rewrite`` (ModelProto -> ModelProto), if given, transforms the exported graph before it is saved.
    """
    module = module.eval()
    log = io.StringIO()
    with warnings.catch_warnings(), contextlib.redirect_stdout(log), _quiet_loggers():
        warnings.simplefilter("ignore")
        try:
            program = torch.onnx.export(
                module,
                inputs,
                dynamo=True,
                input_names=list(input_names),
                output_names=list(output_names),
                opset_version=opset,
                external_data=False,
            )
        except Exception as error:  # the exporter raises many types; the user needs the gist
            detail = " ".join(str(error).split())[:300]
            raise ExportError(f"ONNX export of {type(module).__name__} failed: {detail}") from error
    model = program.model_proto
    model.ir_version = IR_VERSION
    if rewrite is not None:
        model = rewrite(model)
    onnx.save_model(model, str(path))
    return check_graph(path, input_names, output_names)


#: Reductions and arg-reductions with a ``keepdims`` attribute (default 1).
REDUCTIONS = (
    "ReduceSum",
    "ReduceMean",
    "ReduceL2",
    "ReduceMax",
    "ReduceMin",
    "ReduceProd",
    "ArgMax",
    "ArgMin",
)


def keep_reduced_dims(model: onnx.ModelProto) -> onnx.ModelProto:
    """Every reduction to a 0-d tensor rewritten as keepdims=1 followed by Squeeze (same values).

    OpenVINO's execution provider leaves a keepdims=0 reduction to 0-d on the CPU (measured with
    onnxruntime-openvino 1.24); with all its dims kept at 1 and squeezed it takes the node.
    """
    inferred = onnx.shape_inference.infer_shapes(model)
    ranks = {
        value.name: len(value.type.tensor_type.shape.dim)
        for value in (*inferred.graph.value_info, *inferred.graph.output)
        if value.type.tensor_type.HasField("shape")
    }
    nodes = []
    for node in model.graph.node:
        keep = next((attribute for attribute in node.attribute if attribute.name == "keepdims"), None)
        if node.op_type in REDUCTIONS and keep is not None and keep.i == 0 and ranks.get(node.output[0]) == 0:
            keep.i = 1
            scalar = node.output[0]
            node.output[0] = f"{scalar}_kept"
            nodes.append(node)
            nodes.append(
                onnx.helper.make_node("Squeeze", [node.output[0]], [scalar], name=f"{node.name}_squeeze")
            )
        else:
            nodes.append(node)
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    return model


def check_float32(path: Path) -> None:
    """Refuse a graph with a DFT or any float64 tensor (the lowering accelerators must run whole)."""
    model = onnx.shape_inference.infer_shapes(onnx.load(str(path)))
    graph = model.graph
    double = onnx.TensorProto.DOUBLE
    doubles = [
        value.name
        for value in (*graph.input, *graph.output, *graph.value_info)
        if value.type.tensor_type.elem_type == double
    ] + [tensor.name for tensor in graph.initializer if tensor.data_type == double]
    casts = [
        node.name
        for node in _all_nodes(graph)
        if node.op_type == "Cast" and any(a.name == "to" and a.i == double for a in node.attribute)
    ]
    dft = [node.name for node in _all_nodes(graph) if node.op_type == "DFT"]
    if doubles or casts or dft:
        raise ExportError(
            f"{path.name}: the matmul lowering must be float32 without DFT, "
            f"has float64 {doubles[:3] + casts[:3]} "
            f"and DFT nodes {dft[:3]}"
        )


@contextlib.contextmanager
def _quiet_loggers():
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)
    try:
        yield
    finally:
        logging.disable(previous)


def check_graph(path: Path, input_names: tuple[str, ...], output_names: tuple[str, ...]) -> dict[str, int]:
    """Validate a written graph; returns {op_type: count}."""
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    custom = sorted({node.domain for node in _all_nodes(model.graph)} - STANDARD_DOMAINS)
    if custom:
        raise ExportError(f"{path.name}: uses non-standard operator domains {custom}")
    inputs = tuple(value.name for value in model.graph.input)
    outputs = tuple(value.name for value in model.graph.output)
    if inputs != tuple(input_names) or outputs != tuple(output_names):
        raise ExportError(
            f"{path.name}: graph has inputs {inputs} and outputs {outputs}, "
            f"expected {input_names} and {output_names}"
        )
    return dict(Counter(node.op_type for node in _all_nodes(model.graph)))


def _all_nodes(graph: onnx.GraphProto):
    for node in graph.node:
        yield node
        for attribute in node.attribute:
            if attribute.type == onnx.AttributeProto.GRAPH:
                yield from _all_nodes(attribute.g)


def export_encoder(
    encoder: nn.Module, width: int, height: int, path: Path, opset: int = DEFAULT_OPSET
) -> dict[str, int]:
    """encoder.onnx: image (1, 3, H, W) float32, preprocessed -> feature (1, C, h, w)."""
    image = torch.zeros(1, 3, height, width)
    return export_graph(encoder, (image,), ("image",), ("feature",), path, opset)


def export_memory_graphs(
    feature_shape: tuple[int, int, int], config: MemoryConfig, directory: Path, opset: int = DEFAULT_OPSET
) -> dict[str, dict[str, int]]:
    """read, write and the fused step in each DFT lowering for this feature shape and memory; op counts per
    graph (``read.onnx``, ``read_matmul.onnx``, ...: ``vismem.runtime.bundle.graph_name``).

    The rates are scalar inputs of the graphs (``reading_rate``, ``writing_rate``), traced with
    the config's values; the bundle manifest records those as the defaults the runtime binds.
    The matmul lowering is checked to hold no DFT and no float64 tensor.
    """
    operators = {}
    for lowering in DFT_LOWERINGS:
        steps = FourierMemorySteps(feature_shape, config, lowering)
        example = example_inputs(feature_shape, config, lowering=lowering)
        rewrite = keep_reduced_dims if lowering == "matmul" else None
        for graph, module in zip(MEMORY_GRAPHS, (ReadGraph(steps), WriteGraph(steps), StepGraph(steps))):
            inputs, outputs = graph_signatures(config.score)[graph]
            arguments = tuple(example[input_name] for input_name in inputs)
            name = graph_name(graph, lowering)
            path = directory / f"{name}.onnx"
            operators[name] = export_graph(module, arguments, inputs, outputs, path, opset, rewrite)
            if lowering == "matmul":
                check_float32(path)
    if config.translation_invariant_read and operators["read"].get("DFT", 0) < 2:
        raise ExportError("read.onnx: expected the FFTs as ONNX DFT nodes, found none")
    return operators
