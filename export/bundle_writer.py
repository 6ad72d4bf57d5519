"""Build a bundle: export the graphs into a temporary folder, check parity, then publish it.

Nothing appears at the output path until every graph is written and parity has passed; the
finished folder is moved into place with a rename, so a failed or interrupted export never
leaves a partial bundle behind.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import onnx
import torch

from vismem import __version__
from vismem.core.errors import VismemError
from vismem.core.memory_config import DEFAULT_MEMORY, default_score_border
from vismem.export.memory_graphs import apply_write_graph
from vismem.export.onnx_export import (
    DEFAULT_OPSET,
    check_float32,
    check_graph,
    export_encoder,
    export_graph,
    export_memory_graphs,
)
from vismem.export.parity import LOOP_FRAMES, ParityReport, run_parity
from vismem.models.encoders import DEFAULT_ENCODER, build_encoder, encoder_info
from vismem.models.memory import MemoryConfig, VisualMemory
from vismem.runtime import bundle as bundle_format
from vismem.runtime import golden
from vismem.runtime.bundle import load_bundle, parse_manifest, sha256_file
from vismem.runtime.state import MemoryState, save_state

DECODER_TOLERANCE = 1e-3  # max |onnxruntime - torch| relative to max |torch| of decoder.onnx


@dataclass
class ExportOptions:
    """Everything ``vismem export`` can set."""

    out: Path
    backbone: str = DEFAULT_ENCODER
    weights: Path | None = None
    input_width: int = 256
    input_height: int = 256
    #: None: DEFAULT_MEMORY with the default score border for the feature map (``default_memory``).
    memory: MemoryConfig | None = None
    opset: int = DEFAULT_OPSET
    seed: int = 0
    parity_frames: list[np.ndarray] | None = None
    int8_calibration: list[np.ndarray] | None = None
    force: bool = False
    #: How the runtime normalises a frame's exposure before the encoder (an EXPOSURE_MODES name).
    exposure: str = bundle_format.DEFAULT_EXPOSURE
    #: A ``vismem train`` checkpoint: its encoder replaces ``backbone``/``weights`` and its decoder
    #: is exported as decoder.onnx (feature -> image).
    training_checkpoint: Path | None = None


def default_real_frames() -> list[np.ndarray]:
    """Real photos for parity when the user gives none: scikit-image's bundled samples, as BGR."""
    try:
        from skimage import data
    except ImportError:
        raise VismemError(
            "parity needs real frames: pass --frames SRC, or pip install scikit-image"
        ) from None
    return [
        np.ascontiguousarray(getattr(data, name)()[:, :, ::-1])
        for name in ("astronaut", "coffee", "chelsea", "rocket")
    ]


