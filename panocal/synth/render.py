"""Ray-traced catadioptric images with the defects of real ones.

:func:`render_mirror_image` traces every pixel through a camera model (``model.rays``), asks a
*shader* for the radiance along each ray, and adds what a real camera adds: antialiasing (adaptive
supersampling where the image has edges), optical blur, vignetting, the black disc where the lens
sees itself, a dark mirror housing outside the rim, and shot plus read noise. Everything random is
drawn from the ``rng`` passed in, so a render is deterministic given its seed.

A shader is any callable ``shade(o, d) -> radiance`` taking ray origins and unit directions
(N, 3) in the model's frame and returning (N,) or (N, C) linear radiance in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from panocal.errors import ParameterError

__all__ = ["ImageEffects", "render_mirror_image", "to_dtype", "Shader"]

Shader = Callable[[NDArray, NDArray], NDArray]


@dataclass(frozen=True)
class ImageEffects:
    """Defects added to a rendered image. All zero gives the ideal (still antialiased) image.

    Attributes
    ----------
    blur_sigma_px : Gaussian optical blur, px.
    vignetting : relative brightness lost at the rim circle (cos⁴-like radial falloff); 0.3 -> 30 %.
    read_noise : standard deviation of additive Gaussian noise, fraction of full scale.
    shot_noise : Poisson-like noise; standard deviation sqrt(shot_noise * value).
    housing : radiance of the mirror housing outside the rim and of the lens in the hole.
    dtype : ``"uint8"``, ``"uint16"`` or ``"float32"`` (linear, 0..1).
    """

    blur_sigma_px: float = 0.6
    vignetting: float = 0.25
    read_noise: float = 0.006
    shot_noise: float = 0.002
    housing: float = 0.02
    dtype: str = "uint8"

    @classmethod
    def ideal(cls, dtype: str = "float32") -> "ImageEffects":
        return cls(blur_sigma_px=0.0, vignetting=0.0, read_noise=0.0, shot_noise=0.0, housing=0.0, dtype=dtype)


def to_dtype(img: NDArray, dtype: str) -> NDArray:
    """Linear float image in [0, 1] -> ``dtype`` (rounded and clipped for integers)."""
    if dtype == "float32":
        return img.astype(np.float32)
    if dtype == "uint8":
        return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    if dtype == "uint16":
        return np.clip(np.rint(img * 65535.0), 0, 65535).astype(np.uint16)
    raise ParameterError(f"render: dtype must be uint8, uint16 or float32, got {dtype!r}")


def _shade_pixels(model, shade: Shader, q: NDArray, channels: int | None) -> tuple[NDArray, NDArray]:
    """Radiance (N[,C]) and validity (N,) of pixels q (N, 2)."""
    o, d = model.rays(q)
    ok = np.isfinite(d[:, 0])
    n = q.shape[0]
    out = np.zeros((n,) if channels is None else (n, channels))
    if ok.any():
        out[ok] = shade(o[ok], d[ok])
    return out, ok


def render_mirror_image(model, width: int, height: int, shade: Shader, *, rng: np.random.Generator,
                        effects: ImageEffects = ImageEffects(), supersample: int = 4,
                        channels: int | None = None, edge_threshold: float = 0.02) -> NDArray:
    """Render the image a catadioptric camera takes of the world described by ``shade``.

    Parameters
    ----------
    model : a camera model with ``rays(q)`` (e.g. :class:`~panocal.models.HyperbolicCamera`).
    width, height : image size, px.
    shade : the shader (see the module docstring).
    rng : random generator for the noise.
    effects : defects to add.
    supersample : samples per pixel side where the image has edges (1 disables antialiasing).
    channels : None for grey, 3 for colour (the shader must then return (N, 3)).
    edge_threshold : local contrast above which a pixel is supersampled.

    Returns
    -------
    (height, width[, channels]) image of ``effects.dtype``.
    """
    ys, xs = np.mgrid[0:height, 0:width]
    q = np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(float)
    val, ok = _shade_pixels(model, shade, q, channels)
    shape = (height, width) if channels is None else (height, width, channels)
    img = val.reshape(shape)
    valid = ok.reshape(height, width).astype(np.float32)

    if supersample > 1:
        grey = img if channels is None else img.mean(axis=-1)
        # pixels whose 3x3 neighbourhood varies, or that straddle the mirror's edge, get supersampled
        k = np.ones((3, 3), np.uint8)
        g32 = grey.astype(np.float32)
        contrast = cv2.dilate(g32, k) - cv2.erode(g32, k)
        edge = (contrast > edge_threshold) | ((cv2.dilate(valid, k) - cv2.erode(valid, k)) > 0)
        idx = np.flatnonzero(edge.ravel())
        if idx.size:
            s = supersample
            offs = (np.arange(s) + 0.5) / s - 0.5
            ox, oy = np.meshgrid(offs, offs)
            sub = (q[idx, None, :] + np.stack([ox.ravel(), oy.ravel()], -1)[None]).reshape(-1, 2)
            sv, sok = _shade_pixels(model, shade, sub, channels)
            # invalid sub-samples show the housing / lens, so the mirror's edge is antialiased too
            if channels is None:
                sv = np.where(sok, sv, effects.housing).reshape(idx.size, s * s).mean(axis=1)
            else:
                sv = np.where(sok[:, None], sv, effects.housing).reshape(idx.size, s * s, channels).mean(axis=1)
            flat = img.reshape(height * width, -1) if channels is not None else img.reshape(-1)
            flat[idx] = sv
            vflat = valid.reshape(-1)
            vflat[idx] = sok.reshape(idx.size, s * s).mean(axis=1)
    # pixels that see no mirror at all show the housing (outside the rim) or the lens (the hole)
    if channels is None:
        img = np.where(valid > 0, img, effects.housing)
    else:
        img = np.where((valid > 0)[..., None], img, effects.housing)

    if effects.vignetting:
        r = np.hypot(xs - getattr(model, "cx", width / 2), ys - getattr(model, "cy", height / 2))
        r_rim = getattr(model, "rim_image_radius", None) if getattr(model, "rim_radius", None) else None
        r_rim = r_rim or 0.5 * min(width, height)
        fall = 1.0 - effects.vignetting * np.clip(r / r_rim, 0, 1.5) ** 4
        img = img * (fall if channels is None else fall[..., None])
    if effects.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), effects.blur_sigma_px)
    if effects.shot_noise or effects.read_noise:
        sd = np.sqrt(effects.read_noise**2 + effects.shot_noise * np.clip(img, 0, None))
        img = img + sd * rng.standard_normal(img.shape)
    return to_dtype(np.clip(img, 0.0, 1.0), effects.dtype)
