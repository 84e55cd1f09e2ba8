"""Test support for the grafts, as ``torch.testing`` is for torch: faithful minimal stand-ins of the hosts.

Each stand-in keeps what a graft meets in the upstream network (module tree and key names of the decoder, call
signatures, dtype, memory layout, calling convention) and reduces the rest, so the grafts can be tested without
the upstream code. They are not the networks: graft the real ones for results. One module per host:
:mod:`.lino_unips` (:class:`LinoUniPSStandIn`), :mod:`.uni_msps` (:class:`UniMSPSStandIn`,
:class:`UniMSPSDriverStandIn`).
"""
from .lino_unips import LinoUniPSStandIn
from .uni_msps import UniMSPSDriverStandIn, UniMSPSStandIn

__all__ = ["LinoUniPSStandIn", "UniMSPSStandIn", "UniMSPSDriverStandIn"]
