"""DPT dense heads (SPEC §7): four aggregator levels fused into a full-resolution map.

Outputs are channels-last; the last channel is the confidence (``1 + exp``), the others the
attribute: points ``sign(x)·expm1(|x|)`` (world frame), depth ``exp`` (camera z), normals ``x/|x|``
(camera frame, OpenCV axes). With ``mask_channel`` (2.0's depth and GS heads) a mask logit follows
the confidence, returned without activation (SPEC-WM2 §7).
"""

import functools

import torch
import torch.nn.functional as F
from torch import nn

from ..config import DPTConfig


def sincos_grid_embedding(height: int, width: int, channels: int, aspect: float, dtype, device) -> torch.Tensor:
    """[channels, height, width] sin-cos embedding of a grid spanning the image-aspect unit diagonal.

    x in ``linspace(-sx(w-1)/w, sx(w-1)/w, w)`` with ``sx = a/sqrt(a²+1)`` (y likewise with
    ``1/sqrt(a²+1)``), channels ``[sin(xω), cos(xω), sin(yω), cos(yω)]`` with ``ω_j = 100^(-j/(C/4))``.
    Frequencies and products are evaluated in float64 and cast at the end, as the checkpoint was
    trained with (SPEC ODDITY-13).
    """
    diag = (aspect ** 2 + 1.0) ** 0.5
    span_x, span_y = aspect / diag, 1.0 / diag
    xs = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, width, dtype=dtype, device=device)
    ys = torch.linspace(-span_y * (height - 1) / height, span_y * (height - 1) / height, height, dtype=dtype, device=device)
    quarter = channels // 4
    omega = 1.0 / 100.0 ** (torch.arange(quarter, dtype=torch.float64, device=device) / quarter)

    def embed(coords):  # [n] -> [n, 2*quarter], cast per row before the (exact) broadcast to the grid
        angles = coords.double()[:, None] * omega[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1).to(dtype)

    ex = embed(xs).T[:, None, :].expand(-1, height, -1)
    ey = embed(ys).T[:, :, None].expand(-1, -1, width)
    return torch.cat([ex, ey], dim=0)


@functools.lru_cache(maxsize=8)
def _scaled_embedding(height: int, width: int, channels: int, aspect: float, ratio: float, dtype, device,
                      channels_last: bool) -> torch.Tensor:
    """``ratio * sincos_grid_embedding`` (grid coordinates in fp32 whatever ``dtype``: bf16 cannot
    tell neighbouring pixels apart), laid out like the maps it is added to; read-only, cached."""
    emb = ratio * sincos_grid_embedding(height, width, channels, aspect, torch.float32, device).to(dtype)
    return emb.permute(1, 2, 0).contiguous().permute(2, 0, 1) if channels_last else emb


def add_pos_embed_(x: torch.Tensor, aspect: float, ratio: float = 0.1) -> torch.Tensor:
    """Adds the scaled grid embedding to the map ``x`` [N, C, H, W] in place (callers pass fresh maps)."""
    H, W = x.shape[-2:]
    channels_last = x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last)
    return x.add_(_scaled_embedding(H, W, x.shape[1], aspect, ratio, x.dtype, x.device, channels_last))


def _resize(x: torch.Tensor, size) -> torch.Tensor:
    return F.interpolate(x, size=tuple(int(s) for s in size), mode="bilinear", align_corners=True)


class ResidualConvUnit(nn.Module):
    """``conv2(relu(conv1(relu(x)))) + relu(x)``.

    The skip adds relu(x), not x: the official unit applies an in-place ReLU to its input before
    keeping it for the skip, and the checkpoint was trained that way (SPEC ODDITY-2). Here too the
    ReLU is applied to the input in place: FusionBlock passes maps it no longer reads.
    """

    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x):
        x = F.relu(x, inplace=True)
        out = self.conv2(F.relu(self.conv1(x), inplace=True))
        return out.add_(x)


class FusionBlock(nn.Module):
    """RefineNet stage: ``y = x0 (+ RCU_a(x1))``, ``RCU_b``, bilinear resize, 1x1 conv."""

    def __init__(self, features: int, has_skip: bool = True):
        super().__init__()
        if has_skip:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, x, skip=None, size=None):
        if skip is not None:
            x = self.resConfUnit1(skip).add_(x)  # (RCUs take their input over: skip, then the sum)
        x = self.resConfUnit2(x)
        size = size if size is not None else (2 * x.shape[-2], 2 * x.shape[-1])
        return self.out_conv(_resize(x, size))


