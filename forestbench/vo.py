"""Visual odometry runs: read a sequence, match consecutive frames, chain relative poses, write files.

Everything is in TartanAir's NED axes (x forward, y right, z down), camera-to-world,
because the TartanAir evaluator applies no axis change: a relative pose ``T_rel =
inv(T_c2w_i) @ T_c2w_{i+1}`` (camera i+1 seen from camera i) is chained as
``T_c2w_{i+1} = T_c2w_i @ T_rel`` from the first ground-truth pose.

Two methods:

* ``forestvo``: the registry baseline (matcher + pose transformer, baselines/forestvo.py).
* ``geometric``: the classical reference. PoseLib LO-RANSAC essential matrix per pair
  (PINHOLE cameras, pixel threshold); its OpenCV-axes pose is converted to NED. A
  monocular essential matrix has no scale, so **each step's translation is scaled to the
  ground-truth step norm** (the usual monocular protocol; it uses ground truth).

Each frame's features are extracted once and serve pairs (i-1, i) and (i, i+1). Per-frame
times are recorded; frames/s counts extraction + matching + pose, not image reading.
Heavy libraries (poselib, evo, matplotlib, the baselines) are imported inside functions.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .conventions import T_to_pose7, cv_to_ned, inv_T, pose7_to_T, tartanair_K
from .errors import ConfigError, InputError
from .types import Matches, View

logger = logging.getLogger(__name__)

#: Frame rate assumed for TUM timestamps (TartanAir v1 has none).
DEFAULT_RATE_HZ = 10.0


# --------------------------------------------------------------------------------------------
# sequences
# --------------------------------------------------------------------------------------------
@dataclass
class VOSequence:
    """One camera's frames of a trajectory folder: image paths, GT poses (NED) or None, K."""

    name: str
    image_paths: list
    T_c2w_ned: np.ndarray | None
    K: np.ndarray

    def __len__(self) -> int:
        return len(self.image_paths)


def synthetic_K(seq_dir: str | Path) -> np.ndarray | None:
    """K of a synthetic-forest trajectory (from its synth.json), None for other folders."""
    meta = Path(seq_dir) / "synth.json"
    if not meta.is_file():
        return None
    try:
        return np.asarray(json.loads(meta.read_text())["K"], dtype=np.float64).reshape(3, 3)
    except (KeyError, ValueError) as exc:
        raise InputError(f"cannot read K: {exc}", meta) from None


def read_sequence(seq_dir: str | Path, camera: str = "left", max_frames: int | None = None) -> VOSequence:
    """Read a TartanAir-layout trajectory folder (``image_left/``, ``pose_left.txt``).

    Uses forestbench.loaders.tartanair.read_trajectory when it is available, else reads
    the layout directly. ``max_frames`` keeps the first frames only.
    """
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        raise InputError("sequence folder not found", seq_dir)
    try:
        from forestbench.loaders.tartanair import read_trajectory
    except ImportError:
        read_trajectory = None
    if read_trajectory is not None:
        traj = read_trajectory(seq_dir, camera=camera, K=synthetic_K(seq_dir))
        paths = [Path(p) for p in traj.image_paths]
        T = None if getattr(traj, "T_c2w_ned", None) is None else np.asarray(traj.T_c2w_ned, dtype=np.float64)
        K = np.asarray(traj.K, dtype=np.float64)
        name = traj.name
    else:
        paths = sorted((seq_dir / f"image_{camera}").glob(f"*_{camera}.png"))
        if not paths:
            raise InputError(f"no image_{camera}/*_{camera}.png images", seq_dir)
        pose_file = seq_dir / f"pose_{camera}.txt"
        T = None
        if pose_file.is_file():
            from .metrics.trajectory import read_pose_file

            T = pose7_to_T(read_pose_file(pose_file))
            if len(T) != len(paths):
                raise InputError(f"{len(T)} poses for {len(paths)} images in {seq_dir / f'image_{camera}'}",
                                 pose_file)
        K = synthetic_K(seq_dir)
        K = tartanair_K() if K is None else K
        name = seq_dir.name
    if max_frames:
        paths = paths[:max_frames]
        T = None if T is None else T[:max_frames]
    return VOSequence(name, paths, T, K)


