"""Synthetic recorded sessions with known ground truth, for the tests, the benchmark and trying things out.

:func:`synthetic_session` renders the synthetic room once for a layout's cameras
(:func:`panocal.capture.synthetic.synthetic_rig`), writes each camera's exact rig calibration, and
records a session whose every set is the rendered images with a little sensor noise of its own
(seeded), so sets differ but all can be reconstructed. The manifest's metadata names the scene's
seed (``ground_truth.synthetic_seed``), so reprocessing measures every set against the true surfaces.

With ``motion="loop"`` or ``"corridor"`` the rig walks (:mod:`panocal.synth.motion`): set ``k`` is
rendered at its own pose, and the manifest's ``ground_truth`` records the scene, the path and every
set's true pose (:func:`panocal.session.truth.true_rig_poses` reads them back).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from panocal.capture.synthetic import exact_calibrations, synthetic_rig
from panocal.errors import ParameterError
from panocal.rigs.layout import load_layout
from panocal.session import CaptureSet, SessionWriter
from panocal.synth.motion import make_moving_world

__all__ = ["synthetic_session"]


def synthetic_session(path: str | os.PathLike, *, layout: str = "vertical-square", sets: int = 3, size: int = 256,
                      seed: int = 0, noise: float = 2.0, world=None,
                      drop: Mapping[int, Sequence[str]] | None = None, motion: str | None = None,
                      supersample: int = 2) -> Path:
    """Record a synthetic session at ``path`` (a new folder).

    Parameters
    ----------
    path : the session folder to create.
    layout : a layout file or built-in name.
    sets : number of sets.
    size : image width and height, px.
    seed : seed of the scene (the ground truth) and of the noise.
    noise : standard deviation of each set's added noise, grey levels (0: every set the same).
    world : a world from :func:`panocal.capture.synthetic.synthetic_rig` to reuse (it must match
        ``layout``, ``size`` and ``seed``); with ``motion``, a
        :class:`panocal.synth.motion.MovingWorld` of ``sets`` sets to reuse instead.
    drop : set number -> cameras whose frames that set lacks (as if they had been dropped).
    motion : None for a static rig (every set the same view); ``"loop"`` or ``"corridor"`` for a rig
        walking :func:`panocal.synth.motion.make_moving_world`'s path, each set rendered at its own
        pose. The manifest's ``ground_truth`` then also holds the scene, the path and every set's
        true ``T_world_rig`` (read back by :func:`panocal.session.truth.true_rig_poses`).
    supersample : with ``motion``: the renderer's samples per pixel side at edges (1 is about 3
        times faster than 2).

    Returns
    -------
    Path : the session folder.
    """

    lay = load_layout(layout)
    if motion is None:
        drivers, world = synthetic_rig(lay, size=size, seed=seed, noise=noise, world=world)
        truth = {"synthetic_seed": int(seed)}
    else:
        if world is None:
            world = make_moving_world(motion, n_sets=sets, size=(size, size), seed=seed, layout=lay,
                                      supersample=supersample)
        elif world.kind != motion or len(world) != sets:
            raise ParameterError(f"synthetic session: the moving world given is a {world.kind} of {len(world)} "
                                 f"sets, asked for a {motion} of {sets}")
        drivers, world = synthetic_rig(lay, seed=seed, noise=noise, motion=world)
        truth = world.ground_truth()
    rig = world.rig
    with tempfile.TemporaryDirectory() as tmp:
        calibs = exact_calibrations(rig, lay.name, size, tmp)
        with SessionWriter(path, cameras=lay.names, rig_layout=layout, calibrations=calibs,
                           metadata={"driver": "synthetic", "rig": lay.name, "seed": int(seed),
                                     "ground_truth": truth}) as w:
            for d in drivers.values():  # a frame per grab, each with its own noise
                d.set_trigger_mode("software")
                d.open()
            try:
                for k in range(sets):
                    lost = (drop or {}).get(k, ())
                    if motion is None:
                        frames = {n: d.grab() for n, d in drivers.items() if n not in lost}
                    else:  # every camera moves on to the next set's view, a dropped frame too
                        frames = {n: f for n, f in ((n, d.grab()) for n, d in drivers.items()) if n not in lost}
                    w.write_set(CaptureSet.from_frames(k, frames, lay.names))
            finally:
                for d in drivers.values():
                    d.close()
    return Path(path)
