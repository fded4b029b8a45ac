"""`vo bench` with method = "files": another program's trajectories, scored as `vo eval` scores them."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from forestbench import vo
from forestbench.cli import main
from forestbench.core.conventions import T_to_pose7
from forestbench.core.errors import InputError
from forestbench.loaders.synthetic import generate
from forestbench.protocols import get_protocol
from forestbench.vo.bench import protocol_columns

from protocol_trees import cut_protocols, write_tartanair_tree


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("vo_files")
    return generate(root / "data", frames=12, width=160, height=120, seed=5, progress=False)[0]


def outside_trajectory(seq_dir, path, noise_m: float, seed: int = 0) -> None:
    """The ground truth, shifted and noisy, as TartanAir rows: what an outside VO system might write."""
    seq = vo.read_sequence(seq_dir)
    rows = T_to_pose7(seq.T_c2w_ned)
    rows[:, :3] += np.random.default_rng(seed).normal(0, noise_m, rows[:, :3].shape) + [1.0, -2.0, 0.5]
    np.savetxt(path, rows, fmt="%.9e")


def write_matrix(folder, sequence, methods: str, bench: str = "") -> object:
    path = folder / "vo.toml"
    path.write_text(
        f'[bench]\nscale = true\n{bench}\n[[sequence]]\nname = "forest"\npath = "{sequence}"\n\n{methods}'
    )
    return path


def test_files_method_gets_the_ate_vo_eval_gives(sequence, tmp_path, capsys):
    traj = tmp_path / "orbslam"
    traj.mkdir()
    outside_trajectory(sequence, traj / "forest.txt", 0.05)
    (traj / "method.toml").write_text('version = "3.0"\n')
    matrix = write_matrix(
        tmp_path,
        sequence,
        '[[method]]\nname = "orbslam3"\nmethod = "files"\npath = "orbslam"\n\n'
        '[[method]]\nname = "geo"\nmethod = "geometric"\nbaseline = "orb-nn"\n'
        "set = { max_keypoints = 256 }\n",
    )
    assert (
        main(["vo", "bench", "--matrix", str(matrix), "--out", str(tmp_path / "res"), "--no-progress"]) == 0
    )
    capsys.readouterr()
    assert main(["vo", "eval", str(sequence), str(traj / "forest.txt"), "--scale", "--json"]) == 0
    ref = json.loads(capsys.readouterr().out)
    ps = pd.read_parquet(tmp_path / "res" / "per_sequence.parquet").set_index("method")
    row = ps.loc["orbslam3"]
    for col in ("ate_m", "rpe_trans_m", "rpe_rot_deg", "rpe1_trans_m", "rpe1_rot_deg", "scale"):
        assert row[col] == ref[col], col
    assert row["frames"] == 12 and np.isnan(row["fps"]) and "geo" in ps.index
    runs = pd.read_parquet(tmp_path / "res" / "runs.parquet").set_index("baseline")
    mine = runs.loc["orbslam3"]
    assert (mine["method"], mine["kind"], mine["baseline_version"]) == ("files", "vo", "3.0")
    assert mine["baseline_source"] == f"files:{traj}"
    assert set(json.loads(mine["baseline_sha256"])) == {"forest.txt", "method.toml"}
    assert runs.loc["geo", "baseline_source"] == "registered"
    assert (tmp_path / "res" / "plots" / f"traj_{mine['run_id']}_forest.png").is_file()
    # another file: another run id
    old = mine["run_id"]
    outside_trajectory(sequence, traj / "forest.txt", 0.08, seed=1)
    entry = vo.load_matrix(matrix)["method"][0]
    assert vo.bench.plan_method(entry, vo.load_matrix(matrix)["bench"], tmp_path, base=tmp_path).run_id != old


def test_a_missing_trajectory_is_one_line_naming_the_sequence(sequence, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    matrix = write_matrix(tmp_path, sequence, '[[method]]\nname = "x"\nmethod = "files"\npath = "empty"\n')
    assert main(["vo", "bench", "--matrix", str(matrix), "--out", str(tmp_path / "res")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no trajectory for sequence 'forest'" in err[0] and "forest.txt" in err[0]


@pytest.mark.parametrize(
    "methods, bench, words",
    [
        ('[[method]]\nname = "x"\nmethod = "files"\n', "", ['path = DIR goes with method = "files"']),
        ('[[method]]\nname = "x"\nmethod = "geometric"\npath = "a"\n', "", ["path = DIR goes with"]),
        (
            '[[method]]\nname = "x"\nmethod = "files"\npath = "a"\n',
            "max_frames = 5",
            ["max_frames must be 0"],
        ),
    ],
)
def test_files_method_config_errors(sequence, tmp_path, methods, bench, words):
    with pytest.raises(InputError) as exc:
        vo.load_matrix(write_matrix(tmp_path, sequence, methods, bench))
    assert all(w in str(exc.value) for w in words)


# -- a files method on a bench that names a VO protocol ------------------------------------------
VO200 = "tartanair-forest-vo200"
CUT = 5  # frames per trajectory under the test-only protocol cut


@pytest.fixture
def protocol_bench(tmp_path, monkeypatch):
    """(matrix, trajectory folder, protocol) of a files-only bench on every sequence of VO200, cut to
    CUT frames; each trajectory is its ground truth, shifted and noisy."""
    cut_protocols(monkeypatch, CUT)
    protocol = get_protocol(VO200)
    data = write_tartanair_tree(tmp_path / "data", protocol)
    traj = tmp_path / "outside"
    seqs = ""
    for k, name in enumerate(protocol.trajectories):
        (traj / name).parent.mkdir(parents=True, exist_ok=True)
        outside_trajectory(data / name, traj / f"{name}.txt", 0.01, seed=k)
        seqs += f'[[sequence]]\nname = "{name}"\npath = "{data / name}"\n\n'
    matrix = tmp_path / "vo.toml"
    matrix.write_text(
        f'[bench]\nprotocol = "{VO200}"\n\n{seqs}[[method]]\nname = "outside"\nmethod = "files"\n'
        'path = "outside"\n'
    )
    return matrix, traj, protocol


def test_files_method_on_a_protocol_bench_gets_the_protocol_columns(protocol_bench, tmp_path):
    matrix, traj, protocol = protocol_bench
    res = vo.run_bench(matrix, tmp_path / "res")
    assert len(res["rows"]) == len(protocol.trajectories) == 6
    (row,) = pd.read_parquet(tmp_path / "res" / "runs.parquet").to_dict("records")
    # the columns a geometric/forestvo run on the same sequences carries (protocol_columns), which
    # differ from a run without a protocol ("" / NaN)
    want = protocol_columns(protocol, {t: CUT for t in protocol.trajectories})
    assert {k: row[k] for k in want} == want
    assert want["protocol_version"].endswith(f"+test-frames-{CUT}") and want["protocol_coverage"] == 1.0
    # the protocol names its trajectories with '/', so the files lie in subfolders: they are the run
    assert set(json.loads(row["baseline_sha256"])) == {f"{t}.txt" for t in protocol.trajectories}
    first = next(iter(protocol.trajectories))
    outside_trajectory(tmp_path / "data" / first, traj / f"{first}.txt", 0.02, seed=9)
    mx = vo.load_matrix(matrix)
    again = vo.bench.plan_method(mx["method"][0], mx["bench"], tmp_path, base=tmp_path).run_id
    assert again != row["run_id"]


def test_files_trajectory_not_of_the_protocols_length_is_one_line(protocol_bench, tmp_path, capsys):
    matrix, traj, protocol = protocol_bench
    name = sorted(protocol.trajectories)[2]
    rows = np.loadtxt(traj / f"{name}.txt")
    np.savetxt(traj / f"{name}.txt", rows[:-1], fmt="%.9e")  # one pose short of the protocol's CUT
    assert main(["vo", "bench", "--matrix", str(matrix), "--out", str(tmp_path / "res")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"sequence {name!r}" in err[0] and f"{CUT - 1} poses" in err[0] and str(CUT) in err[0]
    assert VO200 in err[0]
    assert not (tmp_path / "res" / "runs.parquet").exists()


def test_files_method_on_a_sequence_longer_than_the_protocol_is_one_line(tmp_path, monkeypatch, capsys):
    """The sequence folder itself is longer than the protocol: a files method cannot cut it
    (max_frames must be 0), so the message does not send the user to max_frames."""
    cut_protocols(monkeypatch, CUT)
    protocol = get_protocol(VO200)
    data = write_tartanair_tree(tmp_path / "data", protocol, frames=CUT + 2)
    traj, seqs = tmp_path / "outside", ""
    for name in protocol.trajectories:
        (traj / name).parent.mkdir(parents=True, exist_ok=True)
        outside_trajectory(data / name, traj / f"{name}.txt", 0.01)
        seqs += f'[[sequence]]\nname = "{name}"\npath = "{data / name}"\n\n'
    matrix = tmp_path / "vo.toml"
    matrix.write_text(
        f'[bench]\nprotocol = "{VO200}"\n\n{seqs}[[method]]\nname = "o"\nmethod = "files"\npath = "outside"\n'
    )
    assert main(["vo", "bench", "--matrix", str(matrix), "--out", str(tmp_path / "res")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    first = next(iter(protocol.trajectories))
    assert len(err) == 1, err
    assert f"sequence {first!r} has {CUT + 2} frames, the protocol {CUT}" in err[0]
    assert "max_frames" not in err[0]
