"""Visual odometry runs: read a sequence, match consecutive frames, chain relative poses, write files.

One module per job (the public names are importable from ``forestbench.vo``):

* :mod:`.sequences`: any sequence the loaders read (TartanAir layout with or without depth,
  synthetic forests, FinnForest), as lazily decoded Views;
* :mod:`.tracking`: the tracking loop, the geometric estimator and one run of a method;
* :mod:`.files`: estimates in their sequence's format, timings, ground truth, evaluation of files;
* :mod:`.plots`: the trajectory figure (top view, error along the path) and TUM exports for evo;
* :mod:`.bench`: the VO matrix (methods x sequences -> Parquet tables and plots).

Per-frame times are recorded; frames/s counts extraction + matching + pose, not image reading.
Heavy libraries (poselib, evo, matplotlib) are imported inside functions; a matcher's model loads
when the baseline registry builds it.
"""

from .bench import METHOD_KEYS, PER_SEQUENCE_COLUMNS, SEQUENCE_KEYS, kitti_text, load_matrix, run_bench
from .files import (
    DEFAULT_RATE_HZ,
    evaluate_paths,
    read_estimate,
    read_ground_truth,
    timing_path_for,
    tum_path_for,
    write_run,
    write_tartanair,
    write_tum,
)
from .plots import export_tum, paired_poses, plot_trajectory
from .sequences import LazyViews, read_sequence, views_and_start
from .tracking import (
    DEFAULT_MATCHER,
    Estimator,
    VOTimings,
    check_matcher_weights,
    forestvo_estimator,
    geometric_estimator,
    run_sequence,
    track,
    track_forestvo,
)

__all__ = [
    "read_sequence",
    "LazyViews",
    "views_and_start",
    "VOTimings",
    "Estimator",
    "track",
    "geometric_estimator",
    "forestvo_estimator",
    "track_forestvo",
    "run_sequence",
    "DEFAULT_MATCHER",
    "check_matcher_weights",
    "DEFAULT_RATE_HZ",
    "write_tartanair",
    "write_tum",
    "tum_path_for",
    "timing_path_for",
    "write_run",
    "read_estimate",
    "read_ground_truth",
    "evaluate_paths",
    "paired_poses",
    "plot_trajectory",
    "export_tum",
    "PER_SEQUENCE_COLUMNS",
    "METHOD_KEYS",
    "SEQUENCE_KEYS",
    "load_matrix",
    "run_bench",
    "kitti_text",
]
