"""The calibration report: an HTML page with plots of a :class:`~panocal.calibration.result.CalibResult`.

:func:`write_report` writes ``index.html`` and its PNG plots into one folder; the page refers to
them by relative path and fetches nothing, so the folder can be moved or zipped as it is.

* ``residuals.png``: every used corner's residual (detected minus projected) drawn as an arrow at
  the corner, magnified by a stated factor; outliers in red; the mirror's rim and hole circles.
  Next to it, the cloud of all residual vectors.
* ``view_rms.png``: RMS reprojection error per view; views not used show why.
* ``coverage.png``: where the used corners lie in polar coordinates around the principal point
  (azimuth, radius in px), on a grid of sectors of the usable annulus between the hole and the rim.
  Empty cells are hatched, and the page says where to put the board next.
* ``uncertainty.png``: the projection uncertainty over the image (:mod:`panocal.calibration.uncertainty`).
* ``halves.png``: the used views split into two halves (alternate views), each refitted with the same
  model, and the difference in projection between the two after the best-fitting rotation
  (:mod:`panocal.calibration.halves`), with its median and 90th percentile.
* ``view_NNN.png`` (with ``images=``): thumbnails of the views with their detected corners.

The page shows the model family's own numbers (:func:`parameter_rows`): a hyperbolic mirror's a, b,
e, b/a and the lens' f; a paraboloid's h and its telecentric lens' magnification; for the generic
central (unified) model only xi, gamma, the principal point and the distortion, with no mirror numbers.
The model selection (``CalibResult.selection``) is a table of every candidate tried, the chosen one
marked, and the reasons; without one, the user's flags forced the model.

:func:`coverage` computes that grid and its hints on its own, so the calibration pipeline can use it
to refuse a set of views that leaves part of the mirror unconstrained.

Azimuth here is ``atan2(y - cy, x - cx)`` of a pixel, in degrees in [0, 360). The image's y axis
points down, so azimuth 90 deg is straight below the principal point in the image. For the ideal
model this is also the scene azimuth ``phi = atan2(y, x)`` in the mirror frame (docs/conventions.md).
"""

from __future__ import annotations

import html
import io
import math
import os
from pathlib import Path
from typing import Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal import __version__
from panocal.calibration.result import CalibResult, ViewResult
from panocal.calibration.coverage import (  # noqa: F401  (re-exported: the report's coverage)
    Coverage, coverage, coverage_from_points, image_direction,
)
from panocal.calibration.coverage import used_corners as _used_corners
from panocal.calibration.coverage import view_arrays as _view_arrays
from panocal.calibration.halves import HalfSplit, MIN_VIEWS, half_split, plot_half_split
from panocal.calibration.uncertainty import coverage_warning, plot_uncertainty
from panocal.errors import ParameterError
from panocal.io.atomic import atomic_write_bytes, atomic_write_text
from panocal.report import agg_figure, html_page, img_tag, table_html

__all__ = ["Coverage", "HalfSplit", "coverage", "coverage_from_points", "half_split", "image_direction",
           "parameter_rows", "write_report"]

#: Colours shared by the plots.
_C_INLIER = "#1f5fa8"
_C_OUTLIER = "#d62728"
_C_UNUSED = "#9a9a9a"
_C_RIM = "#444444"


# =============================================================================================
# plots
# =============================================================================================
def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, facecolor="white")
    return atomic_write_bytes(path, buf.getvalue(), fsync=False)


def _nice_below(x: float) -> float:
    """Largest 1, 2, 5 x 10^k not above x (x > 0)."""
    k = math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * 10.0**k <= x:
            return m * 10.0**k
    return 10.0**k  # pragma: no cover


def _nice_near(x: float) -> float:
    """1, 2, 5 x 10^k nearest to x in log scale."""
    k = math.floor(math.log10(x))
    cands = [m * 10.0**e for e in (k - 1, k, k + 1) for m in (1, 2, 5)]
    return min(cands, key=lambda c: abs(math.log(c / x)))


def _draw_circles(ax, result: CalibResult) -> None:
    m = result.model
    if m is None:
        return
    from matplotlib.patches import Circle  # heavy: matplotlib, only when a plot is drawn

    try:
        r_rim = float(m.rim_image_radius) if m.rim_radius is not None else None
    except (ArithmeticError, ValueError, ParameterError):  # a rim the model cannot image
        r_rim = None
    if r_rim and math.isfinite(r_rim):
        ax.add_patch(Circle((m.cx, m.cy), r_rim, fill=False, ls="--", lw=1.2, color=_C_RIM, label="mirror rim"))
    if m.hole_radius:
        ax.add_patch(Circle((m.cx, m.cy), m.hole_radius, fill=True, fc="#eeeeee", ec=_C_RIM, ls=":", lw=1.2,
                            label="hole (the lens' reflection)"))
    ax.plot([m.cx], [m.cy], "+", color=_C_RIM, ms=10, mew=1.5, label="principal point")


