"""`forestbench new-baseline NAME`: the skeleton it writes runs as written, by module:Class and by the
entry point its pyproject.toml declares; bad names and existing files are one line and write nothing."""

from __future__ import annotations

import importlib
import sys

import pandas as pd
import pytest
import tomllib

from forestbench.baselines import baseline_source, resolve_baseline
from forestbench.cli import main

from helpers import build_synth_pairset


@pytest.fixture
def forget_skeleton_module():
    before = set(sys.modules)
    yield
    for name in set(sys.modules) - before:
        if name.startswith("zz_"):
            del sys.modules[name]
    importlib.invalidate_caches()


def test_the_skeleton_runs_as_written(tmp_path, monkeypatch, capsys, forget_skeleton_module):
    out = tmp_path / "zz-corner"
    assert main(["new-baseline", "zz-corner", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "pyproject.toml", "zz_corner.py"]
    assert f"PYTHONPATH={out} forestbench run --pairset PAIRSET.h5" in printed
    assert "--baseline zz_corner:ZzCorner" in printed and "--baseline zz-corner" in printed
    project = tomllib.loads((out / "pyproject.toml").read_text())
    assert project["project"]["entry-points"]["forestbench.baselines"] == {"zz-corner": "zz_corner:ZzCorner"}
    assert project["tool"]["setuptools"]["py-modules"] == ["zz_corner"]

    monkeypatch.syspath_prepend(str(out))
    cls = resolve_baseline("zz_corner:ZzCorner")
    assert cls.kind == "sparse" and cls.default_conf == {"fast_threshold": 20}
    assert baseline_source("zz_corner:ZzCorner").origin == "module"
    pairset = build_synth_pairset(tmp_path / "ps", frames=4, dynamic=False)
    results = tmp_path / "results"
    argv = ["run", "--pairset", str(pairset), "--baseline", "zz_corner:ZzCorner", "--out", str(results)]
    assert main([*argv, "--max-keypoints", "256", "--no-progress"]) == 0
    runs = pd.read_parquet(results / "runs.parquet")
    assert runs["baseline"].tolist() == ["zz_corner:ZzCorner"] and runs["baseline_source"].tolist() == [
        "module"
    ]
    pairs = pd.read_parquet(results / "per_pair.parquet")
    assert len(pairs) > 0 and (pairs["n_matches"] > 0).all()


@pytest.mark.parametrize(
    "argv, words",
    [
        (["My_Matcher"], "is not a baseline name"),
        (["-x"], None),  # argparse: a flag, not a name
        (["sift-nn"], "'sift-nn' is a built-in baseline"),
        (["numpy"], "a module 'numpy' is already importable"),
        (["zz-ok", "--out", ""], None),  # argparse: no empty values
    ],
)
def test_a_name_it_cannot_use_is_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys, argv, words):
    monkeypatch.chdir(tmp_path)
    code = main(["new-baseline", *argv]) if words else None
    if words is None:
        with pytest.raises(SystemExit):
            main(["new-baseline", *argv])
    else:
        assert code == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_existing_files_are_kept_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "zz_mine.py").write_text("# my work\n")
    assert main(["new-baseline", "zz-mine", "--out", str(out)]) == 1
    assert "already has zz_mine.py; pass --overwrite" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["zz_mine.py"] and (
        out / "zz_mine.py"
    ).read_text() == "# my work\n"
    assert main(["new-baseline", "zz-mine", "--out", str(out), "--overwrite"]) == 0
    assert "class ZzMine(Baseline)" in (out / "zz_mine.py").read_text()
