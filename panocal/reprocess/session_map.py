"""The map stage of reprocessing: a session's reconstructed sets mapped into one model.

The per-set jobs (:mod:`panocal.reprocess.jobs`, on any executor) leave every set's points as the
mapper reads them (``sets/<index>/map_points.npz``); :func:`map_session` reads them in the
session's order, maps them (:func:`panocal.reconstruct.mapping.build_map`: registration, loop
closure, one bundle adjustment, on this machine) and writes ``OUT/<session>/map/``
(:func:`panocal.reconstruct.map_output.write_map`: ``trajectory.tum``, ``map.ply``, ``colmap/``,
``summary.json``, ``report.html``), with the error against the truth when the session carries one
(:func:`panocal.session.truth.true_rig_poses`: the true rig pose of every set of a synthetic walk).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from panocal.io.calibfile import calibration_from_dict
from panocal.io.names import output_path
from panocal.reconstruct.map_output import write_map
from panocal.reconstruct.map_uncertainty import camera_prior
from panocal.reconstruct.mapping import MapOptions, MappingError, build_map, load_set_points
from panocal.reprocess.jobs import MAP_POINTS, set_dir
from panocal.session.truth import true_rig_poses

__all__ = ["MAP_DIR", "map_session"]

#: the map's folder in a session's output folder
MAP_DIR = "map"


def map_session(run, options: MapOptions = MapOptions(), *,
                progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Map a reprocessed session (a :class:`~panocal.reprocess.runner.SessionRun`) into
    ``<its output folder>/map/``; returns the map's summary (``summary.json``'s contents, with
    ``"folder"``). A set that failed is left out (and counted); fewer than two sets with points is a
    :class:`~panocal.reconstruct.mapping.MappingError`."""
    t0 = time.perf_counter()
    plan = run.plan
    ok = [r for r in sorted(run.results, key=lambda r: r.index) if r.status in ("done", "skipped")]
    sets = []
    for k, r in enumerate(ok):
        sets.append(load_set_points(set_dir(plan.out, r.index) / MAP_POINTS))
        if progress:
            progress("load", k + 1, len(ok))
    if len(sets) < 2:
        raise MappingError(f"{plan.path}: {len(sets)} set(s) reconstructed of {len(run.results)}; a map needs two "
                           "or more")
    priors = {}
    for name, text in plan.calibrations.items():
        src = plan.calibration_sources.get(name, f"{name}.json")
        priors[name] = camera_prior(calibration_from_dict(json.loads(text), source=src))
    result = build_map(sets, options, priors=priors, progress=progress)
    truth = true_rig_poses(plan.manifest, str(Path(plan.path) / "manifest.json"))
    T_true = None
    if truth:
        T_true = np.full((len(sets), 4, 4), np.nan)
        for k, sp in enumerate(sets):
            if sp.set_id in truth:
                T_true[k] = truth[sp.set_id]
    times = np.array([sp.time_s for sp in sets])
    times = times - np.nanmin(times) if np.isfinite(times).any() else None
    out = output_path(plan.out, MAP_DIR)
    summary = write_map(out, result, times_s=times, T_true=T_true, title=plan.name,
                        extra={"session": str(plan.path), "failed_sets": len(run.results) - len(ok),
                               "options": {k: getattr(options, k) for k in options.__dataclass_fields__},
                               "seconds": round(time.perf_counter() - t0, 3)})
    summary["folder"] = str(out)
    return summary
