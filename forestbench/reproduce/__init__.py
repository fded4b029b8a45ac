"""Reproducing a publication's tables with one command: `forestbench reproduce paper` (docs/protocols.md).

    from forestbench.reproduce import PaperOptions, reproduce_paper
    report = reproduce_paper(PaperOptions(out=Path("paper"), tartanair=Path("/data/tartanair")))

``paper.py`` runs the steps (protocol pair sets, the matching matrix, the VO protocols, the paper's
tables and the site); ``plan.py`` says what they would run and how long, computing nothing.
"""

from __future__ import annotations

from .paper import PAPER_BASELINES, PaperOptions, PaperReport, reproduce_paper
from .plan import plan_paper

__all__ = ["PAPER_BASELINES", "PaperOptions", "PaperReport", "plan_paper", "reproduce_paper"]
