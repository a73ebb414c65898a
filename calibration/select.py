"""Choose the camera model from the data: the default calibration when no model flags are given.

A user does not know in advance whether the lens is tilted or distorting, or whether the mirror is a
hyperboloid at all. :func:`select_model` fits the model families of :mod:`panocal.calibration.fit`
(a hyperbolic mirror, a paraboloid with a telecentric lens, the generic central unified model) and,
within each, the nested terms (lens tilt, radial distortion, tangential distortion, the lens offset
where the datasheet gives the mirror's size), and keeps a term only where the data support it
(docs/maths.md §10):

1. **Held-out views** are the main criterion: the used views are split into ``folds`` groups; for
   each, the model is refitted on the other views (warm-started from the full fit) and the left-out
   views' poses are fitted with those intrinsics held, and the reprojection error of all their
   corners is measured. Two models are compared on the corners both predicted, with each error capped
   at :data:`CAP_PX` (an outlier corner counts, but no more than a bad one).
2. A term is kept when it lowers the held-out RMS by more than :data:`MIN_GAIN`; when the held-out
   RMS changes less than that, the Bayesian information criterion breaks the tie (lower by more than
   :data:`BIC_MARGIN`).
3. A term must be significant: one of its parameters at :data:`MIN_Z` sigmas or more.
4. Families: a fit whose numbers describe no mirror (a hyperbola's xi run to 1) is never chosen;
   the physical families (hyperbolic, paraboloid) are preferred unless the generic model predicts
   the held-out views better by more than :data:`MIN_GAIN`.

Every candidate tried, its evidence, and every decision are in ``CalibResult.selection``, which the
result file and the report show.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable

import numpy as np

from panocal.calibration import honesty
from panocal.calibration.boards import Board
from panocal.calibration.fit import FitOptions, FitState, MirrorPrior, family_of, fit_calibration, fit_with_state
from panocal.calibration.fitter import _Fitter, _Layout, _problem
from panocal.calibration.result import CalibResult, Detection
from panocal.models import MODELS
from panocal.models.family import calibratable_families

__all__ = ["quick_model", "select_model", "held_out_errors", "CAP_PX", "MIN_GAIN", "MIN_Z", "BIC_MARGIN"]

CAP_PX = 5.0        # px: a held-out corner's error counts up to this
MIN_GAIN = 0.02     # a term must lower the held-out RMS by 2 % ...
BIC_MARGIN = 2.0    # ... or, within that, the BIC by this much ("positive evidence")
MIN_Z = 3.0         # and one of its parameters must be this many sigmas from zero
#: a generic model that predicts the held-out views this much better than a device replaces it,
#: whether or not its xi differs from the device's (random sweep camera 5044: a 180-degree fisheye
#: called a hyperbola, whose held-out rms was 0.143 px against the generic model's 0.079)
STRONG_GAIN = 0.10
FOLDS = 5
#: a family that fixes a θ entry (a paraboloid's xi = 1) is not tried when an earlier fit with that
#: entry free put it further than this from the fixed value (a hyperbola's xi of 0.9 is no paraboloid)
FIXED_GAP = 0.05


def held_out_errors(state: FitState, folds: int = FOLDS, *, exact: bool = False,
                    max_nfev: int = 10) -> dict[tuple[int, int], float]:
    """The reprojection error of every corner of every used view when that view is held out.

    The views are split into ``folds`` groups (view v in group v mod folds). For each group, the model
    is refitted without it, and each held-out view's pose is fitted with those intrinsics held; its
    corners' errors are what the refit predicts. By default the refit is one Gauss-Newton step from the
    full fit (docs/maths.md §10): at the full optimum the training problem's gradient is minus the
    held-out views' share, so the intrinsics move by ``S_train⁻¹ J_c,heldᵀ r_held`` (``S_train`` the
    training views' Schur complement on the intrinsics), and each held-out view's residuals, after its
    pose absorbs what it can, are ``(I - P_pose) (r + J_c δc)``. ``exact=True`` refits with the solver
    instead (``max_nfev`` iterations from the full fit); the two agree closely (the tests check).

    Parameters
    ----------
    state : the full fit (:func:`panocal.calibration.fit.fit_with_state`).
    folds : number of groups of views.
    exact : refit with the solver rather than to first order.
    max_nfev : iterations of each exact refit.

    Returns
    -------
    ``(detection index, corner id) -> error (px)``, for every detected corner of the used views
    (outliers of the full fit included); inf where the model cannot project the corner. Empty when
    there are fewer than 4 views.
    """
    fitter, x = state.fitter, state.x
    views = list(fitter.prob.det_index)
    n_v = len(views)
    if n_v < 4:
        return {}
    k = min(folds, n_v)
    if exact:
        return _held_out_exact(state, k, max_nfev)
    n_i = fitter.n_i
    # every corner of the used views, at the full fit's intrinsics and poses
    every = _problem(state.detections, state.board, views, {})
    fit_e = _Fitter(every, fitter.layout, fitter.template, state.options.jacobian)
    r = (fit_e.project(x) - every.q)  # (N, 2)
    J = (fit_e.jacobian(x) if fit_e.central else fit_e.jacobian_noncentral(x)).data.reshape(len(r), 2, n_i + 6)
    w = np.concatenate([state.inliers.get(d, np.ones(state.detections[d].n_corners, bool)) for d in views])
    w = (w & np.isfinite(r).all(axis=1)).astype(float)
    r = np.where(np.isfinite(r), r, 0.0)
    Jc, Jp = J[:, :, :n_i], J[:, :, n_i:]
    # per view: D = Jpᵀ W Jp, B = Jpᵀ W Jc, A = Jcᵀ W Jc, g = Jcᵀ W r
    D = np.zeros((n_v, 6, 6))
    B = np.zeros((n_v, 6, n_i))
    A = np.zeros((n_v, n_i, n_i))
    g = np.zeros((n_v, n_i))
    np.add.at(D, every.view, np.einsum("n,nki,nkj->nij", w, Jp, Jp))
    np.add.at(B, every.view, np.einsum("n,nki,nkj->nij", w, Jp, Jc))
    np.add.at(A, every.view, np.einsum("n,nki,nkj->nij", w, Jc, Jc))
    np.add.at(g, every.view, np.einsum("n,nki,nk->ni", w, Jc, r))
    D += 1e-12 * np.trace(D, axis1=1, axis2=2)[:, None, None] * np.eye(6) + 1e-30 * np.eye(6)
    DinvB = np.linalg.solve(D, B)
    S_v = A - np.einsum("vki,vkj->vij", B, DinvB)  # each view's share of the Schur complement
    S_all = S_v.sum(axis=0)
    out: dict[tuple[int, int], float] = {}
    for fold in range(k):
        test = np.arange(n_v) % k == fold
        S = S_all - S_v[test].sum(axis=0)
        S = S + 1e-12 * max(np.trace(S), 1e-300) * np.eye(n_i)
        try:
            dc = np.linalg.solve(S, g[test].sum(axis=0))
        except np.linalg.LinAlgError:
            dc = np.full(n_i, np.nan)
        for v in np.flatnonzero(test):
            sel = every.view == v
            rv = r[sel] + Jc[sel] @ dc  # (n, 2)
            Jpv = Jp[sel]
            dp = -np.linalg.solve(D[v], np.einsum("n,nki,nk->i", w[sel], Jpv, rv))
            e = np.linalg.norm(rv + Jpv @ dp, axis=1)
            det = views[v]
            out.update({(det, int(i)): (float(err) if np.isfinite(err) else math.inf)
                        for i, err in zip(state.detections[det].ids, e)})
    return out


def _held_out_exact(state: FitState, k: int, max_nfev: int) -> dict[tuple[int, int], float]:
    """:func:`held_out_errors` by refitting with the solver."""
    fitter, x = state.fitter, state.x
    views = list(fitter.prob.det_index)
    poses = {det: x[fitter.n_i + 6 * v: fitter.n_i + 6 * v + 6] for v, det in enumerate(views)}
    out: dict[tuple[int, int], float] = {}
    for fold in range(k):
        test = [d for v, d in enumerate(views) if v % k == fold]
        train = [d for d in views if d not in test]
        prob = _problem(state.detections, state.board, train, state.inliers)
        fit_t = _Fitter(prob, fitter.layout, fitter.template, state.options.jacobian)
        x0 = np.concatenate([x[:fitter.n_i]] + [poses[d] for d in train])
        x_t = fit_t.solve(x0, "linear", 1.0, max_nfev=max_nfev).x
        # the held-out views: their poses with the training fit's intrinsics held
        held = _Layout(names=[], fixed=dict(fit_t.params(x_t[:fit_t.n_i])))
        prob_h = _problem(state.detections, state.board, test, state.inliers)
        fit_h = _Fitter(prob_h, held, fitter.template, state.options.jacobian)
        x_h = fit_h.solve(np.concatenate([poses[d] for d in test]), "linear", 1.0, max_nfev=max_nfev).x
        # every corner of the held-out views, inliers of the full fit or not
        every = _problem(state.detections, state.board, test, {})
        fit_e = _Fitter(every, held, fitter.template, state.options.jacobian)
        e = np.linalg.norm(fit_e.project(x_h) - every.q, axis=1)
        for v, det in enumerate(test):
            ids = state.detections[det].ids
            ev = e[every.view == v]
            out.update({(det, int(i)): (float(err) if np.isfinite(err) else math.inf) for i, err in zip(ids, ev)})
    return out


def _capped_rms(errors: dict, keys) -> float | None:
    keys = list(keys)
    if not keys:
        return None
    e = np.minimum(np.array([errors[k] for k in keys]), CAP_PX)
    return float(np.sqrt(np.mean(e * e)))


def _bic(result: CalibResult) -> float | None:
    """The BIC of a fit on its inlier corners: n ln(RSS/n) + p ln(n), n = 2 x corners."""
    used = result.used_views
    r = np.concatenate([v.residuals_px[v.inliers].ravel() for v in used]) if used else np.zeros(0)
    n = r.size
    if n == 0:
        return None
    p = len(result.param_names) + 6 * len(used)
    rss = float(np.sum(r * r))
    return float(n * math.log(max(rss, 1e-300) / n) + p * math.log(n))


def _finite(v):
    return None if v is None or not math.isfinite(v) else float(v)


def _fit_candidate(detections, board, image_size, prior, options: FitOptions, circle, start,
                   folds: int) -> "_Candidate":
    """One candidate fitted, with its held-out errors; a candidate that cannot be fitted (a parameter
    outside its domain, a singular start, a NaN) comes back failed with the reason, never as an
    exception: one family's or term's failure does not end the selection."""
    try:
        result, state = fit_with_state(detections, board, image_size, prior=prior, options=options, circle=circle,
                                       init_model=start)
        return _Candidate(options, result, state, folds)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:  # ParameterError is a ValueError
        why = f"could not be fitted ({type(exc).__name__}: {exc})"
        return _Candidate(options, CalibResult(ok=False, message=f"FAILED: {options.label}: {why}", board=board,
                                               image_size=image_size), None, folds)


class _Candidate:
    """One fitted model: its result, state, held-out errors and its record for the selection table."""

    def __init__(self, options: FitOptions, result: CalibResult, state: FitState | None, folds: int):
        self.options, self.result, self.state = options, result, state
        self.family = family_of(options.model)
        self.errors = held_out_errors(state, folds) if state is not None and result.model is not None else {}
        self.cv = _capped_rms(self.errors, self.errors)
        self.bic = _bic(result) if result.model is not None else None
        self.unphysical = result.model is not None and bool(result.model.physical_problems())
        z = {}
        for t in options.terms:
            for n in self.term_params(t):
                sd = result.sigma.get(n)
                val = _term_value(result.model, n)
                if sd and val is not None and math.isfinite(sd) and sd > 0:
                    z[n] = abs(val) / sd
        self.z = z
        self.note = ""

    @property
    def label(self) -> str:
        return self.options.label

    def term_params(self, term: str) -> tuple[str, ...]:
        """The fitted values of ``term`` in this candidate's family."""
        return self.family.term_names(term, set(self.result.fixed) | set(self.family.fixed_theta))

    def significant(self, term: str) -> float:
        """The largest |value|/sigma among the term's parameters (0 if unknown)."""
        return max((self.z.get(n, 0.0) for n in self.term_params(term)), default=0.0)

    def status(self) -> str:
        if self.unphysical:
            return "unphysical"
        return "ok" if self.result.ok else "failed"

    def record(self) -> dict:
        rec = {"model": self.options.model, "terms": list(self.options.terms), "label": self.label,
               "status": self.status(), "rms_px": _finite(self.result.rms_px), "cv_rms_px": _finite(self.cv),
               "bic": _finite(self.bic), "n_params": len(self.result.param_names),
               "significance": {n: round(float(v), 2) for n, v in self.z.items() if math.isfinite(v)},
               "note": self.note or _first_problem(self.result)}
        if self.options.hold:  # a point of a profile (calibration/honesty.py), not a model to choose
            rec["held"] = {n: float(v) for n, v in self.options.hold}
        if self.result.model is not None and self.status() != "unphysical":
            rec["fitted"] = _json_model(self.result.model)
        return rec


