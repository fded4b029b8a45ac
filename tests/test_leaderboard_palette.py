"""leaderboard.palette: a method's colour depends on its name only."""

import re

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
