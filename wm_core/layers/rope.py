"""2-D rotary position embeddings for the aggregator's attention: 1.0's integer scheme
(:class:`RotaryEmbedding2D`, SPEC §5.4) and 2.0's normalised one (:class:`NormalizedRotaryEmbedding2D`,
SPEC-WM2 §5.4). Both give ``tables(pos, head_dim, dtype)`` once per forward and ``apply(x, tables)``
per block."""

import math

import torch
from torch import nn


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


def rope_periods(base: float, head_dim: int, device=None) -> torch.Tensor:
    """The normalised RoPE's fp32 periods ``base^(4k/head_dim)``, ``k < head_dim/4``."""
    k = torch.arange(head_dim // 4, dtype=torch.float32, device=device)
    return base ** (4 * k / head_dim)


class NormalizedRotaryEmbedding2D(nn.Module):
    """Continuous-coordinate RoPE: rotate-half over the whole head, pairs ``(i, i + d/2)``.

    Positions (integer cells as in 1.0) index a ``G_h x G_w`` grid, ``G = 1 + max position`` per axis
    over the whole tensor; cell (i, j) has coordinates ``u = 2 (i + 1/2) / G - 1`` per axis
    (``normalize_coords`` "separate"; "max" / "min" divide both axes by the larger / smaller G).
    Angles ``a = 2 pi [u_y / p, u_x / p]`` with ``p = periods`` (``d/4`` each), ``theta = [a, a]``,
    computed in fp32 and cast to the activation dtype (as for 1.0; the official GPU path computes
    them in bf16: SPEC-WM2 §5.5). In training mode the optional shift / jitter / rescale
    augment the coordinates (in that order). ``periods`` is a persistent buffer (official key name).
    """

    def __init__(self, base: float, head_dim: int, normalize_coords: str = "separate", shift: float | None = None,
                 jitter: float | None = None, rescale: float | None = None):
        super().__init__()
        self.base, self.head_dim, self.normalize_coords = float(base), head_dim, normalize_coords
        self.shift, self.jitter, self.rescale = shift, jitter, rescale
        self.register_buffer("periods", rope_periods(self.base, head_dim))

    def cell_coords(self, grid_h: int, grid_w: int, dtype, device) -> torch.Tensor:
        """[grid_h * grid_w, 2] (row, col) coordinates of the grid cells, row-major."""
        if self.normalize_coords == "separate":
            size_h, size_w = grid_h, grid_w
        else:
            size_h = size_w = (max if self.normalize_coords == "max" else min)(grid_h, grid_w)
        ys = 2 * (torch.arange(grid_h, dtype=dtype, device=device) + 0.5) / size_h - 1
        xs = 2 * (torch.arange(grid_w, dtype=dtype, device=device) + 0.5) / size_w - 1
        coords = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).reshape(-1, 2)
        if self.training:
            coords = self._augment(coords)
        return coords

    def _augment(self, coords: torch.Tensor) -> torch.Tensor:
        uniform = lambda n, r: torch.empty(n, dtype=coords.dtype, device=coords.device).uniform_(-r, r)
        if self.shift is not None:
            coords = coords + uniform(2, self.shift)
        if self.jitter is not None:
            coords = coords * uniform(2, math.log(self.jitter)).exp()
        if self.rescale is not None:
            coords = coords * uniform(1, math.log(self.rescale)).exp()
        return coords

    def grid_tables(self, grid_h: int, grid_w: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """fp32 ``(sin theta, cos theta)`` per grid cell, [grid_h * grid_w, head_dim], row ``y * grid_w + x``."""
        coords = self.cell_coords(grid_h, grid_w, torch.float32, device)
        angles = 2 * math.pi * coords[:, :, None] / self.periods.float()  # [cells, 2 (row, col), d/4]
        angles = angles.flatten(1)
        theta = torch.cat([angles, angles], dim=-1)
        return theta.sin(), theta.cos()

    def tables(self, pos: torch.Tensor, head_dim: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """pos [B, T, 2] integer (row, col) -> ``(cos, signed_sin)`` [B, T, 1, 1, head_dim] in ``dtype``;
        ``signed_sin = [-sin, sin]`` halves so that ``rotate_half(x) * sin == swap_halves(x) * signed_sin``."""
        grid_h, grid_w = (int(g) + 1 for g in pos.reshape(-1, 2).amax(dim=0))
        sin, cos = self.grid_tables(grid_h, grid_w, pos.device)
        index = pos[..., 0] * grid_w + pos[..., 1]
        sin, cos = sin[index], cos[index]
        half = head_dim // 2
        signed_sin = torch.cat([-sin[..., :half], sin[..., half:]], dim=-1)
        return cos[:, :, None, None].to(dtype), signed_sin[:, :, None, None].to(dtype)

    @staticmethod
    def apply(x: torch.Tensor, tables: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """x [B, T, n, heads, head_dim] (n = q and k together) -> rotated copy."""
        cos, signed_sin = tables
        swapped = x.unflatten(-1, (2, -1)).flip(-2).flatten(-2)  # [a, b] -> [b, a] over the whole head
        return torch.addcmul(x * cos, swapped, signed_sin)
