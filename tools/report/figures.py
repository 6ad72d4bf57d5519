"""The report's two PNGs: the level timeline with the events numbered, and the map of the track
and the geotagged events (north up, equal scale, metres and degrees on the axes, a scale bar).
Each is written with the one atomic-write helper, so a browser never opens half a PNG."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from vismem.core.files import write_atomic
from vismem.runtime.vehicle import Geotag
from vismem.tools.plotting import pyplot
from vismem.tools.report.run import RunData

__all__ = ["pyplot", "placeholder", "draw_timeline", "draw_map", "EARTH_RADIUS_M"]

EARTH_RADIUS_M = 6_371_008.8  # mean radius: plenty for a local map


def _save_figure(figure, path: Path) -> None:
    """The figure as a PNG at ``path`` (atomically), then closed."""
    import matplotlib.pyplot as plt

    def draw(temporary: Path) -> None:
        figure.savefig(
            temporary, format="png", metadata={"Software": None}, bbox_inches="tight", pad_inches=0.12
        )

    try:
        write_atomic(path, draw, what="report figure")
    finally:
        plt.close(figure)


def placeholder(plt, path: Path, text: str, size: tuple[float, float]) -> None:
    """A PNG that only says ``text`` (an empty run, a run without positions)."""
    figure = plt.figure(figsize=size, dpi=100)
    figure.text(0.5, 0.5, text, ha="center", va="center", fontsize=13, color="#555", wrap=True)
    _save_figure(figure, path)


def _time_axis(run: RunData) -> tuple[list[float] | None, str, float]:
    """x values of the frames for the timeline, the axis label, and the offset subtracted."""
    times = [frame.t_s for frame in run.frames]
    if run.frames and all(t is not None and math.isfinite(t) for t in times):
        offset = times[0] if times[0] > 1e6 else 0.0  # live sources: wall-clock t_s, shown from the start
        label = "seconds since the first frame" if offset else "t (s)"
        return [t - offset for t in times], label, offset
    if run.frames:
        return [float(frame.frame) for frame in run.frames], "frame", 0.0
    return None, "t (s)", 0.0


def _event_marks(axis, run: RunData, xs: list[float] | None, label: str, offset: float) -> list[float]:
    """Mark and number each event on the timeline; returns their y values."""
    from matplotlib import patheffects

    by_frame = {frame.frame: x for frame, x in zip(run.frames, xs)} if xs is not None else {}
    event_x, event_y, numbers, tagged = [], [], [], []
    for event in run.events:
        if label == "frame":
            x = float(event.frame)
        elif event.t_s is not None:
            x = event.t_s - offset
        else:
            x = by_frame.get(event.frame)
        if x is None:
            continue
        event_x.append(x)
        event_y.append(event.level if event.level is not None else (event.score or 0.0))
        numbers.append(event.number)
        tagged.append(event.geotagged)
    if not event_x:
        return event_y
    for x in event_x:
        axis.axvline(x, color="#d62728", linewidth=0.7, alpha=0.35, zorder=1)
    some = any(tagged)  # only a run with geotags tells geotagged and untagged events apart
    filled = [i for i, g in enumerate(tagged) if g or not some]
    hollow = [i for i, g in enumerate(tagged) if some and not g]
    if filled:
        axis.scatter(
            [event_x[i] for i in filled],
            [event_y[i] for i in filled],
            s=42,
            color="#d62728",
            edgecolor="black",
            linewidth=0.6,
            zorder=4,
            label="event (geotagged)" if some else "event",
        )
    if hollow:
        axis.scatter(
            [event_x[i] for i in hollow],
            [event_y[i] for i in hollow],
            s=42,
            facecolor="white",
            edgecolor="#d62728",
            linewidth=1.4,
            zorder=4,
            label="event (not geotagged)",
        )
    every = max(1, math.ceil(len(event_x) / 30))  # at most ~30 numbers: the thumbnails list them all
    for i, (x, y, number) in enumerate(zip(event_x, event_y, numbers)):
        if i % every == 0:
            axis.annotate(
                str(number),
                (x, y),
                xytext=(0, 7),
                textcoords="offset points",
                ha="center",
                fontsize=8,
                fontweight="bold",
                color="#8b0000",
                zorder=5,
                path_effects=[patheffects.withStroke(linewidth=2.5, foreground="white")],
            )
    return event_y


def draw_timeline(plt, run: RunData, path: Path) -> None:
    """The level over time with each event marked and numbered like the map."""
    xs, label, offset = _time_axis(run)
    figure, axis = plt.subplots(figsize=(11, 3.4), dpi=110, layout="constrained")
    scores = [math.nan if frame.score is None else frame.score for frame in run.frames]
    levels = [math.nan if frame.level is None else frame.level for frame in run.frames]
    if xs is not None:
        axis.plot(xs, scores, color="#9aa7b8", linewidth=0.8, alpha=0.8, label="score (raw)")
        axis.plot(xs, levels, color="#1f4e9c", linewidth=1.6, label="level (event signal)")
    event_y = _event_marks(axis, run, xs, label, offset)
    axis.set_xlabel(label)
    axis.set_ylabel("interest")
    tops = [v for v in levels + scores + event_y if math.isfinite(v)]
    axis.set_ylim(0.0, max(tops + [0.1]) * 1.15)
    axis.grid(True, alpha=0.3)
    frames = f"{len(run.frames)} frames" if run.frames else "no per-frame log"
    axis.set_title(f"Interest level over the run: {frames}, {len(run.events)} events")
    if xs is not None or event_y:
        figure.legend(loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    _save_figure(figure, path)


def _nice_length(span: float) -> float:
    """A 1-2-5 length near a fifth of ``span``."""
    target = max(span / 5.0, 1e-9)
    power = 10 ** math.floor(math.log10(target))
    for step in (5, 2, 1):
        if step * power <= target:
            return step * power
    return power


class _LocalFrame:
    """East/north of the points' centre, in metres or km (equirectangular: plenty for a flight)."""

    def __init__(self, points: Sequence[Geotag]) -> None:
        lats, lons = [p.lat_deg for p in points], [p.lon_deg for p in points]
        self.lat0, self.lon0 = (min(lats) + max(lats)) / 2.0, (min(lons) + max(lons)) / 2.0
        self.k_north = math.radians(1.0) * EARTH_RADIUS_M  # metres per degree of latitude
        self.k_east = self.k_north * math.cos(math.radians(self.lat0))
        spans = (max(lons) - min(lons)) * self.k_east, (max(lats) - min(lats)) * self.k_north
        self.unit, self.scale = ("km", 1e3) if max(spans) > 5e3 else ("m", 1.0)

    def east(self, lon: float) -> float:
        return (lon - self.lon0) * self.k_east / self.scale

    def north(self, lat: float) -> float:
        return (lat - self.lat0) * self.k_north / self.scale


