"""Camera models of the paper, and the registry :data:`MODELS` that dispatches on a model's name.

============== =================================== ==========================================
name           class                                paper
============== =================================== ==========================================
line           :class:`LineCamera`                  eq. (1)
line_motion    :class:`LineMotionCamera`            eq. (2)
panorama       :class:`PanoramaCamera`              eqs. (3)-(4), equirectangular or cylindrical
hyperbolic     :class:`HyperbolicCamera`            eqs. (5)-(14), docs/maths.md §1-§2
paraboloid     :class:`ParaboloidCamera`            paraboloidal mirror, telecentric lens (Mei, xi = 1)
unified        :class:`UnifiedCamera`               Mei's unified model with distortion (cv2.omnidir)
kannala_brandt :class:`KannalaBrandtCamera`         fisheye lens, cv2.fisheye / Kalibr pinhole-equi, docs/maths.md §9
============== =================================== ==========================================

The three catadioptric families share the mirror frame, ``to_unified``, ``opencv_params`` and the
EUCM conversion to COLMAP; ``unified`` is the generic central fallback with no metric mirror. Every
family that ``panocal calibrate`` fits says what the calibration needs of it in its own class
(:class:`~panocal.models.family.CalibrationFamily`); :func:`calibratable_families` lists them in the
order model selection tries them.

Every model projects (..., 3) points of its own frame to pixels and back, vectorised over any
leading batch axes; unknown names raise :class:`~panocal.errors.PanocalError`.
"""

from __future__ import annotations

from panocal.errors import PanocalError
from panocal.models.base import CameraModel, param
from panocal.models.family import CalibrationFamily, calibratable_families
from panocal.models.hyperbolic import (
    HyperbolicCamera,
    S_cv_mirror,
    hyperbolic_from_unified,
    hyperbolic_project,
    hyperbolic_unproject,
    unified_from_hyperbolic,
)
from panocal.models.kannala_brandt import KannalaBrandtCamera
from panocal.models.line import LineCamera, LineMotionCamera
from panocal.models.panorama import (
    PanoramaCamera,
    cylinder_point,
    equirect_from_cylinder,
)
from panocal.models.paraboloid import (
    ParaboloidCamera,
    paraboloid_project,
    paraboloid_unproject,
)
from panocal.models.unified import (
    UnifiedCamera,
    unified_lift,
    unified_project,
    unified_unproject,
)

__all__ = [
    "CalibrationFamily",
    "calibratable_families",
    "MODELS",
    "CameraModel",
    "HyperbolicCamera",
    "KannalaBrandtCamera",
    "LineCamera",
    "LineMotionCamera",
    "PanoramaCamera",
    "ParaboloidCamera",
    "S_cv_mirror",
    "UnifiedCamera",
    "cylinder_point",
    "equirect_from_cylinder",
    "get_model",
    "hyperbolic_from_unified",
    "hyperbolic_project",
    "hyperbolic_unproject",
    "paraboloid_project",
    "paraboloid_unproject",
    "param",
    "unified_from_hyperbolic",
    "unified_lift",
    "unified_project",
    "unified_unproject",
]

#: Every model by name. The only place models are listed.
MODELS: dict[str, type[CameraModel]] = {
    cls.name: cls for cls in (LineCamera, LineMotionCamera, PanoramaCamera, HyperbolicCamera, ParaboloidCamera,
                              UnifiedCamera, KannalaBrandtCamera)
}


def get_model(name: str) -> type[CameraModel]:
    """The model class registered under ``name``."""
    try:
        return MODELS[name]
    except KeyError:
        raise PanocalError(f"unknown camera model {name!r}; known models: {', '.join(sorted(MODELS))}") from None
