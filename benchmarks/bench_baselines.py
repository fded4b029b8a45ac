"""Per-baseline CPU cost of the model calls: wall, user and system time, minor page faults and peak RSS,
with glibc's allocator as it comes and as forestbench sets it, against the bare library call.

    python benchmarks/bench_baselines.py                   # the learned baselines and sift-nn, 512 keypoints
    python benchmarks/bench_baselines.py --quick           # aliked-nn and sift-nn, 3 frames: a quick check
    python benchmarks/bench_baselines.py --harness         # also the runner's harness overhead per pair
    python benchmarks/bench_baselines.py --memory-table    # peak RSS at 640x480 and 2016x1200, 512/1024/2048
    python benchmarks/bench_baselines.py --names aliked-nn disk-nn aliked-lightglue disk-lightglue \
        --no-calls --against --check                       # frames per second against main before #31

Every measurement runs in a fresh process (this script with ``--child``), started with
``FORESTBENCH_ALLOCATOR=default`` (glibc's behaviour, as on main before the allocator setting) or
``tuned`` (forestbench/core/memory.py). In that process the baseline is built, one extract and one
match are run as warm-up, then ``--frames`` frames are extracted and as many pairs matched; each loop
is bracketed by ``time.perf_counter`` and ``resource.getrusage`` (user and system CPU time, minor
faults), so a loop's numbers are per frame or per pair. ``forestbench`` mode times the baseline's
``extract(View)`` / ``match(Features, Features)``; ``bare`` mode times the library call inside it on
inputs prepared before the clock starts (the torch module on an image tensor, OpenCV's
``detectAndCompute`` on a grey image, LightGlue on keypoint tensors): the ratio forestbench / bare is
what forestbench's conversions cost, less what its own ALIKED and DISK heads save (below 1 for those:
baselines/aliked.py and disk.py compute the descriptors at the keypoints only). Peak RSS is the
process's ``VmHWM`` at the end (interpreter, libraries, model and calls).

Images: frames 0.. of ../shared's TartanAir sample (640x480, resized to --size), else a synthetic
texture. Judge the allocator by system time and faults (load on the machine inflates wall time but
hardly those); the wall-clock ratios need an idle machine.

``--against REF`` runs the same frames with commit REF's code: a detached ``git worktree`` of REF
(removed afterwards) on the child's PYTHONPATH, so the child imports that commit's forestbench and
its glibc defaults (a commit from before forestbench/core/memory.py has no allocator setting). Both
sides run in fresh processes, ``--rounds`` times, alternating which side goes first, so load on the
machine falls on both; the ratio of the median per-frame times (one extract + one match) is printed
for wall and for user + system time. Without REF it is ISSUE_BASELINE, main before the allocator
and model-speed work, against which the learned baselines' target is 1.7x.

Exits 1 with --check when a target (system time < 5 % of wall, or of user + system time where that
is smaller, as on a loaded machine, for learned baselines; >= 1.7x frames per second against
--against's commit for the learned ones, on --clock; harness overhead per pair <= 15 % sift-nn /
<= 3 % learned, on --clock) is missed.

``--harness`` measures the runner on a synthetic forest at two run sizes (``--harness-frames``,
default 16 and 64 frames: 29 and 125 pairs) and splits its harness time (everything but the model
calls, the estimates and the model's build) into the cost of one more pair (the slope between the
two runs: what the per-pair target judges) and the cost of a run whatever its size (the intercept:
start-up, file opens, summary, Parquet), printed beside it; the share of the small run alone (what
a 16-frame run showed before, fixed cost divided by 29 pairs) is printed too.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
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
SPEEDUP_TARGET = 1.7  # frames per second of a learned baseline against ISSUE_BASELINE's code
#: main when the 1.7x target was set: the commit before the allocator setting and the model-speed work
ISSUE_BASELINE = "301d2e4"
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

    def disk(attr: str):  # kornia's DISK forward (the baseline's ``attr``) with the baseline's settings
        return lambda i: under_inference(
            lambda: getattr(b, attr)(
                tensors[i],
                n=c["max_keypoints"],
                window_size=c["nms_window"],
                score_threshold=c["score_threshold"],
                pad_if_not_divisible=True,
            )
        )

    extract = {
        "sift-nn": lambda i: lambda: b._sift.detectAndCompute(gray[i], None),
        "orb-nn": lambda i: lambda: b._orb.detectAndCompute(gray[i], None),
        "aliked-nn": lambda i: under_inference(lambda: b.model(tensors[i])),
        "aliked-lightglue": lambda i: under_inference(lambda: b.extractor(tensors[i])),
        "disk-nn": disk("model"),
        "disk-lightglue": disk("extractor"),
    }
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


def vmhwm_mb() -> float:
    """The process's peak RSS (``VmHWM``) in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def child(job: dict) -> dict:
    """What one fresh process measures (module docstring)."""
    import cv2
    import torch

    import forestbench
    from forestbench.baselines import get_baseline
    from forestbench.core.types import View

    try:
        from forestbench.core.memory import peak_rss_mb, tune_allocator
    except ImportError:  # a --against commit from before the allocator setting: glibc's defaults

        def tune_allocator() -> str:
            return "glibc:default (the commit has no allocator setting)"

        peak_rss_mb = vmhwm_mb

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
        "code": str(Path(forestbench.__file__).resolve().parents[1]),
    }
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def run_child(job: dict, allocator: str, code: Path | None = None) -> dict:
    """``job`` in a fresh process; ``code``: a checkout whose forestbench that process imports."""
    env = {**os.environ, "FORESTBENCH_ALLOCATOR": allocator}
    if code is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(code), *filter(None, [os.environ.get("PYTHONPATH")])])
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
            ok_sys = sys_pct < SYS_TARGET_PCT
            parts.append(f"target: sys < {SYS_TARGET_PCT:g} % {'met' if ok_sys else 'NOT MET'}")
            missed += [f"{name} K={k} system time"] * (not ok_sys)
        print(f"{name:18s} K={k:<5d} " + "; ".join(parts))
    return missed


