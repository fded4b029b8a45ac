"""The examples of docs/your_matcher.md: shown there verbatim, and run as the page says, producing rows
(the page's `PYTHONPATH=docs/examples forestbench run ...`, in this process: the folder on sys.path)."""

from __future__ import annotations

import re
import sys

import pandas as pd
import pytest

from helpers import REPO, build_synth_pairset

EXAMPLES = REPO / "docs" / "examples"
DOC = REPO / "docs" / "your_matcher.md"


@pytest.fixture(scope="module")
def pairset(tmp_path_factory):
    return build_synth_pairset(tmp_path_factory.mktemp("examples"), frames=5, dynamic=False)


@pytest.fixture
def on_the_path(tmp_path, monkeypatch, restore_process):
    """In this process as `PYTHONPATH=docs/examples forestbench ...` run in tmp_path: the examples'
    folder on sys.path, tmp_path the working directory; their modules are forgotten afterwards."""
    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    for name in ("opencv_matcher", "torch_matcher"):
        sys.modules.pop(name, None)


def forestbench(*args, capsys) -> tuple[int, str]:
    """`forestbench ARGS` (the CLI's main, in this process): its exit status and stderr."""
    from forestbench.cli import main

    capsys.readouterr()
    rc = main(list(args))
    return rc, capsys.readouterr().err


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
def test_an_example_runs_and_produces_rows(pairset, on_the_path, tmp_path, target, extra, capsys):
    if "torch" in target:
        rc, err = forestbench(
            "run", "--pairset", str(pairset), "--baseline", target, *extra[2:], "--out", "res", capsys=capsys
        )
        assert rc == 1 and "harris_patches.pth" in err  # stops at planning
        (tmp_path / "weights").mkdir()
        import torch_matcher

        torch_matcher.write_weights("weights/harris_patches.pth")
    rc, err = forestbench(
        "run",
        "--pairset",
        str(pairset),
        "--baseline",
        target,
        *extra,
        "--out",
        "res",
        "--no-progress",
        capsys=capsys,
    )
    assert rc == 0, err
    pp = pd.read_parquet(tmp_path / "res" / "per_pair.parquet")
    runs = pd.read_parquet(tmp_path / "res" / "runs.parquet")
    assert len(pp) == 4 and (pp["n_matches"] > 20).all()  # one trajectory of 5 frames
    assert runs["baseline"].tolist() == [target] and runs["baseline_source"].tolist() == ["module"]
    # most matches are right (random ones would be a few %): measured 0.88-0.92 (CornerOrb) and
    # 0.59-0.65 (HarrisPatches, 256 keypoints) on every pair of this pair set
    assert (pp["reproj_prec@3px"] > 0.4).all()
