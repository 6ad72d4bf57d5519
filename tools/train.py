"""``vismem train``: long-term learning of the autoencoder (paper section V-A).

The same command runs in one process or as every process of a ``torchrun`` job::

    vismem train --data /data/coco --out runs/coco
    torchrun --nproc_per_node 8 -m vismem.tools.train --data /data/coco --out runs/coco

The loop itself lives in ``vismem.models.train``; this module only turns flags into a
``TrainConfig``. Each flag is named after the config field it sets (``--val-fraction`` sets
``val_fraction``) and takes its type and default from that field, so a default is written once,
in the dataclass; ``{default}`` in a help text shows it. See docs/training.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import types
import typing
from pathlib import Path
from typing import Any

from vismem.core import sizes
from vismem.core.errors import VismemError
from vismem.models.encoders import ENCODERS
from vismem.models.train import TrainConfig, train
from vismem.tools.cli import (
    NumberRange,
    OneLineParser,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    probability,
    seed_value,
    thread_count,
)

_FIELDS = {spec.name: spec for spec in dataclasses.fields(TrainConfig)}
_TYPES = typing.get_type_hints(TrainConfig)
#: Fields set by a flag of another name or shape: --input-size (both), --quiet, --resume's "last".
DERIVED_FIELDS = ("input_width", "input_height", "progress", "resume")
#: Fields with no flag: the schedule's floor stays as the dataclass sets it.
FIELDS_WITHOUT_FLAG = ("min_lr_ratio",)
#: The range of each numeric flag, checked as the flag is parsed (one line naming it).
FLAG_RANGES: dict[str, NumberRange] = {
    "val_fraction": NumberRange(float, 0, 1, open_high=True),
    "val_limit": positive_int,
    "frame_step": positive_int,
    "decoder_width": NumberRange(int, 1, 4096),
    "epochs": positive_int,
    "batch_size": positive_int,
    "lr": positive_float,
    "warmup_steps": non_negative_int,
    "weight_decay": non_negative_float,
    "encoder_lr_scale": non_negative_float,
    "crop_scale": NumberRange(float, 0, 1, open_low=True),
    "hflip": probability,
    "vflip": probability,
    "blur": probability,
    "brightness": NumberRange(float, 0, 5),  # a gain of exp(+-5) already turns a frame black or white
    "workers": NumberRange(int, 0, 256),
    "threads": thread_count,
    "seed": seed_value,
    "stop_after_epochs": positive_int,
}


def parse_size(text: str) -> tuple[int, int]:
    """'256' -> (256, 256); '320x256' -> (320, 256) as width x height (``vismem.core.sizes``)."""
    try:
        return sizes.parse_size(text)
    except VismemError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def config_default(name: str) -> Any:
    """``TrainConfig``'s default of field ``name``; None for a required field."""
    spec = _FIELDS[name]
    if spec.default is not dataclasses.MISSING:
        return spec.default
    if spec.default_factory is not dataclasses.MISSING:
        return spec.default_factory()
    return None


def _shown(value: Any) -> str:
    """A default as --help prints it: floats without trailing zeros (0.0 -> 0)."""
    return format(value, "g") if isinstance(value, float) else str(value)


def _value_type(name: str) -> type:
    """What one value of field ``name`` is: ``int | None`` -> int, ``list[str]`` -> str."""
    hint = _TYPES[name]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        hint = next(arg for arg in typing.get_args(hint) if arg is not type(None))
    if typing.get_origin(hint) is list:
        hint = typing.get_args(hint)[0]
    return hint


def _add(group: argparse._ArgumentGroup, name: str, help: str, *aliases: str, **options: Any) -> None:
    """Flag ``--NAME`` for config field ``name``: type, default and required from the field.

    A bool field that is False by default becomes a switch; ``options`` (metavar, nargs, choices,
    action, type) go to argparse as they are.
    """
    spec = _FIELDS[name]
    if _value_type(name) is bool:
        if config_default(name) is not False:
            raise TypeError(f"TrainConfig.{name}: a switch must default to False")
        options.setdefault("action", "store_true")
    else:
        options.setdefault("type", FLAG_RANGES.get(name, _value_type(name)))
    if spec.default is dataclasses.MISSING and spec.default_factory is dataclasses.MISSING:
        options["required"] = True
    else:
        options["default"] = config_default(name)
    flag = "--" + name.replace("_", "-")
    group.add_argument(
        flag, *aliases, dest=name, help=help.format(default=_shown(config_default(name))), **options
    )


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """Every ``vismem train`` flag, grouped as ``--help`` shows them."""
    parser = OneLineParser(
        prog=prog,
        description="Train the autoencoder (encoder + 5-block decoder, MSE reconstruction) on images, "
        "videos or COCO; checkpoints go to --out as last.pt/best.pt with a JSON config beside each. Works "
        "unchanged under 'torchrun --nproc_per_node N' (DDP: NCCL on CUDA, gloo on CPU; rank 0 logs and "
        "saves).",
    )
    _add_data_flags(parser.add_argument_group("data"))
    _add_model_flags(parser.add_argument_group("model"))
    _add_optimisation_flags(parser.add_argument_group("optimisation"))
    _add_augmentation_flags(parser.add_argument_group("augmentation (robot footage)"))
    _add_output_flags(parser.add_argument_group("output"))
    return parser


