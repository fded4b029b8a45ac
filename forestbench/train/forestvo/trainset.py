"""ForestVO's training data: the sources, the trainset builder and the (train, val) split.

Data sources (``data.source``):

* ``"synthetic"``: synthetic correspondences (``loaders/synthetic_matches.py``), exact and fast;
  sample k of a split depends only on (seed, k), so a resumed run sees the same data.
* ``"trajectories"``: TartanAir-layout trajectory folders (real or synthetic forests) under
  ``data.roots``; a registry matcher (default: the paper's ``superpoint-lightglue``) is run on
  consecutive frames, each frame's features extracted once, and the matched coordinates
  ``(N, 4) = (x0, y0, x1, y1)`` plus the GT relative pose ``inv(T_i) @ T_{i+1}`` (NED) are
  stored in an HDF5 cache (an ``ItemStore`` of kind ``vo_trainset``, one item per trajectory
  under ``/trajectories``) named by the hash of its build config. The build is resumable: each
  trajectory is written completely, then flagged done.
* ``"trainset"``: an existing ``vo_trainset`` file (``data.trainset``).

A sample is ``(coords (N, 4) float32 pixels, T_rel (4, 4) NED)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from forestbench.baselines import get_baseline
from forestbench.core.cache import ItemStore, config_hash
from forestbench.core.conventions import inv_T
from forestbench.core.errors import ConfigError, InputError
from forestbench.core.types import View
from forestbench.loaders.frames import read_image
from forestbench.loaders.sequence import synthetic_K
from forestbench.loaders.synthetic_matches import synthetic_samples
from forestbench.loaders.tartanair import find_trajectories, read_trajectory, scene_matches, trajectory_name
from forestbench.protocols import get_protocol

TRAINSET_KIND = "vo_trainset"
TRAINSET_SCHEMA = 1
#: What the refusal of a training set of another config or schema tells the user.
REFUSED = "delete it or choose another path"


def targets(T_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_rel (4, 4) -> translation (3,), r6d (6,) = (first column, second column) of R."""
    R = T_rel[:3, :3]
    return T_rel[:3, 3].astype(np.float32), np.concatenate([R[:, 0], R[:, 1]]).astype(np.float32)


# -- training-set builder (HDF5, resumable) ---------------------------------------------------
def trainset_config(traj_dirs: Sequence[str | Path], matcher: str, matcher_conf: dict, camera: str) -> dict:
    return {
        "trajectories": [str(Path(p).resolve()) for p in traj_dirs],
        "matcher": matcher,
        "matcher_conf": matcher_conf,
        "camera": camera,
    }


def trainset_path(cache_dir: str | Path, conf: dict) -> Path:
    return Path(cache_dir) / f"vo_trainset-{config_hash(conf)}.h5"


def build_trainset(
    traj_dirs: Sequence[str | Path],
    out_path: str | Path | None = None,
    *,
    matcher: str = "superpoint-lightglue",
    matcher_conf: dict | None = None,
    camera: str = "left",
    cache_dir: str | Path | None = None,
    matcher_obj=None,
    progress: bool = True,
) -> Path:
    """Match consecutive frames of each trajectory and store coords + GT relative poses.

    ``out_path`` defaults to ``<cache_dir>/vo_trainset-<config_hash>.h5``. An existing file
    with the same config is resumed (finished trajectories are skipped); one with another
    config is refused. ``matcher_obj`` passes a built matcher (tests); its name must still
    be given as ``matcher`` because it enters the config hash.
    """
    matcher_conf = dict(matcher_conf or {})
    conf = trainset_config(traj_dirs, matcher, matcher_conf, camera)
    if out_path is None:
        if cache_dir is None:
            raise ConfigError("build_trainset: give out_path or cache_dir")
        out_path = trainset_path(cache_dir, conf)
    out_path, net = Path(out_path), matcher_obj
    store = ItemStore.open(
        out_path, TRAINSET_KIND, TRAINSET_SCHEMA, conf, group="trajectories", remedy=REFUSED
    )
    with store:
        for k, d in enumerate(
            tqdm(conf["trajectories"], desc="vo trainset", unit="traj", disable=not progress)
        ):
            key = f"{k:05d}"
            if store.is_done(key):
                continue
            if net is None:
                net = get_baseline(matcher, **matcher_conf)
            traj = read_trajectory(d, camera=camera, K=synthetic_K(d))
            coords, T_rel = _match_trajectory(traj, net, progress)
            g = store.new_group(key)  # replaces an unfinished write of an interrupted build
            offsets = np.concatenate([[0], np.cumsum([len(c) for c in coords])]).astype(np.int64)
            flat = np.concatenate(coords, axis=0) if coords else np.zeros((0, 4), np.float32)
            g.create_dataset("coords", data=flat.astype(np.float32), compression="gzip")
            g.create_dataset("offsets", data=offsets)
            g.create_dataset("T_rel_ned", data=np.asarray(T_rel, dtype=np.float64).reshape(-1, 4, 4))
            store.finish(g, path=str(d), name=Path(d).name)  # done: the trajectory is whole
    return out_path