def _json_model(model) -> dict:
    """The candidate's model as a calibration file's model sections (``get_model(d["model"]).from_dict(d)``
    rebuilds it), finite numbers only."""
    d = model.to_dict()
    ok = all(v is None or (isinstance(v, float) and math.isfinite(v)) or
             (isinstance(v, list) and all(math.isfinite(x) for x in v))
             for sec in d.values() if isinstance(sec, dict) for v in sec.values() if not isinstance(v, str))
    return d if ok else {}


def _term_value(model, name: str) -> float | None:
    """A fitted value of ``model`` by name: a θ entry or an extra (None where it has none)."""
    if model is None:
        return None
    return model.fitted_values().get(name)


def _first_problem(result: CalibResult) -> str:
    if result.ok:
        return ""
    parts = [p.strip() for p in result.message.split(";")]
    bad = [p for p in parts if any(w in p for w in ("ran to", "did not converge", "singular", "bound", "only", "could not",
                                                    "outside"))]
    return (bad[0] if bad else parts[0])[:300]


def _compare(parent: _Candidate, child: _Candidate) -> tuple[bool, str, float | None]:
    """Whether ``child`` (the parent plus terms) is better, the reason, and the held-out gain."""
    if child.result.model is None or child.status() != "ok":
        return False, f"failed ({_first_problem(child.result) or child.status()})", None
    common = parent.errors.keys() & child.errors.keys()
    a, b = _capped_rms(parent.errors, common), _capped_rms(child.errors, common)
    added = [t for t in child.options.terms if t not in parent.options.terms]
    z = max((child.significant(t) for t in added), default=0.0)
    zs = ", ".join(f"{n} at {child.z[n]:.1f} sigma" for t in added for n in child.term_params(t) if n in child.z)
    dbic = (child.bic - parent.bic) if child.bic is not None and parent.bic is not None else None
    bic = f", BIC {dbic:+.0f}" if dbic is not None else ""
    if a is None or b is None:
        # no view can be held out (fewer than 4): the fitted views' BIC decides, with its margin
        # (random sweep camera 5142, 3 views: a paraboloid kept at rms 1.03 px where radial
        # distortion gave 0.16 px)
        if z >= MIN_Z and dbic is not None and dbic < -BIC_MARGIN:
            return True, f"kept: too few views to hold any out, BIC lower by {-dbic:.0f}; {zs}", None
        return False, f"not kept: too few views to hold any out{bic}" + (f"; {zs}" if zs else ""), None
    gain = (a - b) / a if a > 0 else 0.0
    cv = f"held-out rms {a:.3f} -> {b:.3f} px ({-100 * gain:+.1f} %)"
    if z < MIN_Z:
        return False, f"not kept: not significant ({zs or 'no sigma'}); {cv}{bic}", gain
    if gain > MIN_GAIN:
        return True, f"kept: {cv}{bic}; {zs}", gain
    if gain > -MIN_GAIN / 2 and dbic is not None and dbic < -BIC_MARGIN:
        return True, f"kept: {cv} (within {100 * MIN_GAIN:.0f} %), BIC lower by {-dbic:.0f}; {zs}", gain
    return False, f"not kept: {cv}{bic}: the held-out views do not support it", gain


