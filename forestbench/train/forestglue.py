"""`forestbench train forestglue`: train a LightGlue/SuperGlue matcher on forest data (ForestGlue).

Stages of one run, all in ``--out``:

* ``cache/features-<hash>.h5``: frozen-extractor features + labels (fixed data only), resumable;
* ``resume.pt``: matcher, optimiser and scaler state after each epoch (``--resume`` continues);
* ``last.pt`` / ``best.pt``: ForestGlue checkpoints (``format: forestglue``), loadable by the
  ``forestglue`` baseline with ``weights_only=True``;
* ``curves.csv`` / ``curves.parquet``: one row per epoch; ``train.log``: plain log.

``init = "scratch"`` is the paper's "Scratch" row: a homography pre-training run from random
weights (``scratch_config``) into ``<out>/pretrain/``, then this config's training from its
best checkpoint. Both stages resume.

Under ``torchrun --nproc-per-node N`` the N processes train one matcher together
(``forestbench/train/distributed.py``): each takes its share of every global batch, DDP averages
the gradients, rank 0 fills the feature caches, validates and writes every file above.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forestbench.cache import canonical_json, config_hash
from forestbench.errors import CacheExistsError, ConfigError, InputError
from forestbench.registry import merge_config, parse_set_args

from . import augment, evaluate, glue_data, homography, lightglue_train
from .glue_data import FeatureCache

logger = logging.getLogger(__name__)

RESUME_FORMAT = "forestglue_resume"

default_conf = {
    "train": {
        "name": "forestglue",  # run name (logs, checkpoint metadata)
        "out": "runs/forestglue",  # output folder; --out overrides
        "device": "cpu",  # "cpu" or "cuda"; --device overrides
        "seed": 0,  # seeds weights, data order and homographies
        "matcher": "lightglue",  # "lightglue" | "superglue"
        "init": "random",  # "random" | "official" | "checkpoint" | "scratch"
        "matcher_init": "kornia",  # random weights: "kornia" (its own init) | "residual_identity" (untrained
        # model = dual-softmax mutual matching of the raw descriptors; LightGlue only, see lightglue_train.py)
        "init_temperature": 0.1,  # residual_identity: initial similarity = descriptor dot product / this
        "init_matchability_bias": 4.0,  # residual_identity: initial matchability logit of every keypoint
        "init_checkpoint": "",  # ForestGlue checkpoint to start from with init = "checkpoint"
        "scratch_config": "",  # homography pre-training config run first with init = "scratch"
        "epochs": 40,  # passes over the training pairs
        "batch_size": 64,  # pairs per optimiser step
        "lr": 1e-4,  # initial learning rate (Adam)
        "lr_decay_start": 20,  # first epoch (0-based) whose lr is decayed
        "lr_decay_factor": 0.8,  # multiplier per epoch from lr_decay_start on
        "grad_clip": 0.0,  # max gradient norm; 0 disables clipping
        "frozen_prefixes": [],  # matcher parameters whose name starts with one of these stay fixed, e.g.
        # ["transformers", "input_proj"] trains only the assignment/confidence heads of a residual_identity start
        "mixed_precision": True,  # float16 autocast + grad scaling (CUDA only; ignored on CPU)
        "grad_checkpointing": False,  # recompute transformer layers in backward (CUDA memory saver)
        "conf_weight": 1.0,  # weight of LightGlue's token-confidence BCE
        "nll_balance": 0.5,  # weight of positives vs unmatched in LightGlue's NLL
        "epipolar_loss": False,  # add the paper's epipolar hinge term (pairs with pose only)
        "epipolar_alpha": 0.2,  # the hinge term of a pair is clipped at alpha * main loss
        "max_steps_per_epoch": 0,  # 0: all batches; >0 caps steps per epoch (quick runs)
        "time_limit_s": 0.0,  # 0: none; else stop after the epoch that crosses this wall time
        "best_metric": "val_loss",  # curve column selecting best.pt
        "best_mode": "min",  # "min" or "max" for best_metric
        "num_threads": 0,  # torch CPU threads; 0 leaves torch's default
        "weights_dir": "",  # folder of official weight files; "" -> $FORESTBENCH_WEIGHTS or default
        "progress": True,  # tqdm progress bars
    },
    "data": {
        "kind": "homography",  # "homography" (any image folder) or "depth" (a pair set)
        "images": "",  # homography: folder of training images (searched recursively)
        "val_images": "",  # homography: validation folder (another forest / trajectory than data.images)
        "val_sequences": [],  # homography: trajectories under data.images held out for validation, by name
        # (path parts relative to data.images, e.g. "P002" or "synthforest/Easy/P002"); one of the two is needed
        "n_train": 0,  # homography pairs per epoch; 0 = one per image
        "n_val": 64,  # homography validation pairs
        "fixed": True,  # homography: same pairs every epoch (features cached once) vs. new ones each epoch
        "cache": True,  # cache features + labels of fixed data in cache_dir
        "cache_dir": "",  # feature cache folder; "" = <out>/cache (files are named by config hash, so runs can share one)
        "pairset": "",  # depth: training pair set (.h5)
        "val_pairset": "",  # pair set for validation (pose AUC); "" -> no pose validation for homographies
        "max_pairs": 0,  # depth: use at most this many training pairs (0 = all)
        "max_val_pairs": 64,  # validation pairs from val_pairset
        "homography": copy.deepcopy(homography.default_conf),  # homography sampling (see homography.py)
        "augment": copy.deepcopy(augment.default_conf),  # photometric augmentation (see augment.py)
        "labels": copy.deepcopy(glue_data.label_default_conf),  # depth labels (see glue_data.py)
        "pos_th_px": 3.0,  # homography positives: mutual nearest within this many pixels
        "neg_th_px": 5.0,  # homography unmatched: farther than this
    },
    "extractor": copy.deepcopy(glue_data.extractor_default_conf),  # frozen extractor (see glue_data.py)
    "lightglue": copy.deepcopy(lightglue_train.default_conf),  # LightGlue architecture (see lightglue_train.py)
    "superglue": {
        "descriptor_dim": 256,  # must equal the extractor's descriptor size
        "n_layers": 9,  # self+cross layer pairs (official: 9)
        "keypoint_encoder": [32, 64, 128, 256],  # hidden widths of the keypoint encoder
        "num_heads": 4,  # attention heads
        "sinkhorn_iterations": 100,  # Sinkhorn iterations of the optimal transport
        "match_threshold": 0.2,  # assignment probability threshold at inference
    },
    "validation": {
        "match_threshold": 0.1,  # LightGlue score threshold of validation matches (SuperGlue uses its own)
        "ransac_th_px": 0.5,  # PoseLib LO-RANSAC threshold for pose AUC (paper: 0.5 px on TartanAir)
        "auc_thresholds_deg": [5.0, 10.0, 20.0],  # pose AUC thresholds
    },
    "evaluation": {  # held-out evaluation of best.pt with --eval (forestbench/train/evaluate.py)
        "images": "",  # folder of held-out frames (another forest seed / trajectory than data.images)
        "sequences": [],  # only these trajectories under evaluation.images (names as data.val_sequences); [] = all
        "n_pairs": 64,  # held-out homography pairs
        "seed": 12345,  # seed of the held-out homographies and augmentation
        "augment": True,  # apply data.augment to the held-out pairs as to the training pairs
        "homography": copy.deepcopy(homography.default_conf),  # held-out homographies (see homography.py)
        **copy.deepcopy(evaluate.default_conf),  # metrics, MAGSAC and bootstrap (see evaluate.py)
    },
}


# -- config -----------------------------------------------------------------------------------
def load_config(path: str | Path | None, overrides: dict | None = None) -> dict:
    """Defaults <- TOML file <- overrides (``--set``); unknown keys raise ConfigError."""
    import tomllib

    file_conf = {}
    if path:
        path = Path(path)
        try:
            file_conf = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise InputError("config file not found", path=path) from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"invalid TOML: {exc}", path=path) from None
    conf = merge_config(default_conf, file_conf, f"config {path}" if path else "config")
    conf = merge_config(conf, overrides or {}, "--set")
    t = conf["train"]
    for key, valid in (("matcher", ("lightglue", "superglue")),
                       ("init", ("random", "official", "checkpoint", "scratch")), ("best_mode", ("min", "max"))):
        if t[key] not in valid:
            raise ConfigError(f"train.{key} must be one of {valid}, got {t[key]!r}")
    if t["matcher_init"] not in lightglue_train.MATCHER_INITS:
        raise ConfigError(f"train.matcher_init must be one of {lightglue_train.MATCHER_INITS}, got {t['matcher_init']!r}")
    if t["matcher_init"] == "residual_identity" and t["matcher"] != "lightglue":
        raise ConfigError("train.matcher_init = 'residual_identity' is implemented for LightGlue only; "
                          "use matcher_init = 'kornia' with train.matcher = 'superglue'")
    if conf["data"]["kind"] not in ("homography", "depth"):
        raise ConfigError(f"data.kind must be 'homography' or 'depth', got {conf['data']['kind']!r}")
    return conf


def lr_at(conf: dict, epoch: int) -> float:
    """Learning rate of 0-based ``epoch``: constant, then x factor per epoch from lr_decay_start on."""
    t = conf["train"]
    k = max(0, int(epoch) - int(t["lr_decay_start"]) + 1)
    return float(t["lr"]) * float(t["lr_decay_factor"]) ** k


# -- models -----------------------------------------------------------------------------------
def lightglue_conf(conf: dict, input_dim: int) -> dict:
    """kornia LightGlue keywords; input_dim must equal the extractor's descriptor size."""
    lg = dict(conf["lightglue"])
    if int(lg["input_dim"]) != int(input_dim):
        raise ConfigError(f"lightglue.input_dim {lg['input_dim']} != extractor descriptor size {input_dim} "
                          f"({conf['extractor']['name']})")
    return lg


