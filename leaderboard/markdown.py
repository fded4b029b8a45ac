"""Render leaderboard tables as ``leaderboard.md`` (GitHub-flavoured pipe tables)."""

from __future__ import annotations

import html

from .reported import PAPER, REPORTED_LABEL
from .tables import INTERVALS_NOTE, REPORTED, Table


def md_escape(text: str) -> str:
    """Make a data string inert inside a pipe table: no HTML, no column breaks, one line."""
    s = html.escape(str(text), quote=False)
    for ch in ("\\", "|", "`", "[", "]"):  # backslash first, so the escapes added later stay single
        s = s.replace(ch, "\\" + ch)
    return " ".join(s.splitlines())


def render_table(t: Table) -> str:
    head = "| " + " | ".join(md_escape(c.label) for c in t.columns) + " |"
    rule = "|" + "|".join("---:" if c.numeric else "---" for c in t.columns) + "|"
    lines = [head, rule]
    for r in t.rows:
        cells = []
        for c in t.columns:
            text = md_escape(r.cells[c.key].text) if c.key in r.cells else "—"
            # reported rows in italics so they stand apart even where the Source column is cut off
            cells.append(f"*{text}*" if r.source == REPORTED and text != "—" else text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def render_markdown(tables: list[Table], plots: list[tuple[str, str, str]], *, sources: list[str],
                    reported: bool, generated_at: str) -> str:
    """plots: (section, title, relative path). Returns the whole document."""
    out = ["# forestbench leaderboard", ""]
    out.append(f"Generated {md_escape(generated_at)} from: " + ", ".join(f"`{md_escape(s)}`" for s in sources)
               if sources else f"Generated {md_escape(generated_at)} (no results folders).")
    out.append("")
    if reported:
        out += [f"Rows in *italics* whose Source is \"{REPORTED_LABEL}\" are the published numbers of "
                f"{PAPER['authors']}, *{PAPER['title']}*, arXiv:{PAPER['arxiv']} ({PAPER['url']}); "
                "forestbench did not measure them. Their hardware is the paper's, not this machine's.", ""]
    out += ["Measured rows come unchanged from the results' Parquet tables; \"—\" marks a value that is missing.",
            "", INTERVALS_NOTE, ""]
    section = None
    for t in tables:
        if t.section != section:
            section = t.section
            out += [f"## {md_escape(section)}", ""]
        out += [f"### {md_escape(t.title)}", "", md_escape(t.caption), "", render_table(t), ""]
        if t.note:
            out += [md_escape(t.note), ""]
        for sec, title, path in plots:
            if sec == t.id:
                out += [f"![{md_escape(title)}]({path})", ""]
    extra = [(title, path) for sec, title, path in plots if sec not in {t.id for t in tables}]
    if extra:
        out += ["## Plots", ""]
        out += [f"![{md_escape(title)}]({path})\n" for title, path in extra]
    return "\n".join(out).rstrip() + "\n"
