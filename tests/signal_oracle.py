"""Float64 oracles of the per-cell event signals, written out cell by cell (the runtime vectorises)."""

from __future__ import annotations

import numpy as np


def local_rise_by_hand(previous: np.ndarray, current: np.ndarray, cells: int) -> float:
    """``local_rise`` of one frame: each cell less the highest of its 3x3 neighbourhood the frame
    before; on a map of at least 3x3, a side's cells less the positive part of the side's median
    rise (a corner the larger of its two); the mean of the ``cells`` largest."""
    rows, columns = current.shape
    rises = np.empty((rows, columns))
    for r in range(rows):
        for c in range(columns):
            around = [
                previous[i, j]
                for i in range(r - 1, r + 2)
                for j in range(c - 1, c + 2)
                if 0 <= i < rows and 0 <= j < columns
            ]
            rises[r, c] = current[r, c] - max(around)
    if rows >= 3 and columns >= 3:
        sides = (
            [(0, j) for j in range(columns)],
            [(rows - 1, j) for j in range(columns)],
            [(i, 0) for i in range(rows)],
            [(i, columns - 1) for i in range(rows)],
        )
        taken = np.zeros((rows, columns))
        for side in sides:
            median = float(np.median([rises[cell] for cell in side]))
            for cell in side:
                taken[cell] = max(taken[cell], median, 0.0)
        rises = rises - taken
    largest = sorted(rises.ravel())[-min(cells, rises.size) :]
    return float(np.mean(largest))


def local_rise_levels(maps: np.ndarray, cells: int) -> list[float]:
    """``local_rise`` of a sequence of maps of one shape: 0 for the first frame."""
    return [0.0] + [local_rise_by_hand(a, b, cells) for a, b in zip(maps[:-1], maps[1:])]


def cell_rise_levels(maps: np.ndarray, cells: int) -> list[float]:
    """``cell_rise``: the mean of the ``cells`` largest per-cell rises from the frame before, 0 first."""
    flat = np.asarray(maps, dtype=np.float64).reshape(len(maps), -1)
    top = min(cells, flat.shape[1])
    return [0.0] + [float(np.sort(b - a)[-top:].mean()) for a, b in zip(flat[:-1], flat[1:])]
