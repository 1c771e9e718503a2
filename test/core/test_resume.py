"""A compiled run resumed from a kept run's state is the run from the entry, bit for bit.

``NeedleSimulator`` keeps the kernel's state at the start of each of a run's last frames
(``insertion.RESUME_STEPS`` cut steps); a later run of the same plan to a depth there goes on
from the state at the start of its own last frame (``NeedleSimulator._resumed``). Every
number of its result must be the one a simulator that never ran before gives.
"""

from __future__ import annotations

import dataclasses

import pytest
from insertion_scenes import assert_same_result, make_scene, simulator

from needle_planner.core import insertion
from needle_planner.core.paths import InsertionPlan

#: (scene changes, plan, whether the compliance is dense) of the resumed runs
CASES = {
    "large model, friction": ({}, InsertionPlan(0.001, 0.05, "left", 0.045), False),
    "large model, slipping shaft": ({"needle__slip_force": 0.3,
                                     "needle__kinetic_friction": 0.0},
                                    InsertionPlan(-0.002, -0.04, "right", 0.04), False),
    "large model, P2, a bevel flip": ({"mesh__element": "p2"},
                                      InsertionPlan(0.0, 0.02, "right", 0.045, (0.02,)), False),
    "dense model": ({}, InsertionPlan(0.0, -0.03, "right", 0.045), True),
}


def _sim(changes: dict, dense: bool):
    sim = simulator(make_scene(**changes))
    if not dense:
        sim.dense_max_dofs = 10  # columns on demand, on each run's rows
    return sim


def _plan(plan: InsertionPlan, depth: float) -> InsertionPlan:
    return dataclasses.replace(plan, depth=depth)


@pytest.mark.parametrize("name", list(CASES))
def test_a_resumed_run_is_the_run_from_the_entry(name):
    changes, plan, dense = CASES[name]
    sim = _sim(changes, dense)
    assert (sim.dense_compliance() is not None) == dense
    sim.simulate(plan)
    step = float(sim.needle.cut_step)
    for back in (0.3 * step, 2.5 * step, 7.0 * step, 1e-9):
        shorter = _plan(plan, plan.d - back)
        before = sim.resumed_runs
        got = sim.simulate(shorter)
        assert sim.resumed_runs == before + 1, back
        assert sim.last_passes == 1
        fresh = _sim(changes, dense)
        assert_same_result(got, fresh.simulate(shorter))
        assert fresh.resumed_runs == 0
    assert got.status.value == "completed" and got.cuts > 10


def test_a_run_resumes_only_where_a_kept_state_serves():
    changes, plan, dense = CASES["large model, friction"]
    sim = _sim(changes, dense)
    sim.simulate(plan)
    step = max(float(sim.needle.cut_step), sim.needle.insertion_speed * sim.integrator.time_step)
    far = _plan(plan, plan.d - (insertion.RESUME_STEPS + 2) * step)  # before the kept frames
    deeper = _plan(plan, plan.d + 3.0 * step)  # past the run
    other = dataclasses.replace(plan, y0=plan.y0 + 1e-4)  # another start
    for p in (far, deeper, other):
        got = sim.simulate(p)
        assert sim.resumed_runs == 0
        assert_same_result(got, _sim(changes, dense).simulate(p))
    # forgotten states serve no run
    sim.forget_runs()
    sim.simulate(_plan(plan, plan.d + step))
    assert sim.resumed_runs == 0
    # the deeper run's state serves the plan's depth
    sim.simulate(plan)
    assert sim.resumed_runs == 1
    # a compacted row store moves the kept runs' columns: their states no longer serve
    sim._keep_rows(sim._cnodes[::-1].copy())
    sim.simulate(_plan(plan, plan.d - step))
    assert sim.resumed_runs == 1
    # a state serves again once a run on the compacted store kept its own
    sim.simulate(_plan(plan, plan.d + step))
    got = sim.simulate(_plan(plan, plan.d - 2.0 * step))
    assert sim.resumed_runs == 2
    assert_same_result(got, _sim(changes, dense).simulate(_plan(plan, plan.d - 2.0 * step)))


def test_the_kept_states_stay_within_their_memory_cap(monkeypatch):
    changes, plan, dense = CASES["large model, friction"]
    sim = _sim(changes, dense)
    sim.simulate(plan)
    one = sum(r.nbytes for runs in sim._resumables.values() for r in runs)
    assert one > 0
    monkeypatch.setattr(insertion, "RESUME_BYTES", int(2.5 * one))
    for k in range(1, 5):
        sim.simulate(dataclasses.replace(plan, y0=plan.y0 + 1e-4 * k))
        held = sum(r.nbytes for runs in sim._resumables.values() for r in runs)
        assert held <= insertion.RESUME_BYTES
    # the last runs are the ones kept
    kept = [r for runs in sim._resumables.values() for r in runs]
    assert len(kept) == 2


def test_a_state_s_fields_are_its_own_or_shared():
    """The kept states' size rule counts every array of a state once (its own or shared)."""
    from needle_planner.core import insertion_fast as f

    own, shared = set(f.RESUME_OWN_FIELDS), set(f.RESUME_SHARED_FIELDS)
    assert not own & shared
    assert own | shared | {"frame"} == set(f.KernelResume._fields)


def test_kept_states_are_read_through_the_compiled_accessors():
    """A kept run's states, counted and read by the compiled (disk-cached) accessors.

    (``numba.typed.List``'s own methods called from Python compile in every process: its
    ``__getitem__`` took 1.1-1.3 s of a process's first kept run.)
    """
    from needle_planner.core import insertion_fast as f

    changes, plan, dense = CASES["large model, friction"]
    sim = _sim(changes, dense)
    sim.simulate(plan)
    (run,) = [r for runs in sim._resumables.values() for r in runs]
    assert run.count == f.snapshot_count(run.states) == len(run.states) > 1
    for i in (0, run.count - 1):
        assert f.snapshot_at(run.states, i).frame == run.first + i == run.states[i].frame
    assert f.snapshot_count(f.snapshot_list()) == 0
