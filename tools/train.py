"""``vismem train``: long-term learning of the autoencoder (paper section V-A).

The same command runs in one process or as every process of a ``torchrun`` job::

    vismem train --data /data/coco --out runs/coco
    torchrun --nproc_per_node 8 -m vismem.tools.train --data /data/coco --out runs/coco

The loop itself lives in ``vismem.models.train``; this module only turns flags into a
``TrainConfig``. See docs/training.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vismem.core.errors import VismemError
from vismem.models.decoder import DEFAULT_WIDTH
from vismem.models.encoders import DEFAULT_ENCODER, ENCODERS


def parse_size(text: str) -> tuple[int, int]:
    """'256' -> (256, 256); '320x256' -> (320, 256) as width x height."""
    from vismem.tools.export import parse_size as parse

    return parse(text)


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Train the autoencoder (encoder + 5-block decoder, MSE reconstruction) on images, videos or COCO; "
        "checkpoints go to --out as last.pt/best.pt with a JSON config beside each. Works unchanged under "
        "'torchrun --nproc_per_node N' (DDP: NCCL on CUDA, gloo on CPU; rank 0 logs and saves).",
    )
    data = parser.add_argument_group("data")
    data.add_argument("--data", nargs="+", required=True, metavar="PATH",
                      help="image folders (recursive; .jpg .png .bmp .tif .webp), video files or folders of them, "
                      "or a COCO root (train2017/ and val2017/ images; annotations are ignored)")
    data.add_argument("--val", nargs="+", default=[], metavar="PATH",
                      help="validation data (default: COCO's val2017, else --val-fraction of --data held out)")
    data.add_argument("--val-fraction", type=float, default=0.05, help="share of --data held out for validation (default 0.05; 0: none)")
    data.add_argument("--val-limit", type=int, metavar="N", help="validate on at most N images (a fixed random subset)")
    data.add_argument("--frame-step", type=int, default=10, metavar="K", help="take every K-th frame of videos (default 10)")
    data.add_argument("--exclude", action="append", default=[], metavar="GLOB",
                      help="skip files whose name or path matches (repeatable), e.g. --exclude 'vtest.avi'")
    model = parser.add_argument_group("model")
    model.add_argument("--encoder", "--backbone", dest="encoder", default=DEFAULT_ENCODER,
                       help=f"encoder: {', '.join(ENCODERS)} (default {DEFAULT_ENCODER})")
    model.add_argument("--encoder-weights", metavar="FILE",
                       help="local state dict of the backbone's full classifier (default: packaged ImageNet weights "
                       "for efficientnet_lite0, random initialisation for the others)")
    model.add_argument("--train-encoder", action="store_true",
                       help="train the encoder too (default: frozen; only the decoder learns)")
    model.add_argument("--decoder-width", type=int, default=DEFAULT_WIDTH,
                       help=f"channels of the last decoder block; earlier blocks double it (default {DEFAULT_WIDTH})")
    model.add_argument("--input-size", type=parse_size, default=(256, 256), metavar="PX|WxH",
                       help="training image size, a multiple of 32 (default 256)")
    optim = parser.add_argument_group("optimisation")
    optim.add_argument("--epochs", type=int, default=10, help="epochs (default 10)")
    optim.add_argument("--batch-size", type=int, default=32, help="images per step per process (default 32)")
    optim.add_argument("--lr", type=float, default=1e-3, help="peak AdamW learning rate (default 1e-3); warmup, then cosine to lr/10")
    optim.add_argument("--warmup-steps", type=int, metavar="N", help="linear warmup steps (default min(500, 5%% of all steps))")
    optim.add_argument("--weight-decay", type=float, default=1e-4, help="AdamW weight decay (default 1e-4)")
    optim.add_argument("--encoder-lr-scale", type=float, default=0.1, help="with --train-encoder: encoder lr = lr x this (default 0.1)")
    optim.add_argument("--workers", type=int, default=2, help="data loader worker processes per process (default 2; 0: load in the main process)")
    optim.add_argument("--threads", type=int, metavar="N",
                       help="CPU threads for PyTorch (default: PyTorch's; 1 is fastest on a busy machine; torchrun sets 1)")
    optim.add_argument("--seed", type=int, default=0, help="seed of initialisation, sample order and augmentation (default 0)")
    optim.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: CUDA when present")
    optim.add_argument("--amp", action="store_true", help="bfloat16 autocast on CUDA")
    aug = parser.add_argument_group("augmentation (robot footage)")
    aug.add_argument("--crop-scale", type=float, default=0.25, help="smallest random crop, as a share of the frame area (default 0.25; 1: no crops)")
    aug.add_argument("--hflip", type=float, default=0.5, help="probability of a horizontal flip (default 0.5)")
    aug.add_argument("--vflip", type=float, default=0.0, help="probability of a vertical flip (default 0)")
    aug.add_argument("--blur", type=float, default=0.3, help="probability of a random linear motion blur (default 0.3)")
    aug.add_argument("--brightness", type=float, default=0.3, help="brightness gain drawn from exp(+-B) (default 0.3; 0: off)")
    out = parser.add_argument_group("output")
    out.add_argument("--out", type=Path, required=True, help="run folder: last.pt, best.pt and their .json configs")
    out.add_argument("--resume", nargs="?", const="last", metavar="CKPT",
                     help="continue from CKPT (default: --out/last.pt): weights, optimiser, epoch and step")
    out.add_argument("--stop-after-epochs", type=int, metavar="N",
                     help="train N epochs of the schedule in this run, then exit (continue later with --resume)")
    out.add_argument("--force", action="store_true", help="start over in an --out that already holds a checkpoint")
    out.add_argument("--preview", type=Path, metavar="PNG",
                     help="after every epoch, write a PNG of held-out and then training images, each row above its reconstructions")
    out.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def config_from_args(args: argparse.Namespace):
    from vismem.models.train import TrainConfig

    checks = [
        (args.epochs >= 1, f"--epochs must be >= 1, got {args.epochs}"),
        (args.batch_size >= 1, f"--batch-size must be >= 1, got {args.batch_size}"),
        (args.lr > 0, f"--lr must be > 0, got {args.lr}"),
        (args.workers >= 0, f"--workers must be >= 0, got {args.workers}"),
        (args.threads is None or args.threads >= 1, f"--threads must be >= 1, got {args.threads}"),
        (args.frame_step >= 1, f"--frame-step must be >= 1, got {args.frame_step}"),
        (0 <= args.val_fraction < 1, f"--val-fraction must be in [0, 1), got {args.val_fraction}"),
        (0 < args.crop_scale <= 1, f"--crop-scale must be in (0, 1], got {args.crop_scale}"),
        (args.decoder_width >= 1, f"--decoder-width must be >= 1, got {args.decoder_width}"),
        (args.encoder in ENCODERS, f"--encoder: unknown backbone {args.encoder!r}; choose one of {', '.join(ENCODERS)}"),
    ]
    for ok, message in checks:
        if not ok:
            raise VismemError(message)
    width, height = args.input_size
    resume = None if args.resume is None else (args.out / "last.pt" if args.resume == "last" else Path(args.resume))
    return TrainConfig(
        data=list(args.data), out=args.out, val=list(args.val), val_fraction=args.val_fraction, val_limit=args.val_limit,
        frame_step=args.frame_step, exclude=list(args.exclude), encoder=args.encoder, encoder_weights=args.encoder_weights,
        train_encoder=args.train_encoder, decoder_width=args.decoder_width, input_width=width, input_height=height,
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, warmup_steps=args.warmup_steps,
        weight_decay=args.weight_decay, encoder_lr_scale=args.encoder_lr_scale, crop_scale=args.crop_scale,
        hflip=args.hflip, vflip=args.vflip, blur=args.blur, brightness=args.brightness, workers=args.workers,
        threads=args.threads, seed=args.seed, device=args.device, amp=args.amp, resume=resume, stop_after_epochs=args.stop_after_epochs,
        force=args.force, preview=args.preview, progress=not args.quiet,
    )


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Parse the flags and train; prints one line per epoch and where the checkpoints are."""
    from vismem.models.train import train

    args = build_parser(prog).parse_args(argv)
    config = config_from_args(args)
    result = train(config, log=lambda line: print(line, flush=True))
    if result.history and _is_master():
        best = result.best_val_loss
        print(f"wrote {result.last} (epoch {result.epoch}, step {result.step}) and {result.best} (best loss {best:.4f})", flush=True)
    return 0


def _is_master() -> bool:
    import os

    return os.environ.get("RANK", "0") == "0"


if __name__ == "__main__":  # torchrun -m vismem.tools.train ... (or python -m)
    try:
        raise SystemExit(main(prog="vismem train"))
    except VismemError as error:
        print(f"vismem train: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