class LazyViews:
    """Views of a VOSequence, each image read from disk when indexed (RGB uint8)."""

    def __init__(self, seq: VOSequence):
        self.seq = seq

    def __len__(self) -> int:
        return len(self.seq)

    def __getitem__(self, i: int) -> View:
        from forestbench.loaders.tartanair import read_image

        return View(image=read_image(self.seq.image_paths[i]), K=self.seq.K, name=f"{self.seq.name}/{i:06d}")


def views_and_start(sequence, T0_c2w_ned: np.ndarray | None = None):
    """(views, T0): a folder gives lazy views and its first GT pose; a list of Views gives itself."""
    if isinstance(sequence, (str, Path)):
        seq = read_sequence(sequence)
        views = LazyViews(seq)
        if T0_c2w_ned is None and seq.T_c2w_ned is not None:
            T0_c2w_ned = seq.T_c2w_ned[0]
    else:
        views = sequence
    return views, (np.eye(4) if T0_c2w_ned is None else np.asarray(T0_c2w_ned, dtype=np.float64))


# --------------------------------------------------------------------------------------------
# tracking loop
# --------------------------------------------------------------------------------------------
@dataclass
class VOTimings:
    """Per-frame times in milliseconds. Pair arrays have N-1 entries (pair i = frames i, i+1)."""

    load_ms: np.ndarray
    extract_ms: np.ndarray  # (N,) zeros for dense matchers
    match_ms: np.ndarray  # (N-1,)
    pose_ms: np.ndarray  # (N-1,)
    n_matches: np.ndarray  # (N-1,)
    n_fallback: int = 0  # pairs where the estimator failed and the previous motion was reused
    meta: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return len(self.extract_ms)

    @property
    def compute_s(self) -> float:
        return float(self.extract_ms.sum() + self.match_ms.sum() + self.pose_ms.sum()) / 1e3

    @property
    def fps(self) -> float:
        """Frames per second of extraction + matching + pose (image reading excluded)."""
        return self.frames / self.compute_s if self.compute_s > 0 else float("inf")

    def stage_shares(self) -> dict:
        tot = {"load": self.load_ms.sum(), "extract": self.extract_ms.sum(), "match": self.match_ms.sum(),
               "pose": self.pose_ms.sum()}
        s = sum(tot.values()) or 1.0
        return {k: float(v / s) for k, v in tot.items()}

    def to_dict(self) -> dict:
        return {"frames": self.frames, "fps": self.fps, "compute_s": self.compute_s,
                "n_fallback": self.n_fallback, "stage_shares": self.stage_shares(), **self.meta,
                "load_ms": self.load_ms.tolist(), "extract_ms": self.extract_ms.tolist(),
                "match_ms": self.match_ms.tolist(), "pose_ms": self.pose_ms.tolist(),
                "n_matches": self.n_matches.tolist()}


#: estimate(matches, pair_index) -> (T_rel_ned (4,4) or None when it failed, pose_ms)
Estimator = Callable[[Matches, int], tuple]


