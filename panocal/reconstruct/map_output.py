"""A map's outputs, and its error against ground truth (docs/maths.md §13).

:func:`write_map` writes into one folder::

    trajectory.tum     every registered set's rig pose, TUM format (time tx ty tz qx qy qz qw: the
                       rig frame's origin and orientation in the world frame, m), which
                       trajectory-evaluation tools (evo, the TUM scripts) read
    map.ply            the landmarks, world frame, m (colour, 1-sigma, the sets that see each)
    colmap/            the bundle-adjusted model: one rig, a frame per set, an image per camera
    summary.json       counts, timings, the error against the truth where there is one
    report.html        the path from above (and its truth), per-set error, the numbers

:func:`trajectory_error` compares a path with the truth after the rigid (and, for the scale, the
similarity) transform that aligns them best: the absolute trajectory error of the TUM benchmark.
"""

from __future__ import annotations

import html
import json
import os
import tempfile
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from panocal.errors import PanocalError
from panocal.io.atomic import atomic_write_text
from panocal.io.names import output_path
from panocal.reconstruct.export import write_ply
from panocal.reconstruct.mapping import rigid_fit
from panocal.report import agg_figure, figure_tag, html_page, table_html

__all__ = ["write_tum", "read_tum", "trajectory_error", "write_map"]


def write_tum(path, times_s: NDArray, T_world_rig: NDArray) -> Path:
    """Write the poses (S, 4, 4) at ``times_s`` (S,) as a TUM trajectory (atomically); NaN poses are left out."""
    lines = ["# panocal map: rig pose per set, world frame (m); time tx ty tz qx qy qz qw"]
    for t, T in zip(times_s, T_world_rig):
        if not np.isfinite(T).all():
            continue
        q = Rotation.from_matrix(T[:3, :3]).as_quat(canonical=True)  # (x, y, z, w), w >= 0
        lines.append(" ".join(f"{v:.9f}" for v in (t, *T[:3, 3], *q)))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_tum(path) -> tuple[NDArray, NDArray]:
    """``(times_s (S,), T_world_rig (S, 4, 4))`` of a TUM trajectory; a bad line is one PanocalError."""
    times, poses = [], []
    for k, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            v = np.array([float(x) for x in line.split()])
        except ValueError:
            raise PanocalError(f"{path}:{k}: not a TUM pose line (time tx ty tz qx qy qz qw)") from None
        if v.shape != (8,) or not np.all(np.isfinite(v)) or not 0.5 < np.linalg.norm(v[4:]) < 2.0:
            raise PanocalError(f"{path}:{k}: a TUM pose needs 8 finite numbers and a unit quaternion")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rotation.from_quat(v[4:]).as_matrix(), v[1:4]
        times.append(v[0])
        poses.append(T)
    return np.array(times), np.array(poses).reshape(-1, 4, 4)


