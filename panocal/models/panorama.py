"""The panorama camera (eqs. 3-4): a central camera whose image is unrolled around its axis.

Frame: centre at the origin, axis +z (the rig's vertical). Directions are given by azimuth
``phi = atan2(y, x)`` and elevation ``eta = atan2(z, sqrt(x² + y²))`` (radians).

Eq. (3) puts a point on the cylinder of radius f, ``x_p = f X / sqrt(X² + Y²)`` (a 3-vector);
eq. (4) unrolls it with ``atan2`` into ``(f_s phi, f_s eta)``, which is **equirectangular**: the
cylinder radius cancels (docs/maths.md §3). A true cylindrical panorama has ``v ∝ tan(eta)`` instead; both
are offered.

Pixel layout (docs/maths.md §3): column u grows with azimuth, ``phi = -pi`` at the left edge; row v grows
downwards, the top edge at elevation ``eta_top``:

    equirect:     u = f_s (phi + pi) - 1/2,   v = f_s (eta_top - eta) - 1/2
    cylindrical:  u = f_s (phi + pi) - 1/2,   v = f_s (tan eta_top - tan eta) - 1/2

so that for a W-wide panorama with f_s = W / (2 pi), pixel i's centre is at phi = -pi + (i + 1/2)/f_s.
Note the parity: azimuth grows to the right, so the panorama is mirrored with respect to a person
standing at the centre looking outwards (it matches the mirror image, which is mirrored too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, check_shape
from panocal.models.base import CameraModel, param

__all__ = ["PanoramaCamera", "cylinder_point", "equirect_from_cylinder", "PROJECTIONS"]

PROJECTIONS = ("equirect", "cylindrical")


def cylinder_point(p: ArrayLike, f: float) -> NDArray:
    """Eq. (3): the point (..., 3) where the ray to ``p`` (..., 3) meets the cylinder of radius f."""
    p = check_shape(p, "...,3", "p")
    with np.errstate(divide="ignore", invalid="ignore"):
        return f * p / np.linalg.norm(p[..., :2], axis=-1, keepdims=True)


def equirect_from_cylinder(x_p: ArrayLike, f_s: float) -> NDArray:
    """Eq. (4) with atan2: (..., 3) cylinder points -> (..., 2) ``(f_s phi, f_s eta)``."""
    x_p = check_shape(x_p, "...,3", "x_p")
    phi = np.arctan2(x_p[..., 1], x_p[..., 0])
    eta = np.arctan2(x_p[..., 2], np.linalg.norm(x_p[..., :2], axis=-1))
    return f_s * np.stack([phi, eta], axis=-1)


@dataclass(frozen=True)
class PanoramaCamera(CameraModel):
    """A panorama of ``width`` x ``height`` pixels around the z axis.

    Parameters
    ----------
    f_s : scale, px per radian of azimuth (``width / (2 pi)`` for a full turn).
    eta_top : elevation (rad) of the top edge.
    width, height : image size, px.
    projection : ``"equirect"`` (the paper's eq. 4, default) or ``"cylindrical"`` (v ∝ tan eta).

    Examples
    --------
    >>> pano = PanoramaCamera.full_turn(width=360, eta_top=0.5, eta_bottom=-0.5)
    >>> pano.height
    57
    >>> bool(np.allclose(pano.unproject(pano.project([1.0, 2.0, 0.3])), np.array([1.0, 2.0, 0.3]) / np.linalg.norm([1.0, 2.0, 0.3])))
    True
    """

    name: ClassVar[str] = "panorama"
    f_s: float = param("px/rad", doc="pixels per radian of azimuth")
    eta_top: float = param("rad", doc="elevation of the top edge")
    width: float = param("px", fitted=False, default=0.0, doc="image width")
    height: float = param("px", fitted=False, default=0.0, doc="image height")
    projection: str = "equirect"

    def check_params(self) -> None:
        if not self.f_s > 0:
            raise ParameterError(f"panorama: f_s must be > 0 px/rad, got {self.f_s}")
        if self.projection not in PROJECTIONS:
            raise ParameterError(f"panorama: projection must be one of {PROJECTIONS}, got {self.projection!r}")
        if self.projection == "cylindrical" and not abs(self.eta_top) < math.pi / 2:
            raise ParameterError("panorama: a cylindrical panorama needs |eta_top| < pi/2")
        object.__setattr__(self, "width", int(round(self.width)))
        object.__setattr__(self, "height", int(round(self.height)))

    def to_dict(self):
        d = super().to_dict()
        d["camera"]["projection"] = self.projection
        return d

    @classmethod
    def from_dict(cls, d):
        proj = d.get("camera", {}).get("projection", "equirect")
        if proj not in PROJECTIONS:
            raise ValueError(f"'camera.projection' must be one of {PROJECTIONS}, got {proj!r}")
        m = super().from_dict(d)
        return cls(f_s=m.f_s, eta_top=m.eta_top, width=m.width, height=m.height, projection=proj)

    @classmethod
    def full_turn(cls, width: int, eta_top: float, eta_bottom: float, projection: str = "equirect") -> "PanoramaCamera":
        """A 360-degree panorama ``width`` px wide covering elevations eta_bottom..eta_top (rad).

        f_s = width / (2 pi); the height is floor of the elevation span in pixels (docs/maths.md §3).
        """
        f_s = width / (2.0 * math.pi)
        if projection == "cylindrical":
            span = math.tan(eta_top) - math.tan(eta_bottom)
        else:
            span = eta_top - eta_bottom
        if not span > 0:
            raise ParameterError(f"panorama: eta_top ({eta_top}) must be above eta_bottom ({eta_bottom})")
        return cls(f_s=f_s, eta_top=eta_top, width=width, height=int(math.floor(span * f_s)), projection=projection)

    def _row(self, eta):
        if self.projection == "equirect":
            return self.f_s * (self.eta_top - eta) - 0.5
        return self.f_s * (math.tan(self.eta_top) - np.tan(eta)) - 0.5

    def _eta(self, v):
        if self.projection == "equirect":
            return self.eta_top - (v + 0.5) / self.f_s
        return np.arctan(math.tan(self.eta_top) - (v + 0.5) / self.f_s)

    def project(self, p_cam: ArrayLike) -> NDArray:
        """(..., 3) points -> (..., 2) panorama pixels (u, v). NaN on the axis (no azimuth)."""
        p = check_shape(p_cam, "...,3", "p_cam")
        rxy = np.linalg.norm(p[..., :2], axis=-1)
        phi = np.arctan2(p[..., 1], p[..., 0])
        eta = np.arctan2(p[..., 2], rxy)
        q = np.stack([self.f_s * (phi + math.pi) - 0.5, self._row(eta)], axis=-1)
        return np.where((rxy > 0)[..., None], q, np.nan)

    def unproject(self, q: ArrayLike) -> NDArray:
        """(..., 2) panorama pixels -> (..., 3) unit rays."""
        q = check_shape(q, "...,2", "q")
        phi = (q[..., 0] + 0.5) / self.f_s - math.pi
        eta = self._eta(q[..., 1])
        ce = np.cos(eta)
        return np.stack([ce * np.cos(phi), ce * np.sin(phi), np.sin(eta)], axis=-1)

    def angles(self, q: ArrayLike) -> NDArray:
        """(..., 2) pixels -> (..., 2) (azimuth, elevation) in radians."""
        q = check_shape(q, "...,2", "q")
        return np.stack([(q[..., 0] + 0.5) / self.f_s - math.pi, self._eta(q[..., 1])], axis=-1)
