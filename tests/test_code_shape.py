"""Shape rules of the code that a review would otherwise have to re-check by hand (issue #22):

* one atomic-write helper: outputs are renamed into place only by ``forestbench.cache.atomic_path``;
* forestbench/train/ stays small: no function over 60 lines, the package under its line budget.
"""

from __future__ import annotations

import ast
from pathlib import Path

from test_imports import REPO, project_modules

#: (file, function) allowed to rename files: the helper itself, and moving an unreadable cache aside
#: (not an output write: the broken file is kept for inspection under a new name).
RENAMES_OK = {("forestbench/cache.py", "atomic_path"), ("forestbench/run/predictions.py", "open_cache")}

#: forestbench/train/ in lines (`wc -l`): 3,160 when this was written (2,666 without the refinement's
#: refine.py and refine_eval.py); the budget leaves room for small fixes, not for a second loop.
TRAIN_LINES_MAX = 3250
FUNCTION_LINES_MAX = 60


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
    assert bad == [], "write outputs through forestbench.cache.atomic_path, not by renaming: " + ", ".join(
        bad
    )


def _functions(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.lineno, node.end_lineno - node.lineno + 1


def test_train_functions_are_short_and_the_package_small():
    files = sorted((REPO / "forestbench" / "train").rglob("*.py"))
    long = [
        f"{p.relative_to(REPO)}:{line} {name} ({n} lines)"
        for p in files
        for name, line, n in _functions(p)
        if n > FUNCTION_LINES_MAX
    ]
    assert long == [], f"functions over {FUNCTION_LINES_MAX} lines: {long}"
    lines = sum(len(p.read_text().splitlines()) for p in files)
    assert 1000 < lines <= TRAIN_LINES_MAX, f"forestbench/train/ is {lines} lines (budget {TRAIN_LINES_MAX})"
