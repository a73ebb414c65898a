"""The wizard's pictures: the live view with its overlay, and the coverage plot (BGR, drawn with cv2).

Overlay colours (BGR) are fixed so that tests can find them: :data:`STEADY` corners (green) when
the board is steady, :data:`MOVING` (orange) while it moves, :data:`TARGET` (magenta) for the cell
where the board should go next, and :data:`FILLED` / :data:`FULL` (greens) for covered cells in the
coverage plot.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from panocal.wizard.coverage import TILT_DIRECTIONS, TILT_EDGES_DEG, CaptureCoverage, PolarGrid

__all__ = ["STEADY", "MOVING", "TARGET", "FILLED", "FULL", "to_bgr8", "live_view", "coverage_plot", "encode"]

STEADY = (0, 255, 0)
MOVING = (0, 160, 255)
TARGET = (255, 0, 255)
FILLED = (150, 225, 150)
FULL = (40, 170, 40)
EMPTY = (228, 228, 228)
UNREACHABLE = (90, 90, 90)
GRID = (200, 140, 60)


def to_bgr8(image: NDArray) -> NDArray:
    """Any frame (grey or BGR, uint8 or uint16) as a (H, W, 3) uint8 BGR image."""
    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img.astype(np.float64) * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.shape[2] == 1:
        return cv2.cvtColor(img[..., 0], cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(img)


def _pt(x: float, y: float, s: float) -> tuple[int, int]:
    # pixel centres: (0, 0) is the centre of the top-left pixel; cv2 draws with 4 bits of subpixel
    return int(round((x + 0.5) * s * 16 - 8)), int(round((y + 0.5) * s * 16 - 8))


def _cell_outline(grid: PolarGrid, ring: int, sector: int, n: int = 24) -> NDArray:
    r_edges = np.linspace(grid.r_inner, grid.r_outer, grid.n_radius + 1)
    a = np.radians(np.linspace(360.0 * sector / grid.n_azimuth, 360.0 * (sector + 1) / grid.n_azimuth, n))
    cx, cy = grid.centre_px
    outer = np.stack([cx + r_edges[ring + 1] * np.cos(a), cy + r_edges[ring + 1] * np.sin(a)], -1)
    inner = np.stack([cx + r_edges[ring] * np.cos(a[::-1]), cy + r_edges[ring] * np.sin(a[::-1])], -1)
    return np.concatenate([outer, inner])


def live_view(image: NDArray, *, corners_px: NDArray | None = None, steady: bool = False,
              grid: PolarGrid | None = None, target: tuple[int, int] | None = None, label: str = "",
              max_side: int = 640) -> NDArray:
    """The live view: the frame, the polar grid, the next target cell and the detected corners.

    Parameters
    ----------
    image : the frame (grey or BGR, uint8 or uint16).
    corners_px : (N, 2) detected corners (in id order), px, or None.
    steady : draw the corners in :data:`STEADY` (else :data:`MOVING`).
    grid : the polar grid to draw faintly, or None.
    target : (ring, sector) to outline in :data:`TARGET`, or None.
    label : a line of text drawn at the top left.
    max_side : larger frames are shrunk to this, px.

    Returns
    -------
    (H', W', 3) uint8 BGR.
    """
    img = to_bgr8(image)
    h, w = img.shape[:2]
    s = min(1.0, max_side / max(h, w))
    if s < 1.0:
        img = cv2.resize(img, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_AREA)
    else:
        img = img.copy()
    sh = 4
    if grid is not None:
        r_edges = np.linspace(grid.r_inner, grid.r_outer, grid.n_radius + 1)
        c = _pt(*grid.centre_px, s)
        for r in r_edges:
            cv2.circle(img, c, int(round(r * s * 16)), GRID, 1, cv2.LINE_AA, sh)
        for j in range(grid.n_azimuth):
            a = math.radians(360.0 * j / grid.n_azimuth)
            p0 = _pt(grid.centre_px[0] + r_edges[0] * math.cos(a), grid.centre_px[1] + r_edges[0] * math.sin(a), s)
            p1 = _pt(grid.centre_px[0] + r_edges[-1] * math.cos(a), grid.centre_px[1] + r_edges[-1] * math.sin(a), s)
            cv2.line(img, p0, p1, GRID, 1, cv2.LINE_AA, sh)
        if target is not None:
            poly = np.array([_pt(x, y, s) for x, y in _cell_outline(grid, *target)], np.int32)
            cv2.polylines(img, [poly], True, TARGET, 2, cv2.LINE_AA, sh)
    if corners_px is not None and len(corners_px):
        colour = STEADY if steady else MOVING
        pts = np.array([_pt(x, y, s) for x, y in np.asarray(corners_px, float)], np.int32)
        cv2.polylines(img, [pts], False, colour, 1, cv2.LINE_AA, sh)
        for p in pts:
            cv2.circle(img, (int(p[0]), int(p[1])), 3 * 16, colour, 2, cv2.LINE_AA, sh)
    if label:
        cv2.putText(img, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(img, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def coverage_plot(cov: CaptureCoverage, *, target: tuple[int, int] | None = None, side: int = 360) -> NDArray:
    """The coverage plot: the annulus as rings x sectors in the image's own orientation (y down),
    each cell shaded by the views covering it, the target cell outlined; below it, the tilt bins.

    Returns
    -------
    (side + 120, side, 3) uint8 BGR.
    """
    g = cov.grid
    pad = 14
    img = np.full((side + 120, side, 3), 255, np.uint8)
    c = (side // 2, side // 2)
    R = side / 2 - pad
    k = R / g.r_outer
    r_edges = np.linspace(g.r_inner, g.r_outer, g.n_radius + 1) * k
    cv_ = cov.cell_views
    reach = g.reachable
    target_n = cov.rules.cell_target
    for i in range(g.n_radius - 1, -1, -1):  # outer ring first, each inner ring painted over it
        for j in range(g.n_azimuth):
            a0, a1 = 360.0 * j / g.n_azimuth, 360.0 * (j + 1) / g.n_azimuth
            n = cv_[i, j]
            colour = UNREACHABLE if not reach[i, j] else (FULL if n >= target_n else FILLED if n > 0 else EMPTY)
            cv2.ellipse(img, c, (int(r_edges[i + 1]), int(r_edges[i + 1])), 0, a0, a1, colour, -1, cv2.LINE_AA)
    cv2.circle(img, c, int(r_edges[0]), (40, 40, 40), -1, cv2.LINE_AA)  # the hole
    for r in r_edges:
        cv2.circle(img, c, int(r), (120, 120, 120), 1, cv2.LINE_AA)
    for j in range(g.n_azimuth):
        a = math.radians(360.0 * j / g.n_azimuth)
        cv2.line(img, (int(c[0] + r_edges[0] * math.cos(a)), int(c[1] + r_edges[0] * math.sin(a))),
                 (int(c[0] + r_edges[-1] * math.cos(a)), int(c[1] + r_edges[-1] * math.sin(a))), (120, 120, 120), 1,
                 cv2.LINE_AA)
    for i in range(g.n_radius):
        for j in range(g.n_azimuth):
            if cv_[i, j] and reach[i, j]:
                a = math.radians(360.0 * (j + 0.5) / g.n_azimuth)
                rm = 0.5 * (r_edges[i] + r_edges[i + 1])
                txt = str(int(cv_[i, j]))
                (tw, th), _ = cv2.getTextSize(txt, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
                cv2.putText(img, txt, (int(c[0] + rm * math.cos(a) - tw / 2), int(c[1] + rm * math.sin(a) + th / 2)),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    if target is not None:
        i, j = target
        a = np.radians(np.linspace(360.0 * j / g.n_azimuth, 360.0 * (j + 1) / g.n_azimuth, 24))
        outer = np.stack([c[0] + r_edges[i + 1] * np.cos(a), c[1] + r_edges[i + 1] * np.sin(a)], -1)
        inner = np.stack([c[0] + r_edges[i] * np.cos(a[::-1]), c[1] + r_edges[i] * np.sin(a[::-1])], -1)
        cv2.polylines(img, [np.concatenate([outer, inner]).round().astype(np.int32)], True, TARGET, 3, cv2.LINE_AA)
    # tilt bins: facing, then per band a row of the four directions
    tv = cov.tilt_views
    y0 = side + 6
    cv2.putText(img, "board tilt (edge away)", (6, y0 + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    bw, bh = (side - 12 - 70) // 4, 24
    boxes = [(0, "facing", 6, y0 + 18, 64)]
    for band in range(len(TILT_EDGES_DEG)):
        lo = TILT_EDGES_DEG[band]
        for d, name in enumerate(TILT_DIRECTIONS):
            boxes.append((1 + 4 * band + d, f"{name} {lo:.0f}+", 76 + d * bw, y0 + 18 + band * (bh + 6), bw - 4))
    for b, name, x, y, wd in boxes:
        colour = FULL if tv[b] > 0 else EMPTY
        cv2.rectangle(img, (x, y), (x + wd, y + bh), colour, -1)
        cv2.rectangle(img, (x, y), (x + wd, y + bh), (120, 120, 120), 1)
        cv2.putText(img, name, (x + 3, y + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def encode(img: NDArray, ext: str = ".png", quality: int = 80) -> bytes:
    """``img`` encoded as PNG or JPEG bytes."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:  # pragma: no cover - cv2 encodes any uint8 BGR image
        raise RuntimeError(f"could not encode a {img.shape} image as {ext}")
    return buf.tobytes()
