"""`forestbench data`: build pair sets from datasets, inspect them, render synthetic forests."""

from __future__ import annotations

import argparse
import json
import logging

from forestbench.core.errors import ConfigError
from forestbench.loaders.finnforest import build_finnforest_pairset
from forestbench.loaders.hloc_export import export_hloc
from forestbench.loaders.labels import colour_filter_cost
from forestbench.loaders.pairset import PairSet
from forestbench.loaders.protocol_pairsets import build_protocol_pairset
from forestbench.loaders.synthetic import generate
from forestbench.loaders.tartanair import build_tartanair_pairset
from forestbench.protocols import get_protocol

from ..run.plan import select_pairs
from .args import (
    IMAGE_SIDE,
    NON_NEGATIVE,
    POSITIVE,
    FloatRange,
    add_long_command_flags,
    output_dir,
    output_file,
)

logger = logging.getLogger(__name__)

BUILD_STOP_NOTE = "a pair set appears only complete, so none was written; the same command builds it anew"
_BUILD_EPILOG = """\
A pair set is one HDF5 file with frames (image path + sha1, K, pose, depth) and pairs
(frame indices, T_0to1, overlap, gap). Images stay in the dataset folder; the file
records its absolute source root. See docs/datasets.md.

--protocol NAME builds exactly a named protocol (`forestbench protocols` lists them;
docs/protocols.md): its trajectories, cameras (each camera its own group, named in the
frame names), frames and consecutive pairs; --scene, --sequence, --camera, --stride,
--max-gap and --min-overlap choose pairs and are refused with it. A download missing a
trajectory, camera or frame range is refused in one line naming every one of them, unless
--allow-partial, which builds what is there and records the coverage.
"""


