"""Matcher losses: LightGlue deep supervision, SuperGlue NLL, the paper's epipolar hinge term.

All functions take a log-assignment ``la`` of shape (B, M+1, N+1) whose last row and
column are the dustbins, and ground truth ``gt_matches0`` (B, M), ``gt_matches1`` (B, N)
int64: the partner index, -1 (UNMATCHED) or -2 (IGNORED). Optional boolean masks
(B, M), (B, N) mark real (not padded) keypoints; padded entries never contribute.
Each returns one value per pair (B,) unless said otherwise; the caller averages.
"""

from __future__ import annotations

import torch

from forestbench.core.conventions import UNMATCHED


def _masks(la: torch.Tensor, mask0, mask1):
    B, M1, N1 = la.shape
    if mask0 is None:
        mask0 = torch.ones(B, M1 - 1, dtype=torch.bool, device=la.device)
    if mask1 is None:
        mask1 = torch.ones(B, N1 - 1, dtype=torch.bool, device=la.device)
    return mask0.bool(), mask1.bool()


def assignment_terms(
    la: torch.Tensor,
    gt_matches0: torch.Tensor,
    gt_matches1: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
) -> dict:
    """Sums and counts of the negative log-likelihood terms of one log-assignment.

    pos: -la[i, gt(i)] over positives of image 0; neg0: -la[i, N] over unmatched keypoints
    of image 0; neg1: -la[M, j] over unmatched keypoints of image 1. Each (B,) with its count.
    """
    mask0, mask1 = _masks(la, mask0, mask1)
    M, N = la.shape[1] - 1, la.shape[2] - 1
    pos = (gt_matches0 >= 0) & mask0
    neg0 = (gt_matches0 == UNMATCHED) & mask0
    neg1 = (gt_matches1 == UNMATCHED) & mask1
    partner = gt_matches0.clamp(min=0, max=max(N - 1, 0))
    ll_pos = la[:, :M, :N].gather(2, partner[..., None]).squeeze(-1) if N > 0 else la[:, :M, 0] * 0
    zero = la.new_zeros(())
    return {
        "pos": -torch.where(pos, ll_pos, zero).sum(-1),
        "n_pos": pos.sum(-1),
        "neg0": -torch.where(neg0, la[:, :M, N], zero).sum(-1),
        "n_neg0": neg0.sum(-1),
        "neg1": -torch.where(neg1, la[:, M, :N], zero).sum(-1),
        "n_neg1": neg1.sum(-1),
    }


def lightglue_nll(
    la: torch.Tensor,
    gt_matches0: torch.Tensor,
    gt_matches1: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
    balance: float = 0.5,
) -> torch.Tensor:
    """LightGlue's NLL (B,): ``balance * mean_pos + (1 - balance) * mean_unmatched``.

    The unmatched mean pools both images' unmatched keypoints; ignored (-2) and padded
    keypoints are left out. A pair without positives (or unmatched) gets 0 for that half.
    """
    t = assignment_terms(la, gt_matches0, gt_matches1, mask0, mask1)
    nll_pos = t["pos"] / t["n_pos"].clamp(min=1)
    nll_neg = (t["neg0"] + t["neg1"]) / (t["n_neg0"] + t["n_neg1"]).clamp(min=1)
    return balance * nll_pos + (1.0 - balance) * nll_neg


def superglue_nll(
    la: torch.Tensor,
    gt_matches0: torch.Tensor,
    gt_matches1: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
) -> torch.Tensor:
    """SuperGlue's NLL (B,) of the Sinkhorn log-assignment: mean over every supervised entry.

    Positives and unmatched keypoints of both images (dustbin row/column) are pooled into
    one mean, as in the SuperGlue paper's loss.
    """
    t = assignment_terms(la, gt_matches0, gt_matches1, mask0, mask1)
    n = (t["n_pos"] + t["n_neg0"] + t["n_neg1"]).clamp(min=1)
    return (t["pos"] + t["neg0"] + t["neg1"]) / n


