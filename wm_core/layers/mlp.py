"""Feed-forward pieces."""

from torch import nn


class Mlp(nn.Module):
    """``fc2(GELU(fc1(x)))`` with the exact (erf) GELU."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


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
