"""One colour per method, derived from its name alone, so a method looks the same on every page ever built.

The built-in baselines have fixed, mutually distinct colours (tab10 and the darker tab20 halves); any
other name (an outside baseline, a paper row's "SuperPoint + LightGlue") gets a colour from a hash of its
key: the same name always gives the same colour, whatever else a page shows.
"""

from __future__ import annotations

import colorsys
import hashlib
import re

#: Fixed colours of the built-in methods, keyed by ``method_key``: extractor families keep one hue
#: family where they can (ALIKED blues, DISK greens, SuperPoint oranges/reds).
BUILTIN_COLOURS: dict[str, str] = {
    "aliked-lightglue": "#1f77b4",
    "aliked-nn": "#3182bd",
    "disk-lightglue": "#2ca02c",
    "disk-nn": "#637939",
    "superpoint-lightglue": "#ff7f0e",
    "superpoint-superglue": "#d62728",
    "superpoint-nn": "#e6550d",
    "forestglue": "#9467bd",
    "forestvo": "#7b4173",
    "loftr": "#8c564b",
    "sift-nn": "#17becf",
    "sift-lightglue": "#393b79",
    "orb-nn": "#7f7f7f",
    "geometric": "#bcbd22",
}


def method_key(name: str) -> str:
    """One name per method, measured or reported: "SuperPoint + LightGlue" -> "superpoint-lightglue"."""
    s = str(name).strip().casefold().replace(" + ", "-").replace("+", "-")
    return re.sub(r"[^a-z0-9._-]+", "-", s).strip("-") or "x"


def method_colour(name: str) -> str:
    """``#rrggbb`` of a method: its fixed colour if built in, else one derived from a hash of its key."""
    key = method_key(name)
    if key in BUILTIN_COLOURS:
        return BUILTIN_COLOURS[key]
    h = hashlib.sha256(key.encode()).digest()
    hue = int.from_bytes(h[:2], "big") / 65536.0
    lightness = 0.35 + 0.15 * (h[2] / 255.0)  # dark enough to read on white
    saturation = 0.55 + 0.35 * (h[3] / 255.0)
    r, g, b = colorsys.hls_to_rgb(hue, lightness, saturation)
    return f"#{round(r * 255):02x}{round(g * 255):02x}{round(b * 255):02x}"