def trajectory_error(T_est: NDArray, T_true: NDArray) -> dict:
    """The error of a path (S, 4, 4) against the truth (S, 4, 4), over the sets finite in both.

    Returns ``ate_rms_m`` (the rms position error after the best rigid alignment), ``ate_max_m``,
    ``rot_rms_deg`` (rotation error after it), ``scale_error`` (|s - 1| of the best similarity
    alignment), ``path_m`` (the true path's length), ``ate_rel`` (ate_rms_m / path_m) and
    ``errors_m`` (per set, NaN where not compared)."""
    ok = np.isfinite(T_est).all(axis=(1, 2)) & np.isfinite(T_true).all(axis=(1, 2))
    out = {"compared": int(ok.sum()), "errors_m": [float("nan")] * len(T_est)}
    if ok.sum() < 3:
        return out
    p, q = T_est[ok, :3, 3], T_true[ok, :3, 3]
    T = rigid_fit(p, q)  # the best rigid alignment q = R p + t (Umeyama without scale)
    R, t = T[:3, :3], T[:3, 3]
    e = np.linalg.norm(p @ R.T + t - q, axis=1)
    # the best similarity alignment shares R; its scale is s = sum b . R a / sum |a|² about the means
    A, B = p - p.mean(axis=0), q - q.mean(axis=0)
    s = float(np.sum(B * (A @ R.T)) / np.sum(A * A))
    dR = np.einsum("sji,sjk->sik", T_true[ok, :3, :3], R @ T_est[ok, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    path = float(np.sum(np.linalg.norm(np.diff(T_true[ok, :3, 3], axis=0), axis=1)))
    errors = np.full(len(T_est), np.nan)
    errors[ok] = e
    out.update(ate_rms_m=float(np.sqrt(np.mean(e**2))), ate_max_m=float(e.max()),
               rot_rms_deg=float(np.sqrt(np.mean(ang**2))), scale_error=abs(s - 1.0), path_m=path,
               ate_rel=float(np.sqrt(np.mean(e**2)) / path) if path > 0 else float("nan"),
               errors_m=[float(v) for v in errors], R_true_est=R.tolist(), t_true_est=t.tolist())
    return out


def _plot(path: Path, result, truth_err: dict | None, T_true: NDArray | None) -> None:
    fig = agg_figure(7.5, 6)
    ax = fig.add_subplot(1, 1, 1)
    X = result.X
    if len(X):
        sel = np.random.default_rng(0).permutation(len(X))[:20000]
        ax.scatter(X[sel, 0], X[sel, 1], s=2.0, c=result.colour[sel] / 255.0, linewidths=0)
    c = result.T_world_rig[:, :3, 3]
    ax.plot(c[:, 0], c[:, 1], "-o", color="tab:blue", ms=2.5, lw=1.2, label="mapped path")
    if T_true is not None and truth_err and "R_true_est" in truth_err:
        R, t = np.array(truth_err["R_true_est"]), np.array(truth_err["t_true_est"])
        q = (T_true[:, :3, 3] - t) @ R  # the truth in the map's frame
        ax.plot(q[:, 0], q[:, 1], "--", color="tab:red", lw=1.0, label="true path")
    for a, b in result.loops:
        ax.plot(c[[a, b], 0], c[[a, b], 1], ":", color="tab:green", lw=0.8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("the map from above: points in their colours, the path, loop closures dotted")
    fig.savefig(path, dpi=100, facecolor="white")


def write_map(out, result, *, times_s: NDArray | None = None, T_true: NDArray | None = None, title: str = "map",
              extra: dict | None = None) -> dict:
    """Write a :class:`~panocal.reconstruct.mapping.MapResult` into the folder ``out`` (see the
    module); ``T_true`` (S, 4, 4) the true rig poses of its sets where known. Returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    S = len(result.set_ids)
    times = np.asarray(times_s if times_s is not None else result.set_ids, float)
    times = np.where(np.isfinite(times), times, np.asarray(result.set_ids, float))
    write_tum(output_path(out, "trajectory.tum"), times, result.T_world_rig)
    write_ply(output_path(out, "map.ply"), result.X, result.colour, result.sigma_m, result.n_sets)
    if result.reconstruction is not None:
        model_dir = output_path(out, "colmap")
        model_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".colmap-", dir=out) as tmp:  # each file whole, then renamed in
            result.reconstruction.write(tmp)
            for f in sorted(Path(tmp).iterdir()):
                os.replace(f, model_dir / f.name)
    err = trajectory_error(result.T_world_rig, T_true) if T_true is not None else None
    summary = {"format": "panocal.map-summary", "version": 1, "sets": S,
               "registered": int(result.registered.sum()), "landmarks": len(result), "loops": len(result.loops),
               "path_m": result.path_length_m(), "stats": result.stats,
               "timings_s": {k: round(float(v), 4) for k, v in result.timings_s.items()},
               "median_sigma_m": float(np.nanmedian(result.sigma_m)) if np.isfinite(result.sigma_m).any() else None,
               "truth": {k: v for k, v in err.items() if k not in ("R_true_est", "t_true_est")} if err else None,
               **(extra or {})}
    atomic_write_text(output_path(out, "summary.json"), json.dumps(summary, indent=2) + "\n")
    _plot(output_path(out, "trajectory.png"), result, err, T_true)
    rows = []
    for k, sid in enumerate(result.set_ids):
        c = result.T_world_rig[k, :3, 3]
        e = err["errors_m"][k] if err and err.get("compared", 0) >= 3 else float("nan")
        rows.append([int(sid), "yes" if result.registered[k] else "no",
                     *(f"{v:.3f}" if np.isfinite(v) else "-" for v in c),
                     f"{1e3 * e:.1f}" if np.isfinite(e) else "-"])
    numbers = (f"{summary['registered']} of {S} sets registered, {summary['landmarks']} points, "
               f"{summary['loops']} loop closure(s), path {summary['path_m']:.2f} m; "
               f"bundle adjustment median residual {result.stats.get('median_residual_px', float('nan')):.3f} px; "
               f"{result.timings_s.get('total', float('nan')):.1f} s")
    if err and "ate_rms_m" in err:
        numbers += (f". Against the truth: trajectory error {1e3 * err['ate_rms_m']:.1f} mm rms "
                    f"({100 * err['ate_rel']:.3f} % of the path), max {1e3 * err['ate_max_m']:.1f} mm, rotation "
                    f"{err['rot_rms_deg']:.3f} deg rms, scale error {100 * err['scale_error']:.3f} %")
    sections = [("Summary", f"<p>{_esc(numbers)}.</p>")]
    rig = result.stats.get("rig") or {}
    if rig.get("refined"):
        rig_rows = [[name, ", ".join(f"{v:+.4f}" for v in c["rotation_deg"]), ", ".join(f"{v:+.3f}" for v in c["centre_mm"]),
                     f"{c['largest_in_sigmas']:.2f}"] for name, c in rig["cameras"].items()]
        sections.append(("Rig", f"<p>Refined in the adjustment, held to the rig calibration's 1-sigmas; each camera's "
                                f"change relative to {_esc(rig['reference'])}, the reference.</p>"
                         + table_html(["camera", "rotation (deg, rig x, y, z)", "centre (mm, rig x, y, z)",
                                       "largest change in 1-sigmas"], rig_rows)))
    page = html_page(f"panocal map: {title}", sections + [
        ("Path", figure_tag("trajectory.png", "The map from above: the points in their colours, the mapped path "
                            "(blue) and, where known, the true path aligned to it (red, dashed); loop closures dotted "
                            "green.")),
        ("Sets", table_html(["set", "registered", "x (m)", "y (m)", "z (m)", "error (mm)"], rows)),
        ("Files", "<p><code>trajectory.tum</code> (TUM: time tx ty tz qx qy qz qw), <code>map.ply</code>, "
                  "<code>colmap/</code> (one rig, a frame per set), <code>summary.json</code>.</p>"),
    ])
    atomic_write_text(output_path(out, "report.html"), page)
    return summary


def _esc(text: str) -> str:
    return html.escape(text)
