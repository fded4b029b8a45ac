"""SuperGlue: official layout and size, Sinkhorn marginals, masking, matching rule, and the
superpoint-superglue baseline loaded strictly from official-format files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forestbench.baselines import get_baseline
from forestbench.baselines.superglue import (
    MultiHeadedAttention,
    SuperGlue,
    assignment_to_matches,
    log_optimal_transport,
    normalize_keypoints,
)
from forestbench.baselines.superpoint import SuperPoint
from forestbench.core.errors import ConfigError, WeightsError
from forestbench.core.types import View

torch.set_num_threads(1)


def _outdoor_counts():
    """Official outdoor architecture counted by hand: (parameters, state-dict numel, entries)."""
    conv = lambda i, o: i * o + o  # noqa: E731  1x1 Conv1d with bias
    enc = [3, 32, 64, 128, 256, 256]
    params = sum(conv(a, b) for a, b in zip(enc, enc[1:])) + sum(2 * c for c in enc[1:-1])
    layer = 4 * conv(256, 256) + conv(512, 512) + 2 * 512 + conv(512, 256)
    params += 18 * layer + conv(256, 256) + 1
    buffers = 2 * sum(enc[1:-1]) + 4 + 18 * (2 * 512 + 1)  # running mean/var + num_batches_tracked
    entries = (5 * 2 + 4 * 5) + 18 * ((4 * 2) + (2 * 2 + 5)) + 2 + 1
    return params, params + buffers, entries


def test_outdoor_size_matches_published_architecture():
    p, numel, entries = _outdoor_counts()
    assert numel == 12_042_711  # the published count (state-dict numel, BatchNorm statistics included)
    sg = SuperGlue()
    sd = sg.state_dict()
    assert sum(x.numel() for x in sg.parameters()) == p == 12_023_297
    assert sum(v.numel() for v in sd.values()) == 12_042_711
    assert len(sd) == entries == 339
    for k in (
        "kenc.encoder.0.weight",
        "kenc.encoder.10.running_var",
        "kenc.encoder.12.bias",
        "gnn.layers.0.attn.merge.weight",
        "gnn.layers.17.attn.proj.2.bias",
        "gnn.layers.5.mlp.0.weight",
        "gnn.layers.5.mlp.1.num_batches_tracked",
        "gnn.layers.17.mlp.3.weight",
        "final_proj.weight",
        "bin_score",
    ):
        assert k in sd, k
    assert sd["kenc.encoder.0.weight"].shape == (32, 3, 1)
    assert sd["gnn.layers.0.mlp.3.weight"].shape == (256, 512, 1)
    assert sd["bin_score"].shape == ()


def _sinkhorn_reference(scores, alpha, iters):
    """Plain probability-space Sinkhorn scaling (float64) with the SuperGlue dustbin marginals."""
    m, n = scores.shape
    C = np.full((m + 1, n + 1), alpha, dtype=np.float64)
    C[:m, :n] = scores
    K = np.exp(C)
    a = np.r_[np.ones(m), n] / (m + n)
    b = np.r_[np.ones(n), m] / (m + n)
    u, v = np.ones(m + 1), np.ones(n + 1)
    for _ in range(iters):
        u = a / (K @ v)
        v = b / (K.T @ u)
    return u[:, None] * K * v[None] * (m + n)


def test_sinkhorn_marginals_and_reference():
    torch.manual_seed(0)
    scores = torch.randn(2, 5, 7, dtype=torch.float64) * 2
    alpha = torch.tensor(0.7, dtype=torch.float64)
    P = log_optimal_transport(scores, alpha, 200).exp()
    assert P.shape == (2, 6, 8)
    m, n = 5, 7
    # exp(log_assignment) = (M+N) * transport plan: real rows/cols sum to 1, dustbins to N and M.
    np.testing.assert_allclose(P[:, :-1].sum(2), 1.0, atol=1e-9)
    np.testing.assert_allclose(P[:, -1].sum(1), n, atol=1e-9)
    np.testing.assert_allclose(P[:, :, :-1].sum(1), 1.0, atol=1e-12)  # column update runs last: exact
    np.testing.assert_allclose(P[:, :, -1].sum(1), m, atol=1e-9)
    for b in range(2):
        np.testing.assert_allclose(P[b].numpy(), _sinkhorn_reference(scores[b].numpy(), 0.7, 200), rtol=1e-8)
    # after a few iterations only columns are exact, but the result still equals the reference
    P3 = log_optimal_transport(scores, alpha, 3).exp()
    np.testing.assert_allclose(P3[0].numpy(), _sinkhorn_reference(scores[0].numpy(), 0.7, 3), rtol=1e-8)
    np.testing.assert_allclose(P3[:, :, :-1].sum(1), 1.0, atol=1e-12)


def test_masked_sinkhorn_equals_unpadded():
    torch.manual_seed(1)
    s = torch.randn(1, 4, 6)
    padded = torch.randn(1, 7, 9)
    padded[:, :4, :6] = s
    mask0 = torch.tensor([[True] * 4 + [False] * 3])
    mask1 = torch.tensor([[True] * 6 + [False] * 3])
    alpha = torch.tensor(1.3)
    ref = log_optimal_transport(s, alpha, 50)
    got = log_optimal_transport(padded, alpha, 50, mask0, mask1)
    torch.testing.assert_close(got[:, :4, :6], ref[:, :4, :6])
    torch.testing.assert_close(got[:, :4, -1], ref[:, :4, -1])
    torch.testing.assert_close(got[:, -1, :6], ref[:, -1, :6])
    assert (got[:, 4:-1].exp() == 0).all() and (got[:, :, 6:-1].exp() == 0).all()


def test_assignment_to_matches_hand_built():
    P = torch.tensor(
        [
            [0.70, 0.10, 0.05, 0.15],  # row 0 -> col 0, mutual, 0.7 > 0.2
            [0.05, 0.15, 0.10, 0.70],  # row 1 -> col 1 (0.15) is mutual but below threshold
            [0.30, 0.05, 0.25, 0.40],  # row 2 -> col 0, not mutual (col 0 prefers row 0)
            [0.10, 0.10, 0.90, 0.00],
        ]
    )  # dustbin row
    la = P[None].log()
    m0, m1, s0, s1 = assignment_to_matches(la, 0.2)
    assert m0.dtype == torch.int64 and m1.dtype == torch.int64
    assert m0.tolist() == [[0, -1, -1]]
    assert m1.tolist() == [[0, -1, -1]]
    assert s0[0, 0].item() == pytest.approx(0.7)
    # dustbin entries never take part: col 2 is best matched by the dustbin row (0.9) but row 2 -> col 0
    assert m0[0, 2] == -1


def test_attention_head_layout_matches_released_convention():
    """Head h uses channels h, h+H, h+2H, ... (the released weights' split); checked with slicing."""
    torch.manual_seed(2)
    att = MultiHeadedAttention(4, 16).eval()
    x, src = torch.randn(1, 16, 5), torch.randn(1, 16, 3)
    q, k, v = (p(t) for p, t in zip(att.proj, (x, src, src)))
    heads = []
    for h in range(4):
        qh, kh, vh = q[0, h::4], k[0, h::4], v[0, h::4]  # (4, N)
        w = torch.softmax(qh.T @ kh / 2.0, dim=-1)  # sqrt(head_dim = 4)
        heads.append(vh @ w.T)  # (4, N)
    msg = torch.stack(heads, 1).reshape(16, 5)  # channel d*H + h
    ref = att.merge(msg[None])
    torch.testing.assert_close(att(x, src, src), ref)


def test_normalize_keypoints():
    k = torch.tensor([[[0.0, 0.0], [640.0, 480.0], [320.0, 240.0]]])
    out = normalize_keypoints(k, torch.tensor([[640.0, 480.0]]))
    torch.testing.assert_close(
        out, torch.tensor([[[-320 / 448, -240 / 448], [320 / 448, 240 / 448], [0.0, 0.0]]])
    )


def _inputs(n0=40, n1=50, seed=0, b=1):
    g = torch.Generator().manual_seed(seed)

    def side(n):
        return {
            "keypoints": torch.rand(b, n, 2, generator=g) * torch.tensor([160.0, 120.0]),
            "keypoint_scores": torch.rand(b, n, generator=g),
            "descriptors": torch.nn.functional.normalize(torch.randn(b, n, 256, generator=g), dim=-1),
            "image_size": torch.tensor([160.0, 120.0]),
        }

    return {"image0": side(n0), "image1": side(n1)}


def _random_superglue(**conf):
    torch.manual_seed(3)
    sg = SuperGlue(**conf)
    with torch.no_grad():
        for mod in sg.modules():
            if isinstance(mod, torch.nn.BatchNorm1d):
                mod.running_mean.normal_(0, 0.1)
                mod.running_var.uniform_(0.5, 2.0)
    return sg.eval()


def test_forward_shapes_and_consistency():
    sg = _random_superglue(sinkhorn_iterations=20, GNN_layers=["self", "cross"] * 2)
    data = _inputs()
    with torch.no_grad():
        out = sg(data)
    assert out["log_assignment"].shape == (1, 41, 51)
    m0, m1 = out["matches0"][0], out["matches1"][0]
    assert m0.dtype == torch.int64
    for i, j in enumerate(m0.tolist()):  # matches are mutual
        if j >= 0:
            assert m1[j] == i
    # flat key layout gives the same result
    flat = {f"{k}{i}": v for i in (0, 1) for k, v in data[f"image{i}"].items()}
    flat = {k.replace("keypoint_scores", "scores"): v for k, v in flat.items()}
    with torch.no_grad():
        out2 = sg(flat)
    torch.testing.assert_close(out2["log_assignment"], out["log_assignment"])
    with pytest.raises(ConfigError, match="descriptors1"):
        sg({k: v for k, v in flat.items() if k != "descriptors1"})


def test_masked_batch_equals_single_pairs():
    sg = _random_superglue(sinkhorn_iterations=10, GNN_layers=["self", "cross"])
    a, b = _inputs(30, 20, seed=4), _inputs(40, 25, seed=5)
    batch = {}
    for i, n in ((0, 40), (1, 25)):
        d0, d1 = a[f"image{i}"], b[f"image{i}"]
        pad = n - d0["keypoints"].shape[1]
        batch[f"image{i}"] = {
            "keypoints": torch.cat(
                [torch.cat([d0["keypoints"], torch.zeros(1, pad, 2)], 1), d1["keypoints"]]
            ),
            "keypoint_scores": torch.cat(
                [torch.cat([d0["keypoint_scores"], torch.zeros(1, pad)], 1), d1["keypoint_scores"]]
            ),
            "descriptors": torch.cat(
                [torch.cat([d0["descriptors"], torch.zeros(1, pad, 256)], 1), d1["descriptors"]]
            ),
            "image_size": torch.tensor([160.0, 120.0]),
            "keypoint_mask": torch.arange(n)[None] < torch.tensor([[n - pad], [n]]),
        }
    with torch.no_grad():
        out = sg(batch)
        ref_a, ref_b = sg(a), sg(b)
    torch.testing.assert_close(
        out["log_assignment"][0, :30, :20], ref_a["log_assignment"][0, :30, :20], atol=1e-4, rtol=1e-4
    )
    torch.testing.assert_close(out["log_assignment"][1], ref_b["log_assignment"][0], atol=1e-4, rtol=1e-4)
    assert out["matches0"][0, :30].tolist() == ref_a["matches0"][0].tolist()
    assert (out["matches0"][0, 30:] == -1).all()


def test_empty_keypoints():
    sg = _random_superglue(GNN_layers=["self"])
    data = _inputs(0, 5)
    out = sg(data)
    assert out["matches0"].shape == (1, 0) and (out["matches1"] == -1).all()
    assert out["log_assignment"].shape == (1, 1, 6)


# -- the baseline, through the same path a user takes ------------------------------------------
@pytest.fixture(scope="module")
def weights_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    torch.save(SuperPoint().state_dict(), d / "superpoint_v1.pth")
    (d / "sub").mkdir()
    torch.save(_random_superglue().state_dict(), d / "sub" / "superglue_outdoor.pth")  # found in subfolders
    return d


def _image(seed, shift=0):
    rng = np.random.default_rng(seed)
    img = np.kron(rng.integers(0, 256, (15, 22, 3)), np.ones((8, 8, 1))).astype(np.uint8)
    return np.ascontiguousarray(img[:, shift : shift + 160])


def test_baseline_loads_strictly_and_matches(weights_dir):
    b = get_baseline("superpoint-superglue", weights_dir=weights_dir, max_keypoints=128)
    assert [w.filename for w in b.weights] == ["superpoint_v1.pth", "superglue_outdoor.pth"]
    assert b.superglue.conf["sinkhorn_iterations"] == 20 and not b.superglue.training
    ref = torch.load(weights_dir / "sub" / "superglue_outdoor.pth", weights_only=True)
    for k, v in b.superglue.state_dict().items():
        assert torch.equal(v, ref[k]), k
    img0, img1 = _image(0), _image(0, shift=8)
    f0 = b.extract(View(image=img0))
    assert 0 < len(f0) <= 128 and f0.image_size_wh == (160, 120)
    m = b.match_images(img0, img1)
    assert m.kpts0.dtype == np.float32 and m.idx0.dtype == np.int64
    assert len(np.unique(m.idx0)) == len(m) and len(np.unique(m.idx1)) == len(m)
    assert (m.scores > 0.2).all()


def test_baseline_errors(weights_dir, tmp_path):
    with pytest.raises(WeightsError, match="superglue_indoor.pth"):
        get_baseline("superpoint-superglue", weights_dir=weights_dir, weights="indoor")
    with pytest.raises(ConfigError, match="weights must be one of"):
        get_baseline("superpoint-superglue", weights_dir=weights_dir, weights="forest")
    with pytest.raises(ConfigError, match="sinkhorn"):
        get_baseline("superpoint-superglue", weights_dir=weights_dir, sinkhorn=3)
    # a file in the wrong layout is refused by the strict load
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "superpoint_v1.pth").symlink_to(weights_dir / "superpoint_v1.pth")
    sd = _random_superglue().state_dict()
    sd["gnn.layers.0.attn.proj.3.weight"] = sd.pop("gnn.layers.0.attn.proj.2.weight")
    torch.save(sd, bad / "superglue_outdoor.pth")
    with pytest.raises(WeightsError, match="proj"):
        get_baseline("superpoint-superglue", weights_dir=bad)


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_pickle_with_custom_objects_refused(weights_dir, tmp_path):
    d = tmp_path / "evil"
    d.mkdir()
    (d / "superpoint_v1.pth").symlink_to(weights_dir / "superpoint_v1.pth")
    torch.save({"bin_score": _Evil()}, d / "superglue_outdoor.pth")  # needs builtins.print to unpickle
    with pytest.raises(WeightsError, match="refused"):
        get_baseline("superpoint-superglue", weights_dir=d)


