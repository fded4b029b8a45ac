"""Refining a pretrained matcher (the official ALIKED LightGlue) on depth-supervised forest pairs.

The paper's stage 2: fine-tune the official weights on pose pairs with the benchmark's labels
(``forestbench.train.pose_pairs``, ``glue_data.DepthFeatureData``), guarding against forgetting
the way fine-tuning work does. A run is step-based (a few hundred steps is the CPU budget) and
uses ForestGlue training's model, forward, loss, validation and checkpoint code
(``forestglue.py``); what it adds are the anti-forgetting choices of ``[refine]``:

* a linear learning-rate warm-up (``warmup_steps``) into the low ``train.lr``;
* ``train_layers``: only the last transformer layers (and their assignment / confidence heads)
  train; the frozen early layers keep the official weights, and since their outputs do not change
  they are computed once per pair (in memory), so a step costs only the trained layers;
  ``train.frozen_prefixes`` freezes further parameters by name;
* ``l2_init``: the L2-SP penalty ``l2_init * sum ||theta - theta_0||^2`` over the trained
  parameters pulls them towards the official weights;
* ``mix_homography``: this share of every batch is homography pairs of the training frames (the
  official model's own kind of supervision), the rest depth pairs. ``mix_homography = 1`` is the
  optional stage 1 (homography refinement), whose best.pt a stage-2 run starts from with
  ``train.init = "checkpoint"``.

Batch ``s`` depends only on ``(train.seed, s)``, so a run stopped and resumed (``resume.pt``
after every ``save_every`` steps) is bit-identical to one that never stopped. ``train.time_limit_s``
counts the optimiser steps only: extraction (features are cached before the first step),
validation and checkpoint writes are outside it. Files in ``out``: ``best.pt`` / ``last.pt``
(ForestGlue checkpoints; ``train`` records the initial weights with their sha256, the pair sets
with their config hashes and trajectories, and the recipe), ``resume.pt``, ``curves.csv``,
``train.log``.
"""

from __future__ import annotations

import copy
import logging
import time
from pathlib import Path

import numpy as np

from forestbench.cache import config_hash
from forestbench.errors import CacheExistsError, ConfigError, InputError
from forestbench.registry import merge_config

from . import forestglue as fg

logger = logging.getLogger(__name__)

RESUME_FORMAT = "forestglue_refine_resume"

default_conf = {
    "steps": 300,  # optimiser steps (train.time_limit_s may stop the run earlier)
    "warmup_steps": 30,  # linear lr warm-up: step s uses lr * min(1, (s + 1) / warmup_steps); 0 = none
    "train_layers": 3,  # LightGlue: train only the last this many transformer layers (and their heads); the
    # frozen layers' outputs are computed once per pair and cached in memory, so a step runs only the
    # trained layers (the CPU budget); 0 = train every layer (train.frozen_prefixes still applies)
    "l2_init": 0.0,  # weight of sum ||theta - theta_0||^2 over trained parameters (L2-SP); 0 = off
    "mix_homography": 0.0,  # share of every batch drawn from homography pairs of the training frames
    "n_homography": 256,  # fixed homography pairs (cached once) that mixing draws from
    "val_every": 50,  # validate on data.val_pairset before the first step, every this many steps and after
    # the last (0: only after the last)
    "save_every": 50,  # write last.pt / resume.pt / curves every this many steps (and after the last)
}

#: [refine] keys that may change between a run and its resume (they do not change what a step does).
RESUMABLE_KEYS = ("steps", "val_every", "save_every")


