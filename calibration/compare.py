"""The difference in projection between two calibrations of one camera, after the best-fitting rotation.

As mrcal's ``mrcal-show-projection-diff``: pixels are sampled over the valid image area of A (where
A's model sees the mirror: inside the rim circle, outside the hole), each is unprojected with A to a
ray, and the rotation ``R`` that best maps A's rays onto B's is fitted so that projecting ``R @ ray``
with B lands closest to the same pixels (a nonlinear least squares over a rotation vector, started
from the Kabsch rotation between A's and B's rays of the same pixels). The per-pixel difference is
``|project_B(R @ unproject_A(q)) - q|`` (px). A rotation between the two is not a change of the
camera (the camera may have been turned on its mount); what is left after it is.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from panocal.errors import PanocalError
from panocal.geometry.poses import kabsch_rotation
from panocal.io.atomic import atomic_write_bytes, atomic_write_text
from panocal.report import agg_figure, render

__all__ = ["CompareError", "ProjectionDiff", "projection_difference", "compare_calibrations",
           "write_compare_report"]


class CompareError(PanocalError, ValueError):
    """Two calibrations cannot be compared (different kinds of model or image sizes, no common image area)."""


@dataclass
class ProjectionDiff:
    """What :func:`projection_difference` finds.

    Attributes
    ----------
    q : (N, 2) the sampled pixels of A's valid area, px.
    diff_px : (N,) |project_B(R ray_A(q)) - q|, px; NaN where B does not see the ray.
    R : (3, 3) the fitted rotation, A's camera frame -> B's camera frame.
    rotation_deg : angle of R, degrees.
    step : grid spacing of the samples, px.
    image_size : (width, height), px.
    """

    q: NDArray
    diff_px: NDArray
    R: NDArray
    rotation_deg: float
    step: float
    image_size: tuple[int, int]

    def stats(self) -> dict[str, float]:
        """``median_px``, ``p95_px``, ``max_px`` of the finite differences and ``rotation_deg``;
        ``n`` samples, ``n_unseen`` where B does not see A's ray."""
        d = self.diff_px[np.isfinite(self.diff_px)]
        return {"median_px": float(np.median(d)), "p95_px": float(np.percentile(d, 95)),
                "max_px": float(d.max()), "rotation_deg": float(self.rotation_deg), "n": int(d.size),
                "n_unseen": int(self.diff_px.size - d.size)}


def sample_pixels(model, image_size: tuple[int, int], step: float | None = None) -> tuple[NDArray, NDArray, float]:
    """Pixels (N, 2) on a regular grid over the image where ``model`` sees something, their unit
    rays (N, 3) in the model's frame, and the grid step (px; default about 1/60 of the larger side)."""
    w, h = (int(v) for v in image_size)
    if step is None:
        step = max(2.0, max(w, h) / 60.0)
    xs = np.arange(step / 2, w - 0.5, step)
    ys = np.arange(step / 2, h - 0.5, step)
    q = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    with np.errstate(all="ignore"):
        rays = np.asarray(model.unproject(q), dtype=float)
    ok = np.all(np.isfinite(rays), axis=-1)
    return q[ok], rays[ok], float(step)


def projection_difference(A, B, image_size: tuple[int, int], step: float | None = None) -> ProjectionDiff:
    """Map the difference in projection between camera models ``A`` and ``B`` of one camera.

    Parameters
    ----------
    A, B : camera models (``project`` (..., 3) -> (..., 2) px, ``unproject`` (..., 2) px -> (..., 3)
        unit rays of the model's frame).
    image_size : (width, height) of the image, px.
    step : grid spacing of the samples, px (default: about 1/60 of the larger side).

    Returns
    -------
    ProjectionDiff
    """
    from scipy.optimize import least_squares  # heavy: scipy, only on this path (panocal calibrate imports none)
    from scipy.spatial.transform import Rotation

    q, ray_a, step = sample_pixels(A, image_size, step)
    if len(q) < 3:
        raise CompareError("the first calibration sees nothing of its image (no valid pixels to compare)")
    with np.errstate(all="ignore"):
        ray_b = np.asarray(B.unproject(q), dtype=float)
    both = np.all(np.isfinite(ray_b), axis=-1)
    if both.sum() < 3:
        raise CompareError("the two calibrations see no common part of the image")
    R0 = kabsch_rotation(ray_a[both].T @ ray_b[both])

    # points far along the rays (at infinity, as mrcal compares): a unit ray's point of a calibration at a
    # relative scale (b = 1) lies inside its mirror, which B would not see
    far = 1e6

    def project_b(R: NDArray) -> NDArray:
        with np.errstate(all="ignore"):
            return np.asarray(B.project(far * ray_a @ R.T, check=False), dtype=float)

    fit = np.all(np.isfinite(project_b(R0)), axis=-1) & both

    def resid(rv: NDArray) -> NDArray:
        r = project_b(Rotation.from_rotvec(rv).as_matrix())[fit] - q[fit]
        return np.nan_to_num(r, nan=0.0, posinf=0.0, neginf=0.0).ravel()

    rv0 = Rotation.from_matrix(R0).as_rotvec()
    sol = least_squares(resid, rv0, method="lm" if fit.sum() * 2 >= 3 else "trf", x_scale=1e-3)
    R = Rotation.from_rotvec(sol.x).as_matrix()
    with np.errstate(all="ignore"):
        qb = np.asarray(B.project(far * ray_a @ R.T), dtype=float)
    diff = np.linalg.norm(qb - q, axis=-1)
    return ProjectionDiff(q=q, diff_px=diff, R=R, rotation_deg=float(np.degrees(np.linalg.norm(sol.x))),
                          step=step, image_size=(int(image_size[0]), int(image_size[1])))


