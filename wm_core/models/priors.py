"""Normalisation of the three priors into what the prior embedders read (SPEC §4).

Inputs are never modified in place (the official pose normaliser overwrites non-finite entries
of the caller's tensor, SPEC ODDITY-6; here the clean-up happens on a copy).
"""

import torch
import torch.nn.functional as F

from .cameras import rotmat_to_quat_xyzw


def _finite(x: torch.Tensor, neg_inf: float) -> torch.Tensor:
    return torch.nan_to_num(x, nan=0.0, posinf=1e6, neginf=neg_inf)


def normalize_pose_prior(c2w: torch.Tensor) -> torch.Tensor:
    """Camera-to-world [B, S, 4, 4] (OpenCV) -> [B, S, 7] = ``[t'(3) in [0, 1], q (x, y, z, w), w >= 0]``.

    Camera centres are rescaled so their largest robust extent (min/max, or the 5 %/95 % quantiles
    when S > 10) spans [0.1, 0.9], centred at 0.5; rotations stay absolute.
    """
    c2w = _finite(c2w[..., :3, :4], neg_inf=-1e6)
    R, t = c2w[..., :3], c2w[..., 3]
    if t.shape[1] > 10:
        lo = torch.quantile(t, 0.05, dim=1, keepdim=True)
        hi = torch.quantile(t, 0.95, dim=1, keepdim=True)
    else:
        lo, hi = t.amin(dim=1, keepdim=True), t.amax(dim=1, keepdim=True)
    extent = torch.maximum(hi - lo, (hi.abs() * 1e-6).clamp_min(1e-6))
    scale = extent.amax(dim=-1, keepdim=True).clamp(1e-6, 1e6) / (1 - 2 * 0.1)
    t_norm = ((t - (lo + hi) / 2) / scale + 0.5).clamp(0, 1)
    return torch.cat([t_norm, rotmat_to_quat_xyzw(R)], dim=-1)


def normalize_intrinsics_prior(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """K [B, S, 3, 3] in model-input pixels -> [B, S, 4] = ``[fx/W, fy/H, cx/W, cy/H]``."""
    return torch.stack([K[..., 0, 0] / width, K[..., 1, 1] / height, K[..., 0, 2] / width,
                        K[..., 1, 2] / height], dim=-1)


def normalize_depth_prior(depth: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """z-depth [B, S, h, w] (0 = invalid, any resolution) -> [B, S, H, W] in [0, 1], per view.

    Bilinear resize (align_corners=False) to H x W, then per view ``(d - lo) / (hi - lo + eps)``
    clamped to [0, 1], with lo/hi the 1st/99th percentiles of the positive values (min/max when
    there are at most 100). Invalid pixels land on 0, like the nearest valid depth (SPEC ODDITY-7).
    """
    if depth.shape[-2:] != (height, width):
        depth = F.interpolate(depth, size=(height, width), mode="bilinear", align_corners=False)
    depth = _finite(depth, neg_inf=0.0)
    out = torch.empty_like(depth)
    for b in range(depth.shape[0]):
        for s in range(depth.shape[1]):
            d = depth[b, s]
            values = d[d > 0]
            if values.numel() == 0:
                values = d.reshape(-1)
            if values.numel() > 100:
                lo, hi = torch.quantile(values, torch.tensor([0.01, 0.99], dtype=values.dtype, device=values.device))
            else:
                lo, hi = values.min(), values.max()
            if hi == lo:
                hi = lo + 1
            eps = torch.clamp((hi - lo).abs() * 1e-6, min=1e-6)
            out[b, s] = ((d - lo) / (hi - lo + eps)).clamp(0, 1)
    return out