def superglue_conf(conf: dict) -> dict:
    """SuperGlue constructor keywords (forestbench.baselines.superglue.SuperGlue)."""
    s = conf["superglue"]
    return {"descriptor_dim": int(s["descriptor_dim"]), "keypoint_encoder": list(s["keypoint_encoder"]),
            "GNN_layers": ["self", "cross"] * int(s["n_layers"]), "num_heads": int(s["num_heads"]),
            "sinkhorn_iterations": int(s["sinkhorn_iterations"]), "match_threshold": float(s["match_threshold"])}


def build_matcher(conf: dict, input_dim: int, device: str = "cpu"):
    """(model on ``device``, matcher_conf) with random weights for train.matcher.

    Both matchers come from their one builder (``baselines/lightglue.py``, ``baselines/superglue.py``).
    With train.init = "official" the configured architecture must be the official file's.
    """
    if conf["train"]["matcher"] == "lightglue":
        from forestbench.baselines.lightglue import build_lightglue

        mc = lightglue_conf(conf, input_dim)
        if conf["train"]["init"] == "official":
            _check_official_architecture(mc, conf)
        return build_lightglue(mc, where="lightglue", device=device), mc
    from forestbench.baselines.superglue import build_superglue

    mc = superglue_conf(conf)
    if mc["descriptor_dim"] != int(input_dim):
        raise ConfigError(f"superglue.descriptor_dim {mc['descriptor_dim']} != extractor descriptor size {input_dim}")
    return build_superglue(mc, where="superglue", unknown="error").to(device), mc


