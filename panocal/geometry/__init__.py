"""Multi-view geometry: poses (:mod:`panocal.geometry.poses`)."""

from panocal.geometry.poses import (
    R_from_rotvec,
    T_from_R_t,
    T_from_rt,
    invert_T,
    rot_x,
    rot_y,
    rot_z,
    rotate,
    rotvec_from_R,
    rt_from_T,
    transform,
)

__all__ = ["R_from_rotvec", "T_from_R_t", "T_from_rt", "invert_T", "rot_x", "rot_y", "rot_z", "rotate", "rotvec_from_R",
           "rt_from_T", "transform"]