def held_out_gain(a: _Candidate, b: _Candidate) -> tuple[float | None, float | None, float | None]:
    """``(rms_a, rms_b, gain)``: the capped held-out rms of two candidates on the corners both
    predicted, and b's relative gain over a (None where there are none)."""
    common = a.errors.keys() & b.errors.keys()
    ra, rb = _capped_rms(a.errors, common), _capped_rms(b.errors, common)
    if ra is None or rb is None:
        return ra, rb, None
    return ra, rb, ((ra - rb) / ra if ra > 0 else 0.0)


def _prefer(chosen: _Candidate, other: _Candidate) -> tuple[bool, str]:
    """Whether the later family's winner ``other`` replaces ``chosen``, and why.

    As for a term: the held-out views decide, the BIC breaks a tie. A generic model (one that claims
    no device) nests the physical one it is compared with (its xi is free where theirs is 1, or set
    by their shape), so its xi must also differ from theirs by :data:`MIN_Z` sigmas: the data must
    contradict the device."""
    a, b, gain = held_out_gain(chosen, other)
    if gain is None:
        return False, f"too few views to hold any out; the {chosen.options.model} model is kept"
    dbic = other.bic - chosen.bic if other.bic is not None and chosen.bic is not None else None
    cv = f"held-out rms {b:.3f} px against {a:.3f} px of {chosen.label} ({-100 * gain:+.1f} %)" + (
        f", BIC {dbic:+.0f}" if dbic is not None else "")
    u_c = chosen.result.model.unified_theta() if chosen.result.model is not None else None
    u_o = other.result.model.unified_theta() if other.result.model is not None else None
    generic = not other.family.claims_device and chosen.family.claims_device
    if generic and u_c is not None and u_o is not None:
        xi_c, xi_u, sd = u_c["xi"], u_o["xi"], other.result.sigma.get("xi", math.nan)
        z = abs(xi_u - xi_c) / sd if sd and math.isfinite(sd) and sd > 0 else 0.0
        cv += f"; its xi = {xi_u:.4f} ± {sd:.4f}, {z:.1f} sigma from the {chosen.options.model}'s {xi_c:.4f}"
        if z < MIN_Z and gain <= STRONG_GAIN:
            return False, f"not chosen: {cv}: the data do not contradict the {chosen.options.model} model"
        if z < MIN_Z:  # its xi may be anything, but the device predicts the views far worse: refuted
            return True, (f"chosen instead: {cv}: not its xi, but the held-out views refute the "
                          f"{chosen.options.model} model (worse by more than {100 * STRONG_GAIN:.0f} %)")
    if gain > MIN_GAIN:
        return True, f"chosen instead: {cv}"
    if generic and u_c is None:  # no shape to test against: a device the views do not refute is kept
        return False, f"not chosen: {cv}: not better by {100 * MIN_GAIN:.0f} %, the {chosen.options.model} model is kept"
    if gain > -MIN_GAIN / 2 and dbic is not None and dbic < -BIC_MARGIN:
        return True, f"chosen instead: {cv} (within {100 * MIN_GAIN:.0f} %, the BIC decides)"
    return False, f"not chosen: {cv}: not better, the {chosen.options.model} model is kept"


