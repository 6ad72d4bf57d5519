"""Image sizes as people type them on a command line: ``256`` or ``320x256`` (width x height)."""

from __future__ import annotations

import re

from vismem.core.errors import VismemError


def parse_size(text: str) -> tuple[int, int]:
    """'256' -> (256, 256); '320x256' -> (320, 256) as width x height; VismemError for anything else."""
    match = re.fullmatch(r"\s*(\d+)\s*(?:[xX]\s*(\d+))?\s*", text)
    if not match:
        raise VismemError(f"input size must be PX or WIDTHxHEIGHT, got {text!r}")
    width = int(match.group(1))
    return width, int(match.group(2) or width)


def format_size(width: int, height: int) -> str:
    """The inverse of ``parse_size``: '256' for a square, else '320x256'."""
    return str(width) if width == height else f"{width}x{height}"
