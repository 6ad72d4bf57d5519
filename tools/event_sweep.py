"""Measure event detectors on a labelled sequence: the numbers the loop's detector defaults came from.

    python -m vismem.tools.event_sweep --bundle DIR --source VIDEO --labels FILE --preflight :40

One online pass: short-term learning on the ``--preflight`` frames of VIDEO with their last
``--holdout`` held out and calibrated, as ``vismem learn`` does (``runtime.learning``), then the
real :class:`~vismem.runtime.loop.OnlineLoop` over every frame of VIDEO. The raw scores and
scored cells it logs are all a detector sees (events never change the memory), so every candidate
:class:`~vismem.runtime.events.EventDetector` - signal kind and window, hysteresis, threshold
from the calibration by each threshold rule (``runtime.events.THRESHOLD_RULES``) or adapted
online, k - is then replayed over them exactly as the loop
would run it. Per candidate:

- ``found`` and ``false/min``: the events matched to the labelled things by the event-stream
  rule of ``tools.event_metrics.event_stream`` (found within ``--within`` frames, default 3; false
  events per minute of video time), as ``vismem eval`` scores them;
- ``frame 0``: whether frame 0 was an event;
- AUC-OP (``tools.metrics``, tolerance 1) of the event signal at every delta, beside the frame
  difference's (mean absolute difference of consecutive frames).

Without ``--preflight`` the memory starts from the bundle's and only the online threshold is
measured. ``--json FILE`` writes every row; ``--scores FILE`` keeps the online pass (scores,
times, frame difference, calibration) and replays it when the file is there.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vismem.core.errors import VismemError
from vismem.core.files import write_atomic
from vismem.core.sources import open_source
from vismem.runtime.bundle import load_bundle
from vismem.runtime.calibration import CALIBRATION_KEY, CellMap, ScoreCalibration, read_cell_maps
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.events import (
    DEFAULT_SIGNAL_CELLS,
    DEFAULT_THRESHOLD_RULE,
    MAP_SIGNAL_KINDS,
    THRESHOLD_RULES,
    EventDetector,
    EventSignal,
    ThresholdPolicy,
)
from vismem.runtime.learning import encode_frames, preflight_learning
from vismem.runtime.loop import LoopOptions, OnlineLoop
from vismem.tools import metrics
from vismem.tools.cli import OneLineParser, positive_int
from vismem.tools.evaluate import frame_difference
from vismem.tools.event_metrics import event_stream
from vismem.tools.labels import read_labels
from vismem.tools.learn import HOLDOUT, parse_frames
from vismem.tools.run import MIN_GAP_S


@dataclass(frozen=True)
class Candidate:
    """One candidate event signal: its kind, the K of mean/max/min, the C of the per-cell kinds."""

    kind: str
    frames: int = 1
    cells: int = DEFAULT_SIGNAL_CELLS

    def signal(self, history: int) -> EventSignal:
        """A fresh signal of this candidate (each replay needs its own: a signal keeps a window)."""
        return EventSignal(self.kind, self.frames, history, self.cells)


#: The candidate event signals. mean 3 is the former level, max 2/3 keep the rise timely, min 2 is a
#: two-frame debounce, zscore the robust z-score against the last ``--history`` scores (H, default
#: ``DEFAULT_HISTORY`` = 20; the loop's own history is ``LoopOptions.history_frames``), cell_rise the
#: mean of the C largest per-cell rises, local_rise that of the C largest local rises (over the 3x3
#: neighbourhood the frame before, less the side's median rise).
SIGNALS = (
    Candidate("mean", 3),
    Candidate("score"),
    Candidate("max", 2),
    Candidate("max", 3),
    Candidate("min", 2),
    Candidate("zscore"),
    Candidate("onset"),
    Candidate("rise"),
    Candidate("cell_rise", cells=2),
    Candidate("cell_rise", cells=3),
    Candidate("cell_rise", cells=4),
    Candidate("local_rise", cells=3),
    Candidate("local_rise", cells=4),
    Candidate("local_rise", cells=5),
)
KS = (2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 8.5, 10.0, 10.5, 12.0, 16.0, 24.0)
REARMS = (None, 0.5)
DELTAS = (1.0, 2.0, 3.0)
DEFAULT_HISTORY = 20


@dataclass
class Scored:
    """What the online pass gave: per-frame raw scores, times, the frame difference, the calibration
    and each frame's scored cells (``Bundle.scored_cells``; none in a file from before them, where
    the per-cell candidates are left out).

    Saved as the ``--scores`` file (``to_json``) and read back from it (``read``)."""

    scores: list[float]
    times: list[float]
    difference: list[float]
    calibration: ScoreCalibration | None
    bundle_threshold: float
    cells: list[CellMap | np.ndarray] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        saved: dict[str, Any] = {
            "scores": self.scores,
            "times": self.times,
            "difference": self.difference,
            "bundle_threshold": self.bundle_threshold,
            "cells": [np.asarray(cells).tolist() for cells in self.cells],
        }
        if self.calibration is not None:
            saved[CALIBRATION_KEY] = self.calibration.to_extra()
        return saved

    @classmethod
    def read(cls, path: Path) -> Scored:
        """A ``--scores`` file; anything else is a one-line VismemError naming the file."""
        try:
            saved = json.loads(Path(path).read_text())
        except (OSError, ValueError) as error:
            raise VismemError(f"--scores {path}: cannot read it as JSON ({error})") from None
        return cls.read_json(saved, path)

    @classmethod
    def read_json(cls, saved: Any, path: str | Path) -> Scored:
        """What ``to_json`` wrote, checked (``path`` names it in the errors)."""
        if not isinstance(saved, dict):
            raise VismemError(f"--scores {path}: expected a JSON object of an earlier event_sweep pass")
        series = {}
        for key in ("scores", "times", "difference"):
            values = saved.get(key)
            if not isinstance(values, list) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in values
            ):
                raise VismemError(f"--scores {path}: '{key}' must be a list of numbers, got {values!r:.40}")
            series[key] = [float(v) for v in values]
        if not len(series["scores"]) == len(series["times"]) == len(series["difference"]) > 0:
            raise VismemError(
                f"--scores {path}: 'scores', 'times' and 'difference' must be equally long, non-empty"
            )
        threshold = saved.get("bundle_threshold")
        if not isinstance(threshold, (int, float)) or isinstance(threshold, bool):
            raise VismemError(f"--scores {path}: 'bundle_threshold' must be a number, got {threshold!r}")
        try:
            calibration = ScoreCalibration.from_extra(saved)
        except VismemError as error:
            raise VismemError(f"--scores {path}: {error}") from None
        cells = _read_cells(saved.get("cells", []), len(series["scores"]), path)
        return cls(
            series["scores"], series["times"], series["difference"], calibration, float(threshold), cells
        )


def _read_cells(saved: Any, frames: int, path: str | Path) -> list[CellMap]:
    """A ``--scores`` file's per-frame scored cells: none, or one finite 2-D map per frame."""
    if saved == []:
        return []
    if isinstance(saved, list) and len(saved) != frames:
        raise VismemError(f"--scores {path}: 'cells' needs one map per frame ({frames}), not {len(saved)}")
    try:
        return list(read_cell_maps(saved, frames))
    except ValueError as error:
        raise VismemError(f"--scores {path}: 'cells': {error}") from None


