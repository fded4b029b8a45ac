"""A pair set of another schema version: the error prints the exact `forestbench data build` command,
taken from the build config stored in the file; running it builds the same pair set again."""

from __future__ import annotations

import shlex

import h5py
import pytest

from forestbench.cli import main
from forestbench.core.errors import SchemaError
from forestbench.loaders import PairSet, build_finnforest_pairset

from helpers import build_synth_pairset, make_finnforest_seq


def _age(path, version=0) -> str:
    """Mark ``path`` as written by another schema version; returns its config hash."""
    with h5py.File(path, "a") as h5:
        h5.attrs["schema_version"] = version
        return str(h5.attrs["config_hash"])


def _rebuild(path) -> str:
    """The command the error prints, checked and run through the CLI; the new file's config hash."""
    with pytest.raises(SchemaError) as info:
        PairSet.open(path)
    message = str(info.value)
    assert message.startswith(f"{path}: pairset schema_version 0 but this forestbench reads version ")
    assert "(the file was not modified) with: forestbench data build " in message
    argv = shlex.split(message.split(" with: ", 1)[1])
    assert argv[:3] == ["forestbench", "data", "build"]
    assert main(argv[1:] + ["-q"]) == 0
    with PairSet.open(path) as ps:
        return ps.config_hash


def test_tartanair_rebuild_command_builds_the_same_pair_set(tmp_path):
    path = build_synth_pairset(tmp_path, frames=4, dynamic=False, max_gap=2)
    original = _age(path)
    assert _rebuild(path) == original


def test_finnforest_rebuild_command_keeps_the_selection_and_camera(tmp_path):
    root = tmp_path / "finn"
    make_finnforest_seq(root / "S01_13Hz", n=4)
    make_finnforest_seq(root / "W07_10Hz", n=3, sep=" ")
    path = build_finnforest_pairset(
        root, tmp_path / "ff space.h5", sequences=["W07_10Hz"], camera="right", stride=2, progress=False
    )
    original = _age(path)
    with pytest.raises(SchemaError, match=r"--sequence W07_10Hz --camera right --stride 2$"):
        PairSet.open(path)
    assert _rebuild(path) == original


def test_another_kind_keeps_the_plain_message(tmp_path):
    path = tmp_path / "x.h5"
    with h5py.File(path, "w") as h5:
        h5.attrs["kind"] = "predictions"
    with pytest.raises(SchemaError, match="is a predictions file, expected a pairset file"):
        PairSet.open(path)
