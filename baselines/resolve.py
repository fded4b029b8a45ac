"""Naming a baseline: one rule for every command that takes one.

A baseline name is one of

* a **registered** name (``sift-nn``; ``forestbench.baselines.REGISTRY``, the built-ins);
* ``package.module:Class``, imported from ``sys.path`` (``PYTHONPATH``) without installing anything;
* a name an installed distribution declares in the entry-point group ``forestbench.baselines``
  (``[project.entry-points."forestbench.baselines"] my-orb = "my_orb:MyOrb"`` in its pyproject.toml);
* ``files:DIR``: keypoints and matches another program wrote in hloc's layout (``baselines/files.py``).

A registered name that an entry point declares too, or an entry-point name two distributions
declare, is an error naming both. Whatever the name, the class must be a :class:`Baseline` with the
methods of its kind and a dict ``default_conf``; anything else is one line naming the target.

:func:`baseline_source` says where a name's class comes from, for runs.parquet (``baseline_source``,
``baseline_version``, ``baseline_sha256``) and the run id: the code of a baseline from outside
forestbench (its module file's sha256, its distribution's version) enters the run hash, so editing
the file makes a new run; a registered baseline is covered by forestbench's own version.
"""

from __future__ import annotations

import importlib
import json
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from forestbench import __version__
from forestbench.core.cache import file_digest
from forestbench.core.errors import BaselineError, ConfigError, did_you_mean
from forestbench.core.registry import Registry

from .base import Baseline
from .files import FILES_PREFIX, files_baseline
from .weights import WeightSpec

ENTRY_POINT_GROUP = "forestbench.baselines"
#: Where a baseline's class comes from (``BaselineSource.origin``).
REGISTERED, ENTRY_POINT, MODULE, FILES = "registered", "entry point", "module", "files"
#: The methods a class of each kind must define itself.
KIND_METHODS = {"sparse": ("extract", "match"), "dense": ("match_pair",), "vo": ("relative_pose",)}
_HELP = "docs/your_matcher.md"


@dataclass(frozen=True)
class BaselineSource:
    """Where the class of a baseline name comes from: what runs.parquet records about it."""

    target: str  # the name to give --baseline to run it again (files:DIR with DIR absolute)
    origin: str  # REGISTERED | ENTRY_POINT | MODULE | FILES
    label: str  # the name its rows carry (runs.baseline)
    distribution: str = ""  # the installed distribution that holds its module ("" where none)
    version: str = ""  # that distribution's version (forestbench's for a registered baseline)
    #: {file name: sha256} of the files that decide its results: the class's module file, or the
    #: result files of files:DIR; {} for a registered baseline (forestbench's version covers it).
    sha256: dict | None = None

    @property
    def column(self) -> str:
        """runs.parquet ``baseline_source``: "registered", "entry point <distribution>", "module",
        or "files:<absolute folder>"."""
        if self.origin == ENTRY_POINT:
            return f"{ENTRY_POINT} {self.distribution}".strip()
        return self.target if self.origin == FILES else self.origin

    @property
    def sha256_json(self) -> str:
        """runs.parquet ``baseline_sha256``: the JSON of ``sha256`` ("" for a registered baseline)."""
        return json.dumps(self.sha256, sort_keys=True) if self.sha256 else ""

    def identity(self) -> dict | None:
        """What enters the run hash besides the name and config: None for a registered baseline
        (so its run ids never depend on this), else the origin, version and file digests."""
        if self.origin == REGISTERED:
            return None
        return {"origin": self.origin, "version": self.version, "sha256": dict(self.sha256 or {})}


