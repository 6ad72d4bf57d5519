"""``vismem run``: the online loop on a camera, file, folder or stream, with a persistent memory."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from vismem.core.errors import StateError, VismemError
from vismem.core.memory_config import PAPER_SCORE
from vismem.core.sources import FrameSource, open_source
from vismem.runtime.bundle import load_bundle
from vismem.runtime.calibration import CALIBRATION_KEY, ScoreCalibration
from vismem.runtime.engine import DFT_CHOICES, MemoryEngine
from vismem.runtime.events import DETECTOR_PARAMS, SIGNAL_KINDS, THRESHOLD_RULES
from vismem.runtime.inference import fp16_cosine_line
from vismem.runtime.loop import TURNED_RECALL, LoopOptions, OnlineLoop
from vismem.runtime.mavlink_params import EXTRA_KEY, PARAM_RANGES, LiveParameters
from vismem.runtime.outputs import format_summary
from vismem.runtime.persistence import Checkpointer, StateStore, install_signal_handlers
from vismem.runtime.state import MemoryState
from vismem.runtime.vehicle import VehicleState
from vismem.tools.cli import (
    NumberRange,
    OneLineParser,
    non_negative_float,
    positive_int,
    thread_count,
)

log = logging.getLogger("vismem.run")

#: The flags that set a live MAVLink parameter take its range (runtime.mavlink_params: INT_THRESHOLD,
#: INT_MIN_GAP, INT_BUDGET, INT_STREAM_HZ, INT_GEO_AGE), so a value the ground station would be
#: refused is refused at the command line too.
THRESHOLD = NumberRange(float, *PARAM_RANGES["INT_THRESHOLD"])
THRESHOLD_K = NumberRange(float, *PARAM_RANGES["INT_THR_K"])
REARM = NumberRange(float, *PARAM_RANGES["INT_REARM"])
MIN_GAP_S = NumberRange(float, *PARAM_RANGES["INT_MIN_GAP"])
BUDGET = NumberRange(int, *(int(bound) for bound in PARAM_RANGES["INT_BUDGET"]))
SCORE_RATE_HZ = NumberRange(float, *PARAM_RANGES["INT_STREAM_HZ"])
GEOTAG_MAX_AGE_S = NumberRange(float, *PARAM_RANGES["INT_GEO_AGE"])
_REARM_PARAM = next(param for param in DETECTOR_PARAMS if param.name == "INT_REARM")
#: MAVLink system ids (0 is the broadcast address).
SYSTEM_ID = NumberRange(int, 1, 255)


def add_smoothing_argument(parser: argparse.ArgumentParser) -> None:
    """``--smooth K`` (alias ``--window``): the K of the mean, max and min event signals."""
    parser.add_argument(
        "--smooth",
        "--window",
        dest="smooth",
        type=positive_int,
        default=LoopOptions.smoothing_frames,
        metavar="K",
        help=f"K of the --event-signal mean, max and min: over the last K frames (default "
        f"{LoopOptions.smoothing_frames})",
    )


def add_detector_arguments(parser: argparse.ArgumentParser) -> None:
    """The event detector's flags (runtime.events.EventDetector), one set for ``vismem run``,
    ``vismem demo`` and ``vismem eval``: the event signal and its K and C, the threshold (fixed, or
    median + k MAD), the hysteresis, the gap and the budget. :func:`detector_options` reads them."""
    parser.add_argument(
        "--event-signal",
        choices=tuple(SIGNAL_KINDS),
        default=LoopOptions.signal,
        help=f"the event signal the threshold applies to (default {LoopOptions.signal}: "
        f"{SIGNAL_KINDS[LoopOptions.signal]}; docs/design.md section 2)",
    )
    add_smoothing_argument(parser)
    parser.add_argument(
        "--event-cells",
        type=positive_int,
        default=LoopOptions.signal_cells,
        metavar="C",
        help=f"C of the per-cell event signals: the mean of the C largest local rises (local_rise) or "
        f"per-cell rises (cell_rise) (default {LoopOptions.signal_cells})",
    )
    parser.add_argument(
        "--threshold",
        type=THRESHOLD,
        help=f"a fixed threshold on the event signal, 0 to {THRESHOLD.high:g} (default: median + k x MAD of "
        "the signal of the held-out preflight frames 'vismem learn' calibrated, or of the last frames; "
        "INT_THRESHOLD)",
    )
    parser.add_argument(
        "--threshold-k",
        type=THRESHOLD_K,
        default=LoopOptions.threshold_k,
        metavar="K",
        help=f"the k of median + k x MAD, 0 to 100 (default {LoopOptions.threshold_k:g}; INT_THR_K)",
    )
    parser.add_argument(
        "--threshold-rule",
        choices=tuple(THRESHOLD_RULES),
        default=LoopOptions.threshold_rule,
        help=f"how a preflight calibration and the last frames make the threshold (default "
        f"{LoopOptions.threshold_rule}: {THRESHOLD_RULES[LoopOptions.threshold_rule]})",
    )
    parser.add_argument(
        "--rearm",
        type=REARM,
        default=LoopOptions.rearm,
        metavar="R",
        help="hysteresis: after an event, re-arm once the signal is below median + R x (threshold - median), "
        f"0 to 1, negative: no hysteresis (default {LoopOptions.rearm:g}; INT_REARM)",
    )
    parser.add_argument(
        "--min-gap",
        type=MIN_GAP_S,
        default=LoopOptions.min_gap_s,
        metavar="SECONDS",
        help=f"minimum time between events, up to 3600 (default {LoopOptions.min_gap_s:g}; INT_MIN_GAP)",
    )
    parser.add_argument(
        "--budget",
        type=BUDGET,
        metavar="N",
        help="at most N events in any 60 s, up to 1000 (default and 0: no limit; INT_BUDGET)",
    )
    parser.add_argument(
        "--turned-recall",
        choices=tuple(TURNED_RECALL),
        default=LoopOptions.turned_recall,
        help="before a frame fires, read it turned (half: by 180 degrees; quarters: by 90, 180 and 270, "
        "the half turn alone on a non-square input) against the memory; it fires only if, each cell at "
        "the lower novelty, it still reaches the threshold: a thing seen from another heading is not new "
        f"(the threshold policy and the per-cell signals; default {LoopOptions.turned_recall})",
    )


def detector_options(args: argparse.Namespace, options: LoopOptions | None = None) -> LoopOptions:
    """``options`` (default: LoopOptions()) with the detector fields of :func:`add_detector_arguments`."""
    return replace(
        options or LoopOptions(),
        signal=args.event_signal,
        smoothing_frames=args.smooth,
        signal_cells=args.event_cells,
        threshold=args.threshold,
        threshold_k=args.threshold_k,
        threshold_rule=args.threshold_rule,
        rearm=_REARM_PARAM.attribute_value(args.rearm),
        min_gap_s=args.min_gap,
        budget_per_minute=args.budget,
        turned_recall=args.turned_recall,
    )


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of the online loop (shared with ``vismem demo``)."""
    parser.add_argument(
        "--state",
        type=Path,
        help="memory state file: resumed if present, checkpointed while running and at exit",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=non_negative_float,
        default=30.0,
        metavar="SECONDS",
        help="checkpoint the state every this many seconds (default 30; 0 = every frame)",
    )
    parser.add_argument("--log", type=Path, metavar="FILE.jsonl", help="per-frame JSON Lines log")
    parser.add_argument(
        "--events", type=Path, metavar="DIR", help="folder for events.jsonl and a JPEG per interesting frame"
    )
    parser.add_argument(
        "--wait-for-source",
        type=non_negative_float,
        default=0.0,
        metavar="SECONDS",
        help="a live source (camera, stream, pipeline) that will not open yet is retried for this long "
        "before the run gives up (a camera still booting; default 0: one try)",
    )
    parser.add_argument(
        "--video", type=Path, metavar="FILE.mp4", help="annotated video with the interest level bar"
    )
    add_detector_arguments(parser)
    parser.add_argument(
        "--policy",
        choices=("threshold", "rank"),
        default="threshold",
        help="event policy: level >= --threshold, or top --rank-k of the last --rank-window frames",
    )
    parser.add_argument(
        "--rank-k", type=positive_int, default=1, metavar="K", help="rank policy: top K (default 1)"
    )
    parser.add_argument(
        "--rank-window",
        type=positive_int,
        default=100,
        metavar="N",
        help="rank policy: of the last N frames (default 100)",
    )
    parser.add_argument(
        "--no-online", action="store_true", help="ablation: read only, never write frames into the memory"
    )
    parser.add_argument("--max-frames", type=positive_int, metavar="N", help="stop after N frames")
    parser.add_argument(
        "--provider",
        action="append",
        metavar="EP",
        help="execution provider: cpu (default), openvino, cuda, tensorrt; repeat to list fallbacks",
    )
    add_dft_argument(parser)
    add_fp16_argument(parser)
    parser.add_argument(
        "--threads", type=thread_count, default=None, help="onnxruntime threads (default: all cores)"
    )
    parser.add_argument(
        "--int8", action="store_true", help="use the bundle's INT8 encoder (exported with --int8)"
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="pace a video file or folder at its frame rate, as a camera would deliver it",
    )
    parser.add_argument(
        "--report",
        action="store_true",
        help="when the run ends, write the flight review (report.html, map.png, events.geojson/.kml) "
        "next to --log / --events (needs matplotlib)",
    )
    parser.add_argument("--quiet", action="store_true", help="print only the summary")
    mav = parser.add_argument_group(
        "MAVLink (tags events to the autopilot and ground station; docs/design.md section 6)"
    )
    mav.add_argument(
        "--mavlink",
        metavar="URL",
        help="pymavlink link: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or a serial device "
        "/dev/ttyACM0[,BAUD] (default baud 57600)",
    )
    mav.add_argument(
        "--mavlink-key",
        metavar="KEY",
        help="MAVLink 2 signing: a passphrase, or a file holding it (sha256 as MAVProxy's 'signing key'; "
        "anything with a / or starting with ~ or . must be an existing file); everything sent is signed, "
        "unsigned input other than HEARTBEAT/RADIO_STATUS is rejected, only signed traffic names the "
        "autopilot; the signing timestamp is kept in STATE.signing",
    )
    mav.add_argument(
        "--mavlink-sysid",
        type=SYSTEM_ID,
        metavar="ID",
        help="system id to use (default: learned from the autopilot's HEARTBEAT; 1 until then)",
    )
    mav.add_argument(
        "--geotag-max-age",
        type=GEOTAG_MAX_AGE_S,
        default=1.0,
        metavar="SECONDS",
        help="geotag an event only with a position at most this old, 0.1 to 10 (default 1; INT_GEO_AGE)",
    )
    mav.add_argument(
        "--score-rate",
        type=SCORE_RATE_HZ,
        default=2.0,
        metavar="HZ",
        help="NAMED_VALUE_FLOAT INT_SCORE stream rate, 0 = off (default 2, at most 5; INT_STREAM_HZ)",
    )


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description="Score every frame's interest online and learn as it goes.")
    parser.add_argument("--bundle", required=True, type=Path, help="bundle folder written by 'vismem export'")
    parser.add_argument(
        "--source",
        required=True,
        help="camera index, video file, image folder, or RTSP/HTTP/UDP/TCP/GStreamer URL",
    )
    add_run_arguments(parser)
    return parser


