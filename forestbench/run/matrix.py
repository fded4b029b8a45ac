"""Matrices: a TOML file naming pair sets x baselines x keypoint budgets x estimators, and running it."""

from __future__ import annotations

import logging
from pathlib import Path

from forestbench.baselines.files import FILES_PREFIX
from forestbench.core.config import read_toml, resolve_matrix_path
from forestbench.core.errors import ConfigError, InputError, WeightsError, did_you_mean
from forestbench.metrics.estimation import ESTIMATORS

from .benchmark import execute_plan
from .plan import RunPlan, check_resize_long_side, open_pairset, plan_run

log = logging.getLogger(__name__)

MATRIX_KEYS = {
    "pairsets": "list of pair-set files (relative to pairset_root, else to the TOML file; $VARS expanded)",
    "baselines": "list of baselines: registered names, package.module:Class, entry points or files:DIR "
    "(DIR relative to the TOML file)",
    "max_keypoints": "list of keypoint budgets (one run per budget)",
    "estimators": "list of estimators: poselib, opencv",
    "ransac_th_px": "RANSAC threshold in px; omit for the paper's per-dataset protocol",
    "max_pairs": "evaluate at most this many pairs of each pair set",
    "pair_stride": "evaluate every n-th pair",
    "seed": "RANSAC seed",
    "device": "cpu or cuda[:N]",
    "dataset_label": (
        "dataset name in the tables for every pair set of the matrix (default: each pair set's own)"
    ),
    "resize_long_side": "resize images whose long side is longer to this many pixels (default: native)",
}


def load_matrix(path: str | Path) -> dict:
    """Read and validate a matrix TOML (``[matrix]`` table plus optional ``[conf.<baseline>]`` tables)."""
    return validate_matrix(read_toml(path, "matrix file"), path)


def _nonempty_list(m: dict, key: str, path: Path) -> None:
    if not isinstance(m.get(key), list) or not m[key]:
        raise InputError("expected a non-empty list", path, key=f"matrix.{key}")


def validate_matrix(data: dict, path: str | Path) -> dict:
    """Check a parsed matrix (TOML tables as dicts) and fill defaults; ``path`` names it in errors."""
    path = Path(path)
    if "matrix" not in data:
        raise InputError("missing the [matrix] table", path, key="matrix")
    unknown_top = sorted(set(data) - {"matrix", "conf"})
    if unknown_top:
        raise InputError(f"unknown tables {unknown_top}; valid: matrix, conf", path)
    m = dict(data["matrix"])
    unknown = sorted(set(m) - set(MATRIX_KEYS))
    if unknown:
        raise InputError(
            f"unknown keys {unknown}{did_you_mean(unknown, MATRIX_KEYS)}; valid: {', '.join(MATRIX_KEYS)}",
            path,
            key="matrix",
        )
    m.setdefault("max_keypoints", [None])
    m.setdefault("estimators", ["poselib"])
    for key in ("pairsets", "baselines", "max_keypoints", "estimators"):
        _nonempty_list(m, key, path)
    bad = [e for e in m["estimators"] if e not in ESTIMATORS]
    if bad:
        raise InputError(
            f"unknown estimators {bad}{did_you_mean(bad, ESTIMATORS)}; valid: {', '.join(ESTIMATORS)}",
            path,
            key="matrix.estimators",
        )
    conf = dict(data.get("conf", {}))
    stray = sorted(set(conf) - set(m["baselines"]))
    if stray:
        raise InputError(f"[conf.*] tables for baselines not in matrix.baselines: {stray}", path, key="conf")
    for baseline, table in conf.items():  # a baseline's own budgets replace matrix.max_keypoints
        budgets = table.get("max_keypoints", [1])
        budgets = budgets if isinstance(budgets, list) else [budgets]
        if not budgets or not all(isinstance(b, int) and b > 0 for b in budgets):
            raise InputError(
                f"expected a keypoint budget or a non-empty list of them (positive integers), got "
                f"{table['max_keypoints']!r}",
                path,
                key=f"conf.{baseline}.max_keypoints",
            )
    try:
        check_resize_long_side(m.get("resize_long_side"))
    except ConfigError as exc:
        raise InputError(str(exc), path, key="matrix.resize_long_side") from None
    m["conf"] = conf
    m["_path"] = path
    return m


def _resolve_pairset(entry: str, root: Path, matrix_path: Path) -> Path:
    p = resolve_matrix_path(entry, root)
    if not p.exists():
        hint = " (an unset $VARIABLE: see docs/running.md)" if "$" in str(p) else ""
        raise InputError(f"pair set {entry!r} -> {p} not found{hint}", matrix_path, key="matrix.pairsets")
    return p


def _baseline_name(entry: str, matrix_path: Path) -> str:
    """A matrix's baseline as plan_run takes it: files:DIR with a relative DIR taken relative to the
    TOML file; every other name as written."""
    if not entry.startswith(FILES_PREFIX):
        return entry
    return f"{FILES_PREFIX}{resolve_matrix_path(entry[len(FILES_PREFIX) :], matrix_path.parent)}"


