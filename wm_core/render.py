"""Differentiable 3D Gaussian splatting rasteriser in plain PyTorch (CPU path; gsplat on CUDA), used
by the Gaussian refinement (``reconstruction/gaussian_refine.py``), training (rendered views as a
loss) and evaluation (novel views).

``render`` draws 3D Gaussians into C pinhole cameras and returns RGB, expected depth and alpha.
Gradients reach every floating-point input (means, quats, scales, opacities, colors, viewmats, Ks,
background) through autograd; only the compositing of a chunk of tiles (``_Composite``) has its
backward written out.

Conventions (those of the gsplat call in SPEC §8.3):

* ``viewmats`` are world-to-camera 4x4, OpenCV camera axes (x right, y down, z forward).
* ``Ks`` are in pixels with the pixel-centre convention: pixel (i, j) (column, row) covers
  [i, i+1] x [j, j+1] and is sampled at its centre (i + 0.5, j + 0.5), so a centred principal
  point is (W/2, H/2). (gsplat samples pixel centres the same way.)
* ``quats`` are (w, x, y, z), any norm; ``scales`` are linear standard deviations;
  ``opacities`` in [0, 1].

Model, per camera:

1. Projection (EWA splatting). ``t = R_w2c X + t_w2c``; a Gaussian is culled unless
   ``near <= z <= far``. Its 3-D covariance ``R S S^T R^T`` is rotated into the camera and
   projected with the Jacobian of the pinhole map at the mean,
   ``J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]]``, where (as gsplat and 3DGS do) the
   ``x/z`` and ``y/z`` that enter J are clamped to the field of view plus a 30 % margin
   (``-(cx/fx + 0.3 W/(2 fx)) <= x/z <= (W - cx)/fx + 0.3 W/(2 fx)``, likewise in y); the mean
   itself is not clamped: ``(fx x/z + cx, fy y/z + cy)``. ``Sigma2d = J Sigma_c J^T + eps2d I``
   (gsplat's classic low-pass, no opacity compensation); culled if ``det(Sigma2d) <= 0``.
2. Per pixel centre p, in increasing camera z of the means (stable), with ``d = p - mean2d``:
   ``alpha_i = min(ALPHA_MAX, opacity_i exp(-0.5 d^T Sigma2d^-1 d))``; a Gaussian with
   ``alpha_i < 1/255`` is skipped; ``T`` starts at 1; if ``T (1 - alpha_i) < T_MIN`` the pixel is
   finished and this Gaussian is *not* composited (3DGS's rule); otherwise
   ``w_i = T alpha_i``, ``T <- T (1 - alpha_i)``.
3. Outputs: ``rgb = sum w_i c_i + T_final * background``; ``alpha = 1 - T_final``;
   ``expected_depth = (sum w_i z_i) / max(alpha, 1e-10)`` with z_i the camera-space z of the
   Gaussian's mean (gsplat's "RGB+ED", normalised by alpha): 0 where nothing is drawn, and only as
   reliable as alpha is large (divide by a tiny alpha and the depth is noisy).

Tiling: screen-space extents are exact, not a flat 3 sigma. A Gaussian can pass the 1/255 test only
where ``d^T Sigma2d^-1 d <= 2 ln(255 opacity)`` (at most 3.33 sigma), whose bounding box is
``|dx| <= k sqrt(Sigma2d_xx)``, ``|dy| <= k sqrt(Sigma2d_yy)`` with ``k = sqrt(2 ln(255 opacity))``
(recent gsplat can use the same opacity-aware box). Gaussians are binned to every ``tile_size`` tile that
box touches, so the result is exactly the dense per-pixel formula above whatever the tile size:
tiling only saves work. (With a flat 3-sigma box, as in 3DGS, a Gaussian still contributes beyond
3 sigma inside the tiles its box touches but not in the others, so images depend on the tiling.)
gsplat's extra ``sigma < 0`` skip is not needed: Sigma2d^-1 is positive definite by construction.

Tiles are composited in vectorised chunks of at most ``CHUNK_ELEMENTS`` pixel-Gaussian pairs
(tiles sorted by their Gaussian count K and padded to the chunk's largest): the exponent
``log(opacity) - 0.5 d^T Sigma2d^-1 d`` for all [tiles, tile_pixels, K] pairs is one float64 matrix
product (the quadratic form expanded about each tile's centre, so float32 renders lose nothing to
the expansion), then alpha, transmittance (``cumprod`` along K) and the weighted sums follow in
the input dtype. The backward pass recomputes each chunk's forward from its per-tile inputs and
applies the compositing's gradient formulas directly (``_Composite``), so memory stays at about one
chunk's intermediates plus the per-Gaussian tensors whatever the image, and a backward costs about
two forwards.
"""

