"""Ray is optional: forestbench, its CLI and a serial run never import it."""

from __future__ import annotations

import subprocess
import sys

from helpers import REPO, build_synth_pairset

SCRIPT = """
import sys
import forestbench.cli, forestbench.distributed.shards, forestbench.distributed.tasks
from forestbench.cli import main
assert main(["run", "--pairset", sys.argv[1], "--baseline", "orb-nn", "--max-keypoints", "64", "--out",
             sys.argv[2], "--no-progress"]) == 0
print("ray imported:", "ray" in sys.modules)
"""


def test_serial_engine_does_not_import_ray(tmp_path):
    ps = build_synth_pairset(tmp_path, frames=4, dynamic=False)
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(ps), str(tmp_path / "results")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "ray imported: False" in out.stdout
    assert (tmp_path / "results" / "per_pair.parquet").is_file()


def test_ray_engine_rejects_bad_options_before_starting_ray(tmp_path, capsys):
    import pytest

    from forestbench.cli import main
    from forestbench.core.errors import ConfigError
    from forestbench.distributed.engine import EngineOptions, run_matrix_ray

    with pytest.raises(ConfigError, match="--shard-pairs must be >= 1, got 0"):
        run_matrix_ray(tmp_path / "m.toml", tmp_path, options=EngineOptions(shard_pairs=0))
    assert (
        main(["run", "--pairset", "x.h5", "--baseline", "orb-nn", "--out", str(tmp_path), "--engine", "ray"])
        == 1
    )
    assert "--engine ray runs a --matrix" in capsys.readouterr().err
