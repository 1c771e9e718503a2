"""Tests of ``needle-planner mesh`` (called through needle_planner.cli.main.main)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml
from PIL import Image

from needle_planner.cli.main import main
from needle_planner.core import render
from needle_planner.core.mesh import build_mesh, mesh_report, regular_mesh
from needle_planner.core.scene import find_scene, load_scene


def test_json_report_matches_the_mesh(capsys):
    path = find_scene("square_three_fixed_sides")
    assert main(["mesh", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("nodes", "elements", "min_angle_deg", "max_angle_deg", "min_area", "max_area",
                "fixed_nodes", "regions"):
        assert key in out
    assert (out["nodes"], out["elements"]) == (676, 1250)
    assert out["min_angle_deg"] == pytest.approx(45.0)
    assert out["regions"] == {"tissue": 1250}
    assert out["scene"] == "square_three_fixed_sides" and out["kind"] == "regular"


def test_text_report_and_png_of_the_axial_scene(tmp_path, capsys):
    png = tmp_path / "pics" / "axial.png"
    png.parent.mkdir()  # the CLI creates no directory (issue 18; see test_cli_options)
    assert main(["mesh", "prostate_biopsy_axial", "--png", str(png)]) == 0
    text = capsys.readouterr().out
    report = mesh_report(build_mesh(load_scene(find_scene("prostate_biopsy_axial"))))
    assert f"elements   {report.elements}" in text
    assert f"nodes      {report.nodes}" in text
    assert "pubic_bone" in text
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert img.shape[0] > 300 and img.shape[1] > 400
    # the picture shows obstacle red and target blue somewhere
    red = (img[..., 0] > 180) & (img[..., 1] < 120) & (img[..., 2] < 120)
    blue = (img[..., 2] > 150) & (img[..., 0] < 80) & (img[..., 1] < 100)
    assert red.sum() > 50 and blue.sum() > 10


def test_json_with_png(tmp_path, capsys):
    png = tmp_path / "s.png"
    assert main(["mesh", str(find_scene("prostate_sagittal")), "--json", "--png", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["png"] == str(png) and png.stat().st_size > 10_000
    assert set(out["regions"]) == {"tissue", "prostate", "bladder", "pubic_bone"}


def test_bad_scene_is_exit_code_2_with_key_path(tmp_path, capsys):
    d = yaml.safe_load(find_scene("square_three_fixed_sides").read_text())
    d["tissue"]["material"]["poisson_ratio"] = 0.5
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(d))
    assert main(["mesh", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "tissue.material.poisson_ratio" in err and "0.5" in err
    assert main(["mesh", str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml" in capsys.readouterr().err


def test_too_large_mesh_is_refused(tmp_path, capsys):
    d = yaml.safe_load(find_scene("prostate_biopsy_axial").read_text())
    d["mesh"]["max_nodes"] = 50
    p = tmp_path / "big.yaml"
    p.write_text(yaml.safe_dump(d))
    assert main(["mesh", str(p), "--json"]) == 2
    assert "mesh.max_nodes" in capsys.readouterr().err


def test_render_module_imports_no_matplotlib_and_draws_displacement(tmp_path):
    code = ("import sys, needle_planner.core.render, needle_planner.core.mesh; "
            "print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"
    m = regular_mesh(0.0, 0.02, 0.0, 0.02, 0.005)
    u = np.zeros(m.n_dofs)
    u[1::2] = 1e-3 * m.nodes[:, 0] / 0.02  # shear-like field, |u| up to 1 mm
    fig, ax = render.new_figure()
    coll = render.draw_mesh(ax, m, displacement=u, color_by="displacement")
    mags = np.asarray(coll.get_array())
    assert mags.shape == (m.n_elements,)
    assert mags.max() == pytest.approx(1e-3 * (2 * 0.02 + 0.015) / 3 / 0.02)
    verts = coll.get_paths()[0].vertices[:3]
    np.testing.assert_allclose(verts, m.nodes[m.elements[0]] + u.reshape(-1, 2)[m.elements[0]])
    with pytest.raises(ValueError):
        render.draw_mesh(ax, m, color_by="stress")
    p = render.save_figure(fig, tmp_path / "d.png")
    assert p.stat().st_size > 1000


def test_draw_scene_without_mesh_shows_every_part(tmp_path):
    from matplotlib.patches import Polygon

    s = load_scene(find_scene("prostate_sagittal"))
    fig, ax = render.new_figure()
    render.draw_scene(ax, s)
    polys = [p for p in ax.patches if isinstance(p, Polygon)]
    # tissue + 3 regions + 3 obstacles
    assert len(polys) == 1 + len(s.tissue.regions) + len(s.obstacles)
    red = [p for p in polys if np.allclose(p.get_edgecolor()[:3], (0.839, 0.153, 0.157),
                                           atol=1e-2)]
    assert len(red) == len(s.obstacles)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "target" in labels and "obstacles" in labels and "fixed edges" in labels
    assert ax.get_xlabel() == "y [m]" and ax.get_ylabel().startswith("z [m]")
    assert ax.get_ylim()[0] < ax.get_ylim()[1]  # z upward
    render.save_figure(fig, tmp_path / "scene.png")
