"""Does harness work beside a timed call slow it? Measured ratios behind the runner's overlap policy.

    .venv/bin/python benchmarks/bench_overlap.py [--calls 240] [--runs 10] [--max-keypoints 2048]

The runner does harness work beside a timed call only on a core the call leaves free
(docs/running.md, "Timing and the harness overhead"). This script measures on this machine, on a
synthetic forest of 640x480 frames:

1. SIFT extract calls (OpenCV, every core) round-robin: alone and beside one image decoder
   thread. Why stage 1 decodes the next images between the model's calls when it uses every core.
2. PoseLib calls round-robin: alone and beside stage 2's scoring work (labels and metrics of
   other pairs, ``runner._pair_inputs``) running all the time, with the runner's switch interval:
   the worst case, every estimate overlapped.
3. Whole evaluations alternating: the scoring thread beside the estimator (what stage 2 does where
   a core is free; it runs ahead and is done after the first ~20 % of the estimates) vs everything
   between the estimates. Summed estimate time and evaluation wall time.

Each comparison prints the ratio of the summed call times with a 95 % bootstrap interval over the
paired calls: an interval reaching no higher than 1.01 means the overlap costs the timing columns at
most 1 %; "SLOWER" means it costs more. Single calls on a shared VM vary by +-20 %, so few calls give
wide intervals; other processes on the machine invalidate the comparison (the load is printed).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

TOLERANCE = 0.01


def make_pairset(tmp: Path, frames: int) -> Path:
    from forestbench.loaders import build_tartanair_pairset
    from forestbench.loaders.synthetic import generate

    generate(tmp / "synth", sequences=1, frames=frames, progress=False)
    return build_tartanair_pairset(tmp / "synth", tmp / "synth.h5", max_gap=2, progress=False)


class Beside:
    """A background thread that repeats ``work`` while ``on`` is set."""

    def __init__(self, work):
        self.work, self.on, self.quit, self.done = work, threading.Event(), threading.Event(), 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        k = 0
        while not self.quit.is_set():
            if self.on.wait(0.01):
                self.work(k)
                k += 1
                self.done += 1

    def close(self) -> None:
        self.on.clear()
        self.quit.set()
        self.thread.join()


def round_robin(call, modes: dict, n: int) -> dict:
    """Time ``call(i)`` n times per mode, modes interleaved; each mode's Beside (or None) runs only
    during its own calls. Returns mode -> (times in ms, work items done beside per call)."""
    out = {m: ([], []) for m in modes}
    names = list(modes)
    for i in range(n * len(names)):
        m = names[i % len(names)]
        side = modes[m]
        if side is not None:
            side.on.set()
            time.sleep(0.003)  # the worker is running when the call starts
        before = side.done if side is not None else 0
        t0 = time.perf_counter()
        call(i // len(names))
        out[m][0].append((time.perf_counter() - t0) * 1e3)
        if side is not None:
            out[m][1].append(side.done - before)
            side.on.clear()
    return {m: (np.array(t), np.array(d)) for m, (t, d) in out.items()}


def ratio_interval(a: np.ndarray, b: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """Ratio of sums a/b of paired samples and its 95 % bootstrap interval over the pairs."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), (2000, len(a)))
    boot = a[idx].sum(1) / b[idx].sum(1)
    return float(a.sum() / b.sum()), float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def verdict(lo: float, hi: float) -> str:
    if lo > 1 + TOLERANCE:
        return "SLOWER"
    return "within 1 %" if hi <= 1 + TOLERANCE else "no slowdown found at this precision" if lo <= 1 else ""