def _plot_residuals(result: CalibResult, path: Path) -> tuple[Path, str] | None:
    used_q, used_r, out_q, out_r, labels, other_q = [], [], [], [], [], []
    for i, v in enumerate(result.views):
        q, r, inl = _view_arrays(v)
        if not len(q):
            continue
        if not v.used:
            other_q.append(q)
            continue
        ok = np.all(np.isfinite(r), axis=1)
        used_q.append(q[inl & ok])
        used_r.append(r[inl & ok])
        out_q.append(q[~inl & ok])
        out_r.append(r[~inl & ok])
        labels.append((i, np.median(q, axis=0)))
    if not used_q and not other_q:
        return None
    cat = lambda a: np.concatenate(a) if a else np.zeros((0, 2))  # noqa: E731
    used_q, used_r, out_q, out_r, other_q = map(cat, (used_q, used_r, out_q, out_r, other_q))

    if result.image_size is not None:
        w, h = result.image_size
    else:
        allq = np.concatenate([used_q, out_q, other_q])
        w, h = float(np.nanmax(allq[:, 0])) + 1, float(np.nanmax(allq[:, 1])) + 1
    size = max(w, h)
    mag = np.hypot(used_r[:, 0], used_r[:, 1])
    p95 = float(np.percentile(mag, 95)) if len(mag) else 0.0
    scale = _nice_below(0.035 * size / p95) if p95 > 0 else 1.0
    key_px = _nice_near(p95) if p95 > 0 else 1.0

    fig = agg_figure(12.0, 6.8)
    gs = fig.add_gridspec(1, 2, width_ratios=[1.65, 1.0])
    ax = fig.add_subplot(gs[0])
    _draw_circles(ax, result)
    if len(other_q):
        ax.plot(other_q[:, 0], other_q[:, 1], ".", color=_C_UNUSED, ms=2, label="corners of unused views")
    if len(used_q):
        ax.plot(used_q[:, 0], used_q[:, 1], ".", color=_C_INLIER, ms=1.5, alpha=0.5)
        Q = ax.quiver(used_q[:, 0], used_q[:, 1], used_r[:, 0] * scale, used_r[:, 1] * scale, angles="xy",
                      scale_units="xy", scale=1.0, color=_C_INLIER, width=0.0022, headwidth=3.5, headlength=4,
                      label="inlier residual")
        ax.quiverkey(Q, 0.80, 1.025, key_px * scale, f"{key_px:g} px", labelpos="E", coordinates="axes",
                     fontproperties={"size": 9})
    n_capped = 0
    if len(out_q):
        om = np.hypot(out_r[:, 0], out_r[:, 1])
        cap = 0.08 * size / scale
        k = np.where(om > cap, cap / np.maximum(om, 1e-300), 1.0)
        n_capped = int((om > cap).sum())
        ax.quiver(out_q[:, 0], out_q[:, 1], out_r[:, 0] * k * scale, out_r[:, 1] * k * scale, angles="xy",
                  scale_units="xy", scale=1.0, color=_C_OUTLIER, width=0.0026, headwidth=3.5, headlength=4,
                  label="outlier residual")
        ax.plot(out_q[:, 0], out_q[:, 1], "x", color=_C_OUTLIER, ms=4, mew=1.0)
    for i, (x, y) in labels:
        ax.annotate(str(i), (x, y), fontsize=7, color="#333333", ha="center", va="center",
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.7))
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.set_title(f"Residuals (detected \N{MINUS SIGN} projected), magnified \N{MULTIPLICATION SIGN}{scale:g}",
                 loc="left", fontsize=11)
    ax.legend(loc="lower left", fontsize=8, framealpha=0.85)

    ax2 = fig.add_subplot(gs[1])
    if len(used_r):
        rms = float(np.sqrt(np.mean(np.sum(used_r**2, axis=1))))
        lim = max(4.0 * rms, float(np.percentile(np.abs(used_r), 99.5)) * 1.15, 1e-3)
        ax2.plot(used_r[:, 0], used_r[:, 1], ".", color=_C_INLIER, ms=2.5, alpha=0.35, label="inliers")
        if len(out_r):
            clipped = np.clip(out_r, -0.97 * lim, 0.97 * lim)
            ax2.plot(clipped[:, 0], clipped[:, 1], "x", color=_C_OUTLIER, ms=5, label="outliers (clipped to frame)")
        t = np.linspace(0, 2 * math.pi, 200)
        ax2.plot(rms * np.cos(t), rms * np.sin(t), "-", color="#222222", lw=1.0, label=f"rms {rms:.3g} px")
        mean = used_r.mean(axis=0)
        ax2.plot([mean[0]], [mean[1]], "+", color="#222222", ms=10, mew=1.5,
                 label=f"mean ({mean[0]:+.2g}, {mean[1]:+.2g}) px")
        ax2.axhline(0, color="#cccccc", lw=0.8, zorder=0)
        ax2.axvline(0, color="#cccccc", lw=0.8, zorder=0)
        ax2.set_xlim(-lim, lim)
        ax2.set_ylim(lim, -lim)
        ax2.set_aspect("equal")
        ax2.legend(loc="lower left", fontsize=8, framealpha=0.85)
    else:
        ax2.text(0.5, 0.5, "no fitted residuals", ha="center", va="center", transform=ax2.transAxes, color="#777")
        ax2.set_xticks([])
        ax2.set_yticks([])
    ax2.set_xlabel("residual x (px)")
    ax2.set_ylabel("residual y (px)")
    ax2.set_title(f"All residuals ({len(used_r)} inliers, {len(out_r)} outliers)", loc="left", fontsize=11)

    _save(fig, path)
    caption = (f"Each arrow is a corner's residual (detected minus projected), magnified {scale:g} times; "
               f"the key shows {key_px:g} px. Blue: inliers; red: corners rejected as outliers")
    caption += f" ({n_capped} long outlier arrows shortened)." if n_capped else "."
    caption += " Numbers are view indices."
    if result.model is not None:
        caption += " Dashed: the mirror rim; grey disc: the hole; +: the principal point."
    return path, caption