def official_lightglue_features(conf: dict) -> str:
    """The feature whose official LightGlue file train.init = "official" starts from."""
    return {"superpoint": "superpoint", "aliked": "aliked"}[conf["extractor"]["name"]]


def _check_official_architecture(mc: dict, conf: dict) -> None:
    from forestbench.baselines.lightglue import lightglue_weight_spec, official_conf

    features = official_lightglue_features(conf)
    official = official_conf(features)
    wrong = {k: mc[k] for k in ("input_dim", "descriptor_dim", "n_layers", "num_heads") if mc[k] != official[k]}
    if wrong:
        fname = lightglue_weight_spec(features).filename
        note = " (aliked_lightglue.pth was trained on aliked-n16's 128-D descriptors)" if features == "aliked" else ""
        raise ConfigError(
            f"train.init = 'official' starts from {fname}, whose architecture is "
            + ", ".join(f"lightglue.{k}={official[k]}" for k in wrong) + "; the config has "
            + ", ".join(f"lightglue.{k}={v}" for k, v in wrong.items()) + note
            + ". Set these keys to the official values (--set lightglue.KEY=VALUE)")


def official_matcher_state(conf: dict, weights_dir) -> tuple[Path, dict]:
    """(path, state dict in the builder's names) of the official matcher file train.init = "official" reads.

    The file is found by its official name in the weights folder (``baselines/weights.py``); a missing
    file is a WeightsError naming it, where it is published and where to put it.
    """
    from forestbench.baselines.lightglue import lightglue_weight_spec, v01_to_kornia
    from forestbench.baselines.superglue import SUPERGLUE_WEIGHTS
    from forestbench.baselines.weights import find_weight, safe_torch_load
    from forestbench.errors import WeightsError

    lightglue = conf["train"]["matcher"] == "lightglue"
    spec = lightglue_weight_spec(official_lightglue_features(conf)) if lightglue else SUPERGLUE_WEIGHTS["outdoor"]
    try:
        path = find_weight(spec, weights_dir)
    except WeightsError as exc:
        raise WeightsError(f"train.init = 'official': {exc}; in a training config the folder is train.weights_dir "
                           f"(--set train.weights_dir=DIR), and `forestbench weights fetch {spec.filename}` "
                           f"downloads the file on a machine with network") from None
    state = safe_torch_load(path)
    return path, v01_to_kornia(state) if lightglue else state


def init_matcher(model, conf: dict, extractor, weights_dir) -> str:
    """Load the initial matcher weights per train.init; returns a provenance string."""
    from forestbench.baselines.weights import safe_torch_load

    t = conf["train"]
    init = t["init"]
    if init == "random":
        if t["matcher_init"] == "residual_identity":
            from .lightglue_train import residual_identity_init

            residual_identity_init(model, temperature=float(t["init_temperature"]),
                                   matchability_bias=float(t["init_matchability_bias"]))
            return "random:residual_identity"
        return "random"
    if init == "official":
        path, state = official_matcher_state(conf, weights_dir)
        _load_matcher_state(model, state, path)
        return f"official:{path.name}"
    # checkpoint (also the second stage of scratch)
    path = Path(t["init_checkpoint"])
    if not path.is_file():
        raise InputError("train.init_checkpoint not found (needed by init = 'checkpoint')", path=path)
    ck = safe_torch_load(path)
    if not isinstance(ck, dict) or ck.get("format") != "forestglue":
        raise InputError("not a ForestGlue checkpoint (key 'format' != 'forestglue')", path=path)
    if ck["matcher"]["type"] != t["matcher"]:
        raise ConfigError(f"{path}: checkpoint matcher is {ck['matcher']['type']!r} but train.matcher is "
                          f"{t['matcher']!r}")
    _load_matcher_state(model, ck["matcher"]["state_dict"], path)
    return f"checkpoint:{path}"


def freeze_parameters(model, prefixes) -> int:
    """Set ``requires_grad = False`` on parameters named ``prefix`` or ``prefix.*``; returns how many.

    A prefix that names no parameter is a ConfigError (a typo would silently train everything).
    """
    prefixes = [str(p) for p in (prefixes or [])]
    hit = {p: 0 for p in prefixes}
    n = 0
    for name, param in model.named_parameters():
        for p in prefixes:
            if name == p or name.startswith(p + "."):
                param.requires_grad_(False)
                hit[p] += 1
                n += 1
                break
    unknown = [p for p, k in hit.items() if k == 0]
    if unknown:
        tops = sorted({name.split(".")[0] for name, _ in model.named_parameters()})
        raise ConfigError(f"train.frozen_prefixes: {unknown} name no matcher parameter; top-level modules: {tops}")
    if n:
        logger.info("froze %d parameter tensors (%s)", n, ", ".join(prefixes))
    return n


def _load_matcher_state(model, state: dict, path) -> None:
    """Strict load; only derived buffers (kornia's confidence_thresholds) may be absent from older files."""
    from forestbench.baselines.weights import load_state_dict_strict

    load_state_dict_strict(model, state, path, allow_missing=("confidence_thresholds",))