# -- config -------------------------------------------------------------------------------------
def load_config(path: str | Path | None, overrides: dict | None = None) -> dict:
    """ForestGlue training config (``forestglue.load_config``) plus the ``[refine]`` table."""
    import tomllib

    file_conf = {}
    if path:
        try:
            file_conf = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise InputError("config file not found", path=path) from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"invalid TOML: {exc}", path=path) from None
    overrides = copy.deepcopy(overrides or {})
    refine = merge_config(default_conf, file_conf.pop("refine", {}), f"config {path} [refine]")
    refine = merge_config(refine, overrides.pop("refine", {}), "--set refine")
    conf = fg.load_config(None, merge_config_loose(file_conf, overrides))
    if conf["data"]["kind"] != "depth" and float(refine["mix_homography"]) < 1.0:
        raise ConfigError("refinement trains on depth pairs: data.kind must be 'depth' (data.pairset), or "
                          "refine.mix_homography = 1 for a homography-only stage 1")
    if not 0.0 <= float(refine["mix_homography"]) <= 1.0:
        raise ConfigError(f"refine.mix_homography must be in [0, 1], got {refine['mix_homography']}")
    for key in ("steps", "warmup_steps", "n_homography", "val_every", "save_every"):
        if int(refine[key]) < 0:
            raise ConfigError(f"refine.{key} must be >= 0, got {refine[key]}")
    if float(refine["l2_init"]) < 0:
        raise ConfigError(f"refine.l2_init must be >= 0, got {refine['l2_init']}")
    conf["refine"] = refine
    return conf


def merge_config_loose(base: dict, over: dict) -> dict:
    """Nested dict merge without key checks (forestglue.load_config checks every key afterwards)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = merge_config_loose(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def lr_at_step(conf: dict, step: int) -> float:
    """Learning rate of 0-based optimiser step ``step``: linear warm-up, then train.lr."""
    w = int(conf["refine"]["warmup_steps"])
    scale = min(1.0, (int(step) + 1) / w) if w > 0 else 1.0
    return float(conf["train"]["lr"]) * scale


def run_hash(conf: dict) -> str:
    """Hash of what determines the steps (resume refuses another)."""
    c = fg._config_for_hash(conf)
    c["refine"] = {k: v for k, v in conf["refine"].items() if k not in RESUMABLE_KEYS}
    return config_hash(c)


# -- data ---------------------------------------------------------------------------------------
def build_data(conf: dict, extractor, out: Path) -> dict:
    """{"depth": training pairs or None, "homography": mixing pairs or None, "val": pose validation or None}."""
    from .glue_data import DepthFeatureData, HomographyFeatureData
    from .homography import HomographyPairs, list_images

    d, r = conf["data"], conf["refine"]
    cache_dir = Path(d["cache_dir"]) if d["cache_dir"] else out / "cache"
    depth = None
    if float(r["mix_homography"]) < 1.0:
        if not d["pairset"]:
            raise ConfigError("refinement needs data.pairset (a pair set with depth, e.g. forestbench.train."
                              "pose_pairs.build_all)")
        depth = DepthFeatureData(d["pairset"], extractor, cache_dir=cache_dir, label_conf=d["labels"],
                                 max_pairs=int(d["max_pairs"]))
    homog = None
    if float(r["mix_homography"]) > 0.0:
        images = list_images(d["images"]) if d["images"] else _pairset_images(d["pairset"])
        pairs = HomographyPairs(images, d["homography"], seed=int(conf["train"]["seed"]),
                                augment_conf=d["augment"], length=int(r["n_homography"]))
        homog = HomographyFeatureData(pairs, extractor, fixed=True, cache_dir=cache_dir,
                                      pos_th_px=float(d["pos_th_px"]), neg_th_px=float(d["neg_th_px"]))
    val = None
    if d["val_pairset"]:
        val = DepthFeatureData(d["val_pairset"], extractor, cache_dir=cache_dir, label_conf=d["labels"],
                               max_pairs=int(d["max_val_pairs"]))
    else:
        logger.warning("no data.val_pairset: no validation, best.pt = last.pt")
    return {"depth": depth, "homography": homog, "val": val}


def _pairset_images(pairset) -> list[Path]:
    """The image files of a pair set's frames (the homography pairs come from the training frames)."""
    from forestbench.loaders import PairSet

    if not pairset:
        raise ConfigError("refine.mix_homography > 0 needs data.images or data.pairset (its frames)")
    ps = PairSet.open(pairset)
    try:
        return [ps.image_path(i) for i in range(len(ps.frame_paths))]
    finally:
        ps.close()


def batch_indices(conf: dict, step: int, data: dict) -> list[tuple[str, int]]:
    """[(source, item index)] of batch ``step``: a function of (train.seed, step) only."""
    B = int(conf["train"]["batch_size"])
    rng = np.random.default_rng([int(conf["train"]["seed"]), int(step), 7])
    n_h = int(round(B * float(conf["refine"]["mix_homography"])))
    out = []
    for source, n in (("homography", n_h), ("depth", B - n_h)):
        if n:
            size = len(data[source])
            out += [(source, int(i)) for i in rng.choice(size, n, replace=n > size)]
    return out


