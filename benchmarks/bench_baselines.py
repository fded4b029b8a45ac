"""Per-baseline CPU cost of the model calls: wall, user and system time, minor page faults and peak RSS,
with glibc's allocator as it comes and as forestbench sets it, against the bare library call.

    python benchmarks/bench_baselines.py                   # the learned baselines and sift-nn, 512 keypoints
    python benchmarks/bench_baselines.py --quick           # aliked-nn and sift-nn, 3 frames: a quick check
    python benchmarks/bench_baselines.py --harness         # also the runner's harness overhead per pair
    python benchmarks/bench_baselines.py --memory-table    # peak RSS at 640x480 and 2016x1200, 512/1024/2048

Every measurement runs in a fresh process (this script with ``--child``), started with
``FORESTBENCH_ALLOCATOR=default`` (glibc's behaviour, as on main before the allocator setting) or
``tuned`` (forestbench/core/memory.py). In that process the baseline is built, one extract and one
match are run as warm-up, then ``--frames`` frames are extracted and as many pairs matched; each loop
is bracketed by ``time.perf_counter`` and ``resource.getrusage`` (user and system CPU time, minor
faults), so a loop's numbers are per frame or per pair. ``forestbench`` mode times the baseline's
``extract(View)`` / ``match(Features, Features)``; ``bare`` mode times the library call inside it on
inputs prepared before the clock starts (the torch module on an image tensor, OpenCV's
``detectAndCompute`` on a grey image, LightGlue on keypoint tensors): the ratio forestbench / bare is
what forestbench's conversions cost. Peak RSS is the process's ``VmHWM`` at the end (interpreter,
libraries, model and calls).

Images: frames 0.. of ../shared's TartanAir sample (640x480, resized to --size), else a synthetic
texture. Judge the allocator by system time and faults (load on the machine inflates wall time but
hardly those); the wall-clock ratios need an idle machine. Exits 1 with --check when a target
(system time < 5 % of wall, or of user + system time where that is smaller, as on a loaded
machine, for learned baselines, >= 1.7x frames per second tuned vs default for the
learned ones, harness overhead <= 15 % sift-nn / <= 3 % learned) is missed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FORESTBENCH_SHARED", REPO.parent / "shared"))
SAMPLE = SHARED / "data" / "tartanair-v1-sample" / "P000" / "image_left"

LEARNED = ("disk-nn", "aliked-nn", "disk-lightglue", "aliked-lightglue", "superpoint-lightglue", "loftr")
DEFAULT_NAMES = ("sift-nn", "orb-nn", "disk-nn", "aliked-nn", "disk-lightglue", "aliked-lightglue")
QUICK_NAMES = ("sift-nn", "aliked-nn")
ALLOCATORS = ("default", "tuned")
SYS_TARGET_PCT = 5.0
SPEEDUP_TARGET = 1.7
HARNESS_TARGET_PCT = {"sift-nn": 15.0}  # every learned baseline: 3 %
HARNESS_LEARNED_PCT = 3.0
MEMORY_SIZES = ("640x480", "2016x1200")
MEMORY_BUDGETS = (512, 1024, 2048)


# ---------------------------------------------------------------------------------------------
# The child: one baseline, one budget, one mode, in a fresh process
# ---------------------------------------------------------------------------------------------
def images(size_wh: tuple[int, int], n: int) -> list[np.ndarray]:
    import cv2

    paths = [SAMPLE / f"{i:06d}_left.png" for i in range(n)]
    if all(p.is_file() for p in paths):
        imgs = [np.ascontiguousarray(cv2.imread(str(p))[:, :, ::-1]) for p in paths]
    else:
        rng = np.random.default_rng(0)
        g = sum(
            cv2.GaussianBlur(rng.normal(size=(480, 640)).astype(np.float32), (0, 0), s) for s in (1, 3, 8)
        )
        g = ((g - g.min()) / (g.max() - g.min()) * 255).astype(np.uint8)
        imgs = [
            np.ascontiguousarray(np.repeat(np.roll(g, 4 * i, axis=1)[..., None], 3, axis=2)) for i in range(n)
        ]
    if imgs[0].shape[1::-1] != size_wh:
        imgs = [cv2.resize(i, size_wh, interpolation=cv2.INTER_LINEAR) for i in imgs]
    return imgs


def bare_calls(b, name: str, views, feats):
    """(extract_calls, match_calls): zero-argument library calls on inputs made here, or None."""
    import torch

    from forestbench.baselines.base import image_to_tensor
    from forestbench.baselines.lightglue import _as_input

    def under_inference(fn):
        def call():
            with torch.inference_mode():
                fn()

        return call

    gray = [
        np.ascontiguousarray(np.dot(v.image[..., :3], [0.299, 0.587, 0.114]).astype(np.uint8)) for v in views
    ]
    tensors = [image_to_tensor(v.image, b.device) for v in views]
    c = b.conf
    extract = {
        "sift-nn": lambda i: lambda: b._sift.detectAndCompute(gray[i], None),
        "orb-nn": lambda i: lambda: b._orb.detectAndCompute(gray[i], None),
        "aliked-nn": lambda i: under_inference(lambda: b.model(tensors[i])),
        "aliked-lightglue": lambda i: under_inference(lambda: b.extractor(tensors[i])),
        "disk-nn": lambda i: under_inference(
            lambda: b.model(
                tensors[i],
                n=c["max_keypoints"],
                window_size=c["nms_window"],
                score_threshold=c["score_threshold"],
                pad_if_not_divisible=True,
            )
        ),
    }
    extract["disk-lightglue"] = lambda i: under_inference(
        lambda: b.extractor(
            tensors[i],
            n=c["max_keypoints"],
            window_size=c["nms_window"],
            score_threshold=c["score_threshold"],
            pad_if_not_divisible=True,
        )
    )
    match = None
    if name.endswith("-lightglue"):
        inputs = [_as_input(f, b.device) for f in feats]
        n = len(inputs)
        match = [
            under_inference(lambda i=i: b.matcher({"image0": inputs[i], "image1": inputs[(i + 1) % n]}))
            for i in range(n)
        ]
    ext = [extract[name](i) for i in range(len(views))] if name in extract else None
    return ext, match


def measure(calls) -> dict:
    """Wall, user, system ms and minor faults per call of a loop over ``calls``."""
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for call in calls:
        call()
    t1, r1 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    n = len(calls)
    return {
        "wall_ms": (t1 - t0) * 1e3 / n,
        "user_ms": (r1.ru_utime - r0.ru_utime) * 1e3 / n,
        "sys_ms": (r1.ru_stime - r0.ru_stime) * 1e3 / n,
        "faults": (r1.ru_minflt - r0.ru_minflt) / n,
    }


def child(job: dict) -> dict:
    """What one fresh process measures (module docstring)."""
    import cv2
    import torch

    from forestbench.baselines import get_baseline
    from forestbench.core.memory import peak_rss_mb, tune_allocator
    from forestbench.core.types import View

    torch.set_num_threads(job["threads"])
    cv2.setNumThreads(job["threads"])
    size = tuple(int(x) for x in job["size"].split("x"))
    n = job["frames"]
    views = [View(img) for img in images(size, n + 1)]
    b = get_baseline(job["name"], max_keypoints=job["k"], weights_dir=job["weights_dir"])
    b.match(b.extract(views[n]), b.extract(views[n]))  # warm-up (the extra frame)
    feats = [b.extract(v) for v in views[:n]]
    if job["mode"] == "forestbench":
        ext = [lambda v=v: b.extract(v) for v in views[:n]]
        mat = [lambda i=i: b.match(feats[i], feats[(i + 1) % n]) for i in range(n)]
    else:
        ext, mat = bare_calls(b, job["name"], views[:n], feats)
        if ext:
            ext[0]()  # the bare call's own warm-up
        if mat:
            mat[0]()
    out = {
        "extract": measure(ext) if ext else None,
        "match": measure(mat) if mat else None,
        "n_kpts": float(np.mean([len(f) for f in feats])),
        "allocator_setting": tune_allocator(),
        "torch_threads": torch.get_num_threads(),
    }
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def run_child(job: dict, allocator: str) -> dict:
    env = {**os.environ, "FORESTBENCH_ALLOCATOR": allocator}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(job)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"error": last[:300]}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"error": out["error"][:300]} if "error" in out else out


# ---------------------------------------------------------------------------------------------
# The parent: every baseline and budget, both allocators, both modes; then the derived ratios
# ---------------------------------------------------------------------------------------------
def fmt(m: dict | None) -> str:
    if not m:
        return f"{'-':>34s}"
    return f"{m['wall_ms']:8.1f} {m['user_ms']:7.1f} {m['sys_ms']:7.1f} {m['faults']:8.0f}"


def per_frame_ms(r: dict) -> float:
    return sum(r[s]["wall_ms"] for s in ("extract", "match") if r.get(s))


def cpu_ms(r: dict) -> float:
    return sum(r[s]["user_ms"] + r[s]["sys_ms"] for s in ("extract", "match") if r.get(s))


def bench_calls(args, names, budgets, size: str) -> tuple[list[dict], list[str]]:
    rows, failed = [], []
    print(
        f"\n{'baseline':18s} {'K':>5s} {'allocator':9s} {'mode':11s} | extract per frame: wall user sys "
        f"(ms) faults | match per pair: wall user sys (ms) faults | peak RSS MiB"
    )
    for name in names:
        for k in budgets:
            for allocator in ALLOCATORS:
                for mode in ("forestbench", "bare"):
                    job = {
                        "name": name,
                        "k": k,
                        "mode": mode,
                        "frames": args.frames,
                        "size": size,
                        "threads": args.threads,
                        "weights_dir": args.weights_dir,
                    }
                    r = run_child(job, allocator)
                    if "error" in r:
                        print(f"{name:18s} {k:5d} skipped: {r['error']}", flush=True)
                        failed.append(name)
                        break
                    rows.append({**job, "allocator": allocator, **r, "load": os.getloadavg()[0]})
                    print(
                        f"{name:18s} {k:5d} {allocator:9s} {mode:11s} | {fmt(r['extract'])} | "
                        f"{fmt(r['match'])} | {r['peak_rss_mb']:7.0f}",
                        flush=True,
                    )
                if name in failed:
                    break
            if name in failed:
                break
    return rows, failed


def verdicts(rows: list[dict]) -> list[str]:
    """The ratios and targets of each (baseline, budget); returns the targets missed."""
    missed = []
    by = {(r["name"], r["k"], r["allocator"], r["mode"]): r for r in rows}
    print("\nratios (per frame = extract + match of one pair; bare = the library call alone)")
    for name, k in dict.fromkeys((r["name"], r["k"]) for r in rows):
        fb = {a: by.get((name, k, a, "forestbench")) for a in ALLOCATORS}
        if not all(fb.values()):
            continue
        speedup = per_frame_ms(fb["default"]) / per_frame_ms(fb["tuned"])
        cpu = cpu_ms(fb["default"]) / cpu_ms(fb["tuned"])
        parts = [f"tuned/default frames per second {speedup:.2f}x (CPU time per frame {cpu:.2f}x)"]
        for a in ALLOCATORS:
            bare = by.get((name, k, a, "bare"))
            for stage in ("extract", "match"):
                if bare and bare.get(stage) and fb[a].get(stage):
                    ratio = fb[a][stage]["wall_ms"] / bare[stage]["wall_ms"]
                    parts.append(f"{stage} forestbench/bare ({a}) {ratio:.3f}")
        tuned = fb["tuned"]
        # Of the smaller of wall and CPU time: a loaded machine inflates wall time (which would hide
        # system time), and several threads can make CPU time exceed wall.
        sys_pct = max(
            100 * t["sys_ms"] / min(t["wall_ms"], t["user_ms"] + t["sys_ms"])
            for t in (tuned[s] for s in ("extract", "match") if tuned.get(s))
        )
        parts.append(f"system time {sys_pct:.1f} % of wall or CPU time (tuned)")
        if name in LEARNED:
            ok_sys, ok_speed = sys_pct < SYS_TARGET_PCT, speedup >= SPEEDUP_TARGET
            parts.append(
                f"targets: sys < {SYS_TARGET_PCT:g} % {'met' if ok_sys else 'NOT MET'}, "
                f">= {SPEEDUP_TARGET}x {'met' if ok_speed else 'NOT MET'}"
            )
            missed += [f"{name} K={k} system time"] * (not ok_sys) + [f"{name} K={k} speed-up"] * (
                not ok_speed
            )
        print(f"{name:18s} K={k:<5d} " + "; ".join(parts))
    return missed


def harness(args, names) -> list[str]:
    """The runner's harness overhead per pair (benchmarks/bench_runner.py's measure), side by side."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import tempfile

    import bench_runner

    from forestbench.core.memory import tune_allocator
    from forestbench.run import set_threads

    tune_allocator()
    set_threads(args.threads)
    missed = []
    print(
        f"\nharness overhead per pair: a synthetic forest of {args.harness_frames} frames (640x480), gaps 1-2"
    )
    with tempfile.TemporaryDirectory(prefix="fb-bench-harness-") as tmp:
        ps = bench_runner.make_pairset(Path(tmp), False, args.harness_frames)
        runner_args = argparse.Namespace(pairs=None, workers=1)
        for name in names:
            target = HARNESS_TARGET_PCT.get(name, HARNESS_LEARNED_PCT)
            try:
                bench_runner.measure_run(
                    ps, name, {"max_keypoints": 1024}, Path(tmp) / f"warm-{name}", runner_args
                )
                m = bench_runner.measure_run(ps, name, {"max_keypoints": 1024}, Path(tmp) / name, runner_args)
            except Exception as exc:  # noqa: BLE001 - a baseline without weights is reported and skipped
                print(f"  {name:18s} skipped: {exc}"[:200])
                continue
            ok = m["pct"] <= target
            missed += [f"{name} harness"] * (not ok)
            per_pair = m["harness"] / m["n_pairs"]
            print(
                f"  {name:18s} wall {m['wall'] / 1e3:6.2f} s  model {m['model'] / 1e3:6.2f} s  harness "
                f"{m['harness'] / 1e3:5.2f} s ({per_pair:.1f} ms a pair)  {m['pct']:5.1f} %  target <= "
                f"{target:g} %: {'met' if ok else 'NOT MET'}  (load {m['load']:.1f})\n"
                f"  {'':18s} CPU  {m['cpu'] / 1e3:6.2f} s  model {m['cpu_model'] / 1e3:6.2f} s  harness "
                f"{m['cpu_harness'] / 1e3:5.2f} s ({m['cpu_harness'] / m['n_pairs']:.1f} ms a pair)  "
                f"{m['cpu_pct']:5.1f} %  (CPU time: what a loaded machine inflates least; the warm-up "
                f"run's heap trimmed before the clock: {m['trim']:.0f} ms, see bench_runner.py)",
                flush=True,
            )
    return missed


