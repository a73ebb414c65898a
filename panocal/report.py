"""Small helpers for the HTML pages panocal writes (demo, calibration and rig reports).

Pages are static, self-contained HTML referring to images by relative path; nothing is fetched
from the network.
"""

from __future__ import annotations

import html

__all__ = ["html_page", "img_tag", "table_html"]

_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1400px; color: #222; padding: 0 1em; }
h1 { font-weight: 600; } h2 { border-bottom: 1px solid #ddd; padding-bottom: .2em; margin-top: 1.6em; }
figure { display: inline-block; margin: .4em; vertical-align: top; }
figure.overlay { width: 45%; }
figcaption { text-align: center; color: #555; font-size: .9em; }
.stack { position: relative; } .stack img { width: 100%; display: block; }
.stack svg.dots { position: absolute; left: 0; top: 0; width: 100%; height: 100%; }
.dots circle { fill: none; stroke: #ff3b30; stroke-width: 1.5; }
table { border-collapse: collapse; margin: .5em 0; } td, th { border: 1px solid #ccc; padding: .25em .6em; }
th { background: #f4f4f4; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
.bad { color: #b00020; font-weight: 600; } .ok { color: #0a7d28; }
footer { margin-top: 2em; color: #777; font-size: .85em; }
"""


def img_tag(src: str, alt: str = "", width: str | None = None) -> str:
    w = f' style="width:{html.escape(width)}"' if width else ""
    return f'<img src="{html.escape(src)}" alt="{html.escape(alt or src)}"{w}>'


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
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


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
