"""`forestbench data export`: a pair set's images and pairs in hloc's layout, for methods outside Python.

Any tool that reads an image folder and an hloc pairs file (``name0 name1`` a line) can then run on
exactly the pair set's pairs and write ``features.h5`` / ``matches.h5`` for ``--baseline files:DIR``
(``forestbench/core/hloc.py`` has the layout). Frame ``F``'s image is ``IMAGES/F.png``: the pair
set's PNG file copied as stored (its sha1 checked against the one the pair set recorded), another
format decoded and written as PNG. Every file is written atomically; an image already there with the
same content is kept, so an interrupted export resumes.
"""

from __future__ import annotations

import hashlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from forestbench.core.cache import atomic_path
from forestbench.core.errors import CacheExistsError, InputError
from forestbench.core.hloc import IMAGE_SUFFIX, image_name

from .pairset import PairSet


def _export_image(ps: PairSet, f: int, target: Path, overwrite: bool) -> bool:
    """Write frame ``f``'s image to ``target``; False when a file with the same bytes was there already."""
    source = ps.image_path(f)
    if not source.is_file():
        raise InputError(
            f"image of frame {ps.frame_names[f]!r} missing; if the dataset moved, pass --source-root", source
        )
    as_stored = source.suffix.lower() == IMAGE_SUFFIX
    data = source.read_bytes() if as_stored else _png_bytes(ps.image(f), source)
    if as_stored and ps.frame_sha1[f] and hashlib.sha1(data).hexdigest() != ps.frame_sha1[f]:
        raise InputError(
            f"sha1 differs from the one the pair set recorded for frame {ps.frame_names[f]!r}: the image "
            f"changed since the pair set was built",
            source,
        )
    if target.exists():
        if target.read_bytes() == data:
            return False
        if not overwrite:
            raise CacheExistsError(f"{target} exists with other content; pass --overwrite to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target, overwrite=True) as tmp:
        Path(tmp).write_bytes(data)
    return True


def _png_bytes(rgb: np.ndarray, source: Path) -> bytes:
    import cv2  # deferred: cv2, only for the rare dataset whose images are not PNG

    ok, buf = cv2.imencode(IMAGE_SUFFIX, np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise InputError("cannot encode the image as PNG", source)
    return buf.tobytes()


def export_hloc(
    pairset: str | Path,
    images_dir: str | Path,
    pairs_file: str | Path,
    *,
    pair_indices=None,
    source_root: str | Path | None = None,
    overwrite: bool = False,
    threads: int = 1,
    progress: bool = True,
) -> dict:
    """Write the images of the pairs (all, or ``pair_indices``) under ``images_dir`` and their hloc
    pairs file; returns {"images": written, "kept": already there, "pairs": lines}.

    The pairs file names the images relative to ``images_dir`` (``ENV/Easy/P011/000123.png``).
    """
    images_dir, pairs_file = Path(images_dir), Path(pairs_file)
    if pairs_file.exists() and not overwrite:
        raise CacheExistsError(f"{pairs_file} exists; pass --overwrite to replace it")
    with PairSet.open(pairset, source_root=source_root) as ps:
        idx = np.arange(len(ps)) if pair_indices is None else np.asarray(pair_indices, np.int64)
        frame_pairs = np.asarray(ps.pair_frames)[idx]
        for name in ps.frame_names:
            if any(c.isspace() for c in name):
                raise InputError(
                    f"frame name {name!r} holds whitespace, which hloc's pairs files cannot", ps.path
                )
        frames = [int(f) for f in dict.fromkeys(frame_pairs.reshape(-1).tolist())]
        jobs = [(f, images_dir / image_name(ps.frame_names[f])) for f in frames]
        with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:
            done = list(
                tqdm(
                    pool.map(lambda job: _export_image(ps, job[0], job[1], overwrite), jobs),
                    total=len(jobs),
                    desc="export images",
                    unit="image",
                    disable=not progress,
                )
            )
        lines = [f"{image_name(ps.frame_names[a])} {image_name(ps.frame_names[b])}\n" for a, b in frame_pairs]
    pairs_file.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(pairs_file, overwrite=True) as tmp:
        Path(tmp).write_text("".join(lines))
    return {"images": int(sum(done)), "kept": len(done) - int(sum(done)), "pairs": len(lines)}