def _short(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n // 2 - 1] + "\N{HORIZONTAL ELLIPSIS}" + text[-(n - n // 2):]


def _plot_view_rms(result: CalibResult, path: Path) -> Path | None:
    views = result.views
    if not views:
        return None
    n = len(views)
    fig = agg_figure(10.0, min(0.26 * n + 1.4, 40.0))
    ax = fig.add_subplot(1, 1, 1)
    rms_vals = [v.rms_px for v in views if v.used and v.rms_px is not None and math.isfinite(v.rms_px)]
    xmax = max(rms_vals) if rms_vals else 1.0
    med = float(np.median(rms_vals)) if rms_vals else 0.0
    y = np.arange(n)
    for i, v in enumerate(views):
        if v.used and v.rms_px is not None and math.isfinite(v.rms_px):
            high = med > 0 and v.rms_px > 2.0 * med
            ax.barh(i, v.rms_px, color=_C_OUTLIER if high else _C_INLIER, height=0.7)
            _, _, inl = _view_arrays(v)
            n_out = int((~inl).sum())
            note = f"{v.rms_px:.3g}" + (f"  ({n_out} outlier{'s' * (n_out != 1)})" if n_out else "")
            ax.text(v.rms_px + 0.01 * xmax, i, note, va="center", fontsize=8, color="#333333")
        else:
            reason = v.reason or ("used, no rms" if v.used else "not used")
            ax.barh(i, xmax, color="#f1f1f1", height=0.7, hatch="///", edgecolor="#d0d0d0", lw=0)
            ax.text(0.01 * xmax, i, _short(("not used: " if not v.used else "") + reason, 90), va="center",
                    fontsize=8, color="#666666", style="italic")
    if result.rms_px is not None and math.isfinite(result.rms_px):
        ax.axvline(result.rms_px, color="#222222", lw=1.0, ls="--", label=f"overall rms {result.rms_px:.3g} px")
        ax.legend(loc="lower right", fontsize=8, framealpha=0.9)
    ax.set_yticks(y, [f"{i}  {_short(v.file, 34)}" for i, v in enumerate(views)], fontsize=8)
    ax.set_ylim(n - 0.5, -0.5)
    ax.set_xlim(0, xmax * 1.25)
    ax.set_xlabel("RMS reprojection error of the view's inlier corners (px)")
    ax.set_title("Per-view RMS (red: more than twice the median)", loc="left", fontsize=11)
    ax.grid(axis="x", color="#e5e5e5", lw=0.8)
    ax.set_axisbelow(True)
    return _save(fig, path)


def _plot_coverage(result: CalibResult, cov: Coverage, path: Path, used_only: bool) -> Path:
    from matplotlib import colormaps  # heavy: matplotlib, only when a plot is drawn

    fig = agg_figure(7.6, 7.6)
    ax = fig.add_subplot(1, 1, 1, projection="polar")
    ax.set_theta_zero_location("E")
    ax.set_theta_direction(-1)  # azimuth grows clockwise on screen, as in the image (y down)
    r_edges, a_edges = cov.radius_edges_px, np.radians(cov.azimuth_edges_deg)
    n_r, n_a = cov.counts.shape
    vmax = max(int(cov.counts.max()), 1)
    cmap = colormaps["Blues"]
    width = a_edges[1] - a_edges[0]
    for i in range(n_r):
        for j in range(n_a):
            cnt = int(cov.counts[i, j])
            kw = dict(width=width, bottom=r_edges[i], align="edge", lw=0.8)
            if not cov.reachable[i, j]:
                ax.bar(a_edges[j], r_edges[i + 1] - r_edges[i], color="#f4f4f4", edgecolor="#bbbbbb",
                       hatch="..", **kw)
            elif cnt < cov.min_corners:
                ax.bar(a_edges[j], r_edges[i + 1] - r_edges[i], color="#fdecec", edgecolor=_C_OUTLIER,
                       hatch="//", **kw)
            else:
                ax.bar(a_edges[j], r_edges[i + 1] - r_edges[i], color=cmap(0.12 + 0.55 * cnt / vmax),
                       edgecolor="white", **kw)
            ax.text(a_edges[j] + width / 2, 0.5 * (r_edges[i] + r_edges[i + 1]), str(cnt), ha="center",
                    va="center", fontsize=8, color=_C_OUTLIER if cnt < cov.min_corners else "#1a1a1a",
                    fontweight="bold" if cnt < cov.min_corners else "normal", zorder=5)
    if r_edges[0] > 0:
        ax.bar(0, r_edges[0], width=2 * math.pi, bottom=0, color="#dddddd", edgecolor="none", align="edge")
        ax.text(0, 0, "hole", ha="center", va="center", fontsize=8, color="#666666")
    pts = _used_corners(result, used_only)
    if len(pts):
        d = pts - cov.centre_px
        ax.scatter(np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1]), s=2, color="#0b2a55", alpha=0.45,
                   zorder=4, linewidths=0)
    ax.set_ylim(0, r_edges[-1] * 1.02)
    ax.set_rticks(r_edges)
    ax.set_yticklabels([f"{r:.0f}" + (" px" if k == len(r_edges) - 1 else "") for k, r in enumerate(r_edges)],
                       fontsize=7, color="#555555")
    ax.set_rlabel_position(float(cov.azimuth_edges_deg[1]) if n_a > 1 else 0.0)
    ax.set_thetagrids(cov.azimuth_edges_deg[:-1], [f"{a:.0f}\N{DEGREE SIGN}" for a in cov.azimuth_edges_deg[:-1]],
                      fontsize=9)
    ax.grid(color="#888888", lw=0.6, alpha=0.6)
    n_cov = int((cov.covered & cov.reachable).sum())
    n_reach = int(cov.reachable.sum())
    ax.set_title(f"Corner coverage around the principal point: {n_cov} of {n_reach} cells "
                 f"({100 * cov.fraction:.0f} %)\nradius in px, azimuth as in the image (y down); "
                 f"red hatched = no corners", fontsize=10)
    return _save(fig, path)


