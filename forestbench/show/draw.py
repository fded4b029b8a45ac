"""Draw one or more runs' matches on a pair: a matplotlib Figure (``draw_pairs``, what ``forestbench
show`` and ``show_figure`` give) or an RGB image drawn with OpenCV (``render_pairs``, the site's
drawings: several times faster, the same layout and colours).

Each run is one panel: the two images side by side (stacked when they are wide), matches as lines
coloured by their label, RANSAC inliers marked with a dot at both ends, a frame and title in the
method's colour (``leaderboard.palette``, the plots' colours). Runs on one pair sit side by side,
one row per pair, so two runs on a pair read as one comparison.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forestbench.core.cache import atomic_path
from forestbench.core.errors import ConfigError
from forestbench.leaderboard.palette import method_colour

from .matches import CORRECT, UNLABELLED, WRONG, PairDrawing, format_pose_err

#: Line colours of the match labels (chosen apart from every method colour of the palette).
LABEL_COLOURS = {CORRECT: "#00e000", WRONG: "#ff0000", UNLABELLED: "#ffd000"}
LABEL_NAMES = {CORRECT: "correct", WRONG: "wrong", UNLABELLED: "unlabelled"}
#: Images wider than this (width / height) are stacked instead of placed side by side.
STACK_ASPECT = 1.6
#: Pixels between the two images of a panel.
GAP_PX = 8
#: Title height of a panel, in pixels of the drawing.
TITLE_PX = 58
#: Outliers are drawn this opaque and this much thinner than inliers.
OUTLIER_ALPHA, OUTLIER_WIDTH = 0.55, 0.6
#: render_pairs: the title's font scale (OpenCV's Hershey simplex; smaller, down to the second, when
#: a line is wider than the panel), its line pitch and first baseline, in pixels of the drawing.
TITLE_FONT_SCALE, TITLE_MIN_SCALE, TITLE_LINE_PX, TITLE_TOP_PX = 0.42, 0.3, 17, 15
#: render_pairs: width of a panel's frame, pixels.
FRAME_PX = 3


def stacked(image0: np.ndarray, image1: np.ndarray) -> bool:
    """Whether a pair's images are drawn one above the other (wide images) rather than side by side."""
    (h0, w0), (h1, w1) = image0.shape[:2], image1.shape[:2]
    return max(w0, w1) / max(h0, h1) > STACK_ASPECT


