"""One line where a traceback was, and defaults that run on a fresh install.

Each case is one a new user met: a config value of the wrong type, a keypoint budget of 0, a CUDA
device on the CPU build of torch, a VO matcher whose files a fresh install lacks, Ctrl-C on `vo run`,
a matrix whose relative paths meant another folder, `kitti nan %` on a short path.
"""

from __future__ import annotations

import pytest

from forestbench.cli import main
from forestbench.core.errors import ConfigError, WeightsError
from forestbench.core.registry import check_value_type, merge_config


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 3-frame synthetic pair set (320x240, 2 pairs) and a 3-frame sequence folder (96x72)."""
    from forestbench.loaders.synthetic import generate

    from helpers import build_synth_pairset

    root = tmp_path_factory.mktemp("tiny")
    return {
        "ps": build_synth_pairset(root / "ps", frames=3, dynamic=False),
        "seq": generate(root / "seq", sequences=1, frames=3, width=96, height=72, progress=False)[0],
    }


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("forestbench: error: "), err
    return err[0]


# -- --set values against the type of the default ----------------------------------------------------------
@pytest.mark.parametrize(
    "default, value, ok",
    [
        (0.8, 1, True),  # an integer where a float is expected
        (0.8, 0.5, True),
        (0.8, "abc", False),
        (0.8, True, False),
        (2048, 1024, True),
        (2048, 1024.5, False),
        (2048, "1024", False),
        (True, False, True),
        (True, 1, False),
        ("aliked-n16", "aliked-t16", True),
        ("aliked-n16", 16, False),
        ([1, 2], [3], True),
        ([1, 2], 3, False),
        (None, "anything", True),
        ({"a": 1}, 5, False),
    ],
)
def test_a_value_must_have_the_kind_of_its_default(default, value, ok):
    if ok:
        check_value_type(default, value, "key 'k'")
    else:
        with pytest.raises(ConfigError, match=r"key 'k' expects (a|an) \w+"):
            check_value_type(default, value, "key 'k'")


def test_merge_config_names_the_nested_key():
    with pytest.raises(ConfigError, match=r"config.train: config key 'lr' expects a number .* got 'fast'"):
        merge_config({"train": {"lr": 1e-3}}, {"train": {"lr": "fast"}}, "config")
    assert merge_config({"train": {"lr": 1e-3}}, {"train": {"lr": 1}}, "train") == {"train": {"lr": 1}}


def test_null_is_taken_only_where_the_baseline_says_it_turns_a_step_off():
    """sift-nn's ratio test defaults to 0.8 and null disables it; other keys keep their type."""
    conf = {"ratio_th": 0.8, "sigma": 1.6}
    assert merge_config(conf, {"ratio_th": None}, "b", nullable=("ratio_th",))["ratio_th"] is None
    with pytest.raises(ConfigError, match=r"config key 'sigma' expects a number"):
        merge_config(conf, {"sigma": None}, "b", nullable=("ratio_th",))
    with pytest.raises(ConfigError, match=r"config key 'ratio_th' expects a number"):
        merge_config(conf, {"ratio_th": None}, "b")


def test_set_with_a_string_for_a_number_is_one_line(tiny, tmp_path, capsys, restore_process):
    """Was numpy's UFuncNoLoopError from inside the ratio test."""
    argv = ["run", "--pairset", str(tiny["ps"]), "--baseline", "sift-nn", "--set", "ratio_th=abc"]
    assert main([*argv, "--out", str(tmp_path / "r"), "--no-progress"]) == 1
    line = _one_error_line(capsys)
    assert "'ratio_th' expects a number (its default is 0.8), got 'abc'" in line
    assert not (tmp_path / "r").exists()


# -- keypoint budget and device, refused while planning -----------------------------------------------------
@pytest.mark.parametrize("overrides", [["--set", "max_keypoints=0"], ["--set", "max_keypoints=-5"]])
def test_a_budget_below_one_is_refused_before_any_cache(tiny, tmp_path, capsys, overrides, restore_process):
    """`--max-keypoints 0` is a usage error (tests/test_cli_fuzz.py); the same budget from --set or a
    matrix is refused at planning (was `ValueError: cannot reshape array of size 0`)."""
    argv = ["run", "--pairset", str(tiny["ps"]), "--baseline", "sift-nn", *overrides]
    assert main([*argv, "--out", str(tmp_path / "r"), "--no-progress"]) == 1
    assert "max_keypoints must be an integer >= 1" in _one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_a_matrix_budget_of_zero_is_refused(tiny, tmp_path):
    from forestbench.run import plan_run

    with pytest.raises(ConfigError, match="max_keypoints must be an integer >= 1, got 0"):
        plan_run(tiny["ps"], "orb-nn", {"max_keypoints": 0}, out_dir=tmp_path)