def _add_data_flags(data: argparse._ArgumentGroup) -> None:
    _add(
        data,
        "data",
        "image folders (recursive; .jpg .png .bmp .tif .webp), video files or folders of them, "
        "or a COCO root (train2017/ and val2017/ images; annotations are ignored)",
        nargs="+",
        metavar="PATH",
    )
    _add(
        data,
        "val",
        "validation data (default: COCO's val2017, else --val-fraction of --data held out)",
        nargs="+",
        metavar="PATH",
    )
    _add(data, "val_fraction", "share of --data held out for validation (default {default}; 0: none)")
    _add(data, "val_limit", "validate on at most N images (a fixed random subset)", metavar="N")
    _add(data, "frame_step", "take every K-th frame of videos (default {default})", metavar="K")
    _add(
        data,
        "exclude",
        "skip files whose name or path matches (repeatable), e.g. --exclude 'vtest.avi'",
        action="append",
        metavar="GLOB",
    )


def _add_model_flags(model: argparse._ArgumentGroup) -> None:
    _add(model, "encoder", f"encoder: {', '.join(ENCODERS)} (default {{default}})", "--backbone")
    _add(
        model,
        "encoder_weights",
        "local state dict of the backbone's full classifier (default: packaged "
        "ImageNet weights for efficientnet_lite0, random initialisation for the others)",
        metavar="FILE",
    )
    _add(model, "train_encoder", "train the encoder too (default: frozen; only the decoder learns)")
    _add(
        model,
        "decoder_width",
        "channels of the last decoder block; earlier blocks double it (default {default})",
    )
    size = (config_default("input_width"), config_default("input_height"))
    model.add_argument(
        "--input-size",
        type=parse_size,
        default=size,
        metavar="PX|WxH",
        help=f"training image size, a multiple of 32 (default {sizes.format_size(*size)})",
    )


def _add_optimisation_flags(optim: argparse._ArgumentGroup) -> None:
    _add(optim, "epochs", "epochs (default {default})")
    _add(optim, "batch_size", "images per step per process (default {default})")
    _add(optim, "lr", "peak AdamW learning rate (default {default}); warmup, then cosine to lr/10")
    _add(optim, "warmup_steps", "linear warmup steps (default min(500, 5%% of all steps))", metavar="N")
    _add(optim, "weight_decay", "AdamW weight decay (default {default})")
    _add(optim, "encoder_lr_scale", "with --train-encoder: encoder lr = lr x this (default {default})")
    _add(
        optim,
        "workers",
        "data loader worker processes per process (default {default}; 0: load in the main process)",
    )
    _add(
        optim,
        "threads",
        "CPU threads for PyTorch (default: PyTorch's; 1 is fastest on a busy machine; torchrun sets 1)",
        metavar="N",
    )
    _add(optim, "seed", "seed of initialisation, sample order and augmentation (default {default})")
    _add(optim, "device", "default: CUDA when present", choices=("auto", "cpu", "cuda"))
    _add(optim, "amp", "bfloat16 autocast on CUDA")


def _add_augmentation_flags(aug: argparse._ArgumentGroup) -> None:
    _add(
        aug,
        "crop_scale",
        "smallest random crop, as a share of the frame area (default {default}; 1: no crops)",
    )
    _add(aug, "hflip", "probability of a horizontal flip (default {default})")
    _add(aug, "vflip", "probability of a vertical flip (default {default})")
    _add(aug, "blur", "probability of a random linear motion blur (default {default})")
    _add(aug, "brightness", "brightness gain drawn from exp(+-B) (default {default}; 0: off)")


def _add_output_flags(out: argparse._ArgumentGroup) -> None:
    _add(out, "out", "run folder: last.pt, best.pt and their .json configs")
    _add(
        out,
        "resume",
        "continue from CKPT (default: --out/last.pt): weights, optimiser, epoch and step",
        nargs="?",
        const="last",
        metavar="CKPT",
        type=str,
    )
    _add(
        out,
        "stop_after_epochs",
        "train N epochs of the schedule in this run, then exit (continue later with --resume)",
        metavar="N",
    )
    _add(out, "force", "start over in an --out that already holds a checkpoint")
    _add(
        out,
        "preview",
        "after every epoch, write a PNG of held-out and then training images, each row above "
        "its reconstructions",
        metavar="PNG",
    )
    out.add_argument("--quiet", action="store_true", help="no progress bar")


def _check(args: argparse.Namespace) -> None:
    """One line naming the flag for a value the loop cannot use (the numbers' ranges are their
    flags' ``type=``, :data:`FLAG_RANGES`)."""
    if args.encoder not in ENCODERS:
        raise VismemError(
            f"--encoder: unknown backbone {args.encoder!r}; choose one of {', '.join(ENCODERS)}"
        )


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The parsed flags as a ``TrainConfig``: fields copied by name, then the few derived ones."""
    _check(args)
    settings = {
        name: getattr(args, name) for name in _FIELDS if name not in DERIVED_FIELDS + FIELDS_WITHOUT_FLAG
    }
    settings["input_width"], settings["input_height"] = args.input_size
    settings["progress"] = not args.quiet
    if args.resume is not None:
        settings["resume"] = args.out / "last.pt" if args.resume == "last" else Path(args.resume)
    return TrainConfig(**settings)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Parse the flags and train; prints one line per epoch and where the checkpoints are."""
    args = build_parser(prog).parse_args(argv)
    config = config_from_args(args)
    result = train(config, log=lambda line: print(line, flush=True))
    if result.history and _is_master():
        best = result.best_val_loss
        print(
            f"wrote {result.last} (epoch {result.epoch}, step {result.step}) and {result.best} "
            f"(best loss {best:.4f})",
            flush=True,
        )
    return 0


def _is_master() -> bool:
    return os.environ.get("RANK", "0") == "0"


if __name__ == "__main__":  # torchrun -m vismem.tools.train ... (or python -m)
    try:
        raise SystemExit(main(prog="vismem train"))
    except VismemError as error:
        print(f"vismem train: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
