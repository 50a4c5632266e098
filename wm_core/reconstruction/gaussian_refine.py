"""Refining the predicted Gaussians against the input views: a short 3D Gaussian splatting
optimisation (Kerbl et al. 2023) started from the feed-forward Gaussians and the output cameras
(``reconstruct(refine_gaussians=RefineOptions(N))``, ``--refine-gaussians N``); the paper's
"Novel View Synthesis with 3DGS Optimization".

Conventions: the result's frame, units and cameras (OpenCV camera-to-world ``c2w``, ``K_processed``
on the processed pixel grid, pixel centres at i + 0.5 as ``render`` samples them; after a camera
solve, the solved ones). The targets are the processed views (what the model saw) inside each
view's image area (``inside``: pad borders excluded), against a black background. Colours stay
SH DC (degree 0: what the model predicts and the PLY carries).

The optimisation is 3DGS's:
* parameters: means, log scales, quaternions (w, x, y, z, normalised by the renderer), opacity
  logits, SH DC; Adam (eps 1e-15) at 3DGS's learning rates, the means' scaled by the scene extent
  (``scene_extent``) and decayed exponentially over 3DGS's 30 000-iteration horizon;
* loss: ``photometric_loss``, 0.8 L1 + 0.2 (1 - SSIM), SSIM as the evaluation's ``metrics.ssim``;
* one view per iteration, every view once per epoch in a seeded random order;
* densify and prune (``densify``, 3DGS's adaptive density control): from iteration
  ``DENSIFY_FROM`` every ``DENSIFY_EVERY``, the Gaussians whose mean screen-space gradient (pixels
  scaled to [-1, 1] as 3DGS's) exceeds ``GRAD_THRESHOLD`` are cloned when small (largest scale at
  most ``PERCENT_DENSE`` of the extent) or split in two when large (drawn from themselves, scales
  / 1.6); those below ``MIN_OPACITY`` are removed; never above ``max_gaussians``. 3DGS's opacity
  reset (every 3 000 iterations) is left out: a short run would end before recovering from it.

Every schedule depends on the iteration index only, never on the count asked for, so N iterations
are exactly the first N of any longer refinement: stopping early (``stop``, Ctrl-C, the add-on's
Cancel) keeps the state after the last whole iteration, what a run of that many would have made.
A non-finite loss or gradient stops the refinement before that step, with the state before it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..models.cameras import quat_xyzw_to_rotmat
from ..render import rasteriser, render

LEARNING_RATES = {"quats": 1e-3, "log_scales": 5e-3, "opacity_logits": 0.05, "sh_dc": 2.5e-3}  # 3DGS
MEANS_LR = (1.6e-4, 1.6e-6)  # x scene extent: 3DGS's start and end over its horizon
LR_HORIZON = 30_000  # 3DGS's iteration count, over which the means' rate decays
DENSIFY_FROM, DENSIFY_EVERY, DENSIFY_UNTIL = 500, 100, 15_000  # 3DGS
GRAD_THRESHOLD = 2e-4  # 3DGS: mean |d loss / d mean2d| with pixels scaled to [-1, 1]
PERCENT_DENSE = 0.01  # 3DGS: clone below, split above this share of the scene extent
MIN_OPACITY = 0.005  # 3DGS's pruning threshold
SPLIT_SHRINK = 1.6  # 3DGS: a split Gaussian's two halves have scales / 1.6
OPACITY_EPS = 1e-4  # opacities clamped into [eps, 1 - eps] before their logit
PROGRESS_STEPS = 100  # progress reports per refinement (at most one per iteration)


class RefineError(ValueError):
    """Refinement options or inputs that cannot work (which value, what was expected)."""


@dataclass(frozen=True)
class RefineOptions:
    """``iterations`` (>= 1, one view each); ``densify``: 3DGS's clone / split / prune (module
    docstring); ``max_gaussians``: the most densification may reach (None: twice the start);
    ``seed``: the view order and split draws."""

    iterations: int
    densify: bool = True
    max_gaussians: int | None = None
    seed: int = 0

    def check(self) -> None:
        whole = lambda value: not isinstance(value, bool) and isinstance(value, (int, np.integer)) and value >= 1
        if not whole(self.iterations):
            raise RefineError(f"refine_gaussians: the iteration count must be a whole number >= 1, "
                              f"got {self.iterations!r}")
        if self.max_gaussians is not None and not whole(self.max_gaussians):
            raise RefineError(f"refine_gaussians: max_gaussians must be a whole number >= 1 or None, "
                              f"got {self.max_gaussians!r}")


def ssim_map(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM [N,H,W,C] of images [N,H,W,C] in [0, 1], the formula of the evaluation's
    ``metrics.ssim`` (11x11 Gaussian window, sigma 1.5, per channel, zero padding, C1 = 0.01²,
    C2 = 0.03²), differentiable."""
    size, sigma = 11, 1.5
    g = torch.exp(-((torch.arange(size, dtype=pred.dtype, device=pred.device) - size // 2) ** 2) / (2 * sigma ** 2))
    g = g / g.sum()
    channels = pred.shape[-1]

    def blur(x):  # [N,C,H,W], separable, 'same' with zero padding
        x = F.conv2d(x, g.view(1, 1, size, 1).expand(channels, 1, size, 1), padding=(size // 2, 0), groups=channels)
        return F.conv2d(x, g.view(1, 1, 1, size).expand(channels, 1, 1, size), padding=(0, size // 2), groups=channels)

    p, t = pred.permute(0, 3, 1, 2), gt.permute(0, 3, 1, 2)
    mu_p, mu_t = blur(p), blur(t)
    s_pp, s_tt, s_pt = blur(p * p) - mu_p ** 2, blur(t * t) - mu_t ** 2, blur(p * t) - mu_p * mu_t
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    smap = (2 * mu_p * mu_t + c1) * (2 * s_pt + c2) / ((mu_p ** 2 + mu_t ** 2 + c1) * (s_pp + s_tt + c2))
    return smap.permute(0, 2, 3, 1)


def photometric_loss(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, ssim_weight: float = 0.2) -> torch.Tensor:
    """3DGS's image loss ``(1 - w) L1 + w (1 - SSIM)`` of pred/gt [N,H,W,3] in [0, 1] over mask [N,H,W]
    pixels (both images multiplied by the mask first, as the evaluation's SSIM; L1 averaged over
    channels)."""
    m = mask[..., None].to(pred.dtype)
    pred, gt = pred * m, gt * m
    count = m.sum() * pred.shape[-1]
    l1 = ((pred - gt).abs() * m).sum() / count.clamp_min(1)
    dssim = ((1.0 - ssim_map(pred, gt)) * m).sum() / count.clamp_min(1)
    return (1.0 - ssim_weight) * l1 + ssim_weight * dssim


def scene_extent(c2w: np.ndarray, means: np.ndarray) -> float:
    """The length the means' learning rate and the clone / split size scale with: 3DGS's 1.1 x the
    cameras' radius about their mean centre, or the median distance from that centre to the
    Gaussians where larger (a forward-facing or nodal shot's cameras barely move)."""
    centres = np.asarray(c2w, dtype=np.float64)[:, :3, 3]
    middle = centres.mean(axis=0)
    radius = 1.1 * float(np.linalg.norm(centres - middle, axis=1).max())
    depth = float(np.median(np.linalg.norm(np.asarray(means, dtype=np.float64) - middle, axis=1))) if len(means) else 0.0
    return max(radius, depth, 1e-6)


def means_learning_rate(iteration: int, extent: float) -> float:
    """3DGS's exponential decay from MEANS_LR[0] to MEANS_LR[1] over LR_HORIZON, times the extent."""
    t = min(iteration / LR_HORIZON, 1.0)
    return extent * math.exp((1 - t) * math.log(MEANS_LR[0]) + t * math.log(MEANS_LR[1]))


def view_order(views: int, iterations: int, seed: int) -> np.ndarray:
    """The view of each iteration: every view once per epoch, each epoch a seeded permutation (the
    first N of a longer order are the order of N)."""
    rng = np.random.default_rng(seed)
    epochs = -(-iterations // views)
    return np.concatenate([rng.permutation(views) for _ in range(epochs)])[:iterations]


class _Gaussians:
    """The optimised parameters with their Adam state, resized by densification."""

    NAMES = ("means", "log_scales", "quats", "opacity_logits", "sh_dc")

    def __init__(self, gaussians: dict, device: torch.device, extent: float):
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32), device=device)
        opacities = np.clip(np.asarray(gaussians["opacities"], dtype=np.float64), OPACITY_EPS, 1 - OPACITY_EPS)
        values = {"means": t(gaussians["means"]),
                  "log_scales": t(np.log(np.maximum(gaussians["scales"], 1e-12))),
                  "quats": t(gaussians["quats"]),
                  "opacity_logits": t(np.log(opacities / (1 - opacities))),
                  "sh_dc": t(gaussians["sh_dc"])}
        self.params = {name: values[name].requires_grad_() for name in self.NAMES}
        rates = {**LEARNING_RATES, "means": means_learning_rate(0, extent)}
        self.optimizer = torch.optim.Adam([{"params": [self.params[n]], "lr": rates[n], "name": n} for n in self.NAMES],
                                          eps=1e-15)

    def __len__(self) -> int:
        return self.params["means"].shape[0]

    def renderable(self) -> tuple:
        p = self.params
        return p["means"], p["quats"], torch.exp(p["log_scales"]), torch.sigmoid(p["opacity_logits"]), p["sh_dc"]

    def finite_gradients(self) -> bool:
        return all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in self.params.values())

    def resize(self, keep: torch.Tensor, added: dict) -> None:
        """Keep the Gaussians where ``keep`` and append ``added`` (name -> [M, ...]), new ones with
        zero Adam moments (3DGS)."""
        for group in self.optimizer.param_groups:
            name = group["name"]
            old = group["params"][0]
            new = torch.cat([old.detach()[keep], added[name]]).requires_grad_()
            state = self.optimizer.state.pop(old, None)
            if state:
                pad = lambda m: torch.cat([m[keep], torch.zeros_like(added[name])])
                state = {**state, "exp_avg": pad(state["exp_avg"]), "exp_avg_sq": pad(state["exp_avg_sq"])}
                self.optimizer.state[new] = state
            group["params"][0] = self.params[name] = new

    def numpy(self) -> dict:
        """The result's Gaussian fields (scales linear, opacities in [0, 1], quats normalised)."""
        with torch.no_grad():
            means, quats, scales, opacities, sh_dc = self.renderable()
            quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            to = lambda x: x.detach().cpu().numpy().astype(np.float32)
            return {"means": to(means), "quats": to(quats), "scales": to(scales), "opacities": to(opacities),
                    "sh_dc": to(sh_dc)}


def _densify(g: _Gaussians, mean_grad: torch.Tensor, extent: float, limit: int, generator: torch.Generator) -> dict:
    """One round of clone / split / prune (module docstring); returns the counts."""
    with torch.no_grad():
        p = {name: t.detach() for name, t in g.params.items()}
        scale_max = torch.exp(p["log_scales"]).max(dim=-1).values
        # within the budget, the largest gradients first (a clone or a split adds one Gaussian net)
        candidates = torch.nonzero(mean_grad >= GRAD_THRESHOLD).flatten()
        candidates = candidates[torch.argsort(mean_grad[candidates], descending=True)][:max(limit - len(g), 0)]
        is_large = scale_max[candidates] > PERCENT_DENSE * extent
        small, large = candidates[~is_large], candidates[is_large]
        clones = {name: t[small] for name, t in p.items()}
        scales = torch.exp(p["log_scales"][large]).repeat(2, 1)
        offsets = torch.randn(scales.shape, generator=generator, device=scales.device) * scales
        rotations = quat_xyzw_to_rotmat(p["quats"][large][:, [1, 2, 3, 0]]).repeat(2, 1, 1)  # ours are w, x, y, z
        halves = {name: t[large].repeat(2, *([1] * (t.dim() - 1))) for name, t in p.items()}
        halves["means"] = halves["means"] + (rotations @ offsets[..., None])[..., 0]
        halves["log_scales"] = torch.log(scales / SPLIT_SHRINK)
        keep = torch.ones(len(g), dtype=torch.bool, device=scale_max.device)
        keep[large] = False
        keep &= torch.sigmoid(p["opacity_logits"]) >= MIN_OPACITY
        pruned = int(len(g) - keep.sum() - len(large))
        added = {name: torch.cat([clones[name], halves[name]]) for name in g.NAMES}
        # the new Gaussians are pruned by opacity too
        new_keep = torch.sigmoid(added["opacity_logits"]) >= MIN_OPACITY
        added = {name: t[new_keep] for name, t in added.items()}
    g.resize(keep, added)
    return {"cloned": int(len(small)), "split": int(len(large)), "pruned": pruned}


def _psnr(rgb: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
    """The evaluation's PSNR (``metrics.psnr``) of one view [H,W,3]."""
    m = mask[..., None].to(rgb.dtype)
    mse = float((((rgb.clamp(0, 1) - target) * m) ** 2).sum() / (3 * m.sum() + 1e-6))
    return -10.0 * math.log10(mse + 1e-8)


def refine_gaussians(gaussians: dict, images: np.ndarray, c2w: np.ndarray, K: np.ndarray, inside: np.ndarray,
                     options: RefineOptions, device: torch.device | str = "cpu", progress=None, stop=None,
                     on_iteration=None) -> tuple[dict, dict]:
    """Refine ``gaussians`` (the result's fields without the ``gaussian_`` prefix: means [N,3],
    scales [N,3] linear, quats [N,4] w x y z, opacities [N] in [0, 1], sh_dc [N,3]) against
    ``images`` [S,H,W,3] uint8 seen by ``c2w`` [S,4,4] and ``K`` [S,3,3] (processed grid), each
    compared inside ``inside`` [S,H,W] (module docstring).

    ``progress(fraction)`` after iteration batches; ``stop()`` polled after every iteration, True
    ends the refinement there; ``on_iteration(done, current)`` after every iteration, ``current()``
    giving the Gaussians then (the first N iterations of a run are an N-iteration refinement: an
    evaluation scores several counts in one run). Returns (the refined Gaussians, same fields; a report for
    ``info["gaussian_refinement"]``: iterations asked and done, why it stopped early (None when it
    did not), seconds, Gaussians before and after, densification counts, the mean training-view
    PSNR before and after, the loss of the first and last iterations, the rasteriser).
    """
    options.check()
    report = progress or (lambda fraction: None)
    device = torch.device(device)
    S, H, W = images.shape[:3]
    if len(gaussians["means"]) == 0:
        raise RefineError("refine_gaussians: there are no Gaussians to refine (the Gaussian branch was skipped, "
                          "or every pixel was filtered out)")
    extent = scene_extent(c2w, gaussians["means"])
    g = _Gaussians(gaussians, device, extent)
    start_count = len(g)
    limit = options.max_gaussians or 2 * start_count
    targets = torch.as_tensor(images, device=device).float() / 255.0
    masks = torch.as_tensor(np.asarray(inside, dtype=bool), device=device)
    viewmats = torch.linalg.inv(torch.as_tensor(np.asarray(c2w, dtype=np.float64))).float().to(device)
    Ks = torch.as_tensor(np.asarray(K, dtype=np.float32), device=device)
    order = view_order(S, options.iterations, options.seed)
    generator = torch.Generator(device=device).manual_seed(options.seed)
    grad_sum = torch.zeros(start_count, device=device)
    seen = torch.zeros(start_count, device=device)
    counts = {"cloned": 0, "split": 0, "pruned": 0}
    every = max(1, options.iterations // PROGRESS_STEPS)

    def training_psnr() -> float:
        with torch.no_grad():
            return float(np.mean([_psnr(render(*g.renderable(), viewmats[i:i + 1], Ks[i:i + 1], W, H, sh_degree=0)[0][0],
                                        targets[i], masks[i]) for i in range(S)]))

    started = time.perf_counter()
    psnr_before = training_psnr()
    first_loss = last_loss = None
    stopped, done = None, 0
    for iteration, view in enumerate(order):
        for group in g.optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = means_learning_rate(iteration, extent)
        rgb, _, _, meta = render(*g.renderable(), viewmats[view:view + 1], Ks[view:view + 1], W, H, sh_degree=0,
                                 return_meta=True)
        loss = photometric_loss(rgb, targets[view:view + 1], masks[view:view + 1])
        g.optimizer.zero_grad(set_to_none=True)
        if not torch.isfinite(loss):
            stopped = f"the loss was not finite at iteration {iteration + 1}; kept the state before it"
            break
        loss.backward()
        if not g.finite_gradients():
            stopped = f"a gradient was not finite at iteration {iteration + 1}; kept the state before it"
            break
        g.optimizer.step()
        done = iteration + 1
        last_loss = loss.item()
        first_loss = last_loss if first_loss is None else first_loss
        if options.densify and iteration < DENSIFY_UNTIL:
            with torch.no_grad():
                visible = meta["visible"][0]
                screen = meta["means2d"].grad[0] * torch.tensor([W / 2.0, H / 2.0], device=device)
                grad_sum[visible] += screen[visible].norm(dim=-1)
                seen[visible] += 1
            if done >= DENSIFY_FROM and done % DENSIFY_EVERY == 0:
                round_counts = _densify(g, grad_sum / seen.clamp_min(1), extent, limit, generator)
                counts = {k: counts[k] + round_counts[k] for k in counts}
                grad_sum = torch.zeros(len(g), device=device)
                seen = torch.zeros(len(g), device=device)
        if on_iteration is not None:
            on_iteration(done, g.numpy)
        if done % every == 0 or done == options.iterations:
            report(done / options.iterations)
        if stop is not None and done < options.iterations and stop():
            stopped = f"stopped after iteration {done} of {options.iterations}; kept the state after it"
            break
    seconds = time.perf_counter() - started
    refined = g.numpy()
    return refined, {
        "iterations": int(options.iterations), "iterations_done": done, "stopped": stopped,
        "seconds": round(seconds, 2), "gaussians_before": start_count, "gaussians_after": len(g),
        "densify": options.densify, **counts, "psnr_before": round(psnr_before, 3),
        "psnr_after": round(training_psnr(), 3), "loss_first": first_loss, "loss_last": last_loss,
        "rasteriser": rasteriser(device), "device": str(device),
    }
