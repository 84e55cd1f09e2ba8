"""The GBR member from the images themselves: a camera-facing support plane, and the scores of every candidate.

After integrability the normals are known up to a GBR map (mu, nu, lambda); the network's normals pick one
(:func:`geoprior.shading.gbr.gbr_from_prior`), the highlights or the diffuse maxima correct its depth scale.
The network reads silhouettes, not shading, so its tilt (mu, nu) can be off. Cues from the images:

- **a support plane**: a table top under the objects is the largest set of pixels sharing one normal. Coplanar
  pixels keep one normal under any linear map, so the set can be looked for in any frame; a camera-facing
  table fixes (mu, nu) in closed form: mu = -p1 / p3, nu = -p2 / p3 for its pseudo-normal p (lambda is left as
  it was). Scored as a candidate when the set holds at least :data:`PLANE_SHARE` of the fitted pixels, not
  used: on the LINO captures the largest set (0.17-0.29 of the pixels) was not the table (in a frame far from
  metric, distinct normals fall within a few degrees of each other), and levelling it tilted the scene;
- **the occluding boundary**: along the mask's outline the normal is perpendicular to the view and points
  outward (a score: where the outline is a depth edge of the object);
- **albedo entropy** (Alldrin, Mallick & Kriegman 2007): the right map makes the albedo take few values (a score);
- **agreement with the network** (a score).

Each candidate map's scores go into the result (``statistics["frame"]``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geoprior.shading.factor import unit
from geoprior.shading.gbr import gbr_matrix

__all__ = ["PLANE_SHARE", "Plane", "frame_scores", "plane_gbr", "support_plane"]

#: A support plane is used when this share of the fitted pixels share one normal (within PLANE_DEG).
PLANE_SHARE = 0.3
PLANE_DEG = 5.0


@dataclass(frozen=True)
class Plane:
    """normal [3] unit pseudo-normal of the largest coplanar set (in the frame it was found in), share of the
    fitted pixels in it, members [P] bool (over the pixels it was found among)."""

    normal: np.ndarray
    share: float
    members: np.ndarray


def support_plane(b: np.ndarray, *, radius_deg: float = PLANE_DEG, iterations: int = 8) -> Plane | None:
    """The largest set of pseudo-normals b [P, 3] within ``radius_deg`` of one direction (mean shift from the
    densest of a few starts); None with fewer than 3 pixels."""
    normals = unit(b)
    if len(normals) < 3:
        return None
    cosine = np.cos(np.radians(radius_deg))
    best: Plane | None = None
    starts = [unit(np.median(normals, axis=0))] + [normals[i] for i in np.linspace(0, len(normals) - 1, 8, dtype=int)]
    sample = normals[:: max(1, len(normals) // 20_000)]
    for centre in starts:
        for _ in range(iterations):
            near = sample @ centre > np.cos(np.radians(2 * radius_deg))
            if not near.any():
                break
            centre = unit(sample[near].mean(axis=0))
        members = normals @ centre > cosine
        share = float(members.mean())
        if best is None or share > best.share:
            best = Plane(centre, share, members)
    return best


def plane_gbr(plane_normal: np.ndarray) -> np.ndarray:
    """The GBR map [3, 3] (lambda 1) that makes the pseudo-normal ``plane_normal`` [3] face the camera."""
    p1, p2, p3 = (float(v) for v in plane_normal)
    if abs(p3) < 1e-6:
        return np.eye(3)
    return gbr_matrix(-p1 / p3, -p2 / p3, 1.0)


def _boundary(valid: np.ndarray, fitted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows [P] bool: fitted pixels within 2 px of the mask's outline, inside the frame; outward [P, 2]
    directions there, x right, y up)."""
    mask = valid.astype(np.uint8)
    inner = cv2.erode(mask, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_REPLICATE)
    edge = (mask > 0) & (inner == 0)
    edge[:2], edge[-2:], edge[:, :2], edge[:, -2:] = False, False, False, False  # the frame's edge is no outline
    smooth = cv2.GaussianBlur(mask.astype(np.float64), (9, 9), 2.0)
    gy, gx = np.gradient(smooth)
    outward = np.stack([-gx, gy], axis=-1)  # towards the outside: against the mask's gradient; rows go down
    rows = (edge & fitted)[valid]
    return rows, outward[valid][rows]


def _entropy(albedo: np.ndarray, bins: int = 64) -> float:
    """Entropy (nats) of the albedo's histogram, the albedo scaled by its 99th percentile."""
    top = np.percentile(albedo, 99) if len(albedo) else 0.0
    if top <= 0:
        return 0.0
    counts, _ = np.histogram(np.clip(albedo / top, 0, 1.5), bins=bins, range=(0, 1.5))
    p = counts[counts > 0] / counts.sum()
    return float(-(p * np.log(p)).sum())


def frame_scores(b: np.ndarray, prior: np.ndarray, valid: np.ndarray, fitted: np.ndarray,
                 plane: Plane | None) -> dict[str, float | None]:
    """Scores of the normals unit(b) [P, 3] (P: the ``valid`` [H, W] pixels; ``fitted`` [H, W] those fitted):
    prior_deg (median angle to the network's ``prior`` [P, 3]), plane_deg (angle of the largest coplanar set's
    normal to the camera; None without one), boundary_deg (mean angle to the outward, camera-perpendicular
    direction on the outline; None without an outline), albedo_entropy."""
    normals = unit(b)
    prior_deg = float(np.median(np.degrees(np.arccos(np.clip(np.sum(normals * prior, axis=1), -1.0, 1.0)))))
    plane_deg = None
    if plane is not None and plane.members.any():
        plane_deg = float(np.degrees(np.arccos(np.clip(unit(normals[plane.members].mean(axis=0))[2], -1.0, 1.0))))
    rows, outward = _boundary(valid, fitted)
    boundary_deg = None
    if rows.sum() >= 10:
        out3 = unit(np.concatenate([outward, np.zeros((len(outward), 1))], axis=1))
        boundary_deg = float(np.degrees(np.arccos(np.clip(np.sum(normals[rows] * out3, axis=1), -1, 1))).mean())
    return {"prior_deg": prior_deg, "plane_deg": plane_deg, "boundary_deg": boundary_deg,
            "albedo_entropy": _entropy(np.linalg.norm(b, axis=1))}
