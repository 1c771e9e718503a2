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
    target = rng.normal(scale=1e-4, size=J)
    up_t = rng.normal(scale=1e-4, size=J)
    uf = rng.normal(scale=1e-5, size=(J, 2))
    args = (S, C, D, target, up_t, uf, True, 3e-4, 1e-4, 1.0, 0.01, 0.05, 0.05, 0.2, 20)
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
    target = np.full(J, 1e-4)
    up_t = np.zeros(J)
    uf = np.zeros((J, 2))
    push = 2e-4
    f, u_pts, contact, cut = solve_frame_forces_py(
        S, C, D, slipping, target, up_t, uf, True, push, 0.0, 1.0, 0.01, 0.05, 1e3, 1e9, 20)
    ut = np.einsum("ja,ja->j", D, u_pts)
    assert contact and not cut
    # the tip sits at its push and every stuck node at its target
    assert ut[0] == pytest.approx(push, rel=1e-10)
    np.testing.assert_allclose(ut[1:][~slipping[1:]], 1e-4, rtol=1e-10)
    # with a small static limit the overloaded nodes slip and carry the viscous force only
    slipping = np.zeros(J, dtype=bool)
    f2, u2, _, _ = solve_frame_forces_py(
        S, C, D, slipping, target, up_t, uf, True, push, 0.0, 1.0, 0.01, 0.05,
        0.5 * np.abs(f[1:]).min(), 1e9, 20)
    assert slipping[1:].all()
    ut2 = np.einsum("ja,ja->j", D, u2)
    np.testing.assert_allclose(f2[1:], 1.0 * (0.05 - (ut2[1:] - up_t[1:]) / 0.01), rtol=1e-9)


def test_cut_is_found_at_the_threshold_by_linearity():
    rng = np.random.default_rng(3)
    J = 3
    S, C, D = random_system(rng, J)
    args = dict(target=np.zeros(J), up_t=np.zeros(J), uf=np.zeros((J, 2)))
    f_full, *_ = solve_frame_forces_py(S, C, D, np.zeros(J, bool), args["target"],
                                       args["up_t"], args["uf"], True, 1e-3, 0.0, 1.0,
                                       0.01, 0.05, 1e9, 1e9, 20)
    thr = 0.3 * f_full[0]
    f, u_pts, contact, cut = solve_frame_forces_py(
        S, C, D, np.zeros(J, bool), args["target"], args["up_t"], args["uf"], True, 1e-3, 0.0,
        1.0, 0.01, 0.05, 1e9, thr, 20)
    assert cut and contact
    assert f[0] == pytest.approx(thr, rel=1e-12)
    # the state at the threshold is the full-push state scaled (zero base, zero targets)
    np.testing.assert_allclose(f, 0.3 * f_full, rtol=1e-10)
