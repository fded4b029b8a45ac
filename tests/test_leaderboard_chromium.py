"""The leaderboard page in headless Chromium: loads without console errors, scripts run, rows shown.

Skips (with the reason) where no Chromium is installed; on Debian: `apt-get install chromium`.
"""

from __future__ import annotations

import html
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from test_leaderboard import EVIL, EVIL_NAME, RUNS, write_results

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-logging=stderr", "--v=0"]


def _chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    if Path("/usr/bin/chromium").exists():
        return "/usr/bin/chromium"
    pytest.skip("headless Chromium not installed (/usr/bin/chromium or `chromium` on PATH); "
                "on Debian: apt-get install chromium")


def _run(tmp: Path, url: str, *extra: str) -> subprocess.CompletedProcess:
    profile = tmp / "profile"
    profile.mkdir(exist_ok=True)
    cmd = [_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *extra, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def _console_errors(stderr: str) -> list[str]:
    """Console messages of the page (Chromium logs them as CONSOLE lines) and blocked loads."""
    return [ln for ln in stderr.splitlines()
            if "CONSOLE" in ln or "Refused to" in ln or "Uncaught" in ln]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from forestbench.leaderboard import build_site

    root = tmp_path_factory.mktemp("lb_chromium")
    return build_site([write_results(root / "results")], root / "site"), root


def test_page_runs_without_console_errors_and_shows_every_row(built):
    index, root = built
    from forestbench.leaderboard import load_reported
    from forestbench.leaderboard.tables import build_tables
    from forestbench.leaderboard.results import load_results

    tables = build_tables(load_results([root / "results"]), load_reported())
    pose = next(t for t in tables if t.id == "pose-tartanair")
    col = [c.key for c in pose.columns].index("auc10")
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
    section = dom[dom.index('id="pose-tartanair"'):]
    section = section[:section.index("</table>")]
    rows = re.findall(r'<tr class="(measured|reported)"[^>]*>(.*?)</tr>', section, flags=re.S)
    cells = [re.findall(r'<td[^>]*data-sort="([^"]*)"[^>]*>(.*?)</td>', r[1], flags=re.S) for r in rows]
    methods = {html.unescape(c[1][1]) for c in cells}
    assert {r[1] for r in RUNS} <= methods and EVIL_NAME in methods
    assert {"SuperPoint + LightGlue", "SuperPoint + LoFTR", "DISK + NN"} <= methods
    assert len(rows) == len(pose.rows)
    # the #sort= hash sorted the table by AUC@10 descending, missing values last
    keys = [c[col][0] for c in cells]
    nums = [float(k) for k in keys if k]
    assert nums == sorted(nums, reverse=True) and keys[len(nums):] == [""] * (len(keys) - len(nums))
    assert html.unescape(cells[0][1][1]) in ("SuperPoint + LoFTR", "SIFT + LoFTR")  # 0.890, the largest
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
    index = build_site([res], tmp_path / "site")
    from forestbench.leaderboard import load_reported, load_results
    from forestbench.leaderboard.tables import build_tables

    pose = next(t for t in build_tables(load_results([res]), load_reported()) if t.id == "pose-tartanair")
    keys = [c.key for c in pose.columns]
    col, auc = keys.index("vs_best"), keys.index("auc10")
    proc = _run(tmp_path, f"{index.as_uri()}#sort=pose-tartanair:{col}:desc", "--dump-dom")
    assert proc.returncode == 0 and _console_errors(proc.stderr) == []
    dom = proc.stdout
    assert 'data-ready="1"' in dom and html.escape(VS_BEST_NOTE) in dom
    section = dom[dom.index('id="pose-tartanair"'):]
    section = section[:section.index("</table>")]
    rows = re.findall(r'<tr class="measured"[^>]*>(.*?)</tr>', section, flags=re.S)
    cells = [re.findall(r'<td[^>]*data-sort="([^"]*)"[^>]*>(.*?)</td>', r, flags=re.S) for r in rows]
    texts = [html.unescape(c[col][1]) for c in cells]
    # the best of each pair set first (other-set is alone on its pair set), then the tie, then the worse run
    assert texts[:3] == ["best", "best", "≈ +0.000 [+0.00, +0.00]"] and texts[3].startswith("-")
    assert any(re.fullmatch(r"0\.\d{3} \[0\.\d{2}, 0\.\d{2}\]", html.unescape(c[auc][1])) for c in cells)