def report(title: str, res: dict, base: str = "alone") -> None:
    print(title)
    ref = res[base][0]
    for m, (t, done) in res.items():
        extra = f"; {done.mean():.2f} items done beside per call" if len(done) else ""
        if m == base:
            print(f"  {m:28s} mean {t.mean():7.2f} ms, median {np.median(t):7.2f} ms")
            continue
        r, lo, hi = ratio_interval(t, ref)
        print(f"  {m:28s} mean {t.mean():7.2f} ms, median {np.median(t):7.2f} ms, time ratio {r:.3f} "
              f"(95 % {lo:.3f}-{hi:.3f}: {verdict(lo, hi)}){extra}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=240, help="timed calls per mode in parts 1 and 2")
    ap.add_argument("--runs", type=int, default=10, help="alternating whole runs per setting in part 3")
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--frames", type=int, default=24, help="synthetic frames")
    args = ap.parse_args()

    import h5py

    from forestbench import runner
    from forestbench.baselines import get_baseline

    print(f"machine: {os.cpu_count()} CPUs ({runner.usable_cores()} usable), load {os.getloadavg()[0]:.2f}, "
          f"cores busy elsewhere {runner.busy_cores_elsewhere()}")
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        ps_path = make_pairset(tmp, args.frames)
        conf = {"max_keypoints": args.max_keypoints}
        res = runner.run_benchmark_detailed(ps_path, "sift-nn", conf, out_dir=tmp / "warm", progress=False)
        plan, ps = res.plan, res.plan.pairset
        frames = [int(f) for f in plan.frame_indices]
        views = [runner.make_view(ps, f) for f in frames]
        paths = [ps.image_path(f) for f in frames]

        # 1. the model beside an image decoder
        from forestbench.loaders.tartanair import read_image

        model = get_baseline("sift-nn", **conf)
        model.extract(views[0])
        side = Beside(lambda k: read_image(paths[k % len(paths)]))
        try:
            part1 = round_robin(lambda i: model.extract(views[i % len(views)]),
                                {"alone": None, "beside a decoder": side}, args.calls)
        finally:
            side.close()
        report(f"1. sift-nn extract ({args.max_keypoints} keypoints, OpenCV {runner.model_cpu_threads('cpu')} "
               f"threads), {args.calls} calls per mode:", part1)

        # 2. PoseLib beside stage 2's scoring work
        with h5py.File(plan.cache_path, "r") as h5:
            fd = runner._FrameData(ps, h5["features"].id, sparse=True, images=True)
            inputs = [runner._pair_inputs(plan, h5["matches"].id, fd, q) for q in plan.pair_indices.tolist()]
            pairs = plan.pair_indices.tolist()
            state = {"frames": None}

            def score(k):
                if k % len(pairs) == 0:
                    state["frames"] = runner._FrameData(ps, h5["features"].id, sparse=True, images=True)
                runner._pair_inputs(plan, h5["matches"].id, state["frames"], pairs[k % len(pairs)])

            def estimate(i):
                _, m, gt = inputs[i % len(inputs)]
                runner.pose_metrics(m, gt, estimator="poselib", ransac_th_px=plan.ransac_th_px, seed=0)

            old = sys.getswitchinterval()
            sys.setswitchinterval(min(old, runner.EVAL_SWITCH_INTERVAL_S))
            side = Beside(score)
            try:
                part2 = round_robin(estimate, {"alone": None, "beside labels and metrics": side}, args.calls)
            finally:
                side.close()
                sys.setswitchinterval(old)
        report(f"2. PoseLib relative pose ({plan.ransac_th_px} px), {args.calls} calls per mode:", part2)

        # 3. whole evaluations, alternating; per-pair estimate times paired across the settings
        print(f"3. whole evaluations, alternating ({args.runs} runs each, {len(plan.pair_indices)} pairs):")
        est_ms = {True: [], False: []}
        eval_wall = {True: [], False: []}
        orig_threads, orig_busy = runner.estimator_cpu_threads, runner.busy_cores_elsewhere
        runner.busy_cores_elsewhere = lambda: 0  # the comparison needs the scoring thread in its runs
        try:
            for r in range(args.runs):
                for beside in ((True, False) if r % 2 == 0 else (False, True)):
                    runner.estimator_cpu_threads = orig_threads if beside else (lambda method: 10 ** 6)
                    runner.clear_frame_cache()
                    t0 = time.perf_counter()
                    df = runner.evaluate(plan, progress=False)
                    eval_wall[beside].append(time.perf_counter() - t0)
                    est_ms[beside].append(df["estimate_ms"].to_numpy())
        finally:
            runner.estimator_cpu_threads, runner.busy_cores_elsewhere = orig_threads, orig_busy
        rows = [("estimate, scoring thread vs scoring between estimates", est_ms, eval_wall, "evaluation")]
        for what, times, walls, stage in rows:
            a, b = np.ravel(times[True]), np.ravel(times[False])
            r, lo, hi = ratio_interval(a, b)
            print(f"  {what}: time ratio {r:.3f} (95 % {lo:.3f}-{hi:.3f}: {verdict(lo, hi)}); "
                  f"{stage} wall {np.mean(walls[True]):.2f} s vs {np.mean(walls[False]):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
