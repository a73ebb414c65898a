"""A textured 3-D room, rigs of catadioptric cameras in it, and the ground truth they observe.

Everything here lives in the world frame W, which is also the rig frame: metres, z up, the rig
centre at the origin (docs/maths.md §0). The pieces are

* :class:`Scene` -- a room (an axis-aligned box seen from inside: floor, ceiling and four walls)
  with axis-aligned boxes and pillars standing in it. Every face carries a procedural colour
  texture with many corners, discs and blobs at several scales over a smooth base, so that
  feature detectors (SIFT) find and match distinctive points. :meth:`Scene.intersect` and
  :meth:`Scene.shade` trace rays; :meth:`Scene.feature_points` gives ground-truth 3-D points at
  texture corners.
* :class:`SyntheticRig` -- named cameras, each a :class:`~panocal.models.HyperbolicCamera` with
  its pose ``T_rig_cam`` (the camera frame is the camera's *mirror* frame: origin at the mirror
  focus F_i, +z along the mirror axis). The paper's rigs: :meth:`SyntheticRig.vertical_square`
  (the default), :meth:`SyntheticRig.horizontal_square` and :meth:`SyntheticRig.box`.
* :func:`observe` -- the pixels and rays of given world points in every camera, NaN where the
  model cannot see the point or the scene hides it.
* :func:`render_rig` -- every camera's ray-traced image; :func:`make_world` bundles a scene, a
  rig, the images and the ground truth.

Everything random is drawn from the ``rng`` passed in, so a scene, a rendering or a world is
deterministic given its seed.

Examples
--------
>>> rig = SyntheticRig.vertical_square()
>>> rig.names, rig.centres[1].tolist()
(('a', 'b', 'c', 'd'), [0.3, 0.3, -0.3])
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
import dataclasses
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from panocal.errors import ParameterError, check_shape
from panocal.geometry.poses import T_from_R_t, invert_T, rotate, transform
from panocal.models.hyperbolic import HyperbolicCamera
from panocal.synth.camera import default_camera
from panocal.synth.render import ImageEffects, render_mirror_image

__all__ = [
    "ROOM_HI",
    "ROOM_LO",
    "Observations",
    "Scene",
    "SyntheticRig",
    "World",
    "make_scene",
    "make_world",
    "observe",
    "render_rig",
]

#: Rays traced per block; bounds the memory of :meth:`Scene.intersect` and :meth:`Scene.shade`.
_CHUNK = 32768

#: Default room, world frame, m: 12 m x 10 m x 4 m, floor 1.6 m below the rig centre. The room is
#: deliberately not centred on the rig, so no wall distance repeats another.
ROOM_LO = (-5.6, -5.3, -1.6)
ROOM_HI = (6.4, 4.7, 2.4)


# ---------------------------------------------------------------------------------------------
# procedural textures
# ---------------------------------------------------------------------------------------------
#: (size scale in m, fraction of the area covered) of the hard-edged shapes, drawn coarse to fine.
_SHAPE_SCALES = ((0.5, 0.12), (0.25, 0.12), (0.12, 0.1), (0.06, 0.06))
#: cv2's antialiased fill covers about this many px beyond a polygon's edge; shapes are inset by it
#: so that a drawn corner sits where it was recorded.
_AA_GROW_POLY = 0.7
_AA_GROW_DISC = 0.5
#: Scale (m) at which corner strength is judged, and the texture-corner contrast (grey, 0..1)
#: below which a drawn corner is not offered as a feature.
_CORNER_CELL = 0.02
_CORNER_CONTRAST = 0.12


def _inset_polygons(P: NDArray, d: float) -> NDArray:
    """Convex polygons (M, K, 2) with every edge moved inward by ``d`` (mitred vertices)."""
    e = np.roll(P, -1, axis=1) - P
    n = np.stack([-e[..., 1], e[..., 0]], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    area2 = np.sum(P[..., 0] * np.roll(P[..., 1], -1, axis=1) - np.roll(P[..., 0], -1, axis=1) * P[..., 1], axis=1)
    n *= np.where(area2 < 0, -1.0, 1.0)[:, None, None]
    n_prev = np.roll(n, 1, axis=1)
    return P + d * (n_prev + n) / (1.0 + np.sum(n_prev * n, axis=-1, keepdims=True))


def _corner_strength(grey: NDArray) -> NDArray:
    """Smallest structure-tensor eigenvalue of a grey image (float32, 0..1) at a 3x3-cell scale."""
    return cv2.cornerMinEigenVal(grey, blockSize=3, ksize=3)


@lru_cache(maxsize=1)
def _corner_threshold() -> float:
    """Corner strength of an ideal right-angle corner of contrast ``_CORNER_CONTRAST``."""
    img = np.zeros((15, 15), np.float32)
    img[7:, 7:] = _CORNER_CONTRAST
    img = cv2.GaussianBlur(img, (0, 0), 0.5)
    return float(_corner_strength(img)[6:9, 6:9].max())


def _draw_texture(rng: np.random.Generator, size_uv: tuple[float, float], texel: float,
                  features: bool = True) -> tuple[NDArray, NDArray]:
    """One surface's texture and the corners drawn into it.

    Parameters
    ----------
    rng : random generator.
    size_uv : (U, V) extent of the surface along its u and v axes, m.
    texel : texel size, m. Texel (row j, column i) is centred at ``uv = ((i+0.5) texel, (j+0.5) texel)``.
    features : whether to return corner candidates.

    Returns
    -------
    img : (H, W, 3) uint8 linear RGB albedo, H = ceil(V / texel), W = ceil(U / texel).
    corners : (K, 2) uv (m) of distinctive drawn corners (polygon vertices that stayed corners).
    """
    U, V = size_uv
    W, H = max(2, math.ceil(U / texel)), max(2, math.ceil(V / texel))
    px = 1.0 / texel  # texel coordinates per metre

    # smooth base: a mean colour plus three octaves of smooth noise, with soft blobs, built on a
    # coarse grid (4 texels per cell) and upsampled
    cell = 4 * texel
    wc, hc = max(2, math.ceil(U / cell)), max(2, math.ceil(V / cell))
    base = np.empty((hc, wc, 3), np.float32)
    base[:] = rng.uniform(0.15, 0.8, 3)
    for L, amp in ((2.0, 0.12), (0.5, 0.07), (0.15, 0.04)):
        g = rng.standard_normal((math.ceil(V / L) + 2, math.ceil(U / L) + 2, 3)).astype(np.float32)
        base += amp * cv2.resize(g, (wc, hc), interpolation=cv2.INTER_CUBIC)
    n_blobs = rng.poisson(2.0 * U * V)
    layer = np.zeros_like(base)
    alpha = np.zeros((hc, wc), np.float32)
    sh = 16  # cv2 drawing with 4 fractional bits
    centre = np.rint((rng.random((n_blobs, 2)) * [U, V] / cell - 0.5) * sh).astype(int).tolist()
    r = rng.uniform(0.04, 0.3, n_blobs) / cell
    axes = np.rint(np.stack([r, r * rng.uniform(0.4, 1.0, n_blobs)], axis=-1) * sh).astype(int).tolist()
    ang = rng.uniform(0, 180, n_blobs).tolist()
    a = rng.uniform(0.5, 1.0, n_blobs)
    col = (rng.uniform(0.05, 0.95, (n_blobs, 3)) * a[:, None]).tolist()
    a = a.tolist()
    for i in range(n_blobs):
        cv2.ellipse(layer, centre[i], axes[i], ang[i], 0, 360, col[i], -1, cv2.LINE_AA, 4)
        cv2.ellipse(alpha, centre[i], axes[i], ang[i], 0, 360, a[i], -1, cv2.LINE_AA, 4)
    sig = 0.015 / cell
    layer = cv2.GaussianBlur(layer, (0, 0), sig)
    alpha = cv2.GaussianBlur(alpha, (0, 0), sig)[..., None]
    base = base * (1.0 - np.clip(alpha, 0, 1)) + layer
    img = cv2.resize(np.clip(base, 0.02, 0.98), (W, H), interpolation=cv2.INTER_LINEAR)
    img = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)

    # hard-edged shapes, coarse to fine: discs, rectangles (axis-aligned and rotated) and
    # triangles in random order; the vertices of the polygons are corner candidates
    corners = []
    quad = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    for scale, cover in _SHAPE_SCALES:
        n = rng.poisson(cover * U * V / (scale * scale))
        kind = np.searchsorted([0.12, 0.55, 0.85], rng.random(n), side="right")  # disc, rect, rotated, triangle
        col = rng.integers(8, 248, (n, 3)).tolist()
        c = rng.random((n, 2)) * [U, V]
        w = scale * rng.uniform(0.5, 1.5, n)
        h = scale * rng.uniform(0.3, 1.2, n)
        th = np.where(kind == 2, rng.uniform(0, np.pi, n), 0.0)
        ct, st = np.cos(th), np.sin(th)
        q = quad[None] * np.stack([w, h], -1)[:, None, :]
        rects = c[:, None, :] + np.stack([ct[:, None] * q[..., 0] - st[:, None] * q[..., 1],
                                          st[:, None] * q[..., 0] + ct[:, None] * q[..., 1]], axis=-1)
        ang = rng.uniform(0, 2 * np.pi, n)[:, None] + np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.4, 0.4, (n, 3))
        tris = c[:, None, :] + 0.6 * w[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
        # texel coordinates; polygons are inset so that cv2's antialiased fill ends at their edges
        rect_px = _inset_polygons(rects * px - 0.5, _AA_GROW_POLY)
        tri_px = _inset_polygons(tris * px - 0.5, _AA_GROW_POLY)
        tiny_t = np.min(np.linalg.norm(np.roll(tris, -1, 1) - tris, axis=-1), axis=1) * px < 3.0
        tiny_r = np.minimum(w, h) * px < 3.0
        rect_i = np.rint(rect_px * sh).astype(np.int32)
        tri_i = np.rint(tri_px * sh).astype(np.int32)
        disc_c = np.rint((c * px - 0.5) * sh).astype(int).tolist()
        disc_r = np.maximum(sh, np.rint((0.5 * w * px - _AA_GROW_DISC) * sh)).astype(int).tolist()
        kind_l = kind.tolist()
        for i in range(n):
            k = kind_l[i]
            if k == 0:
                cv2.circle(img, disc_c[i], disc_r[i], col[i], -1, cv2.LINE_AA, 4)
            elif k == 3:
                if not tiny_t[i]:
                    cv2.fillPoly(img, [tri_i[i]], col[i], cv2.LINE_AA, 4)
            elif not tiny_r[i]:
                cv2.fillPoly(img, [rect_i[i]], col[i], cv2.LINE_AA, 4)
        corners.append(rects[((kind == 1) | (kind == 2)) & ~tiny_r].reshape(-1, 2))
        corners.append(tris[(kind == 3) & ~tiny_t].reshape(-1, 2))
    P = np.concatenate(corners, axis=0)
    if not (features and len(P)):
        return img, np.zeros((0, 2))
    margin = 0.02
    P = P[(P[:, 0] > margin) & (P[:, 0] < U - margin) & (P[:, 1] > margin) & (P[:, 1] < V - margin)]
    # keep the vertices that are still strong corners at a 2-cm scale (later shapes cover many)
    f = _CORNER_CELL / texel
    small = cv2.resize(img, (max(2, int(round(W / f))), max(2, int(round(H / f)))), interpolation=cv2.INTER_AREA)
    grey = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    strength = cv2.dilate(_corner_strength(grey), np.ones((3, 3), np.uint8))
    ij = np.clip(np.floor(P / _CORNER_CELL).astype(int), 0, [grey.shape[1] - 1, grey.shape[0] - 1])
    keep = strength[ij[:, 1], ij[:, 0]] >= _corner_threshold()
    return img, P[keep]


# ---------------------------------------------------------------------------------------------
# the scene
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Scene:
    """A room with axis-aligned boxes in it, every face textured, in the world frame W (m, z up).

    Box 0 is the room, seen from inside; boxes 1.. are the objects. Surface ``s = 6 b + 2 k + side``
    is the face of box ``b`` perpendicular to axis ``k`` (0 = x, 1 = y, 2 = z) at ``box_lo[b, k]``
    (side 0) or ``box_hi[b, k]`` (side 1). Its texture coordinates are ``uv = (p[u] - lo[u],
    p[v] - lo[v])`` in metres with ``(u, v) = ((k+1) % 3, (k+2) % 3)``. Faces are two-sided.

    Build one with :func:`make_scene` or :meth:`Scene.default`.

    Attributes
    ----------
    box_lo, box_hi : (B, 3) opposite corners of the boxes, world frame, m.
    box_names : (B,) names: ``"room"``, then ``"pillar<i>"`` / ``"box<i>"``.
    texel_size : texel size of every texture, m.
    atlas : (T, 3) uint8 every texture, flattened one after another (linear RGB albedo).
    tex_offset : (S,) int, index in ``atlas`` of each surface's first texel.
    tex_shape : (S, 2) int, (H, W) of each surface's texture.
    feature_surface : (K,) int, surface of each feature candidate.
    feature_uv : (K, 2) uv of each feature candidate (texture corners), m.
    ambient, diffuse : shading: radiance = albedo (ambient + diffuse max(0, n.l)).
    light_dir : (3,) unit direction towards the light, world frame.
    """

    box_lo: NDArray
    box_hi: NDArray
    box_names: tuple[str, ...]
    texel_size: float
    atlas: NDArray
    tex_offset: NDArray
    tex_shape: NDArray
    feature_surface: NDArray
    feature_uv: NDArray
    ambient: float = 0.55
    diffuse: float = 0.45
    light_dir: NDArray = field(default_factory=lambda: np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93]))

    def __post_init__(self):
        B = check_shape(self.box_lo, "B,3", "box_lo").shape[0]
        if check_shape(self.box_hi, "B,3", "box_hi").shape[0] != B or len(self.box_names) != B:
            raise ParameterError(f"scene: box_lo, box_hi and box_names must have one entry per box, got "
                                 f"{np.shape(self.box_lo)}, {np.shape(self.box_hi)} and {len(self.box_names)}")
        if check_shape(self.tex_shape, "S,2", "tex_shape", dtype=np.int64).shape[0] != 6 * B:
            raise ParameterError(f"scene: need a texture for each of the {6 * B} surfaces, got {len(self.tex_shape)}")
        check_shape(self.atlas, "T,3", "atlas", dtype=np.uint8)
        check_shape(self.feature_uv, "K,2", "feature_uv")
        for name in ("box_lo", "box_hi", "atlas", "tex_offset", "tex_shape", "feature_surface", "feature_uv",
                     "light_dir"):
            a = np.array(getattr(self, name))  # a private, read-only copy
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def default(cls, seed: int = 0, **kwargs) -> "Scene":
        """``make_scene(np.random.default_rng(seed), **kwargs)``: the default room and objects."""
        return make_scene(np.random.default_rng(seed), **kwargs)

    # ---- surfaces -----------------------------------------------------------------------------
    @property
    def n_boxes(self) -> int:
        return self.box_lo.shape[0]

    @property
    def n_surfaces(self) -> int:
        return 6 * self.n_boxes

    @staticmethod
    def surface_axes(s: ArrayLike) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
        """(box, k, side, u_axis, v_axis) of surface indices ``s`` (...,), all int arrays."""
        s = np.asarray(s)
        k = (s % 6) // 2
        return s // 6, k, s % 2, (k + 1) % 3, (k + 2) % 3

    def surface_size(self, s: ArrayLike) -> NDArray:
        """(..., 2) extent (U, V) of surfaces ``s`` along their u and v axes, m."""
        b, _, _, ua, va = self.surface_axes(s)
        ext = self.box_hi[b] - self.box_lo[b]
        return np.stack([np.take_along_axis(ext, ua[..., None], -1)[..., 0],
                         np.take_along_axis(ext, va[..., None], -1)[..., 0]], axis=-1)

    def surface_point(self, s: ArrayLike, uv: ArrayLike) -> NDArray:
        """World points (N, 3), m, of texture coordinates ``uv`` (N, 2), m, on surfaces ``s`` (N,)."""
        uv = check_shape(uv, "N,2", "uv")
        s = np.broadcast_to(np.asarray(s, dtype=int), uv.shape[:1])
        b, k, side, ua, va = self.surface_axes(s)
        p = np.where(side[:, None] == 1, self.box_hi[b], self.box_lo[b]).copy()
        r = np.arange(len(s))
        p[r, ua] = self.box_lo[b, ua] + uv[:, 0]
        p[r, va] = self.box_lo[b, va] + uv[:, 1]
        return p

    def surface_normal(self, s: ArrayLike) -> NDArray:
        """(..., 3) unit normals of surfaces ``s`` pointing into the free space the face is seen from."""
        b, k, side, _, _ = self.surface_axes(s)
        sign = np.where(side == 1, 1.0, -1.0) * np.where(b == 0, -1.0, 1.0)
        return np.eye(3)[k] * sign[..., None]

    # ---- ray tracing --------------------------------------------------------------------------
    def _trace(self, o: NDArray, d: NDArray, t_min: float):
        """Nearest hit for a block of rays (n, 3), computed in the rays' dtype (float64 or float32).

        Every box is intersected by the slab method, the objects only for the rays that pass within
        their bounding spheres. The work is done on one contiguous row per coordinate.

        Returns
        -------
        t (n,), surface (n,) int (-1 for none), uv (n, 2), axis k (n,) int and d_k (n,) of the hit face.
        """
        n = d.shape[0]
        dt = d.dtype
        O = np.ascontiguousarray(o.T)  # (3, n)
        D = np.ascontiguousarray(d.T)
        lo, hi = self.box_lo.astype(dt), self.box_hi.astype(dt)
        with np.errstate(divide="ignore"):
            I = 1.0 / D
        best_t = np.full(n, np.inf, dtype=dt)
        best_b = np.zeros(n, dtype=np.int64)
        best_k = np.zeros(n, dtype=np.int64)
        best_near = np.zeros(n, dtype=bool)

        def slab(b: int, idx):
            Ob, Ib = (O, I) if idx is None else (np.take(O, idx, axis=1), np.take(I, idx, axis=1))
            tn = tf = None
            kn = np.zeros(Ob.shape[1], dtype=np.int64)
            kf = np.zeros(Ob.shape[1], dtype=np.int64)
            with np.errstate(invalid="ignore", over="ignore"):
                for k in range(3):
                    t0 = (lo[b, k] - Ob[k]) * Ib[k]
                    t1 = (hi[b, k] - Ob[k]) * Ib[k]
                    tmn, tmx = np.fmin(t0, t1), np.fmax(t0, t1)
                    if k == 0:
                        tn, tf = tmn, tmx
                        continue
                    up = tmn > tn
                    tn = np.where(up, tmn, tn)
                    kn[up] = k
                    dn = tmx < tf
                    tf = np.where(dn, tmx, tf)
                    kf[dn] = k
            hit = tn <= tf
            near = hit & (tn > t_min)
            t = np.where(near, tn, np.where(hit & (tf > t_min), tf, np.inf))
            if idx is None:
                better = t < best_t
                ii = better
            else:
                better = t < best_t[idx]
                ii = idx[better]
            best_t[ii] = t[better]
            best_b[ii] = b
            best_k[ii] = np.where(near, kn, kf)[better]
            best_near[ii] = near[better]

        slab(0, None)
        if self.n_boxes > 1:
            dd = D[0] * D[0] + D[1] * D[1] + D[2] * D[2]
            for b in range(1, self.n_boxes):
                c = 0.5 * (lo[b] + hi[b])
                r2 = 0.25 * float(np.sum((hi[b] - lo[b]) ** 2)) * (1 + 1e-4) + 1e-6  # margin for float32
                v = [c[k] - O[k] for k in range(3)]
                co2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]  # |c - o|^2
                dc = D[0] * v[0] + D[1] * v[1] + D[2] * v[2]  # d.(c - o)
                # the origin is inside the sphere, or the sphere is ahead and the ray passes within r of it
                cand = (co2 <= r2) | ((dc > 0) & (co2 * dd - dc * dc <= r2 * dd))
                idx = np.flatnonzero(cand)
                if idx.size:
                    slab(b, idx)
        ok = np.isfinite(best_t)
        k = best_k
        r = np.arange(n)
        dk = np.take(D.ravel(), k * n + r)
        side = ((dk > 0) != best_near).astype(np.int64)
        s = 6 * best_b + 2 * k + side
        t = np.where(ok, best_t, 0.0)
        P = [O[j] + t * D[j] for j in range(3)]
        ua, va = (k + 1) % 3, (k + 2) % 3
        lo_flat = lo.ravel()
        u = np.choose(ua, P) - np.take(lo_flat, 3 * best_b + ua)
        v = np.choose(va, P) - np.take(lo_flat, 3 * best_b + va)
        uv = np.stack([u, v], axis=-1)
        return best_t, np.where(ok, s, -1), np.where(ok[:, None], uv, np.nan), k, dk

    def intersect(self, o: ArrayLike, d: ArrayLike, *, t_min: float = 1e-9) -> tuple[NDArray, NDArray, NDArray]:
        """Nearest hit of rays with the scene.

        Parameters
        ----------
        o : (N, 3) or (3,) ray origins, world frame, m.
        d : (N, 3) ray directions, world frame (any length; t is in units of |d|).
        t_min : hits nearer than this (in units of |d|) are ignored.

        Returns
        -------
        t : (N,) ray parameter of the hit (m for unit d); inf where nothing is hit.
        surface : (N,) int surface index (see :class:`Scene`); -1 where nothing is hit.
        uv : (N, 2) texture coordinates of the hit on that surface, m; NaN where nothing is hit.
        """
        d = check_shape(d, "N,3", "d")
        o = np.broadcast_to(check_shape(o, "...,3", "o"), d.shape)
        n = d.shape[0]
        t = np.empty(n)
        s = np.empty(n, dtype=int)
        uv = np.empty((n, 2))
        for i in range(0, n, _CHUNK):
            sl = slice(i, i + _CHUNK)
            t[sl], s[sl], uv[sl], _, _ = self._trace(o[sl], d[sl], t_min)
        return t, s, uv

    def albedo(self, s: ArrayLike, uv: ArrayLike) -> NDArray:
        """Texture colour (N, 3), linear RGB in [0, 1], sampled bilinearly.

        Parameters
        ----------
        s : (N,) surface indices.
        uv : (N, 2) texture coordinates on those surfaces, m.
        """
        s = np.asarray(s)
        uv = np.asarray(uv, dtype=float)
        H, W = self.tex_shape[s, 0], self.tex_shape[s, 1]
        x = np.clip(uv[:, 0] / self.texel_size - 0.5, 0.0, W - 1)
        y = np.clip(uv[:, 1] / self.texel_size - 0.5, 0.0, H - 1)
        x0 = np.minimum(x.astype(np.int64), W - 2)
        y0 = np.minimum(y.astype(np.int64), H - 2)
        fx = (x - x0).astype(np.float32)[:, None]
        fy = (y - y0).astype(np.float32)[:, None]
        i00 = self.tex_offset[s] + y0 * W + x0
        A = self.atlas

        def tex(i):
            return np.take(A, i, axis=0).astype(np.float32)

        top = tex(i00)
        top += (tex(i00 + 1) - top) * fx
        bot = tex(i00 + W)
        bot += (tex(i00 + W + 1) - bot) * fx
        top += (bot - top) * fy
        top *= np.float32(1.0 / 255.0)
        return top

    def shade(self, o: ArrayLike, d: ArrayLike) -> NDArray:
        """Radiance seen along rays: a :data:`~panocal.synth.render.Shader` in the world frame.

        Parameters
        ----------
        o : (N, 3) or (3,) ray origins, world frame, m.
        d : (N, 3) unit ray directions, world frame.

        Returns
        -------
        (N, 3) linear RGB radiance in [0, 1]: the texture's albedo times
        ``ambient + diffuse * max(0, n.l)``, n the face's normal towards the ray; 0 where nothing is hit.
        """
        d = check_shape(d, "N,3", "d")
        o = np.broadcast_to(check_shape(o, "...,3", "o"), d.shape)
        n = d.shape[0]
        out = np.zeros((n, 3), np.float32)
        for i in range(0, n, _CHUNK):
            sl = slice(i, i + _CHUNK)
            # float32 is ample for shading (um on the surfaces) and twice as fast
            t, s, uv, k, dk = self._trace(o[sl].astype(np.float32), d[sl].astype(np.float32), 1e-6)
            ok = s >= 0
            if not ok.all():
                s, uv, k, dk = s[ok], uv[ok], k[ok], dk[ok]
            # the face's normal points against the ray along axis k
            ndotl = -np.sign(dk) * self.light_dir.astype(np.float32)[k]
            light = np.float32(self.ambient) + np.float32(self.diffuse) * np.maximum(ndotl, 0.0)
            out[sl][ok] = self.albedo(s, uv) * light[:, None]
        return out

    # ---- ground truth -------------------------------------------------------------------------
    def feature_points(self, n: int, rng: np.random.Generator) -> NDArray:
        """``n`` distinct world points (n, 3), m, at texture corners, chosen at random.

        The candidates are the vertices of the drawn polygons that remained strong corners, on
        faces that can be seen (not on a face of the room hidden inside an object, nor on an object
        face lying on the floor or against the ceiling).
        """
        K = self.feature_uv.shape[0]
        if not 0 <= n <= K:
            raise ParameterError(f"scene: feature_points n must be in [0, {K}] (the candidates), got {n}")
        idx = np.sort(rng.choice(K, size=n, replace=False))
        return self.surface_point(self.feature_surface[idx], self.feature_uv[idx])

    def sample_points(self, n: int, rng: np.random.Generator) -> NDArray:
        """``n`` world points (n, 3), m, uniformly distributed over the area of all surfaces."""
        s_all = np.arange(self.n_surfaces)
        area = np.prod(self.surface_size(s_all), axis=-1)
        s = rng.choice(s_all, size=n, p=area / area.sum())
        uv = rng.random((n, 2)) * self.surface_size(s)
        return self.surface_point(s, uv)


def _place_objects(rng: np.random.Generator, room_lo: NDArray, room_hi: NDArray, n_pillars: int, n_boxes: int,
                   distance_range: tuple[float, float]) -> list[tuple[str, NDArray, NDArray]]:
    """Random non-overlapping axis-aligned objects standing on the floor, as (name, lo (3,), hi (3,)) in m.

    Object i goes into the i-th of n equal azimuth sectors; one that finds no free place in its
    sector after 200 draws is left out.
    """
    objects: list[tuple[str, NDArray, NDArray]] = []
    kinds = ["pillar"] * n_pillars + ["box"] * n_boxes
    order = rng.permutation(len(kinds))
    n = len(kinds)
    for slot, i in enumerate(order):
        kind = kinds[i]
        for _ in range(200):
            az = 2 * np.pi * (slot + rng.uniform(0.1, 0.9)) / n
            r = rng.uniform(*distance_range)
            c = r * np.array([math.cos(az), math.sin(az)])
            if kind == "pillar":
                half = rng.uniform(0.15, 0.35, 2)
                top = room_hi[2]
            else:
                half = rng.uniform(0.2, 0.6, 2)
                top = room_lo[2] + rng.uniform(0.4, 1.5)
            lo = np.array([c[0] - half[0], c[1] - half[1], room_lo[2]])
            hi = np.array([c[0] + half[0], c[1] + half[1], top])
            if np.any(lo[:2] < room_lo[:2] + 0.3) or np.any(hi[:2] > room_hi[:2] - 0.3):
                continue
            # keep clear of the rig (cameras sit within ~0.6 m of the origin)
            if np.hypot(*np.clip(0.0, lo[:2], hi[:2])) < 1.5:
                continue
            if any(np.all(lo[:2] < h[:2] + 0.2) and np.all(hi[:2] > l[:2] - 0.2) for _, l, h in objects):
                continue
            objects.append((f"{kind}{len(objects)}", lo, hi))
            break
    return objects


def make_scene(rng: np.random.Generator, *, room_lo: ArrayLike = ROOM_LO, room_hi: ArrayLike = ROOM_HI,
               objects: Sequence | None = None, n_pillars: int = 3, n_boxes: int = 4,
               distance_range: tuple[float, float] = (2.0, 5.0), texel_size: float = 0.005) -> Scene:
    """Build a textured room with objects in it.

    Parameters
    ----------
    rng : random generator (layout and textures).
    room_lo, room_hi : (3,) opposite corners of the room, world frame, m. The default room is
        12 m x 10 m x 4 m with the floor 1.6 m below the rig centre.
    objects : None to place ``n_pillars`` full-height pillars and ``n_boxes`` boxes at random, or a
        sequence of ``(lo, hi)`` pairs ((3,) corners, m) -- or ``(name, lo, hi)`` -- of the objects.
    n_pillars, n_boxes : numbers of random objects.
    distance_range : range (m) of the horizontal distance of a random object's centre from the rig.
    texel_size : texel size of every texture, m.

    Returns
    -------
    Scene
    """
    room_lo = check_shape(room_lo, "3", "room_lo")
    room_hi = check_shape(room_hi, "3", "room_hi")
    if not np.all(room_hi > room_lo):
        raise ParameterError(f"scene: room_hi must exceed room_lo on every axis, got {room_lo} and {room_hi}")
    if not texel_size > 0:
        raise ParameterError(f"scene: texel_size must be > 0 m, got {texel_size}")
    if objects is None:
        objs = _place_objects(rng, room_lo, room_hi, n_pillars, n_boxes, distance_range)
    else:
        objs = []
        for i, ob in enumerate(objects):
            name, lo, hi = ob if len(ob) == 3 else (f"object{i + 1}", *ob)
            lo, hi = check_shape(lo, "3", f"objects[{i}] lo"), check_shape(hi, "3", f"objects[{i}] hi")
            if not np.all(hi > lo):
                raise ParameterError(f"scene: object {name} must have hi > lo on every axis, got {lo} and {hi}")
            objs.append((str(name), lo, hi))
    names = ("room",) + tuple(o[0] for o in objs)
    box_lo = np.array([room_lo] + [o[1] for o in objs], dtype=float)
    box_hi = np.array([room_hi] + [o[2] for o in objs], dtype=float)

    textures, shapes, f_surf, f_uv = [], [], [], []
    for s in range(6 * len(names)):
        b, k, side, ua, va = (int(v) for v in Scene.surface_axes(s))
        ext = box_hi[b] - box_lo[b]
        plane = box_hi[b, k] if side else box_lo[b, k]
        # an object's face flush with a face of the room (bottom on the floor, top at the ceiling)
        # can never be seen: give it no features
        hidden = b > 0 and k == 2 and (np.isclose(plane, room_lo[2]) or np.isclose(plane, room_hi[2]))
        img, corners = _draw_texture(rng, (ext[ua], ext[va]), texel_size, features=not hidden)
        textures.append(img.reshape(-1, 3))
        shapes.append(img.shape[:2])
        if len(corners):
            f_surf.append(np.full(len(corners), s))
            f_uv.append(corners)
    atlas = np.concatenate(textures, axis=0)
    tex_shape = np.array(shapes, dtype=np.int64)
    tex_offset = np.concatenate([[0], np.cumsum(tex_shape[:, 0] * tex_shape[:, 1])[:-1]]).astype(np.int64)
    f_surf = np.concatenate(f_surf) if f_surf else np.zeros(0, int)
    f_uv = np.concatenate(f_uv) if f_uv else np.zeros((0, 2))

    scene = Scene(box_lo=box_lo, box_hi=box_hi, box_names=names, texel_size=float(texel_size), atlas=atlas,
                  tex_offset=tex_offset, tex_shape=tex_shape, feature_surface=f_surf, feature_uv=f_uv)
    # drop candidates inside or on another box (a room face under a pillar, a face against another)
    p = scene.surface_point(f_surf, f_uv)
    own = f_surf // 6
    inside = np.zeros(len(p), bool)
    for b in range(1, len(names)):
        inside |= (own != b) & np.all((p >= box_lo[b] - 1e-6) & (p <= box_hi[b] + 1e-6), axis=-1)
    return dataclasses.replace(scene, feature_surface=f_surf[~inside], feature_uv=f_uv[~inside])


# ---------------------------------------------------------------------------------------------
# rigs
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SyntheticRig:
    """Named catadioptric cameras and their poses in the rig frame.

    Attributes
    ----------
    names : (N,) camera names.
    T_rig_cam : (N, 4, 4) poses: ``p_rig = transform(T_rig_cam[i], p_cam)``, where the camera frame
        is camera i's *mirror* frame (origin at the mirror focus F_i, the camera centre; +z along the
        mirror axis, i.e. up for an upright camera). Rotation-free rigs have identity rotations.
    models : (N,) camera models, each in its mirror frame (lengths in m).

    Examples
    --------
    >>> rig = SyntheticRig.horizontal_square(0.5, 0.4)
    >>> rig.centres.tolist()
    [[0.5, 0.4, 0.0], [-0.5, 0.4, 0.0], [-0.5, -0.4, 0.0], [0.5, -0.4, 0.0]]
    >>> bool(np.allclose(rig.with_tilt("b", 0.01).R_rig_cam[0], np.eye(3)))
    True
    """

    names: tuple[str, ...]
    T_rig_cam: NDArray
    models: tuple[HyperbolicCamera, ...]

    def __post_init__(self):
        names = tuple(str(n) for n in self.names)
        T = check_shape(self.T_rig_cam, "N,4,4", "T_rig_cam").copy()
        models = tuple(self.models)
        if not (len(names) == T.shape[0] == len(models)):
            raise ParameterError(f"rig: names, T_rig_cam and models must have one entry per camera, "
                                 f"got {len(names)}, {T.shape[0]} and {len(models)}")
        if len(set(names)) != len(names):
            raise ParameterError(f"rig: camera names must be unique, got {names}")
        R = T[:, :3, :3]
        if not np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-9) or not np.allclose(np.linalg.det(R), 1.0):
            raise ParameterError("rig: the rotations of T_rig_cam must be proper rotations")
        T.setflags(write=False)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "T_rig_cam", T)
        object.__setattr__(self, "models", models)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of camera ``name``."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ParameterError(f"rig: no camera {name!r}; cameras are {', '.join(self.names)}") from None

    @property
    def centres(self) -> NDArray:
        """(N, 3) camera centres (mirror foci F_i) in the rig frame, m."""
        return self.T_rig_cam[:, :3, 3].copy()

    @property
    def R_rig_cam(self) -> NDArray:
        """(N, 3, 3) rotations from each mirror frame to the rig frame."""
        return self.T_rig_cam[:, :3, :3].copy()

    # ---- constructors -------------------------------------------------------------------------
    @classmethod
    def from_layout(cls, layout, model=None) -> "SyntheticRig":
        """The cameras of a :class:`~panocal.rigs.layout.RigLayout` at its centres, identity rotations;
        ``model`` as in :meth:`from_centres`. (The rig layout, a file format, knows nothing of the
        synthetic world: the world reads the layout.)"""
        return cls.from_centres(layout.names, layout.centres, model)

    @classmethod
    def from_centres(cls, names: Sequence[str], centres: ArrayLike, model=None, R=None) -> "SyntheticRig":
        """A rig of cameras at ``centres`` (N, 3), m, in the rig frame.

        Parameters
        ----------
        names : (N,) camera names.
        centres : (N, 3) mirror foci, rig frame, m.
        model : None for :func:`~panocal.synth.camera.default_camera`, one model for every camera,
            or a sequence of N models.
        R : None for identity rotations (a rotation-free rig), (N, 3, 3) rotations ``R_rig_cam``, or a
            mapping ``name -> (3, 3)`` for the cameras to rotate (e.g. a small tilt).
        """
        names = tuple(names)
        C = check_shape(centres, "N,3", "centres")
        n = len(names)
        if model is None:
            model = default_camera()
        models = tuple(model) if isinstance(model, Sequence) else (model,) * n
        Rs = np.tile(np.eye(3), (n, 1, 1))
        if isinstance(R, Mapping):
            for name, Ri in R.items():
                if name not in names:
                    raise ParameterError(f"rig: R names camera {name!r}, but cameras are {', '.join(names)}")
                Rs[names.index(name)] = check_shape(Ri, "3,3", f"R[{name!r}]")
        elif R is not None:
            Rs = check_shape(R, "N,3,3", "R")
        return cls(names, T_from_R_t(Rs, C), models)

    @classmethod
    def vertical_square(cls, tx: float = 0.3, ty: float = 0.3, tz: float = 0.3, model=None, R=None) -> "SyntheticRig":
        """The paper's four cameras (docs/maths.md §4): Ca=(tx,ty,tz), Cb=(tx,ty,-tz), Cc=(-tx,-ty,tz), Cd=(-tx,-ty,-tz), m.

        The default rig. ``model`` and ``R`` as in :meth:`from_centres`.
        """
        C = [(tx, ty, tz), (tx, ty, -tz), (-tx, -ty, tz), (-tx, -ty, -tz)]
        return cls.from_centres(("a", "b", "c", "d"), C, model, R)

    @classmethod
    def horizontal_square(cls, tx: float = 0.3, ty: float = 0.3, model=None, R=None) -> "SyntheticRig":
        """Four cameras in the plane z = 0 (docs/maths.md §5): Ca=(tx,ty,0), Cb=(-tx,ty,0), Cc=(-tx,-ty,0), Cd=(tx,-ty,0), m."""
        C = [(tx, ty, 0.0), (-tx, ty, 0.0), (-tx, -ty, 0.0), (tx, -ty, 0.0)]
        return cls.from_centres(("a", "b", "c", "d"), C, model, R)

    @classmethod
    def box(cls, tx: float = 0.3, ty: float = 0.3, tz: float = 0.3, model=None, R=None) -> "SyntheticRig":
        """Eight cameras at the corners of a box (docs/maths.md §5, §6), m.

        a..d form the horizontal square at z = +tz (in :meth:`horizontal_square` order), e..h the
        same square below at z = -tz.
        """
        sq = [(tx, ty), (-tx, ty), (-tx, -ty), (tx, -ty)]
        C = [(x, y, tz) for x, y in sq] + [(x, y, -tz) for x, y in sq]
        return cls.from_centres(tuple("abcdefgh"), C, model, R)

    # ---- variants -----------------------------------------------------------------------------
    def with_tilt(self, name: str, angle_rad: float, axis: ArrayLike = (1.0, 0.0, 0.0)) -> "SyntheticRig":
        """A copy with camera ``name`` rotated by ``angle_rad`` about ``axis`` (rig frame) through its centre.

        The new rotation is ``R(axis, angle) @ R_rig_cam``; the centre and the other cameras are unchanged.
        """
        i = self.index(name)
        axis = check_shape(axis, "3", "axis")
        norm = np.linalg.norm(axis)
        if not norm > 0:
            raise ParameterError(f"rig: tilt axis must be non-zero, got {axis}")
        T = np.array(self.T_rig_cam)
        T[i, :3, :3] = Rotation.from_rotvec(axis / norm * angle_rad).as_matrix() @ T[i, :3, :3]
        return SyntheticRig(self.names, T, self.models)

    def with_models(self, model) -> "SyntheticRig":
        """A copy with other camera models: one for every camera, or a sequence of N."""
        models = tuple(model) if isinstance(model, Sequence) else (model,) * len(self)
        return SyntheticRig(self.names, self.T_rig_cam, models)


# ---------------------------------------------------------------------------------------------
# ground truth
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Observations:
    """What every camera of a rig sees of a set of world points.

    Attributes
    ----------
    names : (C,) camera names, in the rig's order.
    points : (N, 3) the true points, world (= rig) frame, m.
    q : (C, N, 2) pixels (model.project of the point in the camera's mirror frame); NaN where not seen.
    v_rig : (C, N, 3) unit rays from each camera centre F_i towards the point, rig frame; NaN where not seen.
    v_cam : (C, N, 3) the same rays in each camera's mirror frame; NaN where not seen.
    in_view : (C, N) bool, the model can see the point (docs/maths.md §1 visibility), ignoring the scene.
    occluded : (C, N) bool, the scene hides the point from the camera centre.
    """

    names: tuple[str, ...]
    points: NDArray
    q: NDArray
    v_rig: NDArray
    v_cam: NDArray
    in_view: NDArray
    occluded: NDArray

    @property
    def visible(self) -> NDArray:
        """(C, N) bool, the point is seen: in view and not occluded."""
        return self.in_view & ~self.occluded

    @property
    def n_views(self) -> NDArray:
        """(N,) int, number of cameras seeing each point."""
        return self.visible.sum(axis=0)

    def pixels(self, name: str) -> NDArray:
        """(N, 2) pixels of camera ``name``, NaN where not seen."""
        return self.q[self.names.index(name)]

    def rays(self, name: str) -> NDArray:
        """(N, 3) unit rays of camera ``name`` in the rig frame, NaN where not seen."""
        return self.v_rig[self.names.index(name)]


def observe(scene: Scene, rig: SyntheticRig, points_world: ArrayLike, *, eps: float = 1e-6) -> Observations:
    """Project world points into every camera of a rig, with occlusion by the scene.

    Parameters
    ----------
    scene : the scene that may hide the points.
    rig : the cameras.
    points_world : (N, 3) points, world (= rig) frame, m.
    eps : a point counts as occluded when the ray from F_i towards it hits the scene nearer than
        ``|X - F_i| - eps`` (m, plus 1e-9 relative).

    Returns
    -------
    Observations
    """
    P = check_shape(points_world, "N,3", "points_world")
    C, N = len(rig), P.shape[0]
    q = np.full((C, N, 2), np.nan)
    v_rig = np.full((C, N, 3), np.nan)
    v_cam = np.full((C, N, 3), np.nan)
    in_view = np.zeros((C, N), bool)
    occluded = np.zeros((C, N), bool)
    for i, (T, model) in enumerate(zip(rig.T_rig_cam, rig.models)):
        qi = model.project(transform(invert_T(T), P))
        in_view[i] = np.all(np.isfinite(qi), axis=-1)
        F = T[:3, 3]
        v = P - F
        dist = np.linalg.norm(v, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = v / dist[:, None]
        t, _, _ = scene.intersect(F, u)
        occluded[i] = t < dist - eps - 1e-9 * dist
        seen = in_view[i] & ~occluded[i]
        q[i, seen] = qi[seen]
        v_rig[i, seen] = u[seen]
        v_cam[i, seen] = u[seen] @ T[:3, :3]
    return Observations(rig.names, P.copy(), q, v_rig, v_cam, in_view, occluded)


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
def _model_size(model) -> tuple[int, int]:
    """(width, height) px of the image a model's principal point is centred in."""
    return int(round(2 * model.cx + 1)), int(round(2 * model.cy + 1))


def render_rig(scene: Scene, rig: SyntheticRig, *, rng: np.random.Generator, width: int | None = None,
               height: int | None = None, effects: ImageEffects = ImageEffects(dtype="uint8"), channels: int = 3,
               supersample: int = 2, workers: int | None = None) -> dict[str, NDArray]:
    """Ray-trace every camera's catadioptric image of the scene.

    Each pixel's ray comes from ``model.rays`` in the camera's mirror frame and is moved to the world
    with ``T_rig_cam``; :meth:`Scene.shade` gives its radiance; :func:`~panocal.synth.render.render_mirror_image`
    adds antialiasing and the image defects of ``effects``.

    Parameters
    ----------
    scene : the scene.
    rig : the cameras.
    rng : random generator; each camera draws its noise from its own child (``rng.spawn``), so the
        images do not depend on ``workers``.
    width, height : image size, px; None takes ``2 c + 1`` from each model's principal point.
    effects : image defects (``ImageEffects.ideal()`` for none).
    channels : 3 for linear RGB, 1 for grey (the mean of R, G and B).
    supersample : samples per pixel side where the image has edges.
    workers : threads rendering cameras in parallel; None for min(cameras, CPUs).

    Returns
    -------
    dict camera name -> (height, width, 3) or (height, width) image of ``effects.dtype``.
    """
    if channels not in (1, 3):
        raise ParameterError(f"render_rig: channels must be 1 or 3, got {channels}")
    rngs = rng.spawn(len(rig))

    def one(i: int) -> NDArray:
        T, model = rig.T_rig_cam[i], rig.models[i]
        w0, h0 = _model_size(model)
        w, h = width or w0, height or h0

        def shade(o, d):
            rad = scene.shade(transform(T, o), rotate(T, d))
            return rad if channels == 3 else rad.mean(axis=-1)

        return render_mirror_image(model, w, h, shade, rng=rngs[i], effects=effects, supersample=supersample,
                                   channels=3 if channels == 3 else None)

    workers = workers or min(len(rig), os.cpu_count() or 1)
    if workers > 1:
        with ThreadPoolExecutor(max_workers=workers) as ex:
            images = list(ex.map(one, range(len(rig))))
    else:
        images = [one(i) for i in range(len(rig))]
    return dict(zip(rig.names, images))


# ---------------------------------------------------------------------------------------------
# a complete synthetic world
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class World:
    """A scene, a rig in it, the rig's images and ground truth (see :func:`make_world`).

    Attributes
    ----------
    seed : the seed it was made from.
    scene : the scene.
    rig : the cameras.
    images : camera name -> (H, W, 3) or (H, W) image.
    points : (N, 3) ground-truth points at texture corners, world frame, m.
    observations : what each camera sees of ``points``.
    """

    seed: int
    scene: Scene
    rig: SyntheticRig
    images: dict[str, NDArray]
    points: NDArray
    observations: Observations


def make_world(seed: int = 0, rig: SyntheticRig | None = None, n_points: int = 500,
               size: tuple[int, int] = (640, 640), *, scene: Scene | None = None, min_views: int = 2,
               effects: ImageEffects = ImageEffects(dtype="uint8"), channels: int = 3,
               supersample: int = 2) -> World:
    """A synthetic world: the default scene, a rig, its rendered images and ground-truth points.

    Parameters
    ----------
    seed : seed of everything random; ``scene`` defaults to ``Scene.default(seed)``.
    rig : the cameras; None for ``SyntheticRig.vertical_square`` with ``default_camera(*size)``.
    n_points : number of ground-truth points (texture corners).
    size : (width, height) of the images, px (it should match the rig's models).
    scene : a scene to use instead of the default one.
    min_views : keep only points seen by at least this many cameras (0 keeps any).
    effects, channels, supersample : as in :func:`render_rig`.

    Returns
    -------
    World
    """
    rng = np.random.default_rng(seed)
    if scene is None:
        scene = make_scene(rng)
    rng_points, rng_render = rng.spawn(2)
    if rig is None:
        rig = SyntheticRig.vertical_square(model=default_camera(*size))
    # draw a surplus of candidates and keep the first n_points seen often enough
    order = rng_points.permutation(scene.feature_uv.shape[0])
    cand = scene.surface_point(scene.feature_surface[order], scene.feature_uv[order])
    obs = observe(scene, rig, cand)
    keep = np.flatnonzero(obs.n_views >= min_views)
    if keep.size < n_points:
        raise ParameterError(f"make_world: only {keep.size} feature points are seen by >= {min_views} cameras, "
                             f"asked for {n_points}")
    points = cand[keep[:n_points]]
    observations = observe(scene, rig, points)
    images = render_rig(scene, rig, rng=rng_render, width=size[0], height=size[1], effects=effects,
                        channels=channels, supersample=supersample)
    return World(seed=seed, scene=scene, rig=rig, images=images, points=points, observations=observations)
