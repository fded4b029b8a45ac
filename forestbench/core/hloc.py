"""hloc's file layout, as `data export` writes it and `--baseline files:DIR` reads it.

hloc (cvg/Hierarchical-Localization) names an image by its path relative to the image folder and
stores, for a folder of images and a pairs file (``name0 name1`` a line):

* ``features.h5``: one group per image name (a name with ``/`` makes nested groups) holding
  ``keypoints`` (N, 2) float pixels (often float16), the centre of the top-left pixel at (0, 0) as
  in forestbench, and optionally ``scores`` (N,), ``descriptors``, ``image_size``;
* ``matches.h5``: one group per pair, keyed by :func:`names_to_pair`, holding ``matches0`` (N0,) int
  (often int16), the index of each keypoint of image 0 in image 1 or -1, and optionally
  ``matching_scores0`` (N0,) float. A pair may be stored either way round, and older files join the
  two names with ``_`` instead of ``/``; :func:`find_pair` looks for all four keys as hloc does.

forestbench names the image of frame ``F`` ``F.png`` (:func:`image_name`).
"""

from __future__ import annotations

#: The suffix of every exported image (the pair set's PNG files as stored; other formats re-encoded).
IMAGE_SUFFIX = ".png"
FEATURES_FILE = "features.h5"
MATCHES_FILE = "matches.h5"


def image_name(frame_name: str) -> str:
    """The name (relative to the exported folder) of a frame's image: ``ENV/Easy/P011/000123.png``."""
    return f"{frame_name}{IMAGE_SUFFIX}"


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's key of a pair in matches.h5: each name with ``/`` replaced by ``-``, joined by ``separator``."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def find_pair(h5, name0: str, name1: str) -> tuple[str | None, bool]:
    """(key, reversed) of the pair (name0, name1) in an open matches.h5; reversed when it is stored as
    (name1, name0), so its ``matches0`` indexes image 1's keypoints. (None, False) when absent."""
    for separator in ("/", "_"):
        for a, b, flipped in ((name0, name1, False), (name1, name0, True)):
            key = names_to_pair(a, b, separator)
            if key in h5:
                return key, flipped
    return None, False
