"""core/render.py writes where it is told and creates no directory on a user's behalf."""

from __future__ import annotations

import pytest

from needle_planner.core import render


def test_save_figure_refuses_a_missing_directory(tmp_path):
    fig, _ = render.new_figure()
    target = tmp_path / "missing" / "figure.png"
    with pytest.raises(FileNotFoundError, match="missing"):
        render.save_figure(fig, target)
    assert not (tmp_path / "missing").exists()
    written = render.save_figure(fig, tmp_path / "figure.png")
    assert written.stat().st_size > 100
