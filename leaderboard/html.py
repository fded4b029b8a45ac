"""Render the leaderboard as one static ``index.html``.

No external resources: CSS and the sorting script are inline, images are relative PNG paths,
and a Content-Security-Policy forbids loading anything from the network. Every string that
comes from data (names, configs, paths, numbers) goes through :func:`esc` (html.escape);
ids and class names are generated here from a safe alphabet.
"""

from __future__ import annotations

import html

from .cells import INTERVALS_NOTE, MISSING, NO_PLOTS_NOTE, REPORTED, REPORTED_SECTION, Cell, Row, Table, plain
from .provenance import pretty_json
from .reported import PAPER, REPORTED_LABEL
from .results import RUNS_COLUMNS, Results

CSP = (
    "default-src 'none'; img-src 'self' file: data:; style-src 'unsafe-inline'; "
    "script-src 'unsafe-inline'; base-uri 'none'; form-action 'none'"
)


def esc(s) -> str:
    return html.escape(str(s), quote=True)


CSS = """
:root {
  --fg:#1d2421; --muted:#5b6660; --line:#d5dcd7; --head:#eef3ef; --rep:#fff6e0; --repline:#e3c77a;
  --acc:#2f6b45;
}
* { box-sizing: border-box; }
body {
  font: 13px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--fg); margin: 0;
  background: #fbfcfb;
}
header, main, footer { max-width: 1400px; margin: 0 auto; padding: 0 24px; }
header { padding-top: 20px; border-bottom: 1px solid var(--line); }
h1 { margin: 0 0 4px; font-size: 24px; color: var(--acc); }
h2 { margin: 32px 0 8px; font-size: 20px; border-bottom: 2px solid var(--acc); padding-bottom: 4px; }
h3 { margin: 22px 0 4px; font-size: 16px; }
p.caption, .meta { color: var(--muted); margin: 2px 0 8px; }
p.note { color: var(--muted); margin: 4px 0 8px; font-size: 12px; }
nav ul { display: flex; flex-wrap: wrap; gap: 4px 16px; padding: 0; list-style: none; margin: 8px 0 12px; }
nav a, a { color: var(--acc); }
.badge {
  display: inline-block; padding: 0 6px; border-radius: 8px; font-size: 12px; border: 1px solid var(--line);
}
.badge.reported { background: var(--rep); border-color: var(--repline); }
.badge.measured { background: #e6f2ea; border-color: #9cc8aa; }
.badge.flag { background: #fdeee0; border-color: #e0a774; white-space: nowrap; }
.scroll { overflow-x: auto; border: 1px solid var(--line); border-radius: 6px; background: #fff; }
table.lb { border-collapse: collapse; width: 100%; font-variant-numeric: tabular-nums; }
table.lb th, table.lb td {
  padding: 3px 7px; border-bottom: 1px solid var(--line); white-space: nowrap; text-align: left;
}
table.lb td.num, table.lb th.num { text-align: right; }
table.lb td.method { white-space: normal; min-width: 180px; max-width: 340px; }
table.lb td strong { font-weight: 700; }
table.lb .ci { color: var(--muted); font-size: 12px; }
table.lb tr.detail td { background: #f7faf8; white-space: normal; }
table.lb tr.detail dl { margin: 4px 0; }
table.lb tr.detail pre { margin: 4px 0; white-space: pre-wrap; word-break: break-all; }
table.lb button.more { all: unset; cursor: pointer; color: var(--acc); font-size: 12px; }
table.lb button.more:focus-visible { outline: 2px solid var(--acc); }
p.pairs { margin: 2px 0 6px; }
p.links { margin: 4px 0 10px; font-size: 12px; }
table.lb thead th {
  background: var(--head); position: sticky; top: 0; white-space: normal; vertical-align: bottom;
}
table.lb th button.sort { all: unset; cursor: pointer; font-weight: 600; }
table.lb th button.sort::after { content: " \\2195"; color: #9aa6a0; font-size: 11px; }
table.lb th[aria-sort=ascending] button.sort::after { content: " \\25B2"; color: var(--acc); }
table.lb th[aria-sort=descending] button.sort::after { content: " \\25BC"; color: var(--acc); }
table.lb tr.reported td { background: var(--rep); font-style: italic; }
table.lb tr.reported td:first-child { border-left: 4px solid var(--repline); }
table.lb tr.measured td:first-child { border-left: 4px solid #9cc8aa; }
td.missing { color: #9aa6a0; }
.figs { display: flex; flex-wrap: wrap; gap: 16px; margin: 12px 0; }
figure { margin: 0; background: #fff; border: 1px solid var(--line); border-radius: 6px; padding: 6px; }
figure { max-width: 100%; }
figure img { max-width: 100%; height: auto; display: block; }
figcaption { font-size: 12px; color: var(--muted); }
details {
  margin: 6px 0; border: 1px solid var(--line); border-radius: 6px; padding: 4px 10px; background: #fff;
}
summary { cursor: pointer; font-weight: 600; }
dl { display: grid; grid-template-columns: max-content 1fr; gap: 2px 12px; margin: 8px 0; }
dt { color: var(--muted); } dd { margin: 0; word-break: break-all; }
pre { background: #f3f5f4; padding: 8px; border-radius: 4px; overflow-x: auto; font-size: 12px; }
footer { color: var(--muted); padding: 24px; font-size: 12px; }
"""

