"""``vismem eval --sequences DIR [DIR ...]``: every labelled sequence of one or more folders, with and
without preflight learning, in one table.

DIR holds the ``NAME.json`` files ``python -m vismem.tools.sequences --out DIR`` writes; each
names its ``video``, ``labels``, ``fps``, ``frames``, and, where it has them, its ``role``
(``tune`` or ``held-out``), ``difficulty`` and ``preflight`` footage (a video, or
``FILE:START:STOP``). A json without ``role`` counts as ``tune``; one without ``preflight`` gets
no ``+ preflight`` row (each said in a note). Relative paths are taken as written, else beside
the json.

Each sequence is one ``vismem eval`` of the bundles (``--preflight`` set to its footage), with
every other flag as given (``--learn-frames``, ``--threshold``, ``--smooth``, ``--min-gap``
...), written to ``OUT/NAME/``. The suite writes ``OUT/suite.md`` - one row per sequence and
method (``ours``, ``ours + preflight``, ``frame difference``: AUC-OP at delta 1, 2, 3, labelled
things found within ``--within`` frames, false events per minute, the median delay; frame
difference's event columns at the first run's event rate) with held-out sequences marked, and
per method the mean over the tune rows (what settings are chosen on) and over the held-out rows
(what they are reported on) - and ``OUT/suite.json`` with the same numbers.

Several folders are several draws of the same kind of sequences (``python -m vismem.tools.sequences
--seed S`` for each): one draw has 17 tune and 10 held-out things, so one missed thing moves a
found share by 6-10 %. Each sequence is then named ``FOLDER/NAME`` (the folder's own name) and
written to ``OUT/FOLDER/NAME/``, and the means are over every folder's sequences of a role.
"""

from __future__ import annotations

import argparse
import copy
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from vismem.core.errors import VismemError
from vismem.core.files import write_atomic
from vismem.tools.evaluate import (
    FRAME_DIFFERENCE,
    VideoEvaluation,
    evaluate_video,
    matched_baseline_name,
    split_footage,
)
from vismem.tools.sequences.registry import ROLES

SUITE_DELTAS = (1.0, 2.0, 3.0)


@dataclass(frozen=True)
class SuiteSequence:
    """One sequence of the suite, as its json names it (the registry's roles; any json of that form)."""

    name: str
    role: str
    difficulty: str | None
    video: Path
    labels: Path
    preflight: Path | None
    preflight_frames: tuple[int, int | None] | None
    frames: int | None
    fps: float | None
    notes: tuple[str, ...] = ()

    @property
    def held_out(self) -> bool:
        return self.role == "held-out"


def _located(value: object, key: str, json_path: Path) -> Path:
    """A path of the json: as written if it exists, else beside the json."""
    if not isinstance(value, str) or not value:
        raise VismemError(f"{json_path}: '{key}' must be a path, got {value!r}")
    path = Path(value)
    if path.exists():
        return path
    beside = json_path.parent / path.name
    if beside.exists():
        return beside
    raise VismemError(f"{json_path}: {key} {value} not found (nor beside the json)")


def read_sequence(json_path: Path) -> SuiteSequence:
    """A sequence json (module docstring); missing role -> tune, missing preflight -> none, with notes."""
    try:
        meta = json.loads(Path(json_path).read_text())
    except (OSError, ValueError) as error:
        raise VismemError(f"cannot read the sequence {json_path}: {error}") from None
    if not isinstance(meta, dict):
        raise VismemError(f"{json_path}: expected a JSON object (a sequence of vismem.tools.sequences)")
    name = str(meta.get("name") or json_path.stem)
    notes = []
    role = meta.get("role")
    if role is None:
        role = "tune"
        notes.append(f"{name}: no role in {json_path.name}, counted as tune")
    if role not in ROLES:
        raise VismemError(f"{json_path}: role must be one of {', '.join(ROLES)}, got {role!r}")
    preflight, preflight_frames = meta.get("preflight"), None
    if preflight is None:
        notes.append(f"{name}: no preflight footage in {json_path.name}, so no '+ preflight' row")
    else:
        path, preflight_frames = split_footage(str(preflight))
        preflight = _located(path, "preflight", json_path)
    return SuiteSequence(
        name,
        role,
        meta.get("difficulty"),
        _located(meta.get("video"), "video", json_path),
        _located(meta.get("labels"), "labels", json_path),
        preflight,
        preflight_frames,
        meta.get("frames"),
        meta.get("fps"),
        tuple(notes),
    )