@contextlib.contextmanager
def checkout(ref: str):
    """A detached worktree of commit ``ref`` of this repository, importable as forestbench (its
    loaders/, baselines/ and leaderboard/ linked under forestbench/ as the installed package maps
    them), removed afterwards. Yields (path, full sha)."""

    def git(*a):
        return subprocess.run(["git", "-C", str(REPO), *a], capture_output=True, text=True, check=True)

    try:
        sha = git("rev-parse", "--verify", f"{ref}^{{commit}}").stdout.strip()
    except subprocess.CalledProcessError as exc:
        raise SystemExit(f"--against {ref}: not a commit of {REPO}: {exc.stderr.strip()}") from None
    # a terminated benchmark still removes its worktree (the finally below); background jobs ignore SIGINT
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    with tempfile.TemporaryDirectory(prefix=f"fb-bench-{sha[:12]}-") as tmp:
        path = Path(tmp) / "tree"
        git("worktree", "add", "--detach", str(path), sha)
        try:
            for sub in ("loaders", "baselines", "leaderboard"):
                link = path / "forestbench" / sub
                if (path / sub).is_dir() and not link.exists():
                    link.symlink_to(path / sub, target_is_directory=True)
            yield path, sha
        finally:
            git("worktree", "remove", "--force", str(path))


def per_frame(r: dict) -> tuple[float, float]:
    """(wall, user + system) ms per frame: one extract plus one match."""
    return per_frame_ms(r), cpu_ms(r)


