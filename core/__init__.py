"""The torch-free core every layer shares: errors, progress reporting, frame sources, atomic files.

It imports nothing else of vismem, so the runtime (the drone), the models (training) and the
tools can all build on it without depending on one another.
"""
