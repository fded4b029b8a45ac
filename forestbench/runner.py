"""The runner's public names in one place; the code is in :mod:`forestbench.run` (one job per module).

``from forestbench.runner import run_benchmark`` (and every name of ``forestbench.run.__all__``,
plus ``PER_PAIR_COLUMNS``) keeps working for scripts and other modules.
"""

from .metrics.pairs import PER_PAIR_COLUMNS  # noqa: F401
from .run import *  # noqa: F401,F403
from .run import __all__ as _RUN_NAMES

__all__ = [*_RUN_NAMES, "PER_PAIR_COLUMNS"]