@dataclass
class SweepRow:
    """One candidate detector over the logged scores."""

    signal: str
    mode: str  # where the threshold comes from: "bundle", a calibration by THRESHOLD_RULES, "adaptive"
    k: float
    rearm: float | None
    found: int
    labels: int  # labelled things
    events: int
    false: int
    false_per_min: float
    frame0: bool
    auc_op: dict[str, float]  # the event signal's, by delta


def online_pass(args: argparse.Namespace) -> Scored:
    """Preflight learning with holdout and calibration (``preflight_learning``, as ``vismem learn``),
    then the OnlineLoop over every frame."""
    bundle = load_bundle(args.bundle)
    memory = MemoryEngine(bundle, bundle.initial_state())
    loop = OnlineLoop(bundle, memory, LoopOptions())
    calibration = None
    if args.preflight:
        features = encode_frames(bundle, args.source, args.preflight, extractor=loop.extractor)
        calibration = preflight_learning(bundle, memory, features, args.holdout).calibration
    scored = Scored([], [], [], calibration, bundle.event_threshold)
    previous = None
    source = open_source(args.source)
    try:
        for frame in source:
            if args.max_frames is not None and len(scored.scores) >= args.max_frames:
                break
            result = loop.process(frame)
            scored.scores.append(result.score)
            scored.cells.append(bundle.scored_cells(result.score_map))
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
    calibrated = mode in THRESHOLD_RULES
    detector = EventDetector(
        policy,
        signal,
        threshold=threshold,
        k=k,
        rearm=rearm,
        calibration=scored.calibration if calibrated else None,
        rule=mode if calibrated else DEFAULT_THRESHOLD_RULE,
    )
    levels, events = [], []
    cells = scored.cells if signal.uses_cells else [None] * len(scored.scores)
    for index, (t, score, frame_cells) in enumerate(zip(scored.times, scored.scores, cells)):
        decision = detector.update(index, t, score, frame_cells)
        levels.append(decision.signal)
        if decision.event:
            events.append(index)
    return np.asarray(levels), events


def cached_pass(args: argparse.Namespace) -> Scored:
    """The online pass, or what ``--scores FILE`` saved of an earlier one (same arguments)."""
    if args.scores and args.scores.is_file():
        return Scored.read(args.scores)
    scored = online_pass(args)
    if args.scores:
        write_atomic(args.scores, json.dumps(scored.to_json()).encode(), what="event sweep scores")
    return scored


def frame_step(times: list[float]) -> float:
    """Seconds per frame: the median step of the frame times (1 s for a single frame)."""
    return float(np.median(np.diff(times))) if len(times) > 1 else 1.0


