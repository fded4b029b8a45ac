"""Offline weight management: lookup, clear errors, safe loading, sha256 checks, explicit fetch."""

from __future__ import annotations

import hashlib
import json

import pytest

from forestbench.baselines import catalog, get_baseline
from forestbench.baselines.weights import (
    SOURCE_BUNDLED, SOURCE_FOLDER, WeightSpec, bundled_weights_dir, fetch_weight, find_weight, load_state_dict_strict,
    locate_weight, resolve_weights_dir, safe_torch_load, weight_status,
)
from forestbench.cli import main
from forestbench.errors import WeightsError

SPEC = WeightSpec("demo_weights.pth", "0" * 64, "Apache-2.0", "https://example.org/demo")


class Payload:
    """A custom class: unpickling it needs arbitrary code, which weights_only=True refuses."""

    def __init__(self):
        self.x = 1


def test_find_weight_top_level_subfolder_and_env(tmp_path, monkeypatch):
    (tmp_path / "sub" / "deeper").mkdir(parents=True)
    nested = tmp_path / "sub" / "deeper" / SPEC.filename
    nested.write_bytes(b"x")
    assert find_weight(SPEC, tmp_path) == nested
    top = tmp_path / SPEC.filename
    top.write_bytes(b"y")
    assert find_weight(SPEC, tmp_path) == top  # the top level wins
    monkeypatch.setenv("FORESTBENCH_WEIGHTS", str(tmp_path))
    assert resolve_weights_dir(None) == tmp_path and find_weight(SPEC) == top


def test_missing_weight_message_names_file_sha_source_and_place(tmp_path):
    with pytest.raises(WeightsError) as exc:
        get_baseline("disk-nn", weights_dir=tmp_path)
    msg = str(exc.value)
    assert "depth-save.pth" in msg and "github.com/cvlab-epfl/disk" in msg and str(tmp_path) in msg
    with pytest.raises(WeightsError) as exc:
        find_weight(SPEC, tmp_path)
    assert SPEC.sha256 in str(exc.value) and SPEC.url in str(exc.value)


def test_bundled_aliked_weights_are_the_official_files():
    from forestbench.cache import file_digest

    root = bundled_weights_dir()
    assert sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()) == [
        "aliked/LICENSE", "aliked/SHA256SUMS", "aliked/aliked-n16.pth", "aliked/aliked-t16.pth"]
    sums = dict(line.split()[::-1] for line in (root / "aliked" / "SHA256SUMS").read_text().splitlines() if line)
    for name in ("aliked-t16.pth", "aliked-n16.pth"):
        assert file_digest(root / "aliked" / name) == catalog.spec(name).sha256 == sums[name]
    assert "BSD 3-Clause" in (root / "aliked" / "LICENSE").read_text()