def check_output_folder(out: Path, force: bool) -> None:
    """Refuse outputs we could not write or would clobber: one line naming the folder."""
    parent = out.resolve().parent
    if out.exists() and not out.is_dir():
        raise VismemError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / bundle_format.MANIFEST).exists():
            raise VismemError(
                f"--out {out}: folder exists, is not empty and is not a bundle; choose another path"
            )
        if not force:
            raise VismemError(f"--out {out}: a bundle already exists there; pass --force to replace it")
    if not parent.is_dir():
        raise VismemError(f"--out {out}: parent folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise VismemError(f"--out {out}: parent folder {parent} is not writable")


def build_manifest(options: ExportOptions, feature_shape: tuple[int, int, int], operators: dict) -> dict:
    info = encoder_info(options.backbone)
    config = options.memory
    signatures = bundle_format.graph_signatures(config.score)
    graphs = {}
    for name in bundle_format.REQUIRED_GRAPHS:
        inputs, outputs = signatures[bundle_format.SAME_SIGNATURE.get(name, name)]
        graphs[name] = {"file": f"{name}.onnx", "inputs": list(inputs), "outputs": list(outputs)}
        memory_graph = bundle_format.graph_lowering(name)
        if memory_graph:
            lowering = memory_graph[1]
            graphs[name].update(lowering=lowering, dtype=bundle_format.DFT_LOWERINGS[lowering])
        graphs[name]["operators"] = operators.get(name, {})
    score = {
        "mode": config.score,
        "cells": config.score_cells,
        "border": config.score_border,
        "event_threshold": config.mode.event_threshold,
    }
    if config.score == "nearest_cell":
        channels = config.cells_channels(feature_shape[0])
        score.update(
            cell_channels=channels,
            projection=bundle_format.CELL_PROJECTION,
            note=f"cells projected by a fixed random orthonormal map to {channels} channels"
            if channels < feature_shape[0]
            else "cells compared in all channels",
        )
    return {
        "format": bundle_format.FORMAT,
        "format_version": bundle_format.FORMAT_VERSION,
        "vismem_version": __version__,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "backbone": {
            "name": info.name,
            "layer": info.layer,
            "weights": str(options.weights or options.training_checkpoint or "") or info.pretrained,
            "stride": info.stride,
        },
        "input": {
            "width": options.input_width,
            "height": options.input_height,
            "channel_order": info.channel_order,
            "mean": list(info.mean),
            "std": list(info.std),
            "resize": "INTER_AREA",
            "exposure": options.exposure,
            "exposure_target": bundle_format.DEFAULT_EXPOSURE_TARGET,
            "layout": "NCHW float32, pixels x exposure gain / 255 then (x - mean) / std",
        },
        "feature": dict(zip(("channels", "height", "width"), feature_shape)),
        "memory": {
            "size": config.size,
            "reading_rate": config.reading_rate,
            "writing_rate": config.writing_rate,
            "read": config.read_variant,
            "write": config.write_variant,
            "usage": config.use_usage,
            "representation": bundle_format.REPRESENTATION,
            "initialisation": f"kaiming-uniform, seed {options.seed}",
            "score": score,
        },
        "opset": options.opset,
        "portability": {
            "ir_version": bundle_format.IR_VERSION,
            "onnxruntime_tested": list(bundle_format.ONNXRUNTIME_TESTED),
            "golden": {
                "file": bundle_format.GOLDEN,
                "frames": LOOP_FRAMES,
                "tolerance": golden.TOLERANCE,
                "sequence_tolerance": golden.SEQUENCE_TOLERANCE,
                "recorded_with": golden.software_versions(),
            },
            "lowerings": {
                lowering: {
                    "dtype": dtype,
                    "tolerance": golden.LOWERING_TOLERANCES[lowering][0],
                    "sequence_tolerance": golden.LOWERING_TOLERANCES[lowering][1],
                }
                for lowering, dtype in bundle_format.DFT_LOWERINGS.items()
            },
        },
        "graphs": graphs,
        "files": {},
    }


def export_feature_shape(backbone: str, width: int, height: int) -> tuple[int, int, int]:
    """The feature shape (C, h, w) ``backbone`` gives at this input size; a one-line VismemError if none."""
    try:
        return encoder_info(backbone).feature_shape(width, height)
    except ValueError as error:
        raise VismemError(str(error)) from None


def default_memory(height: int, width: int) -> MemoryConfig:
    """The memory an export writes unless told otherwise, for an (h, w) feature map: DEFAULT_MEMORY with
    its score border narrowed by ``default_score_border``."""
    return replace(DEFAULT_MEMORY, score_border=default_score_border(DEFAULT_MEMORY.score, height, width))


def write_bundle(options: ExportOptions, progress=print) -> tuple[Path, ParityReport]:
    """Export, verify and publish a bundle at ``options.out``; raises VismemError on any failure.

    Everything is written into a staging folder beside ``out``, checked against PyTorch, sealed
    with its hashes and only then moved into place: a failed export leaves nothing behind.
    """
    feature_shape = export_feature_shape(options.backbone, options.input_width, options.input_height)
    if options.memory is None:
        options = replace(options, memory=default_memory(*feature_shape[1:]))
    try:
        options.memory.scored_cells(*feature_shape[1:])
    except ValueError as error:
        raise VismemError(f"--score-border: {error}; give a smaller one (0 scores every cell)") from None
    if options.exposure not in bundle_format.EXPOSURE_MODES:
        raise VismemError(
            f"--exposure must be one of {', '.join(bundle_format.EXPOSURE_MODES)}, got {options.exposure!r}"
        )
    check_output_folder(options.out, options.force)
    torch.manual_seed(options.seed)  # random-initialised backbones are reproducible
    encoder, decoder, training = _networks(options)
    staging = _staging_folder(options.out)
    try:
        operators = _export_graphs(options, encoder, decoder, feature_shape, staging, progress)
        state = _initial_memory(options, feature_shape, staging)
        manifest = build_manifest(options, feature_shape, operators)
        if decoder is not None:
            manifest["graphs"]["decoder"] = {
                "file": "decoder.onnx",
                "inputs": ["feature"],
                "outputs": ["image"],
                "operators": operators["decoder"],
                # what the encoder saw: this bundle's preprocessing, its exposure gain included
                "output": "the encoder's input, as input.layout says",
            }
            manifest["training"] = {
                "checkpoint": str(options.training_checkpoint),
                **training["progress"],
                "input": [training["input"]["width"], training["input"]["height"]],
            }
        _seal(staging, manifest)
        report = _verify(options, encoder, decoder, state, staging, manifest, progress)
        load_bundle(staging)  # what we publish must load
        _publish(staging, options.out)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return options.out, report


def _networks(options: ExportOptions) -> tuple[torch.nn.Module, torch.nn.Module | None, dict | None]:
    """The encoder to export, and the decoder and training record when it comes from a training checkpoint."""
    try:
        if options.training_checkpoint is None:
            return build_encoder(options.backbone, options.weights), None, None
        from vismem.models.autoencoder import load_autoencoder

        autoencoder, training = load_autoencoder(options.training_checkpoint)
        if training["model"]["encoder"] != options.backbone:
            raise ValueError(
                f"--checkpoint {options.training_checkpoint}: trained with {training['model']['encoder']}, "
                f"not {options.backbone}"
            )
        return autoencoder.encoder, autoencoder.decoder, training
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        raise VismemError(str(error)) from None


def _staging_folder(out: Path) -> Path:
    """A private folder beside ``out`` (same file system, so publishing it is a rename)."""
    try:
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.resolve().parent))
        staging.chmod(0o755)
    except OSError as error:
        raise VismemError(f"--out {out}: cannot create files next to it ({error.strerror})") from None
    return staging


