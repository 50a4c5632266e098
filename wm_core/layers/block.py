"""Pre-norm transformer block: ``x += g1 * Attn(LN1(x)); x += g2 * MLP(LN2(x))``."""

import torch
import torch.nn.functional as F
from torch import nn

from .mlp import Mlp
from .rope import NormalizedRotaryEmbedding2D, RotaryEmbedding2D


class LayerScale(nn.Module):
    """Holds the per-channel ``gamma``; Block applies it fused with the residual add (addcmul)."""

    def __init__(self, dim: int, init_values: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))


class Attention(nn.Module):
    """Multi-head softmax attention (scale ``head_dim^-0.5``), optional per-head LayerNorm on q and k,
    optional 2-D RoPE applied after the q/k norm.

    q and k come from the first two thirds of the ``qkv`` weight (a view), v from the last, so that
    q and k are normalised and rotated together, as one contiguous [B, T, 2, heads, head_dim]
    tensor; the attention reads q, k and v through strided views (no copies).
    """

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False,
                 rope: RotaryEmbedding2D | NormalizedRotaryEmbedding2D | None = None):
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def _normed_qk(self, qk: torch.Tensor) -> torch.Tensor:
        """[B, T, 2, heads, head_dim] -> q_norm(q), k_norm(k) in the same layout."""
        if isinstance(self.q_norm, nn.Identity):
            return qk
        qn, kn = self.q_norm, self.k_norm
        normed = F.layer_norm(qk, qk.shape[-1:], eps=qn.eps)
        weight = torch.stack([qn.weight, kn.weight])[:, None]  # [2, 1, head_dim]
        return torch.addcmul(torch.stack([qn.bias, kn.bias])[:, None], normed, weight)

    def forward(self, x: torch.Tensor, rope_tables: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """x [B, T, C]; ``rope_tables`` from ``self.rope.tables`` (None: no rotation)."""
        B, T, C = x.shape
        heads = (self.num_heads, C // self.num_heads)
        w, b = self.qkv.weight, self.qkv.bias
        x = x.to(w.dtype)  # the F.linear calls bypass the module's precision hook
        qk = self._normed_qk(F.linear(x, w[:2 * C], b[:2 * C]).unflatten(-1, (2, *heads)))
        if rope_tables is not None:
            qk = self.rope.apply(qk, rope_tables)
        q, k = qk.transpose(1, 3).unbind(2)  # [B, heads, T, head_dim] views
        v = F.linear(x, w[2 * C:], b[2 * C:]).unflatten(-1, heads).transpose(1, 2)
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
        rope: RotaryEmbedding2D | NormalizedRotaryEmbedding2D | None = None,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, rope_tables: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """x [B, T, dim] (the caller's tensor is left intact)."""
        x = torch.addcmul(x, self.attn(self.norm1(x), rope_tables), self.ls1.gamma)  # x + gamma1 * attn
        return torch.addcmul(x, self.mlp(self.norm2(x)), self.ls2.gamma)
