"""The summary report of a reprocessed session: ``OUT/<session>/report.html``.

A table of the sets (status, points, median error against the ground truth when the session has
one, median 1-sigma, rig check, time, problem), a plot of the points per set
(``points_per_set.png``) and a top view of every set's points in the rig frame (``cloud_top.png``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from panocal.io.atomic import atomic_write_text
from panocal.reconstruct.export import read_ply
from panocal.report import agg_figure, camera_markers, render
from panocal.reprocess.jobs import POINTS, set_dir
from panocal.rigs.layout import layout_from_toml

__all__ = ["write_session_report", "MAX_PLOT_POINTS"]

#: the top view draws at most this many points (an even subsample of every set's)
MAX_PLOT_POINTS = 200_000


_STATUS_CLASS = {"failed": "bad", "done": "ok"}


def _mm(v) -> str:
    return "-" if v is None else f"{1e3 * float(v):.1f}"


def _plot_points_per_set(results, path: Path) -> None:
    """Bars of the points of each set; a failed set (no points) gets a hatched red bar the height of
    the axes, labelled "failed", so that it shows."""
    from matplotlib.patches import Patch  # heavy: matplotlib, only when a plot is drawn
    from matplotlib.ticker import MaxNLocator

    fig = agg_figure(8, 3.4)
    ax = fig.subplots()
    idx = np.array([r.index for r in results])
    pts = np.array([r.points for r in results])
    failed = np.array([r.status == "failed" for r in results], bool)
    ax.bar(idx[~failed], pts[~failed], color="#3b7dd8", width=0.8)
    top = max(int(pts[~failed].max()) if (~failed).any() else 0, 1)
    ax.set_ylim(0, 1.12 * top)
    if failed.any():
        ax.bar(idx[failed], np.full(failed.sum(), 1.12 * top), width=0.8, color="#fde7e9", edgecolor="#b00020",
               hatch="//", linewidth=1.2)
        for i in idx[failed]:
            ax.text(i, 0.56 * top, "failed", rotation=90, ha="center", va="center", color="#b00020",
                    fontsize=9, fontweight="bold", bbox=dict(facecolor="white", edgecolor="none", pad=1.5))
        ax.legend(handles=[Patch(color="#3b7dd8", label="points"),
                           Patch(facecolor="#fde7e9", edgecolor="#b00020", hatch="//", label="failed: no points")],
                  loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("set")
    ax.set_ylabel("points")
    n_failed = int(failed.sum())
    ax.set_title(f"points per set ({len(results)} sets" + (f", {n_failed} failed)" if n_failed else ")"))
    fig.savefig(path, dpi=100, facecolor="white")


def _merged_cloud(out: Path, results) -> tuple[np.ndarray, np.ndarray]:

    Xs, cols = [], []
    for r in results:
        if r.status == "failed":
            continue
        try:
            c = read_ply(set_dir(out, r.index) / POINTS)
        except Exception:  # a damaged file shows as a gap in the plot, not a failed report
            continue
        Xs.append(np.stack([c["x"], c["y"], c["z"]], axis=1))
        cols.append(np.stack([c["red"], c["green"], c["blue"]], axis=1))
    if not Xs:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    X, col = np.concatenate(Xs), np.concatenate(cols)
    if len(X) > MAX_PLOT_POINTS:
        keep = np.linspace(0, len(X) - 1, MAX_PLOT_POINTS).astype(int)
        X, col = X[keep], col[keep]
    return X, col


def _plot_top_view(X: np.ndarray, col: np.ndarray, centres: np.ndarray, path: Path, title: str,
                   names=None) -> None:
    """Top view of the points X (N, 3) (rig frame, m) in their colours col (N, 3) uint8, with the
    cameras' centres (M, 3) named (cameras one above the other share a marker and a label)."""

    fig = agg_figure(7, 6)
    ax = fig.subplots()
    if len(X):
        ax.scatter(X[:, 0], X[:, 1], c=col / 255.0, s=2 if len(X) > 20_000 else 6, linewidths=0)
    if len(centres):
        camera_markers(ax, centres, list(names) if names is not None else [str(i) for i in range(len(centres))])
        ax.legend(loc="upper right")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    fig.savefig(path, dpi=100, facecolor="white")


def write_session_report(run) -> Path:
    """Write ``report.html`` and its two plots for a :class:`~panocal.reprocess.runner.SessionRun`."""

    p = run.plan
    out = p.out
    out.mkdir(parents=True, exist_ok=True)
    results = sorted(run.results, key=lambda r: r.index)
    _plot_points_per_set(results, out / "points_per_set.png")
    X, col = _merged_cloud(out, results)
    try:
        lay = layout_from_toml(p.layout_text, p.layout_source)
        centres, names = lay.centres, list(lay.names)
    except Exception:
        centres, names = np.zeros((0, 3)), []
    _plot_top_view(X, col, centres, out / "cloud_top.png",
                   f"{len(X)} points of {sum(r.status != 'failed' for r in results)} sets, top view (rig frame)",
                   names=names)

    gt = p.ground_truth is not None
    header = ["set", "status", "points"] + (["median error mm"] if gt else []) + \
             ["median 1-sigma mm", "rig check", "time s", "problem"]
    rows = []
    for r in results:
        status = {"text": r.status, "class": _STATUS_CLASS[r.status]} if r.status in _STATUS_CLASS else r.status
        row = [r.index, status, r.points] + ([_mm(r.median_error_m)] if gt else [])
        row += [_mm(r.median_sigma_m), r.rig_check or "-", round(float(r.seconds), 2), r.message or ""]
        rows.append(row)
    n = {s: run.count(s) for s in ("done", "skipped", "failed")}
    pts = [r.points for r in results if r.status != "failed"]
    errs = [r.median_error_m for r in results if r.median_error_m is not None]
    page = render("reprocess.html.j2", title=f"reprocess: {p.name}", path=str(p.path), session_id=p.session_id,
                  n_sets=len(results), cameras=p.manifest.get("cameras") or [], created=str(p.manifest.get("created")),
                  status=str(p.manifest.get("status")), layout=p.layout_name, n=n, points=sum(pts),
                  median_points=int(np.median(pts)) if pts else None,
                  median_error_mm=f"{1e3 * float(np.median(errs)):.1f}" if errs else None,
                  executor=run.executor, seconds=f"{run.seconds:.1f}", check=p.rig_check, header=header, rows=rows,
                  calibrations=[[cam, p.calibration_sources.get(cam, "")] for cam in sorted(p.calibrations)],
                  footer=f"started {run.started}, finished {run.finished}; outputs in sets/<index>/")
    return atomic_write_text(out / "report.html", page)