# -- data -------------------------------------------------------------------------------------
def build_datasets(conf: dict, extractor, out: Path):
    """(train data, validation data or None, pose validation data or None)."""
    from .glue_data import DepthFeatureData, HomographyFeatureData
    from .homography import HomographyPairs, list_images

    d, seed = conf["data"], int(conf["train"]["seed"])
    cache_dir = (Path(d["cache_dir"]) if d["cache_dir"] else out / "cache") if d["cache"] else None
    pose_val = None
    if d["val_pairset"]:
        pose_val = DepthFeatureData(d["val_pairset"], extractor, cache_dir=cache_dir, label_conf=d["labels"],
                                    max_pairs=int(d["max_val_pairs"]))
    if d["kind"] == "depth":
        if not d["pairset"]:
            raise ConfigError("data.kind = 'depth' needs data.pairset (a pair set .h5 with depth)")
        train = DepthFeatureData(d["pairset"], extractor, cache_dir=cache_dir, label_conf=d["labels"],
                                 max_pairs=int(d["max_pairs"]))
        if pose_val is None:
            logger.warning("no data.val_pairset: validating on the first %d training pairs (not held out)",
                           int(d["max_val_pairs"]))
        if pose_val is None and int(d["max_val_pairs"]) == int(d["max_pairs"]):
            pose_val = train
        elif pose_val is None:
            pose_val = DepthFeatureData(d["pairset"], extractor, cache_dir=cache_dir, label_conf=d["labels"],
                                        max_pairs=int(d["max_val_pairs"]))
        return train, pose_val, pose_val
    if not d["images"]:
        raise ConfigError("data.kind = 'homography' needs data.images (a folder of images)")
    images, val_images = split_sequences(d["images"], d["val_sequences"])
    if d["val_images"]:
        val_images = val_images + list_images(d["val_images"])
    if not val_images:
        raise ConfigError("homography training needs validation frames from other sequences than the training "
                          "frames: set data.val_sequences (trajectory names under data.images) or data.val_images "
                          "(another folder); neighbouring frames of one trajectory would leak into validation")
    shared = set(map(str, images)) & set(map(str, val_images))
    if shared:
        raise ConfigError(f"data.val_images shares {len(shared)} frames with the training frames (e.g. "
                          f"{sorted(shared)[0]}): validation must come from other sequences")
    aug = d["augment"]
    hconf = d["homography"]
    train_pairs = HomographyPairs(images, hconf, seed=seed, augment_conf=aug, length=int(d["n_train"]) or None)
    val_pairs = HomographyPairs(val_images, hconf, seed=seed + 1_000_003, augment_conf=aug, length=int(d["n_val"]))
    kw = dict(cache_dir=cache_dir, pos_th_px=float(d["pos_th_px"]), neg_th_px=float(d["neg_th_px"]))
    train = HomographyFeatureData(train_pairs, extractor, fixed=bool(d["fixed"]), **kw)
    val = HomographyFeatureData(val_pairs, extractor, fixed=True, **kw)
    return train, val, pose_val


def split_sequences(root, names, *, key: str = "data.val_sequences", need_rest: bool = True) -> tuple[list, list]:
    """(training images, validation images) of the images under ``root``: an image is held out when
    its folder path (relative to root) contains the parts of one of ``names`` as a contiguous run.

    Every name must hold out at least one image and (``need_rest``) some image must stay for training
    (ConfigError naming ``key``).
    """
    from .homography import list_images

    images = list_images(root)
    if not names:
        return images, []
    if isinstance(names, str):
        names = [names]
    root = Path(root)
    wanted = [tuple(Path(str(n)).parts) for n in names]
    if any(not w for w in wanted):
        raise ConfigError(f"{key}: empty name in {list(names)}")

    def holds(folder: tuple, w: tuple) -> bool:
        return any(folder[k:k + len(w)] == w for k in range(len(folder) - len(w) + 1))

    folders = [p.relative_to(root).parts[:-1] for p in images]
    hit = [[holds(f, w) for w in wanted] for f in folders]
    unused = [str(n) for k, n in enumerate(names) if not any(h[k] for h in hit)]
    if unused:
        seqs = sorted({"/".join(f) for f in folders})
        raise ConfigError(f"{key}: {unused} name no folder under {root}; folders: {seqs[:10]}")
    train = [p for p, h in zip(images, hit) if not any(h)]
    val = [p for p, h in zip(images, hit) if any(h)]
    if need_rest and not train:
        raise ConfigError(f"{key} {list(names)} hold out every image under {root}: none left to train on")
    return train, val


# -- forward + loss ---------------------------------------------------------------------------------
def forward(model, batch: dict, conf: dict) -> dict:
    """{"log_assignment": [per layer (B, M+1, N+1)], "tokens": [...]} for either matcher."""
    if conf["train"]["matcher"] == "lightglue":
        from .lightglue_train import train_forward

        return train_forward(model, batch, checkpointing=bool(conf["train"]["grad_checkpointing"])
                             and batch["kpts0"].device.type == "cuda")
    data = {f"image{s}": {"keypoints": batch[f"kpts{s}"], "keypoint_scores": batch[f"scores{s}"],
                          "descriptors": batch[f"desc{s}"], "image_size": batch[f"size{s}"],
                          "keypoint_mask": batch[f"mask{s}"]} for s in "01"}
    return {"log_assignment": [model(data)["log_assignment"].float()], "tokens": []}


