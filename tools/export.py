"""``vismem export``: a backbone (packaged pretrained, local weights, or a ``vismem train`` checkpoint)
-> a verified bundle."""

from __future__ import annotations

import argparse
from pathlib import Path

from vismem.core import sizes
from vismem.core.errors import VismemError
from vismem.core.memory_config import (
    DEFAULT_MEMORY,
    DEFAULT_SCORE,
    RATE_RANGE,
    READ_VARIANTS,
    SCORE_MODES,
    WRITE_VARIANTS,
    MemoryConfig,
    default_score_border,
)
from vismem.export.bundle_writer import ExportOptions, export_feature_shape, write_bundle
from vismem.export.onnx_export import DEFAULT_OPSET
from vismem.models.encoders import DEFAULT_ENCODER, ENCODERS
from vismem.runtime.bundle import DEFAULT_EXPOSURE, EXPOSURE_MODES
from vismem.tools.cli import NumberRange, OneLineParser, seed_value

#: Memory cubes: each is a backbone feature map (EfficientNet-Lite0 at 256 px: 80 KB), so 10000 is
#: most of a gigabyte of memory, far beyond the paper's N = 100.
MEMORY_SIZE = NumberRange(int, 1, 10_000)
SCORE_BORDER = NumberRange(int, 0)  # its upper bound is the feature map's (MemoryConfig.scored_cells)
#: gamma_r, gamma_w: finite and at most the live parameters' INT_READ_RATE / INT_WRITE_RATE maximum
#: (a float32 in the bundle; 1e300 would become inf). The lower bound, > 0, is MemoryConfig's own.
RATE = NumberRange(float, *RATE_RANGE)  # gamma_r, gamma_w: the range MemoryConfig holds them to


