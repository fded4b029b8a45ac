"""Metrics: matching precision (``matching``), relative pose errors and AUC (``pose``).

Pure numpy; nothing here imports a model, the CLI or a plotting library.
"""

from .matching import (
    EPI_THRESHOLDS,
    REPROJ_THRESHOLDS_PX,
    epi_metric_name,
    epipolar_precision,
    essential_from_T,
    label_precision_recall,
    precision_at,
    reproj_metric_name,
    reprojection_error,
    reprojection_precision,
    sym_epipolar_error,
)
from .pose import (
    AUC_THRESHOLDS_DEG,
    AUC_THRESHOLDS_PLOT_DEG,
    angle_error_R,
    angle_error_t,
    auc_metric_name,
    pose_auc,
    pose_error,
)

__all__ = [
    "EPI_THRESHOLDS",
    "REPROJ_THRESHOLDS_PX",
    "AUC_THRESHOLDS_DEG",
    "AUC_THRESHOLDS_PLOT_DEG",
    "epi_metric_name",
    "reproj_metric_name",
    "auc_metric_name",
    "essential_from_T",
    "sym_epipolar_error",
    "precision_at",
    "epipolar_precision",
    "reprojection_error",
    "reprojection_precision",
    "label_precision_recall",
    "angle_error_R",
    "angle_error_t",
    "pose_error",
    "pose_auc",
]
