"""What a fit's numbers mean, for any family: its model at its absolute size, the 1-sigma of its
derived numbers, and the range of its physical numbers the data allow.

The fitter (:mod:`panocal.calibration.fitter`) works in a family's solver vector θ and builds the
family's model at a relative size. Each family says what its numbers are
(:class:`~panocal.models.family.CalibrationFamily`: ``has_size``, ``scale_from_prior``,
``at_scale``, ``derived_numbers``, ``physical_names``); this module applies that, the same way for
every family, and names none:

* :func:`final_model`: the model at the size a datasheet value gives (or relative, or none for a
  family without a size), with the rim and hole circles as image limits, and the note that says how;
* :func:`sigmas`: the 1-sigma of every fitted value and of the family's derived numbers (a
  hyperbola's f, b/a, a, b, e), by first-order propagation of the fit's covariance;
* :func:`physical_range`: the nonlinear 3-sigma range of a derived number (docs/maths.md §12): the
  two points at 3 Mahalanobis units along the direction of parameter space that moves the number
  most, evaluated exactly, so that a number that runs to infinity near a bound (a hyperbola's f as
  xi goes to 1) gets the range it could really take.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from panocal.models import CameraModel
from panocal.models.family import numeric_gradient

__all__ = ["final_model", "physical_range", "sigmas"]


def final_model(model: CameraModel, prior, circle, fitted_scale: float, offset: bool) -> tuple[CameraModel, str, float]:
    """The model at its absolute size with the image limits of the rim and hole circles, the note
    saying how the size was fixed, and the size (the family's ``scale_length``; 1 when relative).

    Parameters
    ----------
    model : the fitted model at the fit's size ``fitted_scale``.
    prior : the datasheet values (:class:`~panocal.calibration.fit.MirrorPrior`).
    circle : the rim/hole circle (``rim_radius_px``, ``hole_radius_px``, ``ok``) or None.
    offset : a metric term was fitted, which already happened at the datasheet's size.
    """
    ok_circle = circle is not None and getattr(circle, "ok", True)
    rim_px = getattr(circle, "rim_radius_px", None) if ok_circle else None
    hole_px = getattr(circle, "hole_radius_px", None) if ok_circle else None
    rim = float(rim_px) if rim_px else None
    hole = float(hole_px) if hole_px else None
    family = type(model)
    if not family.has_size:
        return model.at_scale(1.0, rim, hole), family.no_size_note, 1.0
    if offset:
        scale = fitted_scale
        note = f"absolute, from the datasheet ({prior.describe()}): the lens offset was fitted at that size"
        return model.at_scale(scale, rim, hole, rescale_extras=False), note, scale
    if not family.has_prior_scale(prior):
        return model.at_scale(1.0, rim, hole), f"relative: {model.relative_note()} (no datasheet value was given)", 1.0
    scale = model.scale_from_prior(prior, rim)
    if scale is None:
        return (model.at_scale(1.0, rim, hole),
                f"relative: the rim radius prior needs the rim circle, which was not found ({model.relative_note()})",
                1.0)
    return model.at_scale(scale, rim, hole), f"absolute, from the datasheet ({prior.describe()})", scale


def _values_fn(model: CameraModel, base: dict[str, float], names: list[str], scale: float, absolute: bool,
               wanted: list[str]):
    def fn(x: NDArray) -> NDArray:
        v = dict(base)
        v.update(zip(names, (float(t) for t in x)))
        d = model.derived_numbers(v, scale, absolute)
        return np.array([d[n] for n in wanted], dtype=float)
    return fn


def sigmas(model: CameraModel, values: dict[str, float], names: list[str], cov: NDArray, scale: float,
           absolute: bool) -> dict[str, float]:
    """1-sigma of every fitted value and of the family's derived numbers.

    Parameters
    ----------
    model : the fitted model (its family's ``derived_numbers``).
    values : every named value of the fit (free and fixed θ entries, extras).
    names : the fitted names, in the order of ``cov``.
    cov : (P, P) their covariance.
    scale : the final size (the family's ``scale_length``); absolute : whether a datasheet fixed it.
    """
    out = {n: float(sd) for n, sd in zip(names, np.sqrt(np.clip(np.diag(cov), 0, None)))}
    derived = model.derived_numbers(values, scale, absolute)
    if not derived:
        return out
    wanted = list(derived)
    x0 = np.array([values[n] for n in names], dtype=float)
    J = numeric_gradient(_values_fn(model, values, names, scale, absolute, wanted), x0)
    sdd = np.sqrt(np.clip(np.diag(np.nan_to_num(J) @ cov @ np.nan_to_num(J).T), 0, None))
    for n in type(model).replaced_by_derived:
        out.pop(n, None)
    out.update({n: float(s) for n, s in zip(wanted, sdd)})
    return out


def physical_range(model: CameraModel, values: dict[str, float], names: list[str], cov: NDArray, scale: float,
                   absolute: bool, name: str, bounds: dict[str, tuple[float, float]], k: float = 3.0
                   ) -> tuple[float, float] | None:
    """The ``k``-sigma range of the derived number ``name`` under the fit's Gaussian N(values, cov),
    evaluated exactly at the two ends (docs/maths.md §12).

    The ends are ``x ± k Σ g / sqrt(gᵀ Σ g)`` (g the number's gradient): the points of the
    k-sigma ellipsoid where the linearised number is largest and smallest. Each end is cut to
    ``bounds`` (the family's physical limits, e.g. a hyperbola's xi below 1), so that a number the
    data do not bound (f as xi goes to 1) is reported with the largest value it could take.
    Returns (low, high), or None where the number has no gradient.
    """
    x0 = np.array([values[n] for n in names], dtype=float)
    fn = _values_fn(model, values, names, scale, absolute, [name])
    g = numeric_gradient(fn, x0)[0]
    if not np.all(np.isfinite(g)):
        return None
    Sg = cov @ g
    var = float(g @ Sg)
    if not (math.isfinite(var) and var > 0):
        return None
    step = k * Sg / math.sqrt(var)
    lo = np.array([bounds.get(n, (-math.inf, math.inf))[0] for n in names])
    hi = np.array([bounds.get(n, (-math.inf, math.inf))[1] for n in names])
    ends = []
    for sgn in (-1.0, 1.0):
        x = x0 + sgn * step
        # cut the step where it leaves the box (the same fraction for every entry: along the line)
        t = 1.0
        for j in range(len(x0)):
            if x[j] > hi[j] and step[j] * sgn > 0:
                t = min(t, (hi[j] - x0[j]) / (sgn * step[j]))
            if x[j] < lo[j] and step[j] * sgn < 0:
                t = min(t, (lo[j] - x0[j]) / (sgn * step[j]))
        try:
            ends.append(float(fn(x0 + sgn * max(t, 0.0) * step)[0]))
        except ValueError:
            ends.append(math.nan)
    if not all(math.isfinite(e) for e in ends):
        return None
    base = float(fn(x0)[0])
    return min(ends + [base]), max(ends + [base])
