"""Multi-view geometry: poses (:mod:`panocal.geometry.poses`)."""

from panocal.geometry.poses import (
    T_from_R_t,
    T_from_rt,
    invert_T,
    rot_x,
    rot_y,
    rot_z,
    rotate,
    rt_from_T,
    transform,
)

__all__ = ["T_from_R_t", "T_from_rt", "invert_T", "rot_x", "rot_y", "rot_z", "rotate", "rt_from_T", "transform"]
