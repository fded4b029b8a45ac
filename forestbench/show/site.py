"""The leaderboard's pair pages: a gallery per run, a comparison per pair set, drawn from the caches.

``SITE_DIR/pairs/<run>.html`` shows a run's worst, median and best pairs (GALLERY_PAIRS each, by
pose error then match precision); ``SITE_DIR/pairs/compare-<pair set>.html`` puts the pair set's
best run (highest pose_auc@10deg) beside each other run on the COMPARE_PAIRS pairs where their pose
errors differ most. Each drawing is one run on one pair, ``pairs/img/<run>-p<pair>-v<version>.png``,
WIDTH_PX wide, drawn with OpenCV (``draw.render_pairs``) with the inlier masks stage 2 stored: the
run id names the run's config, weights and pairs, so a rebuild with unchanged runs reuses every
drawing, and DRAW_VERSION changes when the drawing does. Drawings and pages of runs no longer in
the results are removed. The pages use the index's CSP (no network resources) and escape every
name.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from forestbench.core.cache import atomic_path
from forestbench.leaderboard.cells import slug
from forestbench.leaderboard.html import CSP, esc
from forestbench.leaderboard.palette import method_colour
from forestbench.loaders.pairset import PairSet
from forestbench.run.results import read_table

from .draw import render_pairs, save_png
from .matches import RunRef, format_pose_err, pair_drawing, run_refs
from .select import gallery_pairs, most_different

log = logging.getLogger(__name__)

#: Bump when a drawing changes, so a rebuild draws every pair again (3: drawn with OpenCV).
DRAW_VERSION = 3
#: Pairs per kind (worst, median, best) of a gallery.
GALLERY_PAIRS = 2
#: Pairs per run pair of a comparison page.
COMPARE_PAIRS = 2
#: Width of every drawing, pixels (a thumbnail is the same file shown at THUMB_PX).
WIDTH_PX = 720
THUMB_PX = 320
PAIRS_DIR = "pairs"
KINDS = ("worst", "median", "best")
PRIMARY = "pose_auc@10deg"


@dataclass
class SiteRun:
    """A run the pair pages draw: its RunRef, its per_pair rows, its pose_auc@10deg."""

    ref: RunRef
    per_pair: object  # pandas DataFrame
    auc10: float


def gallery_href(run_id: str) -> str:
    """The gallery page of a run, relative to the site folder."""
    return f"{PAIRS_DIR}/{slug(run_id)}.html"


def compare_href(pairset_name: str) -> str:
    return f"{PAIRS_DIR}/compare-{slug(pairset_name)}.html"


def image_name(run_id: str, pair_idx: int) -> str:
    return f"{slug(run_id)}-p{int(pair_idx)}-v{DRAW_VERSION}.png"


def drawable_runs(results_dirs: list[Path]) -> dict[str, list[SiteRun]]:
    """{pair-set file: its runs} of the matching runs whose cache and pair set are on disk (a run in
    two folders counts once, the first); the others are left out with a log line saying why."""
    groups: dict[str, list[SiteRun]] = {}
    seen: set[str] = set()
    for d in results_dirs:
        runs = read_table(d, "runs")
        if not len(runs):
            continue
        per_pair, summary = read_table(d, "per_pair"), read_table(d, "summary")
        for ref in run_refs(d, runs):
            if ref.run_id in seen:
                continue
            seen.add(ref.run_id)
            missing = [p for p in (ref.cache_path, ref.pairset_path) if not p.is_file()]
            if missing or not len(per_pair):
                log.info("pair pages: run %s (%s) left out: %s not found", ref.run_id, ref.baseline, missing)
                continue
            pp = per_pair[per_pair["run_id"] == ref.run_id].reset_index(drop=True)
            if not len(pp):
                continue
            auc = float("nan")
            if len(summary):
                hit = summary[
                    (summary["run_id"] == ref.run_id)
                    & (summary["group"] == "all")
                    & (summary["metric"] == PRIMARY)
                ]
                auc = float(hit["value"].iloc[0]) if len(hit) else auc
            groups.setdefault(str(ref.pairset_path.resolve()), []).append(SiteRun(ref, pp, auc))
    return groups


def gallery_links(results_dirs: list[Path]) -> dict[str, str]:
    """{run_id: gallery href} of every run :func:`build_pair_pages` gives a gallery."""
    return {
        r.ref.run_id: gallery_href(r.ref.run_id)
        for runs in drawable_runs(results_dirs).values()
        for r in runs
    }


def _page(title: str, body: list[str]) -> str:
    css = (
        "body{font:14px system-ui,sans-serif;color:#1d2421;margin:16px 24px}"
        "h1{font-size:20px}h2{font-size:16px;margin-top:24px}"
        ".grid{display:flex;flex-wrap:wrap;gap:12px}"
        "figure{margin:0;width:" + str(THUMB_PX) + "px}figure img{width:100%;height:auto;border:3px solid}"
        "figcaption{font-size:12px;color:#5b6660}.row{display:flex;gap:12px;margin-bottom:12px}"
        ".row figure{width:" + str(2 * THUMB_PX) + "px}"
    )
    # counts the loaded images into <body data-images-loaded>, so a test (or a person) sees it
    js = (
        "function n(){var i=document.images,k=0,b=0;for(var j=0;j<i.length;j++){if(i[j].complete){"
        "if(i[j].naturalWidth>0)k++;else b++;}}document.body.dataset.imagesLoaded=k;"
        "document.body.dataset.imagesBroken=b;}"
        "for(var j=0;j<document.images.length;j++){document.images[j].addEventListener('load',n);"
        "document.images[j].addEventListener('error',n);}window.addEventListener('load',n);n();"
    )
    return "\n".join(
        [
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">',
            f'<meta http-equiv="Content-Security-Policy" content="{esc(CSP)}">',
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            f"<title>{esc(title)}</title><style>{css}</style></head>",
            f'<body data-images="0"><p><a href="../index.html">← leaderboard</a></p><h1>{esc(title)}</h1>',
            *body,
            f"<script>document.body.dataset.images=document.images.length;{js}</script></body></html>\n",
        ]
    )


def _figure(run: SiteRun, pair_idx: int, caption: str) -> str:
    src = f"img/{image_name(run.ref.run_id, pair_idx)}"
    colour = method_colour(run.ref.baseline)
    return (
        f'<figure><a href="{esc(src)}"><img src="{esc(src)}" loading="lazy" alt="{esc(caption)}" '
        f'style="border-color:{esc(colour)}"></a><figcaption>{esc(caption)}</figcaption></figure>'
    )


def _caption(run: SiteRun, pair_idx: int) -> str:
    row = run.per_pair[run.per_pair["pair_idx"] == pair_idx].iloc[0]
    err = format_pose_err(float(row["pose_err_deg"]))
    prec = row.get("reproj_prec@3px", float("nan"))
    prec_text = "" if prec is None or math.isnan(float(prec)) else f", reproj_prec@3px {float(prec):.2f}"
    return (
        f"pair {pair_idx}: {row['name0']} — {row['name1']}; {run.ref.label}: pose error {err}, "
        f"{int(row['n_matches'])} matches{prec_text}"
    )


def _gallery_html(run: SiteRun, picks: dict[str, list[int]], compare: str | None) -> str:
    ref = run.ref
    body = [
        f"<p>Run <code>{esc(ref.run_id)}</code> on <code>{esc(ref.pairset_path.name)}</code>: its "
        f"{GALLERY_PAIRS} worst, median and best pairs by pose error (then match precision). Lines: green "
        "correct (GT reprojection within 3 px, or epipolar error below 1e-3 without depth), red wrong, "
        "yellow unlabelled; solid with dots: RANSAC inliers. Click a drawing for full size.</p>"
    ]
    if compare:
        body.append(f'<p><a href="{esc(Path(compare).name)}">compare the runs on this pair set</a></p>')
    for kind in KINDS:
        figs = "".join(_figure(run, p, _caption(run, p)) for p in picks[kind])
        body.append(f'<h2 id="{kind}">{kind.capitalize()} pairs</h2><div class="grid">{figs}</div>')
    return _page(f"{ref.label} — pairs", body)


def _compare_html(name: str, best: SiteRun, others: list[tuple[SiteRun, list]]) -> str:
    body = [
        f"<p>The best run on <code>{esc(name)}</code> by {PRIMARY}, <strong>{esc(best.ref.label)}</strong> "
        f"(<code>{esc(best.ref.run_id)}</code>), beside each other run on the {COMPARE_PAIRS} pairs where "
        "their pose errors differ most (a failure counts as 180°).</p>"
    ]
    for k, (other, diffs) in enumerate(others):
        body.append(f'<h2 id="vs-{k}">{esc(best.ref.label)} vs {esc(other.ref.label)}</h2>')
        for p, ea, eb in diffs:
            winner = best.ref.label if ea < eb else other.ref.label
            pair_figs = _figure(best, p, _caption(best, p)) + _figure(other, p, _caption(other, p))
            verdict = f"pair {p}: {esc(winner)} is better by {abs(ea - eb):.2f}°"
            body.append(f'<div class="row">{pair_figs}</div><p>{verdict}</p>')
    return _page(f"{name}: where the best run differs", body)


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_text(text, encoding="utf-8")


def build_pair_pages(results_dirs: list[Path], out_dir: Path, *, progress: bool = True) -> dict[str, int]:
    """Write the galleries and comparison pages into ``out_dir/pairs``; {"drawn", "reused", "pages"}."""
    out_dir = Path(out_dir)
    img_dir = out_dir / PAIRS_DIR / "img"
    img_dir.mkdir(parents=True, exist_ok=True)
    groups = drawable_runs([Path(d) for d in results_dirs])
    wanted: dict[str, set[int]] = {}  # run_id -> pairs to draw
    pages: list[tuple[Path, str]] = []
    for runs in groups.values():
        name = runs[0].ref.pairset_path.stem
        ranked = sorted(runs, key=lambda r: -r.auc10 if not math.isnan(r.auc10) else math.inf)
        best, others = ranked[0], ranked[1:]
        diffs = [(o, most_different(best.per_pair, o.per_pair, COMPARE_PAIRS)) for o in others]
        compare = compare_href(name) if others else None
        for run in runs:
            picks = gallery_pairs(run.per_pair, GALLERY_PAIRS)
            wanted.setdefault(run.ref.run_id, set()).update(p for kind in KINDS for p in picks[kind])
            pages.append((out_dir / gallery_href(run.ref.run_id), _gallery_html(run, picks, compare)))
        for other, d in diffs:
            wanted.setdefault(best.ref.run_id, set()).update(p for p, _, _ in d)
            wanted.setdefault(other.ref.run_id, set()).update(p for p, _, _ in d)
        if compare:
            pages.append((out_dir / compare, _compare_html(name, best, diffs)))
    stats = {"drawn": 0, "reused": 0, "pages": len(pages)}
    todo = []
    for runs in groups.values():
        for run in runs:
            for p in sorted(wanted.get(run.ref.run_id, ())):
                if (img_dir / image_name(run.ref.run_id, p)).is_file():
                    stats["reused"] += 1
                else:
                    todo.append((run, p))
    _draw(todo, img_dir, progress)
    stats["drawn"] = len(todo)
    keep = {image_name(rid, p) for rid, ps in wanted.items() for p in ps}
    for f in img_dir.glob("*.png"):
        if f.name not in keep:
            f.unlink()  # a drawing of a run or pair no page shows any more
    for path, text in pages:
        _write_text(path, text)
    written = {path.name for path, _ in pages}
    for f in (out_dir / PAIRS_DIR).glob("*.html"):
        if f.name not in written:
            f.unlink()  # the page of a run or pair set no longer in the results
    log.info(
        "pair pages: %d pages, %d drawings drawn, %d reused", len(pages), stats["drawn"], stats["reused"]
    )
    return stats


def _draw(todo: list[tuple[SiteRun, int]], img_dir: Path, progress: bool) -> None:
    """Draw each (run, pair) once, opening each pair set once."""
    by_ps: dict[Path, list[tuple[SiteRun, int]]] = {}
    for run, p in todo:
        by_ps.setdefault(run.ref.pairset_path, []).append((run, p))
    with tqdm(total=len(todo), desc="pair drawings", unit="img", disable=not progress) as bar:
        for ps_path, items in by_ps.items():
            with PairSet.open(ps_path) as ps:
                for run, p in items:
                    row = run.per_pair[run.per_pair["pair_idx"] == p].iloc[0].to_dict()
                    rgb = render_pairs([pair_drawing(ps, run.ref, p, row)], width_px=WIDTH_PX)
                    save_png(rgb, img_dir / image_name(run.ref.run_id, p))
                    bar.update()
