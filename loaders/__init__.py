"""Dataset readers and the pair set (installed as ``forestbench.loaders``).

``from forestbench.loaders import PairSet`` is the entry point for benchmark code;
``read_trajectory`` / ``read_sequence`` read TartanAir / FinnForest folders and
``read_any_sequence`` (loaders/sequence.py) either layout; the
``build_*_pairset`` functions are what ``forestbench data build`` runs
(``build_protocol_pairset`` with ``--protocol``).
"""

from .finnforest import build_finnforest_pairset, read_sequence
from .frames import Trajectory, read_depth, read_image, read_pose_file
from .labels import label_depth, label_homography, project_with_depth, reprojection_errors
from .pairset import Pair, PairSet
from .pairset_build import build_pairset
from .protocol_pairsets import build_protocol_pairset, scan_download
from .sequence import read_any_sequence
from .tartanair import build_tartanair_pairset, find_trajectories, read_trajectory

__all__ = [
    "PairSet",
    "Pair",
    "build_pairset",
    "Trajectory",
    "read_trajectory",
    "find_trajectories",
    "read_pose_file",
    "read_depth",
    "read_image",
    "build_tartanair_pairset",
    "read_sequence",
    "build_finnforest_pairset",
    "build_protocol_pairset",
    "scan_download",
    "read_any_sequence",
    "label_depth",
    "label_homography",
    "project_with_depth",
    "reprojection_errors",
]
