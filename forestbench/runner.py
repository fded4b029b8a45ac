"""The runner's public names (every name of ``forestbench.run.__all__``, plus ``PER_PAIR_COLUMNS``) for
scripts and other modules that import ``forestbench.runner``; the code is in :mod:`forestbench.run`."""

from .metrics.pairs import PER_PAIR_COLUMNS  # noqa: F401
from .run import *  # noqa: F401,F403
from .run import __all__ as _RUN_NAMES

__all__ = [*_RUN_NAMES, "PER_PAIR_COLUMNS"]