def canvas(image0: np.ndarray, image1: np.ndarray, stack: bool) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 with both images on white, and the (2,) pixel offset of image 1 in it."""
    (h0, w0), (h1, w1) = image0.shape[:2], image1.shape[:2]
    if stack:
        out = np.full((h0 + GAP_PX + h1, max(w0, w1), 3), 255, np.uint8)
        offset = np.array([0.0, h0 + GAP_PX])
    else:
        out = np.full((max(h0, h1), w0 + GAP_PX + w1, 3), 255, np.uint8)
        offset = np.array([w0 + GAP_PX, 0.0])
    out[:h0, :w0] = image0[..., :3]
    ox, oy = int(offset[0]), int(offset[1])
    out[oy : oy + h1, ox : ox + w1] = image1[..., :3]
    return out, offset


def panel_title(d: PairDrawing) -> str:
    """Three lines: the pair (names, gap, overlap), the run and its pose error, the match counts."""
    counts = ", ".join(
        f"{int((d.labels == k).sum())} {LABEL_NAMES[k]}"
        for k in (CORRECT, WRONG, UNLABELLED)
        if (d.labels == k).any()
    )
    return (
        f"pair {d.pair_idx}: {d.name0} — {d.name1} · gap {d.gap} · overlap {d.overlap:.2f}\n"
        f"{d.run.label} · pose error {format_pose_err(d.pose_err_deg)}\n"
        f"{len(d.labels)} matches ({counts or 'none'}; {d.labelled_by}) · {int(d.inliers.sum())} inliers"
    )


def _grid(drawings) -> list[list[PairDrawing]]:
    """draw_pairs' and render_pairs' ``drawings`` as rows of panels (ValueError when empty)."""
    grid = [list(row) for row in drawings] if drawings and isinstance(drawings[0], list) else [list(drawings)]
    if not grid or not any(grid):
        raise ValueError("nothing to draw")
    return grid


def line_groups(d: PairDrawing):
    """(label, outlier mask, inlier mask) in drawing order: unlabelled first, correct last, since
    correct matches are the many and wrong ones show through at their ends."""
    for label in (UNLABELLED, WRONG, CORRECT):
        sel = d.labels == label
        if sel.any():
            yield label, sel & ~d.inliers, sel & d.inliers


def draw_panel(ax, d: PairDrawing, *, linewidth: float = 1.0, antialiased: bool = True) -> None:
    """Draw one run's matches on one pair into the matplotlib Axes ``ax`` (pixel coordinates)."""
    from matplotlib.collections import LineCollection

    stack = stacked(d.image0, d.image1)
    img, offset = canvas(d.image0, d.image1, stack)
    h, w = img.shape[:2]
    ax.imshow(img, interpolation="bilinear", extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    k0 = np.asarray(d.kpts0, np.float64).reshape(-1, 2)
    k1 = np.asarray(d.kpts1, np.float64).reshape(-1, 2) + offset
    for label, out, inl in line_groups(d):
        colour = LABEL_COLOURS[label]
        for mask, alpha, lw in ((out, OUTLIER_ALPHA, OUTLIER_WIDTH * linewidth), (inl, 1.0, linewidth)):
            if not mask.any():
                continue
            segs = np.stack([k0[mask], k1[mask]], axis=1)
            ax.add_collection(
                LineCollection(segs, colors=colour, linewidths=lw, alpha=alpha, antialiaseds=antialiased)
            )
        if inl.any():
            pts = np.concatenate([k0[inl], k1[inl]])
            ax.plot(pts[:, 0], pts[:, 1], ".", ms=2.5 * linewidth, color=colour, mew=0, zorder=3)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    colour = method_colour(d.run.baseline)
    for spine in ax.spines.values():
        spine.set_edgecolor(colour)
        spine.set_linewidth(3)
    ax.set_title(panel_title(d), fontsize=8, color=colour, loc="left")


def draw_pairs(
    drawings,
    *,
    width_px: int | None = None,
    linewidth: float = 1.0,
    antialiased: bool = True,
):
    """A matplotlib Figure of PairDrawings: a list draws one row of panels (one per run, side by
    side), a list of lists one row per pair. Images are at full resolution unless ``width_px`` sets
    the figure's width in pixels (the drawing is then scaled to it)."""
    from matplotlib.figure import Figure

    grid = _grid(drawings)
    shapes = [
        [canvas(d.image0, d.image1, stacked(d.image0, d.image1))[0].shape[:2] for d in row] for row in grid
    ]
    ph = max(s[0] for row in shapes for s in row) + TITLE_PX
    pw = max(s[1] for row in shapes for s in row)
    rows, cols = len(grid), max(len(row) for row in grid)
    fig_w, fig_h = cols * pw, rows * ph
    dpi = 100.0 if width_px is None else 100.0 * width_px / fig_w
    fig = Figure(figsize=(fig_w / 100.0, fig_h / 100.0), dpi=dpi)
    for r, row in enumerate(grid):
        for c, d in enumerate(row):
            h, w = shapes[r][c]
            # axes in figure fractions: the image area at one drawing pixel per image pixel
            left, top = c * pw / fig_w, 1.0 - (r * ph + TITLE_PX) / fig_h
            ax = fig.add_axes((left, top - h / fig_h, w / fig_w, h / fig_h))
            draw_panel(ax, d, linewidth=linewidth, antialiased=antialiased)
    return fig


def _rgb(colour: str) -> tuple[int, int, int]:
    """``#rrggbb`` as an (r, g, b) tuple of ints (the drawings are RGB arrays)."""
    return tuple(int(colour[i : i + 2], 16) for i in (1, 3, 5))


def ascii_title(text: str) -> str:
    """A title in the characters OpenCV's Hershey fonts have (names outside ASCII become '?')."""
    for a, b in (("—", "-"), ("·", "|"), ("°", " deg")):
        text = text.replace(a, b)
    return text.encode("ascii", "replace").decode()


def render_pairs(
    drawings,
    *,
    width_px: int | None = None,
    linewidth: float = 1.0,
    antialiased: bool = True,
) -> np.ndarray:
    """(H, W, 3) uint8 RGB of PairDrawings drawn with OpenCV, laid out as :func:`draw_pairs` lays them
    out (a list: one row of panels; a list of lists: one row per pair). Each panel is its TITLE_PX
    title band over its images; the images are scaled so the drawing is ``width_px`` wide (None: one
    drawing pixel per image pixel) and the matches drawn at that size, so a downscaled drawing costs
    what its pixels cost. Lines as draw_pairs draws them: label colours, inliers solid with a dot at
    both ends, outliers thinner and OUTLIER_ALPHA opaque; frame and title in the method's colour."""
    import cv2

    grid = _grid(drawings)
    canvases = [[canvas(d.image0, d.image1, stacked(d.image0, d.image1)) for d in row] for row in grid]
    ph = max(img.shape[0] for row in canvases for img, _ in row)
    pw = max(img.shape[1] for row in canvases for img, _ in row)
    cols = max(len(row) for row in grid)
    scale = 1.0 if width_px is None else float(width_px) / (cols * pw)
    cell_w, cell_h = round(pw * scale), round(ph * scale) + TITLE_PX
    out = np.full((len(grid) * cell_h, cols * cell_w, 3), 255, np.uint8)
    line_type = cv2.LINE_AA if antialiased else cv2.LINE_8
    for r, row in enumerate(grid):
        for c, d in enumerate(row):
            img, offset = canvases[r][c]
            if scale != 1.0:
                size = (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale)))
                # area averaging to shrink; it repeats pixels when enlarging, where bilinear does not
                interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
                img = cv2.resize(img, size, interpolation=interp)
            _draw_matches(img, d, offset, scale, linewidth, line_type)
            x0, y0 = c * cell_w, r * cell_h
            h, w = img.shape[:2]
            out[y0 + TITLE_PX : y0 + TITLE_PX + h, x0 : x0 + w] = img
            colour = _rgb(method_colour(d.run.baseline))
            panel = out[y0 + TITLE_PX : y0 + TITLE_PX + h, x0 : x0 + w]
            f = FRAME_PX  # the frame covers the images' outer pixels
            panel[:f], panel[-f:], panel[:, :f], panel[:, -f:] = colour, colour, colour, colour
            out[y0 : y0 + TITLE_PX, x0 : x0 + cell_w] = _title_band(
                ascii_title(panel_title(d)), cell_w, colour, line_type
            )
    return out


