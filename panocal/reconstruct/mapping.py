"""A moving rig's sets mapped into one model: the rig's path and one point cloud (docs/maths.md §13).

Each set is reconstructed on its own (:func:`panocal.reconstruct.pipeline.reconstruct_set`): metric
points in its rig frame, each with its descriptor and its observations (a ray per camera). The
mapper then

1. **registers every set to its neighbours**: the points of two sets are matched by descriptor
   (mutual nearest neighbours that pass Lowe's ratio test), and a rigid transform (rotation and
   translation, no scale: the rig's baselines make every set metric) is estimated robustly from
   the matched metric points (pycolmap's LO-RANSAC, ``estimate_rigid3d_robust``), then refined by
   weighted least squares on the matches within 3 sigma of each other (each point's 1-sigma from
   its set's triangulation covariance). A set is chained to the previous set that registers
   (within ``window`` sets back), and also matched to its other ``links`` predecessors, each fit
   started from the chained poses, so that landmarks run through several sets;
2. **closes loops**: every pair of sets more than ``window`` apart whose chained positions are
   within ``loop_radius_m`` is tried, and kept when it registers;
3. **merges the points**: the matches of every kept registration join the sets' points into
   landmarks (a union-find over (set, point); a landmark that would hold two points of one set
   keeps neither link);
4. **adjusts everything at once**: one bundle adjustment of every set's rig pose and every
   landmark on the panorama observations (pycolmap's bundle adjuster on one rig with a frame per
   set and an equirectangular camera per rig camera, as :mod:`panocal.reconstruct.colmap`), the
   rig's internal geometry (the cameras' centres in the rig frame) held fixed or, with
   ``refine_rig``, refined against its calibration's 1-sigmas; the first set's pose fixes the gauge.

Frames: ``T_world_rig`` (S, 4, 4) maps a set's rig frame to the map's world frame, which is the
first registered set's rig frame; points are in the world frame, metres.
"""

from __future__ import annotations

import io
import math
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from panocal.errors import PanocalError, ParameterError
from panocal.geometry.poses import invert_T, kabsch_rotation, transform
from panocal.io.atomic import atomic_write_bytes
from panocal.io.names import UnsafeNameError, check_name

__all__ = ["MapOptions", "SetPoints", "PairRegistration", "MapResult", "MappingError", "set_points",
           "match_descriptors", "rigid_fit", "register_pair", "build_map", "save_set_points", "load_set_points"]


@dataclass(frozen=True)
class MapOptions:
    """Mapping settings.

    Attributes
    ----------
    ratio : Lowe's ratio test on point descriptors.
    window : how many sets back a set may register to when its predecessor does not.
    links : how many earlier sets each set's points are also matched to (started from the chained
        poses), so that landmarks run through several sets; 1: its chain link only.
    min_inliers : matches a registration needs within 3 sigma.
    loop_radius_m : sets within this distance (chained positions) are tried as loop closures.
    max_loops_per_set : loop-closure candidates tried per set, nearest first.
    floor_m : smallest 1-sigma (m) of a point in a registration (the descriptor match's own noise).
    bundle : run the final bundle adjustment (else the chained and loop-averaged poses).
    loss_px : scale of the bundle adjustment's robust loss (Cauchy), panorama px.
    noise_px : the observations' noise (panorama px, 1-sigma per direction) for the points'
        uncertainty; None estimates it from the adjustment's residuals (which also hold whatever the
        calibrations get wrong: give the detector's noise when the calibrations' own uncertainty is
        propagated, as ``panocal map`` does with ``--noise-px``).
    refine_rig : also refine the rig's internal geometry (every camera's pose relative to the first)
        in the bundle adjustment, held to the rig calibration's 1-sigmas
        (:mod:`panocal.reconstruct.rig_prior`); needs the calibrations. Off: the rig is held as
        calibrated.
    """

    ratio: float = 0.8
    window: int = 3
    links: int = 5
    min_inliers: int = 12
    loop_radius_m: float = 1.5
    max_loops_per_set: int = 2
    floor_m: float = 0.01
    bundle: bool = True
    loss_px: float = 1.0
    noise_px: float | None = None
    refine_rig: bool = False

    def __post_init__(self):
        for name in ("ratio", "loop_radius_m", "floor_m", "loss_px", "noise_px"):
            v = getattr(self, name)
            if v is None and name == "noise_px":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"map: {name} must be a positive number, got {v!r}")
        if not 0 < self.ratio <= 1:
            raise ParameterError(f"map: ratio must be in (0, 1], got {self.ratio}")
        for name in ("window", "links", "min_inliers", "max_loops_per_set"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= (0 if name == "max_loops_per_set" else 1)):
                raise ParameterError(f"map: {name} must be a positive integer, got {v!r}")


