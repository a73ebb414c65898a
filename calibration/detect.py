"""Board detection in catadioptric mirror images (``panocal.calibration.detect``).

A mirror image is mirror-reversed (odd parity, docs/maths.md §2) and strongly warped, so OpenCV's detectors
find a checkerboard in only part of the views and ChArUco markers only on the flipped image.
:func:`detect_board` therefore looks in

* the **raw image**: ChArUco with ``cv2.aruco.CharucoDetector`` on the horizontally flipped image,
  mapped back (``x -> width - 1 - x``); checkerboards with ``findChessboardCornersSB`` and
  ``findChessboardCorners`` (after the views, because the latter can take seconds to fail);
* **perspective views** unwarped with the current camera model (given, or :func:`rough_model` of
  the :func:`estimate_mirror_circle`): candidate regions are clusters of saddle points (the
  X-junctions of a chessboard pattern) inside the mirror, the most grid-like first, and each gets a
  view (:class:`~panocal.panorama.Unwarper`, ``PanoramaSpec(projection="perspective")``) centred
  on it, wide enough to cover it, at a scale that makes its squares about 28 px (within 1 to 4
  times the mirror image's own resolution there). A perspective view has the parity of a normal
  photo and near-straight lines, so OpenCV's detectors work well in it. A view that fails is
  retried wider and split into sub-clusters; with no candidate at all a fixed tiling of views
  around the mirror is tried.

Corners found in a view are mapped back to mirror-image pixels through the view's rays and the
model (what :meth:`~panocal.panorama.Unwarper.pixel_from_pano` does, with the directions pushed
far outside the mirror so that models in relative units work). The mapping is exact for the model
the view was made with, so a rough model costs no accuracy. Finally every corner is refined in the
mirror image itself, by default to the saddle point of the image smoothed at about 1 px
(``corner_refine="saddle"``), which on the synthetic sets halves the error of the detectors'
corners and of ``cv2.cornerSubPix`` (see :func:`detect_board`).

Corner order (``Detection.ids``)
    ChArUco: OpenCV's ChArUco ids, which index :meth:`CharucoBoard.object_points`.
    Checkerboard: indices into :meth:`Checkerboard.object_points` (row by row, x fastest), in an
    order that is a *proper* symmetry of the grid: the board's x axis (along a row) and y axis
    (down a column) appear with the handedness the printed face has in the image. In pixel
    coordinates (x right, y down) the cross product of a step along a row and a step down a column
    is negative in the mirror image (positive in a perspective view), as for the true order; the
    order is never mirrored. What cannot be told apart on a plain checkerboard is the 180-degree
    turn of the board (and, for a square grid, the 90-degree turns), which the pose absorbs.

Pixels are ``(x, y)`` with (0, 0) at the centre of the top-left pixel (docs/conventions.md).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.calibration.boards import Board, CharucoBoard, Checkerboard
from panocal.calibration.neighbours import components, kmeans, nearest, pairs_within
from panocal.calibration.result import Detection
from panocal.errors import ParameterError
from panocal.models import HyperbolicCamera
from panocal.panorama import PanoramaSpec, PerspectiveView, Unwarper, pixel_from_direction

__all__ = [
    "MirrorCircle",
    "estimate_mirror_circle",
    "rough_model",
    "detect_board",
    "detect_all",
    "DetectionCache",
    "detection_jobs",
    "find_candidate_views",
    "ViewCandidate",
]

#: The ChArUco dictionaries tried when a board's markers are not found, to name the one in view.
_OTHER_DICTIONARIES = ("DICT_4X4_50", "DICT_5X5_100", "DICT_6X6_250", "DICT_7X7_250", "DICT_ARUCO_ORIGINAL",
                       "DICT_APRILTAG_36h11")

#: Typical elevation (rad) of a mirror's rim seen from its focus, used by :func:`rough_model`.
TYPICAL_RIM_ELEVATION = math.radians(15.0)


# ---------------------------------------------------------------------------------------------
# image helpers
# ---------------------------------------------------------------------------------------------
def _grey(image: ArrayLike, name: str = "image") -> NDArray:
    """(H, W) float32 grey image in [0, 1] from a grey or BGR(A) uint8/uint16/float image."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        if img.dtype not in (np.uint8, np.uint16, np.float32):
            img = img.astype(np.float32)
        img = cv2.cvtColor(img, code)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim != 2 or min(img.shape) < 16:
        raise ParameterError(f"detect: {name} must be a (H, W) or (H, W, 3) image of at least 16x16 px, "
                             f"got shape {np.asarray(image).shape}")
    if img.dtype == np.uint8:
        return img.astype(np.float32) * (1.0 / 255.0)
    if img.dtype == np.uint16:
        g = img.astype(np.float32)
        top = float(np.percentile(g[::4, ::4], 99.9))
        return g / max(top, 1.0) if top < 0.5 * 65535 else g / 65535.0  # 10/12-bit data in 16-bit words
    if np.issubdtype(img.dtype, np.floating) or np.issubdtype(img.dtype, np.integer):
        g = img.astype(np.float32)
        top = float(np.nanpercentile(g[::4, ::4], 99.9))
        return g / top if top > 1.0 else g
    raise ParameterError(f"detect: {name} must be uint8, uint16 or float, got {img.dtype}")


def _u8(grey: NDArray) -> NDArray:
    """float [0, 1] -> uint8."""
    return np.clip(grey * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _grey8(image: ArrayLike, name: str = "image") -> tuple[NDArray, NDArray]:
    """(grey, g8): :func:`_grey` of the image and its uint8 version, ``_u8(grey)``.

    For a uint8 image the uint8 grey is the image itself (or OpenCV's grey conversion of it),
    exactly what ``_u8(_grey(...))`` gives back, without the round trip through floats."""
    img = np.asarray(image)
    grey = _grey(img, name)
    return grey, (_uint8_grey(img) if img.dtype == np.uint8 else _u8(grey))


def _uint8_grey(img: NDArray) -> NDArray:
    """(H, W) uint8 grey of a uint8 image (grey, or BGR(A) converted by OpenCV) that
    :func:`_grey` accepts."""
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    if img.shape[2] == 1:
        return np.ascontiguousarray(img[..., 0])
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)


def _single_or_many(images) -> list:
    """A list of images from one image or an iterable of images."""
    if isinstance(images, np.ndarray) and (images.ndim == 2 or (images.ndim == 3 and images.shape[2] in (1, 3, 4))):
        return [images]
    if isinstance(images, (str, Path)):
        return [images]
    return list(images)


def _load(image, name: str = "image") -> NDArray:
    if isinstance(image, (str, Path)):
        from panocal.io.images import read_image

        return read_image(image)  # the header's size checked before decoding
    return np.asarray(image)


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
                    tol: float = 2.0, n_best: int = 4, max_hypotheses: int = 1500,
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
#: RIM_COARSE_EDGES of them (evenly spaced in the image's edge order).
RIM_RESCORED = 200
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
    x = [_uint8_grey(np.asarray(im)) for im in images]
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
    greys = _in_order(lambda im: _grey(im, "images[]"), loaded, n_jobs)
    shape = greys[0].shape
    if any(g.shape != shape for g in greys):
        raise ParameterError(f"estimate_mirror_circle: all images must have the same size, got "
                             f"{sorted({g.shape[::-1] for g in greys})}")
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
                if math.isfinite(hrad) and hinl.sum() >= 0.3 * len(ang) and hrad < 0.6 * rrad:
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
                rim_elevation: float = TYPICAL_RIM_ELEVATION) -> HyperbolicCamera:
    """A hyperbolic model from the mirror circle alone, for unwarping before any calibration.

    The principal point is the rim circle's centre; the mirror has ``xi`` (b = 1, a relative
    scale); gamma is chosen so that the rim circle sits at ``rim_elevation`` seen from the focus
    (unified model: ``r_rim = gamma cos(eta) / (xi - sin(eta))``), and the rim and hole limits
    reproduce the circle's radii.

    Parameters
    ----------
    circle : from :func:`estimate_mirror_circle` (must be ``ok``).
    image_size : (width, height) px (used to check the circle).
    xi : the unified model's xi, in (0, 1); 0.9 is typical of hyperbolic mirrors.
    rim_elevation : assumed elevation of the rim, rad.

    Returns
    -------
    HyperbolicCamera
        In relative units (b = 1).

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
    """
    if not circle.ok or not all(math.isfinite(v) for v in (circle.cx, circle.cy, circle.rim_radius_px)):
        raise ParameterError(f"rough_model: the mirror circle was not found ({circle.reason})")
    w, h = (int(v) for v in image_size)
    if not (0 <= circle.cx <= w - 1 and 0 <= circle.cy <= h - 1) or circle.rim_radius_px <= 0:
        raise ParameterError(f"rough_model: circle centre ({circle.cx:.1f}, {circle.cy:.1f}) must be inside "
                             f"the {w}x{h} image and its radius > 0")
    if not 0.0 < xi < 1.0:
        raise ParameterError(f"rough_model: xi must be in (0, 1), got {xi}")
    if not -math.pi / 2 < rim_elevation < math.asin(xi):
        raise ParameterError(f"rough_model: rim_elevation must be in (-pi/2, asin(xi)) rad, got {rim_elevation}")
    rho = float(circle.rim_radius_px)
    gamma = rho * (xi - math.sin(rim_elevation)) / math.cos(rim_elevation)
    hole = circle.hole_radius_px
    hole = float(hole) if hole is not None and math.isfinite(hole) and hole > 0 else None
    base = HyperbolicCamera.from_unified(xi, gamma, circle.cx, circle.cy, b=1.0)
    # mirror radius (b = 1 units) of the point imaged at rho: lambda' rho (docs/maths.md §1, eq. 12)
    N = math.hypot(rho, base.f)
    den = base.e * base.f - base.b * N
    if den <= 0:  # cannot happen for rim_elevation < asin(xi); kept as a guard
        raise ParameterError("rough_model: the rim circle is beyond what the mirror can show")
    rim_radius = base.a * base.a / den * rho
    return HyperbolicCamera(a=base.a, b=base.b, f=base.f, cx=circle.cx, cy=circle.cy, rim_radius=rim_radius,
                            hole_radius=hole)


