"""SDM-UniPS adapter: our state-dict-compatible network, the geometry graft and checkpoint loading."""
from geoprior.baselines.sdm_unips import SDMUniPSNet

from .checkpoint import filter_sdm_unips, load_sdm_unips
from .graft import AGGREGATION_BLOCK, UPSAMPLE_BLOCK, GraftedSDMUniPS, graft

__all__ = ["SDMUniPSNet", "GraftedSDMUniPS", "graft", "filter_sdm_unips", "load_sdm_unips", "UPSAMPLE_BLOCK",
           "AGGREGATION_BLOCK"]
