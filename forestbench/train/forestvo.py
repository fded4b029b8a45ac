"""Training the ForestVO pose transformer: training-set builder and training loop.

Data sources (``data.source``):

* ``"synthetic"``: synthetic correspondences, exact and fast. Random 3D points in front
  of camera i, a smooth random motion to camera i+1 (mostly forward, small yaw/pitch/roll),
  both projected with TartanAir's intrinsics, pixel noise and a few outliers. Every
  sample is generated from ``seed`` and its index, so a resumed run sees the same data.
* ``"trajectories"``: TartanAir-layout trajectory folders (real or synthetic forests) under
  ``data.roots``; a registry matcher (default: the paper's ``superpoint-lightglue``) is run on
  consecutive frames, each frame's features extracted once, and the matched coordinates
  ``(N, 4) = (x0, y0, x1, y1)`` plus the GT relative pose ``inv(T_i) @ T_{i+1}`` (NED) are
  stored in an HDF5 cache (kind ``vo_trainset``) named by the hash of its build config.
  The build is resumable: each trajectory is written completely, then flagged done.
* ``"trainset"``: an existing ``vo_trainset`` file (``data.trainset``).

Loss (paper): ``MSE(t) + beta * MSE(r6d)``, beta = 100; Adam lr 1e-3, weight decay 1e-5,
batch 128 padded and masked, 28K steps. Checkpoints hold plain dicts and tensors only
(``weights_only=True``-loadable): model state, model conf, optimiser state, step, config
and RNG states, so ``--resume`` continues exactly where the run stopped. Under ``torchrun`` the
processes share each global batch (DDP, ``forestbench/train/distributed.py``); rank 0 validates
and writes the files.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..cache import atomic_path, canonical_json, check_header, config_hash, write_header
from ..conventions import C_NED2CV, inv_T
from ..errors import CacheExistsError, ConfigError, InputError
from ..registry import merge_config, parse_set_args

logger = logging.getLogger(__name__)

TRAINSET_KIND = "vo_trainset"
TRAINSET_SCHEMA = 1
CHECKPOINT_NAME = "last.pt"
BEST_NAME = "best.pt"

DEFAULT_CONFIG: dict = {
    "seed": 0,  # seeds data generation, batch sampling and initialisation
    "device": "cpu",  # "cpu" or "cuda[:N]"
    "out": "runs/forestvo",  # folder for checkpoints, config.json, log.jsonl
    "model": {},  # PoseTransformer conf overrides (empty: the paper's model)
    "data": {
        "source": "synthetic",  # "synthetic" | "trajectories" | "trainset"
        "trainset": None,  # path of a vo_trainset .h5 (source "trainset")
        "roots": [],  # TartanAir-layout dataset roots or trajectory folders (source "trajectories")
        "scenes": [],  # filter, e.g. ["seasonsforest", "gascola/Easy"] (empty: all)
        "exclude_scenes": [],  # trajectories never used (e.g. the paper's test sequences), path substrings
        "val_scenes": [],  # trajectories used for validation, path substrings (empty: last val_fraction)
        "val_fraction": 0.1,  # share of trajectories (or of pairs with one trajectory) held out
        "camera": "left",  # camera whose images are matched
        "matcher": "superpoint-lightglue",  # registry matcher for source "trajectories" (paper's)
        "matcher_conf": {},  # overrides for the matcher
        "cache_dir": None,  # where the trainset cache goes (default: <out>/cache)
        "max_matches": 512,  # tokens per pair at training time (random subset beyond that)
        "synthetic": {
            "n_train": 20000,  # training pairs
            "n_val": 1000,  # held-out pairs (another seed)
            "min_points": 64,  # 3D points per pair before visibility filtering
            "max_points": 256,
            "depth_range_m": [2.0, 40.0],  # depth of the points in camera i (log-uniform)
            "speed_range_m": [0.2, 1.2],  # forward step length per frame
            "lateral_std": 0.2,  # sideways/vertical step, as a fraction of the forward step
            "rot_std_deg": [1.0, 1.5, 3.0],  # roll, pitch, yaw std per frame (NED x, y, z)
            "pixel_noise_px": 0.5,  # Gaussian noise on matched pixels
            "outlier_ratio": 0.05,  # share of matches replaced by random pixels
            "K": [320.0, 320.0, 320.0, 240.0],  # fx fy cx cy (TartanAir)
            "image_size_wh": [640, 480],
        },
    },
    "train": {
        "steps": 28000,  # optimiser steps (paper: 28K)
        "batch_size": 128,  # pairs per step (paper: 128)
        "lr": 1e-3,  # Adam learning rate (paper)
        "weight_decay": 1e-5,  # Adam weight decay (paper)
        "beta": 100.0,  # weight of the rotation MSE (paper: 100)
        "grad_clip": None,  # max gradient norm; null: none (paper: none)
        "val_every": 1000,  # steps between validations
        "ckpt_every": 1000,  # steps between checkpoints (always one at the end)
        "val_batch_size": 256,
        "num_threads": None,  # torch CPU threads (null: torch's default)
        "progress": True,  # tqdm progress bar
    },
}

#: Keys that may change between a run and its --resume (everything else must match).
RESUMABLE_KEYS = (("train", "steps"), ("train", "progress"), ("train", "val_every"), ("train", "ckpt_every"),
                  ("device",), ("out",), ("train", "num_threads"))


# --------------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------------
def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """DEFAULT_CONFIG <- TOML file <- overrides; unknown keys raise ConfigError."""
    from ..config import read_toml

    conf = copy.deepcopy(DEFAULT_CONFIG)
    if path is not None:
        conf = _merge(conf, read_toml(path), f"config {path}")
    return _merge(conf, overrides or {}, "--set")


def _merge(base: dict, over: dict, what: str) -> dict:
    # "model" and "data.matcher_conf" are free-form here; PoseTransformer and the matcher check their keys.
    over = copy.deepcopy(over)
    model = over.pop("model", None)
    mconf = over.get("data", {}).pop("matcher_conf", None) if isinstance(over.get("data"), dict) else None
    out = merge_config(base, over, what)
    if model is not None:
        out["model"] = {**out["model"], **model}
    if mconf is not None:
        out["data"]["matcher_conf"] = {**out["data"]["matcher_conf"], **mconf}
    return out


# --------------------------------------------------------------------------------------------
# samples
# --------------------------------------------------------------------------------------------
def _rot_xyz(angles_rad: np.ndarray) -> np.ndarray:
    """Rotation from roll, pitch, yaw about x, y, z (applied z-y-x: R = Rz @ Ry @ Rx)."""
    r, p, y = angles_rad
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def synthetic_pair(rng: np.random.Generator, conf: dict) -> tuple[np.ndarray, np.ndarray]:
    """One synthetic sample: coords (M, 4) float32 pixels and T_rel (4, 4) NED (camera 1 in camera 0)."""
    fx, fy, cx, cy = conf["K"]
    w, h = conf["image_size_wh"]
    speed = rng.uniform(*conf["speed_range_m"])
    t_ned = np.array([speed, *(rng.normal(0.0, conf["lateral_std"] * speed, 2))])
    R_ned = _rot_xyz(np.radians(rng.normal(0.0, 1.0, 3) * np.asarray(conf["rot_std_deg"])))
    T_rel = np.eye(4)
    T_rel[:3, :3], T_rel[:3, 3] = R_ned, t_ned
    # Points live in camera 0's OpenCV frame; camera 1 is reached with inv(T_rel) in OpenCV axes.
    C = np.eye(4)
    C[:3, :3] = C_NED2CV
    T_0to1_cv = inv_T(C @ T_rel @ C.T)
    n = int(rng.integers(conf["min_points"], conf["max_points"] + 1))
    lo, hi = np.log(conf["depth_range_m"])
    z = np.exp(rng.uniform(lo, hi, n))
    uv0 = rng.uniform([0, 0], [w, h], (n, 2))
    X0 = np.stack([(uv0[:, 0] - cx) / fx * z, (uv0[:, 1] - cy) / fy * z, z], axis=1)
    X1 = X0 @ T_0to1_cv[:3, :3].T + T_0to1_cv[:3, 3]
    z1 = X1[:, 2]
    ok = z1 > 0.1
    uv1 = np.stack([fx * X1[:, 0] / np.where(ok, z1, 1) + cx, fy * X1[:, 1] / np.where(ok, z1, 1) + cy], axis=1)
    ok &= (uv1[:, 0] >= 0) & (uv1[:, 0] < w) & (uv1[:, 1] >= 0) & (uv1[:, 1] < h)
    uv0, uv1 = uv0[ok], uv1[ok]
    noise = conf["pixel_noise_px"]
    uv0 = uv0 + rng.normal(0, noise, uv0.shape)
    uv1 = uv1 + rng.normal(0, noise, uv1.shape)
    out = rng.random(len(uv1)) < conf["outlier_ratio"]
    uv1[out] = rng.uniform([0, 0], [w, h], (int(out.sum()), 2))
    return np.concatenate([uv0, uv1], axis=1).astype(np.float32), T_rel


def synthetic_samples(n: int, seed: int, conf: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` synthetic samples; sample k depends only on (seed, k)."""
    return [synthetic_pair(np.random.default_rng([seed, k]), conf) for k in range(n)]


