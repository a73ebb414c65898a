"""Rig calibration: where every camera sits in the rig, from boards seen by several cameras at once.

Input: the calibrated camera models (one per camera, each in its mirror frame) and synchronised
captures, each a mapping camera name -> board :class:`~panocal.calibration.result.Detection`.

1. Every detection gives the board's pose in that camera (:func:`~panocal.calibration.start.pose_from_rays`).
2. Cameras are chained through the sets they share: the graph's edges are the cameras seeing the
   same board at once, relative poses are averaged over the shared sets, and a maximum spanning
   tree (most shared sets first) from the reference camera places every connected camera. Cameras
   that share no set with the rest are reported by name.
3. Every camera pose (``T_rig_cam``, the reference camera's fixed), every board pose and,
   optionally, every camera's intrinsics (those its family names in ``rig_intrinsics``: a
   hyperbolic camera's f, cx, cy and b/a; a paraboloid's magnification, cx, cy; a unified
   camera's gamma, cx, cy) are refined jointly by the calibration's Levenberg-Marquardt
   (:func:`panocal.calibration.lm.solve`) on the reprojection error, in the single-camera fit's own
   solve loop (:func:`panocal.calibration.lm.fit_rounds`): a robust loss, then the outlier corners
   out, then plain least squares, until nothing changes, and the covariance. A camera's parameters touch only its own corners and a board's only its
   own set's, so the Jacobian is a :class:`~panocal.calibration.lm.BlockJacobian` (the cameras'
   parameters global, a block per set) taken by differences in a few evaluations
   (:func:`panocal.calibration.lm.difference_jacobian`).
4. The 1-sigma uncertainty of every camera's rotation (deg, about the rig axes) and centre (mm),
   from the covariance, relative to the reference camera (the gauge).

With a layout, the result is expressed in the layout's frame (:func:`panocal.rigs.check.align_to_layout`),
so that the poses can be compared with it and the unwarp can derotate by them.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from panocal.calibration import lm
from panocal.calibration.boards import Board, Checkerboard
from panocal.calibration.start import pose_from_rays
from panocal.calibration.result import Detection
from panocal.errors import ParameterError
from panocal.geometry.poses import R_from_rotvec, T_from_R_t, T_from_rt, invert_T, transform
from panocal.rigs.check import fit_layout_frame

__all__ = ["RigCalibResult", "calibrate_rig", "INTRINSICS", "rig_intrinsics"]

#: The intrinsics refined with ``refine_intrinsics`` for a hyperbolic camera: f, cx, cy and the shape
#: b/a (a held). Every family names its own (:func:`rig_intrinsics`).
INTRINSICS = ("f", "cx", "cy", "b")


def rig_intrinsics(model) -> tuple[str, ...]:
    """The parameters of ``model`` a rig calibration refines: its family's ``rig_intrinsics`` (none
    for a model that names none)."""
    return tuple(getattr(type(model), "rig_intrinsics", ()))


@dataclass
class RigCalibResult:
    """A rig calibration.

    Attributes
    ----------
    ok : whether every camera was placed and the fit converged.
    message : one-paragraph summary for the user.
    names : camera names, in the order given.
    T_rig_cam : (N, 4, 4) camera poses (mirror frame -> rig frame), m; NaN for unplaced cameras.
    sigma_rot_deg : (N, 3) 1-sigma of each camera's rotation about the rig's x, y, z axes, degrees.
    sigma_pos_mm : (N, 3) 1-sigma of each camera's centre along x, y, z, mm.
    models : the camera models (refined if ``refine_intrinsics``).
    sigma_intrinsics : per camera, 1-sigma of the refined intrinsics (by name), or empty.
    rms_px : RMS reprojection error over all used corners, px.
    camera_rms_px : per camera RMS, px.
    n_sets : per camera, the number of sets it saw the board in (and that were used).
    unconnected : cameras that share no set with the reference camera's group.
    reference : the camera whose pose fixes the gauge.
    T_rig_board : (S, 4, 4) board poses, rig frame, NaN for unused sets.
    rejected : notes on outlier corners and sets.
    """

    ok: bool
    message: str
    names: tuple[str, ...]
    T_rig_cam: NDArray
    sigma_rot_deg: NDArray
    sigma_pos_mm: NDArray
    models: dict
    sigma_intrinsics: dict = field(default_factory=dict)
    rms_px: float = float("nan")
    camera_rms_px: dict = field(default_factory=dict)
    n_sets: dict = field(default_factory=dict)
    unconnected: list = field(default_factory=list)
    reference: str = ""
    T_rig_board: NDArray | None = None
    rejected: list = field(default_factory=list)
    seconds: float = 0.0

    def __bool__(self) -> bool:
        return self.ok

    def pose(self, name: str) -> NDArray:
        """(4, 4) ``T_rig_cam`` of camera ``name``."""
        return self.T_rig_cam[self.names.index(name)]

    def calibration(self, name: str, base, layout_name: str):
        """Camera ``name``'s calibration file content: ``base`` (its single-camera
        :class:`~panocal.io.Calibration`) with the model as refined here, the intrinsics' 1-sigma
        from here where refined, its pose ``T_rig_cam`` and the rig record (layout, reference
        camera, 1-sigma of the pose, RMS, sets)."""
        i = self.names.index(name)
        return dataclasses.replace(
            base, model=self.models[name], camera_name=name, sigma=dict(base.sigma) | self.sigma_intrinsics.get(name, {}),
            T_rig_cam=self.T_rig_cam[i],
            rig={"layout": layout_name, "reference": self.reference,
                 "sigma_rotation_deg": self.sigma_rot_deg[i].tolist(), "sigma_position_mm": self.sigma_pos_mm[i].tolist(),
                 "rms_px": self.camera_rms_px.get(name), "n_sets": self.n_sets.get(name)})


# ---------------------------------------------------------------------------------------------
# initialisation
# ---------------------------------------------------------------------------------------------
def _mean_rotation(Rs: NDArray) -> NDArray:
    """Chordal L2 mean of rotations (K, 3, 3)."""
    U, _, Vt = np.linalg.svd(Rs.sum(axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    return R


def _single_poses(models, captures, board) -> dict[tuple[int, str], NDArray]:
    """T_cam_board for every (set, camera) detection with a pose."""
    P = board.object_points()
    out = {}
    for s, cap in enumerate(captures):
        for name, det in cap.items():
            if name not in models or not det.found or det.n_corners < 6:
                continue
            d = models[name].unproject(det.corners_px)
            rt = pose_from_rays(P[det.ids], d)
            if rt is not None:
                out[(s, name)] = T_from_rt(rt)
    return out


def _board_turn(board: Board) -> NDArray | None:
    """(4, 4) S, the board's half turn about its normal through its centre (board frame), when it
    maps corner k onto corner N-1-k (every rectangular grid); else None."""
    c = board.centre()
    S = np.eye(4)
    S[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    S[:3, 3] = c - S[:3, :3] @ c
    P = board.object_points()
    return S if np.allclose(transform(S, P), P[::-1], atol=1e-9) else None


def _ambiguous(det: Detection, board: Board) -> bool:
    """Whether the detection's ids may be those of the board turned by 180 degrees: a
    checkerboard's always, a ChArUco board's when found as a plain chessboard without markers."""
    return isinstance(board, Checkerboard) or ("without decodable markers" in (det.reason or ""))


def _pose_distance(A: NDArray, B: NDArray, scale_m: float) -> float:
    """A rotation angle (rad) plus a translation over ``scale_m``: a distance between poses."""
    dR = A[:3, :3].T @ B[:3, :3]
    ang = math.acos(float(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return ang + float(np.linalg.norm(A[:3, 3] - B[:3, 3])) / scale_m


def _chain(names, single, reference, captures, board) -> tuple[dict[str, NDArray], list[str], dict]:
    """T_ref_cam of every camera connected to ``reference`` (a maximum spanning tree over the
    number of shared sets that agree), the unconnected cameras, and the (set, camera) detections
    whose ids must be turned by 180 degrees to agree with the rest of their set.

    A symmetric board's ids are known only up to a half turn (:func:`_board_turn`), so every
    relative pose from a shared set comes in two versions; the one most sets agree on wins."""
    S = _board_turn(board)
    scale = max(float(np.ptp(board.object_points()[:, :2], axis=0).max()), 1e-3)
    by_set: dict[int, dict[str, NDArray]] = {}
    for (s, name), T in single.items():
        by_set.setdefault(s, {})[name] = T
    cand: dict[tuple[str, str], list[tuple[int, NDArray]]] = {}
    for s, cams in by_set.items():
        for i in cams:
            for j in cams:
                if i < j:
                    lst = cand.setdefault((i, j), [])
                    lst.append((s, cams[i] @ invert_T(cams[j])))  # T_i_j
                    if S is not None and (_ambiguous(captures[s][i], board) or _ambiguous(captures[s][j], board)):
                        lst.append((s, cams[i] @ S @ invert_T(cams[j])))
    rel = {}
    for (i, j), lst in cand.items():
        best = None
        for _, Tc in lst:  # the candidate most sets agree with (10 degrees, or a tenth of the board)
            agree = {}
            for s, T in lst:
                dist = _pose_distance(Tc, T, scale * 10)
                if dist < math.radians(10) and (s not in agree or dist < agree[s][0]):
                    agree[s] = (dist, T)
            if best is None or len(agree) > len(best):
                best = agree
        Ts = np.array([T for _, T in best.values()])
        T = T_from_R_t(_mean_rotation(Ts[:, :3, :3]), np.median(Ts[:, :3, 3], axis=0))
        rel[(i, j)], rel[(j, i)] = (len(Ts), T), (len(Ts), invert_T(T))
    placed = {reference: np.eye(4)}
    while True:  # Prim's algorithm on the agreeing shared-set counts
        best_e = None
        for (i, j), (w, T) in rel.items():
            if i in placed and j not in placed and (best_e is None or w > best_e[0]):
                best_e = (w, i, j, T)
        if best_e is None:
            break
        _, i, j, T = best_e
        placed[j] = placed[i] @ T
    # the turns: within a set, every board pose must agree with its anchor's (a detection that is
    # not ambiguous if there is one, else the one with most corners)
    turned = {}
    if S is not None:
        for s, cams in by_set.items():
            cams = {n: T for n, T in cams.items() if n in placed}
            if len(cams) < 2:
                continue
            anchor = max(cams, key=lambda n: (not _ambiguous(captures[s][n], board), captures[s][n].n_corners))
            B0 = placed[anchor] @ cams[anchor]
            for n, T in cams.items():
                if n == anchor or not _ambiguous(captures[s][n], board):
                    continue
                B, Bt = placed[n] @ T, placed[n] @ T @ S
                if _pose_distance(B0, Bt, scale * 10) < _pose_distance(B0, B, scale * 10):
                    turned[(s, n)] = True
    return placed, [n for n in names if n not in placed], turned


# ---------------------------------------------------------------------------------------------
# the problem
# ---------------------------------------------------------------------------------------------
class _Problem:
    """Parameters: per non-reference camera (rotvec delta on its initial rotation, centre delta),
    then per camera the intrinsics' deltas (optional): the global unknowns; then per set the
    board's (rotvec delta, centre delta): a block of 6 per set."""

    def __init__(self, names, models, captures, board, T0_cam: dict, T0_board: dict, reference, intrinsics: bool,
                 inliers: dict | None = None, x_int: NDArray | None = None):
        self._args = (names, models, captures, board, reference, intrinsics)
        self.inliers = inliers
        #: notes on the sets' outlier corners (set by :meth:`restricted`)
        self.rejected: list[str] = []
        self.names = [n for n in names if n in T0_cam]
        self.models = models
        self.reference = reference
        self.free_cams = [n for n in self.names if n != reference]
        self.sets = sorted(T0_board)
        self.T0_cam, self.T0_board = T0_cam, T0_board
        self.intrinsics = intrinsics
        P = board.object_points()
        rows_q, rows_P, rows_c, rows_s, keys = [], [], [], [], []
        for s in self.sets:
            for name, det in captures[s].items():
                if name not in T0_cam or not det.found or det.n_corners < 6:
                    continue
                sel = inliers.get((s, name), np.ones(det.n_corners, bool)) if inliers else np.ones(det.n_corners, bool)
                if sel.sum() < 4:
                    continue
                rows_q.append(det.corners_px[sel])
                rows_P.append(P[det.ids[sel]])
                rows_c.append(np.full(int(sel.sum()), self.names.index(name)))
                rows_s.append(np.full(int(sel.sum()), self.sets.index(s)))
                keys.append((s, name))
        self.q = np.concatenate(rows_q)
        self.P = np.concatenate(rows_P)
        self.cam = np.concatenate(rows_c)
        self.set = np.concatenate(rows_s)
        self.keys = keys
        self.n_cam_par = 6 * len(self.free_cams)
        self.n_set_par = 6 * len(self.sets)
        # each camera's refined intrinsics (its family's), and where they start in x
        self.int_names = [rig_intrinsics(models[n]) if intrinsics else () for n in self.names]
        self.int_offset = list(self.n_cam_par
                               + np.concatenate([[0], np.cumsum([len(t) for t in self.int_names])]).astype(int))
        self.n_glob = int(self.int_offset[-1])
        self.n = self.n_glob + self.n_set_par
        # each camera's global columns (its pose, then its intrinsics; -1 pads), for the Jacobian
        own = []
        for i, n in enumerate(self.names):
            cols = list(range(6 * self.free_cams.index(n), 6 * self.free_cams.index(n) + 6)) if n != reference else []
            own.append(cols + list(range(self.int_offset[i], self.int_offset[i + 1])))
        width = max((len(c) for c in own), default=0)
        self.owner_columns = np.array([c + [-1] * (width - len(c)) for c in own], dtype=int).reshape(len(own), width)
        self._last: tuple[bytes, NDArray] | None = None
        self.scale_int = [self._int_scale(models[n], self.int_names[i]) for i, n in enumerate(self.names)]
        #: the start: the poses at T0 (zero deltas) and the intrinsics' deltas ``x_int`` (zero by default)
        self.x0 = np.zeros(self.n)
        if x_int is not None:
            self.x0[self.n_cam_par:self.n_glob] = x_int

    @staticmethod
    def _int_scale(model, names) -> NDArray:
        """Units of ~each parameter's sensitivity: 1 px for the principal point, 1e-3 of the value otherwise."""
        return np.array([1.0 if n in ("cx", "cy") else abs(float(getattr(model, n))) * 1e-3 or 1e-3 for n in names])

    def _poses(self, x):
        T_cam = []
        for n in self.names:
            T = np.array(self.T0_cam[n])
            if n != self.reference:
                k = 6 * self.free_cams.index(n)
                T[:3, :3] = R_from_rotvec(x[k:k + 3]) @ T[:3, :3]
                T[:3, 3] = T[:3, 3] + x[k + 3:k + 6]
            T_cam.append(T)
        xs = x[self.n_glob:self.n_glob + self.n_set_par].reshape(-1, 6)
        R0 = np.array([self.T0_board[s][:3, :3] for s in self.sets])
        t0 = np.array([self.T0_board[s][:3, 3] for s in self.sets])
        Rb = R_from_rotvec(xs[:, :3]) @ R0
        return np.array(T_cam), T_from_R_t(Rb, t0 + xs[:, 3:])

    def model_of(self, x, i: int):
        m = self.models[self.names[i]]
        names = self.int_names[i]
        if not names:
            return m
        k = self.int_offset[i]
        d = x[k:k + len(names)] * self.scale_int[i]
        return dataclasses.replace(m, **{n: float(getattr(m, n)) + float(dn) for n, dn in zip(names, d)})

    def pose_dicts(self, x) -> tuple[dict, dict]:
        """The current poses as the (T_rig_cam, T_rig_board) dicts a new problem starts from."""
        T_cam, T_board = self._poses(x)
        return dict(zip(self.names, T_cam)), dict(zip(self.sets, T_board))

    def project(self, x) -> NDArray:
        T_cam, T_board = self._poses(x)
        T_cam_rig = invert_T(T_cam)
        out = np.full((len(self.q), 2), np.nan)
        p_rig = transform(T_board[self.set], self.P)
        for i in range(len(self.names)):
            sel = self.cam == i
            p_cam = transform(T_cam_rig[i], p_rig[sel])
            out[sel] = self.model_of(x, i).project(p_cam, check=False)
        return out

    def residuals(self, x) -> NDArray:
        key = np.asarray(x, dtype=float).tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        r = self.project(x) - self.q
        r = np.where(np.isfinite(r), r, 1e3).ravel()
        self._last = (key, r)
        return r

    def jacobian(self, x) -> lm.BlockJacobian:
        """The residuals' Jacobian by forward differences (scipy's step: sqrt(eps) max(1, |x|))."""
        return lm.difference_jacobian(self.residuals, x, self.residuals(x), n_i=self.n_glob,
                                      n_blocks=len(self.sets), b=6, row_block=np.repeat(self.set, 2),
                                      row_owner=np.repeat(self.cam, 2), owner_columns=self.owner_columns,
                                      step=1.49e-8 * np.maximum(1.0, np.abs(x)))

    def solve(self, x0, loss: str):
        return lm.solve(self.residuals, self.jacobian, x0, loss=loss, f_scale=1.0)

    # ---- the rounds of lm.fit_rounds: every corner judged again, the problem rebuilt on the inliers ----
    def _again(self, x, inliers: dict | None) -> "_Problem":
        """This problem at the estimate ``x`` (its poses as the new start, its intrinsics' deltas
        kept), on the corners ``inliers`` ((set, camera) -> (n_corners,) bool; None: all)."""
        names, models, captures, board, reference, intrinsics = self._args
        T_c, T_b = self.pose_dicts(x)
        return _Problem(names, models, captures, board, T_c, T_b, reference, intrinsics, inliers,
                        x_int=x[self.n_cam_par:self.n_glob])

    def all_residuals(self, x) -> NDArray:
        """(N, 2) px: every detected corner of every set (also those left out) at ``x``."""
        self._all = self._again(x, None)
        return self._all.project(self._all.x0) - self._all.q

    def restricted(self, x, inlier: NDArray, threshold: float):
        full = self._all
        inliers, start = {}, 0
        for (s, name) in full.keys:
            n_k = int(((full.set == full.sets.index(s)) & (full.cam == full.names.index(name))).sum())
            inliers[(s, name)] = inlier[start:start + n_k]
            start += n_k
        before = self.inliers or {}
        changed = any(not np.array_equal(ok, before.get(key, np.ones(len(ok), bool))) for key, ok in inliers.items())
        self.rejected = [f"set {s} camera {name}: {int((~ok).sum())} corner(s) above {threshold:.2f} px"
                         for (s, name), ok in inliers.items() if not ok.all()]
        prob = self._again(x, inliers)
        prob.rejected = self.rejected
        return prob, prob.x0, changed


