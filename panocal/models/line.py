"""The paper's line camera (eq. 1) and line-motion camera (eq. 2).

Frame: the camera centre at the origin, the camera axis along +z (the paper's r_c), the image line
parallel to x. A line camera sees only the plane y = 0; a line-motion camera is a line camera
translated along y, so its centre is the whole y axis (it is not central).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, check_shape
from panocal.models.base import CameraModel, param

__all__ = ["LineCamera", "LineMotionCamera"]


def _check_f(model) -> None:
    if not model.f > 0:
        raise ParameterError(f"{model.name}: f must be > 0 px, got {model.f}")


@dataclass(frozen=True)
class LineCamera(CameraModel):
    """Eq. (1): ``u = cx + f X / Z`` for points in the plane y = 0 in front of the camera.

    Parameters
    ----------
    f : focal length, px.
    cx : pixel of the camera axis on the image line.
    plane_tol : points with ``|Y| > plane_tol * |p|`` are off the camera's plane and not imaged.

    Examples
    --------
    >>> LineCamera(f=100.0, cx=50.0).project([[1.0, 0.0, 2.0]])
    array([[100.]])
    """

    name: ClassVar[str] = "line"
    f: float = param("px", doc="focal length")
    cx: float = param("px", doc="pixel of the axis")
    plane_tol: float = param("1", fitted=False, default=1e-9, doc="relative tolerance on y = 0")

    def check_params(self) -> None:
        _check_f(self)

    def project(self, p_cam: ArrayLike) -> NDArray:
        """(..., 3) points -> (..., 1) pixel on the image line; NaN off the plane or behind."""
        p = check_shape(p_cam, "...,3", "p_cam")
        X, Y, Z = p[..., 0], p[..., 1], p[..., 2]
        ok = (Z > 0) & (np.abs(Y) <= self.plane_tol * np.linalg.norm(p, axis=-1))
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.cx + self.f * X / Z
        return np.where(ok, u, np.nan)[..., None]

    def unproject(self, q: ArrayLike) -> NDArray:
        """(..., 1) pixels -> (..., 3) unit rays in the plane y = 0."""
        q = check_shape(q, "...,1", "q")
        d = np.concatenate([(q - self.cx), np.zeros_like(q), np.full_like(q, self.f)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


@dataclass(frozen=True)
class LineMotionCamera(CameraModel):
    """Eq. (2): ``u = cx + f X / Z``, ``v = cy + Y / pitch``: a line camera swept along y.

    Parameters
    ----------
    f : focal length, px.
    cx : pixel of the camera axis along the image line.
    cy : row of the sweep's origin (y = 0).
    pitch : distance (m) travelled between two image lines (the paper's d_t); the paper's
        ``y = Y`` is pitch = 1 in the points' unit.

    The camera centre is the y axis, so rays have origins ``(0, Y, 0)`` (see :meth:`rays`).

    Examples
    --------
    >>> LineMotionCamera(f=100.0, cx=50.0, cy=0.0, pitch=0.01).project([[1.0, 0.5, 2.0]])
    array([[100.,  50.]])
    """

    name: ClassVar[str] = "line_motion"
    central: ClassVar[bool] = False
    f: float = param("px", doc="focal length")
    cx: float = param("px", doc="pixel of the axis")
    cy: float = param("px", doc="row of y = 0")
    pitch: float = param("m", doc="translation between image lines")

    def check_params(self) -> None:
        _check_f(self)
        if not self.pitch > 0:
            raise ParameterError(f"{self.name}: pitch must be > 0 m, got {self.pitch}")

    def project(self, p_cam: ArrayLike) -> NDArray:
        """(..., 3) points -> (..., 2) pixels; NaN behind the camera (Z <= 0)."""
        p = check_shape(p_cam, "...,3", "p_cam")
        X, Y, Z = p[..., 0], p[..., 1], p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.stack([self.cx + self.f * X / Z, self.cy + Y / self.pitch], axis=-1)
        return np.where((Z > 0)[..., None], q, np.nan)

    def rays(self, q: ArrayLike) -> tuple[NDArray, NDArray]:
        """Origins (..., 3) on the y axis and unit directions (..., 3) in the plane y = const."""
        q = check_shape(q, "...,2", "q")
        u, v = q[..., 0], q[..., 1]
        zero = np.zeros_like(u)
        o = np.stack([zero, (v - self.cy) * self.pitch, zero], axis=-1)
        d = np.stack([u - self.cx, zero, np.full_like(u, self.f)], axis=-1)
        return o, d / np.linalg.norm(d, axis=-1, keepdims=True)

    def unproject(self, q: ArrayLike) -> NDArray:
        """Directions (..., 3) of the rays of pixels (..., 2); their origins come from :meth:`rays`."""
        return self.rays(q)[1]
