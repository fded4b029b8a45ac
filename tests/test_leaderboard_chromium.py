"""The leaderboard page in headless Chromium: loads without console errors, scripts run, rows shown,
and a demo-like site read at 1400 px shows who wins, on what, and by how much.

Skips (with the reason) where no Chromium is installed; on Debian: `apt-get install chromium`.
"""

from __future__ import annotations

import html
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_leaderboard import EVIL, EVIL_NAME, RUNS, _per_sequence_frame, _runs_frame, write_results

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-logging=stderr",
    "--v=0",
]


def _chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    if Path("/usr/bin/chromium").exists():
        return "/usr/bin/chromium"
    pytest.skip(
        "headless Chromium not installed (/usr/bin/chromium or `chromium` on PATH); "
        "on Debian: apt-get install chromium"
    )


def _run(tmp: Path, url: str, *extra: str) -> subprocess.CompletedProcess:
    profile = tmp / "profile"
    profile.mkdir(exist_ok=True)
    cmd = [_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *extra, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def _strip_tags(s: str) -> str:
    return html.unescape(re.sub(r"<[^>]+>", "", s))


def _main_index(table, key: str) -> int:
    """Column index of ``key`` among the table's visible columns (the th order)."""
    return [c.key for c in table.columns if not c.detail].index(key)


def _console_errors(stderr: str) -> list[str]:
    """Console messages of the page (Chromium logs them as CONSOLE lines) and blocked loads."""
    return [ln for ln in stderr.splitlines() if "CONSOLE" in ln or "Refused to" in ln or "Uncaught" in ln]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from forestbench.leaderboard import build_site

    root = tmp_path_factory.mktemp("lb_chromium")
    return build_site([write_results(root / "results")], root / "site"), root


def test_page_runs_without_console_errors_and_shows_every_row(built):
    index, root = built
    from forestbench.leaderboard import load_reported
    from forestbench.leaderboard.results import load_results
    from forestbench.leaderboard.tables import build_tables

    tables = build_tables(load_results([root / "results"]), load_reported())
    pose = next(t for t in tables if t.id == "pose-tartanair")
    col = _main_index(pose, "auc10")
    proc = _run(root, f"{index.as_uri()}#sort=pose-tartanair:{col}:desc", "--dump-dom")
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = proc.stdout
    assert _console_errors(proc.stderr) == []
    body = re.search(r"<body([^>]*)>", dom).group(1)
    assert 'data-ready="1"' in body, "the inline script did not run to its end"
    assert "data-js-error" not in body, body
    broken = re.search(r'data-broken-images="(\d+)"', body)
    assert broken is None or broken.group(1) == "0", "an image failed to load"
    # every measured baseline and every reported method is a row in the DOM after the script ran
    section = dom[dom.index('id="pose-tartanair"') :]
    section = section[: section.index("</table>")]
    rows = re.findall(r'<tr class="(measured|reported)"[^>]*>(.*?)</tr>', section, flags=re.S)
    cells = [re.findall(r'<td[^>]*data-sort="([^"]*)"[^>]*>(.*?)</td>', r[1], flags=re.S) for r in rows]
    methods = {_strip_tags(c[1][1]) for c in cells}
    assert {r[1] for r in RUNS} <= methods and EVIL_NAME in methods
    assert len(rows) == len(pose.rows)
    # the paper's rows (not on the fixture's scenes) are in the reported part of the page
    paper = dom[dom.index('id="paper-pose-tartanair"') :]
    paper = paper[: paper.index("</table>")]
    assert {"SuperPoint + LightGlue", "SuperPoint + LoFTR", "DISK + NN"} <= {
        _strip_tags(m)
        for m in re.findall(r'<tr class="reported"[^>]*><td[^>]*>.*?</td><td[^>]*>(.*?)</td>', paper)
    }
    # the #sort= hash sorted the table by AUC@10 descending, missing values last
    keys = [c[col][0] for c in cells]
    nums = [float(k) for k in keys if k]
    assert nums == sorted(nums, reverse=True) and keys[len(nums) :] == [""] * (len(keys) - len(nums))
    assert _strip_tags(cells[0][1][1]) == "loftr"  # 0.800, the largest
    assert EVIL not in dom, "the name became live markup"


def test_screenshot(built):
    index, root = built
    shot = root / "shot.png"
    proc = _run(root, index.as_uri(), f"--screenshot={shot}", "--window-size=1280,2000")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert _console_errors(proc.stderr) == []
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2000, 1280)
    assert img.std() > 10, "the screenshot is blank"


