"""Importing needle_planner asks for one BLAS thread unless the user chose a count."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROBE = ("import needle_planner, os, numpy; "
         "print(os.environ.get('OPENBLAS_NUM_THREADS', 'unset'))")


def _run(code: str, **env: str) -> str:
    clean = {k: v for k, v in os.environ.items()
             if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                          "NEEDLE_PLANNER_BLAS_THREADS")}
    clean.update(env)
    clean["PYTHONPATH"] = os.pathsep.join([str(ROOT), clean.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", code], env=clean, capture_output=True,
                         text=True, check=True, cwd=ROOT)
    return out.stdout.strip()


@pytest.mark.parametrize("env, expected", [
    ({}, "1"),  # nobody chose: one thread
    ({"OMP_NUM_THREADS": "4"}, "unset"),  # the user's choice is kept
    ({"OPENBLAS_NUM_THREADS": "2"}, "2"),
    ({"NEEDLE_PLANNER_BLAS_THREADS": "3"}, "3"),  # the package's own knob
    ({"NEEDLE_PLANNER_BLAS_THREADS": "0"}, "unset"),  # 0: the library's default
])
def test_blas_thread_count_on_import(env, expected) -> None:
    assert _run(PROBE, **env) == expected


def test_numpy_loaded_first_does_not_fail() -> None:
    code = ("import numpy, needle_planner, os; "
            "print(os.environ.get('OPENBLAS_NUM_THREADS', 'unset'))")
    assert _run(code) == "1"