def compute_loss(out: dict, batch: dict, conf: dict, *, norm: float | None = None, world_size: int = 1) -> dict:
    """Scalar losses: "total" (to backpropagate), "main", "nll", "conf", "epipolar".

    Per-pair terms are averaged over the batch; with ``norm`` they are summed and multiplied by it
    instead (multi-process training passes world size / global batch size, so that DDP's gradient
    average is the gradient of the global batch mean) and the batch-summed epipolar term is
    multiplied by ``world_size`` for the same reason.
    """
    import torch

    from .losses import epipolar_hinge, lightglue_loss, superglue_nll

    def reduce(per_pair):
        return per_pair.mean() if norm is None else per_pair.sum() * norm

    t = conf["train"]
    las = out["log_assignment"]
    g0, g1, m0, m1 = batch["gt_matches0"], batch["gt_matches1"], batch["mask0"], batch["mask1"]
    if t["matcher"] == "lightglue":
        lg = lightglue_loss(las, out["tokens"], g0, g1, m0, m1, conf_weight=float(t["conf_weight"]),
                            balance=float(t["nll_balance"]))
        per_pair, nll, cl = lg["total"], reduce(lg["nll"]), reduce(lg["conf"])
    else:
        per_pair = superglue_nll(las[-1], g0, g1, m0, m1)
        nll = reduce(per_pair)
        cl = torch.zeros_like(nll)
    main = reduce(per_pair)
    epi = torch.zeros_like(main)
    if t["epipolar_loss"] and bool(batch["has_pose"].any()):
        # the hinge is clipped at alpha x the main loss of this process's batch
        epi = epipolar_hinge(las[-1], batch["kpts0"], batch["kpts1"], batch["K0"], batch["K1"], batch["T_0to1"],
                             per_pair.mean(), mask0=m0, mask1=m1, pair_valid=batch["has_pose"],
                             alpha=float(t["epipolar_alpha"])).sum()  # the paper sums over the batch
        epi = epi * world_size
    return {"total": main + epi, "main": main, "nll": nll, "conf": cl, "epipolar": epi}


# -- validation ---------------------------------------------------------------------------------
def predict_matches(model, la, conf: dict):
    """(matches0 (B, M), scores0 (B, M)) from the final log-assignment."""
    from .lightglue_train import extract_matches

    th = float(conf["validation"]["match_threshold"]) if conf["train"]["matcher"] == "lightglue" \
        else float(conf["superglue"]["match_threshold"])
    m0, _, s0 = extract_matches(la, th)
    return m0, s0


def validate(model, data, conf: dict, device: str, *, pose: bool = False) -> dict:
    """Mean loss, label precision/recall (pooled over pairs) and, with ``pose``, pose AUC."""
    import torch

    from forestbench.conventions import IGNORED

    from .glue_data import collate

    if data is None or len(data) == 0:
        return {}
    model.eval()
    bs = max(1, int(conf["train"]["batch_size"]))
    losses, n_correct, n_judged, n_pos, n_rec, errors, n_matches = [], 0, 0, 0, 0, [], []
    with torch.no_grad():
        for start in range(0, len(data), bs):
            items = [data.get(i) for i in range(start, min(len(data), start + bs))]
            batch = collate(items, device)
            out = forward(model, batch, conf)
            losses.append(float(compute_loss(out, batch, conf)["main"]) * len(items))
            m0, _ = predict_matches(model, out["log_assignment"][-1], conf)
            for b, it in enumerate(items):
                n = len(it["kpts0"])
                pred = m0[b, :n].cpu().numpy()
                gt = it["gt_matches0"]
                idx0 = np.flatnonzero(pred >= 0)
                judged = gt[idx0] != IGNORED
                n_judged += int(judged.sum())
                n_correct += int((gt[idx0] == pred[idx0]).sum())
                n_pos += int((gt >= 0).sum())
                n_rec += int(((gt >= 0) & (pred == gt)).sum())
                n_matches.append(len(idx0))
                if pose and it["has_pose"]:
                    errors.append(_pose_error(it, idx0, pred[idx0], conf))
    res = {"val_loss": float(np.sum(losses) / len(data)),
           "val_precision": n_correct / n_judged if n_judged else float("nan"),
           "val_recall": n_rec / n_pos if n_pos else float("nan"),
           "val_matches": float(np.mean(n_matches)) if n_matches else 0.0}
    if errors:
        res.update(_auc(errors, conf["validation"]["auc_thresholds_deg"]))
    model.train()
    return res


def _pose_error(item: dict, idx0, idx1, conf: dict) -> float:
    from forestbench.estimation import estimate_relative_pose
    from forestbench.metrics.pose import pose_error

    est = estimate_relative_pose(item["kpts0"][idx0], item["kpts1"][idx1], item["K0"], item["K1"],
                                 method="poselib", th_px=float(conf["validation"]["ransac_th_px"]),
                                 image_size0_wh=tuple(int(v) for v in item["size0"]),
                                 image_size1_wh=tuple(int(v) for v in item["size1"]))
    if not est.success:
        return float("inf")
    return float(pose_error(est.R, est.t, item["T_0to1"])[2])


def _auc(errors, thresholds) -> dict:
    from forestbench.metrics.pose import pose_auc

    return pose_auc(errors, thresholds)


# -- checkpoints -------------------------------------------------------------------------------
def save_checkpoint(path: Path, model, extractor, matcher_type: str, matcher_conf: dict, train_info: dict) -> None:
    """A ForestGlue checkpoint (plain dict of tensors and containers; weights_only-loadable)."""
    import torch

    ex = extractor.checkpoint_entry()
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    tmp = path.with_name(path.name + ".tmp")
    try:
        from forestbench.baselines.forestglue import save_forestglue_checkpoint
    except ImportError:
        save_forestglue_checkpoint = None
    if save_forestglue_checkpoint is not None and ex["name"] == "superpoint":
        save_forestglue_checkpoint(tmp, input_mode=ex["input_mode"], extractor_conf=ex["conf"],
                                   extractor_state=ex["state_dict"], matcher_type=matcher_type,
                                   matcher_conf=matcher_conf, matcher_state=state, train=train_info)
    else:  # the layout baselines/forestglue.py documents; "name": "aliked" extends it
        torch.save({"format": "forestglue", "version": 1, "extractor": ex,
                    "matcher": {"type": matcher_type, "conf": matcher_conf, "state_dict": state},
                    "train": train_info}, tmp)
    tmp.replace(path)


