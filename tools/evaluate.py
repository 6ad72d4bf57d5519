"""``vismem eval``: a labelled video -> the paper's AUC-OP, precision and AUC-ROC, against naive baselines.

``vismem eval --bundle DIR --source VIDEO --labels FILE [--out DIR]`` runs the online loop of
each bundle over every frame of VIDEO (decoded once, every frame in order), scores the frames,
and prints one table row per method:

- the bundle's method (``ours``, or named after its ablation variant: ``w/o invariance``,
  ``w/o tangent``, ``w/o usage``) - the paper's global score, read before write;
- ``--no-online``: the same bundle with no writes during the run (the paper's "w/o online");
- ``--learn-frames START:STOP`` (or ``--state FILE``): short-term learning first (paper V-B) on
  frames [START, STOP) of VIDEO; ``--no-short-term`` then adds the run without it;
- bundles exported with a local score mode (``vismem export --score top_k_density`` or
  ``nearest_cell``; docs/design.md section 2) are rows named after their mode: the
  graphs compute those scores, exactly as ``vismem run`` would;
- ``--preflight FOOTAGE`` (a video or image folder, ``FILE:START:STOP`` or ``--preflight-frames``
  for part of it): each bundle again as ``NAME + preflight``, after short-term learning on that
  footage (:func:`_preflight`, as ``vismem learn`` does it);
- the naive baselines, on the same frames: ``frame difference`` (mean absolute difference of
  the BGR frame to the previous one, 0 for the first frame) and ``random`` (seeded uniform).

The second table scores the event stream, what an operator sees (``vismem.tools.event_metrics``):
each run's events - its loop's detector at the run's detector flags (the ones ``vismem run``
takes: ``--event-signal``, ``--smooth``, ``--threshold`` or median + ``--threshold-k`` MAD,
``--rearm``, ``--min-gap``, ``--budget``) - against the labelled things: how many are found
within ``--within`` frames (3) of first sight, false events per minute, the median delay; and
frame difference thresholded through the same policy to each run's number of events
(``frame difference @ NAME rate``).
``--sequences DIR [DIR ...]`` evaluates every sequence json of the folders into one table
(``vismem.tools.event_suite``).

``vismem eval --run RUN_DIR --labels FILE`` scores a recorded run instead: the ``score`` of every
FrameRecord in RUN_DIR/frames.jsonl (``--signal level``: the ``level`` the run recorded), beside
the random baseline. No bundle runs: a flight's own log is evaluated as it was scored on board.
It writes metrics.json, scores.csv and online_precision.png.

Metrics (``vismem.tools.metrics``): AUC-OP at delta = 1, 2, 3, 4 with a frame tolerance
(``--tolerance``, default 1), precision at K and AUC-ROC. The signal scored is the raw
per-frame score (``--signal level`` scores the loop's event signal instead - ``--event-signal``,
``--smooth``, ``--event-cells`` - computed the same causal way from every row's scores and scored
cells, baselines included: with no cells, a per-cell signal is their rise).

Writes to ``--out`` (default ``runs/eval``): ``metrics.json`` (the table, the curves, each
label's share of AUC-OP, the event stream under ``event_stream``, the settings, the median ms
per frame: for the method row the loop's preprocess + encoder + memory step, for ablation and
baseline rows only their own extra work on the shared frame and feature), ``scores.csv``
(every method's score per frame and the labels), ``online_precision.png`` (one panel per
method, the paper's figure style: curves over n/N, AUC in brackets) and ``timeline.png`` (the
level over the video with the labelled frames and the events of the threshold policy). The
PNGs need matplotlib (in the dev and train extras); ``--no-plots`` skips them.

The label file format is in ``vismem.tools.labels``. Labels past the last frame evaluated
(``--max-frames``) are dropped with a note.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vismem.core.errors import VismemError
from vismem.core.files import write_atomic
from vismem.core.sources import DEFAULT_FPS, Frame, open_source
from vismem.runtime.bundle import Bundle, load_bundle
from vismem.runtime.engine import MemoryEngine
from vismem.runtime.learning import (
    DEFAULT_HOLDOUT,
    LearnReport,
    PreflightLearning,
    encode_frames,
    preflight_learning,
    short_term_learning,
)
from vismem.runtime.loop import LoopOptions, OnlineLoop
from vismem.runtime.records import RunLayout, read_records
from vismem.runtime.state import MemoryState, load_state
from vismem.tools import metrics
from vismem.tools.cli import (
    OneLineParser,
    non_negative_int,
    positive_float,
    positive_int,
    seed_value,
    thread_count,
)
from vismem.tools.event_metrics import (
    DEFAULT_WITHIN,
    EventStream,
    event_stream,
    format_event_table,
    matched_rate,
    signal_levels,
)
from vismem.tools.labels import read_labels
from vismem.tools.plotting import pyplot
from vismem.tools.run import add_detector_arguments, detector_options, state_calibration

DEFAULT_OUT = Path("runs/eval")
FRAME_DIFFERENCE = "frame difference"  # the naive baseline's name in every table


# ------------------------------------------------------------------------------------ methods


@dataclass
class Series:
    """One method's per-frame scores, how long each took and, for a bundle's series, each frame's
    scored cells (``Bundle.scored_cells``: what a per-cell event signal is computed from)."""

    name: str
    kind: str  # "method", "ablation", "baseline"
    bundle: str | None = None
    scores: list[float] = field(default_factory=list)
    ms: list[float] = field(default_factory=list)
    cells: list[np.ndarray] = field(default_factory=list)  # none for the baselines


@dataclass(frozen=True)
class PreflightFootage:
    """The footage short-term learning runs on before a ``+ preflight`` run: a video (or image
    folder) and optionally frames [start, stop) of it."""

    path: str
    frames: tuple[int, int | None] | None = None

    def describe(self) -> str:
        if self.frames is None:
            return self.path
        return f"{self.path} frames {self.frames[0]}:{'' if self.frames[1] is None else self.frames[1]}"


def split_footage(text: str) -> tuple[str, tuple[int, int | None] | None]:
    """``FILE`` -> (FILE, None); ``FILE:START:STOP`` (either side optional) -> (FILE, (start, stop))
    when the whole text is not itself a path that exists."""
    head, _, stop = text.rpartition(":")
    path, colon, start = head.rpartition(":")
    numbers = all(not part.strip() or part.strip().isdigit() for part in (start, stop))
    if colon and numbers and not Path(text).exists():
        return path, _frame_range(f"{start}:{stop}")
    return text, None


def parse_preflight(text: str, frames: tuple[int, int | None] | None = None) -> PreflightFootage:
    """``--preflight FOOTAGE`` (``split_footage``); ``frames`` (``--preflight-frames``) cannot go
    with a range in the text."""
    path, ranged = split_footage(text)
    if ranged is not None and frames is not None:
        raise VismemError(f"--preflight {text} already names frames: leave out --preflight-frames")
    if not path or not Path(path).exists():
        raise VismemError(f"--preflight {path or text}: no such video or image folder")
    return PreflightFootage(path, ranged or frames)


@dataclass
class PreflightResult:
    """What the preflight step did to a run's memory (and, where it sets one, its threshold)."""

    footage: PreflightFootage
    learning: PreflightLearning  # what was learned and the calibration it made
    threshold: float | None  # the loop's event threshold after the step (None: still warming up)

    def describe(self) -> str:
        """What was learned and held out, in words (the line eval prints)."""
        learning = self.learning
        text = _learned(learning.report)
        if learning.held_out:
            text += f"; calibrated on {learning.held_out} held-out frames"
            if learning.folds > 1:
                text += f" in {learning.folds} folds ({learning.fold_seconds:.1f} s)"
        return text

    def as_dict(self) -> dict:
        report = self.learning.report
        return {
            "footage": self.footage.path,
            "frames": list(self.footage.frames) if self.footage.frames else None,
            "images": report.images,
            "epochs": report.epochs,
            "best_error": report.best_error,
            "seconds": round(report.seconds, 2),
            "threshold": self.threshold,
            "held_out": self.learning.held_out,
            "folds": self.learning.folds,
            "fold_seconds": round(self.learning.fold_seconds, 2),
        }


