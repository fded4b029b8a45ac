"""``forestbench new-baseline NAME``: a package skeleton for a baseline outside forestbench
(docs/your_matcher.md), ready to run as ``--baseline module:Class`` or, once installed, as NAME."""

from __future__ import annotations

import argparse
import importlib.util
import re
from pathlib import Path

from forestbench.baselines import REGISTRY
from forestbench.core.errors import ConfigError

from .args import output_dir

_EPILOG = """\
Writes DIR/pyproject.toml (a distribution declaring NAME in the entry-point group
forestbench.baselines), DIR/<module>.py (a working sparse matcher: OpenCV ORB + mutual nearest
neighbour, to replace by your method) and DIR/README.md. Run it without installing:
  PYTHONPATH=DIR forestbench run --pairset PAIRSET.h5 --out results --baseline <module>:<Class>
or install it (`pip install -e DIR`) and name it everywhere as NAME:
  forestbench run --pairset PAIRSET.h5 --out results --baseline NAME
Examples:
  forestbench new-baseline my-matcher
  forestbench new-baseline my-matcher --out ~/src/my-matcher
"""

#: A name as an entry point declares it: what `--baseline` takes without a ':'.
_NAME = re.compile(r"^[a-z][a-z0-9]*(-[a-z0-9]+)*$")

_PYPROJECT = """\
[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "{dist}"
version = "0.1.0"
description = "{name}: a matcher benchmarked with forestbench"
dependencies = ["forestbench", "opencv-python-headless", "numpy"]

[tool.setuptools]
py-modules = ["{module}"]

# `forestbench run --baseline {name}` finds the class through this entry point once installed.
[project.entry-points."forestbench.baselines"]
{name} = "{module}:{cls}"
"""

_MODULE = '''\
"""{name}: a sparse matcher for forestbench (docs/your_matcher.md in forestbench).

The skeleton runs as written (OpenCV ORB + mutual Hamming nearest neighbour); replace the body of
``_setup``, ``extract`` and ``match`` by your method. Conventions: images are RGB uint8 (H, W, 3);
keypoints are (x, y) float pixels, origin at the centre of the top-left pixel; keep at most
``self.conf["max_keypoints"]`` keypoints, the strongest first.
"""

import cv2
import numpy as np

from forestbench.baselines import Baseline
from forestbench.core.types import Features, Matches


class {cls}(Baseline):
    summary = "{name}: ORB + mutual nearest neighbour (a skeleton to replace)"
    licence = "state your code's and weights' licence here"
    default_conf = {{
        "fast_threshold": 20,  # ORB's FAST corner threshold; lower finds more corners
    }}

    def _setup(self):
        # Build models once here; self.conf is the merged config, self.device "cpu" or "cuda[:N]".
        self.orb = cv2.ORB_create(
            nfeatures=int(self.conf["max_keypoints"]), fastThreshold=int(self.conf["fast_threshold"])
        )
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)  # crossCheck: mutual matches only

    def extract(self, view):
        """Once per frame: view.image (H, W, 3) uint8 RGB -> keypoints, scores, descriptors."""
        gray = cv2.cvtColor(view.image, cv2.COLOR_RGB2GRAY)
        kps, desc = self.orb.detectAndCompute(gray, None)
        desc = np.zeros((0, 32), np.uint8) if desc is None else desc  # None: no keypoints
        return Features([k.pt for k in kps], [k.response for k in kps], desc, gray.shape[::-1])

    def match(self, f0, f1):
        """Once per pair, on the stored features: indices into f0 and f1 and a score per match."""
        ms = self.bf.match(f0.descriptors, f1.descriptors) if len(f0) and len(f1) else []
        idx0, idx1 = [m.queryIdx for m in ms], [m.trainIdx for m in ms]
        return Matches.from_indices(f0, f1, idx0, idx1, [1.0 - m.distance / 256 for m in ms])
'''

