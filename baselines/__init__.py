"""The baseline registry: every matcher and VO method behind one interface.

Entries are lazy (``module:Class``): listing baselines or running SIFT imports
no deep model. ``get_baseline(name, **conf)`` builds one; unknown names and
unknown config keys raise ConfigError listing the valid ones.
"""

from __future__ import annotations

from forestbench.core.registry import Registry

REGISTRY = Registry("baseline")
_B = "forestbench.baselines"
REGISTRY.register("sift-nn", f"{_B}.sift:SiftNN", "OpenCV SIFT + ratio-test mutual nearest neighbour")
REGISTRY.register("orb-nn", f"{_B}.orb:OrbNN", "OpenCV ORB + Hamming mutual nearest neighbour")
REGISTRY.register("disk-nn", f"{_B}.disk:DiskNN", "kornia DISK + mutual nearest neighbour")
REGISTRY.register("aliked-nn", f"{_B}.aliked:AlikedNN", "kornia ALIKED + mutual nearest neighbour")
REGISTRY.register("loftr", f"{_B}.loftr:LoFTRBaseline", "kornia LoFTR (outdoor), dense")
REGISTRY.register(
    "superpoint-superglue", f"{_B}.superglue:SuperPointSuperGlue", "SuperPoint + SuperGlue (outdoor)"
)
REGISTRY.register("superpoint-lightglue", f"{_B}.lightglue:SuperPointLightGlue", "SuperPoint + LightGlue")
REGISTRY.register("disk-lightglue", f"{_B}.lightglue:DiskLightGlue", "DISK + LightGlue")
REGISTRY.register("aliked-lightglue", f"{_B}.lightglue:AlikedLightGlue", "ALIKED + LightGlue")
REGISTRY.register(
    "forestglue", f"{_B}.forestglue:ForestGlue", "multi-modal SuperPoint + retrained LightGlue/SuperGlue"
)
REGISTRY.register("forestvo", f"{_B}.forestvo:ForestVO", "matcher + pose transformer (visual odometry)")


def get_baseline(name: str, **conf):
    """Build baseline ``name``; keyword arguments override its default_conf (checked)."""
    cls = REGISTRY.get(name)
    return cls(**conf)


def list_baselines() -> list[str]:
    return REGISTRY.names()
