"""The compiled quasi-static insertion equals the interpreted reference run."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from insertion_scenes import make_scene, simulator

from needle_planner.core import fidelity
from needle_planner.core.errors import NeedlePlannerError
from needle_planner.core.insertion import (
    InsertionPlan,
    InsertionStatus,
    NeedleSimulator,
    observed_curvature,
)
from needle_planner.core.scene import find_scene, load_scene, with_mesh
from needle_planner.core.sparse_inverse import ForwardPaths, SparseInverse

BONE = [{"name": "bone", "polygon": [[-0.01, 0.03], [0.01, 0.03], [0.01, 0.04], [-0.01, 0.04]],
         "rigid": True}]
CASES = {
    "default friction": ({}, InsertionPlan(0.0, 0.1, "left", 0.045)),
    "frictionless": ({"needle__slip_force": 0.0, "needle__kinetic_friction": 0.0},
                     InsertionPlan(0.002, -0.2, "right", 0.045)),
    "viscous only": ({"needle__slip_force": 0.0}, InsertionPlan(-0.003, 0.3, "left", 0.04)),
    "sticky": ({"needle__slip_force": 0.3, "needle__kinetic_friction": 0.0},
               InsertionPlan(0.0, 0.0, "right", 0.04)),
    "into bone": ({"tissue__regions": BONE}, InsertionPlan(0.0, 0.0, "right", 0.05)),
    "into the fixed top": ({}, InsertionPlan(0.0, 0.0, "left", 0.2)),
    "out a free side": ({"tissue__fixed_edges": [2, 3]}, InsertionPlan(0.02, 0.6, "right", 0.2)),
    "friction far above the cut force": ({"needle__slip_force": 10.0,
                                          "needle__kinetic_friction": 100.0},
                                         InsertionPlan(0.0, 0.0, "left", 0.045)),
    "soft tissue, high cut force": ({"tissue__material": {"youngs_modulus": 1.0e3,
                                                          "poisson_ratio": 0.45,
                                                          "density": 1000.0},
                                     "needle__cut_force": 5.0},
                                    InsertionPlan(0.0, 0.0, "left", 0.05)),
    "coarse cut step": ({"needle__cut_step": 2.0e-3}, InsertionPlan(0.001, 0.05, "left", 0.045)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_compiled_run_equals_the_reference(name):
    changes, plan = CASES[name]
    sim = simulator(make_scene(**changes))
    assert sim.dense_compliance() is not None
    fast = sim.simulate(plan)
    sim.use_compiled = False
    ref = sim.simulate(plan)
    assert fast.status is ref.status, (fast.message, ref.message)
    assert fast.message == ref.message
    assert fast.cuts == ref.cuts and fast.steps == ref.steps
    np.testing.assert_allclose(fast.path, ref.path, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.s, ref.s, rtol=0, atol=1e-12)
    scale = max(float(np.abs(ref.displacement).max()), 1e-12)
    np.testing.assert_allclose(fast.displacement, ref.displacement, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(fast.tip_force, ref.tip_force, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(fast.n_stuck, ref.n_stuck)
    np.testing.assert_array_equal(fast.n_slipping, ref.n_slipping)
    assert fast.max_displacement == pytest.approx(ref.max_displacement, rel=1e-9, abs=1e-15)
    np.testing.assert_allclose(fast.needle_world, ref.needle_world, rtol=0, atol=1e-12)
    assert fast.entry_index == ref.entry_index and fast.rules == ref.rules


def test_compiled_run_is_used_only_where_it_applies():
    sim = simulator(make_scene())
    plan = InsertionPlan(0.0, 0.0, "left", 0.02)
    with_frames = sim.simulate(plan, frame_every=5)
    assert len(with_frames.frames) > 0  # frames come from the reference run
    implicit = simulator(make_scene(), integrator="implicit")
    assert implicit.dense_compliance() is None
    big = simulator(make_scene())
    big.dense_max_dofs = 10
    assert big.dense_compliance() is None
    assert big.simulate(plan).status is InsertionStatus.COMPLETED


def large(sim):
    """The simulator with its dense-compliance limit below its size (columns on demand)."""
    sim.dense_max_dofs = 10
    return sim


@pytest.mark.parametrize("name", list(CASES))
def test_compiled_run_of_a_large_model_equals_the_reference(name):
    """Columns only for the nodes the needle touches: the same insertion to round-off."""
    changes, plan = CASES[name]
    sim = large(simulator(make_scene(**changes)))
    fast = sim.simulate(plan)
    assert sim.dense_compliance() is None and sim.last_passes >= 1
    assert 0 < sim._cnodes.size < sim.mesh.n_nodes
    sim.use_compiled = False
    ref = sim.simulate(plan)
    assert fast.status is ref.status, (fast.message, ref.message)
    assert fast.message == ref.message
    assert fast.cuts == ref.cuts and fast.steps == ref.steps
    np.testing.assert_allclose(fast.path, ref.path, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.s, ref.s, rtol=0, atol=1e-12)
    scale = max(float(np.abs(ref.displacement).max()), 1e-12)
    np.testing.assert_allclose(fast.displacement, ref.displacement, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(fast.tip_force, ref.tip_force, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(fast.n_stuck, ref.n_stuck)
    np.testing.assert_array_equal(fast.n_slipping, ref.n_slipping)
    assert fast.max_displacement == pytest.approx(ref.max_displacement, rel=1e-9, abs=1e-15)
    np.testing.assert_allclose(fast.needle_world, ref.needle_world, rtol=0, atol=1e-12)


def test_columns_found_outside_the_corridor_give_the_same_insertion():
    """A run that leaves its corridor adds the columns it missed and runs again."""
    plan = CASES["default friction"][1]
    wide = large(simulator(make_scene()))
    one = wide.simulate(plan)
    narrow = large(simulator(make_scene()))
    narrow.corridor_margin = -narrow.needle.contact_radius  # the arc's own nodes only
    narrow.fetch_radius = 1e-4  # and only the missed node's elements
    again = narrow.simulate(plan)
    assert narrow.last_passes > 1 and wide.last_passes == 1
    assert again.status is one.status and again.cuts == one.cuts
    np.testing.assert_allclose(again.path, one.path, rtol=0, atol=1e-12)
    np.testing.assert_allclose(again.displacement, one.displacement, rtol=0,
                               atol=1e-9 * float(np.abs(one.displacement).max()))


def test_compliance_store_is_symmetric_and_matches_direct_solves():
    """The row store holds K^-1 on the corridor's DOFs (rows filled by symmetry)."""
    sim = large(simulator(make_scene()))
    sim.simulate(CASES["default friction"][1])
    nodes = sim._cnodes
    m = nodes.size
    G = sim._cstore[:m, : 2 * m].reshape(m, m, 2, 2)  # [i, j, b, a]: u_b(j) per f_a(i)
    # symmetry of the compliance: u_b(j) per f_a(i) == u_a(i) per f_b(j)
    np.testing.assert_allclose(G, G.transpose(1, 0, 3, 2), rtol=1e-10,
                               atol=1e-12 * np.abs(G).max())
    assert_store_holds_the_inverse(sim)


