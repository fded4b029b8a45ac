"""`forestbench vo eval|run|bench`: visual odometry runs and the TartanAir evaluator's metrics."""

from __future__ import annotations

import argparse

EVAL_HELP = """\
Score an estimated trajectory against ground truth with the TartanAir evaluator's semantics.
Both files are TartanAir rows `tx ty tz qx qy qz qw` (camera-to-world; NED for TartanAir), one per frame.

  ATE        Horn alignment of GT onto the estimate, RMSE of positions (m); --scale adds the
             evaluator's scale (sum|gt|^2 / sum est.(R gt)), reported as `scale`.
  RPE        10,000 random frame pairs (all pairs below 100 frames) drawn with --seed, so it is
             reproducible (the original is unseeded); rpe1_* uses consecutive frames only.
  kitti      segments of 5..40 m along the GT path (--kitti-lengths 100..800 for KITTI's),
             rotation deg/m and translation % of the length.
  --scale    the monocular protocol: ATE scale, and estimate positions rescaled by
             1/mean(|dp_est|/|dp_gt|) before RPE and kitti (reported as rpe_scale).
"""

RUN_HELP = """\
Run VO over a TartanAir-layout sequence folder (image_left/, pose_left.txt) and write
EST.txt (TartanAir 7 columns, NED, chained from the first GT pose), EST_tum.txt (TUM,
timestamps at 10 Hz since TartanAir v1 has none) and EST_timing.json (per-frame times).

  geometric  MATCHER + PoseLib LO-RANSAC essential matrix per pair. The translation of each
             step is scaled to the ground-truth step norm (the usual monocular protocol:
             it uses ground truth, so compare rotations and shape, not scale).
  forestvo   MATCHER + a trained pose transformer (--checkpoint, from `forestbench train forestvo`).
"""

BENCH_HELP = """\
Run every [[method]] on every [[sequence]] of a matrix TOML (see configs/vo_demo.toml and docs/vo.md)
and write RESULTS_DIR/per_sequence.parquet, runs.parquet (rows of the VO runs; other runs are kept)
and plots/traj_<run_id>_<sequence>.png (GT vs estimate, top view). Finished trajectories are reused.
"""


def register(sub) -> None:
    p = sub.add_parser("vo", help="visual odometry: eval (metrics), run (one sequence), bench (matrix)",
                       description="Visual odometry runs and trajectory metrics (TartanAir evaluator semantics).")
    vsub = p.add_subparsers(dest="vo_command", metavar="VO_COMMAND")
    vsub.required = True
    fmt = argparse.RawDescriptionHelpFormatter

    e = vsub.add_parser("eval", help="ATE / RPE / kitti_score of EST against GT", description=EVAL_HELP,
                        formatter_class=fmt)
    e.add_argument("gt", metavar="GT.txt", help="ground-truth poses (TartanAir 7 columns)")
    e.add_argument("est", metavar="EST.txt", help="estimated poses, same length and axes as GT")
    e.add_argument("--scale", action="store_true", help="monocular protocol (ATE scale and RPE/kitti rescale)")
    e.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    e.add_argument("--seed", type=int, default=0, help="seed of RPE's random frame pairs (default 0)")
    e.add_argument("--kitti-lengths", default="5..40", metavar="A..B",
                   help="kitti segment lengths in m: 'A..B' (step A), 'A..B:STEP' or 'a,b,c' (default 5..40)")
    e.set_defaults(func=_eval)

    r = vsub.add_parser("run", help="run VO over one sequence folder", description=RUN_HELP, formatter_class=fmt)
    r.add_argument("--sequence", required=True, metavar="DIR", help="TartanAir-layout trajectory folder")
    r.add_argument("--method", required=True, choices=("geometric", "forestvo"))
    r.add_argument("--baseline", default="superpoint-lightglue", metavar="MATCHER",
                   help="registry matcher (default superpoint-lightglue, the paper's); e.g. sift-nn, aliked-nn")
    r.add_argument("--checkpoint", metavar="F", help="pose transformer checkpoint (method forestvo)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a matcher config key, e.g. max_keypoints=1024; repeatable")
    r.add_argument("--out", required=True, metavar="EST.txt", help="output trajectory (TartanAir format)")
    r.add_argument("--ransac-th", type=float, default=0.5, metavar="PX",
                   help="PoseLib epipolar threshold in pixels (geometric; default 0.5, the paper's TartanAir value)")
    r.add_argument("--max-frames", type=int, default=0, help="use the first N frames only (0: all)")
    r.add_argument("--device", default="cpu", help="cpu or cuda")
    r.add_argument("--overwrite", action="store_true", help="replace an existing EST.txt")
    r.add_argument("--scale", action="store_true", help="evaluate with the monocular protocol when GT exists")
    r.set_defaults(func=_run)

    b = vsub.add_parser("bench", help="methods x sequences from a matrix TOML", description=BENCH_HELP,
                        formatter_class=fmt)
    b.add_argument("--matrix", required=True, metavar="VO.toml", help="matrix file ([bench], [[method]], [[sequence]])")
    b.add_argument("--out", required=True, metavar="RESULTS_DIR", help="results folder")
    b.add_argument("--device", default=None, help="override [bench] device")
    b.add_argument("--overwrite", action="store_true", help="rerun trajectories that already exist")
    from .run import engine_args

    engine_args(b, shards=False)  # --engine ray: one task per (method, sequence)
    b.set_defaults(func=_bench)


