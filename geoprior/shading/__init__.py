"""Uncalibrated photometric stereo from a network's normals: ambient, factorisation, GBR, the auto decision."""

from geoprior.shading.decide import THRESHOLDS, Decision, decide
from geoprior.shading.stage import AMBIENT_SHARE, MIN_IMAGES, MIN_PIXELS, UncalibratedResult, uncalibrated_ps

__all__ = ["AMBIENT_SHARE", "MIN_IMAGES", "MIN_PIXELS", "THRESHOLDS", "Decision", "UncalibratedResult", "decide",
           "uncalibrated_ps"]
