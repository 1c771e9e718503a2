"""Time integration of the tissue model: explicit (symplectic Euler), implicit Euler, quasi-static.

All three advance a :class:`TissueState` by one frame of duration ``time_step`` [s] under a nodal
force held constant over the frame, through one interface (:class:`Integrator`). The equation of
motion over the free DOFs is ``M a + C v + K u = f`` with lumped M and Rayleigh damping
``C = alpha M + beta K``. Every integrator is linear in ``(state, force)``, which gives the
contract the needle simulation relies on::

    step(s, f) == free_step(s) + response(f[:, None])   (u and v, to round-off)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numba
import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from needle_planner.core.errors import InvalidRequestError, ModelTooLargeError
from needle_planner.core.fem import P2TissueModel, TissueModel, as_finite_float, spd_splu

logger = logging.getLogger(__name__)

IntegratorKind = Literal["explicit", "implicit", "quasi_static"]
KINDS: tuple[str, ...] = ("explicit", "implicit", "quasi_static")


#: Shortest accepted frame [s]: a needle frame lasts milliseconds; below a nanosecond the
#: reported velocities ``du / h`` can overflow (5e-324 s gave infinite ones, session 19)
MIN_TIME_STEP = 1e-9


@dataclass(frozen=True)
class TissueState:
    """Tissue displacement and velocity, full-length (2n) arrays; fixed DOFs are zero."""

    u: np.ndarray  # (2n,) nodal displacement [m]
    v: np.ndarray  # (2n,) nodal velocity [m/s]
    t: float = 0.0  # time [s]


class Integrator(Protocol):
    """One frame of tissue motion under a force held constant over the frame."""

    kind: str
    time_step: float
    substeps: int

    def initial_state(self) -> TissueState:
        """The tissue at rest (``u = v = 0``, ``t = 0``)."""
        ...

    def step(self, state: TissueState, force: np.ndarray) -> TissueState:
        """Advance one frame under ``force`` (2n,) [N] held constant over the frame."""
        ...

    def free_step(self, state: TissueState) -> TissueState:
        """Advance one frame with zero external force."""
        ...

    def response(self, force_columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(du, dv), each (2n, k): state after one frame from rest under each force column."""
        ...


def _check_force(model: TissueModel, force: np.ndarray, key: str = "force") -> np.ndarray:
    f = np.asarray(force, dtype=np.float64)
    if f.ndim not in (1, 2) or f.shape[0] != model.n_dofs:
        raise InvalidRequestError(key, f.shape, f"force must have leading size {model.n_dofs}")
    if not np.all(np.isfinite(f)):
        raise InvalidRequestError(key, "non-finite", "force must be finite [N]")
    return f


class _Base:
    kind: str = ""

    def __init__(self, model: TissueModel, time_step: float):
        h = as_finite_float(time_step, "simulation.time_step", InvalidRequestError)
        if not h >= MIN_TIME_STEP:
            raise InvalidRequestError("simulation.time_step", time_step,
                                      f"time step must be a finite number >= "
                                      f"{MIN_TIME_STEP:g} [s]")
        self.model = model
        self.time_step = h
        self.substeps = 1

    def initial_state(self) -> TissueState:
        """The tissue at rest: ``u = v = 0`` at ``t = 0``."""
        n = self.model.n_dofs
        return TissueState(np.zeros(n), np.zeros(n), 0.0)

    def free_step(self, state: TissueState) -> TissueState:
        """One frame with zero external force."""
        return self.step(state, np.zeros(self.model.n_dofs))

    def _free(self, state: TissueState):
        m = self.model
        return m.restrict(state.u), m.restrict(state.v)

    def _state(self, uf, vf, t: float) -> TissueState:
        return TissueState(self.model.expand(uf), self.model.expand(vf), t)


# ----------------------------------------------------------------------------- explicit


@dataclass(frozen=True)
class StabilityReport:
    """Stability limit of the explicit integrator and the sub-steps chosen for one frame."""

    omega_max_bound: float  # max over elements of sqrt(lambda_max(K_e, M_e)) >= omega_max [rad/s]
    omega_max_exact: float  # largest eigenfrequency of (K_ff, M_ff) by eigsh (nan if skipped)
    omega_max_used: float  # the one the limit is computed from [rad/s]
    dt_critical: float  # damped symplectic Euler limit for omega_max_used [s]
    safety: float  # fraction of dt_critical allowed
    time_step: float  # requested frame duration h [s]
    substeps: int  # ceil(h / (safety * dt_critical))
    substep: float  # h / substeps [s]


