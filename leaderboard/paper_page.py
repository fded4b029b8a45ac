"""The site's reproduction page, ``paper.html``: the paper's Tables I-VII with measured cells
(leaderboard/paper_tables.py), each cell measured [interval], reported and their difference.

Static like ``index.html``: no network resource, the same Content-Security-Policy, every string
from data escaped.
"""

from __future__ import annotations

import html

from .paper_tables import CELL_LEGEND, MISSING, PaperTable
from .reported import PAPER

CSP = "default-src 'none'; style-src 'unsafe-inline'; base-uri 'none'; form-action 'none'"
CSS = """
body { font: 13px/1.45 system-ui, sans-serif; color: #1d2421; margin: 0 auto; max-width: 1400px;
       padding: 0 24px 24px; }
h1 { font-size: 24px; color: #2f6b45; } h2 { font-size: 18px; margin: 28px 0 4px; }
p.meta { color: #5b6660; margin: 2px 0 8px; }
div.scroll { overflow-x: auto; border: 1px solid #d5dcd7; border-radius: 6px; }
table { border-collapse: collapse; font-variant-numeric: tabular-nums; width: 100%; }
th, td { padding: 3px 8px; border-bottom: 1px solid #d5dcd7; text-align: left; vertical-align: top; }
thead th { background: #eef3ef; }
td.num { text-align: right; white-space: nowrap; }
td.num span { display: block; } span.rep { color: #7a5b00; } span.diff { color: #5b6660; font-size: 12px; }
"""


def esc(s) -> str:
    return html.escape(str(s), quote=True)


def _cell_html(cell) -> str:
    measured, reported, diff = cell.parts()
    return (
        f'<td class="num"><span class="meas" title="measured">{esc(measured)}</span>'
        f'<span class="rep" title="reported in the paper">{esc(reported)}</span>'
        f'<span class="diff" title="measured − reported">{esc(diff if diff != MISSING else "")}</span></td>'
    )


def _table_html(t: PaperTable) -> list[str]:
    head = "".join(f"<th>{esc(h)}</th>" for h in (*t.key_labels, *t.column_labels))
    rows = [
        "<tr>"
        + "".join(f"<td>{esc(k)}</td>" for k in r.keys)
        + "".join(_cell_html(c) for c in r.cells)
        + "</tr>"
        for r in t.rows
    ]
    out = [f'<section id="{esc(t.stem)}"><h2>{esc(t.label)}: {esc(t.title)}</h2>']
    out += [f'<p class="meta">Measured on {esc(p)}.</p>' for p in t.protocols]
    body = "".join(rows)
    out.append(
        f'<div class="scroll"><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'
    )
    out += [f'<p class="meta">{esc(n)}</p>' for n in t.notes]
    out.append(f'<p class="meta"><a href="data/{esc(t.stem)}.csv">rows as CSV</a></p></section>')
    return out


def render_paper_page(tables: list[PaperTable], *, sources: list[str], generated_at: str) -> str:
    """The whole ``paper.html``."""
    src = ", ".join(f"<code>{esc(s)}</code>" for s in sources) or "no results"
    nav = " · ".join(f'<a href="#{esc(t.stem)}">{esc(t.label)}</a>' for t in tables)
    parts = [
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">',
        f'<meta http-equiv="Content-Security-Policy" content="{esc(CSP)}">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        "<title>forestbench: the paper's tables reproduced</title>",
        f"<style>{CSS}</style></head><body>",
        "<h1>The paper's tables, reproduced</h1>",
        f'<p class="meta">{esc(PAPER["authors"])}, <em>{esc(PAPER["title"])}</em>, '
        f'<a href="{esc(PAPER["url"])}">arXiv:{esc(PAPER["arxiv"])}</a>: its Tables I-VII with the rows and '
        "columns it prints, each number measured by forestbench on the paper's protocol (docs/protocols.md) "
        "above the published one and their difference. Generated "
        f'{esc(generated_at)} from {src}. <a href="index.html">The leaderboard</a>.</p>',
        f'<p class="meta">{esc(CELL_LEGEND)} The paper measured on its own hardware (a GTX 1080 for '
        "matching, an RTX 3080 laptop for ForestVO): times differ with the machine.</p>",
        f"<p>{nav}</p>",
    ]
    for t in tables:
        parts += _table_html(t)
    parts.append("</body></html>\n")
    return "\n".join(parts)