def test_identity_superglue_recovers_a_permutation():
    """With the GNN updates and keypoint encoding zeroed and final_proj = c*I, scores are
    c^2 <d_i, d_j> / sqrt(D): a permuted copy of a feature set must be matched back exactly."""
    from forestbench.baselines.superglue import superglue_match
    from forestbench.core.types import Features

    sg = SuperGlue(GNN_layers=["self", "cross"], sinkhorn_iterations=50).eval()
    with torch.no_grad():
        sg.kenc.encoder[-1].weight.zero_()
        sg.kenc.encoder[-1].bias.zero_()
        for layer in sg.gnn.layers:
            layer.mlp[-1].weight.zero_()
            layer.mlp[-1].bias.zero_()
        sg.final_proj.weight.copy_(20.0 * torch.eye(256)[:, :, None])
        sg.final_proj.bias.zero_()
    rng = np.random.default_rng(0)
    n = 60
    desc = rng.normal(size=(n, 256)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    f0 = Features(rng.uniform(0, 150, (n, 2)), rng.uniform(0, 1, n), desc, (160, 120))
    perm = rng.permutation(n)
    f1 = Features(f0.keypoints[perm], f0.scores[perm], desc[perm], (160, 120))
    m = superglue_match(sg, f0, f1)
    assert len(m) == n
    np.testing.assert_array_equal(perm[m.idx1], m.idx0)
    np.testing.assert_array_equal(m.kpts0, m.kpts1)
    assert (m.scores > 0.9).all()
    # a feature set matched against an empty one gives no matches, not an error
    empty = Features(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 256), np.float32), (160, 120))
    assert len(superglue_match(sg, f0, empty)) == 0
