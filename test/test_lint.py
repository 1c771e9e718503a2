"""The whole tree is ruff-clean under ruff.toml (99 columns; E, F, W, I, N, B, D rules)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> list[str]:
    venv_ruff = Path(sys.executable).with_name("ruff")
    if venv_ruff.exists():
        return [str(venv_ruff)]
    found = shutil.which("ruff")
    assert found, "ruff is not installed (it is pinned in requirements/dev.txt)"
    return [found]


def test_ruff_clean() -> None:
    proc = subprocess.run(
        [*_ruff(), "check", "--no-cache", "--output-format", "concise", str(ROOT)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, f"ruff found problems:\n{proc.stdout}{proc.stderr}"


def test_ruff_config_is_the_one_checked() -> None:
    """A file over 99 columns is reported, so the configured limit is the one in force."""
    long_line = "x = " + "1 + " * 30 + "1\n"
    assert len(long_line) > 100
    proc = subprocess.run(
        [*_ruff(), "check", "--no-cache", "--stdin-filename", "needle_planner/probe.py", "-"],
        cwd=ROOT,
        input='"""Probe."""\n\n' + long_line,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert "E501" in proc.stdout
