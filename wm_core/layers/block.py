"""Pre-norm transformer block: ``x += g1 * Attn(LN1(x)); x += g2 * MLP(LN2(x))``."""

import torch
import torch.nn.functional as F
from torch import nn

from .mlp import Mlp
from .rope import RotaryEmbedding2D


class LayerScale(nn.Module):
    """Holds the per-channel ``gamma``; Block applies it fused with the residual add (addcmul)."""

    def __init__(self, dim: int, init_values: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))


class Attention(nn.Module):
    """Multi-head softmax attention (scale ``head_dim^-0.5``), optional per-head LayerNorm on q and k,
    optional 2-D RoPE applied after the q/k norm."""

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False, rope: RotaryEmbedding2D | None = None):
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        B, T, C = x.shape
        qkv = self.qkv(x).reshape(B, T, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # [B, heads, T, head_dim]
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and pos is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, T, C))


class Block(nn.Module):
    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        init_values: float = 0.01,
        norm_eps: float = 1e-5,
        qk_norm: bool = False,
        rope: RotaryEmbedding2D | None = None,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        """x [B, T, dim] (the caller's tensor is left intact)."""
        x = torch.addcmul(x, self.attn(self.norm1(x), pos), self.ls1.gamma)  # x + gamma1 * attn
        return torch.addcmul(x, self.mlp(self.norm2(x)), self.ls2.gamma)
