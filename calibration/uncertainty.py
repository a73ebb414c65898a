"""Projection uncertainty over the image, from the fitted parameters' covariance (as mrcal maps it).

For a grid of pixels over the valid image (inside the image and the mirror's rim, outside its
hole), each pixel is unprojected with the fitted model to a ray, and the 3-D point at a given
distance along it (or the direction itself, "at infinity") is projected again with perturbed
parameters. With J = d project(p; theta) / d theta (2, P) by central differences, vectorised over
the grid, and C the (P, P) covariance of the fitted intrinsics (``CalibResult.covariance``, in the
order of ``CalibResult.param_names``), the pixel covariance is Sigma = J C J^T (2, 2) and the map
shows sqrt of its largest eigenvalue, px: the 1-sigma of where that point lands in the image.

Lengths (the distance) are in the calibration's unit: metres with a datasheet scale, or relative
to the mirror's b = 1 otherwise. For a central model (no lens offset) the intrinsics send every
point of a ray to one pixel, so the maps at a distance and at infinity coincide; a lens offset
(non-central) makes them differ. Only the intrinsics' covariance is propagated (not the board poses').
"""

from __future__ import annotations

import io as _io
import math
from pathlib import Path
import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from panocal.calibration.coverage import coverage
from panocal.calibration.result import CalibResult

from panocal.errors import ParameterError
from panocal.io.atomic import atomic_write_bytes
from panocal.report import agg_figure

#: a distance that stands for infinity, in the calibration's unit
FAR = 1e6


def base_parameters(result: CalibResult) -> dict[str, float]:
    """Every fitted value of the model in the covariance's convention, by name: the family's solver
    vector θ (its ``theta_names``) and its extras (a lens offset), fixed ones too."""
    return dict(result.model.fitted_values())


def model_from_parameters(result: CalibResult, values: dict[str, float]):
    """The result's model with its fitted values replaced by ``values`` (the :func:`base_parameters`
    convention): the family's own ``with_theta`` and ``with_extras``, its size kept."""
    m = result.model
    out = m.with_theta(np.array([values[n] for n in m.theta_names], dtype=float))
    return out.with_extras({n: values[n] for n in m.extra_names if n in values}) if m.extra_names else out


def _covariance(result: CalibResult) -> tuple[tuple[str, ...], NDArray]:
    """The fitted parameters' names and (P, P) covariance: the full one when the result has it,
    else a diagonal one from ``result.sigma``."""
    if result.model is None:
        raise ParameterError("projection uncertainty: the calibration has no model")
    names = tuple(result.param_names)
    C = None if result.covariance is None else np.asarray(result.covariance, dtype=float)
    known = set(base_parameters(result))
    if not names or C is None or C.shape != (len(names), len(names)) or not set(names) <= known:
        names = tuple(n for n in (*result.model.theta_names, *result.model.extra_names)
                      if n in result.sigma and n in known)
        if not names:
            raise ParameterError("projection uncertainty: the calibration has neither a covariance nor sigmas")
        C = np.diag(np.array([result.sigma[n] for n in names], dtype=float) ** 2)
    if not np.all(np.isfinite(C)):
        raise ParameterError("projection uncertainty: the covariance is not finite (a parameter is not determined)")
    return names, 0.5 * (C + C.T)


def grid_pixels(result: CalibResult, step_px: float | None = None) -> tuple[NDArray, NDArray, NDArray]:
    """A pixel grid over the valid image.

    Returns
    -------
    xs : (nx,) column coordinates, px.  ys : (ny,) row coordinates, px.
    valid : (ny, nx) bool, inside the image, within the mirror's rim and outside its hole.
    """
    if result.image_size is None:
        raise ParameterError("projection uncertainty: the calibration has no image size")
    w, h = result.image_size
    step = float(step_px or max(w, h) / 60.0)
    xs = np.arange(step / 2, w, step)
    ys = np.arange(step / 2, h, step)
    X, Y = np.meshgrid(xs, ys)
    m = result.model
    r = np.hypot(X - m.cx, Y - m.cy)
    valid = np.ones(X.shape, bool)
    try:
        r_rim = float(m.rim_image_radius)
    except (ParameterError, ValueError, ArithmeticError):
        r_rim = float("nan")
    if math.isfinite(r_rim) and r_rim > 0:
        valid &= r <= r_rim
    if m.hole_radius:
        valid &= r >= float(m.hole_radius)
    return xs, ys, valid