from __future__ import annotations

import math

import torch

from .geometry import SH_C0
from .models.cameras import quat_xyzw_to_rotmat

ALPHA_MAX = 0.99  # 3DGS; gsplat's CUDA kernels use 0.999
ALPHA_MIN = 1.0 / 255.0
LOG_ALPHA_MIN = math.log(ALPHA_MIN)
T_MIN = 1e-4  # stop when T * (1 - alpha) < T_MIN (3DGS; gsplat stops at <= 1e-4)
DEPTH_EPS = 1e-10  # gsplat's clamp of alpha in the expected-depth normalisation
CHUNK_ELEMENTS = 1 << 21  # pixel-Gaussian pairs composited per vectorised chunk


def project_gaussians(means, quats, scales, viewmats, Ks, width, height, near=0.01, far=1e10, eps2d=0.3):
    """EWA projection into C cameras (module docstring, step 1).

    Returns ``means2d [C,N,2]`` (pixels, pixel-centre convention), ``conics [C,N,3]`` (the upper
    triangle a, b, c of ``Sigma2d^-1``), ``cov2d [C,N,2,2]`` (with eps2d), ``depths [C,N]``
    (camera z) and ``valid [C,N]`` (near/far, positive determinant, finite).
    """
    R = viewmats[:, :3, :3]
    t = viewmats[:, :3, 3]
    mean_c = torch.einsum("cij,nj->cni", R, means) + t[:, None, :]  # [C,N,3]
    M = quat_xyzw_to_rotmat(quats[:, [1, 2, 3, 0]]) * scales[:, None, :]  # R diag(s): columns scaled
    cov_w = M @ M.transpose(-1, -2)  # [N,3,3]
    cov_c = torch.einsum("cij,njk,clk->cnil", R, cov_w, R)  # R cov R^T

    x, y, z = mean_c.unbind(-1)
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    valid = (z >= near) & (z <= far)
    z_safe = torch.where(valid, z, torch.ones_like(z))  # keep culled entries finite
    rz = 1.0 / z_safe
    lim_x_pos = (width - cx) / fx + 0.3 * (0.5 * width / fx)
    lim_x_neg = cx / fx + 0.3 * (0.5 * width / fx)
    lim_y_pos = (height - cy) / fy + 0.3 * (0.5 * height / fy)
    lim_y_neg = cy / fy + 0.3 * (0.5 * height / fy)
    tx = z_safe * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x * rz))
    ty = z_safe * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y * rz))
    zero = torch.zeros_like(x)
    J = torch.stack([fx * rz, zero, -fx * tx * rz * rz, zero, fy * rz, -fy * ty * rz * rz], dim=-1)
    J = J.reshape(J.shape[:-1] + (2, 3))
    cov2d = J @ cov_c @ J.transpose(-1, -2)
    cov2d = cov2d + eps2d * torch.eye(2, dtype=cov2d.dtype, device=cov2d.device)
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)

    a, b, c = cov2d[..., 0, 0], cov2d[..., 0, 1], cov2d[..., 1, 1]
    det = a * c - b * b
    valid = valid & (det > 0) & torch.isfinite(det) & torch.isfinite(means2d).all(-1)
    det_safe = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)
    return means2d, conics, cov2d, z, valid


