"""Baselines from outside forestbench: package.module:Class, entry points, their provenance and errors."""

from __future__ import annotations

import importlib
import json
import sys

import h5py
import pandas as pd
import pytest

from forestbench.baselines import (
    REGISTRY,
    baseline_source,
    get_baseline,
    list_baselines,
    resolve_baseline,
)
from forestbench.cli import main
from forestbench.core.errors import BaselineError, ConfigError
from forestbench.run import plan_run, run_benchmark_detailed
from forestbench.run.export import make_view
from forestbench.run.predictions import done_items

from helpers import build_synth_pairset

#: An OpenCV ORB matcher as a user writes it outside the repository.
ORB_MODULE = """
import cv2
import numpy as np

from forestbench.baselines import Baseline
from forestbench.core.types import Features, Matches


class MyOrb(Baseline):
    summary = "ORB + brute-force Hamming matcher, written outside forestbench"
    licence = "Apache-2.0"
    default_conf = {{"cross_check": True}}  # keep mutual matches only

    def _setup(self):
        self.orb = cv2.ORB_create(nfeatures=int(self.conf["max_keypoints"]))
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=bool(self.conf["cross_check"]))

    def extract(self, view):
        kps, desc = self.orb.detectAndCompute(cv2.cvtColor(view.image, cv2.COLOR_RGB2GRAY), None)
        desc = np.zeros((0, 32), np.uint8) if desc is None else desc
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        h, w = view.image.shape[:2]
        return Features(pts, np.array([k.response for k in kps], np.float32), desc, (w, h))

    def match(self, f0, f1):
        {match_body}
        ms = self.bf.match(f0.descriptors, f1.descriptors) if len(f0) and len(f1) else []
        idx0 = np.array([m.queryIdx for m in ms], np.int64)
        idx1 = np.array([m.trainIdx for m in ms], np.int64)
        return Matches.from_indices(f0, f1, idx0, idx1, np.ones(len(ms), np.float32))
"""


def write_module(folder, name: str, match_body: str = "pass") -> None:
    (folder / f"{name}.py").write_text(ORB_MODULE.format(match_body=match_body))


@pytest.fixture
def plugin_path(tmp_path, monkeypatch):
    """A folder on sys.path for modules the test writes; they are forgotten afterwards."""
    folder = tmp_path / "plugins"
    folder.mkdir()
    monkeypatch.syspath_prepend(str(folder))
    before = set(sys.modules)
    yield folder
    for name in set(sys.modules) - before:
        if name.startswith("my_"):
            del sys.modules[name]
    importlib.invalidate_caches()


@pytest.fixture(scope="module")
def pairset(tmp_path_factory):
    return build_synth_pairset(tmp_path_factory.mktemp("plugins"), frames=5, dynamic=False)


def test_module_class_resolves_with_its_source(plugin_path):
    write_module(plugin_path, "my_orb")
    cls = resolve_baseline("my_orb:MyOrb")
    assert cls.__name__ == "MyOrb" and cls.kind == "sparse"
    src = baseline_source("my_orb:MyOrb")
    import hashlib

    digest = hashlib.sha256((plugin_path / "my_orb.py").read_bytes()).hexdigest()
    assert (src.origin, src.label, src.column, src.distribution) == ("module", "my_orb:MyOrb", "module", "")
    assert src.sha256 == {"my_orb.py": digest} and json.loads(src.sha256_json) == {"my_orb.py": digest}
    b = get_baseline("my_orb:MyOrb", max_keypoints=50, cross_check=False)
    assert b.conf["cross_check"] is False
    registered = baseline_source("sift-nn")
    assert (
        registered.origin == "registered" and registered.identity() is None and registered.sha256_json == ""
    )


