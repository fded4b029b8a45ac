"""Named evaluation protocols: which frames a benchmark pairs, with which threshold and keypoint budget.

A protocol is one versioned TOML file in this package (``<name>.toml``, docs/protocols.md), e.g.
``tartanair-forest-test``: its dataset, trajectories (each with its frame count), cameras, pairing,
RANSAC threshold, keypoint budget and the public source it was read from. Its **canonical pair list**
names frames only, as ``<trajectory>/<camera>/<frame>`` (``seasonsforest/Easy/P007/left/000123``), so
it does not depend on where a dataset lies or how its folders are nested; the **protocol hash** is the
sha256 of that list (:func:`pairs_hash`), the same for everyone who has the same frames.

    p = get_protocol("tartanair-forest-val")
    p.camera_trajectories()  # ["seasonsforest/Easy/P001/left", "seasonsforest/Easy/P001/right", ...]
    len(p.pair_names())  # 5740
    p.protocol_hash()  # sha256 hex of the canonical pair list

A trajectory whose length no public list gives has the frame count "all" (every line of its pose file):
its pairs need the download's count (``frame_counts``). Test-only: the environment variable
``FORESTBENCH_TEST_PROTOCOL_FRAMES=N`` cuts every trajectory of every protocol to its first N frames
(the version then reads ``<version>+test-frames-N``), so tests can build a protocol's pair set from a
tiny tree; never set it for a measurement.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Mapping

from forestbench.core.config import read_toml
from forestbench.core.errors import ConfigError, InputError, did_you_mean

#: Test-only: cut every trajectory of every protocol to its first N frames (see the module docstring).
TEST_FRAMES_ENV = "FORESTBENCH_TEST_PROTOCOL_FRAMES"
DATASETS = ("tartanair", "finnforest")
TASKS = ("matching", "vo")  # pair-wise matching tables, or sequences a VO method chains
PAIRINGS = ("consecutive",)  # (i, i+1) of each camera-trajectory
CAMERAS = ("left", "right")  # the canonical camera order within a trajectory
#: A trajectory's frame count when no public list gives it: every line of the download's pose file.
ALL_FRAMES = "all"

#: Root attrs of a pair set built with a protocol (docs/datasets.md): name, version (str), protocol hash
#: (sha256 hex of the canonical pair list), coverage (pairs present / pairs of the protocol, 1.0 = full)
#: and the protocol's number of pairs.
PAIRSET_ATTRS = ("protocol", "protocol_version", "protocol_hash", "protocol_coverage", "protocol_pairs_total")
#: The runs.parquet columns every run copies from its pair set ("" / NaN when the pair set has none).
RUN_COLUMNS = ("protocol", "protocol_version", "protocol_hash", "protocol_coverage")

_KEYS = {
    "name",
    "version",
    "dataset",
    "task",
    "title",
    "source",
    "cameras",
    "pairing",
    "ransac_th_px",
    "max_keypoints",
    "max_keypoints_by_baseline",
    "intrinsics",
    "trajectories",
}
_INTRINSICS_KEYS = ("fx", "fy", "cx", "cy")
_TRAJECTORY_RE = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")


@dataclass(frozen=True)
class Protocol:
    """One protocol, as its TOML file defines it (:func:`load_protocol`)."""

    name: str
    version: str  # bumped whenever the pair list, threshold or budget changes
    dataset: str  # "tartanair" | "finnforest": the reader of its pair set
    task: str  # "matching" | "vo"
    title: str  # one line for listings
    source: str  # the public source it was read from
    cameras: tuple[str, ...]  # in CAMERAS order
    pairing: str  # "consecutive"
    trajectories: dict[str, int | None]  # name -> frames from 000000 (None: ALL_FRAMES), sorted by name
    ransac_th_px: float  # PoseLib LO-RANSAC threshold of its relative-pose estimates
    max_keypoints: int  # keypoint budget of its tables
    max_keypoints_by_baseline: dict[str, int] = field(default_factory=dict)  # rows at another budget
    intrinsics: dict[str, float] | None = None  # expected fx, fy, cx, cy (a pair set keeps the data's)
    intrinsics_tol_px: float = 0.5  # a data K farther than this from ``intrinsics`` is warned about
    path: Path | None = None  # the file it was read from
    test_frames: int | None = None  # the test-only cut (TEST_FRAMES_ENV), None for the real protocol

    # -- frames and pairs ------------------------------------------------------------------------
    def camera_trajectories(self) -> list[str]:
        """``<trajectory>/<camera>`` of every camera-trajectory, in canonical order (trajectories sorted,
        cameras in CAMERAS order): the groups of its pair set."""
        return [f"{t}/{c}" for t in self.trajectories for c in self.cameras]

    def frame_counts(self, frame_counts: Mapping[str, int] | None = None) -> dict[str, int]:
        """{camera-trajectory: frames} of the protocol. ``frame_counts`` gives the count of an ALL_FRAMES
        trajectory, keyed by its camera-trajectory or trajectory name; ConfigError when one is missing."""
        given = dict(frame_counts or {})
        out = {}
        for t, n in self.trajectories.items():
            for c in self.cameras:
                ct = f"{t}/{c}"
                count = n if n is not None else given.get(ct, given.get(t))
                if count is None:
                    raise ConfigError(
                        f"protocol {self.name}: {t} has frame count {ALL_FRAMES!r} (every frame of the "
                        f"download); its pairs need the download's frame count"
                    )
                out[ct] = int(count)
        return out

    def frame_names(self, frame_counts: Mapping[str, int] | None = None) -> list[str]:
        """Every frame of the protocol, ``<trajectory>/<camera>/<frame:06d>``, in canonical order."""
        return [frame_name(ct, i) for ct, n in self.frame_counts(frame_counts).items() for i in range(n)]

    def pair_names(self, frame_counts: Mapping[str, int] | None = None) -> list[tuple[str, str]]:
        """The canonical pair list: (name0, name1) of every consecutive pair of every camera-trajectory."""
        return [
            (frame_name(ct, i), frame_name(ct, i + 1))
            for ct, n in self.frame_counts(frame_counts).items()
            for i in range(n - 1)
        ]

    def pairs_total(self, frame_counts: Mapping[str, int] | None = None) -> int:
        """Number of pairs of the canonical list."""
        return sum(max(n - 1, 0) for n in self.frame_counts(frame_counts).values())

    def protocol_hash(self, frame_counts: Mapping[str, int] | None = None) -> str:
        """sha256 hex of the canonical pair list (:func:`pairs_hash`)."""
        return pairs_hash(self.pair_names(frame_counts))

    def pairset_attrs(self, coverage: float, frame_counts: Mapping[str, int] | None = None) -> dict:
        """The PAIRSET_ATTRS of a pair set of this protocol with ``coverage`` of its pairs."""
        return {
            "protocol": self.name,
            "protocol_version": self.version,
            "protocol_hash": self.protocol_hash(frame_counts),
            "protocol_coverage": float(coverage),
            "protocol_pairs_total": self.pairs_total(frame_counts),
        }

    @property
    def has_all_frames(self) -> bool:
        """Whether some trajectory's length comes from the download (ALL_FRAMES)."""
        return any(n is None for n in self.trajectories.values())

    # -- run defaults -----------------------------------------------------------------------------
    def keypoint_budget(self, baseline: str) -> int:
        """The keypoint budget of ``baseline``'s rows (``max_keypoints_by_baseline``, else max_keypoints)."""
        return int(self.max_keypoints_by_baseline.get(baseline, self.max_keypoints))

    def describe(self) -> dict:
        """A JSON-ready summary (``forestbench protocols --json``)."""
        known = None if self.has_all_frames else self.frame_counts()
        return {
            "name": self.name,
            "version": self.version,
            "dataset": self.dataset,
            "task": self.task,
            "title": self.title,
            "source": self.source,
            "cameras": list(self.cameras),
            "pairing": self.pairing,
            "trajectories": {t: ALL_FRAMES if n is None else n for t, n in self.trajectories.items()},
            "frames_total": None if known is None else sum(known.values()),
            "pairs_total": None if known is None else self.pairs_total(),
            "protocol_hash": None if known is None else self.protocol_hash(),
            "ransac_th_px": self.ransac_th_px,
            "max_keypoints": self.max_keypoints,
            "max_keypoints_by_baseline": dict(self.max_keypoints_by_baseline),
            "intrinsics": self.intrinsics,
            "test_frames": self.test_frames,
        }


