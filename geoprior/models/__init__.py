"""The assembled model and its presets."""
from .geounips import GeoUniPS
from .presets import get_config, list_presets, register_preset

__all__ = ["GeoUniPS", "get_config", "list_presets", "register_preset"]
