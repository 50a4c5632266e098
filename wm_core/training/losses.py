"""Training losses (paper appendix "Training Losses"; SPEC §12.3 for the official code's variants).

Shapes: B batch, S views, H x W pixels. Points, depths and cameras are in the first view's
OpenCV frame with the scene scale normalised (see data.py). ``valid`` masks are bool [B,S,H,W].
Choices per term (where paper and official code differ):

* regression (points, depth, GS depth): the paper's confidence-weighted residual and gradient
  terms with ``-alpha log c`` (alpha 0.2), plus the official 98th-percentile trimming of residuals
  (stabilises early training on outliers);
* camera: Huber on the 9-d encoding [t, q (x,y,z,w, w >= 0), fov_v, fov_u] of the ground-truth
  world-to-camera, on every refinement step with weights 0.8^(steps-1-k) (VGGT; the official code
  supervises the last step only, which leaves the earlier steps unconstrained); frames with too
  few valid pixels are masked out one by one (the official check looks at the first view only,
  SPEC ODDITY-T4);
* normals: the angle loss mean(acos(cos)) on valid pixels; pseudo-normals from depth (plane fit by
  neighbour cross products) where a dataset has no normals;
* 3DGS: masked RGB L1 over context and novel views (+ LPIPS-VGG, weight 0.05, only when its weights
  are on this machine: ``load_lpips``), GS-depth regression (0.1), and the depth-gradient
  consistency (0.1) against the detached depth head on its top-30 % confidence pixels.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F

from ..models.cameras import rotmat_to_quat_xyzw


def _trimmed_mean(values: torch.Tensor, quantile: float = 0.98) -> torch.Tensor:
    """Mean of the values below their 98th percentile (all of them when there are few)."""
    values = values.clamp(max=100.0)
    if values.numel() > 1000:
        k = int(round(quantile * (values.numel() - 1))) + 1
        threshold = values.flatten().kthvalue(k).values
        kept = values[values < threshold]
        if kept.numel() > 1000:
            values = kept
    return values.mean()


def _spatial_gradients(x: torch.Tensor, valid: torch.Tensor):
    """Forward differences along W and H of x [N,H,W,C] with both pixels valid."""
    gx, gy = x[:, :, 1:] - x[:, :, :-1], x[:, 1:] - x[:, :-1]
    mx, my = valid[:, :, 1:] & valid[:, :, :-1], valid[:, 1:] & valid[:, :-1]
    return (gx, mx), (gy, my)


def regression_loss(pred, gt, conf, valid, alpha: float = 0.2, scales=(1, 2, 4, 8)) -> torch.Tensor:
    """Confidence-weighted regression of pred/gt [B,S,H,W,C] with confidence [B,S,H,W] (>= 1):
    ``c·|pred - gt| + c·|grad pred - grad gt| - alpha·log c`` over valid pixels, gradients at several
    strides. Returns 0 (with a graph) when nothing is valid."""
    if not valid.any():
        return (pred * 0).sum()
    residual = torch.nan_to_num((pred - gt).norm(dim=-1), nan=0.0, posinf=100.0).clamp(max=100.0)
    c = conf
    term = _trimmed_mean((c * residual - alpha * torch.log(c))[valid])
    flat = lambda t: t.flatten(0, 1)
    p, g, v, cf = flat(pred), flat(gt), flat(valid), flat(conf)
    grad_terms = []
    for s in scales:
        ps, gs, vs, cs = p[:, ::s, ::s], g[:, ::s, ::s], v[:, ::s, ::s], cf[:, ::s, ::s]
        for (dp, m), (dg, _) in zip(_spatial_gradients(ps, vs), _spatial_gradients(gs, vs)):
            if m.any():
                weight = cs[:, : m.shape[1], : m.shape[2]]
                grad_terms.append((weight * (dp - dg).norm(dim=-1).clamp(max=100.0))[m].mean())
    return term + (torch.stack(grad_terms).mean() if grad_terms else 0.0)


def camera_encoding(c2w: torch.Tensor, K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Ground-truth camera vector [..., 9] = world-to-camera [t, q (x,y,z,w; w >= 0), fov_v, fov_u]."""
    R = c2w[..., :3, :3].transpose(-1, -2)
    t = -(R @ c2w[..., :3, 3:4])[..., 0]
    fov_v = 2 * torch.atan(height / 2 / K[..., 1, 1])
    fov_u = 2 * torch.atan(width / 2 / K[..., 0, 0])
    return torch.cat([t, rotmat_to_quat_xyzw(R), fov_v[..., None], fov_u[..., None]], dim=-1)