def compare_calibrations(path_a, cal_a, path_b, cal_b, step: float | None = None) -> ProjectionDiff:
    """:func:`projection_difference` of two :class:`~panocal.io.calibfile.Calibration` of one camera
    (read from ``path_a``, ``path_b``, named in errors): same model (or two families a calibration
    fits: the comparison is of projections, and a calibration may have chosen another family for the
    same camera), same image size."""

    both_calibrated = type(cal_a.model).calibratable and type(cal_b.model).calibratable
    if cal_a.model.name != cal_b.model.name and not both_calibrated:
        raise CompareError(f"{path_a} and {path_b}: different camera models ({cal_a.model.name} and "
                           f"{cal_b.model.name}); compare calibrations of one model")
    size_a, size_b = cal_a.image_size, cal_b.image_size
    if size_a is None and size_b is None:
        raise CompareError(f"{path_a} and {path_b}: neither file gives the image size (image_size)")
    if size_a is not None and size_b is not None and tuple(size_a) != tuple(size_b):
        raise CompareError(f"{path_a} and {path_b}: different image sizes ({size_a[0]}x{size_a[1]} and "
                           f"{size_b[0]}x{size_b[1]} px); compare calibrations of one camera")
    size = tuple(size_a if size_a is not None else size_b)
    try:
        return projection_difference(cal_a.model, cal_b.model, size, step)
    except CompareError as exc:
        raise CompareError(f"{path_a} and {path_b}: {exc}") from None


def heatmap_png(d: ProjectionDiff, path, title: str = "") -> Path:
    """Write the difference map (px) over the image as a PNG (atomically); returns the path."""

    w, h = d.image_size
    nx = int(math.ceil(w / d.step))
    ny = int(math.ceil(h / d.step))
    grid = np.full((ny, nx), np.nan)
    ix = np.clip((d.q[:, 0] // d.step).astype(int), 0, nx - 1)
    iy = np.clip((d.q[:, 1] // d.step).astype(int), 0, ny - 1)
    grid[iy, ix] = d.diff_px
    aspect = h / w if w else 1.0
    fig = agg_figure(7.0, max(2.5, 6.0 * aspect))
    ax = fig.add_subplot(1, 1, 1)
    finite = d.diff_px[np.isfinite(d.diff_px)]
    vmax = float(np.percentile(finite, 99)) if finite.size else 1.0
    im = ax.imshow(grid, extent=(0, w, h, 0), cmap="viridis", vmin=0.0, vmax=max(vmax, 1e-6),
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, label="projection difference after the fitted rotation (px)")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    if title:
        ax.set_title(title, fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, facecolor="white")
    return atomic_write_bytes(path, buf.getvalue(), fsync=False)


def write_compare_report(d: ProjectionDiff, out_dir, name_a: str, name_b: str) -> tuple[Path, Path]:
    """Write ``diff.png`` (the heat map) and ``index.html`` (figures and map) to ``out_dir``
    atomically; returns (png, html)."""

    out = Path(out_dir)
    png = heatmap_png(d, out / "diff.png", title=f"{name_a} vs {name_b}")
    s = d.stats()
    rows = [["median", f"{s['median_px']:.4f}"], ["95th percentile", f"{s['p95_px']:.4f}"],
            ["max", f"{s['max_px']:.4f}"], ["fitted rotation (deg)", f"{s['rotation_deg']:.4f}"],
            ["samples", str(s["n"])], ["samples the second does not see", str(s["n_unseen"])]]
    page = render("compare.html.j2", title="panocal compare", name_a=name_a, name_b=name_b, rows=rows)
    return png, atomic_write_text(out / "index.html", page)
