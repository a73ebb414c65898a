"""The HTML pages panocal writes (demo, calibration, compare, rig, feasibility and reprocess reports).

Pages are Jinja2 templates in ``panocal/templates`` extending one base template (``base.html.j2``:
the head, the shared CSS, the header and the footer), so every page looks the same; autoescape is
on. They are static, self-contained HTML referring to images by relative path; nothing is fetched
from the network.
"""

from __future__ import annotations

import functools
import html
import numpy as np

from markupsafe import Markup

__all__ = ["html_page", "img_tag", "figure_tag", "table_html", "camera_markers", "error_norm", "render", "Markup"]


def _escape(v) -> Markup:
    """Every value a template prints: Markup as it is, anything else escaped as :func:`html.escape`
    does (quotes too), so a name with ``<script>`` in it shows as text."""
    if hasattr(v, "__html__"):
        return Markup(v.__html__())
    return Markup(html.escape(str(v)))


def _num(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


@functools.cache
def _environment():
    """The pages' templates (``panocal/templates``): ``base.html.j2`` holds the head, the shared CSS,
    the header and the footer that every page extends. Autoescape is on (and every value goes
    through :func:`_escape`); nothing is fetched from the network. Built on first use: a command
    that writes no page does not import Jinja2 (about 40 ms of every ``panocal calibrate``)."""
    from jinja2 import Environment, PackageLoader, StrictUndefined  # only where a page is written

    env = Environment(loader=PackageLoader("panocal", "templates"), autoescape=True, undefined=StrictUndefined,
                      finalize=_escape, keep_trailing_newline=True)
    env.filters["num"] = _num
    env.tests["pynumber"] = lambda v: isinstance(v, (int, float))
    return env


@functools.cache
def _macros():
    return _environment().get_template("macros.html.j2").module


def render(template: str, **context) -> str:
    """The page ``template`` (a file of ``panocal/templates`` that extends ``base.html.j2``) filled
    with ``context`` (``title`` and ``footer`` are the base's)."""
    context.setdefault("footer", "")
    return _environment().get_template(template).render(**context) + "\n"


def img_tag(src: str, alt: str = "", width: str | None = None) -> str:
    """An ``<img>``; every attribute escaped."""
    return str(_macros().img(src, alt, width))


def figure_tag(src: str, caption: str, alt: str = "", width: str | None = None) -> str:
    """An image with its caption (a ``<figure>`` with a ``<figcaption>``); the caption is escaped."""
    return str(_macros().figure(src, caption, alt, width))


def camera_markers(ax, centres, names, dims: tuple[int, int] = (0, 1), *, colour: str = "red",
                   label: str = "cameras") -> None:
    """Draw camera centres (N, 3) (m) on ``ax``, projected on the coordinates ``dims`` (0 x, 1 y, 2 z),
    each named; centres that fall on one spot (e.g. one camera above another in a top view) share
    one marker and a label listing them all with the coordinate the view hides, so none is lost."""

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
    from matplotlib.colors import LogNorm  # heavy: matplotlib, only when a plot is drawn

    e = np.asarray(err_mm, float)
    e = e[np.isfinite(e) & (e > 0)]
    if not e.size:
        return LogNorm(vmin=1.0, vmax=10.0)
    lo, hi = np.percentile(e, [lo_q, hi_q])
    lo = max(float(lo), 1e-3)
    return LogNorm(vmin=lo, vmax=max(float(hi), 2 * lo))


def table_html(header: list[str], rows: list[list[object]]) -> str:
    """A table; numbers are right-aligned, strings are escaped (Markup cells are kept)."""
    return str(_macros().table(header, rows))


def html_page(title: str, sections: list[tuple[str, str]], footer: str = "") -> str:
    """A page (``sections.html.j2``, extending the base template) with a title and (heading, html body)
    sections. Bodies are trusted HTML built by panocal (its values escaped where they were built)."""
    return render("sections.html.j2", title=title, footer=footer,
                  sections=[(heading, Markup(body)) for heading, body in sections])


def agg_figure(w_in: float, h_in: float, *, constrained: bool = True):
    """A matplotlib Figure on the Agg canvas (no pyplot, no display, no global backend switch)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # heavy: matplotlib, only when a plot is drawn
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=100, layout="constrained" if constrained else None)
    FigureCanvasAgg(fig)
    return fig