def loop_options(args: argparse.Namespace) -> LoopOptions:
    """The loop's options from the flags (each flag's own range is its ``type=``); here what spans
    flags, and outputs that cannot be written where they point."""
    if args.report and not (args.log or args.events):
        raise VismemError("--report needs --log FILE.jsonl or --events DIR to report on")
    if args.policy == "rank" and not 1 <= args.rank_k <= args.rank_window:
        raise VismemError(
            f"--rank-k must be between 1 and --rank-window ({args.rank_window}), got {args.rank_k}"
        )
    check_output_paths(args)
    options = LoopOptions(
        policy=args.policy,
        rank_top_k=args.rank_k,
        rank_window=args.rank_window,
        log_path=args.log,
        events_dir=args.events,
        video_path=args.video,
        max_frames=args.max_frames,
        online_writes=not args.no_online,
        int8=args.int8,
        fp16=getattr(args, "fp16", False),
        realtime=getattr(args, "realtime", False),
    )
    return detector_options(args, options)


def check_output_paths(args: argparse.Namespace) -> None:
    """One line, before anything opens, for an output that points at the wrong kind of thing:
    ``--events`` at a file (or below one), ``--log`` / ``--video`` / ``--state`` at a folder."""
    for flag, path, folder in (
        ("--events", args.events, True),
        ("--log", args.log, False),
        ("--video", args.video, False),
        ("--state", args.state, False),
    ):
        if path is None:
            continue
        if folder and path.exists() and not path.is_dir():
            raise VismemError(
                f"--events {path} is a file; give a folder for events.jsonl and the event frames"
            )
        if not folder and path.is_dir():
            raise VismemError(f"{flag} {path} is a folder; give a file name")
        above = next((parent for parent in Path(path).parents if parent.exists()), None)
        if above is not None and not above.is_dir():
            raise VismemError(f"{flag} {path}: {above} is a file, not a folder")


