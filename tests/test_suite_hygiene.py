"""The test suite tests the installed package and passes on any machine of the supported kinds.

- A test imports ``loaders``, ``baselines`` and ``leaderboard`` as ``forestbench.loaders`` (and so on),
  the names they install under: a bare ``loaders.pairset`` is a second module object under
  ``python -m pytest`` (a monkeypatch on it patches a copy the package never calls) and fails to
  import under a plain ``pytest``.
- No test asserts on wall time or sleeps to order events: on a loaded 2-core machine both are flaky.
"""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
#: the folders that install under another name (pyproject.toml's package-dir)
INSTALLED_AS = {name: f"forestbench.{name}" for name in ("loaders", "baselines", "leaderboard")}


def bare_imports(source: str) -> list[tuple[int, str]]:
    """(line, module) of every import of a top-level folder by its folder name, anywhere in the module."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names = [node.module or ""]
        else:
            continue
        found += [(node.lineno, n) for n in names if n.split(".")[0] in INSTALLED_AS]
    return found


def test_the_check_finds_a_bare_import():
    src = "import os\nfrom loaders.pairset import PairSet\ndef f():\n    import baselines.sift\n"
    assert bare_imports(src) == [(2, "loaders.pairset"), (4, "baselines.sift")]
    assert bare_imports("from forestbench.loaders import pairset\nfrom . import loaders\n") == []


def test_no_test_imports_a_folder_by_its_folder_name():
    bad = [
        f"{path.name}:{line} imports {mod} (use {INSTALLED_AS[mod.split('.')[0]]})"
        for path in sorted(TESTS.rglob("*.py"))
        for line, mod in bare_imports(path.read_text(encoding="utf-8"))
    ]
    assert not bad, bad


def test_the_folder_names_are_not_importable_beside_the_package():
    """After the suite's modules are imported, no module object lives under a folder name: the test
    modules and the package share one copy of each module (so a monkeypatch patches the one in use)."""
    for mod in ("test_data_pairset", "test_data_labels", "test_data_tartanair", "test_data_finnforest"):
        importlib.import_module(mod)
    assert not [m for m in sys.modules if m.split(".")[0] in INSTALLED_AS]


def test_the_pairset_monkeypatches_patch_the_modules_the_package_uses():
    import test_data_pairset

    from forestbench.loaders import PairSet, tartanair

    # the builder `data build tartanair` calls, and the module whose label_depth PairSet.label calls
    assert test_data_pairset.pairset_build is sys.modules[tartanair.build_pairset.__module__]
    assert test_data_pairset.pairset_mod is sys.modules[PairSet.__module__]


def clock_calls(source: str) -> list[tuple[int, str]]:
    """(line, call) of every ``time.sleep`` / ``time.perf_counter`` / ``time.time`` / ``time.monotonic``
    call of a module (the wall clock: a test that measures or waits with it depends on the machine's load)."""
    clocks = {"sleep", "perf_counter", "time", "monotonic"}
    found = []
    for node in ast.walk(ast.parse(source)):
        f = node.func if isinstance(node, ast.Call) else None
        if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and f.value.id == "time":
            if f.attr in clocks:
                found.append((node.lineno, f"time.{f.attr}"))
    return sorted(found)


def test_the_clock_check_finds_sleeps_and_clock_reads():
    src = "import time\ndef test():\n    time.sleep(0.1)\n    t = 1\n"
    src += "    assert time.perf_counter() - t < 0.1\n"
    assert clock_calls(src) == [(3, "time.sleep"), (5, "time.perf_counter")]
    assert clock_calls("import time\nx = time.strftime('%Y')\n") == []


#: the test modules that may read the wall clock, and why (each waits for another process or a signal
#: with a deadline far above the wait it needs; none asserts that something was fast)
CLOCK_ALLOWED = {
    "test_ray_connect.py": "waits for Ray heads and drivers (deadlines of 10 to 60 s)",
    "test_ray_engine.py": "polls a shard file and a driver until it can kill them mid-write",
    "test_plugin_package.py": "waits up to 30 s for the Ray processes it started to exit, then kills them",
    "test_runner_resume.py": "polls a child run until it has stored items (120 s deadline)",
    "test_stopping.py": "signals its own process and waits in a model call for the handler",
    "test_suite_hygiene.py": "this check's own examples",
}


@pytest.mark.parametrize("path", sorted(TESTS.glob("test_*.py")), ids=lambda p: p.name)
def test_no_test_measures_or_waits_on_the_wall_clock(path):
    if path.name not in CLOCK_ALLOWED:
        assert not clock_calls(path.read_text(encoding="utf-8")), path.name


def ray_temp_dirs(source: str) -> list[int]:
    """Lines of a module that give a Ray instance its temp dir (the RAY_TMPDIR variable or `ray start
    --temp-dir`), or import the cluster utilities: every test that starts Ray does one of these."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and node.value in ("RAY_TMPDIR", "--temp-dir"):
            found.append(node.lineno)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ray.cluster_utils"):
            found.append(node.lineno)
    return sorted(found)


def test_the_ray_check_finds_a_temp_dir_and_the_cluster_utilities():
    src = 'import os\nos.environ["RAY_TMPDIR"] = "/tmp/x"\n'
    src += "def f():\n    from ray.cluster_utils import Cluster\n"
    assert ray_temp_dirs(src) == [2, 4]
    assert ray_temp_dirs('cmd = ["ray", "start", "--head", "--temp-dir", "/tmp/y"]\n') == [1]
    assert ray_temp_dirs('import ray\nx = "RAY_TMPDIR is set"\n') == []


def test_the_files_that_start_ray_share_one_xdist_worker():
    """helpers.RAY_FILES (one unit of work under pytest-xdist, conftest.py) names every test module
    that starts a Ray instance, so that no two instances run at once."""
    from helpers import RAY_FILES

    modules = [p for p in TESTS.glob("test_*.py") if p.name != Path(__file__).name]  # not these examples
    starting = {p.name for p in modules if ray_temp_dirs(p.read_text(encoding="utf-8"))}
    assert starting == RAY_FILES


def test_the_ray_unit_is_handed_out_first():
    """Under `-n 2 --dist loadfile` the first unit sent to a worker is the Ray files' (the longest),
    though xdist would order the units by test count and it has the fewest here."""
    pytest.importorskip("xdist")
    import types

    from conftest import RAY_UNIT, pytest_xdist_make_scheduler

    options = {"dist": "loadfile", "tx": ["2*popen"], "maxschedchunk": None}
    config = types.SimpleNamespace(
        getvalue=options.get, getoption=options.get, option=types.SimpleNamespace(loadscopereorder=True)
    )
    sched = pytest_xdist_make_scheduler(config, None)
    collection = [f"tests/test_a.py::t{i}" for i in range(5)] + [f"tests/test_b.py::t{i}" for i in range(3)]
    collection += ["tests/test_ray_connect.py::t0", "tests/test_ray_engine.py::t0"]

    class Node:
        shutting_down = False

        def __init__(self):
            self.sent = []
            self.gateway = types.SimpleNamespace(id=str(id(self)))

        def send_runtest_some(self, indices):
            self.sent.append([collection[i] for i in indices])

        def shutdown(self):
            pass

    nodes = [Node(), Node()]
    for node in nodes:
        sched.add_node(node)
        sched.add_node_collection(node, collection)
    sched.schedule()
    first = nodes[0].sent[0]
    assert first == ["tests/test_ray_connect.py::t0", "tests/test_ray_engine.py::t0"], nodes[0].sent
    assert sched._split_scope(first[0]) == RAY_UNIT
    assert nodes[1].sent[0] == [f"tests/test_a.py::t{i}" for i in range(5)]  # then by test count
