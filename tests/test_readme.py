"""README's two set-up commands stay true: CI runs the test command verbatim; the main job exists."""

from __future__ import annotations

import re
from pathlib import Path

from vismem.tools.cli import SUBCOMMANDS

REPO = Path(__file__).resolve().parents[1]


def _commands() -> list[str]:
    quick_start = (REPO / "README.md").read_text().split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return [block.strip() for block in re.findall(r"```bash\n(.+?)\n```", quick_start, flags=re.S)]


def test_readme_has_exactly_two_setup_commands() -> None:
    main_job, tests = _commands()
    assert main_job.endswith("vismem demo") and tests.endswith("python -m pytest")
    assert main_job.rsplit("&&", 1)[0] == tests.rsplit("&&", 1)[0]  # the same installation
    assert "demo" in SUBCOMMANDS


def test_ci_runs_the_readme_test_command() -> None:
    _, tests = _commands()
    ci_lines = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()]
    assert tests in ci_lines