def against(args, names) -> list[str]:
    """Frames per second of this tree's baselines against commit ``args.against``, interleaved."""
    missed = []
    with checkout(args.against) as (ref_path, sha):
        head = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        sides = {"this tree": None, sha[:12]: ref_path}
        print(
            f"\nagainst {args.against} ({sha[:12]}): this tree ({head}, allocator as it sets it) and that "
            f"commit's code, each in a fresh process per baseline and round, {args.rounds} rounds, the two "
            f"sides alternating which goes first; per frame = one extract + one match, median over rounds"
        )
        print(f"{'baseline':18s} {'K':>5s} {'round':>5s} {'side':14s} | wall ms  CPU ms | kpts | code")
        times: dict[tuple, dict[str, list]] = {}
        for rnd in range(args.rounds):
            for name in names:
                for k in args.keypoints:
                    order = list(sides) if (rnd + names.index(name)) % 2 == 0 else list(sides)[::-1]
                    for side in order:
                        job = {
                            "name": name,
                            "k": k,
                            "mode": "forestbench",
                            "frames": args.frames,
                            "size": args.size,
                            "threads": args.threads,
                            "weights_dir": args.weights_dir,
                        }
                        r = run_child(job, "tuned", sides[side])
                        if "error" in r:
                            print(
                                f"{name:18s} {k:5d} {rnd:5d} {side:14s} | skipped: {r['error']}", flush=True
                            )
                            continue
                        wall, cpu = per_frame(r)
                        times.setdefault((name, k), {}).setdefault(side, []).append((wall, cpu))
                        print(
                            f"{name:18s} {k:5d} {rnd:5d} {side:14s} | {wall:7.0f} {cpu:7.0f} | "
                            f"{r['n_kpts']:4.0f} | {r['code']} ({r['allocator_setting']})",
                            flush=True,
                        )
        print(f"\nframes per second, this tree / {sha[:12]} (median per-frame time over rounds)")
        for (name, k), by_side in times.items():
            if len(by_side) != 2:
                continue
            med = {side: np.median(np.array(v), axis=0) for side, v in by_side.items()}
            wall_x, cpu_x = (med[sha[:12]][i] / med["this tree"][i] for i in (0, 1))
            judged = cpu_x if args.clock == "cpu" else wall_x
            ok = judged >= SPEEDUP_TARGET
            if name in LEARNED:
                missed += [f"{name} K={k} speed-up against {sha[:12]}"] * (not ok)
            verdict = f"{'met' if ok else 'NOT MET'} ({args.clock})" if name in LEARNED else "no target"
            print(
                f"{name:18s} K={k:<5d} wall {wall_x:5.2f}x  CPU time {cpu_x:5.2f}x  "
                f"target >= {SPEEDUP_TARGET}x: {verdict}",
                flush=True,
            )
    return missed


