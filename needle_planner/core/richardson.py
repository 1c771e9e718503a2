"""Richardson arithmetic: observed order, extrapolated limit and error estimate.

The one implementation of the arithmetic the fidelity module's per-simulation error estimate
and the convergence study (``needle_planner.analysis.convergence``) share.

A discretized quantity behaves, in its asymptotic range, as ``x_h = L + C h^p`` with ``h`` the
discretization parameter, ``L`` the limit and ``p`` the order. Three solutions on grids refined
by a constant ``ratio`` (``h``, ``h / ratio``, ``h / ratio²``) give

* the observed order ``p = log(|x_mid − x_coarse| / |x_fine − x_mid|) / log(ratio)``,
* the extrapolated limit ``L ≈ x_fine + (x_fine − x_coarse') / (ratio^p − 1)`` from the last
  two solutions (``x_coarse'`` being the solution one refinement coarser than ``x_fine``),
* the estimated error of the finer of two solutions ``|x_fine − x_coarse'| / (ratio^p − 1)``.

Values are scalars or point arrays of shape ``(..., 2)`` (a tip, a path sampled at the same
stations); differences of point arrays are measured by :func:`distance`, the largest Euclidean
distance between corresponding points, in the unit of the values (metres in this project).

Guards (documented, tested):

* The order is ``nan`` when the differences do not shrink (``|x_fine − x_mid| ≥ |x_mid −
  x_coarse|``: not in the asymptotic range, or diverging), when they reverse direction (a
  negative inner product of the two difference vectors, e.g. a scalar oscillating about its
  limit), when every value is equal (undefined), or when a value is not finite; it is ``inf``
  when only the last difference is zero (converged to round-off at the finest level).
* :func:`extrapolate` with a non-finite or non-positive order returns ``x_fine`` unchanged (no
  trusted correction); :func:`error_estimate` then falls back to the last change
  ``|x_fine − x_coarse'|`` itself (the first-order estimate at ``ratio = 2``), which is
  conservative for every order ≥ 1 at that ratio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needle_planner.core.errors import NeedlePlannerError

#: default refinement ratio between successive discretizations (all parameters halved)
DEFAULT_RATIO = 2.0


def _as_values(name: str, value: float | np.ndarray) -> np.ndarray:
    """``value`` as a float array, refused by name if it is not numeric."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise NeedlePlannerError(name, value, "must be a number or an array of points") from exc
    return array


def _check_ratio(ratio: float) -> float:
    """``ratio`` as a float > 1, refused by name otherwise."""
    try:
        r = float(ratio)
    except (TypeError, ValueError) as exc:
        raise NeedlePlannerError("ratio", ratio, "must be a number > 1") from exc
    if not math.isfinite(r) or r <= 1.0:
        raise NeedlePlannerError("ratio", ratio, "must be a finite number > 1")
    return r


def _same_shape(values: dict[str, np.ndarray]) -> None:
    """Refuse arrays of differing shapes, naming the first that differs."""
    names = list(values)
    first = values[names[0]]
    for name in names[1:]:
        if values[name].shape != first.shape:
            raise NeedlePlannerError(
                name, values[name],
                f"must have the shape of {names[0]} {first.shape}, not {values[name].shape}")


def distance(a: float | np.ndarray, b: float | np.ndarray) -> float:
    """Size of the difference ``a − b``.

    Parameters
    ----------
    a, b : float or numpy.ndarray
        Two scalars (the absolute difference is returned), two points of shape ``(2,)`` (their
        Euclidean distance) or two point arrays of the same shape ``(..., 2)`` (the largest
        Euclidean distance between corresponding points).

    Returns
    -------
    float
        The distance in the unit of the values; ``nan`` if a value is not finite.
    """
    xa = _as_values("a", a)
    xb = _as_values("b", b)
    _same_shape({"a": xa, "b": xb})
    diff = xa - xb
    if not np.all(np.isfinite(diff)):
        return float("nan")
    if diff.ndim == 0:
        return float(abs(diff))
    if diff.size == 0:
        return 0.0
    return float(np.max(np.linalg.norm(diff, axis=-1)))


def observed_order(x_coarse: float | np.ndarray, x_mid: float | np.ndarray,
                   x_fine: float | np.ndarray, ratio: float = DEFAULT_RATIO) -> float:
    """Observed order of convergence from three successive discretizations.

    Parameters
    ----------
    x_coarse, x_mid, x_fine : float or numpy.ndarray
        The quantity at discretization parameters ``h``, ``h / ratio`` and ``h / ratio²``
        (scalars or point arrays of one shape).
    ratio : float, optional
        Refinement ratio between successive discretizations (> 1; default 2).

    Returns
    -------
    float
        ``log(|x_mid − x_coarse| / |x_fine − x_mid|) / log(ratio)``; ``nan`` when the
        differences do not shrink, reverse direction, are all zero or are not finite, ``inf``
        when only the last one is zero (see the module's guards).
    """
    r = _check_ratio(ratio)
    xc = _as_values("x_coarse", x_coarse)
    xm = _as_values("x_mid", x_mid)
    xf = _as_values("x_fine", x_fine)
    _same_shape({"x_coarse": xc, "x_mid": xm, "x_fine": xf})
    d1 = distance(xm, xc)
    d2 = distance(xf, xm)
    if not (math.isfinite(d1) and math.isfinite(d2)):
        return float("nan")
    if d1 == 0.0:
        return float("nan")
    if d2 == 0.0:
        return float("inf")
    if d2 >= d1:
        return float("nan")
    if float(np.vdot(xm - xc, xf - xm)) < 0.0:
        return float("nan")
    return math.log(d1 / d2) / math.log(r)


