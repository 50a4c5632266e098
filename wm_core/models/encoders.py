"""Image encoders: a DINOv2 ViT with register tokens, or a plain conv / patch-MLP embedding.

All take the ImageNet-normalised image [N, 3, H, W] (H, W multiples of the patch size) and
return patch tokens [N, P, D] in row-major patch order.
"""

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..config import WorldMirrorConfig
from ..layers.block import Block
from ..layers.mlp import PatchesToTokens, patchify_mlp


class ConvPatchEmbed(nn.Module):
    """``Conv2d(k = stride = patch)`` then tokens (state-dict name ``proj``)."""

    def __init__(self, patch_size: int, embed_dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)
        self.to_tokens = PatchesToTokens()

    def forward(self, x):
        return self.to_tokens(self.proj(x))


class PatchMlpEmbed(nn.Module):
    """Pixel-unshuffle + MLP patch embedding (``patch_embed`` names containing both conv and mlp)."""

    def __init__(self, patch_size: int, embed_dim: int):
        super().__init__()
        self.proj = patchify_mlp(3, patch_size, embed_dim)

    def forward(self, x):
        return self.proj(x)


class Dinov2Encoder(nn.Module):
    """DINOv2 ViT (patch 14, register tokens, LayerScale, LN eps 1e-6, no RoPE, no qk-norm).

    Returns the final-normed patch tokens only; class and register outputs are discarded.
    """

    def __init__(self, img_size: int, patch_size: int, embed_dim: int, depth: int, num_heads: int,
                 mlp_ratio: float, num_register_tokens: int):
        super().__init__()
        self.patch_size = patch_size
        grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # in the checkpoint; unused at inference
        self.patch_embed = ConvPatchEmbed(patch_size, embed_dim)
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio, init_values=1.0, norm_eps=1e-6) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)

    def interpolated_pos_embed(self, grid_h: int, grid_w: int, dtype: torch.dtype) -> torch.Tensor:
        """Position table for a grid_h x grid_w patch grid.

        The stored square table is used as is for its own grid; otherwise its patch part is resized
        with antialiased bicubic interpolation by output size (no offset), in fp32, as the checkpoint
        was trained with (SPEC ODDITY-12: reproduced with the same torch call).
        """
        stored = self.pos_embed.shape[1] - 1
        if grid_h * grid_w == stored and grid_h == grid_w:
            return self.pos_embed.to(dtype)
        table = self.pos_embed.float()
        side = int(math.sqrt(stored))
        patch = table[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
        patch = F.interpolate(patch, size=(grid_h, grid_w), mode="bicubic", antialias=True)
        patch = patch.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
        return torch.cat([table[:, :1], patch], dim=1).to(dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        N, _, H, W = x.shape
        tokens = self.patch_embed(x).float()  # the residual stream is fp32 in every precision
        tokens = torch.cat([self.cls_token.expand(N, -1, -1).to(tokens.dtype), tokens], dim=1)
        tokens = tokens + self.interpolated_pos_embed(H // self.patch_size, W // self.patch_size, tokens.dtype)
        registers = self.register_tokens.expand(N, -1, -1).to(tokens.dtype)
        tokens = torch.cat([tokens[:, :1], registers, tokens[:, 1:]], dim=1)
        for block in self.blocks:
            tokens = block(tokens)
        return self.norm(tokens)[:, 1 + registers.shape[1]:]


def build_image_encoder(cfg: WorldMirrorConfig) -> nn.Module:
    if cfg.uses_dinov2:
        d = cfg.dinov2
        return Dinov2Encoder(cfg.img_size, cfg.patch_size, d.embed_dim, d.depth, d.num_heads, d.mlp_ratio,
                             cfg.aggregator.num_register_tokens)
    if "mlp" in cfg.patch_embed:
        return PatchMlpEmbed(cfg.patch_size, cfg.embed_dim)
    return ConvPatchEmbed(cfg.patch_size, cfg.embed_dim)
