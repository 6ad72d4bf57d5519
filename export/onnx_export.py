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
from vismem.runtime.bundle import IR_VERSION, OPSET, graph_signatures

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
) -> dict[str, int]:
    """Export ``module`` to one self-contained ONNX file; returns its operator counts."""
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
    onnx.save_model(model, str(path))
    return check_graph(path, input_names, output_names)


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
    """read.onnx, write.onnx and the fused step.onnx for this feature shape and memory; op counts per graph.

    The rates are scalar inputs of the graphs (``reading_rate``, ``writing_rate``), traced with
    the config's values; the bundle manifest records those as the defaults the runtime binds.
    """
    steps = FourierMemorySteps(feature_shape, config)
    example = example_inputs(feature_shape, config)
    operators = {}
    for name, module in (
        ("read", ReadGraph(steps)),
        ("write", WriteGraph(steps)),
        ("step", StepGraph(steps)),
    ):
        inputs, outputs = graph_signatures(config.score)[name]
        arguments = tuple(example[input_name] for input_name in inputs)
        operators[name] = export_graph(module, arguments, inputs, outputs, directory / f"{name}.onnx", opset)
    if config.translation_invariant_read and operators["read"].get("DFT", 0) < 2:
        raise ExportError("read.onnx: expected the FFTs as ONNX DFT nodes, found none")
    return operators
