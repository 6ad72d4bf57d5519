"""matplotlib, loaded only when a command draws (it is in the dev/train extras, not the drone's install)."""

from __future__ import annotations

from vismem.core.errors import VismemError


def pyplot(hint: str = ""):
    """matplotlib.pyplot on the non-interactive Agg backend, or one line saying how to get it."""
    try:
        import matplotlib
    except ImportError:
        raise VismemError(
            "drawing needs matplotlib: pip install matplotlib (or 'vismem[dev]' / 'vismem[train]')" + hint
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
