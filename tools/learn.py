"""Short-term learning on the drone (paper section V-B), torch-free: ``vismem learn``.

``vismem learn --bundle DIR --source SRC --state FILE`` encodes the images of SRC (a folder
of images, a video file, a frame range of one with ``--frames``) once with the bundle's
frozen encoder, then writes them into the memory and reads them back, epoch after epoch,
until the read-back error has not improved for ``--patience`` epochs (3, as in the paper) or
``--epochs`` is reached. The memory of the best epoch is saved (atomically) to FILE, which
``vismem run --state FILE`` starts from: the learned scenes are then uninteresting.

The last ``--holdout`` of the frames (default 20 %) are not learned on: after learning they run
through the online step, read before write as ``vismem run`` would, and how they scored is saved
in FILE as its score calibration. Before that, the blocks of that size before them are held out
in turn (``--calibration-folds F``, up to F blocks in all, 4 by default, as many as fit and 80
held-out frames take): each is scored the same way after learning the frames before it, then
that learning is undone, and the calibration takes all of them: a steadier MAD than one block
gives.
``vismem run --state FILE`` derives its event threshold from it: median + k x MAD of the held-out
frames' event signal, whatever the score mode or the scene. With fewer than 5 held-out frames (or
``--holdout 0``) no calibration is written and the run's threshold adapts online.

If FILE already holds a state of this bundle, learning continues from it (so scenes can be
added over several runs); ``--fresh`` starts from the bundle's initial memory instead.
See vismem.runtime.learning for the error measure and the early-stopping rule.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

from vismem.core.errors import StateError, VismemError
from vismem.core.progress import ProgressBar
from vismem.core.sources import source_kind
from vismem.runtime.bundle import INITIAL_STATE, Bundle, load_bundle
from vismem.runtime.calibration import CALIBRATION_KEY, DEFAULT_K, ScoreCalibration
from vismem.runtime.engine import PROVIDER_ALIASES, MemoryEngine
from vismem.runtime.inference import FeatureExtractor
from vismem.runtime.learning import (
    CALIBRATION_FRAMES,
    DEFAULT_FOLDS,
    DEFAULT_HOLDOUT,
    MIN_HOLDOUT_FRAMES,
    EpochResult,
    encode_frames,
    fold_blocks,
    holdout_size,
    preflight_learning,
)
from vismem.runtime.mavlink_params import EXTRA_KEY
from vismem.runtime.persistence import StateStore
from vismem.runtime.state import MemoryState, save_state
from vismem.tools.cli import NumberRange, OneLineParser, positive_int, thread_count
from vismem.tools.run import LEGACY_TUNED_SIGNAL, add_dft_argument, placement_line, tuned_parameters

#: --holdout: a share of the frames, below 1 (something must be left to learn on).
HOLDOUT = NumberRange(float, 0.0, 0.9)


def parse_frames(text: str) -> tuple[int, int | None]:
    """``START:STOP`` -> (start, stop), either side optional (``:150``, ``30:``, ``30:76``)."""
    start_text, colon, stop_text = text.partition(":")
    if not colon:
        raise VismemError(
            f"--frames must be START:STOP (either side optional, e.g. :150 or 30:76), got {text!r}"
        )
    try:
        start = int(start_text) if start_text.strip() else 0
        stop = int(stop_text) if stop_text.strip() else None
    except ValueError:
        raise VismemError(f"--frames must be START:STOP with whole frame numbers, got {text!r}") from None
    if start < 0 or (stop is not None and stop <= start):
        raise VismemError(f"--frames START:STOP needs 0 <= START < STOP, got {text!r}")
    return start, stop


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=prog,
        description="Short-term learning (paper section V-B), torch-free: write known-uninteresting images\n"
        "into the visual memory, so that 'vismem run --state FILE' starts from a memory "
        "that finds them familiar.",
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--bundle", required=True, metavar="DIR", help="bundle folder written by 'vismem export'"
    )
    parser.add_argument(
        "--source",
        required=True,
        metavar="SRC",
        help="the uninteresting images: a folder of images, a video file "
        "(or a camera index / stream URL with --limit)",
    )
    parser.add_argument(
        "--state",
        required=True,
        metavar="FILE",
        help="output memory state file (.npz); if it already holds a state of this bundle, "
        "learning starts from it",
    )
    parser.add_argument(
        "--fresh", action="store_true", help="start from the bundle's initial memory even if FILE exists"
    )
    parser.add_argument(
        "--frames",
        metavar="START:STOP",
        help="frames [START, STOP) of the video or folder, either side optional (e.g. :150, 30:76)",
    )
    parser.add_argument(
        "--every", type=positive_int, default=1, metavar="K", help="take every K-th frame (default 1: all)"
    )
    parser.add_argument(
        "--limit", type=positive_int, metavar="N", help="take at most N images (needed for a live source)"
    )
    parser.add_argument(
        "--holdout",
        type=HOLDOUT,
        default=DEFAULT_HOLDOUT,
        metavar="FRACTION",
        help=f"hold out the last FRACTION of the frames, 0 to 0.9, and calibrate the run's threshold on "
        f"them (default {DEFAULT_HOLDOUT:g}; 0: no calibration)",
    )
    parser.add_argument(
        "--calibration-folds",
        type=positive_int,
        default=DEFAULT_FOLDS,
        metavar="F",
        help=f"hold out up to F blocks of that size in turn, each scored after learning the frames before "
        f"it, and calibrate on all of them: a steadier MAD (default {DEFAULT_FOLDS}: as many as fit and "
        f"{CALIBRATION_FRAMES} held-out frames take; 1: the last block alone; the memory saved is the "
        "last block's either way)",
    )
    parser.add_argument(
        "--epochs", type=positive_int, default=20, metavar="E", help="epoch limit (default 20)"
    )
    parser.add_argument(
        "--patience",
        type=positive_int,
        default=3,
        metavar="P",
        help="stop when the read-back error has not improved for P epochs (default 3, the paper's)",
    )
    parser.add_argument(
        "--threads",
        type=thread_count,
        metavar="N",
        help="onnxruntime threads (default: onnxruntime's, all cores)",
    )
    parser.add_argument(
        "--provider",
        action="append",
        choices=sorted(PROVIDER_ALIASES),
        metavar="NAME",
        help=f"execution provider ({', '.join(sorted(PROVIDER_ALIASES))}), repeatable, in priority order "
        "(default cpu; CPU is always the fallback)",
    )
    add_dft_argument(parser)
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bars or per-epoch lines: only the summary"
    )
    return parser


def _check_output(path: Path) -> None:
    """Fail before any work if the state file cannot be written."""
    if path.is_dir():
        raise VismemError(f"--state {path} is a folder; give a file name (e.g. {path / 'learned.npz'})")
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise VismemError(f"cannot create the folder for --state {path}: {error.strerror or error}") from None
    if not os.access(parent, os.W_OK):
        raise VismemError(f"cannot write --state {path}: folder {parent} is not writable")


def _starting_state(bundle: Bundle, state_path: Path, fresh: bool) -> tuple[MemoryState, str]:
    """The memory learning starts from, and a line saying which.

    Unless ``fresh``: the state at ``state_path``, else its previous copy, else the bundle's initial
    memory, as ``vismem run`` resumes (``StateStore``): an unusable file (damaged, or another
    bundle's) is set aside, never overwritten, with one warning line on stderr.
    """
    initial = f"starting from the bundle's initial memory ({bundle.path / INITIAL_STATE})"
    if fresh:
        return bundle.initial_state(), initial + (" (--fresh)" if state_path.exists() else "")
    quiet = logging.getLogger("vismem.learn.state")  # learn says what happened itself, in one line each
    quiet.propagate = False
    if not quiet.handlers:
        quiet.addHandler(logging.NullHandler())
    resumed = StateStore(state_path, bundle, log=quiet).resume_record()
    for problem in resumed.problems:
        print(f"vismem learn: warning: an existing state is not usable: {problem}", file=sys.stderr)
    if resumed.origin is None:
        return resumed.state, initial
    if resumed.origin == state_path:
        note = f"starting from the existing state {state_path}"
    else:
        note = f"starting from {resumed.origin}, the previous copy of {state_path}"
    return resumed.state, note + " (--fresh starts from the bundle's initial memory)"


def _learned_extra(
    previous: dict, score_key: str, calibration: ScoreCalibration | None
) -> tuple[dict, str | None]:
    """The learned state's metadata, and a line when a tuned threshold is left out or an earlier
    calibration is dropped or replaced.

    Continuing from an existing state keeps its live-tuned parameters (``EXTRA_KEY``, which a run
    saved from MAVLink PARAM_SETs), less an INT_THRESHOLD tuned for another score
    (``tuned_parameters``); the calibration is always this preflight's, or none.
    """
    extra: dict = {"score": score_key}
    params, stale = tuned_parameters(previous, score_key)  # saved under this key: no stale threshold
    note = f"{stale}: left out of the learned state" if stale else None
    if params:
        extra[EXTRA_KEY] = params  # with the signal they were tuned on, which the run checks
        extra["signal"] = previous.get("signal", LEGACY_TUNED_SIGNAL)
    if calibration is not None:
        extra[CALIBRATION_KEY] = calibration.to_extra()
    if CALIBRATION_KEY in previous:
        try:
            earlier = ScoreCalibration.from_extra(previous)
        except StateError:  # a malformed entry goes too, and says so the same way
            earlier = None
        what = f" ({earlier.frames} held-out frames)" if earlier is not None else ""
        earlier_text = f"the earlier calibration{what}"
        if calibration is None:
            dropped = f"dropping {earlier_text}: this run calibrates on no held-out frames"
        else:
            dropped = f"replacing {earlier_text} with this run's ({calibration.frames} held-out frames)"
        note = f"{note}; {dropped}" if note else dropped
    return extra, note


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run short-term learning and save the learned memory state."""
    args = build_parser(prog).parse_args(argv)
    frame_range = parse_frames(args.frames) if args.frames is not None else None
    state_path = Path(args.state).expanduser()
    _check_output(state_path)
    bundle = load_bundle(args.bundle)
    # A missing file or folder fails here, before the graphs load.
    if source_kind(args.source) not in ("folder", "video") and args.limit is None:
        raise VismemError(
            f"--source {args.source} is live and never ends: give --limit N (the images to take)"
        )

    verbose = not args.quiet

    def say(text: str) -> None:
        if verbose:
            print(text, flush=True)

    def progress(total: int | None, label: str) -> ProgressBar:
        return ProgressBar(total, label, enabled=verbose)

    state, start_note = _starting_state(bundle, state_path, args.fresh)
    say(start_note)

    extractor = FeatureExtractor(bundle, args.provider, args.threads)
    memory = MemoryEngine(bundle, state, args.provider, args.threads, args.dft)
    say(placement_line(extractor, memory))
    encode_start = time.perf_counter()
    features = encode_frames(
        bundle,
        args.source,
        frame_range=frame_range,
        every=args.every,
        extractor=extractor,
        progress=progress,
        limit=args.limit,
    )
    encode_seconds = time.perf_counter() - encode_start
    selection = f" frames {args.frames}" if args.frames else ""
    selection += f", every {args.every}" if args.every > 1 else ""
    say(
        f"encoded {len(features)} image{'s' if len(features) != 1 else ''} from {args.source}{selection} "
        f"in {encode_seconds:.1f} s ({extractor.providers[0]})"
    )

    def on_epoch(result: EpochResult) -> None:
        best = " (best)" if result.best else ""
        say(
            f"epoch {result.epoch}/{args.epochs}: read-back error {result.error:.4g}{best}, "
            f"mean score {result.score:.4g}"
        )

    held = holdout_size(len(features), args.holdout)
    if held:
        blocks = len(fold_blocks(len(features), args.holdout, args.calibration_folds))
        more = blocks - 1
        folds = f", and {more} more block{'s' if more > 1 else ''} of {held} before them in turn"
        folds = folds if more else ""
        say(f"holding out the last {held} of {len(features)} images for the calibration{folds}")
    preflight = preflight_learning(
        bundle,
        memory,
        features,
        args.holdout,
        folds=args.calibration_folds,
        max_epochs=args.epochs,
        patience=args.patience,
        progress=progress,
        on_epoch=on_epoch,
    )
    report = preflight.report
    report.encode_seconds = encode_seconds
    folds_s = preflight.fold_seconds
    learned = memory.state()  # with the held-out frames written, as a flight over them would leave it
    calibration = preflight.calibration
    extra, note = _learned_extra(state.extra, bundle.score_key, calibration)
    if note:
        print(note)
    if calibration is not None:
        scores = calibration.score
        print(
            f"calibrated on {calibration.frames} held-out frames"
            f"{f' in {preflight.folds} folds' if preflight.folds > 1 else ''}: "
            f"score median {scores.median:.4g}, MAD "
            f"{scores.mad:.4g}, max {scores.maximum:.4g}; 'vismem run' threshold at its first frame "
            f"{calibration.signal_distribution.threshold(DEFAULT_K):.4g} on the {calibration.signal} signal "
            f"(median + {DEFAULT_K:g} x MAD; then pooled with the flight's frames)"
        )
    elif args.holdout > 0:
        print(
            f"no calibration: {len(features)} images leave fewer than {MIN_HOLDOUT_FRAMES} to hold out "
            "(the run's threshold will adapt online)"
        )
    save_state(
        state_path, MemoryState(learned.memory, extra=extra, usage_complement=learned.usage_complement)
    )
    print(
        f"learned {report.images} image{'s' if report.images != 1 else ''} in {report.epochs} "
        f"epoch{'s' if report.epochs != 1 else ''} ({report.reason}); best epoch {report.best_epoch}, "
        f"read-back error {report.best_error:.4g}; {report.seconds + encode_seconds + folds_s:.1f} s "
        f"(encoding {encode_seconds:.1f} s, learning {report.seconds:.1f} s"
        f"{f', the calibration folds before the last {folds_s:.1f} s' if preflight.folds > 1 else ''})"
    )
    print(f"wrote state {state_path}")
    return 0


if __name__ == "__main__":
    from vismem.tools.cli import main as cli_main

    raise SystemExit(cli_main(["learn", *sys.argv[1:]]))