def read_sequences(folder: Path) -> list[SuiteSequence]:
    """Every DIR/*.json, by name."""
    if not Path(folder).is_dir():
        raise VismemError(f"--sequences {folder}: not a folder")
    paths = sorted(Path(folder).glob("*.json"))
    if not paths:
        raise VismemError(
            f"--sequences {folder}: no *.json (write them with python -m vismem.tools.sequences)"
        )
    return [read_sequence(path) for path in paths]


def read_draws(folders: list[Path]) -> list[SuiteSequence]:
    """The sequences of every folder; with more than one, each named ``FOLDER/NAME`` (module docstring),
    so the folders' own names must differ."""
    folders = [Path(folder) for folder in folders]
    if len(folders) == 1:
        return read_sequences(folders[0])
    names = [folder.resolve().name for folder in folders]
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise VismemError(
            f"--sequences: folders named {', '.join(twice)} more than once; each draw's folder needs "
            "its own name (it names the draw's rows and output folders)"
        )
    return [
        replace(spec, name=f"{name}/{spec.name}", notes=tuple(f"{name}/{note}" for note in spec.notes))
        for folder, name in zip(folders, names, strict=True)
        for spec in read_sequences(folder)
    ]


@dataclass
class SuiteRow:
    """One method on one sequence (or, with ``sequence`` "mean", over the sequences of its role)."""

    sequence: str
    role: str
    method: str
    auc_op: dict[str, float]  # by delta, "1", "2", "3"
    found: float
    things: float
    false_per_minute: float
    median_delay_frames: float | None
    median_delay_s: float | None
    events: float
    sequences: int = 1  # how many sequences a mean is over
    notes: list[str] = field(default_factory=list)


def sequence_rows(spec: SuiteSequence, evaluation: VideoEvaluation) -> list[SuiteRow]:
    """The suite's rows for one evaluated sequence: each run, then frame difference at the first
    run's event rate."""
    rows = [_row(spec, name, evaluation, name) for name in evaluation.run_names]
    rows.append(_row(spec, FRAME_DIFFERENCE, evaluation, matched_baseline_name(evaluation.run_names[0])))
    return rows


def _row(spec: SuiteSequence, method: str, evaluation: VideoEvaluation, stream_name: str) -> SuiteRow:
    auc = evaluation.evaluation(method).online.auc
    stream = evaluation.stream(stream_name)
    return SuiteRow(
        spec.name,
        spec.role,
        method,
        {f"{d:g}": auc[d] for d in SUITE_DELTAS},
        float(len(stream.found)),
        float(len(stream.things)),
        stream.false_per_minute,
        stream.median_delay_frames,
        stream.median_delay_s,
        float(len(stream.events)),
    )


def role_means(rows: list[SuiteRow], role: str) -> list[SuiteRow]:
    """Per method, the mean of the rows of one role (a delay over the sequences that have one): the
    tune means are what a setting is chosen on, the held-out means what it is reported on."""
    held = [row for row in rows if row.role == role]
    means = []
    for method in dict.fromkeys(row.method for row in held):
        group = [row for row in held if row.method == method]
        delays = [row for row in group if row.median_delay_frames is not None]
        means.append(
            SuiteRow(
                "mean",
                role,
                method,
                {key: float(np.mean([row.auc_op[key] for row in group])) for key in group[0].auc_op},
                float(np.mean([row.found for row in group])),
                float(np.mean([row.things for row in group])),
                float(np.mean([row.false_per_minute for row in group])),
                float(np.mean([row.median_delay_frames for row in delays])) if delays else None,
                float(np.mean([row.median_delay_s for row in delays])) if delays else None,
                float(np.mean([row.events for row in group])),
                sequences=len(group),
            )
        )
    return means


