"""The mirror circle and a first model (``panocal.calibration.circle``), the first stage of board
detection (:mod:`panocal.calibration.detect`).

:func:`estimate_mirror_circle` finds the mirror's rim (and the hole of the camera's own reflection)
in the median of a few images: hypotheses from triples of edge points, scored on the edges, refined
on the polar profile. :func:`rough_model` turns the circle into a model good enough for unwarping
perspective views (the fit replaces it): a hyperbolic mirror, or, for an image circle without a hole,
a fisheye-like unified model (:func:`fisheye_rough_model`).

Pixels are ``(x, y)`` with (0, 0) at the centre of the top-left pixel (docs/conventions.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from panocal.calibration.detect_base import (_check_image, _grey, _in_order, _load, _single_or_many, _u8, _uint8_grey,
                                             detection_jobs)
from panocal.errors import ParameterError
from panocal.models import HyperbolicCamera, UnifiedCamera

#: Typical elevation (rad) of a mirror's rim seen from its focus, used by :func:`rough_model`.
TYPICAL_RIM_ELEVATION = math.radians(15.0)


# ---------------------------------------------------------------------------------------------
# 1. the mirror circle
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MirrorCircle:
    """The mirror disc and the central hole in a mirror image.

    Attributes
    ----------
    cx, cy : centre of the rim circle, px ((0, 0) = centre of the top-left pixel).
    rim_radius_px : radius of the rim circle (the edge of the mirror disc), px.
    hole_radius_px : radius of the hole (the disc where the lens sees itself), px; None if none was found.
    ok : whether a rim circle was found.
    reason : why not, or a note (e.g. how much of the rim is inside the image).
    rim_fraction : fraction of the rim circle's circumference supporting the fit (0..1).
    """

    cx: float
    cy: float
    rim_radius_px: float
    hole_radius_px: float | None
    ok: bool
    reason: str | None = None
    rim_fraction: float = 0.0

    def __bool__(self) -> bool:
        return self.ok


def _rim_hypotheses(g: NDArray, *, r_min: float, max_edges: int = 6000, n_triples: int = 200_000,
                    tol: float = 2.0, n_best: int = 4, max_hypotheses: int = 500,
                    jobs: int = 1) -> list[tuple[float, float, float, float]]:
    """Large circles supported by the image's edges: (cx, cy, r, support), best first.

    Random triples of Canny edge points propose circles (radius >= ``r_min``, centred in the middle
    of the image) on which all three edges point at the centre; each is scored by the edge points
    on it (within ``tol`` px) whose gradient points at its centre, per pixel of its circumference
    inside the image. Every edge pixel counts the same, so the
    low-contrast rim of a real mirror weighs as much as a high-contrast board.
    """
    h, w = g.shape
    g8 = _u8(cv2.GaussianBlur(g, (0, 0), 1.0))
    edges = cv2.Canny(g8, 10, 30, L2gradient=True)
    ys, xs = np.nonzero(edges)
    n_total = len(xs)
    if n_total < 20:
        return []
    if n_total > max_edges:
        sel = np.linspace(0, n_total - 1, max_edges).astype(np.intp)
        ys, xs = ys[sel], xs[sel]
    gx = cv2.Sobel(g8, cv2.CV_32F, 1, 0, ksize=3)[ys, xs].astype(np.float64)
    gy = cv2.Sobel(g8, cv2.CV_32F, 0, 1, ksize=3)[ys, xs].astype(np.float64)
    m = np.hypot(gx, gy)
    ok = m > 0
    p = np.stack([xs[ok], ys[ok]], axis=-1).astype(np.float64)
    n = np.stack([gx[ok] / m[ok], gy[ok] / m[ok]], axis=-1)
    density = len(p) / n_total
    rng = np.random.default_rng(0)
    i_all, j_all, k_all = rng.integers(0, len(p), size=(3, n_triples))
    cs, rs, found = [], [], 0
    # the triples in order, a block at a time, until max_hypotheses circles pass: the same first
    # max_hypotheses as testing all of them at once, without the work on the rest
    for b0 in range(0, n_triples, 25_000):
        i, j, k = i_all[b0:b0 + 25_000], j_all[b0:b0 + 25_000], k_all[b0:b0 + 25_000]
        a, b, cc = p[i], p[j], p[k]
        den = 2 * (a[:, 0] * (b[:, 1] - cc[:, 1]) + b[:, 0] * (cc[:, 1] - a[:, 1]) + cc[:, 0] * (a[:, 1] - b[:, 1]))
        ok = np.abs(den) > 1e-6
        a, b, cc, den, i, j, k = a[ok], b[ok], cc[ok], den[ok], i[ok], j[ok], k[ok]
        na, nb, nc = (np.sum(v * v, axis=1) for v in (a, b, cc))
        ux = (na * (b[:, 1] - cc[:, 1]) + nb * (cc[:, 1] - a[:, 1]) + nc * (a[:, 1] - b[:, 1])) / den
        uy = (na * (cc[:, 0] - b[:, 0]) + nb * (a[:, 0] - cc[:, 0]) + nc * (b[:, 0] - a[:, 0])) / den
        c = np.stack([ux, uy], axis=-1)
        r = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
        # a catadioptric mirror is centred in the image, give or take a quarter of its shorter side
        good = (r >= r_min) & (np.hypot(ux - (w - 1) / 2, uy - (h - 1) / 2) <= 0.25 * min(h, w))
        for idx, pt in ((i, a), (j, b), (k, cc)):  # the edges' normals must point at the centre
            v = pt - c
            good &= np.abs(v[:, 0] * n[idx, 0] + v[:, 1] * n[idx, 1]) > 0.97 * np.hypot(v[:, 0], v[:, 1])
        cs.append(c[good])
        rs.append(r[good])
        found += int(good.sum())
        if found >= max_hypotheses:
            break
    c, r = np.concatenate(cs), np.concatenate(rs)
    if not len(r):
        return []
    if len(r) > max_hypotheses:
        c, r = c[:max_hypotheses], r[:max_hypotheses]  # the triples are random already
    t = np.linspace(0.0, 2 * np.pi, 90, endpoint=False)

    def scored(k: NDArray, pts: NDArray, nrm: NDArray) -> NDArray:
        """Scores of the hypotheses ``k`` on the edge points ``pts`` (normals ``nrm``), in chunks of
        128 scored in parallel (numpy releases the GIL in these array loops)."""
        out = np.empty(len(k))
        dens = density * len(pts) / len(p)

        def chunk(k0: int) -> None:  # each chunk writes its own slice
            cc, rr = c[k[k0:k0 + 128]], r[k[k0:k0 + 128]]
            vx, vy = pts[None, :, 0] - cc[:, 0:1], pts[None, :, 1] - cc[:, 1:2]
            d2 = vx * vx + vy * vy
            # |dist - r| < tol on squares (r >= r_min > tol), and the gradient test only for the
            # few point-circle pairs that pass
            i, j = np.nonzero((d2 > ((rr - tol) ** 2)[:, None]) & (d2 < ((rr + tol) ** 2)[:, None]))
            vi, vj = vx[i, j], vy[i, j]
            aligned = np.abs(vi * nrm[j, 0] + vj * nrm[j, 1]) > 0.97 * np.sqrt(d2[i, j])
            cnt = np.bincount(i[aligned], minlength=len(cc))
            ox, oy = cc[:, 0:1] + rr[:, None] * np.cos(t), cc[:, 1:2] + rr[:, None] * np.sin(t)
            frac = ((ox >= 0) & (ox <= w - 1) & (oy >= 0) & (oy <= h - 1)).mean(axis=1)
            out[k0:k0 + 128] = cnt / (dens * 2 * np.pi * rr * np.maximum(frac, 0.25))

        _in_order(chunk, range(0, len(k), 128), jobs)
        return out

    every = np.arange(len(r))
    step = len(p) // RIM_COARSE_EDGES
    if len(r) > 2 * RIM_RESCORED and step >= 2:
        # on about RIM_COARSE_EDGES edge points first; the best RIM_RESCORED hypotheses again on all
        coarse = scored(every, p[::step], n[::step])
        best = np.sort(np.argsort(-coarse, kind="stable")[:RIM_RESCORED])
        scores = np.full(len(r), -np.inf)
        scores[best] = scored(best, p, n)
    else:
        scores = scored(every, p, n)
    out: list[tuple[float, float, float, float]] = []
    for k in np.argsort(-scores):
        if all(math.hypot(c[k, 0] - o[0], c[k, 1] - o[1]) > 8 or abs(r[k] - o[2]) > 8 for o in out):
            out.append((float(c[k, 0]), float(c[k, 1]), float(r[k]), float(scores[k])))
        if len(out) == n_best:
            break
    return out


#: Rim hypotheses scored on all the edge points, the best of a first scoring on about
#: RIM_COARSE_EDGES of them (evenly spaced in the image's edge order). With 500 hypotheses (1,500
#: before) and the best 60 rescored (200 before) the circle takes half the time (0.09 instead of
#: 0.17 s a set) and is the same on the 11 sets of bench/calibrate_e2e.py (within 0.15 px on the
#: real images, whose rim is cut by the image border).
RIM_RESCORED = 60
RIM_COARSE_EDGES = 750


def _masked_median(a: NDArray, valid: NDArray, min_count: int) -> NDArray:
    """Median over axis 0 of ``a`` where ``valid`` (lower median), 0 where fewer than ``min_count``."""
    srt = np.sort(np.where(valid, a, np.inf), axis=0)
    n = valid.sum(axis=0)
    med = srt[np.maximum(n - 1, 0) // 2, np.arange(a.shape[1])]
    return np.where(n >= max(min_count, 1), med, 0.0)


def _polar(g: NDArray, c, r_max: float, n_ang: int = 720):
    """Samples of ``g`` on rays from ``c``: angles (A,), radii (R,) at 1 px, values (A, R), valid (A, R)."""
    ang = (np.arange(n_ang) + 0.5) * (2.0 * np.pi / n_ang)
    r = np.arange(0.0, r_max, 1.0)
    mx = (c[0] + np.cos(ang)[:, None] * r[None]).astype(np.float32)
    my = (c[1] + np.sin(ang)[:, None] * r[None]).astype(np.float32)
    h, w = g.shape
    valid = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    vals = cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return ang, r, vals, valid


def _radial_derivative(vals: NDArray) -> NDArray:
    sm = cv2.GaussianBlur(vals, (0, 0), sigmaX=1.0, sigmaY=0.01)
    d = np.zeros_like(sm)
    d[:, 1:-1] = 0.5 * (sm[:, 2:] - sm[:, :-2])
    return d


def _profile_peaks(prof: NDArray, lo: int, hi: int, frac: float = 0.3) -> list[int]:
    """Radii of the local maxima of |prof| in [lo, hi) stronger than ``frac`` of the strongest one."""
    a = np.abs(np.nan_to_num(prof[lo:hi]))
    if a.size < 3 or a.max() <= 0:
        return []
    peak = (a[1:-1] >= a[:-2]) & (a[1:-1] >= a[2:]) & (a[1:-1] >= frac * a.max())
    return [lo + 1 + int(i) for i in np.flatnonzero(peak)]


def _edge_points(vals, valid, d, ang, c, r0: float, sign: float, half: int, rel_strength: float = 0.3):
    """On every ray, the edge within ``half`` px of ``r0`` (of the given sign, or the strongest of
    either sign for ``sign=0``), to sub-pixel accuracy. Rays whose edge is weaker than
    ``rel_strength`` times the median edge, or that leave the image, are dropped.

    Returns (M, 2) edge points (px) and the median edge strength.
    """
    lo, hi = int(max(1, r0 - half)), int(min(d.shape[1] - 2, r0 + half)) + 1
    if hi - lo < 3:
        return np.zeros((0, 2)), 0.0
    win = d[:, lo:hi] * sign if sign else np.abs(d[:, lo:hi])
    ok_rows = valid[:, max(0, lo - 2):hi + 2].all(axis=1)
    if not ok_rows.any():
        return np.zeros((0, 2)), 0.0
    k = np.argmax(win, axis=1)
    rows = np.arange(len(ang))
    best = win[rows, k]
    strength = float(np.median(best[ok_rows]))
    ok = ok_rows & (best >= rel_strength * strength) & (best > 0) & (k > 0) & (k < hi - lo - 1)
    rows, k = rows[ok], k[ok]
    y0, y1, y2 = win[rows, k - 1], win[rows, k], win[rows, k + 1]
    den = y0 - 2 * y1 + y2
    off = np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
    r = lo + k + np.clip(off, -0.5, 0.5)
    return np.stack([c[0] + r * np.cos(ang[rows]), c[1] + r * np.sin(ang[rows])], axis=-1), strength


def _dark_disc(vals: NDArray, valid: NDArray, r: float, r_rim: float) -> bool:
    """Whether the disc of radius ``r`` about the rays' centre is a hole -- the lens's own reflection,
    darker than the mirror around it (within 0.8 of the ring from 1.2 to 1.6 r) and at least 2 % of
    the rim's radius -- and not the centre of a fisheye's image, where the median image is as
    bright inside as around (a 4 to 12 px "hole" of the same brightness on the synthetic fisheyes,
    against 12 to 15 % of the rim and 0.2 to 0.6 of the ring's brightness on the real and synthetic
    mirror images). ``vals``, ``valid``: (A, R) samples on rays at 1 px (:func:`_polar`)."""
    if r < 0.02 * r_rim:
        return False
    inner, ring = slice(0, int(0.8 * r)), slice(int(math.ceil(1.2 * r)), int(1.6 * r) + 1)
    a, b = vals[:, inner][valid[:, inner]], vals[:, ring][valid[:, ring]]
    return bool(a.size and b.size and float(a.mean()) < 0.8 * float(b.mean()))


def _ransac_circle(p: NDArray, tol: float = 1.5, iters: int = 300):
    """(cx, cy, r, inlier mask) of the circle through most points (M, 2), deterministic."""
    if len(p) < 3:
        return None
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(p), size=(iters, 3))
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    ok = np.abs(d) > 1e-9
    a, b, c, d = a[ok], b[ok], c[ok], d[ok]
    if not len(d):
        return None
    na, nb, nc = (np.sum(v * v, axis=1) for v in (a, b, c))
    ux = (na * (b[:, 1] - c[:, 1]) + nb * (c[:, 1] - a[:, 1]) + nc * (a[:, 1] - b[:, 1])) / d
    uy = (na * (c[:, 0] - b[:, 0]) + nb * (a[:, 0] - c[:, 0]) + nc * (b[:, 0] - a[:, 0])) / d
    r = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
    res = np.abs(np.hypot(p[None, :, 0] - ux[:, None], p[None, :, 1] - uy[:, None]) - r[:, None])
    count = (res <= tol).sum(axis=1)
    k = int(np.argmax(count))
    return float(ux[k]), float(uy[k]), float(r[k]), res[k] <= tol


def _rim_near(g: NDArray, c, r0: float, r_min: float, tol: int = 6):
    """Refine a rim hypothesis (centre ``c``, radius ``r0``, either up to ~``tol`` px off) on rays
    from ``c``: (cx, cy, r, support), support being the share of the rays through the part of the
    circle inside the image whose edge lies on it; None if there is no such circle."""
    h, w = g.shape
    ang, _, vals, valid = _polar(g, c, min(r0 + tol + 8, math.hypot(w, h)), n_ang=360)
    d = _radial_derivative(vals)
    pts, _ = _edge_points(vals, valid, d, ang, c, float(r0), 0.0, tol + 3, rel_strength=0.0)
    fit = _ransac_circle(pts)
    if fit is None or fit[2] < r_min:
        return None
    on = np.stack([fit[0] + fit[2] * np.cos(ang), fit[1] + fit[2] * np.sin(ang)], axis=-1)
    n_in = int(np.sum((on[:, 0] >= 0) & (on[:, 0] <= w - 1) & (on[:, 1] >= 0) & (on[:, 1] <= h - 1)))
    if n_in < 0.25 * len(ang):
        return None
    return fit[0], fit[1], fit[2], float(fit[3].sum()) / n_in


def _fit_circle(p: NDArray, iters: int = 6):
    """Robust circle fit to points (M, 2): algebraic start, then reweighted geometric fit with
    outlier rejection. Returns (cx, cy, r, inlier mask)."""
    inl = np.ones(len(p), bool)
    if len(p) < 3:
        return float("nan"), float("nan"), float("nan"), inl
    cx = cy = r = float("nan")
    for _ in range(iters):
        q = p[inl]
        if len(q) < 3:
            break
        A = np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))])
        bvec = -(q[:, 0] ** 2 + q[:, 1] ** 2)
        sol, *_ = np.linalg.lstsq(A, bvec, rcond=None)
        cx, cy = -sol[0] / 2, -sol[1] / 2
        r = math.sqrt(max(cx * cx + cy * cy - sol[2], 1e-12))
        # Gauss-Newton on the geometric distance
        for _ in range(5):
            dxy = q - [cx, cy]
            dist = np.hypot(dxy[:, 0], dxy[:, 1])
            res = dist - r
            J = np.column_stack([-dxy[:, 0] / dist, -dxy[:, 1] / dist, -np.ones(len(q))])
            step, *_ = np.linalg.lstsq(J, -res, rcond=None)
            cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        res_all = np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r
        mad = float(np.median(np.abs(res_all[inl]))) * 1.4826
        new = np.abs(res_all) <= max(3.0 * mad, 0.5)
        if np.array_equal(new, inl):
            break
        inl = new
    return float(cx), float(cy), float(r), inl


def _median_grey(images: list[NDArray], greys: list[NDArray]) -> NDArray:
    """Per-pixel median (H, W) float32 of the grey images ``greys`` (of ``images``): exactly
    ``np.median(np.stack(greys), axis=0)``. When all are uint8 (and at most 16), from the uint8
    grey images sorted pixel by pixel by an odd-even transposition network of elementwise
    minima and maxima: 40 ms instead of 180 ms for nine 1280x1280 images."""
    n = len(greys)
    if n > 16 or not all(np.asarray(im).dtype == np.uint8 for im in images):
        return np.median(np.stack(greys), axis=0).astype(np.float32)
    return _median_u8([_uint8_grey(np.asarray(im)) for im in images])


def _median_u8(x: list[NDArray]) -> NDArray:
    """Per-pixel median (H, W) float32 in [0, 1] of uint8 grey images ``x`` (at most 16; the mean
    of the middle two for an even number), by the sorting network of :func:`_median_grey`."""
    x = list(x)
    n = len(x)
    for r in range(n):  # n rounds of compare-exchange sort any n values
        for i in range(r % 2, n - 1, 2):
            x[i], x[i + 1] = np.minimum(x[i], x[i + 1]), np.maximum(x[i], x[i + 1])
    k = n // 2
    if n % 2:
        return x[k].astype(np.float32) * np.float32(1.0 / 255.0)
    lo, hi = (x[j].astype(np.float32) * np.float32(1.0 / 255.0) for j in (k - 1, k))
    return (lo + hi) / np.float32(2.0)


def estimate_mirror_circle(images, *, max_images: int = 9, jobs: int | None = None) -> MirrorCircle:
    """Find the mirror disc (its rim circle) and the central hole in images of one camera.

    The images are reduced to their per-pixel median (at most ``max_images`` of them, evenly
    spaced), which keeps the static mirror, housing and hole and removes the moving board. Circles
    through random triples of edge points whose gradients point at the circle's centre propose rims
    (radius >= 20 % of the image's shorter side, centre within a quarter of it from the image
    centre), scored by the edge pixels on them; the best few are re-located on rays from their
    centre, and the best supported becomes the rim. Around its centre the rim and the hole (the
    innermost concentric edge present at most angles) are located on every ray to sub-pixel
    accuracy and fitted with a robust circle fit. Rays that leave the image are ignored, so a rim
    cut by the image border (as in most real cameras) is handled.

    Parameters
    ----------
    images : one (H, W[, C]) image, or a sequence of them (uint8, uint16 or float), or file names.
    max_images : most images used for the median.
    jobs : threads for the grey conversions and the circle scoring (default
        :func:`detection_jobs`); the result is the same for any number.

    Returns
    -------
    MirrorCircle
        ``ok=False`` with a ``reason`` when no rim circle is found (e.g. a blank image).

    Examples
    --------
    >>> yy, xx = np.mgrid[0:200, 0:240]
    >>> r = np.hypot(xx - 121.0, yy - 98.0)
    >>> img = np.where((r < 90) & (r > 15), 160, 5).astype(np.uint8)
    >>> c = estimate_mirror_circle(img)
    >>> c.ok, round(c.cx), round(c.cy), round(c.rim_radius_px), round(c.hole_radius_px)
    (True, 121, 98, 90, 15)
    """
    imgs = _single_or_many(images)
    if not imgs:
        raise ParameterError("estimate_mirror_circle: give at least one image")
    if len(imgs) > max_images:
        imgs = [imgs[int(i)] for i in np.linspace(0, len(imgs) - 1, max_images).round()]
    n_jobs = detection_jobs(jobs)
    loaded = [_load(im) for im in imgs]
    # uint8 images (at most 16): their uint8 greys, sorted pixel by pixel (_median_u8), without
    # the float greys (12 ms per 1280x1280 image)
    u8 = len(loaded) <= 16 and all(im.dtype == np.uint8 for im in loaded)
    greys = _in_order((lambda im: _uint8_grey(_check_image(im, "images[]"))) if u8 else
                      (lambda im: _grey(im, "images[]")), loaded, n_jobs)
    shape = greys[0].shape
    if any(g.shape != shape for g in greys):
        raise ParameterError(f"estimate_mirror_circle: all images must have the same size, got "
                             f"{sorted({g.shape[::-1] for g in greys})}")
    if u8:
        g = _median_u8(greys)
    else:
        g = greys[0] if len(greys) == 1 else _median_grey(loaded, greys)
    h, w = shape
    nan = float("nan")

    def fail(reason: str) -> MirrorCircle:
        return MirrorCircle(nan, nan, nan, None, False, reason)

    if float(g.max() - g.min()) < 0.02:
        return fail("no mirror found: the image is blank (no contrast)")
    r_min = 0.2 * min(h, w)
    hyps = _rim_hypotheses(g, r_min=r_min, jobs=n_jobs)
    if not hyps:
        return fail(f"no mirror rim found: no circular edge of radius >= {r_min:.0f} px near the image centre")
    # refine each hypothesis on rays from its centre and keep the best supported one
    fits = [f for f in (_rim_near(g, hyp[:2], hyp[2], r_min) for hyp in hyps) if f is not None]
    if not fits:
        return fail(f"no mirror rim found: no circular edge of radius >= {r_min:.0f} px near the image centre")
    rim = max(fits, key=lambda f: f[3])[:3]
    hole = None
    rim_frac, note = 0.0, None
    for it in range(2):
        cx, cy, r_rim = rim
        r_max = min(math.hypot(max(cx, w - 1 - cx), max(cy, h - 1 - cy)), r_rim + 20)
        ang, rr, vals, valid = _polar(g, (cx, cy), r_max)
        d = _radial_derivative(vals)
        prof = _masked_median(d, valid, int(0.15 * len(ang)))
        ir = int(round(r_rim))
        sign = float(np.sign(prof[ir - 3:ir + 4].sum()))
        pts, _ = _edge_points(vals, valid, d, ang, (cx, cy), r_rim, sign, 4 if it else 6)
        if len(pts) < 20:
            return fail("no mirror rim found: too few rim edge points")
        rx, ry, rrad, inl = _fit_circle(pts)
        rim = (rx, ry, rrad)
        rim_frac = float(inl.sum()) / len(ang)
        n_rays_in = int(np.sum(valid[:, min(ir, valid.shape[1] - 1)]))
        # the hole: the innermost strong concentric edge well inside the rim
        hole = None
        lim = int(0.6 * rrad)
        peaks = _profile_peaks(prof, 3, lim, frac=0.25)
        if peaks:
            r_h = float(peaks[0])
            sign_h = float(np.sign(prof[peaks[0] - 2:peaks[0] + 3].sum()))
            hp, _ = _edge_points(vals, valid, d, ang, (cx, cy), r_h, sign_h, int(max(3, min(6, 0.2 * r_h))))
            if len(hp) >= 20:
                hx, hy, hrad, hinl = _fit_circle(hp)
                if math.isfinite(hrad) and hinl.sum() >= 0.3 * len(ang) and hrad < 0.6 * rrad and \
                        _dark_disc(vals, valid, hrad, rrad):
                    hole = (hx, hy, hrad)
        if n_rays_in < 0.99 * len(ang):
            note = f"the rim circle is {100.0 * n_rays_in / len(ang):.0f} % inside the image"
    if rim_frac < 0.25:
        return MirrorCircle(rim[0], rim[1], rim[2], float(hole[2]) if hole else None, False,
                            f"no reliable mirror rim: only {100 * rim_frac:.0f} % of the circle supports the fit",
                            rim_frac)
    return MirrorCircle(float(rim[0]), float(rim[1]), float(rim[2]), float(hole[2]) if hole else None, True,
                        note if hole else ((note + "; " if note else "") + "no hole found"), rim_frac)


# ---------------------------------------------------------------------------------------------
# 2. a model good enough for unwarping
# ---------------------------------------------------------------------------------------------
def rough_model(circle: MirrorCircle, image_size, xi: float = 0.9, *,
                rim_elevation: float = TYPICAL_RIM_ELEVATION) -> HyperbolicCamera | UnifiedCamera:
    """A model from the image circle alone, for unwarping before any calibration.

    A circle with a hole (the lens's own reflection in a mirror) gets a hyperbolic mirror: the
    principal point is the rim circle's centre; the mirror has ``xi`` (b = 1, a relative scale);
    gamma is chosen so that the rim circle sits at ``rim_elevation`` seen from the focus (unified
    model: ``r_rim = gamma cos(eta) / (xi - sin(eta))``), and the rim and hole limits reproduce the
    circle's radii.

    A circle without a hole is a fisheye's image circle (:func:`fisheye_rough_model`): a mirror's
    hyperbola would stretch the image near the circle radially 1.8 times more than a fisheye does,
    enough to bend a board seen there past what the detectors find in a view.

    Parameters
    ----------
    circle : from :func:`estimate_mirror_circle` (must be ``ok``).
    image_size : (width, height) px (used to check the circle).
    xi : the unified model's xi of the mirror, in (0, 1); 0.9 is typical of hyperbolic mirrors.
    rim_elevation : assumed elevation of a mirror's rim, rad.

    Returns
    -------
    HyperbolicCamera
        In relative units (b = 1); a :class:`~panocal.models.UnifiedCamera` for a circle without a hole.

    Raises
    ------
    ParameterError
        For a circle that was not found or lies outside the image, or xi outside (0, 1).

    Examples
    --------
    >>> c = MirrorCircle(639.5, 479.5, 520.0, 60.0, True)
    >>> m = rough_model(c, (1280, 960))
    >>> round(m.rim_image_radius, 6), round(math.degrees(m.rim_elevation), 6)
    (520.0, 15.0)
    >>> type(rough_model(MirrorCircle(639.5, 479.5, 470.0, None, True), (1280, 960))).__name__
    'UnifiedCamera'
    """
    _check_circle(circle, image_size, "rough_model")
    if not 0.0 < xi < 1.0:
        raise ParameterError(f"rough_model: xi must be in (0, 1), got {xi}")
    if not -math.pi / 2 < rim_elevation < math.asin(xi):
        raise ParameterError(f"rough_model: rim_elevation must be in (-pi/2, asin(xi)) rad, got {rim_elevation}")
    hole = circle.hole_radius_px
    hole = float(hole) if hole is not None and math.isfinite(hole) and hole > 0 else None
    if hole is None:
        return fisheye_rough_model(circle, image_size)
    rho = float(circle.rim_radius_px)
    gamma = rho * (xi - math.sin(rim_elevation)) / math.cos(rim_elevation)
    base = HyperbolicCamera.from_unified(xi, gamma, circle.cx, circle.cy, b=1.0)
    # mirror radius (b = 1 units) of the point imaged at rho: lambda' rho (docs/maths.md §1, eq. 12)
    N = math.hypot(rho, base.f)
    den = base.e * base.f - base.b * N
    if den <= 0:  # cannot happen for rim_elevation < asin(xi); kept as a guard
        raise ParameterError("rough_model: the rim circle is beyond what the mirror can show")
    rim_radius = base.a * base.a / den * rho
    return HyperbolicCamera(a=base.a, b=base.b, f=base.f, cx=circle.cx, cy=circle.cy, rim_radius=rim_radius,
                            hole_radius=hole)


#: Half-angle from the axis (rad) that :func:`fisheye_rough_model` takes a fisheye's image circle
#: to see: the lenses whose whole image circle is inside the image see 180 to 200 degrees.
TYPICAL_FISHEYE_HALF_ANGLE = math.radians(95.0)
#: The unified model's xi of :func:`fisheye_rough_model`: its radial over tangential stretch
#: ``(xi cos(theta) + 1) / (xi + cos(theta))`` is within 6 % of an equidistant fisheye's
#: ``sin(theta) / theta`` from the axis to 95 degrees off it (a hyperbolic mirror's, xi = 0.9, is
#: 1.8 times it at 90 degrees).
FISHEYE_XI = 1.6


def fisheye_rough_model(circle: MirrorCircle, image_size, *, xi: float = FISHEYE_XI,
                        half_angle: float = TYPICAL_FISHEYE_HALF_ANGLE) -> UnifiedCamera:
    """A fisheye-like model of an image circle without a hole, for unwarping before any calibration:
    the unified model with ``xi`` > 1 (the shape of an equidistant lens, r = f theta, to within a
    few per cent locally, see :data:`FISHEYE_XI`), the principal point at the circle's centre, gamma
    putting the circle at ``half_angle`` from the axis (-z), seeing nothing beyond it.

    Parameters
    ----------
    circle : the image circle (from :func:`estimate_mirror_circle`, ``ok``).
    image_size : (width, height) px.
    xi : > 1.
    half_angle : rad from the axis, in (0, the fold of ``xi``: pi - acos(1/xi)).

    Examples
    --------
    >>> m = fisheye_rough_model(MirrorCircle(511.5, 511.5, 490.0, None, True), (1024, 1024))
    >>> round(m.rim_image_radius, 6), round(math.degrees(m.rim_elevation), 3)
    (490.0, 5.0)
    """
    _check_circle(circle, image_size, "fisheye_rough_model")
    if not (xi > 1.0 and 0.0 < half_angle < math.pi - math.acos(1.0 / xi)):
        raise ParameterError(f"fisheye_rough_model: xi must be > 1 and half_angle in (0, pi - acos(1/xi)) rad, "
                             f"got xi={xi}, half_angle={half_angle}")
    rho = float(circle.rim_radius_px)
    # r = gamma sin(theta) / (xi + cos(theta)), theta from the axis -z
    gamma = rho * (xi + math.cos(half_angle)) / math.sin(half_angle)
    return UnifiedCamera(xi=xi, gamma=gamma, cx=float(circle.cx), cy=float(circle.cy), rim_radius=rho)


def _check_circle(circle: MirrorCircle, image_size, who: str) -> None:
    if not circle.ok or not all(math.isfinite(v) for v in (circle.cx, circle.cy, circle.rim_radius_px)):
        raise ParameterError(f"{who}: the mirror circle was not found ({circle.reason})")
    w, h = (int(v) for v in image_size)
    if not (0 <= circle.cx <= w - 1 and 0 <= circle.cy <= h - 1) or circle.rim_radius_px <= 0:
        raise ParameterError(f"{who}: circle centre ({circle.cx:.1f}, {circle.cy:.1f}) must be inside "
                             f"the {w}x{h} image and its radius > 0")