def data_record(conf: dict, data: dict) -> dict:
    """What the run trained on, for the checkpoints (pair sets by path, config hash and trajectories)."""
    rec = {"mix_homography": float(conf["refine"]["mix_homography"])}
    for key in ("depth", "val"):
        d = data[key]
        if d is not None:
            rec[key] = {"pairset": str(Path(d.path).resolve()), "config_hash": getattr(d.ps, "config_hash", None),
                        "n_pairs": len(d), "trajectories": list(d.ps.groups)}
    if data["homography"] is not None:
        h = data["homography"]
        rec["homography"] = {"n_pairs": len(h), "n_images": len(h.pairs.images), "conf": h.pairs.conf}
    return rec


# -- training -----------------------------------------------------------------------------------
def fit(conf: dict, out: str | Path, *, resume: bool = False, overwrite: bool = False) -> dict:
    """Run (or continue) a refinement; {"best", "last", "curves", "best_value", "steps", "train_time_s"}."""
    import pandas as pd
    import torch

    from .glue_data import FrozenExtractor

    out = Path(out)
    resume_path = out / "resume.pt"
    if resume_path.exists() and not resume and not overwrite:
        raise CacheExistsError(f"{out} already holds a refinement run (resume.pt); pass --resume to continue "
                               f"it or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    handler = fg._setup_logging(out)
    try:
        t = conf["train"]
        if int(t["num_threads"]) > 0:
            torch.set_num_threads(int(t["num_threads"]))
        device = str(t["device"])
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError("train.device is cuda but no CUDA device is available")
        torch.manual_seed(int(t["seed"]))
        weights_dir = t["weights_dir"] or None
        extractor = FrameMemo(FrozenExtractor(conf["extractor"], weights_dir=weights_dir, device=device))
        model, matcher_conf = fg.build_matcher(conf, extractor.descriptor_dim, device)
        provenance = _provenance(fg.init_matcher(model, conf, extractor, weights_dir), conf, weights_dir)
        n_frozen = frozen_layers(model, conf)
        fg.freeze_parameters(model, list(t["frozen_prefixes"]) + prefix_parameter_names(model, n_frozen))
        model.train()
        trained = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
        theta0 = {n: p.detach().clone() for n, p in trained}
        opt = torch.optim.Adam([p for _, p in trained], lr=lr_at_step(conf, 0))
        h = run_hash(conf)
        step, rows, best, train_s = 0, [], None, 0.0
        if resume and resume_path.exists():
            step, rows, best, train_s = _load_resume(resume_path, h, model, opt, theta0, device)
        data = build_data(conf, extractor, out)
        for what, d in data.items():  # extraction happens here, before the training clock starts
            fg._prepare(d, what, bool(t["progress"]))
        record = {"init": provenance, "data": data_record(conf, data), "recipe": fg._json_safe(conf["refine"])}
        logger.info("refine %s from %s: %s depth pairs, %s homography pairs, mix %.2f, lr %g (warm-up %d), "
                    "l2_init %g, frozen %s", t["name"], provenance["init"],
                    len(data["depth"]) if data["depth"] else 0, len(data["homography"]) if data["homography"]
                    else 0, float(conf["refine"]["mix_homography"]), float(t["lr"]),
                    int(conf["refine"]["warmup_steps"]), float(conf["refine"]["l2_init"]), t["frozen_prefixes"])
        state = _State(conf, model, opt, extractor, matcher_conf, theta0, data, record, h, out)
        state.n_frozen = n_frozen
        if n_frozen:  # the frozen layers' outputs, before the training clock starts
            from tqdm import tqdm

            keys = [(src, i) for src in ("depth", "homography") if data[src] is not None for i in range(len(data[src]))]
            for src, i in tqdm(keys, desc=f"frozen layers 0-{n_frozen - 1}", disable=not t["progress"], leave=False):
                state.hidden(src, i)
        n_steps, limit = int(conf["refine"]["steps"]), float(t["time_limit_s"])
        sums, n_in_row = np.zeros(3), 0
        if step == 0 and data["val"] is not None and int(conf["refine"]["val_every"]) > 0:
            # the initial (official) model on the validation forest: the row every later one is compared with
            row = {"step": 0, "lr": 0.0, "train_s": 0.0, "train_total": float("nan"), "train_main": float("nan"),
                   "train_l2": 0.0, "drift": 0.0, **fg.validate(model, data["val"], conf, device, pose=True)}
            rows.append({k: v if isinstance(v, int) else float(v) for k, v in row.items()})
        while step < n_steps and not (limit > 0 and train_s >= limit):
            t0 = time.perf_counter()
            losses = _train_step(state, step)
            train_s += time.perf_counter() - t0
            sums += losses
            n_in_row += 1
            step += 1
            last = step >= n_steps or (limit > 0 and train_s >= limit)
            if last or _every(step, conf["refine"]["val_every"]) or _every(step, conf["refine"]["save_every"]):
                row = {"step": step, "lr": lr_at_step(conf, step - 1), "train_s": train_s,
                       **dict(zip(("train_total", "train_main", "train_l2"), sums / n_in_row)),
                       "drift": weight_drift(model, theta0)}
                sums, n_in_row = np.zeros(3), 0
                if data["val"] is not None and (last or _every(step, conf["refine"]["val_every"])):
                    row.update(fg.validate(model, data["val"], conf, device, pose=True))
                rows.append({k: v if isinstance(v, int) else float(v) for k, v in row.items()})  # plain (resume.pt)
                best = _save(state, rows, best, train_s, step)
        if limit > 0 and train_s >= limit:
            logger.info("time limit %.0f s of training reached after step %d", limit, step)
        for d in data.values():
            if d is not None and getattr(d, "cache", None) is not None:
                d.cache.close()
        return {"best": out / "best.pt", "last": out / "last.pt", "curves": pd.DataFrame(rows), "best_value": best,
                "steps": step, "train_time_s": train_s, "out": out}
    finally:
        logging.getLogger("forestbench").removeHandler(handler)
        handler.close()


class FrameMemo:
    """A frozen extractor that extracts each named frame once (a frame is in several pairs)."""

    def __init__(self, extractor):
        self.extractor, self._memo = extractor, {}

    def __getattr__(self, name):
        return getattr(self.extractor, name)

    def __call__(self, view):
        if not view.name:
            return self.extractor(view)
        if view.name not in self._memo:
            self._memo[view.name] = self.extractor(view)
        return self._memo[view.name]


def weight_drift(model, theta0: dict) -> float:
    """||theta - theta_0|| / ||theta_0|| over the trained parameters (how far the refinement moved)."""
    import torch

    with torch.no_grad():
        num = sum(float(((p - theta0[n]) ** 2).sum()) for n, p in model.named_parameters() if n in theta0)
        den = sum(float((theta0[n] ** 2).sum()) for n in theta0)
    return (num / den) ** 0.5 if den > 0 else 0.0


def _every(step: int, n) -> bool:
    return int(n) > 0 and step % int(n) == 0


def _provenance(init: str, conf: dict, weights_dir) -> dict:
    """The initial matcher (with its file's sha256) and the frozen extractor's weights."""
    from forestbench.cache import file_digest

    rec = {"init": init}
    if init.startswith("official:"):
        path, _ = fg.official_matcher_state(conf, weights_dir)
        rec["init_sha256"] = file_digest(path)
    elif init.startswith("checkpoint:"):
        rec["init_sha256"] = file_digest(init.split(":", 1)[1])
    return rec


class _State:
    def __init__(self, conf, model, opt, extractor, matcher_conf, theta0, data, record, run_hash, out):
        self.conf, self.model, self.opt, self.extractor = conf, model, opt, extractor
        self.matcher_conf, self.theta0, self.data, self.record = matcher_conf, theta0, data, record
        self.run_hash, self.out = run_hash, out
        self.n_frozen = 0
        self._hidden = {}

    def hidden(self, source: str, i: int):
        """The frozen layers' output of item ``i`` of ``source`` (computed on first use, then kept)."""
        key = (source, i)
        if key not in self._hidden:
            self._hidden[key] = prefix_forward(self.model, self.data[source].get(i), self.n_frozen,
                                               str(self.conf["train"]["device"]))
        return self._hidden[key]


# -- frozen early layers ------------------------------------------------------------------------
def frozen_layers(model, conf: dict) -> int:
    """How many leading transformer layers refine.train_layers freezes (0: none)."""
    k = int(conf["refine"]["train_layers"])
    if k == 0:
        return 0
    if conf["train"]["matcher"] != "lightglue":
        raise ConfigError("refine.train_layers applies to LightGlue; set it to 0 for SuperGlue")
    n = len(model.transformers)
    if not 0 < k <= n:
        raise ConfigError(f"refine.train_layers must be in 1..{n} (the matcher's layers) or 0, got {k}")
    return n - k


def prefix_parameter_names(model, n_frozen: int) -> list[str]:
    """Parameter-name prefixes of the input projection, positional encoding and first ``n_frozen`` layers."""
    if not n_frozen:
        return []
    tops = {name.split(".")[0] for name, _ in model.named_parameters()}
    names = [p for p in ("input_proj", "posenc") if p in tops]
    for i in range(n_frozen):
        names += [f"transformers.{i}", f"log_assignment.{i}"]
        if i < len(model.token_confidence):
            names.append(f"token_confidence.{i}")
    return names


def _encodings(model, kpts0, kpts1, size0, size1):
    from kornia.feature.lightglue import normalize_keypoints

    dt = model.posenc.Wr.weight.dtype
    return (model.posenc(normalize_keypoints(kpts0, size0).to(dt)),
            model.posenc(normalize_keypoints(kpts1, size1).to(dt)))


def prefix_forward(model, item: dict, n_frozen: int, device: str) -> tuple:
    """(hidden0 (N0, D), hidden1 (N1, D)) float32 tensors: one pair through the first n_frozen layers."""
    import torch

    from .glue_data import collate

    with torch.no_grad():
        b = collate([_pose_free_copy(item)], device)
        enc0, enc1 = _encodings(model, b["kpts0"], b["kpts1"], b["size0"], b["size1"])
        d0, d1 = model.input_proj(b["desc0"].contiguous()), model.input_proj(b["desc1"].contiguous())
        for layer in list(model.transformers)[:n_frozen]:
            d0, d1 = layer(d0, d1, enc0, enc1)
    return d0[0].detach().clone(), d1[0].detach().clone()


def suffix_forward(model, batch: dict, hidden: list, n_frozen: int) -> dict:
    """The trained layers on cached hidden states: as ``lightglue_train.train_forward`` from layer n_frozen.

    Returns {"log_assignment": [one per trained layer], "tokens": [one per trained layer but the last]}.
    """
    import torch

    from .lightglue_train import masked_log_assignment

    mask0, mask1 = batch["mask0"], batch["mask1"]
    B, M, N = mask0.shape[0], mask0.shape[1], mask1.shape[1]
    D = hidden[0][0].shape[-1]
    d0 = torch.zeros((B, M, D), dtype=hidden[0][0].dtype, device=mask0.device)
    d1 = torch.zeros((B, N, D), dtype=hidden[0][0].dtype, device=mask0.device)
    for b, (h0, h1) in enumerate(hidden):
        d0[b, :len(h0)], d1[b, :len(h1)] = h0, h1
    if bool(mask0.all()) and bool(mask1.all()):
        mask0 = mask1 = None
    with torch.no_grad():
        enc0, enc1 = _encodings(model, batch["kpts0"], batch["kpts1"], batch["size0"], batch["size1"])
    am0 = None if mask0 is None else mask0[:, None, :, None]
    am1 = None if mask1 is None else mask1[:, None, :, None]
    las, tokens, n = [], [], len(model.transformers)
    for i in range(n_frozen, n):
        d0, d1 = model.transformers[i](d0, d1, enc0, enc1, mask0=am0, mask1=am1)
        las.append(masked_log_assignment(model.log_assignment[i], d0, d1, mask0, mask1))
        if i < n - 1:
            tokens.append(model.token_confidence[i](d0, d1))
    return {"log_assignment": las, "tokens": tokens}


def _train_step(s: _State, step: int) -> np.ndarray:
    """One optimiser step; (total, main, l2) losses as floats."""
    import torch

    from .glue_data import collate

    conf = s.conf
    keys = batch_indices(conf, step, s.data)
    items = [s.data[src].get(i) for src, i in keys]
    for g in s.opt.param_groups:
        g["lr"] = lr_at_step(conf, step)
    device = str(conf["train"]["device"])
    batch = collate([_pose_free_copy(it) for it in items], device)
    if s.n_frozen:
        hidden = [s.hidden(src, i) for src, i in keys]
        out = suffix_forward(s.model, batch, hidden, s.n_frozen)
    else:
        out = fg.forward(s.model, batch, conf)
    losses = fg.compute_loss(out, batch, conf)
    total, l2 = losses["total"], torch.zeros(())
    lam = float(conf["refine"]["l2_init"])
    if lam > 0:
        l2 = sum(((p - s.theta0[n]) ** 2).sum() for n, p in s.model.named_parameters() if n in s.theta0)
        total = total + lam * l2
    s.opt.zero_grad(set_to_none=True)
    total.backward()
    if float(conf["train"]["grad_clip"]) > 0:
        torch.nn.utils.clip_grad_norm_(s.model.parameters(), float(conf["train"]["grad_clip"]))
    s.opt.step()
    return np.array([float(total.detach()), float(losses["main"].detach()), float(l2.detach())])


def _pose_free_copy(item: dict) -> dict:
    """The item with only the keys ``collate`` reads (homography items carry an extra H_0to1)."""
    return {k: v for k, v in item.items() if k != "H_0to1"}


def _save(s: _State, rows: list, best, train_s: float, step: int):
    """last.pt, best.pt (by train.best_metric when validated), curves.csv and resume.pt; the best value."""
    import pandas as pd
    import torch

    t, row = s.conf["train"], rows[-1]
    info = {"name": t["name"], "config": fg._json_safe(s.conf), "run_hash": s.run_hash, **s.record,
            "init": s.record["init"]["init"], "init_record": s.record["init"], "step": step,
            "train_time_s": train_s, "extractor_hash": s.extractor.hash, "metrics": fg._json_safe(row)}
    fg.save_checkpoint(s.out / "last.pt", s.model, s.extractor, t["matcher"], s.matcher_conf, info)
    value = row.get(t["best_metric"])
    if s.data["val"] is None:
        fg.save_checkpoint(s.out / "best.pt", s.model, s.extractor, t["matcher"], s.matcher_conf, info)
    elif value is not None:
        sign = 1.0 if t["best_mode"] == "min" else -1.0
        if best is None or (np.isfinite(value) and (not np.isfinite(best) or sign * value < sign * best)):
            best = float(value)
            fg.save_checkpoint(s.out / "best.pt", s.model, s.extractor, t["matcher"], s.matcher_conf, info)
    pd.DataFrame(rows).to_csv(s.out / "curves.csv", index=False)
    tmp = s.out / "resume.pt.tmp"
    torch.save({"format": RESUME_FORMAT, "run_hash": s.run_hash, "step": step, "rows": rows, "best": best,
                "train_s": train_s, "model": s.model.state_dict(), "optimizer": s.opt.state_dict(),
                "theta0": s.theta0}, tmp)
    tmp.replace(s.out / "resume.pt")
    return best


def _load_resume(path: Path, h: str, model, opt, theta0: dict, device: str):
    from forestbench.baselines.weights import safe_torch_load

    st = safe_torch_load(path, map_location=device)
    if st.get("format") != RESUME_FORMAT:
        raise InputError(f"not a refinement resume file (key 'format' != {RESUME_FORMAT!r})", path=path)
    if st["run_hash"] != h:
        raise ConfigError(f"{path}: made by another config (hash {st['run_hash']} != {h}); resume with the same "
                          f"config (only refine.{', refine.'.join(RESUMABLE_KEYS)}, train.time_limit_s, "
                          f"device and threads may change) or choose another --out")
    model.load_state_dict(st["model"])
    opt.load_state_dict(st["optimizer"])
    theta0.update(st["theta0"])
    logger.info("resumed %s at step %d", path.parent, int(st["step"]))
    return int(st["step"]), list(st["rows"]), st["best"], float(st["train_s"])
