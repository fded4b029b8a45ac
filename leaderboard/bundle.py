"""Result bundles: chosen runs of results folders in one zip that travels, and reading them back.

A bundle holds the Parquet rows of its runs (``runs`` with every run's provenance and protocol
columns, ``summary``, ``per_pair``, ``per_sequence``), their trajectory plots, and
``manifest.json``: kind, schema version, the runs with their protocol name, version, hash and
coverage, and the sha256 and size of every other file. ``leaderboard build`` reads bundles beside
results folders: a bundle is verified whole (manifest, schema, every checksum, runs that agree
with the manifest) and extracted into a temporary folder before it is read like a results folder.
Across all inputs, the runs of one protocol version must carry one protocol hash.

    write_bundle([Path("results")], Path("mine.zip"), run_ids=["a1b2c3"])
    with open_inputs([Path("results"), Path("theirs.zip")]) as folders:
        results = load_results(folders)
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import io
import json
import logging
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Iterator

import pandas as pd

from forestbench import __version__
from forestbench.core.cache import atomic_path
from forestbench.core.errors import InputError
from forestbench.protocols import list_protocols

from .results import run_protocol

log = logging.getLogger(__name__)

BUNDLE_KIND = "forestbench-results-bundle"
BUNDLE_SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
# The Parquet tables a bundle may hold (file name -> what a run's rows are keyed by)
TABLES = ("runs.parquet", "summary.parquet", "per_pair.parquet", "per_sequence.parquet")
PLOTS_DIR = "plots"
# Every zip entry gets this time, so the same runs give the same bytes.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class RunFilter:
    """Which runs go into a bundle: a run is chosen when it matches every non-empty field."""

    run_ids: tuple[str, ...] = ()
    baselines: tuple[str, ...] = ()
    datasets: tuple[str, ...] = ()
    protocols: tuple[str, ...] = ()

    def select(self, runs: pd.DataFrame) -> pd.DataFrame:
        """The rows of ``runs`` (a runs.parquet table) this filter chooses."""
        keep = pd.Series(True, index=runs.index)
        for column, wanted in (
            ("run_id", self.run_ids),
            ("baseline", self.baselines),
            ("dataset", self.datasets),
            ("protocol", self.protocols),
        ):
            if wanted:
                values = (
                    runs[column].map(_text) if column in runs.columns else pd.Series("", index=runs.index)
                )
                keep &= values.isin(set(wanted))
        return runs[keep]


@dataclass(frozen=True)
class BundleInfo:
    """What :func:`write_bundle` wrote: the zip, its runs and its manifest."""

    path: Path
    run_ids: tuple[str, ...]
    manifest: dict


def _text(v) -> str:
    return "" if _isna(v) else str(v)


def _isna(v) -> bool:
    try:
        return bool(pd.isna(v))
    except (TypeError, ValueError):
        return False


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    return buf.getvalue()


def build_time() -> _dt.datetime:
    """Now (UTC), or ``$SOURCE_DATE_EPOCH`` (the reproducible-builds convention) when set, so that a
    rebuilt bundle or site is byte-identical; the site's "generated" stamp uses it too."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch and epoch.isdigit():
        return _dt.datetime.fromtimestamp(int(epoch), _dt.timezone.utc)
    return _dt.datetime.now(_dt.timezone.utc)


def _read_runs_tables(results_dirs: list[Path]) -> dict[str, pd.DataFrame]:
    """Every table of every folder, concatenated (a run found in two folders: its first rows)."""
    out: dict[str, list[pd.DataFrame]] = {name: [] for name in TABLES}
    seen: set[str] = set()
    for d in results_dirs:
        if not d.is_dir():
            raise InputError("results folder does not exist (expected a folder with *.parquet)", path=d)
        runs_path = d / "runs.parquet"
        if not runs_path.is_file():
            raise InputError("no runs.parquet: not a results folder of `forestbench run` / `vo bench`", d)
        tables = {name: _read_parquet(d / name) for name in TABLES if (d / name).is_file()}
        runs = tables["runs.parquet"]
        if "run_id" not in runs.columns:
            raise InputError("missing column; expected a run_id column", runs_path, key="run_id")
        new = {str(r) for r in runs["run_id"]} - seen
        seen |= new
        for name, df in tables.items():
            if "run_id" in df.columns:
                out[name].append(df[df["run_id"].map(str).isin(new)])
    return {name: pd.concat(frames, ignore_index=True) for name, frames in out.items() if frames}


