"""``vismem demo``: the main job on the bundled defaults, from a fresh clone, in one command.

1. build the default bundle (packaged EfficientNet-Lite0, 256 px, N = 100) unless it exists;
2. short-term learning: the clip's first scene (``bikes.mp4`` frames 0-29, its first 1.2 s)
   is written into the memory as uninteresting;
3. the online loop over the whole clip, from the learned memory: per-frame log, events with
   their JPEGs and density maps, an annotated video, the memory state, and MAVLink to the local
   ground-station port (udpout:127.0.0.1:14550: open QGroundControl or MAVProxy to see the tags);
4. where everything is.
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
from pathlib import Path

from vismem.core.errors import BundleError, VismemError
from vismem.runtime.bundle import MANIFEST, load_bundle
from vismem.runtime.records import RunLayout, read_records
from vismem.tools import learn, run
from vismem.tools.cli import OneLineParser, thread_count
from vismem.tools.samples import sample_video

LEARN_FRAMES = ":30"  # bikes.mp4 cuts to a new scene at frame 30
#: Where the demo sends its MAVLink: the port a ground station (QGroundControl, MAVProxy) listens on
#: by default. Nobody listening costs the loop nothing (UDP, sent from the link's own thread).
DEMO_MAVLINK = "udpout:127.0.0.1:14550"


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
        default=LEARN_FRAMES,
        metavar="START:STOP",
        help=f"frames of the source learnt as uninteresting first (default {LEARN_FRAMES})",
    )
    parser.add_argument(
        "--threads", type=thread_count, default=None, help="onnxruntime threads (default: all cores)"
    )
    return parser


def ensure_bundle(path: Path, out=print) -> Path:
    """The default bundle at ``path``: reused if it loads, (re)built otherwise (needs the train extra)."""
    if (path / MANIFEST).exists():
        try:
            load_bundle(path)
            out(f"[1/3] bundle: reusing {path}")
            return path
        except BundleError as error:
            out(f"[1/3] bundle at {path} is unusable ({error}); rebuilding it")
    if importlib.util.find_spec("torch") is None:
        raise VismemError(
            "the demo builds its bundle with PyTorch: pip install 'vismem[train]', or pass --bundle DIR"
        )
    from vismem.tools import export as export_cli

    out(f"[1/3] bundle: exporting the default bundle to {path}")
    export_cli.main(["--out", str(path), "--force"] if path.exists() else ["--out", str(path)])
    return path


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Build, learn, run; print where the results are."""
    args = build_parser(prog).parse_args(argv)
    out_dir: Path = args.out
    out_dir.mkdir(parents=True, exist_ok=True)
    bundle = args.bundle or ensure_bundle(out_dir / "bundle")
    source = args.source or str(sample_video("bikes.mp4"))
    state = out_dir / "state.npz"  # beside the run folder: it outlives the run folder's clean start
    layout = RunLayout(out_dir / "run")
    if layout.root.exists():
        shutil.rmtree(layout.root)  # each demo run starts clean
    threads = ["--threads", str(args.threads)] if args.threads else []
    print(f"[2/3] short-term learning: frames {args.learn_frames} of {source} as uninteresting")
    learn.main(
        [
            "--bundle",
            str(bundle),
            "--source",
            source,
            "--frames",
            args.learn_frames,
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
