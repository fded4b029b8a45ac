"""The project's import graph, from an AST walk of every module: no cycle, and no project import inside
a function except the deferrals listed here (each with its reason in a comment at the import).

An import of ``a.b.c`` runs ``a/__init__``, ``a.b/__init__`` and ``a.b.c``; the packages above the
importing module are already initialised when it runs, so they add no edge. Imports inside functions
count as edges (they run whenever the function does); ``if TYPE_CHECKING:`` blocks do not run.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: package -> folder (pyproject.toml's package-dir)
ROOTS = {
    "forestbench": REPO / "forestbench",
    "forestbench.loaders": REPO / "loaders",
    "forestbench.baselines": REPO / "baselines",
    "forestbench.leaderboard": REPO / "leaderboard",
}


def project_modules() -> dict[str, Path]:
    """{dotted module name: file} of every module of the installed packages (a package is its __init__)."""
    mods = {}
    for pkg, root in ROOTS.items():
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).with_suffix("").parts
            if rel[-1] == "__init__":
                rel = rel[:-1]
            name = ".".join((pkg, *rel))
            if pkg == "forestbench" and rel and f"forestbench.{rel[0]}" in ROOTS:
                continue  # (no such folder today; a nested copy would shadow the mapping)
            mods[name] = path
    return mods


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def imports(name: str, path: Path, mods: dict) -> list[tuple[str, int, bool]]:
    """(imported project module, line, inside a function) of every import statement of one module."""
    # The transitive walks ask for the same module many times: cached by its text and the module names.
    return list(_imports(name, path.name == "__init__.py", path.read_text(), frozenset(mods)))


@functools.lru_cache(maxsize=None)
def _imports(name: str, is_package: bool, text: str, mods: frozenset) -> tuple[tuple[str, int, bool], ...]:
    package = name if is_package else name.rpartition(".")[0]
    found = []

    def add(target: str, node, in_function: bool):
        # "from a.b import c": the module a.b.c when it is one, else the module a.b
        while target and target not in mods:
            target = target.rpartition(".")[0]
        if target:
            found.append((target, node.lineno, in_function))

    def walk(node, in_function: bool):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                continue
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for a in child.names:
                    add(a.name, child, in_function)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    parts = package.split(".")
                    parts = parts[: len(parts) - child.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                for a in child.names:
                    add(f"{base}.{a.name}" if a.name != "*" else base, child, in_function)
            walk(child, inner)

    walk(ast.parse(text), False)
    return tuple(found)


def runs(importer: str, target: str) -> list[str]:
    """The modules an import of ``target`` executes from ``importer``: target and its packages, less the
    packages above the importer (already initialised)."""
    parts = target.split(".")
    chain = [".".join(parts[:k]) for k in range(1, len(parts) + 1)]
    above = {".".join(importer.split(".")[:k]) for k in range(1, len(importer.split(".")) + 1)}
    return [m for m in chain if m not in above]


def graph(mods: dict) -> dict[str, set]:
    g = {m: set() for m in mods}
    for m, path in mods.items():
        for target, _, _ in imports(m, path, mods):
            g[m].update(t for t in runs(m, target) if t in mods and t != m)
    return g


def cycles(g: dict) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in g:
        if root in index:
            continue
        work = [(root, iter(sorted(g[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = counter[0]
                counter[0] += 1
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(g[w]))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return out


def test_the_walk_finds_a_cycle_through_a_function_import(tmp_path):
    """The checker itself: a cycle closed by an import inside a function, and one through a package
    __init__, are both found; a child importing its own package is not a cycle."""
    mods = {
        "p": tmp_path / "p" / "__init__.py",
        "p.a": tmp_path / "p" / "a.py",
        "p.b": tmp_path / "p" / "b.py",
        "q": tmp_path / "q" / "__init__.py",
        "q.c": tmp_path / "q" / "c.py",
    }
    for path in mods.values():
        path.parent.mkdir(exist_ok=True)
    mods["p"].write_text("from . import a\n")
    mods["p.a"].write_text("from p import b\n")  # its own package: initialised already
    mods["p.b"].write_text("def f():\n    from q.c import g\n")
    mods["q"].write_text("")
    mods["q.c"].write_text("import p.a\n")  # runs p/__init__ -> p.a -> p.b -> (in f) q.c
    got = cycles(graph(mods))
    assert got == [["p", "p.a", "p.b", "q.c"]]
    mods["p.b"].write_text("import q\n")
    assert cycles(graph(mods)) == []


def test_no_import_cycle_in_the_project():
    mods = project_modules()
    assert len(mods) > 80 and "forestbench.train.loop" in mods and "forestbench.baselines.forestvo" in mods
    assert cycles(graph(mods)) == []


#: Third-party libraries slow enough to import that a project import may be deferred into a function to
#: keep them out of a path that does not need them (`forestbench --help` and `forestbench baselines` load
#: none of torch, kornia, cv2, h5py, matplotlib: tests/test_packaging.py, test_baselines_registry.py).
HEAVY = {
    "torch",
    "kornia",
    "cv2",
    "h5py",
    "matplotlib",
    "ray",
    "poselib",
    "evo",
    "pandas",
    "pyarrow",
    "scipy",
}


def external_imports(path: Path) -> set[str]:
    """Top-level names of the third-party modules a module imports when it is imported (not in functions)."""
    return set(_external_imports(path.read_text()))


@functools.lru_cache(maxsize=None)
def _external_imports(text: str) -> frozenset[str]:
    found = set()

    def walk(node):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) or (
                isinstance(child, ast.If) and _is_type_checking(child)
            ):
                continue
            if isinstance(child, ast.Import):
                found.update(a.name.split(".")[0] for a in child.names)
            elif isinstance(child, ast.ImportFrom) and not child.level and child.module:
                found.add(child.module.split(".")[0])
            walk(child)

    walk(ast.parse(text))
    return frozenset(found - {"forestbench"})


def loads_heavy(target: str, mods: dict) -> set[str]:
    """The HEAVY libraries an import of project module ``target`` loads (module level, transitively)."""
    seen, todo, heavy = set(), [m for m in runs("", target) if m in mods], set()
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        heavy |= external_imports(mods[m]) & HEAVY
        todo += [
            t
            for tgt, _, inside in imports(m, mods[m], mods)
            if not inside
            for t in runs("", tgt)
            if t in mods
        ]
    return heavy


def deferral_reason(path: Path, line: int) -> str:
    """The text after ``# deferred:`` on the import's line, or on the comment line just above the block
    of consecutive import lines it belongs to ("" when there is none)."""
    lines = path.read_text().splitlines()
    k = line - 1
    if "# deferred:" in lines[k]:
        return lines[k].split("# deferred:", 1)[1].strip()
    while k > 0 and lines[k - 1].strip().startswith(("from ", "import ")):
        k -= 1
    above = lines[k - 1].strip() if k > 0 else ""
    return above.split("# deferred:", 1)[1].strip() if above.startswith("# deferred:") else ""


def undeclared_function_imports(mods: dict) -> list[str]:
    """Project imports inside functions that are not a declared deferral of a heavy library: a deferral
    carries ``# deferred: <why>`` at the import, and the module it imports must load a HEAVY library
    (otherwise deferring buys nothing and the import belongs at the top of the module)."""
    bad = []
    for m, path in sorted(mods.items()):
        for target, line, inside in imports(m, path, mods):
            if not inside:
                continue
            where = f"{path.relative_to(REPO) if path.is_relative_to(REPO) else path}:{line} imports {target}"
            if not deferral_reason(path, line):
                bad.append(f"{where} inside a function without a '# deferred: <why>' comment")
            elif not loads_heavy(target, mods):
                bad.append(f"{where} deferred, but it loads none of {sorted(HEAVY)}: import it at the top")
    return bad


def test_the_deferral_check_itself(tmp_path):
    mods = {
        "p": tmp_path / "p" / "__init__.py",
        "p.light": tmp_path / "p" / "light.py",
        "p.heavy": tmp_path / "p" / "heavy.py",
        "p.user": tmp_path / "p" / "user.py",
    }
    for path in mods.values():
        path.parent.mkdir(exist_ok=True)
    mods["p"].write_text("")
    mods["p.light"].write_text("import json\n")
    mods["p.heavy"].write_text("from . import light\nimport torch.nn\n")
    mods["p.user"].write_text(
        "def f():\n    # deferred: torch loads only when f runs\n    from . import heavy\n"
    )
    assert undeclared_function_imports(mods) == []
    mods["p.user"].write_text("def f():\n    # deferred: torch\n    import json\n    from . import heavy\n")
    assert undeclared_function_imports(mods) == []  # one comment above a block of imports
    mods["p.user"].write_text("def f():\n    # deferred: torch\n    x = 1\n    from . import heavy\n")
    assert len(undeclared_function_imports(mods)) == 1  # the comment is not above the import's block
    mods["p.user"].write_text("def f():\n    from . import heavy\n")  # no reason given
    assert len(undeclared_function_imports(mods)) == 1
    mods["p.user"].write_text("def f():\n    from . import light  # deferred: nothing\n")  # buys nothing
    assert "loads none of" in undeclared_function_imports(mods)[0]
    mods["p.light"].write_text("from . import heavy\n")  # now it does, through heavy
    assert undeclared_function_imports(mods) == []


def test_no_project_import_inside_functions():
    """Project imports sit at the top of their module; the only exceptions defer a heavy library, say why
    at the import, and import a module that really loads one (the whole project, not only train/)."""
    bad = undeclared_function_imports(project_modules())
    assert bad == [], f"{len(bad)} function-level project imports:\n" + "\n".join(bad)


def test_train_layers():
    """train/ imports only downwards: ddp, checkpoint, config < loop < the trainers; no trainer imports
    the other, and nothing under train/ imports the CLI or forestbench.vo."""
    mods = project_modules()
    g = graph(mods)
    train = {m for m in mods if m.startswith("forestbench.train.")}
    for m in train:
        deps = g[m]
        assert not {d for d in deps if d.startswith(("forestbench.cli", "forestbench.vo"))}, m
        if m.startswith("forestbench.train.forestglue"):
            assert not {d for d in deps if d.startswith("forestbench.train.forestvo")}, m
        if m.startswith("forestbench.train.forestvo"):
            assert not {d for d in deps if d.startswith("forestbench.train.forestglue")}, m
    for low in ("forestbench.train.ddp", "forestbench.train.checkpoint", "forestbench.train.config"):
        assert not {
            d for d in g[low] if d.startswith("forestbench.train.") and d != "forestbench.train.ddp"
        }, low


# --------------------------------------------------------------------------------------------------
# Layers: which package may import which
# --------------------------------------------------------------------------------------------------
#: The packages of the project and what each may import (the three top-level folders count as the
#: packages they install as). ``core`` is the ground; a package imports only packages listed for it, so
#: the package graph has no loop. ``forestbench`` itself (``__version__``) may be imported by all.
LAYERS: dict[str, set[str]] = {
    "core": set(),
    "metrics": {"core"},
    "protocols": {"core"},
    "loaders": {"core", "metrics", "protocols"},
    "baselines": {"core", "metrics"},
    "leaderboard": {"core", "metrics", "protocols"},
    "train": {"core", "metrics", "protocols", "loaders", "baselines"},
    "run": {"core", "metrics", "protocols", "loaders", "baselines", "train"},
    "vo": {"core", "metrics", "protocols", "loaders", "baselines", "run"},
    "distributed": {"core", "metrics", "protocols", "loaders", "baselines", "run", "vo"},
    "show": {"core", "metrics", "protocols", "loaders", "baselines", "run", "leaderboard"},
    "reproduce": {
        "core",
        "metrics",
        "protocols",
        "loaders",
        "baselines",
        "run",
        "vo",
        "distributed",
        "leaderboard",
        "show",
    },
    "cli": {
        "core",
        "metrics",
        "protocols",
        "loaders",
        "baselines",
        "leaderboard",
        "train",
        "run",
        "vo",
        "distributed",
        "show",
        "reproduce",
    },
}
#: Edges of today's code that the layering forbids and that are being removed (#34). Must end empty.
BEING_REMOVED: set[tuple[str, str]] = set()


def package_of(module: str) -> str:
    """The LAYERS key of a project module (``forestbench.__main__`` is the CLI's entry)."""
    parts = module.split(".")
    if module in ("forestbench", "forestbench.__main__"):
        return "forestbench" if module == "forestbench" else "cli"
    return parts[1]


def package_edges(mods: dict) -> dict[tuple[str, str], list[str]]:
    """{(importer package, imported package): ['file:line imports module', ...]} over every import,
    inside functions too (``if TYPE_CHECKING:`` blocks excluded)."""
    edges: dict[tuple[str, str], list[str]] = {}
    for m, path in mods.items():
        a = package_of(m)
        for target, line, _ in imports(m, path, mods):
            b = package_of(target)
            if a != b and b != "forestbench":
                where = path.relative_to(REPO) if path.is_relative_to(REPO) else path
                edges.setdefault((a, b), []).append(f"{where}:{line} imports {target}")
    return edges


def test_layers_have_no_loop():
    """The allowed directions themselves form no loop (a topological order exists)."""
    order, todo = [], dict(LAYERS)
    while todo:
        ready = [p for p, deps in todo.items() if deps <= set(order)]
        assert ready, f"a loop among {sorted(todo)}"
        order += sorted(ready)
        for p in ready:
            del todo[p]


def test_every_import_follows_the_layers():
    mods = project_modules()
    packages = {package_of(m) for m in mods} - {"forestbench"}
    assert packages <= set(LAYERS), f"packages without a layer: {sorted(packages - set(LAYERS))}"
    bad = [
        f"{a} -> {b}: " + "; ".join(where[:3])
        for (a, b), where in sorted(package_edges(mods).items())
        if b not in LAYERS[a] and (a, b) not in BEING_REMOVED
    ]
    assert bad == [], "imports against the layers (tests/test_imports.py LAYERS):\n" + "\n".join(bad)


def test_the_layer_check_finds_a_reintroduced_loop(tmp_path):
    """baselines importing vo (the loop #34 removed) is caught, inside a function too."""
    mods = project_modules()
    fake = tmp_path / "fake_forestvo.py"
    fake.write_text("def track():\n    from forestbench import vo\n")
    mods["forestbench.baselines.fake_forestvo"] = fake
    edges = package_edges(
        {"forestbench.baselines.fake_forestvo": fake, "forestbench.vo": mods["forestbench.vo"]}
    )
    assert ("baselines", "vo") in edges and "vo" not in LAYERS["baselines"]