#: The built-in baselines, one line each (``module:Class``); their facts are class attributes.
REGISTRY = Registry("baseline")
_B = "forestbench.baselines"
REGISTRY.register("sift-nn", f"{_B}.sift:SiftNN")
REGISTRY.register("orb-nn", f"{_B}.orb:OrbNN")
REGISTRY.register("disk-nn", f"{_B}.disk:DiskNN")
REGISTRY.register("aliked-nn", f"{_B}.aliked:AlikedNN")
REGISTRY.register("loftr", f"{_B}.loftr:LoFTRBaseline")
REGISTRY.register("superpoint-superglue", f"{_B}.superpoint_superglue:SuperPointSuperGlue")
REGISTRY.register("superpoint-lightglue", f"{_B}.lightglue:SuperPointLightGlue")
REGISTRY.register("disk-lightglue", f"{_B}.lightglue:DiskLightGlue")
REGISTRY.register("aliked-lightglue", f"{_B}.lightglue:AlikedLightGlue")
REGISTRY.register("forestglue", f"{_B}.forestglue_baseline:ForestGlue")
REGISTRY.register("forestvo", f"{_B}.forestvo:ForestVO")


def _entry_points() -> dict[str, list]:
    """{name: [EntryPoint, ...]} of the group, as installed now (looked up on every call: cheap)."""
    found: dict[str, list] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, []).append(ep)
    return found


def _ep_owner(ep) -> str:
    dist = getattr(ep, "dist", None)
    return f"{dist.name} {dist.version}" if dist is not None else "an unknown distribution"


def _clash(name: str, eps: list) -> str | None:
    """The message of a name declared by more than one source, else None."""
    declared = [f"the entry point of {_ep_owner(ep)} ({ep.value})" for ep in eps]
    if name in REGISTRY:
        declared.insert(0, f"forestbench's registry ({REGISTRY.entry(name).target})")
    if len(declared) < 2:
        return None
    return (
        f"baseline {name!r} is declared twice: by {' and by '.join(declared)}; uninstall one, or "
        f"name the class you mean as module:Class"
    )


def list_baselines() -> list[str]:
    """Registered names, then entry-point names (sorted); a clash is a BaselineError naming both."""
    eps = _entry_points()
    for name, found in eps.items():
        msg = _clash(name, found)
        if msg:
            raise BaselineError(msg)
    return REGISTRY.names() + sorted(n for n in eps if n not in REGISTRY)


def _import_target(target: str, where: str):
    """The object ``module:Attribute`` names; BaselineError for every way that fails."""
    module, _, attr = target.partition(":")
    if not module or not attr or ":" in attr:
        raise BaselineError(f"{where}: expected package.module:Class, got {target!r}")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and (module == exc.name or module.startswith(exc.name + ".")):
            raise BaselineError(
                f"{where}: no module named {exc.name!r} on the Python path (is its folder on "
                f"PYTHONPATH? {_HELP})"
            ) from exc
        raise BaselineError(f"{where}: importing {module} failed: {type(exc).__name__}: {exc}") from exc
    except Exception as exc:  # noqa: BLE001 - any failure of the user's module is one line naming it
        raise BaselineError(f"{where}: importing {module} failed: {type(exc).__name__}: {exc}") from exc
    obj = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            classes = sorted(
                n for n, v in vars(mod).items() if isinstance(v, type) and issubclass(v, Baseline)
            )
            raise BaselineError(
                f"{where}: module {module} has no attribute {attr!r}{did_you_mean(attr, classes)}; its "
                f"Baseline classes: {', '.join(classes) or 'none'}"
            )
        obj = getattr(obj, part)
    return obj