@dataclass(eq=False)
class SetPoints:
    """What one reconstructed set gives the mapper.

    Attributes
    ----------
    set_id : the set's number in its session.
    X : (P, 3) points, the set's rig frame, m.
    sigma_m : (P,) each point's 1-sigma, m.
    desc : (P, 128) float32 unit descriptors.
    colour : (P, 3) uint8 RGB.
    obs_point, obs_cam : (O,) int, the point and the camera (rig order) of every observation.
    obs_ray : (O, 3) the observation's unit ray, rig frame, from its camera's centre.
    centres : (N, 3) the rig's camera centres, rig frame, m.
    pano_width : the panoramas' width, px (their pixels measure the residuals).
    time_s : the set's time, s (its first frame's), or NaN.
    names : the cameras' names, in the order of ``centres`` (``obs_cam`` indexes them): a set may
        lack a camera, and the mapper matches cameras across sets by name.
    """

    set_id: int
    X: NDArray
    sigma_m: NDArray
    desc: NDArray
    colour: NDArray
    obs_point: NDArray
    obs_cam: NDArray
    obs_ray: NDArray
    centres: NDArray
    pano_width: int
    time_s: float = float("nan")
    names: tuple = ()

    def __len__(self) -> int:
        return int(len(self.X))


def _unit_rows(a: NDArray) -> NDArray:
    n = np.linalg.norm(a, axis=1, keepdims=True)
    return np.divide(a, n, out=np.zeros_like(a), where=n > 0)


def set_points(cloud, set_id: int, time_s: float = float("nan")) -> SetPoints:
    """The mapper's view of a :class:`~panocal.reconstruct.pipeline.PointCloud`: its points with
    their descriptors (``PointCloud.descriptors``) and their observations' unit rays
    (``PointCloud.observations()``)."""
    obs = cloud.observations()
    return SetPoints(int(set_id), np.asarray(cloud.X, float), np.asarray(cloud.sigma_m, float),
                     np.asarray(cloud.descriptors, np.float32), np.asarray(cloud.colour, np.uint8),
                     np.asarray(obs.point, int), np.asarray(obs.camera, int), _unit_rows(np.asarray(obs.ray, float)),
                     np.asarray(cloud.centres, float), int(cloud.pano_width), float(time_s), tuple(cloud.names))


def match_descriptors(da: NDArray, db: NDArray, ratio: float = 0.8) -> tuple[NDArray, NDArray]:
    """Mutual nearest neighbours of unit descriptors ``da`` (A, D) and ``db`` (B, D) that pass Lowe's
    ratio test both ways: ``(ia, ib)`` index arrays of equal length."""
    if len(da) < 2 or len(db) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    S = np.asarray(da, np.float32) @ np.asarray(db, np.float32).T  # (A, B) cosines: d² = 2 - 2 S
    rows, cols = np.arange(S.shape[0]), np.arange(S.shape[1])
    # the best and second best by argmax and a masked max (3.5x faster than argpartition on both axes)
    best_b, best_a = S.argmax(axis=1), S.argmax(axis=0)
    first_a, first_b = S[rows, best_b], S[best_a, cols]
    S[rows, best_b] = -np.inf
    second_a = S.max(axis=1)
    S[rows, best_b] = first_a
    S[best_a, cols] = -np.inf
    second_b = S.max(axis=0)

    def dist(s):
        return np.sqrt(np.maximum(2.0 - 2.0 * s, 0.0))

    ok_a = dist(first_a) < ratio * dist(second_a)
    ok_b = dist(first_b) < ratio * dist(second_b)
    ia = np.flatnonzero(ok_a & (best_a[best_b] == rows) & ok_b[best_b])
    return ia, best_b[ia]


