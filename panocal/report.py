"""Small helpers for the HTML pages panocal writes (demo, calibration and rig reports).

Pages are static, self-contained HTML referring to images by relative path; nothing is fetched
from the network.
"""

from __future__ import annotations

import html

__all__ = ["html_page", "img_tag", "figure_tag", "table_html", "camera_markers", "error_norm"]

_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1400px; color: #222; padding: 0 1em; }
h1 { font-weight: 600; } h2 { border-bottom: 1px solid #ddd; padding-bottom: .2em; margin-top: 1.6em; }
figure { display: inline-block; margin: .4em; vertical-align: top; }
figure.overlay { width: 45%; }
figcaption { text-align: center; color: #555; font-size: .9em; }
.stack { position: relative; } .stack img { width: 100%; display: block; }
.stack svg.dots { position: absolute; left: 0; top: 0; width: 100%; height: 100%; }
.dots circle { fill: none; stroke: #ff3b30; stroke-width: 1.5; }
figure.plot img { max-width: 100%; height: auto; }
img { max-width: 100%; }
.scroll { max-width: 100%; overflow-x: auto; }
table { border-collapse: collapse; margin: .5em 0; } td, th { border: 1px solid #ccc; padding: .25em .6em; }
th { background: #f4f4f4; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
.bad { color: #b00020; font-weight: 600; } .ok { color: #0a7d28; }
footer { margin-top: 2em; color: #777; font-size: .85em; }
"""


def img_tag(src: str, alt: str = "", width: str | None = None) -> str:
    w = f' style="width:{html.escape(width)}"' if width else ""
    return f'<img src="{html.escape(src)}" alt="{html.escape(alt or src)}"{w}>'


def figure_tag(src: str, caption: str, alt: str = "", width: str | None = None) -> str:
    """An image with its caption (a ``<figure>`` with a ``<figcaption>``); the caption is escaped."""
    return (f'<figure class="plot">{img_tag(src, alt or caption, width)}'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def camera_markers(ax, centres, names, dims: tuple[int, int] = (0, 1), *, colour: str = "red",
                   label: str = "cameras") -> None:
    """Draw camera centres (N, 3) (m) on ``ax``, projected on the coordinates ``dims`` (0 x, 1 y, 2 z),
    each named; centres that fall on one spot (e.g. one camera above another in a top view) share
    one marker and a label listing them all with the coordinate the view hides, so none is lost."""
    import numpy as np

    C = np.asarray(centres, float).reshape(-1, 3)
    if not len(C):
        return
    hidden = ({0, 1, 2} - set(dims)).pop()
    axis = "xyz"[hidden]
    span = float(np.ptp(C[:, list(dims)], axis=0).max()) if len(C) > 1 else 1.0
    tol = 1e-3 * (span or 1.0)
    groups: list[tuple] = []
    for n, c in zip(names, C):
        p = c[list(dims)]
        for g in groups:
            if np.linalg.norm(g[0] - p) <= tol:
                g[1].append((n, c[hidden]))
                break
        else:
            groups.append((p, [(n, c[hidden])]))
    P = np.array([g[0] for g in groups])
    ax.plot(P[:, 0], P[:, 1], "^", color=colour, mec="k", mew=0.8, ms=9, label=label, zorder=6)
    for p, members in groups:
        text = ", ".join(f"{n} ({axis} {h:+.2f})" for n, h in members) if len(members) > 1 else members[0][0]
        ax.annotate(text, p, xytext=(6, 6), textcoords="offset points", fontsize=8, zorder=7,
                    bbox=dict(boxstyle="round,pad=0.15", facecolor="white", edgecolor="0.6", alpha=0.85))


def error_norm(err_mm, lo_q: float = 1.0, hi_q: float = 99.0):
    """A log colour scale spanning the ``lo_q``-``hi_q`` percentiles of the positive finite errors
    ``err_mm`` (so that the colours use their whole range and few points saturate)."""
    import numpy as np
    from matplotlib.colors import LogNorm

    e = np.asarray(err_mm, float)
    e = e[np.isfinite(e) & (e > 0)]
    if not e.size:
        return LogNorm(vmin=1.0, vmax=10.0)
    lo, hi = np.percentile(e, [lo_q, hi_q])
    lo = max(float(lo), 1e-3)
    return LogNorm(vmin=lo, vmax=max(float(hi), 2 * lo))


def table_html(header: list[str], rows: list[list[object]]) -> str:
    """A table; numbers are right-aligned, strings are escaped."""
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = []
    for row in rows:
        cells = []
        for v in row:
            if isinstance(v, (int, float)):
                cells.append(f'<td class="num">{v:.6g}</td>' if isinstance(v, float) else f'<td class="num">{v}</td>')
            else:
                cells.append(f"<td>{html.escape(str(v))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<div class=\"scroll\"><table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div>"


def html_page(title: str, sections: list[tuple[str, str]], footer: str = "") -> str:
    """A page with a title and (heading, html body) sections. Bodies are trusted HTML built by panocal."""
    parts = [f"<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
             f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"]
    for heading, body in sections:
        parts.append(f"<section><h2>{html.escape(heading)}</h2>{body}</section>")
    if footer:
        parts.append(f"<footer>{html.escape(footer)}</footer>")
    parts.append("</body></html>\n")
    return "".join(parts)


def agg_figure(w_in: float, h_in: float, *, constrained: bool = True):
    """A matplotlib Figure on the Agg canvas (no pyplot, no display, no global backend switch)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=100, layout="constrained" if constrained else None)
    FigureCanvasAgg(fig)
    return fig
