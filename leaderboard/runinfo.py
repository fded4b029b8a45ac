"""What a reader needs to tell runs apart and redo them: variant labels, pair sets, commands.

* :func:`variant_label` names a run by how its stored config differs from the other runs of its
  baseline (``sift-nn (ratio_th=0.9, root_sift)``), so two runs of one baseline never differ only
  by a hash, and a label does not change when a baseline's defaults change.
* :func:`pair_key` / :func:`describe_pairs` say which pairs a run was evaluated on (pair set,
  trajectories, number of pairs, protocol).
* :func:`source_text` says where a baseline from outside forestbench came from (beside its name);
  :func:`run_command` / :func:`vo_command` give the command line that reproduces a row.

Everything is read from runs.parquet / per_pair.parquet / summary.parquet; a value that is
missing there is left out, never guessed.
"""

from __future__ import annotations

import json
import math
import shlex
from pathlib import Path

import numpy as np
import pandas as pd

from .cells import isna, protocol_text
from .results import Results

# Keys of a baseline config that a label never shows: the budget has its own column, the
# device is the hardware, and weights_dir is where files were found (not what was run).
_UNLABELLED = ("max_keypoints", "device", "weights_dir")


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def run_config(info: dict) -> dict:
    """The run's config (runs.config_json) as a dict ({} when missing or not JSON)."""
    raw = info.get("config_json")
    if isinstance(raw, dict):
        return raw
    if not isinstance(raw, str):
        return {}
    try:
        conf = json.loads(raw)
    except ValueError:
        return {}
    return conf if isinstance(conf, dict) else {}


def labelled_config(info: dict) -> dict:
    """{dotted key: value} of the run's stored config that a label or a command may show."""
    return {k: v for k, v in sorted(_flatten(run_config(info)).items()) if k.split(".")[0] not in _UNLABELLED}


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, (int, float)) and not isinstance(b, bool):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0) or (math.isnan(a) and math.isnan(float(b)))
    return a == b


def _value_text(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, str):
        return v
    return json.dumps(v)


def diff_text(diff: dict) -> str:
    """``ratio_th=0.9, root_sift``: a true flag by its name, everything else key=value."""
    return ", ".join(k if v is True else f"{k}={_value_text(v)}" for k, v in diff.items())


def _varying_keys(confs: list[dict]) -> set[str]:
    """Keys whose value is not the same in every config (absent from some counts as differing)."""
    keys = {k for c in confs for k in c}
    first = confs[0]
    return {k for k in keys if not all(k in c and k in first and _same(c[k], first[k]) for c in confs)}


def variant_labels(runs: pd.DataFrame) -> dict[str, str]:
    """run_id -> ``sift-nn`` where the runs of its baseline share one config, else the baseline
    and the keys of its stored config whose values differ between those runs
    (``sift-nn (ratio_th=0.9, root_sift)``). Only runs.parquet is read: neither the baseline's
    code nor its current defaults."""
    named: dict[str, tuple[str, dict]] = {}
    for rec in runs.to_dict("records"):
        run_id, b = str(rec.get("run_id")), rec.get("baseline")
        named[run_id] = (run_id, {}) if isna(b) else (str(b), labelled_config(rec))
    by_baseline: dict[str, list[dict]] = {}
    for name, conf in named.values():
        by_baseline.setdefault(name, []).append(conf)
    varying = {name: _varying_keys(confs) for name, confs in by_baseline.items()}
    out = {}
    for run_id, (name, conf) in named.items():
        diff = {k: v for k, v in conf.items() if k in varying[name]}
        out[run_id] = f"{name} ({diff_text(diff)})" if diff else name
    return out


def variant_label(results: Results, run_id: str) -> str:
    """The label of one run among the runs of the build (:func:`variant_labels`, computed once)."""
    if "variant_labels" not in results.cache:
        results.cache["variant_labels"] = variant_labels(results.runs)
    return results.cache["variant_labels"].get(str(run_id), str(run_id))


def source_text(info: dict) -> str:
    """Where a run's baseline came from, for the page (runs.parquet ``baseline_source``,
    ``baseline_version``, ``baseline_sha256``): "" for a built-in (or a results folder written before
    these columns), ``entry point my-dist 1.2``, ``module, sha256 1a2b3c4d`` or ``files 2.1``."""
    source = info.get("baseline_source")
    if isna(source) or not str(source) or str(source) == "registered":
        return ""
    source, version = str(source), info.get("baseline_version")
    version = "" if isna(version) else str(version)
    if source.startswith("files:"):
        return " ".join(("files", version)).strip()
    if source.startswith("entry point"):
        return " ".join((source, version)).strip()
    digests = _json_dict(info.get("baseline_sha256"))
    sha = f", sha256 {next(iter(digests.values()))[:8]}" if len(digests) == 1 else ""
    return f"{source}{' ' + version if version else ''}{sha}"