def harness(args, names) -> tuple[list[str], list[dict]]:
    """The runner's harness overhead per pair (benchmarks/bench_runner.py's measure), side by side:
    per baseline a warm-up run, then a run of the forest's first ``small`` frames and one of all its
    ``large`` frames, ``--harness-rounds`` times; the cost of one more pair is the slope between the
    two runs (median over rounds), the cost of a run whatever its size the intercept. Returns (the
    targets missed, one row per baseline: its runs and the medians printed)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_runner

    from forestbench.core.memory import tune_allocator
    from forestbench.run import set_threads

    tune_allocator()
    set_threads(args.threads)
    small, large = sorted(args.harness_frames)
    if small == large:
        raise SystemExit(f"--harness-frames: two different sizes, got {small} and {large}")
    missed, rows = [], []
    with tempfile.TemporaryDirectory(prefix="fb-bench-harness-") as tmp:
        ps = bench_runner.make_pairset(Path(tmp), False, large)
        n_small = bench_runner.pairs_within(ps, small)
        print(
            f"\nharness overhead per pair: a synthetic forest of {large} frames (640x480), gaps 1-2; runs of "
            f"its first {small} frames ({n_small} pairs) and of all of them, {args.harness_rounds} round(s); "
            f"per pair = the slope between the two runs (median over rounds; the targets judge it, "
            f"on --clock {args.clock}), per run = the intercept (start-up, files, summary, Parquet)"
        )
        for name in names:
            target = HARNESS_TARGET_PCT.get(name, HARNESS_LEARNED_PCT)
            try:
                runs = harness_runs(bench_runner, ps, name, Path(tmp), n_small, args.harness_rounds)
            except Exception as exc:  # noqa: BLE001 - a baseline without weights is reported and skipped
                print(f"  {name:18s} skipped: {exc}"[:200])
                continue
            lines = [bench_runner.marginal(s, b) for s, b in runs]
            med = {k: float(np.median([m[k] for m in lines])) for k in ("pct", "cpu_pct")}
            pp = {k: float(np.median([m["per_pair"][k] for m in lines])) for k in bench_runner.TIMES}
            pr = {k: float(np.median([m["per_run"][k] for m in lines])) for k in bench_runner.TIMES}
            one = [s for s, _ in runs]  # the small run alone: what this printed before the slope
            one_pct = float(np.median([s["pct"] for s in one]))
            one_cpu_pct = float(np.median([s["cpu_pct"] for s in one]))
            judged = med["cpu_pct"] if args.clock == "cpu" else med["pct"]
            ok = judged <= target
            missed += [f"{name} harness"] * (not ok)
            n0, n1 = lines[0]["n_pairs"]
            big = {k: float(np.median([b[k] for _, b in runs])) for k in ("pct", "cpu_pct")}
            trim = max(r["trim"] for both in runs for r in both)
            rows.append(
                {
                    "name": name,
                    "per_pair": pp,
                    "per_run": pr,
                    **med,
                    "ok": ok,
                    "runs": runs,
                    "clock": args.clock,
                }
            )
            print(
                f"  {name:18s} per pair: wall {pp['wall']:6.1f} ms = model {pp['model']:6.1f} + harness "
                f"{pp['harness']:5.1f} ms ({med['pct']:5.1f} %); CPU {pp['cpu']:6.1f} ms = model "
                f"{pp['cpu_model']:6.1f} + harness {pp['cpu_harness']:5.1f} ms ({med['cpu_pct']:5.1f} %); "
                f"target <= {target:g} %: {'met' if ok else 'NOT MET'} ({args.clock})\n"
                f"  {'':18s} per run:  harness {pr['harness']:5.0f} ms wall, {pr['cpu_harness']:5.0f} ms CPU "
                f"(fixed, whatever the run's size)\n"
                f"  {'':18s} the {n0}-pair run alone: harness {one_pct:5.1f} % of wall, {one_cpu_pct:5.1f} % "
                f"of CPU (its {n0} pairs share the fixed cost); the {n1}-pair run: {big['pct']:5.1f} % / "
                f"{big['cpu_pct']:5.1f} %  (load {runs[-1][1]['load']:.1f}; heap trimmed before the clock: "
                f"{trim:.0f} ms at most, see bench_runner.py)",
                flush=True,
            )
    return missed, rows


def harness_runs(bench_runner, ps: Path, name: str, tmp: Path, n_small: int, rounds: int) -> list:
    """[(small run, large run)] of ``rounds`` rounds, after a warm-up run of the small size; each run
    into a fresh results folder (nothing cached)."""
    conf = {"max_keypoints": 1024}

    def run(tag: str, pairs: int | None) -> dict:
        out = tmp / f"{name}-{tag}"
        return bench_runner.measure_run(ps, name, conf, out, argparse.Namespace(pairs=pairs, workers=1))

    run("warm", n_small)
    return [(run(f"small-{r}", n_small), run(f"large-{r}", None)) for r in range(rounds)]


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


def at_least_one(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}")
    return n


def at_least_two(text: str) -> int:
    n = int(text)
    if n < 2:
        raise argparse.ArgumentTypeError(f"expected an integer >= 2 (frames of a run), got {text}")
    return n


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
    p.add_argument(
        "--harness-frames",
        type=at_least_two,
        nargs=2,
        default=[16, 64],
        metavar=("SMALL", "LARGE"),
        help="--harness: the two run sizes in frames whose slope is the cost per pair (default 16 64)",
    )
    p.add_argument(
        "--harness-rounds", type=at_least_one, default=1, help="--harness: rounds of both sizes (default 1)"
    )
    p.add_argument(
        "--memory-table", action="store_true", help="also peak RSS at 640x480 / 2016x1200 x 512-2048"
    )
    p.add_argument("--no-calls", action="store_true", help="skip the per-call measurements")
    p.add_argument(
        "--against",
        nargs="?",
        const=ISSUE_BASELINE,
        default=None,
        metavar="REF",
        help=f"also frames per second against commit REF's code on the same frames, interleaved "
        f"(without REF: {ISSUE_BASELINE}, main before the allocator and model-speed work)",
    )
    p.add_argument(
        "--rounds", type=at_least_one, default=3, help="--against: rounds of both sides (default 3)"
    )
    p.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="--check judges --against's speed-up and --harness's share on wall time (an idle machine) or "
        "user + system time (a loaded one)",
    )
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
    if args.against:
        missed += against(args, [n for n in names if n not in failed])
    harness_rows = []
    if args.harness:
        harness_missed, harness_rows = harness(args, [n for n in names if n not in failed])
        missed += harness_missed
    memory = memory_table(args, [n for n in names if n not in failed]) if args.memory_table else []
    if args.json:
        Path(args.json).write_text(
            json.dumps({"rows": rows, "memory": memory, "harness": harness_rows}, indent=1)
        )
    print("\ntargets missed: " + (", ".join(missed) if missed else "none"))
    return 1 if args.check and missed else 0


if __name__ == "__main__":
    sys.exit(main())