def rigid_fit(X_b: NDArray, X_a: NDArray, w: NDArray | None = None) -> NDArray:
    """(4, 4) ``T_a_b`` minimising sum w |X_a - T_a_b X_b|² (weighted Kabsch), for (M, 3) points."""
    X_a, X_b = np.asarray(X_a, float), np.asarray(X_b, float)
    w = np.ones(len(X_a)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    ma, mb = w @ X_a, w @ X_b
    R = kabsch_rotation(((X_b - mb) * w[:, None]).T @ (X_a - ma))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, ma - R @ mb
    return T


@dataclass(eq=False)
class PairRegistration:
    """Set ``b`` registered to set ``a``: ``X_a = T_a_b X_b`` for the matched points ``ia``/``ib``
    (the inliers), their rms distance after the fit (m) and the matches tried."""

    a: int
    b: int
    T_a_b: NDArray
    ia: NDArray
    ib: NDArray
    rms_m: float
    n_matches: int

    @property
    def n_inliers(self) -> int:
        return int(len(self.ia))


def register_pair(A: SetPoints, B: SetPoints, options: MapOptions = MapOptions(), *, ia=None, ib=None,
                  T0: NDArray | None = None) -> PairRegistration | None:
    """Register set ``B`` to set ``A`` (indices into a session's sets are the caller's), or None
    when fewer than ``options.min_inliers`` matches agree."""
    import pycolmap  # heavy: pycolmap, only for mapping

    from panocal.reconstruct.colmap import pose_matrix  # heavy: pycolmap, only for mapping

    if ia is None:
        ia, ib = match_descriptors(A.desc, B.desc, options.ratio)
    n = len(ia)
    if n < max(options.min_inliers, 3):
        return None
    Xa, Xb = A.X[ia], B.X[ib]
    s = np.sqrt(np.maximum(A.sigma_m[ia], options.floor_m) ** 2 + np.maximum(B.sigma_m[ib], options.floor_m) ** 2)
    if T0 is None:
        ransac = pycolmap.RANSACOptions()
        ransac.max_error = float(3.0 * np.median(s))
        ransac.random_seed = 0
        est = pycolmap.estimate_rigid3d_robust(Xb, Xa, ransac)
        if est is None:
            return None
        T = pose_matrix(est["tgt_from_src"] if isinstance(est, dict) else est)
    else:
        T = np.asarray(T0, float)
    inl = np.zeros(n, bool)
    for _ in range(4):  # weighted least squares on the matches within 3 sigma, until they settle
        r = np.linalg.norm(Xa - transform(T, Xb), axis=1)
        new = r < 3.0 * s
        if new.sum() < max(options.min_inliers, 3):
            return None
        if np.array_equal(new, inl):
            break
        inl = new
        T = rigid_fit(Xb[inl], Xa[inl], 1.0 / s[inl] ** 2)
    r = np.linalg.norm(Xa[inl] - transform(T, Xb[inl]), axis=1)
    return PairRegistration(A.set_id, B.set_id, T, ia[inl], ib[inl], float(np.sqrt(np.mean(r**2))), n)


@dataclass(eq=False)
class MapResult:
    """A mapped session.

    Attributes
    ----------
    set_ids : (S,) the sets, in session order.
    T_world_rig : (S, 4, 4) every set's rig pose in the map (world) frame, m; NaN where not registered.
    registered : (S,) bool.
    X : (L, 3) landmarks, world frame, m; colour (L, 3) uint8; n_sets (L,) sets that see each;
        n_obs (L,) observations; rms_px (L,) its panorama residual after the adjustment.
    cov : (L, 3, 3) each landmark's covariance, world frame, m² (:mod:`panocal.reconstruct.map_uncertainty`:
        the pixel noise through the whole adjustment, the sets' poses and, with priors, the cameras'
        calibrations and rig poses); sigma_m : (L,) sqrt of its trace, m.
    pairs : the kept registrations (sequential and loop closures).
    loops : the loop closures among them, as (a, b) set ids.
    reconstruction : the bundle-adjusted ``pycolmap.Reconstruction`` (one rig, a frame per set).
    timings_s, stats : seconds per stage; counts for the report.
    landmark_of, offsets : the landmark (-1: none) of every set's every point, flat: set s's points
        at ``offsets[s]:offsets[s + 1]``.
    """

    set_ids: NDArray
    T_world_rig: NDArray
    registered: NDArray
    X: NDArray
    colour: NDArray
    n_sets: NDArray
    n_obs: NDArray
    rms_px: NDArray
    sigma_m: NDArray
    pairs: list[PairRegistration]
    loops: list[tuple[int, int]]
    reconstruction: object = None
    timings_s: dict = field(default_factory=dict)
    cov: NDArray | None = None
    stats: dict = field(default_factory=dict)
    landmark_of: NDArray | None = None
    offsets: NDArray | None = None

    def __len__(self) -> int:
        return int(len(self.X))

    def path_length_m(self) -> float:
        """Length (m) of the registered sets' path."""
        c = self.T_world_rig[self.registered, :3, 3]
        return float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1))) if len(c) > 1 else 0.0