def found_cell(row: SuiteRow) -> str:
    """Things found of labelled things: counts on a sequence's row; on a mean row, the means to 2
    decimals and the share found (mean found / mean things, the share over all the role's things)."""
    if row.sequence != "mean":
        return f"{row.found:g}/{row.things:g}"
    share = f" ({row.found / row.things:.0%})" if row.things else ""
    return f"{row.found:.2f}/{row.things:.2f}{share}"


def _cells(row: SuiteRow) -> list[str]:
    found = found_cell(row)
    delay = (
        "-"
        if row.median_delay_frames is None
        else f"{row.median_delay_frames:g} fr ({row.median_delay_s:.2f} s)"
    )
    sequence = row.sequence if row.role != "held-out" else f"**{row.sequence}**"
    if row.sequence == "mean":
        sequence = f"mean of {row.sequences} {row.role}"
        sequence = sequence if row.role != "held-out" else f"**{sequence}**"
    return [
        sequence,
        row.role,
        row.method,
        *(f"{row.auc_op[key]:.3f}" for key in row.auc_op),
        found,
        f"{row.false_per_minute:.2f}",
        delay,
    ]


def format_markdown(
    rows: list[SuiteRow], tune_means: list[SuiteRow], means: list[SuiteRow], within: int, notes: list[str]
) -> str:
    """The suite table (held-out sequences in bold), its mean rows (tune, then held-out) and the notes."""
    header = [
        "sequence",
        "role",
        "method",
        *(f"AUC-OP d={d:g}" for d in SUITE_DELTAS),
        f"found within {within}",
        "false/min",
        "median delay",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cells(row)) + " |" for row in [*rows, *tune_means, *means]]
    if not means:
        lines.append("")
        lines.append("No held-out sequence: no held-out mean row.")
    if notes:
        lines.append("")
        lines += [f"- note: {note}" for note in notes]
    return "\n".join(lines) + "\n"


def run_suite(args: argparse.Namespace, out=print) -> dict:
    """Evaluate every sequence of the ``args.sequences`` folders (module docstring); returns suite.json's
    content."""
    specs = read_draws(args.sequences)
    rows: list[SuiteRow] = []
    notes = [note for spec in specs for note in spec.notes]
    for note in notes:
        out(f"note: {note}")
    for spec in specs:
        out(f"== {spec.name} ({spec.role}{', ' + spec.difficulty if spec.difficulty else ''})")
        evaluation = evaluate_video(_sequence_args(args, spec), out)
        rows += sequence_rows(spec, evaluation)
    tune_means, means = role_means(rows, "tune"), role_means(rows, "held-out")
    table = format_markdown(rows, tune_means, means, args.within, notes)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "sequences": [
            {
                **asdict(spec),
                "video": str(spec.video),
                "labels": str(spec.labels),
                "preflight": _text(spec.preflight),
            }
            for spec in specs
        ],
        "within_frames": args.within,
        "rows": [asdict(row) for row in rows],
        "tune_mean": [asdict(row) for row in tune_means],
        "held_out_mean": [asdict(row) for row in means],
        "notes": notes,
        "table": table,
    }
    write_atomic(args.out / "suite.md", table.encode(), what="suite table")
    write_atomic(args.out / "suite.json", (json.dumps(result, indent=2) + "\n").encode(), what="suite result")
    out(table)
    out(f"wrote {args.out / 'suite.md'}, {args.out / 'suite.json'}")
    return result


def _text(path: Path | None) -> str | None:
    return None if path is None else str(path)


def _sequence_args(args: argparse.Namespace, spec: SuiteSequence) -> argparse.Namespace:
    """The eval flags for one sequence: its video, labels, preflight and output folder."""
    one = copy.copy(args)
    one.source, one.labels = str(spec.video), spec.labels
    one.preflight = _text(spec.preflight)
    one.preflight_frames = spec.preflight_frames
    one.out, one.json, one.sequences = args.out / spec.name, None, None
    return one
