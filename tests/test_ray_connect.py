"""`--engine ray --address ...`: the address forms, a bounded connect and one-line errors (no mocks).

The token-authenticated head is a real `ray start --head --block` on 127.0.0.1 in its own temp
dir, with its token in its environment only (RAY_AUTH_TOKEN: ~/.ray is never touched), stopped by
its pid; the processes it started are found by that temp dir and stopped by their pids too.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from helpers import REPO, build_synth_pairset

TOKEN = "0123456789abcdef0123456789abcdef"


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_AUTH", "RAY_ADDRESS"))}
    return {**env, "RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", **extra}


def _cli(*args, env=None, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "forestbench", *args],
        cwd=REPO,
        env=env or _env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _error_lines(stderr: str) -> list[str]:
    """The lines forestbench itself printed (Ray's C++ warnings start with '[')."""
    return [line for line in stderr.splitlines() if not line.startswith("[")]


@pytest.fixture(scope="module")
def matrix(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("connect")
    ps = build_synth_pairset(root, frames=3, dynamic=False)
    path = root / "matrix.toml"
    path.write_text(f'[matrix]\npairsets = ["{ps}"]\nbaselines = ["orb-nn"]\n')
    return path


@pytest.mark.parametrize(
    "address, says",
    [
        ("foo:bar", "expected local, auto or HOST:PORT"),
        ("10.0.0.1", "expected local, auto or HOST:PORT"),
        ("10.0.0.1:70000", "expected local, auto or HOST:PORT"),
        ("ray://10.0.0.1:10001", "Ray Client (ray://) is not supported"),
    ],
)
def test_a_malformed_address_is_one_line_before_anything_runs(
    address, says, tmp_path, capfd, restore_process
):
    """Checked before the matrix is even read (it does not exist here). In this process (the CLI's
    `main`, as `python -m forestbench` runs it): capfd holds all that the process wrote to fd 2."""
    from forestbench.cli import main

    argv = ["run", "--matrix", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "r")]
    assert main([*argv, "--engine", "ray", "--address", address]) == 1
    err = capfd.readouterr().err
    assert err.splitlines() == [err.strip()] and says in err and address in err


def test_check_address_forms():
    from forestbench.distributed.connect import ClusterError, check_address

    assert check_address("local") is None and check_address("auto") is None
    assert check_address("node-7.cluster:6379") == ("node-7.cluster", 6379)
    assert check_address("10.0.0.1:1") == ("10.0.0.1", 1)
    for bad in ("", ":6379", "host:", "host:0", "[::1]:6379", "host:6379:1"):
        with pytest.raises(ClusterError):
            check_address(bad)


def test_nothing_listening_ends_at_the_connect_timeout_in_one_line(matrix, tmp_path, capfd, restore_process):
    """In this process, as the malformed addresses: the port is probed before Ray is asked anything."""
    from forestbench.cli import main

    argv = ["run", "--matrix", str(matrix), "--out", str(tmp_path / "r"), "--engine", "ray"]
    capfd.readouterr()
    t0 = time.monotonic()
    rc = main([*argv, "--address", "127.0.0.1:1", "--connect-timeout", "3"])
    took = time.monotonic() - t0
    err = capfd.readouterr().err
    assert rc == 1, err
    assert _error_lines(err) == [err.strip()]
    assert "no Ray head answers at 127.0.0.1:1 (Connection refused) within 3 s (--connect-timeout)" in err
    assert 3 <= took < 30, took
    assert not (tmp_path / "r" / "runs.parquet").exists()


def test_the_default_connect_timeout_is_60_s():
    from forestbench.cli import build_parser

    for argv in (
        ["run", "--matrix", "m.toml", "--out", "r"],
        ["vo", "bench", "--matrix", "m.toml", "--out", "r"],
    ):
        args = build_parser().parse_args(argv)
        assert (args.connect_timeout, args.wait_nodes) == (60.0, 0)


def test_sigterm_while_waiting_for_the_head_stops_at_once(matrix, tmp_path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "forestbench",
            "-v",
            "run",
            "--matrix",
            str(matrix),
            "--out",
            str(tmp_path / "r"),
            "--engine",
            "ray",
            "--address",
            "127.0.0.1:1",
            "--connect-timeout",
            "60",
        ],
        cwd=REPO,
        env=_env(),
        stderr=subprocess.PIPE,
        text=True,
    )
    lines = []
    for line in proc.stderr:
        lines.append(line.rstrip("\n"))
        if "waiting for the Ray head at 127.0.0.1:1" in line:
            break
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    rest = proc.communicate(timeout=30)[1]
    assert proc.returncode == 143 and time.monotonic() - t0 < 10, lines + rest.splitlines()
    assert rest.strip().splitlines()[-1].startswith("forestbench: stopped by SIGTERM; ")


def test_auto_without_a_cluster_names_where_it_looked(matrix, tmp_path, monkeypatch, capfd, restore_process):
    """In this process: `auto` is resolved (from $RAY_TMPDIR, read when it is resolved) before Ray is
    asked anything."""
    from forestbench.cli import main

    ray_tmp = tempfile.mkdtemp(prefix="fbauto", dir="/tmp")
    for name in [k for k in os.environ if k.startswith(("RAY_AUTH", "RAY_ADDRESS"))]:
        monkeypatch.delenv(name)
    monkeypatch.setenv("RAY_TMPDIR", ray_tmp)
    capfd.readouterr()
    try:
        rc = main(["run", "--matrix", str(matrix), "--out", str(tmp_path / "r"), "--engine", "ray",
                   "--address", "auto"])  # fmt: skip
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    err = capfd.readouterr().err
    if "no Ray cluster found" not in err:
        pytest.skip("another Ray cluster runs on this machine (auto's fallback finds its GCS)")
    assert rc == 1 and err.splitlines() == [err.strip()]
    assert "$RAY_TMPDIR/ray" in err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def token_head():
    """A one-node head with token authentication: its HOST:PORT."""
    from test_ray_engine import _ray_processes

    temp = tempfile.mkdtemp(prefix="fbtok", dir="/tmp")  # Unix socket paths must stay short
    port = _free_port()
    head = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "ray"),
            "start",
            "--head",
            "--block",
            "--port",
            str(port),
            "--node-ip-address",
            "127.0.0.1",
            "--temp-dir",
            os.path.join(temp, "ray"),
            "--num-cpus",
            "1",
            "--include-dashboard",
            "false",
            "--object-store-memory",
            str(80 * 1024 * 1024),
        ],
        env=_env(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=TOKEN),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60
        while not (Path(temp) / "ray" / "ray_current_cluster").exists() and head.poll() is None:
            assert time.monotonic() < deadline, "the token head did not start within 60 s"
            time.sleep(0.2)
        yield f"127.0.0.1:{port}"
    finally:
        head.send_signal(signal.SIGTERM)  # `ray start --block` stops what it started
        try:
            head.wait(timeout=30)
        except subprocess.TimeoutExpired:
            head.kill()
        for pid in _ray_processes(temp, open_files=True):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        shutil.rmtree(temp, ignore_errors=True)