def _json_safe(obj):
    """Plain JSON types, non-finite floats as None (checkpoints carry JSON, which has no NaN)."""
    import json

    def fix(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, list):
            return [fix(x) for x in v]
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        return v

    return fix(json.loads(canonical_json(obj)))


# -- main loop ----------------------------------------------------------------------------------
def _setup_logging(out: Path) -> logging.Handler:
    h = logging.FileHandler(out / "train.log")
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname).1s %(name)s: %(message)s"))
    logging.getLogger("forestbench").addHandler(h)
    if logging.getLogger("forestbench").getEffectiveLevel() > logging.INFO:
        logging.getLogger("forestbench").setLevel(logging.INFO)
    return h


def _config_for_hash(conf: dict) -> dict:
    c = copy.deepcopy(conf)
    for k in ("out", "device", "progress", "num_threads", "time_limit_s", "epochs"):
        c["train"].pop(k, None)  # may change between a run and its resume
    c["data"].pop("cache_dir", None)  # where the features live does not change what they are
    c.pop("evaluation", None)  # --eval settings do not change the training
    return c


#: Per-step losses averaged into the curves' train_* columns.
LOSS_KEYS = ("total", "nll", "conf", "epipolar")


@dataclass
class _Run:
    """Everything one training process holds: models, optimiser, where it runs and what it is."""

    conf: dict
    dist: object  # distributed.Dist
    device: str
    use_amp: bool
    extractor: object  # glue_data.FrozenExtractor
    model: object  # the matcher (what checkpoints store)
    matcher_conf: dict
    provenance: str
    opt: object
    scaler: object
    run_hash: str
    step_module: object = None  # the training forward, in DistributedDataParallel when multi-process
    t0: float = field(default_factory=time.time)


def train(conf: dict, out: str | Path, *, resume: bool = False, overwrite: bool = False) -> dict:
    """Run a training; returns {"best": path, "last": path, "curves": DataFrame, "best_value": float}.

    Under torchrun every process calls it (after :func:`forestbench.train.distributed.init_from_env`);
    they train one model together and rank 0 validates and writes every file in ``out``.
    """
    import pandas as pd

    from . import distributed

    out, dist = Path(out), distributed.current()
    resume_path = out / "resume.pt"
    if resume_path.exists() and not resume and not overwrite:
        raise CacheExistsError(f"{out} already holds a training run (resume.pt); pass --resume to continue it "
                               f"or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    handler = _setup_logging(out) if dist.is_main else None
    try:
        if conf["train"]["init"] == "scratch":
            conf = _run_scratch_pretraining(conf, out, resume)
        run = _build_run(conf, dist)
        start_epoch, rows, best = (0, [], None)
        if resume and resume_path.exists():
            start_epoch, rows, best = _load_resume(run, resume_path)
        run.step_module = _wrap_forward(run)
        datasets = _prepare_datasets(run, out)
        for epoch in range(start_epoch, int(conf["train"]["epochs"])):
            row = _train_epoch(run, datasets[0], epoch)
            stop = False
            if dist.is_main:
                best = _finish_epoch(run, datasets, row, rows, best, out)
                stop = _time_is_up(run, epoch)
            row, best, stop = distributed.from_main((row, best, stop), dist)
            if not dist.is_main:
                rows.append(row)
            if stop:
                break
        for d in datasets:
            if d is not None and getattr(d, "cache", None) is not None:
                d.cache.close()
        return {"best": out / "best.pt", "last": out / "last.pt", "curves": pd.DataFrame(rows), "best_value": best,
                "out": out}
    finally:
        if handler is not None:
            logging.getLogger("forestbench").removeHandler(handler)
            handler.close()


def _build_run(conf: dict, dist) -> _Run:
    """Extractor, matcher (initialised per train.init), optimiser and scaler of one process."""
    import torch

    from .glue_data import FrozenExtractor

    t = conf["train"]
    if int(t["num_threads"]) > 0:
        torch.set_num_threads(int(t["num_threads"]))
    device = dist.device(str(t["device"]))
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("train.device is cuda but no CUDA device is available")
    # SuperGlue's log-space Sinkhorn loses too much in float16: it always trains in float32
    use_amp = bool(t["mixed_precision"]) and device.startswith("cuda") and t["matcher"] == "lightglue"
    torch.manual_seed(int(t["seed"]))
    weights_dir = t["weights_dir"] or None
    extractor = FrozenExtractor(conf["extractor"], weights_dir=weights_dir, device=device)
    model, matcher_conf = build_matcher(conf, extractor.descriptor_dim, device)
    provenance = init_matcher(model, conf, extractor, weights_dir)
    freeze_parameters(model, t["frozen_prefixes"])
    model.train()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr_at(conf, 0))
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    return _Run(conf, dist, device, use_amp, extractor, model, matcher_conf, provenance, opt, scaler,
                config_hash(_config_for_hash(conf)))


