"""The pair set: one HDF5 file per benchmark split, with frames, poses, depth and pairs; its schema
and its reader (:class:`PairSet`, :class:`Pair`). pairset_build.py writes it.

Schema (kind "pairset", schema_version 1; docs/architecture.md, docs/datasets.md)::

    / attrs: kind, schema_version, dataset, source_root, config (json), config_hash, forestbench_version
    /frames/name, path, path_right, sha1, group (F,) str;  K (F,3,3) f8;  T_c2w (F,4,4) f8 (OpenCV axes)
    /frames/size_wh (F,2) i4;  depth (F,H,W) f2|f4, chunks (1,H,W), gzip, NaN invalid (absent without depth)
    /pairs/idx (P,2) i4;  T_0to1 (P,4,4) f8;  overlap (P,) f4;  gap (P,) i4;  group (P,) str

The pair set itself is written once (atomically) and never modified afterwards. Labels
for an extractor's keypoints are cached in a *sidecar* file ``<pairset>.h5.labels.h5``
(or a path given; label_cache.py), keyed by a hash of the extractor config, so a crashed
label write can never corrupt the pair set. Images stay in the dataset folder and are read
lazily relative to ``source_root`` (overridable on open, since datasets move).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from forestbench.core.cache import canonical_json, check_header
from forestbench.core.conventions import DEPTH_DTYPE, inv_T
from forestbench.core.errors import ConfigError, ForestbenchError, InputError, SchemaError
from forestbench.core.types import View
from forestbench.protocols import PAIRSET_ATTRS, no_protocol

from .frames import read_image
from .label_cache import LabelCache
from .labels import label_depth

KIND = "pairset"
SCHEMA_VERSION = 1
#: The dtypes /frames/depth may be stored in.
DEPTH_DTYPES = ("float16", "float32")

#: Label parameters of PairSet.label (see loaders/labels.py for their meaning).
default_conf = {
    "pos_th_px": 3.0,  # positive: mutual nearest with reprojection distance below this
    "neg_th_px": 5.0,  # unmatched (-1): nearest reprojection farther than this (and valid depth)
    "occlusion": True,  # reject reprojections whose depth disagrees with the other depth map
    "occlusion_rel_tol": 0.1,  # relative depth disagreement tolerated by the occlusion check
    "colour_th": 10.0,  # RGB (0-255) difference above which a positive is ignored; None disables
}


def _check_stored_path(rel: str, where: str) -> None:
    """A stored frame path must stay inside source_root: relative, without ``..``."""
    parts = Path(rel).parts
    if Path(rel).is_absolute() or ".." in parts:
        raise SchemaError(
            f"{where}: frame path {rel!r} escapes the dataset root (absolute or with '..'); "
            f"rebuild the pair set"
        )


def rebuild_command(h5, path: str | Path) -> str | None:
    """The ``forestbench data build`` command that builds the pair set open in ``h5`` again, from
    the build config stored in it (None when the file lacks what the command needs)."""
    import shlex

    try:
        conf = json.loads(str(h5.attrs["config"]))
        dataset, root = conf["dataset"], str(h5.attrs["source_root"])
    except (KeyError, TypeError, ValueError):
        return None
    if dataset not in ("tartanair", "finnforest"):
        return None
    args = ["forestbench", "data", "build", dataset, root, "--out", str(path), "--overwrite"]
    protocol = conf.get("protocol")
    if isinstance(protocol, dict):  # built with --protocol NAME: the protocol chose the frames
        args += ["--protocol", str(protocol.get("protocol"))]
        if conf.get("allow_partial"):
            args.append("--allow-partial")
        if conf.get("depth_dtype") not in (None, "float16"):
            args += ["--depth-dtype", str(conf["depth_dtype"])]
        return shlex.join(args)
    select = (
        ("--scene", conf.get("scenes")) if dataset == "tartanair" else ("--sequence", conf.get("sequences"))
    )
    for name in select[1] or []:
        args += [select[0], str(name)]
    defaults = {"camera": "left", "stride": 1, "max_gap": None, "min_overlap": None, "depth_dtype": "float16"}
    for key, default in defaults.items():
        value = conf.get(key, default)
        if value is not None and value != default and not (dataset == "finnforest" and key == "depth_dtype"):
            args += ["--" + key.replace("_", "-"), str(value)]
    return shlex.join(args)


@dataclass
class Pair:
    """One pair of a PairSet; images and depth are read on first access.

    K0, K1 (3, 3) f8; T_0to1 (4, 4) f8 with X_cam1 = T_0to1 @ X_cam0 (OpenCV axes);
    image0/1 (H, W, 3) uint8 RGB; depth0/1 (H, W) float32 metres NaN invalid, or None.
    """

    pairset: "PairSet"
    index: int
    idx0: int
    idx1: int
    name0: str
    name1: str
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    overlap: float
    gap: int
    group: str

    @property
    def image0(self) -> np.ndarray:
        return self.pairset.image(self.idx0)

    @property
    def image1(self) -> np.ndarray:
        return self.pairset.image(self.idx1)

    @property
    def depth0(self) -> np.ndarray | None:
        return self.pairset.depth(self.idx0)

    @property
    def depth1(self) -> np.ndarray | None:
        return self.pairset.depth(self.idx1)

    @property
    def T_1to0(self) -> np.ndarray:
        return inv_T(self.T_0to1)


def _protocol_attrs(attrs) -> dict:
    """The pair set's PAIRSET_ATTRS (forestbench.protocols), those of no protocol where it has none."""
    out = no_protocol()
    if "protocol" in attrs:
        out.update({k: attrs[k] for k in PAIRSET_ATTRS if k in attrs})
        for key in ("protocol", "protocol_version", "protocol_hash"):
            out[key] = str(out[key])
        out["protocol_coverage"] = float(out["protocol_coverage"])
        out["protocol_pairs_total"] = int(out["protocol_pairs_total"])
    return out


