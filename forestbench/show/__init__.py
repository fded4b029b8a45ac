"""Look at the matches: draw runs' cached matches on a pair (``forestbench show``) and the site's pair pages.

Reads the runs' caches and tables (never recomputes a match or a pose error); the drawing itself is
``draw.draw_pairs`` (a matplotlib Figure: ``forestbench show``, ``show_figure``) or ``draw.render_pairs``
(an RGB image drawn with OpenCV: the site's pair pages). Layer: above run/ and leaderboard/, below the CLI.
"""

from .matches import CORRECT, EPI_TH, REPROJ_TH_PX, UNLABELLED, WRONG, PairDrawing, RunRef, classify_matches
from .select import gallery_pairs, most_different, ranked_pairs

__all__ = [
    "CORRECT",
    "EPI_TH",
    "REPROJ_TH_PX",
    "UNLABELLED",
    "WRONG",
    "PairDrawing",
    "RunRef",
    "classify_matches",
    "gallery_pairs",
    "most_different",
    "ranked_pairs",
]
