"""The LightGlue training forward against kornia's own inference forward."""

from __future__ import annotations

import torch

from forestbench.baselines.lightglue import build_lightglue
from forestbench.train.forestglue.matcher import extract_matches, train_forward

CONF = {
    "input_dim": 32,
    "descriptor_dim": 32,
    "n_layers": 3,
    "num_heads": 2,
    "flash": False,
    "depth_confidence": -1,
    "width_confidence": -1,
}


def _inputs(B=2, M=12, N=9, D=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([[120.0, 90.0]] * B)
    return {
        "kpts0": torch.rand(B, M, 2, generator=g) * size[:, None],
        "kpts1": torch.rand(B, N, 2, generator=g) * size[:, None],
        "desc0": torch.randn(B, M, D, generator=g),
        "desc1": torch.randn(B, N, D, generator=g),
        "size0": size,
        "size1": size,
    }


def _model():
    torch.manual_seed(0)
    return build_lightglue(CONF).eval()


def test_last_layer_equals_kornia_forward():
    torch.set_num_threads(1)
    model, d = _model(), _inputs()
    with torch.no_grad():
        ref = model(
            {
                "image0": {"keypoints": d["kpts0"], "descriptors": d["desc0"], "image_size": d["size0"]},
                "image1": {"keypoints": d["kpts1"], "descriptors": d["desc1"], "image_size": d["size1"]},
            }
        )
        out = train_forward(model, d)
    assert len(out["log_assignment"]) == 3 and len(out["tokens"]) == 2
    assert out["log_assignment"][0].shape == (2, 13, 10)
    assert out["tokens"][1][0].shape == (2, 12) and out["tokens"][1][1].shape == (2, 9)
    torch.testing.assert_close(out["log_assignment"][-1], ref["log_assignment"], atol=1e-5, rtol=1e-5)
    m0, _, _ = extract_matches(out["log_assignment"][-1], 0.1)
    assert torch.equal(m0, ref["matches0"])


def test_padding_does_not_change_real_entries():
    model, d = _model(), _inputs()
    M, N = 12, 9

    def pad(x, n):
        return torch.cat([x, torch.full((x.shape[0], n, x.shape[2]), 7.0)], 1)

    dp = {
        "kpts0": pad(d["kpts0"], 4),
        "kpts1": pad(d["kpts1"], 2),
        "desc0": pad(d["desc0"], 4),
        "desc1": pad(d["desc1"], 2),
        "size0": d["size0"],
        "size1": d["size1"],
        "mask0": torch.arange(M + 4)[None].expand(2, -1) < M,
        "mask1": torch.arange(N + 2)[None].expand(2, -1) < N,
    }
    with torch.no_grad():
        ref = train_forward(model, d)["log_assignment"]
        got = train_forward(model, dp)["log_assignment"]
    for a, b in zip(ref, got):
        torch.testing.assert_close(b[:, :M, :N], a[:, :M, :N], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(b[:, :M, -1], a[:, :M, -1], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(b[:, -1, :N], a[:, -1, :N], atol=1e-5, rtol=1e-5)
        assert float(b[:, :M, N:-1].max()) < -1e3  # padded columns are unreachable


def test_gradient_checkpointing_gives_same_gradients():
    d = _inputs()
    grads = []
    for ckpt in (False, True):
        model = _model().train()
        out = train_forward(model, d, checkpointing=ckpt)
        loss = sum(la[:, :-1, :-1].logsumexp(-1).mean() for la in out["log_assignment"])
        loss.backward()
        grads.append(model.transformers[0].self_attn.Wqkv.weight.grad.clone())
    torch.testing.assert_close(grads[0], grads[1])
    assert float(grads[0].abs().sum()) > 0


def _unit(x):
    return x / x.norm(dim=-1, keepdim=True)


def _dual_softmax_mnn(d0, d1, temperature, bias, threshold):
    """Independent reference (NumPy): mutual best of row-softmax x column-softmax x matchability^2."""
    import numpy as np

    s = (d0 @ d1.T) / temperature
    r = np.exp(s - s.max(1, keepdims=True))
    r /= r.sum(1, keepdims=True)
    c = np.exp(s - s.max(0, keepdims=True))
    c /= c.sum(0, keepdims=True)
    p = r * c / (1.0 + np.exp(-bias)) ** 2
    best0, best1 = p.argmax(1), p.argmax(0)
    m0 = np.full(len(d0), -1)
    for i, j in enumerate(best0):
        if best1[j] == i and p[i, j] > threshold:
            m0[i] = j
    return m0, p


def test_residual_identity_init_reproduces_dual_softmax_mnn():
    """Untrained, every layer is the identity and the head is dual softmax of the raw descriptors."""
    import numpy as np

    from forestbench.train.forestglue.matcher import residual_identity_init

    torch.set_num_threads(1)
    model, d = _model(), _inputs(M=40, N=35)
    # image 1 holds noisy copies of 30 image-0 descriptors, so there are real matches to find
    d["desc0"] = _unit(d["desc0"])
    d["desc1"][:, :30] = d["desc0"][:, 5:35] + 0.3 * d["desc1"][:, :30]
    d["desc1"] = _unit(d["desc1"])
    residual_identity_init(model, temperature=0.1, matchability_bias=4.0)
    with torch.no_grad():
        out = train_forward(model, d)
        ref = model(
            {
                "image0": {"keypoints": d["kpts0"], "descriptors": d["desc0"], "image_size": d["size0"]},
                "image1": {"keypoints": d["kpts1"], "descriptors": d["desc1"], "image_size": d["size1"]},
            }
        )
    for b in range(2):
        m0_ref, p_ref = _dual_softmax_mnn(
            d["desc0"][b].double().numpy(), d["desc1"][b].double().numpy(), 0.1, 4.0, 0.1
        )
        assert (m0_ref >= 0).sum() >= 20  # not a vacuous comparison
        for la in out["log_assignment"]:  # every layer, not only the last
            np.testing.assert_allclose(la[b, :-1, :-1].exp().numpy(), p_ref, atol=1e-5)
        m0, _, _ = extract_matches(out["log_assignment"][-1], 0.1)
        assert m0[b].tolist() == m0_ref.tolist()
        assert ref["matches0"][b].tolist() == m0_ref.tolist()  # kornia's inference forward agrees


def test_residual_identity_init_trains_every_branch():
    """The zeroed FFN outputs must not block learning: after one step every branch has moved."""
    from forestbench.train.forestglue.matcher import residual_identity_init

    torch.set_num_threads(1)
    model, d = _model(), _inputs()
    residual_identity_init(model)
    model.train()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(2):  # step 1 moves the zeroed output layers, step 2 the layers behind them
        opt.zero_grad()
        la = train_forward(model, d)["log_assignment"]
        sum(x[:, :-1, :-1].diagonal(dim1=1, dim2=2).sum() for x in la).neg().backward()
        opt.step()
    for i, layer in enumerate(model.transformers):
        for block in (layer.self_attn, layer.cross_attn):
            assert block.ffn[-1].weight.abs().sum() > 0, i
            assert block.ffn[0].weight.grad.abs().sum() > 0, i
