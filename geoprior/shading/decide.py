"""Whether the images support the uncalibrated fit: read from the fit itself, never from its distance to the prior.

Under one distant light per image, the pseudo-normals of a rank-3 fit are integrable in one clear frame (a large
integrability gap), and the resolved lights have similar strengths and distinct directions over the upper
hemisphere. Room, environment or point lighting, or too little shading, break one of these. The bounds were set
on rendered held-out scenes (other lighting, dark-room point and directional lights, directional only) and the
demo blob, and checked on real DiLiGenT captures (docs/demo_model.md, "Uncalibrated stage").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["THRESHOLDS", "Decision", "decide", "lambertian_residual", "light_statistics"]

#: Bounds of the auto decision: integrability_gap at least, light_intensity_spread at most, light_spread_deg at
#: least, lights_below_fraction at most, lambertian_residual at most.
THRESHOLDS = {"integrability_gap": 4.5, "light_intensity_spread": 0.6, "light_spread_deg": 8.0,
              "lights_below_fraction": 0.2, "lambertian_residual": 0.2}


@dataclass(frozen=True)
class Decision:
    """apply: use the stage's normals; reason: the statistic that decided, in words."""

    apply: bool
    reason: str


def light_statistics(lights: np.ndarray) -> dict[str, float]:
    """Statistics of resolved lights [3, K]: mean angle of the directions to their mean (light_spread_deg),
    share pointing away from the viewer (lights_below_fraction), spread of strengths (std / mean of the norms:
    light_intensity_spread)."""
    norms = np.linalg.norm(lights, axis=0)
    directions = lights / np.maximum(norms, 1e-12)
    mean = directions.mean(axis=1)
    mean = mean / max(np.linalg.norm(mean), 1e-12)
    spread = np.degrees(np.arccos(np.clip(mean @ directions, -1.0, 1.0))).mean()
    return {"light_spread_deg": float(spread), "lights_below_fraction": float(np.mean(directions[2] < 0)),
            "light_intensity_spread": float(norms.std() / max(norms.mean(), 1e-12))}


def lambertian_residual(intensity: np.ndarray, b: np.ndarray, lights: np.ndarray) -> float:
    """How much of the images the resolved fit leaves unexplained: the relative L1 error of the clamped model
    max(0, b . l) over every readable value, shadows and highlights included. intensity [P, K] (NaN unreadable),
    b [P, 3] pseudo-normals, lights [3, K]. One distant light per image leaves little (attached shadows are
    where the model puts them); room, environment or mixed lighting leaves much."""
    predicted = np.clip(b @ lights, 0.0, None)
    readable = np.isfinite(intensity)
    total = float(np.abs(intensity[readable]).sum())
    return float(np.abs(intensity - predicted)[readable].sum() / max(total, 1e-12))


def decide(stats: dict[str, Any]) -> Decision:
    """The auto rule on the fit's ``stats`` (the keys of :data:`THRESHOLDS`); the first failed bound decides."""
    t = THRESHOLDS
    gap, strength = stats["integrability_gap"], stats["light_intensity_spread"]
    if gap < t["integrability_gap"]:
        return Decision(False, f"kept the network: integrability gap {gap:.2f} < {t['integrability_gap']} "
                               "(no one clear integrable frame: not one distant light per image, or too little "
                               "shading)")
    if strength > t["light_intensity_spread"]:
        return Decision(False, f"kept the network: fitted light strengths spread {strength:.2f} > "
                               f"{t['light_intensity_spread']} (inconsistent lights)")
    if stats["light_spread_deg"] < t["light_spread_deg"]:
        return Decision(False, f"kept the network: fitted light directions spread {stats['light_spread_deg']:.1f} "
                               f"deg < {t['light_spread_deg']} (no distinct directions)")
    if stats["lights_below_fraction"] > t["lights_below_fraction"]:
        return Decision(False, f"kept the network: {stats['lights_below_fraction']:.2f} of the fitted lights "
                               f"point away from the camera (> {t['lights_below_fraction']})")
    residual = stats.get("lambertian_residual")
    if residual is not None and residual > t["lambertian_residual"]:
        return Decision(False, f"kept the network: the clamped Lambertian fit leaves {residual:.3f} of the images "
                               f"unexplained (> {t['lambertian_residual']}; not one distant light per image)")
    return Decision(True, f"applied: integrability gap {gap:.2f} >= {t['integrability_gap']}, light strengths "
                          f"spread {strength:.2f} <= {t['light_intensity_spread']}, unexplained "
                          f"{residual if residual is not None else float('nan'):.3f} <= {t['lambertian_residual']}")
