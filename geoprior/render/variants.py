"""Which Mitsuba variant renders here: probed once per process, in subprocesses, best first.

An LLVM code-generation failure aborts the whole process (seen with ``llvm_ad_rgb`` on a principled-BSDF scene), so
each candidate renders a small principled scene in a fresh interpreter first; ``"auto"`` takes the first that works
and falls back to ``scalar_rgb``. Mitsuba is imported only here and by the renderer, when a render runs.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys

from geoprior.extras import require

__all__ = ["AUTO_VARIANTS", "choose_variant"]

_logger = logging.getLogger(__name__)

# Variants tried by choose_variant("auto"), best first. Each is probed in a subprocess, because an LLVM
# code-generation failure aborts the whole process (seen with llvm_ad_rgb on a principled-BSDF scene).
AUTO_VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")
_chosen_variant: str | None = None

_PROBE = """
import mitsuba as mi
mi.set_variant({variant!r})
scene = mi.load_dict({{"type": "scene", "integrator": {{"type": "path", "max_depth": 3}},
    "sensor": {{"type": "perspective", "film": {{"type": "hdrfilm", "width": 8, "height": 8}},
                "sampler": {{"type": "independent", "sample_count": 4}}}},
    "shape": {{"type": "sphere", "to_world": mi.ScalarTransform4f().translate([0, 0, 4]),
               "bsdf": {{"type": "principled", "base_color": {{"type": "rgb", "value": [0.5, 0.4, 0.3]}},
                        "roughness": 0.3, "metallic": 0.5}}}},
    "light": {{"type": "constant"}}}})
image = mi.render(scene)
import numpy as np
assert np.isfinite(np.array(image)).all()
"""


def _probe_variant(variant: str, timeout_s: float = 300.0) -> bool:
    """True if ``variant`` renders a small principled scene in a fresh Python process."""
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE.format(variant=variant)], capture_output=True, check=False,
                              timeout=timeout_s, env=dict(os.environ))
    except subprocess.TimeoutExpired:
        _logger.warning("mitsuba variant %s: probe timed out after %.0f s", variant, timeout_s)
        return False
    if done.returncode != 0:
        tail = done.stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
        _logger.info("mitsuba variant %s unusable here (exit %d): %s", variant, done.returncode, tail[0][:200])
    return done.returncode == 0


def choose_variant(requested: str = "auto") -> str:
    """Set and return the Mitsuba variant. ``"auto"`` probes AUTO_VARIANTS in subprocesses (once per process) and
    falls back to ``scalar_rgb``; any other name is set directly (ValueError if this Mitsuba lacks it)."""
    global _chosen_variant
    mi = require("mitsuba")  # lazy; a message naming the extra when it is missing

    if requested == "auto":
        if _chosen_variant is None:
            available = set(mi.variants())
            _chosen_variant = next(
                (v for v in AUTO_VARIANTS if v in available and (v == "scalar_rgb" or _probe_variant(v))),
                "scalar_rgb")
            _logger.info("mitsuba variant: %s", _chosen_variant)
        requested = _chosen_variant
    if requested not in mi.variants():
        raise ValueError(f"mitsuba variant {requested!r} not available; this build has {mi.variants()}")
    if mi.variant() != requested:
        mi.set_variant(requested)
    return requested


# ---------------------------------------------------------------------------------------------------- description


#: objects per scene at most, by default
