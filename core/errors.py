"""Errors the user can act on: each prints as one line naming the file or value at fault."""

from __future__ import annotations


class VismemError(Exception):
    """Bad input or a broken file; the command line prints it as one line and exits non-zero."""


class BundleError(VismemError):
    """A bundle that is missing, incomplete, tampered with or of another format version."""


class StateError(VismemError):
    """A memory state file that cannot be trusted (truncated, corrupted, wrong shape)."""


class SourceError(VismemError):
    """A frame source that cannot be opened or decoded (file, folder, camera index or URL)."""