def _ladders(prior: MirrorPrior, circle) -> tuple[list[tuple[type, tuple[str, ...], list[tuple[str, ...]]]],
                                                   list[str]]:
    """Per family the selection tries (every calibratable family of the registry, in its rank's
    order, that takes these datasheet values and is plausible for the image's circles): its base
    terms and the terms that may be added; and why the others are not tried."""
    out, skipped = [], []
    for fam in calibratable_families(MODELS):
        if not fam.tried_with(prior):
            skipped.append(f"{fam.name}: not tried: the datasheet values describe another family")
            continue
        why = fam.implausible_with(circle)
        if why:
            skipped.append(f"{fam.name}: not tried: {why}")
            continue
        terms = fam.terms_for(prior)
        adds = [(t,) for t in terms]
        if "radial" in terms and "tangential" in terms:
            # a decentred lens (or one off the mirror's axis) shows tangential distortion with little
            # radial: radial alone is then not kept, and tangential, fitted with it, never tried (sweep
            # camera 14013: a hyperbola of xi 0.985 with its lens 4 % of a off the axis called a
            # paraboloid + radial + tangential, the hyperbola 13 % worse with no tangential term)
            adds.append(("radial", "tangential"))  # fitted only where radial alone is not kept
        out.append((fam, tuple(fam.base_terms), adds))
    return out, skipped