def test_cuda_on_a_cpu_build_is_refused_before_any_cache(tiny, tmp_path, capsys, restore_process):
    """Was `AssertionError: Torch not compiled with CUDA enabled`, with a file left in cache/features/."""
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA GPU")
    argv = ["run", "--pairset", str(tiny["ps"]), "--baseline", "sift-nn", "--device", "cuda"]
    assert main([*argv, "--out", str(tmp_path / "r"), "--no-progress"]) == 1
    line = _one_error_line(capsys)
    assert "device 'cuda' asked, but torch" in line and "--device cpu" in line
    assert not (tmp_path / "r").exists()
    assert main([*argv[:-1], "gpu0", "--out", str(tmp_path / "r")]) == 1
    assert "device must be 'cpu', 'cuda' or 'cuda:N', got 'gpu0'" in _one_error_line(capsys)


# -- vo run: an installed default, the files a missing matcher needs, what Ctrl-C keeps ----------------------
def test_vo_run_defaults_to_an_installed_matcher(aliked_weights_dir, tmp_path):
    from forestbench.cli import build_parser
    from forestbench.vo import DEFAULT_MATCHER, check_matcher_weights

    args = build_parser().parse_args(["vo", "run", "--sequence", "s", "--method", "geometric", "--out", "e"])
    assert args.baseline == DEFAULT_MATCHER == "aliked-lightglue"
    (tmp_path / "empty").mkdir()
    check_matcher_weights(DEFAULT_MATCHER, {"weights_dir": str(tmp_path / "empty")})  # the package has them


def test_a_missing_matcher_names_its_files_and_an_installed_one(aliked_weights_dir, tmp_path):
    (tmp_path / "empty").mkdir()
    from forestbench.vo import check_matcher_weights

    with pytest.raises(WeightsError) as exc:
        check_matcher_weights("superpoint-lightglue", {"weights_dir": str(tmp_path / "empty")})
    msg = str(exc.value)
    assert "needs superpoint_v1.pth, superpoint_lightglue.pth, not found" in msg
    assert "installed matchers that need no download: aliked-lightglue" in msg
    assert "(e.g. --baseline aliked-lightglue)" in msg


def test_ctrl_c_on_vo_run_does_not_promise_a_resume(tiny, tmp_path, capsys, monkeypatch, restore_process):
    """vo run writes its files at the end: a rerun starts at frame 0, and the message says so."""
    from forestbench import vo

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(vo, "run_sequence", interrupted)
    argv = ["vo", "run", "--sequence", str(tiny["seq"]), "--method", "geometric", "--baseline", "orb-nn"]
    assert main([*argv, "--out", str(tmp_path / "est.txt"), "--no-progress"]) == 130
    err = capsys.readouterr().err
    assert "stopped by SIGINT" in err and "resume" not in err and "starts again from the first frame" in err


def test_ctrl_c_on_run_still_says_it_resumes(tiny, tmp_path, capsys, monkeypatch, restore_process):
    from forestbench.cli import run as run_cli

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_cli, "run_benchmark_detailed", interrupted)
    argv = ["run", "--pairset", str(tiny["ps"]), "--baseline", "orb-nn", "--out", str(tmp_path / "r")]
    assert main(argv) == 130
    assert "run the same command again to resume" in capsys.readouterr().err


# -- one rule for matrix paths -------------------------------------------------------------------------------
def test_vo_bench_paths_are_relative_to_the_matrix_file(tiny, tmp_path, monkeypatch, capsys, restore_process):
    """A sequence path is the matrix folder's, even where the working directory has one of that name
    (the working directory came first before: here its empty `seq` folder would fail the run)."""
    import shutil

    matrix_dir = tmp_path / "matrices"
    shutil.copytree(tiny["seq"], matrix_dir / "seq")
    (matrix_dir / "vo.toml").write_text(
        '[bench]\nmax_frames = 3\n[[method]]\nname = "orb"\nmethod = "geometric"\nbaseline = "orb-nn"\n'
        'set = { max_keypoints = 64 }\n[[sequence]]\nname = "s"\npath = "seq"\n'
    )
    (tmp_path / "elsewhere" / "seq").mkdir(parents=True)
    monkeypatch.chdir(tmp_path / "elsewhere")
    argv = ["vo", "bench", "--matrix", str(matrix_dir / "vo.toml"), "--out", str(tmp_path / "out")]
    assert main([*argv, "--no-progress"]) == 0, capsys.readouterr().err


