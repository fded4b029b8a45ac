"""An outside baseline as a user ships it: a distribution declaring an entry point, built and installed
into a folder of its own, then used by every command that names a baseline (no mocks).

The package is docs/examples/opencv_matcher.py with a pyproject.toml; `pip install --no-deps
--no-build-isolation --no-index --target SITE` installs it (offline, with this environment's
setuptools). SITE on PYTHONPATH makes it visible, its dist-info included, to the `forestbench`
processes started here (the command a leaderboard row gives, the Ray run and Ray's workers); the
other commands run in this process (the CLI's `main`) with SITE on sys.path, which is where the
entry point lookup reads it from. The Ray run starts a local instance on 127.0.0.1 in its own temp
dir and stops what it started by pid.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd
import pytest

from helpers import REPO, build_synth_pairset

pytestmark = pytest.mark.slow

DIST, VERSION, NAME = "forestbench-corner-orb", "0.3.1", "corner-orb"
PYPROJECT = f"""[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "{DIST}"
version = "{VERSION}"

[tool.setuptools]
py-modules = ["opencv_matcher"]

[project.entry-points."forestbench.baselines"]
{NAME} = "opencv_matcher:CornerOrb"
"""
SOURCE = f"entry point {DIST} {VERSION}"


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("package")
    pkg = root / "corner_orb"
    pkg.mkdir()
    (pkg / "pyproject.toml").write_text(PYPROJECT)
    shutil.copy(REPO / "docs" / "examples" / "opencv_matcher.py", pkg)
    target = root / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
         "--target", str(target), str(pkg)],
        check=True, timeout=600, capture_output=True,
    )  # fmt: skip
    assert (target / f"{DIST.replace('-', '_')}-{VERSION}.dist-info" / "entry_points.txt").is_file()
    return target


@pytest.fixture(scope="module")
def env(site) -> dict:
    """A user's environment after installing it: SITE on PYTHONPATH, this venv's `forestbench` on PATH."""
    return {
        **os.environ,
        "PYTHONPATH": str(site),
        "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
    }


@pytest.fixture(scope="module")
def pairset(tmp_path_factory) -> Path:
    return build_synth_pairset(tmp_path_factory.mktemp("package_ps"), frames=5)


@pytest.fixture
def installed(site, monkeypatch, restore_process):
    """SITE on sys.path for this test, as PYTHONPATH puts it there in a new process; its module is
    forgotten afterwards, so no later test of this process imports the copy in SITE."""
    monkeypatch.syspath_prepend(str(site))
    yield site
    sys.modules.pop("opencv_matcher", None)


def cli(*args, capsys) -> str:
    """`forestbench ARGS` in this process (exit status 0); its stdout."""
    from forestbench.cli import main

    capsys.readouterr()
    assert main([str(a) for a in args]) == 0, capsys.readouterr().err
    return capsys.readouterr().out


def forestbench(env: dict, *args, cwd=None) -> subprocess.CompletedProcess:
    r = subprocess.run(
        [sys.executable, "-m", "forestbench", *map(str, args)],
        env=env, cwd=cwd, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return r


def test_listed_with_its_distribution(site, monkeypatch, capsys, restore_process):
    with monkeypatch.context() as m:
        m.syspath_prepend(str(site))
        rows = {r["name"]: r for r in json.loads(cli("baselines", "--json", capsys=capsys))}
    sys.modules.pop("opencv_matcher", None)
    assert rows[NAME]["source"] == SOURCE and rows[NAME]["ready"] is True and rows[NAME]["kind"] == "sparse"
    assert NAME not in {r["name"] for r in json.loads(cli("baselines", "--json", capsys=capsys))}


def test_run_matrix_leaderboard_and_its_reproduce_command(env, installed, pairset, tmp_path, capsys):
    out = tmp_path / "results"
    first = cli("run", "--pairset", pairset, "--baseline", NAME, "--max-keypoints", 256,
                "--out", out, "--no-progress", capsys=capsys)  # fmt: skip
    run_id = re.search(r"^run ([0-9a-f]+):", first, re.M).group(1)
    matrix = tmp_path / "m.toml"
    matrix.write_text(
        f'[matrix]\npairsets = ["{pairset}"]\nbaselines = ["{NAME}", "sift-nn"]\nmax_keypoints = [128]\n'
    )
    cli("run", "--matrix", matrix, "--out", out, "--no-progress", capsys=capsys)
    runs = pd.read_parquet(out / "runs.parquet").set_index("run_id")
    mine = runs[runs["baseline"] == NAME]
    assert len(mine) == 2 and set(mine["baseline_source"]) == {f"entry point {DIST}"}
    assert set(mine["baseline_version"]) == {VERSION}
    assert json.loads(mine.loc[run_id, "baseline_sha256"]).keys() == {"opencv_matcher.py"}
    # the leaderboard shows the source beside the name, and its command runs the row again
    cli("leaderboard", "build", out, "--out", tmp_path / "site", "--no-plots", "--no-progress", capsys=capsys)
    page = (tmp_path / "site" / "index.html").read_text()
    assert f"{NAME} [{SOURCE}]" in page
    from forestbench.leaderboard.results import load_results
    from forestbench.leaderboard.runinfo import run_command

    command = run_command(load_results([out]), run_id)
    assert f"--baseline {NAME}" in command
    again = subprocess.run(command, shell=True, env=env, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr
    assert f"run {run_id}:" in again.stdout and "stored tables reused" in again.stdout
    fresh = command.replace(f"--out {out}", f"--out {tmp_path / 'again'}")
    assert fresh != command
    rerun = subprocess.run(fresh, shell=True, env=env, capture_output=True, text=True, timeout=900)
    assert f"run {run_id}:" in rerun.stdout and "pairs computed" in rerun.stdout, rerun.stderr
    a = pd.read_parquet(out / "per_pair.parquet").query("run_id == @run_id")
    b = pd.read_parquet(tmp_path / "again" / "per_pair.parquet")
    cols = ["pair_idx", "n_kpts0", "n_kpts1", "n_matches", "pose_err_deg"]
    pd.testing.assert_frame_equal(a[cols].reset_index(drop=True), b[cols].reset_index(drop=True))


def test_vo_run_with_the_installed_matcher(installed, tmp_path, capsys):
    from forestbench.loaders.synthetic import generate

    seq = generate(tmp_path / "data", frames=6, width=160, height=120, seed=2, progress=False)[0]
    r = cli("vo", "run", "--sequence", seq, "--method", "geometric", "--baseline", NAME, "--set",
            "max_keypoints=256", "--out", tmp_path / "est.txt", "--no-progress", capsys=capsys)  # fmt: skip
    assert f"geometric ({NAME})" in r and (tmp_path / "est.txt").is_file()


def _ray_processes(temp_dir: str) -> set[int]:
    found = set()
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and temp_dir.encode() in (d / "cmdline").read_bytes():
                found.add(int(d.name))
        except OSError:
            pass
    return found


def test_the_ray_engine_imports_it_on_its_workers(env, installed, pairset, tmp_path, capsys):
    """Workers replan the run by its name in fresh processes: they find the entry point through the
    PYTHONPATH the local Ray instance inherited, and make the serial run's table."""
    matrix = tmp_path / "m.toml"
    matrix.write_text(f'[matrix]\npairsets = ["{pairset}"]\nbaselines = ["{NAME}"]\nmax_keypoints = [128]\n')
    cli("run", "--matrix", matrix, "--out", tmp_path / "serial", "--no-progress", capsys=capsys)
    ray_tmp = tempfile.mkdtemp(prefix="fbpl", dir="/tmp")  # Unix socket paths must stay short
    ray_env = {
        **env,
        "RAY_TMPDIR": ray_tmp,
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    }
    try:
        forestbench(ray_env, "run", "--matrix", matrix, "--out", tmp_path / "ray", "--engine", "ray",
                    "--shard-pairs", 4, "--no-progress")  # fmt: skip
    finally:
        deadline = time.time() + 30
        while _ray_processes(ray_tmp) and time.time() < deadline:
            time.sleep(0.5)
        for pid in _ray_processes(ray_tmp):
            os.kill(pid, signal.SIGKILL)
        shutil.rmtree(ray_tmp, ignore_errors=True)
    runs = pd.read_parquet(tmp_path / "ray" / "runs.parquet")
    assert runs["engine"].tolist() == ["ray"] and runs["baseline_source"].tolist() == [f"entry point {DIST}"]
    cols = ["run_id", "pair_idx", "n_kpts0", "n_kpts1", "n_matches", "pose_err_deg"]
    serial = pd.read_parquet(tmp_path / "serial" / "per_pair.parquet")[cols]
    ray = pd.read_parquet(tmp_path / "ray" / "per_pair.parquet")[cols]
    pd.testing.assert_frame_equal(serial.sort_values(cols[:2]).reset_index(drop=True),
                                  ray.sort_values(cols[:2]).reset_index(drop=True))  # fmt: skip