#: Each flag that sets a persisted parameter, and the saved parameters it wins over when given with a
#: non-default value: its own, and those that would undo it on restore (a saved INT_THR_K derives
#: the threshold again, a saved INT_THRESHOLD fixes it over a new k).
_FLAG_OVERRIDES = {
    "threshold": ("INT_THRESHOLD", "INT_THR_K"),
    "threshold_k": ("INT_THR_K", "INT_THRESHOLD"),
    "rearm": ("INT_REARM",),
    "min_gap": ("INT_MIN_GAP",),
    "budget": ("INT_BUDGET",),
    "score_rate": ("INT_STREAM_HZ",),
    "geotag_max_age": ("INT_GEO_AGE",),
}


def _overridden(args: argparse.Namespace) -> set[str]:
    """The saved parameters the flags given (with a non-default value) win over."""
    defaults = argparse.ArgumentParser()
    add_run_arguments(defaults)
    return {
        name
        for flag, names in _FLAG_OVERRIDES.items()
        if getattr(args, flag, None) != defaults.get_default(flag)
        for name in names
    }


#: The event signal that live-tuned parameters saved before the signal was recorded were tuned on
#: (the default then).
LEGACY_TUNED_SIGNAL = "rise"
#: The live parameters on the event signal's scale: tuned for another signal, they are not restored.
SIGNAL_SCALE_PARAMS = ("INT_THRESHOLD", "INT_THR_K")