def parse_size(text: str) -> tuple[int, int]:
    """'256' -> (256, 256); '320x256' -> (320, 256) as width x height (``vismem.core.sizes``)."""
    try:
        return sizes.parse_size(text)
    except VismemError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def read_frames(source: str, limit: int) -> list:
    """Up to ``limit`` frames (BGR) spread evenly over an image folder or video."""
    from vismem.core.sources import open_source

    with open_source(source) as frames:
        images = [frame.image for frame in frames]
    if not images:
        raise VismemError(f"--frames {source}: no frames")
    step = max(1, len(images) // limit)
    return images[::step][:limit]


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=prog,
        description="Export the encoder and the memory read/write steps to ONNX, check them against PyTorch, "
        "and write a bundle for 'vismem run'.",
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="bundle folder to write (must not exist, or --force)"
    )
    parser.add_argument(
        "--backbone",
        help=f"encoder: {', '.join(ENCODERS)} (default {DEFAULT_ENCODER}, "
        "or the one a training checkpoint was trained with)",
    )
    parser.add_argument(
        "--checkpoint",
        type=Path,
        help="a 'vismem train' checkpoint (last.pt/best.pt: its encoder, plus its decoder as decoder.onnx), "
        "or local weights for the backbone (a state dict of its full classifier, torchvision naming); "
        "default: packaged ImageNet weights for efficientnet_lite0, random initialisation for the others",
    )
    parser.add_argument(
        "--input-size",
        type=parse_size,
        metavar="PX|WxH",
        help="encoder input size, a multiple of the backbone stride (default 256: an 8x8 feature map; "
        "for a training checkpoint, the size it was trained at)",
    )
    parser.add_argument(
        "--exposure",
        choices=tuple(EXPOSURE_MODES),
        default=DEFAULT_EXPOSURE,
        help="how the runtime normalises each frame's exposure before the encoder: "
        + "; ".join(f"{name}: {what}" for name, what in EXPOSURE_MODES.items())
        + f" (default {DEFAULT_EXPOSURE})",
    )
    memory = DEFAULT_MEMORY  # the defaults, written once: in core.memory_config
    parser.add_argument(
        "--memory-size",
        type=MEMORY_SIZE,
        default=memory.size,
        metavar="N",
        help=f"number of memory cubes N, up to {MEMORY_SIZE.high:g} (default {memory.size})",
    )
    parser.add_argument(
        "--reading-rate",
        type=RATE,
        default=memory.reading_rate,
        help=f"gamma_r, {RATE.describe()} (default {memory.reading_rate:g})",
    )
    parser.add_argument(
        "--writing-rate",
        type=RATE,
        default=memory.writing_rate,
        help=f"gamma_w, {RATE.describe()} (default {memory.writing_rate:g})",
    )
    parser.add_argument(
        "--read",
        choices=tuple(READ_VARIANTS),
        default=memory.read_variant,
        help="memory read: FFT cross-correlation (paper) or the plain cosine ablation",
    )
    parser.add_argument(
        "--write",
        choices=tuple(WRITE_VARIANTS),
        default=memory.write_variant,
        help="writing vector: softmax(gamma tan(pi/2 D)) (paper) or softmax(gamma D) ablation",
    )
    parser.add_argument("--no-usage", action="store_true", help="ablation: write without the usage vector")
    modes = "; ".join(f"{mode.name} = {mode.summary}" for mode in SCORE_MODES.values())
    parser.add_argument(
        "--score",
        choices=tuple(SCORE_MODES),
        default=DEFAULT_SCORE,
        help=f"how a frame is scored (default {DEFAULT_SCORE}): {modes}. Measured on labelled clips in "
        "docs/results.md",
    )
    parser.add_argument(
        "--score-cells",
        type=int,
        default=memory.score_cells,
        metavar="K",
        help="cells the local scores average: a small object covers one or two "
        f"(default {memory.score_cells})",
    )
    parser.add_argument(
        "--score-border",
        type=SCORE_BORDER,
        metavar="B",
        help="the local scores leave out the B cells next to each edge of the map, where a moving "
        f"camera brings ground in and out and a thing is half-seen (default {memory.score_border} "
        "where that leaves at least half the cells, else 0, and 0 for --score global; 0 = every cell)",
    )
    parser.add_argument(
        "--cell-channels",
        type=int,
        default=memory.cell_channels,
        metavar="C",
        help=f"nearest_cell: project cells to this many channels to keep it fast (default "
        f"{memory.cell_channels}; the backbone's channel count or more = no projection)",
    )
    parser.add_argument(
        "--opset",
        type=int,
        default=DEFAULT_OPSET,
        help=f"ONNX opset: {DEFAULT_OPSET}, the one the compatibility matrix tests",
    )
    parser.add_argument(
        "--seed", type=seed_value, default=0, help="seed of the random initial memory (default 0)"
    )
    parser.add_argument(
        "--frames",
        metavar="SRC",
        help="real frames (image folder or video) for the parity check; "
        "default: scikit-image's sample photos",
    )
    parser.add_argument(
        "--int8", action="store_true", help="also write encoder.int8.onnx (static quantization)"
    )
    parser.add_argument(
        "--calibration",
        metavar="SRC",
        help="frames for INT8 calibration (image folder or video; needed with --int8)",
    )
    parser.add_argument("--force", action="store_true", help="replace an existing bundle at --out")
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Parse the flags, export, print where the bundle is and its parity numbers."""
    args = build_parser(prog).parse_args(argv)
    training_checkpoint = _training_checkpoint(args)
    args.backbone = args.backbone or DEFAULT_ENCODER
    if args.backbone not in ENCODERS:
        raise VismemError(
            f"--backbone: unknown backbone {args.backbone!r}; choose one of {', '.join(ENCODERS)}"
        )
    if args.opset != DEFAULT_OPSET:
        raise VismemError(
            f"--opset {args.opset}: bundles are exported at opset {DEFAULT_OPSET} (IR 8), which every "
            f"onnxruntime from 1.16 runs and the compatibility matrix tests"
        )
    if args.int8 and not args.calibration:
        raise VismemError("--int8 needs --calibration SRC: frames that look like the mission's")
    if args.checkpoint is not None and not args.checkpoint.is_file():
        raise VismemError(f"--checkpoint {args.checkpoint}: file not found")
    width, height = args.input_size or (ExportOptions.input_width, ExportOptions.input_height)
    if args.score_border is None:
        feature_shape = export_feature_shape(args.backbone, width, height)
        args.score_border = default_score_border(args.score, *feature_shape[1:])
    config = _memory_config(args)
    options = ExportOptions(
        out=args.out,
        backbone=args.backbone,
        weights=None if training_checkpoint else args.checkpoint,
        input_width=width,
        input_height=height,
        memory=config,
        opset=args.opset,
        seed=args.seed,
        parity_frames=read_frames(args.frames, 8) if args.frames else None,
        int8_calibration=read_frames(args.calibration, 64) if args.int8 else None,
        force=args.force,
        exposure=args.exposure,
        training_checkpoint=training_checkpoint,
    )
    out, report = write_bundle(options)
    print(
        f"parity: encoder max rel diff {report.encoder_max_rel_diff:.1e}, "
        f"score max diff {report.score_max_abs_diff:.1e}, "
        f"memory rel error {report.memory_max_rel_error:.1e}, shifts identical"
        + (f" ({report.shift_near_ties} float32 near-ties)" if report.shift_near_ties else "")
    )
    print(f"wrote bundle {out}/")
    return 0


def _training_checkpoint(args: argparse.Namespace) -> Path | None:
    """The --checkpoint if it is a training checkpoint (vismem train): it then sets the backbone and
    input size."""
    if args.checkpoint is None or not args.checkpoint.is_file():
        return None
    from vismem.models.autoencoder import is_training_checkpoint, read_checkpoint

    if not is_training_checkpoint(args.checkpoint):
        return None  # backbone weights
    try:
        trained = read_checkpoint(args.checkpoint)[1]
    except ValueError as error:
        raise VismemError(f"--checkpoint: {error}") from None
    trained_with = trained["model"]["encoder"]
    args.input_size = args.input_size or (trained["input"]["width"], trained["input"]["height"])
    if args.backbone not in (None, trained_with):
        raise VismemError(
            f"--checkpoint {args.checkpoint}: trained with backbone {trained_with}, not {args.backbone}"
        )
    args.backbone = trained_with
    return args.checkpoint


def _memory_config(args: argparse.Namespace) -> MemoryConfig:
    try:
        return MemoryConfig(
            size=args.memory_size,
            reading_rate=args.reading_rate,
            writing_rate=args.writing_rate,
            translation_invariant_read=READ_VARIANTS[args.read],
            tangent_write=WRITE_VARIANTS[args.write],
            use_usage=not args.no_usage,
            score=args.score,
            score_cells=args.score_cells,
            cell_channels=args.cell_channels,
            score_border=args.score_border,
        )
    except ValueError as error:
        raise VismemError(str(error)) from None
