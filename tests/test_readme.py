"""README's set-up commands stay true: CI runs the README's test command verbatim."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _test_command() -> str:
    readme = (REPO / "README.md").read_text()
    section = readme.split("## Run the tests", 1)[1]
    (command,) = re.findall(r"```bash\n(.+?)\n```", section, flags=re.S)[:1]
    return command.strip()


def test_ci_runs_the_readme_test_command() -> None:
    command = _test_command()
    assert "pytest" in command
    ci_lines = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()]
    assert command in ci_lines