@dataclass(frozen=True)
class UncertaintyMap:
    """1-sigma projection uncertainty over a pixel grid.

    Attributes
    ----------
    xs, ys : (nx,), (ny,) grid coordinates, px.
    sigma_px : (ny, nx) sqrt of the largest eigenvalue of the pixel covariance, px; NaN off the
        valid image.
    cov_px : (ny, nx, 2, 2) the pixel covariance, px².
    distance : distance along the ray, in the calibration's unit; None for infinity.
    """

    xs: NDArray
    ys: NDArray
    sigma_px: NDArray
    cov_px: NDArray
    distance: float | None

    def at(self, mask: NDArray) -> NDArray:
        """Finite sigma values (px) where ``mask`` (ny, nx) is true."""
        s = self.sigma_px[mask]
        return s[np.isfinite(s)]


def points_for_pixels(model, q: NDArray, distance: float | None) -> NDArray:
    """(N, 3) mirror-frame points seen by pixels ``q`` (N, 2) at ``distance`` along each ray
    (calibration's unit) from the ray's origin, or far along it (``distance=None``)."""
    o, d = model.rays(q)
    return o + d * (FAR if distance is None else float(distance))


def projection_jacobian(result: CalibResult, p: NDArray, q0: NDArray | None = None,
                        names: tuple[str, ...] | None = None) -> NDArray:
    """(N, 2, P) d pixel / d theta of points ``p`` (N, 3, mirror frame) by central differences over
    the fitted parameters ``names`` (default ``result.param_names``); one projection of the whole
    grid per difference. ``q0`` (N, 2): starting pixels for a non-central model's solver."""
    names = tuple(names if names is not None else result.param_names)
    base = base_parameters(result)
    J = np.empty((len(p), 2, len(names)))
    for j, n in enumerate(names):
        x = base[n]
        h = 1e-4 * max(abs(x), 1e-2)
        if n == "xi":
            h = min(h, 0.5 * (1.0 - x), 0.5 * x) if 0 < x < 1 else h
        vp, vm = dict(base), dict(base)
        vp[n] = x + h
        vm[n] = x - h
        qp = _project(model_from_parameters(result, vp), p, q0)
        qm = _project(model_from_parameters(result, vm), p, q0)
        J[:, :, j] = (qp - qm) / (2 * h)
    return J


def _project(model, p: NDArray, q0: NDArray | None) -> NDArray:
    if model.central:
        return model.project(p, check=False)
    return model.project(p, check=False, q_init=q0)


def projection_uncertainty(result: CalibResult, distance: float | None = 1.0, *,
                           step_px: float | None = None) -> UncertaintyMap:
    """Map the 1-sigma projection uncertainty (px) over the valid image.

    Parameters
    ----------
    result : a calibration result with a model and a covariance (or sigmas, used as a diagonal one).
    distance : distance of the observed point along each pixel's ray, in the calibration's unit
        (m with a datasheet scale, else relative to b = 1); None for a direction at infinity.
    step_px : grid spacing, px (default: 60 steps across the larger image side).

    Raises
    ------
    ParameterError
        Without a model, an image size or a finite covariance.
    """
    if distance is not None and not (math.isfinite(distance) and distance > 0):
        raise ParameterError(f"projection uncertainty: distance {distance!r} is not a positive number")
    names, C = _covariance(result)
    xs, ys, valid = grid_pixels(result, step_px)
    X, Y = np.meshgrid(xs, ys)
    q = np.stack([X[valid], Y[valid]], axis=-1)
    p = points_for_pixels(result.model, q, distance)
    ok = np.all(np.isfinite(p), axis=-1)
    J = projection_jacobian(result, p[ok], q[ok], names)
    S = np.einsum("nip,pq,njq->nij", J, C, J)
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    lam = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b**2)
    sig = np.full(X.shape, np.nan)
    cov = np.full(X.shape + (2, 2), np.nan)
    idx = np.flatnonzero(valid.ravel())[ok]
    s = np.sqrt(np.clip(lam, 0, None))
    s[~np.all(np.isfinite(J), axis=(1, 2))] = np.nan
    sig.ravel()[idx] = s
    cov.reshape(-1, 2, 2)[idx] = S
    return UncertaintyMap(xs=xs, ys=ys, sigma_px=sig, cov_px=cov, distance=distance)