def tuned_parameters(
    saved: dict, score_key: str, signal: str | None = None
) -> tuple[dict | None, str | None]:
    """The live-tuned parameters a state's extra keeps (None if none), less an INT_THRESHOLD tuned for
    another score than ``score_key`` (``Bundle.score_key``: on another scale; states from before
    score modes were scored the paper's way) and, where ``signal`` is given, less INT_THRESHOLD and
    INT_THR_K tuned on another event signal (``EventSignal.name``; states from before it was
    recorded: LEGACY_TUNED_SIGNAL); and what was left out, in words."""
    stored = saved.get(EXTRA_KEY) if isinstance(saved, dict) else None
    if not isinstance(stored, dict):
        return None, None
    saved_key = saved.get("score", PAPER_SCORE)
    saved_signal = saved.get("signal", LEGACY_TUNED_SIGNAL)
    if signal is not None and saved_signal != signal and any(n in stored for n in SIGNAL_SCALE_PARAMS):
        left_out = [name for name in SIGNAL_SCALE_PARAMS if name in stored]
        kept = {name: value for name, value in stored.items() if name not in SIGNAL_SCALE_PARAMS}
        verb = "was" if len(left_out) == 1 else "were"
        names = " and ".join(left_out)
        return kept, f"the state's {names} {verb} tuned on the {saved_signal} signal, this run's is {signal}"
    if "INT_THRESHOLD" not in stored or saved_key == score_key:
        return stored, None
    kept = {name: value for name, value in stored.items() if name != "INT_THRESHOLD"}
    return (
        kept,
        f"the state's INT_THRESHOLD was tuned for the {saved_key} score, this bundle scores {score_key}",
    )


