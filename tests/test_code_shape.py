"""Shape rules of the code that a review would otherwise have to re-check by hand:

* one atomic-write helper: outputs are renamed into place only by ``forestbench.core.cache.atomic_path``;
* one item store: only ``forestbench.core.cache.ItemStore`` writes an HDF5 item's ``done`` flag;
* forestbench/train/ stays small: no function over 40 statements, the package under its budget, and
  the task interface of its loop at most 8 hooks (a trainer is built from parts, not by overriding).

Sizes count the lines on which a statement starts, so that they do not change with the formatter's
line breaks (ruff format).
"""

from __future__ import annotations

import ast
from pathlib import Path

from test_imports import REPO, project_modules

#: (file, function) allowed to rename files: the helper itself, and moving an unreadable cache aside
#: (not an output write: the broken file is kept for inspection under a new name).
RENAMES_OK = {("forestbench/core/cache.py", "atomic_path"), ("forestbench/core/cache.py", "_move_aside")}

#: forestbench/train/ in statement lines: 1,721 when this was written (the held-out and refinement
#: evaluations had moved to forestbench/run/); the budget leaves room for small fixes, not for a second loop.
TRAIN_STATEMENTS_MAX = 1800
FUNCTION_STATEMENTS_MAX = 40


def statement_lines(node: ast.AST) -> int:
    """The number of lines on which a statement of ``node`` starts (formatter-independent size)."""
    return len({n.lineno for n in ast.walk(node) if isinstance(n, ast.stmt)})


def renames(path: Path) -> list[tuple[str, int]]:
    """(enclosing function, line) of every os.replace / os.rename / shutil.move call and every one-argument
    ``.replace(x)`` or ``.rename(x)`` method call (pathlib's; ``str.replace`` takes two arguments)."""
    found = []

    def walk(node, func: str):
        for child in ast.iter_child_nodes(node):
            name = child.name if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else func
            if isinstance(child, ast.Call) and isinstance(child.func, ast.Attribute):
                attr, owner = child.func.attr, child.func.value
                module_call = isinstance(owner, ast.Name) and (owner.id, attr) in {
                    ("os", "replace"),
                    ("os", "rename"),
                    ("shutil", "move"),
                }
                path_call = attr in ("replace", "rename") and len(child.args) == 1 and not child.keywords
                if module_call or path_call:
                    found.append((func, child.lineno))
            walk(child, name)

    walk(ast.parse(path.read_text()), "")
    return found


def test_the_rename_finder_itself(tmp_path):
    f = tmp_path / "m.py"
    f.write_text(
        "import os\nfrom pathlib import Path\n\ndef save(p):\n    tmp = Path(p + '.tmp')\n"
        "    tmp.replace(p)\n    os.rename(tmp, p)\n    return 'a-b'.replace('-', '_')\n"
    )
    assert renames(f) == [("save", 6), ("save", 7)]


def test_one_atomic_write_helper():
    bad = []
    for path in sorted(set(project_modules().values())):
        rel = str(path.relative_to(REPO))
        bad += [
            f"{rel}:{line} ({func or 'module level'})"
            for func, line in renames(path)
            if (rel, func) not in RENAMES_OK
        ]
    assert bad == [], (
        "write outputs through forestbench.core.cache.atomic_path, not by renaming: " + ", ".join(bad)
    )


#: The one module that may write an item's done flag (``ItemStore.finish`` and ``copy_item``).
DONE_WRITERS_OK = {"forestbench/core/cache.py"}
#: How the flag's name is spelled: the literal, or the store's constant.
_DONE_NAMES = {"done", "DONE_ATTR"}


def _is_done_key(node) -> bool:
    return (isinstance(node, ast.Constant) and node.value == "done") or (
        isinstance(node, ast.Name) and node.id in _DONE_NAMES
    )


def _is_attrs(node) -> bool:
    return isinstance(node, ast.Attribute) and node.attr == "attrs"