def _pixel_features(tile_size, device):
    """[P,6] float64 ``(u^2, v^2, u v, u, v, 1)`` of a tile's pixel centres relative to its centre."""
    ly, lx = torch.meshgrid(torch.arange(tile_size, device=device, dtype=torch.float64),
                            torch.arange(tile_size, device=device, dtype=torch.float64), indexing="ij")
    u = lx.reshape(-1) + 0.5 - 0.5 * tile_size
    v = ly.reshape(-1) + 0.5 - 0.5 * tile_size
    return torch.stack([u * u, v * v, u * v, u, v, torch.ones_like(u)], dim=-1)


def _log_alpha_coefficients(offset, conics, log_opac):
    """[...,6] float64 coefficients q with ``log(opacity) - sigma = features(u, v) . q``.

    ``sigma = 0.5 d^T Sigma2d^-1 d`` with ``d = (u, v) - offset``: offset is the mean relative to
    the tile centre, conics (a, b, c) the upper triangle of ``Sigma2d^-1``. Expanding the quadratic
    form turns the per-pixel, per-Gaussian exponent into one small matrix product (done in float64,
    so the expansion costs no precision in float32 renders).
    """
    m, n = offset.unbind(-1)
    a, b, c = conics.unbind(-1)
    const = log_opac - (0.5 * a * m * m + b * m * n + 0.5 * c * n * n)
    return torch.stack([-0.5 * a, -0.5 * c, -b, a * m + b * n, b * m + c * n, const], dim=-1)


def _composite_parts(pixfeat, coef, feats):
    """The forward quantities of one chunk (``_Composite``): alpha, the unclamped exp, which pairs pass
    the 1/255 test, T before each Gaussian, the early-stop mask (None when no pixel stops), the
    weights and T_final, all [B,P,K] but T_final [B,P]."""
    log_alpha = torch.matmul(pixfeat, coef.transpose(1, 2)).to(feats.dtype)  # [B,P,K]
    inside = log_alpha >= LOG_ALPHA_MIN
    # (clamped before exp: far-off pairs would otherwise make float denormals, which are slow)
    raw = torch.exp(log_alpha.clamp(min=LOG_ALPHA_MIN))
    alpha = torch.where(inside, raw.clamp(max=ALPHA_MAX), 0.0)
    trans = torch.cumprod(1.0 - alpha, dim=-1)  # T after each Gaussian, were none stopped
    before = torch.cat([torch.ones_like(trans[..., :1]), trans[..., :-1]], dim=-1)
    weights = alpha * before
    keep = None
    if bool((trans[..., -1] < T_MIN).any()):
        # early stop: trans never increases, so what 3DGS composites is the prefix trans >= T_MIN
        keep = trans >= T_MIN
        weights = torch.where(keep, weights, 0.0)
        n_kept = keep.sum(-1, keepdim=True)
        last = trans.gather(-1, (n_kept - 1).clamp_min(0))[..., 0]
        t_final = torch.where(n_kept[..., 0] > 0, last, 1.0)
    else:
        t_final = trans[..., -1]
    return alpha, raw, inside, before, keep, weights, t_final


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of one chunk of B tiles (module docstring, step 2).

    pixfeat [P,6] (``_pixel_features``); per tile its K Gaussians in depth order: coef [B,K,6]
    (``_log_alpha_coefficients``; padding has a constant of -1e4) and feats [B,K,F] (what is
    composited: rgb and z). Returns ``(sum_i w_i feats_i [B,P,F], T_final [B,P])``.

    The backward is written out and recomputes the forward from the inputs, so no [B,P,K]
    intermediate outlives its chunk. With w_i = a_i T_i over the composited Gaussians,
    out = sum_i w_i f_i and T_final = prod_i (1 - a_i), given the output gradients g and g_T:
    dL/df_i = w_i g; with c_i = f_i . g, dL/da_i = c_i T_i - (sum_{j>i} c_j w_j + g_T T_final) / (1 - a_i);
    dL/dlog a_i = a_i dL/da_i where a_i is neither clamped at ALPHA_MAX nor below 1/255; the
    coefficients' gradient is pixfeat^T (dL/dlog a) (log a is linear in them).
    """

    @staticmethod
    def forward(ctx, pixfeat, coef, feats):
        _, _, _, _, _, weights, t_final = _composite_parts(pixfeat, coef, feats)
        ctx.save_for_backward(pixfeat, coef, feats)
        return weights @ feats, t_final

    @staticmethod
    def backward(ctx, g_out, g_final):
        pixfeat, coef, feats = ctx.saved_tensors
        alpha, raw, inside, before, keep, weights, t_final = _composite_parts(pixfeat, coef, feats)
        g_feats = weights.transpose(1, 2) @ g_out  # [B,K,F]
        c = g_out @ feats.transpose(1, 2)  # [B,P,K]
        cw = c * weights
        later = cw.sum(-1, keepdim=True) - torch.cumsum(cw, dim=-1)  # sum over j > i
        g_alpha = c * before - (later + (g_final * t_final)[..., None]) / (1.0 - alpha)
        live = inside & (raw < ALPHA_MAX) if keep is None else inside & (raw < ALPHA_MAX) & keep
        g_log = torch.where(live, g_alpha * alpha, 0.0)
        g_coef = g_log.transpose(1, 2).to(pixfeat.dtype) @ pixfeat  # [B,K,6]
        return None, g_coef, g_feats


def _gsplat_rasterization(*tensors):
    """gsplat's ``rasterization`` when every tensor is on CUDA and gsplat imports, else None."""
    if not all(t.is_cuda for t in tensors):
        return None
    try:
        from gsplat import rasterization
    except ImportError:
        return None
    return rasterization