def memory_table(args, names) -> list[dict]:
    """Peak RSS of a fresh process extracting and matching (tuned allocator), per size and budget."""
    rows = []
    print("\npeak RSS (MiB) of a process running extract + match, tuned allocator; extract ms per frame")
    print(
        f"{'baseline':18s} "
        + " ".join(f"{s + ' K=' + str(k):>18s}" for s in MEMORY_SIZES for k in MEMORY_BUDGETS)
    )
    for name in names:
        cells = []
        for size in MEMORY_SIZES:
            for k in MEMORY_BUDGETS:
                job = {
                    "name": name,
                    "k": k,
                    "mode": "forestbench",
                    "frames": 2,
                    "size": size,
                    "threads": args.threads,
                    "weights_dir": args.weights_dir,
                }
                r = run_child(job, "tuned")
                if "error" in r:
                    cells.append(f"{'skipped':>18s}")
                    continue
                rows.append({**job, **r})
                ms = r["extract"]["wall_ms"] if r["extract"] else float("nan")
                cells.append(f"{r['peak_rss_mb']:8.0f} ({ms:6.0f} ms)")
        print(f"{name:18s} " + " ".join(cells), flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--names", nargs="+", default=None, help=f"baselines (default: {' '.join(DEFAULT_NAMES)})")
    p.add_argument(
        "--keypoints", nargs="+", type=int, default=[512], help="max_keypoints budgets (default 512)"
    )
    p.add_argument(
        "--frames", type=int, default=8, help="frames extracted and pairs matched per process (default 8)"
    )
    p.add_argument("--size", default="640x480", help="image size WxH (default 640x480)")
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads (default 1)")
    p.add_argument("--weights-dir", default=None, help="weights folder (default: $FORESTBENCH_WEIGHTS, ...)")
    p.add_argument("--quick", action="store_true", help=f"{' and '.join(QUICK_NAMES)}, 3 frames")
    p.add_argument("--harness", action="store_true", help="also the runner's harness overhead per pair")
    p.add_argument("--harness-frames", type=int, default=16, help="frames of the harness run's forest")
    p.add_argument(
        "--memory-table", action="store_true", help="also peak RSS at 640x480 / 2016x1200 x 512-2048"
    )
    p.add_argument("--no-calls", action="store_true", help="skip the per-call measurements")
    p.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    p.add_argument("--json", default=None, help="also write every row to this JSON file")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        from forestbench.core.errors import ForestbenchError

        try:
            print(json.dumps(child(json.loads(args.child))))
        except (ForestbenchError, ImportError) as exc:  # missing weights or an optional library
            print(json.dumps({"error": " ".join(str(exc).split())}))
        return 0
    names = args.names or list(QUICK_NAMES if args.quick else DEFAULT_NAMES)
    if args.quick:
        args.frames = min(args.frames, 3)
    print(
        f"{args.size}, {args.frames} frames and pairs per process after a warm-up, {args.threads} thread(s); "
        f"images: {'TartanAir sample ' + str(SAMPLE) if SAMPLE.is_dir() else 'synthetic texture'}; "
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}"
    )
    rows, missed, failed = [], [], []
    if not args.no_calls:
        rows, failed = bench_calls(args, names, args.keypoints, args.size)
        missed += verdicts(rows)
    if args.harness:
        missed += harness(args, [n for n in names if n not in failed])
    memory = memory_table(args, [n for n in names if n not in failed]) if args.memory_table else []
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "memory": memory}, indent=1))
    print("\ntargets missed: " + (", ".join(missed) if missed else "none"))
    return 1 if args.check and missed else 0


if __name__ == "__main__":
    sys.exit(main())
