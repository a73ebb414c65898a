"""Mirror image -> panorama: the paper's camera-model transformation (§4, docs/maths.md §1 and §3), for every
catadioptric family (hyperbolic, paraboloid, unified).

An :class:`Unwarper` holds the remap table from one calibration to one output view and applies it
with ``cv2.remap``. Tables are built once per (calibration, output spec, image size), kept in memory,
and cached on disk keyed by a hash of all three (:func:`get_unwarper`).

Output views (:class:`PanoramaSpec`):

* ``equirect``: the paper's eq. (4), ``u = f_s phi``, ``v = f_s eta`` (the default);
* ``cylindrical``: the true cylinder, ``v = f_s tan(eta)``;
* ``perspective``: a virtual pinhole at F looking in a given direction with a given field of view,
  for board detection and live views. Unlike the mirror image, it has the parity of a normal photo.

Elevations default to what the mirror sees (rim to hole); the width defaults to the mirror's
angular resolution at the rim (the rim circle's circumference in pixels). An optional rotation
``R_rig_cam`` unwarps a slightly tilted camera into the rig's parallel-axis frame.

Point mapping without images: :meth:`Unwarper.pano_from_pixel`, :meth:`Unwarper.pixel_from_pano`,
:meth:`Unwarper.ray_from_pano`, :meth:`Unwarper.pano_from_ray`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, PanocalError, check_shape
from panocal.io.atomic import atomic_write
from panocal.models import CameraModel, PanoramaCamera

__all__ = ["PanoramaSpec", "PerspectiveView", "Unwarper", "get_unwarper", "default_width", "clear_memory_cache",
           "pixel_from_direction"]

PROJECTION_NAMES = ("equirect", "cylindrical", "perspective")
TABLE_VERSION = 1  # bump when the way tables are computed changes, so stale disk caches are ignored


@dataclass(frozen=True)
class PanoramaSpec:
    """What to unwarp to.

    Attributes
    ----------
    projection : ``"equirect"``, ``"cylindrical"`` or ``"perspective"``.
    width : output width, px; None picks :func:`default_width` (panoramas) or 640 (perspective).
    height : perspective only: output height, px (default: width).
    eta_top, eta_bottom : panoramas only: elevation range, rad; None means the rim / the hole.
    azimuth, elevation : perspective only: viewing direction in the rig frame, rad.
    fov : perspective only: horizontal field of view, rad.
    R_rig_cam : (3, 3) rotation of the camera's mirror frame in the rig frame, as nested tuples,
        or None for an upright camera.
    """

    projection: str = "equirect"
    width: int | None = None
    height: int | None = None
    eta_top: float | None = None
    eta_bottom: float | None = None
    azimuth: float = 0.0
    elevation: float = -0.5
    fov: float = math.radians(70.0)
    R_rig_cam: tuple | None = None

    def __post_init__(self):
        if self.projection not in PROJECTION_NAMES:
            raise ParameterError(f"unwarp: projection must be one of {', '.join(PROJECTION_NAMES)}, "
                                 f"got {self.projection!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and (int(v) != v or v < 2):
                raise ParameterError(f"unwarp: {name} must be an integer >= 2 px, got {v!r}")
        if not 0 < self.fov < math.pi:
            raise ParameterError(f"unwarp: fov must be in (0, pi) rad, got {self.fov}")
        if self.R_rig_cam is not None:
            R = np.asarray(self.R_rig_cam, dtype=float)
            if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
                raise ParameterError("unwarp: R_rig_cam must be a (3, 3) rotation matrix")
            object.__setattr__(self, "R_rig_cam", tuple(tuple(float(x) for x in row) for row in R))

    @property
    def R(self) -> NDArray:
        return np.eye(3) if self.R_rig_cam is None else np.asarray(self.R_rig_cam)


@dataclass(frozen=True)
class PerspectiveView:
    """A virtual pinhole at the mirror focus, as an output view.

    Parameters
    ----------
    f : focal length, px. cx, cy : principal point, px.
    width, height : image size, px.
    R_rig_view : (3, 3) the view's axes (x right, y down, z forward) in the rig frame.
    """

    f: float
    cx: float
    cy: float
    width: int
    height: int
    R_rig_view: NDArray = field(repr=False)

    @classmethod
    def looking(cls, azimuth: float, elevation: float, fov: float, width: int, height: int) -> "PerspectiveView":
        """A view looking along (azimuth, elevation) (rad) with a horizontal field of view ``fov`` (rad)."""
        fwd = np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                        math.sin(elevation)])
        up = np.array([0.0, 0.0, 1.0])
        right = np.cross(fwd, up)
        if np.linalg.norm(right) < 1e-9:  # looking straight up or down: any right vector will do
            right = np.array([math.sin(azimuth), -math.cos(azimuth), 0.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        f = 0.5 * width / math.tan(0.5 * fov)
        return cls(f=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=int(width), height=int(height),
                   R_rig_view=np.stack([right, down, fwd], axis=1))

    def project(self, d_rig: ArrayLike) -> NDArray:
        """(..., 3) rig-frame directions -> (..., 2) view pixels; NaN behind the view."""
        d = check_shape(d_rig, "...,3", "d_rig") @ self.R_rig_view
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.stack([self.cx + self.f * d[..., 0] / d[..., 2], self.cy + self.f * d[..., 1] / d[..., 2]], -1)
        return np.where((d[..., 2] > 0)[..., None], q, np.nan)

    def unproject(self, q: ArrayLike) -> NDArray:
        """(..., 2) view pixels -> (..., 3) unit rig-frame directions."""
        q = check_shape(q, "...,2", "q")
        d = np.concatenate([(q - [self.cx, self.cy]) / self.f, np.ones(q.shape[:-1] + (1,))], axis=-1)
        d = d @ self.R_rig_view.T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


def pixel_from_direction(model: CameraModel, d: ArrayLike) -> NDArray:
    """Pixels (..., 2) of directions ``d`` (..., 3) in the model's frame: points at infinity.

    A direction is put far outside the mirror first. For a central model only the visibility
    test "outside the mirror" (docs/maths.md §1 (ii)) depends on the distance, and a model in relative units
    (b = 1) would see unit vectors as points inside its mirror; a non-central model images points,
    not directions.
    """
    size = getattr(model, "mirror_size", None) or 1.0  # each family's own mirror length (None: no mirror)
    return model.project(np.asarray(d, dtype=float) * 1e6 * max(size, 1e-9))


def default_width(model: CameraModel) -> int:
    """Panorama width (px) that keeps the mirror's azimuthal resolution at the rim, a multiple of 8."""
    r = getattr(model, "rim_image_radius", None)
    if not r or not math.isfinite(r):
        raise ParameterError(f"unwarp: cannot choose a width for model {model.name!r}; give --width")
    return int(8 * math.ceil(2 * math.pi * r / 8))


