"""The rate-independent (Coulomb-type) kinetic friction of the shaft nodes (issue 12).

A slipping node carries ``f_k = kinetic_friction * insertion_speed`` opposing its slip; in a
quasi-static insertion the rate then enters only through the frame's advance ``v h``, so the
result converges as the time step shrinks and does not depend on the speed at fixed ``f_k``.
"""

from __future__ import annotations

import numpy as np
import pytest
from insertion_scenes import make_scene, simulator

from needle_planner.core.friction import (
    SHAFT_NODE_LEAD,
    kinetic_force,
    shaft_node_due,
    slip_reverses,
)
from needle_planner.core.insertion_fast import channel_point_at
from needle_planner.core.paths import InsertionPlan, InsertionStatus

PLAN = InsertionPlan(0.0, 0.0, "left", 0.045)


def test_kinetic_force_is_coefficient_times_speed():
    # the shipped scenes: 1 N s/m at 50 mm/s is 0.05 N, their static limit
    assert kinetic_force(1.0, 0.05) == pytest.approx(0.05, rel=1e-15)
    assert kinetic_force(0.0, 0.05) == 0.0
    assert slip_reverses(-1e-12) and not slip_reverses(0.0) and not slip_reverses(1e-12)


@pytest.fixture(scope="module")
def time_step_series():
    tips, vertices = {}, {}
    for h in (0.01, 0.005, 0.0025, 0.00125):
        res = simulator(make_scene(needle__time_step=h)).simulate(PLAN)
        assert res.status is InsertionStatus.COMPLETED
        assert res.n_slipping.max() > 0  # the kinetic law is exercised
        tips[h] = res.tip_material
        # the last vertex the continuous cut reached at a cut event (the tip lies past it)
        vertices[h] = res.path[-2]
    return tips, vertices


def test_time_step_refinement_converges(time_step_series):
    """Rate-independent quasi-statics: the cut path does not depend on the frame advance.

    Frames of 0.5, 0.25, 0.125 and 0.0625 mm of advance (the cut step is 0.5 mm). Measured
    successive changes of the last cut vertex: 0.0009, 0.0087, 0.0012 mm (of the channel end,
    the tip then: 0.0021, 0.0115, 0.0024 mm with shaft nodes on a fixed lattice,
    ``friction.shaft_node_due``; 0.037, 0.046, 0.001 mm when nodes were rounded to cut points;
    the viscous law gave 0.018, 0.446, 0.035 mm on this scene, its relaxation time c C ~ ms
    not resolved by these steps). The tip is the continuous cut's
    (``paths.continuous_cut_path``): it lies between the last cut vertex and the channel end
    by how far the needle went past the last cut event, so it also carries the events'
    depths, which a frame's implicit friction increment shifts: 0.0508, 0.0088, 0.0024 mm
    (and 0.024 mm at the next halving, not run here: an event's depth moves by 0.02 mm), within
    the issue's eps_t / 10 at every halving.
    """
    tips, vertices = time_step_series
    hs = sorted(tips, reverse=True)

    def changes(x):
        return [float(np.hypot(*(x[a] - x[b]))) for a, b in zip(hs, hs[1:])]

    diffs = changes(vertices)
    print("successive vertex changes [mm]:", [round(1e3 * d, 4) for d in diffs])
    assert max(diffs) < 2e-5  # eps_t / 50 of the shipped scenes at every halving
    assert diffs[-1] < 1e-5  # and converged once a frame advances <= cut step / 4
    tip_diffs = changes(tips)
    print("successive tip changes [mm]:", [round(1e3 * d, 4) for d in tip_diffs])
    assert max(tip_diffs) < 1e-4  # eps_t / 10 at every halving


def test_speed_enters_only_through_the_frame_advance_and_the_kinetic_force(time_step_series):
    # half the speed with the same frame advance (2 h) and the same kinetic force (2 c):
    # the same quasi-static insertion, exactly
    n = make_scene().needle
    slow = simulator(make_scene(needle__insertion_speed=0.5 * n.insertion_speed,
                                needle__time_step=2 * n.time_step,
                                needle__kinetic_friction=2 * n.kinetic_friction)).simulate(PLAN)
    ref = simulator(make_scene()).simulate(PLAN)
    np.testing.assert_allclose(slow.path, ref.path, atol=1e-12)
    # half the speed at the same time step and kinetic force is the half time step
    half = simulator(make_scene(needle__insertion_speed=0.5 * n.insertion_speed,
                                needle__kinetic_friction=2 * n.kinetic_friction)).simulate(PLAN)
    np.testing.assert_allclose(half.tip_material, time_step_series[0][0.5 * n.time_step],
                               atol=1e-12)


def test_shaft_node_rule_and_its_place_on_the_channel():
    spacing = 2e-3
    # node k carries friction once the channel end is half a spacing past it, not before
    assert shaft_node_due(4e-3, 4e-3 + SHAFT_NODE_LEAD * spacing, spacing)
    assert not shaft_node_due(4e-3, 4e-3 + SHAFT_NODE_LEAD * spacing - 1e-12, spacing)
    assert not shaft_node_due(np.inf, 1.0, spacing)  # no friction: no node ever
    # on a polyline, the point at a given arc length is interpolated on its segment
    ch = np.array([[0.0, 0.0], [0.0, 1e-3], [1e-3, 1e-3], [1e-3, 3e-3]])
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ch, axis=0).T))])
    for a, point, tangent in ((0.0, (0.0, 0.0), (0.0, 1.0)), (0.5e-3, (0.0, 0.5e-3), (0.0, 1.0)),
                              (1.25e-3, (0.25e-3, 1e-3), (1.0, 0.0)),
                              (3.5e-3, (1e-3, 2.5e-3), (0.0, 1.0))):
        y, z, ty, tz = channel_point_at(ch, arc, ch.shape[0], a)
        np.testing.assert_allclose((y, z), point, atol=1e-15)
        np.testing.assert_allclose((ty, tz), tangent, atol=1e-15)


@pytest.mark.parametrize("cut_step", [5e-4, 2.5e-4, 1.25e-4])
def test_shaft_nodes_are_the_lattice_at_any_cut_step(cut_step):
    """The shaft carries one node per lattice point whose stretch is cut, at any cut step.

    With nodes rounded to cut points (before) their number fell with a coarser cut step
    (``spacing + [0, c)`` apart); on the lattice it is ``floor(L / s - 1/2) + 1`` for a
    channel of material length ``L``.
    """
    scene = make_scene(needle__cut_step=cut_step, needle__time_step=cut_step / 0.05)
    res = simulator(scene).simulate(PLAN)
    assert res.status is InsertionStatus.COMPLETED
    channel = res.path[res.entry_index:]
    length = float(np.sum(np.hypot(*np.diff(channel, axis=0).T)))
    spacing = scene.needle.shaft_node_spacing
    expected = int(np.floor(length / spacing - SHAFT_NODE_LEAD)) + 1
    assert res.n_stuck[-1] + res.n_slipping[-1] == expected