def live_parameters(loop: OnlineLoop, args: argparse.Namespace, saved: dict, out=print) -> LiveParameters:
    """The loop's tunable parameters: from the flags, then the values tuned live in an earlier run
    (persisted in the state's extra) unless a flag overrides them."""
    try:
        params = LiveParameters(
            loop,
            stream_hz=getattr(args, "score_rate", 2.0),
            geotag_max_age_s=getattr(args, "geotag_max_age", 1.0),
        )
    except ValueError as error:
        raise VismemError(f"--score-rate / --geotag-max-age: {error}") from None
    stored, note = tuned_parameters(saved, loop.bundle.score_key, loop.detector.signal.name)
    if note:
        out(f"parameters: {note}: not restored")
    if stored is not None:
        overridden = _overridden(args)
        kept = {name: value for name, value in stored.items() if name not in overridden}
        current = params.values()
        restored = {name: value for name, value in params.restore(kept).items() if value != current.get(name)}
        if restored:
            out(
                "parameters: restored from the state "
                + ", ".join(f"{name}={value:g}" for name, value in restored.items())
            )
    if args.threshold is not None and loop.detector.uses_threshold:
        loop.detector.set_threshold(args.threshold, "--threshold")  # after the restore: the flag wins
    return params


@dataclass
class RunOutcome:
    """What a run left behind: the loop, the outputs on disk, and what could not be saved."""

    loop: OnlineLoop
    saved: dict[str, str]  # the summary's name -> path, for outputs that are on disk
    failures: list[str]  # every write failure, recovered or not, in words
    not_saved: list[str]  # what was lost, in a few words each: non-empty means exit status 1

    @property
    def exit_status(self) -> int:
        return 1 if self.not_saved else 0


def add_dft_argument(parser: argparse.ArgumentParser) -> None:
    """``--dft op|matmul|auto``: the memory graphs' DFT lowering (``engine.resolve_lowering``)."""
    parser.add_argument(
        "--dft",
        choices=DFT_CHOICES,
        default="auto",
        help="DFT lowering of the memory graphs: op (ONNX DFT, float64), matmul (constant DFT matrices, "
        "float32), auto (default: op on the CPU provider, matmul on any other)",
    )


def add_fp16_argument(parser: argparse.ArgumentParser) -> None:
    """``--fp16``: the encoder's TensorRT engine in FP16 (``FeatureExtractor(fp16=True)``)."""
    parser.add_argument(
        "--fp16",
        action="store_true",
        help="run the encoder in FP16 on TensorRT (needs --provider tensorrt; prints the feature cosine "
        "against the FP32 encoder at start)",
    )


def placement_line(extractor, memory: MemoryEngine) -> str:
    """Which lowering the memory graphs use, where the memory lives and where each graph's nodes run
    (checked, not assumed)."""
    graphs = {"encoder": extractor.placement, **memory.placement}
    return f"graphs ({memory.lowering} DFT lowering, {memory.residency}-resident memory): " + "; ".join(
        f"{name} {placement}" for name, placement in graphs.items()
    )