def _read_str(ds) -> list[str]:
    return [s for s in ds.asstr()[()]]


class PairSet:
    """Read-only access to a pair-set file (``PairSet.open(path)``).

    Small arrays (names, poses, pairs) are loaded on open; depth maps are read per frame
    from the file and images from ``source_root``. Use as a context manager or call
    :meth:`close` to release the HDF5 handle.
    """

    def __init__(self, path: str | Path, source_root: str | Path | None = None):
        import h5py

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("pair set file not found (build one with `forestbench data build`)", self.path)
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise InputError(f"not a readable HDF5 file ({exc})", self.path) from None
        try:
            self._load(source_root)
        except OSError as exc:  # HDF5 could not read a dataset (a damaged chunk, a truncated file)
            self._h5.close()
            raise InputError(f"unreadable ({exc}); {self._rebuild_hint()}", self.path) from None
        except BaseException:
            self._h5.close()
            raise

    @classmethod
    def open(cls, path: str | Path, source_root: str | Path | None = None) -> "PairSet":
        """Open a pair set read-only; validates kind and schema_version (SchemaError otherwise)."""
        return cls(path, source_root)

    def _load(self, source_root) -> None:
        h5 = self._h5
        try:
            self.config = check_header(h5, self.path, KIND, SCHEMA_VERSION)
        except SchemaError:
            same_kind = str(h5.attrs.get("kind", "")) == KIND  # then the version differs
            command = rebuild_command(h5, self.path) if same_kind else None
            if command is None:
                raise
            raise SchemaError(
                f"{self.path}: {KIND} schema_version {h5.attrs.get('schema_version')} but this "
                f"forestbench reads version {SCHEMA_VERSION}; rebuild it (the file was not modified) "
                f"with: {command}"
            ) from None
        for key in ("frames/name", "frames/path", "frames/K", "frames/T_c2w", "pairs/idx", "pairs/T_0to1"):
            if key not in h5:
                raise SchemaError(
                    f"{self.path}: dataset /{key} missing; the file is incomplete or not a pair set"
                )
        self.config_hash = str(h5.attrs["config_hash"])
        self.dataset = str(h5.attrs.get("dataset", ""))
        self.protocol = _protocol_attrs(h5.attrs)
        stored_root = Path(str(h5.attrs.get("source_root", "")))
        self.source_root = Path(source_root).resolve() if source_root is not None else stored_root
        fr, pr = h5["frames"], h5["pairs"]
        self.frame_names = _read_str(fr["name"])
        self.frame_paths = _read_str(fr["path"])
        self.frame_paths_right = (
            _read_str(fr["path_right"]) if "path_right" in fr else [""] * len(self.frame_names)
        )
        for rel in (*self.frame_paths, *self.frame_paths_right):
            _check_stored_path(rel, str(self.path))
        self.frame_sha1 = _read_str(fr["sha1"])
        self.frame_groups = _read_str(fr["group"])
        self.K = fr["K"][()]
        self.T_c2w = fr["T_c2w"][()]
        self.size_wh = fr["size_wh"][()]
        self._depth_info = (fr["depth"].dtype, fr["depth"].shape) if "depth" in fr else None
        self._pid = os.getpid()
        self.pair_frames = pr["idx"][()].astype(np.int64)
        self.T_0to1 = pr["T_0to1"][()]
        self.overlap = pr["overlap"][()]
        self.gap = pr["gap"][()]
        self.pair_groups = _read_str(pr["group"])

    # -- container -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.pair_frames)

    def __getitem__(self, i: int) -> Pair:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"pair {i} out of range for {n} pairs")
        i = int(i) % n
        a, b = (int(x) for x in self.pair_frames[i])
        return Pair(
            self,
            i,
            a,
            b,
            self.frame_names[a],
            self.frame_names[b],
            self.K[a],
            self.K[b],
            self.T_0to1[i],
            float(self.overlap[i]),
            int(self.gap[i]),
            self.pair_groups[i],
        )

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def __enter__(self) -> "PairSet":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if getattr(self, "_h5", None) is not None:
            self._h5.close()
            self._h5 = None

    def _file(self):
        """The open HDF5 handle, reopened after a fork or unpickling (DataLoader workers)."""
        import h5py

        if self._h5 is None or self._pid != os.getpid():
            self._h5 = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._h5

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_h5"] = None
        state.pop("_label_caches", None)
        return state

    def __repr__(self) -> str:
        return (
            f"PairSet({str(self.path)!r}, dataset={self.dataset!r}, frames={self.num_frames}, "
            f"pairs={len(self)}, depth={self.has_depth})"
        )

    # -- frames --------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    @property
    def has_depth(self) -> bool:
        return self._depth_info is not None

    @property
    def groups(self) -> list[str]:
        """Distinct pair groups in file order."""
        return list(dict.fromkeys(self.pair_groups))

    def image_path(self, frame_idx: int) -> Path:
        return self.source_root / self.frame_paths[frame_idx]

    def image(self, frame_idx: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of a frame, read from source_root."""
        p = self.image_path(frame_idx)
        if not p.is_file():
            raise InputError(
                f"image of frame {self.frame_names[frame_idx]!r} missing; if the dataset moved, "
                f"open the pair set with source_root=NEW_ROOT",
                p,
            )
        return read_image(p)

    def image_right(self, frame_idx: int) -> np.ndarray | None:
        rel = self.frame_paths_right[frame_idx]
        return read_image(self.source_root / rel) if rel else None

    def depth(self, frame_idx: int) -> np.ndarray | None:
        """(H, W) float32 metres with NaN invalid, or None when the pair set has no depth."""
        if self._depth_info is None:
            return None
        return self.depth_stored(frame_idx).astype(DEPTH_DTYPE)

    def depth_stored(self, frame_idx: int) -> np.ndarray | None:
        """A frame's depth in its stored dtype (float16 or float32): :meth:`depth` before the cast.

        For readers that only sample it in float64 (the labels and metrics): the same numbers
        without converting the whole map. Read-only helper; None without depth.
        """
        if self._depth_info is None:
            return None
        return self._read("frames/depth", int(frame_idx))

    def _read(self, key: str, frame_idx: int):
        """Frame ``frame_idx`` of dataset ``key``; a read HDF5 fails on (a damaged chunk: flipped
        bytes that the gzip filter refuses) is an InputError naming the file, dataset and frame."""
        try:
            return self._file()[key][frame_idx]
        except OSError as exc:
            raise InputError(
                f"dataset /{key}, frame {frame_idx} ({self.frame_names[frame_idx]!r}) unreadable ({exc}); "
                f"{self._rebuild_hint()}",
                self.path,
            ) from None

    def _rebuild_hint(self, verifying: bool = False) -> str:
        """What to do with a damaged pair set: the command that builds it again, where it can be told."""
        try:
            command = rebuild_command(self._file(), self.path)
        except OSError:
            command = None
        how = f"rebuild it with: {command}" if command else "rebuild it with `forestbench data build`"
        check = "" if verifying else " (`forestbench data info --verify` reads every dataset)"
        return f"the file is damaged{check}; {how}"

    def view(self, frame_idx: int, *, with_right: bool = True) -> View:
        """What a baseline consumes for one frame (image, K, depth, image_right, name)."""
        frame_idx = int(frame_idx)
        return View(
            image=self.image(frame_idx),
            K=self.K[frame_idx].copy(),
            depth=self.depth(frame_idx),
            image_right=self.image_right(frame_idx) if with_right else None,
            name=self.frame_names[frame_idx],
        )

    def verify(self, progress: bool = False) -> int:
        """Read every dataset of the file in full (each chunk decompressed) and check every image's
        sha1 against the stored one; InputError naming the file and the dataset (or image) on the
        first failure. Returns the number of datasets read."""
        from tqdm import tqdm

        n_datasets = self._read_every_dataset(progress)
        for k in tqdm(range(self.num_frames), desc="verify images", disable=not progress):
            p = self.image_path(k)
            try:
                digest = hashlib.sha1(p.read_bytes()).hexdigest()
            except FileNotFoundError:
                raise InputError(f"image of frame {self.frame_names[k]!r} missing", p) from None
            if digest != self.frame_sha1[k]:
                raise InputError(
                    f"sha1 {digest} differs from the pair set's {self.frame_sha1[k]} "
                    f"(the file changed since the build)",
                    p,
                )
        return n_datasets

    def _read_every_dataset(self, progress: bool) -> int:
        """Read each dataset chunk by chunk (a frame of depth at a time), so that every stored byte
        passes HDF5's filters once; returns how many datasets were read."""
        import h5py
        from tqdm import tqdm

        h5 = self._file()
        names: list[str] = []
        h5.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
        for name in tqdm(names, desc="verify datasets", disable=not progress):
            ds = h5[name]
            blocks = ds.iter_chunks() if ds.chunks is not None and ds.size else [()]
            for block in blocks:
                try:
                    ds[block]
                except OSError as exc:
                    where = f", frame {block[0].start}" if name == "frames/depth" else f" at {block}"
                    raise InputError(
                        f"dataset /{name}{where} unreadable ({exc}); {self._rebuild_hint(verifying=True)}",
                        self.path,
                    ) from None
        return len(names)

    def info(self) -> dict[str, Any]:
        """Summary for `forestbench data info`."""
        ov = self.overlap[np.isfinite(self.overlap)]
        return {
            "path": str(self.path),
            "dataset": self.dataset,
            "frames": self.num_frames,
            "pairs": len(self),
            "schema_version": SCHEMA_VERSION,
            "config_hash": self.config_hash,
            "source_root": str(self.source_root),
            "depth": self.has_depth,
            "depth_dtype": str(self._depth_info[0]) if self._depth_info is not None else None,
            "groups": {g: int(sum(1 for x in self.pair_groups if x == g)) for g in self.groups},
            "gaps": sorted({int(g) for g in self.gap}),
            "overlap_mean": float(ov.mean()) if len(ov) else None,
            "stereo": any(self.frame_paths_right),
            **self.protocol,
            "config": self.config,
        }

    # -- labels --------------------------------------------------------------------------------
    def label(
        self,
        i: int,
        kpts0,
        kpts1,
        *,
        cache_key: str | None = None,
        cache_path: str | Path | None = None,
        **label_conf,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Depth-projected, colour-filtered labels of pair i (see loaders/labels.py).

        kpts0 (N0, 2), kpts1 (N1, 2) pixels. Returns (matches0 (N0,), matches1 (N1,)) int64 with
        -1 unmatched and -2 ignored. ``label_conf`` overrides default_conf. With
        ``cache_key`` (the extractor config hash) the result is cached in the sidecar
        ``<pairset>.h5.labels.h5`` (or ``cache_path``); an entry is reused only when the
        keypoints and label parameters are byte-identical.
        """
        unknown = set(label_conf) - set(default_conf)
        if unknown:
            raise ConfigError(f"unknown label parameter(s) {sorted(unknown)}; valid: {sorted(default_conf)}")
        conf = {**default_conf, **label_conf}
        if self._depth_info is None:
            raise ForestbenchError(
                f"{self.path}: pair set has no depth ({self.dataset}); depth labels are "
                f"unavailable, use pose-only (epipolar) metrics"
            )
        kpts0 = np.ascontiguousarray(kpts0, dtype=np.float32).reshape(-1, 2)
        kpts1 = np.ascontiguousarray(kpts1, dtype=np.float32).reshape(-1, 2)
        entry_key = None
        if cache_key is not None:
            entry_key = hashlib.sha1(
                kpts0.tobytes() + b"|" + kpts1.tobytes() + b"|" + canonical_json(conf).encode()
            ).hexdigest()
            hit = self._labels_cache(cache_path).get(cache_key, i, entry_key)
            if hit is not None:
                return hit
        p = self[i]
        need_rgb = conf["colour_th"] is not None
        m0, m1 = label_depth(
            kpts0,
            kpts1,
            p.depth0,
            p.depth1,
            p.K0,
            p.K1,
            p.T_0to1,
            image0=p.image0 if need_rgb else None,
            image1=p.image1 if need_rgb else None,
            pos_th_px=conf["pos_th_px"],
            neg_th_px=conf["neg_th_px"],
            occlusion=conf["occlusion"],
            occlusion_rel_tol=conf["occlusion_rel_tol"],
            colour_th=conf["colour_th"],
        )
        if cache_key is not None:
            self._labels_cache(cache_path).put(cache_key, i, entry_key, m0, m1)
        return m0, m1

    def _labels_cache(self, cache_path) -> "LabelCache":
        path = (
            Path(cache_path) if cache_path is not None else self.path.with_name(self.path.name + ".labels.h5")
        )
        caches = self.__dict__.setdefault("_label_caches", {})
        if path not in caches:
            caches[path] = LabelCache(path, self.config_hash)
        return caches[path]


__all__ = ["Pair", "PairSet", "default_conf", "rebuild_command", "KIND", "SCHEMA_VERSION", "DEPTH_DTYPES"]
