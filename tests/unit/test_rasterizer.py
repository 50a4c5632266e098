"""The PyTorch Gaussian rasteriser (wm_core.render) against a dense reference written
here: every Gaussian at every pixel centre, composited one Gaussian at a time, no tiles."""

import sys
import types

import pytest
import torch

from wm_core.geometry import SH_C0
from wm_core.render import render

ALPHA_MAX, ALPHA_MIN, T_MIN = 0.99, 1.0 / 255.0, 1e-4


# ------------------------------------------------------------------------------------------------
# Dense reference
# ------------------------------------------------------------------------------------------------

def ref_rotation(quats):
    """(w, x, y, z) -> R = (w^2 - v.v) I + 2 v v^T + 2 w [v]_x (a different form from the module's)."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, v = q[:, 0], q[:, 1:]
    skew = torch.zeros(len(q), 3, 3, dtype=q.dtype)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    skew = skew - skew.transpose(1, 2)
    eye = torch.eye(3, dtype=q.dtype)
    return ((w * w - (v * v).sum(-1))[:, None, None] * eye + 2 * v[:, :, None] * v[:, None, :]
            + 2 * w[:, None, None] * skew)


def ref_render(means, quats, scales, opacities, colors, viewmats, Ks, W, H, near=0.01, far=1e10, eps2d=0.3,
               background=None, stats=None):
    R = ref_rotation(quats)
    cov = R @ torch.diag_embed(scales * scales) @ R.transpose(1, 2)
    v, u = torch.meshgrid(torch.arange(H, dtype=means.dtype) + 0.5, torch.arange(W, dtype=means.dtype) + 0.5,
                          indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1)], -1)
    rgbs, depths, alphas = [], [], []
    for c in range(len(viewmats)):
        Rv, tv, K = viewmats[c, :3, :3], viewmats[c, :3, 3], Ks[c]
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        X = means @ Rv.T + tv
        rgb = torch.zeros(H * W, 3, dtype=means.dtype)
        acc_z = torch.zeros(H * W, dtype=means.dtype)
        T = torch.ones(H * W, dtype=means.dtype)
        done = torch.zeros(H * W, dtype=torch.bool)
        for g in torch.sort(X[:, 2].detach(), stable=True).indices.tolist():
            x, y, z = X[g]
            if not (near <= z.item() <= far):
                continue
            # Jacobian at the mean with gsplat's field-of-view clamp of x/z, y/z
            ux = torch.clamp(x / z, -(cx / fx + 0.15 * W / fx), (W - cx) / fx + 0.15 * W / fx)
            uy = torch.clamp(y / z, -(cy / fy + 0.15 * H / fy), (H - cy) / fy + 0.15 * H / fy)
            J = torch.stack([torch.stack([fx / z, 0 * z, -fx * ux / z]), torch.stack([0 * z, fy / z, -fy * uy / z])])
            S = J @ Rv @ cov[g] @ Rv.T @ J.T + eps2d * torch.eye(2, dtype=means.dtype)
            if torch.linalg.det(S).item() <= 0:
                continue
            mean2d = torch.stack([fx * x / z + cx, fy * y / z + cy])
            d = pix - mean2d
            power = -0.5 * ((d @ torch.linalg.inv(S)) * d).sum(-1)
            a = torch.clamp(opacities[g] * torch.exp(power), max=ALPHA_MAX)
            use = (a >= ALPHA_MIN) & ~done
            T_next = T * (1 - a)
            stop = use & (T_next < T_MIN)
            done = done | stop
            use = use & ~stop
            if stats is not None and bool(use.any()) and bool((ux != x / z) | (uy != y / z)):
                stats["clamped"] = stats.get("clamped", 0) + 1  # drawn with a field-of-view-clamped J
            w = torch.where(use, T * a, torch.zeros_like(a))
            rgb = rgb + w[:, None] * colors[g]
            acc_z = acc_z + w * z
            T = torch.where(use, T_next, T)
        alpha = 1 - T
        if stats is not None:
            stats["stopped"] = stats.get("stopped", 0) + int(done.sum())
        if background is not None:
            rgb = rgb + T[:, None] * torch.as_tensor(background, dtype=means.dtype).expand(len(viewmats), 3)[c]
        rgbs.append(rgb.reshape(H, W, 3))
        depths.append((acc_z / alpha.clamp_min(1e-10)).reshape(H, W, 1))
        alphas.append(alpha.reshape(H, W, 1))
    return torch.stack(rgbs), torch.stack(depths), torch.stack(alphas)


# ------------------------------------------------------------------------------------------------
# Scenes
# ------------------------------------------------------------------------------------------------

W, H = 45, 37  # partial tiles on the right and bottom with 16-pixel tiles


def look_at(centre, target):
    """world-to-camera 4x4 (OpenCV axes) for a camera at centre looking at target, world -y up."""
    centre, target = torch.tensor(centre, dtype=torch.float64), torch.tensor(target, dtype=torch.float64)
    z = (target - centre) / (target - centre).norm()
    x = torch.linalg.cross(torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64), z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])  # rows: camera axes in world
    M = torch.eye(4, dtype=torch.float64)
    M[:3, :3], M[:3, 3] = R, -R @ centre
    return M


def scene(seed, n=70, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    fx, fy = 40.0 + 5 * r(1).item(), 38.0 + 5 * r(1).item()
    K0 = torch.tensor([[fx, 0, W / 2 + 1.3], [0, fy, H / 2 - 0.7], [0, 0, 1]], dtype=torch.float64)
    K1 = torch.tensor([[fx * 0.9, 0, W / 2 - 2.1], [0, fy * 1.1, H / 2 + 1.4], [0, 0, 1]], dtype=torch.float64)
    viewmats = torch.stack([torch.eye(4, dtype=torch.float64), look_at([1.2, -0.4, -0.5], [0.0, 0.0, 3.5])])
    # random Gaussians in front of camera 0, some off screen (|x/z| up to ~0.9 > the ~0.55 half fov)
    z = 1.0 + 5.0 * r(n)
    xy = (r(n, 2) * 2 - 1) * 0.9 * z[:, None]
    means = torch.cat([xy, z[:, None]], 1)
    scales = 0.03 + 0.25 * r(n, 3) ** 2
    opac = 0.02 + 0.98 * r(n)
    k = 0
    # straddling 16-pixel tile borders in camera 0 (mean2d exactly on x = 16 / y = 16 / the corner)
    for px, py in [(16.0, 10.0), (32.0, 16.0), (16.0, 16.0), (40.0, 32.0)]:
        zz = 2.0 + k
        means[k] = torch.tensor([(px - K0[0, 2]) * zz / fx, (py - K0[1, 2]) * zz / fy, zz])
        k += 1
    means[k:k + 3, 2] = torch.tensor([-1.0, 0.005, -0.2])  # behind camera 0, inside near
    k += 3
    # an opaque stack: transmittance falls below 1e-4 and compositing stops (alpha clamp 0.99 too)
    for j in range(5):
        means[k] = torch.tensor([0.3, -0.2, 2.5 + 0.3 * j])
        scales[k], opac[k] = torch.tensor([0.25, 0.2, 0.1]), 0.999 - 0.001 * j
        k += 1
    opac[k], opac[k + 1] = 0.002, 1.0 / 255.0 + 1e-4  # below / just above the alpha threshold
    k += 2
    scales[k] = torch.tensor([1.5, 0.05, 0.4])  # large and thin, across many tiles
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    colors = r(n, 3)
    ts = [means, quats, scales, opac, colors, viewmats, torch.stack([K0, K1])]
    return [t.to(dtype) for t in ts]


def close(a, b, atol):
    err = (a - b).abs().max().item()
    assert err <= atol, f"max abs error {err:.3g} > {atol:.3g}"


# ------------------------------------------------------------------------------------------------
# Tests
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2, 4])
def test_forward_matches_dense_reference(seed):
    args = scene(seed, dtype=torch.float64)
    stats = {}
    ref = ref_render(*args, W, H, stats=stats)
    assert stats["stopped"] > 0  # the opaque stack ends compositing early (T < 1e-4) at some pixels
    assert stats["clamped"] > 0  # some Gaussians far off screen still reach it
    # float64: the same function to rounding
    out = render(*args, W, H)
    assert [tuple(o.shape) for o in out] == [(2, H, W, 3), (2, H, W, 1), (2, H, W, 1)]
    for a, b in zip(out, ref):
        close(a, b, 1e-9)
    # float32 against the float64 reference: rgb, alpha to 1e-5; expected depth to 1e-5 relative,
    # weighted by alpha (the depth of a faint pixel is only as exact as its alpha)
    rgb, depth, alpha = render(*[a.float() for a in args], W, H)
    close(rgb, ref[0], 1e-5)
    close(alpha, ref[2], 1e-5)
    drawn = ref[2] > 0
    assert ((depth - ref[1]).abs() * ref[2])[drawn].max() <= 1e-5 * ref[1][drawn].min()
    assert (alpha > 0).float().mean() > 0.3 and (alpha == 0).any()  # the scene draws, and not everywhere


def test_tile_size_does_not_change_the_image():
    args = scene(3)
    base = render(*args, W, H, tile_size=16)
    for ts in (1, 5, 8, 64):
        for a, b in zip(render(*args, W, H, tile_size=ts), base):
            close(a, b, 1e-6)


@pytest.mark.parametrize("dtype,rtol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_gradients_match_dense_reference(dtype, rtol):
    args = scene(4, n=40, dtype=dtype)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=dtype)
    g = torch.Generator().manual_seed(11)
    weights = [torch.rand(2, H, W, k, generator=g, dtype=torch.float64).to(dtype) for k in (3, 1, 1)]

    def grads(fn):
        inputs = [a.clone().requires_grad_(True) for a in args] + [bg.clone().requires_grad_(True)]
        rgb, depth, alpha = fn(*inputs[:7], W, H, background=inputs[7])
        loss = (rgb * weights[0]).sum() + 0.1 * (depth * weights[1]).sum() + (alpha * weights[2]).sum()
        loss.backward()
        return [i.grad for i in inputs]

    names = ["means", "quats", "scales", "opacities", "colors", "viewmats", "Ks", "background"]
    for name, a, b in zip(names, grads(render), grads(ref_render)):
        assert a is not None and torch.isfinite(a).all(), name
        scale = b.abs().max().item()
        assert scale > 0, name
        err = (a - b).abs().max().item()
        assert err <= rtol * scale, f"{name}: max error {err:.3g} vs max |grad| {scale:.3g}"


def test_chunking_changes_nothing(monkeypatch):
    """One tile per chunk (no padding) and a few tiles per chunk (padding) against one chunk."""
    import wm_core.render as rasterizer

    args = scene(9, n=40)

    def run():
        inputs = [a.clone().requires_grad_(True) for a in args]
        out = render(*inputs, W, H)
        sum((o * (k + 1)).sum() for k, o in enumerate(out)).backward()
        return [o.detach() for o in out] + [i.grad for i in inputs]

    base = run()
    for chunk in (1, 20000):  # [1,K] chunks; [5-7,K]
        monkeypatch.setattr(rasterizer, "CHUNK_ELEMENTS", chunk)
        for a, b in zip(run(), base):
            close(a, b, 1e-5 * max(1.0, b.abs().max().item()))


def test_gradients_match_finite_differences():
    g = torch.Generator().manual_seed(5)
    n = 5
    means = torch.cat([(torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 2.0,
                       2 + torch.rand(n, 1, generator=g, dtype=torch.float64) * 2], 1)
    inputs = [means, torch.randn(n, 4, generator=g, dtype=torch.float64),
              0.1 + 0.2 * torch.rand(n, 3, generator=g, dtype=torch.float64),
              0.3 + 0.5 * torch.rand(n, generator=g, dtype=torch.float64),
              torch.rand(n, 3, generator=g, dtype=torch.float64)]
    inputs = [t.requires_grad_(True) for t in inputs]
    viewmats = torch.eye(4, dtype=torch.float64)[None]
    Ks = torch.tensor([[[15.0, 0, 10.0], [0, 15.0, 8.5], [0, 0, 1]]], dtype=torch.float64)

    weights = [torch.rand(1, 17, 20, k, generator=g, dtype=torch.float64) for k in (3, 1, 1)]

    def f(*ins):  # one random projection of all outputs: one backward per check
        rgb, depth, alpha = render(*ins, viewmats, Ks, 20, 17, tile_size=8)
        return (rgb * weights[0]).sum() + (depth * weights[1]).sum() + (alpha * weights[2]).sum()

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_isotropic_gaussian_straight_ahead():
    """sigma_px^2 = (f s / z)^2 + eps2d, centred on the principal point, peak alpha = opacity."""
    w, h, f, s, z, op = 33, 25, 30.0, 0.2, 3.0, 0.8
    K = torch.tensor([[[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]]])  # centre of pixel (16, 12)
    args = [torch.tensor([[0.0, 0.0, z]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), s),
            torch.tensor([op]), torch.tensor([[1.0, 0.5, 0.25]]), torch.eye(4)[None], K]
    rgb, depth, alpha = render(*args, w, h)
    a = alpha[0, :, :, 0]
    assert divmod(a.argmax().item(), w) == (12, 16)
    assert a[12, 16].item() == pytest.approx(op, abs=1e-6)
    var = (f * s / z) ** 2 + 0.3  # 4.3 px^2
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    expected = op * torch.exp(-0.5 * ((u - w / 2) ** 2 + (v - h / 2) ** 2) / var)
    expected = torch.where(expected >= 1 / 255, expected, torch.zeros_like(expected))
    close(a, expected, 1e-6)
    # the blob's sigma from two pixel values along the row: ln(a0 / a3) = 9 / (2 sigma^2)
    assert 9 / (2 * torch.log(a[12, 16] / a[12, 19]).item()) == pytest.approx(var, rel=1e-5)
    close(rgb[0], alpha[0] * torch.tensor([1.0, 0.5, 0.25]), 1e-6)
    close(depth[0][a > 0.1], torch.tensor(z), 1e-6)  # fainter: alpha = 1 - T loses digits in float32
    # even width: the principal point W/2 lies on a pixel border and the blob is symmetric about it
    K2 = torch.tensor([[[f, 0, 16.0], [0, f, 12.0], [0, 0, 1]]])
    a2 = render(*args[:6], K2, 32, 24)[2][0, :, :, 0]
    close(a2, a2.flip(1), 1e-6)
    close(a2, a2.flip(0), 1e-6)
    assert a2[11, 15].item() == pytest.approx(op * torch.exp(torch.tensor(-0.25 / var)).item(), abs=1e-6)


def test_near_red_occludes_far_green():
    w, h = 25, 21
    K = torch.tensor([[[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]]])  # centre of pixel (12, 10)
    # far green listed first: the order comes from depth, not from the arrays
    means = torch.tensor([[0.0, 0.0, 4.0], [0.0, 0.0, 2.0]])
    colors = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    rgb, depth, alpha = render(means, torch.tensor([[1.0, 0, 0, 0]] * 2), torch.tensor([[0.4] * 3, [0.2] * 3]),
                               torch.tensor([0.9, 0.95]), colors, torch.eye(4)[None], K, w, h)
    centre = rgb[0, 10, 12]
    assert centre.tolist() == pytest.approx([0.95, 0.05 * 0.9, 0.0], abs=1e-5)
    assert alpha[0, 10, 12, 0].item() == pytest.approx(1 - 0.05 * 0.1, abs=1e-5)
    assert depth[0, 10, 12, 0].item() == pytest.approx((0.95 * 2 + 0.045 * 4) / 0.995, abs=1e-5)
    # swapping the arrays changes nothing
    swapped = render(means.flip(0), torch.tensor([[1.0, 0, 0, 0]] * 2), torch.tensor([[0.2] * 3, [0.4] * 3]),
                     torch.tensor([0.95, 0.9]), colors.flip(0), torch.eye(4)[None], K, w, h)
    close(swapped[0], rgb, 1e-7)


def test_background_where_nothing_is_drawn():
    w, h = 40, 30
    K = torch.tensor([[[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]]]).repeat(2, 1, 1)
    args = [torch.tensor([[-0.8, -0.6, 2.0]]), torch.tensor([[0.9, 0.1, 0.2, 0.3]]), torch.full((1, 3), 0.05),
            torch.tensor([0.7]), torch.tensor([[1.0, 1.0, 1.0]]), torch.eye(4)[None].repeat(2, 1, 1), K]
    bg = torch.tensor([[0.2, 0.3, 0.4], [1.0, 0.0, 0.5]])
    rgb, depth, alpha = render(*args, w, h, background=bg)
    far_px = (slice(None), slice(15, None), slice(20, None))
    assert (alpha[far_px] == 0).all() and (depth[far_px] == 0).all()
    assert (rgb[far_px] == bg[:, None, None, :]).all()
    drawn = alpha[..., 0] > 0
    assert drawn[:, :10, :10].any()
    close(rgb, render(*args, w, h)[0] + (1 - alpha) * bg[:, None, None, :], 1e-6)
    # a single [3] background is the same for every camera
    close(render(*args, w, h, background=bg[0])[0][1], rgb[0], 1e-7)


def test_nothing_visible_keeps_a_graph():
    means = torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.0, 0.001]], requires_grad=True)
    rgb, depth, alpha = render(means, torch.tensor([[1.0, 0, 0, 0]] * 2), torch.full((2, 3), 0.1),
                               torch.tensor([0.5, 0.5]), torch.rand(2, 3), torch.eye(4)[None],
                               torch.tensor([[[10.0, 0, 8], [0, 10.0, 8], [0, 0, 1]]]), 16, 16,
                               background=torch.tensor([0.1, 0.2, 0.3]))
    assert (alpha == 0).all() and (depth == 0).all() and (rgb == torch.tensor([0.1, 0.2, 0.3])).all()
    rgb.sum().backward()
    assert (means.grad == 0).all()


def test_sh_degree_zero():
    args = scene(6, n=30)
    sh = torch.randn(30, 1, 3, generator=torch.Generator().manual_seed(2)) * 2  # some clamp at 0
    rgb_colors = torch.clamp_min(0.5 + SH_C0 * sh[:, 0], 0.0)
    a = render(*args[:4], sh, *args[5:], W, H, sh_degree=0)
    b = render(*args[:4], rgb_colors, *args[5:], W, H)
    for x, y in zip(a, b):
        close(x, y, 1e-7)
    with pytest.raises(NotImplementedError):
        render(*args[:4], sh, *args[5:], W, H, sh_degree=1)


def test_cpu_never_calls_gsplat(monkeypatch):
    fake = types.ModuleType("gsplat")
    fake.rasterization = lambda *a, **k: pytest.fail("gsplat called for CPU tensors")
    monkeypatch.setitem(sys.modules, "gsplat", fake)
    args = scene(7, n=30)
    render(*args, W, H)


def test_twenty_thousand_gaussians_forward_backward():
    """~20k Gaussians at 128x96: finite gradients for every input, in bounded time and memory."""
    g = torch.Generator().manual_seed(8)
    n, w, h = 20000, 128, 96
    z = 2 + 4 * torch.rand(n, generator=g)
    means = torch.cat([(torch.rand(n, 2, generator=g) * 2 - 1) * 0.8 * z[:, None], z[:, None]], 1)
    ins = [means, torch.randn(n, 4, generator=g), 0.005 + 0.03 * torch.rand(n, 3, generator=g),
           torch.rand(n, generator=g), torch.rand(n, 3, generator=g)]
    ins = [t.requires_grad_(True) for t in ins]
    K = torch.tensor([[[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]]])
    rgb, depth, alpha = render(*ins, torch.eye(4)[None], K, w, h)
    assert alpha.mean() > 0.5
    (rgb.sum() + depth.mean() + alpha.sum()).backward()
    for t in ins:
        assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
