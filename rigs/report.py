"""The rig check as pictures: where every camera is against its layout place, and how tilted.

:func:`write_check_report` writes ``rig.png`` (top and side views of the layout's places and the
measured centres, with each camera's offset drawn magnified and its axis tilt as a needle) and
``index.html`` (the plot and the check's table; the template ``rig_check.html.j2``).
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np

from panocal.io.atomic import atomic_write_bytes, atomic_write_text
from panocal.report import agg_figure, render
from panocal.rigs.check import RigCheck

__all__ = ["write_check_report"]

_COLOURS = {"ok": "#2a9d3f", "tilted": "#e0a000", "refused": "#d62828", "displaced": "#d62828", "missing": "#888888"}


def _plot(check: RigCheck) -> bytes:
    lay = check.layout
    C = lay.centres
    span = float(max(np.ptp(C, axis=0).max(), 0.1))
    # offsets are millimetres on a rig of decimetres: magnify them so that a tolerance's worth
    # shows as a tenth of the rig
    tol = max(c.offset_mm for c in lay.cameras)
    mag = 0.1 * span / (1e-3 * tol)
    fig = agg_figure(10, 4.8)
    axes = fig.subplots(1, 2)
    for ax, (i, j, title) in zip(axes, ((0, 1, "top view (x, y)"), (0, 2, "side view (x, z)"))):
        ax.set_title(f"{title}; offsets x{mag:.0f}")
        seen: dict[tuple, int] = {}
        for spec, cc in zip(lay.cameras, check.cameras):
            p = spec.position
            key = (round(float(p[i]), 6), round(float(p[j]), 6))
            stack = seen[key] = seen.get(key, -1) + 1  # cameras one above the other in this view
            colour = _COLOURS[cc.status]
            # the tolerance circle, magnified like the offsets
            ax.add_patch(_circle((p[i], p[j]), mag * 1e-3 * cc.offset_tol_mm, colour))
            ax.plot(p[i], p[j], "+", color="k", ms=8)
            if cc.T_rig_cam is not None:
                q = p + mag * 1e-3 * np.asarray(cc.offset_mm)
                ax.plot([p[i], q[i]], [p[j], q[j]], "-", color=colour, lw=1.5)
                ax.plot(q[i], q[j], "o", color=colour, ms=6)
                z = np.asarray(cc.T_rig_cam)[:3, 2]
                if j == 2:  # the axis, its deviation from +z magnified 10 times
                    a = np.array([10 * z[i], 1.0])
                    a *= 0.2 * span / np.linalg.norm(a)
                    ax.plot([q[i], q[i] + a[0]], [q[j], q[j] + a[1]], "-", color=colour, lw=1)
                elif np.hypot(z[0], z[1]) > 0:  # which way it leans, a tolerance's worth a tenth of the rig
                    n = z[:2] / np.hypot(z[0], z[1]) * 0.1 * span * cc.tilt_deg / cc.tilt_tol_deg
                    ax.plot([q[0], q[0] + n[0]], [q[1], q[1] + n[1]], "-", color=colour, lw=1)
            ax.annotate(f"{spec.name} {cc.status}", (p[i], p[j]), textcoords="offset points", xytext=(6, 6 + 12 * stack),
                        fontsize=9, color=colour)
        ax.set_aspect("equal", adjustable="datalim")
        ax.margins(0.25)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, facecolor="white")
    return buf.getvalue()


def _circle(xy, r, colour):
    from matplotlib.patches import Circle  # heavy: matplotlib, only when a plot is drawn

    return Circle(xy, r, fill=False, ls="--", lw=0.8, color=colour, alpha=0.7)


def write_check_report(check: RigCheck, out_dir) -> Path:
    """Write ``rig.png``, ``rig-check.json`` and ``index.html`` into ``out_dir``; returns the page."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "rig.png", _plot(check), fsync=False)
    atomic_write_text(out / "rig-check.json", json.dumps(check.to_json_dict(), indent=2) + "\n")
    rows = []
    for c in check.cameras:
        rows.append([c.name, c.status, round(c.tilt_deg, 4) if math.isfinite(c.tilt_deg) else "-", c.tilt_tol_deg,
                     round(c.offset_norm_mm, 3) if math.isfinite(c.offset_norm_mm) else "-", c.offset_tol_mm,
                     c.note])
    page = render("rig_check.html.j2", title=f"rig check: {check.layout.name}", check=check, rows=rows,
                  caption="+: each camera's place in the layout; dot: its calibrated centre, the offset magnified "
                          "as the titles say; dashed circle: the offset tolerance, magnified alike; line from the dot: "
                          "the camera's axis (side view, its lean magnified 10 times) or the way it leans (top view, "
                          "a tolerance's worth drawn a tenth of the rig). Colours: green ok, amber tilted, red "
                          "refused or displaced, grey missing.",
                  footer=f"layout: {check.layout.source}")
    return atomic_write_text(out / "index.html", page)