def _to_uint8_bgr(img: NDArray) -> NDArray:
    import cv2  # heavy: OpenCV, only when an image is handled here

    a = np.asarray(img)
    if a.dtype == np.uint8:
        out = a
    elif a.dtype == np.uint16:
        out = (a >> 8).astype(np.uint8)
    else:
        a = a.astype(np.float64)
        hi = 1.0 if np.nanmax(a) <= 1.0 else 255.0
        out = np.clip(np.nan_to_num(a) / hi * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if out.ndim == 2:
        return cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
    if out.shape[2] == 4:
        out = out[..., :3]
    return np.ascontiguousarray(out[..., ::-1])  # panocal images are RGB; cv2 writes BGR


def _thumbnail(img: NDArray, v: ViewResult, path: Path, side: int = 300) -> Path:
    """The whole view (left, with the crop outlined) and a crop around the board with its corners (right)."""
    import cv2  # heavy: OpenCV, only when an image is handled here

    bgr = _to_uint8_bgr(img)
    h, w = bgr.shape[:2]
    s_full = side / max(h, w)
    full = cv2.resize(bgr, (max(1, round(w * s_full)), max(1, round(h * s_full))), interpolation=cv2.INTER_AREA)
    q, _, inl = _view_arrays(v)
    good_q = np.all(np.isfinite(q), axis=1)
    shift = 4
    one = 2**shift

    def pt(x, y, x0, y0, sc):  # pixel centre convention: (0, 0) is the centre of the top-left pixel
        return int(round(((x - x0 + 0.5) * sc - 0.5) * one)), int(round(((y - y0 + 0.5) * sc - 0.5) * one))

    if not good_q.any():
        canvas = full
    else:
        lo, hi = q[good_q].min(axis=0), q[good_q].max(axis=0)
        half = 0.5 * max(hi - lo) * 1.35 + 20.0
        half = min(half, 0.5 * max(w, h))
        mid = 0.5 * (lo + hi)
        x0 = int(np.clip(round(mid[0] - half), 0, max(0, w - 2 * half)))
        y0 = int(np.clip(round(mid[1] - half), 0, max(0, h - 2 * half)))
        x1, y1 = min(w, int(x0 + 2 * half)), min(h, int(y0 + 2 * half))
        crop = bgr[y0:y1, x0:x1]
        sc = side / max(crop.shape[:2])
        crop = cv2.resize(crop, (max(1, round(crop.shape[1] * sc)), max(1, round(crop.shape[0] * sc))),
                          interpolation=cv2.INTER_AREA if sc < 1 else cv2.INTER_LINEAR)
        for (x, y), good, fin in zip(q, inl, good_q):
            if not fin:
                continue
            colour = (40, 170, 40) if (good and v.used) else ((40, 40, 215) if v.used else (0, 140, 255))
            cv2.circle(crop, pt(x, y, x0, y0, sc), 4 * one, colour, 1, cv2.LINE_AA, shift)
        cv2.rectangle(full, pt(x0 - 0.5, y0 - 0.5, 0, 0, s_full), pt(x1 - 0.5, y1 - 0.5, 0, 0, s_full),
                      (0, 200, 255), 1, cv2.LINE_AA, shift)
        gap = 8
        canvas = np.full((max(full.shape[0], crop.shape[0]), full.shape[1] + gap + crop.shape[1], 3), 255, np.uint8)
        canvas[:full.shape[0], :full.shape[1]] = full
        canvas[:crop.shape[0], full.shape[1] + gap:] = crop
    ok, buf = cv2.imencode(".png", canvas)
    return atomic_write_bytes(path, buf.tobytes(), fsync=False)


# =============================================================================================
# tables
# =============================================================================================
def _relative_scale(result: CalibResult) -> bool:
    return "relative" in (result.scale or "").lower()


def _rim_given(result: CalibResult) -> bool:
    """Whether the rim radius came from the datasheet (the scale note names it), not the rim circle."""
    return not _relative_scale(result) and "rim_radius = " in (result.scale or "")


def _status(model, n: str, result: CalibResult, rel: bool) -> str:
    """The parameter table's status of ``n``: held fixed, the family's own word on it, else fitted or derived."""
    sd = result.sigma.get(n)
    if n in result.fixed:
        return f"held fixed: {result.fixed[n]}"
    if n in result.undetermined:
        lo, hi = result.undetermined[n]["range"]
        return f"not determined: {lo:.4g} to {hi:.4g} (the 1-sigma covers that range)"
    own = model.report_status(n, sd, rel, _rim_given(result))
    if own is not None:
        return own
    if n in result.param_names or (sd is not None and n in model.theta_names):
        return "fitted"
    if sd is not None:
        return "derived"
    if n == "hole_radius":
        return "measured (lens reflection)"
    if n == "rim_radius":
        return "measured (rim circle)"
    return "derived"


def _covariance_sigma(result: CalibResult, name: str) -> float | None:
    """1-sigma of a fitted parameter from the result's covariance, or None where it has none."""
    names = tuple(result.param_names)
    C = result.covariance
    if C is None or name not in names:
        return None
    C = np.asarray(C, dtype=float)
    if C.shape != (len(names), len(names)):
        return None
    var = float(C[names.index(name), names.index(name)])
    return math.sqrt(var) if math.isfinite(var) and var >= 0 else None


def parameter_rows(result: CalibResult) -> list[list[object]]:
    """The report's parameter table: [name, value, 1-sigma, unit, status, meaning] per parameter
    (what the HTML report and the wizard show), for the result's model family: the numbers the
    family reports (``report_doc``: a hyperbola's a, b, e, b/a and f; a paraboloid's h and
    magnification; the unified model's xi and gamma only, no mirror; a fisheye lens's focal lengths
    and angle polynomial)."""
    m = result.model
    if m is None:
        return []
    vals = m.report_values()
    doc_of = type(m).report_doc
    rel = _relative_scale(result)
    optional = {"k1", "k2", "p1", "p2", "k3", "k4", *m.fit_terms.get("tilt", ()), *m.extra_names, "rim_radius",
                "rim_image_radius", "hole_radius"}
    names = [n for n in doc_of if n in vals]
    names += [n for n in list(result.sigma) + list(result.fixed) if n not in names and n in doc_of]
    rows = []
    for n in names:
        v = vals.get(n)
        mentioned = n in result.sigma or n in result.fixed
        if n in optional and not mentioned and not v:
            continue  # an option that is off (no distortion, no hole, ...)
        unit, doc = doc_of[n]
        sd = result.sigma.get(n)
        if sd is None:  # a fitted value whose sigma the result keeps only in the covariance
            sd = _covariance_sigma(result, n)
        sd_cell: object = "\N{EM DASH}" if sd is None else (float(sd) if math.isfinite(sd) else "n/a")
        rows.append([n, "\N{EM DASH}" if v is None else float(v), sd_cell, m.report_unit(n, unit, rel),
                     _status(m, n, result, rel), doc])
    return rows


def _correlations(result: CalibResult) -> str:
    C, names = result.covariance, tuple(result.param_names)
    if C is None or not names:
        return ""
    C = np.asarray(C, dtype=float)
    if C.shape != (len(names), len(names)):
        return f'<p class="bad">covariance is {C.shape}, but param_names has {len(names)} names</p>'
    sd = np.sqrt(np.clip(np.diag(C), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        R = C / np.outer(sd, sd)
    rows = [[n] + [round(float(x), 3) if math.isfinite(x) else "n/a" for x in R[i]] for i, n in enumerate(names)]
    strong = [f"{names[i]} / {names[j]} ({R[i, j]:+.3f})" for i in range(len(names)) for j in range(i + 1, len(names))
              if math.isfinite(R[i, j]) and abs(R[i, j]) > 0.95]
    out = "<p>Correlations of the fitted parameters (from the covariance):</p>" + table_html([""] + list(names), rows)
    if strong:
        out += ('<p class="bad">Strongly correlated (|r| &gt; 0.95): ' + html.escape(", ".join(strong)) +
                ": the views barely tell these apart. Views spread over the whole annulus help; the 1-sigmas of the "
                "physical numbers above cover what this leaves open (docs/maths.md §12): "
                + html.escape(type(result.model).degeneracy_note) + ".</p>")
    return out


def _views_table(result: CalibResult) -> str:
    rows = []
    for i, v in enumerate(result.views):
        q, _, inl = _view_arrays(v)
        corners = f"{int(inl.sum())} / {len(q)}" if v.used else (str(len(q)) if len(q) else "0")
        rms: object = float(v.rms_px) if (v.used and v.rms_px is not None) else "\N{EM DASH}"
        rows.append([i, v.file, "yes" if v.used else "no", v.method or "\N{EM DASH}", corners, rms, v.reason or ""])
    return table_html(["#", "file", "used", "detected by", "corners (inliers / detected)", "rms (px)",
                       "reason / note"], rows)


def _summary(result: CalibResult) -> str:
    status = ('<p class="ok"><b>Calibration succeeded.</b></p>' if result.ok else
              '<p class="bad"><b>Calibration failed.</b></p>')
    msg = "".join(f"<p>{html.escape(p)}</p>" for p in (result.message or "").split("\n\n") if p.strip())
    used = result.used_views
    n_inl = sum(int(_view_arrays(v)[2].sum()) for v in used)
    n_det = sum(len(_view_arrays(v)[0]) for v in used)
    m = result.model
    facts: list[list[object]] = [["model", f"{m.name}: {type(m).phrase}" if m is not None else "(none)"]]
    if result.ambiguous:
        facts.append(["cannot tell apart", ", ".join(result.ambiguous) + ": the views fit these families alike"])
    if result.rms_px is not None:
        facts.append(["rms reprojection error (px)", float(result.rms_px)])
    facts.append(["views used", f"{len(used)} of {len(result.views)}"])
    if used:
        facts.append(["corners used", f"{n_inl} (of {n_det} detected in the used views; "
                                      f"{n_det - n_inl} rejected as outliers)"])
    if result.image_size is not None:
        facts.append(["image size (px)", f"{result.image_size[0]} x {result.image_size[1]}"])
    if result.board is not None:
        facts.append(["board", repr(result.board)])
    if result.scale:
        facts.append(["scale", result.scale])
    body = "".join(f"<tr><th>{html.escape(str(k))}</th>" +
                   (f'<td class="num">{v:.4g}</td>' if isinstance(v, float) else f"<td>{html.escape(str(v))}</td>")
                   + "</tr>" for k, v in facts)
    return status + msg + f"<table><tbody>{body}</tbody></table>"


def _parameters(result: CalibResult) -> str:
    if result.model is None:
        return "<p>No model was fitted.</p>"
    out = table_html(["parameter", "value", "1-sigma", "unit", "status", "meaning"], parameter_rows(result))
    if result.fixed:
        items = "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>" for k, v in result.fixed.items())
        out += f"<p>Held fixed:</p><ul>{items}</ul>"
    out += f"<p>{html.escape(result.model.scale_paragraph(result.scale or 'not stated'))}</p>"
    if result.undetermined:
        items = "".join(f"<li><b>{html.escape(n)}</b>: from {v['range'][0]:.4g} to {v['range'][1]:.4g}; "
                        f"{html.escape(str(v.get('reason', '')))}</li>" for n, v in result.undetermined.items())
        out += f'<p class="bad"><b>Not determined by these views</b> (the 1-sigmas above cover these ranges):</p><ul>{items}</ul>'
    return out + _correlations(result)


def _num_cell(v: object, fmt: str) -> str:
    """A right-aligned number cell; an em dash for None, "n/a" for what is not a finite number."""
    if v is None:
        return '<td class="num">\N{EM DASH}</td>'
    if isinstance(v, int) and not isinstance(v, bool) and fmt == "d":
        return f'<td class="num">{v:d}</td>'
    try:
        x = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return '<td class="num">n/a</td>'
    return f'<td class="num">{format(x, fmt)}</td>' if math.isfinite(x) else '<td class="num">n/a</td>'


def _significance(sig: object) -> str:
    """``"k1 48.2σ, k2 3.1σ"``: each added term's |value| / sigma."""
    if not isinstance(sig, Mapping) or not sig:
        return "\N{EM DASH}"
    parts = []
    for name, v in sig.items():
        try:
            x = float(v)
        except (TypeError, ValueError):
            x = math.nan
        parts.append(f"{name} {x:.1f}\N{GREEK SMALL LETTER SIGMA}" if math.isfinite(x) else f"{name} n/a")
    return ", ".join(parts)


_STATUS_STYLE = {"ok": "color:#0a7d28", "failed": "color:#b00020", "unphysical": "color:#b00020",
                 "not tried": "color:#777777"}


def _selection(result: CalibResult) -> str:
    """The model selection (``result.selection``): every candidate tried, the chosen one marked, and
    the reasons; without a selection, that the user's flags forced the model."""
    sel = result.selection
    if not isinstance(sel, Mapping):
        model = result.model.name if result.model is not None else "the model"
        return (f"<p>Model forced by the user's flags: {html.escape(model)} with the terms the flags asked for; "
                "no other model was tried. Without model flags, <code>panocal calibrate</code> tries the "
                "hyperbolic, paraboloid and unified families with their optional terms and keeps a term only "
                "where held-out views support it.</p>")
    chosen = str(sel.get("chosen", ""))
    criterion = sel.get("criterion")
    folds = sel.get("folds")
    out = ""
    if criterion or folds:
        out += "<p><b>Criterion:</b> " + html.escape(str(criterion or "not stated"))
        if (isinstance(folds, (int, float)) and not isinstance(folds, bool) and math.isfinite(folds) and folds > 0
                and "fold" not in str(criterion)):
            out += f" (held-out rms from {int(folds)}-fold cross-validation over views)"
        out += ".</p>"
    head = ("model", "status", "rms (px)", "held-out rms (px)", "BIC", "parameters",
            "significance of its added terms (|value| / 1-sigma)", "note")
    rows = []
    candidates = sel.get("candidates")
    for c in candidates if isinstance(candidates, (list, tuple)) else []:
        if not isinstance(c, Mapping):
            continue
        label = str(c.get("label", "?"))
        status = str(c.get("status", ""))
        is_chosen = label == chosen
        n_params = c.get("n_params")
        counted = isinstance(n_params, (int, float)) and not isinstance(n_params, bool) and math.isfinite(n_params)
        n_cell = _num_cell(int(n_params) if counted else None, "d")  # a count: no decimals
        cells = [f"<td>{html.escape(label)}" + (" <b>(chosen)</b>" if is_chosen else "") + "</td>",
                 f'<td style="{_STATUS_STYLE.get(status, "")}">{html.escape(status)}</td>',
                 _num_cell(c.get("rms_px"), ".4g"), _num_cell(c.get("cv_rms_px"), ".4g"),
                 _num_cell(c.get("bic"), ".1f"), n_cell,
                 f"<td>{html.escape(_significance(c.get('significance')))}</td>",
                 f"<td>{html.escape(str(c.get('note') or ''))}</td>"]
        attrs = ' class="chosen" style="background:#e3f3e6;font-weight:600"' if is_chosen else ""
        rows.append(f"<tr{attrs}>" + "".join(cells) + "</tr>")
    if rows:
        out += ('<div class="scroll"><table><thead><tr>' + "".join(f"<th>{html.escape(h)}</th>" for h in head) +
                "</tr></thead><tbody>" + "".join(rows) + "</tbody></table></div>")
    else:
        out += "<p>No candidate model is recorded.</p>"
    out += f"<p><b>Chosen:</b> {html.escape(chosen) if chosen else 'none'}.</p>"
    reasons = sel.get("reasons")
    if isinstance(reasons, (list, tuple)) and reasons:
        out += "<p><b>Why:</b></p><ul>" + "".join(f"<li>{html.escape(str(r))}</li>" for r in reasons) + "</ul>"
    return out


# =============================================================================================
# the page
# =============================================================================================
def _uncertainty_section(result: CalibResult, path: Path) -> str | None:
    """The projection-uncertainty heat maps (:mod:`panocal.calibration.uncertainty`) with their
    caption and, where the boards never went, the warning; None without a model or covariance."""

    if result.model is None or result.image_size is None:
        return None
    try:
        png, caption = plot_uncertainty(result, path)
    except ParameterError:
        return None
    body = f"<figure>{img_tag(png.name, 'projection uncertainty', '100%')}<figcaption>{html.escape(caption)}" \
           "</figcaption></figure>"
    warning = coverage_warning(result, report=None)
    if warning:
        body += f"<p><b>Warning:</b> {html.escape(warning.replace('; see --report', ''))}</p>"
    return body


def _views_list(result: CalibResult, indices: list[int]) -> str:
    return ", ".join(f"{k} ({html.escape(result.views[k].file)})" for k in indices)


def _halves_section(result: CalibResult, path: Path, prior=None) -> str | None:
    """The two halves of the used views, each refitted, and the map of their difference
    (:mod:`panocal.calibration.halves`); None without a model (nothing to split)."""

    if result.model is None:
        return None
    split = half_split(result, prior=prior)
    if split.reason is not None:
        return (f"<p><b>Skipped:</b> {html.escape(split.reason)}.</p><p>With at least {MIN_VIEWS} used views the "
                "report splits them into two halves (alternate views), refits each with the same model and maps "
                "where the two disagree.</p>")
    png = plot_half_split(split, result, path)
    a, b = split.results
    n_near = int((split.near & np.isfinite(split.diff.diff_px)).sum())
    near = (f"median {split.median_near_px:.3g} px, 90 % {split.p90_near_px:.3g} px ({n_near} pixels)" if n_near
            else "no compared pixel")
    rows = [["median difference", f"{split.median_px:.3g} px"], ["90th percentile", f"{split.p90_px:.3g} px"],
            ["max", f"{split.max_px:.3g} px"],
            [f"where the boards went (within {split.near_px:.0f} px of a used corner)", near],
            ["fitted rotation between the halves", f"{split.rotation_deg:.4f} deg"],
            ["pixels compared", str(int(np.isfinite(split.diff.diff_px).sum()))],
            ["half A", f"{len(split.indices[0])} views, rms {a.rms_px:.3g} px"],
            ["half B", f"{len(split.indices[1])} views, rms {b.rms_px:.3g} px"]]
    if math.isfinite(split.expected_px) and split.expected_px > 0 and n_near:
        rows.insert(4, ["expected from the noise (2 \N{MULTIPLICATION SIGN} the calibration's own 1-sigma there)",
                        f"{split.expected_px:.3g} px"])
    rms = result.rms_px if result.rms_px is not None and math.isfinite(result.rms_px) else None
    verdict = ""
    if math.isfinite(split.expected_px) and split.expected_px > 0 and n_near:
        ratio = split.median_near_px / split.expected_px
        verdict = (f" The calibration's own projection uncertainty there (median 1-sigma {split.sigma_near_px:.3g} px, "
                   "from its covariance) predicts that two halves of its views, each with about twice its variance, "
                   f"differ by about {split.expected_px:.3g} px from the corners' noise alone; they differ by "
                   f"{ratio:.2g} times that. ")
        verdict += ("That is what the noise explains: either half alone gives the same camera." if ratio <= 2.0 else
                    "That is more than the noise explains: the views disagree with each other beyond their noise "
                    "(a model that does not describe the camera fully, or corners with systematic errors), so "
                    "the calibration's own uncertainty understates its error.")
    elif rms is not None:
        verdict = (f" For comparison, the calibration's rms reprojection error is {rms:.3g} px. Where the boards "
                   "went, a difference of the order of the corners' noise says that either half alone gives the same "
                   "camera; one many times larger says that the calibration depends on which views it got (too few "
                   "views, or a model that fits each set of views differently).")
    caption = ("The used views are split into two halves, alternate views in input order (A: the 1st, 3rd, 5th, "
               "... used view; B: the 2nd, 4th, ...), and each half is refitted with the same model family and "
               "terms. The map is |project_B(R ray_A(q)) − q| (px) over A's valid image area, after "
               "the rotation R that best maps A's rays onto B's (a camera turned on its mount is no change of "
               "calibration), as panocal compare does for two files. Dots: each half's corners; where no board "
               "went the difference is extrapolation.")
    where = (f" (where the boards went: median {split.median_near_px:.3g} px, 90 % {split.p90_near_px:.3g} px)"
             if n_near else "")
    return (f"<p>Two halves: median {split.median_px:.3g} px, 90 % {split.p90_px:.3g} px over the image{where}."
            f"{verdict}</p>"
            + table_html(["figure", "value"], rows)
            + f"<figure>{img_tag(png.name, 'difference in projection between the two halves', '860px')}"
              f"<figcaption>{html.escape(caption)}</figcaption></figure>"
            + f"<details><summary>Views of each half</summary><p>A: {_views_list(result, split.indices[0])}</p>"
              f"<p>B: {_views_list(result, split.indices[1])}</p></details>")


def write_report(result: CalibResult, out_dir: str | os.PathLike, *, images: Mapping[str, ArrayLike] | None = None,
                 title: str | None = None, max_thumbnails: int = 24,
                 coverage_grid: tuple[int, int] = (8, 3), prior=None, compare_halves: bool = True) -> Path:
    """Write ``index.html`` and its PNG plots for a calibration result into ``out_dir``.

    Parameters
    ----------
    result : the calibration result; a failed one (``ok=False``) shows its message and whatever
        views, corners and model it has.
    out_dir : output folder, created if needed. Files are written atomically: ``index.html``,
        ``residuals.png``, ``view_rms.png``, ``coverage.png``, ``view_NNN.png`` (NNN = view index).
    images : optional ``file -> image`` ((H, W) or (H, W, 3) RGB, uint8 / uint16 / float in [0, 1])
        for thumbnails of the views with their detected corners; keys match ``ViewResult.file``.
    title : page title (default ``"Calibration report"``).
    max_thumbnails : at most this many thumbnails.
    coverage_grid : (n_azimuth, n_radius) of the coverage grid.
    prior : the :class:`~panocal.calibration.fit.MirrorPrior` the calibration used, for the refits of
        the two halves of the views (default: what the result implies, see
        :func:`panocal.calibration.halves.half_split`).
    compare_halves : refit each half of the used views and map their difference (``halves.png``).

    Returns
    -------
    Path of ``index.html``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    title = title or "Calibration report"
    sections: list[tuple[str, str]] = [("Summary", _summary(result)), ("Model selection", _selection(result)),
                                       ("Parameters", _parameters(result))]

    res = _plot_residuals(result, out / "residuals.png")
    if res is not None:
        sections.append(("Residuals", f"<figure>{img_tag(res[0].name, 'residual vectors', '100%')}"
                                      f"<figcaption>{html.escape(res[1])}</figcaption></figure>"))

    rms_png = _plot_view_rms(result, out / "view_rms.png")
    if rms_png is not None:
        sections.append(("Per-view RMS", f"<figure>{img_tag(rms_png.name, 'per-view RMS', '900px')}</figure>"))

    used_only = bool(result.used_views)
    try:
        cov = coverage(result, *coverage_grid, used_only=used_only)
    except ParameterError:
        cov = None
    if cov is not None and (cov.n_points or result.model is not None):
        png = _plot_coverage(result, cov, out / "coverage.png", used_only)
        which = "inlier corners of the used views" if used_only else "corners of all views (none was used)"
        body = (f"<figure>{img_tag(png.name, 'corner coverage', '640px')}</figure>"
                f"<p>{cov.n_points} {which} fall into {int((cov.covered & cov.reachable).sum())} of "
                f"{int(cov.reachable.sum())} cells ({100 * cov.fraction:.0f} %) of the usable annulus, "
                f"radius {cov.radius_edges_px[0]:.0f}-{cov.radius_edges_px[-1]:.0f} px around "
                f"({cov.centre_px[0]:.1f}, {cov.centre_px[1]:.1f}).</p>")
        if cov.hints:
            body += ("<p><b>What to capture next:</b></p><ul>" +
                     "".join(f"<li>{html.escape(h)}</li>" for h in cov.hints) + "</ul>")
        else:
            body += '<p class="ok">Every cell of the annulus has corners.</p>'
        sections.append(("Coverage", body))

    unc = _uncertainty_section(result, out / "uncertainty.png")
    if unc is not None:
        sections.append(("Projection uncertainty", unc))

    halves = _halves_section(result, out / "halves.png", prior) if compare_halves else None
    if halves is not None:
        sections.append(("Two halves of the views", halves))

    sections.append(("Views", _views_table(result) if result.views else "<p>No views.</p>"))

    if images:
        figs = []
        for i, v in enumerate(result.views):
            if v.file not in images or len(figs) >= max_thumbnails:
                continue
            p = _thumbnail(np.asarray(images[v.file]), v, out / f"view_{i:03d}.png")
            state = "used" if v.used else "not used"
            figs.append(f"<figure>{img_tag(p.name, v.file)}<figcaption>{i}: {html.escape(v.file)} ({state})"
                        "</figcaption></figure>")
        if figs:
            sections.append(("Detected corners", "<p>Each view whole (the yellow box marks the crop) and cropped "
                             "around its corners. Green: inlier corners; red: outliers; orange: corners of views "
                             "that were not used.</p>" + "".join(figs)))

    page = html_page(title, sections, footer=f"panocal {__version__}")
    return atomic_write_text(out / "index.html", page)
