"""Depth-supervised pose pairs of synthetic forest trajectories (stage 2 of the ForestGlue refinement).

The synthetic renderer (``loaders/synthetic.py``) writes exactly consistent depth and poses, so a
pair set built from its trajectories (``loaders/tartanair.py``) labels matches with the
benchmark's own ``label_depth`` (occlusion check, colour filter) and scores poses against exact
ground truth. This module renders the forests of a refinement and builds its pair sets:

* ``train``: every seed of ``train_seeds`` x every preset (Easy and Hard levels);
* ``val``: ``val_seed`` (selects best.pt; never evaluated on);
* ``heldout``: ``heldout_seed`` (the evaluation; another forest than training and validation).

Each seed renders into its own environment ``<env_prefix><seed>`` under ``root``, so the pair
groups (``synth_s3/Hard/P000``) name the forest, the level and the trajectory, and the split of
a frame can be read from its name. Rendering and building resume: a trajectory or pair set that
is already there is kept (built from the same arguments, it would be identical: the renderer is
deterministic for its arguments).
"""

from __future__ import annotations

import logging
from pathlib import Path

from forestbench.core.errors import ConfigError
from forestbench.core.registry import merge_config

from .pairset import PairSet
from .synthetic import PRESETS, generate
from .tartanair import build_tartanair_pairset

logger = logging.getLogger(__name__)

default_conf = {
    "train_seeds": [10, 11, 12],  # renderer seeds of the training forests
    "val_seed": 20,  # renderer seed of the validation forest (best.pt selection)
    "heldout_seed": 30,  # renderer seed of the held-out forest (evaluation only)
    "presets": ["easy", "hard"],  # synthetic presets (docs/synthetic.md): Easy and Hard levels
    "sequences": 1,  # trajectories per seed and preset
    "frames": 16,  # frames per trajectory
    "val_frames": 0,  # frames per validation trajectory; 0 = frames
    "heldout_frames": 0,  # frames per held-out trajectory; 0 = frames
    "width": 640,  # image size (TartanAir's 640 x 480)
    "height": 480,
    "stride": 1,  # pairs (i, i + stride) ...
    "max_gap": 3,  # ... and every multiple of stride up to this gap
    "heldout_max_gap": 0,  # max_gap of the held-out split; 0 = max_gap
    "env_prefix": "synth_s",  # environment folder of seed S: <env_prefix>S
}

SPLITS = ("train", "val", "heldout")


def load_conf(conf: dict | None) -> dict:
    """default_conf <- conf (unknown keys: ConfigError); checks that the three splits share no forest."""
    c = merge_config(default_conf, conf or {}, "pose_pairs")
    train = [int(s) for s in c["train_seeds"]]
    if not train:
        raise ConfigError("pose_pairs.train_seeds: give at least one training seed")
    for key in ("val_seed", "heldout_seed"):
        if int(c[key]) in train:
            raise ConfigError(
                f"pose_pairs.{key} = {c[key]} is also a training seed {train}: held-out and "
                f"validation forests must be other forests than the training ones"
            )
    if int(c["val_seed"]) == int(c["heldout_seed"]):
        raise ConfigError(
            f"pose_pairs.val_seed and heldout_seed are both {c['val_seed']}: best.pt would be "
            f"chosen on the evaluation forest"
        )
    if not c["presets"]:
        raise ConfigError("pose_pairs.presets: give at least one preset ('easy', 'hard')")
    return c


def seeds_of(conf: dict, split: str) -> list[int]:
    """Renderer seeds of one split."""
    if split == "train":
        return [int(s) for s in conf["train_seeds"]]
    if split in ("val", "heldout"):
        return [int(conf[f"{split}_seed"])]
    raise ConfigError(f"pose pair split must be one of {SPLITS}, got {split!r}")


def render(root: str | Path, conf: dict, split: str, progress: bool = False) -> list[Path]:
    """Render (or keep) the trajectories of ``split`` under ``root``; their folders."""
    root = Path(root)
    frames = int(conf.get(f"{split}_frames", 0) or 0) or int(conf["frames"])
    out = []
    for seed in seeds_of(conf, split):
        env = f"{conf['env_prefix']}{seed}"
        for preset in conf["presets"]:
            if preset not in PRESETS:
                raise ConfigError(
                    f"pose_pairs.presets: unknown preset {preset!r}; expected one of {sorted(PRESETS)}"
                )
            level_dir = root / env / PRESETS[preset]["level"]
            targets = [level_dir / f"P{k:03d}" for k in range(int(conf["sequences"]))]
            if all(t.is_dir() for t in targets):
                out += targets
                continue
            logger.info("rendering %s %s (seed %d, %d x %d frames)", env, preset, seed, len(targets), frames)
            out += generate(
                root,
                sequences=int(conf["sequences"]),
                frames=frames,
                seed=seed,
                preset=preset,
                width=int(conf["width"]),
                height=int(conf["height"]),
                env=env,
                overwrite=True,
                progress=progress,
            )
    return out


def build(root: str | Path, out: str | Path, conf: dict, split: str, progress: bool = False) -> Path:
    """The pair set of ``split`` (rendered first if needed) at ``out``; an existing file is kept."""
    out = Path(out)
    render(root, conf, split, progress)
    if out.exists():
        return out
    scenes = [f"{conf['env_prefix']}{s}" for s in seeds_of(conf, split)]
    max_gap = (
        int(conf["heldout_max_gap"])
        if split == "heldout" and int(conf["heldout_max_gap"])
        else int(conf["max_gap"])
    )
    # the pair-set writer is atomic (cache.atomic_path): a killed build leaves no file at out
    build_tartanair_pairset(
        root, out, scenes=scenes, stride=int(conf["stride"]), max_gap=max_gap or None, progress=progress
    )
    return out


def build_all(work: str | Path, conf: dict | None = None, progress: bool = False) -> dict[str, Path]:
    """{split: pair-set path} of the three splits under ``work`` (frames in ``work/frames``)."""
    c = load_conf(conf)
    work = Path(work)
    paths = {s: build(work / "frames", work / f"pose_{s}.h5", c, s, progress) for s in SPLITS}
    check_disjoint(paths)
    return paths


def check_disjoint(paths: dict[str, Path]) -> None:
    """ConfigError if two splits' pair sets share a trajectory (a frame the training saw)."""
    groups = {}
    for split, path in paths.items():
        ps = PairSet.open(path)
        try:
            groups[split] = set(ps.groups)
        finally:
            ps.close()
    names = list(groups)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            shared = groups[a] & groups[b]
            if shared:
                raise ConfigError(
                    f"pair sets {paths[a]} ({a}) and {paths[b]} ({b}) share trajectories "
                    f"{sorted(shared)[:3]}: held-out frames must never be seen in training"
                )