def calibrate_rig(models: Mapping[str, object], captures: Sequence[Mapping[str, Detection]], board: Board, *,
                  reference: str | None = None, refine_intrinsics: bool = False, layout=None,
                  outlier_px: float | None = None, names: Sequence[str] | None = None) -> RigCalibResult:
    """Calibrate a rig: every camera's pose ``T_rig_cam`` from synchronised board captures.

    Parameters
    ----------
    models : camera name -> calibrated model (mirror frame, metres).
    captures : one mapping per synchronised set: camera name -> board detection in that camera's
        image (cameras that did not see the board may be left out).
    board : the board.
    reference : the camera that fixes the gauge (default: the one seeing the board most often);
        without a layout its frame is the rig frame.
    refine_intrinsics : also refine every camera's intrinsics, those its family names in
        ``rig_intrinsics`` (hyperbolic: f, cx, cy and b/a; paraboloid: magnification, cx, cy, as h
        enters the images only through gamma = magnification h; unified: gamma, cx, cy).
    layout : a :class:`~panocal.rigs.layout.RigLayout`: express the result in its frame.
    outlier_px : corners farther than this from their projection after the robust round are
        dropped (default max(1 px, 5 sigma)).
    names : the cameras, in order (default the keys of ``models``).

    Returns
    -------
    :class:`RigCalibResult` (falsy when a camera could not be placed or the fit failed).
    """
    t0 = time.perf_counter()
    names = tuple(names or models)
    for n in names:
        if n not in models:
            raise ParameterError(f"rig calibration: no camera model for {n!r}")
    unknown = sorted({n for cap in captures for n in cap} - set(names))
    if unknown:
        raise ParameterError(f"rig calibration: captures name camera(s) {', '.join(unknown)} that have no "
                             f"model (cameras: {', '.join(names)})")
    single = _single_poses(models, captures, board)
    counts = {n: sum(1 for (s, m) in single if m == n) for n in names}
    if reference is None:
        reference = max(names, key=lambda n: counts[n])
    elif reference not in names:
        raise ParameterError(f"rig calibration: reference camera {reference!r} is not one of {', '.join(names)}")
    nan_T = np.full((len(names), 4, 4), np.nan)
    nan3 = np.full((len(names), 3), np.nan)

    def failed(msg, unconnected=()):
        return RigCalibResult(False, msg, names, nan_T, nan3, nan3, dict(models), unconnected=list(unconnected),
                              reference=reference, n_sets=counts, seconds=time.perf_counter() - t0)

    if counts[reference] == 0:
        return failed(f"the reference camera {reference} sees no board")
    T_ref_cam, unconnected, turned = _chain(names, single, reference, captures, board)
    if turned:  # ids of a symmetric board turned to agree with the other cameras of their set
        S = _board_turn(board)
        n_all = len(board.object_points())
        captures = [dict(cap) for cap in captures]
        for (s, n) in turned:
            det = captures[s][n]
            captures[s][n] = dataclasses.replace(det, ids=n_all - 1 - det.ids)
            single[(s, n)] = single[(s, n)] @ S
    if len(T_ref_cam) < 2:
        return failed("no two cameras saw the board at the same time: a rig calibration needs sets in which "
                      "two or more cameras see the board", unconnected)
    # board poses: from the camera that sees most corners of it in the set
    T0_board = {}
    for s, cap in enumerate(captures):
        best = None
        for name, det in cap.items():
            if (s, name) in single and name in T_ref_cam and (best is None or det.n_corners > best[0]):
                best = (det.n_corners, name)
        if best is not None:
            T0_board[s] = T_ref_cam[best[1]] @ single[(s, best[1])]
    prob = _Problem(names, models, captures, board, T_ref_cam, T0_board, reference, refine_intrinsics)
    # the calibration's one solve loop: robust round, outliers out, plain rounds, covariance
    out = lm.fit_rounds(prob, prob.x0, loss="soft_l1", outlier_px=outlier_px)
    prob, x, res, r, cov = out.problem, out.x, out.solution, out.residuals, out.covariance
    rejected = prob.rejected
    T_cam, T_board = prob._poses(x)
    T_rig_cam = nan_T.copy()
    sig_rot, sig_pos = nan3.copy(), nan3.copy()
    out_models = dict(models)
    sig_int = {}
    cam_rms = {}
    rr = r.reshape(-1, 2)
    for i, nme in enumerate(prob.names):
        k = names.index(nme)
        T_rig_cam[k] = T_cam[i]
        if nme == reference:
            sig_rot[k] = 0.0
            sig_pos[k] = 0.0
        else:
            c = 6 * prob.free_cams.index(nme)
            d = np.sqrt(np.clip(np.diag(cov)[c:c + 6], 0, None))
            sig_rot[k] = np.degrees(d[:3])
            sig_pos[k] = 1e3 * d[3:]
        if refine_intrinsics:
            out_models[nme] = prob.model_of(x, i)
            c0, c1 = prob.int_offset[i], prob.int_offset[i + 1]
            d = np.sqrt(np.clip(np.diag(cov)[c0:c1], 0, None)) * prob.scale_int[i]
            sig_int[nme] = dict(zip(prob.int_names[i], d.tolist()))
        sel = prob.cam == i
        cam_rms[nme] = float(np.sqrt(np.mean(np.sum(rr[sel] ** 2, axis=1))))
    T_rig_board = np.full((len(captures), 4, 4), np.nan)
    for j, s in enumerate(prob.sets):
        T_rig_board[s] = T_board[j]
    rms = float(np.sqrt(np.mean(np.sum(rr**2, axis=1))))
    if layout is not None:
        placed = [nme for nme in names if nme in T_ref_cam]
        T_layout_ref, _ = fit_layout_frame(layout, {nme: T_rig_cam[names.index(nme)] for nme in placed})
        T_rig_cam = np.where(np.isfinite(T_rig_cam), T_layout_ref @ T_rig_cam, np.nan)
        T_rig_board = T_layout_ref @ T_rig_board
        # the sigmas rotate with the frame (axis-wise values; a small rotation keeps them)
    ok = bool(res.success and not unconnected and np.isfinite(rms))
    frame = f"the layout {layout.name}'s frame" if layout is not None else f"camera {reference}'s frame"
    msg = (f"{'rig calibrated' if ok else 'rig calibration INCOMPLETE'}: {len(prob.names)} of {len(names)} cameras "
           f"placed from {len(prob.sets)} sets, rms {rms:.3f} px; poses in {frame}, uncertainties relative to "
           f"camera {reference}")
    if unconnected:
        msg += f"; camera(s) sharing no set with the others: {', '.join(unconnected)}"
    if rejected:
        msg += f"; {len(rejected)} detection(s) with outlier corners"
    return RigCalibResult(ok, msg, names, T_rig_cam, sig_rot, sig_pos, out_models, sig_int, rms, cam_rms,
                          {nme: counts[nme] for nme in names}, list(unconnected), reference, T_rig_board, rejected,
                          time.perf_counter() - t0)