def _export_graphs(
    options: ExportOptions,
    encoder: torch.nn.Module,
    decoder: torch.nn.Module | None,
    feature_shape: tuple[int, int, int],
    staging: Path,
    progress,
) -> dict:
    """encoder.onnx, the memory graphs and the decoder; returns each graph's operator counts."""
    progress(
        f"exporting {options.backbone} encoder at {options.input_width}x{options.input_height} "
        f"-> feature {feature_shape}"
    )
    operators = {
        "encoder": export_encoder(
            encoder, options.input_width, options.input_height, staging / "encoder.onnx", options.opset
        )
    }
    progress(f"exporting memory read/write graphs (N={options.memory.size})")
    operators.update(export_memory_graphs(feature_shape, options.memory, staging, options.opset))
    operators.update(_export_apply_write(feature_shape, options.memory, staging))
    if decoder is not None:
        progress("exporting the decoder (feature -> image)")
        operators["decoder"] = export_graph(
            decoder,
            (torch.zeros(1, *feature_shape),),
            ("feature",),
            ("image",),
            staging / "decoder.onnx",
            options.opset,
        )
    return operators


def _export_apply_write(
    feature_shape: tuple[int, int, int], config: MemoryConfig, staging: Path
) -> dict[str, dict[str, int]]:
    """apply_write.onnx in each lowering (the device-resident memory's scatter); operator counts."""
    operators = {}
    signature = bundle_format.graph_signatures(config.score)[bundle_format.APPLY_WRITE]
    for lowering in bundle_format.DFT_LOWERINGS:
        name = bundle_format.graph_name(bundle_format.APPLY_WRITE, lowering)
        path = staging / f"{name}.onnx"
        onnx.save_model(apply_write_graph(feature_shape, config, lowering), str(path))
        operators[name] = check_graph(path, *signature)
        if lowering == "matmul":
            check_float32(path)
    return operators


