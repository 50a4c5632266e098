"""Visual geometry transformer: image encoder, prior tokens and alternating frame/global attention.

Token sequence per view (SPEC §5.2), with ``enable_cond``:
``[camera (1), registers (R), pose prior (1), intrinsics prior (1), patches (P)]``; without it the
two prior tokens are absent. Patch tokens = encoder output + depth-prior embedding (or + 0).
Learned camera/register tokens have two variants: index 0 for the first view of each batch item
(the reference frame), index 1 for all other views.
"""

import torch
from torch import nn

from ..config import WorldMirrorConfig
from ..layers.block import Block
from ..layers.mlp import patchify_mlp, token_mlp
from ..layers.rope import NormalizedRotaryEmbedding2D, RotaryEmbedding2D, patch_positions
from .encoders import build_image_encoder
from .priors import normalize_depth_prior, normalize_intrinsics_prior, normalize_pose_prior

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _first_view_variant(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """[1, 2, n, D] learned token -> [B*S, n, D]: variant 0 for view 0, variant 1 for the others."""
    first = token[:, :1].expand(B, 1, -1, -1)
    others = token[:, 1:].expand(B, S - 1, -1, -1)
    return torch.cat([first, others], dim=1).flatten(0, 1)


class Aggregator(nn.Module):
    def __init__(self, cfg: WorldMirrorConfig):
        super().__init__()
        agg, D = cfg.aggregator, cfg.embed_dim
        self.patch_size = cfg.patch_size
        self.enable_cond = cfg.enable_cond
        self.intermediate_idxs = tuple(agg.intermediate_idxs)
        self.patch_start_idx = cfg.patch_start_idx
        self.patch_embed = build_image_encoder(cfg)
        if cfg.enable_cond:
            self.pose_embed = token_mlp(7, D)
            self.ray_embed = token_mlp(4, D)
            self.depth_embed = nn.Module()
            self.depth_embed.proj = patchify_mlp(1, cfg.patch_size, D)
        self.rope = None
        if agg.rope_freq > 0 and agg.normalized_rope:  # one module, also registered in every attention
            self.rope = NormalizedRotaryEmbedding2D(agg.rope_freq, D // agg.num_heads, agg.rope_normalize_coords,
                                                    agg.rope_shift_coords, agg.rope_jitter_coords,
                                                    agg.rope_rescale_coords)
        elif agg.rope_freq > 0:
            self.rope = RotaryEmbedding2D(agg.rope_freq)
        block = lambda: Block(D, agg.num_heads, agg.mlp_ratio, agg.init_values, qk_norm=agg.qk_norm, rope=self.rope)
        self.frame_blocks = nn.ModuleList(block() for _ in range(agg.depth))
        self.global_blocks = nn.ModuleList(block() for _ in range(agg.depth))
        self.cam_token = nn.Parameter(torch.empty(1, 2, 1, D))
        self.reg_token = nn.Parameter(torch.empty(1, 2, agg.num_register_tokens, D))
        if not self.cam_token.is_meta:  # random ops on meta load torch's Python meta kernels (~2 s a process)
            nn.init.normal_(self.cam_token, std=1e-6)
            nn.init.normal_(self.reg_token, std=1e-6)

    def prior_tokens(self, priors: dict, B: int, S: int, H: int, W: int, dtype):
        """Pose and intrinsics tokens [B*S, 1, D] and the additive depth map [B*S, P, D].

        ``priors`` holds only the priors in use (flag 1 and present); absent ones give zeros.
        """
        D = self.cam_token.shape[-1]
        P = (H // self.patch_size) * (W // self.patch_size)
        zeros = lambda *shape: self.cam_token.new_zeros(shape, dtype=dtype)
        pose = zeros(B * S, 1, D)
        intr = zeros(B * S, 1, D)
        depth = zeros(B * S, P, D)
        if "camera_poses" in priors:
            vec = normalize_pose_prior(priors["camera_poses"].float())
            pose = self.pose_embed(vec.to(dtype)).reshape(B * S, 1, D)
        if "camera_intrs" in priors:
            vec = normalize_intrinsics_prior(priors["camera_intrs"].float(), H, W)
            intr = self.ray_embed(vec.to(dtype)).reshape(B * S, 1, D)
        if "depthmap" in priors:
            norm = normalize_depth_prior(priors["depthmap"].float(), H, W)
            depth = self.depth_embed.proj(norm.to(dtype).reshape(B * S, 1, H, W))
        return pose, intr, depth

    def forward(self, images: torch.Tensor, priors: dict) -> list[torch.Tensor]:
        """images [B, S, 3, H, W] in [0, 1] -> the intermediate outputs ``cat(frame_i, global_i)``,
        a list of [B, S, T, 2D] tensors for the configured block indices."""
        B, S, _, H, W = images.shape
        mean = images.new_tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1)
        std = images.new_tensor(IMAGENET_STD).view(1, 1, 3, 1, 1)
        patches = self.patch_embed(((images - mean) / std).flatten(0, 1)).float()  # fp32 residual stream
        special = [_first_view_variant(self.cam_token, B, S), _first_view_variant(self.reg_token, B, S)]
        if self.enable_cond:
            pose, intr, depth = self.prior_tokens(priors, B, S, H, W, patches.dtype)
            special += [pose, intr]
            patches = patches + depth
        tokens = torch.cat([t.to(patches.dtype) for t in special] + [patches], dim=1)
        T, D = tokens.shape[1:]

        frame_rope = global_rope = None
        if self.rope is not None:  # cos/sin tables shared by all blocks (positions are the same in each)
            pos = patch_positions(B * S, H // self.patch_size, W // self.patch_size, self.patch_start_idx, images.device)
            head_dim, dtype = D // self.frame_blocks[0].attn.num_heads, self.cam_token.dtype
            frame_rope = self.rope.tables(pos, head_dim, dtype)
            global_rope = self.rope.tables(pos.reshape(B, S * T, 2), head_dim, dtype)

        outputs = []
        last = max(self.intermediate_idxs)
        for i, (frame_block, global_block) in enumerate(zip(self.frame_blocks, self.global_blocks)):
            tokens = frame_block(tokens.reshape(B * S, T, D), frame_rope)
            frame_out = tokens
            tokens = global_block(tokens.reshape(B, S * T, D), global_rope)
            if i in self.intermediate_idxs:
                level = torch.cat([frame_out.reshape(B, S, T, D), tokens.reshape(B, S, T, D)], dim=-1)
                # Kept for the heads in the storage dtype, except the last level: the camera head
                # reads it too, and its camera tokens keep the residual stream's precision.
                outputs.append(level if i == last else level.to(self.cam_token.dtype))
            if i == last:
                break
        return outputs
