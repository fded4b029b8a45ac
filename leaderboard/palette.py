"""A method's colour on the leaderboard: :mod:`forestbench.core.palette` (one colour per name, shared with
the VO figures, which cannot import the leaderboard)."""

from forestbench.core.palette import BUILTIN_COLOURS, method_colour, method_key

__all__ = ["BUILTIN_COLOURS", "method_colour", "method_key"]