def _draw_track(axis, run: RunData, local: _LocalFrame) -> None:
    track = run.track
    joined = " (joining the event positions)" if run.track_source == "event positions" else ""
    axis.plot(
        [local.east(p.lon_deg) for p in track],
        [local.north(p.lat_deg) for p in track],
        color="#4c72b0",
        linewidth=1.8,
        alpha=0.85,
        zorder=2,
        label="track" + joined,
    )
    first, last = track[0], track[-1]
    axis.scatter(
        [local.east(first.lon_deg)],
        [local.north(first.lat_deg)],
        marker="^",
        s=70,
        color="#2ca02c",
        edgecolor="black",
        zorder=3,
        label="start",
    )
    axis.scatter(
        [local.east(last.lon_deg)],
        [local.north(last.lat_deg)],
        marker="s",
        s=55,
        color="#555555",
        edgecolor="black",
        zorder=3,
        label="end",
    )


def _draw_events(figure, axis, run: RunData, local: _LocalFrame) -> tuple[list[float], list[float], list]:
    """The geotagged events, sized and coloured by level; their x, y and the legend's handle."""
    from matplotlib.lines import Line2D

    events = run.geotagged
    if not events:
        return [], [], []
    levels = [e.level if e.level is not None else (e.score or 0.0) for e in events]
    low, high = min(levels), max(levels)
    biggest = 600.0 if len(events) <= 12 else max(160.0, 600.0 * math.sqrt(12 / len(events)))
    smallest = biggest / 6.0
    xs = [local.east(e.geotag.lon_deg) for e in events]  # type: ignore[union-attr]
    ys = [local.north(e.geotag.lat_deg) for e in events]  # type: ignore[union-attr]
    if high - low > 1e-9:
        sizes = [smallest + (biggest - smallest) * (v - low) / (high - low) for v in levels]
        cloud = axis.scatter(
            xs,
            ys,
            s=sizes,
            c=levels,
            cmap="plasma",
            vmin=low,
            vmax=high,
            edgecolor="black",
            linewidth=0.8,
            alpha=0.85,
            zorder=4,
        )
        bar = figure.colorbar(cloud, ax=axis, shrink=0.7, pad=0.01)
        bar.set_label("level at the event")
        what = "event, numbered (size, colour: level)"
    else:  # one level for all: nothing to scale by
        axis.scatter(
            xs,
            ys,
            s=(smallest + biggest) / 2.0,
            color="#cc4778",
            edgecolor="black",
            linewidth=0.8,
            alpha=0.85,
            zorder=4,
        )
        what = f"event, numbered (level {low:.3f})"
    handle = Line2D(
        [],
        [],
        linestyle="",
        marker="o",
        markersize=10,
        markerfacecolor="#cc4778",
        markeredgecolor="black",
        label=what,
    )
    return xs, ys, [handle]


