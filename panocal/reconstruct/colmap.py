"""A reconstructed set as a ``pycolmap.Reconstruction``: one rig, one frame, its images, points and tracks.

The model is what COLMAP itself builds for a camera rig (``pycolmap.Rig``, ``Frame``):

* **one rig** whose sensors are the rig's cameras, the first camera the reference sensor; each
  other sensor's ``sensor_from_rig`` comes from the cameras' centres in the rig frame
  (``T_rig_cam``, after the rig check's derotation);
* **one frame per set** (a reconstruction is one synchronised set, so one frame), posed with
  ``rig_from_world`` in panocal's rig frame (the model's world frame is the rig frame, metres);
* **one EQUIRECTANGULAR camera and image per rig camera**, the image named ``<camera>.png``: the
  full-sphere panorama :func:`sphere_panorama` writes (``panoramas/<camera>.png`` beside the
  model, so COLMAP's ``--image_path`` is that folder). COLMAP's equirectangular camera spans
  360 x 180 degrees on its W x H pixels, so the panoramas are W x W/2 with the mirror's band of
  elevations in its rows and black above and below: the camera's size *is* the PNG's size, and a
  pixel of the model is a pixel of the file;
* every point with its colour, its track and its **reprojection error**: the mean distance, px,
  between its projection and its observations on those panoramas (:func:`reprojection_errors`).

COLMAP's equirectangular camera looks along its +z with +x to the right and +y down (pixel centres
at +0.5, longitude ``atan2(x, z)`` across the width, latitude ``asin(y)`` down the height); a rig
camera's COLMAP frame is the rig frame turned by :data:`R_COLMAP_RIG` (z_c = x_rig, x_c = -y_rig,
y_c = -z_rig), centred on the camera's centre. So a rig-frame direction of azimuth ``az`` and
elevation ``el`` (rad) from a camera's centre is at ``x = W/2 - az W / (2 pi)``,
``y = H/2 - el H / pi`` on its panorama. The 2-D points are the features' own rays put through
COLMAP's camera model, so ``compute_mean_reprojection_error`` is panocal's residual in these pixels.
``write(dir)`` gives files COLMAP's tools open.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pycolmap
from numpy.typing import NDArray

from panocal.io.images import write_image
from panocal.io.names import output_path
from panocal.panorama import PanoramaSpec, get_unwarper
from panocal.reconstruct.pipeline import PointCloud
from panocal.rigs.layout import Tolerances

__all__ = ["to_pycolmap", "R_COLMAP_RIG", "sphere_size", "sphere_rays", "sphere_panorama", "reprojection_errors",
           "write_model", "add_rig_cameras", "colmap_from_rig", "rigid3d", "pose_matrix"]

#: Rotation from the rig frame to every camera's COLMAP frame.
R_COLMAP_RIG = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def sphere_size(width: int) -> tuple[int, int]:
    """(W, H) px of the full-sphere panorama (and COLMAP camera) of a ``width`` px wide panorama."""
    return int(width), int(width) // 2


def sphere_rays(width: int, rows: slice = slice(None)) -> NDArray:
    """(H, W, 3) unit rays, rig frame (camera-centred), of the pixel centres of the full-sphere
    panorama :func:`sphere_size` gives (only ``rows`` of them when given): COLMAP's
    equirectangular camera, turned into the rig frame."""
    W, H = sphere_size(width)
    lon = (np.arange(W) + 0.5 - W / 2) * (2 * math.pi / W)
    lat = (np.arange(H)[rows] + 0.5 - H / 2) * (math.pi / H)
    cl = np.cos(lat)[:, None]
    d_c = np.stack(np.broadcast_arrays(cl * np.sin(lon)[None, :], np.sin(lat)[:, None], cl * np.cos(lon)[None, :]),
                   axis=-1)
    return d_c @ R_COLMAP_RIG  # R^T d for row vectors: COLMAP frame -> rig frame


def sphere_panorama(image: NDArray, model, R_rig_cam: NDArray | None, width: int) -> NDArray:
    """The mirror image ``image`` (h, w[, C]) as the full-sphere panorama (W/2, W[, C]) of its COLMAP
    camera (same dtype and channel order; 0 where the mirror does not see), derotated into the rig
    frame by ``R_rig_cam`` (3, 3) as the reconstruction's panoramas are.

    Only the band of rows the mirror can see (its rim to its hole elevation, widened by the largest
    derotation) is unwarped, with panocal's cached unwarper: COLMAP's pixel (i, r) is the panorama
    pixel (W - 1 - i, r - r0) of a panorama whose top edge is r0 rows below the zenith (COLMAP's
    longitude is minus panocal's azimuth, and both put pixel centres half a pixel in)."""

    W, H = sphere_size(width)
    f_s = W / (2 * math.pi)
    margin = math.radians(Tolerances().max_derotation_deg) + 2 / f_s
    top = min(math.pi / 2, float(getattr(model, "rim_elevation", math.pi / 2)) + margin)
    bottom = max(-math.pi / 2, float(getattr(model, "hole_elevation", -math.pi / 2)) - margin)
    r0 = max(0, int(math.floor((math.pi / 2 - top) * f_s)))
    r1 = min(H, int(math.ceil((math.pi / 2 - bottom) * f_s)))
    eta_top = math.pi / 2 - r0 / f_s
    spec = PanoramaSpec(width=W, eta_top=eta_top, eta_bottom=eta_top - (r1 - r0 + 0.5) / f_s,
                        R_rig_cam=None if R_rig_cam is None else np.asarray(R_rig_cam, float)[:3, :3])
    band = get_unwarper(model, spec, (image.shape[1], image.shape[0]))(image)
    out = np.zeros((H, W) + image.shape[2:], image.dtype)
    out[r0:r0 + len(band)] = band[:, ::-1]
    return out


def colmap_from_rig(C: NDArray) -> NDArray:
    """(4, 4) x_c = R (X - C): the frame of a camera centred on C (3,) m, rig frame, axes R_COLMAP_RIG."""
    T = np.eye(4)
    T[:3, :3] = R_COLMAP_RIG
    T[:3, 3] = -R_COLMAP_RIG @ np.asarray(C, float)
    return T


def rigid3d(T: NDArray) -> "pycolmap.Rigid3d":
    """A (4, 4) pose as a ``pycolmap.Rigid3d``."""
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(T[:3, :3], float)), np.asarray(T[:3, 3], float))


