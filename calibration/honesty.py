"""Honest about what the images cannot tell (docs/maths.md §12, "what the views leave open").

A chosen model's covariance says how well the views pin its parameters *given its own terms*.
Where a richer model of the same family predicts the held-out views as well, its freedom is one
the views do not exclude: a hyperbola's shape ξ and the lens' radial distortion k1 change the
image almost alike (docs/maths.md §2), so an ideal hyperbola that fits at the noise floor says
little about f and b/a when the lens may distort. :func:`honest_result` therefore widens each of
the family's physical numbers (and every number derived from them) to cover

* its own 3-sigma range, and
* the 3-sigma range of every richer candidate of the same family whose held-out rms is within
  ``min_gain`` of the chosen model's (the radial alternative is fitted here if the selection did
  not try it),

each range evaluated exactly at its ends (:func:`panocal.calibration.families.physical_range`, cut
at the family's physical limits; a richer candidate run to the family's limit counts, put at the
limit): the reported 1-sigma is a third of the widest distance from the value to the range's ends.
Every covariance is first scaled by :func:`predictive_scale`, the held-out over the fitted views'
rms (at least 1): a model its views do not pin predicts held-out views worse than it fits the
others, and its covariance alone is then too confident. A number whose range spans more than ±:data:`UNDETERMINED` of its
value is reported as not determined, with the range and what would determine it (the family's
``degeneracy_note``).

It also names the families the views cannot tell from the chosen one: another device family
(a mirror against a fisheye lens) whose best model predicts the held-out views within
``min_gain``. Nothing here names a family: each says what its numbers are.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from panocal.calibration.families import physical_range
from panocal.calibration.result import CalibResult
from panocal.models import MODELS
from panocal.models.family import calibratable_families

__all__ = ["UNDETERMINED", "honest_result"]

#: a number whose 3-sigma range spans more than ±10 % of its value is "not determined"
UNDETERMINED = 0.10
#: A number a family fixes (a paraboloid's xi = 1) counts as assumed, not seen, where another family
#: fits the views alike with it this far off (relative)
FIXED_TOLERANCE = 0.01
#: Most points of a profile on the far side of the fitted value (:func:`_profile`)
PROFILE_STEPS = 4


def predictive_scale(cand) -> float:
    """How many times worse than the fitted views the held-out views are predicted (at least 1): the
    factor by which the covariance's 1-sigmas understate what the views leave open. A model the views
    pin predicts held-out views about as well as it fits the others (the ratio is then 1.0 to 1.1);
    a model of too few or too alike views does not, and its covariance, from the fitted views' scatter
    alone, is too confident."""
    rms, cv = cand.result.rms_px, cand.cv
    if rms is None or cv is None or not (math.isfinite(rms) and rms > 0 and math.isfinite(cv)):
        return 1.0
    return max(1.0, float(cv) / float(rms))


def _fit_numbers(cand) -> tuple[dict, list[str], object, float, bool] | None:
    """(values, fitted names, covariance scaled by the predictive scale, size, absolute) of a
    candidate's fit, or None. Values beyond the family's physical limits (a hyperbola's xi at 1) are
    put at the limits."""
    res, state = cand.result, cand.state
    if state is None or res.model is None or res.covariance is None:
        return None
    fitter = state.fitter
    values = dict(fitter.params(state.x[:fitter.n_i]))
    for n, (lo, hi) in cand.family.physical_bounds.items():
        if n in values:
            values[n] = min(max(values[n], lo), hi)
    cov = np.asarray(res.covariance, dtype=float) * predictive_scale(cand) ** 2
    return values, list(res.param_names), cov, float(res.model.scale_length), not res.relative


def _value_and_range(cand, name: str, assumed: bool = True) -> tuple[float, tuple[float, float] | None] | None:
    """A candidate's number ``name`` (a fitted value or a derived one) and its 3-sigma range (a
    number the candidate holds, a profile's point: its value, no width); a derived number's range
    covers what the family assumes (``assumed_covariance``) unless ``assumed`` is False."""
    held = dict(cand.options.hold)
    if name in held:
        return float(held[name]), (float(held[name]), float(held[name]))
    nums = _fit_numbers(cand)
    if nums is None:
        return None
    values, names, cov, scale, absolute = nums
    model, family = cand.result.model, cand.family
    bounds = {**family.theta_bounds, **family.physical_bounds}
    derived = model.derived_numbers(values, scale, absolute)
    if name in derived:
        if assumed:  # what the physical numbers assume and the images cannot see (a lens at the focus)
            extra = _assumed_extra(cand, nums)
            cov = cov if extra is None else cov + extra
        return float(derived[name]), physical_range(model, values, names, cov, scale, absolute, name, bounds)
    if name in names:
        j = names.index(name)
        sd = math.sqrt(max(float(cov[j][j]), 0.0))
        lo, hi = bounds.get(name, (-math.inf, math.inf))
        v = float(values[name])
        return v, (max(v - 3 * sd, lo), min(v + 3 * sd, hi))
    return None


def _assumed_extra(cand, nums) -> NDArray | None:
    """The covariance a candidate's family adds for what it assumes and the images cannot see
    (``assumed_covariance``: a hyperbola's lens at the focus), on the fitted numbers ``nums``
    (:func:`_fit_numbers`); None for nothing."""
    values, names = nums[0], nums[1]
    return cand.result.model.assumed_covariance(values, names, tuple(cand.options.terms))


def _assumed_sd(cand, name: str) -> float:
    """The 1-sigma of a candidate's fitted ``name`` from what its family assumes and the images cannot
    see (:func:`_assumed_extra`); 0 for nothing."""
    nums = _fit_numbers(cand)
    if nums is None or name not in nums[1]:
        return 0.0
    extra = _assumed_extra(cand, nums)
    if extra is None:
        return 0.0
    j = nums[1].index(name)
    return math.sqrt(max(float(extra[j][j]), 0.0))


def _devices_in_range(family, generic, u: dict, off: list[str], k_w: float, winners: list, ambiguous: list[str],
                      assumed: set) -> list[str]:
    """Device families whose own range of a number the chosen ``family`` fixes lies within the 3-sigma
    range of the ``generic`` model (named as alike, with its unified values ``u``): the generic model
    there *is* that device (a unified camera of xi < 1 is a hyperbolic mirror, docs/maths.md §2), so it
    is named too (appended to ``ambiguous`` and ``assumed``), whatever its own fit predicted (sweep
    cameras 10039 and 15015: hyperbolas of xi 0.93 and 0.95 with their lens off the focus called
    paraboloids; the generic model alike at xi 0.95 ± 0.08 and 1.14 ± 0.10, the hyperbola, fitted
    with a tilt instead of the distortion, 2.5-3.7 % worse and not named). Returns the notes."""
    out = []
    for n in off:
        sd = k_w * float(generic.result.sigma.get(n, 0.0))
        lo, hi = u[n] - 3 * sd, u[n] + 3 * sd
        for d in winners:
            fam = d.family
            if fam is family or not fam.claims_device or fam.name in ambiguous or n not in fam.theta_names or \
                    n in fam.fixed_theta or d.status() == "failed":
                continue
            b_lo, b_hi = {**fam.theta_bounds, **fam.physical_bounds}.get(n, (-math.inf, math.inf))
            if max(lo, b_lo) < min(hi, b_hi):
                ambiguous.append(fam.name)
                assumed.add(fam.name)
                out.append(f"{fam.phrase}, which is what {generic.family.phrase} is at {n} = "
                           f"{max(lo, b_lo):.3f} to {min(hi, b_hi):.3f}, within its 3-sigma range")
    return out


def _pm(value: float, sd: float) -> str:
    """``value ± sd`` with two significant digits of the 1-sigma (at least 3 decimals): 0.934 ± 0.00031,
    not ± 0.000."""
    places = 3 if not (math.isfinite(sd) and sd > 0) else max(3, 1 - math.floor(math.log10(sd)))
    return f"{value:.{places}f} ± {sd:.{places}f}"


def _rms_text(cand) -> str:
    """", held-out rms X px" of a candidate, or its rms where no view could be held out."""
    if cand.cv is not None:
        return f", held-out rms {cand.cv:.3f} px"
    rms = cand.result.rms_px
    return f", rms {rms:.3f} px, no view held out" if rms is not None and math.isfinite(rms) else ""


def _fits_alike(chosen, other, min_gain: float) -> bool:
    """Where no view can be held out: whether ``other`` fits the views within ``min_gain`` of the
    chosen candidate's rms (or better)."""
    a, b = chosen.result.rms_px, other.result.rms_px
    return a is not None and b is not None and math.isfinite(a) and math.isfinite(b) and b <= a * (1 + min_gain)


def _alternatives(chosen, tried: list, refit: Callable, min_gain: float, gain_of: Callable) -> list:
    """The richer candidates of the chosen family that the held-out views still allow (fitting the
    radial alternative when the selection did not try it)."""
    family, terms = chosen.family, set(chosen.options.terms)
    if "radial" in family.fit_terms and "radial" not in terms and "tangential" not in terms:
        want = set(terms) | {"radial"}
        if not any(c.family is family and set(c.options.terms) == want for c in tried):
            refit(chosen.options.with_terms(family.name, tuple(t for t in chosen.options.terms) + ("radial",)))
    out = []
    for c in tried:
        # an alternative run to the family's limit (a hyperbola's xi at 1) counts: the views allow that far
        if c is chosen or c.family is not family or c.status() == "failed" or not set(c.options.terms) > terms:
            continue
        _, _, gain = gain_of(chosen, c)
        if gain is not None and gain >= -min_gain:
            out.append(c)
        elif gain is None and chosen.cv is None and c.cv is None:
            # too few views to hold any out (fewer than 4): nothing tells the richer fit from the chosen
            # one (sweep camera 13046: 3 of 13 ChArUco views, a hyperbola of k1 +0.08 fitted without
            # distortion, f 107.3 +- 0.26 px for 127.1; with radial distortion, f 131.8 px)
            out.append(c)
    return out


def _profile_note(name: str, gain: float | None, min_gain: float) -> str:
    """The selection table's note on a profile's point."""
    alike = gain is not None and gain >= -min_gain
    how = "predicts the held-out views alike" if alike else "predicts the held-out views worse" \
        if gain is not None else "could not be fitted"
    return f"a point of {name}'s profile ({name} held), not a model to choose: {how}"


def _walk(chosen, n: str, v: float, xs: list[float], bounds: tuple[float, float], refit: Callable,
          min_gain: float, gain_of: Callable) -> tuple[list, float]:
    """The chosen model refitted with ``n`` held at each of ``xs`` in turn (moving away from its fitted
    value ``v``, clipped to ``bounds``), until one predicts the held-out views worse than the margin.
    Returns (the points that predict them alike, where the profile crosses the margin: interpolated
    between the last point alike and the first not, or the last point alike)."""
    points, last = [], (v, 0.0)
    for x in xs:
        x = min(max(x, bounds[0]), bounds[1])
        c = refit(replace(chosen.options, hold=((n, x),)))
        _, _, g = gain_of(chosen, c) if c.status() == "ok" else (None, None, None)
        c.note = _profile_note(n, g, min_gain)
        if g is None or g < -min_gain:
            g = -math.inf if g is None else g
            t = (last[1] + min_gain) / (last[1] - g) if math.isfinite(g) and last[1] > g else 0.0
            return points, last[0] + t * (x - last[0])
        points.append(c)
        last = (x, g)
        if x in bounds:  # alike up to the family's bound
            break
    return points, last[0]


def _profile(chosen, winners: list, sigma: dict, refit: Callable, min_gain: float, gain_of: Callable,
             reasons: list[str]) -> tuple[list, dict[str, list[float]]]:
    """Where the linear 1-sigma of a shape number cannot be right: another family that *fixes* it
    (a paraboloid's xi = 1) predicts the held-out views alike, yet the chosen fit puts it more than
    3 of its sigmas away. The views then leave a stretch of it open that the covariance, a local
    measure, does not see. The chosen model is refitted with the number held at points beyond its
    fitted value (steps of half the distance, at most :data:`PROFILE_STEPS`) and at the other
    family's value, each judged by the held-out views. Likewise where the generic model (no device
    claimed, xi free) predicts them alike with a 3-sigma range of the number reaching beyond the
    chosen fit's: the chosen model is refitted at half the way to that range's ends and at the ends
    (sweep camera 12146: a unified camera of xi 0.476 called a hyperbola of xi 0.456 at 4.5 sigma;
    the generic model predicted alike at xi 0.462 ± 0.021); only for the shape numbers, those a device
    family fixes (a paraboloid's xi). Returns (the points that predict them
    alike, which widen every physical number's range as the richer candidates do; name -> where
    the profile crosses the held-out margin)."""
    family, model = chosen.family, chosen.result.model
    u = model.unified_theta() or {} if model is not None else {}
    free = set(family.theta_names) - set(family.fixed_theta)
    bounds = {**family.theta_bounds, **family.physical_bounds}
    points, ends = [], {}
    for w in winners:
        if w is chosen or w.family is family or w.status() != "ok" or not w.family.fixed_theta:
            continue
        _, _, gain = gain_of(chosen, w)
        if gain is None or gain < -min_gain:
            continue
        for n, u0 in w.family.fixed_theta.items():
            if n not in free or n not in u or n in ends or not math.isfinite(sigma.get(n, math.nan)):
                continue
            v, d = float(u[n]), float(u[n]) - float(u0)
            if abs(d) <= 3 * float(sigma[n]):
                continue
            b = bounds.get(n, (-math.inf, math.inf))
            got, end = _walk(chosen, n, v, [v + 0.5 * j * d for j in range(1, PROFILE_STEPS + 1)], b, refit,
                             min_gain, gain_of)
            points += got
            ends[n] = [end]
            x0 = min(max(float(u0), b[0]), b[1])  # a hyperbola's xi as near 1 as it goes
            c = refit(replace(chosen.options, hold=((n, x0),)))
            g0 = gain_of(chosen, c)[2] if c.status() == "ok" else None
            c.note = _profile_note(n, g0, min_gain)
            if g0 is not None and g0 >= -min_gain:
                points.append(c)
                ends[n].append(x0)
            reasons.append(f"{chosen.label}: {w.label} fixes {n} = {u0:g} and predicts the held-out views alike, "
                           f"{abs(d) / float(sigma[n]):.1f} sigmas from the fitted {n} = {v:.4g}: {n} profiled, "
                           f"alike from {min([v] + ends[n]):.4g} to {max([v] + ends[n]):.4g}")
    # the shape numbers: those a device family fixes (xi), not the centre, focal length or distortion
    shape = free & {n for f in calibratable_families(MODELS) for n in f.fixed_theta}
    for w in winners:
        if w is chosen or w.family.claims_device or not family.claims_device or w.status() != "ok" or \
                w.result.model is None:
            continue
        _, _, gain = gain_of(chosen, w)
        if gain is None or gain < -min_gain:
            continue
        u_w, k_w = w.result.model.unified_theta() or {}, predictive_scale(w)
        for n in sorted(shape):
            sd_w = k_w * float(w.result.sigma.get(n, 0.0))
            if n not in u or n not in u_w or n in ends or not math.isfinite(sigma.get(n, math.nan)) or \
                    not (math.isfinite(sd_w) and sd_w > 0):
                continue
            v, sd = float(u[n]), float(sigma[n])
            b = bounds.get(n, (-math.inf, math.inf))
            far = [e for e in (max(u_w[n] - 3 * sd_w, b[0]), min(u_w[n] + 3 * sd_w, b[1]))
                   if abs(e - v) > 3 * sd]
            if not far:
                continue
            ends[n] = []
            for e in far:
                got, end = _walk(chosen, n, v, [v + 0.5 * (e - v), e], b, refit, min_gain, gain_of)
                points += got
                ends[n].append(end)
            reasons.append(f"{chosen.label}: {w.label} predicts the held-out views alike with {n} = "
                           f"{_pm(float(u_w[n]), sd_w)}, beyond the fitted {n} = {_pm(v, sd)}: {n} profiled, "
                           f"alike from {min([v] + ends[n]):.4g} to {max([v] + ends[n]):.4g}")
    return points, ends


def honest_result(chosen, tried: list, winners: list, refit: Callable, reasons: list[str], min_gain: float,
                  gain_of: Callable, no_reflection: bool = False) -> CalibResult:
    """The chosen candidate's result with 1-sigmas that cover what the views leave open, the numbers
    they do not determine (``undetermined``), and the families they cannot tell from it
    (``ambiguous``); its message says both.

    Parameters
    ----------
    chosen : the selection's chosen candidate (``calibration.select._Candidate``).
    tried : every candidate fitted so far (``refit`` appends to it).
    winners : each family's best candidate.
    refit : fits a candidate of given FitOptions (warm-started from the chosen model) and records it.
    reasons : the selection's reasons (appended to).
    min_gain : the held-out margin within which two models predict alike.
    gain_of : ``gain_of(a, b) -> (rms_a, rms_b, gain)`` on the corners both predicted.
    no_reflection : no dark disc at the centre was seen (a mirror camera's lens seen in its mirror;
        none is seen where the image's circle was not found): a family whose projection is a lens's
        (``lens_equivalent``) is then named with the lens family fitted beside it, however much worse
        that predicts (it is a polynomial approximation of the lens the mirror images as).
    """
    result = chosen.result
    family, model = chosen.family, result.model
    k = predictive_scale(chosen)
    sigma = {n: float(v) * k for n, v in result.sigma.items()}
    covariance = None if result.covariance is None else np.asarray(result.covariance, dtype=float) * k * k
    undetermined: dict[str, dict] = {}
    notes: list[str] = []
    if k > 1.25:
        notes.append(f"the held-out views are predicted {k:.1f} times worse than the fitted ones (held-out rms "
                     f"{chosen.cv:.3f} px, rms {result.rms_px:.3f} px): the views do not pin the model, and its "
                     "1-sigmas are scaled by that; more views, spread over the image, would")
        reasons.append(f"{chosen.label}: 1-sigmas scaled by {k:.2f}, the held-out over the fitted views' rms")
    if family.physical_names and chosen.state is not None:
        alts = _alternatives(chosen, tried, refit, min_gain, gain_of)
        points, ends = _profile(chosen, winners, sigma, refit, min_gain, gain_of, reasons)
        alts = alts + points
        nums = _fit_numbers(chosen)
        derived = model.derived_numbers(nums[0], nums[3], nums[4]) if nums is not None else {}
        names = [n for n in dict.fromkeys((*family.physical_names, *derived)) if n in sigma]
        widened = False  # by what the family assumes
        for name in names:
            own = _value_and_range(chosen, name)
            if own is None or own[1] is None:
                continue
            value, (lo, hi) = own
            seen = _value_and_range(chosen, name, assumed=False) if name in family.physical_names else None
            by_assumption = seen is not None and seen[1] is not None and hi - lo > 1.25 * (seen[1][1] - seen[1][0])
            widened = widened or by_assumption
            for c in alts:
                got = _value_and_range(c, name)
                if got is None:
                    continue
                # a profile's point whose number follows from the one held alone (a hyperbola's b/a from
                # its xi) has no range of its own: its value is a point the views allow
                span = got[1] if got[1] is not None else (got[0], got[0]) if c.options.hold else None
                if span is not None:
                    lo, hi = min(lo, span[0]), max(hi, span[1])
            for x in ends.get(name, ()):
                lo, hi = min(lo, x), max(hi, x)
            sd = max(float(sigma[name]), (hi - value) / 3.0, (value - lo) / 3.0)
            if not math.isfinite(sd):
                continue
            sigma[name] = sd
            if name in family.physical_names and hi - lo > 2 * UNDETERMINED * abs(value):
                undetermined[name] = {"range": [lo, hi], "reason": family.degeneracy_note + (
                    f"; {family.assumption_note}" if by_assumption and family.assumption_note else "")}
        if alts:
            reasons.append(f"{chosen.label}: the 1-sigmas of its physical numbers cover the ranges of "
                           + ", ".join(c.label for c in alts if c not in points)
                           + (" and of the profile's points" if points else "")
                           + (", which predict the held-out views as well" if chosen.cv is not None else
                              ", which fit these views as well: too few to hold any out"))
        if widened and family.assumption_note:
            notes.append(family.assumption_note)
        if undetermined:
            rng = ", ".join(f"{n} {v['range'][0]:.4g} to {v['range'][1]:.4g}" for n, v in undetermined.items())
            notes.append(f"not determined by these views: {rng} ({family.degeneracy_note}); the 1-sigmas cover "
                         "that range")
    ambiguous: list[str] = []
    if family.claims_device:
        for w in winners:
            if w is chosen or w.family is family or not w.family.claims_device or w.status() != "ok":
                continue
            _, _, gain = gain_of(chosen, w)
            if gain is not None and gain >= -min_gain:
                ambiguous.append(w.family.name)
            elif gain is None and chosen.cv is None and w.cv is None and _fits_alike(chosen, w, min_gain):
                # too few views to hold any out: a family that fits them as well is as likely
                ambiguous.append(w.family.name)
        limits = []
        assumed = set()  # families named through a note of their own, not by their winner
        for c in tried:
            # a candidate of another device family that predicts the held-out views alike, though its
            # family's search did not keep it (sweep camera 13036: a hyperbola with its lens off the
            # focus called a paraboloid + radial + tangential, gamma 7.3 sigma off; the hyperbola with
            # both terms predicted 3.5 % better, its terms "not significant" at xi near 1, and was not named)
            if c.family is family or not c.family.claims_device or c.family.name in ambiguous or \
                    c.status() != "ok" or c.options.hold or c.cv is None or chosen.cv is None:
                continue
            _, _, gain = gain_of(chosen, c)
            if gain is not None and gain >= -min_gain:
                ambiguous.append(c.family.name)
                assumed.add(c.family.name)
                limits.append(f"{c.family.phrase} ({c.label}{_rms_text(c)}, not kept by its own family's search)")
        # a family whose fit ran to the limit where it is the chosen one (a hyperbola at xi -> 1), or where
        # it is a family already named (sweep cameras 7001, 11001: hyperbolas of k1 -0.30 called a
        # Kannala-Brandt fisheye, the paraboloid named alike and the hyperbola, run to xi = 1, not)
        limit_of = [family, *dict.fromkeys(w.family for w in winners if w.family.name in ambiguous)]
        for c in tried:
            fam, u = c.family, (c.result.model.unified_theta() if c.result.model is not None else None)
            if fam is family or not fam.claims_device or not c.unphysical or u is None or fam.name in ambiguous:
                continue
            there = next((f for f in limit_of if f is not fam and f.fixed_theta and
                          all(n in u and abs(u[n] - v) < 1e-3 for n, v in f.fixed_theta.items())), None)
            if there is not None:
                ambiguous.append(fam.name)
                limits.append(f"{fam.phrase}, whose best fit ran to the limit where it is {there.phrase}")
        for w in winners:  # a family that fixes a number (a paraboloid's xi = 1) against one that fits it
            # alike far from there (the generic model's xi = 1.4, or 0.9 for a hyperbola): the value assumed
            if w is chosen or w.family is family or w.family.name in ambiguous or w.status() != "ok" or \
                    w.result.model is None or not family.fixed_theta:
                continue
            u = w.result.model.unified_theta() or {}
            k_w = predictive_scale(w)
            sd_a = {n: _assumed_sd(w, n) for n in family.fixed_theta}
            # off: fitted more than FIXED_TOLERANCE away, or that far once what the other family assumes
            # is allowed for (sweep cameras 13036 and 14013: hyperbolas of xi 0.988 and 0.985 with their
            # lens off the focus called paraboloids; the hyperbolas fitted xi near 1, and a lens offset of
            # 3 of its sigmas moves that 1-2 % away), or not determined at all (its 3-sigma range wider
            # than UNDETERMINED: the generic model's xi = 1.0000 ± 1.6 on a unified camera of xi 1.034)
            off = [n for n, v in family.fixed_theta.items()
                   if n in u and n not in w.family.fixed_theta
                   and (abs(u[n] - v) + 3 * sd_a[n] > FIXED_TOLERANCE * abs(v)
                        or 3 * k_w * float(w.result.sigma.get(n, 0.0)) > UNDETERMINED * abs(v))]
            _, _, gain = gain_of(chosen, w)
            if off and gain is not None and gain >= -min_gain:
                ambiguous.append(w.family.name)
                assumed.add(w.family.name)
                limits.append(f"{w.family.phrase} ({w.label}{_rms_text(w)}) with "
                              + ", ".join(f"{n} = {u[n]:.3f} ± {k_w * float(w.result.sigma.get(n, 0.0)):.3f}"
                                          + (f" (± {sd_a[n]:.4f} more for what it assumes: {w.family.assumption_note})"
                                             if 3 * sd_a[n] > 0.1 * FIXED_TOLERANCE else "")
                                          for n in off))
                if not w.family.claims_device:
                    limits.extend(_devices_in_range(family, w, u, off, k_w, winners, ambiguous, assumed))
        u_c = model.unified_theta() if model is not None and not family.fixed_theta else None
        for w in winners:  # a family with xi free against the generic model, which fits it alike elsewhere
            if u_c is None or w is chosen or w.family.claims_device or w.family.name in ambiguous or \
                    w.status() != "ok" or w.result.model is None:
                continue
            u = w.result.model.unified_theta() or {}
            sd_c, sd_w = float(sigma.get("xi", 0.0)), predictive_scale(w) * float(w.result.sigma.get("xi", 0.0))
            _, _, gain = gain_of(chosen, w)
            # sweep cameras 14025 and 14027: unified cameras of xi 0.59 and 1.07 with k1 +0.09 on their own
            # plane, fitted as hyperbolas of xi 0.40 and 0.80 at 32 and 86 sigma; the generic model
            # predicted alike at xi 0.44 +- 0.13 and 0.74 +- 0.01, and was not named
            if "xi" in u and "xi" in u_c and sd_c > 0 and gain is not None and gain >= -min_gain and \
                    abs(u["xi"] - u_c["xi"]) > 3.0 * sd_c:
                ambiguous.append(w.family.name)
                assumed.add(w.family.name)
                limits.append(f"{w.family.phrase} ({w.label}{_rms_text(w)}) with xi = {_pm(u['xi'], sd_w)}, "
                              f"against {_pm(u_c['xi'], sd_c)} here")
        if family.lens_equivalent and no_reflection:
            # the same projection as a lens, and nothing in the images that says mirror (sweep cameras
            # 12017, 12043, 12086, 12172, 12177: fisheyes of 160-186 degrees called a paraboloid, their
            # Kannala-Brandt fit 2-6 % worse and not named)
            for w in winners:
                if w is chosen or w.family.shows_lens_reflection is not False or w.status() != "ok" or \
                        w.family.name in ambiguous:
                    continue
                ambiguous.append(w.family.name)
                assumed.add(w.family.name)
                held = _rms_text(w)
                limits.append(f"{family.lens_equivalent}, which {w.family.phrase} ({w.label}{held}) approximates: "
                              "no dark disc is seen at the centre of the images, which a mirror camera shows (its "
                              "lens' own reflection), so nothing in them says mirror")
        if ambiguous:
            ambiguous.insert(0, family.name)
            others = "; ".join([f"{w.family.phrase} ({w.label}{_rms_text(w)})" for w in winners
                                if w.family.name in ambiguous[1:] and w.family.name not in assumed] + limits)
            notes.append(f"the images cannot tell {family.phrase} from {others}: they fit alike, so the numbers "
                         f"above hold only if the camera is {family.phrase}")
            how = "predict the held-out views alike" if chosen.cv is not None else \
                "fit these views alike, too few to hold any out"
            reasons.append(f"ambiguous: {', '.join(ambiguous)} {how} (within {100 * min_gain:.0f} %)")
    message = result.message
    if model is not None and sigma != result.sigma:
        message = message.replace(model.summary(result.sigma), model.summary(sigma))
    if notes:
        message += "; " + "; ".join(notes)
    return replace(result, sigma=sigma, covariance=covariance, undetermined=undetermined, ambiguous=tuple(ambiguous),
                   message=message)