class MappingError(PanocalError):
    """A session that cannot be mapped; the message says why in one line."""


def _chain(sets: Sequence[SetPoints], options: MapOptions, progress) -> tuple[NDArray, list[PairRegistration]]:
    """Sequential registration: each set to the nearest earlier set (within ``window``) that registers."""
    S = len(sets)
    T = np.full((S, 4, 4), np.nan)
    T[0] = np.eye(4)
    pairs = []
    for s in range(1, S):
        for back in range(1, options.window + 1):
            a = s - back
            if a < 0 or not np.isfinite(T[a]).all():
                continue
            reg = register_pair(sets[a], sets[s], options)
            if reg is not None:
                reg.a, reg.b = a, s
                T[s] = T[a] @ reg.T_a_b
                pairs.append(reg)
                break
        if progress:
            progress("register", s, S - 1)
    return T, pairs


def _links(sets, T, options: MapOptions, done: set) -> list[PairRegistration]:
    """Each registered set matched to its ``links`` nearest earlier registered sets besides its chain
    link, each fit started from the chained poses (no RANSAC)."""
    ok = np.isfinite(T[:, 0, 0])
    found = []
    for s in np.flatnonzero(ok):
        for a in range(max(s - options.links, 0), s):
            if not ok[a] or (a, s) in done:
                continue
            reg = register_pair(sets[a], sets[s], options, T0=invert_T(T[a]) @ T[s])
            if reg is not None:
                reg.a, reg.b = int(a), int(s)
                found.append(reg)
    return found


def _loops(sets, T, options: MapOptions, done: set) -> list[PairRegistration]:
    """Loop closures: pairs more than ``window`` apart whose chained positions are close."""
    ok = np.flatnonzero(np.isfinite(T[:, 0, 0]))
    c = T[ok, :3, 3]
    found = []
    for i, s in enumerate(ok):
        d = np.linalg.norm(c[:i] - c[i], axis=1) if i else np.zeros(0)
        cand = [ok[j] for j in np.argsort(d) if d[j] < options.loop_radius_m and s - ok[j] > options.window]
        for a in cand[:options.max_loops_per_set]:
            if (a, s) in done:
                continue
            # a robust fit from the matches alone (RANSAC), not started from the chained poses
            reg = register_pair(sets[a], sets[s], options)
            if reg is not None:
                reg.a, reg.b = int(a), int(s)
                found.append(reg)
    return found