def pose_matrix(rigid: "pycolmap.Rigid3d") -> NDArray:
    """(4, 4) a ``pycolmap.Rigid3d`` as a pose matrix (the inverse of :func:`rigid3d`)."""
    T = np.eye(4)
    T[:3, :4] = np.asarray(rigid.matrix())
    return T


def add_rig_cameras(rec: "pycolmap.Reconstruction", centres: NDArray, pano_width: int) -> list:
    """Add to ``rec`` one equirectangular camera per rig camera (W x W/2, :func:`sphere_size`;
    camera ids 1..N) and one rig (id 1) of them, the first the reference sensor, each other offset by
    its centre (``centres`` (N, 3), rig frame, m: the panoramas are derotated); returns the cameras."""
    W, H = sphere_size(pano_width)
    C = np.asarray(centres, float)
    cams = []
    for k in range(len(C)):
        cam = pycolmap.Camera.create_from_model_name(k + 1, "EQUIRECTANGULAR", 1.0, W, H)
        rec.add_camera(cam)
        cams.append(cam)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(cams[0].sensor_id)
    for k in range(1, len(cams)):  # x_ck = x_c0 + R (C_0 - C_k): the sensors differ by their centres
        rig.add_sensor(cams[k].sensor_id, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)),
                                                           R_COLMAP_RIG @ (C[0] - C[k])))
    rec.add_rig(rig)
    return cams