def register(sub) -> None:
    p = sub.add_parser(
        "data",
        help="build, inspect and synthesise pair sets",
        description="Build pair sets from TartanAir / FinnForest, inspect them, or render a "
        "synthetic forest in TartanAir layout.",
    )
    dsub = p.add_subparsers(dest="data_command", metavar="DATA_COMMAND")
    dsub.required = True

    b = dsub.add_parser(
        "build",
        help="build a pair set from a dataset folder",
        epilog=_BUILD_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bsub = b.add_subparsers(dest="dataset", metavar="DATASET")
    bsub.required = True

    t = bsub.add_parser(
        "tartanair",
        help="TartanAir v1 (or a synthetic forest in its layout)",
        epilog=_BUILD_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="ROOT is a TartanAir tree (ROOT/ENV/Easy|Hard/Pxxx or ROOT/ENV/ENV/...) "
        "or a single trajectory folder.",
    )
    t.add_argument("root", metavar="ROOT", help="dataset root or one trajectory folder")
    t.add_argument("--out", required=True, type=output_file, metavar="FILE.h5", help="pair-set file to write")
    _protocol_args(t, "tartanair-forest-test")
    t.add_argument(
        "--scene",
        action="append",
        metavar="ENV[/Easy|Hard[/Pxxx]]",
        help="keep only these environments / levels / trajectories (repeatable)",
    )
    t.add_argument(
        "--camera",
        choices=("left", "right"),
        default=None,
        help="which camera's images, depth and poses (default left; left sets record the right "
        "image for stereo inputs)",
    )
    _pair_args(t)
    t.add_argument(
        "--min-overlap",
        type=FloatRange(0.0, 1.0),
        default=None,
        metavar="X",
        help="drop pairs whose covisible fraction of frame-0 pixels is below X (0..1)",
    )
    t.add_argument(
        "--depth-dtype",
        choices=("float16", "float32"),
        default="float16",
        help="stored depth precision (float16: ~0.05%% relative error, half the size)",
    )
    t.add_argument("--overwrite", action="store_true", help="replace FILE.h5 if it exists")
    add_long_command_flags(t, BUILD_THREADS_HELP)
    t.set_defaults(func=_build_tartanair, stop_note=BUILD_STOP_NOTE)

    f = bsub.add_parser(
        "finnforest",
        help="FinnForest rectified stereo sequences (no depth)",
        epilog=_BUILD_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="ROOT holds sequence folders (S01_13Hz, ...) or is one of them.",
    )
    f.add_argument("root", metavar="ROOT", help="FinnForest root or one sequence folder")
    f.add_argument("--out", required=True, type=output_file, metavar="FILE.h5", help="pair-set file to write")
    _protocol_args(f, "finnforest-paper")
    f.add_argument(
        "--sequence", action="append", metavar="S01_13Hz", help="keep only these sequences (repeatable)"
    )
    f.add_argument(
        "--camera", choices=("left", "right"), default=None, help="cam2 (left, the default) or cam3 (right)"
    )
    _pair_args(f)
    f.add_argument("--overwrite", action="store_true", help="replace FILE.h5 if it exists")
    add_long_command_flags(f, BUILD_THREADS_HELP)
    f.set_defaults(func=_build_finnforest, stop_note=BUILD_STOP_NOTE)

    i = dsub.add_parser(
        "info",
        help="summarise a pair-set file",
        description="Print dataset, frames, pairs, schema version, config hash and source root.",
    )
    i.add_argument("file", metavar="FILE.h5")
    i.add_argument("--json", action="store_true", help="print the full summary (and build config) as JSON")
    i.add_argument("--verify", action="store_true", help="also check every image's sha1 (reads all images)")
    i.add_argument(
        "--colour-cost",
        type=NON_NEGATIVE,
        nargs="?",
        const=20,
        default=0,
        metavar="N",
        help="measure the share of geometrically exact positives the colour filter removes, on N "
        "pairs with gap <= 3 (default 20; Shi-Tomasi corners; needs depth)",
    )
    i.add_argument(
        "--colour-th",
        type=FloatRange(0.0, 442.0),
        default=10.0,
        metavar="T",
        help="colour threshold of --colour-cost (RGB 0-255 Euclidean; default 10, the paper's)",
    )
    add_long_command_flags(i, OPENCV_THREADS_HELP + "; with --colour-cost")
    i.set_defaults(func=_info)

    _register_export(dsub)

    s = dsub.add_parser(
        "synth",
        help="render a synthetic forest in TartanAir v1 layout",
        description="Writes OUT/ENV/Easy|Hard/Pxxx/{image_left,depth_left,pose_left.txt}; "
        "deterministic for a seed. Build its pair set with `data build tartanair OUT`.",
    )
    s.add_argument("out", type=output_dir, metavar="OUT", help="output dataset root")
    s.add_argument(
        "--sequences", type=POSITIVE, default=1, metavar="N", help="number of trajectories (default 1)"
    )
    s.add_argument(
        "--frames", type=POSITIVE, default=30, metavar="F", help="frames per trajectory (default 30)"
    )
    s.add_argument("--seed", type=NON_NEGATIVE, default=0, metavar="S", help="random seed (default 0)")
    s.add_argument(
        "--dynamic",
        action="store_true",
        help="'Hard' level: add falling leaves that do not follow the static depth",
    )
    s.add_argument(
        "--preset",
        choices=("easy", "hard"),
        default=None,
        help="difficulty preset (docs/synthetic.md): easy = the plain generator in Easy/; hard = "
        "fast motion, blur, light changes, haze, wind, low-texture ground, repetitive trunks "
        "and falling leaves in Hard/ (default: no preset, --dynamic picks the level)",
    )
    s.add_argument(
        "--stereo", action="store_true", help="also render the right camera (image_right, pose_right)"
    )
    s.add_argument("--width", type=IMAGE_SIDE, default=640, metavar="W", help="image width (default 640)")
    s.add_argument("--height", type=IMAGE_SIDE, default=480, metavar="H", help="image height (default 480)")
    s.add_argument("--overwrite", action="store_true", help="replace existing trajectories in OUT")
    add_long_command_flags(s, OPENCV_THREADS_HELP)
    s.set_defaults(func=_synth)


_EXPORT_EPILOG = """\
Writes IMAGES/<frame name>.png for every frame of the pairs (the pair set's PNG files as stored,
sha1-checked) and PAIRS.txt with one `name0 name1` line per pair, the names relative to IMAGES:
hloc's layout, so a method outside Python runs on exactly these pairs. Score what it writes (hloc's
features.h5 and matches.h5, optionally method.toml) with `forestbench run --baseline files:DIR`
(docs/your_matcher.md). --max-pairs / --pair-stride select pairs as `forestbench run` does.
Example:
  forestbench data export tartanair.h5 --images export/images --pairs export/pairs.txt
"""


def _register_export(dsub) -> None:
    e = dsub.add_parser(
        "export",
        help="write a pair set's images and an hloc pairs file, for methods outside Python",
        description="Export a pair set's images and pairs in hloc's layout.",
        epilog=_EXPORT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    e.add_argument("pairset", metavar="PAIRSET.h5", help="pair set built by `forestbench data build`")
    e.add_argument(
        "--images", required=True, type=output_dir, metavar="DIR", help="folder to write the images into"
    )
    e.add_argument(
        "--pairs", required=True, type=output_file, metavar="PAIRS.txt", help="hloc pairs file to write"
    )
    e.add_argument("--max-pairs", type=POSITIVE, metavar="N", default=None, help="only the first N pairs")
    e.add_argument("--pair-stride", type=POSITIVE, metavar="K", default=1, help="every K-th pair")
    e.add_argument(
        "--source-root", metavar="DIR", default=None, help="the dataset folder, when the images moved"
    )
    e.add_argument("--overwrite", action="store_true", help="replace files that differ")
    add_long_command_flags(e, "images written at once (default 1)")
    e.set_defaults(func=_export)


def _export(args) -> int:
    with PairSet.open(args.pairset, source_root=args.source_root) as ps:
        pairs = select_pairs(len(ps), args.max_pairs, args.pair_stride)
    done = export_hloc(
        args.pairset,
        args.images,
        args.pairs,
        pair_indices=pairs,
        source_root=args.source_root,
        overwrite=args.overwrite,
        threads=args.threads or 1,
        progress=_progress(args),
    )
    print(
        f"{done['pairs']} pairs in {args.pairs}; {done['images']} images written to {args.images}"
        + (f" ({done['kept']} already there)" if done["kept"] else "")
    )
    return 0


BUILD_THREADS_HELP = (
    "threads reading, hashing and compressing frames (default 2, at most the cores; the file is the same)"
)
OPENCV_THREADS_HELP = "CPU threads for OpenCV (default: OpenCV's, every core)"


def _opencv_threads(args) -> None:
    """--threads: OpenCV's thread count (these commands run no torch model)."""
    if args.threads is not None:
        import cv2  # deferred: OpenCV loads only when a data command runs, not for `forestbench --help`

        cv2.setNumThreads(args.threads)


def _progress(args) -> bool:
    """Progress bars unless --no-progress or -q."""
    return not (args.no_progress or getattr(args, "quiet", False))


def _protocol_args(p, example: str) -> None:
    p.add_argument(
        "--protocol",
        metavar="NAME",
        default=None,
        help=f"build exactly this named protocol (e.g. {example}; `forestbench protocols` lists them)",
    )
    p.add_argument(
        "--allow-partial",
        action="store_true",
        help="with --protocol: build from an incomplete download what is there and record its coverage",
    )


def _pair_args(p) -> None:
    p.add_argument(
        "--stride", type=POSITIVE, default=None, metavar="K", help="pair frames (i, i+K) (default 1)"
    )
    p.add_argument(
        "--max-gap",
        type=POSITIVE,
        default=None,
        metavar="G",
        help="also pair every gap K, 2K, ... up to G frames",
    )


def _build_protocol(args, dataset: str, choosers: dict) -> int:
    """``data build DATASET ROOT --protocol NAME``: options that choose pairs are refused with it."""
    given = [flag for flag, value in choosers.items() if value is not None]
    if given:
        raise ConfigError(f"--protocol {args.protocol} fixes the pairs; leave out {', '.join(given)}")
    p = get_protocol(args.protocol)
    if p.dataset != dataset:
        raise ConfigError(
            f"protocol {p.name} is a {p.dataset} protocol; build it with `forestbench data build {p.dataset}`"
        )
    out = build_protocol_pairset(
        args.root,
        args.out,
        p,
        allow_partial=args.allow_partial,
        depth_dtype=getattr(args, "depth_dtype", "float16"),
        overwrite=args.overwrite,
        progress=_progress(args),
        threads=args.threads,
    )
    return _print_summary(out)


def _build_tartanair(args) -> int:
    if args.protocol:
        choosers = {"--scene": args.scene, "--camera": args.camera, "--stride": args.stride}
        choosers.update({"--max-gap": args.max_gap, "--min-overlap": args.min_overlap})
        return _build_protocol(args, "tartanair", choosers)
    if args.allow_partial:
        raise ConfigError("--allow-partial applies to a --protocol build")
    out = build_tartanair_pairset(
        args.root,
        args.out,
        scenes=args.scene,
        camera=args.camera or "left",
        stride=args.stride or 1,
        max_gap=args.max_gap,
        min_overlap=args.min_overlap,
        depth_dtype=args.depth_dtype,
        overwrite=args.overwrite,
        progress=_progress(args),
        threads=args.threads,
    )
    return _print_summary(out)


def _build_finnforest(args) -> int:
    if args.protocol:
        choosers = {"--sequence": args.sequence, "--camera": args.camera, "--stride": args.stride}
        return _build_protocol(args, "finnforest", {**choosers, "--max-gap": args.max_gap})
    if args.allow_partial:
        raise ConfigError("--allow-partial applies to a --protocol build")
    out = build_finnforest_pairset(
        args.root,
        args.out,
        sequences=args.sequence,
        camera=args.camera or "left",
        stride=args.stride or 1,
        max_gap=args.max_gap,
        overwrite=args.overwrite,
        progress=_progress(args),
        threads=args.threads,
    )
    return _print_summary(out)


def _print_summary(
    path,
    as_json: bool = False,
    verify: bool = False,
    colour_cost: int = 0,
    colour_th: float = 10.0,
    progress: bool = True,
) -> int:
    with PairSet.open(path) as ps:
        if verify:
            n_datasets = ps.verify(progress=progress)
        info = ps.info()
        if colour_cost and ps.has_depth:
            info["colour_filter_cost"] = colour_filter_cost(ps, colour_th=colour_th, max_pairs=colour_cost)
    if as_json:
        print(json.dumps(info, indent=2, sort_keys=True))
        return 0
    ov = "n/a (no depth)" if info["overlap_mean"] is None else f"{info['overlap_mean']:.3f}"
    print(f"pair set        {info['path']}")
    print(f"dataset         {info['dataset']}")
    print(f"frames          {info['frames']}")
    print(f"pairs           {info['pairs']} (gaps {info['gaps']}, mean overlap {ov})")
    print(
        f"groups          {len(info['groups'])}: "
        + ", ".join(f"{g} ({n})" for g, n in info["groups"].items())
    )
    print(f"depth           {info['depth_dtype'] or 'none'}   stereo: {'yes' if info['stereo'] else 'no'}")
    if info["protocol"]:
        print(
            f"protocol        {info['protocol']} v{info['protocol_version']}, coverage "
            f"{info['protocol_coverage']:.4f} ({info['pairs']:,} of {info['protocol_pairs_total']:,} pairs)"
        )
        print(f"protocol_hash   {info['protocol_hash']}")
    print(f"schema_version  {info['schema_version']}")
    print(f"config_hash     {info['config_hash']}")
    print(f"source_root     {info['source_root']}")
    if verify:
        print(f"datasets        all {n_datasets} read in full")
        print("sha1            all images verified")
    cc = info.get("colour_filter_cost")
    if cc:
        print(
            f"colour filter   removes {100 * cc['fraction']:.1f} % of {cc['positives']} geometric positives "
            f"(threshold {cc['colour_th']:g}, {cc['pairs']} pairs with gap <= {cc['max_gap']}, "
            f"Shi-Tomasi corners)"
        )
    elif colour_cost:
        print("colour filter   n/a (no depth)")
    return 0


def _info(args) -> int:
    _opencv_threads(args)
    return _print_summary(
        args.file,
        as_json=args.json,
        verify=args.verify,
        colour_cost=getattr(args, "colour_cost", 0),
        colour_th=getattr(args, "colour_th", 10.0),
        progress=_progress(args),
    )


def _synth(args) -> int:
    _opencv_threads(args)
    paths = generate(
        args.out,
        sequences=args.sequences,
        frames=args.frames,
        seed=args.seed,
        dynamic=args.dynamic,
        stereo=args.stereo,
        width=args.width,
        height=args.height,
        overwrite=args.overwrite,
        progress=_progress(args),
        preset=args.preset,
    )
    for p in paths:
        print(p)
    return 0
