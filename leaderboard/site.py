"""``build_site``: results folders in, a static leaderboard folder out.

The site is a derived view that is rebuilt in full every time (it holds no work worth
resuming), but it never writes into a folder it did not make, so pointing ``--out`` at a
results folder cannot clobber the trajectory plots there.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

from tqdm import tqdm

from forestbench.core.cache import atomic_path
from forestbench.core.errors import CacheExistsError

from .bundle import build_time, open_inputs
from .html import render_html
from .markdown import render_markdown
from .paper_page import render_paper_page
from .paper_tables import build_paper_tables, paper_csv
from .plots import make_plots
from .provenance import provenance_table
from .reported import load_reported
from .results import load_results
from .tables import build_tables

log = logging.getLogger(__name__)

MARKER = ".forestbench-site"


def _generated_at() -> str:
    return build_time().strftime("%Y-%m-%d %H:%M:%S UTC")


def _prepare_out(out_dir: Path, results_dirs: list[Path]) -> None:
    resolved = out_dir.resolve()
    for d in results_dirs:
        if Path(d).resolve() == resolved:
            raise CacheExistsError(f"{out_dir}: the site folder must differ from the results folder {d}")
    if out_dir.exists():
        if not out_dir.is_dir():
            raise CacheExistsError(f"{out_dir} exists and is not a folder")
        if any(out_dir.iterdir()) and not (out_dir / MARKER).exists():
            raise CacheExistsError(
                f"{out_dir} is not empty and was not made by `forestbench leaderboard build`; "
                "choose an empty or new folder"
            )
        # plots and data of an earlier build may be gone from the new results
        shutil.rmtree(out_dir / "plots", ignore_errors=True)
        shutil.rmtree(out_dir / "data", ignore_errors=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / MARKER).write_text("made by forestbench leaderboard build; rebuilt in full each time\n")


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_text(text, encoding="utf-8")


def _csv_text(t) -> str:
    """The table's rows with every column (details too): numbers as full-precision values, an
    interval as two more columns ``<label> low``/``<label> high``, text as printed."""
    import csv
    import io

    with_iv = [
        c
        for c in t.columns
        if any(r.cells.get(c.key) is not None and r.cells[c.key].low is not None for r in t.rows)
    ]
    header = (
        ["source"]
        + [c.label for c in t.columns]
        + [f"{c.label} {b}" for c in with_iv for b in ("low", "high")]
    )
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in t.rows:
        row = [r.source]
        for c in t.columns:
            cell = r.cells.get(c.key)
            if cell is None or cell.text == "—":
                row.append("")
            elif (
                c.numeric
                and isinstance(cell.sort, float)
                and c.key not in ("vs_best",)
                and not cell.text.startswith("not")
            ):
                row.append(repr(cell.sort))
            else:
                row.append(cell.text)
        for c in with_iv:
            cell = r.cells.get(c.key)
            row += [
                "" if cell is None or cell.low is None else repr(cell.low),
                "" if cell is None or cell.high is None else repr(cell.high),
            ]
        w.writerow(row)
    return buf.getvalue()


def _take_away(tables, provenance, results, out_dir: Path) -> None:
    """Write each table as ``data/<id>.csv``, copy the results' Parquet files to ``data/results-<k>/``
    and link both from every table (the Parquet files its rows come from)."""
    copied: dict[str, list[tuple[str, str, str]]] = {}  # file name -> (folder, label, href)
    dirs = {str(d): k for k, d in enumerate(results.sources)}
    for d, f in results.files:
        rel = f"data/results-{dirs[str(d)]}/{f.name}"
        (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f, out_dir / rel)
        copied.setdefault(f.name, []).append((str(d), f"{d.name or d}/{f.name}", rel))
    for t in [*tables, provenance]:
        rel = f"data/{t.id}.csv"
        _write_text(out_dir / rel, _csv_text(t))
        t.links = [("rows as CSV", rel)]
        folders = {str(results.run_dirs[r.run_id]) for r in t.rows if r.run_id in results.run_dirs}
        t.links += [
            (label, href) for name in t.parquet for d, label, href in copied.get(name, []) if d in folders
        ]


def build_site(
    results_dirs: list[Path],
    out_dir: Path,
    *,
    reported: bool = True,
    pair_pages: dict[str, str] | None = None,
    progress: bool = False,
    plots: bool = True,
) -> Path:
    """Build ``leaderboard.md``, ``index.html``, ``plots/`` (PNG + SVG), ``data/`` (each table as CSV,
    copies of the results' Parquet files) and, with the paper's numbers, ``paper.html`` (its tables with
    measured cells, paper_tables.py) in ``out_dir``; return the index.html path.

    results_dirs: folders holding runs/summary/per_sequence Parquet tables (any may be absent) and
    trajectory PNGs under ``plots/``, or bundles (``forestbench bundle``; verified and merged, see
    bundle.py). reported: add the paper's published numbers as labelled rows.
    pair_pages: run_id -> its gallery page relative to ``out_dir`` (``forestbench.show.site``, which
    writes them after this build), linked from the run's table rows.
    progress: a bar over the build's four steps (read, tables, plots, pages).
    plots: draw the plots and copy the trajectory PNGs; without them ``plots/`` stays empty and both
    pages say that the site was built with ``--no-plots``.
    """
    results_dirs = [Path(d) for d in results_dirs]
    out_dir = Path(out_dir)
    steps = tqdm(total=4, desc="leaderboard", unit="step", disable=not progress, leave=False)
    with open_inputs(results_dirs) as folders:
        results = load_results(folders)
        paper = load_reported() if reported else []
        steps.update()
        _prepare_out(out_dir, results_dirs)
        tables = build_tables(results, paper)
        provenance = provenance_table(results)
        _take_away(tables, provenance, results, out_dir)
        steps.update()
        figures = make_plots(results, paper, out_dir) if plots else []
        steps.update()
    stamp = _generated_at()
    sources = [str(d) for d in results_dirs]
    _write_text(
        out_dir / "leaderboard.md",
        render_markdown(
            tables, figures, sources=sources, reported=reported, generated_at=stamp, plots_drawn=plots
        ),
    )
    index = out_dir / "index.html"
    _write_text(
        index,
        render_html(
            tables,
            provenance,
            results,
            figures,
            sources=sources,
            reported=reported,
            generated_at=stamp,
            pair_pages=pair_pages,
            plots_drawn=plots,
        ),
    )
    if reported:
        _paper_page(results, paper, out_dir, sources, stamp)
    steps.update()
    steps.close()
    log.info("leaderboard: %d tables, %d plots -> %s", len(tables), len(figures), index)
    return index


def _paper_page(results, paper, out_dir: Path, sources: list[str], stamp: str) -> None:
    """``paper.html``, the paper's tables with measured cells, and each as ``data/<table>.csv``."""
    tables = build_paper_tables(results, paper)
    for t in tables:
        _write_text(out_dir / "data" / f"{t.stem}.csv", paper_csv(t))
    _write_text(out_dir / "paper.html", render_paper_page(tables, sources=sources, generated_at=stamp))
