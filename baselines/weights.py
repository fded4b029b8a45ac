"""Offline weight management: where weight files live, how they are found and safely loaded.

Weights live in one local directory: the ``weights_dir`` argument (``--weights-dir``),
else ``$FORESTBENCH_WEIGHTS``, else ``~/.cache/forestbench/weights``. A file is found
by its official name at the top level or in any subfolder; a file that folder lacks is
then taken from the copies bundled with the package (the ALIKED t16/n16 files, BSD-3-Clause,
in ``bundled/``), so ALIKED runs on a fresh install. Nothing here touches the network;
``forestbench weights fetch`` is the only command that may download.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from forestbench.errors import WeightsError

DEFAULT_WEIGHTS_DIR = Path("~/.cache/forestbench/weights")
#: Where ``find_weight`` reports a file was found (``weight_status(...)["source"]``).
SOURCE_FOLDER, SOURCE_BUNDLED = "folder", "bundled"


@dataclass(frozen=True)
class WeightSpec:
    """One published weight file a baseline needs."""

    filename: str  # official file name, e.g. "superpoint_v1.pth"
    sha256: str | None  # of the official file; None where the publisher gives none we could check
    licence: str  # e.g. "Apache-2.0", "Magic Leap non-commercial"
    url: str  # where it is published (a page or a direct link)
    note: str = ""  # anything a user must know (e.g. "state dict under key 'extractor'")
    download_url: str | None = None  # direct link for `forestbench weights fetch`; None where only a page exists


def resolve_weights_dir(weights_dir: str | os.PathLike | None = None) -> Path:
    if weights_dir:
        return Path(weights_dir).expanduser()
    env = os.environ.get("FORESTBENCH_WEIGHTS")
    if env:
        return Path(env).expanduser()
    return DEFAULT_WEIGHTS_DIR.expanduser()


def bundled_weights_dir() -> Path:
    """The folder of weight files shipped inside the package (package data ``bundled/``)."""
    from importlib.resources import files

    return Path(str(files(__package__) / "bundled"))


def _find_in(root: Path, filename: str) -> Path | None:
    direct = root / filename
    if direct.is_file():
        return direct
    if root.is_dir():
        found = sorted(p for p in root.rglob(filename) if p.is_file())
        if found:
            return found[0]
    return None


def locate_weight(spec: WeightSpec, weights_dir: str | os.PathLike | None = None) -> tuple[Path, str]:
    """(path, source) of ``spec.filename``: the weights directory first (top level, then
    subfolders), then the bundled files; source is SOURCE_FOLDER or SOURCE_BUNDLED."""
    root = resolve_weights_dir(weights_dir)
    path = _find_in(root, spec.filename)
    if path is not None:
        return path, SOURCE_FOLDER
    path = _find_in(bundled_weights_dir(), spec.filename)
    if path is not None:
        return path, SOURCE_BUNDLED
    sha = f" (sha256 {spec.sha256})" if spec.sha256 else ""
    raise WeightsError(
        f"weight file {spec.filename}{sha} not found under {root}. It is published at {spec.url} "
        f"({spec.licence}). Download it there and put it in {root}/ (or any subfolder), or point "
        f"--weights-dir / $FORESTBENCH_WEIGHTS at the folder that holds it"
    )


def find_weight(spec: WeightSpec, weights_dir: str | os.PathLike | None = None) -> Path:
    """Path of ``spec.filename``: the weights directory, else the bundled copy (:func:`locate_weight`)."""
    return locate_weight(spec, weights_dir)[0]


def safe_torch_load(path: str | os.PathLike, map_location: str = "cpu"):
    """``torch.load(path, weights_only=True)``; a pickle that needs arbitrary code is refused."""
    import pickle

    import torch

    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise WeightsError(
            f"{path}: refused to load: the file needs arbitrary Python objects to unpickle, which "
            f"weights_only=True does not allow (only tensors and plain containers are accepted). "
            f"Re-save it as a plain state dict. Detail: {str(exc).splitlines()[0]}"
        ) from None
    except (RuntimeError, EOFError, OSError) as exc:
        raise WeightsError(f"{path}: cannot read checkpoint: {exc}") from None


def weight_status(spec: WeightSpec, weights_dir: str | os.PathLike | None = None,
                  check_sha: bool = True) -> dict:
    """Where ``spec`` is, and whether its sha256 matches: a dict for listings.

    ``sha256_ok`` is True/False when both the file and the expected checksum exist, None otherwise;
    ``source`` is SOURCE_FOLDER, SOURCE_BUNDLED or None (missing).
    """
    from forestbench.cache import file_digest

    try:
        path, source = locate_weight(spec, weights_dir)
    except WeightsError:
        return {"file": spec.filename, "present": False, "path": None, "source": None, "sha256": None,
                "sha256_ok": None}
    digest = file_digest(path) if check_sha else None
    ok = None if (spec.sha256 is None or digest is None) else digest == spec.sha256
    return {"file": spec.filename, "present": True, "path": str(path), "source": source, "sha256": digest,
            "sha256_ok": ok}


def fetch_weight(spec: WeightSpec, weights_dir: str | os.PathLike | None = None, *, overwrite: bool = False,
                 opener=None, chunk: int = 1 << 20) -> Path:
    """Download ``spec`` from its ``download_url`` into the weights directory; the only code that downloads.

    Called only by ``forestbench weights fetch`` on explicit user request. The file is written beside its
    target and renamed once complete and (where a sha256 is known) verified, so an interrupted or corrupt
    download never looks like a weight file. ``opener`` (default ``urllib.request.urlopen``) exists so
    tests can serve a local file.
    """
    import hashlib
    import urllib.request

    from tqdm import tqdm

    from forestbench.cache import atomic_path

    if not spec.download_url:
        raise WeightsError(
            f"{spec.filename} has no direct download link; get it from {spec.url} ({spec.licence}) and put it "
            f"in {resolve_weights_dir(weights_dir)}/"
        )
    root = resolve_weights_dir(weights_dir)
    target = root / spec.filename
    if target.exists() and not overwrite:
        raise WeightsError(f"{target} exists; pass --overwrite to download it again")
    root.mkdir(parents=True, exist_ok=True)
    opener = opener or urllib.request.urlopen
    h = hashlib.sha256()
    try:
        with atomic_path(target, overwrite=True) as tmp, opener(spec.download_url) as resp, open(tmp, "wb") as out:
            length = resp.headers.get("Content-Length") if hasattr(resp, "headers") else None
            # disable=None: a bar on a terminal only, so logs and tests stay clean.
            with tqdm(total=int(length) if length else None, unit="B", unit_scale=True, desc=spec.filename,
                      disable=None) as bar:
                while True:
                    block = resp.read(chunk)
                    if not block:
                        break
                    h.update(block)
                    out.write(block)
                    bar.update(len(block))
            if spec.sha256 is not None and h.hexdigest() != spec.sha256:  # atomic_path then removes the file
                raise WeightsError(
                    f"{spec.download_url}: downloaded file has sha256 {h.hexdigest()}, expected {spec.sha256}; "
                    f"nothing was written to {target}"
                )
    except OSError as exc:
        raise WeightsError(f"{spec.download_url}: download failed: {exc}") from None
    return target


def load_state_dict_strict(module, state_dict: dict, path: str | os.PathLike, *,
                           allow_missing: tuple[str, ...] = ()) -> None:
    """``module.load_state_dict(state_dict, strict=True)`` with a WeightsError that names the file.

    ``allow_missing`` lists buffers derived from the config that official files do not carry (e.g.
    LightGlue's ``confidence_thresholds``); any other missing or unexpected key, or a shape
    mismatch, is refused rather than silently leaving random weights in the model.
    """
    if not isinstance(state_dict, dict):
        raise WeightsError(f"{path}: expected a state dict, got {type(state_dict).__name__}")
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict and k not in allow_missing]
    unexpected = [k for k in state_dict if k not in expected]
    shapes = [
        f"{k}: file {tuple(v.shape)} vs model {tuple(expected[k].shape)}"
        for k, v in state_dict.items()
        if k in expected and hasattr(v, "shape") and tuple(v.shape) != tuple(expected[k].shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {', '.join(unexpected[:3])})")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatches (e.g. {'; '.join(shapes[:2])})")
        raise WeightsError(f"{path}: does not fit {type(module).__name__}: " + ", ".join(parts)
                           + ". Is it the official file for this model/config?")
    module.load_state_dict(state_dict, strict=not allow_missing)