def rasteriser(device) -> str:
    """Which rasteriser ``render`` uses for tensors on ``device``: "gsplat" or "pytorch"."""
    on_cuda = torch.device(device).type == "cuda"
    return "gsplat" if on_cuda and _gsplat_rasterization(torch.empty(0, device=device)) is not None else "pytorch"


def render(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near=0.01, far=1e10,
           eps2d=0.3, background=None, tile_size=16, sh_degree=None, return_meta=False):
    """Render N Gaussians into C cameras (conventions and exact formulas: module docstring).

    means [N,3], quats [N,4] (w,x,y,z, normalised here), scales [N,3] (linear), opacities [N] in
    [0,1]; colors [N,3] RGB, or with ``sh_degree=0`` SH DC coefficients [N,3] or [N,1,3] evaluated as
    ``max(0.5 + SH_C0 * sh, 0)`` (gsplat); viewmats [C,4,4] world-to-camera (OpenCV axes);
    Ks [C,3,3] (pixels, pixel-centre convention); background None (black), [3] or [C,3].

    Returns ``rgb [C,H,W,3]``, ``expected_depth [C,H,W,1]`` = sum(w z) / max(alpha, 1e-10) (0 where
    nothing is drawn), ``alpha [C,H,W,1]`` = 1 - final transmittance. On CUDA with gsplat importable
    this calls gsplat instead (same conventions; its kernel caps alpha at 0.999 rather than 0.99).
    With ``return_meta`` a fourth value, ``{"means2d": [C,N,2], "visible": [C,N] bool}``: the
    projected means (pixels; their ``.grad`` is filled by a backward pass, the screen-space gradient
    3DGS densifies by) and which Gaussians reach a pixel of each camera.
    """
    width, height, tile_size = int(width), int(height), int(tile_size)
    N = means.shape[0]
    C = viewmats.shape[0]
    if means.shape != (N, 3) or quats.shape != (N, 4) or scales.shape != (N, 3):
        raise ValueError(f"means [N,3], quats [N,4], scales [N,3] expected, got {tuple(means.shape)}, "
                         f"{tuple(quats.shape)}, {tuple(scales.shape)}")
    opacities = opacities.reshape(N)
    if sh_degree is None:
        if colors.shape != (N, 3):
            raise ValueError(f"colors [N,3] expected (RGB), got {tuple(colors.shape)}")
    elif sh_degree == 0:
        if colors.dim() == 3:
            colors = colors[:, 0]
        if colors.shape != (N, 3):
            raise ValueError(f"SH DC colors [N,3] or [N,K,3] expected, got {tuple(colors.shape)}")
    else:
        raise NotImplementedError("only sh_degree None (RGB) or 0 (DC) is supported")
    if viewmats.shape != (C, 4, 4) or Ks.shape != (C, 3, 3):
        raise ValueError(f"viewmats [C,4,4] and Ks [C,3,3] expected, got {tuple(viewmats.shape)}, "
                         f"{tuple(Ks.shape)}")
    if width <= 0 or height <= 0 or tile_size <= 0:
        raise ValueError(f"width, height and tile_size must be positive, got {width}, {height}, {tile_size}")
    bg = None
    if background is not None:
        bg = torch.as_tensor(background, dtype=means.dtype, device=means.device).expand(C, 3)

    # ---- CUDA: gsplat (SPEC §8.3). Kept minimal; the PyTorch path below is the reference. ----
    rasterization = _gsplat_rasterization(means, quats, scales, opacities, colors, viewmats, Ks)
    if rasterization is not None:
        out, alpha, info = rasterization(
            means, quats, scales, opacities, colors if sh_degree is None else colors[:, None, :], viewmats, Ks,
            width, height, near_plane=near, far_plane=far, eps2d=eps2d, sh_degree=sh_degree, packed=not return_meta,
            tile_size=tile_size, render_mode="RGB+ED", rasterize_mode="classic", camera_model="pinhole")
        rgb = out[..., :3] if bg is None else out[..., :3] + (1.0 - alpha) * bg[:, None, None, :]
        if not return_meta:
            return rgb, out[..., 3:4], alpha
        means2d, radii = info["means2d"], info["radii"]  # unpacked: [C,N,2] and [C,N] or [C,N,2]
        if means2d.requires_grad:
            means2d.retain_grad()
        visible = (radii > 0).all(-1) if radii.dim() == 3 else radii > 0
        return rgb, out[..., 3:4], alpha, {"means2d": means2d, "visible": visible}
    # ---- end of the gsplat branch ----

    if sh_degree == 0:
        colors = torch.clamp_min(0.5 + SH_C0 * colors, 0.0)
    means2d, conics, cov2d, depths, valid = project_gaussians(
        means, quats, scales, viewmats, Ks, width, height, near, far, eps2d)
    if return_meta and means2d.requires_grad:
        means2d.retain_grad()
    valid = valid & (opacities >= ALPHA_MIN)[None, :] & torch.isfinite(opacities)[None, :]

    # Visible (camera, Gaussian) entries in increasing depth (stable: ties keep Gaussian order).
    cam_id, gid = valid.nonzero(as_tuple=True)
    order = torch.sort(depths.detach()[cam_id, gid], stable=True).indices
    cam_id, gid = cam_id[order], gid[order]
    m2d = means2d[cam_id, gid]  # [M,2]
    con = conics[cam_id, gid]
    opa = opacities[gid]
    feats = torch.cat([colors[gid], depths[cam_id, gid][:, None]], dim=-1)  # [M,4] rgb + z

    # Exact screen-space box of the alpha >= 1/255 region, binned to tiles.
    with torch.no_grad():
        k = torch.sqrt(2.0 * torch.log((255.0 * opa.detach()).clamp_min(1.0)))
        var = cov2d.detach()[cam_id, gid]
        rx = k * var[:, 0, 0].sqrt() * 1.001 + 1e-3
        ry = k * var[:, 1, 1].sqrt() * 1.001 + 1e-3
        cxy = m2d.detach()
        ntx, nty = -(-width // tile_size), -(-height // tile_size)
        # pixel centres lie in [0.5, W - 0.5]: a box outside that covers none
        hit = (cxy[:, 0] + rx >= 0.5) & (cxy[:, 0] - rx <= width - 0.5)
        hit &= (cxy[:, 1] + ry >= 0.5) & (cxy[:, 1] - ry <= height - 0.5)
        x0 = ((cxy[:, 0] - rx).clamp(0, width) / tile_size).floor().long().clamp(0, ntx - 1)
        x1 = ((cxy[:, 0] + rx).clamp(0, width) / tile_size).floor().long().clamp(0, ntx - 1)
        y0 = ((cxy[:, 1] - ry).clamp(0, height) / tile_size).floor().long().clamp(0, nty - 1)
        y1 = ((cxy[:, 1] + ry).clamp(0, height) / tile_size).floor().long().clamp(0, nty - 1)
        nx, ny = x1 - x0 + 1, y1 - y0 + 1
        counts = torch.where(hit, nx * ny, torch.zeros_like(nx))
        src = torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)  # [pairs]
        local = torch.arange(len(src), device=src.device) - (torch.cumsum(counts, 0) - counts)[src]
        tile_x = x0[src] + local % nx[src]
        tile_y = y0[src] + local // nx[src]
        key = (cam_id[src] * nty + tile_y) * ntx + tile_x
        key, perm = torch.sort(key, stable=True)  # grouped by tile, depth order kept inside
        src = src[perm]
        tiles, tile_counts = torch.unique_consecutive(key, return_counts=True)
        tile_start = torch.cumsum(tile_counts, 0) - tile_counts
        by_size = torch.argsort(tile_counts, descending=True, stable=True)

    P = tile_size * tile_size
    pixfeat = _pixel_features(tile_size, means.device)
    ly = torch.arange(P, device=means.device) // tile_size
    lx = torch.arange(P, device=means.device) % tile_size
    m2d64, con64, logop64 = m2d.double(), con.double(), torch.log(opa).double()

    pixel_ids, values = [], []
    counts_sorted = tile_counts[by_size].tolist()
    i = 0
    while i < len(counts_sorted):  # chunks of tiles with similar K (sorted by K, padded to the first)
        kmax = counts_sorted[i]
        sel = by_size[i:i + max(1, CHUNK_ELEMENTS // (P * kmax))]
        i += len(sel)
        with torch.no_grad():
            t_cam, t_rest = tiles[sel] // (ntx * nty), tiles[sel] % (ntx * nty)
            t_y, t_x = t_rest // ntx, t_rest % ntx
            slot = torch.arange(kmax, device=means.device)
            inside = slot[None, :] < tile_counts[sel][:, None]  # [B,K]
            idx = src[(tile_start[sel][:, None] + slot[None, :]).clamp_max(len(src) - 1)]
            centre = torch.stack([t_x, t_y], dim=-1).double() * tile_size + 0.5 * tile_size  # [B,2]
            px = t_x[:, None] * tile_size + lx[None, :]  # [B,P]
            py = t_y[:, None] * tile_size + ly[None, :]
            in_img = (px < width) & (py < height)
        coef = _log_alpha_coefficients(m2d64[idx] - centre[:, None, :], con64[idx],
                                       torch.where(inside, logop64[idx], -1e4))
        out, t_final = _Composite.apply(pixfeat, coef, feats[idx])
        pixel_ids.append(((t_cam[:, None] * height + py) * width + px)[in_img])
        values.append(torch.cat([out, t_final[..., None]], dim=-1)[in_img])

    base = torch.zeros(C * height * width, 5, dtype=means.dtype, device=means.device)
    base[:, 4] = 1.0
    if values:
        flat = base.index_copy(0, torch.cat(pixel_ids), torch.cat(values))
    else:  # nothing drawn: still a graph to the inputs, with zero gradients
        flat = base + 0.0 * feats.sum() + 0.0 * m2d.sum() + 0.0 * con.sum() + 0.0 * opa.sum()
    flat = flat.reshape(C, height, width, 5)
    t_final = flat[..., 4:5]
    alpha = 1.0 - t_final
    rgb = flat[..., :3]
    if bg is not None:
        rgb = rgb + t_final * bg[:, None, None, :]
    depth = flat[..., 3:4] / alpha.clamp_min(DEPTH_EPS)
    if not return_meta:
        return rgb, depth, alpha
    visible = torch.zeros(C, N, dtype=torch.bool, device=means.device)
    visible[cam_id[hit], gid[hit]] = True
    return rgb, depth, alpha, {"means2d": means2d, "visible": visible}


__all__ = ["render", "rasteriser", "project_gaussians", "ALPHA_MAX", "ALPHA_MIN", "T_MIN"]
