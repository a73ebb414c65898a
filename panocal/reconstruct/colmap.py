"""A reconstructed set as a ``pycolmap.Reconstruction``: cameras, images, points and tracks.

Every rig camera becomes a COLMAP ``EQUIRECTANGULAR`` camera (a full-sphere panorama W x W/2) and
one registered image posed in the rig frame; every point its 3-D point with colour and track.
COLMAP's equirectangular camera looks along its +z with +x to the right and +y down; a rig camera's
COLMAP frame is the rig frame turned by :data:`R_COLMAP_RIG` (z_c = x_rig, x_c = -y_rig,
y_c = -z_rig), centred on the camera's centre. The 2-D points are computed with COLMAP's own
camera model from the rays, so ``Reconstruction.compute_mean_reprojection_error`` is panocal's
residual in COLMAP's pixels. ``write(dir)`` gives files COLMAP's tools open.
"""

from __future__ import annotations

import numpy as np
import pycolmap

from panocal.reconstruct.pipeline import PointCloud

__all__ = ["to_pycolmap", "R_COLMAP_RIG"]

#: Rotation from the rig frame to every camera's COLMAP frame.
R_COLMAP_RIG = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def to_pycolmap(cloud: PointCloud) -> "pycolmap.Reconstruction":
    """The point cloud, its cameras and its tracks as a ``pycolmap.Reconstruction``."""
    rec = pycolmap.Reconstruction()
    W = int(cloud.pano_width)
    q = pycolmap.Rotation3d(R_COLMAP_RIG)
    image_points = []
    for k, name in enumerate(cloud.names):
        cam = pycolmap.Camera.create_from_model_name(k + 1, "EQUIRECTANGULAR", 1.0, W, W // 2)
        rec.add_camera_with_trivial_rig(cam)
        sel = np.flatnonzero(cloud.tracks.kp[:, k] >= 0)
        rays = cloud.features[k].rays[cloud.tracks.kp[sel, k]] if len(sel) else np.zeros((0, 3))
        xy = cam.img_from_cam((R_COLMAP_RIG @ rays.T).T) if len(sel) else np.zeros((0, 2))
        img = pycolmap.Image(name=f"{name}.png", keypoints=np.asarray(xy, float), camera_id=k + 1, image_id=k + 1)
        C = cloud.centres[k]
        pose = pycolmap.Rigid3d(q, -R_COLMAP_RIG @ C)  # cam_from_world: x_c = R (X - C)
        rec.add_image_with_trivial_frame(img, pose)
        image_points.append({int(p): i for i, p in enumerate(sel)})
    for p in range(len(cloud)):
        track = pycolmap.Track()
        for k in range(len(cloud.names)):
            if cloud.tracks.kp[p, k] >= 0:
                track.add_element(k + 1, image_points[k][p])
        rec.add_point3D(np.asarray(cloud.X[p], float), track, np.asarray(cloud.colour[p], np.uint8))
    return rec