def _preflight(
    bundle: Bundle,
    memory: MemoryEngine,
    loop: OnlineLoop,
    footage: PreflightFootage,
    max_epochs: int = 20,
    holdout: float = DEFAULT_HOLDOUT,
) -> PreflightResult:
    """Preflight learning as ``vismem learn`` does it (``preflight_learning``): learn the footage
    but its last ``holdout``, calibrate the loop's threshold on those. The one place the
    ``+ preflight`` rows get their memory and threshold from."""
    features = encode_frames(bundle, footage.path, footage.frames, extractor=loop.extractor)
    learned = preflight_learning(
        bundle, memory, features, holdout, loop.detector.signal, max_epochs=max_epochs
    )
    if learned.calibration is not None:
        loop.use_calibration(learned.calibration)
    return PreflightResult(footage, learned, loop.detector.threshold)


class _BundleRun:
    """Everything scored with one bundle: the main loop and its run-time ablations (none for a
    ``+ preflight`` run, which is the same bundle after :func:`_preflight`)."""

    def __init__(
        self,
        bundle_dir: Path,
        name: str,
        args: argparse.Namespace,
        source: str,
        out=print,
        preflight: PreflightFootage | None = None,
    ) -> None:
        self.bundle = load_bundle(bundle_dir)
        self.name = name
        initial = self.bundle.initial_state()
        learned: MemoryState | None = None
        self.learn_report: LearnReport | None = None
        self.preflight: PreflightResult | None = None
        if args.state:
            learned = load_state(args.state)
            self.bundle.check_state(learned, args.state)
        calibration = state_calibration(learned, out) if learned is not None else None
        options = detector_options(args, LoopOptions(calibration=calibration))
        memory = MemoryEngine(self.bundle, learned or initial, args.provider, args.threads)
        self.loop = OnlineLoop(self.bundle, memory, options, args.provider, args.threads)
        if args.learn_frames:
            features = encode_frames(self.bundle, source, args.learn_frames, extractor=self.loop.extractor)
            self.learn_report = short_term_learning(
                self.bundle, memory, features, max_epochs=args.learn_epochs
            )
            learned = memory.state()
            out(
                f"{name}: short-term learning on frames {args.learn_frames[0]}:{args.learn_frames[1] or ''}: "
                f"{_learned(self.learn_report)}"
            )
        if preflight is not None:
            self.preflight = _preflight(self.bundle, memory, self.loop, preflight, args.learn_epochs)
            out(f"{name}: preflight learning on {preflight.describe()}: {self.preflight.describe()}")
        self.main = Series(name, "method", str(bundle_dir))
        self.variants: list[tuple[Series, MemoryEngine, bool]] = []
        if preflight is None:
            self._add_variants(args, str(bundle_dir), learned or initial, initial)
        self.levels: list[float] = []
        self.events: list[int] = []

    def _add_variants(self, args: argparse.Namespace, bundle_dir: str, start, initial) -> None:
        if args.no_online:
            memory = MemoryEngine(self.bundle, start, args.provider, args.threads)
            self.variants.append((Series(f"{self.name} w/o online", "ablation", bundle_dir), memory, False))
        if args.no_short_term:
            memory = MemoryEngine(self.bundle, initial, args.provider, args.threads)
            self.variants.append(
                (Series(f"{self.name} w/o short-term", "ablation", bundle_dir), memory, True)
            )

    def process(self, frame: Frame) -> None:
        result = self.loop.process(frame)
        self.main.scores.append(result.score)
        self.main.cells.append(self.bundle.scored_cells(result.score_map))
        self.main.ms.append(result.latency_ms["total_ms"])
        self.levels.append(result.level)
        if result.event:
            self.events.append(frame.index)
        feature = result.feature[None]
        for series, memory, online in self.variants:
            began = time.perf_counter()
            read = memory.observe(feature) if online else memory.read(feature)
            series.scores.append(read.score)
            series.cells.append(self.bundle.scored_cells(read.score_map))
            series.ms.append(1e3 * (time.perf_counter() - began))

    def series(self) -> list[Series]:
        return [self.main, *(s for s, _, _ in self.variants)]

    def close(self) -> None:
        self.loop.close()