# Sorting: click a header (toggles ascending/descending; missing values stay last); a row's details
# row moves with it. A URL hash "#sort=<table id>:<column index>:<asc|desc>" sorts on load, so a
# sorted view can be linked. A link to "#run-<k>" opens that run's provenance details.
# After load, each table wrapper records how far its table overflows (data-overflow-px) and each
# header its right edge (data-right), each image the width it is shown at (data-shown-px), and
# errors go into body[data-js-error], so a headless check can read the layout from the DOM.
JS = """
(function () {
  "use strict";
  window.onerror = function (msg) { document.body.setAttribute("data-js-error", String(msg)); };
  function key(td, numeric) {
    var v = td ? td.getAttribute("data-sort") : null;
    if (v === null || v === "") return null;
    return numeric ? parseFloat(v) : v;
  }
  function mainRows(tbody) {
    return Array.prototype.filter.call(tbody.rows, function (r) { return !r.classList.contains("detail"); });
  }
  function sortTable(table, col, dir) {
    var head = table.tHead.rows[0], th = head.cells[col], tbody = table.tBodies[0];
    var numeric = th.getAttribute("data-type") === "num";
    var rows = mainRows(tbody);
    rows.forEach(function (r, i) { r.setAttribute("data-pos", String(i)); });
    rows.sort(function (a, b) {
      var x = key(a.cells[col], numeric), y = key(b.cells[col], numeric);
      var ia = +a.getAttribute("data-pos"), ib = +b.getAttribute("data-pos");
      if (x === null || y === null) return x === y ? ia - ib : (x === null ? 1 : -1);
      var c = x < y ? -1 : (x > y ? 1 : 0);
      return c === 0 ? ia - ib : (dir === "asc" ? c : -c);
    });
    rows.forEach(function (r) {
      var d = r.nextElementSibling;
      tbody.appendChild(r);
      if (d && d.classList.contains("detail")) tbody.appendChild(d);
    });
    Array.prototype.forEach.call(head.cells, function (h) { h.removeAttribute("aria-sort"); });
    th.setAttribute("aria-sort", dir === "asc" ? "ascending" : "descending");
  }
  Array.prototype.forEach.call(document.querySelectorAll("table.sortable"), function (table) {
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, col) {
      var btn = th.querySelector("button.sort");
      if (!btn) return;
      btn.addEventListener("click", function () {
        sortTable(table, col, th.getAttribute("aria-sort") === "ascending" ? "desc" : "asc");
      });
    });
  });
  Array.prototype.forEach.call(document.querySelectorAll("button.more"), function (btn) {
    btn.addEventListener("click", function () {
      var d = document.getElementById(btn.getAttribute("aria-controls"));
      if (!d) return;
      var open = btn.getAttribute("aria-expanded") !== "true";
      btn.setAttribute("aria-expanded", open ? "true" : "false");
      btn.textContent = open ? "hide" : "details";
      if (open) d.removeAttribute("hidden"); else d.setAttribute("hidden", "");
    });
  });
  var m = /^#sort=([A-Za-z0-9_-]+):([0-9]+):(asc|desc)$/.exec(window.location.hash);
  if (m) {
    var t = document.getElementById(m[1]);
    if (t && t.tHead && +m[2] < t.tHead.rows[0].cells.length) sortTable(t, +m[2], m[3]);
  }
  function openRun() {
    var h = window.location.hash;
    if (/^#run-[0-9]+$/.test(h)) { var d = document.getElementById(h.slice(1)); if (d) d.open = true; }
  }
  window.addEventListener("hashchange", openRun);
  openRun();
  function layout() {
    document.body.setAttribute("data-viewport", String(document.documentElement.clientWidth));
    Array.prototype.forEach.call(document.querySelectorAll("div.scroll"), function (w) {
      var t = w.querySelector("table");
      if (!t) return;
      w.setAttribute("data-overflow-px", String(Math.max(0, t.scrollWidth - w.clientWidth)));
      Array.prototype.forEach.call(t.tHead.rows[0].cells, function (th) {
        th.setAttribute("data-right", String(Math.round(th.getBoundingClientRect().right)));
      });
    });
  }
  layout();
  document.body.setAttribute("data-ready", "1");
  window.addEventListener("load", function () {
    layout();
    var broken = 0;
    Array.prototype.forEach.call(document.images, function (im) {
      if (!im.complete || im.naturalWidth === 0) broken += 1;
      im.setAttribute("data-shown-px", String(im.clientWidth));
    });
    document.body.setAttribute("data-broken-images", String(broken));
  });
})();
"""