def run_session(args: argparse.Namespace, source_spec: str | FrameSource, out=print) -> RunOutcome:
    """Resume the memory, run the loop over the source, checkpoint, print the summary, and say which
    outputs were saved and what was lost (the exit status of ``vismem run``). A failing output
    never ends the run: the loop counts and retries. ``source_spec`` is what ``--source`` names,
    or a source already open (the demo flight's camera), which the session closes."""
    bundle = load_bundle(args.bundle)
    options = loop_options(args)
    link_options = mavlink_options(args)  # a bad URL or key fails here, before the camera opens
    source = (
        source_spec
        if isinstance(source_spec, FrameSource)
        else open_source(source_spec, wait_for_source=getattr(args, "wait_for_source", 0.0))
    )
    store, state = _resume(bundle, args.state, out)
    calibration = state_calibration(state, out)
    options = replace(options, calibration=calibration)
    memory = MemoryEngine(bundle, state, args.provider, args.threads, args.dft)
    # The MAVLink receiver feeds the vehicle's position and clock; without a link nothing is geotagged.
    vehicle = VehicleState(max_age_s=getattr(args, "geotag_max_age", 1.0)) if link_options else None
    loop = OnlineLoop(bundle, memory, options, args.provider, args.threads, vehicle=vehicle)
    out(placement_line(loop.extractor, memory))
    if options.fp16:
        out(fp16_cosine_line(loop.extractor, args.threads))
    params = live_parameters(loop, args, state.extra, out)
    out(loop.detector.describe())
    if loop.turns():
        out(f"turned recall: a frame about to fire is read turned too ({loop.describe_turns()})")
    link = start_mavlink(loop, params, link_options, out)
    checkpointer = (
        Checkpointer(
            store, memory.state, args.checkpoint_every, get_extra=lambda: checkpoint_extra(loop, params)
        )
        if store
        else None
    )
    started = time.perf_counter()
    last_print = [started]
    saved_frames: list[int] = []  # loop.frames at each successful checkpoint

    def on_idle() -> None:
        if checkpointer and checkpointer.maybe_save():
            saved_frames.append(loop.frames)
        now = time.perf_counter()
        if not args.quiet and now - last_print[0] >= 5.0 and loop.frames:
            last_print[0] = now
            out(f"  {loop.frames} frames, {loop.frames / (now - started):.1f} FPS, {loop.events} events")

    try:
        with install_signal_handlers(on_stop=lambda: setattr(loop, "stop_requested", True)) as handlers:
            loop.run(source, on_idle=on_idle)
            if handlers.signal_name:
                out(f"stopping on {handlers.signal_name}")
    finally:
        source.close()
        # What the link posted last still runs, and its answers still go out, before the link
        # closes (nothing runs once a stop was requested).
        loop.drain_requests()
        if link:
            link.close()
        loop.close()
        if checkpointer and checkpointer.final_save():
            saved_frames.append(loop.frames)
    outcome = _outcome(loop, args, checkpointer, saved_frames[-1] if saved_frames else None)
    _summarise(outcome, link, args, time.perf_counter() - started, out)
    return outcome


def state_calibration(state: MemoryState, out=print) -> ScoreCalibration | None:
    """The preflight calibration ``vismem learn`` stored in the state, if any (an unusable one: a note)."""
    try:
        return ScoreCalibration.from_extra(state.extra)
    except StateError as error:
        out(f"note: {error}; the threshold adapts online instead")
        return None


def checkpoint_extra(loop: OnlineLoop, params: LiveParameters) -> dict:
    """The metadata saved with each checkpoint: frames, score key, the event signal the live
    parameters are tuned on, the live parameters (a threshold
    only where it was fixed: a derived one is derived again on resume) and the calibration (none
    once the memory was reset: ``OnlineLoop.reset_memory`` drops it)."""
    values = params.values()
    if loop.detector.threshold_source != "explicit":
        values.pop("INT_THRESHOLD", None)
    extra = {
        "frames": loop.frames,
        "score": loop.bundle.score_key,
        "signal": loop.detector.signal.name,
        EXTRA_KEY: values,
    }
    calibration = loop.detector.calibration
    if calibration is not None:
        extra[CALIBRATION_KEY] = calibration.to_extra()
    return extra


def _resume(bundle, state_path: Path | None, out=print) -> tuple[StateStore | None, MemoryState]:
    """The state store (``--state``) and the memory to start from: resumed, else the bundle's initial one."""
    if state_path is None:
        out("memory: the bundle's initial memory (no --state: nothing is kept after this run)")
        return None, bundle.initial_state()
    store = StateStore(state_path, bundle)
    state, message = store.resume()
    out(message)
    return store, state


