"""Fit a calibratable camera-model family to board corners (docs/maths.md §2, §11).

Any family of :data:`panocal.models.MODELS` whose class is ``calibratable`` is fitted here, through
what the family declares (:class:`~panocal.models.family.CalibrationFamily`): the optimiser works
in the family's solver vector θ (a catadioptric family's unified parameters ξ, γ, c, distortion
and tilt; a fisheye lens's focal lengths, c and angle polynomial), builds the family's model at a
relative size, and at the end turns it into the family's physical numbers (a mirror's a, b, e and
a lens's f), with one datasheet value fixing the absolute size (:class:`MirrorPrior`), or none,
in which case the numbers are relative. No family is named in this module.

Optional terms (:class:`FitOptions`; a family lists those it has): radial and tangential lens
distortion, a lens tilt about its own centre (the camera stays central), and a lens offset from
the mirror's focus (non-central; projection then solves for the reflection point, and the offset
needs the metric size). Where a family's shape and its lens distortion are degenerate together
(a hyperbola's ξ and k1, k2: docs/maths.md §2), the family frees only what the views can tell
apart (``term_names``: k1 alone with ξ free) and the uncertainty of its physical numbers says how
much the views leave open (:mod:`panocal.calibration.honesty`).

The procedure:

1. starts without a user guess: the principal point from the mirror's rim circle (or the image
   centre); the line-image γ (Mei's at ξ = 1); the family's starts from them (a multi-start over ξ);
   each board's pose from a homography between the board plane and the lifted rays;
2. Levenberg-Marquardt (:mod:`panocal.calibration.lm`) on the reprojection error with the analytic
   Jacobian (the intrinsics touch every residual, a pose only its own view's: each step goes
   through the Schur complement on the intrinsics) and a robust loss: the base first, then the
   lens terms, then the metric terms at the datasheet's size;
3. rejection of outlier corners and of views whose error is far above the others, each with a
   reason, then a final fit without the robust loss on what remains;
4. 1-sigma uncertainties from the covariance ``s² (JᵀJ)⁻¹`` at the solution, propagated to the
   family's derived values (a hyperbola's f, b/a, a, b, e).

A fit that does not converge comes back as ``CalibResult(ok=False, message)``; it never fails
silently.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from panocal.calibration import families, lm
from panocal.calibration.boards import Board
from panocal.calibration.fitter import AXIS_NAMES, _Fitter, _Layout, _Problem, _initial_poses, _poses_for, _problem, \
    _rms
from panocal.calibration.result import CalibResult, Detection, ViewResult
from panocal.calibration.start import init_gamma_from_lines
from panocal.errors import ParameterError
from panocal.geometry import T_from_rt
from panocal.models import MODELS, CameraModel
from panocal.models.family import calibratable_families

__all__ = ["FAMILIES", "TERMS", "FitOptions", "FitState", "MirrorPrior", "fit_calibration", "fit_with_state",
           "family_of"]

#: The families the fitter knows, in the order model selection tries them (from the registry).
FAMILIES: tuple[str, ...] = tuple(m.name for m in calibratable_families(MODELS))
#: The optional terms any family may have, in FitOptions' order.
TERMS = ("tilt", "radial", "tangential", "offset")
#: what each term is, for messages
TERM_PHRASE = {"tilt": "the lens tilt", "radial": "radial distortion", "tangential": "tangential distortion",
               "offset": "the lens offset"}


def family_of(name: str) -> type[CameraModel]:
    """The calibratable family registered as ``name`` (ParameterError otherwise)."""
    cls = MODELS.get(name)
    if cls is None or not cls.calibratable:
        raise ParameterError(f"unknown model family {name!r}; known: {', '.join(FAMILIES)}")
    return cls


@dataclass(frozen=True)
class MirrorPrior:
    """Datasheet values of the mirror, metres (all optional).

    One of ``a``, ``b``, ``e`` or ``rim_radius`` fixes the absolute size. ``b_over_a`` (or two of a,
    b, e) fixes the shape, i.e. xi, which is what lets lens distortion be fitted (docs/maths.md §2).
    """

    a: float | None = None
    b: float | None = None
    e: float | None = None
    rim_radius: float | None = None
    b_over_a: float | None = None

    def __post_init__(self):
        for name in ("a", "b", "e", "rim_radius", "b_over_a"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ParameterError(f"mirror prior: {name} must be a positive number, got {v!r}")
        lengths = [n for n in ("a", "b", "e") if getattr(self, n) is not None]
        if self.rim_radius is not None and lengths:
            raise ParameterError("mirror prior: give the rim radius or one of a, b, e, not both "
                                 "(either fixes the size on its own)")
        if len(lengths) == 3:
            raise ParameterError("mirror prior: give at most two of a, b, e (e = sqrt(a² + b²))")
        if len(lengths) == 2:
            if "e" in lengths:
                other = self.a if self.a is not None else self.b
                if not self.e > other:
                    raise ParameterError(f"mirror prior: e ({self.e}) must exceed a and b (e² = a² + b²)")
            implied = self._ratio_from_lengths()
            if self.b_over_a is not None and not math.isclose(implied, self.b_over_a, rel_tol=1e-6):
                raise ParameterError(f"mirror prior: b/a = {self.b_over_a} contradicts a, b, e (which give {implied:.6g})")

    def implied_ratio(self) -> float | None:
        """b/a from the prior, if it fixes the shape."""
        if self.b_over_a is not None:
            return self.b_over_a
        return self._ratio_from_lengths()

    def _ratio_from_lengths(self) -> float | None:
        a, b, e = self.a, self.b, self.e
        if a is not None and b is not None:
            return b / a
        if a is not None and e is not None:
            return math.sqrt(e * e - a * a) / a
        if b is not None and e is not None:
            return b / math.sqrt(e * e - b * b)
        return None

    @property
    def has_scale(self) -> bool:
        return any(getattr(self, n) is not None for n in ("a", "b", "e", "rim_radius"))

    def describe(self) -> str:
        given = [f"{n} = {getattr(self, n):g} m" for n in ("a", "b", "e", "rim_radius") if getattr(self, n) is not None]
        if self.b_over_a is not None:
            given.append(f"b/a = {self.b_over_a:g}")
        return ", ".join(given)


@dataclass(frozen=True)
class FitOptions:
    """The family and the optional terms to fit beyond its base (and the board poses), and the
    robustness settings.

    Attributes
    ----------
    model : the family's name (:data:`FAMILIES`).
    distortion : fit radial lens distortion (the family says which coefficients: ``term_names``).
    tangential : fit tangential distortion p1, p2 as well. It is nearly degenerate with the lens
        tilt and the principal point (a decentred lens *is* a small tilt), so it cannot be combined
        with ``tilt``.
    tilt : fit the lens tilt about its centre (rad; the camera stays central).
    offset : fit the lens offset from the mirror's focus (m; non-central; needs the mirror's size).
    loss, f_scale_px : robust loss of the first rounds (scipy names) and its scale, px.
    outlier_px : corners with a residual above this are outliers; None chooses 5 robust sigmas
        (at least 1 px).
    view_rms_factor : views whose RMS is this many times the median (and above 1 px) are dropped.
    max_rms_px : a fit whose RMS stays above this has not converged.
    min_views : fewer usable views is an error.
    xi_starts : the multi-start of a family with a free xi.
    jacobian : ``"analytic"`` (the default, see ``_Fitter.jacobian``) or ``"finite-differences"``
        (scipy's, grouped by ``jac_sparsity``; slower, for cross-checking).
    hold : θ entries held at given values, ((name, value), ...): a point of a profile over them
        (:mod:`panocal.calibration.honesty`).
    """

    model: str = "hyperbolic"
    distortion: bool = False
    tangential: bool = False
    tilt: bool = False
    offset: bool = False
    loss: str = "soft_l1"
    f_scale_px: float = 1.0
    outlier_px: float | None = None
    view_rms_factor: float = 3.0
    max_rms_px: float = 3.0
    min_views: int = 3
    xi_starts: tuple[float, ...] = (0.98, 0.9, 0.75, 0.5)
    jacobian: str = "analytic"
    hold: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        family = family_of(self.model)
        for t in self.terms:
            if t not in family.fit_terms:
                having = [f"the {m} model" for m in FAMILIES if t in family_of(m).fit_terms]
                raise ParameterError(
                    f"{TERM_PHRASE[t]} is not a term of the {self.model} model (its terms: "
                    f"{', '.join(family.fit_terms) or 'none'}); {' and '.join(having) or 'no model'} "
                    f"{'has' if len(having) == 1 else 'have'} it")

    @property
    def terms(self) -> tuple[str, ...]:
        """The optional terms, by name: a subset of :data:`TERMS`."""
        return tuple(t for t, on in (("tilt", self.tilt), ("radial", self.distortion),
                                     ("tangential", self.tangential), ("offset", self.offset)) if on)

    @property
    def label(self) -> str:
        """``"hyperbolic"``, ``"paraboloid + radial + tangential"``, ``"unified + radial (xi held at 1.25)"``"""
        held = ", ".join(f"{n} held at {v:.4g}" for n, v in self.hold)
        return " + ".join((self.model,) + self.terms) + (f" ({held})" if held else "")

    def with_terms(self, model: str, terms) -> "FitOptions":
        """A copy fitting the family ``model`` with exactly the optional ``terms``."""
        terms = set(terms)
        return replace(self, model=model, tilt="tilt" in terms, distortion="radial" in terms,
                       tangential="tangential" in terms, offset="offset" in terms)

    @classmethod
    def for_model(cls, model, **settings) -> "FitOptions":
        """The options that refit exactly the family and the terms a fitted ``model`` has."""
        return cls(model=model.name, **settings).with_terms(model.name, model.fitted_terms())


@dataclass
class FitState:
    """Where a fit ended, for refits of parts of its views (the model selection's held-out folds).

    ``fitter`` and ``x`` (its full vector: intrinsics, then one pose per view of ``fitter.prob``),
    ``inliers`` (detection index -> (n_corners,) bool) and ``detections``, ``board``, ``options``."""

    fitter: _Fitter
    x: NDArray
    inliers: dict[int, NDArray]
    detections: list[Detection]
    board: Board
    options: FitOptions


def fit_calibration(detections: list[Detection], board: Board, image_size: tuple[int, int], *,
                    prior: MirrorPrior = MirrorPrior(), options: FitOptions = FitOptions(),
                    circle=None, init_model: CameraModel | None = None) -> CalibResult:
    """Calibrate one camera from board detections, with the model family and terms of ``options``.

    :func:`panocal.calibration.select.select_model` chooses those from the data instead.

    Parameters
    ----------
    detections : one per image, from :func:`panocal.calibration.detect.detect_all` (or made by hand).
    board : the board.
    image_size : (width, height) of the images, px.
    prior : datasheet values of the mirror, if any.
    options : optional terms and robustness settings.
    circle : the mirror's rim/hole circle in the image (attributes cx, cy, rim_radius_px,
        hole_radius_px), used for the initial principal point and the model's image limits.
    init_model : a previous estimate to start from, of any family (skips the line initialisation and
        multi-start where the family can start from it).

    Returns
    -------
    CalibResult (falsy with a message when the fit fails).
    """
    return fit_with_state(detections, board, image_size, prior=prior, options=options, circle=circle,
                          init_model=init_model)[0]


def fit_with_state(detections: list[Detection], board: Board, image_size: tuple[int, int], *,
                   prior: MirrorPrior = MirrorPrior(), options: FitOptions = FitOptions(), circle=None,
                   init_model: CameraModel | None = None) -> tuple[CalibResult, FitState | None]:
    """:func:`fit_calibration`, and the :class:`FitState` it ended in (None when it failed early).

    The steps of docs/maths.md §11: the usable views; the stages' layouts and the starts; the robust
    stages (multi-start); :func:`lm.fit_rounds` (outliers out, plain least squares, covariance);
    the result with its checks.
    """
    t_start = time.perf_counter()
    _check_options(options, prior)
    views, keep = _usable_views(detections)
    failed = lambda message: (CalibResult(ok=False, message=message, views=views, board=board,  # noqa: E731
                                          image_size=image_size), None)
    if len(keep) < options.min_views:
        return failed(f"only {len(keep)} view(s) with a detected board; at least {options.min_views} are needed")
    plan = _plan(options, prior, init_model)
    starts = _starts(detections, board, image_size, keep, options, plan, circle)
    staged = _robust_stages(detections, board, keep, options, prior, circle, plan, starts)
    if isinstance(staged, str):
        return failed(staged)
    fitter, x, attempts = staged
    inliers: dict[int, NDArray] = {}
    rounds = _ViewRounds(fitter, detections, board, keep, inliers, options)
    try:
        out = lm.fit_rounds(rounds, x, outlier_px=options.outlier_px, robust=False)
    except _TooFewViews as e:
        for k, why in rounds.rejected.items():
            views[k] = ViewResult(file=detections[k].file, used=False, reason=why, method=detections[k].method)
        return failed(f"only {e.n_views} view(s) left after rejecting outliers; at least {options.min_views} are "
                      "needed")
    fitter, x = out.problem.fitter, out.x
    result = _result(detections, board, image_size, prior, options, circle, views, plan, attempts, rounds, out,
                     time.perf_counter() - t_start)
    return result, FitState(fitter, x, dict(inliers), detections, board, options)


def _usable_views(detections: list[Detection]) -> tuple[list[ViewResult], list[int]]:
    """Every image's :class:`ViewResult` so far (why a board was not used) and the indices of the
    detections with a board of at least 6 corners."""
    views = [ViewResult(file=d.file, used=False, reason=d.reason or "board not found", method=d.method)
             if not d.found else ViewResult(file=d.file, used=True, method=d.method) for d in detections]
    keep = [k for k, d in enumerate(detections) if d.found and d.n_corners >= 6]
    for k, d in enumerate(detections):
        if d.found and d.n_corners < 6:
            views[k] = ViewResult(file=d.file, used=False, reason=f"only {d.n_corners} corners", method=d.method)
    return views, keep


@dataclass
class _Plan:
    """What the stages free, for one family: ``base`` (stage 1's layout: the family's base θ entries
    and the tilt), ``later`` (the lens terms' entries, stage 2), ``metric`` (the metric terms'
    entries, stage 3, at the datasheet's size), ``fixed`` (name -> why it was held, for the message)
    and ``warm`` (θ entries of a previous model, or None)."""

    family: type
    base: _Layout
    later: list[str]
    metric: list[str]
    fixed: dict[str, str]
    warm: dict[str, float] | None


def _plan(options: FitOptions, prior: MirrorPrior, init_model: CameraModel | None) -> _Plan:
    """Stage 1 fits the family's base (its shape, focal length and centre, those the family or the
    datasheet fix aside) and the tilt; stage 2 adds the lens terms, everything free together (the
    family frees only the coefficients the views can tell from its shape: ``term_names``); stage 3
    the metric terms. A previous model's lens values start the lens terms in stage 1."""
    family = family_of(options.model)
    fixed = dict(family.fixed_theta)
    notes: dict[str, str] = {}
    for n, (v, why) in family.prior_theta(prior).items():
        fixed[n], notes[n] = v, why
    for n, v in options.hold:
        fixed[n], notes[n] = float(v), "held for the profile"
    held = set(fixed)
    centre = list(AXIS_NAMES) if options.tilt else list(family.centre_names)
    names: list[str] = []
    for n in family.base_theta:
        if n in fixed:
            continue
        if n in family.centre_names:
            if n == family.centre_names[0]:
                names += centre
            continue
        names.append(n)
    if options.tilt:
        names += list(family.term_names("tilt", held))
    lens = [n for t in options.terms if t != "tilt" and t not in family.metric_terms
            for n in family.term_names(t, held) if n not in names]
    metric = [n for t in options.terms if t in family.metric_terms for n in family.term_names(t, held)]
    warm = init_model.start_theta(family) if init_model is not None else None
    if warm is not None:
        warm = {n: v for n, v in warm.items() if n not in fixed}
        if any(warm.get(n, 0.0) for n in lens):  # a fit that starts near its answer: everything at once
            names, lens = names + lens, []
    return _Plan(family, _Layout(names=names, fixed=fixed), lens, metric, notes, warm)


def _starts(detections, board: Board, image_size, keep: list[int], options: FitOptions, plan: _Plan,
            circle) -> list[dict[str, float]]:
    """The starts of stage 1, as θ entries: the previous model's, else the family's starts from the
    principal point of the rim circle (or the image centre), the line-image γ (or the rim's radius)
    and the options' ξ."""
    if plan.warm is not None:
        return [plan.warm]
    w, h = image_size
    ok_circle = circle is not None and getattr(circle, "ok", True)
    c0 = np.array([circle.cx, circle.cy]) if ok_circle else np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    rim_px = getattr(circle, "rim_radius_px", None) if ok_circle else None
    gamma0 = init_gamma_from_lines([detections[k].corners_px for k in keep], [detections[k].ids for k in keep],
                                   board, c0)
    if gamma0 is None:  # fall back on the rim: the rim circle near the horizon
        gamma0 = float(rim_px or getattr(circle, "rim_radius_px", None) or 0.45 * min(w, h))
    return plan.family.start_thetas((float(c0[0]), float(c0[1])), gamma0, rim_px, options.xi_starts)


def _start_labels(starts: list[dict[str, float]]) -> list[str]:
    """What tells the starts apart (``"xi0 = 0.98"``), for the attempts' note."""
    varying = [n for n in starts[0] if len({round(s.get(n, 0.0), 9) for s in starts}) > 1] if len(starts) > 1 else []
    return [", ".join(f"{n}0 = {s[n]:.3g}" for n in varying) or "start" for s in starts]


def _robust_stages(detections, board: Board, keep: list[int], options: FitOptions, prior: MirrorPrior, circle,
                   plan: _Plan, starts) -> tuple[_Fitter, NDArray, list[str]] | str:
    """The robust rounds: stage 1 from each start until one converges (the lowest cost wins), then
    stage 2 (the lens terms) and stage 3 (the metric terms, at the datasheet's size). Returns
    ``(fitter, x, attempts)``, or why it failed."""
    family = plan.family
    template = family.fit_template(1.0)
    defaults = dict(zip(family.theta_names, (float(v) for v in template.theta)))
    best = None
    attempts = []
    prob = _problem(detections, board, keep, {})

    def value(vals: dict, n: str) -> float:
        if n in AXIS_NAMES:
            n = family.centre_names[AXIS_NAMES.index(n)]
        return float(vals.get(n, defaults.get(n, 0.0)))

    for start, label in zip(starts, _start_labels(starts)):
        fitter = _Fitter(prob, plan.base, template, options.jacobian)
        vals = {**(plan.warm or {}), **start}
        lo, hi = fitter.bounds()
        x_i0 = np.clip([value(vals, n) for n in plan.base.names], lo[:fitter.n_i] + 1e-9, hi[:fitter.n_i] - 1e-9)
        try:
            poses0 = _initial_poses(fitter, x_i0, detections, board, keep)
        except ValueError as exc:  # a start the family's model refuses (ParameterError)
            attempts.append(f"{label}: {exc}")
            continue
        if poses0 is None:
            attempts.append(f"{label}: no initial pose")
            continue
        res = fitter.solve(np.concatenate([x_i0, poses0]), options.loss, options.f_scale_px)
        rms = _rms(fitter.residuals(res.x))
        attempts.append(f"{label}: rms {rms:.3g} px")
        same = best is not None and res.success and best[1].success and _same_minimum(best[1], res, fitter.n_i)
        if best is None or res.cost < best[1].cost:
            best = (fitter, res)
        if res.success and rms <= options.max_rms_px:
            break
        if same:
            # two starts ended in one minimum (a fisheye's hyperbola: every start at xi's bound, 0.4
            # to 0.8 s each): the starts between them lead there too, and the rest are further off
            attempts.append("the starts left: not tried (two starts ended in the same minimum)")
            break
    if best is None:
        return "could not initialise any board pose; " + "; ".join(attempts)
    fitter, res = best
    x = res.x

    def extend(x_prev: NDArray, old: _Fitter, new: _Layout) -> NDArray:
        vals = {**(plan.warm or {}), **dict(zip(old.layout.names, x_prev[:old.n_i])), **old.layout.fixed}
        return np.concatenate([[value(vals, n) if n not in vals else vals[n] for n in new.names],
                               x_prev[old.n_i:]])

    if plan.later:
        new = _Layout(names=plan.base.names + plan.later, fixed=plan.base.fixed)
        x = extend(x, fitter, new)
        fitter = _Fitter(prob, new, template, options.jacobian)
        x = fitter.solve(x, options.loss, options.f_scale_px).x
    if plan.metric:
        ok_circle = circle is not None and getattr(circle, "ok", True)
        rim_px = getattr(circle, "rim_radius_px", None) if ok_circle else None
        size = fitter.model(x[:fitter.n_i]).scale_from_prior(prior, rim_px)
        if size is None:
            return "the rim radius prior needs the mirror's rim circle in the images, which was not found"
        new = _Layout(names=fitter.layout.names + plan.metric, fixed=fitter.layout.fixed)
        x = extend(x, fitter, new)
        fitter = _Fitter(prob, new, family.fit_template(size), options.jacobian)
        x = fitter.solve(x, options.loss, options.f_scale_px).x
    return fitter, x, attempts


def _same_minimum(a: lm.Solution, b: lm.Solution, n_i: int) -> bool:
    """Whether two converged solves ended in one minimum: costs within 1e-5 of each other and the
    camera's entries (the first ``n_i`` of ``x``) within 1e-4 (relative) or 1e-4 (what two starts
    that converge to one point leave between them: 2e-5 of gamma on a fisheye's hyperbola)."""
    return (abs(a.cost - b.cost) <= 1e-5 * max(abs(a.cost), abs(b.cost), 1e-300)
            and bool(np.allclose(a.x[:n_i], b.x[:n_i], rtol=1e-4, atol=1e-4)))


class _TooFewViews(Exception):
    def __init__(self, n_views: int):
        super().__init__(n_views)
        self.n_views = n_views


class _ViewRounds:
    """The single-camera fit as :func:`lm.fit_rounds` drives it: the fitter of the views in use; at
    each round every detected corner of every kept view is judged again, and a view is dropped when
    under 60 % of its corners are inliers or its rms is far above the median's.

    ``inliers`` (detection index -> (n_corners,) bool) is updated in place; ``rejected`` (detection
    index -> why the view was dropped) and ``notes`` (-> the corners rejected) collect the reasons.
    Raises :class:`_TooFewViews` when fewer than ``options.min_views`` views are left.
    """

    def __init__(self, fitter: _Fitter, detections, board: Board, keep: list[int], inliers: dict[int, NDArray],
                 options: FitOptions):
        self.fitter, self.detections, self.board, self.keep = fitter, detections, board, keep
        self.inliers, self.options = inliers, options
        self.rejected: dict[int, str] = {}
        self.notes: dict[int, str] = {}
        self._all: tuple[_Problem, NDArray] | None = None

    def solve(self, x0: NDArray, loss: str) -> lm.Solution:
        return self.fitter.solve(x0, loss, self.options.f_scale_px)

    def residuals(self, x: NDArray) -> NDArray:
        return self.fitter.residuals(x)

    def all_residuals(self, x: NDArray) -> NDArray:
        """(N, 2) px: every detected corner of every view not rejected, at the estimate ``x``."""
        fitter = self.fitter
        full = _problem(self.detections, self.board, [k for k in self.keep if k not in self.rejected], {})
        ffit = _Fitter(full, fitter.layout, fitter.template, self.options.jacobian)
        r = ffit.project(np.concatenate([x[:fitter.n_i], _poses_for(fitter, x, full)])) - full.q
        self._all = (full, r)
        return r

    def restricted(self, x: NDArray, inlier: NDArray, threshold: float):
        full, r_all = self._all
        changed = False
        for v, k in enumerate(full.det_index):
            ok_k = inlier[full.view == v]
            if not np.array_equal(ok_k, self.inliers.get(k, np.ones(len(ok_k), bool))):
                changed = True
            self.inliers[k] = ok_k
            n_bad = int((~ok_k).sum())
            if n_bad:
                self.notes[k] = f"{n_bad} corner(s) rejected (residual > {threshold:.2f} px)"
            else:
                self.notes.pop(k, None)
        view_r = {k: r_all[full.view == v] for v, k in enumerate(full.det_index)}
        view_rms = {k: _rms(view_r[k][self.inliers[k]]) for k in view_r if self.inliers[k].any()}
        med = float(np.median(list(view_rms.values()))) if view_rms else 0.0
        for k in view_r:
            frac = self.inliers[k].mean()
            if frac < 0.6:
                self.rejected[k] = f"{int((~self.inliers[k]).sum())} of {len(self.inliers[k])} corners are outliers"
                changed = True
            elif view_rms.get(k, 0.0) > max(1.0, self.options.view_rms_factor * med):
                self.rejected[k] = (f"view rms {view_rms[k]:.2f} px is {view_rms[k] / med:.1f} times the "
                                    f"median ({med:.2f} px)")
                changed = True
        active = [k for k in self.keep if k not in self.rejected]
        if len(active) < self.options.min_views:
            raise _TooFewViews(len(active))
        prob = _problem(self.detections, self.board, active, self.inliers)
        fitter = _Fitter(prob, self.fitter.layout, self.fitter.template, self.options.jacobian)
        x = np.concatenate([x[: fitter.n_i], _poses_for(self.fitter, x, prob)])
        self.fitter = fitter
        return self, x, changed


def _result(detections, board: Board, image_size, prior: MirrorPrior, options: FitOptions, circle, views: list,
            plan: _Plan, attempts: list[str], rounds: _ViewRounds, out: lm.Rounds, seconds: float) -> CalibResult:
    """The finished fit as a :class:`CalibResult`: the model at its size, the covariance of the
    model's parameters, every view's residuals or why it was dropped, the checks and the message."""
    fitter, x = rounds.fitter, out.x
    prob = fitter.prob
    r = out.residuals.reshape(-1, 2)
    rms = _rms(r)
    n_i = fitter.n_i
    x_i = x[:n_i]
    M = fitter.to_canonical_jacobian(x_i)  # covariance of the model's parameters, not the optimiser's
    cov = M @ out.covariance[:n_i, :n_i] @ M.T
    metric = bool(plan.metric)
    model, scale_note, scale = families.final_model(fitter.model(x_i), prior, circle, fitter.b, metric)
    values = dict(fitter.params(x_i))
    sigma = families.sigmas(model, values, list(fitter.canonical_names), cov, scale,
                            absolute=scale_note.startswith("absolute") or metric)
    inliers = rounds.inliers
    poses = x[n_i:].reshape(-1, 6)
    for v, k in enumerate(prob.det_index):
        det = detections[k]
        sel = prob.view == v
        resid = np.full((det.n_corners, 2), np.nan)
        resid[inliers.get(k, np.ones(det.n_corners, bool))] = -r[sel]
        views[k] = ViewResult(file=det.file, used=True, rms_px=_rms(r[sel]), reason=rounds.notes.get(k),
                              T_mirror_board=T_from_rt(poses[v]), corners_px=det.corners_px, ids=det.ids,
                              residuals_px=resid, inliers=inliers.get(k, np.ones(det.n_corners, bool)),
                              method=det.method)
    for k, why in rounds.rejected.items():
        det = detections[k]
        views[k] = ViewResult(file=det.file, used=False, reason=why, corners_px=det.corners_px, ids=det.ids,
                              method=det.method)
    ok, problems, unphysical = _problems(fitter, x_i, model, cov, rms, options, attempts)
    if not _centre_in_image(model, image_size):
        ok = False
        problems.append(f"the principal point ({model.cx:.0f}, {model.cy:.0f}) px lies far outside the "
                        f"{image_size[0]}x{image_size[1]} image: the fit found no camera (a wrong --board, or "
                        "views of another camera?)")
    held = "; ".join(f"{k} {v}" for k, v in plan.fixed.items())
    numbers = "the fitted numbers are not shown: they describe no mirror" if unphysical else model.summary(sigma)
    message = (f"{'calibrated' if ok else 'FAILED'}: {options.label}, {len(prob.det_index)} of {len(detections)} "
               f"views used, rms {rms:.3f} px; {numbers}; scale: {scale_note}"
               + (f"; held fixed: {held}" if held else "") + (f"; {'; '.join(problems)}" if problems else "")
               + f"; {seconds:.2f} s")
    return CalibResult(ok=ok, message=message, model=model, sigma=sigma, rms_px=rms, views=views, board=board,
                       image_size=image_size, fixed=dict(plan.fixed), scale=scale_note,
                       param_names=tuple(fitter.canonical_names), covariance=cov)


def _check_options(options: FitOptions, prior: MirrorPrior) -> None:
    """Refuse the combinations of terms and datasheet values no fit can use (ParameterError)."""
    family = family_of(options.model)
    if options.tangential and options.tilt:
        raise ParameterError("tangential distortion and the lens tilt cannot both be free: they are nearly "
                             "degenerate together (and with the principal point); fit the tilt, or tangential "
                             "distortion, not both")
    if options.tangential and not options.distortion:
        raise ParameterError("tangential distortion is fitted with the radial terms: set distortion as well")
    if any(t in family.metric_terms for t in options.terms) and not prior.has_scale:
        raise ParameterError("fitting the lens offset needs the mirror's size: give one of --mirror-a, "
                             "--mirror-b, --mirror-e or --rim-radius (metres)")
    family.check_prior(prior)


def _centre_in_image(model, image_size) -> bool:
    """Whether the principal point lies within the image, or within a quarter of its size of it: a
    lens's axis meets its own sensor (a fit that puts it elsewhere found no camera)."""
    w, h = image_size
    return bool(-0.25 * w <= model.cx <= 1.25 * w and -0.25 * h <= model.cy <= 1.25 * h)


def _at_bound(x: float, lo: float, hi: float) -> bool:
    """Whether ``x`` sits at a bound of [lo, hi] (a positive lower bound counts up to twice itself)."""
    tol_lo = abs(lo) if lo > 0 else 1e-4 * max(1.0, abs(lo))
    return (math.isfinite(lo) and x - lo < tol_lo) or (math.isfinite(hi) and hi - x < 1e-4 * max(1.0, abs(hi)))


def _problems(fitter: _Fitter, x_i: NDArray, model, cov: NDArray, rms: float, options: FitOptions,
              attempts: list[str]) -> tuple[bool, list[str], list[str]]:
    """Whether a finished fit is a calibration, why not, and its family's physical problems: the rms
    above the limit, numbers that describe no device, a fitted value at its bound (xi, the tilt), a
    singular covariance."""
    ok = bool(rms <= options.max_rms_px and np.all(np.isfinite(x_i)))
    problems = []
    if rms > options.max_rms_px:
        problems.append(f"rms {rms:.2f} px is above {options.max_rms_px:g} px: the fit did not converge "
                        f"(starts: {'; '.join(attempts)})")
    unphysical = model.physical_problems()
    family = fitter.family
    if unphysical:
        ok = False
        problems += unphysical
    tilt_names = family.fit_terms.get("tilt", ())
    for j, n in enumerate(fitter.layout.names):
        lo, hi = family.theta_bounds.get(n, (-math.inf, math.inf))
        if not _at_bound(float(x_i[j]), lo, hi):
            continue
        if n in tilt_names:
            ok = False
            problems.append(f"the lens tilt reached its bound ({math.degrees(max(abs(lo), abs(hi))):.0f} degrees): "
                            "that is no small misalignment, the model is missing something else (distortion, or "
                            "the mirror is not hyperbolic); drop --tilt or add --distortion")
        elif not unphysical:
            ok = False
            problems.append(f"{n} = {x_i[j]:.6f} ran to its bound: the views do not constrain the model's shape")
    if not np.all(np.isfinite(np.diag(cov))):
        problems.append("the covariance is singular: some parameter is not determined by these views")
        ok = False
    return ok, problems, unphysical