def _degree_axes(axis, local: _LocalFrame, half: float) -> None:
    """Longitude on top and latitude on the right, in degrees with as many digits as the map needs."""
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    scale, k_east, k_north, lat0, lon0 = local.scale, local.k_east, local.k_north, local.lat0, local.lon0
    digits = max(4, min(7, 2 - int(math.floor(math.log10(max(2 * half * scale / k_north, 1e-7))))))
    degrees = FuncFormatter(lambda value, _pos: f"{value:.{digits}f}°")
    top = axis.secondary_xaxis(
        "top", functions=(lambda x: lon0 + x * scale / k_east, lambda lon: (lon - lon0) * k_east / scale)
    )
    top.set_xlabel("longitude (°, east +)")
    top.xaxis.set_major_locator(MaxNLocator(4))
    top.xaxis.set_major_formatter(degrees)
    right = axis.secondary_yaxis(
        "right", functions=(lambda y: lat0 + y * scale / k_north, lambda lat: (lat - lat0) * k_north / scale)
    )
    right.set_ylabel("latitude (°, north +)")
    right.yaxis.set_major_locator(MaxNLocator(5))
    right.yaxis.set_major_formatter(degrees)


def _scale_bar(
    axis,
    local: _LocalFrame,
    xs: list[float],
    ys: list[float],
    centre: tuple[float, float],
    half: tuple[float, float],
) -> None:
    """A scale bar in the bottom corner with fewer points under it."""
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    (cx, cy), (half_x, half_y) = centre, half
    length = _nice_length(2 * half_x)
    label = f"{length:g} {local.unit}" if length >= 1 or local.unit == "m" else f"{length * 1e3:g} m"

    def crowd(left: bool) -> int:  # points in that bottom corner, where the scale bar would cover them
        x_edge = cx - half_x * 0.45 if left else cx + half_x * 0.45
        return sum(
            1 for x, y in zip(xs, ys) if (x < x_edge if left else x > x_edge) and y < cy - half_y * 0.3
        )

    corner = "lower left" if crowd(True) <= crowd(False) else "lower right"
    axis.add_artist(
        AnchoredSizeBar(
            axis.transData,
            length,
            label,
            loc=corner,
            pad=0.6,
            borderpad=0.8,
            sep=4,
            frameon=True,
            size_vertical=half_y / 100.0,
            color="black",
        )
    )


