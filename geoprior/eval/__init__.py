"""Evaluation: pure metrics and the Woodham least-squares baseline (numpy only)."""

from geoprior.eval.metrics import angular_error_map, format_error_table, gt_valid_mask, mean_angular_error
from geoprior.eval.woodham import RGB2GRAY_WEIGHTS, woodham, woodham_object

__all__ = [
    "RGB2GRAY_WEIGHTS",
    "angular_error_map",
    "format_error_table",
    "gt_valid_mask",
    "mean_angular_error",
    "woodham",
    "woodham_object",
]