@pytest.mark.parametrize(
    "target, source, words",
    [
        ("my_missing:Thing", None, ["my_missing:Thing", "no module named 'my_missing'", "PYTHONPATH"]),
        (
            "my_bad:Thing",
            "import not_a_module_anywhere\n",
            ["my_bad:Thing", "importing my_bad failed", "not_a_module_anywhere"],
        ),
        ("my_syntax:Thing", "def (:\n", ["my_syntax:Thing", "SyntaxError"]),
        ("my_orb:MyOrbb", None, ["my_orb:MyOrbb", "no attribute 'MyOrbb'", "did you mean 'MyOrb'"]),
        ("my_fn:thing", "def thing():\n    pass\n", ["my_fn:thing", "a function is not a subclass"]),
        ("my_cls:Thing", "class Thing:\n    pass\n", ["class Thing is not a subclass of"]),
        (
            "my_lazy:Lazy",
            "from forestbench.baselines import Baseline\nclass Lazy(Baseline):\n    def extract(self, v):\n"
            "        pass\n",
            ["my_lazy:Lazy", "a sparse baseline defines extract and match", "Lazy lacks match"],
        ),
        (
            "my_conf:C",
            "from forestbench.baselines import Baseline\nclass C(Baseline):\n    kind = 'dense'\n"
            "    default_conf = [('a', 1)]\n    def match_pair(self, a, b):\n        pass\n",
            ["my_conf:C", "default_conf must be a dict", "got list"],
        ),
        (
            "my_kind:K",
            "from forestbench.baselines import Baseline\nclass K(Baseline):\n    kind = 'magic'\n",
            ["my_kind:K", "kind 'magic' is not one of sparse, dense, vo"],
        ),
        ("no_colon_at_all:", None, ["expected package.module:Class"]),
    ],
)
def test_an_outside_class_that_cannot_run_is_one_line_naming_it(plugin_path, target, source, words, capsys):
    write_module(plugin_path, "my_orb")
    if source is not None:
        (plugin_path / f"{target.split(':')[0]}.py").write_text(source)
    with pytest.raises(BaselineError) as exc:
        resolve_baseline(target)
    msg = str(exc.value)
    assert "\n" not in msg and all(w in msg for w in words), msg
    # the CLI prints the same line and exits 1
    assert main(["weights", "fetch", target]) == 1
    assert capsys.readouterr().err.strip().splitlines() == [f"forestbench: error: {msg}"]


def test_unknown_names_list_every_form():
    with pytest.raises(ConfigError) as exc:
        resolve_baseline("sift-knn")
    msg = str(exc.value)
    assert "did you mean 'sift-nn'" in msg and "package.module:Class" in msg and "files:DIR" in msg


def test_an_unknown_set_key_names_the_target(plugin_path, pairset, tmp_path):
    write_module(plugin_path, "my_orb")
    with pytest.raises(
        ConfigError,
        match=r"baseline 'my_orb:MyOrb': unknown config key 'cross_chek' "
        r"\(did you mean 'cross_check'\?\)",
    ):
        plan_run(pairset, "my_orb:MyOrb", {"cross_chek": True}, out_dir=tmp_path)