def _read_parquet(path: Path) -> pd.DataFrame:
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a corrupt or foreign file
        raise InputError(f"cannot read Parquet table ({type(exc).__name__}: {exc})", path=path) from exc


def write_bundle(
    results_dirs: list[Path], out: Path, runs: RunFilter | None = None, *, overwrite: bool = False
) -> BundleInfo:
    """Pack the chosen runs of ``results_dirs`` (tables, provenance, protocol, plots) into ``out``.

    Raises InputError when a folder is not a results folder, a chosen run id is not found, or no
    run is chosen; CacheExistsError when ``out`` exists and ``overwrite`` is false. The zip is
    written atomically: an interrupted write leaves no bundle.
    """
    results_dirs = [Path(d) for d in results_dirs]
    runs = runs or RunFilter()
    tables = _read_runs_tables(results_dirs)
    all_runs = tables["runs.parquet"].copy()
    all_runs["run_id"] = all_runs["run_id"].map(str)
    missing = sorted(set(runs.run_ids) - set(all_runs["run_id"]))
    if missing:
        where = ", ".join(map(str, results_dirs))
        raise InputError(f"run ids {missing} are not in runs.parquet of {where}", key="--run")
    chosen = runs.select(all_runs)
    if chosen.empty:
        raise InputError(
            f"no run of {', '.join(map(str, results_dirs))} matches the filter "
            f"({len(all_runs)} runs there; `--run`, `--baseline`, `--dataset`, `--protocol` choose them)"
        )
    ids = tuple(chosen["run_id"])
    files: dict[str, bytes] = {}
    for name, df in tables.items():
        rows = df[df["run_id"].map(str).isin(set(ids))]
        if len(rows):
            files[name] = _parquet_bytes(rows.reset_index(drop=True))
    for d in results_dirs:
        for png in sorted((d / PLOTS_DIR).glob("*.png")) if (d / PLOTS_DIR).is_dir() else []:
            # trajectory plots are named traj_<run_id>_<sequence>.png by the VO bench
            if any(png.name.startswith(f"traj_{r}_") for r in ids):
                files.setdefault(f"{PLOTS_DIR}/{png.name}", png.read_bytes())
    manifest = {
        "kind": BUNDLE_KIND,
        "schema_version": BUNDLE_SCHEMA_VERSION,
        "forestbench_version": __version__,
        "created_at": build_time().strftime("%Y-%m-%dT%H:%M:%SZ"),
        "runs": [{"run_id": str(r["run_id"]), **run_protocol(r)} for r in chosen.to_dict("records")],
        "files": [{"path": k, "sha256": _sha256(v), "bytes": len(v)} for k, v in sorted(files.items())],
    }
    out = Path(out)
    with atomic_path(out, overwrite=overwrite) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, data in [(MANIFEST, _manifest_bytes(manifest)), *sorted(files.items())]:
                zf.writestr(zipfile.ZipInfo(name, date_time=ZIP_TIME), data)
    log.info("bundle %s: %d runs, %d files", out, len(ids), len(files))
    return BundleInfo(out, ids, manifest)