def _outcome(
    loop: OnlineLoop, args: argparse.Namespace, checkpointer: Checkpointer | None, saved_frames: int | None
) -> RunOutcome:
    """Which outputs are on disk and what was lost, from the loop's outputs and the checkpoints."""
    outcome = RunOutcome(loop, {}, [], [])
    health = loop.output_health()
    paths = {"log": args.log, "events": args.events, "video": loop.video_path}
    for name, path in paths.items():
        if name in health and health[name].saved:
            outcome.saved[name] = str(path)
    for output in health.values():
        if output.report():
            outcome.failures.append(output.report())
        if output.problem():
            outcome.not_saved.append(output.problem())
    if checkpointer is not None:
        if checkpointer.saves:
            outcome.saved["state"] = str(args.state)
        if checkpointer.failures:
            tried = checkpointer.failures + checkpointer.saves
            last = f"last: {checkpointer.last_error}" if checkpointer.last_error else "the last one succeeded"
            outcome.failures.append(
                f"memory state: {checkpointer.failures} of {tried} checkpoints failed ({last})"
            )
        if saved_frames is None:
            outcome.not_saved.append(f"memory state never saved to {args.state}")
        elif checkpointer.last_error is not None:  # the exit checkpoint failed
            outcome.not_saved.append(
                f"memory state {args.state} learned {saved_frames} of {loop.frames} frames (the exit "
                "checkpoint failed)"
            )
    return outcome


def _summarise(outcome: RunOutcome, link, args: argparse.Namespace, elapsed: float, out=print) -> None:
    """The end-of-run summary, the flight review with ``--report``, and, when something was not
    saved, a last line that says what (and the exit status)."""
    loop = outcome.loop
    out(
        format_summary(
            loop.frames, elapsed, loop.latency, loop.dropped, loop.events, outcome.saved, outcome.failures
        )
    )
    if link:
        out("  " + link.summary())
    if args.report:
        from vismem.tools.report import write_report

        folder = args.log.parent if args.log else args.events.parent
        try:
            files = write_report(folder, frames_log=args.log, events_dir=args.events, out_dir=folder)
        except VismemError as error:
            outcome.not_saved.append(f"report not written ({error})")
        else:
            out(f"  report  {files['html']} (map, timeline, events.geojson, events.kml beside it)")
    if outcome.not_saved:
        verdict = "NOTHING SAVED" if not outcome.saved else "NOT EVERYTHING SAVED"
        out(f"vismem run: {verdict}, exit status {outcome.exit_status}: " + "; ".join(outcome.not_saved))


def mavlink_options(args: argparse.Namespace):
    """The MAVLink link's options if ``--mavlink`` was given (imports pymavlink only then), else None.

    With a key and ``--state STATE``, the signing timestamp persists in ``STATE.signing``."""
    url = getattr(args, "mavlink", None)
    if not url:
        if getattr(args, "mavlink_key", None) or getattr(args, "mavlink_sysid", None) is not None:
            raise VismemError("--mavlink-key and --mavlink-sysid need --mavlink URL")
        return None
    from vismem.runtime.mavlink import MavlinkOptions, load_key, signing_timestamp_path

    key = load_key(args.mavlink_key) if args.mavlink_key else None
    state = getattr(args, "state", None)
    stamp = signing_timestamp_path(state) if key is not None and state is not None else None
    return MavlinkOptions(url, sysid=args.mavlink_sysid, key=key, signing_timestamp_path=stamp)


def start_mavlink(loop: OnlineLoop, params: LiveParameters, options, out=print):
    """The MAVLink component beside the loop (None without ``--mavlink``)."""
    if options is None:
        return None
    from vismem.runtime.mavlink import MavlinkLink

    link = MavlinkLink(loop, params, options).start()
    who = f"system {options.sysid}" if options.sysid is not None else "the autopilot's system id"
    signed = ""
    if options.key is not None:
        where = options.signing_timestamp_path
        signed = (
            f", signed (signing timestamp {where})"
            if where
            else ", signed (signing timestamp not kept: no --state)"
        )
    out(f"mavlink: {options.url} as component 191 of {who}{signed}; parameters {', '.join(params.names())}")
    return link


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Parse the flags and run the online loop until the source ends or a signal stops it.

    Exit status 0: every output asked for was saved; 1: the run scored to its end, but something
    was not saved (the last line says what: a memory state never checkpointed, lost log lines or
    event images, an unreadable video); 2: bad input, nothing run."""
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    return run_session(args, args.source).exit_status