def _print_metrics(d: dict, as_json: bool) -> None:
    import json

    if as_json:
        print(json.dumps(d))
        return
    print(f"ATE           {d['ate_m']:.6f} m   (scale {d['scale']:.6g})")
    print(f"RPE (random)  {d['rpe_trans_m']:.6f} m   {d['rpe_rot_deg']:.6f} deg ({d['rpe_rot_rad']:.6f} rad), "
          f"{d['n_rpe_pairs']} pairs, seed {d['seed']}")
    print(f"RPE (delta 1) {d['rpe1_trans_m']:.6f} m   {d['rpe1_rot_deg']:.6f} deg")
    print(f"kitti_score   {d['kitti_trans_pct']:.6f} %   {d['kitti_rot_deg_per_m']:.6f} deg/m "
          f"(lengths {d['kitti_lengths_m'][0]:g}..{d['kitti_lengths_m'][-1]:g} m, rpe_scale {d['rpe_scale']:.6g})")


def _eval(args) -> int:
    from ..metrics.trajectory import evaluate_files

    m = evaluate_files(args.gt, args.est, scale=args.scale, seed=args.seed, kitti_lengths=args.kitti_lengths)
    _print_metrics(m.to_dict(), args.json)
    return 0


def _run(args) -> int:
    from pathlib import Path

    from .. import vo
    from ..conventions import T_to_pose7
    from ..errors import CacheExistsError
    from ..metrics.trajectory import evaluate_trajectory
    from ..registry import parse_set_args

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise CacheExistsError(f"{out} exists; pass --overwrite to replace it")
    seq = vo.read_sequence(args.sequence, max_frames=args.max_frames or None)
    T, tim = vo.run_sequence(seq, args.method, args.baseline, parse_set_args(args.set), args.checkpoint,
                             args.ransac_th, args.device)
    files = vo.write_run(out, T, tim)
    sh = tim.stage_shares()
    print(f"{args.method} ({args.baseline}) on {seq.name}: {tim.frames} frames, {tim.fps:.2f} frames/s "
          f"(extract {sh['extract']:.0%}, match {sh['match']:.0%}, pose {sh['pose']:.0%}, read {sh['load']:.0%})")
    if args.method == "geometric":
        print("note: geometric VO scales each step's translation to the ground-truth step norm "
              "(monocular protocol)" if seq.T_c2w_ned is not None else "note: no ground truth; unit steps")
    if tim.n_fallback:
        print(f"note: {tim.n_fallback} pairs gave no pose; the previous motion was reused")
    print("wrote " + ", ".join(files.values()))
    if seq.T_c2w_ned is not None:
        m = evaluate_trajectory(T_to_pose7(seq.T_c2w_ned), T_to_pose7(T), scale=args.scale)
        _print_metrics(m.to_dict(), False)
    return 0


def _bench(args) -> int:
    from .. import vo

    if args.engine == "ray":
        from ..distributed.engine import EngineOptions
        from ..distributed.vo_bench import run_bench_ray

        opts = EngineOptions(args.address, gpus_per_task=args.gpus_per_task, cpus_per_task=args.cpus_per_task,
                             max_retries=args.max_retries)
        res = run_bench_ray(args.matrix, args.out, overwrite=args.overwrite, device=args.device, options=opts)
    else:
        res = vo.run_bench(args.matrix, args.out, overwrite=args.overwrite, device=args.device)
    print(f"{len(res['rows'])} (method, sequence) rows written to {args.out}/per_sequence.parquet"
          + (f"; {len(res['skipped'])} methods skipped" if res["skipped"] else ""))
    return 0
