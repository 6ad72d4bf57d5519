"""The ``vismem`` command line: one entry point, one subcommand per job.

Each subcommand lives in its own module, which exposes ``main(argv, prog) -> int`` with its
own argparse parser (so ``python -m`` on the module works the same); modules are imported only
when their subcommand runs, so the base (runtime-only) install never imports torch just to print
``--help`` or ``--version``.
"""

from __future__ import annotations

import argparse
import importlib
import math
import re
import sys
from dataclasses import dataclass

from vismem import __version__
from vismem.core.errors import VismemError


@dataclass(frozen=True)
class Subcommand:
    """A subcommand: its module (relative to ``vismem``), one-line help, and the extra it needs."""

    module: str
    help: str
    extra: str | None = None


SUBCOMMANDS: dict[str, Subcommand] = {
    "demo": Subcommand(
        "tools.demo", "the main job on the bundled defaults: build, learn the first scene, run bikes.mp4"
    ),
    "train": Subcommand(
        "tools.train",
        "long-term learning: train the autoencoder on images, videos or COCO (torchrun-able)",
        "train",
    ),
    "export": Subcommand(
        "tools.export",
        "export encoder + memory read/write to ONNX, verified against PyTorch, as a bundle",
        "train",
    ),
    "check": Subcommand(
        "tools.check", "on the device: verify a bundle and reproduce its golden outputs with this onnxruntime"
    ),
    "learn": Subcommand(
        "tools.learn", "short-term learning: write uninteresting images or a video into the memory"
    ),
    "run": Subcommand(
        "tools.run", "the online loop on a camera, file, folder or stream; persistent memory, events"
    ),
    "report": Subcommand(
        "tools.report", "a run folder -> map.png, events.geojson/.kml and one self-contained report.html"
    ),
    "eval": Subcommand(
        "tools.evaluate", "labelled video -> AUC-OP, precision, AUC-ROC against naive baselines; plots"
    ),
    "bench": Subcommand(
        "tools.bench", "per-stage latency of a bundle in onnxruntime (preprocess, encoder, read, write)"
    ),
    "ablation": Subcommand(
        "tools.memory_ablation",
        "reproduce the paper's memory ablations (section VII-A to VII-C) as plots",
        "train",
    ),
}


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line: 'vismem SUBCOMMAND: error: ...', exit status 2.

    A value refused by one of the :class:`NumberRange` types reads as a sentence about its flag:
    ``--budget must be >= 0 and <= 1000, got -1``.
    """

    def error(self, message: str) -> None:  # type: ignore[override]
        refused = re.fullmatch(r"argument ([^\s:/]+)[^:]*: (must .*)", message)
        if refused:
            message = f"{refused.group(1)} {refused.group(2)}"
        raise VismemError(f"{message} (see --help)")


class NumberRange:
    """An argparse ``type=``: one number of ``kind`` (int or float), finite, within the bounds.

    ``low``/``high`` are inclusive unless ``open_low``/``open_high``; None leaves that side open.
    A refused value raises ``argparse.ArgumentTypeError`` saying what was expected, which
    :class:`OneLineParser` prints as one line naming the flag. Every numeric flag of every
    subcommand goes through one of these, so the range of each is written once, at the flag.
    """

    def __init__(
        self,
        kind: type = float,
        low: float | None = None,
        high: float | None = None,
        *,
        open_low: bool = False,
        open_high: bool = False,
    ) -> None:
        self.kind, self.low, self.high = kind, low, high
        self.open_low, self.open_high = open_low, open_high
        self.__name__ = kind.__name__  # what argparse calls the type in its own messages

    def __call__(self, text: str) -> int | float:
        try:
            value = self.kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"invalid {self.kind.__name__} value: {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
        if not self.accepts(value):
            raise argparse.ArgumentTypeError(f"must be {self.describe()}, got {text}")
        return value

    def accepts(self, value: float) -> bool:
        """Whether ``value`` lies within the bounds."""
        if self.low is not None and (value <= self.low if self.open_low else value < self.low):
            return False
        return self.high is None or not (value >= self.high if self.open_high else value > self.high)

    def describe(self) -> str:
        """The bounds as the error message says them: ">= 1", "> 0", ">= 0 and <= 5"."""
        bounds = []
        if self.low is not None:
            bounds.append(f"{'>' if self.open_low else '>='} {_shown(self.low)}")
        if self.high is not None:
            bounds.append(f"{'<' if self.open_high else '<='} {_shown(self.high)}")
        return " and ".join(bounds) or "a finite number"


def _shown(bound: float) -> str:
    """A bound as a person writes it: 4294967295, 0.1, 3600."""
    return str(int(bound)) if float(bound).is_integer() else f"{bound:g}"


non_negative_float = NumberRange(float, 0)
positive_float = NumberRange(float, 0, open_low=True)
probability = NumberRange(float, 0, 1)
positive_int = NumberRange(int, 1)
non_negative_int = NumberRange(int, 0)
#: onnxruntime and PyTorch intra-op threads (the default, no flag, is the library's own: all cores).
thread_count = NumberRange(int, 1, 1024)
#: A random seed: what numpy's and PyTorch's generators both take.
seed_value = NumberRange(int, 0, 2**32 - 1)


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vismem",
        description="Visual memory for robotic interestingness: train, export to ONNX, "
        "run onboard with MAVLink.",
    )
    parser.add_argument("--version", action="version", version=f"vismem {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for name, subcommand in SUBCOMMANDS.items():
        extra = f" [needs vismem[{subcommand.extra}]]" if subcommand.extra else ""
        subparsers.add_parser(name, help=subcommand.help + extra, add_help=False)
    return parser


def _load(name: str):
    subcommand = SUBCOMMANDS[name]
    try:
        return importlib.import_module(f"vismem.{subcommand.module}")
    except ModuleNotFoundError as error:
        if subcommand.extra and error.name and error.name.split(".")[0] != "vismem":
            raise UsageError(
                f"'vismem {name}' needs the '{subcommand.extra}' extra ({error.name} is not installed): "
                f"pip install 'vismem[{subcommand.extra}]'"
            ) from error
        raise


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    # Top-level parse only decides which subcommand runs; the subcommand parses the rest itself.
    known, _ = parser.parse_known_args(argv[:1] if argv and argv[0] in SUBCOMMANDS else argv)
    if known.command is None:
        parser.print_help()
        return 0
    try:
        module = _load(known.command)
        return int(module.main(argv[1:], prog=f"vismem {known.command}") or 0)
    except (UsageError, VismemError) as error:
        print(f"vismem {known.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vismem {known.command}: interrupted", file=sys.stderr)
        return 130


def entry() -> int:
    """The ``vismem`` console script: this process is ours, so onnxruntime sessions may share one pool."""
    from vismem.runtime.engine import allow_global_thread_pool

    allow_global_thread_pool()
    return main()


if __name__ == "__main__":
    raise SystemExit(entry())
