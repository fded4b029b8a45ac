"""Render leaderboard tables as ``leaderboard.md`` (GitHub-flavoured pipe tables).

Markdown has no row details, so every column (the page's detail columns too) is a column here;
the pairs, the note and the take-away links follow each table.
"""

from __future__ import annotations

import html

from .cells import INTERVALS_NOTE, NO_PLOTS_NOTE, REPORTED, Table
from .reported import PAPER, REPORTED_LABEL


def md_escape(text: str) -> str:
    """Make a data string inert inside a pipe table: no HTML, no column breaks, one line."""
    s = html.escape(str(text), quote=False)
    for ch in ("\\", "|", "`", "[", "]", "*", "_"):  # backslash first, so the escapes added later stay single
        s = s.replace(ch, "\\" + ch)
    return " ".join(s.splitlines())


def _cell(cell) -> str:
    if cell is None:
        return "—"
    value, sep, rest = cell.text.partition(" [")
    out = md_escape(value)
    if cell.bold:
        out = f"**{out}**"
    out += " " + md_escape("[" + rest) if sep else ""
    return out + (f" ({md_escape(cell.badge)})" if cell.badge else "")


def render_table(t: Table) -> str:
    head = "| " + " | ".join(md_escape(c.label) for c in t.columns) + " |"
    rule = "|" + "|".join("---:" if c.numeric else "---" for c in t.columns) + "|"
    lines = [head, rule]
    for r in t.rows:
        cells = []
        for c in t.columns:
            text = _cell(r.cells.get(c.key))
            # reported rows in italics so they stand apart even where the Source column is cut off
            cells.append(f"*{text}*" if r.source == REPORTED and text != "—" else text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def render_markdown(
    tables: list[Table],
    plots: list,
    *,
    sources: list[str],
    reported: bool,
    generated_at: str,
    plots_drawn: bool = True,
) -> str:
    """plots: (anchor, title, PNG path, SVG path or ""); plots_drawn: False for a site built with
    --no-plots. Returns the whole document."""
    out = ["# forestbench leaderboard", ""]
    out.append(
        f"Generated {md_escape(generated_at)} from: " + ", ".join(f"`{md_escape(s)}`" for s in sources)
        if sources
        else f"Generated {md_escape(generated_at)} (no results folders)."
    )
    out.append("")
    if reported:
        out += [
            f'Rows in *italics* whose Source is "{REPORTED_LABEL}" are the published numbers of '
            f"{PAPER['authors']}, *{PAPER['title']}*, arXiv:{PAPER['arxiv']} ({PAPER['url']}); "
            "forestbench did not measure them. Their hardware is the paper's, not this machine's. They "
            "share a table with measured rows only where those were all measured on a full pair set of the "
            "paper's protocol (docs/protocols.md); `paper.html` shows the paper's tables in its own shape "
            "with the measured numbers beside them.",
            "",
        ]
    out += [
        'Measured rows come unchanged from the results\' Parquet tables; "—" marks a value that is missing. '
        "Each table is ordered by its primary metric (pose: AUC@10°, precision: P@1e-3); the best measured "
        "value of a column is in **bold**.",
        "",
        INTERVALS_NOTE,
        "",
    ]
    if not plots_drawn:
        out += [NO_PLOTS_NOTE, ""]
    section = None
    keys = {t.plot_key for t in tables if t.plot_key}
    for t in tables:
        if t.section != section:
            section = t.section
            out += [f"## {md_escape(section)}", ""]
        out += [f"### {md_escape(t.title)}", ""]
        out += [f"Pairs: {md_escape(line)}" + "  " for line in t.pairsets]
        out += [md_escape(t.caption), "", render_table(t), ""]
        if t.note:
            out += [md_escape(t.note), ""]
        if t.links:
            out += [
                "Take the rows away: "
                + " · ".join(f"[{md_escape(label)}]({href})" for label, href in t.links),
                "",
            ]
        for anchor, title, path, svg in plots:
            if t.plot_key and anchor == t.plot_key:
                out += [f"![{md_escape(title)}]({path})" + (f" ([SVG]({svg}))" if svg else ""), ""]
    extra = [(title, path) for anchor, title, path, _ in plots if anchor not in keys]
    if extra:
        out += ["## Plots", ""]
        out += [f"![{md_escape(title)}]({path})\n" for title, path in extra]
    return "\n".join(out).rstrip() + "\n"