def _learned(report: LearnReport) -> str:
    return f"{report.images} images, {report.epochs} epochs ({report.reason}), {report.seconds:.1f} s"


def frame_difference(previous: np.ndarray | None, image: np.ndarray) -> float:
    """Mean absolute difference to the previous frame over all pixels and channels (0 for the first)."""
    if previous is None or previous.shape != image.shape:
        return 0.0
    return float(cv2.absdiff(previous, image).mean())


# ---------------------------------------------------------------------------------- the run


def _names(bundles: list[Path], given: list[str] | None) -> list[str]:
    if given:
        if len(given) != len(bundles):
            raise VismemError(f"--name was given {len(given)} times for {len(bundles)} bundles")
        return given
    names = [(bundle := load_bundle(path)).memory.variant_name(bundle.feature_shape[0]) for path in bundles]
    for i, name in enumerate(names):
        if names.count(name) > 1:
            names[i] = f"{name} [{bundles[i].name}]"
    return names


def preflighted_name(name: str) -> str:
    """The table's name for a bundle's run after preflight learning."""
    return f"{name} + preflight"


def matched_baseline_name(name: str) -> str:
    """The event table's name for frame difference thresholded to the events of run ``name``."""
    return f"{FRAME_DIFFERENCE} @ {name} rate"


@dataclass
class ScoredVideo:
    """The frames as every run saw them: frame difference, each frame's time and the frame rate."""

    difference: Series
    times: np.ndarray  # seconds: each frame's t, what the event policies count gaps in
    fps: float
    seconds: float  # wall time of the scoring

    @property
    def frames(self) -> int:
        return int(self.times.size)


@dataclass
class VideoEvaluation:
    """One labelled video evaluated: what metrics.json holds (``result``) and the typed rows behind it."""

    result: dict
    evaluations: list[metrics.Evaluation]
    streams: list[EventStream]
    run_names: list[str]  # the loops run, in order; their event streams carry these names

    def evaluation(self, name: str) -> metrics.Evaluation:
        return next(item for item in self.evaluations if item.name == name)

    def stream(self, name: str) -> EventStream:
        return next(item for item in self.streams if item.name == name)


def run_evaluation(args: argparse.Namespace, out=print) -> dict:
    """Score the video with every method, evaluate them, write the outputs; returns the JSON result."""
    return evaluate_video(args, out).result


