"""What a fit's numbers mean in each model family: the absolute scale, the image limits, the 1-sigma
of the derived values, the one-line summary, and the checks that the numbers are physical.

The optimiser (:mod:`panocal.calibration.fit`) works in Mei's unified parameters (xi, gamma, c and
distortion) for every family and builds the family's model at a relative scale. This module turns
that into what a user reads:

============ =============================================== =======================================
family       physical numbers                                absolute scale from
============ =============================================== =======================================
hyperbolic   mirror a, b, e (b/a is the shape), lens f (px)  a, b or e, or the rim radius (metres)
paraboloid   mirror h (its radius at the focus's height),    the rim radius (metres)
             the telecentric lens' magnification (px/m)
unified      none: a generic central camera (xi, gamma)      (no mirror: nothing to scale)
============ =============================================== =======================================

A hyperbolic fit whose xi ran to 1 describes no hyperbola (f and b/a go to infinity):
:func:`physical_problems` says so, and the fit is not reported as a mirror (docs/maths.md §2, §9).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from panocal.errors import ParameterError
from panocal.models import CameraModel, HyperbolicCamera, ParaboloidCamera, UnifiedCamera, hyperbolic_from_unified

__all__ = ["final_model", "physical_problems", "scale_of", "sigmas", "summary"]

XI_LIMIT = 1.0 - 1e-4  # a hyperbolic xi above this is a paraboloid in all but name
DIST_NAMES = ("k1", "k2", "p1", "p2")


def _rim_direction(model: CameraModel, rim_px: float) -> NDArray | None:
    """(3,) the ray of the rim circle's pixel on the +x side, or None."""
    d = model.unproject([model.cx + rim_px, model.cy]) if model.central else model.unproject_ideal(
        [model.cx + rim_px, model.cy])
    return d if np.all(np.isfinite(d)) else None


def _rim_radius_rel(model: CameraModel, rim_px: float) -> float | None:
    """The rim's radius on the mirror, in the model's length unit, from its image radius (px)."""
    if isinstance(model, HyperbolicCamera):
        d = model.unproject_ideal([model.cx + rim_px, model.cy])
        if not np.all(np.isfinite(d)):
            return None
        lam = model.a**2 / (model.b - model.e * d[2])
        r = float(lam * math.hypot(d[0], d[1]))
    elif isinstance(model, ParaboloidCamera):
        d = _rim_direction(model, rim_px)
        if d is None or not d[2] < 1.0:
            return None
        r = float(model.h * math.hypot(d[0], d[1]) / (1.0 - d[2]))  # the mirror point is h u, |u| = |d_xy|/(1-d_z)
    else:
        return None
    return r if np.isfinite(r) and r > 0 else None


def scale_of(model: CameraModel, prior, circle) -> float | None:
    """The family's length scale in metres (b of a hyperbola, h of a paraboloid) for a model fitted at a
    relative scale, from the datasheet ``prior``; 1.0 when no datasheet value was given; None when the
    prior needs the rim circle and it was not found."""
    length = model.b if isinstance(model, HyperbolicCamera) else getattr(model, "h", 1.0)
    if isinstance(model, HyperbolicCamera):
        if prior.b is not None:
            return prior.b
        if prior.a is not None:
            return prior.a * model.b / model.a
        if prior.e is not None:
            return prior.e * model.b / model.e
    if prior.rim_radius is not None and not isinstance(model, UnifiedCamera):
        r_px = getattr(circle, "rim_radius_px", None) if circle is not None else None
        if not r_px:
            return None
        r_rel = _rim_radius_rel(model, r_px)
        if r_rel is None:
            return None
        return prior.rim_radius / r_rel * length
    return 1.0


def _has_scale(model: CameraModel, prior) -> bool:
    if isinstance(model, UnifiedCamera):
        return False
    if isinstance(model, ParaboloidCamera):
        return prior.rim_radius is not None
    return prior.has_scale