def test_a_set_value_of_the_wrong_type_names_the_target(plugin_path, pairset, tmp_path, capsys):
    write_module(plugin_path, "my_orb")
    with pytest.raises(
        ConfigError, match=r"baseline 'my_orb:MyOrb': config key 'cross_check' expects a boolean"
    ):
        plan_run(pairset, "my_orb:MyOrb", {"cross_check": "yes"}, out_dir=tmp_path)
    argv = ["run", "--pairset", str(pairset), "--baseline", "my_orb:MyOrb", "--set", "cross_check=3"]
    assert main([*argv, "--out", str(tmp_path / "r"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'my_orb:MyOrb'" in err[0] and "'cross_check'" in err[0], err


def test_the_run_id_follows_the_module_file(plugin_path, pairset, tmp_path):
    """Editing the module makes a new run (new caches, new id); restoring it finds the old one again."""
    write_module(plugin_path, "my_orb")
    a = plan_run(pairset, "my_orb:MyOrb", {"max_keypoints": 64}, out_dir=tmp_path)
    write_module(plugin_path, "my_orb", match_body="pass  # edited")
    b = plan_run(pairset, "my_orb:MyOrb", {"max_keypoints": 64}, out_dir=tmp_path)
    assert a.run_id != b.run_id and a.cache_path != b.cache_path and a.features_path != b.features_path
    write_module(plugin_path, "my_orb")
    assert plan_run(pairset, "my_orb:MyOrb", {"max_keypoints": 64}, out_dir=tmp_path).run_id == a.run_id
    # a registered baseline's ids do not depend on any of this: its hash has no code entry
    plan = plan_run(pairset, "sift-nn", out_dir=tmp_path)
    assert "baseline_code" not in plan.cache_config and plan.cache_path.name.split("-")[1] == "sift"


def test_a_plugin_run_records_where_it_came_from(plugin_path, pairset, tmp_path):
    write_module(plugin_path, "my_orb")
    res = run_benchmark_detailed(
        pairset, "my_orb:MyOrb", {"max_keypoints": 128}, out_dir=tmp_path, progress=False
    )
    runs = pd.read_parquet(tmp_path / "runs.parquet")
    row = runs.set_index("run_id").loc[res.run_id]
    assert row["baseline"] == "my_orb:MyOrb" and row["baseline_source"] == "module"
    assert json.loads(row["baseline_sha256"]) == baseline_source("my_orb:MyOrb").sha256
    assert res.plan.cache_path.name.startswith(f"{res.plan.pairset.config_hash}-my_orb_MyOrb-")
    assert (res.per_pair["n_matches"] > 0).all()


def test_the_python_api_runs_at_the_cli_threads_or_records_its_own(plugin_path, pairset, tmp_path):
    import torch

    write_module(plugin_path, "my_orb")
    torch.set_num_threads(2)  # a notebook's setting; a run made from Python still uses the CLI's 1
    try:
        run_benchmark_detailed(
            pairset, "my_orb:MyOrb", {"max_keypoints": 64}, out_dir=tmp_path, progress=False
        )
        assert torch.get_num_threads() == 1
        run_benchmark_detailed(
            pairset, "my_orb:MyOrb", {"max_keypoints": 96}, out_dir=tmp_path, progress=False, threads=2
        )
    finally:
        torch.set_num_threads(1)
    runs = pd.read_parquet(tmp_path / "runs.parquet").sort_values("max_keypoints")
    assert runs["threads"].tolist() == [1, 2]


def test_a_plugin_raising_in_match_fails_its_run_and_keeps_what_is_stored(
    plugin_path, pairset, tmp_path, capsys
):
    """The error names the plugin, the call and the pair; the pairs before it are stored whole and
    flagged done, the failing one not at all (a rerun recomputes only what is missing)."""
    body = "if f0.keypoints[0, 0] == getattr(type(self), 'fail_at', -1): raise ValueError('boom')"
    write_module(plugin_path, "my_flaky", match_body=body)
    plan = plan_run(pairset, "my_flaky:MyOrb", {"max_keypoints": 64}, out_dir=tmp_path)
    cls = plan.baseline_cls
    # fail on the third pair: its first frame's strongest keypoint x (the model is deterministic)
    feats = cls(max_keypoints=64).extract(make_view(plan.pairset, int(plan.pairset.pair_frames[2][0])))
    cls.fail_at = float(feats.keypoints[0, 0])
    with pytest.raises(BaselineError) as exc:
        run_benchmark_detailed(
            pairset, "my_flaky:MyOrb", {"max_keypoints": 64}, out_dir=tmp_path, progress=False
        )
    msg = str(exc.value)
    assert "baseline 'my_flaky:MyOrb' raised in match on pair 2" in msg and "ValueError: boom" in msg
    with h5py.File(plan.cache_path, "r") as h5:
        assert done_items(h5["matches"]) == {0, 1} and set(h5["matches"]) == {"0", "1"}
    assert not (tmp_path / "runs.parquet").exists()
    # the CLI prints it as one line, exit 1; -v adds the plugin's own traceback
    cmd = ["run", "--pairset", str(pairset), "--baseline", "my_flaky:MyOrb", "--max-keypoints", "64",
           "--out", str(tmp_path), "--no-progress"]  # fmt: skip
    assert main(cmd) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"forestbench: error: {msg}"]
    assert main(["-v", *cmd]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "my_flaky.py" in err and err.strip().endswith(msg)


def test_wrong_return_values_are_named(plugin_path, pairset, tmp_path):
    write_module(plugin_path, "my_wrong", match_body="return {'matches': []}")
    with pytest.raises(BaselineError, match=r"match on pair 0 .* returned dict, expected .*Matches"):
        run_benchmark_detailed(
            pairset, "my_wrong:MyOrb", {"max_keypoints": 32}, out_dir=tmp_path, progress=False
        )
    body = "return Matches(f0.keypoints[:1], f1.keypoints[:1], [1.0], [len(f0)], [0])"
    write_module(plugin_path, "my_index", match_body=body)
    with pytest.raises(BaselineError, match=r"returned idx0 outside 0\.\.31"):
        run_benchmark_detailed(
            pairset, "my_index:MyOrb", {"max_keypoints": 32}, out_dir=tmp_path, progress=False
        )


# ---------------------------------------------------------------- entry points


def add_distribution(site, dist: str, version: str, entry_points: dict, module: str | None = None) -> None:
    """A distribution as pip installs it (a dist-info folder with entry_points.txt) in folder ``site``."""
    info = site / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    lines = "".join(f"{k} = {v}\n" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[forestbench.baselines]\n{lines}")
    if module:
        (info / "top_level.txt").write_text(module + "\n")


def test_an_entry_point_is_listed_and_resolved(plugin_path, capsys):
    write_module(plugin_path, "my_orb")
    add_distribution(plugin_path, "my-orb-dist", "1.2.3", {"my-orb": "my_orb:MyOrb"}, "my_orb")
    assert "my-orb" in list_baselines()
    src = baseline_source("my-orb")
    assert (src.origin, src.distribution, src.version, src.column) == (
        "entry point",
        "my-orb-dist",
        "1.2.3",
        "entry point my-orb-dist",
    )
    assert resolve_baseline("my-orb").__name__ == "MyOrb"
    assert main(["baselines", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    mine = rows["my-orb"]
    assert mine["source"] == "entry point my-orb-dist 1.2.3" and mine["ready"] is True
    assert mine["summary"].startswith("ORB + brute-force") and mine["licence"] == "Apache-2.0"
    assert rows["sift-nn"]["source"] == "registered"
    assert main(["baselines"]) == 0
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("my-orb")]
    assert line and "[entry point my-orb-dist 1.2.3]" in line[0]


def test_a_name_declared_twice_is_an_error_naming_both(plugin_path, capsys):
    write_module(plugin_path, "my_orb")
    add_distribution(plugin_path, "shadow-dist", "0.1", {"sift-nn": "my_orb:MyOrb"})
    with pytest.raises(BaselineError) as exc:
        resolve_baseline("sift-nn")
    msg = str(exc.value)
    assert "forestbench's registry (forestbench.baselines.sift:SiftNN)" in msg
    assert "shadow-dist 0.1 (my_orb:MyOrb)" in msg
    add_distribution(plugin_path / "b", "other-dist", "2.0", {"twice": "my_orb:MyOrb"})
    add_distribution(plugin_path / "c", "third-dist", "3.0", {"twice": "my_orb:MyOrb"})
    sys.path[:0] = [str(plugin_path / "b"), str(plugin_path / "c")]
    try:
        with pytest.raises(BaselineError, match="'twice' is declared twice.*other-dist 2.0.*third-dist 3.0"):
            resolve_baseline("twice")
        assert main(["baselines"]) == 1
        assert "declared twice" in capsys.readouterr().err
    finally:
        del sys.path[:2]


def test_a_registered_name_has_no_colon():
    with pytest.raises(ValueError, match="no ':'"):
        REGISTRY.register("a:b", "x:Y")


def test_listing_survives_a_broken_entry_point(plugin_path, pairset, tmp_path, capsys):
    add_distribution(plugin_path, "broken-dist", "0.0.1", {"broken": "my_not_there:Thing"})
    assert main(["baselines", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert "no module named 'my_not_there'" in rows["broken"]["error"] and rows["broken"]["ready"] is None
    assert main(["run", "--pairset", str(pairset), "--baseline", "broken", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "entry point of broken-dist 0.0.1" in err[0] and "my_not_there" in err[0]


def test_a_plugin_raising_during_vo_is_one_line_naming_it(plugin_path, tmp_path):
    from forestbench import vo
    from forestbench.loaders.synthetic import generate

    seq_dir = generate(tmp_path / "data", frames=3, width=96, height=72, seed=1, progress=False)[0]
    write_module(plugin_path, "my_vo_flaky", match_body="raise RuntimeError('no VO today')")
    seq = vo.read_sequence(seq_dir)
    with pytest.raises(BaselineError, match=r"'my_vo_flaky:MyOrb' raised during VO on .*RuntimeError: no VO"):
        vo.run_sequence(seq, "geometric", "my_vo_flaky:MyOrb", {"max_keypoints": 64}, progress=False)
