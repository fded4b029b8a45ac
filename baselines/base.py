"""The interface every baseline implements.

A sparse baseline implements ``extract(view) -> Features`` and ``match(f0, f1) -> Matches``;
a dense one (LoFTR) implements ``match_pair(view0, view1) -> Matches``. The runner calls
``extract`` once per frame and ``match`` once per pair, so features are never
recomputed. ``match_images`` is the convenience entry point for users.
"""

from __future__ import annotations

import re
from typing import ClassVar

import numpy as np

from forestbench.core.errors import ConfigError
from forestbench.core.memory import tune_allocator
from forestbench.core.registry import merge_config
from forestbench.core.types import Features, Matches, View

from .weights import WeightSpec, find_weight

#: Keys every baseline accepts, on top of its own default_conf.
COMMON_CONF = {
    "max_keypoints": 2048,  # keypoint budget; dense matchers keep the top-K matches by confidence
    "device": "cpu",  # "cpu" or "cuda[:N]"
    # weights folder (must exist); None -> $FORESTBENCH_WEIGHTS or the user cache; then the package
    "weights_dir": None,
}


def check_common_conf(conf: dict, what: str) -> None:
    """ConfigError unless a merged config's COMMON_CONF values can run here: ``max_keypoints`` an
    integer >= 1, ``device`` "cpu" or "cuda[:N]" with a CUDA build of torch that sees GPU N. The
    runner calls it while planning (before any cache file exists) and every baseline when built."""
    n = conf.get("max_keypoints")
    if n is not None and (isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1):
        raise ConfigError(f"{what}: max_keypoints must be an integer >= 1, got {n!r}")
    check_device(str(conf.get("device", "cpu")), what)


