"""Two halves of a calibration's views, each refitted, and the difference in projection between them.

A calibration that hangs on a few views, or on a model that does not describe the camera, gives
different answers from different views of the same camera. :func:`half_split` splits the views a
calibration used into two halves, alternate views in input order (A = the 1st, 3rd, 5th, ... used
view; B = the 2nd, 4th, ...), refits each half with the same model family and the same optional terms
(:meth:`panocal.calibration.fit.FitOptions.for_model`, the same mirror circle and datasheet), and maps
the difference in projection between the two fits after the best-fitting rotation, as
``panocal compare`` does for two files (:func:`panocal.calibration.compare.projection_difference`):
``|project_B(R ray_A(q)) - q|`` (px) for pixels ``q`` over A's valid image area. The same views give
the same corners as in the calibration: each used view's detected corners (``ViewResult.corners_px``,
outliers included: each refit finds its own).

Where the boards went, a difference near the corners' noise says that either half alone gives the
same camera; a larger one says the calibration depends on which views it got (too few views, or a
model that fits each set of views differently). Where no board went it is extrapolation.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from panocal.calibration.compare import projection_difference
from panocal.calibration.detect import MirrorCircle
from panocal.calibration.fit import FitOptions, MirrorPrior, fit_calibration
from panocal.calibration.result import CalibResult, Detection, ViewResult
from panocal.calibration.uncertainty import projection_uncertainty
from panocal.errors import PanocalError
from panocal.io.atomic import atomic_write_bytes
from panocal.report import agg_figure

__all__ = ["MIN_VIEWS", "HalfSplit", "half_split", "plot_half_split"]

#: fewer used views than this are not split (each half needs at least three views to fit)
MIN_VIEWS = 6


@dataclass
class HalfSplit:
    """What :func:`half_split` finds.

    Attributes
    ----------
    reason : why the comparison was skipped (too few views, a half could not be fitted, ...), else None.
    files : (files of half A, files of half B), in input order.
    indices : (A, B) indices of the halves' views into ``result.views``.
    results : the two refits (None where skipped before fitting).
    diff : the :class:`~panocal.calibration.compare.ProjectionDiff` of A against B, or None.
    median_px, p90_px, max_px : of the finite per-pixel differences, px (NaN when skipped).
    rotation_deg : the fitted rotation between the halves' frames, degrees (NaN when skipped).
    near_px : how near a used corner a compared pixel must be to count as where the boards went, px.
    near : (N,) bool over ``diff.q``: the compared pixels within ``near_px`` of a used corner.
    median_near_px, p90_near_px : of the finite differences where the boards went, px (NaN if none).
    sigma_near_px : the whole calibration's own projection uncertainty where the boards went: the median
        1-sigma (px) of :func:`~panocal.calibration.uncertainty.projection_uncertainty` at infinity
        (NaN without a covariance). Each half has about twice the variance of the whole, so two halves
        that differ by noise alone differ by about ``expected_px = 2 sigma_near_px``.
    """

    reason: str | None
    files: tuple[list[str], list[str]] = field(default_factory=lambda: ([], []))
    indices: tuple[list[int], list[int]] = field(default_factory=lambda: ([], []))
    results: tuple[CalibResult, CalibResult] | None = None
    diff: object | None = None
    median_px: float = math.nan
    p90_px: float = math.nan
    max_px: float = math.nan
    rotation_deg: float = math.nan
    near_px: float = math.nan
    near: NDArray | None = None
    median_near_px: float = math.nan
    p90_near_px: float = math.nan
    sigma_near_px: float = math.nan

    @property
    def expected_px(self) -> float:
        """About how far two halves differ by the corners' noise alone, px (NaN when not known)."""
        return 2.0 * self.sigma_near_px


def _rim_px(model) -> float | None:
    """The image radius of the model's rim, px; None without a rim or where the model cannot image it."""

    try:
        return float(model.rim_image_radius) if model.rim_radius is not None else None
    except (ArithmeticError, ValueError, PanocalError):
        return None


