"""Measure event detectors on a labelled sequence: the numbers the loop's detector defaults came from.

    python -m vismem.tools.event_sweep --bundle DIR --source VIDEO --labels FILE --preflight :40

One online pass: short-term learning on the ``--preflight`` frames of VIDEO with their last
``--holdout`` held out and calibrated, as ``vismem learn`` does (``runtime.learning``), then the
real :class:`~vismem.runtime.loop.OnlineLoop` over every frame of VIDEO. The raw scores it logs
are all a detector sees (events never change the memory), so every candidate
:class:`~vismem.runtime.events.EventDetector` - signal kind and window, hysteresis, threshold
from the calibration or adapted online, k - is then replayed over them exactly as the loop
would run it. Per candidate:

- ``found``: labels with an event 0 to ``--within`` (3) frames after them, of all labels;
- ``false/min``: events not 0 to ``--within`` frames after a label, per minute of video time;
- ``frame 0``: whether frame 0 was an event;
- AUC-OP (``tools.metrics``, tolerance 1) of the event signal at every delta, beside the frame
  difference's (mean absolute difference of consecutive frames).

Without ``--preflight`` the memory starts from the bundle's and only the online threshold is
measured. ``--json FILE`` writes every row.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vismem.core.sources import open_source
from vismem.runtime.bundle import load_bundle
from vismem.runtime.calibration import ScoreCalibration
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.events import EventDetector, EventSignal, ThresholdPolicy
from vismem.runtime.learning import calibrate, encode_frames, short_term_learning, split_holdout
from vismem.runtime.loop import LoopOptions, OnlineLoop
from vismem.tools import metrics
from vismem.tools.cli import OneLineParser, positive_int
from vismem.tools.evaluate import frame_difference
from vismem.tools.labels import read_labels
from vismem.tools.learn import parse_frames

#: The candidate event signals: (kind, K). mean 3 is the former level, max 2/3 keep the rise
#: timely, min 2 is a two-frame debounce, zscore the robust z-score against the last 100 scores.
SIGNALS = (
    ("mean", 3),
    ("score", 1),
    ("max", 2),
    ("max", 3),
    ("min", 2),
    ("zscore", 1),
    ("onset", 1),
    ("rise", 1),
)
KS = (2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0)
REARMS = (None, 0.5)


@dataclass
class Scored:
    """What the online pass gave: per-frame raw scores, times, the frame difference, the calibration."""

    scores: list[float]
    times: list[float]
    difference: list[float]
    calibration: ScoreCalibration | None
    bundle_threshold: float


def online_pass(args: argparse.Namespace) -> Scored:
    """Preflight learning with holdout and calibration, then the OnlineLoop over every frame."""
    bundle = load_bundle(args.bundle)
    memory = MemoryEngine(bundle, bundle.initial_state())
    loop = OnlineLoop(bundle, memory, LoopOptions())
    calibration = None
    if args.preflight:
        features = encode_frames(bundle, args.source, args.preflight, extractor=loop.extractor)
        learn, held = split_holdout(features, args.holdout)
        short_term_learning(bundle, memory, learn)
        if held:
            calibration = calibrate(bundle, memory, held)
    scored = Scored([], [], [], calibration, bundle.event_threshold)
    previous = None
    source = open_source(args.source)
    try:
        for frame in source:
            if args.max_frames is not None and len(scored.scores) >= args.max_frames:
                break
            result = loop.process(frame)
            scored.scores.append(result.score)
            scored.times.append(frame.t)
            scored.difference.append(frame_difference(previous, frame.image))
            previous = frame.image
    finally:
        source.close()
        loop.close()
    return scored


def replay(scored: Scored, signal: EventSignal, mode: str, k: float, rearm, min_gap_s: float):
    """One candidate over the logged scores: (levels, event frames)."""
    policy = ThresholdPolicy(0.0, min_gap_s=min_gap_s)
    threshold = scored.bundle_threshold if mode == "bundle" else None
    calibration = scored.calibration if mode == "calibration" else None
    detector = EventDetector(policy, signal, threshold=threshold, k=k, rearm=rearm, calibration=calibration)
    levels, events = [], []
    for index, (t, score) in enumerate(zip(scored.times, scored.scores)):
        decision = detector.update(index, t, score)
        levels.append(decision.signal)
        if decision.event:
            events.append(index)
    return np.asarray(levels), events


def event_counts(events: list[int], labels: np.ndarray, within: int) -> tuple[int, int]:
    """(labels with an event 0..within frames after them, events near no label that way)."""
    found = sum(any(label <= e <= label + within for e in events) for label in labels)
    false = sum(not any(label <= e <= label + within for label in labels) for e in events)
    return found, false


def cached_pass(args: argparse.Namespace) -> Scored:
    """The online pass, or what ``--scores FILE`` saved of an earlier one (same arguments)."""
    if args.scores and args.scores.is_file():
        saved = json.loads(args.scores.read_text())
        calibration = ScoreCalibration.from_extra(saved)
        return Scored(
            saved["scores"], saved["times"], saved["difference"], calibration, saved["bundle_threshold"]
        )
    scored = online_pass(args)
    if args.scores:
        saved = {
            "scores": scored.scores,
            "times": scored.times,
            "difference": scored.difference,
            "bundle_threshold": scored.bundle_threshold,
        }
        if scored.calibration is not None:
            saved["calibration"] = scored.calibration.to_extra()
        args.scores.write_text(json.dumps(saved))
    return scored


def sweep(args: argparse.Namespace, out=print) -> list[dict]:
    scored = cached_pass(args)
    labels = metrics.as_labels(read_labels(args.labels), len(scored.scores))
    frames = len(scored.scores)
    step = float(np.median(np.diff(scored.times))) if frames > 1 else 1.0
    minutes = frames * step / 60.0
    deltas = (1.0, 2.0, 3.0)
    auc = lambda values: metrics.auc_op(values, labels, deltas)  # noqa: E731
    reference = auc(np.asarray(scored.difference))
    raw = auc(np.asarray(scored.scores))
    if scored.calibration is not None:
        out(
            f"calibration: {scored.calibration.frames} held-out frames, score median "
            f"{scored.calibration.score.median:.4g}, MAD {scored.calibration.score.mad:.4g}"
        )
    out(f"{Path(args.source).name}: {frames} frames, {minutes:.2f} min, {labels.size} labels")
    out(
        "AUC-OP d=1/2/3: frame difference "
        + "/".join(f"{reference[d]:.3f}" for d in deltas)
        + ", raw score "
        + "/".join(f"{raw[d]:.3f}" for d in deltas)
    )
    modes = ["bundle"] + (["calibration"] if scored.calibration is not None else []) + ["adaptive"]
    rows = []
    for kind, frames_k in SIGNALS:
        signal_auc = None
        for mode in modes:
            for rearm in REARMS:
                for k in KS if mode != "bundle" else (0.0,):
                    signal = EventSignal(kind, frames_k, args.history)
                    levels, events = replay(scored, signal, mode, k, rearm, args.min_gap)
                    if signal_auc is None:
                        signal_auc = auc(levels)
                    found, false = event_counts(events, labels, args.within)
                    rows.append(
                        {
                            "signal": signal.name,
                            "mode": mode,
                            "k": k,
                            "rearm": rearm,
                            "found": found,
                            "labels": int(labels.size),
                            "events": len(events),
                            "false": false,
                            "false_per_min": false / minutes,
                            "frame0": bool(events and events[0] == 0),
                            **{f"auc_op_{d:g}": signal_auc[d] for d in deltas},
                        }
                    )
    out(
        f"{'signal':<10} {'mode':<12} {'k':>5} {'rearm':>5} {'found':>6} {'false/min':>9} {'f0':>3} "
        f"{'AUC-OP 1/2/3':>18}"
    )
    for row in rows:
        out(
            f"{row['signal']:<10} {row['mode']:<12} {row['k']:>5g} {str(row['rearm']):>5} "
            f"{row['found']:>3}/{row['labels']:<2} {row['false_per_min']:>9.1f} "
            f"{'y' if row['frame0'] else '-':>3} " + "/".join(f"{row[f'auc_op_{d:g}']:.3f}" for d in deltas)
        )
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "frame_difference": reference, "raw": raw}, indent=1))
    return rows


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", required=True, type=Path)
    parser.add_argument("--source", required=True)
    parser.add_argument("--labels", required=True, type=Path)
    parser.add_argument("--preflight", type=parse_frames, metavar="START:STOP")
    parser.add_argument("--holdout", type=float, default=0.2)
    parser.add_argument("--within", type=positive_int, default=3)
    parser.add_argument("--min-gap", type=float, default=LoopOptions.min_gap_s)
    parser.add_argument("--max-frames", type=positive_int)
    parser.add_argument("--history", type=positive_int, default=20, help="H of zscore and onset")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--scores", type=Path, help="keep the online pass here, and reuse it if present")
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    sweep(build_parser(prog).parse_args(argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
