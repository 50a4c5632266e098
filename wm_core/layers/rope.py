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

    def _rotate(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        d = x.shape[-1]
        freqs = 1.0 / self.base ** (torch.arange(0, d, 2, device=x.device, dtype=torch.float32) / d)
        angles = pos.to(torch.float32)[..., None] * freqs  # [B, T, d/2]
        angles = torch.cat([angles, angles], dim=-1)[:, None]  # [B, 1, T, d]
        cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
        a, b = x.chunk(2, dim=-1)
        return x * cos + torch.cat([-b, a], dim=-1) * sin

    def __call__(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """x: [B, heads, T, head_dim]; pos: [B, T, 2] integer (row, col)."""
        rows, cols = x.chunk(2, dim=-1)
        return torch.cat([self._rotate(rows, pos[..., 0]), self._rotate(cols, pos[..., 1])], dim=-1)