def _sort_attr(v) -> str:
    if v is None:
        return ""
    return repr(float(v)) if isinstance(v, (int, float)) else str(v)


def run_anchors(results: Results) -> dict[str, str]:
    """run_id -> id of its provenance <details> (generated, so safe whatever the run id holds)."""
    return {str(rid): f"run-{k}" for k, rid in enumerate(results.runs["run_id"])}


def _cell_html(cell: Cell | None) -> str:
    """The value (bold where it is the column's best) and its interval in a quieter span."""
    text = cell.text if cell else MISSING
    value, sep, rest = text.partition(" [")
    out = f"<strong>{esc(value)}</strong>" if cell is not None and cell.bold else esc(value)
    if sep:
        out += f' <span class="ci">[{esc(rest)}</span>'
    if cell is not None and cell.badge:
        out += f' <span class="badge flag" title="explained under the table">{esc(cell.badge)}</span>'
    return out


def _details_html(t: Table, r: Row, anchors: dict[str, str]) -> str:
    items = []
    for c in t.columns:
        if not c.detail:
            continue
        cell = r.cells.get(c.key)
        content = esc(cell.text if cell else MISSING)
        if c.key == "run" and r.run_id in anchors:
            content = f'<a href="#{anchors[r.run_id]}">{content}</a> (provenance)'
        items.append(f"<dt>{esc(c.label)}</dt><dd>{content}</dd>")
    items += [f"<dt>{esc(k)}</dt><dd>{esc(v)}</dd>" for k, v in r.extra]
    if r.command:
        items.append(f"<dt>Reproduce</dt><dd><pre>{esc(r.command)}</pre></dd>")
    return f"<dl>{''.join(items)}</dl>" if items else ""