def evaluate_video(args: argparse.Namespace, out=print) -> VideoEvaluation:
    """Score the video with every method, evaluate the scores (AUC-OP ...) and the event streams,
    write the outputs."""
    labels_all = read_labels(args.labels)
    runs = _make_runs(args, out)
    scored = _score_video(args, runs)
    frames = scored.frames
    labels = _labels_within(labels_all, frames, f"the {frames} frames evaluated", args.labels, out)
    randoms = Series("random", "baseline", scores=list(np.random.default_rng(args.seed).random(frames)))
    series = [s for run in runs for s in run.series()] + [scored.difference, randoms]
    signals = [np.asarray(item.scores, dtype=np.float64) for item in series]
    if args.signal == "level":  # every row through its run's event signal (baselines: the first run's)
        owner = {id(item): run.loop.options for run in runs for item in run.series()}
        signals = [
            signal_levels(sig, owner.get(id(item), runs[0].loop.options), item.cells or None)
            for item, sig in zip(series, signals)
        ]
    evaluations = _evaluate(series, signals, labels, args)
    streams = _event_streams(runs, scored, labels, args)
    result = _bundle_result(args, runs, scored, labels, series, evaluations, streams)
    _write_bundle_outputs(args, result, runs, series, evaluations, labels)
    out(
        f"{Path(args.source).name}: {frames} frames, {labels.size} labelled, tolerance {args.tolerance}, "
        f"signal {args.signal}, {scored.seconds:.1f} s"
    )
    _print_tables(result, labels, out)
    timing = ", ".join(f"{item.name} {np.median(item.ms):.2f}" for item in series if item.ms)
    out(f"ms/frame (median): {timing}")
    out("wrote " + ", ".join(result["outputs"].values()))
    return VideoEvaluation(result, evaluations, streams, [run.name for run in runs])


def _make_runs(args: argparse.Namespace, out=print) -> list[_BundleRun]:
    """One run per bundle, and with ``--preflight`` its ``+ preflight`` twin right after it."""
    names = _names(args.bundle, args.name)
    footage = parse_preflight(args.preflight, args.preflight_frames) if args.preflight else None
    runs = []
    for path, name in zip(args.bundle, names):
        runs.append(_BundleRun(path, name, args, args.source, out))
        if footage is not None:
            runs.append(_BundleRun(path, preflighted_name(name), args, args.source, out, footage))
    return runs


def _bundle_result(
    args: argparse.Namespace,
    runs: list[_BundleRun],
    scored: ScoredVideo,
    labels: np.ndarray,
    series: list[Series],
    evaluations: list[metrics.Evaluation],
    streams: list[EventStream],
) -> dict:
    """The JSON of a bundle evaluation (metrics.json)."""
    return {
        "source": str(args.source),
        "labels_file": str(args.labels),
        "frames": scored.frames,
        "fps": scored.fps,
        "labels": labels.tolist(),
        "signal": args.signal,
        "settings": {
            **_settings(args),
            "learn_frames": args.learn_frames,
            "state": str(args.state) if args.state else None,
            "preflight": args.preflight,
            "thresholds": {run.name: run.loop.detector.threshold for run in runs},
        },
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "seconds": round(scored.seconds, 2),
        "methods": _method_rows(series, evaluations),
        "events": {run.name: run.events for run in runs},
        "event_stream": _event_stream_json(runs, scored, streams, args),
        "short_term": {
            run.name: {
                "images": run.learn_report.images,
                "epochs": run.learn_report.epochs,
                "best_error": run.learn_report.best_error,
                "seconds": round(run.learn_report.seconds, 2),
            }
            for run in runs
            if run.learn_report is not None
        },
        "preflight": {run.name: run.preflight.as_dict() for run in runs if run.preflight is not None},
        **_tables(evaluations, args),
    }


def _write_bundle_outputs(
    args: argparse.Namespace,
    result: dict,
    runs: list[_BundleRun],
    series: list[Series],
    evaluations: list[metrics.Evaluation],
    labels: np.ndarray,
) -> None:
    """metrics.json, scores.csv and (unless --no-plots) the PNGs; their paths go into result["outputs"]."""
    args.out.mkdir(parents=True, exist_ok=True)
    json_path = Path(args.json or args.out / "metrics.json")
    _write_csv(args.out / "scores.csv", series, labels, result["frames"])
    outputs = {"json": str(json_path), "scores": str(args.out / "scores.csv")}
    if not args.no_plots:
        plt = _pyplot()
        outputs["curves"] = str(
            plot_curves(plt, evaluations, args.out / "online_precision.png", args.tolerance)
        )
        main = runs[0]
        threshold = main.loop.detector.threshold
        timeline = plot_timeline(plt, main, series, labels, args.out / "timeline.png", args.source, threshold)
        outputs["timeline"] = str(timeline)
    result["outputs"] = outputs
    write_atomic(json_path, (json.dumps(result, indent=2) + "\n").encode(), what="evaluation result")