def _bce(p: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    p = p.float().clamp(1e-6, 1.0 - 1e-6)
    t = target.float()
    return -(t * torch.log(p) + (1.0 - t) * torch.log1p(-p))


def confidence_bce(
    token0: torch.Tensor,
    token1: torch.Tensor,
    la_layer: torch.Tensor,
    la_final: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-layer confidence loss (B,): BCE of the token confidences (in (0, 1)) against
    "this layer's argmax (dustbin included) equals the final layer's"; targets carry no gradient.
    """
    mask0, mask1 = _masks(la_layer, mask0, mask1)
    with torch.no_grad():
        # best column of each row of image 0, best row of each column of image 1 (the dustbin is "unmatched")
        t0 = (la_layer[:, :-1, :].argmax(-1) == la_final[:, :-1, :].argmax(-1)).to(token0.dtype)
        t1 = (la_layer[:, :, :-1].argmax(1) == la_final[:, :, :-1].argmax(1)).to(token1.dtype)
    # written out in float32: autocast refuses F.binary_cross_entropy inside autocast regions
    b0, b1 = _bce(token0, t0), _bce(token1, t1)
    num = (b0 * mask0).sum(-1) + (b1 * mask1).sum(-1)
    return num / (mask0.sum(-1) + mask1.sum(-1)).clamp(min=1)


def lightglue_loss(
    log_assignments: list[torch.Tensor],
    tokens: list[tuple[torch.Tensor, torch.Tensor]],
    gt_matches0: torch.Tensor,
    gt_matches1: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
    conf_weight: float = 1.0,
    balance: float = 0.5,
) -> dict:
    """Deep supervision (B,): mean over layers of the NLL + ``conf_weight`` * mean over layers of the BCE.

    log_assignments: one (B, M+1, N+1) per layer, the last being the output;
    tokens: (token0 (B, M), token1 (B, N)) for every layer but the last.
    """
    nlls = torch.stack(
        [lightglue_nll(la, gt_matches0, gt_matches1, mask0, mask1, balance) for la in log_assignments]
    )  # (L, B)
    out = {"nll": nlls.mean(0)}
    if tokens:
        confs = torch.stack(
            [
                confidence_bce(t0, t1, la, log_assignments[-1], mask0, mask1)
                for (t0, t1), la in zip(tokens, log_assignments[:-1])
            ]
        )
        out["conf"] = confs.mean(0)
    else:
        out["conf"] = torch.zeros_like(out["nll"])
    out["total"] = out["nll"] + conf_weight * out["conf"]
    return out


def skew(t: torch.Tensor) -> torch.Tensor:
    """(..., 3) vectors to (..., 3, 3) cross-product matrices."""
    z = torch.zeros_like(t[..., 0])
    return torch.stack(
        [
            torch.stack([z, -t[..., 2], t[..., 1]], -1),
            torch.stack([t[..., 2], z, -t[..., 0]], -1),
            torch.stack([-t[..., 1], t[..., 0], z], -1),
        ],
        -2,
    )


def symmetric_epipolar_error(
    kpts0: torch.Tensor, kpts1: torch.Tensor, K0: torch.Tensor, K1: torch.Tensor, T_0to1: torch.Tensor
) -> torch.Tensor:
    """Symmetric point-to-epipolar-line distance (B, M) in normalised camera coordinates.

    kpts0/kpts1: (B, M, 2) pixels of the matched points; K0/K1: (B, 3, 3); T_0to1: (B, 4, 4).
    ``|x1' E x0| * (1/|(E x0)_12| + 1/|(E' x1)_12|) / 2`` with ``E = [t]x R``, t not normalised
    (as glue-factory's ``sym_epipolar_distance``, gluefactory/geometry/epipolar.py, the LightGlue
    authors' evaluation). Computed in float64.
    """
    K0, K1, T = K0.double(), K1.double(), T_0to1.double()
    ones = torch.ones_like(kpts0[..., :1]).double()
    x0 = torch.cat([kpts0.double(), ones], -1) @ torch.linalg.inv(K0).transpose(-1, -2)
    x1 = torch.cat([kpts1.double(), ones], -1) @ torch.linalg.inv(K1).transpose(-1, -2)
    E = skew(T[:, :3, 3]) @ T[:, :3, :3]  # (B, 3, 3)
    Ex0 = x0 @ E.transpose(-1, -2)  # rows E @ x0
    Etx1 = x1 @ E  # rows E^T @ x1
    num = (x1 * Ex0).sum(-1).abs()
    eps = 1e-15
    d = 0.5 * (
        1.0 / Ex0[..., :2].norm(dim=-1).clamp(min=eps) + 1.0 / Etx1[..., :2].norm(dim=-1).clamp(min=eps)
    )
    return num * d


def predicted_matches(la: torch.Tensor, mask0: torch.Tensor | None = None, mask1: torch.Tensor | None = None):
    """Each keypoint of image 0 with its PREDICTED partner: the best real column of its row.

    Returns partner (B, M) int64, log-confidence la[i, partner] (B, M) (differentiable) and
    valid (B, M): a real keypoint whose best entry (dustbin included) is not the dustbin.
    """
    mask0, mask1 = _masks(la, mask0, mask1)
    N = la.shape[2] - 1
    scores = la[:, :-1, :N].masked_fill(~mask1[:, None, :], float("-inf"))
    partner = scores.argmax(-1)
    log_conf = la[:, :-1, :N].gather(2, partner[..., None]).squeeze(-1)
    valid = mask0 & (log_conf.detach() > la[:, :-1, N].detach()) & mask1.any(-1, keepdim=True)
    return partner, log_conf, valid


def epipolar_hinge(
    la: torch.Tensor,
    kpts0: torch.Tensor,
    kpts1: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    T_0to1: torch.Tensor,
    main_loss: torch.Tensor,
    *,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
    pair_valid: torch.Tensor | None = None,
    alpha: float = 0.2,
) -> torch.Tensor:
    """The paper's epipolar hinge term, one value per pair (B,) (sum them for the paper's loss).

    ``min( mean_j E_j * log(1+C_j) / max_j log(1+C_j), alpha * main_loss )`` over the predicted
    matches j of each pair (:func:`predicted_matches`), C_j = exp(la[j, partner]) the match
    confidence, E_j the symmetric epipolar error. E carries no gradient; the gradient flows
    through the confidences (and the max normaliser). The clip ``alpha * main_loss`` is detached:
    once clipped the term stops pushing, it never trains the main loss through the back door.
    Pairs without pose (``pair_valid`` False) or without predicted matches give 0.

    la: (B, M+1, N+1); kpts0 (B, M, 2), kpts1 (B, N, 2) pixels; K0/K1 (B, 3, 3); T_0to1 (B, 4, 4);
    main_loss: scalar or (B,).
    """
    partner, log_conf, valid = predicted_matches(la, mask0, mask1)
    if pair_valid is not None:
        valid = valid & pair_valid.bool()[:, None]
    with torch.no_grad():
        kp1 = kpts1.gather(1, partner[..., None].expand(-1, -1, 2))
        err = symmetric_epipolar_error(kpts0, kp1, K0, K1, T_0to1).to(log_conf.dtype)
        err = torch.where(valid, err, torch.zeros_like(err))
    w = torch.log1p(log_conf.exp())
    w_max = torch.where(valid, w, torch.zeros_like(w)).amax(-1, keepdim=True).clamp(min=1e-12)
    per_match = err * w / w_max
    n = valid.sum(-1)
    mean = torch.where(valid, per_match, torch.zeros_like(per_match)).sum(-1) / n.clamp(min=1)
    cap = alpha * main_loss.detach().to(mean.dtype) * torch.ones_like(mean)
    return torch.where(n > 0, torch.minimum(mean, cap), torch.zeros_like(mean))
