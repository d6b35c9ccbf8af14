"""HTML primitives of the static site: tables, sections and the page shell.

Pages load plotly.js from one file beside them (`<script src="../plotly.min.js">`), so each page
holds only its figures' JSON and opens offline.
"""
from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime

import plotly.graph_objects as go
import plotly.io as pio

PLOTLY_JS = "plotly.min.js"

# Results may be unpublished: nothing on a page may send a figure off the machine. plotly.js shows a
# "Share chart..." button (upload to Plotly Cloud) unless told not to, and the logo links to plotly.com;
# an empty server URL makes an upload impossible even if a button came back.
PLOT_CONFIG = {"displaylogo": False, "responsive": True, "showSendToCloud": False, "plotlyServerURL": "",
               "modeBarButtonsToRemove": ["sendChartToCloud", "sendDataToCloud"]}


@dataclass
class Cell:
    text: str
    best: bool = False  # marked: bold, like the paper's best-per-column values
    title: str | None = None  # tooltip
    href: str | None = None
    numeric: bool = False


@dataclass
class Table:
    columns: list[str]
    rows: list[list[Cell | str]]
    caption: str = ""
    note: str = ""


@dataclass
class Note:
    """A line of text in place of a figure that has nothing to show yet, or an explanation."""

    text: str
    kind: str = "note"  # note | warn
    link: tuple[str, str] | None = None  # (label, href) appended to the text


Block = go.Figure | Table | Note | str


@dataclass
class Section:
    title: str
    blocks: list[Block] = field(default_factory=list)
    anchor: str = ""
    intro: str = ""


CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1d2433;background:#f6f7fb}
header{background:#1d2433;color:#fff;padding:14px 28px}
header a{color:#9ecbff}
header h1{margin:0;font-size:22px}
header .meta{font-size:13px;opacity:.85;margin-top:4px}
nav{padding:8px 28px;background:#e8ebf3;font-size:14px}
nav a{margin-right:14px;color:#2450a6;text-decoration:none}
main{padding:8px 28px 40px}
section{background:#fff;border-radius:8px;padding:6px 18px 16px;margin:16px 0;box-shadow:0 1px 3px rgba(0,0,0,.08)}
h2{font-size:18px;margin:12px 0 6px}
p.intro{font-size:14px;color:#495266;margin:4px 0 10px;max-width:1100px}
p.note{font-size:14px;color:#495266;background:#f1f3f8;padding:8px 12px;border-radius:6px}
p.warn{font-size:14px;color:#7a4b00;background:#fff4dd;padding:8px 12px;border-radius:6px}
table{border-collapse:collapse;font-size:13.5px;margin:8px 0 4px}
caption{caption-side:top;text-align:left;font-weight:600;padding:4px 0 6px}
th,td{border-bottom:1px solid #dde1ea;padding:5px 10px;text-align:left}
th{background:#f1f3f8}
td.num{text-align:right;font-variant-numeric:tabular-nums}
td.best{font-weight:700;background:#fff6cc}
.tnote{font-size:12.5px;color:#5b6478;margin:2px 0 12px}
.status-completed{color:#0a7d38}.status-running{color:#2450a6}.status-failed{color:#b3261e}.status-pending{color:#6b7280}
.plot{margin:6px 0 14px}
.tablewrap{overflow-x:auto;max-width:100%}
@media (max-width:1000px){main{padding:8px 10px 30px}section{padding:6px 10px 12px}header,nav{padding-left:12px}}
"""

# Below 1000 px a figure of two 3D scenes side by side leaves each too narrow for its axes: stack the
# scenes (each the full width, the figure twice as tall). Runs in the page, after plotly.js drew it.
STACK_JS = """
window.addEventListener('load', function(){
  if (window.innerWidth >= 1000) return;
  for (const el of document.querySelectorAll('.js-plotly-plot')) {
    const lay = el.layout || {};
    const scenes = Object.keys(lay).filter(k => /^scene\\d*$/.test(k)).sort();
    if (scenes.length !== 2) continue;
    const h = (lay.height || 660);
    const upd = {height: 2 * h - 80};
    upd[scenes[0] + '.domain'] = {x: [0, 0.9], y: [0.53, 1]};
    upd[scenes[1] + '.domain'] = {x: [0, 0.9], y: [0, 0.47]};
    const ann = (lay.annotations || []).map((a, i) => i < 2 ? Object.assign({}, a, {x: 0.45, y: i ? 0.48 : 1.0}) : a);
    if (ann.length) upd.annotations = ann;
    Plotly.relayout(el, upd);
  }
});
"""



def esc(s) -> str:
    return html.escape(str(s), quote=True)


def table_html(t: Table) -> str:
    out = ['<div class="tablewrap"><table>']
    if t.caption:
        out.append(f"<caption>{esc(t.caption)}</caption>")
    if any(t.columns):  # a key/value table has no header row
        out.append("<thead><tr>" + "".join(f"<th>{esc(c)}</th>" for c in t.columns) + "</tr></thead>")
    out.append("<tbody>")
    for row in t.rows:
        cells = []
        for c in row:
            c = c if isinstance(c, Cell) else Cell(str(c))
            cls = " ".join(k for k, on in (("num", c.numeric), ("best", c.best)) if on)
            attrs = (f' class="{cls}"' if cls else "") + (f' title="{esc(c.title)}"' if c.title else "")
            text = f"<b>{esc(c.text)}</b>" if c.best else esc(c.text)
            if c.href:
                text = f'<a href="{esc(c.href)}">{text}</a>'
            cells.append(f"<td{attrs}>{text}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table></div>")
    if t.note:
        out.append(f'<p class="tnote">{esc(t.note)}</p>')
    return "".join(out)


def figure_html(fig: go.Figure, div_id: str) -> str:
    body = pio.to_html(
        fig,
        include_plotlyjs=False,
        full_html=False,
        div_id=div_id,
        default_height=f"{int(fig.layout.height or 450)}px",
        config=PLOT_CONFIG,
    )
    return f'<div class="plot">{body}</div>'


def render_page(title: str, sections: Sequence[Section], *, plotly_src: str | None, subtitle: str = "",
                links: Sequence[tuple[str, str]] = (), refresh_s: int | None = None) -> str:
    """A complete HTML document; `plotly_src` is the relative path of plotly.min.js (None: no plots)."""
    now = datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    head = ['<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">',
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            f"<title>{esc(title)}</title><style>{CSS}</style>"]
    if refresh_s:
        head.append(f'<meta http-equiv="refresh" content="{int(refresh_s)}">')
    if plotly_src:
        head.append(f'<script src="{esc(plotly_src)}"></script>')
    head.append("</head><body>")
    top = [f"<header><h1>{esc(title)}</h1>"]
    meta = " · ".join(x for x in (subtitle, f"rendered {now}") if x)
    top.append(f'<div class="meta">{esc(meta)}</div></header>')
    navs = [f'<a href="{esc(h)}">{esc(t)}</a>' for t, h in links]
    navs += [f'<a href="#{esc(s.anchor)}">{esc(s.title)}</a>' for s in sections if s.anchor]
    if navs:
        top.append("<nav>" + "".join(navs) + "</nav>")
    body = ["<main>"]
    n_fig = 0
    for s in sections:
        anchor = f' id="{esc(s.anchor)}"' if s.anchor else ""
        body.append(f"<section{anchor}><h2>{esc(s.title)}</h2>")
        if s.intro:
            body.append(f'<p class="intro">{esc(s.intro)}</p>')
        for b in s.blocks:
            if isinstance(b, go.Figure):
                n_fig += 1
                body.append(figure_html(b, f"plot-{n_fig}"))
            elif isinstance(b, Table):
                body.append(table_html(b))
            elif isinstance(b, Note):
                link = f' <a href="{esc(b.link[1])}">{esc(b.link[0])}</a>' if b.link else ""
                body.append(f'<p class="{esc(b.kind)}">{esc(b.text)}{link}</p>')
            else:
                body.append(f'<p class="intro">{esc(b)}</p>')
        body.append("</section>")
    body.append("</main>")
    if n_fig:
        body.append(f"<script>{STACK_JS}</script>")
    body.append("</body></html>")
    return "\n".join(head + top + body)