def _allowed(terms: set[str], add: str) -> bool:
    if add in terms:
        return False
    if add == "tangential":
        return "radial" in terms and "tilt" not in terms
    if add == "tilt":
        return "tangential" not in terms
    return True


def quick_model(detections: list[Detection], board: Board, image_size: tuple[int, int], *,
                prior: MirrorPrior = MirrorPrior(), circle=None, settings: FitOptions = FitOptions(),
                init_model=None) -> CalibResult:
    """A model good enough to look for the boards that were missed (no selection, no held-out views):
    the first physical family's base where it is a calibration, else the generic model with radial
    distortion."""
    fams = calibratable_families(MODELS)
    first = next((f for f in fams if f.claims_device and f.tried_with(prior)), fams[0])
    generic = next((f for f in fams if not f.claims_device), None)
    try:
        result = fit_calibration(detections, board, image_size, prior=prior, circle=circle, init_model=init_model,
                                 options=replace(settings, model=first.name, distortion=False, tangential=False,
                                                 tilt=False, offset=False))
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        result = CalibResult(ok=False, message=f"FAILED: {first.name}: could not be fitted ({exc})")
    if result.ok or generic is None:
        return result
    try:
        other = fit_calibration(detections, board, image_size, circle=circle, init_model=init_model,
                                options=replace(settings, model=generic.name, distortion=True, tangential=False,
                                                tilt=False, offset=False))
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        return result
    return other if other.model is not None and (other.ok or result.model is None) else result