#: OpenCV's fixed-point bits for render_pairs' lines and dots: they end at 1/16 px, not whole pixels.
SHIFT = 4


def _fixed_point(kpts, scale: float) -> np.ndarray:
    """(M, 2) int32 of image pixel centres in the canvas scaled by ``scale``, in SHIFT-bit fixed point."""
    k = (np.asarray(kpts, np.float64).reshape(-1, 2) + 0.5) * scale - 0.5
    return np.round(k * (1 << SHIFT)).astype(np.int32)


def _draw_matches(img: np.ndarray, d: PairDrawing, offset, scale: float, linewidth: float, line_type) -> None:
    """Draw d's matches into the canvas ``img`` (scaled by ``scale`` from image pixels), in place."""
    import cv2

    p0 = _fixed_point(d.kpts0, scale)
    p1 = _fixed_point(np.asarray(d.kpts1, np.float64).reshape(-1, 2) + offset, scale)
    segments = np.stack([p0, p1], axis=1)  # (M, 2, 2): one two-point polyline per match
    thin, width = max(1, round(OUTLIER_WIDTH * linewidth)), max(1, round(linewidth))
    dots = []
    for label, outliers, inliers in line_groups(d):
        colour = _rgb(LABEL_COLOURS[label])
        if outliers.any():
            faded = img.copy()
            cv2.polylines(faded, list(segments[outliers]), False, colour, thin, line_type, SHIFT)
            cv2.addWeighted(faded, OUTLIER_ALPHA, img, 1.0 - OUTLIER_ALPHA, 0.0, dst=img)
        if inliers.any():
            cv2.polylines(img, list(segments[inliers]), False, colour, width, line_type, SHIFT)
            dots.append((colour, segments[inliers].reshape(-1, 2)))
    radius = max(1, round(1.25 * linewidth)) << SHIFT
    for colour, pts in dots:  # above every line, as draw_pairs puts them
        for pt in pts.tolist():
            cv2.circle(img, pt, radius, colour, -1, line_type, SHIFT)