def with_source(name: str, info: dict) -> str:
    """``name [source]`` for a baseline from outside forestbench, the name alone for a built-in."""
    src = source_text(info)
    return f"{name} [{src}]" if src else name


def baseline_argument(info: dict) -> str:
    """What ``--baseline`` takes to run the row again: the recorded name, or files:DIR for files."""
    source = info.get("baseline_source")
    if not isna(source) and str(source).startswith("files:"):
        return str(source)
    return str(info.get("baseline"))


def _json_dict(v) -> dict:
    if isinstance(v, dict):
        return v
    try:
        d = json.loads(v) if isinstance(v, str) and v else {}
    except ValueError:
        return {}
    return d if isinstance(d, dict) else {}


# ---------------------------------------------------------------- pairs


def n_pairs(results: Results, run_id: str, metrics: dict | None = None) -> int | None:
    """Pairs the run evaluated: runs.n_pairs, else the summary's n_pairs, else the n of its pose AUC."""
    v = results.run_info(run_id).get("n_pairs")
    if not isna(v):
        return int(float(v))
    for name, col in (("n_pairs", 0), ("pose_auc@10deg", 1), ("mean_n_matches", 1)):
        if metrics and name in metrics and not isna(metrics[name][col]):
            return int(float(metrics[name][col]))
    return None


def pair_key(results: Results, run_id: str, metrics: dict | None = None) -> tuple[str, int]:
    """(pair-set hash, number of pairs): runs with equal keys share a table."""
    h = results.run_info(run_id).get("pairset_hash")
    n = n_pairs(results, run_id, metrics)
    return ("" if isna(h) else str(h), -1 if n is None else n)


def pairset_name(info: dict) -> str:
    name = info.get("pairset_name")
    if not isna(name) and str(name):
        return f"{name}.h5" if not str(name).endswith(".h5") else str(name)
    path = info.get("pairset")
    return "unknown pair set" if isna(path) else str(path).replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]


def trajectories(results: Results, run_ids) -> list[str]:
    """The pair groups (trajectories / sequences) the runs were evaluated on, from per_pair or the summary."""
    ids = {str(r) for r in run_ids}
    pp = results.per_pair
    groups: set[str] = set()
    if not pp.empty:
        groups = set(pp.loc[pp["run_id"].isin(ids), "group"].dropna().astype(str))
    if not groups:
        s = results.summary
        names = set(s.loc[s["run_id"].isin(ids), "group"].astype(str)) - {"all"}
        levels = {g.split("/")[1] for g in names if g.count("/") >= 2}
        groups = {g for g in names if g not in levels}
    return sorted(groups)


def scenes(groups: list[str]) -> set[str]:
    """Environments of TartanAir-style groups ("ENV/Easy/P011" -> "ENV"); other names as they are."""
    return {g.split("/")[0] for g in groups}


def _list_text(items: list[str], limit: int = 8) -> str:
    if len(items) <= limit:
        return ", ".join(items)
    return ", ".join(items[:limit]) + f", … ({len(items) - limit} more)"


#: Below this many trajectories a table's line says that its intervals are wide for that reason.
FEW_TRAJECTORIES = 8


def few_trajectories_note(results: Results, run_ids: list[str]) -> str:
    """With 2 to FEW_TRAJECTORIES - 1 trajectories: why the runs' intervals are wide ("" otherwise)."""
    k = len(trajectories(results, run_ids))
    if not 2 <= k < FEW_TRAJECTORIES:
        return ""
    return (
        f" Its 95 % intervals are wide because they resample whole trajectories and there are only {k} "
        "(docs/statistics.md): a difference they do not separate may still be real."
    )


def describe_pairs(results: Results, run_ids: list[str], dataset: str, n: int | None) -> str:
    """One line: pair set file(s), dataset, trajectories, number of pairs, protocol (with the coverage of
    a partial pair set), pair-set hash."""
    infos = [results.run_info(r) for r in run_ids]
    names = sorted({pairset_name(i) for i in infos})
    hashes = sorted({str(i.get("pairset_hash"))[:12] for i in infos if not isna(i.get("pairset_hash"))})
    groups = trajectories(results, run_ids)
    parts = [f"dataset {dataset}"]
    if groups:
        parts.append(
            f"{len(groups)} trajector{'ies' if len(groups) != 1 else 'y'} / sequence"
            f"{'s' if len(groups) != 1 else ''}: {_list_text(groups)}"
        )
    parts.append(f"{n} pairs" if n is not None and n >= 0 else "number of pairs not recorded")
    parts.append(", ".join(sorted({protocol_text(i) for i in infos})) or "no protocol")
    if hashes:
        parts.append(f"pair-set hash {', '.join(hashes)}")
    return f"Pair set {', '.join(names)} ({'; '.join(parts)})"


