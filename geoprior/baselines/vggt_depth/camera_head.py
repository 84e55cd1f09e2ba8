"""VGGT's camera head (``camera_head.*`` keys) and its pose encoding -> extrinsics / pixel intrinsics."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...layers import Block
from ...layers.mlp import Mlp

__all__ = ["CameraHead", "pose_encoding_to_cameras", "quaternion_to_matrix"]


class CameraHead(nn.Module):
    """Camera token of the last aggregator layer -> pose encodings [B, S, 9] = (t_xyz, quaternion xyzw, fov_h, fov_w).

    Iterative refinement: each of ``num_iterations`` steps embeds the raw accumulated encoding (the learned
    ``empty_pose_tokens`` at first) into shift / scale / gate that modulate the affine-free LayerNorm of the normed
    camera tokens, adds the tokens back, runs the trunk (attention across the S frames), ``trunk_norm`` and the
    ``pose_branch`` MLP, and adds its output to the raw encoding. Only the FoVs are activated (ReLU).

    Shapes: tokens [B, S, P, dim_in] -> list (one per iteration) of [B, S, 9].
    """

    def __init__(self, dim_in: int = 2048, *, trunk_depth: int = 4, num_heads: int = 16, mlp_ratio: float = 4.0,
                 init_values: float = 0.01, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.token_norm = nn.LayerNorm(dim_in, **f)
        self.trunk = nn.Sequential(*(Block(dim_in, num_heads, mlp_ratio=mlp_ratio, init_values=init_values, **f)
                                     for _ in range(trunk_depth)))
        self.trunk_norm = nn.LayerNorm(dim_in, **f)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, 9, **f))
        self.embed_pose = nn.Linear(9, dim_in, **f)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in, **f))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6, **f)
        self.pose_branch = Mlp(dim_in, dim_in // 2, 9, **f)

    def forward(self, tokens: Tensor, num_iterations: int = 4) -> list[Tensor]:
        pose_tokens = self.token_norm(tokens[:, :, 0])
        B, S, _ = pose_tokens.shape
        raw = None
        outputs = []
        for _ in range(num_iterations):
            source = self.empty_pose_tokens.expand(B, S, -1) if raw is None else raw.detach()
            shift, scale, gate = self.poseLN_modulation(self.embed_pose(source)).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(pose_tokens) * (1 + scale) + shift) + pose_tokens
            delta = self.pose_branch(self.trunk_norm(self.trunk(x)))
            raw = delta if raw is None else raw + delta
            outputs.append(torch.cat((raw[..., :7], F.relu(raw[..., 7:])), dim=-1))
        return outputs


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Quaternions [..., 4] (x, y, z, w; real part last, any norm) -> rotation matrices [..., 3, 3]."""
    x, y, z, w = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1)
    rows = (1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w),
            s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w),
            s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y))
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def pose_encoding_to_cameras(pose_enc: Tensor, image_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """pose_enc [..., 9] -> (extrinsics [..., 3, 4] = [R | t] camera from world, pixel intrinsics [..., 3, 3]) for
    images of (H, W): fy = (H/2)/tan(fov_h/2), fx = (W/2)/tan(fov_w/2), cx = W/2, cy = H/2."""
    H, W = image_size
    t, q, fov_h, fov_w = pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7], pose_enc[..., 8]
    extrinsics = torch.cat((quaternion_to_matrix(q), t[..., None]), dim=-1)
    K = torch.zeros(*pose_enc.shape[:-1], 3, 3, dtype=pose_enc.dtype, device=pose_enc.device)
    K[..., 0, 0] = (W / 2) / torch.tan(fov_w / 2)
    K[..., 1, 1] = (H / 2) / torch.tan(fov_h / 2)
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = W / 2, H / 2, 1.0
    return extrinsics, K