# ---------------------------------------------------------------------------------------------
# corner order
# ---------------------------------------------------------------------------------------------
def _handedness(grid: NDArray) -> float:
    """Median sign of x-step cross y-step over the cells of a (rows, cols, 2) corner grid."""
    dx = grid[:-1, 1:] - grid[:-1, :-1]
    dy = grid[1:, :-1] - grid[:-1, :-1]
    cross = dx[..., 0] * dy[..., 1] - dx[..., 1] * dy[..., 0]
    return float(np.sign(np.median(cross)))


def _orient_checkerboard(corners: NDArray, board: Checkerboard, parity: int) -> tuple[NDArray, NDArray]:
    """Corners (cols rows, 2) in OpenCV's order -> (corners, ids) with the handedness ``parity``
    (+1: a normal-parity view, x cross y into the image; -1: the mirror image)."""
    cols, rows = board.cols, board.rows
    grid = corners.reshape(rows, cols, 2)
    if _handedness(grid) != parity:
        grid = grid[:, ::-1]
    return grid.reshape(-1, 2).copy(), np.arange(rows * cols)


# ---------------------------------------------------------------------------------------------
# sub-pixel refinement
# ---------------------------------------------------------------------------------------------
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001)


def _neighbour_spacing(q: NDArray, ids: NDArray, board: Board) -> NDArray:
    """(N,) distance (px) from each corner to its nearest grid neighbour on the board."""
    if len(ids) < 2:
        return np.full(len(ids), 10.0)
    obj = board.object_points()[ids, :2]
    dd, jj = nearest(obj, min(5, len(obj)))
    near = np.abs(dd[:, 1:] - board.square) < 0.25 * board.square
    dist = np.linalg.norm(q[jj[:, 1:]] - q[:, None], axis=-1)
    dist = np.where(near, dist, np.inf)
    out = dist.min(axis=1)
    return np.where(np.isfinite(out), out, np.nanmedian(np.where(np.isfinite(out), out, np.nan)) if
                    np.isfinite(out).any() else 10.0)


def _subpix(img: NDArray, q: NDArray, half: NDArray | int) -> NDArray:
    """cornerSubPix with a per-corner half window (grouped by size). img: uint8 or float32 grey."""
    q = np.asarray(q, np.float32).reshape(-1, 1, 2)
    halves = np.broadcast_to(np.asarray(half, int), (len(q),))
    out = q.copy()
    for hw in np.unique(halves):
        sel = np.flatnonzero(halves == hw)
        pts = q[sel].copy()
        cv2.cornerSubPix(img, pts, (int(hw), int(hw)), (-1, -1), _SUBPIX_CRITERIA)
        out[sel] = pts
    return out.reshape(-1, 2).astype(np.float64)


def _bilinear(a: NDArray, q: NDArray) -> NDArray:
    """Bilinear samples of the (H, W) array ``a`` at points ``q`` (N, 2) (float, unquantised)."""
    x, y = q[:, 0], q[:, 1]
    x0 = np.clip(np.floor(x).astype(np.intp), 0, a.shape[1] - 2)
    y0 = np.clip(np.floor(y).astype(np.intp), 0, a.shape[0] - 2)
    fx, fy = x - x0, y - y0
    return ((a[y0, x0] * (1 - fx) + a[y0, x0 + 1] * fx) * (1 - fy)
            + (a[y0 + 1, x0] * (1 - fx) + a[y0 + 1, x0 + 1] * fx) * fy)