_README = """\
# {name}

A matcher benchmarked with forestbench (see forestbench's docs/your_matcher.md).

Without installing:

    PYTHONPATH={folder} forestbench run --pairset PAIRSET.h5 --out results --baseline {module}:{cls}

Installed (`pip install -e {folder}`), by the name its entry point declares:

    forestbench baselines
    forestbench run --pairset PAIRSET.h5 --out results --baseline {name}
"""


def register(sub) -> None:
    p = sub.add_parser(
        "new-baseline",
        help="write a package skeleton for your own matcher (runs as written)",
        description="Write a package skeleton for a matcher outside forestbench: a baseline class, "
        "a pyproject.toml declaring it as an entry point, and a README.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "name", metavar="NAME", help="the baseline's name, e.g. my-matcher (lowercase, digits, '-')"
    )
    p.add_argument(
        "--out", type=output_dir, metavar="DIR", default=None, help="folder to write (default: ./NAME)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace the skeleton's files if DIR has them")
    p.set_defaults(func=run)


def module_and_class(name: str) -> tuple[str, str]:
    """The skeleton's module and class names for baseline ``name``: my-matcher -> my_matcher, MyMatcher."""
    return name.replace("-", "_"), "".join(part.capitalize() for part in name.split("-"))


def skeleton(name: str, folder: str = "DIR") -> dict[str, str]:
    """File name -> text of the skeleton for baseline ``name`` (``folder``: where its README says it is)."""
    if not _NAME.match(name):
        raise ConfigError(
            f"new-baseline: {name!r} is not a baseline name: lowercase letters and digits, words "
            f"joined by '-', starting with a letter (e.g. my-matcher)"
        )
    module, cls = module_and_class(name)
    fields = {"name": name, "module": module, "cls": cls, "dist": f"forestbench-{name}"}
    return {
        "pyproject.toml": _PYPROJECT.format(**fields),
        f"{module}.py": _MODULE.format(**fields),
        "README.md": _README.format(folder=folder, **fields),
    }


def write_skeleton(name: str, out: str | Path | None = None, overwrite: bool = False) -> list[Path]:
    """Write the skeleton of :func:`skeleton` under ``out`` (default ./NAME); returns the paths.

    A registered baseline's name is refused (the entry point would clash with it), as is a name
    whose module is importable already (``cv2``) and a folder holding any of the files unless
    ``overwrite``: nothing is written then.
    """
    if out is not None and not str(out).strip():
        raise ConfigError("new-baseline: --out is empty; name a folder (default: ./NAME)")
    folder = Path(name if out is None else out).expanduser()
    files = skeleton(name, str(folder))
    if name in REGISTRY:
        raise ConfigError(f"new-baseline: {name!r} is a built-in baseline; choose another name")
    module = module_and_class(name)[0]
    if importlib.util.find_spec(module) is not None:
        raise ConfigError(
            f"new-baseline: a module {module!r} is already importable here; the skeleton's "
            f"{module}.py would shadow it or be shadowed by it: choose another name"
        )
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"new-baseline: {folder} is a file, expected a folder")
    there = [f for f in files if (folder / f).exists()]
    if there and not overwrite:
        raise ConfigError(
            f"new-baseline: {folder} already has {', '.join(there)}; pass --overwrite to replace them"
        )
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for fname, text in files.items():
        (folder / fname).write_text(text)
        written.append(folder / fname)
    return written


def run(args) -> int:
    written = write_skeleton(args.name, args.out, args.overwrite)
    folder = written[0].parent
    target = ":".join(module_and_class(args.name))
    run_cmd = "forestbench run --pairset PAIRSET.h5 --out results --baseline"
    print(f"wrote {', '.join(p.name for p in written)} in {folder}")
    print(f"try it:  PYTHONPATH={folder} {run_cmd} {target}")
    print(f"install: pip install -e {folder}, then: {run_cmd} {args.name}")
    return 0