def check_baseline_class(obj, where: str) -> type[Baseline]:
    """``obj`` when it is a Baseline class fit to run, else a BaselineError naming ``where``."""
    if not (isinstance(obj, type) and issubclass(obj, Baseline)):
        what = f"class {obj.__qualname__}" if isinstance(obj, type) else f"a {type(obj).__name__}"
        raise BaselineError(f"{where}: {what} is not a subclass of forestbench.baselines.Baseline ({_HELP})")
    if obj.kind not in KIND_METHODS:
        raise BaselineError(f"{where}: kind {obj.kind!r} is not one of {', '.join(KIND_METHODS)}")
    if not isinstance(obj.default_conf, dict) or not all(isinstance(k, str) for k in obj.default_conf):
        raise BaselineError(
            f"{where}: default_conf must be a dict with str keys, got {type(obj.default_conf).__name__}"
        )
    missing = [
        m for m in KIND_METHODS[obj.kind] if getattr(obj, m, None) in (None, getattr(Baseline, m, None))
    ]
    if missing:
        raise BaselineError(
            f"{where}: a {obj.kind} baseline defines {' and '.join(KIND_METHODS[obj.kind])}; "
            f"{obj.__qualname__} lacks {', '.join(missing)}"
        )
    if not all(isinstance(w, WeightSpec) for w in obj.weights):
        raise BaselineError(f"{where}: weights must be a tuple of forestbench.baselines.WeightSpec")
    return obj


def _distribution_of(module: str) -> tuple[str, str]:
    """(distribution, version) of the installed distribution holding top-level package ``module``."""
    names = metadata.packages_distributions().get(module.split(".")[0], [])
    if not names:
        return "", ""
    try:
        return names[0], metadata.version(names[0])
    except metadata.PackageNotFoundError:
        return names[0], ""


def _module_sha256(cls: type) -> dict:
    """{file name: sha256} of the file that defines ``cls`` ({} when it has none, e.g. built in C)."""
    path = getattr(sys.modules.get(cls.__module__), "__file__", None)
    return {Path(path).name: file_digest(path)} if path and Path(path).is_file() else {}


def _resolve(name: str) -> tuple[type[Baseline], BaselineSource]:
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"a baseline name must be a non-empty string, got {name!r}")
    if name.startswith(FILES_PREFIX):
        cls, root, method, digests = files_baseline(name[len(FILES_PREFIX) :])
        label = method.get("name") or Path(root).name
        return cls, BaselineSource(
            f"{FILES_PREFIX}{root}", FILES, label, "", method.get("version", ""), digests
        )
    where = f"baseline {name!r}"
    if ":" in name:
        cls = check_baseline_class(_import_target(name, where), where)
        dist, version = _distribution_of(cls.__module__)
        return cls, BaselineSource(name, MODULE, name, dist, version, _module_sha256(cls))
    eps = _entry_points().get(name, [])
    msg = _clash(name, eps)
    if msg:
        raise BaselineError(msg)
    if name in REGISTRY:
        cls = check_baseline_class(REGISTRY.get(name), where)
        return cls, BaselineSource(name, REGISTERED, name, "forestbench", __version__, {})
    if not eps:
        valid = REGISTRY.names() + sorted(_entry_points())
        raise ConfigError(
            f"unknown baseline {name!r}{did_you_mean(name, valid)}; valid: {', '.join(sorted(valid))}, "
            f"package.module:Class or files:DIR ({_HELP})"
        )
    ep = eps[0]
    where = f"baseline {name!r} (entry point of {_ep_owner(ep)})"
    cls = check_baseline_class(_import_target(ep.value, where), where)
    dist = getattr(ep, "dist", None)
    return cls, BaselineSource(
        name,
        ENTRY_POINT,
        name,
        dist.name if dist is not None else "",
        dist.version if dist is not None else "",
        _module_sha256(cls),
    )


def resolve_baseline(name: str) -> type[Baseline]:
    """The Baseline class a name (registered, ``module:Class``, entry point or ``files:DIR``) stands for."""
    return _resolve(name)[0]


def baseline_source(name: str) -> BaselineSource:
    """Where the class of ``name`` comes from (origin, distribution, version, file digests)."""
    return _resolve(name)[1]


def resolve(name: str) -> tuple[type[Baseline], BaselineSource]:
    """:func:`resolve_baseline` and :func:`baseline_source` of one name in one lookup."""
    return _resolve(name)