def _target(model: CameraModel, spec: PanoramaSpec):
    """The output view (PanoramaCamera or PerspectiveView) for ``spec``."""
    if spec.projection == "perspective":
        w = spec.width or 640
        return PerspectiveView.looking(spec.azimuth, spec.elevation, spec.fov, w, spec.height or w)
    top = spec.eta_top if spec.eta_top is not None else getattr(model, "rim_elevation", None)
    bottom = spec.eta_bottom if spec.eta_bottom is not None else getattr(model, "hole_elevation", None)
    if top is None or bottom is None:
        raise ParameterError(f"unwarp: model {model.name!r} has no rim/hole elevation; give eta_top and eta_bottom")
    if spec.projection == "cylindrical":
        lim = math.radians(85.0)  # tan blows up towards the poles; clamp the default range
        top, bottom = min(top, lim), max(bottom, -lim)
    return PanoramaCamera.full_turn(spec.width or default_width(model), top, bottom, projection=spec.projection)


class Unwarper:
    """The remap table from one calibrated mirror image to one output view.

    Parameters
    ----------
    model : the calibrated camera (its frame is the mirror frame).
    spec : the output view.
    image_size : (width, height) of the mirror images, px.
    fixed_point : use OpenCV's fixed-point maps (faster; positions quantised to 1/32 px).
    grid_step : evaluate the model every ``grid_step`` output px only and interpolate the table
        bilinearly between (in floating point, with ``cv2.resize``): for views built on the fly,
        such as the detector's. Within a few thousandths of a pixel of the exact table for smooth
        views; output pixels next to a node that sees no mirror become invalid, so up to
        ``grid_step`` px are lost along the rim and the hole. 1 (the default) is exact.

    Attributes
    ----------
    target : the output view, a :class:`~panocal.models.PanoramaCamera` or :class:`PerspectiveView`.
    map_x, map_y : (H, W) float32 mirror-image pixel sampled by each output pixel (-1 where invalid).
    mask : (H, W) bool, True where the output pixel sees the mirror.
    """

    def __init__(self, model: CameraModel, spec: PanoramaSpec = PanoramaSpec(), image_size=None, *,
                 fixed_point: bool = False, grid_step: int = 1, _maps=None):
        self.model = model
        self.spec = spec
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.target = _target(model, spec)
        self.R = spec.R
        self.fixed_point = fixed_point
        self.grid_step = int(grid_step)
        if self.grid_step < 1:
            raise ParameterError(f"unwarp: grid_step must be >= 1 px, got {grid_step}")
        if _maps is None:
            _maps = self._build() if self.grid_step == 1 else self._build_on_grid(self.grid_step)
        self.map_x, self.map_y = _maps
        self.mask = self.map_x >= 0
        self._fixed = cv2.convertMaps(self.map_x, self.map_y, cv2.CV_16SC2) if fixed_point else None

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the output."""
        return self.map_x.shape

    def _build(self) -> tuple[NDArray, NDArray]:
        H, W = int(self.target.height), int(self.target.width)
        maps = np.empty((H, W, 2), np.float32)
        rows_per_chunk = max(1, 2_000_000 // W)
        xs = np.arange(W, dtype=float)
        for r0 in range(0, H, rows_per_chunk):
            rows = np.arange(r0, min(H, r0 + rows_per_chunk), dtype=float)
            q_out = np.stack(np.broadcast_arrays(xs[None, :], rows[:, None]), axis=-1)
            maps[r0:r0 + len(rows)] = self.pixel_from_pano(q_out)
        bad = ~np.isfinite(maps).all(axis=-1)
        if self.image_size is not None:
            w, h = self.image_size
            bad |= (maps[..., 0] < 0) | (maps[..., 0] > w - 1) | (maps[..., 1] < 0) | (maps[..., 1] > h - 1)
        maps[bad] = -1.0
        return np.ascontiguousarray(maps[..., 0]), np.ascontiguousarray(maps[..., 1])

    def _build_on_grid(self, step: int) -> tuple[NDArray, NDArray]:
        H, W = int(self.target.height), int(self.target.width)
        nx, ny = -(-W // step) + 2, -(-H // step) + 2
        # node k sits at output pixel (k - 0.5) step - 0.5, which is where cv2.resize by ``step``
        # samples source pixel k once the first ``step`` output pixels are cropped
        gx = (np.arange(nx) - 0.5) * step - 0.5
        gy = (np.arange(ny) - 0.5) * step - 0.5
        q = self.pixel_from_pano(np.stack(np.broadcast_arrays(gx[None, :], gy[:, None]), axis=-1))
        good = np.isfinite(q).all(axis=-1)
        if self.image_size is not None:
            w, h = self.image_size
            good &= (q[..., 0] >= 0) & (q[..., 0] <= w - 1) & (q[..., 1] >= 0) & (q[..., 1] <= h - 1)
        q = np.where(good[..., None], q, 0.0).astype(np.float32)
        size = (nx * step, ny * step)
        crop = (slice(step, step + H), slice(step, step + W))
        maps = [cv2.resize(np.ascontiguousarray(q[..., k]), size, interpolation=cv2.INTER_LINEAR)[crop]
                for k in range(2)]
        # valid where all four nodes around the pixel are
        valid = cv2.resize(good.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[crop] > 0.999
        return tuple(np.ascontiguousarray(np.where(valid, m, -1.0).astype(np.float32)) for m in maps)

    # ---- point mapping ----------------------------------------------------------------------
    def ray_from_pano(self, q_pano: ArrayLike) -> NDArray:
        """(..., 2) output pixels -> (..., 3) unit rays in the rig frame."""
        return self.target.unproject(q_pano)

    def pano_from_ray(self, d_rig: ArrayLike) -> NDArray:
        """(..., 3) rig-frame directions -> (..., 2) output pixels."""
        return self.target.project(d_rig)

    def pixel_from_pano(self, q_pano: ArrayLike) -> NDArray:
        """(..., 2) output pixels -> (..., 2) mirror-image pixels; NaN where the mirror does not see."""
        return pixel_from_direction(self.model, self.ray_from_pano(q_pano) @ self.R)  # R^T d for row vectors

    def pano_from_pixel(self, q: ArrayLike) -> NDArray:
        """(..., 2) mirror-image pixels -> (..., 2) output pixels; NaN where the pixel sees no mirror."""
        d_rig = self.model.unproject(q) @ self.R.T
        return self.pano_from_ray(d_rig)

    # ---- images -----------------------------------------------------------------------------
    def __call__(self, image: NDArray, out: NDArray | None = None, interpolation: int = cv2.INTER_LINEAR) -> NDArray:
        """Unwarp ``image`` (h, w[, C]) of any depth OpenCV remaps (uint8, uint16, float32, ...).

        The output has the image's dtype and channels; pixels outside the mirror are 0.
        """
        image = np.asarray(image)
        if self.image_size is not None and (image.shape[1], image.shape[0]) != self.image_size:
            raise PanocalError(f"unwarp: image is {image.shape[1]}x{image.shape[0]} px but the calibration "
                               f"is for {self.image_size[0]}x{self.image_size[1]}")
        if image.ndim == 3 and image.shape[2] > 4:
            planes = [self(np.ascontiguousarray(image[..., k]), interpolation=interpolation)
                      for k in range(image.shape[2])]
            res = np.stack(planes, axis=-1)
            if out is not None:
                out[...] = res
                return out
            return res
        m1, m2 = self._fixed if self._fixed is not None else (self.map_x, self.map_y)
        if image.ndim == 3 and image.shape[2] == 3 and image.dtype in (np.uint8, np.uint16):
            # OpenCV's 4-channel remap is vectorised and its 3-channel one is not: going through
            # BGRA is bit-identical and about 1.7 times faster, conversions included
            four = cv2.remap(cv2.cvtColor(image, cv2.COLOR_BGR2BGRA), m1, m2, interpolation,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            return cv2.cvtColor(four, cv2.COLOR_BGRA2BGR, dst=out)
        return cv2.remap(image, m1, m2, interpolation, dst=out, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    unwarp = __call__


# ---- caching ----------------------------------------------------------------------------------
_MEMORY: OrderedDict[tuple, Unwarper] = OrderedDict()
_MEMORY_SIZE = 16


def clear_memory_cache() -> None:
    """Forget the in-memory tables (the disk cache stays)."""
    _MEMORY.clear()


def default_cache_dir() -> Path:
    """``$PANOCAL_CACHE/remap`` or ``~/.cache/panocal/remap``."""
    root = os.environ.get("PANOCAL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "panocal")
    return Path(root) / "remap"


def table_key(model: CameraModel, spec: PanoramaSpec, image_size) -> str:
    """Hash of everything a table depends on."""
    doc = {"v": TABLE_VERSION, "model": model.to_dict(), "spec": asdict(spec),
           "size": None if image_size is None else list(image_size)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=float).encode()).hexdigest()[:32]


def get_unwarper(model: CameraModel, spec: PanoramaSpec = PanoramaSpec(), image_size=None, *,
                 fixed_point: bool = False, cache_dir: str | os.PathLike | None | bool = True) -> Unwarper:
    """The :class:`Unwarper` for (model, spec, image_size), from memory, the disk cache, or built.

    ``cache_dir=True`` uses :func:`default_cache_dir`; ``None``/``False`` disables the disk cache.
    A corrupt cache file is rebuilt, never trusted (and never unpickled). Models and specs are
    frozen, so the in-memory lookup costs a dictionary access; the disk key (a SHA-256 of the
    calibration, the spec and the size) is computed only on a miss.
    """
    size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
    mem_key = (model, spec, size, bool(fixed_point))
    hit = _MEMORY.get(mem_key)
    if hit is not None:
        _MEMORY.move_to_end(mem_key)
        return hit
    maps = None
    path = None
    if cache_dir:
        path = (default_cache_dir() if cache_dir is True else Path(cache_dir)) / f"{table_key(model, spec, size)}.npz"
        maps = _load_maps(path)
    unwarper = Unwarper(model, spec, size, fixed_point=fixed_point, _maps=maps)
    if unwarper.map_x.shape != (int(unwarper.target.height), int(unwarper.target.width)):
        unwarper = Unwarper(model, spec, size, fixed_point=fixed_point)  # a stale file: rebuild
        maps = None
    if path is not None and maps is None:
        _save_maps(path, unwarper.map_x, unwarper.map_y)
    _MEMORY[mem_key] = unwarper
    while len(_MEMORY) > _MEMORY_SIZE:
        _MEMORY.popitem(last=False)
    return unwarper


def _load_maps(path: Path):
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            maps = (np.ascontiguousarray(z["map_x"]), np.ascontiguousarray(z["map_y"]))
    except (OSError, ValueError, KeyError):
        return None
    if maps[0].dtype != np.float32 or maps[0].shape != maps[1].shape:
        return None
    return maps


def _save_maps(path: Path, map_x: NDArray, map_y: NDArray) -> None:
    try:
        atomic_write(path, lambda fh: np.savez(fh, map_x=map_x, map_y=map_y), fsync=False)
    except OSError:
        pass  # a read-only or full cache directory only costs a rebuild next time