# ---------------------------------------------------------------- commands


def _q(v) -> str:
    return shlex.quote(str(v))


def _set_value(v) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def _pair_indices(results: Results) -> dict[str, np.ndarray]:
    """run_id -> its sorted pair_idx from per_pair.parquet (computed once per build)."""
    if "pair_idx" not in results.cache:
        pp = results.per_pair
        results.cache["pair_idx"] = (
            {str(r): np.sort(g.to_numpy(np.int64)) for r, g in pp.groupby("run_id")["pair_idx"]}
            if not pp.empty
            else {}
        )
    return results.cache["pair_idx"]


def _selection_flags(results: Results, run_id: str) -> list[str] | None:
    """--pair-stride/--max-pairs that select the run's pair_idx (from per_pair.parquet), when not all
    pairs; None when no such flags select them."""
    pairs = _pair_indices(results)
    idx = pairs.get(run_id)
    if idx is None or not len(idx):
        return []
    step = int(idx[1] - idx[0]) if len(idx) > 1 else 1
    flags = []
    if idx[0] != 0 or (len(idx) > 1 and not np.all(np.diff(idx) == step)):
        return None
    if step > 1:
        flags.append(f"--pair-stride {step}")
    # --max-pairs shows when another run of the same pair set saw more pairs (else the set may be this size)
    h = results.run_info(run_id).get("pairset_hash")
    others = [
        int(i[-1]) + 1
        for r, i in pairs.items()
        if r != run_id and len(i) and results.run_info(r).get("pairset_hash") == h
    ]
    if any(-(-o // step) > len(idx) for o in others):
        flags.append(f"--max-pairs {len(idx)}")
    return flags


def run_command(results: Results, run_id: str) -> str:
    """The `forestbench run` command line that reproduces a matching run ("" where runs.parquet lacks it)."""
    info = results.run_info(run_id)
    if not info or isna(info.get("baseline")) or isna(info.get("pairset")):
        return ""
    parts = [
        "forestbench run",
        f"--pairset {_q(info['pairset'])}",
        f"--baseline {_q(baseline_argument(info))}",
    ]
    for k, v in labelled_config(info).items():  # every stored key: today's defaults may differ
        parts.append(f"--set {_q(f'{k}={_set_value(v)}')}")
    mk = info.get("max_keypoints")
    if not isna(mk) and float(mk) >= 0:
        parts.append(f"--max-keypoints {int(float(mk))}")
    for flag, col in (("--estimator", "estimator"), ("--ransac-th", "ransac_th_px"), ("--seed", "seed")):
        v = info.get(col)
        if not isna(v):
            parts.append(f"{flag} {_q(f'{v:g}' if isinstance(v, float) else v)}")
    dev = info.get("device")
    if not isna(dev) and str(dev) != "cpu":
        parts.append(f"--device {_q(str(dev).split(' ')[0])}")
    selection = _selection_flags(results, run_id)
    parts += selection or []
    if not isna(info.get("dataset")):
        parts.append(f"--dataset-label {_q(info['dataset'])}")
    out = results.run_dirs.get(str(run_id))
    parts.append(f"--out {_q(out if out is not None else 'RESULTS_DIR')}")
    note = (
        ""
        if selection is not None
        else "\n# its pairs are no --pair-stride/--max-pairs selection: see per_pair.parquet"
    )
    if info.get("baseline_source") == "module":
        note += f"\n# {info['baseline']} is imported from the Python path ({source_text(info)})"
    return " \\\n    ".join(parts) + note


def vo_command(results: Results, run_id: str) -> str:
    """`forestbench vo bench` with the matrix entry ([[method]]) the VO run was made from."""
    info = results.run_info(run_id)
    out = results.run_dirs.get(str(run_id), Path("RESULTS_DIR"))
    conf = run_config(info)
    entry = json.dumps(conf, sort_keys=True) if conf else "(runs.parquet has no config for this run)"
    return (
        f"forestbench vo bench --matrix MATRIX.toml --out {_q(out)}\n"
        f"# MATRIX.toml holds the sequences and this [[method]] entry (runs.config_json):\n# {entry}"
    )
