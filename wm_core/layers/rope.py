"""2-D rotary position embedding (rotate-half layout) for the aggregator's attention."""

import torch


def patch_positions(batch: int, grid_h: int, grid_w: int, num_special: int, device) -> torch.Tensor:
    """(row, col) positions [batch, num_special + h*w, 2]: special tokens at (0, 0), patch (r, c) at (r+1, c+1)."""
    rows = torch.arange(1, grid_h + 1, device=device)
    cols = torch.arange(1, grid_w + 1, device=device)
    grid = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(-1, 2)
    special = torch.zeros(num_special, 2, dtype=grid.dtype, device=device)
    return torch.cat([special, grid]).unsqueeze(0).expand(batch, -1, -1)


class RotaryEmbedding2D:
    """Rotates the first half of each head vector by the row position and the second half by the column.

    Within a half of size ``d``: frequencies ``base^(-2j/d)``, ``j < d/2``, angle table duplicated as
    ``[theta, theta]`` and ``x * cos + rotate_half(x) * sin`` with ``rotate_half([a, b]) = [-b, a]``.
    Angles are computed in fp32 and cast to the activation dtype.
    """

    def __init__(self, base: float):
        self.base = float(base)

    def tables(self, pos: torch.Tensor, head_dim: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """pos [B, T, 2] integer (row, col) -> ``(cos, signed_sin)`` [B, T, 1, 1, head_dim] in ``dtype``,
        to broadcast over [B, T, n, heads, head_dim]; computed once per forward and shared by the blocks.

        ``signed_sin`` carries rotate-half's sign: ``rotate_half(x) * sin == swap_quarters(x) * signed_sin``.
        """
        d = head_dim // 2
        freqs = 1.0 / self.base ** (torch.arange(0, d, 2, device=pos.device, dtype=torch.float32) / d)
        angles = pos.to(torch.float32)[..., None] * freqs  # [B, T, 2 (row, col), d/2]
        cos, sin = angles.cos(), angles.sin()
        cos = torch.cat([cos, cos], dim=-1).flatten(-2)  # [B, T, head_dim]: row half, then column half
        signed_sin = torch.cat([-sin, sin], dim=-1).flatten(-2)
        return cos[:, :, None, None].to(dtype), signed_sin[:, :, None, None].to(dtype)

    @staticmethod
    def apply(x: torch.Tensor, tables: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """x [B, T, n, heads, head_dim] (n = q and k together) -> rotated copy."""
        cos, signed_sin = tables
        swapped = x.unflatten(-1, (2, 2, -1)).flip(-2).flatten(-3)  # [a, b] -> [b, a] in each half
        return torch.addcmul(x * cos, swapped, signed_sin)