def symplectic_euler_dt_critical(omega: float, alpha: float, beta: float) -> float:
    """Largest stable step [s] of damped symplectic Euler for a mode of frequency ``omega``.

    For ``v' = v + dt (-omega^2 u - c v)``, ``u' = u + dt v'`` with ``c = alpha + beta omega^2``
    the amplification matrix has ``det = 1 - c dt`` and ``trace = 2 - c dt - omega^2 dt^2``;
    the Jury conditions give ``omega^2 dt^2 + 2 c dt < 4``, i.e.
    ``dt < (sqrt(c^2 + 4 omega^2) - c) / omega^2`` (= 2 / omega undamped). The bound decreases
    with omega, so the highest frequency decides.
    """
    if omega <= 0.0:
        return math.inf
    c = alpha + beta * omega * omega
    # (sqrt(c^2 + 4 w^2) - c) / w^2 written without cancellation:
    return 4.0 / (math.sqrt(c * c + 4.0 * omega * omega) + c)


def element_frequency_bound(model: TissueModel) -> float:
    """Upper bound of the highest eigenfrequency [rad/s] of the lumped-mass model.

    The max over deformable elements of the element generalized eigenvalue of (K_e, M_e) with
    the lumped element mass bounds the global one (Irons-Treharne). A P2 model uses its HRZ
    element masses (:meth:`~needle_planner.core.fem.P2TissueModel.element_frequency_bound`).
    """
    if isinstance(model, P2TissueModel):
        return model.element_frequency_bound()
    act = model.active_elements
    rho = model.mesh.density[act]
    m_node = rho * model.area[act] * model.thickness / 3.0
    lam = np.linalg.eigvalsh(model.element_matrices)[:, -1] / m_node
    return float(np.sqrt(max(lam.max(), 0.0)))


def exact_max_frequency(model: TissueModel) -> float:
    """Largest eigenfrequency [rad/s] of ``K_ff x = omega^2 M_ff x`` by ``eigsh``.

    Returns nan if ARPACK does not converge (the caller then uses the element bound).
    """
    s = 1.0 / np.sqrt(model.mass_free)
    a = scipy.sparse.diags(s) @ model.K_ff @ scipy.sparse.diags(s)
    if a.shape[0] <= 2:
        return float(np.sqrt(max(np.linalg.eigvalsh(a.toarray()).max(), 0.0)))
    try:
        lam = scipy.sparse.linalg.eigsh(a, k=1, which="LA", return_eigenvectors=False,
                                        tol=1e-8)
    except scipy.sparse.linalg.ArpackNoConvergence:
        logger.warning("eigsh did not converge; using the element frequency bound")
        return math.nan
    return float(np.sqrt(max(lam[0], 0.0)))


@numba.njit(cache=True)
def _symplectic_substeps_kernel(indptr, indices, data, inv_mass, alpha, beta, dt, nsub,
                                u, v, f):  # pragma: no cover - compiled
    """In place, ``nsub`` sub-steps of damped symplectic Euler on (f, k) blocks u, v, f.

    ``a = M^-1 (f - K (u + beta v)) - alpha v``; ``v += dt a``; ``u += dt v``.
    """
    nrow, k = u.shape
    w = np.empty((nrow, k))
    for _ in range(nsub):
        # w = K (u + beta v) from the old state, then update v, then u.
        for i in range(nrow):
            for c in range(k):
                w[i, c] = 0.0
            for p in range(indptr[i], indptr[i + 1]):
                j = indices[p]
                kij = data[p]
                for c in range(k):
                    w[i, c] += kij * (u[j, c] + beta * v[j, c])
        for i in range(nrow):
            for c in range(k):
                v[i, c] += dt * (inv_mass[i] * (f[i, c] - w[i, c]) - alpha * v[i, c])
                u[i, c] += dt * v[i, c]
    return u, v


def symplectic_substeps_numpy(k_ff, inv_mass, alpha, beta, dt, nsub, u, v, f):
    """Plain numpy/scipy twin of the numba sub-step kernel (returns new arrays)."""
    u = np.array(u, dtype=np.float64)
    v = np.array(v, dtype=np.float64)
    im = inv_mass if u.ndim == 1 else inv_mass[:, None]
    for _ in range(nsub):
        v = v + dt * (im * (f - k_ff @ (u + beta * v)) - alpha * v)
        u = u + dt * v
    return u, v