class DPTHead(nn.Module):
    def __init__(self, dim_in: int, patch_size: int, cfg: DPTConfig, features: int, out_channels, output_dim: int,
                 activation: str, with_gs_features: bool = False, mask_channel: bool = False):
        super().__init__()
        self.mask_channel = mask_channel
        self.patch_size = patch_size
        self.activation = activation
        self.use_pos_embed = cfg.pos_embed
        self.frames_chunk_size = cfg.frames_chunk_size
        oc = list(out_channels)
        self.norm = nn.LayerNorm(dim_in)  # shared by all four levels
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, c, 1) for c in oc)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
            nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
            nn.Identity(),
            nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = nn.Module()
        for k, c in enumerate(oc, start=1):
            setattr(self.scratch, f"layer{k}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
        self.scratch.refinenet1 = FusionBlock(features)
        self.scratch.refinenet2 = FusionBlock(features)
        self.scratch.refinenet3 = FusionBlock(features)
        self.scratch.refinenet4 = FusionBlock(features, has_skip=False)
        self.scratch.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, cfg.hidden_features, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(cfg.hidden_features, output_dim + mask_channel, 1),
        )
        if with_gs_features:
            self.input_merger = nn.Sequential(nn.Conv2d(3, features // 2, 7, padding=3), nn.ReLU(inplace=True))

    def _features(self, levels: list[torch.Tensor], H: int, W: int) -> torch.Tensor:
        """levels: 4 x [N, P, C] patch tokens -> fused map [N, features/2, H, W] (pos-embedded)."""
        h, w = H // self.patch_size, W // self.patch_size
        aspect = W / H
        maps = []
        for k, tokens in enumerate(levels):
            # [N, h*w, C] -> [N, C, h, w] as a channels-last view (no copy); the convolutions keep it
            x = self.norm(tokens).reshape(tokens.shape[0], h, w, -1).permute(0, 3, 1, 2)
            x = self.projects[k](x)
            if self.use_pos_embed:
                x = add_pos_embed_(x, aspect)
            maps.append(self.resize_layers[k](x))
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{k}_rn")(m) for k, m in enumerate(maps, start=1))
        x = s.refinenet4(l4, size=l3.shape[-2:])
        x = s.refinenet3(x, l3, size=l2.shape[-2:])
        x = s.refinenet2(x, l2, size=l1.shape[-2:])
        x = s.refinenet1(x, l1)
        x = _resize(s.output_conv1(x), (h * self.patch_size, w * self.patch_size))
        return add_pos_embed_(x, aspect) if self.use_pos_embed else x

    def _activate(self, out: torch.Tensor):
        out = out.permute(0, 2, 3, 1)
        mask = ()
        if self.mask_channel:
            out, mask = out[..., :-1], (out[..., -1],)
        value, conf = out[..., :-1], out[..., -1]
        if self.activation == "inv_log":
            value = torch.sign(value) * torch.expm1(value.abs())
        elif self.activation == "exp":
            value = torch.exp(value)
        elif self.activation == "norm":
            value = value / value.norm(dim=-1, keepdim=True)  # no epsilon, as trained (SPEC ODDITY-3)
        return value, 1 + torch.exp(conf), *mask

    def _forward_chunk(self, levels, images):
        H, W = images.shape[-2:]
        fused = self._features(levels, H, W)
        outputs = self._activate(self.scratch.output_conv2(fused))
        if not hasattr(self, "input_merger"):
            return outputs
        merged = self.input_merger(images)
        # Outside autograd in place on the fused map (read above; its layout is the maps' one).
        return *outputs, (fused + merged) if torch.is_grad_enabled() else fused.add_(merged)

    def forward(self, token_list: list[torch.Tensor], images: torch.Tensor, patch_start_idx: int,
                frames_chunk: int | None = None):
        """token_list: 4 x [B, S, T, C]; images [B, S, 3, H, W] in [0, 1].

        Returns (value [B, S, H, W, c], conf [B, S, H, W]), then with ``mask_channel`` the mask logits
        [B, S, H, W] and, for the GS head, the Gaussian feature map [B, S, features/2, H, W]. Views are processed in chunks of ``frames_chunk`` (default the
        config's ``frames_chunk_size``; 0 = all at once).
        """
        B, S = images.shape[:2]
        levels = [t[:, :, patch_start_idx:].flatten(0, 1) for t in token_list]
        flat_images = images.flatten(0, 1)
        chunk = self.frames_chunk_size if frames_chunk is None else frames_chunk
        chunk = chunk if chunk > 0 else B * S
        parts = [
            self._forward_chunk([lv[i:i + chunk] for lv in levels], flat_images[i:i + chunk])
            for i in range(0, B * S, chunk)
        ]
        return tuple((torch.cat(p, dim=0) if len(p) > 1 else p[0]).unflatten(0, (B, S)) for p in zip(*parts))