def _initial_memory(
    options: ExportOptions, feature_shape: tuple[int, int, int], staging: Path
) -> MemoryState:
    """The seeded initial memory (and the nearest-cell projection), saved into the bundle."""
    initial = VisualMemory(
        feature_shape, options.memory, generator=torch.Generator().manual_seed(options.seed)
    )
    state = MemoryState(
        initial.memory.numpy(), initial.usage.numpy(), usage_complement=initial.usage_complement.numpy()
    )
    save_state(staging / bundle_format.INITIAL_STATE, state)
    if options.memory.score == "nearest_cell":
        np.save(
            staging / bundle_format.CELL_PROJECTION,
            initial.projection.numpy().astype(np.float32),
            allow_pickle=False,
        )
    return state


def _verify(
    options: ExportOptions,
    encoder: torch.nn.Module,
    decoder: torch.nn.Module | None,
    state: MemoryState,
    staging: Path,
    manifest: dict,
    progress,
) -> ParityReport:
    """Parity against PyTorch, the INT8 encoder and the golden records; seals the manifest again.

    Raises VismemError when parity fails: no bundle without parity.
    """
    progress("checking parity against PyTorch")
    bundle = load_bundle(staging, golden=False)  # recorded below, from this very bundle
    frames = options.parity_frames or default_real_frames()
    report, features = run_parity(bundle, encoder, options.memory, state, frames)
    manifest["parity"] = report.as_dict()
    if decoder is not None:
        difference = manifest["parity"]["decoder_max_rel_diff"] = _decoder_parity(
            staging / "decoder.onnx", encoder, decoder, bundle
        )
        if difference > DECODER_TOLERANCE:
            raise VismemError(
                f"parity check failed, no bundle written: decoder differs by {difference:.2e} (relative) "
                f"> {DECODER_TOLERANCE:g}"
            )
    if options.int8_calibration:
        from vismem.export.quantize import quantize_encoder

        progress(f"quantizing the encoder to INT8 on {len(options.int8_calibration)} calibration frames")
        manifest["int8"] = quantize_encoder(bundle, staging / "encoder.int8.onnx", options.int8_calibration)
        manifest["graphs"]["encoder_int8"] = {
            "file": "encoder.int8.onnx",
            "inputs": ["image"],
            "outputs": ["feature"],
        }
    if report.passed:
        progress(f"recording golden outputs for 'vismem check' ({len(features)} frames)")
        np.savez(staging / bundle_format.GOLDEN, **golden.record(bundle, frames[0], features))
    _seal(staging, manifest)
    if not report.passed:
        raise VismemError("parity check failed, no bundle written: " + "; ".join(report.failures))
    return report


def _decoder_parity(path: Path, encoder: torch.nn.Module, decoder: torch.nn.Module, bundle) -> float:
    """max |onnxruntime - torch| / max |torch| of decoder.onnx on the features of random inputs."""
    from vismem.runtime.engine import open_session

    session = open_session(path, ["CPUExecutionProvider"], None)
    worst = 0.0
    with torch.no_grad():
        for seed in range(2):
            image = torch.randn(
                1, 3, bundle.input.height, bundle.input.width, generator=torch.Generator().manual_seed(seed)
            )
            feature = encoder.eval()(image)
            expected = decoder.eval()(feature).numpy()
            got = session.run(["image"], {"feature": feature.numpy()})[0]
            worst = max(worst, float(np.abs(got - expected).max() / max(np.abs(expected).max(), 1e-12)))
    return worst


def _seal(folder: Path, manifest: dict) -> None:
    """Record every file's sha256 and write the manifest."""
    parse_manifest({**manifest, "files": {}}, str(folder / bundle_format.MANIFEST))
    manifest["files"] = {
        path.name: sha256_file(path)
        for path in sorted(folder.iterdir())
        if path.name != bundle_format.MANIFEST
    }
    (folder / bundle_format.MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")


def _publish(staging: Path, out: Path) -> None:
    """Move the finished bundle into place; an old bundle there is replaced only at the very end."""
    if out.exists():
        retired = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, retired)
        os.replace(staging, out)
        shutil.rmtree(retired, ignore_errors=True)
    else:
        os.replace(staging, out)