def draw_map(plt, run: RunData, path: Path) -> None:
    """Track and geotagged events in a local east/north frame (metres or km), north up, equal scale."""
    from matplotlib import patheffects
    from matplotlib.ticker import MaxNLocator

    events = run.geotagged
    points = run.track + [e.geotag for e in events if e.geotag is not None]
    local = _LocalFrame(points)
    xs_all = [local.east(p.lon_deg) for p in points]
    ys_all = [local.north(p.lat_deg) for p in points]
    minimum = 10.0 / local.scale  # show at least 10 m around a hover
    half_x = max(max(xs_all) - min(xs_all), minimum) / 2.0 * 1.15
    half_y = max(max(ys_all) - min(ys_all), minimum) / 2.0 * 1.15
    half_y, half_x = max(half_y, 0.4 * half_x), max(half_x, 0.4 * half_y)  # between 2:5 and 5:2
    cx, cy = (max(xs_all) + min(xs_all)) / 2.0, (max(ys_all) + min(ys_all)) / 2.0
    height = min(11.0, max(4.0, 5.8 * half_y / half_x + 1.9))
    figure, axis = plt.subplots(figsize=(9.0, height), dpi=110, layout="constrained")
    if run.track:
        _draw_track(axis, run, local)
    xs, ys, handles = _draw_events(figure, axis, run, local)
    axis.set_xlim(cx - half_x, cx + half_x)
    axis.set_ylim(cy - half_y, cy + half_y)
    axis.set_aspect("equal", adjustable="box")  # equal metres both ways, north up
    axis.set_xlabel(f"east of the centre ({local.unit})")
    axis.set_ylabel(f"north of the centre ({local.unit})")
    axis.grid(True, alpha=0.3)
    axis.xaxis.set_major_locator(MaxNLocator(6))
    axis.yaxis.set_major_locator(MaxNLocator(6))
    _degree_axes(axis, local, min(half_x, half_y))
    _scale_bar(axis, local, xs_all, ys_all, (cx, cy), (half_x, half_y))
    axis.annotate(
        "N",
        xy=(0.95, 0.96),
        xytext=(0.95, 0.85),
        xycoords="axes fraction",
        textcoords="axes fraction",
        ha="center",
        va="center",
        fontsize=12,
        fontweight="bold",
        arrowprops={"arrowstyle": "-|>", "color": "black", "linewidth": 1.5},
    )
    tagged = f"{len(events)} of {len(run.events)} events geotagged"
    axis.set_title(
        f"Track and interesting events ({tagged})\ncentre {local.lat0:.6f}°, {local.lon0:.6f}°", fontsize=11
    )
    figure.legend(
        handles=axis.get_legend_handles_labels()[0] + handles,
        loc="outside lower center",
        ncol=4,
        fontsize=8,
        frameon=False,
    )
    if events:
        _number_markers(axis, xs, ys, [e.number for e in events], patheffects)
    _save_figure(figure, path)


def _number_markers(
    axis, xs: Sequence[float], ys: Sequence[float], numbers: Sequence[int], patheffects
) -> None:
    """Number the event markers; a label that would sit on an earlier one moves round its marker."""
    figure = axis.figure
    figure.canvas.draw()  # final limits and layout, so data -> pixels is what gets saved
    offsets = [(8, 8), (-8, 8), (8, -12), (-8, -12), (14, -2), (-14, -2), (0, 14), (0, -16)]
    placed: list[tuple[float, float]] = []
    points_per_pixel = 72.0 / figure.dpi
    for x, y, number in zip(xs, ys, numbers):
        px, py = axis.transData.transform((x, y))
        choice = offsets[0]
        for dx, dy in offsets:
            lx, ly = px + dx / points_per_pixel, py + dy / points_per_pixel
            if all(abs(lx - qx) > 16 or abs(ly - qy) > 14 for qx, qy in placed):
                choice = (dx, dy)
                break
        placed.append((px + choice[0] / points_per_pixel, py + choice[1] / points_per_pixel))
        axis.annotate(
            str(number),
            (x, y),
            xytext=choice,
            textcoords="offset points",
            ha="center",
            va="center",
            fontsize=9,
            fontweight="bold",
            zorder=5,
            path_effects=[patheffects.withStroke(linewidth=3, foreground="white")],
        )