def test_folder_first_then_bundled(tmp_path, monkeypatch):
    spec = catalog.spec("aliked-t16.pth")
    monkeypatch.delenv("FORESTBENCH_WEIGHTS", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # no user cache
    assert locate_weight(spec) == (bundled_weights_dir() / "aliked" / spec.filename, SOURCE_BUNDLED)
    env_dir = tmp_path / "env"
    (env_dir / "x").mkdir(parents=True)
    (env_dir / "x" / spec.filename).write_bytes(b"env copy")
    monkeypatch.setenv("FORESTBENCH_WEIGHTS", str(env_dir))
    assert locate_weight(spec) == (env_dir / "x" / spec.filename, SOURCE_FOLDER)
    cli_dir = tmp_path / "cli"
    cli_dir.mkdir()
    assert locate_weight(spec, cli_dir)[1] == SOURCE_BUNDLED  # an explicit folder without it: bundled
    (cli_dir / spec.filename).write_bytes(b"cli copy")
    assert locate_weight(spec, cli_dir) == (cli_dir / spec.filename, SOURCE_FOLDER)
    with pytest.raises(WeightsError, match="superpoint_v1.pth"):  # nothing else is bundled
        find_weight(catalog.spec("superpoint_v1.pth"), cli_dir)


def test_weights_list_says_bundled(tmp_path, capsys):
    assert main(["weights", "list", "--dir", str(tmp_path), "--json"]) == 0
    rows = {r["file"]: r for r in json.loads(capsys.readouterr().out)}
    assert {f for f, r in rows.items() if r["source"] == "bundled"} == {"aliked-t16.pth", "aliked-n16.pth"}
    assert rows["aliked-n16.pth"]["sha256_ok"] is True and rows["superpoint_v1.pth"]["source"] is None
    assert main(["weights", "list", "--dir", str(tmp_path)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("aliked-t16.pth"))
    assert line.split()[1:3] == ["ok", "bundled"]


def test_pickle_with_custom_class_is_refused(tmp_path):
    torch = pytest.importorskip("torch")
    path = tmp_path / "aliked-n16.pth"
    torch.save({"block1.conv1.weight": torch.zeros(1), "evil": Payload()}, path)
    with pytest.raises(WeightsError, match="refused"):
        safe_torch_load(path)
    with pytest.raises(WeightsError, match="refused"):
        get_baseline("aliked-nn", weights_dir=tmp_path)


def test_corrupt_file_is_weights_error(tmp_path):
    pytest.importorskip("torch")
    path = tmp_path / "depth-save.pth"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="depth-save.pth"):
        get_baseline("disk-nn", weights_dir=tmp_path)


def test_strict_loading_names_missing_unexpected_and_shapes(tmp_path):
    torch = pytest.importorskip("torch")
    model = torch.nn.Linear(3, 2)
    good = dict(model.state_dict())
    load_state_dict_strict(model, good, "ok.pth")
    with pytest.raises(WeightsError, match="missing keys.*bias"):
        load_state_dict_strict(model, {"weight": good["weight"]}, "m.pth")
    with pytest.raises(WeightsError, match="unexpected keys.*extra"):
        load_state_dict_strict(model, {**good, "extra": torch.zeros(1)}, "u.pth")
    with pytest.raises(WeightsError, match=r"shape mismatches.*weight: file \(2, 4\)"):
        load_state_dict_strict(model, {**good, "weight": torch.zeros(2, 4)}, "s.pth")


def _fake_catalog(monkeypatch, tmp_path, content: bytes, sha: str | None):
    src = tmp_path / "served" / "fake_model.pth"
    src.parent.mkdir()
    src.write_bytes(content)
    spec = WeightSpec("fake_model.pth", sha, "MIT", "https://example.org/fake", download_url=src.as_uri())
    monkeypatch.setitem(catalog.WEIGHTS, spec.filename, spec)
    monkeypatch.setitem(catalog.BASELINES, "fake-nn",
                        catalog.BaselineInfo("sparse", "MIT", False, (spec.filename,), (spec.filename,)))
    return spec


def test_fetch_from_file_url_verifies_sha256(tmp_path, monkeypatch, capsys):
    content = b"weights!" * 100
    spec = _fake_catalog(monkeypatch, tmp_path, content, hashlib.sha256(content).hexdigest())
    dest = tmp_path / "weights"
    assert main(["weights", "fetch", "fake-nn", "--dir", str(dest)]) == 0
    assert (dest / spec.filename).read_bytes() == content
    assert main(["weights", "fetch", spec.filename, "--dir", str(dest)]) == 1  # exists, no --overwrite
    assert main(["weights", "fetch", spec.filename, "--dir", str(dest), "--overwrite"]) == 0
    assert main(["weights", "fetch", "no-such-thing", "--dir", str(dest)]) == 1
    assert "unknown weight file or baseline" in capsys.readouterr().err


def test_fetch_refuses_a_wrong_checksum_and_leaves_nothing(tmp_path, monkeypatch):
    spec = _fake_catalog(monkeypatch, tmp_path, b"tampered", "f" * 64)
    dest = tmp_path / "weights"
    with pytest.raises(WeightsError, match="expected f{64}"):
        fetch_weight(spec, dest)
    assert list(dest.iterdir()) == []


def test_fetch_uses_the_given_opener_only(tmp_path):
    import io

    calls = []

    def opener(url):
        calls.append(url)
        return io.BytesIO(b"abc")

    spec = WeightSpec("x.pth", hashlib.sha256(b"abc").hexdigest(), "MIT", "page", download_url="https://h/x.pth")
    assert fetch_weight(spec, tmp_path, opener=opener).read_bytes() == b"abc"
    assert calls == ["https://h/x.pth"]
    with pytest.raises(WeightsError, match="no direct download link"):
        fetch_weight(WeightSpec("y.pth", None, "MIT", "page"), tmp_path, opener=opener)


def test_weights_list_and_verify_on_aliked_folder(aliked_weights_dir, capsys):
    assert main(["weights", "list", "--dir", str(aliked_weights_dir), "--json"]) == 0
    rows = {r["file"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == set(catalog.WEIGHTS)
    assert rows["aliked-n16.pth"]["present"] and rows["aliked-n16.pth"]["sha256_ok"] is True
    assert rows["aliked-n16.pth"]["used_by"] == ["aliked-nn", "aliked-lightglue"]
    assert not rows["loftr_outdoor.ckpt"]["present"]
    assert main(["weights", "verify", "--dir", str(aliked_weights_dir)]) == 0
    out = capsys.readouterr().out
    assert out.count("ok ") == 2


def test_verify_exits_1_on_mismatch(tmp_path, capsys):
    (tmp_path / "aliked-t16.pth").write_bytes(b"not the official file")
    (tmp_path / "depth-save.pth").write_bytes(b"unknown sha")
    assert main(["weights", "verify", "--dir", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "MISMATCH" in out and catalog.spec("aliked-t16.pth").sha256 in out and "unverified" in out
    st = weight_status(catalog.spec("aliked-t16.pth"), tmp_path)
    assert st["present"] and st["sha256_ok"] is False
    assert st["sha256"] == hashlib.sha256(b"not the official file").hexdigest()
    assert main(["weights", "list", "--dir", str(tmp_path)]) == 0
    assert "MISMATCH" in capsys.readouterr().out