def track(views: Sequence[View], matcher, estimate: Estimator, T0_c2w_ned: np.ndarray,
          progress: bool = True) -> tuple[np.ndarray, VOTimings]:
    """Chain relative poses over consecutive frames; features are extracted once per frame.

    A failed estimate (None) reuses the previous relative pose (identity for the first pair).
    Returns (T_c2w_ned (N, 4, 4), VOTimings).
    """
    from tqdm import tqdm

    n = len(views)
    if n < 2:
        raise InputError(f"a VO run needs at least 2 frames, got {n}")
    dense = getattr(matcher, "kind", "sparse") == "dense"
    T = np.zeros((n, 4, 4))
    T[0] = T0_c2w_ned
    load_ms, extract_ms = np.zeros(n), np.zeros(n)
    match_ms, pose_ms, n_matches = np.zeros(n - 1), np.zeros(n - 1), np.zeros(n - 1, dtype=np.int64)
    prev_view = prev_feat = None
    T_rel_prev = np.eye(4)
    n_fallback = 0
    for i in tqdm(range(n), desc="vo", unit="frame", disable=not progress, leave=False):
        t = time.perf_counter()
        view = views[i]
        load_ms[i] = (time.perf_counter() - t) * 1e3
        feat = None
        if not dense:
            t = time.perf_counter()
            feat = matcher.extract(view)
            matcher.synchronize()
            extract_ms[i] = (time.perf_counter() - t) * 1e3
        if i > 0:
            t = time.perf_counter()
            m = matcher.match_pair(prev_view, view) if dense else matcher.match(prev_feat, feat)
            matcher.synchronize()
            match_ms[i - 1] = (time.perf_counter() - t) * 1e3
            n_matches[i - 1] = len(m)
            T_rel, pose_ms[i - 1] = estimate(m, i - 1)
            if T_rel is None:
                n_fallback += 1
                T_rel = T_rel_prev
            T[i] = T[i - 1] @ T_rel
            T_rel_prev = T_rel
        prev_view, prev_feat = view, feat
    if n_fallback:
        logger.warning("%d of %d pairs failed to give a pose; the previous motion was reused", n_fallback, n - 1)
    return T, VOTimings(load_ms, extract_ms, match_ms, pose_ms, n_matches, n_fallback)


def geometric_estimator(K: np.ndarray, image_size_wh: tuple[int, int], gt_T_c2w_ned: np.ndarray | None,
                        ransac_th_px: float = 0.5, min_matches: int = 8) -> Estimator:
    """PoseLib essential-matrix estimator whose translation is scaled to the GT step norm.

    Without ground truth each step gets unit length (a warning says so).
    """
    import poselib

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam = {"model": "PINHOLE", "width": int(image_size_wh[0]), "height": int(image_size_wh[1]),
           "params": [fx, fy, cx, cy]}
    if gt_T_c2w_ned is None:
        logger.warning("geometric VO without ground truth: every step has unit length")

    def estimate(m: Matches, i: int):
        t0 = time.perf_counter()
        if len(m) < min_matches:
            return None, (time.perf_counter() - t0) * 1e3
        pose, info = poselib.estimate_relative_pose(m.kpts0.astype(np.float64), m.kpts1.astype(np.float64),
                                                    cam, cam, {"max_epipolar_error": float(ransac_th_px)}, {})
        T_0to1_cv = np.eye(4)
        T_0to1_cv[:3, :3] = pose.R
        T_0to1_cv[:3, 3] = pose.t
        T_rel = cv_to_ned(inv_T(T_0to1_cv))  # camera i+1 in camera i, NED axes
        norm = np.linalg.norm(T_rel[:3, 3])
        if info.get("num_inliers", 0) < 5 or not np.isfinite(T_rel).all() or norm < 1e-12:
            return None, (time.perf_counter() - t0) * 1e3
        step = 1.0
        if gt_T_c2w_ned is not None:
            step = float(np.linalg.norm((inv_T(gt_T_c2w_ned[i]) @ gt_T_c2w_ned[i + 1])[:3, 3]))
        T_rel[:3, 3] *= step / norm
        return T_rel, (time.perf_counter() - t0) * 1e3

    return estimate