def _event_streams(
    runs: list[_BundleRun], scored: ScoredVideo, labels: np.ndarray, args: argparse.Namespace
) -> list[EventStream]:
    """Each run's events against the labels, then frame difference at each run's event rate
    (through that run's own policy settings: vismem.tools.event_metrics)."""
    common = {"within": args.within, "early": args.tolerance}
    streams = [
        event_stream(
            run.name,
            run.events,
            labels,
            scored.fps,
            scored.frames,
            threshold=run.loop.detector.threshold,
            **common,
        )
        for run in runs
    ]
    for run in runs:
        matched = matched_rate(scored.difference.scores, scored.times, run.loop.options, len(run.events))
        name = matched_baseline_name(run.name)
        streams.append(
            event_stream(
                name, matched.events, labels, scored.fps, scored.frames, threshold=matched.threshold, **common
            )
        )
    return streams


def _event_stream_json(
    runs: list[_BundleRun], scored: ScoredVideo, streams: list[EventStream], args: argparse.Namespace
) -> dict:
    return {
        "within_frames": args.within,
        "early_frames": args.tolerance,
        "fps": scored.fps,
        "minutes": round(scored.frames / scored.fps / 60.0, 4),
        "policies": {
            run.name: {
                "policy": run.loop.options.policy,
                "signal": run.loop.detector.signal.name,
                "threshold_source": run.loop.detector.threshold_source,
                "k": run.loop.detector.k,
                "rule": run.loop.detector.rule,
                "rearm": run.loop.detector.rearm,
                **run.loop.detector.policy.params(),
                # the detector's own (the policy's is only the last frame's copy; None: rank policy
                # or the online warm-up)
                "threshold": run.loop.detector.threshold,
            }
            for run in runs
        },
        "rows": [stream.row() for stream in streams],
        "table": format_event_table(streams),
    }


def _score_video(args: argparse.Namespace, runs: list[_BundleRun]) -> ScoredVideo:
    """Decode the video once, in order, and score every frame with every run and the frame difference."""
    difference = Series(FRAME_DIFFERENCE, "baseline")
    frame_indices: list[int] = []
    times: list[float] = []
    previous = None
    source = open_source(args.source)
    fps = source.fps or DEFAULT_FPS
    began = time.perf_counter()
    try:
        for frame in source:
            if args.max_frames is not None and len(frame_indices) >= args.max_frames:
                break
            for run in runs:
                run.process(frame)
            started = time.perf_counter()
            difference.scores.append(frame_difference(previous, frame.image))
            difference.ms.append(1e3 * (time.perf_counter() - started))
            previous = frame.image
            frame_indices.append(frame.index)
            times.append(frame.t)
    finally:
        source.close()
        for run in runs:
            run.close()
    frames = len(frame_indices)
    if frames == 0:
        raise VismemError(f"{args.source}: no frames decoded")
    if frame_indices != list(range(frames)):
        raise VismemError(f"{args.source}: frames did not decode in order from 0; cannot align the labels")
    return ScoredVideo(
        difference, np.asarray(times, dtype=np.float64), float(fps), time.perf_counter() - began
    )


def _labels_within(labels_all: np.ndarray, frames: int, where: str, labels_path, out=print) -> np.ndarray:
    """The labels of the frames evaluated; the others are dropped with a note (none left: an error)."""
    labels = labels_all[labels_all < frames]
    if labels.size < labels_all.size:
        out(f"note: {labels_all.size - labels.size} labelled frame(s) past frame {frames - 1} dropped")
    if labels.size == 0:
        raise VismemError(f"{labels_path}: no labelled frame within {where}")
    return labels


def _evaluate(
    series: list[Series], signals: list[np.ndarray], labels: np.ndarray, args: argparse.Namespace
) -> list[metrics.Evaluation]:
    return [
        metrics.evaluate_scores(
            item.name, signal, labels, args.delta, tolerance=args.tolerance, k_min=args.k_min
        )
        for item, signal in zip(series, signals)
    ]


def _settings(args: argparse.Namespace) -> dict:
    return {
        "deltas": [float(d) for d in args.delta],
        "tolerance": args.tolerance,
        "k_min": args.k_min,
        "ties": "pessimistic",
        "smooth": args.smooth,
        "event_signal": args.event_signal,
        "event_cells": args.event_cells,
        "threshold": args.threshold,
        "threshold_k": args.threshold_k,
        "threshold_rule": args.threshold_rule,
        "rearm": args.rearm,
        "min_gap_s": args.min_gap,
        "budget_per_minute": args.budget,
        "turned_recall": args.turned_recall,
        "seed": args.seed,
    }


def _method_rows(
    series: list[Series], evaluations: list[metrics.Evaluation], timed: bool = True
) -> list[dict]:
    """One JSON row per method: the table's numbers, its curves and each label's share (and with
    ``timed``, its bundle and median time per frame)."""
    rows = []
    for item, evaluation in zip(series, evaluations):
        row = {**evaluation.row(), "kind": item.kind}
        if timed:
            row["bundle"] = item.bundle
            row["ms_per_frame_median"] = round(float(np.median(item.ms)), 3) if item.ms else None
        online = evaluation.online.as_dict()
        row.update({key: online[key] for key in ("curves", "per_label") if key in online})
        rows.append(row)
    return rows


