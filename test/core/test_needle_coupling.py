"""The condensed needle force system: numba kernel vs its plain twin, and its physics."""

from __future__ import annotations

import numpy as np
import pytest

from needle_planner.core.needle_coupling import solve_frame_forces, solve_frame_forces_py


def random_system(rng, J):
    """A symmetric positive definite point-response system with J points."""
    A = rng.normal(size=(2 * J, 2 * J))
    C = 1e-3 * (A @ A.T / (2 * J) + np.eye(2 * J))  # [m/N]
    D = rng.normal(size=(J, 2))
    D /= np.hypot(D[:, 0], D[:, 1])[:, None]
    blocks = C.reshape(J, 2, J, 2)
    S = np.einsum("ja,jakb,kb->jk", D, blocks, D)
    return S, C, D


@pytest.mark.parametrize("seed", range(6))
def test_numba_kernel_matches_plain_twin(seed):
    rng = np.random.default_rng(seed)
    J = 1 + seed * 3
    S, C, D = random_system(rng, J)
    slipping = rng.random(J) < 0.4
    start = rng.normal(scale=1e-4, size=J)
    uf = rng.normal(scale=1e-5, size=(J, 2))
    args = (S, C, D, start, uf, -2e-4, 1e-4, 0.05, 0.05, 0.2, 20, 1e-12)
    s1, s2 = slipping.copy(), slipping.copy()
    out_nb = solve_frame_forces(*args[:3], s1, *args[3:])
    out_py = solve_frame_forces_py(*args[:3], s2, *args[3:])
    np.testing.assert_allclose(out_nb[0], out_py[0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out_nb[1], out_py[1], rtol=1e-12, atol=1e-18)
    assert out_nb[2:] == out_py[2:]
    np.testing.assert_array_equal(s1, s2)


def test_constraints_hold_and_friction_limits():
    rng = np.random.default_rng(7)
    J = 5
    S, C, D = random_system(rng, J)
    slipping = np.zeros(J, dtype=bool)
    # every point starts at rest, the needle advances 1e-4 m, the tip 1e-4 m into the
    # channel end: stuck nodes must move 1e-4 m, the tip push
    start, advance = np.zeros(J), 1e-4
    target = start + advance
    uf = np.zeros((J, 2))
    push = 2e-4
    f, u_pts, contact, cut, used = solve_frame_forces_py(
        S, C, D, slipping, start, uf, advance - push, advance, 0.05, 1e3, 1e9, 20, 1e-12)
    assert used == advance
    ut = np.einsum("ja,ja->j", D, u_pts)
    assert contact and not cut
    # the tip sits at its push and every stuck node at its target
    assert ut[0] == pytest.approx(push, rel=1e-10)
    np.testing.assert_allclose(ut[1:][~slipping[1:]], 1e-4, rtol=1e-10)
    # with a small static limit nodes slip; a slipping node carries exactly the kinetic force
    # along its slip (Coulomb), a stuck one holds its target with at most the static limit or
    # was stuck back by a slip that would have reversed
    limit = 0.5 * np.abs(f[1:]).min()
    fk = 0.3 * limit
    slipping = np.zeros(J, dtype=bool)
    f2, u2, _, _, _ = solve_frame_forces_py(
        S, C, D, slipping, start, uf, advance - push, advance, fk, limit, 1e9, 20, 1e-12)
    assert slipping[1:].all()
    ut2 = np.einsum("ja,ja->j", D, u2)
    slip = target - ut2
    for j in range(1, J):
        if slipping[j]:
            assert abs(f2[j]) == pytest.approx(fk, rel=1e-12)
            assert np.sign(f2[j]) * slip[j] >= 0.0  # the force opposes the needle's slip
        else:
            assert ut2[j] == pytest.approx(target[j], rel=1e-9)
    assert ut2[0] == pytest.approx(push, rel=1e-10)


def two_point_system(s00=2e-3, s01=1e-3, s11=3e-3):
    """Tip and one shaft node, both along z: the scalar coupling is the 2x2 ``S``."""
    S = np.array([[s00, s01], [s01, s11]])
    C = np.zeros((4, 4))
    C[1::2, 1::2] = S
    D = np.array([[0.0, 1.0], [0.0, 1.0]])
    return S, C, D


def test_coulomb_slip_carries_the_kinetic_force_analytically():
    S, C, D = two_point_system()
    push, target, fk, fs = 4e-4, 1e-4, 0.01, 0.02
    slipping = np.zeros(2, dtype=bool)
    # both start at rest; the needle advances ``target``; the tip is pushed to ``push``
    f, u, contact, _, _ = solve_frame_forces_py(S, C, D, slipping, np.zeros(2),
                                                np.zeros((2, 2)), target - push, target, fk,
                                                fs, 1e9, 20, 1e-12)
    # stuck, the node would need (target - S10 f0) / S11 with f0 from the tip row: solve it
    f_stuck = np.linalg.solve(S, [push, target])
    assert f_stuck[1] < -fs  # the tip's push drags the tissue past the node: it must slip
    assert slipping[1] and contact
    # slipping backwards with the kinetic force: f1 = -fk, the tip row gives f0
    assert f[1] == pytest.approx(-fk, rel=1e-14)
    assert f[0] == pytest.approx((push + S[0, 1] * fk) / S[0, 0], rel=1e-12)
    assert u[1, 1] == pytest.approx(S[1, 0] * f[0] + S[1, 1] * f[1], rel=1e-12)
    assert u[1, 1] > target  # the tissue overtook the needle: the slip opposes the force


def test_a_slip_that_would_reverse_sticks():
    S, C, D = two_point_system()
    # slipping at the start of the frame, forward force fk; the tip's push moves the tissue
    # at the node beyond the needle's own advance: the slip would reverse, so the node sticks
    push, target, fk = 4e-4, 1e-4, 0.05
    slipping = np.array([False, True])
    f, u, _, _, _ = solve_frame_forces_py(S, C, D, slipping, np.zeros(2), np.zeros((2, 2)),
                                          target - push, target, fk, 1e3, 1e9, 20, 1e-12)
    assert not slipping[1]
    assert u[1, 1] == pytest.approx(target, rel=1e-12)
    np.testing.assert_allclose(f, np.linalg.solve(S, [push, target]), rtol=1e-12)
    # the same node slips on when the needle outruns the tissue under the kinetic force
    slipping = np.array([False, True])
    big = 1e-3
    # the node starts ``big - target`` ahead, so the needle's advance ``target`` takes it to
    # ``big`` (and the tip to ``push``, as before)
    f, u, _, _, _ = solve_frame_forces_py(S, C, D, slipping, np.array([0.0, big - target]),
                                          np.zeros((2, 2)), target - push, target, fk, 1e3,
                                          1e9, 20, 1e-12)
    assert slipping[1] and f[1] == pytest.approx(fk, rel=1e-14)
    assert big - u[1, 1] > 0.0


def test_cut_is_found_at_the_threshold_by_linearity():
    rng = np.random.default_rng(3)
    J = 3
    S, C, D = random_system(rng, J)
    start, uf, advance = np.zeros(J), np.zeros((J, 2)), 1e-3
    # the tip touches at the start (zero gap): the tip and every stuck node move with the
    # needle, so every force is proportional to the advance
    f_full, *_ = solve_frame_forces_py(S, C, D, np.zeros(J, bool), start, uf, 0.0, advance,
                                       0.05, 1e9, 1e9, 20, 1e-12)
    thr = 0.3 * f_full[0]
    f, u_pts, contact, cut, used = solve_frame_forces_py(
        S, C, D, np.zeros(J, bool), start, uf, 0.0, advance, 0.05, 1e9, thr, 20, 1e-12)
    assert cut and contact
    assert f[0] == pytest.approx(thr, rel=1e-12)
    # the state at the threshold is the full-advance state scaled, reached after 0.3 of the
    # advance (the shaft moved with the needle until the cut, not by the whole frame)
    np.testing.assert_allclose(f, 0.3 * f_full, rtol=1e-10)
    assert used == pytest.approx(0.3 * advance, rel=1e-10)


def test_cut_with_friction_events_before_it_is_the_increment_to_the_cut():
    """Nodes that slip before the tip cuts: the cut state is the solve of its own advance."""
    rng = np.random.default_rng(11)
    J = 6
    S, C, D = random_system(rng, J)
    # f_k = f_s (the shipped scenes): the tip force is continuous in the advance
    start, uf, advance, fk, fs = np.zeros(J), np.zeros((J, 2)), 1e-3, 0.3, 0.3
    f_full, *_ = solve_frame_forces_py(S, C, D, np.zeros(J, bool), start, uf, 0.0, advance,
                                       fk, fs, 1e9, 20, 1e-12)
    thr = 0.6 * f_full[0]
    slipping = np.zeros(J, bool)
    f, u_pts, contact, cut, used = solve_frame_forces_py(
        S, C, D, slipping, start, uf, 0.0, advance, fk, fs, thr, 20, 1e-12)
    assert cut and contact and 0.0 < used < advance
    assert slipping[1:].any() and not slipping[1:].all()  # friction events before the cut
    assert f[0] == pytest.approx(thr, rel=1e-9)
    # the same advance solved directly (no threshold) gives the same forces and states
    direct = np.zeros(J, bool)
    f_d, u_d, _, cut_d, used_d = solve_frame_forces_py(
        S, C, D, direct, start, uf, 0.0, used, fk, fs, 1e9, 20, 1e-12)
    assert not cut_d and used_d == used
    np.testing.assert_allclose(f, f_d, rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(slipping, direct)
    # every node within the static limit, the slipping ones at the kinetic force
    assert np.all(np.abs(f[1:]) <= fs * (1 + 1e-9))
    np.testing.assert_allclose(np.abs(f[1:][slipping[1:]]), fk, rtol=1e-12)
