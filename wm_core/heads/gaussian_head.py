"""Per-pixel Gaussian parameters, their centres and the voxel merge (SPEC §8.1).

Conventions: quaternions (w, x, y, z) as gsplat and 3DGS files use them; scales linear (not log);
opacities in [0, 1]; colours as SH coefficients, DC band ``(rgb - 0.5) / C0``.
"""

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry import SH_C0


def unproject_depth(depth: torch.Tensor, c2w: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """depth [..., H, W] + camera-to-world [..., 4, 4] + K [..., 3, 3] -> world points [..., H, W, 3].

    Pixel (u, v) = (column, row) at integer coordinates (no +0.5), as the official model does.
    """
    H, W = depth.shape[-2:]
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device),
                          torch.arange(W, dtype=depth.dtype, device=depth.device), indexing="ij")
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    cam = torch.stack([(u - cx) * depth / fx, (v - cy) * depth / fy, depth], dim=-1)
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    return torch.einsum("...ij,...hwj->...hwi", R, cam) + t[..., None, None, :]


def voxel_merge(means, quats, scales, opacities, sh, weights, voxel_size: float) -> dict:
    """Merge Gaussians that share a voxel ``floor(mean / voxel_size)`` (one batch item, N Gaussians).

    Weighted (w = predicted merge weight) averages of centres, SH, linear scales; quaternion =
    normalised weighted sum (no hemisphere alignment); opacity = Σw²/Σw. The official merge
    discards the predicted opacity (SPEC ODDITY-4); reproduced for equivalence, so ``opacities``
    is accepted but unused. Output order: voxels sorted by flattened key (SPEC ODDITY-18).
    """
    del opacities
    if len(means) == 0:
        return {"means": means, "sh": sh, "opacities": weights, "scales": scales, "quats": quats}
    keys = torch.floor(means / voxel_size).to(torch.int64)
    keys = keys - keys.min(dim=0).values
    n = keys.max(dim=0).values + 1
    flat = keys[:, 0] * (n[1] * n[2]) + keys[:, 1] * n[2] + keys[:, 2]
    _, inverse = torch.unique(flat, sorted=True, return_inverse=True)
    K = int(inverse.max()) + 1 if inverse.numel() else 0

    def weighted_sum(values):
        out = values.new_zeros((K,) + values.shape[1:])
        return out.index_add_(0, inverse, values * weights.reshape((-1,) + (1,) * (values.dim() - 1)))

    total = weights.new_zeros(K).index_add_(0, inverse, weights).clamp_min(1e-8)
    norm = lambda x: x / total.reshape((-1,) + (1,) * (x.dim() - 1))
    q = weighted_sum(quats)
    return {
        "means": norm(weighted_sum(means)),
        "sh": norm(weighted_sum(sh)),
        "opacities": weights.new_zeros(K).index_add_(0, inverse, weights * weights) / total,
        "scales": norm(weighted_sum(scales)),
        "quats": q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8),
    }


class GaussianHead(nn.Module):
    """Gaussian parameters from the GS DPT features (state-dict name ``gs_renderer``).

    Channels per pixel: ``[quat 4 | scale 3 | opacity 1 | residual SH 3(d+1)² | merge weight 1]``.
    """

    INITIAL_SCALE = 0.01  # freshly initialised scales, in model units (scenes span about 1)

    def __init__(self, feature_dim: int, sh_degree: int, voxel_size: float, enable_prune: bool):
        super().__init__()
        self.sh_degree = sh_degree
        self.voxel_size = voxel_size
        self.enable_prune = enable_prune
        self.sh_coeffs = (sh_degree + 1) ** 2
        out = 4 + 3 + 1 + 3 * self.sh_coeffs + 1
        self.gs_head = nn.Sequential(
            nn.Conv2d(feature_dim // 2, feature_dim, 3, padding=1, bias=False), nn.ReLU(),
            nn.Conv2d(feature_dim, out, 1),
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """PyTorch's default init, except that the scale channels start near ``INITIAL_SCALE``:
        with a zero bias they would start at exp(0) = 1, above the 0.3 clamp, where a scale gets
        no gradient and the Gaussians cover whole images."""
        for layer in self.gs_head:
            if hasattr(layer, "reset_parameters"):
                layer.reset_parameters()
        with torch.no_grad():
            self.gs_head[-1].bias[4:7] = math.log(self.INITIAL_SCALE)

    def raw_params(self, gs_feat: torch.Tensor) -> torch.Tensor:
        """[B, S, C, H, W] -> [B*S, channels, H, W] un-activated parameters, in fp32 whatever the
        weights' precision (the activations below always run in fp32)."""
        conv, _, project = self.gs_head
        return project(F.relu(conv(gs_feat.flatten(0, 1)), inplace=True)).float()

    def forward(self, gs_feat, images, gs_depth, c2w, K, merge: bool = True) -> list[dict]:
        """gs_feat [B,S,C,H,W], images [B,S,3,H,W] in [0,1], gs_depth [B,S,H,W,1], c2w [B,S,4,4], K [B,S,3,3]
        -> one dict per batch item of ``means``, ``quats`` (w, x, y, z), ``scales``, ``opacities``,
        ``sh``: merged when ``enable_prune`` and ``merge``, else per pixel (N = S*H*W in view, row,
        column order) with the merge ``weights``, ``residual_sh`` and the raw head output ``gs_feats``
        (the official 2.0 per-pixel keys, SPEC-WM2 §8.1)."""
        B, S, _, H, W = images.shape
        raw = self.raw_params(gs_feat).unflatten(0, (B, S)).permute(0, 1, 3, 4, 2).reshape(B, S * H * W, -1)
        q, s, o, res, w = raw.split([4, 3, 1, 3 * self.sh_coeffs, 1], dim=-1)
        quats = q / (q.norm(dim=-1, keepdim=True) + 1e-8)
        scales = torch.exp(s).clamp_max(0.3)
        opacities = torch.sigmoid(o[..., 0])
        weights = torch.sigmoid(w[..., 0])
        sh = res.reshape(B, S * H * W, self.sh_coeffs, 3)
        dc = (images.permute(0, 1, 3, 4, 2).reshape(B, S * H * W, 1, 3) - 0.5) / SH_C0
        sh = torch.cat([sh[..., :1, :] + dc, sh[..., 1:, :]], dim=-2)
        means = unproject_depth(gs_depth[..., 0], c2w.detach(), K.detach()).reshape(B, S * H * W, 3)
        splats = []
        for b in range(B):
            item = {"means": means[b], "quats": quats[b], "scales": scales[b], "opacities": opacities[b],
                    "sh": sh[b]}
            if self.enable_prune and merge:
                item = voxel_merge(weights=weights[b], voxel_size=self.voxel_size, **item)
            else:
                item.update(weights=weights[b], residual_sh=res[b].reshape(S * H * W, self.sh_coeffs, 3),
                            gs_feats=raw[b])
            splats.append(item)
        return splats
