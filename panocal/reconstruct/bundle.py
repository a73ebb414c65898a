"""The mapper's bundle adjustment: every set's rig pose and every landmark, the rig held fixed (or,
with ``MapOptions.refine_rig``, refined against its prior: :mod:`panocal.reconstruct.rig_prior`).

The problem is put to pycolmap as COLMAP itself models a camera rig (as
:mod:`panocal.reconstruct.colmap` does for one set): one rig whose sensors are the rig's cameras
(their offsets from the reference camera's centre fixed unless the rig is refined), one
frame per set posed by ``rig_from_world``, one equirectangular camera per rig camera (its
intrinsics fixed) and one image per (set, camera) whose keypoints are the observations' rays on
that camera's panorama, so that residuals are panorama pixels. The landmarks seen by two or more
sets go into the adjustment (all of them when the rig is refined); a landmark of one set only
follows its set's pose. Ceres minimises
the robust (Cauchy) reprojection error; the first registered set's pose is held, which fixes the
gauge (the rig's baselines fix the scale).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from panocal.errors import ParameterError
from panocal.geometry.poses import invert_T, rotvec_from_R, transform
from panocal.reconstruct.colmap import R_COLMAP_RIG, add_rig_cameras, colmap_from_rig, pose_matrix, rigid3d
from panocal.reconstruct.map_uncertainty import landmark_covariances

__all__ = ["adjust", "landmark_residuals_px"]


def landmark_residuals_px(X_world: NDArray, T_world_rig: NDArray, set_of: NDArray, cam_of: NDArray, ray: NDArray,
                          centres: NDArray, pano_width: int) -> NDArray:
    """(O,) angle between each observation's ray and its landmark, in panorama px (rad x W / 2 pi).

    X_world : (O, 3) the observation's landmark, world frame, m; T_world_rig : (S, 4, 4);
    set_of, cam_of : (O,) int; ray : (O, 3) unit rays, rig frame; centres : (N, 3) m, rig frame."""
    T_rig_world = invert_T(T_world_rig)[set_of]
    v = np.einsum("oij,oj->oi", T_rig_world[:, :3, :3], X_world) + T_rig_world[:, :3, 3] - centres[cam_of]
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    ang = np.arctan2(np.linalg.norm(np.cross(v, ray), axis=1), np.sum(v * ray, axis=1))
    return ang * pano_width / (2 * math.pi)


def adjust(sets, T_world_rig: NDArray, registered: NDArray, label: NDArray, offsets: NDArray, options, *, fix: int = 0,
           priors=None):
    """Adjust the registered sets' poses and the landmarks.

    Parameters
    ----------
    sets : the :class:`~panocal.reconstruct.mapping.SetPoints`, in session order.
    T_world_rig : (S, 4, 4) the chained poses (NaN where not registered).
    registered : (S,) bool.
    label, offsets : the landmark of every (set, point) (flat, the points of set s at
        ``offsets[s]:offsets[s + 1]``).
    options : the :class:`~panocal.reconstruct.mapping.MapOptions` (``bundle``, ``loss_px``).
    fix : the set whose pose is held (the gauge); the first registered one if it is not.
    priors : camera name -> :class:`~panocal.reconstruct.map_uncertainty.CameraPrior` (its calibration's
        and rig pose's 1-sigmas, for the landmarks' covariance), or None (pixel noise and poses only).

    Two rounds, as the calibration's solve loop: a robust one (Cauchy, ``options.loss_px``), then the
    observations farther than max(1 px, 4 sigma) from their landmark out (sigma from the median
    residual) and plain least squares on the rest, where the covariance holds.

    Returns
    -------
    dict: ``T_world_rig`` (S, 4, 4) adjusted (NaN where not registered); the landmarks' ``X``
    (L, 3) world frame, m, ``colour`` (L, 3) uint8, ``n_sets``, ``n_obs`` (L,), ``rms_px`` (L,)
    panorama px, ``cov`` (L, 3, 3) m² and ``sigma_m`` (L,) m (sqrt of its trace; :mod:`map_uncertainty`),
    ``landmark_of`` (flat like ``label``: each (set, point)'s landmark, -1 if dropped), ``names``
    and ``centres`` (N, 3) of the cameras, the ``reconstruction`` (pycolmap, or None) and ``stats``.
    """
    import pycolmap  # heavy: pycolmap, only for mapping

    S = len(sets)
    T = np.array(T_world_rig, float)
    if not registered[fix]:
        fix = int(np.flatnonzero(registered)[0])
    set_of_pt = np.repeat(np.arange(S), np.diff(offsets))
    L = int(label.max()) + 1 if len(label) else 0
    ok_pt = registered[set_of_pt]
    # every landmark's start: the 1/sigma² weighted mean of its points moved by their sets' poses
    X_all = np.concatenate([s.X for s in sets]) if S else np.zeros((0, 3))
    sig_all = np.concatenate([np.maximum(s.sigma_m, options.floor_m) for s in sets])
    Xw = np.full_like(X_all, np.nan)
    for s in np.flatnonzero(registered):
        Xw[offsets[s]:offsets[s + 1]] = transform(T[s], sets[s].X)
    w = np.where(ok_pt, 1.0 / sig_all**2, 0.0)
    wsum = np.bincount(label, weights=w, minlength=L)
    X_lm = np.stack([np.bincount(label, weights=w * np.nan_to_num(Xw[:, k]), minlength=L) for k in range(3)], axis=1)
    seen = wsum > 0
    X_lm[seen] /= wsum[seen, None]
    X_lm[~seen] = np.nan
    n_sets = np.bincount(label[ok_pt], minlength=L)
    # the observations, flat: landmark, set, camera, ray
    obs_lm = np.concatenate([label[offsets[s] + sp.obs_point] for s, sp in enumerate(sets)])
    obs_set = np.concatenate([np.full(len(sp.obs_point), s) for s, sp in enumerate(sets)])
    names, centres, cam_maps = _cameras(sets)
    obs_cam = np.concatenate([cam_maps[s][sp.obs_cam] for s, sp in enumerate(sets)])
    obs_ray = np.concatenate([sp.obs_ray for sp in sets])
    use = registered[obs_set]
    obs_lm, obs_set, obs_cam, obs_ray = obs_lm[use], obs_set[use], obs_cam[use], obs_ray[use]
    W = sets[0].pano_width
    rig_prior = _rig_prior(options, priors, names, centres) if options.bundle else None
    rays_calibrated, D = obs_ray, None  # D: the refined rig's ray rotations (with refine_rig)
    rec = None
    inlier = np.ones(len(obs_lm), bool)
    # the landmarks adjusted: those of two or more sets; all of them when the rig is refined (a set's
    # own landmarks are what sees the rig's geometry best)
    in_adjustment = n_sets >= (1 if rig_prior is not None else 2)
    if options.bundle and (n_sets >= 2).any():
        rec, frame_of, point_of, obs_key = _reconstruction(T, registered, X_lm, in_adjustment, obs_lm, obs_set, obs_cam,
                                                           obs_ray, centres, W)
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
        ba.refine_sensor_from_rig = rig_prior is not None
        ba.refine_rig_from_world = True
        ba.refine_points3D = True
        ba.print_summary = False
        ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        ba.ceres.loss_function_scale = float(options.loss_px)
        # Ceres' own default; pycolmap's 0 ran the robust round to its 100 iterations for the last 3e-6
        # of the cost (200-set corridor: 101 iterations, 13.2 s -> 32, 4.9 s, the same poses to 0.4 mm)
        ba.ceres.solver_options.function_tolerance = 1e-6
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            config.add_image(image_id)
        config.set_constant_rig_from_world_pose(frame_of[fix])
        if rig_prior is not None:
            rig_prior.hold(rec, config)
        _solve(ba, config, rec, rig_prior)
        _read_back(rec, T, X_lm, frame_of, point_of, centres)
        if rig_prior is not None:
            centres, D, obs_ray = _refined(rec, rig_prior, obs_cam, rays_calibrated)
        # outliers out (their landmark keeps its other observations), then plain least squares
        res = landmark_residuals_px(X_lm[obs_lm], T, obs_set, obs_cam, obs_ray, centres, W)
        in_ba = obs_key[:, 0] >= 0
        thresh = max(1.0, 4.0 * float(np.median(res[in_ba])) / 1.1774) if in_ba.any() else 1.0
        for o in np.flatnonzero(in_ba & (res > thresh)):
            pid = point_of.get(int(obs_lm[o]))
            if pid is not None and rec.exists_point3D(pid) and rec.point3D(pid).track.length() > 2:
                rec.delete_observation(int(obs_key[o, 0]), int(obs_key[o, 1]))
                inlier[o] = False
        ba.ceres.loss_function_type = pycolmap.LossFunctionType.TRIVIAL
        _solve(ba, config, rec, rig_prior)
        _read_back(rec, T, X_lm, frame_of, point_of, centres)
        if rig_prior is not None:
            centres, D, obs_ray = _refined(rec, rig_prior, obs_cam, rays_calibrated)
    # the landmarks of one set follow their set's (adjusted) pose
    single = np.flatnonzero((n_sets == 1) & ~(in_adjustment & (rec is not None)))
    if len(single):
        first = np.full(L, -1)
        first[label[::-1]] = np.arange(len(label))[::-1]
        idx = first[single]
        s_idx = set_of_pt[idx]
        X_lm[single] = np.einsum("lij,lj->li", T[s_idx, :3, :3], X_all[idx]) + T[s_idx, :3, 3]
    T[~registered] = np.nan
    res = landmark_residuals_px(X_lm[obs_lm], T, obs_set, obs_cam, obs_ray, centres, W)
    n_obs = np.bincount(obs_lm[inlier], minlength=L)
    rms = np.sqrt(np.bincount(obs_lm[inlier], weights=res[inlier] ** 2, minlength=L) / np.maximum(n_obs, 1))
    # the covariance (map_uncertainty) at the plain solution, the pixel noise from its residuals
    adjusted = in_adjustment if rec is not None else np.zeros(L, bool)
    n_par = 3 * int(seen.sum()) + 6 * max(int(registered.sum()) - 1, 0)
    sigma_res = float(np.sqrt(np.sum(res[inlier] ** 2) / max(2 * int(inlier.sum()) - n_par, 1)))
    sigma_px = float(options.noise_px) if options.noise_px is not None else sigma_res
    cam_priors = [priors.get(n) for n in names] if priors else None
    good = inlier & seen[obs_lm]
    cov = np.full((L, 3, 3), np.nan)
    if seen.any():
        idx = np.flatnonzero(seen)
        remap_seen = np.full(L, -1)
        remap_seen[idx] = np.arange(len(idx))
        cov[idx] = landmark_covariances(X_lm[idx], T, remap_seen[obs_lm[good]], obs_set[good], obs_cam[good],
                                        obs_ray[good], centres, W, sigma_px, adjusted=adjusted[idx], fix=fix,
                                        priors=cam_priors)
    col_all = np.concatenate([sp.colour for sp in sets]).astype(float)
    colour = np.stack([np.bincount(label, weights=col_all[:, k], minlength=L) for k in range(3)], axis=1)
    colour = np.clip(colour / np.maximum(np.bincount(label, minlength=L), 1)[:, None], 0, 255).astype(np.uint8)
    sigma = np.sqrt(np.trace(cov, axis1=1, axis2=2))
    keep = seen
    remap = np.cumsum(keep) - 1
    rig_stats = _rig_stats(rig_prior, centres, D, names) if rig_prior is not None and rec is not None else None
    stats = {"observations": int(len(obs_lm)), "outlier_observations": int((~inlier).sum()),
             "adjusted_landmarks": int(adjusted.sum()), "sigma_px": sigma_px, "residual_sigma_px": sigma_res,
             "median_residual_px": float(np.median(res[inlier])) if inlier.any() else float("nan"),
             "uncertainty": "pixel noise, set poses" + (", calibrations and rig poses" if cam_priors else ""),
             "rig": rig_stats or {"refined": False}}
    return {"T_world_rig": T, "X": X_lm[keep], "colour": colour[keep], "n_sets": n_sets[keep], "n_obs": n_obs[keep],
            "rms_px": rms[keep], "cov": cov[keep], "sigma_m": sigma[keep],
            "landmark_of": np.where(keep[label], remap[label], -1), "names": names, "centres": centres,
            "reconstruction": rec, "stats": stats}


def _rig_prior(options, priors, names, centres):
    """The :class:`~panocal.reconstruct.rig_prior.RigPrior` when ``options.refine_rig``, else None."""
    if not options.refine_rig:
        return None
    missing = [n for n in names if not priors or priors.get(n) is None]
    if missing:
        raise ParameterError(f"map: refining the rig needs every camera's calibration (its rig pose's 1-sigmas); "
                             f"none for {', '.join(missing)}")
    from panocal.reconstruct.rig_prior import RigPrior, rig_sigmas  # heavy: pyceres, only when refining the rig

    sig_rot, sig_pos = rig_sigmas([priors[n] for n in names])
    if not (sig_rot[1:] > 0).any() and not (sig_pos[1:] > 0).any():
        raise ParameterError("map: refining the rig needs its calibration's 1-sigmas (rig.sigma_rotation_deg, "
                             "rig.sigma_position_mm); the calibrations have none, and without them nothing holds "
                             "the map's scale")
    return RigPrior(centres, sig_rot, sig_pos)


def _solve(ba, config, rec, rig_prior) -> None:
    """One Ceres solve of the model: pycolmap's own adjuster, with the rig's prior when it is refined."""
    import pycolmap  # heavy: pycolmap, only for mapping

    if rig_prior is None:
        pycolmap.create_default_bundle_adjuster(ba, config, rec).solve()
        return
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(ba, config, rec)
    rig_prior.add_to(adjuster, rec)
    adjuster.solve()


def _refined(rec, rig_prior, obs_cam: NDArray, rays: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """The refined rig: the cameras' centres (N, 3), the rotations D (N, 3, 3) from their rays as
    calibrated to as refined (:func:`~panocal.reconstruct.rig_prior.read_rig`) and the observations'
    rays (O, 3) turned by them."""
    from panocal.reconstruct.rig_prior import read_rig  # heavy: pyceres, only when refining the rig

    centres, D = read_rig(rec, rig_prior.centres)
    return centres, D, np.einsum("oij,oj->oi", D[obs_cam], rays)


def _rig_stats(rig_prior, centres: NDArray, D: NDArray, names: list[str]) -> dict:
    """What the refinement moved, per camera: rotation (deg, rig axes), centre (mm) and both in 1-sigmas."""
    rot = rotvec_from_R(D)
    shift = centres - rig_prior.centres
    cams = {}
    for k, n in enumerate(names):
        if not k or not rig_prior.free[k]:
            continue
        z = np.concatenate([rot[k] / np.maximum(rig_prior.sigma_rot[k], 1e-12),
                            shift[k] / np.maximum(rig_prior.sigma_pos[k], 1e-12)])
        cams[n] = {"rotation_deg": np.degrees(rot[k]).round(5).tolist(), "centre_mm": (1e3 * shift[k]).round(4).tolist(),
                   "largest_in_sigmas": round(float(np.abs(z).max()), 3)}
    return {"refined": True, "reference": names[0], "cameras": cams}


def _cameras(sets) -> tuple[list[str], NDArray, list[NDArray]]:
    """The cameras of every set, by name, in first-seen order: ``(names, centres (N, 3), per set its
    cameras' global indices)`` (a set may lack a camera)."""
    names, centres, maps = [], [], []
    for sp in sets:
        own = list(sp.names) or [str(k) for k in range(len(sp.centres))]
        idx = []
        for k, n in enumerate(own):
            if n not in names:
                names.append(n)
                centres.append(sp.centres[k])
            idx.append(names.index(n))
        maps.append(np.array(idx, int))
    return names, np.array(centres, float).reshape(-1, 3), maps


def _read_back(rec, T: NDArray, X_lm: NDArray, frame_of: dict, point_of: dict, centres: NDArray) -> None:
    """The adjusted poses and points from the pycolmap model into ``T`` and ``X_lm`` (in place)."""
    C_inv = invert_T(colmap_from_rig(centres[0]))
    for s, fid in frame_of.items():
        # rig_from_world = colmap_from_rig @ T_rig_world  ->  T_world_rig = (C^-1 rig_from_world)^-1
        T[s] = invert_T(C_inv @ pose_matrix(rec.frame(fid).rig_from_world))
    for lm, pid in point_of.items():
        if rec.exists_point3D(pid):
            X_lm[lm] = np.asarray(rec.point3D(pid).xyz, float)


def _reconstruction(T, registered, X_lm, in_ba, obs_lm, obs_set, obs_cam, obs_ray, centres, W):
    """The pycolmap model of the adjustment: ``(rec, frame_of set, point_of landmark, obs_key)``, where
    ``obs_key`` (O, 2) is each observation's (image id, 2-D point index), -1 for one not in it."""
    import pycolmap  # heavy: pycolmap, only for mapping

    rec = pycolmap.Reconstruction()
    N = len(centres)
    cams = add_rig_cameras(rec, centres, W)
    C = colmap_from_rig(centres[0])
    frame_of = {}
    sel = in_ba[obs_lm]
    o_lm, o_set, o_cam, o_ray = obs_lm[sel], obs_set[sel], obs_cam[sel], obs_ray[sel]
    # the 2-D points of every (set, camera) image, and each observation's index among them
    key = o_set * N + o_cam
    order = np.argsort(key, kind="stable")
    point2d = np.empty(len(key), int)
    image_id = {}
    next_image = 1
    for s in np.flatnonzero(registered):
        fid = len(frame_of) + 1
        frame = pycolmap.Frame(frame_id=fid, rig_id=1)
        for k in range(N):
            frame.add_data_id(pycolmap.data_t(cams[k].sensor_id, next_image + k))
        frame.rig_from_world = rigid3d(C @ invert_T(T[s]))
        rec.add_frame(frame)
        for k in range(N):
            rows = order[key[order] == s * N + k]
            xy = np.asarray(cams[k].img_from_cam((R_COLMAP_RIG @ o_ray[rows].T).T), float).reshape(-1, 2) \
                if len(rows) else np.zeros((0, 2))
            point2d[rows] = np.arange(len(rows))
            img = pycolmap.Image(name=f"{int(s):06d}/{k}.png", keypoints=xy, camera_id=k + 1, image_id=next_image + k)
            img.frame_id = fid
            rec.add_image(img)
            image_id[(int(s), k)] = next_image + k
        rec.register_frame(fid)
        frame_of[int(s)] = fid
        next_image += N
    point_of = {}
    by_lm = np.argsort(o_lm, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(o_lm[by_lm]) != 0]) if len(by_lm) else np.zeros(0, int)
    ends = np.r_[starts[1:], len(by_lm)]
    for a, b in zip(starts, ends):
        rows = by_lm[a:b]
        lm = int(o_lm[rows[0]])
        track = pycolmap.Track()
        for r in rows:
            track.add_element(image_id[(int(o_set[r]), int(o_cam[r]))], int(point2d[r]))
        point_of[lm] = rec.add_point3D(np.asarray(X_lm[lm], float), track, np.zeros(3, np.uint8))
    obs_key = np.full((len(obs_lm), 2), -1, int)
    rows = np.flatnonzero(sel)
    obs_key[rows, 0] = [image_id[(int(s), int(c))] for s, c in zip(o_set, o_cam)]
    obs_key[rows, 1] = point2d
    return rec, frame_of, point_of, obs_key