class SymplecticEuler(_Base):
    """Explicit semi-implicit (symplectic) Euler with automatic sub-steps (the paper's choice).

    The frame ``h`` is split into ``substeps`` equal sub-steps below ``safety`` times the damped
    stability limit of the highest eigenfrequency; see :attr:`stability`.
    """

    kind = "explicit"

    def __init__(self, model: TissueModel, time_step: float, *, explicit_safety: float = 0.9,
                 max_substeps: int = 20000, eigenvalue: Literal["exact", "bound"] = "exact",
                 backend: Literal["numba", "numpy"] = "numba"):
        super().__init__(model, time_step)
        safety = as_finite_float(explicit_safety, "simulation.explicit_safety",
                                 InvalidRequestError)
        if not 0.0 < safety <= 1.0:
            raise InvalidRequestError("simulation.explicit_safety", explicit_safety,
                                      "safety factor must lie in (0, 1]")
        max_sub = as_finite_float(max_substeps, "simulation.max_substeps", InvalidRequestError)
        if max_sub < 1 or max_sub != int(max_sub):
            raise InvalidRequestError("simulation.max_substeps", max_substeps,
                                      "must be an integer >= 1")
        max_sub = int(max_sub)
        if eigenvalue not in ("exact", "bound"):
            raise InvalidRequestError("eigenvalue", eigenvalue, "use 'exact' or 'bound'")
        bound = element_frequency_bound(model)
        exact = exact_max_frequency(model) if eigenvalue == "exact" else math.nan
        used = exact if eigenvalue == "exact" and np.isfinite(exact) else bound
        dt_crit = symplectic_euler_dt_critical(used, model.rayleigh_alpha, model.rayleigh_beta)
        ratio = self.time_step / dt_crit / safety  # no underflow for tiny safety factors
        needed = max(1, math.ceil(ratio)) if ratio <= max_sub else math.inf
        if needed > max_sub:
            raise ModelTooLargeError(
                "simulation.time_step", self.time_step,
                f"explicit integration needs {ratio:.4g} sub-steps per frame (stable sub-step "
                f"{dt_crit:.3e} s x safety {safety}, omega_max {used:.4g} rad/s) but "
                f"max_substeps is {max_sub}; use a shorter time step, the implicit or "
                "quasi_static integrator, or a coarser/softer mesh",
            )
        self.substeps = int(needed)
        self.substep = self.time_step / self.substeps
        self.stability = StabilityReport(bound, exact, used, dt_crit, safety,
                                         self.time_step, self.substeps, self.substep)
        self.backend = backend
        k = model.K_ff.tocsr()
        k.sort_indices()
        self._k = k
        self._inv_mass = 1.0 / model.mass_free
        logger.debug("explicit integrator: %s", self.stability)

    def advance(self, uf, vf, ff, nsub: int):
        """Run ``nsub`` sub-steps on free-DOF arrays (1-D or (f, k) blocks); returns new arrays."""
        m = self.model
        if self.backend == "numpy":
            return symplectic_substeps_numpy(self._k, self._inv_mass, m.rayleigh_alpha,
                                             m.rayleigh_beta, self.substep, nsub, uf, vf, ff)
        one_d = np.ndim(uf) == 1
        u2 = np.array(uf, dtype=np.float64, order="C", ndmin=2, copy=True)
        v2 = np.array(vf, dtype=np.float64, order="C", ndmin=2, copy=True)
        f2 = np.array(np.broadcast_to(ff, np.shape(uf)), dtype=np.float64, order="C", ndmin=2)
        if one_d:
            u2, v2, f2 = u2.T.copy(), v2.T.copy(), f2.T.copy()
        _symplectic_substeps_kernel(self._k.indptr, self._k.indices, self._k.data,
                                    self._inv_mass, m.rayleigh_alpha, m.rayleigh_beta,
                                    self.substep, int(nsub), u2, v2, f2)
        if one_d:
            return u2[:, 0], v2[:, 0]
        return u2, v2

    def modified_energy(self, uf, vf) -> float:
        """Symplectic-Euler modified energy [J] of free-DOF arrays u, v.

        ``0.5 v'Mv + 0.5 u'Ku - (dt/2) u'Kv`` with the sub-step dt; it is exactly conserved
        without damping and force, and it is positive definite below the stability limit.
        """
        ku = self._k @ uf
        return float(0.5 * np.sum(self._inv_mass ** -1 * vf * vf) + 0.5 * uf @ ku
                     - 0.5 * self.substep * vf @ ku)

    def step(self, state: TissueState, force: np.ndarray) -> TissueState:
        """One frame of ``substeps`` sub-steps under the constant ``force`` (2n,) [N]."""
        f = _check_force(self.model, force)
        uf, vf = self._free(state)
        uf, vf = self.advance(uf, vf, self.model.restrict(f), self.substeps)
        return self._state(uf, vf, state.t + self.time_step)

    def response(self, force_columns: np.ndarray):
        """(du, dv), each (2n, k): one frame from rest under each force column."""
        f = _check_force(self.model, force_columns, "force_columns")
        f = f.reshape(f.shape[0], -1)
        ff = self.model.restrict(f)
        z = np.zeros_like(ff)
        uf, vf = self.advance(z, z, ff, self.substeps)
        return self.model.expand(uf), self.model.expand(vf)