def camera_loss(steps: list[torch.Tensor], target: torch.Tensor, frame_valid: torch.Tensor | None = None,
                gamma: float = 0.8, delta: float = 1.0):
    """Huber loss of each refinement step's camera vector [B,S,9] against ``target``, later steps
    weighted more, averaged over the frames where ``frame_valid`` [B,S] (all by default) holds;
    0 (with a graph) when no frame does."""
    if frame_valid is None:
        frame_valid = torch.ones(target.shape[:-1], dtype=torch.bool, device=target.device)
    n = len(steps)
    if not frame_valid.any():
        return sum(p.sum() * 0 for p in steps)
    return sum(gamma ** (n - 1 - k) * F.huber_loss(p[frame_valid], target[frame_valid], delta=delta)
               for k, p in enumerate(steps))


LPIPS_BACKBONE_FILES = {"vgg": "vgg16-397923af.pth", "alex": "alexnet-owt-7be5be79.pth"}


def load_lpips(net: str = "vgg"):
    """LPIPS (spatial map) when it can run offline: the ``lpips`` package and its backbone's
    ImageNet weights already in torch's hub cache (nothing is downloaded). Returns (module or None,
    a sentence for the log saying which and why)."""
    try:
        import lpips
    except ImportError:
        return None, "LPIPS off: the lpips package is not installed"
    weights = Path(torch.hub.get_dir()) / "checkpoints" / LPIPS_BACKBONE_FILES[net]
    if not weights.is_file():
        return None, f"LPIPS off: the {net} backbone weights are not at {weights} (nothing is downloaded)"
    module = lpips.LPIPS(net=net, spatial=True, verbose=False).eval().requires_grad_(False)
    return module, f"LPIPS on: {net} backbone from {weights}"


def masked_lpips(module, pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked mean of the spatial LPIPS map of pred/gt [N,H,W,3] in [0, 1] (mask [N,H,W])."""
    to_net = lambda x: x.permute(0, 3, 1, 2) * 2 - 1
    dist = module(to_net(pred), to_net(gt))[:, 0]
    return (dist * mask).sum() / mask.sum().clamp_min(1)


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor, valid: torch.Tensor):
    """Pseudo ground-truth normals from z-depth [N,H,W] (camera frame, facing the camera) by crossing
    horizontal and vertical neighbour differences of the back-projected points; returns (normals
    [N,H,W,3], valid [N,H,W]) — valid where the pixel and its four neighbours are."""
    N, H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype), torch.arange(W, dtype=depth.dtype), indexing="ij")
    u, v = u + 0.5, v + 0.5  # pixel centres
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    X = torch.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], dim=-1)
    dx = F.pad((X[:, :, 2:] - X[:, :, :-2]).permute(0, 3, 1, 2), (1, 1, 0, 0)).permute(0, 2, 3, 1)
    dy = F.pad((X[:, 2:] - X[:, :-2]).permute(0, 3, 1, 2), (0, 0, 1, 1)).permute(0, 2, 3, 1)
    n = torch.cross(dx, dy, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where(((n * X).sum(-1, keepdim=True) > 0), -n, n)  # face the camera
    ok = valid.clone()
    ok[:, :, 1:-1] &= valid[:, :, 2:] & valid[:, :, :-2]
    ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
    ok[:, :, [0, -1]] = False
    ok[:, [0, -1]] = False
    return n, ok


def normal_angle_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean angle (radians) between unit normals [...,3] over valid pixels (cosines clamped off ±1)."""
    if not valid.any():
        return (pred * 0).sum()
    cos = F.cosine_similarity(pred[valid], gt[valid], dim=-1).clamp(-0.999, 0.999)
    return torch.acos(cos).mean()


def masked_l1(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean absolute RGB error [...,3] over mask pixels (summed over channels)."""
    if not mask.any():
        return (pred * 0).sum()
    return (pred - gt).abs().sum(-1)[mask].mean()


def depth_gradient_consistency(rendered: torch.Tensor, reference: torch.Tensor, conf: torch.Tensor,
                               top: float = 0.3, valid: torch.Tensor | None = None) -> torch.Tensor:
    """|grad rendered - grad reference| on the pixels whose confidence is in the top ``top`` fraction
    (and ``valid``, e.g. where the rendering is opaque enough for its expected depth to mean
    something); depths [N,H,W], the reference detached (the depth head teaches the GS depth)."""
    reference = reference.detach()
    threshold = torch.quantile(conf.flatten(1).float(), 1 - top, dim=1)[:, None, None]
    mask = (conf >= threshold) if valid is None else (conf >= threshold) & valid
    terms = []
    for (dr, m), (dd, _) in zip(_spatial_gradients(rendered[..., None], mask), _spatial_gradients(reference[..., None], mask)):
        if m.any():
            terms.append((dr - dd).abs()[..., 0][m].mean())
    return torch.stack(terms).mean() if terms else (rendered * 0).sum()
