"""ForestGlue: checkpoint format round trip and validation, conversion from official-format files,
every input mode through get_baseline, and the loud failures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forestbench.baselines import get_baseline
from forestbench.baselines.forestglue import (
    build_extractor,
    build_forestglue_models,
    build_matcher,
    convert_official,
)
from forestbench.baselines.forestglue_checkpoint import load_forestglue_checkpoint, save_forestglue_checkpoint
from forestbench.baselines.lightglue import save_random_weights, v01_to_kornia
from forestbench.baselines.superglue import SuperGlue
from forestbench.baselines.superpoint import SuperPoint
from forestbench.core.errors import ConfigError, InputError, WeightsError

torch.set_num_threads(1)

TINY_LG = {"input_dim": 256, "descriptor_dim": 64, "n_layers": 2, "num_heads": 4}
TINY_SG = {"GNN_layers": ["self", "cross"], "keypoint_encoder": [32], "sinkhorn_iterations": 10}


@pytest.fixture(scope="module")
def official_dir(tmp_path_factory):
    """Random weights in the official layouts, saved as the official files are (plain state dicts)."""
    d = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    torch.save(SuperPoint().state_dict(), d / "superpoint_v1.pth")
    save_random_weights(d / "superpoint_lightglue.pth", "superpoint")
    torch.save(SuperGlue().state_dict(), d / "superglue_outdoor.pth")
    return d


def _views(depth=True, right=True):
    from forestbench.core.types import View

    rng = np.random.default_rng(0)
    big = np.kron(rng.integers(0, 256, (15, 22, 3)), np.ones((8, 8, 1))).astype(np.uint8)
    out = []
    for shift in (0, 8):
        img = np.ascontiguousarray(big[:, shift : shift + 160])
        out.append(
            View(
                image=img,
                depth=np.full((120, 160), 5.0, np.float32) if depth else None,
                image_right=np.ascontiguousarray(big[:, shift + 4 : shift + 164]) if right else None,
                name=f"seq/{shift:06d}",
            )
        )
    return out


def _tiny_checkpoint(path, matcher="lightglue", input_mode="rgb", train=None):
    torch.manual_seed(1)
    sp = build_extractor(input_mode, {"max_num_keypoints": 64})
    conf = TINY_LG if matcher == "lightglue" else TINY_SG
    m = build_matcher(matcher, conf)
    return (
        save_forestglue_checkpoint(
            path,
            input_mode=input_mode,
            extractor_conf=sp.conf,
            extractor_state=sp.state_dict(),
            matcher_type=matcher,
            matcher_conf=conf,
            matcher_state=m.state_dict(),
            train=train or {"epoch": 3, "config": {"lr": 1e-4, "steps": (1, 2)}, "metrics": {"loss": 0.5}},
        ),
        sp,
        m,
    )


@pytest.mark.parametrize("matcher", ["lightglue", "superglue"])
def test_checkpoint_round_trip(tmp_path, matcher):
    path, sp, m = _tiny_checkpoint(tmp_path / "fg.pth", matcher)
    raw = torch.load(path, weights_only=True)  # plain containers only
    assert raw["format"] == "forestglue" and raw["version"] == 1
    assert raw["train"]["config"]["steps"] == [1, 2]  # tuples stored as lists (json-able)
    ckpt = load_forestglue_checkpoint(path)
    sp2, m2 = build_forestglue_models(path)
    assert not sp2.training and not m2.training
    assert sp2.conv1a.in_channels == 3 and sp2.conf["max_num_keypoints"] == 64
    for a, b in ((sp, sp2), (m, m2)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    # the baseline benchmarks it like any other: `--set checkpoint=...`
    b = get_baseline("forestglue", checkpoint=str(path), max_keypoints=48)
    assert b.input_mode == "rgb" and b.matcher_type == matcher and b.train_info["epoch"] == 3
    v0, v1 = _views()
    f0 = b.extract(v0)
    assert 0 < len(f0) <= 48 and f0.descriptors.shape[1] == 256
    m01 = b.match(f0, b.extract(v1))
    assert m01.kpts0.dtype == np.float32 and m01.idx0.dtype == np.int64
    assert (m01.idx0 < len(f0)).all()
    # the runner hashes the checkpoint itself: its spec resolves to the file through find_weight
    (spec,) = type(b).required_weights(b.conf)
    assert b.weights == (spec,) and b.weight_path(spec) == path.resolve()
    assert ckpt["matcher"]["type"] == matcher


def test_checkpoint_validation_names_the_key(tmp_path):
    path, _, _ = _tiny_checkpoint(tmp_path / "fg.pth")
    good = torch.load(path, weights_only=True)

    def broken(mutate, name):
        c = {**good, "extractor": dict(good["extractor"]), "matcher": dict(good["matcher"])}
        mutate(c)
        p = tmp_path / name
        torch.save(c, p)
        return p

    cases = [
        (lambda c: c.update(format="lightglue"), "'format'"),
        (lambda c: c.update(version=2), "version 2"),
        (lambda c: c.pop("train"), "'train'"),
        (lambda c: c["extractor"].update(input_mode="rgbdd"), "extractor.input_mode"),
        (lambda c: c["matcher"].update(type="loftr"), "matcher.type"),
        (lambda c: c["matcher"].pop("state_dict"), "matcher.state_dict"),
        (lambda c: c["extractor"].update(input_mode="stereo"), r"\(64, 6, 3, 3\)"),
    ]
    for i, (mutate, msg) in enumerate(cases):
        with pytest.raises(WeightsError, match=msg):
            load_forestglue_checkpoint(broken(mutate, f"b{i}.pth"))
    with pytest.raises(WeightsError, match="does not exist"):
        load_forestglue_checkpoint(tmp_path / "nope.pth")
    # a state dict that does not fit the stored architecture fails the strict load
    c = {**good, "matcher": {**good["matcher"], "conf": {**TINY_LG, "n_layers": 3}}}
    torch.save(c, tmp_path / "arch.pth")
    with pytest.raises(WeightsError, match="transformers.2"):
        build_forestglue_models(tmp_path / "arch.pth")


def test_save_refuses_non_json_confs(tmp_path):
    sp = SuperPoint()
    with pytest.raises(ConfigError, match=r"train\.config\.path"):
        save_forestglue_checkpoint(
            tmp_path / "x.pth",
            input_mode="gray",
            extractor_conf={},
            extractor_state=sp.state_dict(),
            matcher_type="superglue",
            matcher_conf={},
            matcher_state=SuperGlue(**TINY_SG).state_dict(),
            train={"config": {"path": tmp_path}},
        )
    assert not (tmp_path / "x.pth").exists()


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_pickled_objects_refused(tmp_path):
    torch.save({"format": "forestglue", "version": 1, "train": _Evil()}, tmp_path / "evil.pth")
    with pytest.raises(WeightsError, match="refused"):
        get_baseline("forestglue", checkpoint=str(tmp_path / "evil.pth"))


def test_rename_lightglue_keys():
    sd = {
        "self_attn.0.Wqkv.weight": 1,
        "cross_attn.11.to_qk.bias": 2,
        "transformers.3.self_attn.ffn.0.weight": 3,
        "log_assignment.0.final_proj.weight": 4,
    }
    assert v01_to_kornia(sd) == {
        "transformers.0.self_attn.Wqkv.weight": 1,
        "transformers.11.cross_attn.to_qk.bias": 2,
        "transformers.3.self_attn.ffn.0.weight": 3,
        "log_assignment.0.final_proj.weight": 4,
    }


@pytest.mark.parametrize(
    "mode,requires", [("gray", set()), ("rgb", set()), ("rgbd", {"depth"}), ("stereo", {"image_right"})]
)
def test_from_official_every_input_mode(official_dir, mode, requires):
    b = get_baseline(
        "forestglue", from_official=True, input_mode=mode, weights_dir=official_dir, max_keypoints=64
    )
    assert b.requires == frozenset(requires)
    assert b.extractor.conv1a.in_channels == {"gray": 1, "rgb": 3, "rgbd": 4, "stereo": 6}[mode]
    # conv1a = official kernel repeated and divided by the channel count
    w1 = torch.load(official_dir / "superpoint_v1.pth", weights_only=True)["conv1a.weight"]
    c = b.extractor.conv1a.in_channels
    torch.testing.assert_close(b.extractor.conv1a.weight, w1.repeat(1, c, 1, 1) / c)
    assert not b.matcher.conf.flash  # CPU
    assert [w.filename for w in b.weights] == ["superpoint_v1.pth", "superpoint_lightglue.pth"]
    assert b.weights == type(b).required_weights(b.conf)
    v0, v1 = _views()
    m = b.match_pair(v0, v1)
    assert m.kpts0.shape[1] == 2 and len(m.idx0) == len(m)
    if requires:
        bare0, bare1 = _views(depth=False, right=False)
        with pytest.raises(InputError, match="depth" if mode == "rgbd" else "image_right"):
            b.extract(bare0)


def test_convert_official_superglue(official_dir, tmp_path):
    out = convert_official(official_dir, tmp_path / "fg_sg.pth", input_mode="rgbd", matcher="superglue")
    ckpt = load_forestglue_checkpoint(out)
    assert ckpt["matcher"]["type"] == "superglue" and ckpt["extractor"]["input_mode"] == "rgbd"
    assert ckpt["train"]["init"] == "official"
    ref = torch.load(official_dir / "superglue_outdoor.pth", weights_only=True)
    assert all(torch.equal(ckpt["matcher"]["state_dict"][k], v) for k, v in ref.items())
    b = get_baseline("forestglue", checkpoint=str(out), sinkhorn_iterations=5, max_keypoints=32)
    assert b.matcher.conf["sinkhorn_iterations"] == 5 and b.requires == frozenset({"depth"})
    v0, v1 = _views()
    assert len(b.match_pair(v0, v1).scores) >= 0


def test_config_errors(official_dir, tmp_path):
    with pytest.raises(ConfigError, match="checkpoint=PATH"):
        get_baseline("forestglue")
    path, _, _ = _tiny_checkpoint(tmp_path / "fg.pth", "superglue", "gray")
    with pytest.raises(ConfigError, match="input_mode='rgb'"):
        get_baseline("forestglue", checkpoint=str(path), input_mode="rgb")
    with pytest.raises(ConfigError, match="depth_confidence"):
        get_baseline("forestglue", checkpoint=str(path), depth_confidence=-1)
    with pytest.raises(ConfigError, match="exclude"):
        get_baseline("forestglue", checkpoint=str(path), from_official=True)
    with pytest.raises(ConfigError, match="input_mode"):
        get_baseline("forestglue", from_official=True, input_mode="thermal", weights_dir=official_dir)
    with pytest.raises(WeightsError, match="superpoint_v1.pth"):
        get_baseline("forestglue", from_official=True, weights_dir=tmp_path)


def test_aliked_checkpoint_extension(tmp_path):
    """Checkpoints of the training code's small recipes carry an ALIKED extractor (input_mode rgb)."""
    from kornia.feature import ALIKED

    torch.manual_seed(2)
    conf = {"model_name": "aliked-t16", "max_num_keypoints": 32, "detection_threshold": -1.0, "nms_radius": 2}
    ex = ALIKED(**conf)
    lg_conf = {**TINY_LG, "input_dim": 64}
    path = save_forestglue_checkpoint(
        tmp_path / "al.pth",
        input_mode="rgb",
        extractor_conf=conf,
        extractor_state=ex.state_dict(),
        matcher_type="lightglue",
        matcher_conf=lg_conf,
        matcher_state=build_matcher("lightglue", lg_conf).state_dict(),
        extractor_name="aliked",
    )
    b = get_baseline("forestglue", checkpoint=str(path), max_keypoints=24)
    v0, v1 = _views(depth=False, right=False)
    f0 = b.extract(v0)
    assert len(f0) == 24 and f0.descriptors.shape == (24, 64)
    assert len(b.match(f0, b.extract(v1)).idx0) >= 0
    with pytest.raises(ConfigError, match="remove_borders"):
        get_baseline("forestglue", checkpoint=str(path), remove_borders=2)
    bad = torch.load(path, weights_only=True)
    bad["extractor"]["input_mode"] = "gray"
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(WeightsError, match="'rgb' for ALIKED"):
        load_forestglue_checkpoint(tmp_path / "bad.pth")


def test_runner_hashes_the_checkpoint_file(tmp_path):
    from forestbench.baselines.forestglue_baseline import ForestGlue
    from forestbench.core.cache import file_digest
    from forestbench.run import weights_digests

    path, _, _ = _tiny_checkpoint(tmp_path / "fg.pth", "superglue", "gray")
    (tmp_path / "none").mkdir()  # an empty weights folder
    digests = weights_digests(ForestGlue, {"checkpoint": str(path), "weights_dir": str(tmp_path / "none")})
    assert digests == {str(path.resolve()): file_digest(path)}