def _tables(evaluations: list[metrics.Evaluation], args: argparse.Namespace) -> dict:
    per_label_delta = 2.0 if 2.0 in args.delta else float(args.delta[0])
    return {
        "table": metrics.format_table(evaluations),
        "per_label_table": metrics.format_per_label(evaluations, per_label_delta),
    }


def _print_tables(result: dict, labels: np.ndarray, out=print) -> None:
    out(result["table"])
    if "event_stream" in result:
        stream = result["event_stream"]
        out(
            f"event stream: a labelled thing is found by an event {stream['early_frames']} frame(s) before "
            f"to {stream['within_frames']} after its first frame; {stream['minutes']:.2f} min of video"
        )
        out(stream["table"])
    if labels.size <= 30:
        out(result["per_label_table"])


def _write_csv(path: Path, series: list[Series], labels: np.ndarray, frames: int) -> None:
    labelled = np.zeros(frames, dtype=int)
    labelled[labels] = 1
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frame", "label", *(s.name for s in series)])
        for index in range(frames):
            writer.writerow([index, labelled[index], *(f"{s.scores[index]:.6g}" for s in series)])


# ------------------------------------------------------------------------------------ plots


def _pyplot():
    return pyplot("; or pass --no-plots")


def plot_curves(plt, evaluations: Sequence[metrics.Evaluation], path: Path, tolerance: int) -> Path:
    """One square panel per method: online precision over n/N per delta, AUC-OP in brackets (paper style)."""
    columns = min(3, len(evaluations))
    rows = math.ceil(len(evaluations) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(3.6 * columns, 3.8 * rows), squeeze=False)
    for axis in axes.ravel()[len(evaluations) :]:
        axis.set_visible(False)
    for axis, evaluation in zip(axes.ravel(), evaluations):
        online = evaluation.online
        for i, delta in enumerate(online.deltas):
            axis.plot(online.x, online.curves[i], label=f"[{online.auc[delta]:.2f}] $\\delta$={delta:g}")
        axis.set_xlim(0, 1)
        axis.set_ylim(0, 1.02)
        axis.set_aspect("equal")
        axis.grid(True)
        axis.legend(loc="lower left", fontsize=8)
        axis.set_title(evaluation.name, fontsize=10)
        axis.set_xlabel("sequence length n/N")
        axis.set_ylabel("online precision")
    figure.suptitle(f"Curve of online precision ($\\tau$={tolerance})")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def plot_timeline(
    plt, run: _BundleRun, series: list[Series], labels: np.ndarray, path: Path, source: str, threshold: float
) -> Path:
    """The main method's score and level with labels and events; the other rows normalised below."""
    figure, (top, bottom) = plt.subplots(
        2, 1, figsize=(12, 6), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    frames = np.arange(len(run.levels))
    for axis in (top, bottom):
        for label in labels:
            axis.axvline(label, color="tab:green", alpha=0.35, linewidth=1.2)
    top.plot(frames, run.main.scores, color="0.6", linewidth=0.8, label="score")
    top.plot(
        frames,
        run.levels,
        color="tab:blue",
        linewidth=1.4,
        label=f"level (the {run.loop.detector.signal.name} event signal)",
    )
    if threshold is not None:
        top.axhline(
            threshold, color="tab:red", linestyle="--", linewidth=0.8, label=f"threshold {threshold:g}"
        )
    if run.events:
        top.scatter(
            run.events,
            np.asarray(run.levels)[run.events],
            color="tab:red",
            marker="v",
            zorder=3,
            label=f"events ({len(run.events)})",
        )
    top.plot([], [], color="tab:green", alpha=0.6, label=f"labelled frames ({labels.size})")
    top.set_ylabel("interest")
    top.set_title(f"{Path(source).name}: {run.main.name}")
    top.legend(loc="upper right", fontsize=8, ncol=3)
    top.grid(True, alpha=0.3)
    for item in series:
        if item is run.main or item.name == "random":  # random is in the table; here it only hides the rest
            continue
        values = np.asarray(item.scores, dtype=np.float64)
        span = values.max() - values.min()
        normalised = (values - values.min()) / span if span > 0 else np.zeros_like(values)
        bottom.plot(frames, normalised, label=item.name, linewidth=0.9)
    bottom.set_ylabel("score (min-max)")
    bottom.set_xlabel("frame")
    bottom.legend(loc="upper right", fontsize=7, ncol=3)
    bottom.grid(True, alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


# ------------------------------------------------------------------------------ recorded runs

RECORDED = "recorded run"  # the table's name for the scores a run logged
_BUNDLE_ONLY = (
    "bundle",
    "source",
    "name",
    "no_online",
    "learn_frames",
    "state",
    "no_short_term",
    "preflight",
    "preflight_frames",
    "sequences",
)


def recorded_signal(
    run_dir: Path, signal: str = "score", max_frames: int | None = None
) -> tuple[np.ndarray, Path]:
    """The per-frame ``score`` (or the run's own ``level``, its event signal) of a recorded run,
    frame 0 first, from its per-frame log (``RunLayout.frames_log``), and that log's path."""
    log = RunLayout(Path(run_dir)).frames_log
    frames = read_records(log).frames[:max_frames]
    if not frames:
        raise VismemError(f"{log}: no frame records to evaluate")
    if [record.frame for record in frames] != list(range(len(frames))):
        first_gap = next(i for i, record in enumerate(frames) if record.frame != i)
        raise VismemError(
            f"{log}: frame {first_gap} is missing (a live run, or a damaged log): the labels "
            "need every frame from 0 in order"
        )
    values = [getattr(record, signal) for record in frames]
    missing = next(
        (record.frame for record, value in zip(frames, values) if value is None or not math.isfinite(value)),
        None,
    )
    if missing is not None:
        raise VismemError(f"{log}: frame {missing} has no {signal}")
    return np.asarray(values, dtype=np.float64), log


def evaluate_recorded_run(args: argparse.Namespace, out=print) -> dict:
    """``--run RUN_DIR``: score what a run logged (no bundle is run) against the labels, beside the
    seeded random baseline; writes metrics.json, scores.csv and (unless --no-plots) the curves.

    ``--signal level`` takes the level the run recorded (its own event signal); the random row
    goes through the event signal of the detector flags (``--event-signal``, ``--smooth``,
    ``--event-cells``), as in the bundle mode."""
    labels_all = read_labels(args.labels)
    signal, log = recorded_signal(args.run, args.signal, args.max_frames)
    frames = signal.size
    labels = _labels_within(labels_all, frames, f"the {frames} frames of {log}", args.labels, out)
    randoms = np.random.default_rng(args.seed).random(frames)
    series = [
        Series(RECORDED, "method", scores=signal.tolist()),
        Series("random", "baseline", scores=randoms.tolist()),
    ]
    random_signal = signal_levels(randoms, detector_options(args)) if args.signal == "level" else randoms
    evaluations = _evaluate(series, [signal, random_signal], labels, args)
    result = {
        "run": str(args.run),
        "frames_log": str(log),
        "labels_file": str(args.labels),
        "frames": frames,
        "labels": labels.tolist(),
        "signal": args.signal,
        "settings": _settings(args),
        "methods": _method_rows(series, evaluations, timed=False),
        **_tables(evaluations, args),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    json_path = Path(args.json or args.out / "metrics.json")
    _write_csv(args.out / "scores.csv", series, labels, frames)
    outputs = {"json": str(json_path), "scores": str(args.out / "scores.csv")}
    if not args.no_plots:
        curves = plot_curves(_pyplot(), evaluations, args.out / "online_precision.png", args.tolerance)
        outputs["curves"] = str(curves)
    result["outputs"] = outputs
    write_atomic(json_path, (json.dumps(result, indent=2) + "\n").encode(), what="evaluation result")
    out(
        f"{log}: {frames} frames, {labels.size} labelled, tolerance {args.tolerance}, "
        f"signal {args.signal} (recorded)"
    )
    _print_tables(result, labels, out)
    out("wrote " + ", ".join(outputs.values()))
    return result


def check_mode(args: argparse.Namespace) -> None:
    """Either ``--run RUN_DIR`` (a recorded run) or ``--bundle DIR --source VIDEO`` (run the bundles)."""
    if args.run is not None:
        given = [name for name in _BUNDLE_ONLY if getattr(args, name) not in (None, False)]
        if given:
            flags = ", ".join("--" + name.replace("_", "-") for name in given)
            raise VismemError(f"--run scores what a run recorded: {flags} run bundles and cannot go with it")
    elif args.sequences is not None:
        given = [
            name
            for name in ("source", "labels", "preflight", "preflight_frames", "json")
            if getattr(args, name)
        ]
        if given:
            flags = ", ".join("--" + name.replace("_", "-") for name in given)
            raise VismemError(
                f"--sequences takes each sequence's video, labels and preflight from its json: drop {flags}"
            )
        if not args.bundle:
            raise VismemError("--sequences needs --bundle DIR")
    elif not args.bundle or not args.source:
        raise VismemError("give --bundle DIR and --source VIDEO (or --run RUN_DIR for a recorded run)")
    if args.labels is None and args.sequences is None:
        raise VismemError("give --labels FILE (frame indices, one per line)")
    if args.preflight_frames is not None and not args.preflight:
        raise VismemError("--preflight-frames needs --preflight FOOTAGE")


# ------------------------------------------------------------------------------ command line


def _frame_range(text: str) -> tuple[int, int | None]:
    from vismem.tools.learn import parse_frames

    return parse_frames(text)


def _add_event_arguments(parser: argparse.ArgumentParser) -> None:
    """The event stream's flags: the window that finds a thing, the preflight rows."""
    parser.add_argument(
        "--within",
        type=non_negative_int,
        default=DEFAULT_WITHIN,
        metavar="N",
        help=f"event stream: an event finds a labelled thing up to N frames after its first frame "
        f"(and --tolerance frames before it; default {DEFAULT_WITHIN})",
    )
    parser.add_argument(
        "--preflight",
        metavar="FOOTAGE",
        help="add '+ preflight' rows: each bundle again after short-term learning on this video or "
        "image folder (FILE:START:STOP for frames [START, STOP) of it)",
    )
    parser.add_argument(
        "--preflight-frames",
        type=_frame_range,
        metavar="START:STOP",
        help="frames [START, STOP) of --preflight (instead of FILE:START:STOP)",
    )


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=prog,
        description="Evaluate a labelled video: the paper's AUC-OP, precision and AUC-ROC, "
        "against naive baselines.",
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--bundle",
        type=Path,
        action="append",
        metavar="DIR",
        help="bundle folder (repeat for several, e.g. the ablation variants)",
    )
    parser.add_argument(
        "--name", action="append", help="table name for each --bundle, in order (default: from its variant)"
    )
    parser.add_argument("--source", help="video file or image folder (every frame is scored, in order)")
    parser.add_argument(
        "--run",
        type=Path,
        metavar="RUN_DIR",
        help="instead of --bundle/--source: score the per-frame scores a run recorded (its frames.jsonl)",
    )
    parser.add_argument(
        "--sequences",
        type=Path,
        nargs="+",
        metavar="DIR",
        help="instead of --source/--labels: every DIR/*.json of 'python -m vismem.tools.sequences', "
        "each with and without its preflight footage, into one table (vismem.tools.event_suite); "
        "several folders (draws with other --seed values) pool their means",
    )
    parser.add_argument("--labels", type=Path, help="label file: frame indices, one per line, '#' comments")
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})"
    )
    parser.add_argument("--json", type=Path, help="write the JSON result here (default OUT/metrics.json)")
    parser.add_argument(
        "--no-online", action="store_true", help="add the ablation without online learning (no writes)"
    )
    parser.add_argument(
        "--learn-frames",
        type=_frame_range,
        metavar="START:STOP",
        help="short-term learning on these frames of --source before the run",
    )
    parser.add_argument(
        "--learn-epochs", type=positive_int, default=20, help="short-term learning epoch limit (default 20)"
    )
    parser.add_argument(
        "--state", type=Path, help="start from this learned memory state (from 'vismem learn')"
    )
    parser.add_argument(
        "--no-short-term",
        action="store_true",
        help="add the ablation without short-term learning (needs --learn-frames or --state)",
    )
    parser.add_argument(
        "--delta",
        type=positive_float,
        nargs="+",
        default=list(metrics.DEFAULT_DELTAS),
        help="deltas (default 1 2 3 4)",
    )
    parser.add_argument(
        "--tolerance",
        type=non_negative_int,
        default=metrics.DEFAULT_TOLERANCE,
        help="frame tolerance (default 1)",
    )
    parser.add_argument(
        "--k-min", type=positive_int, default=1, help="K_min of the online ranking (default 1)"
    )
    parser.add_argument(
        "--signal",
        choices=("score", "level"),
        default="score",
        help="what the ranking metrics score: the raw score (default) or the loop's event signal "
        "(its level; --event-signal picks which signal the detector computes)",
    )
    add_detector_arguments(parser)
    _add_event_arguments(parser)
    parser.add_argument("--seed", type=seed_value, default=0, help="seed of the random baseline (default 0)")
    parser.add_argument("--max-frames", type=positive_int, help="evaluate only the first N frames")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNGs (no matplotlib needed)")
    parser.add_argument(
        "--provider", action="append", metavar="EP", help="execution provider: cpu (default), cuda, tensorrt"
    )
    parser.add_argument("--threads", type=thread_count, help="onnxruntime threads (default: all cores)")
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Evaluate one or more bundles on a labelled video and print the table."""
    args = build_parser(prog).parse_args(argv)
    check_mode(args)
    if args.no_short_term and not (args.learn_frames or args.state):
        raise VismemError(
            "--no-short-term compares against short-term learning: give --learn-frames or --state"
        )
    if not args.no_plots:
        _pyplot()  # fail before the run, not after it
    try:
        if args.run is not None:
            evaluate_recorded_run(args)
        elif args.sequences is not None:
            from vismem.tools.event_suite import run_suite

            run_suite(args)
        else:
            run_evaluation(args)
    except metrics.MetricError as error:
        raise VismemError(str(error)) from None
    return 0


if __name__ == "__main__":  # python -m: errors as one line, like the vismem command
    from vismem.tools.cli import main as cli_main

    raise SystemExit(cli_main(["eval", *sys.argv[1:]]))
