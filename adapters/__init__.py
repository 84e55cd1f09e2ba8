"""geoprior_adapters: add geoprior's geometry branch to other photometric-stereo networks by concatenation.

Importable without the other codebases: every graft works on the host object by attribute paths.
"""
from .grafting import GraftedNetwork, load_grafted, save_grafted
from .widen import (
    GroupLayerNorm,
    WidenedConv2d,
    WidenedConvTranspose2d,
    WidenedLinear,
    extra_parameters,
    widen_attention_block,
    widen_conv,
    widen_layer_norm,
    widen_linear,
    widen_module,
)

__all__ = ["GraftedNetwork", "save_grafted", "load_grafted", "WidenedLinear", "GroupLayerNorm", "WidenedConv2d",
           "WidenedConvTranspose2d", "widen_linear", "widen_layer_norm", "widen_conv", "widen_attention_block",
           "widen_module", "extra_parameters"]
