"""Camera head: iterative refinement of a 9-d camera vector per view (SPEC §6).

Output vector: world-to-camera ``[t (3), q (x, y, z, w), fov_v, fov_u]``, OpenCV axes, radians.
"""

import torch
import torch.nn.functional as F
from torch import nn

from ..config import CameraHeadConfig
from ..layers.block import Block
from ..layers.mlp import Mlp

_ACTIVATIONS = {"linear": lambda x: x, "relu": F.relu, "exp": torch.exp}


class CameraHead(nn.Module):
    def __init__(self, dim: int, cfg: CameraHeadConfig):
        super().__init__()
        self.num_iterations = cfg.num_iterations
        self.activations = (_ACTIVATIONS[cfg.trans_act], _ACTIVATIONS[cfg.quat_act], _ACTIVATIONS[cfg.fov_act])
        self.init_token = nn.Parameter(torch.zeros(1, 1, 9))
        # The trunk attends across the S views of a batch item.
        self.refine_net = nn.Sequential(
            *(Block(dim, cfg.num_heads, cfg.mlp_ratio, cfg.init_values) for _ in range(cfg.trunk_depth))
        )
        self.token_norm = nn.LayerNorm(dim)
        self.out_norm = nn.LayerNorm(dim)
        self.param_embed = nn.Linear(9, dim)
        self.adapt_norm_gen = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))
        self.adapt_norm = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.param_predictor = Mlp(dim, dim // 2, 9)

    def activate(self, p: torch.Tensor) -> torch.Tensor:
        act_t, act_q, act_fov = self.activations
        return torch.cat([act_t(p[..., :3]), act_q(p[..., 3:7]), act_fov(p[..., 7:])], dim=-1)

    def forward(self, tokens: torch.Tensor) -> list[torch.Tensor]:
        """tokens: last aggregator output [B, S, T, 2D] -> activated camera vector after every step."""
        c = self.token_norm(tokens[:, :, 0])
        p = None
        steps = []
        for _ in range(self.num_iterations):
            e = self.param_embed(self.init_token.expand(c.shape[0], c.shape[1], 9) if p is None else p.detach())
            shift, scale, gate = self.adapt_norm_gen(e).chunk(3, dim=-1)
            m = gate * (self.adapt_norm(c) * (1 + scale) + shift) + c
            delta = self.param_predictor(self.out_norm(self.refine_net(m)))
            p = delta if p is None else p + delta
            steps.append(self.activate(p))
        return steps