def _saddle_refine(img: NDArray, q: NDArray, sigma: float, max_move: float = 1.5, iters: int = 8,
                   return_ok: bool = False):
    """Move each corner (N, 2) to the saddle point of the image smoothed at ``sigma`` px (Newton's
    method on the gradient). An X-junction with straight edges has its saddle exactly at the corner
    for any sigma, and a small sigma keeps a ChArUco corner clear of its markers, where
    ``cornerSubPix``'s window is not. Corners that end up farther than ``max_move`` px from where
    they started, or not on a saddle, keep their position (``return_ok``: also return which moved,
    (N,) bool). The derivatives are computed only in the corners' bounding box.
    """
    q = np.asarray(q, np.float64)
    out = q.copy()
    h, w = img.shape
    pad = int(math.ceil(4 * sigma + max_move + 4))
    x0, y0 = (max(0, int(np.floor(q[:, k].min())) - pad) for k in (0, 1))
    x1, y1 = min(w, int(np.ceil(q[:, 0].max())) + pad + 1), min(h, int(np.ceil(q[:, 1].max())) + pad + 1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return (out, np.zeros(len(q), bool)) if return_ok else out
    g = cv2.GaussianBlur(np.asarray(img[y0:y1, x0:x1], np.float32), (0, 0), float(sigma))
    der = [cv2.Sobel(g, cv2.CV_32F, dx, dy, ksize=3) * k
           for dx, dy, k in ((1, 0, 0.125), (0, 1, 0.125), (2, 0, 0.25), (0, 2, 0.25), (1, 1, 0.25))]
    start = q - [x0, y0]
    p = start.copy()
    for _ in range(iters):
        gx, gy, gxx, gyy, gxy = (_bilinear(dd, p) for dd in der)
        det = gxx * gyy - gxy * gxy
        with np.errstate(divide="ignore", invalid="ignore"):
            st = np.stack([(gyy * gx - gxy * gy) / det, (gxx * gy - gxy * gx) / det], axis=-1)
        st = np.where(np.isfinite(st), st, 0.0)
        n = np.linalg.norm(st, axis=1, keepdims=True)
        p = p - np.where(n > 0.5, st * (0.5 / np.maximum(n, 1e-12)), st)
    gx, gy, gxx, gyy, gxy = (_bilinear(dd, p) for dd in der)
    ok = ((gxx * gyy - gxy * gxy) < 0) & (np.linalg.norm(p - start, axis=1) <= max_move)
    ok &= (p[:, 0] >= 1) & (p[:, 0] <= g.shape[1] - 2) & (p[:, 1] >= 1) & (p[:, 1] <= g.shape[0] - 2)
    out[ok] = p[ok] + [x0, y0]
    return (out, ok) if return_ok else out


#: How :func:`detect_board` refines corners in the mirror image (``corner_refine``).
CORNER_REFINE = ("saddle", "subpix", "none")


def _saddle_refine_corners(grey8: NDArray, q: NDArray, ids: NDArray, board: Board) -> tuple[NDArray, NDArray]:
    """The ``"saddle"`` refinement of :func:`_refine_corners`: (refined corners (N, 2), (N,) bool
    whether each was confirmed as a saddle point, at once or coarse to fine)."""
    sp = _neighbour_spacing(q, ids, board)
    sigma = float(np.clip(0.06 * np.median(sp), 0.9, 2.5))
    out, ok = _saddle_refine(grey8, q, sigma, return_ok=True)
    if not ok.all():  # started outside the small sigma's basin: coarse to fine
        bad = np.flatnonzero(~ok)
        coarse, ok_c = _saddle_refine(grey8, q[bad], 2.5 * sigma, max_move=0.25 * float(np.median(sp)),
                                      return_ok=True)
        fine, ok_f = _saddle_refine(grey8, coarse, sigma, return_ok=True)
        good = ok_c & ok_f & (np.linalg.norm(fine - q[bad], axis=1) <= 0.25 * float(np.median(sp)))
        out[bad[good]] = fine[good]
        ok[bad[good]] = True
    return out, ok


def _refine_corners(grey8: NDArray, q: NDArray, ids: NDArray, board: Board, method: str = "saddle") -> NDArray:
    """Refine corners (N, 2) in the mirror image itself.

    ``"saddle"``: :func:`_saddle_refine` with sigma = 6 % of the median square (0.9..2.5 px);
    ``"subpix"``: ``cv2.cornerSubPix`` with a half window of a third of the local square (2..5 px);
    corners moving more than 1 px keep their position; ``"none"``: unchanged.
    """
    if method == "none" or len(q) < 2:
        return q
    if method == "saddle":
        return _saddle_refine_corners(grey8, q, ids, board)[0]
    sp = _neighbour_spacing(q, ids, board)
    half = np.clip(np.floor(sp / 3.0), 2, 5).astype(int)
    h, w = grey8.shape
    inside = (q[:, 0] > half + 1) & (q[:, 0] < w - half - 2) & (q[:, 1] > half + 1) & (q[:, 1] < h - half - 2)
    out = q.copy()
    if inside.any():
        r = _subpix(grey8, q[inside], half[inside])
        moved = np.linalg.norm(r - q[inside], axis=1)
        out[inside] = np.where((moved <= 1.0)[:, None], r, q[inside])
    return out


#: Largest :func:`_grid_irregularity` of a ChArUco chessboard-fallback detection: on the synthetic
#: 640 and 960 px sets true boards reach 0.14 through the rough model, a grid of marker corners 0.63.
MAX_IRREGULARITY = 0.3


def _grid_irregularity(model, q: NDArray, ids: NDArray, board: Board) -> float:
    """How far corners ``q`` (N, 2, mirror-image px) with ``ids`` are from a plane's perspective
    image: they are turned into rays by ``model``, projected into a pinhole view looking at their
    mean, and fitted by a homography from the board; returns the RMS residual over the median grid
    step (a few hundredths for a true board seen through a rough model, tenths for a grid of
    marker corners mistaken for the board). NaN when it cannot be told."""
    if model is None or len(ids) < 6:
        return float("nan")
    d = model.unproject(q)
    ok = np.isfinite(d).all(axis=1)
    if ok.sum() < 6:
        return float("nan")
    d, ids = d[ok], ids[ok]
    axis = d.sum(axis=0)
    axis /= np.linalg.norm(axis)
    R = _view_frame(math.atan2(axis[1], axis[0]), math.asin(float(np.clip(axis[2], -1, 1))))
    v = d @ R
    if np.any(v[:, 2] <= 0.05):
        return float("nan")
    t = v[:, :2] / v[:, 2:3]
    G = board.object_points()[ids, :2]
    H, _ = cv2.findHomography(G, t, 0)
    if H is None:
        return float("nan")
    r = cv2.perspectiveTransform(G[None].astype(np.float64), H)[0] - t
    step = float(np.median(_neighbour_spacing(t, ids, board)))
    return float(np.sqrt(np.mean(np.sum(r**2, axis=1))) / max(step, 1e-12))


def _drop_unconfirmed(grey8: NDArray, det: Detection, board: CharucoBoard, min_corners: int) -> Detection:
    """Drop the corners of a refined ChArUco chessboard-fallback detection that a second saddle
    refinement (0.3 px at most) does not confirm. Without the markers' homography to seed them,
    the chessboard detector's corners next to marker bits can be 1 px off, and there the saddle
    test fails: on the synthetic 640 and 960 px sets this drops 46 of 56 corners that are more than
    0.5 px off, and 29 of 944 that are not. Kept whole when too few would remain."""
    sp = _neighbour_spacing(det.corners_px, det.ids, board)
    _, ok = _saddle_refine(grey8, det.corners_px, float(np.clip(0.06 * np.median(sp), 0.9, 2.5)), max_move=0.3,
                           return_ok=True)
    if ok.all() or ok.sum() < min_corners:
        return det
    det.corners_px, det.ids = det.corners_px[ok], det.ids[ok]
    det.reason = f"{det.reason}; {int((~ok).sum())} corner(s) dropped: not confirmed as a saddle point"
    return det


# ---------------------------------------------------------------------------------------------
# detectors on one (raw or perspective) image
# ---------------------------------------------------------------------------------------------
def _find_checkerboard(img8: NDArray, board: Checkerboard, *, sb: bool = True, classic: bool = True,
                       refine: bool = True, classic_first: bool = False):
    """(cols rows, 2) corners in OpenCV's order, or None. Tries the sector-based detector (accurate,
    robust to blur), then the classic one with an adaptive threshold and a fast pre-check
    (``classic_first``: the other way round; in a perspective view the classic detector is 5 to 15
    times faster and finds as many boards, and the corners are refined in the mirror image anyway)."""
    size = board.pattern_size
    for which in (("classic", "sb") if classic_first else ("sb", "classic")):
        if which == "sb" and sb:
            cv2.setRNGSeed(0)  # the SB detector samples with OpenCV's global RNG: same image, same result
            ok, c = cv2.findChessboardCornersSB(img8, size, cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
            if ok and c is not None and len(c) == board.cols * board.rows:
                return c.reshape(-1, 2).astype(np.float64), "sb"
        if which == "classic" and classic:
            ok, c = cv2.findChessboardCorners(img8, size, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
                                              | cv2.CALIB_CB_FAST_CHECK)
            if ok and c is not None and len(c) == board.cols * board.rows:
                c = c.reshape(-1, 2).astype(np.float64)
                if refine:
                    c = _subpix(img8, c, _classic_window(c, board))
                return c, "classic"
    return None, ""


def _classic_window(c: NDArray, board: Checkerboard) -> int:
    """``cornerSubPix`` half window (px) for the classic detector's corners (N, 2): 40 % of the
    smallest grid step, 2..11 px."""
    grid = c.reshape(board.rows, board.cols, 2)
    sp = min(np.linalg.norm(np.diff(grid, axis=0), axis=-1).min(), np.linalg.norm(np.diff(grid, axis=1), axis=-1).min())
    return int(np.clip(sp * 0.4, 2, 11))


#: Shorter image side (px) from which :func:`detect_board` first looks for a checkerboard in the
#: raw image at half resolution (the classic detector, a few tens of ms on a megapixel image).
#: A board in a smaller image has squares too small at half size (on the 800 px synthetic set
#: half the boards are lost), and there the perspective views are cheap anyway.
RAW_HALF_MIN_SIDE = 900


def _find_checkerboard_scaled(img8: NDArray, board: Checkerboard, scale: int, refine: bool = True):
    """The classic detector on the image reduced ``scale`` times (area averaging): (cols rows, 2)
    corners in full-resolution pixels and OpenCV's order, or None. With ``refine``, refined with
    ``cornerSubPix`` at the reduced size, then at full resolution."""
    h, w = img8.shape
    small = cv2.resize(img8, (w // scale, h // scale), interpolation=cv2.INTER_AREA)
    c, _ = _find_checkerboard(small, board, sb=False, refine=refine)
    if c is None:
        return None
    # pixel centres: reduced pixel x averages full pixels scale x .. scale x + scale - 1
    c = c * scale + (scale - 1) / 2.0
    if refine:
        c = _subpix(img8, c, _classic_window(c, board))
    return c


def _charuco_detector(board: CharucoBoard):
    """OpenCV's ChArUco detector, tuned for views unwarped from a mirror image: full error
    correction, larger adaptive-threshold windows and smaller markers allowed (on the synthetic
    640-px sets this finds about 15 % more boards than the defaults)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.errorCorrectionRate = 1.0
    params.adaptiveThreshWinSizeMax = 53
    params.adaptiveThreshWinSizeStep = 6
    params.minMarkerPerimeterRate = 0.01
    cparams = cv2.aruco.CharucoParameters()
    cparams.tryRefineMarkers = True
    return cv2.aruco.CharucoDetector(board.cv_board(), cparams, params)


def _find_charuco(img8: NDArray, board: CharucoBoard):
    """(corners (N, 2), ids (N,), markers) found by OpenCV's ChArUco detector on a normal-parity
    image; ``markers`` is (centres (M, 2), ids (M,)) of the ArUco markers it decoded."""
    cc, ci, mc, mi = _charuco_detector(board).detectBoard(img8)
    if mi is None or len(mi) == 0:
        markers = (np.zeros((0, 2)), np.zeros(0, int))
    else:
        markers = (np.array([np.asarray(m, np.float64).reshape(-1, 2).mean(axis=0) for m in mc]).reshape(-1, 2),
                   np.asarray(mi).reshape(-1).astype(int))
    if ci is None or len(ci) == 0:
        return np.zeros((0, 2)), np.zeros(0, int), markers
    return cc.reshape(-1, 2).astype(np.float64), ci.reshape(-1).astype(int), markers


#: ``findChessboardCornersSB`` flags tried, in order, for a ChArUco board's chessboard (fallback).
_CHARUCO_SB_FLAGS = (cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY,
                     cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE,
                     cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_MARKER)


def _charuco_grid(board: CharucoBoard) -> Checkerboard:
    """The chessboard of a ChArUco board as a :class:`Checkerboard` of (squares_x-1) x (squares_y-1)
    inner corners: its object points (row by row, x fastest) are exactly ``board.object_points()``,
    whose ids are 0..N-1 in that order."""
    return Checkerboard(board.squares_x - 1, board.squares_y - 1, board.square)


def _find_charuco_chessboard(img8: NDArray, board: CharucoBoard, *, classic: bool = True,
                             refine: bool = True) -> NDArray | None:
    """All (squares_x-1)(squares_y-1) chessboard corners of a ChArUco board, in OpenCV's
    checkerboard order (rows of ``squares_x - 1``), found without its markers, or None."""
    grid = _charuco_grid(board)
    n = grid.cols * grid.rows
    for flags in _CHARUCO_SB_FLAGS:
        # CALIB_CB_LARGER: a grid larger than the board's (a phantom row of X-like junctions
        # between the edge markers and the margin) means the corners cannot be trusted
        cv2.setRNGSeed(0)  # the SB detector samples with OpenCV's global RNG: same image, same result
        ok, c, meta = cv2.findChessboardCornersSBWithMeta(img8, grid.pattern_size, flags | cv2.CALIB_CB_LARGER)
        if ok and c is not None and len(c) == n and (meta is None or meta.size == n):
            return c.reshape(-1, 2).astype(np.float64)
    if classic:
        c, _ = _find_checkerboard(img8, grid, sb=False, refine=refine)
        return c
    return None


@functools.lru_cache(maxsize=16)
def _marker_square_corners(board: CharucoBoard) -> dict[int, NDArray]:
    """Marker id -> ids of the chessboard corners of the square holding it (1, 2 or 4 of them)."""
    cb = board.cv_board()
    sx, sy = board.squares_x, board.squares_y
    out = {}
    for m, pts in zip(np.asarray(cb.getIds()).ravel(), cb.getObjPoints()):
        centre = np.asarray(pts, np.float64).reshape(-1, 3)[:, :2].mean(axis=0)
        i, j = (int(v) for v in np.floor(centre / board.square))  # square column, row
        ids = [(b - 1) * (sx - 1) + (a - 1) for a in (i, i + 1) for b in (j, j + 1)
               if 1 <= a <= sx - 1 and 1 <= b <= sy - 1]
        out[int(m)] = np.array(ids, int)
    return out


def _orient_charuco_chessboard(q: NDArray, board: CharucoBoard, markers: tuple[NDArray, NDArray]):
    """Ids for a ChArUco board's chessboard corners ``q`` (N, 2, mirror-image px) given in the
    checkerboard order of :func:`_orient_checkerboard` (proper handedness, true order up to a turn
    of the board by 180 degrees, or by 90 for a square grid).

    The turns are told apart by the decoded ArUco ``markers`` (centres (M, 2) in mirror-image px,
    ids (M,)): each votes for the turns that put the centre of its square (the mean of the square's
    chessboard corners) within 0.8 of a square of it. Returns (q, ids, fixed): ``fixed`` is whether
    markers decided the turn (a clear majority); otherwise ids are the checkerboard order as given.
    """
    grid = _charuco_grid(board)
    rows, cols = grid.rows, grid.cols
    base = np.arange(rows * cols).reshape(rows, cols)
    turns = [base, base[::-1, ::-1]]
    if rows == cols:
        turns += [np.rot90(base, 1), np.rot90(base, 3)]
    centres, mids = markers
    squares = _marker_square_corners(board)
    keep = np.array([int(m) in squares for m in mids], bool) if len(mids) else np.zeros(0, bool)
    centres, mids = centres[keep], mids[keep]
    if not len(mids):
        return q, base.ravel().copy(), False
    spacing = float(np.median(_neighbour_spacing(q, base.ravel(), grid)))
    votes = []
    for t in turns:
        pos = np.empty_like(q)
        pos[t.ravel()] = q  # the corner at grid place k gets id t[k]
        expected = np.array([pos[squares[int(m)]].mean(axis=0) for m in mids])
        votes.append(int(np.sum(np.linalg.norm(expected - centres, axis=1) < 0.8 * spacing)))
    k = int(np.argmax(votes))
    others = max(v for i, v in enumerate(votes) if i != k)
    if votes[k] == 0 or votes[k] <= others or 2 * votes[k] < len(mids):
        return q, base.ravel().copy(), False
    ids = turns[k].ravel().copy()
    order = np.argsort(ids)
    return q[order], ids[order], True


def _other_dictionary_markers(img8: NDArray, board: CharucoBoard) -> bool:
    """Whether at least two markers of another dictionary are decoded in ``img8`` (normal parity):
    then the chessboard seen is another ChArUco board, not ``board``."""
    for name in _OTHER_DICTIONARIES:
        if name == board.dictionary:
            continue
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
        _, mi, _ = det.detectMarkers(img8)
        if mi is not None and len(mi) >= 2:
            return True
    return False


def _charuco_fallback_detection(q: NDArray, board: CharucoBoard, markers, *, file: str, method: str,
                                image8: NDArray | None = None) -> Detection | None:
    """A :class:`Detection` of a ChArUco board from its chessboard corners alone (see
    :func:`detect_board`); None when no marker of the board decides the orientation and
    ``image8`` (normal parity) shows markers of another dictionary."""
    q, ids, fixed = _orient_charuco_chessboard(q, board, markers)
    if not fixed and image8 is not None and _other_dictionary_markers(image8, board):
        return None
    if fixed:
        reason = "ChArUco corners found as a chessboard; its orientation fixed by the decoded markers"
    else:
        turn = "90 or 180" if board.squares_x == board.squares_y else "180"
        reason = (f"ChArUco corners found as a chessboard without decodable markers: the ids may be those of "
                  f"the board turned by {turn} degrees (harmless for a single camera)")
    return Detection(file=file, found=True, corners_px=q, ids=ids, method=method, reason=reason)


# ---------------------------------------------------------------------------------------------
# candidate regions and perspective views
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ViewCandidate:
    """A perspective view to look for the board in.

    Attributes
    ----------
    azimuth, elevation : viewing direction in the mirror frame, rad.
    fov : horizontal (= vertical) field of view, rad.
    width : view size, px (square).
    n_points : number of saddle points behind the candidate (0 for a fixed tile).
    dirs : (n_points, 3) their directions (mirror frame), or None.
    """

    azimuth: float
    elevation: float
    fov: float
    width: int
    n_points: int = 0
    dirs: NDArray | None = field(default=None, compare=False, repr=False)

    def spec(self) -> PanoramaSpec:
        return PanoramaSpec(projection="perspective", azimuth=self.azimuth, elevation=self.elevation, fov=self.fov,
                            width=int(self.width), height=int(self.width))

    def widened(self, factor: float, max_width: int) -> "ViewCandidate":
        t = math.tan(self.fov / 2)
        fov = min(2 * math.atan(t * factor), math.radians(150))
        f = self.width / (2 * t)
        width = int(min(max_width, 2 * f * math.tan(fov / 2)))
        return ViewCandidate(self.azimuth, self.elevation, fov, max(width, 64), self.n_points)

    def scaled(self, factor: float) -> "ViewCandidate":
        """The same view at ``factor`` times the resolution (the same field of view)."""
        return ViewCandidate(self.azimuth, self.elevation, self.fov, max(64, int(round(self.width * factor))),
                             self.n_points, self.dirs)

    def split(self, model, k: int = 2) -> list["ViewCandidate"]:
        """Views of ``k`` sub-clusters (k-means on the directions) of this candidate's points: a board
        whose saddle points chain into the clutter next to it gets a view of its own."""
        if self.dirs is None or len(self.dirs) < 4 * k:
            return []
        _, lab = kmeans(self.dirs, k, seed=0)
        out = []
        for j in range(k):
            sub = self.dirs[lab == j]
            if len(sub) >= 4:
                v = _view_for_directions(model, sub, len(sub))
                if v is not None:
                    out.append(ViewCandidate(v.azimuth, v.elevation, v.fov, v.width, v.n_points))
        return out


def _saddle_points(grey: NDArray, sigma: float = 1.5, min_contrast: float = 0.08) -> tuple[NDArray, NDArray]:
    """Saddle points (X-junctions) of the image: (M, 2) px and their strength (M,).

    The response is minus the determinant of the Hessian of the smoothed image; for an ideal
    X-junction of contrast C it peaks at (C / (pi sigma²))². Points count if they beat a
    junction of contrast ``min_contrast`` at a third of its peak and the square of 25 times the
    noise of the mixed derivative.
    """
    g = cv2.GaussianBlur(grey, (0, 0), sigma)
    ixx = cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=3) * 0.25
    iyy = cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=3) * 0.25
    ixy = cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3) * 0.25
    s = ixy * ixy - ixx * iyy
    # above both the response of a faint X-junction and the image's noise floor
    noise = 1.4826 * float(np.median(np.abs(ixy[::2, ::2])))  # robust sd of the mixed derivative
    thr = max(0.3 * (min_contrast / (math.pi * sigma * sigma)) ** 2, (25.0 * noise) ** 2)
    peak = (s >= cv2.dilate(s, np.ones((5, 5), np.uint8))) & (s > thr)
    ys, xs = np.nonzero(peak)
    return np.stack([xs, ys], axis=-1).astype(np.float64), s[ys, xs].astype(np.float64)


def _clusters(p: NDArray, min_points: int, same_scale: bool = False) -> list[NDArray]:
    """Groups (index arrays) of points that chain together at about their own grid spacing,
    largest first. With ``same_scale``, two points link only if their spacings agree within a
    factor of two, so that a board's grid does not merge with the dense clutter next to it."""
    if len(p) < max(min_points, 4):
        return []
    dd, _ = nearest(p, min(4, len(p)))
    nn = dd[:, -1]  # distance to the 3rd neighbour: one grid step inside a grid
    pairs = pairs_within(p, float(np.percentile(nn, 90)) * 1.6 + 1e-9)
    if len(pairs) == 0:
        return []
    dist = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
    lo, hi = np.minimum(nn[pairs[:, 0]], nn[pairs[:, 1]]), np.maximum(nn[pairs[:, 0]], nn[pairs[:, 1]])
    keep = dist <= 1.6 * lo
    if same_scale:
        keep &= hi <= 2.0 * lo
    pairs = pairs[keep]
    labels = components(len(p), pairs)
    counts = np.bincount(labels)
    order = np.argsort(-counts)
    return [np.flatnonzero(labels == lab) for lab in order if counts[lab] >= min_points]


def _pixel_from_view(U: Unwarper, q_view: NDArray) -> NDArray:
    """(N, 2) view pixels of the perspective :class:`Unwarper` ``U`` -> (N, 2) mirror-image pixels."""
    return U.pixel_from_pano(q_view)


def _view_frame(azimuth: float, elevation: float) -> NDArray:
    return PerspectiveView.looking(azimuth, elevation, 1.0, 2, 2).R_rig_view


def _local_resolution(model, axis: NDArray) -> float:
    """Largest stretch (mirror-image px per radian) of the mirror image around direction ``axis``."""
    az, el = math.atan2(axis[1], axis[0]), math.asin(float(np.clip(axis[2], -1, 1)))
    R = _view_frame(az, el)
    dlt = 1e-3
    d = np.stack([R[:, 2], R[:, 2] + dlt * R[:, 0], R[:, 2] + dlt * R[:, 1]])
    q = pixel_from_direction(model, d)
    if not np.isfinite(q).all():
        return float("nan")
    J = np.stack([(q[1] - q[0]) / dlt, (q[2] - q[0]) / dlt], axis=1)
    return float(np.linalg.svd(J, compute_uv=False)[0])


def _view_for_directions(model, d: NDArray, n_points: int, *, square_px: float = 28.0, upsample: tuple = (1.0, 4.0),
                         min_width: int = 160, max_width: int = 1400, margin: float = 1.35,
                         pad_steps: float = 2.5) -> ViewCandidate | None:
    """The view centred on unit directions ``d`` (M, 3) (a cluster of saddle points) that covers
    them with a margin. Its scale puts the cluster's grid step at ``square_px`` view pixels (the
    sector-based detector localises corners best at 25-30 px squares), within ``upsample`` times the
    mirror image's own resolution there."""
    axis = d.sum(axis=0)
    axis /= np.linalg.norm(axis)
    az, el = math.atan2(axis[1], axis[0]), math.asin(float(np.clip(axis[2], -1, 1)))
    R = _view_frame(az, el)
    v = d @ R
    if np.any(v[:, 2] <= 0.05):
        return None
    t = v[:, :2] / v[:, 2:3]
    t_max = float(np.abs(t).max())
    step = float(np.median(nearest(t, 2)[0][:, 1])) if len(t) >= 2 else 0.02
    t_half = margin * t_max + pad_steps * step
    t_half = float(np.clip(t_half, math.tan(math.radians(6)), math.tan(math.radians(70))))
    res = _local_resolution(model, axis)
    if not math.isfinite(res):
        return None
    f = float(np.clip(square_px / max(step, 1e-6), upsample[0] * res, upsample[1] * res))
    width = int(np.clip(round(2 * f * t_half), min_width, max_width))
    return ViewCandidate(az, el, 2 * math.atan(t_half), width, n_points, d)


def find_candidate_views(image, model, board: Board | None = None, *, max_views: int = 6) -> list[ViewCandidate]:
    """Perspective views worth searching for a board: one per cluster of saddle points.

    Saddle points (X-junctions) inside the mirror are chained into clusters at their own grid
    spacing; clusters are ranked by how many of their points sit on a grid (two opposite
    neighbours), and each gets a view centred on it that covers it with a margin of about two
    squares, scaled to make its squares ~28 px (1..4 times the mirror image's resolution there).

    Parameters
    ----------
    image : (H, W[, C]) mirror image.
    model : camera model of the image (mirror frame), e.g. from :func:`rough_model`.
    board : the board (sets the smallest cluster worth a view); None for any.
    max_views : most views returned, the most grid-like clusters first.

    Returns
    -------
    list of :class:`ViewCandidate`.
    """
    grey = _grey(image)
    return _candidates(grey, model, board, max_views)


def _candidates(grey: NDArray | None, model, board, max_views: int, saddles: NDArray | None = None
                ) -> list[ViewCandidate]:
    """:func:`find_candidate_views` of the grey image, or of its saddle points (M, 2) px when given."""
    pts = _saddle_points(grey)[0] if saddles is None else saddles
    if len(pts) == 0:
        return []
    d = model.unproject(pts)
    inside = np.isfinite(d).all(axis=1)
    pts, d = pts[inside], d[inside]
    if board is None:
        min_pts = 6
    elif isinstance(board, Checkerboard):
        min_pts = max(4, int(0.3 * board.cols * board.rows))
    else:
        min_pts = 4
    clusters = _clusters(pts, min_pts, same_scale=isinstance(board, Checkerboard))
    grid = _grid_points(pts)
    # the most grid-like clusters first: a board's saddle points sit on a grid, clutter's do not
    scored = sorted(((int(grid[idx].sum()), idx) for idx in clusters), key=lambda t: -t[0])
    out: list[ViewCandidate] = []
    for n_grid, idx in scored:
        if n_grid < min(min_pts, 4) or len(out) >= max_views:
            break
        v = _view_for_directions(model, d[idx], len(idx))
        if v is not None:
            out.append(v)
    return out


def _grid_points(p: NDArray) -> NDArray:
    """(M,) bool: the point has two of its four nearest neighbours on opposite sides, at about the
    same distance -- as every corner of a grid has, except the grid's own four corners."""
    if len(p) < 5:
        return np.zeros(len(p), bool)
    _, nb = nearest(p, 5)
    v = p[nb[:, 1:]] - p[:, None]  # (M, 4, 2)
    ln = np.linalg.norm(v, axis=-1)
    s = v[:, :, None, :] + v[:, None, :, :]  # (M, 4, 4, 2): zero for an opposite pair
    mean_len = 0.5 * (ln[:, :, None] + ln[:, None, :])
    opposite = np.linalg.norm(s, axis=-1) < 0.25 * mean_len
    opposite &= ~np.eye(4, dtype=bool)[None]
    return opposite.any(axis=(1, 2))


def _elevation_range(model) -> tuple[float, float]:
    """(top, bottom) elevation (rad) the mirror sees: the rim, and just outside the hole."""
    top = float(getattr(model, "rim_elevation", 0.3))
    hole = getattr(model, "hole_radius", None)
    if hole:
        # HyperbolicCamera.hole_elevation unprojects exactly at the hole radius, which rounding can
        # put inside the hole (NaN); step half a pixel outwards
        d = model.unproject(np.array([model.cx + hole + 0.5, model.cy]))
        bottom = math.atan2(d[2], math.hypot(d[0], d[1])) if np.isfinite(d).all() else -1.2
    else:
        bottom = float(getattr(model, "hole_elevation", -1.2))
    if not math.isfinite(top):
        top = 0.3
    return top, max(bottom, -1.4)


def _tiling(model, n_az: int = 8) -> list[ViewCandidate]:
    """A fixed tiling of views around the mirror, between the hole and the rim."""
    top, bottom = _elevation_range(model)
    span = top - bottom
    n_el = max(1, int(math.ceil(span / math.radians(45))))
    fov = min(math.radians(100), max(2 * math.pi / n_az, span / n_el) * 1.3)
    out = []
    for i in range(n_el):
        el = bottom + (i + 0.5) * span / n_el
        for k in range(n_az):
            az = -math.pi + (k + 0.5 * (i % 2)) * 2 * math.pi / n_az
            axis = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            res = _local_resolution(model, axis)
            if not math.isfinite(res):
                continue
            width = int(np.clip(2 * 1.2 * res * math.tan(fov / 2), 320, 1000))
            out.append(ViewCandidate(az, el, fov, width, 0))
    return out


def _view_unwarper(model, cand: ViewCandidate, image_size, step: int = 6) -> Unwarper:
    """The :class:`Unwarper` of a view, its table evaluated every ``step`` px and interpolated
    (``grid_step``): within 0.003 px of the exact table, which costs about 0.35 s per megapixel."""
    return Unwarper(model, cand.spec(), image_size, grid_step=step)


# ---------------------------------------------------------------------------------------------
# diagnostics for the reason string
# ---------------------------------------------------------------------------------------------
def _seen_checkerboard_size(images: Sequence[NDArray]) -> tuple[int, int] | None:
    """(cols, rows) of the largest checkerboard visible in any of ``images`` (uint8), or None."""
    best = None
    for img in images:
        cv2.setRNGSeed(0)
        ok, corners, meta = cv2.findChessboardCornersSBWithMeta(img, (3, 3), cv2.CALIB_CB_LARGER
                                                                | cv2.CALIB_CB_EXHAUSTIVE)
        if ok and meta is not None:
            rows, cols = meta.shape[:2]
            if best is None or rows * cols > best[0] * best[1]:
                best = (cols, rows)
    return best


def _seen_markers(images: Sequence[NDArray], board: CharucoBoard) -> str | None:
    """A note on the ArUco markers visible in ``images`` (normal parity, uint8) when the board's were not."""
    board_ids = set(int(i) for i in np.asarray(board.cv_board().getIds()).ravel())
    own = {}
    for name in (board.dictionary,) + tuple(n for n in _OTHER_DICTIONARIES if n != board.dictionary):
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
        ids = set()
        for img in images:
            _, mi, _ = det.detectMarkers(img)
            if mi is not None:
                ids |= set(int(i) for i in mi.ravel())
        own[name] = ids
        if name == board.dictionary and ids:
            off = sorted(ids - board_ids)
            on = sorted(ids & board_ids)
            if off and len(off) >= len(on):
                return (f"{len(ids)} {name} markers are visible but their ids ({_ids_text(off)}) are not on the "
                        f"{board.squares_x}x{board.squares_y} board (ids {min(board_ids)}..{max(board_ids)})")
            if on:
                return f"{len(on)} of the board's markers are visible, too few to interpolate 6 corners"
        elif ids and len(ids) >= 2:
            return f"{len(ids)} markers of {name} are visible, but the board uses {board.dictionary}"
    return None


def _ids_text(ids: list[int], n: int = 6) -> str:
    return ", ".join(str(i) for i in ids[:n]) + (", ..." if len(ids) > n else "")


# ---------------------------------------------------------------------------------------------
# what one detection pass learns for the next
# ---------------------------------------------------------------------------------------------
class DetectionCache:
    """What :func:`detect_board` learnt about one image that does not depend on the camera model.

    The first detection pass (with the rough model of the mirror circle) and the re-detection
    (with the fitted model) look at the same image; the uint8 grey image, its saddle points, what
    the raw-image detectors found -- or that they found nothing -- and the board sizes visible in
    it are the same both times, and are computed once. The perspective views depend on the model
    and are made again. A cache belongs to one image (and is used by one thread at a time): given
    another image it raises :class:`~panocal.errors.ParameterError`. Results are the same with and
    without a cache.

    Attributes
    ----------
    g8 : (H, W) uint8 grey image, or None before the first use.
    hits : how many results were taken from the cache instead of computed.
    """

    def __init__(self) -> None:
        self._key: tuple | None = None
        self.g8: NDArray | None = None
        self._memo: dict = {}
        self.hits = 0

    @staticmethod
    def _fingerprint(img: NDArray) -> tuple:
        """Shape, type and a hash of every 7th row (a fraction of a ms on a megapixel image)."""
        return img.shape, img.dtype.str, hashlib.blake2b(np.ascontiguousarray(img[::7]).data,
                                                         digest_size=16).digest()

    def prepare(self, img: NDArray, name: str = "image") -> tuple[NDArray, NDArray | None]:
        """(g8, grey) of the image: grey (float32) only when it was computed now, else None."""
        key = self._fingerprint(img)
        if self._key is None:
            grey, self.g8 = _grey8(img, name)
            self._key = key
            return self.g8, grey
        if key != self._key:
            raise ParameterError(f"detect: this DetectionCache holds another image ({self._key[0]} px, "
                                 f"not the {img.shape} given); use one cache per image")
        self.hits += 1
        return self.g8, None

    def memo(self, key, compute: Callable[[], object]):
        """``compute()``, once per key; arrays come back as copies (callers change them in place)."""
        if key in self._memo:
            self.hits += 1
        else:
            self._memo[key] = compute()
        return _copied(self._memo[key])


def _copied(v):
    if isinstance(v, np.ndarray):
        return v.copy()
    if isinstance(v, tuple):
        return tuple(_copied(x) for x in v)
    return v


def detection_jobs(jobs: int | None = None) -> int:
    """Threads for detecting the board in several images at once: ``jobs``, else
    ``$PANOCAL_JOBS``, else every core this process may run on.

    OpenCV's detectors and most of numpy release the GIL, so threads run them in parallel.

    Raises
    ------
    ParameterError
        For a ``jobs`` or ``$PANOCAL_JOBS`` that is not a whole number from 1 to 1024.
    """
    source = "jobs"
    if jobs is None:
        env = os.environ.get("PANOCAL_JOBS", "").strip()
        if not env:
            try:
                return max(1, len(os.sched_getaffinity(0)))
            except AttributeError:  # not on Linux
                return max(1, os.cpu_count() or 1)
        source, jobs = "$PANOCAL_JOBS", env
    if isinstance(jobs, str):
        n = int(jobs.strip()) if jobs.strip().isdigit() else 0
    elif isinstance(jobs, (int, np.integer)) and not isinstance(jobs, bool):
        n = int(jobs)
    else:
        n = 0
    if not 1 <= n <= 1024:
        where = "" if source.startswith("$") else "detect: "
        raise ParameterError(f"{where}{source} must be a whole number of threads from 1 to 1024, got {jobs!r}")
    return n


# ---------------------------------------------------------------------------------------------
# 3. detect_board
# ---------------------------------------------------------------------------------------------
def _charuco_min_corners(board: CharucoBoard) -> int:
    return min(6, (board.squares_x - 1) * (board.squares_y - 1))


#: Width (px) from which a perspective view is searched at half its resolution by the classic
#: checkerboard detector (:func:`_search_views`).
CLASSIC_HALF_MIN_WIDTH = 400


def _search_views(g8: NDArray, board: Board, model, cands: list[ViewCandidate], *, corner_refine: str,
                  widen: bool, best: Detection | None, file: str, shown: list[NDArray],
                  raw_markers: tuple[NDArray, NDArray] | None = None, whole_grid: bool = True):
    """Look for the board in the perspective views ``cands``. Returns (best detection, views tried);
    the first views are appended to ``shown`` (for the diagnostics).

    Checkerboard: every view (and its retries) with the classic detector at half resolution first
    (views narrower than :data:`CLASSIC_HALF_MIN_WIDTH` at full resolution), then, when none gave
    the board, the views it failed in, in the same order, at full resolution with the sector-based
    detector (accurate, robust to blur, and ten times slower).

    ChArUco: where the detector misses corners, the view's chessboard is looked for as a plain
    checkerboard (:func:`_find_charuco_chessboard`) and, found whole, oriented by the markers
    decoded in the view and ``raw_markers`` (mirror-image px, from the flipped raw image)."""
    is_cb = isinstance(board, Checkerboard)
    n_all = board.object_points().shape[0]
    min_corners = n_all if is_cb else _charuco_min_corners(board)
    h, w = g8.shape
    tried = 0
    failed: list[ViewCandidate] = []  # checkerboard views the classic detector failed in
    # the best (most grid-like) candidates get a retry with a wider view and with sub-clusters
    queue = [(c, widen and c.n_points > 0 and i < 3) for i, c in enumerate(cands)]
    while queue:
        cand, can_widen = queue.pop(0)
        tried += 1
        if is_cb:
            # the classic detector first, at half the view's resolution (squares of ~14 px, which
            # it finds as often as at 28 px, three times as fast, and the view costs a quarter);
            # the sector-based one below, on the full views where it failed, once none gave the board
            small = cand.scaled(0.5) if cand.width >= CLASSIC_HALF_MIN_WIDTH else cand
            U = _view_unwarper(model, small, (w, h))
            c, _ = _find_checkerboard(U(g8), board, refine=corner_refine != "none", sb=False)
            failed.append(cand)
            if c is None:
                if can_widen:  # the saddle cluster may have covered only part of the board,
                    # or chained into the clutter next to it
                    queue[0:0] = [(cand.widened(1.7, 1400), False)] + [(sc, False) for sc in cand.split(model)]
                continue
            c, ids = _orient_checkerboard(c, board, parity=+1)
            q = _pixel_from_view(U, c)
            if not np.isfinite(q).all():
                continue
            # the classic detector puts a corner or two of a board with small squares several px off
            # (4 of 14 boards in the half-size views of the 640x480 synthetic set): kept only if every
            # corner is confirmed as a saddle point of the mirror image, else left to the
            # sector-based detector
            refined, ok = _saddle_refine_corners(g8, q, ids, board)
            if not ok.all():
                continue
            failed.pop()
            q = refined if corner_refine == "saddle" else _refine_corners(g8, q, ids, board, corner_refine)
            best = Detection(file=file, found=True, corners_px=q, ids=ids, method="perspective")
            break
        else:
            U = _view_unwarper(model, cand, (w, h))
            view = U(g8)
            if len(shown) < 3:
                shown.append(view)
            c, ids, vmarks = _find_charuco(view, board)
            # the board's whole chessboard, unless what the view shows of it already reaches the rim
            cut = len(ids) >= 3 and _reaches_rim(_pixel_from_view(U, c), ids, board, model)
            if len(ids) < n_all and whole_grid and not cut:
                cc = _find_charuco_chessboard(view, board, refine=corner_refine != "none")
                if cc is not None:
                    cc, _ = _orient_checkerboard(cc, _charuco_grid(board), parity=+1)
                    q = _pixel_from_view(U, cc)
                    if np.isfinite(q).all():
                        marks = (_pixel_from_view(U, vmarks[0]) if len(vmarks[1]) else vmarks[0], vmarks[1])
                        if raw_markers is not None and len(raw_markers[1]):
                            marks = (np.concatenate([raw_markers[0], marks[0]]),
                                     np.concatenate([raw_markers[1], marks[1]]))
                        ok = np.isfinite(marks[0]).all(axis=1)
                        fb = _charuco_fallback_detection(q, board, (marks[0][ok], marks[1][ok]), file=file,
                                                         method="perspective-chessboard", image8=view)
                        if fb is not None and _grid_irregularity(model, fb.corners_px, fb.ids, board) > \
                                MAX_IRREGULARITY:
                            fb = None  # a grid of marker corners, not the board's chessboard
                        if fb is not None:
                            fb.corners_px = _refine_corners(g8, fb.corners_px, fb.ids, board, corner_refine)
                            if corner_refine == "saddle":
                                fb = _drop_unconfirmed(g8, fb, board, min_corners)
                            best = fb
                            break
            if len(ids) < n_all and can_widen:
                queue[0:0] = [(cand.widened(1.7, 1400), False)] + ([] if len(ids) else
                                                                   [(sc, False) for sc in cand.split(model)])
            if len(ids) < min(min_corners, 1) or (best is not None and len(ids) <= best.n_corners):
                continue
        q = _pixel_from_view(U, c)
        ok = np.isfinite(q).all(axis=1)
        q, ids = q[ok], ids[ok]
        if is_cb and len(ids) < n_all:
            continue
        q = _refine_corners(g8, q, ids, board, corner_refine)
        det = Detection(file=file, found=len(ids) >= min_corners, corners_px=q, ids=ids, method="perspective")
        if best is None or det.n_corners > best.n_corners:
            best = det
        if is_cb or best.n_corners == n_all:
            break
    if is_cb and best is None:
        for cand in failed:
            U = _view_unwarper(model, cand, (w, h))
            view = U(g8)
            if len(shown) < 3:
                shown.append(view)
            c, _ = _find_checkerboard(view, board, classic=False)
            if c is None:
                continue
            c, ids = _orient_checkerboard(c, board, parity=+1)
            q = _pixel_from_view(U, c)
            if np.isfinite(q).all():
                q = _refine_corners(g8, q, ids, board, corner_refine)
                return Detection(file=file, found=True, corners_px=q, ids=ids, method="perspective"), tried
    return best, tried


def detect_board(image, board: Board, *, model=None, file: str = "", circle: MirrorCircle | None = None,
                 refine: bool = True, max_views: int = 6, tiling: bool = True,
                 corner_refine: str = "saddle", cache: DetectionCache | None = None) -> Detection:
    """Find a calibration board in one mirror image.

    The order is chosen for speed and robustness, the cheap detectors first:

    1. ChArUco: the horizontally flipped raw image (cheap); if every corner is found, done.
       Checkerboard, in an image whose shorter side is at least :data:`RAW_HALF_MIN_SIDE` px: the
       raw image at half resolution (``findChessboardCorners`` with adaptive threshold and fast
       check, a few tens of ms); its corners are kept if, seen through the model, they lie on a
       plane's perspective image (:func:`_grid_irregularity`).
    2. Perspective views around candidate regions (clusters of saddle points), unwarped with
       ``model`` -- or with a :func:`rough_model` of ``circle``, or of the image's own
       :func:`estimate_mirror_circle`; in each, the classic detector first, the sector-based one
       where it fails. A view that fails is retried once with a wider field of view.
    3. Checkerboard only: the raw image at full resolution (``findChessboardCornersSB``, then
       ``findChessboardCorners``; the latter can take seconds on a board it then fails to order,
       which is why it comes after the views).
    4. A fixed tiling of views around the mirror (``tiling=True``), when no region looked like a
       board (no grid-like cluster of saddle points).

    With a ``cache`` (:class:`DetectionCache`, one per image) what does not depend on the model
    -- the grey image, its saddle points, the raw-image detectors' results and the board sizes
    seen -- is computed on the first call and reused by the next (the re-detection with a fitted
    model); the result is the same.

    Corners found in a view are mapped back to mirror-image pixels and refined there (see the
    module docstring).

    Parameters
    ----------
    image : (H, W[, C]) mirror image, uint8, uint16 or float (BGR if colour).
    board : :class:`~panocal.calibration.boards.Checkerboard` or
        :class:`~panocal.calibration.boards.CharucoBoard`.
    model : current camera model (mirror frame), or None.
    file : name of the image, copied to the result.
    circle : mirror circle to build a rough model from when ``model`` is None.
    refine : refine the corners to sub-pixel accuracy (False: the detectors' corners as they are).
    max_views : most candidate views tried (the best three get two retries each, a wider view and
        views of sub-clusters).
    tiling : try the fixed tiling of views when there is no candidate region.
    corner_refine : the final refinement in the mirror image: ``"saddle"`` (default; the saddle point
        of the image smoothed at about 1 px), ``"subpix"`` (``cv2.cornerSubPix``, small window) or
        ``"none"``. On the synthetic sets of ``bench/detect.py`` the detectors' corners mapped back
        have a median error of 0.05 px (checkerboard) and 0.13 px (ChArUco); ``"subpix"`` makes that
        0.10 and 0.17 px, ``"saddle"`` 0.045 and 0.05 px (p95 0.10 and 0.14 px).
    cache : what an earlier call on the same image learnt (see above), filled by this call.

    Returns
    -------
    Detection
        ``corners_px`` (N, 2) mirror-image px, ``ids`` (N,) indices into
        ``board.object_points()`` (order: see the module docstring), ``method`` ``"raw"``,
        ``"raw-flipped"`` or ``"perspective"``. A checkerboard is found only with all its corners, a
        ChArUco board with at least 6. When not found, ``reason`` says what was tried and what was
        seen instead (a board of another size, markers of another dictionary, nothing).

    Raises
    ------
    ParameterError
        For an image that is not an image, a board that is not a board, or an unknown
        ``corner_refine``.

    Examples
    --------
    >>> from panocal.synth.boards import render_board_set
    >>> from panocal.synth.camera import default_camera
    >>> cam, board = default_camera(480, 480), Checkerboard(7, 5, 0.05)
    >>> view = render_board_set(cam, board, 1, rng=np.random.default_rng(1), width=480, height=480)[0]
    >>> det = detect_board(view.image, board)  # no model: a rough one from the mirror circle
    >>> det.found, det.method, det.corners_px.shape
    (True, 'perspective', (35, 2))
    """
    if not isinstance(board, (Checkerboard, CharucoBoard)):
        raise ParameterError(f"detect: board must be a Checkerboard or CharucoBoard, got {type(board).__name__}")
    if corner_refine not in CORNER_REFINE:
        raise ParameterError(f"detect: corner_refine must be one of {', '.join(CORNER_REFINE)}, got {corner_refine!r}")
    img = _load(image)
    cache = DetectionCache() if cache is None else cache
    g8, grey = cache.prepare(img)
    h, w = g8.shape
    corner_refine = corner_refine if refine else "none"
    is_cb = isinstance(board, Checkerboard)
    n_all = board.object_points().shape[0]
    min_corners = n_all if is_cb else _charuco_min_corners(board)

    def grey_() -> NDArray:
        nonlocal grey
        if grey is None:
            grey = _grey(img)
        return grey

    note = None
    if model is None:
        if circle is None:
            circle = estimate_mirror_circle(grey_())
        if circle.ok:
            model = rough_model(circle, (w, h))
        else:
            note = f"no model given, and {circle.reason}"

    def finish(det: Detection) -> Detection:
        """Refine the corners of a raw detection."""
        det.corners_px = _refine_corners(g8, det.corners_px, det.ids, board, corner_refine)
        return det

    best: Detection | None = None
    shown: list[NDArray] = []
    n_views = 0
    # 1. ChArUco on the flipped raw image; a checkerboard in the raw image at half resolution
    raw_markers = None
    if not is_cb:
        c, ids, raw_markers = cache.memo(("charuco-flipped", board), lambda: _raw_charuco(g8, board))
        if len(ids):
            best = finish(Detection(file=file, found=len(ids) >= min_corners, corners_px=c, ids=ids,
                                    method="raw-flipped"))
            if len(ids) == n_all:
                return best
    elif min(h, w) >= RAW_HALF_MIN_SIDE:
        refined = corner_refine != "none"
        c = cache.memo(("raw-classic", 2, board.pattern_size, refined),
                       lambda: _find_checkerboard_scaled(g8, board, 2, refine=refined))
        if c is not None:
            # the classic detector puts a corner or two of a strongly warped board several px off
            # (2 of 16 boards on the 1280 px synthetic set, 3 of 16 on the real images): kept only
            # if every corner is confirmed as a saddle point, else the views are tried
            c, ids = _orient_checkerboard(c, board, parity=-1)
            q, ok = _saddle_refine_corners(g8, c, ids, board)
            if ok.all() and not _grid_irregularity(model, c, ids, board) > MAX_IRREGULARITY:  # NaN: cannot be told
                q = q if corner_refine == "saddle" else _refine_corners(g8, c, ids, board, corner_refine)
                return Detection(file=file, found=True, corners_px=q, ids=ids, method="raw")
    # a ChArUco board whose corners reach the mirror's rim is cut by it: its whole chessboard is not in
    # the image, and the search for it (findChessboardCornersSB, seconds per view) cannot succeed
    rim_cut = not is_cb and best is not None and _reaches_rim(best.corners_px, best.ids, board, model)
    # 2. perspective views around candidate regions
    cands: list[ViewCandidate] = []
    if model is not None:
        saddles = cache.memo("saddles", lambda: _saddle_points(grey_())[0])
        cands = _candidates(None, model, board, max_views, saddles=saddles)
        best, n = _search_views(g8, board, model, cands, corner_refine=corner_refine, widen=True, best=best,
                                file=file, shown=shown, raw_markers=raw_markers, whole_grid=not rim_cut)
        n_views += n
        if best is not None and best.found and (is_cb or best.n_corners == n_all):
            return best
    # 3. checkerboard in the raw image
    if is_cb:
        refined = corner_refine != "none"
        c = cache.memo(("raw-sb", board.pattern_size), lambda: _find_checkerboard(g8, board, classic=False)[0])
        if c is None:
            c = cache.memo(("raw-classic", 1, board.pattern_size, refined),
                           lambda: _find_checkerboard(g8, board, sb=False, refine=refined)[0])
        if c is not None:
            c, ids = _orient_checkerboard(c, board, parity=-1)
            return finish(Detection(file=file, found=True, corners_px=c, ids=ids, method="raw"))
    elif not (best is not None and best.n_corners == n_all) and not rim_cut:
        # ChArUco: the raw image's chessboard, whole, when no view gave every corner
        c = cache.memo(("charuco-raw-chessboard", board), lambda: _find_charuco_chessboard(g8, board, classic=False))
        if c is not None:
            c, _ = _orient_checkerboard(c, _charuco_grid(board), parity=-1)
            fb = _charuco_fallback_detection(c, board, raw_markers, file=file, method="raw-chessboard",
                                             image8=np.ascontiguousarray(g8[:, ::-1]))
            if fb is not None and _grid_irregularity(model, fb.corners_px, fb.ids, board) > MAX_IRREGULARITY:
                fb = None  # a grid of marker corners, not the board's chessboard
            if fb is not None:
                fb = finish(fb)
                return _drop_unconfirmed(g8, fb, board, _charuco_min_corners(board)) if corner_refine == "saddle" \
                    else fb
    # 4. the fixed tiling, when no region looked like a board
    if model is not None and tiling and not cands and not (best is not None and best.found):
        best, n = _search_views(g8, board, model, _tiling(model), corner_refine=corner_refine,
                                widen=False, best=best, file=file, shown=shown, raw_markers=raw_markers)
        n_views += n
    if best is not None and best.found:
        return best

    # not found: say what was tried and what was seen
    what = "checkerboard" if is_cb else "ChArUco board"
    where = "in the raw image" + (f" or in {n_views} perspective views" if n_views else "")
    if best is not None:
        reason = (f"only {best.n_corners} ChArUco corners found ({best.method}), fewer than the "
                  f"{min_corners} needed")
    else:
        reason = f"no {what} {where}"
    seen = None
    if is_cb:
        size = _larger_size(cache.memo("seen-size", lambda: _seen_checkerboard_size([g8])),
                            _seen_checkerboard_size(shown))
        if size is not None and sorted(size) != sorted(board.pattern_size):
            # a turned board swaps its sides: name the sides in the order the given board has them
            size = tuple(sorted(size, reverse=board.cols >= board.rows))
            seen = (f"a {size[0]}x{size[1]} checkerboard is visible, but the board given is "
                    f"{board.cols}x{board.rows} (inner corners)")
    else:
        seen = _seen_markers([np.ascontiguousarray(g8[:, ::-1])] + shown, board)
        if seen is None:
            size = _seen_checkerboard_size(shown) if shown else cache.memo("seen-size",
                                                                            lambda: _seen_checkerboard_size([g8]))
            if size is not None:
                size = tuple(sorted(size, reverse=True))
                seen = (f"a {size[0]}x{size[1]} checkerboard (inner corners) without {board.dictionary} markers "
                        "is visible")
    if seen is None and best is None:
        seen = "nothing board-like was seen"
    parts = [reason] + [x for x in (seen, note) if x]
    empty = best is None
    return Detection(file=file, found=False, corners_px=np.zeros((0, 2)) if empty else best.corners_px,
                     ids=np.zeros(0, int) if empty else best.ids, method="" if empty else best.method,
                     reason="; ".join(parts))


def _reaches_rim(q: NDArray, ids: NDArray, board: Board, model) -> bool:
    """Whether corners ``q`` (N, 2, mirror-image px) of board ``ids`` come within 3 corner spacings of
    the model's rim circle: a ChArUco board there runs on beyond the rim (its corners next to the rim
    are not found, since their markers are cut, and the mirror squeezes the squares there)."""
    r_rim = getattr(model, "rim_image_radius", None)
    if r_rim is None or not np.isfinite(r_rim) or len(q) < 3:
        return False
    spacing = float(np.median(_neighbour_spacing(q, ids, board)))
    r = np.hypot(q[:, 0] - model.cx, q[:, 1] - model.cy)
    return bool(r.max() > r_rim - 3.0 * spacing)


def _raw_charuco(g8: NDArray, board: CharucoBoard):
    """ChArUco on the horizontally flipped raw image, mapped back: (corners (N, 2), ids (N,),
    markers (centres (M, 2), ids (M,))), mirror-image px."""
    w = g8.shape[1]
    c, ids, markers = _find_charuco(np.ascontiguousarray(g8[:, ::-1]), board)
    if len(markers[1]):
        markers[0][:, 0] = (w - 1) - markers[0][:, 0]
    if len(ids):
        c[:, 0] = (w - 1) - c[:, 0]
    return c, ids, markers


def _larger_size(a: tuple[int, int] | None, b: tuple[int, int] | None) -> tuple[int, int] | None:
    """The larger of two (cols, rows) board sizes (the first on a tie), as
    :func:`_seen_checkerboard_size` of both images' lists would give."""
    if a is None or (b is not None and b[0] * b[1] > a[0] * a[1]):
        return b
    return a


# ---------------------------------------------------------------------------------------------
# 4. detect_all
# ---------------------------------------------------------------------------------------------
def detect_all(images, board: Board, *, model=None, files: Sequence[str] | None = None,
               progress: Callable[[int, int], None] | None = None, circle: MirrorCircle | None = None,
               jobs: int | None = None, caches: Sequence[DetectionCache] | None = None,
               **kwargs) -> list[Detection]:
    """:func:`detect_board` on every image of one camera, several images at once.

    Without a model, the mirror circle (``circle``, or estimated once from all the images: their
    median) gives a :func:`rough_model` for the perspective views.

    The images are detected in ``jobs`` threads (OpenCV's detectors and most of numpy release the
    GIL); the detections are exactly those of one image after another, and come back in input
    order. ``progress`` is called from the calling thread only, in input order.

    Parameters
    ----------
    images : sequence of (H, W[, C]) images, or of file names (read with
        :func:`panocal.io.images.read_image`, within its default pixel limit).
    board : the board.
    model : current camera model, or None.
    files : names for the results (default: the file names, or ``"0"``, ``"1"``, ...).
    progress : called as ``progress(i, n)`` after each image (i = 1..n, in order).
    circle : the mirror circle, when ``model`` is None (default: estimated from the images).
    jobs : threads (default :func:`detection_jobs`: ``$PANOCAL_JOBS`` or every core); 1 detects
        one image after another in the calling thread.
    caches : one :class:`DetectionCache` per image, kept between passes over the same images
        (e.g. the first detection and the re-detection with a fitted model).
    **kwargs : passed to :func:`detect_board`.

    Returns
    -------
    list of :class:`~panocal.calibration.result.Detection`, in input order.

    Raises
    ------
    ParameterError
        For images of different sizes (from :func:`estimate_mirror_circle`), a ``files`` or
        ``caches`` list of the wrong length, or a bad ``jobs``.
    PanocalError
        For a file that cannot be read (the first such file in input order).
    """
    imgs = _single_or_many(images)
    n = len(imgs)
    if files is None:
        files = [str(im) if isinstance(im, (str, Path)) else str(i) for i, im in enumerate(imgs)]
    elif len(files) != n:
        raise ParameterError(f"detect_all: files must name the {n} images, got {len(files)} names")
    if caches is not None and len(caches) != n:
        raise ParameterError(f"detect_all: caches must hold one DetectionCache per image ({n}), got {len(caches)}")
    n_jobs = detection_jobs(jobs)
    if model is None and circle is None and n:
        circle = estimate_mirror_circle(imgs, jobs=n_jobs)

    def one(i: int) -> Detection:
        return detect_board(_load(imgs[i]), board, model=model, file=files[i], circle=circle,
                            cache=None if caches is None else caches[i], **kwargs)

    return _in_order(one, range(n), n_jobs, progress)


def _in_order(fn: Callable, items, jobs: int, progress: Callable[[int, int], None] | None = None) -> list:
    """[fn(item) for item in items] computed in ``jobs`` threads; ``progress(i, n)`` called in the
    calling thread as the results come in, in order. The first exception (in input order) is
    raised once the work already running has stopped; work not yet started is cancelled."""
    items = list(items)
    n = len(items)
    out: list = []
    if jobs <= 1 or n <= 1:
        for i, item in enumerate(items):
            out.append(fn(item))
            if progress is not None:
                progress(i + 1, n)
        return out
    pool = ThreadPoolExecutor(max_workers=min(jobs, n), thread_name_prefix="panocal-detect")
    try:
        futures = [pool.submit(fn, item) for item in items]
        for i, fut in enumerate(futures):
            out.append(fut.result())
            if progress is not None:
                progress(i + 1, n)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return out
