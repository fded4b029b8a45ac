"""``show_figure``: the Python side of ``forestbench show`` -- results folder + pair set in, a Figure out."""

from __future__ import annotations

from pathlib import Path

from forestbench.core.errors import ConfigError, InputError
from forestbench.loaders.pairset import PairSet
from forestbench.run.results import read_table

from .draw import draw_pairs
from .matches import EPI_TH, REPROJ_TH_PX, RunRef, choose_run, pair_drawing, run_refs
from .select import most_different, ranked_pairs


def run_rows(results_dir: str | Path, run: RunRef):
    """The per_pair.parquet rows of one run, indexed by pair_idx."""
    pp = read_table(results_dir, "per_pair")
    if not len(pp):
        raise InputError("per_pair.parquet missing or empty", Path(results_dir) / "per_pair.parquet")
    return pp[pp["run_id"] == run.run_id].reset_index(drop=True)


def resolve_pair(ps: PairSet, spec: str | int) -> int:
    """A pair index from ``IDX`` or a frame name ``NAME0`` (its first pair) or ``NAME0:NAME1``."""
    text = str(spec)
    if text.lstrip("-").isdigit():
        idx = int(text)
        if not 0 <= idx < len(ps):
            raise ConfigError(f"--pair {idx}: {ps.path} has pairs 0..{len(ps) - 1}")
        return idx
    name0, _, name1 = text.partition(":")
    for p in range(len(ps)):
        a, b = (ps.frame_names[int(i)] for i in ps.pair_frames[p])
        if a == name0 and (not name1 or b == name1):
            return p
    raise ConfigError(
        f"--pair {text!r}: no pair of {ps.path} has frames named so (IDX, NAME0 or NAME0:NAME1)"
    )


def pick_pairs(rows: list, *, pair=None, worst=None, best=None, different=None, ps=None) -> list[int]:
    """Pair indices to draw: ``pair`` (one), the first run's ``worst``/``best`` N by pose error, or the
    ``different`` N where the first two runs' pose errors differ most. rows: per-run per_pair frames."""
    chosen = [x is not None for x in (pair, worst, best, different)]
    if sum(chosen) != 1:
        raise ConfigError("give exactly one of --pair, --worst N, --best N, --different N")
    if pair is not None:
        return [resolve_pair(ps, pair)]
    n = int(worst or best or different)
    if n < 1:
        raise ConfigError(f"the number of pairs must be >= 1, got {n}")
    if different is not None:
        if len(rows) < 2:
            raise ConfigError("--different compares two runs: give --baseline twice")
        return [p for p, _, _ in most_different(rows[0], rows[1], n)]
    ranked = ranked_pairs(rows[0])
    return ranked[:n] if best is not None else ranked[::-1][:n]


def show_figure(
    results_dir: str | Path,
    pairset_path: str | Path,
    baselines: list[str],
    *,
    pair: str | int | None = None,
    worst: int | None = None,
    best: int | None = None,
    different: int | None = None,
    max_keypoints: int | None = None,
    run_id: str | None = None,
    source_root: str | Path | None = None,
    width_px: int | None = None,
    reproj_th_px: float = REPROJ_TH_PX,
    epi_th: float = EPI_TH,
):
    """A matplotlib Figure of the runs of ``baselines`` (one panel each, side by side) on the chosen
    pairs of the pair set (one row each), drawn from the runs' caches in ``results_dir``."""
    if not baselines:
        raise ConfigError("name at least one --baseline")
    results_dir = Path(results_dir)
    runs = read_table(results_dir, "runs")
    if not len(runs):
        raise InputError(
            "runs.parquet missing or empty (not a results folder?)", results_dir / "runs.parquet"
        )
    refs = run_refs(results_dir, runs)
    with PairSet.open(pairset_path, source_root=source_root) as ps:
        where = str(results_dir)
        chosen = [
            choose_run(refs, ps.config_hash, b, max_keypoints=max_keypoints, run_id=run_id, where=where)
            for b in baselines
        ]
        rows = [run_rows(results_dir, r) for r in chosen]
        pairs = pick_pairs(rows, pair=pair, worst=worst, best=best, different=different, ps=ps)
        grid = []
        for p in pairs:
            row = []
            for run, pp in zip(chosen, rows):
                hit = pp[pp["pair_idx"] == p]
                rec = hit.iloc[0].to_dict() if len(hit) else {}
                row.append(pair_drawing(ps, run, p, rec, reproj_th_px=reproj_th_px, epi_th=epi_th))
            grid.append(row)
    return draw_pairs(grid, width_px=width_px)