def candidate_rows(scored: Scored, labels: np.ndarray, args: argparse.Namespace) -> list[SweepRow]:
    """Every candidate detector (SIGNALS x threshold mode x rearm x k), matched to the labels; with a
    calibration, each threshold rule is a mode."""
    frames, fps = len(scored.scores), 1.0 / frame_step(scored.times)
    modes = ["bundle"] + (list(THRESHOLD_RULES) if scored.calibration is not None else []) + ["adaptive"]
    rows = []
    for candidate in SIGNALS:
        if candidate.kind in MAP_SIGNAL_KINDS and not scored.cells:
            continue  # a --scores file from before the cells were kept
        signal_auc = None
        for mode in modes:
            for rearm in REARMS:
                for k in KS if mode != "bundle" else (0.0,):
                    signal = candidate.signal(args.history)
                    levels, events = replay(scored, signal, mode, k, rearm, args.min_gap)
                    if signal_auc is None:
                        signal_auc = metrics.auc_op(levels, labels, DELTAS)
                    stream = event_stream(signal.name, events, labels, fps, frames, within=args.within)
                    rows.append(
                        SweepRow(
                            signal.name,
                            mode,
                            k,
                            rearm,
                            len(stream.found),
                            len(stream.things),
                            len(events),
                            len(stream.false_events),
                            stream.false_per_minute,
                            bool(events and events[0] == 0),
                            {f"{d:g}": signal_auc[d] for d in DELTAS},
                        )
                    )
    return rows


def print_rows(rows: list[SweepRow], out=print) -> None:
    out(
        f"{'signal':<10} {'mode':<12} {'k':>5} {'rearm':>5} {'found':>6} {'false/min':>9} {'f0':>3} "
        f"{'AUC-OP 1/2/3':>18}"
    )
    for row in rows:
        out(
            f"{row.signal:<10} {row.mode:<12} {row.k:>5g} {str(row.rearm):>5} "
            f"{row.found:>3}/{row.labels:<2} {row.false_per_min:>9.1f} "
            f"{'y' if row.frame0 else '-':>3} " + "/".join(f"{value:.3f}" for value in row.auc_op.values())
        )


def sweep(args: argparse.Namespace, out=print) -> list[SweepRow]:
    """The online pass (or its ``--scores`` cache), then every candidate replayed; prints the table."""
    scored = cached_pass(args)
    frames = len(scored.scores)
    labels = metrics.as_labels(read_labels(args.labels), frames)
    reference = metrics.auc_op(np.asarray(scored.difference), labels, DELTAS)
    raw = metrics.auc_op(np.asarray(scored.scores), labels, DELTAS)
    if scored.calibration is not None:
        out(
            f"calibration: {scored.calibration.frames} held-out frames, score median "
            f"{scored.calibration.score.median:.4g}, MAD {scored.calibration.score.mad:.4g}"
        )
    minutes = frames * frame_step(scored.times) / 60.0
    out(f"{Path(args.source).name}: {frames} frames, {minutes:.2f} min, {labels.size} labels")
    out(
        "AUC-OP d=1/2/3: frame difference "
        + "/".join(f"{reference[d]:.3f}" for d in DELTAS)
        + ", raw score "
        + "/".join(f"{raw[d]:.3f}" for d in DELTAS)
    )
    rows = candidate_rows(scored, labels, args)
    print_rows(rows, out)
    if args.json:
        result = {"rows": [asdict(row) for row in rows], "frame_difference": reference, "raw": raw}
        write_atomic(args.json, json.dumps(result, indent=1).encode(), what="event sweep rows")
    return rows


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", required=True, type=Path)
    parser.add_argument("--source", required=True)
    parser.add_argument("--labels", required=True, type=Path)
    parser.add_argument("--preflight", type=parse_frames, metavar="START:STOP")
    parser.add_argument("--holdout", type=HOLDOUT, default=0.2, metavar="FRACTION")
    parser.add_argument("--within", type=positive_int, default=3)
    parser.add_argument("--min-gap", type=MIN_GAP_S, default=LoopOptions.min_gap_s, metavar="SECONDS")
    parser.add_argument("--max-frames", type=positive_int)
    parser.add_argument(
        "--history",
        type=positive_int,
        default=DEFAULT_HISTORY,
        help=f"H of zscore and onset (default {DEFAULT_HISTORY})",
    )
    parser.add_argument("--json", type=Path)
    parser.add_argument("--scores", type=Path, help="keep the online pass here, and reuse it if present")
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run the sweep; labels or scores that cannot be scored are a VismemError (one line)."""
    args = build_parser(prog).parse_args(argv)
    try:
        sweep(args)
    except metrics.MetricError as error:
        raise VismemError(f"{args.labels}: {error}") from None
    return 0


def cli_main(argv: list[str], prog: str = "python -m vismem.tools.event_sweep") -> int:
    """``python -m``: a VismemError is one line on stderr and exit status 2, as the vismem CLI does."""
    try:
        return main(argv, prog)
    except VismemError as error:
        print(f"{prog}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(cli_main(sys.argv[1:]))