def final_model(model: CameraModel, prior, circle, fitted_scale: float, offset: bool) -> tuple[CameraModel, str, float]:
    """The model at its absolute scale with the mirror's image limits, the note saying how the scale was
    fixed, and the scale (b or h, metres or relative).

    Parameters
    ----------
    model : the fitted model at the fit's scale ``fitted_scale`` (b or h).
    prior : :class:`~panocal.calibration.fit.MirrorPrior`.
    circle : the rim/hole circle (``rim_radius_px``, ``hole_radius_px``, ``ok``) or None.
    offset : the lens offset was fitted, which already happened at the datasheet's scale.
    """
    ok_circle = circle is not None and getattr(circle, "ok", True)
    rim_px = getattr(circle, "rim_radius_px", None) if ok_circle else None
    hole_px = getattr(circle, "hole_radius_px", None) if ok_circle else None
    hole = float(hole_px) if hole_px else None
    if isinstance(model, UnifiedCamera):
        note = "none: the unified model is a generic central camera, with no mirror to give a size"
        return (UnifiedCamera(xi=model.xi, gamma=model.gamma, cx=model.cx, cy=model.cy, distortion=model.distortion,
                              rim_radius=float(rim_px) if rim_px else None, hole_radius=hole), note, 1.0)
    what = "a, b, e are given relative to b = 1" if isinstance(model, HyperbolicCamera) else \
        "h is given relative to h = 1 (and the magnification in px per unit of h)"
    if offset:
        scale, note = fitted_scale, f"mirror b = {fitted_scale:.6g} m, from the datasheet ({prior.describe()})"
    elif not _has_scale(model, prior):
        scale, note = 1.0, f"relative: {what} (no datasheet value was given)"
    else:
        scale = scale_of(model, prior, circle)
        if scale is None:
            scale, note = 1.0, f"relative: the rim radius prior needs the rim circle, which was not found ({what})"
        else:
            note = f"absolute, from the datasheet ({prior.describe()})"
    if isinstance(model, ParaboloidCamera):
        scaled = ParaboloidCamera.from_unified(model.magnification * model.h, model.cx, model.cy, h=scale,
                                               distortion=model.distortion)
        rim = _rim_radius_rel(scaled, rim_px) if rim_px else None
        return (ParaboloidCamera.from_unified(scaled.magnification * scaled.h, scaled.cx, scaled.cy, h=scale,
                                              distortion=scaled.distortion, rim_radius=rim, hole_radius=hole),
                note, scale)
    k = scale / model.b
    mis = list(model.misalignment)
    if fitted_scale != scale:
        mis[2:] = [v * k for v in mis[2:]]
    scaled = HyperbolicCamera(a=model.a * k, b=model.b * k, f=model.f, cx=model.cx, cy=model.cy,
                              distortion=model.distortion, misalignment=tuple(mis))
    rim = _rim_radius_rel(scaled, rim_px) if rim_px else None
    return (HyperbolicCamera(a=scaled.a, b=scaled.b, f=scaled.f, cx=scaled.cx, cy=scaled.cy, rim_radius=rim,
                             hole_radius=hole, distortion=scaled.distortion, misalignment=scaled.misalignment),
            note, scale)


