"""The memory's hyper-parameters and the table of score modes: one torch-free definition that
training, export, the runtime and the command line all use (docs/design.md section 2).

A bundle's manifest stores the same settings (``read``/``write`` as variant names); the writer
and the reader translate through :meth:`MemoryConfig.read_variant` and friends, so a setting has
one name and one default everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ScoreMode",
    "SCORE_MODES",
    "DEFAULT_SCORE",
    "DEFAULT_MEMORY",
    "max_score_border",
    "default_score_border",
    "PAPER_SCORE",
    "READ_VARIANTS",
    "WRITE_VARIANTS",
    "MemoryConfig",
    "RATE_RANGE",
    "score_mode",
]


@dataclass(frozen=True)
class ScoreMode:
    """How a frame's interest is scored from its read, and the level threshold it suggests."""

    name: str
    summary: str  # one clause for help texts
    # a level threshold for the mode, kept in the bundle's manifest as a suggestion; the runtime's
    # threshold is median + k MAD of the event signal (``vismem run --threshold`` fixes one)
    event_threshold: float
    local: bool  # averages the ``score_cells`` most novel cells of the density map

    def label(self, score_cells: int, cell_channels: int | None = None) -> str:
        """The variant's name in evaluation tables: "" for the paper's global score."""
        if self.name == "top_k_density":
            return f"top-{score_cells} density"
        if self.name == "nearest_cell":
            return f"nearest cell top-{score_cells}" + (f" ({cell_channels} ch)" if cell_channels else "")
        return ""


#: The score modes. ``global`` is the paper's; the local modes go beyond it (a small new object
#: covers one or two feature cells). The thresholds sit near the 95th percentile of the unlabelled
#: frames' level on the labelled clips and below the level at their cuts (docs/results.md section 2):
#: a mean of the two most novel cells runs about twice the global mean, nearest_cell 10-20 % below
#: top_k_density.
SCORE_MODES: dict[str, ScoreMode] = {
    mode.name: mode
    for mode in (
        ScoreMode("global", "the paper's 1 - mean channel cosine of x and its recall", 0.25, False),
        ScoreMode(
            "top_k_density",
            "mean of the k most novel cells of the density map 1 - cos(x, f) per cell",
            0.4,
            True,
        ),
        ScoreMode(
            "nearest_cell",
            "each cell of x against every memory cell wherever it sits, mean of the k most novel",
            0.35,
            True,
        ),
    )
}
#: What ``vismem export`` writes unless told otherwise: top-k density ties the paper's global score
#: on hard cuts and beats it where new things are small, at the same cost (docs/results.md).
DEFAULT_SCORE = "top_k_density"
#: The paper's score, the reference module's default.
PAPER_SCORE = "global"
#: gamma_r and gamma_w: what an export, a bundle and a ground station (INT_READ_RATE, INT_WRITE_RATE)
#: may set. Above 100 the tangent-sharpened softmax is a hard argmax in float32; below 0.1 it is flat.
RATE_RANGE = (0.1, 100.0)
#: Manifest names of the read and write variants -> whether it is the paper's.
READ_VARIANTS = {"translation_invariant": True, "cosine": False}
WRITE_VARIANTS = {"tangent": True, "softmax": False}


def max_score_border(height: int, width: int) -> int:
    """The widest border of an (h, w) map that leaves the local scores a cell."""
    return (min(height, width) - 1) // 2


def score_mode(name: str) -> ScoreMode:
    """The score mode called ``name``; ValueError naming the known ones otherwise."""
    try:
        return SCORE_MODES[name]
    except (KeyError, TypeError):
        raise ValueError(f"score mode must be one of {', '.join(SCORE_MODES)}, got {name!r}") from None


