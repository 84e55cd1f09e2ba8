"""The assembled model and its presets."""
from ..presets import get_config, list_presets, register_preset
from .geounips import GeoUniPS, infer_preset, match_presets

__all__ = ["GeoUniPS", "get_config", "infer_preset", "list_presets", "match_presets", "register_preset"]
