"""The benchmark runner: stage 1 exports predictions to a cache, stage 2 evaluates from it only.

Modules, one job each: ``plan`` (what a run computes and where), ``predictions`` (the cache
schema), ``export`` (stage 1), ``evaluate`` (stage 2), ``provenance`` (the runs.parquet row),
``benchmark`` (one run end to end), ``matrix`` (matrix TOML). The per-pair metrics themselves
are in ``forestbench.run.pairs``. docs/architecture.md follows one pair through them.
"""

from .benchmark import RunResult, execute_plan, run_benchmark, run_benchmark_detailed
from .evaluate import evaluate
from .export import ExportStats, export_predictions
from .matrix import MATRIX_KEYS, load_matrix, plan_cells, run_matrix, validate_matrix
from .plan import RunPlan, plan_run, select_pairs, weights_digests
from .predictions import (
    CACHE_KIND,
    CACHE_SCHEMA_VERSION,
    FEATURES_KIND,
    MATCH_DTYPE_DENSE,
    MATCH_DTYPE_SPARSE,
    done_items,
    is_done,
    open_cache,
    read_cache,
    read_features,
    read_matches,
    write_features,
    write_matches,
)
from .provenance import run_row, set_threads

__all__ = [
    "CACHE_KIND",
    "CACHE_SCHEMA_VERSION",
    "FEATURES_KIND",
    "MATCH_DTYPE_DENSE",
    "MATCH_DTYPE_SPARSE",
    "MATRIX_KEYS",
    "ExportStats",
    "RunPlan",
    "RunResult",
    "done_items",
    "evaluate",
    "execute_plan",
    "export_predictions",
    "is_done",
    "load_matrix",
    "open_cache",
    "plan_cells",
    "plan_run",
    "read_cache",
    "read_features",
    "read_matches",
    "run_benchmark",
    "run_benchmark_detailed",
    "run_matrix",
    "run_row",
    "select_pairs",
    "set_threads",
    "validate_matrix",
    "weights_digests",
    "write_features",
    "write_matches",
]