# --------------------------------------------------------------------------------------------
# one run
# --------------------------------------------------------------------------------------------
def run_sequence(seq: VOSequence, method: str, matcher_name: str, matcher_conf: dict | None = None,
                 checkpoint: str | None = None, ransac_th_px: float = 0.5, device: str = "cpu",
                 progress: bool = True) -> tuple[np.ndarray, VOTimings]:
    """Run ``method`` ("geometric" or "forestvo") over a sequence; returns (T_c2w_ned, timings)."""
    from forestbench.baselines import get_baseline

    matcher_conf = dict(matcher_conf or {})
    views = LazyViews(seq)
    T0 = seq.T_c2w_ned[0] if seq.T_c2w_ned is not None else np.eye(4)
    if method == "geometric":
        matcher = get_baseline(matcher_name, device=device, **matcher_conf)
        first = views[0]
        size = (first.image.shape[1], first.image.shape[0])
        est = geometric_estimator(seq.K, size, seq.T_c2w_ned, ransac_th_px)
        T, tim = track(views, matcher, est, T0, progress)
        tim.meta["scale_note"] = "translation of each step scaled to the ground-truth step norm"
    elif method == "forestvo":
        vo_conf = {"matcher": matcher_name, "matcher_conf": matcher_conf, "checkpoint": checkpoint,
                   "device": device}
        if "max_keypoints" in matcher_conf:
            vo_conf["max_keypoints"] = matcher_conf["max_keypoints"]
        if not checkpoint:
            raise ConfigError("method forestvo needs --checkpoint (train one with `forestbench train forestvo`)")
        model = get_baseline("forestvo", **vo_conf)
        T, tim = model.track(views, T0, progress)
    else:
        raise ConfigError(f"unknown VO method {method!r}; valid: geometric, forestvo")
    tim.meta.update({"method": method, "matcher": matcher_name, "sequence": seq.name})
    return T, tim


