"""The WorldMirror model: images + any subset of priors -> cameras, depth, points, normals, Gaussians.

Input (``views``): ``img`` [B,S,3,H,W] in [0,1] (H, W multiples of the patch size);
``camera_poses`` [B,S,4,4] camera-to-world, OpenCV axes (x right, y down, z forward), relative to
the first view for in-distribution results; ``camera_intrs`` [B,S,3,3] in pixels of the model input;
``depthmap`` [B,S,h,w] z-depth, 0 = invalid, any resolution. ``cond_flags`` = [pose, depth,
intrinsics]; a prior is used only when its flag is 1 (a present prior with flag 0 is ignored).

Output keys and conventions: see :meth:`WorldMirror.forward`.

Precision (:meth:`WorldMirror.set_precision`): "fp32" is the reference path and equals the
official outputs; "bf16" stores and runs the encoder, the aggregator and the dense heads in
bfloat16 (as the official model runs them under CUDA autocast, heads aside) and keeps the
numerically sensitive layers in fp32: the residual streams of the encoder, the aggregator and the
camera trunk and the LayerNorms that read them, the last aggregator level (the camera head reads
its camera tokens), the camera head's small layers and its refinement state, each dense head's
last 1x1 convolution and activation, and the Gaussian parameters' activations
(GaussianHead.raw_params returns fp32). Outputs are fp32 either way.
"""

import difflib

import numpy as np
import torch
from torch import nn

from ..config import WorldMirrorConfig
from ..heads.camera_head import CameraHead
from ..heads.dpt_head import DPTHead
from ..heads.gaussian_head import GaussianHead
from ..layers.rope import NormalizedRotaryEmbedding2D
from .aggregator import Aggregator
from .cameras import camera_params_to_matrices

PRIOR_KEYS = ("camera_poses", "depthmap", "camera_intrs")  # in cond_flags order
VIEW_KEYS = ("img",) + PRIOR_KEYS


class InputError(ValueError):
    """A ``views`` dict or ``cond_flags`` that the model cannot take, with the reason."""


def _as_tensor(name: str, value) -> torch.Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(value)
    if not isinstance(value, torch.Tensor):
        raise InputError(f"views[{name!r}] must be a torch tensor (or numpy array), got {type(value).__name__}")
    if not value.is_floating_point():
        raise InputError(f"views[{name!r}] must have a floating dtype (float32 is the reference), got {value.dtype}")
    return value


def _parse_flags(cond_flags) -> list[int]:
    flags = cond_flags.tolist() if isinstance(cond_flags, (torch.Tensor, np.ndarray)) else cond_flags
    try:
        flags = [int(f) for f in flags]
    except (TypeError, ValueError):
        raise InputError(f"cond_flags must be 3 values [pose, depth, intrinsics] of 0/1, got {cond_flags!r}") from None
    if len(flags) != 3 or any(f not in (0, 1) for f in flags):
        raise InputError(f"cond_flags must be 3 values [pose, depth, intrinsics] of 0/1, got {cond_flags!r}")
    return flags


def _cast_inputs(args, dtype, memory_format=torch.preserve_format):
    """Floating tensors among ``args`` in ``dtype``; 4-d ones also in ``memory_format``."""
    return tuple(a.to(dtype, memory_format=memory_format if a.dim() == 4 else torch.preserve_format)
                 if torch.is_tensor(a) and a.is_floating_point() else a for a in args)


def _inputs_to_fp32(module, args):
    return _cast_inputs(args, torch.float32)


def _inputs_to_weight_dtype(module, args):
    return _cast_inputs(args, module.weight.dtype)


def _inputs_to_weight_dtype_channels_last(module, args):
    """Convolutions: oneDNN runs bf16 convolutions several times faster on NHWC (channels-last) maps."""
    return _cast_inputs(args, module.weight.dtype, torch.channels_last)


