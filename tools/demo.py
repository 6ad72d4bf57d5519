"""``vismem demo``: the main job on the bundled defaults, from a fresh clone, in one command.

1. build the default bundle (packaged EfficientNet-Lite0, 256 px, N = 100) unless it exists;
2. short-term learning: the clip's first scene (``bikes.mp4`` frames 0-29, its first 1.2 s)
   is written into the memory as uninteresting;
3. the online loop over the whole clip, from the learned memory: per-frame log, events with
   their JPEGs and density maps, an annotated video, the memory state, and MAVLink to the local
   ground-station port (udpout:127.0.0.1:14550: open QGroundControl or MAVProxy to see the tags);
4. where everything is.

``vismem demo --flight`` shows the mission end to end, with a map: it writes a short constructed
aerial survey (``tools/sequences/``), learns its preflight footage as uninteresting, and flies it
with an autopilot stand-in (``tools/autopilot_standin.py``: a loopback ArduPilot quadcopter over
a field near Zurich that reports the survey's track, ``tools/flight.py``, and routes the
component's MAVLink to the ground-station port as a vehicle's autopilot does), so every event
is geotagged as on a real vehicle; then the report: ``map.png`` (track and events),
``events.kml``, ``report.html``.
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
from dataclasses import dataclass
from pathlib import Path

from vismem.core.errors import BundleError, VismemError
from vismem.runtime.bundle import MANIFEST, load_bundle
from vismem.runtime.records import EventRecord, RunLayout, read_records
from vismem.tools import learn, run, sequences
from vismem.tools.autopilot_standin import GCS_PORT, AutopilotStandIn, SurveyCamera
from vismem.tools.cli import NumberRange, OneLineParser, thread_count
from vismem.tools.flight import FlightTrack, flight_track
from vismem.tools.samples import sample_video

LEARN_FRAMES = ":30"  # bikes.mp4 cuts to a new scene at frame 30
#: Where the demo sends its MAVLink: the port a ground station (QGroundControl, MAVProxy) listens on
#: by default. Nobody listening costs the loop nothing (UDP, sent from the link's own thread).
DEMO_MAVLINK = "udpout:127.0.0.1:14550"

#: The demo flight: the first FLIGHT_FRAMES frames of the aerial survey sequence (10 fps: the
#: hover, the pan over new ground with three objects appearing, and the start of the pan back),
#: flown at the frame rate, so the flight lasts FLIGHT_FRAMES / 10 s. Scikit-image's textures
#: are its ground, so that the demo is the same on every machine.
FLIGHT_SEQUENCE = "aerial_survey"
FLIGHT_FRAMES = 260
ALTITUDE_M = 50.0  # above home: the sequences' 0.2 m per pixel make a 64 m wide view, a 65-degree lens


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("runs/demo"),
        help="folder for everything the demo writes (default runs/demo)",
    )
    parser.add_argument("--bundle", type=Path, help="use this bundle instead of building runs/demo/bundle")
    parser.add_argument("--source", help="video to run on (default: the bundled sample bikes.mp4)")
    parser.add_argument(
        "--learn-frames",
        metavar="START:STOP",
        help=f"frames of the source learnt as uninteresting first (default {LEARN_FRAMES}; "
        "--flight learns the survey's own preflight footage)",
    )
    parser.add_argument(
        "--threads", type=thread_count, default=None, help="onnxruntime threads (default: all cores)"
    )
    parser.add_argument(
        "--flight",
        action="store_true",
        help="the mission end to end with a map: fly a constructed aerial survey with an autopilot "
        "stand-in, geotag the events, write map.png and events.kml (under OUT/flight/)",
    )
    parser.add_argument(
        "--gcs-port",
        type=NumberRange(int, 1, 65535),
        default=None,
        metavar="PORT",
        help=f"--flight: the UDP port on 127.0.0.1 the stand-in relays the vehicle's MAVLink to "
        f"(QGroundControl's, default {GCS_PORT})",
    )
    return parser


def ensure_bundle(path: Path, out=print, step: str = "[1/3]") -> Path:
    """The default bundle at ``path``: reused if it loads, (re)built otherwise (needs the train extra)."""
    if (path / MANIFEST).exists():
        try:
            load_bundle(path)
            out(f"{step} bundle: reusing {path}")
            return path
        except BundleError as error:
            out(f"{step} bundle at {path} is unusable ({error}); rebuilding it")
    if importlib.util.find_spec("torch") is None:
        raise VismemError(
            "the demo builds its bundle with PyTorch: pip install 'vismem[train]', or pass --bundle DIR"
        )
    from vismem.tools import export as export_cli

    out(f"{step} bundle: exporting the default bundle to {path}")
    export_cli.main(["--out", str(path), "--force"] if path.exists() else ["--out", str(path)])
    return path


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Build, learn, run; print where the results are."""
    args = build_parser(prog).parse_args(argv)
    out_dir: Path = args.out
    if args.flight:
        return flight_demo(args)
    if args.gcs_port is not None:
        raise VismemError(
            "--gcs-port is the --flight stand-in's relay port; without --flight the demo sends to "
            + DEMO_MAVLINK
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    bundle = args.bundle or ensure_bundle(out_dir / "bundle")
    source = args.source or str(sample_video("bikes.mp4"))
    learn_frames = args.learn_frames or LEARN_FRAMES
    state = out_dir / "state.npz"  # beside the run folder: it outlives the run folder's clean start
    layout = RunLayout(out_dir / "run")
    if layout.root.exists():
        shutil.rmtree(layout.root)  # each demo run starts clean
    threads = ["--threads", str(args.threads)] if args.threads else []
    print(f"[2/3] short-term learning: frames {learn_frames} of {source} as uninteresting")
    learn.main(
        [
            "--bundle",
            str(bundle),
            "--source",
            source,
            "--frames",
            learn_frames,
            "--state",
            str(state),
            "--fresh",
            *threads,
        ]
    )
    print(f"[3/3] online: {source}")
    run_args = run.build_parser().parse_args(
        [
            "--bundle",
            str(bundle),
            "--source",
            source,
            "--state",
            str(state),
            "--log",
            str(layout.frames_log),
            "--events",
            str(layout.events_dir),
            "--video",
            str(layout.video),
            *threads,
            "--mavlink",
            DEMO_MAVLINK,
            "--report",
        ]
    )
    outcome = run.run_session(run_args, source)
    frames = event_frames(layout)
    print(f"\ninteresting frames ({len(frames)}): {', '.join(str(frame) for frame in frames)}")
    print(
        f"results in {layout.root}/: {layout.FRAMES_LOG} (every frame), {layout.EVENTS_DIR}/ "
        f"({layout.EVENTS_LOG} + JPEGs with density maps), {layout.VIDEO}, {layout.REPORT['html']} "
        f"(flight review); memory state {state}"
    )
    return outcome.exit_status if outcome.loop.frames else 1


def event_frames(layout: RunLayout) -> list[int]:
    """The frames the run's events log records as interesting, in order (none without a log)."""
    if not layout.events_log.is_file():
        return []
    return [event.frame for event in read_records(layout.events_log).events]


# ------------------------------------------------------------------------------ the demo flight


@dataclass
class Flight:
    """What the demo flight left: the run folder, the track flown, the run and its events."""

    layout: RunLayout
    track: FlightTrack
    outcome: run.RunOutcome
    events: list[EventRecord]
    autopilot: str  # the stand-in's summary line

    def geotag_errors_m(self) -> list[float | None]:
        """Per event: metres between its geotag and the track at its frame (None: not geotagged)."""
        return [
            None
            if event.geotag is None
            else self.track.metres_from(event.frame, event.geotag.lat_deg, event.geotag.lon_deg)
            for event in self.events
        ]


def survey_track(sequence: sequences.Sequence) -> FlightTrack:
    """The flight track of a constructed sequence: its camera centres, heading and map scale."""
    return flight_track(
        sequence.camera_centres_px,
        sequence.metres_per_pixel,
        sequence.fps,
        ALTITUDE_M,
        heading_deg=sequence.heading_deg,
    )


def fly(
    bundle: Path,
    folder: Path,
    frames: int = FLIGHT_FRAMES,
    gcs_port: int = GCS_PORT,
    paced: bool = True,
    threads: int | None = None,
    threshold: float | None = None,
    out=print,
) -> Flight:
    """Write the survey into ``folder/sequence``, learn its preflight footage, fly it with the
    autopilot stand-in (relaying to udpout:127.0.0.1:``gcs_port``) and report: the run is
    ``folder/run``. ``paced=False`` flies as fast as the run scores (tests); ``threshold`` is a
    fixed event threshold (default: the run's, derived from the preflight calibration)."""
    folder.mkdir(parents=True, exist_ok=True)
    out(f"[2/4] sequence: the aerial survey's first {frames} frames into {folder / 'sequence'}")
    written = sequences.write_sequence(folder / "sequence", FLIGHT_SEQUENCE, frames, ground="textures")
    video, preflight = written.files.video, written.files.preflight
    track = survey_track(written.sequence)
    state, layout = folder / "state.npz", RunLayout(folder / "run")
    if layout.root.exists():
        shutil.rmtree(layout.root)  # each flight starts clean
    threads_flag = ["--threads", str(threads)] if threads else []
    threshold_flag = ["--threshold", str(threshold)] if threshold is not None else []
    out(f"[3/4] short-term learning: the preflight footage {preflight.name}, the same kind of ground")
    learn.main(
        ["--bundle", str(bundle), "--source", str(preflight)]
        + ["--state", str(state), "--fresh", *threads_flag]
    )
    with AutopilotStandIn(track, f"udpout:127.0.0.1:{gcs_port}") as autopilot:
        out(
            f"[4/4] flight: {len(track) / track.fps:.0f} s survey from {track.home.lat_deg:.6f}, "
            f"{track.home.lon_deg:.6f}; autopilot stand-in on {autopilot.companion_url}, relaying to "
            f"udpout:127.0.0.1:{gcs_port}"
        )
        outputs = {"--log": layout.frames_log, "--events": layout.events_dir, "--video": layout.video}
        run_args = run.build_parser().parse_args(
            ["--bundle", str(bundle), "--source", str(video), "--state", str(state)]
            + [text for flag, path in outputs.items() for text in (flag, str(path))]
            + [*threads_flag, *threshold_flag, "--mavlink", autopilot.companion_url, "--report"]
        )
        with SurveyCamera(video, autopilot, paced=paced) as camera:
            outcome = run.run_session(run_args, camera, out=out)
        summary = autopilot.summary()
    out("  " + summary)
    events = read_records(layout.events_log).events if layout.events_log.is_file() else []
    return Flight(layout, track, outcome, events, summary)


def flight_demo(args: argparse.Namespace) -> int:
    """``vismem demo --flight``: bundle, survey, learning, flight, report; where the map is."""
    if args.source or args.learn_frames:
        raise VismemError("--flight flies its own constructed survey: leave out --source and --learn-frames")
    out_dir: Path = args.out
    out_dir.mkdir(parents=True, exist_ok=True)
    bundle = args.bundle or ensure_bundle(out_dir / "bundle", step="[1/4]")
    gcs_port = GCS_PORT if args.gcs_port is None else args.gcs_port
    flight = fly(bundle, out_dir / "flight", gcs_port=gcs_port, threads=args.threads)
    print_flight(flight, gcs_port)
    return flight.outcome.exit_status if flight.outcome.loop.frames else 1


def print_flight(flight: Flight, gcs_port: int, out=print) -> None:
    """The events with their positions, how far each is from the track, and where the map is."""
    layout = flight.layout
    out(f"\ninteresting frames ({len(flight.events)}), where the vehicle was:")
    for number, (event, error) in enumerate(zip(flight.events, flight.geotag_errors_m()), start=1):
        if event.geotag is None:
            out(f"  #{number} frame {event.frame:4d}  t {event.t_s:5.1f} s  not geotagged")
            continue
        out(
            f"  #{number} frame {event.frame:4d}  t {event.t_s:5.1f} s  level {event.level:.2f}  "
            f"lat {event.geotag.lat_deg:.7f}  lon {event.geotag.lon_deg:.7f}  "
            f"alt {event.geotag.alt_m:.1f} m  ({error:.2f} m from the track)"
        )
    out(
        f"map      {layout.report_file('map')} (the track and the numbered events)\n"
        f"kml      {layout.report_file('kml')} (Google Earth, QGIS; also {layout.REPORT['geojson']})\n"
        f"review   {layout.report_file('html')}\n"
        f"run      {layout.root}/ ({layout.FRAMES_LOG}, {layout.EVENTS_DIR}/ with the event JPEGs)\n"
        f"QGroundControl: start it before the demo (it listens on UDP {gcs_port}); the stand-in relays the "
        f"vehicle and the component's\n  CAMERA_IMAGE_CAPTURED markers there (mavproxy.py "
        f"--master=udpin:127.0.0.1:{gcs_port} shows them too)"
    )