def done_flag_writes(source: str) -> list[int]:
    """Lines that write an h5py attribute named done: ``x.attrs["done"] = ...`` (any assignment form),
    ``x.attrs.update({"done": ...})`` / ``update(done=...)``, ``x.attrs.create("done", ...)`` and
    ``x.attrs.modify("done", ...)``. Deleting the flag (``del``) writes nothing."""
    found = []
    for node in ast.walk(ast.parse(source)):
        targets = []
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, (ast.AugAssign, ast.AnnAssign)):
            targets = [node.target]
        for t in targets:
            for sub in ast.walk(t):
                if isinstance(sub, ast.Subscript) and _is_attrs(sub.value) and _is_done_key(sub.slice):
                    found.append(node.lineno)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and _is_attrs(node.func.value):
            method, args = node.func.attr, node.args
            named = method in ("create", "modify", "__setitem__") and args and _is_done_key(args[0])
            in_dict = method == "update" and any(
                isinstance(a, ast.Dict) and any(k is not None and _is_done_key(k) for k in a.keys)
                for a in args
            )
            keyword = method == "update" and any(k.arg == "done" for k in node.keywords)
            if named or in_dict or keyword:
                found.append(node.lineno)
    return sorted(set(found))


def test_the_done_flag_finder_itself():
    src = (
        "def f(g, h, DONE_ATTR='done'):\n"
        "    g.attrs['done'] = True\n"  # 2
        "    g.attrs.update({'path': 'p', 'done': True})\n"  # 3
        "    h.attrs.update(done=True)\n"  # 4
        "    g.attrs.create('done', True)\n"  # 5
        "    g.attrs[DONE_ATTR] = True\n"  # 6
        "    del g.attrs['done']\n"  # a deletion writes nothing
        "    g.attrs['session'] = 'done'\n"  # another attribute
        "    return g.attrs.get('done', False)\n"  # a read
    )
    assert done_flag_writes(src) == [2, 3, 4, 5, 6]


def test_only_the_item_store_writes_done_flags():
    bad = []
    for path in sorted(set(project_modules().values())):
        rel = str(path.relative_to(REPO))
        if rel not in DONE_WRITERS_OK:
            bad += [f"{rel}:{line}" for line in done_flag_writes(path.read_text())]
    assert bad == [], "write cache items through forestbench.core.cache.ItemStore (finish): " + ", ".join(bad)


def test_a_reintroduced_done_flag_writer_is_found():
    """ForestVO's training-set builder writing its own flag again (as it did before the store) is caught."""
    path = REPO / "forestbench" / "train" / "forestvo" / "trainset.py"
    source = path.read_text()
    assert done_flag_writes(source) == []
    again = source + '\n\ndef _mark(g):\n    g.attrs.update({"path": "p", "name": "n", "done": True})\n'
    assert len(done_flag_writes(again)) == 1
    assert done_flag_writes(REPO.joinpath("forestbench/core/cache.py").read_text())  # the store's own


def _functions(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.lineno, statement_lines(node)


def test_train_functions_are_short_and_the_package_small():
    files = sorted((REPO / "forestbench" / "train").rglob("*.py"))
    long = [
        f"{p.relative_to(REPO)}:{line} {name} ({n} statements)"
        for p in files
        for name, line, n in _functions(p)
        if n > FUNCTION_STATEMENTS_MAX
    ]
    assert long == [], f"functions over {FUNCTION_STATEMENTS_MAX} statements: {long}"
    n = sum(statement_lines(ast.parse(p.read_text())) for p in files)
    assert 600 < n <= TRAIN_STATEMENTS_MAX, (
        f"forestbench/train/ is {n} statements (budget {TRAIN_STATEMENTS_MAX})"
    )


#: Hooks of forestbench.train.loop.Task (build, prepare, schedule, batches, loss, validate, export, close).
TASK_HOOKS_MAX = 8


def test_the_task_interface_stays_small():
    tree = ast.parse((REPO / "forestbench" / "train" / "loop.py").read_text())
    task = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Task")
    hooks = [n.name for n in task.body if isinstance(n, ast.FunctionDef) and not n.name.startswith("_")]
    assert 0 < len(hooks) <= TASK_HOOKS_MAX, f"loop.Task has {len(hooks)} hooks: {hooks}"