def select_model(detections: list[Detection], board: Board, image_size: tuple[int, int], *,
                 prior: MirrorPrior = MirrorPrior(), circle=None, settings: FitOptions = FitOptions(),
                 folds: int = FOLDS, init_model=None,
                 progress: Callable[[str, int, int], None] | None = None) -> CalibResult:
    """Fit the model families and their terms, and keep what the held-out views support.

    Parameters
    ----------
    detections, board, image_size, prior, circle, init_model : as for
        :func:`panocal.calibration.fit.fit_calibration`.
    settings : robustness settings (loss, outlier thresholds, ...); its model and terms are ignored.
    folds : groups of views for the held-out criterion.
    progress : ``progress("select", done, total)``.

    Returns
    -------
    The chosen model's :class:`CalibResult`, with ``selection`` recording every candidate and decision,
    its physical numbers' 1-sigmas covering what the views leave open, and the families the views
    cannot tell from it (:mod:`panocal.calibration.honesty`).
    """
    report = progress or (lambda stage, i, n: None)
    base_settings = replace(settings, distortion=False, tangential=False, tilt=False, offset=False)
    tried: list[_Candidate] = []
    ladders, reasons = _ladders(prior, circle)
    winners: list[_Candidate] = []
    budget = sum(1 + len(adds) for _, _, adds in ladders)
    warm = init_model

    def fit(options: FitOptions, start) -> _Candidate:
        report("select", min(len(tried), budget - 1), budget)
        cand = _fit_candidate(detections, board, image_size, prior, options, circle, start, folds)
        tried.append(cand)
        return cand

    usable = sum(1 for d in detections if d.found and d.n_corners >= 6)
    if usable < settings.min_views or not ladders:
        # too few views (or nothing to try): no family changes that; the first fit says why
        family = ladders[0][0] if ladders else calibratable_families(MODELS)[0]
        current = fit(base_settings.with_terms(family.name, ()), warm)
        return replace(current.result, ok=False, selection=_selection(tried, None, reasons, folds))
    for family, base_terms, adds in ladders:
        skip = _fixed_too_far(family, tried)
        if skip:
            reasons.append(skip)
            continue
        if not family.claims_device and winners:
            # the generic model asks one question of the physical winner: does a free xi predict better?
            # it starts from the winner's distortion terms (radial at least)
            best = min(winners, key=lambda c: c.cv if c.cv is not None else math.inf)
            base_terms = tuple(t for t in ("radial", "tangential") if t in best.options.terms
                               and t in family.fit_terms) or tuple(base_terms)
            adds = [a for a in adds if a[0] not in base_terms]
        current = fit(base_settings.with_terms(family.name, base_terms), warm)
        if current.unphysical and "radial" in family.fit_terms and "radial" not in base_terms:
            # a shape run to its limit may be lens distortion the base cannot hold: the family with it, afresh
            current.note = current.record()["note"]
            child = fit(base_settings.with_terms(family.name, (*base_terms, "radial")), None)
            reasons.append(f"{current.label}: unphysical ({current.note}); {child.label}: {child.status()}"
                           + (" and the family goes on from it" if child.status() == "ok" else ""))
            if child.status() == "ok":
                child.note = "tried because the base ran to its limit"
                current = child
        if current.status() != "ok":
            why = current.record()["note"] or current.status()
            reasons.append(f"{current.label}: {current.status()} ({why}); the {family.name} family is not used")
            if current.unphysical:
                current.note = why
            continue
        if family.claims_device:
            warm = current.result.model
        grown = True
        while grown:
            grown = False
            options = [a for a in adds if all(_allowed(set(current.options.terms) | set(a[:i]), t)
                                              for i, t in enumerate(a))]
            children = [fit(base_settings.with_terms(family.name, current.options.terms + a), current.result.model)
                        for a in options if len(a) == 1]
            decided = [(c, *_compare(current, c)) for c in children]
            # a step of two terms only where its first alone was not kept (radial with tangential)
            kept = {t for c, keep, _, _ in decided if keep for t in c.options.terms}
            combos = [fit(base_settings.with_terms(family.name, current.options.terms + a), current.result.model)
                      for a in options if len(a) > 1 and a[0] not in kept]
            decided += [(c, *_compare(current, c)) for c in combos]
            for c, keep, why, _gain in decided:
                c.note = why
            good = [(c, gain) for c, keep, why, gain in decided if keep]
            for c, keep, why, _gain in decided:
                reasons.append(f"{family.name}: + {' + '.join(t for t in c.options.terms if t not in current.options.terms)}"
                               f": {why}")
            if good:
                # the best held-out gain; without held-out views, the lowest BIC
                best = max(good, key=lambda cg: (cg[1] if cg[1] is not None else 0.0,
                                                 -cg[0].bic if cg[0].bic is not None else 0.0))[0]
                # a lens tilt and tangential distortion are nearly the same image change (a decentred
                # lens is a small tilt): where both predict alike, the physical one is kept
                tilt = [c for c, _ in good if "tilt" in c.options.terms and "tilt" not in current.options.terms]
                if tilt and best is not tilt[0] and tilt[0].cv is not None and best.cv is not None \
                        and tilt[0].cv <= best.cv * (1 + MIN_GAIN):
                    reasons.append(f"{family.name}: the lens tilt and {' + '.join(best.options.terms)} predict the "
                                   f"held-out views alike ({tilt[0].cv:.3f} and {best.cv:.3f} px): the tilt, a "
                                   "physical defect of the mount, is kept")
                    best = tilt[0]
                current = best
                grown = True
        winners.append(current)
        if family.claims_device:
            warm = current.result.model  # the next family starts where this one ended
    report("select", budget, budget)

    if not winners:
        return _all_failed(tried, reasons, folds)
    chosen = winners[0]
    for other in winners[1:]:
        better, why = _prefer(chosen, other)
        reasons.append(f"{other.label}: {why}")
        if better:
            chosen = other
    chosen = _no_reflection_tie_break(chosen, winners, circle, reasons)
    refit = lambda options: fit(options, chosen.result.model)  # noqa: E731
    generic = next((f for f, _, _ in ladders if not f.claims_device), None)
    probe = _free_xi_probe(chosen, tried, generic, base_settings, refit)
    result = honesty.honest_result(chosen, tried, winners + ([probe] if probe is not None else []), refit, reasons,
                                   MIN_GAIN, held_out_gain, no_reflection=not _reflection_seen(circle))
    selection = _selection(tried, chosen, reasons, folds)
    selection["ambiguous"] = list(result.ambiguous)
    held = f"held-out rms {chosen.cv:.3f} px" if chosen.cv is not None else \
        "no held-out rms: fewer than 4 views, so no view could be held out and the simplest model is kept"
    return replace(result, selection=selection,
                   message=f"{result.message}; model chosen from the data: {chosen.label} "
                           f"({held}; {len(tried)} candidates)")