def _title_band(text: str, width: int, colour, line_type) -> np.ndarray:
    """(TITLE_PX, width, 3) uint8: a panel's title lines on white, the font shrunk (to no less than
    TITLE_MIN_SCALE, still legible) so the widest line fits, and clipped to the panel beyond that."""
    import cv2

    band = np.full((TITLE_PX, width, 3), 255, np.uint8)
    font, lines, fs = cv2.FONT_HERSHEY_SIMPLEX, text.splitlines(), TITLE_FONT_SCALE
    for _ in range(4):  # a glyph's width is not quite proportional to the scale: shrink until it fits
        widest = max(cv2.getTextSize(t, font, fs, 1)[0][0] for t in lines)
        if widest <= width - 8 or fs <= TITLE_MIN_SCALE:
            break
        fs = max(TITLE_MIN_SCALE, fs * 0.97 * (width - 8) / widest)
    for k, t in enumerate(lines):
        cv2.putText(band, t, (4, TITLE_TOP_PX + k * TITLE_LINE_PX), font, fs, colour, 1, line_type)
    return band


def save_png(rgb: np.ndarray, path, *, overwrite: bool = True) -> None:
    """Write an RGB image (:func:`render_pairs`) to ``path`` as PNG, atomically."""
    with atomic_path(Path(path), overwrite=overwrite) as tmp:
        write_png(rgb, tmp)


def save_figure(fig, path, *, overwrite: bool = True) -> None:
    """Write ``fig`` to ``path`` (.png or .svg, by its suffix) at the figure's dpi, atomically."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in ("png", "svg"):
        raise ConfigError(
            f"{path}: the drawing is written as .png or .svg, not {path.suffix or 'no suffix'!r}"
        )
    with atomic_path(path, overwrite=overwrite) as tmp:
        if fmt == "svg":
            fig.savefig(tmp, format=fmt, dpi=fig.dpi, facecolor="white")
        else:
            write_png(render_rgb(fig), tmp)


def render_rgb(fig) -> np.ndarray:
    """(H, W, 3) uint8 of the figure rendered by Agg at its dpi (what a PNG of it shows)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig.set_facecolor("white")
    canvas_ = FigureCanvasAgg(fig)
    canvas_.draw()
    return np.asarray(canvas_.buffer_rgba())[..., :3].copy()


def png_params() -> list[int]:
    """OpenCV's PNG settings for the drawings: zlib level 1 with run-length matching and the Paeth
    filter on every row (where this OpenCV can choose the filter), measured against level 3 with
    adaptive filters on the demo's drawings: about half the encoding time at the same file size
    (large flat areas, few colours)."""
    import cv2

    params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV 4.10 and later
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_PAETH]
    return params


def write_png(rgb: np.ndarray, path) -> None:
    """Write an RGB image as PNG with fast compression (matplotlib's own PNG writer is several times
    slower, and the site writes dozens of drawings)."""
    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), png_params())
    if not ok:
        raise OSError(f"could not encode the drawing for {path}")
    Path(path).write_bytes(data.tobytes())
