"""The ground truth a synthetic session carries, read and checked: the true pose of every set.

A session recorded from a moving synthetic world (:mod:`panocal.synth.motion`, through
``panocal capture --driver synthetic --motion`` or :func:`panocal.reprocess.synthetic.synthetic_session`)
has in its manifest's metadata::

    "ground_truth": {"synthetic_seed": 0, "scene": {"kind": "room"}, "motion": "loop",
                     "rate_hz": 2.56, "speed_m_s": 1.2,
                     "T_world_rig": {"0": [[r00, r01, r02, tx], ..., [0, 0, 0, 1]], "1": ...}}

``T_world_rig[<set number>]`` maps points of the rig frame of that set into the world frame of the
scene (m): ``p_world = R p_rig + t``. A static synthetic session has only ``synthetic_seed`` (its
rig frame is the world frame). :func:`true_rig_poses` gives the poses, :func:`moving_truth` the
whole description; both check every value first (finite numbers, a proper rotation, a last row
``0 0 0 1``, set numbers as the manifest writes them, sizes) and raise :class:`GroundTruthError`
with one line naming the manifest and the entry.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
from numpy.typing import NDArray

from panocal.io.limits import MAX_LENGTH_M, short
from panocal.io.names import UnsafeNameError, check_name
from panocal.session.format import SessionError

__all__ = ["GroundTruthError", "true_rig_poses", "moving_truth", "MOTIONS", "SCENES", "MAX_POSES"]

#: the paths and scenes of :mod:`panocal.synth.motion` (not imported: reading a session needs no ray tracer)
MOTIONS = ("loop", "corridor")
SCENES = ("room", "corridor")
#: most poses a session's truth may hold
MAX_POSES = 100_000
#: how far from orthonormal a recorded rotation may be (JSON keeps 17 digits: ~1e-16)
_ORTHO_TOL = 1e-6
_SET_NUMBER = re.compile(r"^(0|[1-9][0-9]{0,17})$")


class GroundTruthError(SessionError):
    """A session's recorded ground truth is malformed (the message names the manifest and the entry)."""


def _pose(v: Any, what: str) -> NDArray:
    """A 4 x 4 list of finite numbers with a proper rotation and a last row 0 0 0 1, as (4, 4) floats."""
    if not (isinstance(v, list) and len(v) == 4 and all(isinstance(r, list) and len(r) == 4 for r in v)):
        raise ValueError(f"{what} must be a 4 x 4 list of numbers, got {short(v, 50)}")
    if any(isinstance(x, bool) or not isinstance(x, (int, float)) for r in v for x in r):
        raise ValueError(f"{what} must hold numbers only, got {short(v, 50)}")
    T = np.array(v, dtype=float)
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what} holds a non-finite number")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-9):
        raise ValueError(f"{what}: the last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > _ORTHO_TOL or np.linalg.det(R) <= 0:
        raise ValueError(f"{what}: the rotation is not a proper orthonormal rotation (|R^T R - I| = {err:.3g}, "
                         f"det {np.linalg.det(R):.3g})")
    if np.max(np.abs(T[:3, 3])) > MAX_LENGTH_M:
        raise ValueError(f"{what}: the translation {T[:3, 3].tolist()} m is beyond {MAX_LENGTH_M:g} m")
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def moving_truth(manifest: dict, source: str = "manifest.json") -> dict[str, Any] | None:
    """A moving synthetic session's ground truth, checked; None for a session without one (a static or
    a real session).

    Returns
    -------
    dict with ``synthetic_seed`` (int), ``scene`` (``{"kind": "room"}`` or ``{"kind": "corridor",
    "length_m": L}``), ``motion`` (``"loop"`` or ``"corridor"``), ``rate_hz``, ``speed_m_s`` (floats
    or None) and ``T_world_rig``: set number -> (4, 4) float array (rig frame of the set -> world, m).

    Raises
    ------
    GroundTruthError : one line, ``<source>: metadata.ground_truth...: <what is wrong>``.
    """
    meta = manifest.get("metadata") if isinstance(manifest, dict) else None
    gt = meta.get("ground_truth") if isinstance(meta, dict) else None
    if not isinstance(gt, dict) or ("T_world_rig" not in gt and "motion" not in gt):
        return None
    key = "metadata.ground_truth"
    try:
        seed = gt.get("synthetic_seed")
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            raise ValueError(f"{key}.synthetic_seed must be a non-negative integer, got {short(seed, 30)}")
        motion = gt.get("motion")
        if motion not in MOTIONS:
            raise ValueError(f"{key}.motion must be one of {', '.join(MOTIONS)}, got {short(motion, 30)}")
        scene = gt.get("scene")
        if not isinstance(scene, dict) or scene.get("kind") not in SCENES:
            raise ValueError(f"{key}.scene must be {{\"kind\": \"room\"}} or {{\"kind\": \"corridor\", "
                             f"\"length_m\": L}}, got {short(scene, 50)}")
        spec: dict[str, Any] = {"kind": scene["kind"]}
        if scene["kind"] == "corridor":
            L = scene.get("length_m")
            if isinstance(L, bool) or not isinstance(L, (int, float)) or not (math.isfinite(L) and 4.0 <= L <= 1000.0):
                raise ValueError(f"{key}.scene.length_m must be a number of metres in [4, 1000], got {short(L, 30)}")
            spec["length_m"] = float(L)
        rates = {}
        for k in ("rate_hz", "speed_m_s"):
            v = gt.get(k)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not (math.isfinite(v) and 0 < v <= 1e4)):
                raise ValueError(f"{key}.{k} must be a positive number, got {short(v, 30)}")
            rates[k] = None if v is None else float(v)
        poses = gt.get("T_world_rig")
        if not isinstance(poses, dict) or not poses:
            raise ValueError(f"{key}.T_world_rig must be an object of set number -> 4 x 4 pose, got "
                             f"{short(poses, 40)}")
        if len(poses) > MAX_POSES:
            raise ValueError(f"{key}.T_world_rig holds {len(poses)} poses, more than {MAX_POSES}")
        out: dict[int, NDArray] = {}
        for name, v in poses.items():
            check_name(name, f"{key}.T_world_rig set number", source)
            if not _SET_NUMBER.match(name):
                raise ValueError(f"{key}.T_world_rig: set number {short(name, 30)} is not a decimal integer")
            out[int(name)] = _pose(v, f"{key}.T_world_rig[{name!r}]")
    except UnsafeNameError as exc:  # check_name's message already names the source
        raise GroundTruthError(str(exc)) from None
    except ValueError as exc:
        raise GroundTruthError(f"{source}: {exc}") from None
    return {"synthetic_seed": int(seed), "scene": spec, "motion": motion, **rates, "T_world_rig": out}


def true_rig_poses(manifest: dict, source: str = "manifest.json") -> dict[int, NDArray] | None:
    """The true pose of every set of a moving synthetic session: set number -> (4, 4) ``T_world_rig``
    (rig frame of the set -> world frame of the scene, m), checked as :func:`moving_truth` does; None
    for a session without one.

    >>> m = {"metadata": {"ground_truth": {"synthetic_seed": 0, "motion": "loop", "scene": {"kind": "room"},
    ...      "T_world_rig": {"0": [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}}}}
    >>> true_rig_poses(m)[0][:3, 3].tolist()
    [0.5, 0.0, 0.0]
    """
    truth = moving_truth(manifest, source)
    return None if truth is None else truth["T_world_rig"]