def _free_xi_probe(chosen: _Candidate, tried: list[_Candidate], generic, base_settings: FitOptions,
                   refit: Callable[[FitOptions], _Candidate]) -> _Candidate | None:
    """Where the chosen family fixes xi (a paraboloid's 1): the generic model with xi free and
    without lens distortion, the chosen one's other terms kept, or None (fitted unless tried).

    The generic model's ladder starts from the winner's distortion (it nests the device, so that its
    xi tests the device's), where xi and k1 change the image almost alike (docs/maths.md §2): its xi
    is then barely determined, and it predicts the held-out views worse than the device for its two
    more numbers. A free xi *instead of* the distortion is the other reading of the same images
    (sweep camera 10020: a unified camera of xi 1.075 with no distortion, called a paraboloid with
    k1 = -0.038 at 18 sigma; the generic model with radial distortion put xi at 0.97 ± 0.32 and
    predicted 8 % worse). It chooses nothing: where it predicts alike with xi away from the fixed
    value, :func:`panocal.calibration.honesty.honest_result` names the generic model as one the
    images cannot tell from the chosen one, and its xi."""
    if generic is None or not chosen.family.fixed_theta:  # the generic model fixes nothing
        return None
    terms = tuple(t for t in chosen.options.terms if t not in ("radial", "tangential") and t in generic.fit_terms)
    for c in tried:
        if c.family is generic and set(c.options.terms) == set(terms):
            return c
    probe = refit(base_settings.with_terms(generic.name, terms))
    probe.note = (f"a probe of {chosen.label}'s fixed " + ", ".join(chosen.family.fixed_theta)
                  + ": xi free instead of the lens distortion, not a model to choose")
    return probe


def _circle_found(circle) -> bool:
    """Whether the image's circle was found (so that its centre could be looked at for a dark disc)."""
    return circle is not None and bool(getattr(circle, "ok", False))


def _no_reflection(circle) -> bool:
    """Whether the image's circle was found and shows no dark disc at its centre (which a mirror
    camera's images show: its lens' own reflection): the evidence a choice may rest on."""
    return _circle_found(circle) and not getattr(circle, "hole_radius_px", None)


