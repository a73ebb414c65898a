"""The rig's internal geometry refined in the mapper's bundle adjustment, held to its calibration.

With ``MapOptions(refine_rig=True)`` the adjustment frees every non-reference camera's pose in
the rig (COLMAP's ``sensor_from_rig``) and adds one prior residual per camera, from the rig
calibration's 1-sigmas (docs/maths.md §13):

    r_k = ( rotvec(D_k) / sigma_rot ,  (C_k' - C_k) / sigma_pos )        (6,)

where ``D_k`` is the rotation that takes camera k's rays as calibrated to its rays as refined (rig
axes) and ``C_k'`` its refined centre, rig frame, m; both sigmas are the camera's and the
reference camera's together (the prior is on the pose relative to the reference, which the
adjustment holds). The baselines' prior is what keeps the map's metric scale, so a camera whose
1-sigmas are all zero stays fixed, and a rig with no 1-sigmas at all cannot be refined.

pycolmap builds the problem; its Ceres problem is reached through pyceres (pycolmap's own
companion bindings), where the prior is a small Python cost function on each camera's 7-vector
pose block (quaternion x, y, z, w and translation).
"""

from __future__ import annotations

import numpy as np
import pyceres
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from panocal.reconstruct.colmap import R_COLMAP_RIG

__all__ = ["RigPrior", "rig_sigmas", "read_rig"]


def rig_sigmas(priors: list) -> tuple[NDArray, NDArray]:
    """((N, 3) rad, (N, 3) m): each camera's rotation and centre 1-sigma relative to the reference
    (camera 0), from its :class:`~panocal.reconstruct.map_uncertainty.CameraPrior` and the reference's."""
    rot = np.array([np.asarray(p.sigma_rot_rad, float) for p in priors]).reshape(-1, 3)
    pos = np.array([np.asarray(p.sigma_pos_m, float) for p in priors]).reshape(-1, 3)
    rot_rel = np.sqrt(rot**2 + rot[:1] ** 2)
    pos_rel = np.sqrt(pos**2 + pos[:1] ** 2)
    rot_rel[0] = pos_rel[0] = 0.0
    return rot_rel, pos_rel


def _centre(C0: NDArray, q: NDArray, t: NDArray) -> NDArray:
    """(3,) the centre (rig frame, m) of a camera whose ``sensor_from_rig`` is (quaternion ``q`` (x, y,
    z, w), translation ``t``), in the COLMAP rig frame of the reference camera centred on ``C0``."""
    return C0 + R_COLMAP_RIG.T @ (-Rotation.from_quat(q).as_matrix().T @ t)


def _sensors(rec) -> list:
    """The sensor of every rig camera, in rig order (camera k is COLMAP camera k + 1)."""
    return [rec.camera(k + 1).sensor_id for k in range(rec.num_cameras())]


class _PosePrior(pyceres.CostFunction):
    """The prior residual (6,) of one camera's ``sensor_from_rig`` block (7,)."""

    def __init__(self, C0: NDArray, Ck: NDArray, sigma_rot: NDArray, sigma_pos: NDArray):
        super().__init__()
        self.set_num_residuals(6)
        self.set_parameter_block_sizes([7])
        self.C0, self.Ck = np.asarray(C0, float), np.asarray(Ck, float)
        # a zero 1-sigma in one axis of a camera that is refined: held very tightly, not singular
        self.w_rot = 1.0 / np.maximum(sigma_rot, 1e-9)
        self.w_pos = 1.0 / np.maximum(sigma_pos, 1e-9)

    def residual(self, x: NDArray) -> NDArray:
        q, t = x[:4], x[4:]
        sign = 1.0 if q[3] >= 0 else -1.0
        r_rot = -R_COLMAP_RIG.T @ (2.0 * sign * q[:3])        # rotvec(D_k) to first order, rig axes
        return np.concatenate([self.w_rot * r_rot, self.w_pos * (_centre(self.C0, q, t) - self.Ck)])

    def Evaluate(self, parameters, residuals, jacobians):  # noqa: N802 (Ceres' name)
        x = np.array(parameters[0], float)
        residuals[:] = self.residual(x)
        if jacobians is not None and jacobians[0] is not None:
            J = np.zeros((6, 7))
            sign = 1.0 if x[3] >= 0 else -1.0
            J[:3, :3] = -2.0 * sign * self.w_rot[:, None] * R_COLMAP_RIG.T
            R = Rotation.from_quat(x[:4]).as_matrix()
            J[3:, 4:] = -self.w_pos[:, None] * (R_COLMAP_RIG.T @ R.T)
            for j in range(4):  # the centre's change with the rotation: central differences
                h = np.zeros(7)
                h[j] = 1e-7
                J[3:, j] = (self.residual(x + h)[3:] - self.residual(x - h)[3:]) / 2e-7
            jacobians[0][:] = J.ravel()
        return True


class RigPrior:
    """The rig's prior for one pycolmap model of the adjustment.

    centres : (N, 3) the calibrated camera centres, rig frame, m (camera 0 the reference);
    sigma_rot, sigma_pos : (N, 3) their 1-sigmas relative to the reference (:func:`rig_sigmas`),
    rad and m."""

    def __init__(self, centres: NDArray, sigma_rot: NDArray, sigma_pos: NDArray):
        self.centres = np.asarray(centres, float)
        self.sigma_rot, self.sigma_pos = np.asarray(sigma_rot, float), np.asarray(sigma_pos, float)
        self.free = np.r_[False, (self.sigma_rot[1:] > 0).any(1) | (self.sigma_pos[1:] > 0).any(1)]
        self._costs: list = []  # the cost functions live as long as the problems that use them

    def hold(self, rec, config) -> None:
        """Hold (in ``config``) the cameras with no prior: nothing would fix them."""
        rig = rec.rig(1)
        for k, sensor in enumerate(_sensors(rec)):
            if k and not self.free[k] and rig.has_sensor(sensor):
                config.set_constant_sensor_from_rig_pose(sensor)

    def add_to(self, adjuster, rec) -> None:
        """Add the prior residuals to a pycolmap Ceres adjuster's problem (before ``solve``)."""
        problem = adjuster.problem
        rig = rec.rig(1)
        for k, sensor in enumerate(_sensors(rec)):
            if not k or not self.free[k]:
                continue
            block = rig.sensor_from_rig(sensor).rotation.quat  # the start of the 7-vector pose block
            if not problem.has_parameter_block(block):
                continue  # the camera has no observation in the adjustment
            cost = _PosePrior(self.centres[0], self.centres[k], self.sigma_rot[k], self.sigma_pos[k])
            self._costs.append(cost)
            problem.add_residual_block(cost, None, [block])


def read_rig(rec, centres: NDArray) -> tuple[NDArray, NDArray]:
    """The rig as adjusted: ``(centres (N, 3) rig frame m, D (N, 3, 3))``, where ``D[k]`` takes camera
    k's rays as calibrated (rig axes) to its rays as refined (``r' = D[k] r``)."""
    C = np.asarray(centres, float)
    new, D = C.copy(), np.tile(np.eye(3), (len(C), 1, 1))
    rig = rec.rig(1)
    for k, sensor in enumerate(_sensors(rec)[1:len(C)], start=1):
        pose = rig.sensor_from_rig(sensor)
        q, t = np.asarray(pose.rotation.quat, float), np.asarray(pose.translation, float)
        new[k] = _centre(C[0], q, t)
        D[k] = R_COLMAP_RIG.T @ Rotation.from_quat(q).as_matrix().T @ R_COLMAP_RIG
    return new, D