def render_table(
    t: Table, anchors: dict[str, str] | None = None, pair_pages: dict[str, str] | None = None
) -> str:
    """One sortable table of the main columns; each row's details (the detail columns, the pairs,
    the command that reproduces it) sit in a hidden row under it, opened by its "details" button.
    pair_pages: run_id -> its gallery page (forestbench.show.site), linked from the method cell."""
    anchors, pair_pages = anchors or {}, pair_pages or {}
    main = [c for c in t.columns if not c.detail]
    has_details = any(c.detail for c in t.columns) or any(r.extra or r.command for r in t.rows)
    num_attr, text_attr = ' class="num" data-type="num"', ' data-type="text"'
    head = "".join(
        f'<th scope="col"{num_attr if c.numeric else text_attr}>'
        f'<button type="button" class="sort">{esc(c.label)}</button></th>'
        for c in main
    )
    if has_details:
        head += '<th scope="col" class="dcol">Details</th>'
    body = []
    for k, r in enumerate(t.rows):
        cls = "reported" if r.source == REPORTED else "measured"
        run = f' data-run="{esc(r.run_id)}"' if r.run_id else ""
        tds = []
        for c in main:
            cell = r.cells.get(c.key)
            text = cell.text if cell else MISSING
            classes = " ".join(
                x
                for x in (
                    "num" if c.numeric else "",
                    "missing" if text == MISSING else "",
                    "method" if c.key == "method" else "",
                )
                if x
            )
            cls_attr = f' class="{classes}"' if classes else ""
            sort_attr = esc(_sort_attr(cell.sort if cell else None))
            content = _cell_html(cell)
            if c.key == "run" and r.run_id in anchors:
                content = f'<a href="#{anchors[r.run_id]}">{content}</a>'
            if c.key == "method" and r.run_id in pair_pages:
                content += (
                    f' <a class="pairs-link" href="{esc(pair_pages[r.run_id])}" title="drawn pairs">pairs</a>'
                )
            tds.append(f'<td{cls_attr} data-sort="{sort_attr}">{content}</td>')
        detail = ""
        if has_details:
            did = f"{t.id}-d{k}"
            tds.append(
                f'<td class="dcell"><button type="button" class="more" aria-expanded="false" '
                f'aria-controls="{esc(did)}">details</button></td>'
            )
            detail = (
                f'<tr class="detail" id="{esc(did)}" hidden><td colspan="{len(main) + 1}">'
                f"{_details_html(t, r, anchors)}</td></tr>"
            )
        body.append(f'<tr class="{cls}"{run}>{"".join(tds)}</tr>{detail}')
    return (
        f'<div class="scroll"><table class="lb sortable" id="{esc(t.id)}">'
        f"<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div>"
    )


def _figures(plots: list) -> str:
    if not plots:
        return ""
    figs = []
    for _, title, p, svg in plots:
        alt = f' · <a href="{esc(svg)}">SVG</a>' if svg else ""
        figs.append(
            f'<figure><a href="{esc(p)}"><img src="{esc(p)}" alt="{esc(title)}" loading="eager"></a>'
            f'<figcaption><a href="{esc(p)}">{esc(title)}</a> (<a href="{esc(p)}">PNG</a>{alt})'
            "</figcaption></figure>"
        )
    return f'<div class="figs">{"".join(figs)}</div>'


def _links(t: Table) -> str:
    if not t.links:
        return ""
    return (
        '<p class="links">Take the rows away: '
        + " · ".join(f'<a href="{esc(href)}">{esc(label)}</a>' for label, href in t.links)
        + "</p>"
    )


def _provenance_details(results: Results, anchors: dict[str, str]) -> str:
    out = []
    for rec in results.runs.to_dict("records"):
        fields = "".join(
            f"<dt>{esc(k)}</dt><dd>{esc(plain(rec.get(k)))}</dd>"
            for k in RUNS_COLUMNS
            if k not in ("config_json", "weights_sha256")
        )
        extra = "".join(
            f"<dt>{esc(k)}</dt><dd>{esc(plain(v))}</dd>" for k, v in rec.items() if k not in RUNS_COLUMNS
        )
        run_id = rec.get("run_id")
        out.append(
            f'<details class="run" id="{anchors.get(str(run_id), "")}" data-run="{esc(run_id)}">'
            f"<summary>{esc(run_id)} — "
            f"{esc(plain(rec.get('baseline')))}</summary><dl>{fields}{extra}</dl>"
            f"<div>config</div><pre>{esc(pretty_json(rec.get('config_json')))}</pre>"
            f"<div>weights sha256</div><pre>{esc(pretty_json(rec.get('weights_sha256')))}</pre></details>"
        )
    return "".join(out)


def _table_block(t: Table, plots: list, anchors: dict[str, str], pair_pages: dict[str, str]) -> list[str]:
    parts = [f'<h3 id="h-{esc(t.id)}">{esc(t.title)}</h3>']
    parts += [f'<p class="pairs"><strong>Pairs:</strong> {esc(line)}</p>' for line in t.pairsets]
    parts.append(f'<p class="caption">{esc(t.caption)}</p>')
    parts.append(render_table(t, anchors, pair_pages))
    if t.note:
        parts.append(f'<p class="note">{esc(t.note)}</p>')
    parts.append(_links(t))
    parts.append(_figures([p for p in plots if t.plot_key and p[0] == t.plot_key]))
    return parts