def to_pycolmap(cloud: PointCloud) -> "pycolmap.Reconstruction":
    """The point cloud as a ``pycolmap.Reconstruction``: one rig of ``len(cloud.names)`` sensors,
    one frame, one equirectangular camera and image per camera (W x W/2, :func:`sphere_size`),
    the points with their tracks, colours and reprojection errors (px)."""
    rec = pycolmap.Reconstruction()
    C = np.asarray(cloud.centres, float)
    cams = add_rig_cameras(rec, C, cloud.pano_width)
    frame = pycolmap.Frame(frame_id=1, rig_id=1)
    for k, cam in enumerate(cams):
        frame.add_data_id(pycolmap.data_t(cam.sensor_id, k + 1))
    frame.rig_from_world = rigid3d(colmap_from_rig(C[0]))
    rec.add_frame(frame)
    image_points, observations = [], []
    for k, name in enumerate(cloud.names):
        sel = np.flatnonzero(cloud.tracks.kp[:, k] >= 0)
        rays = cloud.features[k].rays[cloud.tracks.kp[sel, k]] if len(sel) else np.zeros((0, 3))
        xy = cams[k].img_from_cam((R_COLMAP_RIG @ rays.T).T) if len(sel) else np.zeros((0, 2))
        observations.append(np.asarray(xy, float).reshape(-1, 2))
        img = pycolmap.Image(name=f"{name}.png", keypoints=observations[-1], camera_id=k + 1, image_id=k + 1)
        img.frame_id = 1
        rec.add_image(img)
        image_points.append({int(p): i for i, p in enumerate(sel)})
    rec.register_frame(1)
    err = reprojection_errors(cloud, cams, observations)
    for p in range(len(cloud)):
        track = pycolmap.Track()
        for k in range(len(cloud.names)):
            if cloud.tracks.kp[p, k] >= 0:
                track.add_element(k + 1, image_points[k][p])
        pid = rec.add_point3D(np.asarray(cloud.X[p], float), track, np.asarray(cloud.colour[p], np.uint8))
        rec.point3D(pid).error = float(err[p])
    return rec


def reprojection_errors(cloud: PointCloud, cams, observations) -> NDArray:
    """(P,) each point's reprojection error, px: the mean distance between its projection by its
    cameras' COLMAP models ``cams`` and its observations (``observations[k]``: (P_k, 2) px of the
    points camera k sees, in point order) on the panoramas. (COLMAP's own
    ``update_point_3d_errors`` measures spherical cameras differently, not in these pixels.)"""
    total = np.zeros(len(cloud))
    count = np.zeros(len(cloud))
    for k, cam in enumerate(cams):
        sel = np.flatnonzero(cloud.tracks.kp[:, k] >= 0)
        if not len(sel):
            continue
        x_c = (np.asarray(cloud.X[sel], float) - cloud.centres[k]) @ R_COLMAP_RIG.T
        total[sel] += np.linalg.norm(np.asarray(cam.img_from_cam(x_c)) - observations[k], axis=1)
        count[sel] += 1
    return total / np.maximum(count, 1)


def write_model(out: str | Path, cloud: PointCloud, images: Mapping[str, NDArray], models: Mapping[str, object],
                T_rig_cam: Mapping[str, NDArray]) -> tuple[Path, dict[str, Path]]:
    """Write ``out/colmap/`` (the model of :func:`to_pycolmap`) and ``out/panoramas/<camera>.png``
    (:func:`sphere_panorama` of each camera's mirror image, the images the model's cameras describe).

    ``images``, ``models`` and ``T_rig_cam`` (4, 4) are the reconstruction's inputs, by camera
    name. Every file is written atomically. Returns the model folder and the panoramas by camera."""

    out = Path(out)
    panos = {}
    for n in cloud.names:
        p = output_path(out, "panoramas", f"{n}.png")
        p.parent.mkdir(parents=True, exist_ok=True)
        R = np.asarray(T_rig_cam[n], float)[:3, :3]
        panos[n] = write_image(p, sphere_panorama(images[n], models[n], R, cloud.pano_width)) or p
    model_dir = output_path(out, "colmap")
    model_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".colmap-", dir=out) as tmp:  # each file whole, then renamed in
        to_pycolmap(cloud).write(tmp)
        for f in sorted(Path(tmp).iterdir()):
            os.replace(f, model_dir / f.name)
    return model_dir, {n: Path(v) for n, v in panos.items()}