def _reflection_seen(circle) -> bool:
    """Whether the images show the dark disc a mirror camera's lens leaves at the centre. Without the
    image's circle nothing was seen either way, and nothing in the images says mirror: the honesty
    step then names the lens a mirror family's projection is (sweep camera 19235: an equisolid
    fisheye of 180 degrees whose rim the frame cut, its circle not found, called a paraboloid with
    Kannala-Brandt not named)."""
    return _circle_found(circle) and bool(getattr(circle, "hole_radius_px", None))


def _no_reflection_tie_break(chosen: _Candidate, winners: list[_Candidate], circle, reasons: list[str]) -> _Candidate:
    """Of device families that predict the held-out views alike (within :data:`MIN_GAIN`), the one
    whose images show no lens reflection (a fisheye lens) where the images show none: a mirror
    camera's images show its lens' own reflection as a dark disc at the centre."""
    if not (_no_reflection(circle) and chosen.family.shows_lens_reflection):
        return chosen
    for w in winners:
        if w is chosen or w.family.shows_lens_reflection is not False or w.status() != "ok":
            continue
        _, _, gain = held_out_gain(chosen, w)
        if gain is not None and gain >= -MIN_GAIN:
            reasons.append(f"{w.label}: chosen instead of {chosen.label}, which predicts the held-out views alike: "
                           "the images show no dark disc at the centre, which a mirror camera shows (its lens' own "
                           "reflection)")
            return w
    return chosen


def _fixed_too_far(family, tried: list[_Candidate]) -> str | None:
    """Why a family that fixes a θ entry (a paraboloid's xi = 1) is not worth trying: the first fitted
    candidate with that entry free put it more than :data:`FIXED_GAP` away (None: try it)."""
    first = next((c for c in tried if c.status() == "ok" and c.result.model is not None), None)
    if first is None or not family.fixed_theta:
        return None
    u = first.result.model.unified_theta()
    if u is None:
        return None
    for n, v in family.fixed_theta.items():
        if n in u and n not in first.family.fixed_theta and abs(u[n] - v) > FIXED_GAP:
            return (f"{family.name}: not tried: the {first.label} fit's {n} = {u[n]:.3f} is far from this family's "
                    f"{v:g}")
    return None


def _all_failed(tried: list[_Candidate], reasons: list[str], folds: int) -> CalibResult:
    """The failed result when no candidate is a calibration: one line naming the best candidate's rms,
    why it failed, and what to try."""
    fitted = [c for c in tried if c.result.model is not None and c.result.rms_px is not None
              and math.isfinite(c.result.rms_px)]
    best = min(fitted, key=lambda c: c.result.rms_px, default=None)
    selection = _selection(tried, None, reasons, folds)
    if best is None:
        why = "; ".join(dict.fromkeys(f"{c.label}: {c.record()['note'] or c.status()}" for c in tried[:3]))
        base = tried[0].result if tried else CalibResult(ok=False, message="")
        return replace(base, ok=False, selection=selection,
                       message=f"FAILED: no model could be fitted to these views ({why}); check that --board gives "
                               "the printed board (inner corners COLSxROWS and the square size) and that every "
                               "image comes from this one camera")
    rms = best.result.rms_px
    if all(c.unphysical or c.result.rms_px is None or c.result.rms_px <= best.result.rms_px * 1.5 for c in fitted) \
            and rms <= 3.0:
        hint = "the views fit only numbers that describe no mirror: try --model unified (a generic central camera)"
    else:
        hint = ("check that --board gives the printed board (inner corners COLSxROWS and the square size), that "
                "every image comes from this one camera, and drop blurred views")
    return replace(best.result, ok=False, selection=selection,
                   message=f"FAILED: no model fits these views: the best of {len(tried)} candidates, {best.label}, "
                           f"reached rms {rms:.2f} px ({best.record()['note'] or best.status()}); {hint}")


def _selection(tried: list[_Candidate], chosen: _Candidate | None, reasons: list[str], folds: int) -> dict:
    return {"criterion": f"reprojection error of held-out views ({folds}-fold over views, each corner's error "
                         f"capped at {CAP_PX:g} px); a term is kept when it lowers it by more than "
                         f"{100 * MIN_GAIN:.0f} % (or, within that, lowers the BIC by more than {BIC_MARGIN:g}) "
                         f"and one of its parameters is at {MIN_Z:g} sigma or more",
            "folds": folds, "candidates": [c.record() for c in tried],
            "chosen": chosen.label if chosen is not None else None, "reasons": reasons}