def _trusted(order: float) -> bool:
    """True if ``order`` is a usable (finite or infinite, positive) order."""
    return not math.isnan(order) and order > 0.0


def extrapolate(x_coarse: float | np.ndarray, x_fine: float | np.ndarray, order: float,
                ratio: float = DEFAULT_RATIO) -> float | np.ndarray:
    """Richardson-extrapolated limit from two successive discretizations.

    Parameters
    ----------
    x_coarse, x_fine : float or numpy.ndarray
        The quantity at discretization parameters ``h`` and ``h / ratio``.
    order : float
        Order of convergence (observed or formal). ``nan`` or ``≤ 0``: no correction.
    ratio : float, optional
        Refinement ratio (> 1; default 2).

    Returns
    -------
    float or numpy.ndarray
        ``x_fine + (x_fine − x_coarse) / (ratio^order − 1)`` (of the values' shape); ``x_fine``
        unchanged when the order is not trusted, or is ``inf``.
    """
    r = _check_ratio(ratio)
    xc = _as_values("x_coarse", x_coarse)
    xf = _as_values("x_fine", x_fine)
    _same_shape({"x_coarse": xc, "x_fine": xf})
    order = float(order)
    if not _trusted(order) or math.isinf(order):
        limit = xf.copy()
    else:
        limit = xf + (xf - xc) / (r ** order - 1.0)
    return float(limit) if limit.ndim == 0 else limit


def error_estimate(x_coarse: float | np.ndarray, x_fine: float | np.ndarray, order: float,
                   ratio: float = DEFAULT_RATIO) -> float:
    """Estimated discretization error of ``x_fine`` (distance to the limit).

    Parameters
    ----------
    x_coarse, x_fine : float or numpy.ndarray
        The quantity at discretization parameters ``h`` and ``h / ratio``.
    order : float
        Order of convergence (observed or formal).
    ratio : float, optional
        Refinement ratio (> 1; default 2).

    Returns
    -------
    float
        ``|x_fine − x_coarse| / (ratio^order − 1)``; with an untrusted order (``nan`` or
        ``≤ 0``) the last change ``|x_fine − x_coarse|`` itself; ``0`` for an infinite order.
    """
    r = _check_ratio(ratio)
    change = distance(x_fine, x_coarse)
    order = float(order)
    if not _trusted(order):
        return change
    if math.isinf(order):
        return 0.0
    return change / (r ** order - 1.0)


@dataclass(frozen=True)
class RichardsonEstimate:
    """Richardson analysis of three successive discretizations.

    Attributes
    ----------
    order : float
        Observed order (``nan`` when untrusted, see the module's guards).
    limit : float or numpy.ndarray
        Extrapolated limit (``x_fine`` when the order is untrusted).
    error_fine : float
        Estimated error of the finest value.
    differences : tuple of float
        ``(|x_mid − x_coarse|, |x_fine − x_mid|)``.
    trusted : bool
        True if the order is usable (finite and positive, or infinite).
    """

    order: float
    limit: float | np.ndarray
    error_fine: float
    differences: tuple[float, float]
    trusted: bool


def richardson(x_coarse: float | np.ndarray, x_mid: float | np.ndarray,
               x_fine: float | np.ndarray, ratio: float = DEFAULT_RATIO) -> RichardsonEstimate:
    """Observed order, extrapolated limit and error of the finest of three discretizations.

    Parameters
    ----------
    x_coarse, x_mid, x_fine : float or numpy.ndarray
        The quantity at ``h``, ``h / ratio`` and ``h / ratio²``.
    ratio : float, optional
        Refinement ratio (> 1; default 2).

    Returns
    -------
    RichardsonEstimate
        The order from :func:`observed_order`, the limit and error from the last two values.
    """
    order = observed_order(x_coarse, x_mid, x_fine, ratio)
    return RichardsonEstimate(
        order=order,
        limit=extrapolate(x_mid, x_fine, order, ratio),
        error_fine=error_estimate(x_mid, x_fine, order, ratio),
        differences=(distance(x_mid, x_coarse), distance(x_fine, x_mid)),
        trusted=_trusted(order),
    )
