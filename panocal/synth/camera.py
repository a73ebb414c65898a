"""The default synthetic catadioptric camera used by tests, benchmarks and the demo."""

from __future__ import annotations

from panocal.models import HyperbolicCamera

__all__ = ["default_camera", "DEFAULT_SIZE"]

#: (width, height) in px of the default synthetic mirror image.
DEFAULT_SIZE = (1280, 1280)


def default_camera(width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1], **overrides) -> HyperbolicCamera:
    """A realistic hyperbolic camera filling a ``width`` x ``height`` image.

    The mirror is the SPEC's test mirror (b/a = 0.833, xi = 0.908) at a 7 cm diameter
    (a = 15 mm, b = 12.5 mm, rim radius 35 mm): it sees from 19.2 degrees above the horizon down to
    64 degrees below it, where the lens' own reflection (the hole) starts. The focal length
    scales with the image so that the rim circle fills 96 % of the shorter side.
    """
    s = min(width, height) / 1280.0
    params = dict(a=0.015, b=0.0125, f=900.0 * s, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0,
                  rim_radius=0.035, hole_radius=90.0 * s)
    params.update(overrides)
    return HyperbolicCamera(**params)
