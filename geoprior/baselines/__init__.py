"""Baseline networks re-written for geoprior with their official module trees and checkpoint keys."""
from .sdm_unips import SDMUniPSNet, filter_sdm_unips

__all__ = ["SDMUniPSNet", "filter_sdm_unips"]
