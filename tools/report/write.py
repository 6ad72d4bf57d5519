"""Writing the whole report of a run folder: the two PNGs, GeoJSON, KML and the page, each file
atomically (a ground station or browser polling the folder never reads half of one)."""

from __future__ import annotations

import json
from pathlib import Path

from vismem.core.errors import VismemError
from vismem.core.files import write_atomic
from vismem.runtime.records import RunLayout
from vismem.tools.report.figures import draw_map, draw_timeline, placeholder, pyplot
from vismem.tools.report.geo import events_geojson, events_kml
from vismem.tools.report.page import folder_name, render_html
from vismem.tools.report.run import RunData, load_run

__all__ = ["write_report", "write_report_of"]

MAP_SIZE = (8.6, 7.6)  # inches: the placeholder map


def write_report(
    run_dir: Path,
    frames_log: Path | None = None,
    events_dir: Path | None = None,
    out_dir: Path | None = None,
    embed_frames: bool = False,
    title: str | None = None,
) -> dict[str, Path]:
    """Read the run folder and write map.png, timeline.png, events.geojson, events.kml and report.html.

    ``frames_log`` / ``events_dir`` override the layout's ``RUN_DIR/frames.jsonl`` and
    ``RUN_DIR/events``; ``out_dir`` (default ``run_dir``) is where the files go; ``embed_frames``
    puts the full-size frames into the page too (a page that survives being mailed alone).
    Returns the files by ``RunLayout.REPORT`` key (``map``, ``timeline``, ``geojson``, ``kml``,
    ``html``). A run without positions gets a placeholder map.png and empty GeoJSON/KML; an
    empty run a page that says so.
    """
    return write_report_of(run_dir, frames_log, events_dir, out_dir, embed_frames, title)[0]


def write_report_of(
    run_dir: Path,
    frames_log: Path | None,
    events_dir: Path | None,
    out_dir: Path | None,
    embed_frames: bool,
    title: str | None,
) -> tuple[dict[str, Path], RunData]:
    """:func:`write_report`, also returning the run it read (for the command line's summary)."""
    plt = pyplot()  # fail before anything is written
    run = load_run(Path(run_dir), frames_log, events_dir)
    out = Path(out_dir) if out_dir is not None else run.run_dir
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise VismemError(f"cannot create {out}: {error.strerror or error}") from None
    layout = RunLayout(out)
    paths = {key: layout.report_file(key) for key in RunLayout.REPORT}
    positions = bool(run.geotagged or run.track)
    if run.empty:
        placeholder(plt, paths["timeline"], "This run is empty: no frames were logged.", (11, 3.4))
        placeholder(plt, paths["map"], "This run is empty: no frames, no positions.", MAP_SIZE)
    else:
        draw_timeline(plt, run, paths["timeline"])
        if positions:
            draw_map(plt, run, paths["map"])
        else:
            placeholder(
                plt,
                paths["map"],
                "Nothing was geotagged in this run:\nno event and no frame carries a position.",
                MAP_SIZE,
            )
    geojson = json.dumps(events_geojson(run.events, out), indent=1, allow_nan=False) + "\n"
    write_atomic(paths["geojson"], geojson.encode(), what="report GeoJSON")
    kml_name = title or f"vismem events: {folder_name(run.run_dir)}"
    write_atomic(paths["kml"], events_kml(run.events, out, name=kml_name), what="report KML")
    page = render_html(
        run,
        out,
        None if run.empty else paths["timeline"].read_bytes(),
        paths["map"].read_bytes() if positions else None,
        embed_frames=embed_frames,
        title=title,
    )
    write_atomic(paths["html"], page.encode("utf-8"), what="report page")
    return paths, run