def render_html(
    tables: list[Table],
    provenance: Table,
    results: Results,
    plots: list,
    *,
    sources: list[str],
    reported: bool,
    generated_at: str,
    pair_pages: dict[str, str] | None = None,
    plots_drawn: bool = True,
) -> str:
    """plots: (anchor, title, PNG path, SVG path or "") relative to the site; pair_pages: run_id ->
    its gallery page, linked from its rows; plots_drawn: False for a site built with --no-plots."""
    sections: list[tuple[str, list[Table]]] = []
    for t in tables:
        if not sections or sections[-1][0] != t.section:
            sections.append((t.section, []))
        sections[-1][1].append(t)
    nav = [(f"sec-{i}", name) for i, (name, _) in enumerate(sections)]
    trajectories = [p for p in plots if p[0] == "trajectories"]
    if trajectories:
        nav.append(("trajectories", "Trajectories"))
    nav.append(("provenance", "Provenance"))

    anchors = run_anchors(results)
    parts = [
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">',
        f'<meta http-equiv="Content-Security-Policy" content="{esc(CSP)}">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        "<title>forestbench leaderboard</title>",
        f"<style>{CSS}</style></head>",
        '<body data-ready="0"><header><h1>forestbench leaderboard</h1>',
    ]
    src = ", ".join(f"<code>{esc(s)}</code>" for s in sources) or "no results folders"
    parts.append(
        f'<p class="meta">Generated {esc(generated_at)} from {src}. '
        'Measured numbers come unchanged from the Parquet tables; "—" marks a missing value. '
        "Each table is ordered by its primary metric (pose: AUC@10°, precision: P@1e-3) and ranks its "
        "measured rows; the best measured value of a column is bold. Click a column header to sort, "
        f'"details" for the rest of a row and the command that reproduces it. {esc(INTERVALS_NOTE)}</p>'
    )
    if not plots_drawn:
        parts.append(f'<p class="meta" id="no-plots">{esc(NO_PLOTS_NOTE)}</p>')
    if reported:
        parts.append(
            '<p class="meta"><span class="badge measured">measured</span> rows were measured by '
            f'forestbench. <span class="badge reported">{esc(REPORTED_LABEL)}</span> rows (shaded, italic) '
            "are the published numbers of "
            f"{esc(PAPER['authors'])}, <em>{esc(PAPER['title'])}</em>, "
            f'<a href="{esc(PAPER["url"])}">arXiv:{esc(PAPER["arxiv"])}</a>; their hardware is the '
            "paper's. They "
            "share a table with measured rows only where those were all measured on a full pair set of the "
            "paper's protocol (docs/protocols.md); the rest "
            f'are in the part "{esc(REPORTED_SECTION)}". The paper\'s tables in its own shape, with the '
            'measured numbers beside them: <a href="paper.html">paper.html</a>.</p>'
        )
    links = "".join(f'<li><a href="#{a}">{esc(n)}</a></li>' for a, n in nav)
    parts.append(f"<nav><ul>{links}</ul></nav></header><main>")
    for i, (name, ts) in enumerate(sections):
        parts.append(f'<section id="sec-{i}"><h2>{esc(name)}</h2>')
        for t in ts:
            parts += _table_block(t, plots, anchors, pair_pages or {})
        parts.append("</section>")
    keys = {t.plot_key for t in tables if t.plot_key}
    orphans = [p for p in plots if p[0] not in keys and p[0] != "trajectories"]
    if orphans:
        parts.append(f'<section id="plots"><h2>Plots</h2>{_figures(orphans)}</section>')
    if trajectories:
        parts.append(
            '<section id="trajectories"><h2>Trajectories</h2>'
            '<p class="caption">Ground truth vs estimate, as written by the VO bench.</p>'
            f"{_figures(trajectories)}</section>"
        )
    parts.append('<section id="provenance"><h2>Provenance</h2>')
    parts.append(f'<p class="caption">{esc(provenance.caption)}</p>')
    parts.append(
        render_table(provenance, anchors)
        if provenance.rows
        else '<p class="meta">No runs.parquet was found.</p>'
    )
    parts.append(_links(provenance))
    parts.append(_provenance_details(results, anchors))
    parts.append("</section></main>")
    parts.append(
        "<footer>forestbench leaderboard · a static page, no network resources · "
        "licence of forestbench: GPL-3.0-or-later</footer>"
    )
    parts.append(f"<script>{JS}</script></body></html>\n")
    return "\n".join(parts)