def _circle_of(model):
    """The model's rim and hole circle as the fitter takes it (its principal point and image radii)."""

    rim = _rim_px(model)
    hole = float(model.hole_radius) if model.hole_radius else None
    return MirrorCircle(cx=float(model.cx), cy=float(model.cy), rim_radius_px=rim, hole_radius_px=hole, ok=True)


def _prior_of(result: CalibResult):
    """The datasheet values that make a refit the calibration's: the mirror's size at an absolute scale
    (the hyperbola's b; it changes no projection of a central model, and a lens offset needs it) and
    its shape b/a when the datasheet fixed xi."""

    return MirrorPrior(**result.model.datasheet_prior(result.relative, result.fixed))


def _detections(views: list[ViewResult]) -> list[Detection]:
    return [Detection(file=v.file, found=True, corners_px=np.asarray(v.corners_px, float),
                      ids=np.asarray(v.ids, int), method=v.method) for v in views]


def _short(text: str, n: int = 300) -> str:
    return text if len(text) <= n else text[: n - 1] + "\N{HORIZONTAL ELLIPSIS}"


def half_split(result: CalibResult, *, prior=None, step: float | None = None) -> HalfSplit:
    """Refit each half of ``result``'s used views with its model's family and terms, and compare the two.

    Parameters
    ----------
    result : a calibration with a model, its board, image size and used views (with their corners).
    prior : the :class:`~panocal.calibration.fit.MirrorPrior` the calibration was fitted with;
        default: what the result implies (its scale, and b/a when the datasheet fixed xi).
    step : grid spacing of the compared pixels, px (default: :func:`~panocal.calibration.compare.sample_pixels`'s).

    Returns
    -------
    HalfSplit; its ``reason`` says why when the comparison could not be made.
    """

    if result.model is None:
        return HalfSplit(reason="no fitted model to split")
    if result.board is None or result.image_size is None:
        return HalfSplit(reason="the result gives no board or no image size to refit with")
    used = [k for k, v in enumerate(result.views) if v.used and len(v.ids) and len(v.ids) == len(v.corners_px)]
    if len(used) < MIN_VIEWS:
        return HalfSplit(reason=f"only {len(used)} views were used; splitting them needs at least {MIN_VIEWS} "
                                f"({MIN_VIEWS // 2} per half)")
    idx = (used[0::2], used[1::2])
    files = ([result.views[k].file for k in idx[0]], [result.views[k].file for k in idx[1]])
    try:
        options = FitOptions.for_model(result.model)
        prior = _prior_of(result) if prior is None else prior
        circle = _circle_of(result.model)
    except PanocalError as exc:
        return HalfSplit(reason=f"the model cannot be refitted: {exc}", files=files, indices=idx)
    fits = []
    for which, half in zip(("first", "second"), idx):
        try:
            fit = fit_calibration(_detections([result.views[k] for k in half]), result.board, result.image_size,
                                  prior=prior, options=options, circle=circle)
        except PanocalError as exc:
            return HalfSplit(reason=f"the {which} half ({len(half)} views) could not be fitted: {_short(str(exc))}",
                             files=files, indices=idx)
        if not fit.ok or fit.model is None:
            return HalfSplit(reason=f"the {which} half ({len(half)} views) could not be fitted: "
                                    f"{_short(fit.message)}", files=files, indices=idx)
        fits.append(fit)
    try:
        d = projection_difference(fits[0].model, fits[1].model, result.image_size, step)
    except PanocalError as exc:
        return HalfSplit(reason=f"the halves' models cannot be compared: {exc}", files=files, indices=idx,
                         results=(fits[0], fits[1]))
    finite = d.diff_px[np.isfinite(d.diff_px)]
    if not finite.size:
        return HalfSplit(reason="the halves' models see no common part of the image", files=files, indices=idx,
                         results=(fits[0], fits[1]), diff=d)
    med, p90, mx = (float(v) for v in np.percentile(finite, [50, 90, 100]))
    near_px = 2.0 * d.step
    near = _near_corners(d.q, _corners(result, idx[0] + idx[1]), near_px)
    near_d = d.diff_px[near & np.isfinite(d.diff_px)]
    med_near, p90_near = (float(v) for v in np.percentile(near_d, [50, 90])) if near_d.size else (math.nan,) * 2
    return HalfSplit(reason=None, files=files, indices=idx, results=(fits[0], fits[1]), diff=d, median_px=med,
                     p90_px=p90, max_px=mx, rotation_deg=float(d.rotation_deg), near_px=near_px, near=near,
                     median_near_px=med_near, p90_near_px=p90_near,
                     sigma_near_px=_own_sigma(result, idx[0] + idx[1], near_px))