def check_device(device: str, what: str) -> None:
    """ConfigError unless ``device`` is "cpu", or "cuda[:N]" and this torch has CUDA and GPU N."""
    if device == "cpu":
        return
    found = re.fullmatch(r"cuda(?::(\d+))?", device)
    if found is None:
        raise ConfigError(f"{what}: device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    import torch  # deferred: only a CUDA device needs torch to be checked; planning a CPU run loads none

    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ConfigError(
            f"{what}: device {device!r} asked, but torch {torch.__version__} ({build}) sees no CUDA GPU; "
            f'use --device cpu (or device = "cpu"), or install a CUDA build of torch on a GPU machine'
        )
    index = int(found.group(1) or 0)
    if index >= torch.cuda.device_count():
        raise ConfigError(
            f"{what}: device {device!r} asked, but torch sees {torch.cuda.device_count()} GPU(s) "
            f"(cuda:0..cuda:{torch.cuda.device_count() - 1})"
        )


class Baseline:
    """A matcher (or VO method) as forestbench runs it; subclass it to benchmark your own
    (docs/your_matcher.md). The class attributes are the baseline's facts: `forestbench baselines`
    lists them, runs.parquet records them, and there is no other table of them."""

    #: Registered name ("sift-nn"); a class named by ``module:Class`` or an entry point may leave it
    #: empty (its rows carry the name it was given).
    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""  # one line for `forestbench baselines`
    kind: ClassVar[str] = "sparse"  # "sparse" | "dense" | "vo"
    default_conf: ClassVar[dict] = {}
    #: Every published weight file the baseline can load, under any config (``required_weights``
    #: says which ones a config loads); each WeightSpec carries its licence, URL and sha256.
    weights: ClassVar[tuple[WeightSpec, ...]] = ()
    licence: ClassVar[str] = ""  # of the method's code/weights as used here
    needs_gpu: ClassVar[bool] = False  # True when CPU runs are impractical (still allowed)
    #: Inputs a view must carry beyond the RGB image: subset of {"depth", "image_right"}.
    requires: ClassVar[frozenset] = frozenset()
    #: Sparse baselines whose features come from a named extractor: its name ("aliked", "sift", ...),
    #: the image it reads ("rgb" or "gray") and the keys of the conf it reads besides max_keypoints
    #: and device; every other key configures the matcher. Two configs with the same
    #: ``extractor_config`` must give the same features (the runner shares them; a test checks it).
    extractor: ClassVar[str] = ""
    extractor_input: ClassVar[str] = ""
    extractor_keys: ClassVar[tuple[str, ...]] = ()
    #: keys of ``default_conf`` that also take null although their default is not (null: off)
    nullable_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, **conf):
        what = self.name or f"{type(self).__module__}:{type(self).__qualname__}"
        self.conf = merge_config(
            {**COMMON_CONF, **self.default_conf}, conf, f"baseline {what!r}", self.nullable_keys
        )
        check_common_conf(self.conf, f"baseline {what!r}")
        self.device = str(self.conf["device"])
        tune_allocator()  # every model, in any process (library calls, Ray workers): core/memory.py
        self._setup()

    @classmethod
    def required_weights(cls, conf: dict) -> tuple[WeightSpec, ...]:
        """The weight files a merged config loads (every file of ``weights`` unless a subclass knows
        better: a variant key, a checkpoint path). A missing one stops a run at planning."""
        return tuple(cls.weights)

    @classmethod
    def missing_inputs(cls, conf: dict) -> str:
        """What a merged config lacks that no published file provides (a trained checkpoint, a
        choice the defaults leave open): "" when nothing. `forestbench baselines` shows it and does
        not call such a baseline ready."""
        return ""

    @classmethod
    def extractor_config(cls, conf: dict) -> dict | None:
        """What decides the features of a merged config (its weight files apart); None when the
        baseline names no extractor (dense matchers, or features that only this baseline makes)."""
        if cls.kind != "sparse" or not cls.extractor:
            return None
        keys = ("max_keypoints", "device", *cls.extractor_keys)
        return {"extractor": cls.extractor, "input": cls.extractor_input, **{k: conf[k] for k in keys}}

    @classmethod
    def extractor_weights(cls, conf: dict) -> tuple[WeightSpec, ...]:
        """The weight files the extractor of a merged config loads (a subset of the baseline's)."""
        return ()

    @classmethod
    def check_pairs(cls, conf: dict, pairset, pair_indices) -> None:
        """Look at a planned run's pairs before any work (e.g. which pairs result files lack);
        raise a ForestbenchError to refuse the run. Nothing by default."""

    # -- to implement -------------------------------------------------------------------------
    def _setup(self) -> None:
        """Build models and load weights (from local files only)."""

    def extract(self, view: View) -> Features:
        raise NotImplementedError(f"{self.name} is a {self.kind} baseline and has no extract()")

    def match(self, f0: Features, f1: Features) -> Matches:
        raise NotImplementedError(f"{self.name} is a {self.kind} baseline and has no match()")

    def match_pair(self, view0: View, view1: View) -> Matches:
        """Dense matchers override this; sparse ones extract then match."""
        return self.match(self.extract(view0), self.extract(view1))

    # -- shared -------------------------------------------------------------------------------
    def weight_path(self, spec: WeightSpec):
        return find_weight(spec, self.conf["weights_dir"])

    def reported_ms(self, call: str, measured_ms: float) -> float:
        """The time the tables record for one ``call`` ("extract", "match", "match_pair"): the one
        the runner measured. A baseline replaying results computed elsewhere reports theirs (NaN:
        unknown)."""
        return measured_ms

    def synchronize(self) -> None:
        """Wait for queued device work, so timings are honest."""
        if self.device.startswith("cuda"):
            import torch

            torch.cuda.synchronize()

    def match_images(
        self,
        image0: np.ndarray,
        image1: np.ndarray,
        *,
        depth0=None,
        depth1=None,
        image_right0=None,
        image_right1=None,
        K0=None,
        K1=None,
    ) -> Matches:
        v0 = View(image=image0, K=K0, depth=depth0, image_right=image_right0)
        v1 = View(image=image1, K=K1, depth=depth1, image_right=image_right1)
        return self.match_pair(v0, v1)

    @classmethod
    def default_config(cls) -> dict:
        """The merged default config (the common keys and ``default_conf``)."""
        return merge_config({**COMMON_CONF, **cls.default_conf}, {}, f"baseline {cls.name!r}")

    @classmethod
    def describe(cls) -> dict:
        return {
            "name": cls.name,
            "summary": cls.summary,
            "kind": cls.kind,
            "licence": cls.licence,
            "needs_gpu": cls.needs_gpu,
            "requires": sorted(cls.requires),
            "weights": [w.filename for w in cls.weights],
        }


def image_to_tensor(image: np.ndarray, device: str = "cpu", gray: bool = False):
    """(H, W, 3) uint8 RGB -> (1, C, H, W) float32 tensor in [0, 1]; C = 1 (ITU-R 601 luma) if ``gray``."""
    import torch

    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {img.shape}")
    x = torch.from_numpy(np.ascontiguousarray(img)).to(device=device, dtype=torch.float32) / 255.0
    x = x.permute(2, 0, 1)[None]
    if gray:
        w = torch.tensor([0.299, 0.587, 0.114], device=x.device).view(1, 3, 1, 1)
        x = (x * w).sum(1, keepdim=True)
    return x


def image_size_wh(image: np.ndarray) -> tuple[int, int]:
    h, w = np.asarray(image).shape[:2]
    return int(w), int(h)
