"""The runner's public names in one place; the code is in :mod:`forestbench.run` (one job per module).

Stable imports for scripts and other modules: ``from forestbench.runner import run_benchmark``
and the other names of ``__all__`` keep working; new code may import from ``forestbench.run``.
"""

from .metrics.pairs import PER_PAIR_COLUMNS
from .run import (
    CACHE_KIND,
    CACHE_SCHEMA_VERSION,
    MATCH_DTYPE_DENSE,
    MATCH_DTYPE_SPARSE,
    ExportStats,
    RunPlan,
    RunResult,
    evaluate,
    execute_plan,
    export_predictions,
    load_matrix,
    plan_run,
    read_features,
    read_matches,
    run_benchmark,
    run_benchmark_detailed,
    run_matrix,
    run_row,
    select_pairs,
    set_threads,
    validate_matrix,
    weights_digests,
)

__all__ = [
    "CACHE_KIND", "CACHE_SCHEMA_VERSION", "MATCH_DTYPE_DENSE", "MATCH_DTYPE_SPARSE", "PER_PAIR_COLUMNS",
    "ExportStats", "RunPlan", "RunResult", "evaluate", "execute_plan", "export_predictions", "load_matrix",
    "plan_run", "read_features", "read_matches", "run_benchmark", "run_benchmark_detailed", "run_matrix",
    "run_row", "select_pairs", "set_threads", "validate_matrix", "weights_digests",
]