def no_protocol() -> dict:
    """PAIRSET_ATTRS of a pair set built without a protocol: empty strings, NaN coverage, 0 pairs."""
    return {
        "protocol": "",
        "protocol_version": "",
        "protocol_hash": "",
        "protocol_coverage": float("nan"),
        "protocol_pairs_total": 0,
    }


def frame_name(camera_trajectory: str, index: int) -> str:
    """The canonical name of frame ``index`` of a camera-trajectory: ``<trajectory>/<camera>/<index:06d>``."""
    return f"{camera_trajectory}/{int(index):06d}"


def pairs_hash(pairs) -> str:
    """sha256 hex of a pair list: one ``name0 name1`` line per pair, ``\\n``-terminated, UTF-8."""
    h = hashlib.sha256()
    for a, b in pairs:
        h.update(f"{a} {b}\n".encode())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# Reading the files
# --------------------------------------------------------------------------------------------
def _need(d: dict, key: str, kind, path: Path, what: str):
    if key not in d:
        raise InputError(f"protocol file lacks {key!r} ({what})", path, key=key)
    value = d[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise InputError(f"expected {what}, found {value!r}", path, key=key)
    return value


def _trajectories(d: dict, path: Path) -> dict[str, int | None]:
    table = _need(d, "trajectories", dict, path, "a table of trajectory = frame count")
    if not table:
        raise InputError("expected at least one trajectory", path, key="trajectories")
    out = {}
    for name, n in sorted(table.items()):
        key = f"trajectories.{name}"
        if not _TRAJECTORY_RE.match(name) or ".." in name.split("/"):
            raise InputError("expected a trajectory name of plain folder names joined by '/'", path, key=key)
        if n == ALL_FRAMES:
            out[name] = None
        elif isinstance(n, int) and not isinstance(n, bool) and n >= 2:
            out[name] = n
        else:
            raise InputError(f"expected a frame count >= 2 or {ALL_FRAMES!r}, found {n!r}", path, key=key)
    return out


def _intrinsics(d: dict, path: Path) -> tuple[dict[str, float] | None, float]:
    table = d.get("intrinsics")
    if table is None:
        return None, 0.5
    if not isinstance(table, dict):
        raise InputError("expected a table fx, fy, cx, cy, tolerance_px", path, key="intrinsics")
    unknown = set(table) - {*_INTRINSICS_KEYS, "tolerance_px"}
    if unknown:
        raise InputError(f"unknown keys {sorted(unknown)}", path, key="intrinsics")
    vals = {k: _need(table, k, (int, float), path, "a number in pixels") for k in _INTRINSICS_KEYS}
    tol = table.get("tolerance_px", 0.5)
    if not isinstance(tol, (int, float)) or isinstance(tol, bool) or tol < 0:
        raise InputError(f"expected a tolerance >= 0 px, found {tol!r}", path, key="intrinsics.tolerance_px")
    return {k: float(v) for k, v in vals.items()}, float(tol)


def _one_of(d: dict, key: str, valid, path: Path) -> str:
    value = _need(d, key, str, path, f"one of {list(valid)}")
    if value not in valid:
        raise InputError(f"expected one of {list(valid)}, found {value!r}", path, key=key)
    return value


def load_protocol(path: str | Path) -> Protocol:
    """Read and check one protocol file; InputError naming the file and key for anything unexpected."""
    path = Path(path)
    d = read_toml(path, "protocol file")
    unknown = sorted(set(d) - _KEYS)
    if unknown:
        raise InputError(f"unknown keys {unknown}{did_you_mean(unknown, _KEYS)}", path)
    name = _need(d, "name", str, path, "the protocol's name")
    if name != path.stem:
        raise InputError(f"the name {name!r} differs from the file name {path.stem!r}", path, key="name")
    cameras = _need(d, "cameras", list, path, f"a list of cameras among {list(CAMERAS)}")
    if not cameras or any(c not in CAMERAS for c in cameras) or len(set(cameras)) != len(cameras):
        raise InputError(
            f"expected distinct cameras among {list(CAMERAS)}, found {cameras!r}", path, key="cameras"
        )
    th = _need(d, "ransac_th_px", (int, float), path, "a threshold in pixels")
    budget = _need(d, "max_keypoints", int, path, "a keypoint budget")
    by_baseline = d.get("max_keypoints_by_baseline", {})
    if not isinstance(by_baseline, dict) or not all(
        isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in by_baseline.values()
    ):
        raise InputError("expected a table baseline = keypoint budget", path, key="max_keypoints_by_baseline")
    if th <= 0 or budget <= 0:
        raise InputError(f"expected a positive threshold and budget, found {th!r}, {budget!r}", path)
    intrinsics, tol = _intrinsics(d, path)
    return Protocol(
        name=name,
        version=_need(d, "version", str, path, 'a version string, e.g. "1"'),
        dataset=_one_of(d, "dataset", DATASETS, path),
        task=_one_of(d, "task", TASKS, path),
        title=_need(d, "title", str, path, "a one-line title"),
        source=_need(d, "source", str, path, "the public source of the protocol"),
        cameras=tuple(c for c in CAMERAS if c in cameras),
        pairing=_one_of(d, "pairing", PAIRINGS, path),
        trajectories=_trajectories(d, path),
        ransac_th_px=float(th),
        max_keypoints=int(budget),
        max_keypoints_by_baseline={str(k): int(v) for k, v in sorted(by_baseline.items())},
        intrinsics=intrinsics,
        intrinsics_tol_px=tol,
        path=path,
    )


@functools.lru_cache(maxsize=1)
def _shipped() -> dict[str, Protocol]:
    """The protocol files shipped in this package, read once per process, by name."""
    folder = resources.files(__name__)
    found = {}
    for entry in sorted(folder.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            p = load_protocol(Path(str(entry)))
            found[p.name] = p
    return found


def _test_cut(p: Protocol) -> Protocol:
    """``p`` cut to TEST_FRAMES_ENV frames per trajectory when that test-only variable is set."""
    raw = os.environ.get(TEST_FRAMES_ENV, "").strip()
    if not raw:
        return p
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 2:
        raise ConfigError(f"${TEST_FRAMES_ENV} (test-only) must be an integer >= 2, got {raw!r}")
    cut = {t: n if c is None else min(c, n) for t, c in p.trajectories.items()}
    return replace(p, trajectories=cut, version=f"{p.version}+test-frames-{n}", test_frames=n)


def list_protocols() -> list[Protocol]:
    """Every shipped protocol, sorted by name."""
    return [_test_cut(p) for p in _shipped().values()]


def get_protocol(name: str) -> Protocol:
    """The shipped protocol ``name``; ConfigError (with a did-you-mean) for an unknown one."""
    found = _shipped()
    if name not in found:
        raise ConfigError(f"unknown protocol {name!r}{did_you_mean(name, found)}; valid: {', '.join(found)}")
    return _test_cut(found[name])


__all__ = [
    "ALL_FRAMES",
    "CAMERAS",
    "PAIRSET_ATTRS",
    "Protocol",
    "RUN_COLUMNS",
    "TEST_FRAMES_ENV",
    "frame_name",
    "get_protocol",
    "list_protocols",
    "load_protocol",
    "no_protocol",
    "pairs_hash",
]
