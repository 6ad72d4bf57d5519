"""``vismem report RUN_DIR``: the command line of the flight review."""

from __future__ import annotations

import argparse
from pathlib import Path

from vismem.runtime.records import RunLayout
from vismem.tools.cli import OneLineParser
from vismem.tools.report.page import bad_numbers_text
from vismem.tools.report.write import write_report_of

__all__ = ["build_parser", "main"]


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    files = ", ".join(RunLayout.REPORT[key] for key in ("map", "timeline", "geojson", "kml"))
    parser = OneLineParser(
        prog=prog,
        description=f"A run folder -> {files} and {RunLayout.REPORT['html']} "
        "(one self-contained page) for the flight review.",
    )
    parser.add_argument(
        "run_dir",
        type=Path,
        metavar="RUN_DIR",
        help=f"the run folder: {RunLayout.FRAMES_LOG} and {RunLayout.EVENTS_DIR}/ "
        "(as 'vismem demo' writes runs/demo/run)",
    )
    parser.add_argument(
        "--frames-log",
        type=Path,
        metavar="FILE",
        help=f"per-frame log (default RUN_DIR/{RunLayout.FRAMES_LOG})",
    )
    parser.add_argument(
        "--events",
        type=Path,
        metavar="DIR",
        help=f"events folder with {RunLayout.EVENTS_LOG} and the saved frames "
        f"(default RUN_DIR/{RunLayout.EVENTS_DIR})",
    )
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="write the report here instead of into RUN_DIR"
    )
    parser.add_argument(
        "--embed-frames",
        action="store_true",
        help="embed the full-size frames in report.html too (default: thumbnails embedded, "
        "full-size frames linked relative to the page)",
    )
    parser.add_argument("--title", help="the page's title (default: 'Flight review: RUN_DIR')")
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Write the report of one run folder and say where it is."""
    args = build_parser(prog).parse_args(argv)
    paths, run = write_report_of(
        args.run_dir, args.frames_log, args.events, args.out, args.embed_frames, args.title
    )
    if run.empty:
        print("the run is empty: no frames or events logged")
    elif not run.geotagged:
        print(
            f"{len(run.frames)} frames, {len(run.events)} events, nothing geotagged "
            "(map.png is a placeholder)"
        )
    else:
        print(f"{len(run.frames)} frames, {len(run.events)} events, {len(run.geotagged)} geotagged")
    if run.skipped_lines:
        print(f"unreadable lines: {run.skipped_lines} skipped")
    if run.bad_numbers:
        print(f"unusable numbers: {bad_numbers_text(run)}")
    for key in ("html", "map", "timeline", "geojson", "kml"):
        print(f"  {key:<8} {paths[key]}")
    return 0