def _own_sigma(result: CalibResult, indices: list[int], near_px: float) -> float:
    """Median 1-sigma projection uncertainty (px, at infinity) of ``result`` within ``near_px`` of the
    corners of the views ``indices``; NaN when the result has no covariance to propagate."""

    try:
        um = projection_uncertainty(result, None)
    except PanocalError:
        return math.nan
    X, Y = np.meshgrid(um.xs, um.ys)
    near = _near_corners(np.stack([X.ravel(), Y.ravel()], axis=-1), _corners(result, indices), near_px)
    s = um.at(near.reshape(X.shape))
    return float(np.median(s)) if s.size else math.nan


def _near_corners(q: NDArray, corners: NDArray, radius: float) -> NDArray:
    """(N,) bool: the pixels ``q`` (N, 2) within ``radius`` px of one of ``corners`` (M, 2)."""
    from scipy.spatial import cKDTree  # heavy: scipy, only on this path (panocal calibrate imports none)

    if not len(corners) or not len(q):
        return np.zeros(len(q), dtype=bool)
    dist, _ = cKDTree(corners).query(q, k=1, distance_upper_bound=radius)
    return np.isfinite(dist)


def _corners(result: CalibResult, indices: list[int]) -> NDArray:
    """(N, 2) the detected corners of the views ``indices``, px."""
    qs = [np.asarray(result.views[k].corners_px, float).reshape(-1, 2) for k in indices]
    q = np.concatenate(qs) if qs else np.zeros((0, 2))
    return q[np.all(np.isfinite(q), axis=1)]


def plot_half_split(split: HalfSplit, result: CalibResult, path) -> Path:
    """Write the map of the halves' difference (px) over the image, with each half's corners and the
    mirror's rim, as a PNG (atomically); returns the path. ``split`` must have a ``diff``."""
    from matplotlib.patches import Circle  # heavy: matplotlib, only when a plot is drawn

    d = split.diff
    w, h = d.image_size
    nx, ny = math.ceil(w / d.step), math.ceil(h / d.step)
    grid = np.full((ny, nx), np.nan)
    ix = np.clip((d.q[:, 0] // d.step).astype(int), 0, nx - 1)
    iy = np.clip((d.q[:, 1] // d.step).astype(int), 0, ny - 1)
    grid[iy, ix] = d.diff_px
    finite = d.diff_px[np.isfinite(d.diff_px)]
    vmax = max(float(np.percentile(finite, 99)), 1e-6)
    fig = agg_figure(8.6, max(3.0, 7.0 * h / w if w else 7.0))
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(grid, extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="viridis", vmin=0.0, vmax=vmax,
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.85, label="difference in projection between the halves (px)")
    qa, qb = _corners(result, split.indices[0]), _corners(result, split.indices[1])
    for q, colour, name, k in ((qa, "white", "A", 0), (qb, "#ff7f0e", "B", 1)):
        ax.plot(q[:, 0], q[:, 1], "o", mfc=colour, mec="#222222", mew=0.3, ms=2.4, alpha=0.85,
                label=f"corners of half {name} ({len(split.indices[k])} views)")
    m = result.model
    r_rim = _rim_px(m)
    if r_rim:
        ax.add_patch(Circle((m.cx, m.cy), r_rim, fill=False, ls="--", lw=1.0, color="#444444"))
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.legend(loc="lower left", fontsize=8, framealpha=0.85, markerscale=2.5)
    ax.set_title(f"Half A vs half B after the best-fitting rotation ({split.rotation_deg:.3f}\N{DEGREE SIGN}): "
                 f"median {split.median_px:.3g} px, 90 % {split.p90_px:.3g} px", loc="left", fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, facecolor="white")
    return atomic_write_bytes(Path(path), buf.getvalue(), fsync=False)
