"""`vismem export`: encoder registry, bundle contents, parity at export, variants, INT8 and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import skimage.data
import torch

from vismem.core.errors import BundleError
from vismem.export import parity
from vismem.models.efficientnet_lite import load_pretrained_efficientnet_lite0
from vismem.models.encoders import ENCODERS, build_encoder, encoder_info
from vismem.runtime.bundle import FORMAT_VERSION, load_bundle, sha256_file
from vismem.runtime.engine import MemoryEngine
from vismem.tools.cli import main


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".partial-" in p.name or ".old-" in p.name)


# --------------------------------------------------------------------------- registry


@pytest.mark.parametrize("name", list(ENCODERS))
def test_registry_states_cut_and_feature_shape(name: str) -> None:
    info = encoder_info(name)
    torch.manual_seed(0)
    encoder = build_encoder(name)
    with torch.no_grad():
        feature = encoder(torch.zeros(1, 3, 128, 96))
    assert tuple(feature.shape[1:]) == info.feature_shape(96, 128) == (info.channels, 4, 3)
    assert info.layer and info.stride == 32 and info.channel_order == "RGB"
    assert not any(parameter.requires_grad for parameter in encoder.parameters())


def test_registry_rejects_bad_names_and_sizes() -> None:
    with pytest.raises(ValueError, match="unknown backbone 'vgg19'.*efficientnet_lite0"):
        encoder_info("vgg19")
    with pytest.raises(
        ValueError, match="width 250 is not a positive multiple of the efficientnet_lite0 stride 32"
    ):
        encoder_info("efficientnet_lite0").feature_shape(250, 256)


# --------------------------------------------------------------------------- the default bundle


def test_default_bundle_contents(default_bundle: Path) -> None:
    manifest = json.loads((default_bundle / "manifest.json").read_text())
    assert sorted(p.name for p in default_bundle.iterdir()) == [
        "apply_write.onnx",
        "apply_write_matmul.onnx",
        "encoder.onnx",
        "golden.npz",
        "manifest.json",
        "memory.npz",
        "read.onnx",
        "read_matmul.onnx",
        "step.onnx",
        "step_matmul.onnx",
        "write.onnx",
        "write_matmul.onnx",
    ]
    for name in ("read", "write", "step", "apply_write"):  # both DFT lowerings, listed with their dtype
        assert manifest["graphs"][name]["lowering"] == "op" and manifest["graphs"][name]["dtype"] == "float64"
        matmul = manifest["graphs"][f"{name}_matmul"]
        assert matmul["lowering"] == "matmul" and matmul["dtype"] == "float32"
        assert "DFT" not in matmul["operators"]
        assert matmul["operators"]["ScatterND" if name == "apply_write" else "MatMul"] >= 1
    assert manifest["format_version"] == FORMAT_VERSION == 8
    # The device-resident memory's scatter, checked bit for bit at export in both lowerings.
    assert manifest["parity"]["apply_write_mismatches"] == 0
    assert manifest["parity"]["matmul"]["apply_write_mismatches"] == 0
    assert manifest["backbone"]["name"] == "efficientnet_lite0"
    assert manifest["input"] == {
        **manifest["input"],
        "width": 256,
        "height": 256,
        "channel_order": "RGB",
        "resize": "INTER_AREA",
    }
    assert manifest["feature"] == {"channels": 320, "height": 8, "width": 8}
    assert manifest["memory"]["size"] == 100 and manifest["memory"]["read"] == "translation_invariant"
    for name, digest in manifest["files"].items():
        assert sha256_file(default_bundle / name) == digest
    read_graph = onnx.load(str(default_bundle / "read.onnx"))
    ops = [node.op_type for node in read_graph.graph.node]
    assert ops.count("DFT") >= 4  # rfft2 of x, the inverse of the N correlation surfaces and of f
    assert {node.domain for node in read_graph.graph.node} <= {"", "ai.onnx"}
    # Portable: IR 8 / opset 18 (onnxruntime 1.16 reads them), no one-sided inverse DFT.
    assert manifest["portability"]["ir_version"] == 8 and manifest["opset"] == 18
    assert manifest["portability"]["onnxruntime_tested"][0] == "1.16.3"
    for name in ("encoder", "read", "write", "step", "apply_write"):
        graph = onnx.load(str(default_bundle / f"{name}.onnx"))
        assert graph.ir_version == 8 and [(o.domain, o.version) for o in graph.opset_import] == [("", 18)], (
            name
        )
        for node in graph.graph.node:
            flags = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
            assert not (node.op_type == "DFT" and flags.get("onesided") and flags.get("inverse")), (
                name,
                node.name,
            )
    bundle = load_bundle(default_bundle)
    assert bundle.feature_shape == (320, 8, 8)
    assert manifest["memory"]["score"] == {
        "mode": "top_k_density",
        "cells": 2,
        "border": 1,
        "event_threshold": 0.4,
    }
    assert bundle.memory.score_border == 1  # the inner 6 x 6 of the 8 x 8 map


def test_the_default_score_border_leaves_at_least_half_the_map() -> None:
    """The export's default border: 1 on the 8 x 8 map of 256 px; narrowed where it would leave fewer
    than half the cells (a 4 x 4 map at 128 px would score 4 of 16), and none for the global score,
    which has no cells."""
    from vismem.core.memory_config import DEFAULT_MEMORY, default_score_border

    assert DEFAULT_MEMORY.score_border == 1
    borders = {size: default_score_border("top_k_density", size, size) for size in range(1, 12)}
    assert borders == {size: int(size >= 7) for size in range(1, 12)}
    assert (
        default_score_border("nearest_cell", 8, 10) == 1 and default_score_border("top_k_density", 8, 4) == 0
    )
    assert default_score_border("global", 8, 8) == 0
    for size, border in borders.items():  # always a border the export accepts
        assert 2 * (size - 2 * border) ** 2 >= size * size


def test_nearest_cell_bundle_carries_its_projection(
    small_score_bundles: dict[str, Path], tmp_path: Path
) -> None:
    """The nearest-cell bundle: the projection file (checksummed) the graphs and the runtime share."""
    folder = small_score_bundles["nearest_cell"]
    manifest = json.loads((folder / "manifest.json").read_text())
    assert (
        manifest["memory"]["score"]["mode"] == "nearest_cell"
        and manifest["memory"]["score"]["cell_channels"] == 64
    )
    assert manifest["graphs"]["step"]["inputs"][-2:] == ["memory_cells", "cell_projection"]
    assert manifest["graphs"]["step"]["outputs"][-1] == "written_cells" and manifest["parity"]["passed"]
    bundle = load_bundle(folder)
    projection = bundle.cell_projection()
    assert projection.shape == (320, 64) and manifest["files"]["cell_projection.npy"] == sha256_file(
        folder / "cell_projection.npy"
    )
    np.testing.assert_allclose(projection.T @ projection, np.eye(64), atol=1e-5)
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    (copy / "cell_projection.npy").unlink()
    with pytest.raises(BundleError, match="cell_projection.npy: missing"):
        load_bundle(copy)


def test_default_bundle_parity_report(default_bundle: Path) -> None:
    report = json.loads((default_bundle / "manifest.json").read_text())["parity"]
    assert report["passed"] is True
    assert report["encoder_inputs"] >= 6  # random and real frames
    assert report["encoder_max_rel_diff"] <= 1e-3 and report["encoder_min_cosine"] > 0.9999
    assert report["loop_frames"] == 100  # 50 frames through read + write, 50 through the fused step
    assert report["score_max_abs_diff"] <= 1e-4
    assert report["memory_max_rel_error"] <= 1e-3
    assert report["shift_mismatches"] == 0
    matmul = report["matmul"]  # the float32 lowering, held to the same bounds
    assert matmul["loop_frames"] == 100 and matmul["shift_mismatches"] == 0
    assert matmul["score_max_abs_diff"] <= 1e-4 and matmul["memory_max_rel_error"] <= 1e-3


def test_canonical_state_round_trip_through_the_runtime(default_bundle: Path) -> None:
    bundle = load_bundle(default_bundle)
    initial = bundle.initial_state()
    back = MemoryEngine(bundle, initial).state()
    assert np.abs(back.memory - initial.memory).max() <= 1e-5 * np.abs(initial.memory).max()
    np.testing.assert_array_equal(back.usage, initial.usage)


def test_loading_catches_missing_truncated_and_tampered_files(default_bundle: Path, tmp_path: Path) -> None:
    for damage, message in [
        ("missing", "write.onnx: missing"),
        ("truncated", "read.onnx: sha256"),
        ("tampered", "memory.npz: sha256"),
        ("manifest", "manifest.json: unreadable"),
    ]:
        copy = tmp_path / damage
        shutil.copytree(default_bundle, copy)
        if damage == "missing":
            (copy / "write.onnx").unlink()
        elif damage == "truncated":
            data = (copy / "read.onnx").read_bytes()
            (copy / "read.onnx").write_bytes(data[: len(data) // 2])
        elif damage == "tampered":
            data = bytearray((copy / "memory.npz").read_bytes())
            data[len(data) // 2] ^= 0xFF
            (copy / "memory.npz").write_bytes(bytes(data))
        else:
            (copy / "manifest.json").write_text("{not json")
        with pytest.raises(BundleError, match=message) as error:
            load_bundle(copy)
        assert "\n" not in str(error.value)


# --------------------------------------------------------------------------- variants, checkpoints, INT8


def test_ablation_variants_export_with_parity(tmp_path: Path) -> None:
    out = tmp_path / "ablation"
    args = [
        "export",
        "--out",
        str(out),
        "--input-size",
        "128",
        "--memory-size",
        "12",
        "--read",
        "cosine",
        "--write",
        "softmax",
        "--no-usage",
        "--reading-rate",
        "3",
        "--writing-rate",
        "0.5",
        "--exposure",
        "none",
        "--score-border",
        "1",
    ]
    assert main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["input"]["exposure"] == "none" and load_bundle(out).input.exposure == "none"
    assert manifest["memory"] == {
        **manifest["memory"],
        "size": 12,
        "read": "cosine",
        "write": "softmax",
        "usage": False,
        "reading_rate": 3.0,
        "writing_rate": 0.5,
    }
    assert manifest["memory"]["score"]["border"] == 1 and load_bundle(out).memory.score_border == 1
    assert manifest["parity"]["passed"] and manifest["feature"]["height"] == 4


def test_export_from_checkpoint_and_other_backbone(tmp_path: Path) -> None:
    checkpoint = tmp_path / "effnet.pt"
    torch.save({"state_dict": load_pretrained_efficientnet_lite0().state_dict()}, checkpoint)
    assert (
        main(
            [
                "export",
                "--out",
                str(tmp_path / "ckpt"),
                "--checkpoint",
                str(checkpoint),
                "--input-size",
                "96x64",
                "--memory-size",
                "8",
            ]
        )
        == 0
    )
    manifest = json.loads((tmp_path / "ckpt" / "manifest.json").read_text())
    assert manifest["backbone"]["weights"] == str(checkpoint)
    assert manifest["feature"] == {"channels": 320, "height": 2, "width": 3}
    assert (
        main(
            [
                "export",
                "--out",
                str(tmp_path / "mnv3"),
                "--backbone",
                "mobilenet_v3_small",
                "--input-size",
                "128",
                "--memory-size",
                "8",
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / "mnv3" / "manifest.json").read_text())["feature"]["channels"] == 576


def test_int8_encoder_is_optional_and_measured(tmp_path: Path) -> None:
    frames = tmp_path / "calibration"
    frames.mkdir()
    photo = skimage.data.astronaut()[:, :, ::-1]
    for index in range(8):
        cv2.imwrite(
            str(frames / f"frame{index:02d}.jpg"),
            np.ascontiguousarray(photo[index * 20 : index * 20 + 300, index * 25 : index * 25 + 300]),
        )
    out = tmp_path / "int8"
    assert (
        main(
            [
                "export",
                "--out",
                str(out),
                "--input-size",
                "128",
                "--memory-size",
                "8",
                "--int8",
                "--calibration",
                str(frames),
            ]
        )
        == 0
    )
    manifest = json.loads((out / "manifest.json").read_text())
    report = manifest["int8"]
    assert (out / "encoder.int8.onnx").is_file() and manifest["graphs"]["encoder_int8"][
        "file"
    ] == "encoder.int8.onnx"
    assert (
        report["feature_cosine_min"] > 0.9 and report["fp32_median_ms"] > 0 and report["int8_median_ms"] > 0
    )
    assert {node.op_type for node in onnx.load(str(out / "encoder.int8.onnx")).graph.node} >= {
        "QuantizeLinear",
        "DequantizeLinear",
    }
    load_bundle(out)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--backbone", "vgg19"], "unknown backbone 'vgg19'"),
        (["--input-size", "250"], "not a positive multiple of the efficientnet_lite0 stride 32"),
        (["--memory-size", "0"], "--memory-size must be >= 1"),
        (["--checkpoint", "WRONG"], "does not match efficientnet_lite0"),
        (["--checkpoint", "MISSING"], "file not found"),
        (["--int8"], "--int8 needs --calibration"),
        (["--writing-rate", "-1"], "--writing-rate must be >= 0.1 and <= 100, got -1"),
        (["--reading-rate", "1e300"], "--reading-rate must be >= 0.1 and <= 100, got 1e300"),
        (["--score-cells", "0"], "score cells and cell channels must be >= 1"),
        (["--score-border", "-1"], "--score-border must be >= 0, got -1"),
        (
            ["--score", "global", "--score-border", "1"],
            "a score border is for the local score modes, not global",
        ),
        (["--score-border", "1"], "--score-border: score border 1 leaves no cell of the 2x2 feature map"),
    ],
)
def test_bad_input_is_one_line_and_leaves_nothing(
    tmp_path: Path, capsys, extra: list[str], message: str
) -> None:
    wrong = tmp_path / "wrong.pt"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7), "fc.weight": torch.zeros(1000, 512)}, wrong)
    extra = [
        str(wrong) if arg == "WRONG" else str(tmp_path / "missing.pt") if arg == "MISSING" else arg
        for arg in extra
    ]
    out = tmp_path / "bundle"
    assert main(["export", "--out", str(out), "--input-size", "64", "--memory-size", "4", *extra]) == 2
    error = capsys.readouterr().err.strip()
    assert message in error and "\n" not in error and "Traceback" not in error
    assert not out.exists() and _leftovers(tmp_path) == []


def test_unwritable_or_occupied_output_is_refused(tmp_path: Path, capsys) -> None:
    assert main(["export", "--out", "/proc/vismem-bundle", "--input-size", "64"]) == 2
    assert "--out /proc/vismem-bundle: cannot create files" in capsys.readouterr().err
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "notes.txt").write_text("mine")
    assert main(["export", "--out", str(occupied), "--input-size", "64"]) == 2
    assert "not empty and is not a bundle" in capsys.readouterr().err
    assert (occupied / "notes.txt").read_text() == "mine"


def test_failed_parity_writes_no_bundle(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(parity, "MEMORY_TOLERANCE", 0.0)
    out = tmp_path / "bundle"
    assert main(["export", "--out", str(out), "--input-size", "64", "--memory-size", "4"]) == 2
    error = capsys.readouterr().err
    assert "parity check failed, no bundle written: memory relative error" in error
    assert not out.exists() and _leftovers(tmp_path) == []
