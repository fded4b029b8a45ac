"""`forestbench show` and the site's pair pages: match labels on known geometry, colours read back
from the rendered pixels (the matplotlib Figure and the OpenCV drawing of the site), the pairs a
gallery and a comparison pick, the stored inlier masks, the CLI and the pages on real runs of a
small synthetic pair set (drawn once, reused on a rebuild), and the pages in Chromium."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_hex, to_rgb

from forestbench.leaderboard.palette import method_colour
from forestbench.show import CORRECT, UNLABELLED, WRONG, classify_matches, gallery_pairs, most_different
from forestbench.show.draw import (
    LABEL_COLOURS,
    OUTLIER_ALPHA,
    TITLE_PX,
    canvas,
    draw_pairs,
    render_pairs,
    render_rgb,
)
from forestbench.show.matches import PairDrawing, RunRef

# A plane at 10 m in front of camera 0; camera 1 is 1 m to its right (X_cam1 = X_cam0 - (1, 0, 0)),
# so a pixel (u, v) of image 0 is at (u - f * 1 / 10, v) = (u - 10, v) in image 1 (f = 100 px).
F, CX, CY, W, H = 100.0, 100.0, 75.0, 200, 150
K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]])
T_0to1 = np.eye(4)
T_0to1[0, 3] = -1.0


def _depth() -> np.ndarray:
    d = np.full((H, W), 10.0, np.float32)
    d[:, 150:] = np.nan  # no depth on the right: matches from there are unlabelled
    return d


def test_labels_by_depth_reprojection_match_the_hand_computed_projection():
    kpts0 = np.array([[50.0, 40.0], [60.0, 100.0], [170.0, 60.0], [80.0, 20.0]])
    kpts1 = np.array(
        [
            [40.0, 40.0],  # exactly u - 10: correct
            [50.0 + 20.0, 100.0],  # 20 px off: wrong
            [160.0, 60.0],  # no depth under kpts0: unlabelled
            [70.0 + 2.9, 20.0],  # 2.9 px off: correct at 3 px, wrong at 1 px
        ]
    )
    labels, how = classify_matches(kpts0, kpts1, K, K, T_0to1, _depth(), size1_wh=(W, H))
    assert labels.tolist() == [CORRECT, WRONG, UNLABELLED, CORRECT] and how == "reproj<=3px"
    strict, _ = classify_matches(kpts0, kpts1, K, K, T_0to1, _depth(), size1_wh=(W, H), reproj_th_px=1.0)
    assert strict.tolist() == [CORRECT, WRONG, UNLABELLED, WRONG]


def test_labels_by_epipolar_error_without_depth():
    # a sideways translation: epipolar lines are the image rows, so any shift along a row is correct
    kpts0 = np.array([[50.0, 40.0], [60.0, 100.0], [170.0, 60.0]])
    kpts1 = np.array([[10.0, 40.0], [60.0, 120.0], [100.0, 60.0]])
    labels, how = classify_matches(kpts0, kpts1, K, K, T_0to1, None)
    # 20 px off the row is |dy| / f = 0.2 in normalised units: far beyond 1e-3
    assert labels.tolist() == [CORRECT, WRONG, CORRECT] and how == "epi<0.001"
    # a zero-baseline pair has no epipolar geometry: nothing can be called correct
    labels, _ = classify_matches(kpts0, kpts1, K, K, np.eye(4), None)
    assert labels.tolist() == [WRONG, WRONG, WRONG]


def _drawing(labels, baseline="disk-lightglue") -> PairDrawing:
    grey = np.full((H, W, 3), 128, np.uint8)
    kpts0 = np.array([[50.0, 40.0], [50.0, 110.0]], np.float32)
    kpts1 = np.array([[40.0, 40.0], [70.0, 110.0]], np.float32)
    run = RunRef("r" * 16, baseline, "h", Path("ps.h5"), Path("c.h5"), "poselib", 0.5, 0, 1024)
    return PairDrawing(
        run, 3, "a/000", "a/001", 1, 0.8, grey, grey, kpts0, kpts1, np.asarray(labels, np.int8),
        np.array([True, True]), 1.5, "reproj<=3px",
    )  # fmt: skip


def _pixel(rgb: np.ndarray, x: float, y: float) -> np.ndarray:
    """The rendered colour at drawing pixel (x, y) of the first panel (one figure pixel per image pixel)."""
    return rgb[int(round(TITLE_PX + y)), int(round(x))].astype(float) / 255.0


def _matplotlib(drawings, **kw) -> np.ndarray:
    return render_rgb(draw_pairs(drawings, **kw))


#: Both drawings of a pair: the Figure of `forestbench show` / show_figure, the site's OpenCV image.
RENDERERS = pytest.mark.parametrize("render", [_matplotlib, render_pairs], ids=["matplotlib", "opencv"])


@RENDERERS
def test_a_correct_match_is_drawn_green_and_a_wrong_one_red(render):
    d = _drawing([CORRECT, WRONG])
    rgb = render([d], linewidth=4.0, antialiased=False)
    _, offset = canvas(d.image0, d.image1, False)
    assert rgb.shape[:2] == (H + TITLE_PX, 2 * W + int(offset[0] - W))
    for k, label in enumerate((CORRECT, WRONG)):
        (x0, y0), (x1, y1) = d.kpts0[k], d.kpts1[k] + offset
        mid = _pixel(rgb, (x0 + x1) / 2, (y0 + y1) / 2)
        assert np.abs(mid - to_rgb(LABEL_COLOURS[label])).max() < 0.05, (label, mid)
    # the background far from any line stays the image's grey
    assert np.abs(_pixel(rgb, 20, 140) - 128 / 255).max() < 0.02
    # swapping the labels swaps the colours: the colour comes from the label, not the position
    rgb = render([_drawing([WRONG, UNLABELLED])], linewidth=4.0, antialiased=False)
    (x0, y0), (x1, y1) = d.kpts0[1], d.kpts1[1] + offset
    assert np.abs(_pixel(rgb, (x0 + x1) / 2, y0) - to_rgb(LABEL_COLOURS[UNLABELLED])).max() < 0.05


def test_the_opencv_drawing_fades_outliers_and_dots_inliers():
    d = _drawing([CORRECT, CORRECT])
    d.inliers = np.array([True, False])
    rgb = render_pairs([d], linewidth=4.0, antialiased=False)
    _, offset = canvas(d.image0, d.image1, False)
    green, grey = np.array(to_rgb(LABEL_COLOURS[CORRECT])), 128 / 255
    (x0, y0), x1 = d.kpts0[1], d.kpts1[1][0] + offset[0]
    faded = OUTLIER_ALPHA * green + (1 - OUTLIER_ALPHA) * grey  # the outlier, blended over the image
    assert np.abs(_pixel(rgb, (x0 + x1) / 2, y0) - faded).max() < 0.02
    # the inlier has a dot at each end (wider than its line), the outlier none
    (a0, b0), (a1, b1) = d.kpts0[0], d.kpts1[0] + offset
    for x, y in ((a0, b0 - 4), (a1, b1 - 4)):
        assert np.abs(_pixel(rgb, x, y) - green).max() < 0.05
    assert np.abs(_pixel(rgb, x0, y0 - 4) - grey).max() < 0.02


def test_the_opencv_drawing_is_scaled_to_its_width_and_its_title_fits():
    d = _drawing([CORRECT, WRONG])
    d.name0 = "a/" + "long-frame-name-" * 6  # a title line wider than the panel
    rgb = render_pairs([d, _drawing([WRONG, CORRECT], "sift-nn")], width_px=300)
    panel_w = 150
    assert rgb.shape[1] == 300 and rgb.shape[0] == TITLE_PX + round(H * panel_w / (2 * W + 8))
    # the first title is clipped to its panel: the second panel's title band left of its text is white
    band = rgb[:TITLE_PX, panel_w : panel_w + 3]
    assert (band == 255).all()


def test_wide_images_are_stacked_and_others_side_by_side():
    from forestbench.show.draw import GAP_PX, stacked

    wide, normal = np.zeros((100, 400, 3), np.uint8), np.zeros((H, W, 3), np.uint8)
    assert stacked(wide, wide) and not stacked(normal, normal)
    img, offset = canvas(wide, wide, True)
    assert img.shape[:2] == (200 + GAP_PX, 400) and offset.tolist() == [0.0, 100.0 + GAP_PX]
    img, offset = canvas(normal, normal, False)
    assert img.shape[:2] == (H, 2 * W + GAP_PX) and offset.tolist() == [W + GAP_PX, 0.0]


def test_panels_take_the_methods_palette_colour():
    fig = draw_pairs([_drawing([CORRECT, WRONG], "disk-lightglue"), _drawing([CORRECT, WRONG], "sift-nn")])
    for ax, name in zip(fig.axes, ("disk-lightglue", "sift-nn")):
        assert to_hex(ax.spines["top"].get_edgecolor()) == method_colour(name)
        title = ax._left_title  # set_title(loc="left")'s Text
        assert to_hex(title.get_color()) == method_colour(name)
        assert "pose error 1.50°" in title.get_text() and "1 correct, 1 wrong" in title.get_text()
    # the OpenCV drawing: frames (the images' outer pixels) and title text in the same colours
    rgb = render_pairs(
        [_drawing([CORRECT, WRONG], "disk-lightglue"), _drawing([CORRECT, WRONG], "sift-nn")],
        antialiased=False,
    )
    panel_w = rgb.shape[1] // 2
    for c, name in enumerate(("disk-lightglue", "sift-nn")):
        want = np.array(to_rgb(method_colour(name))) * 255
        assert np.abs(rgb[TITLE_PX + H // 2, c * panel_w + 1] - want).max() <= 1
        title = rgb[:TITLE_PX, c * panel_w : (c + 1) * panel_w].reshape(-1, 3)
        ink = title[(title != 255).any(axis=1)].astype(float)
        # OpenCV blends text into the white band: every text pixel lies between white and the colour
        t = ((255 - ink) @ (255 - want)) / ((255 - want) @ (255 - want))
        assert len(ink) > 200 and t.max() > 0.9
        assert np.abs(255 - t[:, None] * (255 - want) - ink).max() <= 3
    # the label colours stay apart from every method colour, so a line never reads as a method
    from forestbench.leaderboard.palette import BUILTIN_COLOURS

    assert not set(LABEL_COLOURS.values()) & set(BUILTIN_COLOURS.values())


def _per_pair(errs, precs=None) -> pd.DataFrame:
    n = len(errs)
    return pd.DataFrame(
        {
            "pair_idx": np.arange(n) * 10,  # pair indices that are not row numbers
            "pose_err_deg": np.asarray(errs, float),
            "reproj_prec@3px": np.asarray(precs if precs is not None else [0.5] * n, float),
            "epi_prec@1e-3": np.full(n, 0.1),
        }
    )


def test_gallery_picks_worst_median_best_by_pose_error_then_precision():
    errs = [5.0, np.inf, 0.5, 9.0, 1.0, 2.0, np.inf, 3.0, 4.0, 0.5, 7.0]
    precs = [0.5, 0.1, 0.2, 0.5, 0.5, 0.5, 0.4, 0.5, 0.5, 0.9, 0.5]
    picks = gallery_pairs(_per_pair(errs, precs), 2)
    # best: the two 0.5° pairs, the higher precision (pair 90) first
    assert picks["best"] == [90, 20]
    # worst: the failures, the lower precision first (pair 10, 0.1 < pair 60, 0.4)
    assert picks["worst"] == [10, 60]
    # ranked: 90 20 40 50 70 80 0 100 30 60 10; median rank 5 -> ranks 4, 5
    assert picks["median"] == [70, 80]
    # fewer than 3n pairs: three runs of ranks, no pair twice
    small = gallery_pairs(_per_pair([3.0, 1.0, 2.0, 4.0]), 3)
    assert small == {"best": [10, 20], "median": [0], "worst": [30]}


def test_most_different_pairs_count_a_failure_as_180_degrees():
    a = _per_pair([1.0, 2.0, 3.0, np.inf])
    b = _per_pair([1.5, 40.0, 3.0, 10.0]).iloc[[3, 0, 1]]  # another order, pair 20 missing
    got = most_different(a, b, 2)
    assert got == [(30, 180.0, 10.0), (10, 2.0, 40.0)]


# ------------------------------------------------------------------ real runs on a synthetic pair set


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    """Two runs (sift-nn, orb-nn) on a 6-frame synthetic pair set with depth."""
    from forestbench.cli import main

    from helpers import build_synth_pairset

    root = tmp_path_factory.mktemp("show")
    ps = build_synth_pairset(root, frames=6, dynamic=False)
    for b in ("sift-nn", "orb-nn"):
        assert main(["-q", "run", "--pairset", str(ps), "--baseline", b, "--out", str(root / "res")]) == 0
    return root, ps


def test_show_figure_reads_the_runs_caches(runs_dir):
    from forestbench.run.results import read_table
    from forestbench.show.figure import show_figure

    root, ps = runs_dir
    pp = read_table(root / "res", "per_pair")
    fig = show_figure(root / "res", ps, ["sift-nn", "orb-nn"], different=1)
    assert len(fig.axes) == 2
    titles = [ax.get_title(loc="left") for ax in fig.axes]
    assert titles[0].startswith("pair ") and "sift-nn" in titles[0] and "orb-nn" in titles[1]
    # the match count in the title is the run's stored n_matches of that pair
    p = int(re.match(r"pair (\d+)", titles[0]).group(1))
    runs = read_table(root / "res", "runs").set_index("baseline")
    stored = pp[(pp["run_id"] == runs.loc["sift-nn", "run_id"]) & (pp["pair_idx"] == p)].iloc[0]
    assert f"\n{int(stored['n_matches'])} matches (" in titles[0]
    assert f"· {int(stored['n_inliers'])} inliers" in titles[0]
    # --worst 2 draws two rows of one panel
    assert len(show_figure(root / "res", ps, ["orb-nn"], worst=2).axes) == 2


def test_drawings_take_the_inlier_masks_stage_2_stored(runs_dir, tmp_path, monkeypatch, caplog):
    import dataclasses
    import logging
    import shutil

    from forestbench.loaders.pairset import PairSet
    from forestbench.run.inliers import inliers_path
    from forestbench.run.results import read_table
    from forestbench.show import matches

    root, ps_path = runs_dir
    refs = matches.run_refs(root / "res", read_table(root / "res", "runs"))
    pp = read_table(root / "res", "per_pair")
    ref, other = refs
    assert ref.inliers_path == inliers_path(root / "res", ref.run_id) and ref.inliers_path.is_file()
    rows = pp[(pp["run_id"] == ref.run_id) & (pp["n_inliers"] > 0) & (pp["inlier_ratio"] < 1)]
    row = rows.iloc[0].to_dict()
    p = int(row["pair_idx"])
    estimated, estimate = [], matches.estimate_relative_pose
    monkeypatch.setattr(
        matches, "estimate_relative_pose", lambda *a, **k: estimated.append(1) or estimate(*a, **k)
    )
    with PairSet.open(ps_path) as ps:
        stored = matches.pair_drawing(ps, ref, p, row)
        assert estimated == [] and int(stored.inliers.sum()) == row["n_inliers"] and not stored.inliers.all()
        # a run evaluated before the masks were stored (no file): re-estimated, the same mask
        old = dataclasses.replace(ref, inliers_path=tmp_path / "absent.h5")
        assert np.array_equal(matches.pair_drawing(ps, old, p, row).inliers, stored.inliers)
        assert estimated == [1]
        # another run's file is refused with a warning naming it, and the mask re-estimated
        shutil.copyfile(other.inliers_path, tmp_path / "other.h5")
        wrong = dataclasses.replace(ref, inliers_path=tmp_path / "other.h5")
        with caplog.at_level(logging.WARNING, logger="forestbench.show.matches"):
            assert np.array_equal(matches.pair_drawing(ps, wrong, p, row).inliers, stored.inliers)
        assert estimated == [1, 1] and "other.h5: inlier masks of another run" in caplog.text


def test_an_inlier_file_is_read_only_when_it_fits(tmp_path):
    import h5py

    from forestbench.core.errors import SchemaError
    from forestbench.run.inliers import inliers_config, read_inlier_mask, write_inliers

    path, config = tmp_path / "r.h5", inliers_config("r" * 16, "m" * 16)
    masks = [np.array([True, False, True]), np.zeros(0, bool), np.array([False, True])]
    write_inliers(path, config, [4, 7, 9], masks)
    assert [p.name for p in tmp_path.iterdir()] == ["r.h5"]  # written whole, no temporary left
    for p, m in zip((4, 7, 9), masks):
        assert np.array_equal(read_inlier_mask(path, config, p, len(m)), m)
    with pytest.raises(SchemaError, match="pair 9 has 2 entries, the cache 3 matches"):
        read_inlier_mask(path, config, 9, 3)
    with pytest.raises(SchemaError, match="no inlier mask of pair 5"):
        read_inlier_mask(path, config, 5, 0)
    with pytest.raises(SchemaError, match="another run or matches cache"):
        read_inlier_mask(path, inliers_config("r" * 16, "x" * 16), 4, 3)
    with h5py.File(path, "a") as h5:
        h5.attrs["schema_version"] = 99  # a file of a later forestbench
    with pytest.raises(SchemaError, match="inliers schema_version 99 but this forestbench reads version 1"):
        read_inlier_mask(path, config, 4, 3)
    with pytest.raises(FileNotFoundError):
        read_inlier_mask(tmp_path / "none.h5", config, 4, 3)


def test_show_cli_writes_png_and_svg_and_fails_in_one_line(runs_dir, tmp_path, capsys):
    from forestbench.cli import main

    root, ps = runs_dir
    base = ["show", str(root / "res"), "--pairset", str(ps), "--baseline", "sift-nn"]
    assert main([*base, "--pair", "0", "--out", str(tmp_path / "p0.png")]) == 0
    import cv2

    img = cv2.imread(str(tmp_path / "p0.png"))
    assert img is not None and img.std() > 10
    assert main([*base, "--best", "1", "--width", "400", "--out", str(tmp_path / "b.svg")]) == 0
    assert (tmp_path / "b.svg").read_text().lstrip().startswith("<?xml")
    capsys.readouterr()
    assert main(["show", str(root / "res"), "--pairset", str(ps), "--baseline", "loftr", "--pair", "0",
                 "--out", str(tmp_path / "x.png")]) == 1  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no run of 'loftr'" in err[0] and "sift-nn@2048" in err[0]
    assert main([*base, "--pair", "99", "--out", str(tmp_path / "x.png")]) == 1
    assert "--pair 99" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def _build(root: Path, site: Path, *extra: str) -> str:
    """`forestbench -q leaderboard build ... --no-plots` (no test here looks at the plots) in this
    process, its signal handlers put back as they were; its stdout."""
    import contextlib
    import io
    import signal

    from forestbench.cli import main

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            rc = main(
                ["-q", "leaderboard", "build", str(root / "res"), "--out", str(site), "--no-plots", *extra]
            )
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    assert rc == 0
    return out.getvalue()


@pytest.fixture(scope="module")
def site(runs_dir):
    root, _ = runs_dir
    site = root / "site"
    first = _build(root, site)
    return root, site, first


def test_site_has_a_gallery_per_run_and_reuses_drawings(site):
    import cv2

    from forestbench.run.results import read_table
    from forestbench.show.site import WIDTH_PX

    root, site_dir, first = site
    runs = read_table(root / "res", "runs")
    index = (site_dir / "index.html").read_text()
    for rid in runs["run_id"]:
        page = site_dir / "pairs" / f"{rid}.html"
        assert page.is_file() and f'href="pairs/{rid}.html"' in index
        html = page.read_text()
        for kind in ("worst", "median", "best"):
            assert f'id="{kind}"' in html
        for src in re.findall(r'<img src="([^"]+)"', html):
            assert (page.parent / src).is_file()
            assert cv2.imread(str(page.parent / src)).shape[1] == WIDTH_PX
    compare = (site_dir / "pairs" / "compare-synth.html").read_text()
    assert compare.count('<div class="row">') == 2  # best run vs the other, COMPARE_PAIRS pairs
    drawn = int(re.search(r"(\d+) drawn", first).group(1))
    assert drawn > 0
    again = _build(root, site_dir)
    assert re.search(r"0 drawn, (\d+) reused", again).group(1) == str(drawn)
    # --no-pairs: no links, and the drawings of the earlier build are left alone
    _build(root, site_dir, "--no-pairs")
    assert 'class="pairs-link"' not in (site_dir / "index.html").read_text()
    assert any((site_dir / "pairs" / "img").iterdir())


def test_chromium_loads_the_gallery_and_comparison_images(site, tmp_path):
    from test_leaderboard_chromium import _console_errors, _run

    root, site_dir, _ = site
    from forestbench.run.results import read_table

    rid = read_table(root / "res", "runs")["run_id"].iloc[0]
    for page in (site_dir / "pairs" / f"{rid}.html", site_dir / "pairs" / "compare-synth.html"):
        proc = _run(
            tmp_path, page.as_uri(), "--dump-dom", "--window-size=1400,6000", "--virtual-time-budget=5000"
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert _console_errors(proc.stderr) == []
        body = re.search(r"<body([^>]*)>", proc.stdout).group(1)
        total = int(re.search(r'data-images="(\d+)"', body).group(1))
        loaded = re.search(r'data-images-loaded="(\d+)"', body)
        assert total > 0 and loaded and int(loaded.group(1)) == total, body
        assert 'data-images-broken="0"' in body