def _load_resume(run: _Run, resume_path: Path) -> tuple[int, list, float | None]:
    """Restore matcher, optimiser and scaler from resume.pt; (next epoch, curve rows, best value)."""
    from forestbench.baselines.weights import safe_torch_load

    st = safe_torch_load(resume_path, map_location=run.device)
    if st.get("format") != RESUME_FORMAT:
        raise InputError("not a ForestGlue resume file", path=resume_path)
    if st["run_hash"] != run.run_hash:
        raise ConfigError(f"{resume_path}: made by another config (hash {st['run_hash']} != {run.run_hash}); "
                          f"resume with the same config or choose another --out")
    run.model.load_state_dict(st["model"])
    run.opt.load_state_dict(st["optimizer"])
    run.scaler.load_state_dict(st["scaler"])
    logger.info("resumed %s at epoch %d", resume_path.parent, int(st["epoch"]) + 1)
    return int(st["epoch"]) + 1, list(st["rows"]), st["best"]


def _wrap_forward(run: _Run):
    """The training forward as a module; in DistributedDataParallel when multi-process."""
    from . import distributed

    conf = run.conf
    module = distributed.ForwardModule(run.model, lambda model, batch: forward(model, batch, conf))
    # LightGlue's last token-confidence head never enters the loss (no early stop after the last layer)
    return distributed.wrap(module, run.dist, run.device,
                            find_unused_parameters=conf["train"]["matcher"] == "lightglue")


class _ReadOnlyCache(FeatureCache):
    """A prepared feature cache opened read-only, so that every process can read it at once."""

    def __init__(self, path):
        import h5py

        self.path, self.config = Path(path), None
        self._h5 = h5py.File(self.path, "r")

    def put(self, key: str, item: dict) -> None:
        raise InputError(f"item {key!r} is missing from the prepared feature cache", path=self.path)


def _prepare_datasets(run: _Run, out: Path) -> tuple:
    """(train, val, pose val). Rank 0 fills the feature caches before training; in a multi-process run
    every process then reads the training cache read-only (the others build their data uncached)."""
    from . import distributed

    conf, dist, t = run.conf, run.dist, run.conf["train"]
    if dist.is_main:
        datasets = build_datasets(conf, run.extractor, out)
        for d, what in zip(datasets, ("training", "validation", "pose validation")):
            _prepare(d, what, bool(t["progress"]))
        logger.info("run %s: %d training pairs, %s validation pairs, matcher %s (%s), extractor %s, device %s, "
                    "%d process(es)", t["name"], len(datasets[0]), len(datasets[1]) if datasets[1] is not None
                    else 0, t["matcher"], run.provenance, run.extractor.conf["name"], run.device, dist.world_size)
    else:
        uncached = copy.deepcopy(conf)
        uncached["data"]["cache"] = False
        datasets = build_datasets(uncached, run.extractor, out)
    if not dist.active:
        return datasets
    train_data = datasets[0]
    path = distributed.from_main(str(train_data.cache.path) if getattr(train_data, "cache", None) else None, dist)
    if path is not None:
        if dist.is_main:
            train_data.cache.close()
        train_data.cache = _ReadOnlyCache(path)
    return datasets


def _train_epoch(run: _Run, data, epoch: int) -> dict:
    """One pass over this process's share of the training batches; the curve row (global means)."""
    from tqdm import tqdm

    from . import distributed

    t, dist = run.conf["train"], run.dist
    lr = lr_at(run.conf, epoch)
    for g in run.opt.param_groups:
        g["lr"] = lr
    sampler = distributed.DistributedBatchSampler(len(data), int(t["batch_size"]), int(t["seed"]), dist,
                                                  int(t["max_steps_per_epoch"]))
    sums = np.zeros(len(LOSS_KEYS))
    bar = tqdm(sampler.epoch(epoch), desc=f"epoch {epoch}", disable=not (t["progress"] and dist.is_main),
               leave=False)
    for idx, n_global in bar:
        losses = _train_step(run, [data.get(int(i), epoch) for i in idx], n_global)
        sums += [float(losses[k].detach()) for k in LOSS_KEYS]
        bar.set_postfix(loss=f"{float(losses['total'].detach()):.3f}")
    # each process's losses carry a factor world_size / global batch: their sum over processes / world
    # size is the global batch mean
    sums = distributed.sum_over_ranks(sums, dist, run.device) / dist.world_size
    return {"epoch": epoch, "lr": lr, **{f"train_{k}": float(v) / max(len(sampler), 1) for k, v in zip(LOSS_KEYS, sums)}}


def _train_step(run: _Run, items: list, n_global: int) -> dict:
    """Forward, loss (normalised by the global batch), backward and optimiser step on one batch share."""
    import torch

    from .glue_data import collate

    t, dist = run.conf["train"], run.dist
    batch = collate(items, run.device)
    norm = dist.world_size / n_global if dist.active else None
    with torch.autocast("cuda", dtype=torch.float16, enabled=run.use_amp):
        losses = compute_loss(run.step_module(batch), batch, run.conf, norm=norm, world_size=dist.world_size)
    run.opt.zero_grad(set_to_none=True)
    run.scaler.scale(losses["total"]).backward()
    if float(t["grad_clip"]) > 0:
        run.scaler.unscale_(run.opt)
        torch.nn.utils.clip_grad_norm_(run.model.parameters(), float(t["grad_clip"]))
    run.scaler.step(run.opt)
    run.scaler.update()
    return losses


