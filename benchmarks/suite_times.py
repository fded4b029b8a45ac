"""Wall and CPU time of the test suite per test file: a pytest plugin, and the table it writes.

    FB_SUITE_TIMES=times.jsonl python -m pytest -p suite_times ...     # PYTHONPATH=benchmarks
    python benchmarks/suite_times.py times.jsonl [other.jsonl]          # the table (two files: side by side)

Each pytest process (the only one, or each xdist worker) appends one JSON line per test file to
$FB_SUITE_TIMES: the file, the worker, the wall seconds of its tests' setup, call and teardown (a
module fixture's teardown counts for the file whose last test ends it), and their CPU seconds: user +
system of the pytest process and of the child processes it waited for in that time (a subprocess the
test ran; the processes of a Ray cluster count where they are reaped). Wall time on a loaded machine
grows with the load; CPU time hardly does, so compare CPU time across machines and states of load.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
from collections import defaultdict

import pytest


def _cpu_s() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


class _FileTimes:
    def __init__(self, path: str):
        self.path = path
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.tests: dict[str, int] = defaultdict(int)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        name = item.nodeid.split("::")[0]
        wall0, cpu0 = time.perf_counter(), _cpu_s()
        yield
        self.wall[name] += time.perf_counter() - wall0
        self.cpu[name] += _cpu_s() - cpu0
        self.tests[name] += 1

    def pytest_sessionfinish(self, session):
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(self.path, "a") as f:
            for name in self.wall:
                row = {"file": name, "worker": worker, "tests": self.tests[name]}
                row.update(wall_s=round(self.wall[name], 2), cpu_s=round(self.cpu[name], 2))
                f.write(json.dumps(row) + "\n")


def pytest_configure(config):
    path = os.environ.get("FB_SUITE_TIMES")
    if path:  # under xdist the controller runs no test: only the workers write lines
        config.pluginmanager.register(_FileTimes(path), "suite_times_recorder")


def _load(path: str) -> dict[str, dict]:
    per_file: dict[str, dict] = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                raise SystemExit(f"{path}:{n}: not a JSON line of suite_times ({exc})") from None
            acc = per_file.setdefault(row["file"], {"tests": 0, "wall_s": 0.0, "cpu_s": 0.0})
            for key in acc:
                acc[key] += row[key]
    return per_file


def main(argv: list[str]) -> int:
    if not 1 <= len(argv) <= 2:
        print(__doc__.strip().splitlines()[0], "\nusage: suite_times.py TIMES.jsonl [OTHER.jsonl]")
        return 1
    tables = [_load(p) for p in argv]
    files = sorted(set().union(*tables), key=lambda f: -max(t.get(f, {}).get("cpu_s", 0) for t in tables))
    head = "".join(f"{'wall_s':>9}{'cpu_s':>9}" for _ in tables)
    print(f"{'file':<44}{'tests':>6}{head}")
    for f in files:
        cells = "".join(
            f"{t[f]['wall_s']:9.1f}{t[f]['cpu_s']:9.1f}" if f in t else f"{'-':>9}{'-':>9}" for t in tables
        )
        print(f"{f:<44}{max(t.get(f, {}).get('tests', 0) for t in tables):6d}{cells}")
    totals = "".join(
        f"{sum(r['wall_s'] for r in t.values()):9.1f}{sum(r['cpu_s'] for r in t.values()):9.1f}"
        for t in tables
    )
    print(f"{'total (sum over files)':<50}{totals}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