def test_run_matrix_paths_are_relative_to_the_matrix_file(
    tiny, tmp_path, monkeypatch, capsys, restore_process
):
    import shutil

    matrix_dir = tmp_path / "matrices"
    matrix_dir.mkdir()
    shutil.copy(tiny["ps"], matrix_dir / "p.h5")
    (matrix_dir / "m.toml").write_text(
        '[matrix]\npairsets = ["p.h5"]\nbaselines = ["orb-nn"]\nmax_keypoints = [64]\n'
        'estimators = ["poselib"]\n'
    )
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "p.h5").write_text("not a pair set")
    monkeypatch.chdir(tmp_path / "elsewhere")
    argv = ["run", "--matrix", str(matrix_dir / "m.toml"), "--out", str(tmp_path / "out"), "--no-progress"]
    assert main(argv) == 0, capsys.readouterr().err


def test_one_path_rule():
    from pathlib import Path

    from forestbench.core.config import resolve_matrix_path

    assert resolve_matrix_path("a/b.h5", "/m") == Path("/m/a/b.h5")
    assert resolve_matrix_path("/abs/b.h5", "/m") == Path("/abs/b.h5")
    assert resolve_matrix_path("~/b.h5", "/m") == Path.home() / "b.h5"


# -- kitti n/a as vo bench says it ------------------------------------------------------------------------
def test_vo_eval_says_why_there_is_no_kitti_score(tiny, capsys, restore_process):
    """A 3-frame path is far shorter than kitti's 5 m segments: `n/a (...)`, not `nan %`."""
    gt = str(tiny["seq"] / "pose_left.txt")
    assert main(["vo", "eval", gt, gt]) == 0
    out = capsys.readouterr().out
    assert "kitti_score   n/a (GT path shorter than the shortest segment, 5 m)" in out and "nan" not in out


# -- a pair set damaged inside a chunk -----------------------------------------------------------------------
def _flip_bytes_in_depth_chunk(src, dst, frame: int = 1) -> None:
    """Copy ``src`` to ``dst`` with 64 bytes inverted in the middle of frame ``frame``'s compressed
    depth chunk: the same size, a valid HDF5 file, a chunk the gzip filter refuses."""
    import shutil

    import h5py

    shutil.copy(src, dst)
    with h5py.File(dst, "r") as h5:
        info = h5["frames/depth"].id.get_chunk_info(frame)
    with open(dst, "r+b") as f:
        f.seek(info.byte_offset + info.size // 2)
        data = f.read(64)
        f.seek(info.byte_offset + info.size // 2)
        f.write(bytes(b ^ 0xFF for b in data))


def test_verify_reads_every_dataset_and_run_names_the_file(tiny, tmp_path, capsys, restore_process):
    """Was "sha1 all images verified", then a 46-line OSError naming no file after stage 1."""
    bad = tmp_path / "bad.h5"
    _flip_bytes_in_depth_chunk(tiny["ps"], bad)
    assert main(["data", "info", str(bad)]) == 0  # the summary reads no depth
    capsys.readouterr()
    assert main(["data", "info", str(bad), "--verify", "--no-progress"]) == 1
    line = _one_error_line(capsys)
    assert f"{bad}: dataset /frames/depth, frame 1 unreadable" in line and "rebuild it with: " in line
    argv = ["run", "--pairset", str(bad), "--baseline", "orb-nn", "--max-keypoints", "64", "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "r")]) == 1
    line = _one_error_line(capsys)
    assert f"{bad}: dataset /frames/depth, frame 1 ('synthforest/Easy/P000/000001') unreadable" in line
    assert main(["data", "info", str(tiny["ps"]), "--verify", "--no-progress"]) == 0
    assert "datasets        all 14 read in full" in capsys.readouterr().out


def test_data_build_threads_change_nothing_in_the_pair_set(tiny, tmp_path):
    import numpy as np

    from forestbench.loaders import PairSet

    seq = str(tiny["seq"])
    for n in (1, 3):
        assert (
            main(
                [
                    "-q",
                    "data",
                    "build",
                    "tartanair",
                    seq,
                    "--out",
                    str(tmp_path / f"{n}.h5"),
                    "--threads",
                    str(n),
                ]
            )
            == 0
        )
    with PairSet.open(tmp_path / "1.h5") as a, PairSet.open(tmp_path / "3.h5") as b:
        assert a.config_hash == b.config_hash and a.config == b.config
        for k in range(a.num_frames):
            np.testing.assert_array_equal(a.depth_stored(k), b.depth_stored(k))  # NaN where NaN