# ----------------------------------------------------------------------------- implicit


class ImplicitEuler(_Base):
    """Backward Euler: ``(M + h C + h^2 K) v' = M v + h (f - K u)``, ``u' = u + h v'``.

    Unconditionally stable; one ``splu`` factorization serves every step and response.
    """

    kind = "implicit"

    def __init__(self, model: TissueModel, time_step: float):
        super().__init__(model, time_step)
        h, a, b = self.time_step, model.rayleigh_alpha, model.rayleigh_beta
        mf = model.mass_free
        system = (scipy.sparse.diags((1.0 + h * a) * mf) + (h * b + h * h) * model.K_ff).tocsc()
        if not np.all(np.isfinite(system.data)):
            raise InvalidRequestError("simulation.time_step", h, "the implicit system "
                                      "overflows at this frame step [s]; use a physical one")
        try:
            self._lu = spd_splu(system)
        except RuntimeError as exc:  # exactly singular in floating point
            raise InvalidRequestError("simulation.time_step", h, "the implicit system is "
                                      f"singular in floating point at this step ({exc})") from exc
        self._mf = mf

    def _advance(self, uf, vf, ff):
        h = self.time_step
        mf = self._mf if uf.ndim == 1 else self._mf[:, None]
        rhs = mf * vf + h * (ff - self.model.K_ff @ uf)
        v_new = self._lu.solve(np.ascontiguousarray(rhs))
        return uf + h * v_new, v_new

    def step(self, state: TissueState, force: np.ndarray) -> TissueState:
        """One backward Euler frame under the constant ``force`` (2n,) [N]."""
        f = _check_force(self.model, force)
        uf, vf = self._free(state)
        uf, vf = self._advance(uf, vf, self.model.restrict(f))
        return self._state(uf, vf, state.t + self.time_step)

    def response(self, force_columns: np.ndarray):
        """(du, dv), each (2n, k): one frame from rest under each force column."""
        f = _check_force(self.model, force_columns, "force_columns")
        ff = self.model.restrict(f.reshape(f.shape[0], -1))
        v_new = self._lu.solve(np.ascontiguousarray(self.time_step * ff))
        return self.model.expand(self.time_step * v_new), self.model.expand(v_new)


# ----------------------------------------------------------------------------- quasi-static


class QuasiStatic(_Base):
    """Equilibrium every frame: ``u = K^-1 f``, ``v = (u - u_prev) / h``.

    The velocity is a finite difference for reporting; it does not feed back into the motion.
    Uses the model's cached static factorization.
    """

    kind = "quasi_static"

    def __init__(self, model: TissueModel, time_step: float):
        super().__init__(model, time_step)
        model.solve_static(np.zeros(model.n_dofs))  # factorize now, not in the first frame

    def step(self, state: TissueState, force: np.ndarray) -> TissueState:
        """Equilibrium under ``force`` (2n,) [N]."""
        f = _check_force(self.model, force)
        u = self.model.solve_static(f)
        return TissueState(u, (u - state.u) / self.time_step, state.t + self.time_step)

    def free_step(self, state: TissueState) -> TissueState:
        """Zero force: ``u = 0``, ``v = -u_prev / h``."""
        return TissueState(np.zeros_like(state.u), -state.u / self.time_step,
                           state.t + self.time_step)

    def response(self, force_columns: np.ndarray):
        """``(K^-1 F, K^-1 F / h)``, each (2n, k)."""
        f = _check_force(self.model, force_columns, "force_columns")
        du = self.model.solve_static(f.reshape(f.shape[0], -1))
        return du, du / self.time_step


def make_integrator(model: TissueModel, kind: str, time_step: float, *,
                    explicit_safety: float = 0.9, max_substeps: int = 20000,
                    eigenvalue: Literal["exact", "bound"] = "exact") -> Integrator:
    """Integrator of ``kind`` ("explicit" | "implicit" | "quasi_static") with frame ``time_step``.

    Parameters
    ----------
    model : TissueModel
    kind : str
    time_step : float
        Frame duration h [s].
    explicit_safety : float
        Fraction of the stability limit an explicit sub-step may use.
    max_substeps : int
        Largest explicit sub-step count accepted; more raises ModelTooLargeError.
    eigenvalue : {"exact", "bound"}
        Explicit only: stability limit from the eigsh frequency or the element bound.
    """
    if kind == "explicit":
        return SymplecticEuler(model, time_step, explicit_safety=explicit_safety,
                               max_substeps=max_substeps, eigenvalue=eigenvalue)
    if kind == "implicit":
        return ImplicitEuler(model, time_step)
    if kind == "quasi_static":
        return QuasiStatic(model, time_step)
    raise InvalidRequestError("simulation.integrator", kind, f"integrator must be one of {KINDS}")