def _landmarks(sets, pairs) -> tuple[NDArray, NDArray]:
    """Union-find over (set, point) joined by the registrations' matches: (landmark of every
    (set, point) as a flat array with offsets) -> ``(label, offsets)``; a landmark holding two
    points of one set is split back into its points."""
    offsets = np.concatenate([[0], np.cumsum([len(s) for s in sets])]).astype(int)
    parent = np.arange(offsets[-1])

    def find(i):
        root = i
        while parent[root] != root:
            root = parent[root]
        while parent[i] != root:
            parent[i], i = root, parent[i]
        return root

    for reg in pairs:
        for i, j in zip(offsets[reg.a] + reg.ia, offsets[reg.b] + reg.ib):
            ri, rj = find(int(i)), find(int(j))
            if ri != rj:
                parent[max(ri, rj)] = min(ri, rj)
    label = np.array([find(i) for i in range(offsets[-1])])
    set_of = np.repeat(np.arange(len(sets)), np.diff(offsets))
    # a landmark with two points of one set: its points are split apart (each its own landmark)
    key = label * len(sets) + set_of
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    bad_labels = np.unique(label[cnt[inv] > 1])
    bad = np.isin(label, bad_labels)
    label[bad] = np.flatnonzero(bad)
    _, label = np.unique(label, return_inverse=True)
    return label, offsets


def build_map(sets: Sequence[SetPoints], options: MapOptions = MapOptions(), *, priors=None,
              progress: Callable[[str, int, int], None] | None = None) -> MapResult:
    """Map a moving rig's reconstructed sets (in session order) into one model; see the module.
    ``priors``: camera name -> :class:`~panocal.reconstruct.map_uncertainty.CameraPrior`, so that the
    points' uncertainty includes the calibrations' and the rig poses' (else pixel noise and poses)."""
    # heavy: the bundle adjustment brings pycolmap and the COLMAP model code, which the per-set job
    # (it only writes set points, through this module) must not pay for at every worker's start
    from panocal.reconstruct.bundle import adjust

    if len(sets) < 2:
        raise MappingError(f"map: {len(sets)} set(s) with points; a map needs two or more")
    t = {}
    t0 = time.perf_counter()
    T, pairs = _chain(sets, options, progress)
    t["register"] = time.perf_counter() - t0
    ts = time.perf_counter()
    chained = {(p.a, p.b) for p in pairs}
    links = _links(sets, T, options, chained) if options.links > 1 else []
    t["links"] = time.perf_counter() - ts
    ts = time.perf_counter()
    loops = _loops(sets, T, options, chained | {(p.a, p.b) for p in links}) if options.max_loops_per_set else []
    t["loops"] = time.perf_counter() - ts
    ts = time.perf_counter()
    all_pairs = pairs + links + loops
    registered = np.isfinite(T[:, 0, 0])
    label, offsets = _landmarks(sets, all_pairs)
    a = adjust(sets, T, registered, label, offsets, options, fix=0, priors=priors)
    t["bundle"] = time.perf_counter() - ts
    t["total"] = time.perf_counter() - t0
    result = MapResult(np.array([s.set_id for s in sets]), a["T_world_rig"], registered.copy(), a["X"], a["colour"],
                       a["n_sets"], a["n_obs"], a["rms_px"], a["sigma_m"], all_pairs, [(p.a, p.b) for p in loops],
                       a["reconstruction"], t, a["cov"], dict(a["stats"]), a["landmark_of"], offsets)
    result.stats.update({"sets": len(sets), "registered": int(registered.sum()), "sequential": len(pairs),
                         "links": len(links),
                         "loop_closures": len(loops), "landmarks": len(result)})
    return result


