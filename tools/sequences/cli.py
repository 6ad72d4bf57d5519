"""``python -m vismem.tools.sequences``: write the constructed sequences (the package docstring)."""

from __future__ import annotations

import argparse
from pathlib import Path

from vismem.tools.sequences.common import GROUNDS, MIN_FRAMES, PREFLIGHT_FRAMES
from vismem.tools.sequences.registry import SEQUENCES, write_sequence


def _table() -> str:
    return "\n".join(f"  {name:16} {spec.role:9} {spec.difficulty}" for name, spec in SEQUENCES.items())


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from vismem.tools import sequences

    parser = argparse.ArgumentParser(
        prog=prog,
        description="Write hard labelled test sequences with preflight clips and event lists.",
        epilog="sequences (name, role, difficulty):\n"
        + _table()
        + "\n\n"
        + sequences.__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--out", type=Path, default=Path("runs/sequences"), help="output folder (default runs/sequences)"
    )
    parser.add_argument(
        "--name",
        action="append",
        choices=list(SEQUENCES),
        help="a sequence to write (repeatable; default all)",
    )
    parser.add_argument("--all", action="store_true", help="write every sequence (the default)")
    parser.add_argument(
        "--frames",
        type=int,
        help=f"shorten each sequence to at most N frames (N >= {MIN_FRAMES}; default: full length)",
    )
    parser.add_argument(
        "--preflight-frames", type=int, default=PREFLIGHT_FRAMES, help=f"default {PREFLIGHT_FRAMES}"
    )
    parser.add_argument(
        "--ground",
        choices=GROUNDS,
        default="auto",
        help="aerial photos of opencv-doc (aero), scikit-image textures, or aero if found (auto)",
    )
    parser.add_argument("--images", help="folder holding aero1.jpg and aero3.jpg")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.frames is not None and args.frames < MIN_FRAMES:
        parser.error(f"--frames: at least {MIN_FRAMES}, got {args.frames}")
    if args.preflight_frames < 1:
        parser.error(f"--preflight-frames: at least 1, got {args.preflight_frames}")
    names = list(SEQUENCES) if args.all or not args.name else list(dict.fromkeys(args.name))
    for name in names:
        frames = None if args.frames is None else min(args.frames, SEQUENCES[name].full_frames)
        written = write_sequence(
            args.out, name, frames, args.ground, args.images, args.seed, args.preflight_frames
        )
        sequence, files = written.sequence, written.files
        print(
            f"wrote {files.video} ({sequence.role}, {len(sequence.frames)} frames, "
            f"ground: {sequence.ground}), "
            f"{files.preflight} and {files.labels} (labels {sequence.label_frames})"
        )
    return 0