# =============================================================================================
# where the board never went
# =============================================================================================
@dataclass(frozen=True)
class UncoveredRegion:
    """The worst part of the image without board corners.

    ``fraction_covered`` of that part's grid cells hold corners (0 for a region the boards never
    reached); ``sigma_px`` is the 90th percentile of the projection uncertainty there;
    ``covered_sigma_px`` the median over the covered cells; ``where`` describes it in words.
    """

    where: str
    fraction_covered: float
    sigma_px: float
    covered_sigma_px: float


def _cell_masks(result: CalibResult, xs: NDArray, ys: NDArray, n_azimuth: int, n_radius: int):
    cov = coverage(result, n_azimuth, n_radius, used_only=True)
    X, Y = np.meshgrid(xs, ys)
    c = cov.centre_px
    r = np.hypot(X - c[0], Y - c[1])
    az = np.degrees(np.arctan2(Y - c[1], X - c[0])) % 360.0
    ring = np.searchsorted(cov.radius_edges_px, r, side="right") - 1
    sector = np.clip(np.searchsorted(cov.azimuth_edges_deg, az, side="right") - 1, 0, n_azimuth - 1)
    inside = (ring >= 0) & (ring < n_radius)
    return cov, ring, sector, inside


def uncovered_region(result: CalibResult, umap: UncertaintyMap, *, n_azimuth: int = 8, n_radius: int = 3,
                     ratio: float = 2.0) -> UncoveredRegion | None:
    """The image region the boards never reached whose projection uncertainty (90th percentile)
    is above ``ratio`` times the covered region's median; None when there is none (good coverage)."""
    cov, ring, sector, inside = _cell_masks(result, umap.xs, umap.ys, n_azimuth, n_radius)
    covered = np.zeros(ring.shape, bool)
    empty = np.zeros(ring.shape, bool)
    for i in range(n_radius):
        for j in range(n_azimuth):
            cell = inside & (ring == i) & (sector == j)
            if cov.reachable[i, j]:
                (covered if cov.covered[i, j] else empty)[cell] = True
    s_cov = umap.at(covered)
    s_emp = umap.at(empty)
    if not len(s_emp) or not len(s_cov):
        return None
    med = float(np.median(s_cov))
    # the worst empty cell, and the empty sectors of its ring beyond its inner radius
    worst_cell, worst = None, -1.0
    for i, j in cov.empty_cells:
        s = umap.at(inside & (ring == i) & (sector == j))
        if len(s) and float(np.percentile(s, 90)) > worst:
            worst_cell, worst = (i, j), float(np.percentile(s, 90))
    if worst_cell is None or worst <= ratio * med:
        return None
    i0 = worst_cell[0]
    sectors = sorted({j for i, j in cov.empty_cells if i == i0})
    e = cov.azimuth_edges_deg
    parts = [f"{e[a]:.0f}-{e[b + 1]:.0f} deg" for a, b in _runs(sectors, n_azimuth)]
    r0, r1 = cov.radius_edges_px[i0], cov.radius_edges_px[i0 + 1]
    ring_text = f"beyond radius {r0:.0f} px" if i0 == n_radius - 1 else f"at radius {r0:.0f}-{r1:.0f} px"
    where = (f"{ring_text} around ({cov.centre_px[0]:.0f}, {cov.centre_px[1]:.0f}) "
             f"in azimuth {', '.join(parts)}")
    return UncoveredRegion(where=where, fraction_covered=0.0, sigma_px=worst, covered_sigma_px=med)


def _runs(sectors: list[int], n: int) -> list[tuple[int, int]]:
    """Consecutive runs of sector indices (not wrapping past 360 deg for the text)."""
    runs: list[tuple[int, int]] = []
    for s in sectors:
        if runs and s == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], s)
        else:
            runs.append((s, s))
    return runs