def sigmas(fitter, x_opt: NDArray, cov: NDArray, scale: float, absolute: bool = False) -> dict[str, float]:
    """1-sigma of every fitted intrinsic and of the family's derived values.

    Hyperbolic: f, b/a, a, b, e; paraboloid: h and the magnification; unified: xi and gamma as fitted.
    ``x_opt`` is the optimiser's intrinsic vector, ``cov`` the covariance of the model's parameters
    (``fitter.canonical_names``), ``scale`` the final b or h, ``absolute`` whether a datasheet value fixed it.
    """
    names = fitter.canonical_names
    params = fitter.params(x_opt)
    xc = np.array([params[n] for n in names])
    out = {n: float(sd) for n, sd in zip(names, np.sqrt(np.clip(np.diag(cov), 0, None)))}
    kscale = fitter.dist_scale_of(params.get("xi", 1.0))  # xi is fixed whenever a hyperbola's distortion is fitted
    for j, n in enumerate(DIST_NAMES):
        if n in out:
            out[n] *= float(kscale[j])
    if fitter.family == "unified":
        return out
    sd_gamma = out.pop("gamma", float("nan"))
    if fitter.family == "paraboloid":
        if absolute:  # the rim fixes h = R gamma / (its image radius): h carries gamma's uncertainty
            out.update({"h": scale * sd_gamma / params["gamma"], "magnification": 0.0})
        else:  # h = 1: the magnification is gamma
            out.update({"h": 0.0, "magnification": sd_gamma / scale})
        return out

    def derived(xv):
        v = lambda n: xv[names.index(n)] if n in names else params.get(n, 0.0)  # noqa: E731
        a, bb, f = hyperbolic_from_unified(float(v("xi")), float(v("gamma")), b=scale)
        return np.array([f, bb / a, a, math.hypot(a, bb)])

    base = derived(xc)
    J = np.zeros((4, len(names)))
    for j in range(len(names)):
        h = 1e-7 * max(abs(xc[j]), 1e-3)
        xp, xm = xc.copy(), xc.copy()
        xp[j] += h
        xm[j] -= h
        try:
            J[:, j] = (derived(xp) - derived(xm)) / (2 * h)
        except ParameterError:  # xi within h of 1: a one-sided difference
            J[:, j] = (base - derived(xm)) / h
    sdd = np.sqrt(np.clip(np.diag(J @ cov @ J.T), 0, None))
    out.update({"f": float(sdd[0]), "b_over_a": float(sdd[1]), "a": float(sdd[2]), "b": 0.0, "e": float(sdd[3])})
    return out


def summary(model: CameraModel, sigma: dict[str, float]) -> str:
    """The fitted numbers in one clause, for the result's message."""
    sd = lambda n: sigma.get(n, float("nan"))  # noqa: E731
    c = f"c = ({model.cx:.2f}, {model.cy:.2f}) px"
    k = getattr(model, "distortion", (0.0,) * 4)
    dist = f", k = ({', '.join(f'{v:.4g}' for v in k)})" if any(k) else ""
    if isinstance(model, UnifiedCamera):
        return (f"generic central (unified) model: xi = {model.xi:.5f} ± {sd('xi'):.5f}, gamma = {model.gamma:.2f} ± "
                f"{sd('gamma'):.2f} px, {c}{dist} (no mirror numbers: the data fit no hyperbolic or paraboloidal "
                "mirror at its focus)")
    if isinstance(model, ParaboloidCamera):
        return (f"paraboloid mirror h = {model.h:.6g} ± {sd('h'):.2g}, telecentric lens magnification "
                f"{model.magnification:.6g} ± {sd('magnification'):.2g} px per unit of h "
                f"(gamma = {model.magnification * model.h:.2f} px), {c}{dist}")
    xi, _ = model.to_unified()
    return (f"f = {model.f:.2f} ± {sd('f'):.2f} px, b/a = {model.b / model.a:.5f} ± {sd('b_over_a'):.5f} "
            f"(xi = {xi:.5f}), {c}{dist}")


def physical_problems(model: CameraModel) -> list[str]:
    """Why the fitted numbers describe no real mirror (empty when they do)."""
    if isinstance(model, HyperbolicCamera):
        xi, _ = model.to_unified()
        if xi > XI_LIMIT:
            return [f"xi = {xi:.6f} ran to its limit 1, where f and b/a go to infinity: these are not the numbers "
                    "of a hyperbolic mirror seen by a pinhole at its focus (the images look paraboloidal or "
                    "distorted); run without model flags to let the calibrator choose the model, or use "
                    "--model paraboloid or --model unified"]
    return []