def _outputs_to_fp32(value):
    if torch.is_tensor(value):
        return value.float() if value.is_floating_point() else value
    if isinstance(value, dict):
        return {k: _outputs_to_fp32(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_outputs_to_fp32(v) for v in value]
    return value


class WorldMirror(nn.Module):
    compute_dtype = torch.float32

    def __init__(self, cfg: WorldMirrorConfig):
        super().__init__()
        self.config = cfg
        self.patch_size = cfg.patch_size
        D2 = 2 * cfg.embed_dim
        self.visual_geometry_transformer = Aggregator(cfg)
        if cfg.enable_cam:
            self.cam_head = CameraHead(D2, cfg.camera_head)
        dpt = lambda out_dim, act, mask=False: DPTHead(D2, cfg.patch_size, cfg.dpt, cfg.dpt.features,
                                                       cfg.dpt.out_channels, out_dim, act, mask_channel=mask)
        if cfg.enable_pts:
            self.pts_head = dpt(4, "inv_log")
        if cfg.enable_depth:
            self.depth_head = dpt(2, "exp", cfg.enable_depth_mask)
        if cfg.enable_norm:
            self.norm_head = dpt(4, "norm")
        if cfg.enable_gs:
            self.gs_head = DPTHead(D2, cfg.patch_size, cfg.dpt, cfg.gs_dim, cfg.gs_dpt.out_channels, 2, "exp",
                                   with_gs_features=True, mask_channel=cfg.enable_depth_mask)
            g = cfg.gs_renderer
            self.gs_renderer = GaussianHead(cfg.gs_feature_dim, g.sh_degree, g.voxel_size, g.enable_prune)

    @property
    def version(self) -> str:
        """Which WorldMirror this is: "worldmirror-1.0" or "worldmirror-2.0" (``config.VERSIONS``)."""
        return self.config.version

    @property
    def _param(self) -> torch.Tensor:
        return next(self.parameters())

    def fp32_modules(self) -> list[nn.Module]:
        """The layers kept in fp32 in bf16 mode (see the module docstring): the camera head's
        embeddings, modulation and predictor (its 4-block trunk, 201 M of the 1.26 B parameters,
        stores bf16 weights and adds to an fp32 residual stream like the aggregator: measured, the
        rotations move no more than with an fp32 trunk), each dense head's last (1x1) convolution
        (2.0: its whole ``output_conv2``),
        the LayerNorms that read an fp32 residual stream (``norm``/``norm1``/``norm2``; q/k norms
        act on bf16 heads), and 2.0's RoPE (its ``periods``: angles are computed in fp32)."""
        keep = []
        if hasattr(self, "cam_head"):
            keep += [m for name, m in self.cam_head.named_children() if name != "refine_net"]
        # 2.0 (a mask channel, thresholded by the pipeline) keeps its official fp32 islands: the whole
        # output_conv2 (3x3 conv, ReLU, 1x1 conv) of every dense head (SPEC-WM2 §5.5).
        last = slice(None) if self.config.enable_depth_mask else slice(-1, None)
        keep += [m for head in self.modules() if isinstance(head, DPTHead) for m in head.scratch.output_conv2[last]]
        keep += [m for m in self.modules() if isinstance(m, NormalizedRotaryEmbedding2D)]
        return keep + [m for name, m in self.named_modules() if isinstance(m, nn.LayerNorm)
                       and name.rsplit(".", 1)[-1] in ("norm", "norm1", "norm2")]

    def set_precision(self, dtype: torch.dtype) -> "WorldMirror":
        """``torch.float32`` (reference) or ``torch.bfloat16`` (fast path; see the module docstring).
        Converts the weights in place (also on the meta device, so that loading writes them directly
        in their final dtype) and returns the model. In bf16 every linear and convolution computes
        in its weight's dtype (inputs cast on entry; convolutions on channels-last maps); residual
        streams stay fp32."""
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"precision must be torch.float32 or torch.bfloat16, got {dtype}")
        for handle in getattr(self, "_precision_hooks", []):
            handle.remove()
        self.to(dtype)
        self._precision_hooks = []
        if dtype != torch.float32:
            for module in self.fp32_modules():
                module.float()
                self._precision_hooks.append(module.register_forward_pre_hook(_inputs_to_fp32))
            for module in self.modules():
                if isinstance(module, nn.Linear):
                    self._precision_hooks.append(module.register_forward_pre_hook(_inputs_to_weight_dtype))
                elif isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                    module.weight.data = module.weight.data.contiguous(memory_format=torch.channels_last)
                    self._precision_hooks.append(
                        module.register_forward_pre_hook(_inputs_to_weight_dtype_channels_last))
        self.compute_dtype = dtype
        return self

    def check_inputs(self, views, cond_flags) -> tuple[torch.Tensor, dict]:
        """Validate ``views``/``cond_flags``; return the image and the priors in use, on the model's device."""
        if not isinstance(views, dict):
            raise InputError(f"views must be a dict with keys among {list(VIEW_KEYS)}, got {type(views).__name__}")
        for key in views:
            if key not in VIEW_KEYS:
                hint = difflib.get_close_matches(str(key), VIEW_KEYS, n=1)
                raise InputError(f"unknown views key {key!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                                 + f"; accepted keys: {list(VIEW_KEYS)}")
        if "img" not in views:
            raise InputError("views must contain 'img' [B, S, 3, H, W] in [0, 1]")
        flags = _parse_flags(cond_flags)
        img = _as_tensor("img", views["img"])
        if img.dim() != 5 or img.shape[2] != 3:
            raise InputError(f"views['img'] must be [B, S, 3, H, W], got shape {list(img.shape)}")
        B, S, _, H, W = img.shape
        p = self.patch_size
        if B == 0 or S == 0 or H == 0 or W == 0 or H % p or W % p:
            raise InputError(f"image height and width must be positive multiples of {p}, got H={H}, W={W} "
                             f"(B={B}, S={S})")
        expected = {"camera_poses": (B, S, 4, 4), "camera_intrs": (B, S, 3, 3)}
        priors = {}
        for key, flag in zip(PRIOR_KEYS, flags):
            if flag and not self.config.enable_cond:
                raise InputError(f"cond_flags asks for {key!r} but this model was built with enable_cond=False")
            if flag and key not in views:
                raise InputError(f"cond_flags asks for {key!r} (flag {PRIOR_KEYS.index(key)} = 1) but views has no {key!r}")
            if key not in views:
                continue
            value = _as_tensor(key, views[key])
            if key == "depthmap":
                if value.dim() != 4 or tuple(value.shape[:2]) != (B, S) or 0 in value.shape[2:]:
                    raise InputError(f"views['depthmap'] must be [B={B}, S={S}, h, w], got shape {list(value.shape)}")
            elif tuple(value.shape) != expected[key]:
                raise InputError(f"views[{key!r}] must have shape {list(expected[key])}, got {list(value.shape)}")
            if flag:
                priors[key] = value.to(self._param.device)
        return img.to(device=self._param.device, dtype=torch.float32), priors

    def forward(self, views: dict, cond_flags=(0, 0, 0), merge_gaussians: bool | None = None, progress=None,
                gaussians: bool = True, frames_chunk: int | None = None) -> dict:
        """Run the model. All outputs are per view, in the frame of the predicted cameras:

        * ``camera_params`` [B,S,9]: world-to-camera ``[t, q (x,y,z,w), fov_v, fov_u]`` (radians)
        * ``camera_poses`` [B,S,4,4]: camera-to-world, OpenCV axes
        * ``camera_intrs`` [B,S,3,3]: pixels of the model input, principal point at (W/2, H/2)
        * ``depth`` [B,S,H,W,1] camera z-depth, ``pts3d`` [B,S,H,W,3] world points,
          ``normals`` [B,S,H,W,3] unit camera-frame normals, ``gs_depth`` [B,S,H,W,1];
          each with ``<key>_conf`` [B,S,H,W] >= 1; with ``enable_depth_mask`` (2.0) also
          ``depth_mask_logits``, ``depth_mask`` (its sigmoid) and the same for ``gs_depth`` [B,S,H,W]
        * ``splats``: a list of B dicts ``means [K,3]``, ``sh [K,(d+1)²,3]``, ``opacities [K]``,
          ``scales [K,3]`` (linear), ``quats [K,4]`` (w,x,y,z), after the voxel merge; with
          ``merge_gaussians=False`` one Gaussian per pixel in (view, row, column) order, plus the
          merge ``weights [N]`` (default: the config's ``gs_renderer.merge_in_model``, False for 2.0)

        ``gaussians=False`` skips the GS branch (no ``gs_depth``/``splats``), e.g. while it is frozen.
        ``frames_chunk``: views per dense-head pass (default: the config's ``frames_chunk_size``);
        numerically irrelevant, it bounds the heads' memory (see wm_core.memory).
        In training mode ``camera_steps`` (the camera vector after each refinement step) is added.
        ``progress(stage, fraction)``, if given, is called as stages start: "encoding", "heads"
        (fraction = heads done / heads), "merging".
        """
        report = progress or (lambda stage, fraction: None)
        img, priors = self.check_inputs(views, cond_flags)
        H, W = img.shape[-2:]
        agg = self.visual_geometry_transformer
        report("encoding", 0.0)
        token_list = agg(img, priors)
        start = agg.patch_start_idx
        dense = [(name, key) for name, key in (("pts_head", "pts3d"), ("depth_head", "depth"),
                                               ("norm_head", "normals"), ("gs_head", "gs_depth"))
                 if hasattr(self, name) and (gaussians or name != "gs_head")]
        out = {}
        if self.config.enable_cam:
            report("heads", 0.0)
            steps = self.cam_head(token_list[-1])
            out["camera_params"] = steps[-1]
            if self.training:  # every refinement step, for the camera loss
                out["camera_steps"] = steps
            out["camera_poses"], out["camera_intrs"] = camera_params_to_matrices(out["camera_params"], H, W)
        for done, (name, key) in enumerate(dense):
            report("heads", done / len(dense))
            head = getattr(self, name)
            out[key], out[key + "_conf"], *rest = head(token_list, img, start, frames_chunk)
            if head.mask_channel:
                logits = rest.pop(0)
                out[key + "_mask_logits"], out[key + "_mask"] = logits, torch.sigmoid(logits)
            gs_feat = rest
        if self.config.enable_gs and gaussians:
            report("merging", 0.0)
            merge = self.config.gs_renderer.merge_in_model if merge_gaussians is None else merge_gaussians
            out["splats"] = self.gs_renderer(gs_feat[0], img, out["gs_depth"], out["camera_poses"],
                                             out["camera_intrs"], merge=merge)
        return out if self.compute_dtype == torch.float32 else _outputs_to_fp32(out)
