"""Deprecated path: the presets live in :mod:`geoprior.presets` (below the branches, which use them).

Importing this module warns; it goes in a later release.
"""
import warnings

from ..presets import PAPER, get_config, list_presets, register_preset

warnings.warn("geoprior.models.presets is deprecated: import from geoprior.presets (or geoprior.models)",
              DeprecationWarning, stacklevel=2)

__all__ = ["PAPER", "get_config", "list_presets", "register_preset"]