def _match_trajectory(traj, net, progress: bool):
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
    out = []
    with ItemStore.read(path, TRAINSET_KIND, TRAINSET_SCHEMA, group="trajectories") as store:
        for key in sorted(store.done_keys()):
            g = store.items[key]
            flat, off = g["coords"][()], g["offsets"][()]
            out.append(
                {
                    "name": str(g.attrs["name"]),
                    "path": str(g.attrs["path"]),
                    "coords": [flat[off[k] : off[k + 1]] for k in range(len(off) - 1)],
                    "T_rel": g["T_rel_ned"][()],
                }
            )
    return out


# -- datasets ---------------------------------------------------------------------------------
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


def _excluded(path: Path, d: dict) -> bool:
    """Whether a trajectory folder is one of data.exclude_protocols' trajectories (by its "ENV/Level/Pxxx"
    name, the level's case ignored as TartanAir's downloads differ) or contains a data.exclude_scenes
    substring."""
    name = trajectory_name(path)
    for protocol in d["exclude_protocols"]:
        if any(scene_matches(name, t) for t in get_protocol(protocol).trajectories):
            return True
    return any(x in str(path) for x in d["exclude_scenes"])


def make_datasets(
    conf: dict, out_dir: Path, progress: bool = True, *, build: bool = True
) -> tuple[list, list]:
    """(train, val) lists of (coords (N, 4) f32, T_rel (4, 4)) for the configured source.

    ``build=False`` only reads a trainset that an earlier call built (the other processes of a
    torchrun group read what rank 0 built; one process writes the file)."""
    d = conf["data"]
    src = d["source"]
    seed = int(conf["train"]["seed"])
    if src == "synthetic":
        s = d["synthetic"]
        return synthetic_samples(s["n_train"], seed, s), synthetic_samples(s["n_val"], seed + 1_000_003, s)
    if src == "trajectories":
        if not d["roots"]:
            raise ConfigError("data.source = 'trajectories' needs data.roots")
        dirs = [p for r in d["roots"] for p in find_trajectories(r, d["scenes"] or None)]
        dirs = [p for p in dirs if not _excluded(p, d)]
        if not dirs:
            raise InputError(
                f"no training trajectory left after data.exclude_protocols {d['exclude_protocols']} and "
                f"data.exclude_scenes {d['exclude_scenes']}",
                d["roots"][0],
            )
        cache_dir = d["cache_dir"] or out_dir / "cache"
        if build:
            path = build_trainset(
                dirs,
                matcher=d["matcher"],
                matcher_conf=d["matcher_conf"],
                camera=d["camera"],
                cache_dir=cache_dir,
                progress=progress,
            )
        else:
            path = trainset_path(
                cache_dir, trainset_config(dirs, d["matcher"], dict(d["matcher_conf"]), d["camera"])
            )
    elif src == "trainset":
        if not d["trainset"]:
            raise ConfigError("data.source = 'trainset' needs data.trainset (a vo_trainset .h5)")
        path = Path(d["trainset"])
    else:
        raise ConfigError(f"data.source must be synthetic, trajectories or trainset, got {src!r}")
    return _split_trajectories(read_trainset(path), d["val_scenes"], d["val_fraction"])