@pytest.mark.slow
def test_a_driver_without_the_token_is_told_the_cause(token_head, matrix, tmp_path):
    t0 = time.monotonic()
    out = _cli(
        "run",
        "--matrix",
        str(matrix),
        "--out",
        str(tmp_path / "r"),
        "--engine",
        "ray",
        "--address",
        token_head,
    )
    assert out.returncode == 1 and time.monotonic() - t0 < 30
    lines = _error_lines(out.stderr)
    assert len(lines) == 1 and "InvalidAuthToken" in lines[0], out.stderr
    assert f"the Ray head at {token_head} refused this driver's token" in lines[0]
    assert "RAY_AUTH_MODE=token" in lines[0] and "on every node" in lines[0]


@pytest.mark.slow
def test_with_the_token_it_joins_and_waits_for_the_nodes_asked(token_head, matrix, tmp_path):
    """--wait-nodes 2 on a one-node cluster: it joined (the token is right), then waits out the timeout."""
    out = _cli(
        "run",
        "--matrix",
        str(matrix),
        "--out",
        str(tmp_path / "r"),
        "--engine",
        "ray",
        "--address",
        token_head,
        "--wait-nodes",
        "2",
        "--connect-timeout",
        "3",
        env=_env(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=TOKEN),
    )
    assert out.returncode == 1, out.stderr
    lines = _error_lines(out.stderr)
    assert lines[-1].startswith(
        "forestbench: error: 1 of the 2 nodes of --wait-nodes joined the Ray cluster at "
        f"{token_head} within 3 s"
    ), out.stderr
    assert not (tmp_path / "r" / "runs.parquet").exists()


@pytest.mark.slow
def test_runs_record_node_ids_and_a_rerun_that_computes_nothing_keeps_the_provenance(
    token_head, matrix, tmp_path, capsys, restore_process
):
    """On the token cluster: export_hosts names the Ray node id; a Ray rerun of a run a serial run
    computed (in this process: no Ray in it), and of one the Ray run computed, computes nothing and
    leaves all three tables as they were."""
    import json
    import re

    import pandas as pd

    from forestbench.cli import main

    env = _env(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=TOKEN)
    ray_run = ("run", "--matrix", str(matrix), "--engine", "ray", "--address", token_head, "--no-progress")
    tables = ("runs", "per_pair", "summary")
    for first_engine in ("serial", "ray"):
        out = tmp_path / first_engine
        if first_engine == "serial":
            assert main(["run", "--matrix", str(matrix), "--out", str(out), "--no-progress"]) == 0
        else:
            first = _cli(*ray_run, "--out", str(out), env=env)
            assert first.returncode == 0, first.stderr
        before = {t: pd.read_parquet(out / f"{t}.parquet") for t in tables}
        assert list(before["runs"]["engine"]) == [first_engine]
        if first_engine == "ray":
            hosts = json.loads(before["runs"]["export_hosts"].iloc[0])
            assert len(hosts) == 1 and re.fullmatch(r"[0-9a-f]{56}", hosts[0]["node_id"]), hosts
        time.sleep(1.1)  # started_at has a 1 s resolution: a rewrite would show
        again = _cli(*ray_run, "--out", str(out), env=env)
        assert again.returncode == 0, again.stderr
        assert "1 runs in" in again.stdout and "1 had nothing to compute" in again.stdout, again.stdout
        assert "0 export tasks" in again.stdout
        for t in tables:
            pd.testing.assert_frame_equal(pd.read_parquet(out / f"{t}.parquet"), before[t], obj=t)