def _manifest_bytes(manifest: dict) -> bytes:
    return (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode("utf-8")


def is_bundle(path: Path) -> bool:
    """A path given to ``leaderboard build`` is a bundle when it is a file (results are folders)."""
    return Path(path).is_file()


def _safe_member(name: str) -> bool:
    """A zip entry a bundle may hold: a table at the top or a PNG under plots/, nothing that escapes."""
    p = PurePosixPath(name)
    if p.is_absolute() or ".." in p.parts or "\\" in name:
        return False
    return (
        name in TABLES
        or name == MANIFEST
        or (len(p.parts) == 2 and p.parts[0] == PLOTS_DIR and p.suffix == ".png")
    )


def read_manifest(path: Path) -> dict:
    """The verified manifest of bundle ``path``; InputError naming the bundle on any mismatch:
    not a zip, no or unreadable manifest, another kind or schema version, a file missing from the
    zip or from the manifest, a checksum, or runs that disagree with runs.parquet."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            contents = {n: zf.read(n) for n in names}
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputError(f"not a forestbench bundle (cannot read it as a zip: {exc})", path) from exc
    if MANIFEST not in contents:
        raise InputError(f"not a forestbench bundle: no {MANIFEST}", path)
    try:
        manifest = json.loads(contents[MANIFEST].decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"{MANIFEST} is not JSON ({exc})", path) from exc
    _check_header(manifest, path)
    _check_files(manifest, names, contents, path)
    _check_runs(manifest, contents, path)
    return manifest


def _check_header(manifest, path: Path) -> None:
    if not isinstance(manifest, dict) or manifest.get("kind") != BUNDLE_KIND:
        raise InputError(f"{MANIFEST}: kind is not {BUNDLE_KIND!r}", path)
    version = manifest.get("schema_version")
    if version != BUNDLE_SCHEMA_VERSION:
        raise InputError(
            f"{MANIFEST}: bundle schema_version {version!r}; this forestbench "
            f"({__version__}) reads schema_version {BUNDLE_SCHEMA_VERSION}",
            path,
        )
    if not isinstance(manifest.get("files"), list) or not isinstance(manifest.get("runs"), list):
        raise InputError(f"{MANIFEST}: expected lists 'files' and 'runs'", path)


def _check_files(manifest: dict, names: list[str], contents: dict[str, bytes], path: Path) -> None:
    bad = [n for n in names if not _safe_member(n)]
    if bad:
        raise InputError(f"unexpected entries {bad} (a bundle holds {MANIFEST}, {TABLES}, plots/*.png)", path)
    if len(set(names)) != len(names):
        raise InputError("an entry appears twice in the zip", path)
    listed = {}
    for entry in manifest["files"]:
        if not isinstance(entry, dict) or not {"path", "sha256"} <= set(entry):
            raise InputError(f"{MANIFEST}: every file entry needs path and sha256, got {entry!r}", path)
        listed[entry["path"]] = entry["sha256"]
    present = set(names) - {MANIFEST}
    if present - set(listed):
        raise InputError(f"files not in the manifest: {sorted(present - set(listed))}", path)
    if set(listed) - present:
        raise InputError(f"files of the manifest missing from the zip: {sorted(set(listed) - present)}", path)
    for name, digest in sorted(listed.items()):
        if _sha256(contents[name]) != digest:
            raise InputError(f"{name}: sha256 does not match the manifest (changed after bundling)", path)
    if "runs.parquet" not in listed:
        raise InputError("no runs.parquet in the bundle", path)


def _check_runs(manifest: dict, contents: dict[str, bytes], path: Path) -> None:
    tables = {}
    for name in TABLES:
        if name in contents:
            try:
                tables[name] = pd.read_parquet(io.BytesIO(contents[name]))
            except Exception as exc:  # pyarrow raises several types for a corrupt or foreign file
                raise InputError(f"{name}: cannot read Parquet ({type(exc).__name__}: {exc})", path) from exc
            if "run_id" not in tables[name].columns:
                raise InputError(f"{name}: no run_id column", path, key="run_id")
    runs = tables["runs.parquet"]
    listed = {str(r.get("run_id")): r for r in manifest["runs"] if isinstance(r, dict)}
    in_table = {str(r["run_id"]): r for r in runs.to_dict("records")}
    if set(listed) != set(in_table) or len(listed) != len(manifest["runs"]):
        raise InputError(
            f"the manifest's runs {sorted(listed)} differ from runs.parquet's {sorted(in_table)}", path
        )
    for run_id, entry in sorted(listed.items()):
        recorded, claimed = run_protocol(in_table[run_id]), run_protocol(entry)
        if claimed != recorded:
            raise InputError(
                f"run {run_id}: protocol in the manifest {claimed} differs from runs.parquet {recorded}", path
            )
    for name, df in tables.items():
        stray = sorted({str(r) for r in df["run_id"]} - set(listed))
        if stray:
            raise InputError(f"{name}: rows of runs {stray} that the manifest does not list", path)


def extract_bundle(path: Path, into: Path) -> Path:
    """Verify bundle ``path`` (:func:`read_manifest`) and extract it into a new folder under ``into``
    named by the bundle; return that folder (a results folder the leaderboard reads)."""
    path = Path(path)
    read_manifest(path)
    folder = Path(into) / path.stem
    k = 2
    while folder.exists():
        folder = Path(into) / f"{path.stem}-{k}"
        k += 1
    folder.mkdir(parents=True)
    with zipfile.ZipFile(path) as zf:
        for name in zf.namelist():
            if name == MANIFEST:
                continue
            target = folder / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(zf.read(name))
    return folder


def check_protocol_hashes(inputs: list[tuple[Path, Path]], expected: dict | None = None) -> None:
    """Refuse an input whose runs of a protocol version carry another protocol hash.

    inputs: (as given: a results folder or a bundle, the folder read). The protocol hash is that of
    the protocol's canonical pair list, also on a partial pair set (its coverage says how much of it
    is there), so every run of one (protocol, version) carries the same hash. The reference is
    ``expected[(name, version)]`` where given, else the first run's among the inputs in their order;
    runs without a protocol are not compared. InputError names the input.
    """
    reference: dict[tuple[str, str], tuple[str, str]] = {
        k: (v, "the installed protocol") for k, v in (expected or {}).items()
    }
    for given, folder in inputs:
        runs_path = Path(folder) / "runs.parquet"
        if not runs_path.is_file():
            continue
        runs = _read_parquet(runs_path)
        if "protocol_hash" not in runs.columns:
            continue
        for row in runs.to_dict("records"):
            p = run_protocol(row)
            if not p["protocol"]:
                continue
            key = (p["protocol"], p["protocol_version"])
            ref = reference.setdefault(key, (p["protocol_hash"], str(given)))
            if p["protocol_hash"] != ref[0]:
                raise InputError(
                    f"run {row['run_id']}: protocol {key[0]} version {key[1]} with hash "
                    f"{p['protocol_hash'][:12]}..., but {ref[1]} has {ref[0][:12]}... (other pairs "
                    "under the same protocol name: rows refused)",
                    given,
                )


def installed_protocol_hashes() -> dict[tuple[str, str], str]:
    """(name, version) -> protocol hash of every installed protocol whose pair list is fixed (frame
    counts in its file; a protocol whose lengths come from the download has no such hash)."""
    return {(p.name, p.version): p.protocol_hash() for p in list_protocols() if not p.has_all_frames}


@contextlib.contextmanager
def open_inputs(paths: list[Path], expected: dict | None = None) -> Iterator[list[Path]]:
    """The results folders to read for ``paths``: folders as given, bundles verified and extracted
    into a temporary folder that lives as long as the block; protocol hashes checked across all
    (:func:`check_protocol_hashes`; ``expected`` defaults to :func:`installed_protocol_hashes`)."""
    paths = [Path(p) for p in paths]
    expected = installed_protocol_hashes() if expected is None else expected
    with tempfile.TemporaryDirectory(prefix="forestbench-bundles-") as tmp:
        folders = [extract_bundle(p, Path(tmp)) if is_bundle(p) else p for p in paths]
        check_protocol_hashes(list(zip(paths, folders)), expected)
        yield folders