@dataclass(frozen=True)
class MemoryConfig:
    """Hyper-parameters and ablation switches of the visual memory.

    ``translation_invariant_read=False`` is the paper's WOTI ablation (plain cosine read),
    ``tangent_write=False`` the softmax(gamma * D) writing vector of section VII-A, and
    ``use_usage=False`` drops the usage correction of eq. (writing-update). ``score`` names a
    :data:`SCORE_MODES` entry (the paper's ``global`` here; ``vismem export`` defaults to
    :data:`DEFAULT_SCORE`); the local modes average the ``score_cells`` most novel cells, and
    ``nearest_cell`` compares cells after a fixed orthonormal projection to ``cell_channels``
    channels (all channels when that is >= C), which keeps its cost small. The local modes leave
    the ``score_border`` cells next to each edge of the map out of that average (the map itself
    keeps every cell).
    """

    size: int = 100
    reading_rate: float = 5.0
    writing_rate: float = 5.0
    translation_invariant_read: bool = True
    tangent_write: bool = True
    use_usage: bool = True
    score: str = PAPER_SCORE
    score_cells: int = 2
    cell_channels: int = 64
    #: 0 (every cell) in the paper's configuration; an export's default is ``default_score_border``.
    score_border: int = 0

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"memory size N must be >= 1, got {self.size}")
        score_mode(self.score)
        if self.score_cells < 1 or self.cell_channels < 1:
            raise ValueError(
                f"score cells and cell channels must be >= 1, got {self.score_cells} and {self.cell_channels}"
            )
        if self.score_border < 0:
            raise ValueError(f"score border must be >= 0 cells, got {self.score_border}")
        if self.score_border and not self.mode.local:
            raise ValueError(f"a score border is for the local score modes, not {self.score}")
        low, high = RATE_RANGE
        if not (low <= self.reading_rate <= high and low <= self.writing_rate <= high):
            raise ValueError(
                f"reading and writing rates must be in [{low:g}, {high:g}], got gamma_r={self.reading_rate}, "
                f"gamma_w={self.writing_rate}"
            )

    def scored_cells(self, height: int, width: int) -> tuple[slice, slice]:
        """The rows and columns of an (h, w) map the local scores average over: all but
        ``score_border`` cells at each edge; ValueError where that leaves none."""
        border, most = self.score_border, max_score_border(height, width)
        if border > most:
            raise ValueError(
                f"score border {border} leaves no cell of the {height}x{width} feature map (at most {most})"
            )
        return slice(border, height - border), slice(border, width - border)

    def cells_channels(self, feature_channels: int) -> int:
        """The nearest-cell cells' channel count c: ``cell_channels``, at most the feature's C.

        The one rule for it: the projection, the graphs, the bundle's manifest and the parity check
        all size the (N, h w, c) cells by it (c = C means no projection).
        """
        return min(self.cell_channels, int(feature_channels))

    def score_key(self, feature_channels: int) -> str:
        """What sets the interest score's scale: the mode and, for the local modes, the cells averaged,
        the border left out and the nearest-cell channels. A calibration or a tuned threshold records
        it: made under one key, it is on another scale under any other, so it is not carried over."""
        if not self.mode.local:
            return self.score
        key = f"{self.score} top-{self.score_cells}"
        if self.score == "nearest_cell":
            key += f" {self.cells_channels(feature_channels)} channels"
        return f"{key} border {self.score_border}"

    @property
    def read_variant(self) -> str:
        """The read's name in a manifest."""
        return "translation_invariant" if self.translation_invariant_read else "cosine"

    @property
    def write_variant(self) -> str:
        """The write's name in a manifest."""
        return "tangent" if self.tangent_write else "softmax"

    @property
    def mode(self) -> ScoreMode:
        return SCORE_MODES[self.score]

    def variant_name(self, feature_channels: int | None = None) -> str:
        """'ours' for the paper's configuration, else its score mode and ablations, as tables name them."""
        projected = feature_channels and self.cells_channels(feature_channels) < feature_channels
        channels = self.cell_channels if projected else None
        parts = [self.mode.label(self.score_cells, channels)] if self.mode.local else []
        if self.score_border:
            parts.append(f"border {self.score_border}")
        if not self.translation_invariant_read:
            parts.append("w/o invariance")
        if not self.tangent_write:
            parts.append("w/o tangent")
        if not self.use_usage:
            parts.append("w/o usage")
        return ", ".join(parts) or "ours"


#: The memory ``vismem export`` writes unless told otherwise: the paper's hyper-parameters with
#: ``DEFAULT_SCORE``, leaving out a border of one cell: on the constructed sequences the inner cells
#: found more things and fired fewer false events than every cell (docs/results.md section 4).
DEFAULT_MEMORY = MemoryConfig(score=DEFAULT_SCORE, score_border=1)


def default_score_border(score: str, height: int, width: int) -> int:
    """The border an export leaves out where none is given: 0 for the global score; for the local
    modes DEFAULT_MEMORY's, narrowed until at least half of an (h, w) map's cells stay scored (an
    8 x 8 map keeps its inner 6 x 6; a 4 x 4 map would keep 4 of 16 cells, and keeps them all)."""
    if not score_mode(score).local:
        return 0
    border = DEFAULT_MEMORY.score_border
    while border and 2 * max(0, height - 2 * border) * max(0, width - 2 * border) < height * width:
        border -= 1
    return border