def _budgets(m: dict, baseline: str) -> list:
    """The keypoint budgets of a baseline: its [conf.<baseline>] max_keypoints, else matrix.max_keypoints
    (none for files:DIR, whose keypoints are scored as the files hold them)."""
    if baseline.startswith(FILES_PREFIX):
        return [None]
    own = m["conf"].get(baseline, {}).get("max_keypoints")
    return m["max_keypoints"] if own is None else own if isinstance(own, list) else [own]


def _run_conf(m: dict, baseline: str, budget, weights_dir) -> dict:
    conf = {k: v for k, v in m["conf"].get(baseline, {}).items() if k != "max_keypoints"}
    if budget is not None:
        conf["max_keypoints"] = int(budget)
    if weights_dir is not None:
        conf["weights_dir"] = str(weights_dir)
    if m.get("device") is not None:
        conf["device"] = m["device"]
    return conf


def plan_options(m: dict) -> dict:
    """The keyword arguments of :func:`plan_run` that a matrix sets for every cell."""
    return {
        "max_pairs": m.get("max_pairs"),
        "pair_stride": int(m.get("pair_stride", 1)),
        "seed": int(m.get("seed", 0)),
        "dataset_label": m.get("dataset_label"),
        "resize_long_side": m.get("resize_long_side"),
    }


def skip_for_weights(skipped: list, baseline: str, exc: Exception, budget=None) -> None:
    """The matrix rule for a missing weight file: warn with its message, record the baseline, go on."""
    log.warning("SKIPPED %s (max_keypoints=%s): %s", baseline, budget, exc)
    skipped.append(baseline)


def plan_cells(
    matrix,
    out_dir,
    *,
    pairset_root: str | Path | None = None,
    weights_dir: str | None = None,
    skipped: list | None = None,
) -> list[RunPlan]:
    """The plan of every (pair set x baseline x keypoint budget x estimator) cell, in run order.

    Both engines (``run_matrix`` and ``forestbench.distributed``) run exactly these cells. A cell
    whose baseline misses a weight file is left out through :func:`skip_for_weights` (appended to
    ``skipped`` when given); every other planning error is raised.
    """
    m = load_matrix(matrix) if not isinstance(matrix, dict) else matrix
    mpath = Path(m.get("_path", "matrix.toml"))
    root = Path(pairset_root) if pairset_root is not None else mpath.parent
    skipped = skipped if skipped is not None else []
    plans = []
    for ps_path in [_resolve_pairset(e, root, mpath) for e in m["pairsets"]]:
        ps = open_pairset(ps_path)
        for baseline in m["baselines"]:
            for budget in _budgets(m, baseline):
                conf = _run_conf(m, baseline, budget, weights_dir)
                for estimator in m["estimators"]:
                    try:
                        plans.append(
                            plan_run(
                                ps_path,
                                _baseline_name(baseline, mpath),
                                conf,
                                estimator,
                                m.get("ransac_th_px"),
                                out_dir,
                                pairset=ps,
                                **plan_options(m),
                            )
                        )
                    except WeightsError as exc:
                        skip_for_weights(skipped, baseline, exc, budget)
    return plans


def run_matrix(
    matrix,
    out_dir,
    *,
    overwrite: bool = False,
    pairset_root: str | Path | None = None,
    weights_dir: str | None = None,
    progress: bool = True,
    skipped: list | None = None,
    workers: int = 1,
    threads: int | None = None,
) -> list[str]:
    """Run every (pair set x baseline x keypoint budget x estimator) of a matrix; returns the run ids.

    matrix: a TOML path or a :func:`validate_matrix` dict. A baseline whose weight files are
    missing is skipped with a warning naming the file (a single run raises instead) and appended
    to ``skipped`` when given; every other error stops the matrix. workers: as in ``evaluate``;
    threads: as in :func:`execute_plan` (None: the CLI's default).
    """
    run_ids, overwritten = [], set()
    skipped = skipped if skipped is not None else []
    for plan in plan_cells(
        matrix, out_dir, pairset_root=pairset_root, weights_dir=weights_dir, skipped=skipped
    ):
        # Runs that share a cache (two estimators, two matchers of one extractor) recompute it once.
        fresh, fresh_features = (
            overwrite and p not in overwritten for p in (plan.cache_path, plan.features_path)
        )
        overwritten |= {plan.cache_path, plan.features_path}
        try:
            run_ids.append(
                execute_plan(
                    plan,
                    overwrite=fresh,
                    overwrite_features=fresh_features,
                    recompute=overwrite,
                    progress=progress,
                    workers=workers,
                    threads=threads,
                ).run_id
            )
        except WeightsError as exc:  # when the model is built
            skip_for_weights(skipped, plan.baseline, exc, plan.conf.get("max_keypoints"))
    if skipped:
        log.warning("skipped for missing weights: %s", ", ".join(sorted(set(skipped))))
    return run_ids