# ---- a set's points on disk (the per-set job writes them, the map stage reads them) ----------
_NPZ_FIELDS = ("X", "sigma_m", "desc", "colour", "obs_point", "obs_cam", "obs_ray", "centres", "meta", "names")
#: the largest set the reader accepts (points, observations): far above any real set
MAX_SET_POINTS = 2_000_000


def save_set_points(path, sp: SetPoints) -> None:
    """Write ``sp`` to ``path`` (.npz, plain arrays, no pickles), atomically."""
    buf = io.BytesIO()
    np.savez(buf, X=sp.X, sigma_m=sp.sigma_m, desc=sp.desc, colour=sp.colour, obs_point=sp.obs_point,
             obs_cam=sp.obs_cam, obs_ray=sp.obs_ray, centres=sp.centres,
             meta=np.array([sp.set_id, sp.pano_width, sp.time_s], float),
             names=np.array([str(n) for n in (sp.names or [str(k) for k in range(len(sp.centres))])], dtype=str))
    atomic_write_bytes(path, buf.getvalue())


def load_set_points(path) -> SetPoints:
    """Read a file of :func:`save_set_points`; a damaged or inconsistent file is one
    :class:`MappingError` naming it (pickles are never loaded; every number is checked)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _NPZ_FIELDS if k not in z.files]
            if missing:
                raise MappingError(f"{path}: not a set's map points (missing {', '.join(missing)})")
            a = {k: z[k] for k in _NPZ_FIELDS}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise MappingError(f"{path}: unreadable map points ({type(e).__name__}: {e})") from None
    P, O = len(a["X"]), len(a["obs_point"])
    shapes_ok = (a["X"].shape == (P, 3) and a["sigma_m"].shape == (P,) and a["desc"].shape == (P, 128)
                 and a["colour"].shape == (P, 3) and a["obs_cam"].shape == (O,) and a["obs_ray"].shape == (O, 3)
                 and a["centres"].ndim == 2 and a["centres"].shape[1] == 3 and a["meta"].shape == (3,)
                 and a["names"].shape == (len(a["centres"]),) and a["names"].dtype.kind == "U")
    if not shapes_ok or P > MAX_SET_POINTS or O > 8 * MAX_SET_POINTS:
        raise MappingError(f"{path}: inconsistent map points (shapes {[a[k].shape for k in _NPZ_FIELDS]})")
    floats = [a[k] for k in ("X", "sigma_m", "desc", "obs_ray", "centres")] + [a["meta"][:2]]
    if not all(np.all(np.isfinite(np.asarray(v, float))) for v in floats) or np.any(a["sigma_m"] < 0):
        raise MappingError(f"{path}: map points with non-finite or negative numbers")
    if O and (a["obs_point"].min() < 0 or a["obs_point"].max() >= P or a["obs_cam"].min() < 0
              or a["obs_cam"].max() >= len(a["centres"])):
        raise MappingError(f"{path}: map points whose observations name points or cameras that do not exist")
    try:
        names = tuple(check_name(str(n), "camera", str(path)) for n in a["names"])
    except UnsafeNameError as e:
        raise MappingError(str(e)) from None
    set_id, width, t = a["meta"]
    if not (set_id >= 0 and set_id == int(set_id) and 16 <= width <= 1_000_000 and width == int(width)):
        raise MappingError(f"{path}: map points with a bad set number or panorama width ({set_id}, {width})")
    return SetPoints(int(set_id), a["X"].astype(float), a["sigma_m"].astype(float), a["desc"].astype(np.float32),
                     a["colour"].astype(np.uint8), a["obs_point"].astype(int), a["obs_cam"].astype(int),
                     a["obs_ray"].astype(float), a["centres"].astype(float), int(width), float(t), names)