def test_run_link_opens_its_provenance(built):
    index, root = built
    proc = _run(root, f"{index.as_uri()}#run-0", "--dump-dom")
    assert proc.returncode == 0 and _console_errors(proc.stderr) == []
    opened = re.findall(r'<details class="run" id="(run-[0-9]+)" data-run="([^"]*)"( open="")?', proc.stdout)
    assert [(a, bool(o)) for a, _, o in opened if o] == [("run-0", True)]
    assert opened[0][1] == RUNS[0][0]


def test_intervals_and_comparisons_sort_on_their_values(tmp_path):
    """Cells "0.605 [0.55, 0.66]" sort by the value; the "vs best" column by the difference."""
    from test_leaderboard import _ci_results

    from forestbench.leaderboard import build_site
    from forestbench.leaderboard.tables import VS_BEST_NOTE

    res, summary, _ = _ci_results(tmp_path / "results")
    index = build_site([res], tmp_path / "site", plots=False)  # sorting needs the tables only
    from forestbench.leaderboard import load_reported, load_results
    from forestbench.leaderboard.tables import build_tables

    pose = next(t for t in build_tables(load_results([res]), load_reported()) if t.id == "pose-tartanair")
    col, auc = _main_index(pose, "vs_best"), _main_index(pose, "auc10")
    proc = _run(tmp_path, f"{index.as_uri()}#sort=pose-tartanair:{col}:desc", "--dump-dom")
    assert proc.returncode == 0 and _console_errors(proc.stderr) == []
    dom = proc.stdout
    assert 'data-ready="1"' in dom and html.escape(VS_BEST_NOTE) in dom
    section = dom[dom.index('id="pose-tartanair"') :]
    section = section[: section.index("</table>")]
    rows = re.findall(r'<tr class="measured"[^>]*>(.*?)</tr>', section, flags=re.S)
    cells = [re.findall(r'<td[^>]*data-sort="([^"]*)"[^>]*>(.*?)</td>', r, flags=re.S) for r in rows]
    texts = [_strip_tags(c[col][1]) for c in cells]
    # the best first, then the tie, then the worse run (other-set is alone on its pair set, in its own table)
    assert texts == ["best", "≈ +0.000 [+0.000, +0.000]", texts[2]] and texts[2].startswith("-")
    assert all(re.fullmatch(r"0\.\d{3} \[0\.\d{3}, 0\.\d{3}\]", _strip_tags(c[auc][1])) for c in cells)


# ------------------------------------------------------------------ the demo site read at 1400 px

DEMO_RUNS = [  # run_id, baseline, budget, device, config beyond the defaults, scale of the pose errors
    ("d-sift-512", "sift-nn", 512, "cpu", {}, 5.0),
    ("d-sift-1024", "sift-nn", 1024, "cpu", {}, 4.0),
    (
        "d-sift-var",
        "sift-nn",
        1024,
        "cpu",
        {"ratio_th": 0.9, "root_sift": True, "contrast_threshold": 0.02},
        3.5,
    ),
    ("d-orb-512", "orb-nn", 512, "cpu", {}, 9.0),
    ("d-orb-1024", "orb-nn", 1024, "cpu", {}, 7.0),
    ("d-aliked-512", "aliked-nn", 512, "cpu", {}, 3.0),
    ("d-aliked-1024", "aliked-nn", 1024, "cpu", {}, 2.5),
    ("d-aliked-lg", "aliked-lightglue", 1024, "cuda:0 (NVIDIA H100)", {}, 1.5),
]


