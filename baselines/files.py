"""``files:DIR``: score the keypoints and matches another program wrote, in hloc's layout.

A method that is not a Python class (a C++ matcher, a pipeline run through hloc) enters the
benchmark through its result files. ``forestbench data export PAIRSET --images IMAGES --pairs
pairs.txt`` writes the pair set's images and an hloc pairs file; the method writes, into DIR,

* ``features.h5`` and ``matches.h5`` as hloc writes them (``forestbench/core/hloc.py``), keyed by the
  image names of the pairs file, and optionally
* ``method.toml``: ``name`` (the row's name; default: DIR's name), ``version``, ``url`` and
  ``time_per_pair_ms`` (the tables' time per pair; default: n/a).

Exactly the keypoints and matches in the files are scored (``max_keypoints`` does not apply). A pair
absent from matches.h5 is a failure (no matches, no pose), counted and named once at planning.
Keypoints outside their image, a wrong dtype or shape, or a match index out of range stop the run
with one line naming the pair and the HDF5 dataset. The files' sha256 enter the run id.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import ClassVar

import numpy as np

from forestbench.core.cache import file_digest
from forestbench.core.config import read_toml
from forestbench.core.errors import ConfigError, InputError, did_you_mean
from forestbench.core.hloc import FEATURES_FILE, MATCHES_FILE, find_pair, image_name
from forestbench.core.types import Features, Matches, View

from .base import Baseline

logger = logging.getLogger(__name__)

FILES_PREFIX = "files:"
METHOD_FILE = "method.toml"
#: The keys of method.toml.
METHOD_KEYS = {
    "name": "the name of the method's rows (default: the folder's name)",
    "version": "the method's version, recorded in runs.parquet baseline_version",
    "url": "where the method is published",
    "time_per_pair_ms": "time per pair in ms the tables report (default: n/a)",
}
#: Keys of ``extra`` through which a frame's image name travels from extract to match.
_NAME_KEY = "image_name"


def read_method(root: Path) -> dict:
    """method.toml of a files folder ({} when absent); InputError naming a wrong key or value."""
    path = root / METHOD_FILE
    if not path.exists():
        return {}
    m = read_toml(path, "method file")
    unknown = sorted(set(m) - set(METHOD_KEYS))
    if unknown:
        raise InputError(
            f"unknown keys {unknown}{did_you_mean(unknown, METHOD_KEYS)}; valid: {', '.join(METHOD_KEYS)}",
            path,
        )
    for key in ("name", "version", "url"):
        if key in m and (not isinstance(m[key], str) or not m[key].strip()):
            raise InputError("expected a non-empty string", path, key=key)
    t = m.get("time_per_pair_ms")
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not t >= 0):
        raise InputError(f"expected a number of milliseconds >= 0, got {t!r}", path, key="time_per_pair_ms")
    return m


def files_baseline(folder: str) -> tuple[type, str, dict, dict]:
    """(class, root, method.toml, {file name: sha256}) of ``files:FOLDER``; the class reads that folder."""
    if not folder.strip():
        raise ConfigError("files:DIR needs a folder, e.g. --baseline files:results/my_method")
    root = Path(folder).expanduser().resolve()
    if not root.is_dir():
        raise InputError(f"files:DIR: folder not found (it holds {FEATURES_FILE} and {MATCHES_FILE})", root)
    for name in (FEATURES_FILE, MATCHES_FILE):
        if not (root / name).is_file():
            raise InputError(
                f"files:DIR: {name} not found; the folder holds hloc's {FEATURES_FILE} and {MATCHES_FILE} "
                f"(docs/your_matcher.md)",
                root / name,
            )
    method = read_method(root)
    present = [n for n in (FEATURES_FILE, MATCHES_FILE, METHOD_FILE) if (root / n).is_file()]
    digests = {n: file_digest(root / n) for n in present}
    cls = type(
        "FilesBaseline",
        (FilesBaseline,),
        {"name": f"{FILES_PREFIX}{root}", "root": root, "method": method, "__module__": __name__},
    )
    return cls, str(root), method, digests


def _bad(path: Path, what: str, dset: str, problem: str) -> InputError:
    return InputError(f"{what}: dataset {dset!r} {problem}", path)


def _float_array(dset, path: Path, what: str, shape_text: str, ndim: int, width: int | None):
    """The values of a float dataset of ``ndim`` dimensions (last of size ``width``), else InputError."""
    shape, dtype = tuple(dset.shape), dset.dtype
    if dtype.kind != "f" or len(shape) != ndim or (width is not None and shape[-1] != width):
        raise _bad(path, what, dset.name, f"has shape {shape} and dtype {dtype}; expected {shape_text} float")
    values = np.asarray(dset[()], np.float64)
    if not np.isfinite(values).all():
        raise _bad(path, what, dset.name, f"holds {int((~np.isfinite(values)).sum())} non-finite values")
    return values


class FilesBaseline(Baseline):
    """Keypoints and matches read from hloc files (``files:DIR``); a subclass per folder sets ``root``."""

    name = "files"
    summary = "keypoints and matches another program wrote in hloc's layout (files:DIR)"
    kind = "sparse"
    licence = "the method's own"
    default_conf = {
        "max_keypoints": None,  # not applied: the keypoints in the files are scored as they are
    }
    root: ClassVar[Path | None] = None  # the folder of features.h5 / matches.h5
    method: ClassVar[dict] = {}  # its method.toml

    def _setup(self) -> None:
        if self.root is None:
            raise ConfigError("name a folder: --baseline files:DIR")
        if self.conf["max_keypoints"] is not None:
            raise ConfigError(
                f"baseline {self.name!r}: the keypoints in the files are scored as they are; "
                f"max_keypoints ({self.conf['max_keypoints']}) does not apply"
            )

    @classmethod
    def check_pairs(cls, conf: dict, pairset, pair_indices) -> None:
        """Every planned frame needs its keypoints (InputError naming the first missing); a planned
        pair absent from matches.h5 is a failure: counted and named here, before any work."""
        import h5py  # deferred: h5py, loaded by no listing or planning import

        frames = np.unique(np.asarray(pairset.pair_frames)[pair_indices].reshape(-1))
        names = pairset.frame_names
        with h5py.File(cls.root / FEATURES_FILE, "r") as h5:
            lacking = [image_name(names[f]) for f in frames if image_name(names[f]) not in h5]
        if lacking:
            raise InputError(
                f"no keypoints for {len(lacking)} of the {len(frames)} images of the planned pairs "
                f"(first: {lacking[0]!r}); write every image of the pairs file",
                cls.root / FEATURES_FILE,
            )
        with h5py.File(cls.root / MATCHES_FILE, "r") as h5:
            absent = [
                f"{image_name(names[a])} {image_name(names[b])}"
                for a, b in np.asarray(pairset.pair_frames)[pair_indices]
                if find_pair(h5, image_name(names[a]), image_name(names[b]))[0] is None
            ]
        if absent:
            logger.warning(
                "%s: %d of %d pairs are absent from %s and count as failures (no matches, no pose); "
                "first: %s",
                cls.name,
                len(absent),
                len(pair_indices),
                MATCHES_FILE,
                absent[0],
            )

    def reported_ms(self, call: str, measured_ms: float) -> float:
        """method.toml's time per pair for a match (0 for an extract), NaN without it: the runner's
        timing of reading the files is not the method's."""
        t = self.method.get("time_per_pair_ms")
        if t is None:
            return math.nan
        return float(t) if call == "match" else 0.0

    def extract(self, view: View) -> Features:
        """The keypoints (N, 2) and scores (N,) (NaN where the file has none) of ``view``'s image;
        no descriptors (N, 0)."""
        import h5py  # deferred: h5py, as in check_pairs

        name = image_name(view.name)
        path = self.root / FEATURES_FILE
        h, w = np.asarray(view.image).shape[:2]
        with h5py.File(path, "r") as h5:
            g = h5.get(name)
            if not isinstance(g, h5py.Group) or "keypoints" not in g:
                raise InputError(f"no group {name!r} with a dataset 'keypoints' (frame {view.name})", path)
            kpts = _float_array(g["keypoints"], path, f"image {name}", "(N, 2)", 2, 2)
            scores = np.full(len(kpts), np.nan)
            if "scores" in g:
                scores = _float_array(g["scores"], path, f"image {name}", "(N,)", 1, None)
                if len(scores) != len(kpts):
                    raise _bad(
                        path,
                        f"image {name}",
                        g["scores"].name,
                        f"has {len(scores)} values for {len(kpts)} keypoints",
                    )
        outside = (kpts[:, 0] < -0.5) | (kpts[:, 0] > w - 0.5) | (kpts[:, 1] < -0.5) | (kpts[:, 1] > h - 0.5)
        if outside.any():
            x, y = kpts[np.argmax(outside)]
            raise _bad(
                path,
                f"image {name}",
                f"/{name}/keypoints",
                f"has {int(outside.sum())} keypoints outside the {w}x{h} image (first ({x:g}, {y:g}); "
                f"pixel centres run from 0 to {w - 1} x {h - 1})",
            )
        return Features(
            kpts,
            scores,
            np.zeros((len(kpts), 0), np.float32),
            (int(w), int(h)),
            extra={_NAME_KEY: np.frombuffer(name.encode(), np.uint8)},
        )

    def match(self, f0: Features, f1: Features) -> Matches:
        """The pair's matches from matches.h5 (either way round); none when the pair is absent."""
        import h5py  # deferred: h5py, as in check_pairs

        n0, n1 = (bytes(np.asarray(f.extra[_NAME_KEY], np.uint8)).decode() for f in (f0, f1))
        path = self.root / MATCHES_FILE
        with h5py.File(path, "r") as h5:
            key, flipped = find_pair(h5, n0, n1)
            if key is None:
                empty = np.empty(0, np.int64)
                return Matches.from_indices(f0, f1, empty, empty, np.empty(0, np.float32))
            m0, scores = self._read_pair(h5[key], path, f"pair {n0} {n1}", len(f1 if flipped else f0))
        n_other = len(f0 if flipped else f1)
        bad = (m0 < -1) | (m0 >= n_other)
        if bad.any():
            raise _bad(
                path,
                f"pair {n0} {n1}",
                f"/{key}/matches0",
                f"has {int(bad.sum())} indices outside -1..{n_other - 1} (first {int(m0[np.argmax(bad)])}); "
                f"the other image has {n_other} keypoints",
            )
        idx = np.flatnonzero(m0 >= 0)
        idx0, idx1 = (m0[idx], idx) if flipped else (idx, m0[idx])
        return Matches.from_indices(f0, f1, idx0, idx1, scores[idx])

    @staticmethod
    def _read_pair(g, path: Path, what: str, n_own: int) -> tuple[np.ndarray, np.ndarray]:
        """matches0 (N,) int64 and matching_scores0 (N,) (NaN where absent) of a pair's group."""
        if not hasattr(g, "keys") or "matches0" not in g:
            raise InputError(f"{what}: {g.name!r} holds no dataset 'matches0'", path)
        d = g["matches0"]
        if d.dtype.kind not in "iu" or d.ndim != 1 or d.shape[0] != n_own:
            raise _bad(
                path,
                what,
                d.name,
                f"has shape {tuple(d.shape)} and dtype {d.dtype}; expected ({n_own},) int, one entry per "
                f"keypoint of its image",
            )
        m0 = np.asarray(d[()], np.int64)
        scores = np.full(len(m0), np.nan, np.float32)
        if "matching_scores0" in g:
            s = g["matching_scores0"]
            scores = _float_array(s, path, what, f"({n_own},)", 1, None).astype(np.float32)
            if len(scores) != n_own:
                raise _bad(path, what, s.name, f"has {len(scores)} values; expected {n_own}")
        return m0, scores
