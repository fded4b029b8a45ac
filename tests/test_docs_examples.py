"""The examples of docs/your_matcher.md: shown there verbatim, and run as the page says, producing rows."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pandas as pd
import pytest

from helpers import REPO, build_synth_pairset

EXAMPLES = REPO / "docs" / "examples"
DOC = REPO / "docs" / "your_matcher.md"


@pytest.fixture(scope="module")
def pairset(tmp_path_factory):
    return build_synth_pairset(tmp_path_factory.mktemp("examples"), frames=5, dynamic=False)


def forestbench(*args, cwd) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(EXAMPLES)}
    return subprocess.run(
        [sys.executable, "-m", "forestbench", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_the_page_includes_both_examples_verbatim():
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    for name in ("opencv_matcher.py", "torch_matcher.py"):
        assert (EXAMPLES / name).read_text() in blocks, f"docs/your_matcher.md does not show {name} as it is"
    assert len((EXAMPLES / "opencv_matcher.py").read_text().splitlines()) < 30


@pytest.mark.parametrize(
    "target, extra",
    [
        ("opencv_matcher:CornerOrb", []),
        ("torch_matcher:HarrisPatches", ["--weights-dir", "weights", "--max-keypoints", "256"]),
    ],
)
def test_an_example_runs_and_produces_rows(pairset, tmp_path, target, extra):
    if "torch" in target:
        missing = forestbench(
            "run", "--pairset", str(pairset), "--baseline", target, *extra[2:], "--out", "res", cwd=tmp_path
        )
        assert missing.returncode == 1 and "harris_patches.pth" in missing.stderr  # stops at planning
        (tmp_path / "weights").mkdir()
        code = "import torch_matcher as t; t.write_weights('weights/harris_patches.pth')"
        subprocess.run(
            [sys.executable, "-c", code],
            cwd=tmp_path,
            env={**os.environ, "PYTHONPATH": str(EXAMPLES)},
            check=True,
            timeout=300,
        )
    r = forestbench(
        "run",
        "--pairset",
        str(pairset),
        "--baseline",
        target,
        *extra,
        "--out",
        "res",
        "--no-progress",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    pp = pd.read_parquet(tmp_path / "res" / "per_pair.parquet")
    runs = pd.read_parquet(tmp_path / "res" / "runs.parquet")
    assert len(pp) == 4 and (pp["n_matches"] > 20).all()  # one trajectory of 5 frames
    assert runs["baseline"].tolist() == [target] and runs["baseline_source"].tolist() == ["module"]
    # most matches are right (random ones would be a few %): measured 0.88-0.92 (CornerOrb) and
    # 0.59-0.65 (HarrisPatches, 256 keypoints) on every pair of this pair set
    assert (pp["reproj_prec@3px"] > 0.4).all()
