"""``python -m wm_core train CONFIG.json``: the decoupled curriculum on a dataset in the layout of
data.py — stage "geometry" (cameras, points, depth, normals; the GS branch frozen), then stage
"gaussians" (the GS DPT and Gaussian head alone, everything else frozen, trained by rendering).

Config (JSON; every key optional except ``data.root`` and one of ``model`` / ``init_from``):

    {"model": {fixture-form model config} or "its .json path" | "init_from": "checkpoint folder (config.json + model.safetensors)",
     "stage": "geometry" | "gaussians", "steps": 1000, "seed": 0, "out": "runs/x",
     "data": {"root": "...", "split": "train", "views": [2, 4], "pixels": [20000, 40000], "aspect": [0.5, 2.0]},
     "lr": {"encoder": 2e-5, "base": 1e-4, "new": 2e-4}, "weight_decay": 0.1, "clip": 1.0,
     "min_lr_ratio": 0.1, "prior_dropout": 0.5, "freeze": ["name prefix", ...], "bf16": false,
     "reinit": ["module name", ...],
     "weights": {"camera": 5, "points": 1, "depth": 1, "normal": 1, "rgb": 1, "lpips": 0.05, "gs_depth": 0.1,
                 "consistency": 0.1},
     "log_every": 10, "checkpoint_every": 200}

Learning rates: the image encoder gets ``encoder``; modules that are new in WorldMirror (normal head,
GS branch, prior embedders; the official code's name list misses three of them, SPEC ODDITY-T3)
get ``new``; the rest ``base``; cosine decay to ``min_lr_ratio`` over the run.

``bf16``: forward and backward under bf16 autocast, trained weights and optimizer state in fp32;
when starting from a checkpoint, frozen linear and convolution weights are held in bf16 (with
``freeze``, how the official 1.26 B-parameter model fine-tunes in 24 GiB) and written back exactly
as the source stores them; checkpoints are fp32. ``reinit`` re-initialises modules at the start of
a run (not on resume), e.g. ``"gs_renderer"`` when the Gaussian stage starts from a geometry
checkpoint whose GS branch was never trained.

Checkpoints
(``<out>/checkpoint/``): ``config.json`` + ``model.safetensors`` (load_pretrained reads them) and
``train_state.safetensors`` + ``train_state.json`` (optimizer moments, step, loss history) for resume.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ..geometry import K_from_model
from ..weights import build_model, load_pretrained, read_tensors
from . import losses
from .data import SamplingOptions, SceneSampler

ENCODER = ("visual_geometry_transformer.patch_embed.",)
NEW_MODULES = ("norm_head.", "gs_head.", "gs_renderer.", "visual_geometry_transformer.depth_embed.",
               "visual_geometry_transformer.ray_embed.", "visual_geometry_transformer.pose_embed.")
GS_BRANCH = ("gs_head.", "gs_renderer.")
DEFAULT_WEIGHTS = {"camera": 5.0, "points": 1.0, "depth": 1.0, "normal": 1.0, "rgb": 1.0, "lpips": 0.05,
                   "gs_depth": 0.1, "consistency": 0.1}


def set_trainable(model, stage: str, freeze=()) -> list[str]:
    """Switch gradients on for what the stage trains; returns the trained parameter names."""
    trained = []
    for name, p in model.named_parameters():
        in_gs = name.startswith(GS_BRANCH)
        on = (in_gs if stage == "gaussians" else not in_gs) and not name.startswith(tuple(freeze))
        p.requires_grad_(on)
        if on:
            trained.append(name)
    if not trained:
        raise ValueError(f"stage {stage!r} with freeze {list(freeze)} leaves nothing to train")
    return trained


def _reset(module) -> None:
    """A module's own ``reset_parameters`` (which covers its children), else its children's."""
    if hasattr(module, "reset_parameters"):
        module.reset_parameters()
    else:
        for child in module.children():
            _reset(child)


def reinitialise(model, names) -> None:
    """Fresh initial weights for the named modules."""
    modules = dict(model.named_modules())
    for name in names:
        if name not in modules:
            raise ValueError(f"reinit: the model has no module {name!r}")
        _reset(modules[name])


def optimizer_for(model, lr: dict, weight_decay: float) -> torch.optim.AdamW:
    groups = {"encoder": [], "new": [], "base": []}
    for name, p in model.named_parameters():
        if p.requires_grad:
            key = "encoder" if name.startswith(ENCODER) else "new" if name.startswith(NEW_MODULES) else "base"
            groups[key].append(p)
    return torch.optim.AdamW([{"params": ps, "lr": lr[k], "name": k} for k, ps in groups.items() if ps],
                             betas=(0.9, 0.95), eps=1e-8, weight_decay=weight_decay)


def cosine_factor(step: int, total: int, min_ratio: float) -> float:
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * min(step, total) / max(total, 1)))


def _pixel_centre_K(K: torch.Tensor) -> torch.Tensor:
    """A batch's K (the engine's integer-pixel convention) in the pixel-centre one (geometry.K_from_model)."""
    return torch.from_numpy(K_from_model(K.detach().cpu().numpy())).to(K)


def _views_and_flags(batch: dict, rng: np.random.Generator, dropout: float):
    """Model inputs with each prior kept independently with probability 1 - dropout (shared by the batch)."""
    flags = [int(rng.random() >= dropout) for _ in range(3)]
    views = {"img": batch["img"][None]}
    for key, source, flag in (("camera_poses", "c2w", flags[0]), ("depthmap", "depth", flags[1]),
                              ("camera_intrs", "K", flags[2])):
        if flag:
            views[key] = batch[source][None]
    return views, flags


def geometry_losses(model, batch, views, flags, weights) -> dict:
    out = model(views, cond_flags=flags, gaussians=False)  # the GS branch is frozen in this stage
    H, W = batch["img"].shape[-2:]
    valid = batch["valid"][None]
    terms = {}
    if "camera_steps" in out:
        target = losses.camera_encoding(batch["c2w"], batch["K"], H, W)[None]
        frame_valid = valid.flatten(2).sum(-1) > 100  # as the official threshold, but per frame (T4)
        terms["camera"] = losses.camera_loss(out["camera_steps"], target, frame_valid)
    if "pts3d" in out:
        terms["points"] = losses.regression_loss(out["pts3d"], batch["points"][None], out["pts3d_conf"], valid)
    if "depth" in out:
        terms["depth"] = losses.regression_loss(out["depth"], batch["depth"][None, ..., None], out["depth_conf"], valid)
    if "normals" in out:
        gt, ok = batch["normals"], valid[0] & (batch["normals"].norm(dim=-1) > 0.5)
        if not ok.any():  # no dataset normals: pseudo-normals from the depth
            gt, ok = losses.normals_from_depth(batch["depth"], _pixel_centre_K(batch["K"]), batch["valid"])
        terms["normal"] = losses.normal_angle_loss(out["normals"][0], gt, ok)
    return {k: weights[k] * v for k, v in terms.items()}


def gaussian_losses(model, batch, views, flags, weights, rng, lpips=None) -> dict:
    """Gaussians from the context views (placed with the ground-truth cameras), rendered into every view."""
    from ..render import render

    S = batch["img"].shape[0]
    n_context = int(rng.integers(max(1, S // 2), S)) if S > 1 else 1
    img = views["img"][:, :n_context]
    agg = model.visual_geometry_transformer
    priors = {k: v[:, :n_context] for k, v in views.items() if k != "img"}
    with torch.no_grad():
        tokens = agg(img, model.check_inputs({"img": img, **priors}, flags)[1])
        depth, depth_conf = model.depth_head(tokens, img, agg.patch_start_idx)
    gs_depth, gs_conf, gs_feat = model.gs_head(tokens, img, agg.patch_start_idx)
    c2w, K = batch["c2w"][:n_context][None], batch["K"][:n_context][None]
    splats = model.gs_renderer(gs_feat, img, gs_depth, c2w, K, merge=False)[0]
    H, W = img.shape[-2:]
    rgb, rendered_depth, alpha = render(splats["means"], splats["quats"], splats["scales"], splats["opacities"],
                                        splats["sh"][:, 0], torch.linalg.inv(batch["c2w"]), _pixel_centre_K(batch["K"]),
                                        W, H, sh_degree=0)
    gt_rgb = batch["img"].permute(0, 2, 3, 1)
    mask = batch["valid"].clone()
    mask[n_context:] &= alpha[n_context:, ..., 0] > 0.1  # novel views: only what the context can explain
    ctx_valid = batch["valid"][:n_context][None]
    extra = {"lpips": weights["lpips"] * losses.masked_lpips(lpips, rgb, gt_rgb, mask)} if lpips is not None else {}
    return {
        **extra,
        "rgb": weights["rgb"] * losses.masked_l1(rgb, gt_rgb, mask),
        "gs_depth": weights["gs_depth"] * losses.regression_loss(gs_depth, batch["depth"][:n_context][None, ..., None],
                                                                 gs_conf, ctx_valid),
        "consistency": weights["consistency"] * losses.depth_gradient_consistency(
            rendered_depth[:n_context, ..., 0], depth[0, ..., 0], depth_conf[0], valid=alpha[:n_context, ..., 0] > 0.1),
    }


def save_checkpoint(directory: Path, model, optimizer, step: int, history: list, model_config: dict,
                    originals: dict | None = None) -> None:
    """Model folder + optimizer state, written beside and then moved in. ``originals``: tensors to
    write instead of the model's (the frozen weights as the source checkpoint stores them, when
    training holds them rounded to bf16)."""
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory.with_name(directory.name + ".tmp")
    tmp.mkdir(exist_ok=True)
    (tmp / "config.json").write_text(json.dumps(model_config, indent=1))
    state = {k: v.detach().float().contiguous() for k, v in model.state_dict().items()}
    state.update(originals or {})
    save_file(state, str(tmp / "model.safetensors"))
    names = {id(p): n for n, p in model.named_parameters()}
    state = {}
    for group in optimizer.param_groups:
        for p in group["params"]:
            for key, value in optimizer.state.get(p, {}).items():
                state[f"{names[id(p)]}::{key}"] = torch.as_tensor(value).float().reshape(-1) if key == "step" else value
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp / "train_state.safetensors"))
    (tmp / "train_state.json").write_text(json.dumps({"step": step, "history": history}))
    for f in tmp.iterdir():
        f.replace(directory / f.name)
    tmp.rmdir()


def load_train_state(directory: Path, model, optimizer) -> tuple[int, list]:
    meta = json.loads((directory / "train_state.json").read_text())
    params = dict(model.named_parameters())
    for key, value in load_file(str(directory / "train_state.safetensors")).items():
        name, slot = key.split("::")
        optimizer.state[params[name]][slot] = value.reshape(()) if slot == "step" else value
    return meta["step"], meta["history"]


def plot_history(history: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    steps = [h["step"] for h in history]
    for key in sorted({k for h in history for k in h} - {"step", "lr", "seconds"}):
        ax.plot(steps, [h.get(key, np.nan) for h in history], label=key)
    ax.set_xlabel("step")
    ax.set_ylabel("weighted loss")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train(config: dict) -> Path:
    """Run (or resume) a training stage; returns the checkpoint folder."""
    out = Path(config.get("out", "runs/train"))
    seed = int(config.get("seed", 0))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    ckpt = out / "checkpoint"
    resume = (ckpt / "train_state.json").is_file()
    source = ckpt if resume else config.get("init_from")
    if source:
        model = load_pretrained(source)
        model_config = json.loads((Path(source) / "config.json").read_text())
    else:
        model_config = config["model"]
        if isinstance(model_config, str):  # a path to a model config file
            model_config = json.loads(Path(model_config).read_text())
        model = build_model(model_config)
    if not resume:
        reinitialise(model, config.get("reinit", ()))
    model.train()
    stage = config.get("stage", "geometry")
    set_trainable(model, stage, config.get("freeze", ()))
    bf16 = bool(config.get("bf16", False))
    originals = None
    if bf16 and source:  # frozen matmul weights are only read: hold them in bf16, save them from the source
        frozen = {f"{m}.{n}" if m else n: p for m, module in model.named_modules()
                  if isinstance(module, (torch.nn.Linear, torch.nn.Conv2d, torch.nn.ConvTranspose2d))
                  for n, p in module.named_parameters(recurse=False) if not p.requires_grad}
        originals = read_tensors(source, list(frozen))
        for p in frozen.values():
            p.data = p.data.to(torch.bfloat16)
    lr = {"encoder": 2e-5, "base": 1e-4, "new": 2e-4, **config.get("lr", {})}
    optimizer = optimizer_for(model, lr, float(config.get("weight_decay", 0.1)))
    step, history = load_train_state(ckpt, model, optimizer) if resume else (0, [])
    data = config["data"]
    sampler = SceneSampler(data["root"], data.get("split", "train"), SamplingOptions(
        views=tuple(data.get("views", (2, 4))), pixels=tuple(data.get("pixels", (20_000, 40_000))),
        aspect=tuple(data.get("aspect", (0.5, 2.0)))), seed=seed + step)
    weights = {**DEFAULT_WEIGHTS, **config.get("weights", {})}
    steps = int(config.get("steps", 1000))
    log_every, ckpt_every = int(config.get("log_every", 10)), int(config.get("checkpoint_every", 200))
    lpips = None
    if stage == "gaussians":
        lpips, lpips_status = losses.load_lpips("vgg")
        print(lpips_status, flush=True)
    start = time.perf_counter()
    while step < steps:
        batch = next(sampler)
        factor = cosine_factor(step, steps, float(config.get("min_lr_ratio", 0.1)))
        for group in optimizer.param_groups:
            group["lr"] = lr[group["name"]] * factor
        views, flags = _views_and_flags(batch, rng, float(config.get("prior_dropout", 0.5)))
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            terms = (gaussian_losses(model, batch, views, flags, weights, rng, lpips) if stage == "gaussians"
                     else geometry_losses(model, batch, views, flags, weights))
        loss = sum(terms.values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]],
                                       float(config.get("clip", 1.0)))
        optimizer.step()
        step += 1
        if step % log_every == 0 or step == steps:
            entry = {"step": step, "total": loss.item(), "lr": lr["base"] * factor,
                     "seconds": time.perf_counter() - start, **{k: v.item() for k, v in terms.items()}}
            history.append(entry)
            print(json.dumps(entry), flush=True)
        if step % ckpt_every == 0 or step == steps:
            save_checkpoint(ckpt, model, optimizer, step, history, model_config, originals)
    if history:
        plot_history(history, out / "loss_curves.png")
    return ckpt


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m wm_core train", description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path, help="training config (JSON, see the module docstring)")
    parser.add_argument("--out", type=Path, help="override the config's output folder")
    args = parser.parse_args(argv)
    config = json.loads(args.config.read_text())
    if args.out:
        config["out"] = str(args.out)
    print(f"checkpoint: {train(config)}")
    return 0