def coverage_warning(result: CalibResult, report: str | None = None, *, distance: float | None = 1.0
                     ) -> str | None:
    """One line for ``panocal calibrate`` where the board never went, or None.

    E.g. ``"the boards covered 0 % of the image beyond radius 300 px in azimuth sector 90-270 deg:
    projection uncertainty there is 2.1 px (0.2 px where the boards went; report: r/index.html)"``.
    """
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            umap = projection_uncertainty(result, distance)
            reg = uncovered_region(result, umap)
    except (ParameterError, ValueError, ArithmeticError, np.linalg.LinAlgError):
        # a warning only: a model whose uncertainty cannot be mapped gets none, the calibration stands
        return None
    if reg is None:
        return None
    tail = f"; report: {report}" if report else "; see --report"
    return (f"the boards covered {100 * reg.fraction_covered:.0f} % of the image {reg.where}: projection "
            f"uncertainty there is {reg.sigma_px:.2g} px ({reg.covered_sigma_px:.2g} px where the boards went{tail})")


# =============================================================================================
# the report's figure
# =============================================================================================
def plot_uncertainty(result: CalibResult, path, distances=(1.0, None)) -> tuple[object, str]:
    """Heat maps with labelled contours of the projection uncertainty at each of ``distances``
    (calibration's unit; None = infinity), side by side, with the used corners dotted, written
    atomically as a PNG to ``path``. Returns (path, caption).

    Raises
    ------
    ParameterError
        Without a model, an image size, a finite covariance or any mappable pixel.
    """
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        return _plot_uncertainty(result, path, distances)


def _plot_uncertainty(result: CalibResult, path, distances):

    maps = [projection_uncertainty(result, d) for d in distances]
    if not any(np.isfinite(u.sigma_px).any() for u in maps):
        raise ParameterError("projection uncertainty: no pixel of the image could be mapped")
    fig = agg_figure(6.2 * len(maps), 5.6)
    unit = "(relative to b = 1)" if result.relative else "m"
    q = [np.asarray(v.corners_px)[v.inliers] if len(v.inliers) == len(v.corners_px) else np.asarray(v.corners_px)
         for v in result.used_views if v.corners_px is not None]
    q = np.concatenate(q) if q else np.zeros((0, 2))
    vmax = max(float(np.nanpercentile(u.sigma_px, 99)) if np.isfinite(u.sigma_px).any() else 1.0 for u in maps)
    for k, u in enumerate(maps):
        ax = fig.add_subplot(1, len(maps), k + 1)
        w, h = result.image_size
        im = ax.imshow(u.sigma_px, extent=(u.xs[0], u.xs[-1], u.ys[-1], u.ys[0]), cmap="viridis", vmin=0,
                       vmax=vmax, interpolation="nearest")
        if np.isfinite(u.sigma_px).sum() > 4:
            levels = np.unique(np.round(np.nanpercentile(u.sigma_px, [10, 30, 50, 70, 90, 97]), 3))
            levels = levels[levels > 0]
            if len(levels) > 1:
                cs = ax.contour(u.xs, u.ys, np.where(np.isfinite(u.sigma_px), u.sigma_px, np.nan), levels=levels,
                                colors="white", linewidths=0.8)
                ax.clabel(cs, fmt="%.2g px", fontsize=7)
        if len(q):
            ax.plot(q[:, 0], q[:, 1], ".", ms=1.0, color="#ff7f0e", alpha=0.5)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.set_title("at infinity" if u.distance is None else f"at {u.distance:g} {unit}", fontsize=10)
        ax.set_xlabel("x (px)")
        ax.set_ylabel("y (px)")
        fig.colorbar(im, ax=ax, shrink=0.8, label="1-sigma (px)")
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, facecolor="white")
    out = atomic_write_bytes(Path(path), buf.getvalue(), fsync=False)
    med = [float(np.nanmedian(u.sigma_px)) for u in maps]
    worst = [float(np.nanpercentile(u.sigma_px, 95)) for u in maps]
    desc = "; ".join(("at infinity" if u.distance is None else f"at {u.distance:g} {unit}")
                     + f": median {m:.2g} px, 95th percentile {x:.2g} px" for u, m, x in zip(maps, med, worst))
    caption = ("Projection uncertainty: the 1-sigma (px, largest axis of the pixel covariance J C J^T) of where "
               "the point seen by each pixel lands in the image when the fitted parameters vary within their "
               f"covariance C ({len(result.param_names) or 'diagonal'} parameters), for a point along the pixel's "
               f"ray and for a direction at infinity. Orange dots: the used board corners. {desc}."
               + (" The model is central (no lens offset), so every point of a ray lands on the same pixel and "
                  "the two maps coincide." if result.model.central else ""))
    return out, caption