def _finish_epoch(run: _Run, datasets: tuple, row: dict, rows: list, best, out: Path):
    """Rank 0: validate, log, write last/best checkpoints, curves and resume.pt; returns the best value."""
    t = run.conf["train"]
    _, val_data, pose_val = datasets
    row.update(validate(run.model, val_data, run.conf, run.device, pose=val_data is pose_val))
    if pose_val is not None and pose_val is not val_data:
        pv = validate(run.model, pose_val, run.conf, run.device, pose=True)
        row.update({k if k.startswith("pose_auc") else f"pose_{k}": v for k, v in pv.items()})
    row["time_s"] = time.time() - run.t0
    rows.append(row)
    logger.info("epoch %d: %s", row["epoch"], ", ".join(f"{k}={v:.4g}" for k, v in row.items()
                                                        if isinstance(v, float)))
    info = {"name": t["name"], "config": _json_safe(run.conf), "run_hash": run.run_hash, "init": run.provenance,
            "extractor_hash": run.extractor.hash, "epoch": row["epoch"], "metrics": _json_safe(row),
            "processes": run.dist.world_size}
    save_checkpoint(out / "last.pt", run.model, run.extractor, t["matcher"], run.matcher_conf, info)
    value = row.get(t["best_metric"])
    if value is None:
        raise ConfigError(f"train.best_metric {t['best_metric']!r} is not a curve column; "
                          f"available: {', '.join(row)}")
    sign = 1.0 if t["best_mode"] == "min" else -1.0
    if best is None or (np.isfinite(value) and (not np.isfinite(best) or sign * value < sign * best)):
        best = float(value)
        save_checkpoint(out / "best.pt", run.model, run.extractor, t["matcher"], run.matcher_conf, info)
    _write_curves_and_resume(run, rows, best, out)
    return best


def _write_curves_and_resume(run: _Run, rows: list, best, out: Path) -> None:
    import pandas as pd
    import torch

    df = pd.DataFrame(rows)
    df.to_csv(out / "curves.csv", index=False)
    df.to_parquet(out / "curves.parquet", index=False)
    tmp = out / "resume.pt.tmp"
    torch.save({"format": RESUME_FORMAT, "run_hash": run.run_hash, "epoch": rows[-1]["epoch"], "rows": rows,
                "best": best, "model": run.model.state_dict(), "optimizer": run.opt.state_dict(),
                "scaler": run.scaler.state_dict()}, tmp)
    tmp.replace(out / "resume.pt")


def _time_is_up(run: _Run, epoch: int) -> bool:
    limit = float(run.conf["train"]["time_limit_s"])
    if limit > 0 and time.time() - run.t0 > limit:
        logger.info("time limit %.0f s reached after epoch %d", limit, epoch)
        return True
    return False


def _prepare(data, what: str, progress: bool) -> None:
    """Fill the feature cache of fixed data before training starts (resumable: done items are skipped).

    Keeps extraction out of the epoch timings and out of ``time_limit_s``.
    """
    from tqdm import tqdm

    if data is None or getattr(data, "cache", None) is None:
        return
    for i in tqdm(range(len(data)), desc=f"features ({what})", disable=not progress, leave=False):
        data.get(i)


def _run_scratch_pretraining(conf: dict, out: Path, resume: bool) -> dict:
    """First stage of init = "scratch": homography pre-training from random weights."""
    t = conf["train"]
    if not t["scratch_config"]:
        raise ConfigError("train.init = 'scratch' needs train.scratch_config (a homography pre-training config)")
    pre = load_config(t["scratch_config"])
    if pre["train"]["init"] not in ("random",) or pre["data"]["kind"] != "homography":
        raise ConfigError(f"{t['scratch_config']}: the scratch pre-training must be homography data from "
                          f"init = 'random'")
    for key in ("device", "matcher", "seed", "weights_dir", "progress", "num_threads"):
        pre["train"][key] = t[key]
    pre["extractor"], pre["lightglue"], pre["superglue"] = conf["extractor"], conf["lightglue"], conf["superglue"]
    stage = out / "pretrain"
    if not (stage / "best.pt").exists() or resume:
        if (stage / "resume.pt").exists() and not resume:
            raise CacheExistsError(f"{stage} holds a pre-training run; pass --resume")
        logger.info("scratch: homography pre-training into %s", stage)
        train(pre, stage, resume=resume)
    conf = copy.deepcopy(conf)
    conf["train"]["init"] = "checkpoint"
    conf["train"]["init_checkpoint"] = str(stage / "best.pt")
    return conf


def main(args) -> int:
    """Entry point of ``forestbench train forestglue`` (args: config, set, out, resume, overwrite, device, init).

    Under ``torchrun`` each process joins the process group first; only rank 0 prints.
    """
    from . import distributed

    overrides = parse_set_args(getattr(args, "set", None))
    conf = load_config(args.config, overrides)
    if getattr(args, "device", None):
        conf["train"]["device"] = args.device
    if getattr(args, "init", None):  # argparse offers only valid values of train.init
        conf["train"]["init"] = args.init
    out = args.out or conf["train"]["out"]
    resume, overwrite = bool(getattr(args, "resume", False)), bool(getattr(args, "overwrite", False))
    if resume and overwrite:
        raise ConfigError("--resume continues the run in --out and --overwrite replaces it: give one of them")
    dist = distributed.init_from_env(conf["train"]["device"])
    try:
        res = train(conf, out, resume=resume, overwrite=overwrite)
    finally:
        distributed.shutdown()
    if dist.is_main and not res["last"].exists():  # train.epochs = 0: only the feature caches were filled
        print(f"no epoch trained, no checkpoint written (train.epochs = {conf['train']['epochs']}); "
              f"feature caches are filled")
    elif dist.is_main:
        print(f"best checkpoint: {res['best']} ({conf['train']['best_metric']}={res['best_value']})")
        print(f"last checkpoint: {res['last']}")
    return 0