# --------------------------------------------------------------------------------------------
# files and plots
# --------------------------------------------------------------------------------------------
def write_tartanair(path: str | Path, T_c2w: np.ndarray) -> Path:
    """Write poses (N, 4, 4) as TartanAir rows ``tx ty tz qx qy qz qw``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, T_to_pose7(T_c2w), fmt="%.9e")
    return path


def write_tum(path: str | Path, T_c2w: np.ndarray, rate_hz: float = DEFAULT_RATE_HZ) -> Path:
    """Write a TUM file (``t tx ty tz qx qy qz qw``) with evo, timestamps ``i / rate_hz``."""
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    traj = PoseTrajectory3D(poses_se3=list(np.asarray(T_c2w, dtype=np.float64)),
                            timestamps=np.arange(len(T_c2w)) / rate_hz)
    file_interface.write_tum_trajectory_file(str(path), traj)
    return path


def tum_path_for(est_path: str | Path) -> Path:
    p = Path(est_path)
    return p.with_name(p.stem + "_tum.txt")


def timing_path_for(est_path: str | Path) -> Path:
    p = Path(est_path)
    return p.with_name(p.stem + "_timing.json")


def write_run(est_path: str | Path, T_c2w: np.ndarray, timings: VOTimings) -> dict:
    """Write EST.txt (TartanAir), EST_tum.txt (TUM, 10 Hz) and EST_timing.json; return their paths."""
    write_tartanair(est_path, T_c2w)
    write_tum(tum_path_for(est_path), T_c2w)
    with open(timing_path_for(est_path), "w") as f:
        json.dump(timings.to_dict(), f)
    return {"tartanair": str(est_path), "tum": str(tum_path_for(est_path)), "timing": str(timing_path_for(est_path))}


def plot_top_view(path: str | Path, gt_T: np.ndarray | None, est_T: np.ndarray, title: str = "") -> Path:
    """GT vs estimate seen from above (NED: east to the right, north up), PNG via matplotlib Agg."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 5))
    if gt_T is not None:
        ax.plot(gt_T[:, 1, 3], gt_T[:, 0, 3], "k-", lw=1.5, label="ground truth")
        ax.plot(gt_T[0, 1, 3], gt_T[0, 0, 3], "ko", ms=4)
    ax.plot(est_T[:, 1, 3], est_T[:, 0, 3], "r-", lw=1.2, label="estimate")
    ax.set_xlabel("east y [m]")
    ax.set_ylabel("north x [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------
# bench: methods x sequences -> per_sequence.parquet, runs.parquet, plots
# --------------------------------------------------------------------------------------------
PER_SEQUENCE_COLUMNS = ("run_id", "method", "sequence", "frames", "ate_m", "rpe_trans_m", "rpe_rot_deg",
                        "rpe1_trans_m", "rpe1_rot_deg", "kitti_trans_pct", "kitti_rot_deg_per_m", "fps", "scale")

BENCH_DEFAULTS = {
    "scale": True,  # evaluate with the monocular protocol (the evaluator's scale=True)
    "seed": 0,  # RPE random-pair seed
    "max_frames": 0,  # keep the first frames of each sequence only (0: all)
    "device": "cpu",  # device of every method
    "kitti_lengths": "5..40",  # kitti_score segment lengths (m)
}
METHOD_KEYS = {"name", "method", "baseline", "set", "checkpoint", "train_config", "train_set", "ransac_th_px",
               "optional"}
SEQUENCE_KEYS = {"name", "path", "synthetic", "optional"}


def load_matrix(path: str | Path) -> dict:
    """Read a VO bench matrix (TOML: [bench], [[method]], [[sequence]]); see docs/vo.md."""
    from .config import read_toml

    path = Path(path)
    m = read_toml(path, "matrix file")
    unknown = set(m) - {"bench", "method", "sequence"}
    if unknown:
        raise InputError(f"unknown tables {sorted(unknown)}; expected bench, method, sequence", path)
    from .registry import merge_config

    bench = merge_config(BENCH_DEFAULTS, m.get("bench", {}), f"{path} [bench]")
    methods, seqs = m.get("method", []), m.get("sequence", [])
    if not methods or not seqs:
        raise InputError("a matrix needs at least one [[method]] and one [[sequence]]", path)
    for k, e in enumerate(methods):
        bad = set(e) - METHOD_KEYS
        if bad or "name" not in e or e.get("method") not in ("geometric", "forestvo"):
            raise InputError(f"[[method]] #{k + 1}: needs name and method = geometric|forestvo; "
                             f"unknown keys {sorted(bad)} (valid: {sorted(METHOD_KEYS)})", path)
    for k, e in enumerate(seqs):
        bad = set(e) - SEQUENCE_KEYS
        if bad or "name" not in e or ("path" in e) == ("synthetic" in e):
            raise InputError(f"[[sequence]] #{k + 1}: needs name and exactly one of path, synthetic; "
                             f"unknown keys {sorted(bad)} (valid: {sorted(SEQUENCE_KEYS)})", path)
    return {"bench": bench, "method": methods, "sequence": seqs, "path": path}


def _resolve(p: str, base: Path) -> Path:
    q = Path(p).expanduser()
    if q.is_absolute() or q.exists():
        return q
    return (base / q) if (base / q).exists() else q


def _prepare_sequence(entry: dict, base: Path, out_dir: Path) -> Path | None:
    if "path" in entry:
        p = _resolve(entry["path"], base)
        if not p.is_dir():
            if entry.get("optional"):
                logger.warning("sequence %s: %s not found; skipped (optional)", entry["name"], p)
                return None
            raise InputError(f"sequence {entry['name']!r}: folder not found", p)
        return p
    from .cache import config_hash
    from forestbench.loaders.synthetic import generate

    kw = dict(entry["synthetic"])
    root = out_dir / "synthetic" / config_hash(kw)
    level = "Hard" if kw.get("dynamic") else "Easy"
    env = kw.get("env", "synthforest")
    target = root / env / level / "P000"
    if not target.is_dir():
        logger.info("rendering synthetic sequence %s into %s", entry["name"], root)
        generate(root, **{**kw, "sequences": 1}, progress=False)
    return target


def _method_row(entry: dict, bench: dict) -> dict:
    keep = {k: entry.get(k) for k in ("method", "baseline", "set", "checkpoint", "train_config", "train_set",
                                      "ransac_th_px")}
    return {"name": entry["name"], **keep, "bench": {k: bench[k] for k in ("scale", "max_frames", "kitti_lengths")}}


def _ensure_checkpoint(entry: dict, base: Path, out_dir: Path, device: str) -> str | None:
    """The method's checkpoint; trains it from ``train_config`` when missing (tiny configs)."""
    ck = entry.get("checkpoint")
    ck_path = _resolve(ck, base) if ck else None
    if ck_path is not None and ck_path.is_file():
        return str(ck_path)
    if not entry.get("train_config"):
        return None
    from .cache import config_hash
    from .train import forestvo as trainer

    conf = trainer.load_config(_resolve(entry["train_config"], base), entry.get("train_set") or {})
    conf["train"]["progress"] = False  # a resumable key: it does not enter the training's identity
    train_dir = (ck_path.parent if ck_path is not None else out_dir / "train" / config_hash(conf))
    last = train_dir / trainer.CHECKPOINT_NAME
    if not (train_dir / "final_metrics.json").is_file():  # absent or interrupted: (re)start or resume
        print(f"training {entry['name']} from {entry['train_config']} into {train_dir} "
              f"({conf['train']['steps']} steps) ...", flush=True)
        res = trainer.train(conf, train_dir, resume=last.is_file(), device=device)
        v, c = res["val"], res["constant_motion"]
        print(f"  held-out: t {v['t_err_m']:.3f} m, R {v['R_err_deg']:.2f} deg "
              f"(constant motion: {c['t_err_m']:.3f} m, {c['R_err_deg']:.2f} deg)", flush=True)
    return str(last)


def _run_row(run_id: str, entry: dict, conf_row: dict, device: str, started_at: str, dataset: str) -> dict:
    import torch

    from . import __version__
    from .cache import canonical_json, config_hash

    mconf = entry.get("set") or {}
    return {"run_id": run_id, "baseline": entry["name"], "config_json": canonical_json(conf_row),
            "config_hash": config_hash(conf_row), "pairset": None, "pairset_hash": None, "dataset": dataset,
            "weights_sha256": "{}", "licences": None,
            "estimator": "poselib" if entry["method"] == "geometric" else "pose-transformer",
            "ransac_th_px": float(entry.get("ransac_th_px", 0.5)) if entry["method"] == "geometric" else None,
            "max_keypoints": mconf.get("max_keypoints"), "forestbench_version": __version__, "git_sha": None,
            "device": device, "threads": int(torch.get_num_threads()), "torch_version": torch.__version__,
            "started_at": started_at, "kind": "vo", "method": entry["method"], "matcher": entry.get("baseline")}


def _upsert(results_dir: Path, table: str, df, run_ids: set) -> None:
    """Replace the rows of ``run_ids`` in RESULTS_DIR/<table>.parquet, keep everyone else's."""
    import fcntl

    import pandas as pd

    from .cache import atomic_path

    results_dir.mkdir(parents=True, exist_ok=True)
    path = results_dir / f"{table}.parquet"
    with open(results_dir / ".tables.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            old = pd.read_parquet(path) if path.exists() else pd.DataFrame()
            if len(old) and "run_id" in old.columns:
                old = old[~old["run_id"].isin(run_ids)]
            frames = [f for f in (old, df) if len(f)]
            merged = pd.concat(frames, ignore_index=True) if frames else df
            with atomic_path(path, overwrite=True) as tmp:
                merged.to_parquet(tmp, index=False)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def run_bench(matrix_path: str | Path, out_dir: str | Path, overwrite: bool = False,
              device: str | None = None, progress: bool = False) -> dict:
    """Run every method on every sequence; write per_sequence/runs Parquet and plots.

    Finished (run, sequence) trajectories under OUT/vo/<run_id>/ are reused unless
    ``overwrite``; a method whose weights or checkpoint are missing is skipped with a message
    when it is ``optional``. Returns {"rows": [...], "skipped": [...]}.
    """
    import datetime

    import pandas as pd

    from .cache import config_hash
    from .errors import ForestbenchError
    from .metrics.trajectory import evaluate_trajectory, parse_lengths

    mx = load_matrix(matrix_path)
    bench, base, out_dir = mx["bench"], mx["path"].parent, Path(out_dir)
    device = device or bench["device"]
    seqs = []
    for e in mx["sequence"]:
        p = _prepare_sequence(e, base, out_dir)
        if p is not None:
            seqs.append((e["name"], p))
    rows, run_rows, skipped = [], [], []
    for entry in mx["method"]:
        conf_row = _method_row(entry, bench)
        run_id = f"vo-{_slug(entry['name'])}-{config_hash(conf_row)[:8]}"
        started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        try:
            ckpt = _ensure_checkpoint(entry, base, out_dir, device) if entry["method"] == "forestvo" else None
            if entry["method"] == "forestvo" and ckpt is None:
                raise ConfigError(f"method {entry['name']!r}: checkpoint {entry.get('checkpoint')!r} not found "
                                  f"and no train_config to train one")
            for seq_name, seq_dir in seqs:
                seq = read_sequence(seq_dir, max_frames=bench["max_frames"] or None)
                if seq.T_c2w_ned is None:
                    raise InputError("VO bench needs ground-truth poses (pose_left.txt)", seq_dir)
                est_path = out_dir / "vo" / run_id / f"{_slug(seq_name)}.txt"
                if est_path.exists() and timing_path_for(est_path).exists() and not overwrite:
                    T = pose7_to_T(np.loadtxt(est_path, ndmin=2))
                    tim = json.loads(timing_path_for(est_path).read_text())
                    fps = float(tim["fps"])
                else:
                    print(f"{entry['name']} on {seq_name} ({len(seq)} frames) ...", flush=True)
                    T, timings = run_sequence(seq, entry["method"], entry.get("baseline") or "superpoint-lightglue",
                                              entry.get("set") or {}, ckpt, float(entry.get("ransac_th_px", 0.5)),
                                              device, progress=progress)
                    write_run(est_path, T, timings)
                    fps = timings.fps
                met = evaluate_trajectory(T_to_pose7(seq.T_c2w_ned), T_to_pose7(T), scale=bench["scale"],
                                          seed=bench["seed"], kitti_lengths=bench["kitti_lengths"])
                plot_top_view(out_dir / "plots" / f"traj_{run_id}_{_slug(seq_name)}.png", seq.T_c2w_ned, T,
                              f"{entry['name']} on {seq_name}: ATE {met.ate_m:.3f} m")
                d = met.to_dict()
                rows.append({"run_id": run_id, "method": entry["name"], "sequence": seq_name, "frames": len(seq),
                             **{k: d[k] for k in PER_SEQUENCE_COLUMNS if k in d}, "fps": fps,
                             "rpe_scale": d["rpe_scale"]})
                kitti = (f"kitti {met.kitti_trans_pct:.2f} % / {met.kitti_rot_deg_per_m:.3f} deg/m"
                         if np.isfinite(met.kitti_trans_pct) else
                         f"kitti n/a (GT path shorter than the shortest segment, "
                         f"{min(parse_lengths(bench['kitti_lengths'])):g} m)")
                print(f"  {seq_name}: ATE {met.ate_m:.3f} m, RPE1 {met.rpe1_trans_m:.3f} m / "
                      f"{met.rpe1_rot_deg:.2f} deg, {kitti}, {fps:.1f} frames/s", flush=True)
            run_rows.append(_run_row(run_id, entry, conf_row, device, started,
                                     ",".join(sorted({_dataset_of(p) for _, p in seqs}))))
        except (ForestbenchError, ImportError) as exc:
            if not entry.get("optional"):
                raise
            msg = f"method {entry['name']!r} skipped: {exc}"
            print(msg, flush=True)
            skipped.append(msg)
            rows = [r for r in rows if r["run_id"] != run_id]
    if rows:
        per_seq = pd.DataFrame(rows)
        _upsert(out_dir, "per_sequence", per_seq, set(per_seq["run_id"]))
        _upsert(out_dir, "runs", pd.DataFrame(run_rows), set(per_seq["run_id"]))
    return {"rows": rows, "skipped": skipped}


def _dataset_of(seq_dir: Path) -> str:
    return "synthetic" if (Path(seq_dir) / "synth.json").is_file() else "tartanair"
