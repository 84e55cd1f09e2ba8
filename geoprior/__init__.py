"""geoprior: geometric priors from frozen 3-D foundation models for universal photometric stereo."""
from . import _moved
from .branches import (
    Aggregator,
    DinoV2,
    DinoV2Backbone,
    DPTHead,
    FeatureBranch,
    GeometryBranch,
    LightBranch,
    MoGeBackbone,
    TimmBackbone,
    TokenBackbone,
)
from .checkpoint import CheckpointError, load_strict, read_state_dict
from .config import (
    AggregatorConfig,
    BranchConfig,
    DecoderConfig,
    DPTConfig,
    GeoUniPSConfig,
    MoGeConfig,
    TimmConfig,
)
from .decoder import PixelDecoder
from .hub import resolve_weights
from .models import GeoUniPS, get_config, list_presets, register_preset
from .predict import Predictor

_moved.install()  # old import paths of moved modules keep working, with a warning (see _moved.MOVED)

__version__ = "0.2.0"

__all__ = [
    "GeoUniPS", "Predictor", "GeometryBranch", "LightBranch", "PixelDecoder", "FeatureBranch", "TokenBackbone",
    "Aggregator", "DinoV2", "DinoV2Backbone", "DPTHead", "MoGeBackbone", "MoGeConfig", "TimmBackbone", "TimmConfig",
    "GeoUniPSConfig", "AggregatorConfig", "BranchConfig", "DPTConfig", "DecoderConfig", "get_config", "list_presets",
    "register_preset", "CheckpointError", "load_strict", "read_state_dict", "resolve_weights",
]