def assert_store_holds_the_inverse(sim) -> None:
    """Three stored nodes' rows equal direct solves of ``K^-1`` (first, middle, last)."""
    nodes = sim._cnodes
    m = nodes.size
    pick = nodes[[0, m // 2, m - 1]]
    cols = np.zeros((sim.mesh.n_dofs, 2 * pick.size))
    for k, node in enumerate(pick):
        cols[2 * node, 2 * k] = cols[2 * node + 1, 2 * k + 1] = 1.0
    direct = sim.model.solve_static(cols)
    dofs = np.stack([2 * nodes, 2 * nodes + 1], axis=1).reshape(-1)
    for k, node in enumerate(pick):
        slot = sim._cslot[node]
        np.testing.assert_allclose(sim._cstore[slot, : 2 * m], direct[dofs, 2 * k : 2 * k + 2],
                                   rtol=1e-10, atol=1e-12 * np.abs(direct).max())


def test_the_row_store_is_allocated_once_at_its_cap_or_grows_where_it_cannot_be():
    """Reserved at its cap at once, or grown where the system refuses that (1 TB here).

    Never a growing copy where the reservation succeeds; grown as needed where it fails, with
    the same rows and the same run.
    """
    plan = CASES["default friction"][1]
    sim = large(simulator(make_scene()))
    out = sim.simulate(plan)
    m = sim._cnodes.size
    cap = math.isqrt(sim.response_cache_bytes // 32)
    assert sim._cstore.shape == (cap, 2 * cap, 2) and m < cap
    assert sim._row_store_bytes() == m * 2 * cap * 2 * 8 <= sim.response_cache_bytes
    huge = large(simulator(make_scene()))
    huge.response_cache_bytes = 2**40  # a (185k, 371k, 2) store: 1.1 PB
    again = huge.simulate(plan)
    assert m <= huge._cstore.shape[0] < 2 * m + 64
    np.testing.assert_array_equal(huge._cstore[:m, : 2 * m], sim._cstore[:m, : 2 * m])
    assert again.status is out.status and again.cuts == out.cuts
    np.testing.assert_array_equal(again.path, out.path)


@pytest.mark.parametrize("radius", [0.0, 0.6e-3])
def test_disk_samples_are_the_locators_answers_for_the_disks_points(radius):
    """``disk_samples`` (the locator's arrays read once) against the batch locator, per point.

    Points inside, near the boundary and outside the mesh: the same element (-1 outside), the
    same barycentric coordinates to the last bit, the disk rule's weights (1 without a disk).
    """
    from needle_planner.core.insertion_fast import disk_samples

    sim = simulator(make_scene())
    mesh = sim.kernel_mesh
    rng = np.random.default_rng(7)
    lo, hi = sim.fe_nodes.min(axis=0), sim.fe_nodes.max(axis=0)
    centres = lo + (hi - lo) * rng.uniform(-0.05, 1.05, size=(40, 2))
    offsets = np.asarray(mesh.disk_offsets) if radius > 0 else np.zeros((1, 2))
    nq = offsets.shape[0]
    elem, bary, w = np.empty(nq, dtype=np.int64), np.empty((nq, 3)), np.empty(nq)
    outside = 0
    for c in centres:
        disk_samples(float(c[0]), float(c[1]), mesh, radius, elem, bary, w)
        want_e, want_b = sim.locator.locate(c + radius * offsets)
        np.testing.assert_array_equal(elem, want_e)
        inside = want_e >= 0
        np.testing.assert_array_equal(bary[inside], want_b[inside])
        np.testing.assert_array_equal(w, mesh.disk_weights if radius > 0 else [1.0])
        outside += int(np.sum(~inside))
    assert 0 < outside < 40 * nq  # both kinds of sample were met


def test_a_store_too_small_for_one_run_falls_back_to_the_reference():
    plan = CASES["default friction"][1]
    sim = large(simulator(make_scene()))
    sim.response_cache_bytes = 4096
    out = sim.simulate(plan)
    sim.use_compiled = False
    ref = sim.simulate(plan)
    assert out.status is ref.status and out.cuts == ref.cuts
    np.testing.assert_allclose(out.path, ref.path, rtol=0, atol=1e-12)


def test_observed_curvature_of_a_constant_curvature_channel():
    """A channel of curvature kappa toward the bevel (flipped at a depth) shows kappa."""
    sim = simulator(make_scene())
    kappa = 7.3  # [1/m], not the needle's rigid 10 / m
    start = np.array([0.001, 0.002])
    flips = np.array([0.012])
    arc = sim.needle_arc(0.2, -1, start, 0.02, flips, 0.004, kappa)
    # a channel point's depth is the tip's when it was cut: one cut step behind its arc
    s = 0.004 + sim.needle.cut_step * np.maximum(np.arange(len(arc)) - 1, 0)
    # the window covers the flip: every turn signed by its cut's bevel
    assert observed_curvature(arc, s, -1.0, flips, 0.015) == pytest.approx(kappa, rel=1e-9)
    assert observed_curvature(arc, s, 1.0, flips, 0.015) == pytest.approx(-kappa, rel=1e-9)
    assert observed_curvature(arc, s, -1.0, np.zeros(0), 1.0) != pytest.approx(kappa, rel=0.1)
    rigid = sim.rigid_arc(-0.1, 1, start, 0.01)
    s = sim.needle.cut_step * np.arange(len(rigid))
    assert observed_curvature(rigid, s, 1.0, np.zeros(0), 1.0) == pytest.approx(
        sim.needle.deflection_angle / sim.needle.cut_step, rel=1e-9)
    assert observed_curvature(rigid[:3], s[:3], 1.0, np.zeros(0), 1.0) is None


#: soft tissue on a finer mesh: the material path ends 2.9 mm off the rigid-tissue arc
SOFT = {"mesh__max_element_area": 1.0e-6,
        "tissue__material": {"youngs_modulus": 10.0e3, "poisson_ratio": 0.45,
                             "density": 1000.0}}


def test_the_corridor_follows_the_deflected_needle():
    """Columns fetched along the observed curvature: fewer passes, the same insertion."""
    plan = InsertionPlan(0.0, 0.1, "left", 0.05)
    runs = {}
    for follow in (False, True):
        sim = large(simulator(make_scene(**SOFT)))
        sim.corridor_margin = 0.0  # the contact disk's reach only
        sim.fetch_radius = 1.0e-3
        sim.follow_curvature = follow
        runs[follow] = (sim.simulate(plan), sim.last_passes, sim)
    new, passes, sim = runs[True]
    old, old_passes, _ = runs[False]
    entry = new.path[new.entry_index]
    rigid = sim.rigid_arc(plan.theta, 1, entry, plan.depth - new.s[new.entry_index])
    off = np.hypot(*(new.path[new.entry_index:, None, :] - rigid[None, :, :]).transpose(2, 0, 1))
    assert off.min(axis=1).max() > 4 * (sim.needle.contact_radius + sim.corridor_margin)
    assert passes < old_passes
    assert sim.curvature_seen and sim.curvature_ratio < 0.8  # the path bends less than rigid
    sim.use_compiled = False
    ref = sim.simulate(plan)
    for fast in (new, old):
        assert fast.status is ref.status and fast.cuts == ref.cuts and fast.steps == ref.steps
        np.testing.assert_allclose(fast.path, ref.path, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.s, ref.s, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.needle_world, ref.needle_world, rtol=0, atol=1e-12)
        scale = float(np.abs(ref.displacement).max())
        np.testing.assert_allclose(fast.displacement, ref.displacement, rtol=0,
                                   atol=1e-9 * scale)
        np.testing.assert_allclose(fast.tip_force, ref.tip_force, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(fast.n_stuck, ref.n_stuck)


def test_a_scout_pass_and_a_learned_curvature_give_the_same_insertion():
    """The scouted first run and a run on a corridor from the last run's curvature agree."""
    plan = InsertionPlan(0.0, 0.1, "left", 0.05)
    plain = large(simulator(make_scene(**SOFT)))
    plain.scout_min_nodes = 10**9
    one = plain.simulate(plan)
    scout = large(simulator(make_scene(**SOFT)))
    scout.scout_min_nodes = 0
    scout.scout_length = 0.015  # the first 15 mm past the entry, then the whole plan
    two = scout.simulate(plan)
    assert scout.last_passes >= 2
    # a simulator that saw this curvature fetches its first corridor along it: one pass
    # where the rigid-tissue arc's corridor took two
    learned = large(simulator(make_scene(**SOFT)))
    learned.curvature_ratio, learned.curvature_seen = scout.curvature_ratio, True
    again = learned.simulate(plan)
    assert learned.last_passes == 1 < plain.last_passes
    for out in (two, again):
        assert out.status is one.status and out.cuts == one.cuts
        np.testing.assert_allclose(out.path, one.path, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out.tip_force, one.tip_force, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(out.displacement, one.displacement, rtol=0,
                                   atol=1e-9 * float(np.abs(one.displacement).max()))


def test_a_full_store_evicts_other_plans_columns_and_keeps_the_runs():
    """Over its cap the store drops the earlier plan's nodes (no solve), not the running one's."""
    first, second = InsertionPlan(-0.008, -0.1, "right", 0.05), InsertionPlan(0.0, 0.1, "left",
                                                                            0.05)
    alone = large(simulator(make_scene(**SOFT)))
    ref = alone.simulate(second)
    m = alone._cnodes.size
    sim = large(simulator(make_scene(**SOFT)))
    # one plan's corridor (its rows and their forward solves), not two
    sim.response_cache_bytes = int(1.3 ** 2 * 32 * m * m + 1.3 * alone._paths_bytes())
    sim.simulate(first)
    before = set(sim._cnodes.tolist())
    fetched = []  # what every fetch returned (False: the run fell back to the interpreted loop)
    ensure_rows = sim._ensure_rows
    sim._ensure_rows = lambda nodes, keep=None: fetched.append(ensure_rows(nodes, keep)) or (
        fetched[-1])
    out = sim.simulate(second)
    assert fetched and all(fetched)
    assert sim._store_bytes(sim._cnodes.size, 0) <= sim.response_cache_bytes
    assert not before <= set(sim._cnodes.tolist())  # the first plan's columns were evicted
    assert out.status is ref.status and out.cuts == ref.cuts
    np.testing.assert_allclose(out.path, ref.path, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.displacement, ref.displacement, rtol=0,
                               atol=1e-9 * float(np.abs(ref.displacement).max()))
    assert_store_holds_the_inverse(sim)  # the compacted store still holds K^-1 on its rows


def test_an_eviction_that_keeps_one_node_leaves_a_true_estimate_of_new_paths():
    """The store's estimate of a new node's forward solves is the mean path, not the maps.

    Session 15: the estimate divided all the paths' bytes, their 8-byte-per-model-DOF maps
    included, among the columns held; an eviction that kept one node made it ~10x here
    (~27x at ``reference``: a 1,340-node corridor estimated 995 MB against a 256 MB cap, and
    every run went to the interpreted loop).
    """
    sim = large(simulator(make_scene(**SOFT)))
    sim.simulate(InsertionPlan(-0.008, -0.1, "right", 0.05))
    m, mean = sim._cnodes.size, sim._cpaths.column_bytes()
    sim._keep_rows(sim._cnodes[:1])
    assert sim._cnodes.size == 1
    assert 0.0 < sim._cpaths.column_bytes() <= 2.0 * mean
    assert sim._cpaths.nbytes / 2 > 5.0 * sim._cpaths.column_bytes()  # what it divided
    estimate = sim._store_bytes(m, m - 1) - 32 * m * m - sim._paths_bytes()
    assert estimate <= 2 * (m - 1) * 2.0 * mean


def test_compliance_columns_from_the_triangular_factors_equal_full_solves():
    """K^-1 entries as sums of forward solves over their shared rows, CST and P2."""
    for changes in ({}, {"mesh__element": "p2"}):
        sim = large(simulator(make_scene(**changes)))
        inverse = SparseInverse.of(sim.model)
        assert inverse is not None
        free = np.asarray(sim.model.free_dofs)
        sources = free[[3, len(free) // 3, len(free) - 2]]
        targets = np.concatenate([free[::7], [int(np.flatnonzero(
            np.isin(np.arange(sim.model.n_dofs), free, invert=True))[0])]])  # one fixed DOF
        rhs = np.zeros((sim.model.n_dofs, sources.size))
        rhs[sources, np.arange(sources.size)] = 1.0
        direct = np.asarray(sim.model.solve_static(rhs))[targets]
        got = inverse.entries(sources, targets)
        np.testing.assert_allclose(got, direct, rtol=0, atol=1e-12 * np.abs(direct).max())
        assert np.all(got[-1] == 0.0)
        # the same insertion with full solves for the columns
        plan = CASES["default friction"][1]
        fast = sim.simulate(plan)
        full = large(simulator(make_scene(**changes)))
        full.sparse_columns = False
        ref = full.simulate(plan)
        assert sim._inverse and full._inverse is None
        # the factor's copy counts in the simulator's cached bytes
        assert sim._inverse.nbytes() >= sim._inverse.data.nbytes > 0
        assert sim.response_store_bytes() - full.response_store_bytes() == pytest.approx(
            sim._inverse.nbytes() + sim._paths_bytes() + sim._row_store_bytes()
            - full._row_store_bytes())
        assert sim._paths_bytes() > 0 == full._paths_bytes()
        # the whole-field checks' states count too (the same states: the same bytes)
        assert sim.checked_states.nbytes == full.checked_states.nbytes > 0
        held = sim.response_store_bytes()
        sim.checked_states.clear()
        assert held - sim.response_store_bytes() == full.checked_states.nbytes
        np.testing.assert_allclose(fast.path, ref.path, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.displacement, ref.displacement, rtol=0,
                                   atol=1e-9 * float(np.abs(ref.displacement).max()))


def _same_results(a, b) -> None:
    """Every field of two insertion results equal, bit for bit (wall time aside)."""
    assert a.status is b.status and a.message == b.message
    for name in ("path", "s", "tip_material", "tip_world", "needle_world", "displacement",
                 "tip_force", "n_stuck", "n_slipping"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.max_displacement == b.max_displacement
    assert (a.cuts, a.steps, a.entry_index, a.rules) == (b.cuts, b.steps, b.entry_index, b.rules)


def _spy_checks(monkeypatch) -> list:
    """The kernel results ``checked_fields`` is called with (appended as they come)."""
    from needle_planner.core import insertion

    outs = []
    checked = insertion.checked_fields

    def spy(model, mesh, rows, out, cache=None, solve=None):
        outs.append(out)
        return checked(model, mesh, rows, out, cache, solve)

    monkeypatch.setattr(insertion, "checked_fields", spy)
    return outs


@pytest.mark.parametrize("block", [1, 4, 48])
def test_checked_states_reuse_the_checks_of_a_shared_prefix_bit_for_bit(monkeypatch, block):
    """Runs of one plan to different depths reuse the checks of their shared states.

    The reused verdicts and fields are those of the same solves: results identical to solving
    every state (whatever the number of states solved together); every state of a run that
    an earlier run checked is taken from the cache, and only those.
    """
    from needle_planner.core import insertion

    monkeypatch.setattr(insertion, "CHECK_BLOCK", block)
    plans = [InsertionPlan(0.0, 0.1, "left", d) for d in (0.045, 0.040, 0.045, 0.047)]
    cached = large(simulator(make_scene()))
    plain = large(simulator(make_scene()))
    plain.checked_states = None
    outs = _spy_checks(monkeypatch)
    for plan in plans:
        _same_results(cached.simulate(plan), plain.simulate(plan))
    states = cached.checked_states
    assert 0 < states.nbytes <= states.max_bytes
    assert len(outs) == 2 * len(plans)  # one check of each run, the cached simulator's first
    runs = outs[0::2]
    keys = [[insertion._state_key(o.check_nodes[o.check_ptr[c] : o.check_ptr[c + 1]],
                                  o.check_forces[o.check_ptr[c] : o.check_ptr[c + 1]])
             for c in range(len(o.check_ptr) - 1)] for o in runs]
    assert all(len(k) > 3 for k in keys)
    expected, seen, kept_field = 0, set(), set()
    for run in keys:
        for i, key in enumerate(run):
            last = i == len(run) - 1
            expected += key in seen and (not last or key in kept_field)
            seen.add(key)
        kept_field.add(run[-1])
    # at least: the shallower run shares all but its last state with the first run; the
    # repeat takes every state (its last with its field); the deeper one the first run's
    # but its last (and that one too when the first run's depth ends a full frame)
    assert expected >= (len(keys[1]) - 1) + len(keys[2]) + (len(keys[0]) - 1)
    assert states.hits == expected


def test_checked_states_replay_a_failed_check_and_follow_their_model(monkeypatch):
    """A state that failed its check fails again from the cache; another mesh clears it.

    (After a failed check the run falls back to the interpreted loop, as without the cache.)
    """
    from needle_planner.core import insertion

    sim = large(simulator(make_scene()))
    checked = insertion.checked_fields
    outs = _spy_checks(monkeypatch)
    sim.simulate(InsertionPlan(0.0, 0.1, "left", 0.04))
    out = outs[-1]
    n_states = len(out.check_ptr) - 1
    assert n_states > 4
    cache = insertion.CheckedStates()
    first = checked(sim.model, sim.kernel_mesh, sim._all_rows, out, cache)
    again = checked(sim.model, sim.kernel_mesh, sim._all_rows, out, cache)
    bare = checked(sim.model, sim.kernel_mesh, sim._all_rows, out)
    inverse = sim._sparse_inverse()
    fast = checked(sim.model, sim.kernel_mesh, sim._all_rows, out, None, inverse.solve)
    for got in (first, again):
        np.testing.assert_array_equal(got[0], bare[0])
        assert got[1] == bare[1]
    np.testing.assert_allclose(fast[0], bare[0], rtol=0, atol=1e-12 * np.abs(bare[0]).max())
    assert cache.hits == n_states
    # a mesh whose runaway threshold every field exceeds: the first state fails, from the
    # cache too (bound to the new mesh: the old verdicts are dropped)
    tight = sim.kernel_mesh._replace(scale=1e-12)
    assert checked(sim.model, tight, sim._all_rows, out, cache) is None
    assert len(cache._states) == 1
    assert checked(sim.model, tight, sim._all_rows, out, cache) is None
    assert cache.hits == n_states + 1
    assert checked(sim.model, tight, sim._all_rows, out) is None


def test_checked_states_stay_within_their_memory_cap():
    from needle_planner.core.insertion import CheckedStates

    cache = CheckedStates(max_bytes=1000)
    for k in range(20):
        cache.put(bytes([k]) * 100, (0, 0.0), None)
        assert cache.nbytes <= 1000
    assert cache.get(bytes([19]) * 100, want_field=False) is not None
    assert cache.get(bytes([0]) * 100, want_field=False) is None  # the oldest were dropped
    assert cache.get(bytes([19]) * 100, want_field=True) is None  # no field was kept
    cache.put(bytes([19]) * 100, (0, 0.0), np.zeros(10))
    assert cache.get(bytes([19]) * 100, want_field=True) is not None
    cache.put(bytes([19]) * 100, (0, 0.0), None)  # a later run's mid state keeps the field
    assert cache.get(bytes([19]) * 100, want_field=True) is not None
    cache.put(b"x" * 2000, (0, 0.0), None)  # larger than the cap: not kept
    assert cache.get(b"x" * 2000, want_field=False) is None


@pytest.mark.parametrize("element", ["cst", "p2"])
def test_checks_on_the_known_elements_equal_the_checks_on_every_element(element):
    """check_field_on over known_elements gives check_field's verdict and umax.

    Rows on part of the mesh (or all of it); fields that pass, invert an element or run away.
    """
    from needle_planner.core.insertion_fast import check_field, check_field_on, known_elements

    changes = {} if element == "cst" else {"mesh__element": "p2"}
    sim = large(simulator(make_scene(**changes)))
    km = sim.kernel_mesh
    n = km.nodes.shape[0]
    rng = np.random.default_rng(11)
    verdicts = set()
    for trial in range(60):
        rows = np.full(n, -1, dtype=np.int64)
        centre = km.nodes[rng.integers(n)]
        near = np.flatnonzero(np.hypot(*(km.nodes - centre).T) < rng.uniform(0.003, 0.03))
        rows[near] = np.arange(near.size)
        if trial % 10 == 0:
            rows = np.arange(n, dtype=np.int64)  # every node (a whole field)
        m = int(rows.max()) + 1
        u = rng.normal(scale=10.0 ** rng.uniform(-7, -2.5), size=2 * m)
        if trial % 7 == 3:
            u[0] = np.inf
        corners = known_elements(km.elements, rows, km.fixed_nodes)
        fe = corners if km.order == 1 else known_elements(km.fe_elements, rows, km.fixed_nodes)
        assert check_field_on(km, u, rows, corners, fe) == check_field(km, u, rows)
        verdicts.add(int(check_field(km, u, rows)[0]))
    assert verdicts == {0, 2, 3}


def test_sparse_inverse_on_a_regular_mesh_equals_full_solves():
    """The square scene's regular mesh: the forward solves run on the rows their sources reach.

    Walking the elimination tree of ``L``'s stored pattern missed rows there (111 of 1,200
    columns at ``balanced``), the build-time check refused the inverse and every column was
    a full solve; the reach in the graph of ``L`` is exact for any pattern.
    """
    scene = load_scene(find_scene("square_three_fixed_sides"))
    for element in ("cst", "p2"):
        model = fidelity.level_simulator(with_mesh(scene, element=element), "balanced").model
        inverse = SparseInverse.of(model)
        assert inverse is not None, element
        free = np.asarray(model.free_dofs)
        sources = free[[0, 5, len(free) // 2, len(free) - 1]]
        rhs = np.zeros((model.n_dofs, sources.size))
        rhs[sources, np.arange(sources.size)] = 1.0
        direct = np.asarray(model.solve_static(rhs))[free]
        got = inverse.entries(sources, free)
        np.testing.assert_allclose(got, direct, rtol=0, atol=1e-12 * np.abs(direct).max())


def test_a_row_store_over_its_cap_says_so_and_gives_the_same_insertion(caplog):
    """Rows beyond ``response_cache_bytes``: a warning, and the interpreted loop's result."""
    plan = CASES["default friction"][1]
    roomy = large(simulator(make_scene()))
    ok = roomy.simulate(plan)
    tight = large(simulator(make_scene()))
    tight.response_cache_bytes = 32 * 20 ** 2  # the rows of 20 nodes
    with caplog.at_level("WARNING", logger="needle_planner.core.insertion"):
        capped = tight.simulate(plan)
    assert any("exceed the response store's cap" in r.getMessage() for r in caplog.records)
    assert capped.status is ok.status and capped.cuts == ok.cuts
    np.testing.assert_allclose(capped.path, ok.path, rtol=0, atol=1e-12)


def test_compliance_entries_do_not_depend_on_the_thread_count():
    """The tile pairs shared among threads give the same numbers as one thread."""
    from needle_planner.core import sparse_inverse as si

    sim = large(simulator(make_scene()))
    inv = SparseInverse.of(sim.model)
    assert inv is not None
    free = np.asarray(sim.model.free_dofs)
    sources = free[:: max(1, free.size // 200)]  # several tiles of si.TILE DOFs
    assert sources.size > 2 * si.TILE
    targets = free[:: max(1, free.size // 40)]
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = inv.entries(sources, targets)
        for k in sorted({2, threads}):
            numba.set_num_threads(k)
            np.testing.assert_array_equal(inv.entries(sources, targets), one)
    finally:
        numba.set_num_threads(threads)
    rhs = np.zeros((sim.model.n_dofs, sources.size))
    rhs[sources, np.arange(sources.size)] = 1.0
    direct = np.asarray(sim.model.solve_static(rhs))[targets]
    np.testing.assert_allclose(one, direct, rtol=0, atol=1e-12 * np.abs(direct).max())


def test_a_store_filled_by_full_solves_goes_on_with_the_sparse_inverse():
    """Rows from full solves, then the forward paths: the old nodes' paths are solved too."""
    first, second = InsertionPlan(-0.008, -0.1, "right", 0.05), InsertionPlan(0.0, 0.1, "left",
                                                                            0.05)
    ref = large(simulator(make_scene(**SOFT))).simulate(second)
    sim = large(simulator(make_scene(**SOFT)))
    sim.sparse_columns = False
    sim.simulate(first)
    held = sim._cnodes.size
    assert held > 0 and sim._cpaths is None
    sim.sparse_columns = True
    out = sim.simulate(second)
    assert sim._cpaths is not None and sim._cnodes.size > held
    assert np.all(sim._cpaths.tile[2 * sim._cnodes] >= 0)  # every stored node has its paths
    assert out.status is ref.status and out.cuts == ref.cuts
    np.testing.assert_allclose(out.path, ref.path, rtol=0, atol=1e-12)
    assert_store_holds_the_inverse(sim)


def test_kept_paths_hold_only_the_rows_their_columns_reach_and_the_same_entries():
    """``ForwardPaths.keep``: a tile keeps the rows its kept columns reach; entries unchanged.

    DOFs spread over the mesh make tiles whose row unions are much wider than one path; a
    tile left with a few columns held that whole union for them, and the store's estimate of
    a new node's paths (their mean per column) grew with every eviction (session 15).
    """
    sim = large(simulator(make_scene(mesh__element="p2")))
    inv = SparseInverse.of(sim.model)
    free = np.asarray(sim.model.free_dofs)
    dofs = free[:: max(1, free.size // 300)]
    paths = ForwardPaths(inv)
    paths.add(dofs)
    kept = dofs[::17]
    before = paths.entries(kept, kept)
    alone = 0  # the kept DOFs' paths, each solved alone: their own reaches
    for d in kept:
        one = ForwardPaths(inv)
        one.add(np.array([d]))
        alone += int(one.rptr[-1])
    tiles = np.unique(paths.tile[kept])
    untrimmed = int(sum(paths.rptr[t + 1] - paths.rptr[t] for t in tiles))  # their unions
    paths.keep(kept)
    assert int(paths.rptr[-1]) <= alone and int(paths.rptr[-1]) < untrimmed
    np.testing.assert_array_equal(paths.entries(kept, kept), before)
    np.testing.assert_array_equal(inv.entries(kept, kept), before)  # fresh paths: the same


def test_forward_paths_sort_by_a_postorder_of_the_elimination_tree():
    """Every row after its children, each subtree's rows consecutive: a permutation."""
    from needle_planner.core import sparse_inverse as si

    inv = SparseInverse.of(large(simulator(make_scene())).model)
    assert inv is not None
    post = inv.postorder
    assert np.array_equal(np.sort(post), np.arange(inv.n))
    parent = np.full(inv.n, -1)
    size = np.ones(inv.n, dtype=np.int64)  # subtree sizes (children have smaller indices)
    for j in range(inv.n):
        below = inv.indices[inv.indptr[j]:inv.indptr[j + 1]]
        if below.size:
            parent[j] = below.min()
    for j in range(inv.n):
        if parent[j] >= 0:
            size[parent[j]] += size[j]
    child = parent >= 0
    assert np.all(post[parent[child]] > post[child])
    # a subtree is the block of postorder places ending at its root's
    assert np.all(post[child] >= post[parent[child]] - size[parent[child]] + 1)
    assert si._postorder(inv.indptr, inv.indices).tolist() == post.tolist()


@pytest.mark.parametrize("element", ["cst", "p2"])
def test_compliance_entries_are_symmetric_and_a_function_of_their_pair_alone(element):
    """``K^-1[a, b]`` is ``K^-1[b, a]`` to the last bit, whatever DOFs were added, and when.

    Two sets of forward solves that hold the same DOFs in other tiles (added in another
    order, with other DOFs among them, some evicted) give bit-identical entries: a column
    store's numbers do not depend on the runs that filled it.
    """
    sim = large(simulator(make_scene(mesh__element=element)))
    inv = SparseInverse.of(sim.model)
    assert inv is not None
    free = np.asarray(sim.model.free_dofs)
    rng = np.random.default_rng(3)
    a = rng.choice(free, 90, replace=False)
    b = rng.choice(free, 70, replace=False)
    other = rng.choice(free, 150, replace=False)
    first = ForwardPaths(inv)
    first.add(a)
    first.add(b)
    # a reserved values' buffer: allocated once, its room not counted, the same numbers
    reserved = ForwardPaths(inv, reserve_bytes=2**24)
    reserved.add(a)
    buffer = reserved._vals
    reserved.add(b)
    assert reserved._vals is buffer and buffer.size == 2**21 > reserved.vptr[-1]
    assert reserved.nbytes == first.nbytes < buffer.nbytes
    np.testing.assert_array_equal(reserved.entries(a, b), first.entries(a, b))
    second = ForwardPaths(inv)
    second.add(other)
    second.add(b[::-1])
    second.add(np.concatenate([other[:40], a]))
    second.keep(np.concatenate([a, b]))  # the others evicted: tiles with holes
    assert first.n_tiles != second.n_tiles or any(  # other tiles
        not np.array_equal(first.tile_dofs(t), second.tile_dofs(t)) for t in range(3))
    ab = first.entries(a, b)
    np.testing.assert_array_equal(second.entries(a, b), ab)
    np.testing.assert_array_equal(first.entries(b, a), ab.T)
    aa = first.entries(a, a)
    np.testing.assert_array_equal(aa, aa.T)
    assert np.all(np.diag(aa) > 0.0)
    rhs = np.zeros((sim.model.n_dofs, a.size))
    rhs[a, np.arange(a.size)] = 1.0
    direct = np.asarray(sim.model.solve_static(rhs))[b]
    np.testing.assert_allclose(ab, direct, rtol=0, atol=1e-12 * np.abs(direct).max())
    with pytest.raises(NeedlePlannerError, match="dofs"):
        first.entries(other[~np.isin(other, np.concatenate([a, b]))][:1], a)
    # the same numbers written straight into a store of node rows (both orders of each pair)
    nodes = np.unique(np.concatenate([a, b]) // 2)
    paths = ForwardPaths(inv)
    paths.add(np.concatenate([2 * nodes, 2 * nodes + 1]))
    slot = np.full(sim.model.n_dofs // 2, -1, dtype=np.int64)
    slot[nodes] = np.arange(nodes.size)
    store = np.zeros((nodes.size, 2 * nodes.size, 2))
    dofs = np.stack([2 * nodes, 2 * nodes + 1], axis=1).reshape(-1)
    paths.node_rows_into(dofs, store, slot)
    full = paths.entries(dofs, dofs)  # (targets, sources)
    np.testing.assert_array_equal(store.transpose(1, 0, 2).reshape(dofs.size, dofs.size), full)
    with pytest.raises(NeedlePlannerError, match="dofs"):
        paths.node_rows_into(dofs, store, np.full_like(slot, -1))


@pytest.mark.parametrize("element", ["cst", "p2"])
def test_sparse_inverse_fields_equal_full_solves_and_each_column_alone(element):
    """``SparseInverse.solve``: the fields of needle-like forces as SuperLU's, column by column.

    Forces on a few nearby nodes (the forward solve visits only the rows they reach), one
    right-hand side all zero, forces on fixed DOFs ignored; each column is the same numbers
    solved alone or in another block (a field is a function of its own forces only), and
    more columns than one call's block.
    """
    from needle_planner.core import sparse_inverse as si

    changes = {} if element == "cst" else {"mesh__element": "p2"}
    sim = large(simulator(make_scene(**changes)))
    model = sim.model
    inverse = SparseInverse.of(model)
    assert inverse is not None
    rng = np.random.default_rng(5)
    n, k = model.n_dofs, si.SOLVE_BLOCK + 5
    forces = np.zeros((n, k))
    for c in range(k - 1):  # the last column stays zero
        near = rng.integers(0, n // 2) * 2 + rng.integers(0, 60, size=12)
        forces[np.minimum(near, n - 1), c] = rng.normal(size=12)
    fixed = np.setdiff1d(np.arange(n), model.free_dofs)
    forces[fixed[:3], 0] = 7.0
    got = inverse.solve(forces)
    direct = np.asarray(model.solve_static(forces))
    np.testing.assert_allclose(got, direct, rtol=0, atol=1e-12 * np.abs(direct).max())
    assert np.all(got[fixed] == 0.0) and np.all(got[:, -1] == 0.0)
    for c in (0, 3, k - 2):
        np.testing.assert_array_equal(inverse.solve(forces[:, c]), got[:, c])
    np.testing.assert_array_equal(inverse.solve(forces[:, 2:9]), got[:, 2:9])
    threads = numba.get_num_threads()
    try:  # the column groups run in threads: the same numbers in one
        numba.set_num_threads(1)
        np.testing.assert_array_equal(inverse.solve(forces), got)
    finally:
        numba.set_num_threads(threads)
    assert [si.solve_groups(kk, 2).tolist() for kk in (1, 16, 17, 48)] == [
        [0, 1], [0, 16], [0, 8, 17], [0, 12, 24, 36, 48]]
    # rows whose fields fit the cache in bigger groups: fewer of them, still one per thread
    rows = si.SOLVE_CACHE_BYTES // (8 * 2 * 64)  # groups of up to 64 columns in two threads
    assert [si.solve_groups(kk, 2, rows).tolist() for kk in (16, 17, 48, 128, 129)] == [
        [0, 16], [0, 8, 17], [0, 24, 48], [0, 64, 128], [0, 32, 64, 97, 129]]
    big = si.SOLVE_CACHE_BYTES  # past the cache: never fewer than SOLVE_BLOCK columns a group
    assert si.solve_groups(48, 2, big).tolist() == si.solve_groups(48, 2).tolist()
    with pytest.raises(ValueError, match="force"):
        inverse.solve(np.full((n, 1), np.nan))


@pytest.mark.parametrize("element", ["cst", "p2"])
def test_fields_checked_together_get_the_verdicts_each_gets_alone(element):
    """``check_fields`` (columns in threads) gives every field ``check_field``'s verdict.

    Whole fields that pass, fold an element or run away, in one thread and in several.
    """
    from needle_planner.core.insertion_fast import check_field, check_fields

    changes = {} if element == "cst" else {"mesh__element": "p2"}
    km = large(simulator(make_scene(**changes))).kernel_mesh
    n = km.nodes.shape[0]
    rows = np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(12)
    fields = rng.normal(size=(2 * n, 24)) * 10.0 ** rng.uniform(-7, -2.5, size=24)
    fields[5, 3] = np.inf
    fields[:, 7] = 0.0
    alone = [check_field(km, np.ascontiguousarray(fields[:, c]), rows) for c in range(24)]
    assert {int(w) for w, _ in alone} == {0, 2, 3}
    threads = numba.get_num_threads()
    try:
        for k in sorted({1, 2, threads}):
            numba.set_num_threads(k)
            why, umax = check_fields(km, fields, rows)
            assert [(int(w), float(m)) for w, m in zip(why, umax)] == [
                (int(w), float(m)) for w, m in alone]
    finally:
        numba.set_num_threads(threads)


def test_compiled_fold_check_equals_the_models_numpy_check():
    """The compiled fold check equals the model's numpy one, element by element.

    ``curved_inversion`` (grad u at the corners, means at the mid-edge nodes) against
    ``P2TissueModel.inverted_elements`` (the gradients at all 6 nodes, numpy determinants), on
    fields from near-rigid to folding many elements.
    """
    from needle_planner.core.insertion_fast import curved_inversion

    sim = large(simulator(make_scene(mesh__element="p2")))
    km, model = sim.kernel_mesh, sim.model
    rows = np.arange(km.nodes.shape[0], dtype=np.int64)
    rng = np.random.default_rng(8)
    shares = []
    for scale in (1e-5, 3e-4, 1e-3, 3e-3):
        u = rng.normal(scale=scale, size=model.n_dofs)
        u[model.fixed_dofs] = 0.0
        want = model.inverted_elements(u)
        got = np.array([curved_inversion(km, u, rows, np.array([e]))
                        for e in range(km.fe_elements.shape[0])])
        np.testing.assert_array_equal(got, want)
        assert curved_inversion(km, u, rows, np.arange(got.size)) == want.any()
        shares.append(want.mean())
    assert shares[0] == 0.0 and 0.0 < shares[1] < shares[-1]


def test_the_fold_checks_positive_bernstein_shortcut_never_changes_a_verdict():
    """Skipping the exact minimum where the Bernstein coefficients are clearly positive.

    ``_bernstein_positive`` is True only where the exact minimum
    (``quadratic_min_on_triangle``) is > 0, on quadratics from far from a fold to just past
    one (minima of both signs within 1e-12 of zero), scaled from 1e-6 to 1e6; it is True on
    most near-rigid elements (what the shortcut saves) and False with a NaN.
    """
    from needle_planner.core.elements import quadratic_min_on_triangle
    from needle_planner.core.insertion_fast import _bernstein_positive

    rng = np.random.default_rng(16)
    taken = 0
    for spread in (1e-3, 0.1, 0.5, 1.0, 2.0):
        for scale in (1e-6, 1.0, 1e6):
            v = scale * (1.0 + spread * rng.standard_normal((4000, 6)))
            for row in v:
                exact = quadratic_min_on_triangle(row)
                # the same shape shifted so its minimum sits a hair above or below zero
                for shifted in (row, row - exact + 1e-12 * scale, row - exact - 1e-12 * scale):
                    fast = _bernstein_positive(shifted)
                    assert not fast or quadratic_min_on_triangle(shifted) > 0.0
                    taken += fast
    assert taken > 10_000
    assert _bernstein_positive(np.ones(6))
    assert not _bernstein_positive(np.array([1.0, 1.0, 1.0, np.nan, 1.0, 1.0]))


def test_the_runaway_checks_largest_displacement_is_every_nodes_hypot_maximum():
    """The runaway check's hypot of the nodes near the largest squared norm: exact.

    The same ``(reason, umax)`` to the last bit as the hypot of every node
    (``_runaway_every_node``), with ties, subnormal and huge values, rows without a node, NaN
    and infinity.
    """
    from needle_planner.core.insertion_fast import _runaway_every_node, runaway_reason

    rng = np.random.default_rng(17)
    n = 500
    rows = np.arange(n, dtype=np.int64)
    rows[::7] = -1
    cases = []
    for scale in (1e-300, 1e-160, 1e-3, 1.0, 1e150, 1e200):
        cases.append(scale * rng.standard_normal(2 * n))
    tie = rng.standard_normal(2 * n)
    tie[10:20] = [3.0, 4.0, 4.0, 3.0, -3.0, 4.0, 5.0, 0.0, 0.0, -5.0]  # |u| = 5 five times
    cases.append(tie)
    near = np.empty(2 * n)  # displacements a few ulps apart: squares and hypots near ties
    near[0::2] = 0.1 + np.spacing(0.1) * rng.integers(0, 4, n)
    near[1::2] = 1e-9 * rng.random(n)
    cases.append(near)
    for bad in (np.nan, np.inf, -np.inf):
        for where in (0, 3, 2 * n - 1):
            u = rng.standard_normal(2 * n)
            u[where] = bad
            cases.append(u)
    nan_then_inf = rng.standard_normal(2 * n)
    nan_then_inf[2], nan_then_inf[40] = np.nan, np.inf
    cases += [nan_then_inf, np.zeros(2 * n)]
    for u in cases:
        for scale in (1e-3, 1e300):
            got, want = runaway_reason(u, rows, scale), _runaway_every_node(u, rows, scale)
            assert got[0] == want[0]
            assert np.array_equal(np.float64(got[1]), np.float64(want[1]), equal_nan=True)
            assert np.float64(got[1]).tobytes() == np.float64(want[1]).tobytes()


def test_strictly_lower_keeps_the_entries_below_the_diagonal_in_their_order():
    """The factor's copy: every entry below the diagonal, in its column's order, none else."""
    import scipy.sparse as sp

    from needle_planner.core.sparse_inverse import strictly_lower

    n = 400
    low = (sp.tril(sp.random(n, n, density=0.03, random_state=2), format="csc")
           + sp.eye(n, format="csc")).tocsc()
    ptr, idx, val = strictly_lower(low)
    cols = np.repeat(np.arange(n), np.diff(low.indptr))
    keep = low.indices > cols
    np.testing.assert_array_equal(idx, low.indices[keep])
    np.testing.assert_array_equal(val, low.data[keep])
    np.testing.assert_array_equal(np.diff(ptr), np.bincount(cols[keep], minlength=n))


def test_a_run_reads_its_own_corridors_rows_not_the_whole_store(monkeypatch):
    """Beside a store filled by other plans, a compiled run works on the rows it asked for.

    Its kernel gets fewer rows than the store holds, and the result is a fresh simulator's
    to the last bit (path, displacement, largest displacement, tip force history).
    """
    from needle_planner.core import insertion

    scene = fidelity.scene_at_level(load_scene(find_scene("prostate_biopsy_axial")), "accurate")
    ins = scene.insertion
    others = [InsertionPlan(ins.y_min + f * (ins.y_max - ins.y_min), th, bevel, ins.d_max)
              for f, th, bevel in ((0.1, 0.3, "right"), (0.9, -0.3, "left"), (0.3, 0.1, "left"))]
    plan = InsertionPlan(0.5 * (ins.y_min + ins.y_max), 0.0, "right", 0.8 * ins.d_max)
    ref = NeedleSimulator.from_scene(scene, integrator="quasi_static").simulate(plan)
    sim = NeedleSimulator.from_scene(scene, integrator="quasi_static")
    for other in others:
        sim.simulate(other)
    kernel = insertion.run_quasi_static
    calls = []

    def spy(km, params, start, store, slots, n_rows, *rest):
        calls.append((n_rows, 2 * sim._cnodes.size))
        return kernel(km, params, start, store, slots, n_rows, *rest)

    monkeypatch.setattr(insertion, "run_quasi_static", spy)
    out = sim.simulate(plan)
    assert calls and all(0 < used < 0.6 * held for used, held in calls)
    assert out.status is ref.status and out.cuts == ref.cuts
    for name in ("path", "s", "displacement", "tip_force"):
        assert np.array_equal(getattr(out, name), getattr(ref, name)), name
    assert out.max_displacement == ref.max_displacement


def test_a_runs_result_does_not_depend_on_the_runs_before_it():
    """The same plan on the same model gives the same numbers, whatever was simulated first."""
    scene = fidelity.scene_at_level(load_scene(find_scene("prostate_biopsy_axial")), "accurate")
    ins = scene.insertion
    first = InsertionPlan(ins.y_min + 0.3 * (ins.y_max - ins.y_min), 0.05, "right",
                          0.8 * ins.d_max)
    second = InsertionPlan(0.5 * (ins.y_min + ins.y_max), 0.0, "left", ins.d_max)
    ref = NeedleSimulator.from_scene(scene, integrator="quasi_static").simulate(second)
    sim = NeedleSimulator.from_scene(scene, integrator="quasi_static")
    sim.simulate(first)
    out = sim.simulate(second)
    assert out.status is ref.status and out.cuts == ref.cuts
    np.testing.assert_allclose(out.path, ref.path, rtol=0, atol=1e-12)  # the same run ...
    assert np.array_equal(out.path, ref.path)  # ... to the last bit
