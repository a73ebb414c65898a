"""The default synthetic catadioptric camera used by tests, benchmarks and the demo."""

from __future__ import annotations

from panocal.models import HyperbolicCamera, ParaboloidCamera, UnifiedCamera

__all__ = ["DEFAULT_SIZE", "default_camera", "default_paraboloid", "default_unified"]

#: (width, height) in px of the default synthetic mirror image.
DEFAULT_SIZE = (1280, 1280)


def default_camera(width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1], **overrides) -> HyperbolicCamera:
    """A realistic hyperbolic camera filling a ``width`` x ``height`` image.

    The mirror is the test mirror of docs/maths.md §1 (b/a = 0.833, xi = 0.908) at a 7 cm diameter
    (a = 15 mm, b = 12.5 mm, rim radius 35 mm): it sees from 19.2 degrees above the horizon down to
    64 degrees below it, where the lens' own reflection (the hole) starts. The focal length
    scales with the image so that the rim circle fills 96 % of the shorter side.
    """
    s = min(width, height) / 1280.0
    params = dict(a=0.015, b=0.0125, f=900.0 * s, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0,
                  rim_radius=0.035, hole_radius=90.0 * s)
    params.update(overrides)
    return HyperbolicCamera(**params)


def default_paraboloid(width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1], **overrides) -> ParaboloidCamera:
    """A realistic paraboloid camera (telecentric lens) filling a ``width`` x ``height`` image.

    The mirror (h = 25 mm, rim radius 35 mm: 7 cm across) sees from 18.9 degrees above the horizon
    down to 66.8 degrees below it, where the lens' own reflection (the hole, 90 px at 1280 px)
    starts. The magnification scales with the image so that the rim circle fills 96 % of the
    shorter side (614.4 px at 1280 px: gamma = 438.9 px).
    """
    s = min(width, height) / 1280.0
    params = {"h": 0.025, "magnification": 0.96 * 640.0 * s / 0.035, "cx": (width - 1) / 2.0,
              "cy": (height - 1) / 2.0, "rim_radius": 0.035, "hole_radius": 90.0 * s}
    params.update(overrides)
    return ParaboloidCamera(**params)


def default_unified(width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1], **overrides) -> UnifiedCamera:
    """A fisheye-like central camera in the unified model (xi = 1.6 > 1, some radial distortion) filling
    a ``width`` x ``height`` image: gamma scales with the image, the rim (an image radius) at 96 % of the
    shorter side's half (it sees from 17.0 degrees above the horizon to 74.1 below), the hole at 90 px per 1280 px."""
    s = min(width, height) / 1280.0
    params = {"xi": 1.6, "gamma": 840.0 * s, "cx": (width - 1) / 2.0, "cy": (height - 1) / 2.0,
              "rim_radius": 0.96 * 640.0 * s, "hole_radius": 90.0 * s, "distortion": (0.04, -0.002, 0.0, 0.0)}
    params.update(overrides)
    return UnifiedCamera(**params)
