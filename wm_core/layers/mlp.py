"""Feed-forward pieces."""

import torch
from torch import nn

from ..precision import fused_linear_gelu_runs


def uses_fused_linear_gelu(linear: nn.Linear) -> bool:
    """Whether :func:`linear_gelu` takes oneDNN's fused kernel for ``linear`` now: bf16 weights on
    the CPU, outside autograd, on a CPU where the kernel runs (``precision.fused_linear_gelu_runs``)."""
    w = linear.weight
    return (w.dtype == torch.bfloat16 and w.device.type == "cpu" and not torch.is_grad_enabled()
            and fused_linear_gelu_runs())


def linear_gelu(x: torch.Tensor, linear: nn.Linear) -> torch.Tensor:
    """``GELU(linear(x))``, exact (erf) GELU. In bf16 CPU inference one oneDNN kernel applies the
    GELU to the fp32 accumulator (one bf16 rounding instead of two, and no second pass over the
    4x-wide hidden activations; the kernel torch.compile's inductor emits); elsewhere the two ops
    run as usual."""
    if uses_fused_linear_gelu(linear):
        return torch.ops.mkldnn._linear_pointwise(x.to(linear.weight.dtype), linear.weight, linear.bias,
                                                  "gelu", [], "none")
    return nn.functional.gelu(linear(x))


class Mlp(nn.Module):
    """``fc2(GELU(fc1(x)))`` with the exact (erf) GELU (see :func:`linear_gelu`)."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.fc2 = nn.Linear(hidden_features, out_features or in_features)

    def forward(self, x):
        return self.fc2(linear_gelu(x, self.fc1))


class PatchesToTokens(nn.Module):
    """[N, C, h, w] -> [N, h*w, C], patches in row-major order."""

    def forward(self, x):
        return x.flatten(2).transpose(1, 2)


def patchify_mlp(in_channels: int, patch_size: int, embed_dim: int) -> nn.Sequential:
    """Pixel-unshuffle by ``patch_size`` then a 4x-wide MLP: one ``embed_dim`` token per patch.

    Channel order inside a patch is ``c * p*p + dy * p + dx``. The Sequential indices (0, 1, 2)
    reproduce the official state-dict names ``proj.2.fc1`` / ``proj.2.fc2``.
    """
    width = in_channels * patch_size * patch_size
    return nn.Sequential(nn.PixelUnshuffle(patch_size), PatchesToTokens(), Mlp(width, 4 * embed_dim, embed_dim))


def token_mlp(in_features: int, embed_dim: int) -> nn.Sequential:
    """``Linear -> SiLU -> Linear``: embeds a small per-view vector as one token (names ``0``, ``2``)."""
    return nn.Sequential(nn.Linear(in_features, embed_dim), nn.SiLU(), nn.Linear(embed_dim, embed_dim))