def demo_like_results(root: Path) -> Path:
    """A results folder shaped like `make demo`'s: dataset synthetic, 4 trajectories, 68 pairs,
    eight runs (one a variant, one on a GPU) summarised with intervals, and two VO runs."""
    import json

    import numpy as np
    import pandas as pd

    from forestbench.run.results import _summary_columns, summarise

    rng = np.random.default_rng(11)
    groups = [f"synthforest/{lvl}/P00{k}" for lvl in ("Easy", "Hard") for k in (0, 1)]
    n = 68
    base = pd.DataFrame({c: rng.random(n) for c in _summary_columns()})
    base["pair_idx"] = np.arange(n)
    base["group"] = [groups[i * len(groups) // n] for i in range(n)]
    base["extract_ms"] = rng.uniform(200, 11000, n)
    per_pair, summary = [], []
    for run_id, _, budget, dev, _, scale in DEMO_RUNS:
        ms = 80.0 if dev != "cpu" else 400.0 + 10.0 * budget
        df = base.assign(
            run_id=run_id,
            pose_err_deg=rng.exponential(scale, n),
            extract_ms=ms * (1 + 0.1 * rng.random(n)),
            match_ms=ms * 0.1,
        )
        per_pair.append(df)
        summary.append(summarise(df, run_id, "synthetic"))
    runs = _runs_frame([(r, b, "synthetic", k, "poselib", 0.5, dev, 2) for r, b, k, dev, _, _ in DEMO_RUNS])
    runs["config_json"] = [json.dumps({"max_keypoints": k, **conf}) for _, _, k, _, conf, _ in DEMO_RUNS]
    runs["pairset"] = "/work/demo_out/pairsets/synthforest.h5"
    runs["pairset_name"] = "synthforest"
    runs["n_pairs"] = n
    runs["git_sha"] = "3f9c2a7d41be08e6c5a9f0d2b7e4c1a8d6f3b290"  # whole, as `git rev-parse HEAD`
    vo = _runs_frame(
        [
            ("vo-geometric-sift", "geometric-sift", "tartanair", 1024, "poselib", 0.5, "cpu", 2),
            ("vo-geometric-aliked", "geometric-aliked", "tartanair", 512, "poselib", 0.5, "cpu", 2),
        ]
    )
    vo["method"], vo["matcher"], vo["kind"] = "geometric", ["sift-nn", "aliked-nn"], "vo"
    root.mkdir(parents=True, exist_ok=True)
    pd.concat([runs, vo], ignore_index=True).to_parquet(root / "runs.parquet", index=False)
    pd.concat(per_pair, ignore_index=True).to_parquet(root / "per_pair.parquet", index=False)
    pd.concat(summary, ignore_index=True).to_parquet(root / "summary.parquet", index=False)
    _per_sequence_frame(
        [
            (rid, name, seq, 20, ate, 0.1 * ate, 1.0, 0.02, 0.3, 3.0, 0.05, 1.5, 1.0)
            for rid, name, ates in (
                ("vo-geometric-sift", "geometric-sift", (0.8, 1.9)),
                ("vo-geometric-aliked", "geometric-aliked", (0.6, 2.4)),
            )
            for seq, ate in zip(("synthetic-P000", "tartanair-sample-P000"), ates)
        ]
    ).to_parquet(root / "per_sequence.parquet", index=False)
    return root


@pytest.fixture(scope="module")
def demo_site(tmp_path_factory):
    from forestbench.leaderboard import build_site

    root = tmp_path_factory.mktemp("lb_demo")
    index = build_site([demo_like_results(root / "results")], root / "site")
    proc = _run(root, index.as_uri(), "--dump-dom", "--window-size=1400,1000", "--hide-scrollbars")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert _console_errors(proc.stderr) == []
    return index.parent, proc.stdout


def _table_html(dom: str, table_id: str) -> str:
    start = dom.rindex('<div class="scroll"', 0, dom.index(f'id="{table_id}"'))
    return dom[start : dom.index("</table>", start)]


def test_demo_site_at_1400px_shows_who_wins(demo_site):
    """Best row first in each pose table and its value bold; AUC@10 with its interval, vs best and
    time inside the 1400 px viewport; every measured table names its pair set and pair count."""
    site, dom = demo_site
    body = re.search(r"<body([^>]*)>", dom).group(1)
    assert 'data-ready="1"' in body and "data-js-error" not in body
    viewport = int(re.search(r'data-viewport="(\d+)"', body).group(1))
    assert 1300 <= viewport <= 1400, viewport
    pose_ids = re.findall(r'<table class="lb sortable" id="(pose-[^"]+)"', dom)
    assert pose_ids == ["pose-synthetic"]
    # no table scrolls sideways at 1400 px, the provenance table included
    overflow = dict(
        (t, int(px))
        for px, t in re.findall(
            r'<div class="scroll" data-overflow-px="(\d+)"><table class="lb sortable" id="([^"]+)"', dom
        )
    )
    assert len(overflow) > 10 and "provenance" in overflow
    assert {t: px for t, px in overflow.items() if px} == {}
    # the provenance table shows each run's git sha whole, inside the viewport
    start = dom.index('<table class="lb sortable" id="provenance"')
    prov = dom[start : dom.index("</table>", start)]
    heads = re.findall(r'<th scope="col"[^>]*data-right="(\d+)"[^>]*>(.*?)</th>', prov, flags=re.S)
    right = {_strip_tags(label): int(r) for r, label in heads}
    assert right["git sha"] <= viewport and right["Details"] <= viewport, right
    assert prov.count(">3f9c2a7d41be08e6c5a9f0d2b7e4c1a8d6f3b290<") == len(DEMO_RUNS)
    for tid in pose_ids:
        block = _table_html(dom, tid)
        heads = re.findall(r'<th scope="col"[^>]*data-right="(\d+)"[^>]*>(.*?)</th>', block, flags=re.S)
        right = {_strip_tags(label): int(r) for r, label in heads}
        for label in ("Rank", "Method", "AUC@10°", "vs best (AUC@10°)", "Time per pair (ms)", "Details"):
            assert right[label] <= viewport, (label, right, viewport)
        assert "Hardware" not in right and "Run" not in right  # in the row's details
        assert re.search(r'data-overflow-px="0"', block), "the table scrolls sideways at 1400 px"
        rows = re.findall(r'<tr class="measured"[^>]*>(.*?)</tr>', block, flags=re.S)
        cells = [re.findall(r'<td[^>]*data-sort="([^"]*)"[^>]*>(.*?)</td>', r, flags=re.S) for r in rows]
        labels = [_strip_tags(label) for _, label in heads]
        auc = labels.index("AUC@10°")
        values = [float(c[auc][0]) for c in cells]
        assert values == sorted(values, reverse=True), "ordered by the primary metric"
        assert _strip_tags(cells[0][0][1]) == "1" and "<strong>" in cells[0][auc][1], "best first, bold"
        assert not any("<strong>" in c[auc][1] for c in cells[1:] if float(c[auc][0]) < values[0])
        assert re.fullmatch(r"\d\.\d{3} \[\d\.\d{3}, \d\.\d{3}\]", _strip_tags(cells[0][auc][1]))
        assert _strip_tags(cells[0][labels.index("vs best (AUC@10°)")][1]) == "best"
        assert "sift-nn (contrast_threshold=0.02, ratio_th=0.9, root_sift)" in {
            _strip_tags(c[1][1]) for c in cells
        }
    # every measured table names its pair set, its trajectories and the number of pairs
    measured = re.findall(r'<table class="lb sortable" id="((?:pose|precision|details|groups)-[^"]+)"', dom)
    assert len(measured) == 4
    for tid in measured:
        head = dom[dom.index(f'<h3 id="h-{tid}"') : dom.index(f'id="{tid}"')]
        assert re.search(
            r'<p class="pairs">.*Pair set synthforest\.h5 \(dataset Synthetic forest; 4 trajectories.*'
            r"synthforest/Easy/P000.*; 68 pairs",
            head,
        ), head
    # the VO means stay within one dataset; the paper's numbers are one part at the end
    assert re.findall(r'<table class="lb sortable" id="(vo-mean-[^"]+)"', dom) == ["vo-mean-tartanair"]
    sections = [_strip_tags(h) for h in re.findall(r"<h2>(.*?)</h2>", dom)]
    assert sections == ["Synthetic forest", "Visual odometry", "Reported in the paper", "Provenance"]


def test_demo_site_row_details_and_take_away(demo_site):
    site, dom = demo_site
    block = _table_html(dom, "pose-synthetic")
    details = re.findall(
        r'<tr class="detail" id="([^"]+)" hidden=""><td colspan="\d+">(.*?)</td></tr>', block, re.S
    )
    assert len(details) == len(DEMO_RUNS)
    text = _strip_tags(details[0][1])
    assert "Hardware" in text and "Run" in text and "Pairs evaluated on" in text
    assert "forestbench run" in text and "--pairset /work/demo_out/pairsets/synthforest.h5" in text
    links = re.findall(
        r'href="(data/[^"]+)"', dom[dom.index('id="pose-synthetic"') :][:200000].split("<h3")[0]
    )
    assert "data/pose-synthetic.csv" in links and "data/results-0/per_pair.parquet" in links
    for link in links:
        assert (site / link).is_file(), link


def _svg_colours(svg: str) -> dict[str, set[str]]:
    """method -> colours of the marks drawn for it (the artists' ids are fb-<method>-<k>)."""
    out: dict[str, set[str]] = {}
    for m in re.finditer(r'<g id="fb-([a-z0-9._-]+?)-\d+"[^>]*>(.*?)</g>', svg, flags=re.S):
        colours = set(re.findall(r"(?:stroke|fill): ?(#[0-9a-f]{6})", m.group(2)))
        out.setdefault(m.group(1), set()).update(colours)
    return out


def test_demo_site_one_colour_per_method_in_every_svg(demo_site):
    site, dom = demo_site
    svgs = sorted((site / "plots").glob("*.svg"))
    assert {p.stem for p in svgs} == {
        "precision_vs_threshold_synthetic",
        "auc_vs_keypoints_synthetic",
        "auc_vs_threshold_synthetic",
        "runtime_vs_accuracy_synthetic",
        "vo_ate_per_sequence",
    }
    for p in svgs:  # an SVG beside every PNG, linked from the page
        assert p.with_suffix(".png").is_file() and f'href="plots/{p.name}"' in dom
    per_plot = {p.stem: _svg_colours(p.read_text(encoding="utf-8")) for p in svgs}
    seen: dict[str, set[str]] = {}
    for plot, colours in per_plot.items():
        for method, cs in colours.items():
            assert len(cs) == 1, (plot, method, cs)
            seen.setdefault(method, set()).update(cs)
    assert {"sift-nn", "orb-nn", "aliked-nn", "aliked-lightglue", "geometric-sift"} <= set(seen)
    assert all(len(cs) == 1 for cs in seen.values()), seen  # the same colour in every plot
    assert len({next(iter(cs)) for cs in seen.values()}) == len(seen), "two methods share a colour"
    # runtime vs accuracy: log time axis, the GPU run marked apart from the CPU runs
    rt = (site / "plots" / "runtime_vs_accuracy_synthetic.svg").read_text(encoding="utf-8")
    assert "log scale" in rt and "marker: GPU" in rt and "marker: CPU" in rt


def _min_font_pt(svg: str) -> float:
    """The smallest text of an SVG figure, in its own units (pt: matplotlib writes 72 units/inch)."""
    return min(float(v) for v in re.findall(r"font-size: ?([0-9.]+)px", svg))


def test_demo_site_plot_text_is_readable_at_1400px(demo_site, tmp_path):
    """Every figure as Chromium shows it at 1400 px: its smallest text (legends, ticks) at least
    11 px high on screen, and a screenshot of the page is not blank."""
    site, dom = demo_site
    shown = dict(re.findall(r'<img src="(plots/[^"]+\.png)"[^>]*data-shown-px="(\d+)"', dom))
    assert {Path(p).stem for p in shown} >= {
        "auc_vs_keypoints_synthetic",
        "auc_vs_threshold_synthetic",
        "precision_vs_threshold_synthetic",
        "runtime_vs_accuracy_synthetic",
        "vo_ate_per_sequence",
    }, shown
    for png, px in shown.items():
        svg = (site / png).with_suffix(".svg").read_text(encoding="utf-8")
        view_w = float(re.search(r'viewBox="0 0 ([0-9.]+) ', svg).group(1))
        on_screen = _min_font_pt(svg) * int(px) / view_w
        assert on_screen >= 11.0, (png, on_screen, px)
    shot = tmp_path / "shot.png"
    proc = _run(tmp_path, (site / "index.html").as_uri(), f"--screenshot={shot}", "--window-size=1400,3000")
    assert proc.returncode == 0 and _console_errors(proc.stderr) == []
    import cv2

    img = cv2.imread(str(shot))
    assert img.shape[:2] == (3000, 1400) and img.std() > 10


def _figures_saved(monkeypatch) -> list:
    """Every matplotlib Figure saved from now on (the leaderboard saves each as PNG, then SVG)."""
    from matplotlib.figure import Figure

    figs, save = [], Figure.savefig

    def spy(fig, *args, **kwargs):
        if fig not in figs:
            figs.append(fig)
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    return figs


def _title(fig) -> str:
    return fig._suptitle.get_text() if fig._suptitle else fig.axes[0].get_title()


def test_auc_vs_threshold_intervals_are_bars_apart_not_bands(tmp_path, monkeypatch):
    """No shaded band (eight overlapping ones read as one blur): each run's interval is an error bar,
    at least 3 px beside the other runs' at the same threshold."""
    from matplotlib.collections import PolyCollection

    from forestbench.leaderboard import build_site

    figs = _figures_saved(monkeypatch)
    build_site([demo_like_results(tmp_path / "r")], tmp_path / "s")
    (fig,) = [f for f in figs if "pose AUC vs threshold" in _title(f)]
    ax = fig.axes[0]
    assert not [c for c in ax.collections if isinstance(c, PolyCollection)]
    lines = [c.lines[0] for c in ax.containers]  # each error bar's data line (not its caps)
    xs = np.array([ax.transData.transform(np.c_[ln.get_xdata(), ln.get_ydata()])[:, 0] for ln in lines])
    assert xs.shape == (len(DEMO_RUNS), 7)  # one marker line per run, 7 thresholds
    gaps = np.diff(np.sort(xs, axis=0), axis=0)
    assert gaps.min() >= 3.0, gaps.min()


def _budgets_set_to(results: Path, budget: int) -> Path:
    import pandas as pd

    runs = pd.read_parquet(results / "runs.parquet")
    runs.loc[runs["kind"] != "vo", "max_keypoints"] = budget
    runs.to_parquet(results / "runs.parquet", index=False)
    return results


def _paper_point(method: str, auc: dict[str, float], keypoints: str):
    from forestbench.leaderboard.reported import ReportedValue

    extractor, matcher = method.split(" + ")
    return [
        ReportedValue(
            "pretrained_pose", "synthetic", "", extractor, matcher, "pretrained", keypoints, "",
            f"pose_auc@{th}deg", f"{v:.3f}", v, "", "RTX",
        )
        for th, v in auc.items()
    ]  # fmt: skip


@pytest.mark.parametrize("with_paper", [False, True])
def test_auc_vs_budget_with_one_budget_lists_methods_and_says_hollow_only_with_paper_points(
    tmp_path, monkeypatch, with_paper
):
    """One budget on the plot: the x axis lists the methods (one position each, not points spread
    around "1024"); "hollow: reported in the paper" in the title exactly when a paper point is drawn."""
    from forestbench.leaderboard import plots
    from forestbench.leaderboard.results import load_results

    results = load_results([_budgets_set_to(demo_like_results(tmp_path / "r"), 1024)])
    reported = _paper_point("SuperPoint + LightGlue", {"5": 0.4, "10": 0.55, "20": 0.7}, "1024")
    figs = _figures_saved(monkeypatch)
    style = plots.make_style(results)
    plots.auc_vs_budget(results, reported, tmp_path / "site", style, {"synthetic"} if with_paper else set())
    (fig,) = figs
    assert ("hollow: reported in the paper" in _title(fig)) == with_paper
    for ax in fig.axes:
        assert ax.get_xscale() == "linear" and ax.get_xlabel() == "method (all at 1024 keypoints)"
        xs = [float(x) for c in ax.containers for x in c.lines[0].get_xdata()]
        assert sorted(set(xs)) == list(range(len(ax.containers))), xs  # one x position per method variant
        from matplotlib.collections import PathCollection

        hollow = [c for c in ax.collections if isinstance(c, PathCollection) and not c.get_facecolors().any()]
        assert len(hollow) == (1 if with_paper else 0)


def test_auc_vs_budget_with_several_budgets_keeps_the_budget_axis(tmp_path, monkeypatch):
    from forestbench.leaderboard import plots
    from forestbench.leaderboard.results import load_results

    results = load_results([demo_like_results(tmp_path / "r")])
    figs = _figures_saved(monkeypatch)
    plots.auc_vs_budget(results, [], tmp_path / "site", plots.make_style(results), set())
    (fig,) = figs
    assert "hollow" not in _title(fig)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log" and [t.get_text() for t in ax.get_xticklabels()] == ["512", "1024"]


def test_demo_site_marks_gt_scaled_vo_rows_and_explains_the_badge(demo_site):
    """Geometric VO (steps scaled to the ground truth) carries a "GT scale" badge in every VO table,
    and the note under each such table says what it means."""
    from forestbench.leaderboard.cells import GT_SCALE_NOTE

    site, dom = demo_site
    vo_ids = re.findall(r'<table class="lb sortable" id="(vo-[^"]+)"', dom)
    assert set(vo_ids) == {"vo-mean-tartanair", "vo-rpe", "vo-ate"}
    for tid in vo_ids:
        block = _table_html(dom, tid)
        rows = re.findall(r'<tr class="measured"[^>]*>(.*?)</tr>', block, flags=re.S)
        assert rows and all(
            re.search(r'geometric-(sift|aliked)[^<]*<span class="badge flag"[^>]*>GT scale</span>', r)
            for r in rows
        ), tid
        after = dom[dom.index(f'id="{tid}"') :]
        after = after[: after.index("<h3") if "<h3" in after else len(after)]
        assert html.escape(GT_SCALE_NOTE, quote=True) in after or GT_SCALE_NOTE in _strip_tags(after)
    md = (site / "leaderboard.md").read_text(encoding="utf-8")
    assert "geometric-sift (GT scale)" in md.replace("\\", "") and "GT scale: geometric VO" in md


@pytest.mark.parametrize("n_groups", [4, 8])
def test_tables_on_few_trajectories_say_why_their_intervals_are_wide(tmp_path, n_groups):
    """Fewer than 8 trajectories: every measured matching table's pairs line says its intervals are
    wide because they resample so few; from 8 on it does not."""
    import pandas as pd

    from forestbench.leaderboard import build_site

    res = demo_like_results(tmp_path / "r")
    pp = pd.read_parquet(res / "per_pair.parquet")
    groups = [f"synthforest/{lvl}/P{k:03d}" for lvl in ("Easy", "Hard") for k in range(n_groups // 2)]
    pp["group"] = [groups[i * len(groups) // 68] for i in pp["pair_idx"]]
    pp.to_parquet(res / "per_pair.parquet", index=False)
    dom = (build_site([res], tmp_path / "s", plots=False)).read_text(encoding="utf-8")
    lines = [_strip_tags(p) for p in re.findall(r'<p class="pairs">(.*?)</p>', dom, flags=re.S)]
    assert len(lines) >= 4 and all(f"{n_groups} trajectories" in ln for ln in lines), lines
    wide = [ln for ln in lines if "intervals are wide because they resample whole trajectories" in ln]
    assert len(wide) == (len(lines) if n_groups < 8 else 0)
    if wide:
        assert f"there are only {n_groups}" in wide[0]
