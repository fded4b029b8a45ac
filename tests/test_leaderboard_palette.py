"""leaderboard.palette: a method's colour depends on its name only."""

import re
from pathlib import Path

from forestbench.leaderboard.palette import BUILTIN_COLOURS, method_colour, method_key


def test_builtin_colours_are_distinct_and_fixed():
    assert len(set(BUILTIN_COLOURS.values())) == len(BUILTIN_COLOURS)
    assert method_colour("sift-nn") == BUILTIN_COLOURS["sift-nn"]
    assert method_colour("SuperPoint + LightGlue") == BUILTIN_COLOURS["superpoint-lightglue"]


def test_other_names_get_a_stable_valid_colour():
    a = method_colour("my-orb")
    assert re.fullmatch(r"#[0-9a-f]{6}", a)
    assert method_colour("my-orb") == a == method_colour("My ORB")  # the key, not the spelling
    assert method_colour("my-orb2") != a
    assert method_key("SuperPoint+LightGlue") == "superpoint-lightglue"


def _with_extra_method(results: Path, name: str) -> Path:
    """The same results folder plus one more matching run (a copy of the first run, as ``name``)."""
    import pandas as pd

    runs = pd.read_parquet(results / "runs.parquet")
    first = runs.iloc[[0]].assign(run_id="x-extra", baseline=name)
    pd.concat([runs, first], ignore_index=True).to_parquet(results / "runs.parquet", index=False)
    for table in ("per_pair", "summary"):
        df = pd.read_parquet(results / f"{table}.parquet")
        extra = df[df["run_id"] == runs["run_id"].iloc[0]].assign(run_id="x-extra")
        pd.concat([df, extra], ignore_index=True).to_parquet(results / f"{table}.parquet", index=False)
    return results


def test_a_method_keeps_its_colour_when_another_method_joins_the_page(tmp_path):
    """Every plot draws a method in method_colour(name): adding a baseline (sorted before all the
    others) changes no other method's colour."""
    from test_leaderboard_chromium import _svg_colours, demo_like_results

    from forestbench.leaderboard import build_site

    colours = []
    for k, extra in enumerate((None, "aaa-first-nn")):
        res = demo_like_results(tmp_path / f"r{k}")
        if extra:
            _with_extra_method(res, extra)
        site = build_site([res], tmp_path / f"s{k}").parent
        seen: dict[str, set[str]] = {}
        for svg in sorted((site / "plots").glob("*.svg")):
            for method, cs in _svg_colours(svg.read_text(encoding="utf-8")).items():
                seen.setdefault(method, set()).update(cs)
        colours.append(seen)
    before, after = colours
    assert after["aaa-first-nn"] == {method_colour("aaa-first-nn")}
    for method, cs in before.items():
        assert cs == after[method] == {method_colour(method)}, method


def test_a_disk_row_says_its_keypoints_are_whole_pixels_in_its_details(tmp_path):
    from test_leaderboard_chromium import demo_like_results

    from forestbench.leaderboard import load_reported
    from forestbench.leaderboard.matching_tables import WHOLE_PIXEL_NOTE
    from forestbench.leaderboard.results import load_results
    from forestbench.leaderboard.tables import build_tables

    res = _with_extra_method(demo_like_results(tmp_path / "r"), "disk-lightglue")
    (pose,) = [t for t in build_tables(load_results([res]), load_reported()) if t.id == "pose-synthetic"]
    notes = {r.cells["method"].text: dict(r.extra).get("Keypoints") for r in pose.rows}
    assert notes.pop("disk-lightglue") == WHOLE_PIXEL_NOTE
    assert set(notes.values()) == {None}