def targets(T_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_rel (4, 4) -> translation (3,), r6d (6,) = (first column, second column) of R."""
    R = T_rel[:3, :3]
    return T_rel[:3, 3].astype(np.float32), np.concatenate([R[:, 0], R[:, 1]]).astype(np.float32)


# --------------------------------------------------------------------------------------------
# training-set builder (HDF5, resumable)
# --------------------------------------------------------------------------------------------
def trainset_config(traj_dirs: Sequence[str | Path], matcher: str, matcher_conf: dict, camera: str) -> dict:
    return {"trajectories": [str(Path(p).resolve()) for p in traj_dirs], "matcher": matcher,
            "matcher_conf": matcher_conf, "camera": camera}


def trainset_path(cache_dir: str | Path, conf: dict) -> Path:
    return Path(cache_dir) / f"vo_trainset-{config_hash(conf)}.h5"


def build_trainset(traj_dirs: Sequence[str | Path], out_path: str | Path | None = None, *,
                   matcher: str = "superpoint-lightglue", matcher_conf: dict | None = None,
                   camera: str = "left", cache_dir: str | Path | None = None, matcher_obj=None,
                   progress: bool = True) -> Path:
    """Match consecutive frames of each trajectory and store coords + GT relative poses.

    ``out_path`` defaults to ``<cache_dir>/vo_trainset-<config_hash>.h5``. An existing file
    with the same config is resumed (finished trajectories are skipped); one with another
    config is refused. ``matcher_obj`` passes a built matcher (tests); its name must still
    be given as ``matcher`` because it enters the config hash.
    """
    import h5py
    from tqdm import tqdm

    from forestbench.loaders.tartanair import read_trajectory
    from forestbench.loaders.sequence import synthetic_K

    matcher_conf = dict(matcher_conf or {})
    conf = trainset_config(traj_dirs, matcher, matcher_conf, camera)
    if out_path is None:
        if cache_dir is None:
            raise ConfigError("build_trainset: give out_path or cache_dir")
        out_path = trainset_path(cache_dir, conf)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if out_path.exists():
        with h5py.File(out_path, "r") as h5:
            old = check_header(h5, out_path, TRAINSET_KIND, TRAINSET_SCHEMA)
            if canonical_json(old) != canonical_json(conf):
                raise CacheExistsError(f"{out_path} was built with another config; delete it or choose "
                                       f"another path")
    else:
        with atomic_path(out_path) as tmp, h5py.File(tmp, "w") as h5:
            write_header(h5, TRAINSET_KIND, TRAINSET_SCHEMA, conf)
            h5.create_group("trajectories")
    net = matcher_obj
    with h5py.File(out_path, "a") as h5:
        grp = h5["trajectories"]
        for k, d in enumerate(tqdm(conf["trajectories"], desc="vo trainset", unit="traj", disable=not progress)):
            key = f"{k:05d}"
            if key in grp and grp[key].attrs.get("done", False):
                continue
            if net is None:
                from forestbench.baselines import get_baseline

                net = get_baseline(matcher, **matcher_conf)
            traj = read_trajectory(d, camera=camera, K=synthetic_K(d))
            coords, T_rel = _match_trajectory(traj, net, progress)
            if key in grp:
                del grp[key]  # an unfinished write from an interrupted build
            g = grp.create_group(key)
            offsets = np.concatenate([[0], np.cumsum([len(c) for c in coords])]).astype(np.int64)
            flat = np.concatenate(coords, axis=0) if coords else np.zeros((0, 4), np.float32)
            g.create_dataset("coords", data=flat.astype(np.float32), compression="gzip")
            g.create_dataset("offsets", data=offsets)
            g.create_dataset("T_rel_ned", data=np.asarray(T_rel, dtype=np.float64).reshape(-1, 4, 4))
            g.attrs["path"] = str(d)
            g.attrs["name"] = Path(d).name
            g.attrs["done"] = True
            h5.flush()
    return out_path


def _match_trajectory(traj, net, progress: bool):
    from tqdm import tqdm

    from forestbench.loaders.frames import read_image
    from forestbench.types import View

    coords, T_rel = [], []
    prev = None
    for i in tqdm(range(len(traj)), desc=traj.name, unit="frame", disable=not progress, leave=False):
        view = View(image=read_image(traj.image_paths[i]), K=traj.K, name=traj.frame_name(i))
        feat = net.extract(view) if net.kind != "dense" else view
        if i > 0:
            m = net.match_pair(prev, feat) if net.kind == "dense" else net.match(prev, feat)
            coords.append(np.concatenate([m.kpts0, m.kpts1], axis=1).astype(np.float32))
            T_rel.append(inv_T(traj.T_c2w_ned[i - 1]) @ traj.T_c2w_ned[i])
        prev = feat
    return coords, T_rel


def read_trainset(path: str | Path) -> list[dict]:
    """Per trajectory: {"name", "path", "coords": list of (N_i, 4) f32, "T_rel": (P, 4, 4)}."""
    import h5py

    out = []
    with h5py.File(path, "r") as h5:
        check_header(h5, path, TRAINSET_KIND, TRAINSET_SCHEMA)
        for key in sorted(h5["trajectories"]):
            g = h5["trajectories"][key]
            if not g.attrs.get("done", False):
                continue
            flat, off = g["coords"][()], g["offsets"][()]
            out.append({"name": str(g.attrs["name"]), "path": str(g.attrs["path"]),
                        "coords": [flat[off[k]:off[k + 1]] for k in range(len(off) - 1)],
                        "T_rel": g["T_rel_ned"][()]})
    return out


# --------------------------------------------------------------------------------------------
# datasets
# --------------------------------------------------------------------------------------------
def _split_trajectories(trajs: list[dict], val_names: Sequence[str], val_fraction: float):
    def flat(ts):
        return [(c, T) for t in ts for c, T in zip(t["coords"], t["T_rel"])]

    if val_names:
        val = [t for t in trajs if any(v in t["path"] for v in val_names)]
        train = [t for t in trajs if t not in val]
        if not val or not train:
            raise ConfigError(f"data.val_scenes {list(val_names)} leaves an empty training or validation set")
        return flat(train), flat(val)
    if len(trajs) >= 2:
        n_val = max(1, int(round(len(trajs) * val_fraction)))
        return flat(trajs[:-n_val]), flat(trajs[-n_val:])
    pairs = flat(trajs)
    n_val = max(1, int(round(len(pairs) * val_fraction)))
    if len(pairs) < 2:
        raise InputError("training set has fewer than 2 pairs")
    return pairs[:-n_val], pairs[-n_val:]


def make_datasets(conf: dict, out_dir: Path, progress: bool = True, *, build: bool = True) -> tuple[list, list]:
    """(train, val) lists of (coords (N, 4) f32, T_rel (4, 4)) for the configured source.

    ``build=False`` only reads a trainset that an earlier call built (the other processes of a
    torchrun group read what rank 0 built; one process writes the file)."""
    d = conf["data"]
    src = d["source"]
    if src == "synthetic":
        s = d["synthetic"]
        return (synthetic_samples(s["n_train"], conf["seed"], s),
                synthetic_samples(s["n_val"], conf["seed"] + 1_000_003, s))
    if src == "trajectories":
        from forestbench.loaders.tartanair import find_trajectories

        if not d["roots"]:
            raise ConfigError("data.source = 'trajectories' needs data.roots")
        dirs = [p for r in d["roots"] for p in find_trajectories(r, d["scenes"] or None)]
        dirs = [p for p in dirs if not any(x in str(p) for x in d["exclude_scenes"])]
        if not dirs:
            raise InputError(f"no training trajectory left after data.exclude_scenes {d['exclude_scenes']}",
                             d["roots"][0])
        cache_dir = d["cache_dir"] or out_dir / "cache"
        if build:
            path = build_trainset(dirs, matcher=d["matcher"], matcher_conf=d["matcher_conf"], camera=d["camera"],
                                  cache_dir=cache_dir, progress=progress)
        else:
            path = trainset_path(cache_dir, trainset_config(dirs, d["matcher"], dict(d["matcher_conf"]), d["camera"]))
    elif src == "trainset":
        if not d["trainset"]:
            raise ConfigError("data.source = 'trainset' needs data.trainset (a vo_trainset .h5)")
        path = Path(d["trainset"])
    else:
        raise ConfigError(f"data.source must be synthetic, trajectories or trainset, got {src!r}")
    return _split_trajectories(read_trainset(path), d["val_scenes"], d["val_fraction"])


# --------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------
def _batch(samples, idx, max_matches, gen):
    import torch

    from forestbench.baselines.forestvo import pad_batch

    cs, ts, rs = [], [], []
    for k in idx:
        c, T = samples[int(k)]
        if len(c) > max_matches:
            keep = torch.randperm(len(c), generator=gen)[:max_matches].sort().values.numpy()
            c = c[keep]
        t, r = targets(T)
        cs.append(c), ts.append(t), rs.append(r)
    coords, mask = pad_batch(cs)
    return coords, mask, torch.as_tensor(np.stack(ts)), torch.as_tensor(np.stack(rs))


def pose_loss(out: dict, t, r6d, beta: float):
    import torch.nn.functional as F

    lt = F.mse_loss(out["t"], t)
    lr = F.mse_loss(out["r6d"], r6d)
    return lt + beta * lr, lt, lr


def _angle_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    cos = (np.trace(np.swapaxes(R_pred, -1, -2) @ R_gt, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def evaluate_model(model, samples, beta: float, batch_size: int = 256, max_matches: int | None = None,
                   device: str = "cpu") -> dict:
    """Mean loss, translation error (m) and rotation error (deg) of ``model`` on ``samples``."""
    import torch

    from forestbench.baselines.forestvo import pad_batch

    model.eval()
    tot, n, t_err, r_err = 0.0, 0, [], []
    with torch.no_grad():
        for s in range(0, len(samples), batch_size):
            chunk = samples[s:s + batch_size]
            coords, mask = pad_batch([c if max_matches is None else c[:max_matches] for c, _ in chunk])
            tg = [targets(T) for _, T in chunk]
            t = torch.as_tensor(np.stack([a for a, _ in tg])).to(device)
            r = torch.as_tensor(np.stack([b for _, b in tg])).to(device)
            out = model(coords.to(device), mask.to(device))
            loss, _, _ = pose_loss(out, t, r, beta)
            tot += float(loss) * len(chunk)
            n += len(chunk)
            T_gt = np.stack([T for _, T in chunk])
            t_err.append(np.linalg.norm(out["t"].cpu().double().numpy() - T_gt[:, :3, 3], axis=1))
            r_err.append(_angle_deg(out["R"].cpu().double().numpy(), T_gt[:, :3, :3]))
    return {"loss": tot / max(n, 1), "t_err_m": float(np.mean(np.concatenate(t_err))),
            "R_err_deg": float(np.mean(np.concatenate(r_err)))}


def constant_motion_errors(train, val) -> dict:
    """Errors of predicting the mean training motion for every held-out pair (the bar to beat)."""
    import torch

    from forestbench.baselines.forestvo import rotation_6d_to_matrix

    ts, rs = zip(*[targets(T) for _, T in train])
    t_mean = np.mean(ts, axis=0).astype(np.float64)
    R_mean = rotation_6d_to_matrix(torch.as_tensor(np.mean(rs, axis=0))).double().numpy()
    T_gt = np.stack([T for _, T in val])
    return {"t_err_m": float(np.mean(np.linalg.norm(T_gt[:, :3, 3] - t_mean, axis=1))),
            "R_err_deg": float(np.mean(_angle_deg(np.broadcast_to(R_mean, T_gt[:, :3, :3].shape), T_gt[:, :3, :3])))}


def _rng_state(gen) -> dict:
    import torch

    st = {"torch": torch.get_rng_state(), "sampler": gen.get_state()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict, gen) -> None:
    import torch

    torch.set_rng_state(st["torch"])
    gen.set_state(st["sampler"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def _save(path: Path, payload: dict) -> None:
    import torch

    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def _strip_resumable(conf: dict) -> dict:
    c = copy.deepcopy(conf)
    for keys in RESUMABLE_KEYS:
        node = c
        for k in keys[:-1]:
            node = node.get(k, {})
        node.pop(keys[-1], None)
    return c


@dataclass
class _VORun:
    """One training process's state: model, optimiser, sampler generator, progress."""

    conf: dict
    dist: object  # distributed.Dist
    device: str
    model: object  # the PoseTransformer (what checkpoints store)
    opt: object
    gen: object  # torch.Generator drawing batches and match subsets (the same on every rank)
    step: int = 0
    history: list = field(default_factory=list)
    best: float = math.inf
    ddp: object = None  # the model in DistributedDataParallel when multi-process, else the model


def train(conf: dict, out_dir: str | Path | None = None, resume: bool = False, device: str | None = None,
          data: tuple[list, list] | None = None) -> dict:
    """Train a PoseTransformer; returns the final metrics dict (also written to final_metrics.json).

    ``data`` passes (train, val) sample lists directly (tests, benchmarks). Under torchrun every
    process calls it; rank 0 validates and writes every file.
    """
    from . import distributed

    conf, out_dir = _run_config(conf, out_dir, device)
    dist = distributed.current()
    ckpt_path = out_dir / CHECKPOINT_NAME
    if ckpt_path.exists() and not resume:
        raise CacheExistsError(f"{ckpt_path} exists; pass --resume to continue it or choose another --out")
    if resume and not ckpt_path.exists():
        raise InputError("--resume given but there is no checkpoint to resume", ckpt_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = _build_vo_run(conf, dist)
    if data is None:  # rank 0 builds (and caches) the samples, then the others read them
        if dist.is_main:
            data = make_datasets(conf, out_dir, conf["train"]["progress"])
        distributed.barrier(dist)
        if not dist.is_main:
            data = make_datasets(conf, out_dir, False, build=False)
    train_set, val_set = data
    if not train_set or not val_set:
        raise InputError(f"empty training ({len(train_set)}) or validation ({len(val_set)}) set")
    if resume:
        _load_vo_checkpoint(run, ckpt_path)
    run.ddp = distributed.wrap(run.model, dist, run.device)
    if dist.is_main:
        with open(out_dir / "config.json", "w") as f:
            json.dump(conf, f, indent=2)
    logger.info("PoseTransformer with %d parameters; %d training / %d validation pairs, %d process(es)",
                _n_parameters(run.model), len(train_set), len(val_set), dist.world_size)
    _train_steps(run, train_set, val_set, out_dir)
    return _final_metrics(run, train_set, val_set, out_dir)


def _run_config(conf: dict, out_dir, device) -> tuple[dict, Path]:
    conf = copy.deepcopy(conf)
    out_dir = Path(out_dir or conf["out"])
    conf["out"] = str(out_dir)
    if device:
        conf["device"] = device
    return conf, out_dir


def _n_parameters(model) -> int:
    from forestbench.baselines.forestvo import count_parameters

    return count_parameters(model)


def _build_vo_run(conf: dict, dist) -> _VORun:
    import torch

    from forestbench.baselines.forestvo import PoseTransformer

    from . import distributed

    tc = conf["train"]
    distributed.check_batch_size(tc["batch_size"], dist, "train.batch_size")
    if tc["num_threads"]:
        torch.set_num_threads(int(tc["num_threads"]))
    device = dist.device(conf["device"])
    torch.manual_seed(conf["seed"])
    gen = torch.Generator().manual_seed(conf["seed"])
    model = PoseTransformer(conf["model"]).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tc["lr"], weight_decay=tc["weight_decay"])
    return _VORun(conf, dist, device, model, opt, gen)


def _load_vo_checkpoint(run: _VORun, ckpt_path: Path) -> None:
    from forestbench.baselines.weights import safe_torch_load

    ck = safe_torch_load(ckpt_path, map_location=run.device)
    if canonical_json(_strip_resumable(ck["config"])) != canonical_json(_strip_resumable(run.conf)):
        raise ConfigError(f"{ckpt_path}: the checkpoint was trained with another config; only "
                          f"{', '.join('.'.join(k) for k in RESUMABLE_KEYS)} may change on --resume")
    run.model.load_state_dict(ck["model"])
    run.opt.load_state_dict(ck["optimizer"])
    run.step, run.history, run.best = int(ck["step"]), list(ck["history"]), float(ck["best_val_loss"])
    _set_rng_state(ck["rng"], run.gen)
    logger.info("resumed %s at step %d", ckpt_path, run.step)


def _save_vo_checkpoint(run: _VORun, path: Path) -> None:
    _save(path, {"model": run.model.state_dict(), "model_conf": run.model.conf, "optimizer": run.opt.state_dict(),
                 "step": run.step, "config": run.conf, "rng": _rng_state(run.gen), "history": run.history,
                 "best_val_loss": run.best, "n_parameters": _n_parameters(run.model)})


def _train_steps(run: _VORun, train_set, val_set, out_dir: Path) -> None:
    """Optimiser steps up to train.steps, validating and checkpointing (rank 0) on schedule."""
    from tqdm import tqdm

    tc = run.conf["train"]
    bar = tqdm(total=tc["steps"], initial=run.step, desc="train forestvo", unit="step",
               disable=not (tc["progress"] and run.dist.is_main))
    running = []
    while run.step < tc["steps"]:
        running.append(_vo_step(run, train_set))
        bar.update(1)
        if run.step % tc["val_every"] == 0 or run.step == tc["steps"]:
            val_loss = _validate_and_log(run, val_set, running, out_dir)
            running = []
            bar.set_postfix(val_loss=f"{val_loss:.4g}")
        if (run.step % tc["ckpt_every"] == 0 or run.step == tc["steps"]) and run.dist.is_main:
            _save_vo_checkpoint(run, out_dir / CHECKPOINT_NAME)
    bar.close()


def _vo_step(run: _VORun, train_set) -> float:
    """One optimiser step on this process's share of a global batch; its loss (the share's mean)."""
    import torch

    tc, dist = run.conf["train"], run.dist
    run.model.train()
    # every rank draws the same global batch (same generator), then keeps its share of it
    idx = torch.randint(0, len(train_set), (tc["batch_size"],), generator=run.gen)
    coords, mask, t, r = (x[dist.rank::dist.world_size]
                          for x in _batch(train_set, idx, run.conf["data"]["max_matches"], run.gen))
    out = run.ddp(coords.to(run.device), mask.to(run.device))
    loss, _, _ = pose_loss(out, t.to(run.device), r.to(run.device), tc["beta"])
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    if tc["grad_clip"]:
        torch.nn.utils.clip_grad_norm_(run.model.parameters(), tc["grad_clip"])
    run.opt.step()
    run.step += 1
    return float(loss.detach())


def _validate_and_log(run: _VORun, val_set, running: list, out_dir: Path) -> float:
    """Mean training loss over all ranks since the last validation; rank 0 validates, logs, keeps best.pt."""
    from . import distributed

    tc, dist = run.conf["train"], run.dist
    train_loss = float(distributed.sum_over_ranks([np.mean(running)], dist, run.device)[0]) / dist.world_size
    val_loss = math.nan
    if dist.is_main:
        ev = evaluate_model(run.model, val_set, tc["beta"], tc["val_batch_size"], run.conf["data"]["max_matches"],
                            run.device)
        rec = {"step": run.step, "train_loss": train_loss, "val_loss": ev["loss"], "val_t_err_m": ev["t_err_m"],
               "val_R_err_deg": ev["R_err_deg"]}
        run.history.append(rec)
        with open(out_dir / "log.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        val_loss = ev["loss"]
        if ev["loss"] < run.best:
            run.best = ev["loss"]
            _save_vo_checkpoint(run, out_dir / BEST_NAME)
    return val_loss


def _final_metrics(run: _VORun, train_set, val_set, out_dir: Path) -> dict:
    """The held-out result, computed and written by rank 0 ({} in the other processes)."""
    if not run.dist.is_main:
        return {}
    tc = run.conf["train"]
    final = evaluate_model(run.model, val_set, tc["beta"], tc["val_batch_size"], run.conf["data"]["max_matches"],
                           run.device)
    result = {"step": run.step, "val": final, "constant_motion": constant_motion_errors(train_set, val_set),
              "history": run.history, "checkpoint": str(out_dir / CHECKPOINT_NAME),
              "n_parameters": _n_parameters(run.model), "processes": run.dist.world_size}
    with open(out_dir / "final_metrics.json", "w") as f:
        json.dump(result, f, indent=2)
    return result


# --------------------------------------------------------------------------------------------
# CLI entry point (forestbench train forestvo)
# --------------------------------------------------------------------------------------------
def main(args) -> int:
    """``forestbench train forestvo --config C [--set k=v] [--out D] [--resume] [--device D]``.

    Under ``torchrun`` each process joins the process group first; only rank 0 prints.
    """
    from . import distributed

    conf = load_config(args.config, parse_set_args(getattr(args, "set", None)))
    t0 = time.perf_counter()
    dist = distributed.init_from_env(getattr(args, "device", None) or conf["device"])
    try:
        res = train(conf, out_dir=getattr(args, "out", None), resume=bool(getattr(args, "resume", False)),
                    device=getattr(args, "device", None))
    finally:
        distributed.shutdown()
    if not dist.is_main:
        return 0
    v, c = res["val"], res["constant_motion"]
    print(f"trained {res['step']} steps in {time.perf_counter() - t0:.1f} s; checkpoint {res['checkpoint']}")
    print(f"held-out pairs: translation error {v['t_err_m']:.4f} m, rotation error {v['R_err_deg']:.3f} deg "
          f"(constant-motion predictor: {c['t_err_m']:.4f} m, {c['R_err_deg']:.3f} deg)")
    return 0
