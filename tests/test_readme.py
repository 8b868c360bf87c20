"""The README's test command is what CI runs: .ci/run's commands after it makes and
activates its venv, in the same order."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _commands(line: str) -> list[str]:
    return [part.strip() for part in line.split("&&")]


def test_the_readme_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, flags=re.S)
    (test_line,) = [b for b in blocks if "pytest" in b and "pip install" in b]
    readme_steps = _commands(test_line)
    assert readme_steps[:2] == ["python3 -m venv .venv", ". .venv/bin/activate"]
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    start = ci.index(". .ci-venv/bin/activate") + 1
    ci_steps = [
        c for line in ci[start:] if line and not line.startswith("#") for c in _commands(line)
    ]
    assert readme_steps[2:] == ci_steps
