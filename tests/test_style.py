"""Lint gate: ruff finds nothing in daemon, tests and scripts.

The rules (pycodestyle E and W, pyflakes F, line length 120) are in
pyproject.toml [tool.ruff]; ruff itself is pinned in the dev extras, which
./scripts/test installs. A missing ruff fails here rather than skipping, so a
venv without the dev extras cannot pass the suite with the gate silently off.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing() -> None:
    if importlib.util.find_spec("ruff") is None:
        pytest.fail(f"ruff is not installed in {sys.executable}'s environment: install the dev extras "
                    f"(pip install -e '.[dev]', which ./scripts/test does)", pytrace=False)
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "daemon", "tests", "scripts"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (
        "ruff found lint findings: run `python -m ruff check daemon tests scripts` and fix the findings; "
        "the rules are in pyproject.toml [tool.ruff]\n" + proc.stdout + proc.stderr)
