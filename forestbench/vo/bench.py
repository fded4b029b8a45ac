"""`forestbench vo bench`: every [[method]] of a matrix TOML on every [[sequence]].

Writes RESULTS_DIR/per_sequence.parquet and runs.parquet (rows of other runs are kept,
forestbench.run.results.upsert_rows), plots/traj_<run_id>_<sequence>.png (top view of GT and the
aligned estimate, and the error along the path: forestbench.vo.plots) and the estimates under
vo/<run_id>/ (reused by a rerun). A [[sequence]] is any folder the loaders read or a
synthetic forest rendered on the spot.

A [[method]] is ``geometric`` or ``forestvo`` (a matcher, named as every baseline is, plus an
estimator) or ``files``: the trajectories another program wrote, ``path/<sequence name>.txt``
(TartanAir or TUM rows, in the axes of the sequence's ground truth), each scored exactly as
``forestbench vo eval SEQUENCE FILE`` scores it.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestbench.baselines import baseline_source
from forestbench.baselines.files import read_method
from forestbench.core.cache import canonical_json, config_hash, file_digest
from forestbench.core.config import read_toml, resolve_matrix_path
from forestbench.core.conventions import T_to_pose7, cv_to_ned, pose7_to_T
from forestbench.core.errors import ConfigError, ForestbenchError, InputError, did_you_mean
from forestbench.core.registry import merge_config
from forestbench.loaders.synthetic import PRESETS, generate
from forestbench.protocols import Protocol, get_protocol
from forestbench.run.results import upsert_rows

from .. import __version__
from ..metrics.trajectory import evaluate_trajectory, parse_lengths, read_timed_pose_file
from ..run.provenance import baseline_columns, git_sha, package_version, threads_used
from .files import (
    evaluate_paths,
    has_own_times,
    read_estimate,
    read_ground_truth,
    timing_path_for,
    write_run,
)
from .plots import paired_poses, plot_trajectory
from .sequences import read_sequence
from .tracking import DEFAULT_MATCHER, run_sequence

logger = logging.getLogger(__name__)


PER_SEQUENCE_COLUMNS = (
    "run_id",
    "method",
    "sequence",
    "frames",
    "ate_m",
    "rpe_trans_m",
    "rpe_rot_deg",
    "rpe1_trans_m",
    "rpe1_rot_deg",
    "kitti_trans_pct",
    "kitti_rot_deg_per_m",
    "fps",
    "scale",
)

#: The [bench] table of a VO bench matrix.
default_conf = {
    "scale": True,  # evaluate with the monocular protocol (the evaluator's scale=True)
    "seed": 0,  # RPE random-pair seed
    "max_frames": 0,  # keep the first frames of each sequence only (0: all)
    "device": "cpu",  # device of every method
    "kitti_lengths": "5..40",  # kitti_score segment lengths (m)
    "protocol": "",  # the VO protocol the sequences are (`forestbench protocols`), recorded per run; "": none
}
METHOD_KEYS = {
    "name",
    "method",
    "baseline",
    "set",
    "checkpoint",
    "train_config",
    "ransac_th_px",
    "optional",
    "path",
}
#: What a [[method]]'s ``method`` may be; ``files`` reads ``path/<sequence name>.txt``.
METHODS = ("geometric", "forestvo", "files")
SEQUENCE_KEYS = {"name", "path", "synthetic", "camera", "optional"}


def load_matrix(path: str | Path) -> dict:
    """Read a VO bench matrix (TOML: [bench], [[method]], [[sequence]]); see docs/vo.md."""
    path = Path(path)
    m = read_toml(path, "matrix file")
    unknown = set(m) - {"bench", "method", "sequence"}
    if unknown:
        tables = ("bench", "method", "sequence")
        raise InputError(
            f"unknown tables {sorted(unknown)}{did_you_mean(sorted(unknown), tables)}; "
            f"expected bench, method, sequence",
            path,
        )

    bench = merge_config(default_conf, m.get("bench", {}), f"{path} [bench]")
    methods, seqs = m.get("method", []), m.get("sequence", [])
    if not methods or not seqs:
        raise InputError("a matrix needs at least one [[method]] and one [[sequence]]", path)
    for k, e in enumerate(methods):
        bad = set(e) - METHOD_KEYS
        if bad or "name" not in e or e.get("method") not in METHODS:
            raise InputError(
                f"[[method]] #{k + 1}: needs name and method = {'|'.join(METHODS)}; "
                f"unknown keys {sorted(bad)}{did_you_mean(sorted(bad), METHOD_KEYS)} (valid: "
                f"{sorted(METHOD_KEYS)})",
                path,
            )
        if ("path" in e) != (e["method"] == "files"):
            raise InputError(
                f'[[method]] #{k + 1} ({e["name"]!r}): path = DIR goes with method = "files" (and only '
                f"with it): the folder of its <sequence name>.txt trajectories",
                path,
            )
    if bench["max_frames"] and any(e["method"] == "files" for e in methods):
        raise InputError(
            '[bench] max_frames must be 0 with a method = "files": its trajectories are scored '
            "against the whole sequence, as `forestbench vo eval` scores them",
            path,
        )
    for k, e in enumerate(seqs):
        bad = set(e) - SEQUENCE_KEYS
        if bad or "name" not in e or ("path" in e) == ("synthetic" in e):
            raise InputError(
                f"[[sequence]] #{k + 1}: needs name and exactly one of path, synthetic; "
                f"unknown keys {sorted(bad)}{did_you_mean(sorted(bad), SEQUENCE_KEYS)} (valid: "
                f"{sorted(SEQUENCE_KEYS)})",
                path,
            )
    return {"bench": bench, "method": methods, "sequence": seqs, "path": path}


def _prepare_sequence(entry: dict, base: Path, out_dir: Path) -> Path | None:
    if "path" in entry:
        p = resolve_matrix_path(entry["path"], base)
        if not p.is_dir():
            if entry.get("optional"):
                logger.warning("sequence %s: %s not found; skipped (optional)", entry["name"], p)
                return None
            raise InputError(f"sequence {entry['name']!r}: folder not found", p)
        return p

    kw = dict(entry["synthetic"])
    root = out_dir / "synthetic" / config_hash(kw)
    preset = kw.get("preset")
    level = PRESETS[preset]["level"] if preset in PRESETS else ("Hard" if kw.get("dynamic") else "Easy")
    env = kw.get("env", "synthforest")
    target = root / env / level / "P000"
    if not target.is_dir():
        logger.info("rendering synthetic sequence %s into %s", entry["name"], root)
        generate(root, **{**kw, "sequences": 1}, progress=False)
    return target


def _method_row(entry: dict, bench: dict) -> dict:
    # train_config / train_set stay in the row so that run ids of earlier results are unchanged
    keep = {
        k: entry.get(k)
        for k in ("method", "baseline", "set", "checkpoint", "train_config", "train_set", "ransac_th_px")
    }
    keep["baseline"] = keep["baseline"] or DEFAULT_MATCHER  # a run of another default is another run
    row = {
        "name": entry["name"],
        **keep,
        "bench": {k: bench[k] for k in ("scale", "max_frames", "kitti_lengths")},
    }
    if bench.get("protocol"):  # only then, so that the run ids of runs without a protocol stay as they were
        row["bench"]["protocol"] = bench["protocol"]
    return row


def check_protocol(name: str, seqs: list[tuple[dict, Path]]) -> Protocol:
    """The VO protocol ``name`` when the matrix's sequences are exactly its trajectories (named as them)
    on its camera; InputError otherwise (a VO protocol is measured whole: coverage 1)."""
    p = get_protocol(name)
    if p.task != "vo":
        raise ConfigError(f"[bench] protocol {name!r} is a {p.task} protocol; a VO bench takes a vo one")
    names = {e["name"] for e, _ in seqs}
    missing, extra = sorted(set(p.trajectories) - names), sorted(names - set(p.trajectories))
    if missing or extra:
        raise InputError(
            f"protocol {name}: the [[sequence]] names must be its trajectories; missing {missing}, "
            f"not in it {extra}"
        )
    for e, _ in seqs:
        if e.get("camera", "left") not in p.cameras:
            raise InputError(
                f"protocol {name}: sequence {e['name']!r} on camera {e['camera']!r}, not {p.cameras}"
            )
    return p


def _check_length(p: Protocol, seq_name: str, frames: int, files: bool = False) -> None:
    want = p.trajectories[seq_name]
    if want is not None and frames != want:
        # a files method is scored against the whole sequence (max_frames must be 0 with it)
        fix = (
            f"its folder must hold the protocol's {want} frames"
            if files
            else f"set [bench] max_frames = {want}"
        )
        raise InputError(
            f"protocol {p.name}: sequence {seq_name!r} has {frames} frames, the protocol {want} ({fix})"
        )


def protocol_columns(p: Protocol, frames: dict[str, int]) -> dict:
    """The runs.parquet protocol columns of a run on every sequence of VO protocol ``p``
    (frames: sequence name -> frames read, for the canonical pair list's hash)."""
    return {
        "protocol": p.name,
        "protocol_version": p.version,
        "protocol_hash": p.protocol_hash(frames),
        "protocol_coverage": 1.0,
    }


def _run_row(
    run_id: str,
    entry: dict,
    conf_row: dict,
    device: str,
    started_at: str,
    dataset: str,
    threads: set,
    source: dict | None = None,
) -> dict:
    """The runs.parquet row; ``threads``: the counts the timing files record (this process's for
    files written before they did; the largest, with a warning, when they differ); ``source``: the
    baseline_* columns of its matcher (or of its files)."""
    mconf = entry.get("set") or {}
    counts = sorted({threads_used() if t is None else int(t) for t in threads})
    if len(counts) > 1:
        logger.warning(
            "run %s: trajectories computed with %s threads; runs.parquet records %d",
            run_id,
            counts,
            counts[-1],
        )
    return {
        "run_id": run_id,
        **(source or {}),
        "baseline": entry["name"],
        "config_json": canonical_json(conf_row),
        "config_hash": config_hash(conf_row),
        "pairset": None,
        "pairset_hash": None,
        "dataset": dataset,
        "weights_sha256": "{}",
        "licences": None,
        "estimator": "poselib" if entry["method"] == "geometric" else "pose-transformer",
        "ransac_th_px": float(entry.get("ransac_th_px", 0.5)) if entry["method"] == "geometric" else None,
        "max_keypoints": mconf.get("max_keypoints"),
        "forestbench_version": __version__,
        "git_sha": git_sha(),
        "device": device,
        "threads": counts[-1] if counts else threads_used(),
        "torch_version": package_version("torch"),
        "started_at": started_at,
        "kind": "vo",
        "method": entry["method"],
        "matcher": entry.get("baseline"),
    }


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def prepare_sequences(mx: dict, out_dir: Path) -> list[tuple[dict, Path]]:
    """(entry, folder) of every [[sequence]] of a loaded matrix; synthetic ones are rendered into
    ``out_dir``, a missing optional one is left out with a message."""
    base = mx["path"].parent
    return [(e, p) for e in mx["sequence"] if (p := _prepare_sequence(e, base, Path(out_dir))) is not None]


def files_folder(entry: dict, base: Path) -> Path:
    """The folder of a files method (``path``: absolute, else relative to the matrix file's folder)."""
    return resolve_matrix_path(entry["path"], base)


def files_digests(folder: Path) -> dict:
    """{path under the folder: sha256} of the trajectories (``*.txt``, in subfolders too: a protocol's
    sequence names hold '/') and method.toml of a files method's folder."""
    if not folder.is_dir():
        raise InputError("method = files: trajectory folder not found", folder)
    found = (p for p in folder.rglob("*") if p.suffix in (".txt", ".toml") and p.is_file())
    names = sorted(p.relative_to(folder).as_posix() for p in found)
    return {n: file_digest(folder / n) for n in names}


@dataclass(frozen=True)
class MethodPlan:
    """What names one [[method]]'s run and configures its matcher; both engines use it."""

    run_id: str  # vo-<name>-<hash of conf_row>
    conf_row: dict  # the method's identity (runs.parquet config_json); no path enters it
    matcher: str  # the matcher baseline
    matcher_conf: dict  # its config, weights_dir included
    ransac_th_px: float
    vo_dir: Path  # OUT/vo/<run_id>: one estimate (+ timing file) per sequence

    def est_path(self, seq_name: str) -> Path:
        """The estimate file of this run on the sequence named ``seq_name``."""
        return self.vo_dir / f"{_slug(seq_name)}.txt"


def plan_method(
    entry: dict, bench: dict, out_dir: Path, weights_dir=None, base: Path | None = None
) -> MethodPlan:
    """The run id, estimate folder and matcher config of a [[method]] (builds and trains nothing).

    The code of a matcher from outside forestbench (``BaselineSource.identity``) and the digests of
    a files method's trajectories enter the run id, so an edited module or file makes a new run.
    ``base``: the folder of the matrix file (a files method's relative path starts there).
    """
    conf_row = _method_row(entry, bench)
    if entry["method"] == "files":
        conf_row["files_sha256"] = files_digests(files_folder(entry, base or Path(".")))
    else:
        code = baseline_source(entry.get("baseline") or DEFAULT_MATCHER).identity()
        if code is not None:  # registered matchers: the run ids of earlier results are unchanged
            conf_row["matcher_code"] = code
    run_id = f"vo-{_slug(entry['name'])}-{config_hash(conf_row)[:8]}"
    matcher_conf = dict(entry.get("set") or {})
    if weights_dir is not None:
        matcher_conf.setdefault("weights_dir", str(weights_dir))
    return MethodPlan(
        run_id,
        conf_row,
        entry.get("baseline") or DEFAULT_MATCHER,
        matcher_conf,
        float(entry.get("ransac_th_px", 0.5)),
        Path(out_dir) / "vo" / run_id,
    )


def method_checkpoint(entry: dict, base: Path) -> str | None:
    """A forestvo method's checkpoint (ConfigError naming the train command when it is missing: the
    bench never trains); None for a geometric method."""
    if entry["method"] != "forestvo":
        return None
    ck = entry.get("checkpoint")
    ck_path = resolve_matrix_path(ck, base) if ck else None
    if ck_path is not None and ck_path.is_file():
        return str(ck_path)
    given = entry.get("train_config")
    config = resolve_matrix_path(given, base) if given else "configs/train/forestvo_tiny.toml"
    out = ck_path.parent if ck_path is not None else Path("runs/forestvo")
    raise ConfigError(
        f"method {entry['name']!r}: checkpoint {ck!r} ({ck_path}) not found; vo bench does not train: run "
        f"`forestbench train forestvo --config {config} --out {out}` and set checkpoint = "
        f'"{out / "best.pt"}" (relative paths: to the matrix file\'s folder)'
    )


def run_bench(
    matrix_path: str | Path,
    out_dir: str | Path,
    overwrite: bool = False,
    device: str | None = None,
    weights_dir: str | Path | None = None,
    progress: bool = False,
) -> dict:
    """Run every method on every sequence; write per_sequence/runs Parquet and plots.

    Finished (run, sequence) trajectories under OUT/vo/<run_id>/ are reused unless
    ``overwrite``; a method whose weights or checkpoint are missing is skipped with a message
    when it is ``optional``. ``weights_dir`` is every matcher's weight folder unless its
    ``set`` names one (it does not enter the run ids). Returns {"rows": [...], "skipped": [...]}.
    """
    import pandas as pd

    mx = load_matrix(matrix_path)
    bench, out_dir = mx["bench"], Path(out_dir)
    device = device or bench["device"]
    seqs = prepare_sequences(mx, out_dir)
    protocol = check_protocol(bench["protocol"], seqs) if bench["protocol"] else None
    rows, run_rows, skipped = [], [], []
    for entry in mx["method"]:
        try:
            method_rows, run_row = _bench_method(
                entry, seqs, mx, out_dir, device, overwrite, weights_dir, progress, protocol
            )
        except (ForestbenchError, ImportError) as exc:
            if not entry.get("optional"):
                raise
            msg = f"method {entry['name']!r} skipped: {exc}"
            print(msg, flush=True)
            skipped.append(msg)
            continue
        rows += method_rows
        run_rows.append(run_row)
    if rows:
        per_seq = pd.DataFrame(rows)
        upsert_rows(out_dir, "per_sequence", per_seq, set(per_seq["run_id"]))
        upsert_rows(out_dir, "runs", pd.DataFrame(run_rows), set(per_seq["run_id"]))
    return {"rows": rows, "skipped": skipped}


def _bench_method(
    entry: dict,
    seqs: list,
    mx: dict,
    out_dir: Path,
    device: str,
    overwrite: bool,
    weights_dir,
    progress: bool,
    protocol: Protocol | None = None,
) -> tuple[list, dict]:
    """(per_sequence rows, runs row) of one [[method]] on every sequence (of ``protocol`` when given)."""
    import datetime

    bench, base = mx["bench"], mx["path"].parent
    mp = plan_method(entry, bench, out_dir, weights_dir, base)
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    if entry["method"] == "files":
        return _files_method(entry, seqs, bench, base, out_dir, mp, started, protocol)
    ckpt = method_checkpoint(entry, base)
    rows, datasets, threads, frames = [], set(), set(), {}
    for seq_entry, seq_dir in seqs:
        seq = read_sequence(seq_dir, seq_entry.get("camera", "left"), max_frames=bench["max_frames"] or None)
        datasets.add(seq.dataset)
        frames[seq_entry["name"]] = len(seq)
        if protocol is not None:
            _check_length(protocol, seq_entry["name"], len(seq))
        est_path = mp.est_path(seq_entry["name"])
        if not (est_path.exists() and timing_path_for(est_path).exists()) or overwrite:
            print(f"{entry['name']} on {seq_entry['name']} ({len(seq)} frames) ...", flush=True)
            T, timings = run_sequence(
                seq,
                entry["method"],
                mp.matcher,
                mp.matcher_conf,
                ckpt,
                mp.ransac_th_px,
                device,
                progress=progress,
            )
            write_run(est_path, T, timings, seq)
        # Scored from the file in every path (fresh, resumed, Ray): the text rounds the poses (%.9e),
        # so scoring the array in memory would make a fresh table differ from a resumed one.
        T = read_estimate(est_path, seq)
        if len(T) != len(seq):  # the sequence changed (frames, max_frames) since it was written
            raise InputError(
                f"{len(T)} poses for the sequence's {len(seq)} frames: a stale estimate; "
                f"rerun with --overwrite",
                est_path,
            )
        timing = json.loads(timing_path_for(est_path).read_text())
        fps = float(timing["fps"])
        threads.add(timing.get("threads"))
        rows.append(_sequence_row(mp.run_id, entry["name"], seq_entry["name"], seq, T, fps, bench, out_dir))
    source = baseline_columns(baseline_source(mp.matcher))
    dataset = ",".join(sorted(datasets))
    run_row = _run_row(mp.run_id, entry, mp.conf_row, device, started, dataset, threads, source)
    if protocol is not None:
        run_row.update(protocol_columns(protocol, frames))
    return rows, run_row


def _files_method(entry, seqs, bench, base, out_dir, mp, started, protocol=None) -> tuple[list, dict]:
    """(per_sequence rows, runs row) of a files method: ``path/<sequence name>.txt`` of every
    sequence, scored as `forestbench vo eval SEQUENCE FILE` scores it (time association where both
    carry times); its frames/s are not known (NaN)."""
    folder = files_folder(entry, base)
    method = read_method(folder)
    rows, datasets, frames = [], set(), {}
    for seq_entry, seq_dir in seqs:
        est = folder / f"{seq_entry['name']}.txt"
        if not est.is_file():
            raise InputError(
                f"method {entry['name']!r}: no trajectory for sequence {seq_entry['name']!r} "
                f"(method = files reads <path>/<sequence name>.txt)",
                est,
            )
        camera = seq_entry.get("camera", "left")
        seq = read_sequence(seq_dir, camera)
        datasets.add(seq.dataset)
        frames[seq_entry["name"]] = len(seq)
        est7, est_t = read_timed_pose_file(est)
        if protocol is not None:  # the sequence and its trajectory: every frame of the protocol
            _check_length(protocol, seq_entry["name"], len(seq), files=True)
            if len(est7) != len(seq):
                raise InputError(
                    f"protocol {protocol.name}: sequence {seq_entry['name']!r}: {len(est7)} poses for "
                    f"its {len(seq)} frames; a protocol's trajectory has one pose per frame",
                    est,
                )
        opts = {"scale": bench["scale"], "seed": bench["seed"], "kitti_lengths": bench["kitti_lengths"]}
        met = evaluate_paths(seq_dir, est, camera, **opts)
        gt7, gt_t = read_ground_truth(seq_dir, camera)
        gt7, est7, _ = paired_poses(gt7, gt_t, est7, est_t, 0.01, str(seq_dir), str(est))
        if has_own_times(seq):  # plotted in NED, as the bench plots every method
            gt7, est7 = (T_to_pose7(cv_to_ned(pose7_to_T(x))) for x in (gt7, est7))
        rows.append(
            _scored_row(
                mp.run_id,
                entry["name"],
                seq_entry["name"],
                met,
                len(gt7),
                math.nan,
                bench,
                out_dir,
                gt7,
                est7,
                seq.dataset,
            )
        )
    source = {
        "baseline_source": f"files:{folder.resolve()}",
        "baseline_version": method.get("version", ""),
        "baseline_sha256": json.dumps(mp.conf_row["files_sha256"], sort_keys=True),
    }
    row = _run_row(mp.run_id, entry, mp.conf_row, "", started, ",".join(sorted(datasets)), {None}, source)
    if protocol is not None:
        row.update(protocol_columns(protocol, frames))
    return rows, {**row, "estimator": "files", "threads": None, "device": None}


def kitti_text(trans_pct: float, rot_deg_per_m: float, lengths_m, decimals: tuple = (2, 3)) -> str:
    """``kitti 1.23 % / 0.456 deg/m``, or why there is none: ``kitti n/a (GT path shorter than the
    shortest segment, 5 m)`` (kitti_score averages segments of the given lengths along the GT path)."""
    if not np.isfinite(trans_pct):
        return f"kitti n/a (GT path shorter than the shortest segment, {min(lengths_m):g} m)"
    return f"kitti {trans_pct:.{decimals[0]}f} % / {rot_deg_per_m:.{decimals[1]}f} deg/m"


def _sequence_row(
    run_id: str, method: str, seq_name: str, seq, T: np.ndarray, fps: float, bench: dict, out_dir: Path
) -> dict:
    """Score one estimate (NED; the metrics do not depend on the axes), plot it, print a line."""
    gt7, est7 = T_to_pose7(seq.T_c2w_ned), T_to_pose7(T)
    met = evaluate_trajectory(
        gt7, est7, scale=bench["scale"], seed=bench["seed"], kitti_lengths=bench["kitti_lengths"]
    )
    return _scored_row(run_id, method, seq_name, met, len(seq), fps, bench, out_dir, gt7, est7, seq.dataset)


def _scored_row(
    run_id: str,
    method: str,
    seq_name: str,
    met,
    frames: int,
    fps: float,
    bench: dict,
    out_dir: Path,
    gt7: np.ndarray,
    est7: np.ndarray,
    dataset: str,
) -> dict:
    """The per_sequence row of metrics ``met`` of one trajectory; its plot (gt7, est7: the scored
    pose pairs, NED) and its line are written too."""
    plot_trajectory(
        out_dir / "plots" / f"traj_{run_id}_{_slug(seq_name)}.png",
        gt7,
        est7,
        scale=bench["scale"],
        title=f"{method} on {seq_name}: ATE {met.ate_m:.3f} m",
        axes="ned",
        method=method,
    )
    d = met.to_dict()
    kitti = kitti_text(met.kitti_trans_pct, met.kitti_rot_deg_per_m, parse_lengths(bench["kitti_lengths"]))
    speed = f"{fps:.1f} frames/s" if np.isfinite(fps) else "frames/s n/a"
    print(
        f"  {seq_name}: ATE {met.ate_m:.3f} m, RPE1 {met.rpe1_trans_m:.3f} m / "
        f"{met.rpe1_rot_deg:.2f} deg, {kitti}, {speed}",
        flush=True,
    )
    return {
        "run_id": run_id,
        "method": method,
        "sequence": seq_name,
        "frames": frames,
        **{k: d[k] for k in PER_SEQUENCE_COLUMNS if k in d},
        "fps": fps,
        "rpe_scale": d["rpe_scale"],
        "dataset": dataset,
    }  # the sequence's own (a run's sequences may span datasets)
