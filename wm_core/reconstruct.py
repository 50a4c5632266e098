"""``reconstruct(...)``: images and priors in, a :class:`~wm_core.reconstruction.Reconstruction`
in the caller's own frame out.

Pipeline: load views and priors -> resample everything to one processed size (exact K mapping)
-> run the model with the priors relative to the first view (its training distribution) -> map
every output back into the caller's frame with a similarity fitted from the predicted to the prior
cameras (poses given), or fix the scale by the median depth ratio (only depth given), or anchor
at the first predicted camera (no priors) -> filter -> merge the kept per-pixel Gaussians.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from .filtering import FilterOptions, keep_mask
from .geometry import K_from_model, K_to_model, Similarity, c2w_from_camera_params, fit_similarity
from .heads.gaussian_head import voxel_merge
from .config import DEFAULT_MODEL_DIR, ConfigError, parse_config
from .inputs import PriorError, ViewPlan, Views, load_priors, load_views, plan_views
from .memory import GIB, check_fits, head_chunk
from .precision import DTYPES, PrecisionError, emulation_note, precision_name, resolve as resolve_precision
from .preprocess import inside_image, processed_size, resample_depth, resample_image, view_transform
from .reconstruction import Reconstruction
from .weights import CheckpointError, load_pretrained, model_folder, read_config, stored_parameters

DEFAULT_MAX_VIEWS = 64
MAX_VIEWS = 1024  # whatever --max-views says: the global attention is quadratic in the view count
_MODEL_CACHE: dict = {}


class ReconstructionError(RuntimeError):
    """A run that cannot proceed (too many views, an unavailable device, ...), with the reason."""


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "mps" if torch.backends.mps.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ReconstructionError("device 'cuda' requested but this torch has no CUDA device "
                                  f"(torch {torch.__version__}); use --device cpu")
    if device == "mps" and not torch.backends.mps.is_available():
        raise ReconstructionError("device 'mps' requested but MPS is not available here; use --device cpu")
    if device not in ("cpu", "cuda", "mps"):
        raise ReconstructionError(f"unknown device {device!r}; expected auto, cpu, cuda or mps")
    return torch.device(device)


def _cache_key(model, device: torch.device, precision: str) -> tuple:
    return (str(model), str(device), precision)


def get_model(model, device: torch.device, dtype: str, offline: bool = False):
    """A loaded WorldMirror: ``model`` itself, or one loaded once per (path, device, precision) and
    kept; ``dtype`` is "auto", "fp32" or "bf16" (``precision.resolve``); ``offline``: a hub id only
    from the local cache."""
    if isinstance(model, torch.nn.Module):
        return model.to(device)
    precision = resolve_precision(dtype, device)
    key = _cache_key(model, device, precision)
    if key not in _MODEL_CACHE:
        _MODEL_CACHE.clear()  # keep one model resident
        _MODEL_CACHE[key] = load_pretrained(model, device=device, dtype=DTYPES[precision], offline=offline)
    return _MODEL_CACHE[key]


def _device_and_precision(device: str, dtype: str) -> tuple[torch.device, str]:
    torch_device = resolve_device(device)
    try:
        return torch_device, resolve_precision(dtype, torch_device)
    except PrecisionError as e:
        raise ReconstructionError(str(e)) from None


def preflight(views, *, model=None, target_size: int | None = None, mode: str = "crop",
              max_views: int = DEFAULT_MAX_VIEWS, device: str = "cpu", dtype: str = "fp32", gaussians: bool = True,
              memory_limit_gib: float | None = None, offline: bool = False) -> int:
    """Every check that needs no decoded pixel and no loaded weight, before either: the view count, the
    model folder and its configuration, the input size, and the memory the whole run needs (weights,
    decoded images and activations) against what is free. ``views``: a :class:`ViewPlan` (headers
    only) or decoded :class:`Views`. Returns the input size the run will use."""
    if not 1 <= max_views <= MAX_VIEWS:
        raise ReconstructionError(f"max_views must be between 1 and {MAX_VIEWS}, got {max_views}")
    S = len(views.names)
    if S > max_views:
        raise ReconstructionError(f"{S} views exceed the maximum of {max_views}; raise --max-views (memory grows "
                                  "with the number of views) or subsample the input (a video: --max-frames, --fps)")
    torch_device, precision = _device_and_precision(device, dtype)
    weights = 0
    if isinstance(model, torch.nn.Module):
        config, precision = model.config, precision_name(model)
    else:
        folder = DEFAULT_MODEL_DIR if model is None else model_folder(model, offline)
        try:
            config = parse_config(read_config(folder))
        except ConfigError as e:
            raise CheckpointError(f"{Path(folder) / 'config.json'}: {e}") from None
        if _cache_key(model, torch_device, precision) not in _MODEL_CACHE:
            weights = stored_parameters(folder) * DTYPES[precision].itemsize
    size = config.pipeline.target_size if target_size is None else target_size
    if isinstance(size, bool) or not isinstance(size, int) or not config.patch_size <= size <= 4088 \
            or size % config.patch_size:
        raise ReconstructionError(f"input size {size!r} must be a multiple of {config.patch_size} between "
                                  f"{config.patch_size} and 4088 (the model was trained at {config.img_size})")
    W, H = processed_size(views.sizes, mode, size)
    images = views.decoded_bytes if isinstance(views, ViewPlan) else 0
    limit = None if memory_limit_gib is None else int(memory_limit_gib * GIB)
    check_fits(config, precision, S, H, W, torch_device, gaussians, limit=limit, weights=weights, images=images)
    return size


def _anchor_first_camera(pred_c2w: np.ndarray, scale: float) -> Similarity:
    """The similarity that puts the first predicted camera at the identity, scaled by ``scale``."""
    R0, t0 = pred_c2w[0, :3, :3], pred_c2w[0, :3, 3]
    return Similarity(scale, R0.T, -scale * R0.T @ t0, "first camera" + (" + depth-prior scale" if scale != 1 else ""))


def _median_depth_ratio(prior_depth: np.ndarray, pred_depth: np.ndarray) -> float:
    valid = (prior_depth > 0) & np.isfinite(pred_depth) & (pred_depth > 0)
    if not valid.any():
        raise PriorError("the depth priors share no valid pixel with the predicted depth; cannot fix the scale")
    return float(np.median(prior_depth[valid] / pred_depth[valid]))


def reconstruct(inputs, *, model=None, cameras=None, poses=None, intrinsics=None, depth=None,
                depth_scale: float = 0.001, use_poses: bool = True, use_intrinsics: bool = True,
                use_depth: bool = True, mode: str = "crop", target_size: int | None = None, fps: float | None = None,
                max_frames: int | None = None, max_views: int = DEFAULT_MAX_VIEWS, device: str = "cpu",
                dtype: str = "fp32", filters: FilterOptions = FilterOptions(), voxel_size: float = 0.002,
                pose_output: str = "aligned", intrinsics_output: str = "prior", gaussians: bool = True,
                memory_limit_gib: float | None = None, offline: bool = False, progress=None) -> Reconstruction:
    """Reconstruct a scene (see the module docstring).

    ``inputs``: folder, image paths, a video, arrays, or what ``inputs.plan_views`` / ``load_views``
    made of them. Every check of :func:`preflight` runs before any pixel is decoded or weight loaded.
    ``model``: a loaded WorldMirror, a checkpoint folder or hub id (``weights.model_folder``;
    ``offline``: the local cache only), or None for the bundled small demo model
    (``weights.DEFAULT_MODEL_NOTE``). Priors: ``cameras`` (cameras.json),
    ``poses`` [S,4,4] camera-to-world OpenCV, ``intrinsics`` [S,3,3] original pixels, ``depth``
    (folder matched by stem, or arrays); ``use_*`` switch given priors off. ``pose_output``:
    "aligned" (predicted cameras mapped into the prior frame) or "prior" (the prior poses
    themselves); ``intrinsics_output``: "prior" (given K) or "predicted". ``voxel_size`` merges
    Gaussians in model units (the model's scene is normalised to a mean distance of about 1);
    0 keeps one Gaussian per kept pixel, in (view, row, column) order; ``gaussians=False`` skips the
    Gaussian branch (empty Gaussian arrays; less memory and time). Before the forward pass the
    memory it needs is compared with what is free (or ``memory_limit_gib``): a
    ``memory.MemoryBudgetError`` names the largest view count that fits.
    ``target_size``: the model input size; None takes the one the model declares
    (``config.pipeline.target_size``: 518 for the official model, 154 for the demo model). ``dtype``:
    "auto", "fp32" or "bf16" (``precision.resolve``; emulated bf16 is noted in ``info["notes"]``).
    ``progress(stage, fraction)`` reports "loading", "encoding", "heads", "merging".
    """
    if pose_output not in ("aligned", "prior") or intrinsics_output not in ("prior", "predicted"):
        raise ReconstructionError(f"pose_output must be aligned|prior and intrinsics_output prior|predicted, "
                                  f"got {pose_output!r}, {intrinsics_output!r}")
    _device_and_precision(device, dtype)  # unknown options first, before the inputs
    report = progress or (lambda stage, fraction: None)
    report("loading", 0.0)
    plan = inputs if isinstance(inputs, (Views, ViewPlan)) else plan_views(inputs, fps=fps, max_frames=max_frames)
    checks = dict(model=model, mode=mode, max_views=max_views, device=device, dtype=dtype, gaussians=gaussians,
                  memory_limit_gib=memory_limit_gib, offline=offline)
    target_size = preflight(plan, target_size=target_size, **checks)
    priors = load_priors(plan, poses=poses if use_poses else None, intrinsics=intrinsics if use_intrinsics else None,
                         depth=depth if use_depth else None, cameras=cameras, depth_scale=depth_scale)
    if not use_poses:
        priors.c2w = None
    if not use_intrinsics:
        priors.K = None
    views = load_views(plan)
    report("loading", 0.3)
    torch_device = resolve_device(device)
    net = get_model(model, torch_device, dtype, offline)
    dtype = precision_name(net)  # what really runs (a given model keeps its own precision)
    notes = [note] if dtype == "bf16" and (note := emulation_note(torch_device)) else []
    size = processed_size(views.sizes, mode, target_size)
    tfs = [view_transform(w, h, size, mode, target_size) for w, h in views.sizes]
    images = np.stack([resample_image(im, tf) for im, tf in zip(views.images, tfs)])
    report("loading", 1.0)

    model_views = {"img": torch.from_numpy(images.transpose(0, 3, 1, 2))[None]}
    flags = [int(priors.c2w is not None), int(priors.depth is not None), int(priors.K is not None)]
    if priors.c2w is not None:
        relative = np.linalg.inv(priors.c2w[0]) @ priors.c2w  # the model wants poses relative to view 0
        model_views["camera_poses"] = torch.from_numpy(relative.astype(np.float32))[None]
    if priors.K is not None:
        Kp = np.stack([K_to_model(tf.K_to_processed(K)) for tf, K in zip(tfs, priors.K)])
        model_views["camera_intrs"] = torch.from_numpy(Kp.astype(np.float32))[None]
    prior_depth = None
    if priors.depth is not None:
        prior_depth = np.stack([resample_depth(d, tf, w, h) for d, tf, (w, h) in zip(priors.depth, tfs, views.sizes)])
        model_views["depthmap"] = torch.from_numpy(prior_depth)[None]
    H, W = images.shape[1:3]
    limit = None if memory_limit_gib is None else int(memory_limit_gib * GIB)
    check_fits(net.config, dtype, len(images), H, W, torch_device, gaussians, limit=limit)
    with torch.no_grad():
        out = net(model_views, cond_flags=flags, merge_gaussians=False, progress=report, gaussians=gaussians,
                  frames_chunk=head_chunk(dtype, H, W, len(images)))
    pred = {k: v[0].float().cpu().numpy() for k, v in out.items() if k != "splats"}
    pred_c2w = c2w_from_camera_params(pred["camera_params"])
    depth_pred = pred["depth"][..., 0]

    # Frame of the result.
    fallback = _median_depth_ratio(prior_depth, depth_pred) if prior_depth is not None else None
    if priors.c2w is not None:
        sim = fit_similarity(pred_c2w, priors.c2w, fallback_scale=fallback)
        frame = "prior"
    else:
        sim = _anchor_first_camera(pred_c2w, fallback if fallback is not None else 1.0)
        frame = "first_camera"
    c2w = priors.c2w if (pose_output == "prior" and priors.c2w is not None) else sim.cameras(pred_c2w)
    if intrinsics_output == "prior" and priors.K is not None:
        K = priors.K
    else:
        K = np.stack([tf.K_to_original(k) for tf, k in zip(tfs, K_from_model(pred["camera_intrs"]))])

    mask = keep_mask(depth_pred, pred["pts3d_conf"], pred["normals"], filters,
                     inside=np.stack([inside_image(tf, w, h) for tf, (w, h) in zip(tfs, views.sizes)]))
    normals_world = np.einsum("sij,shwj->shwi", sim.R @ pred_c2w[:, :3, :3], pred["normals"]).astype(np.float32)

    if "splats" in out:
        report("merging", 0.5)
        keep = torch.from_numpy(mask.reshape(-1))
        kept = {k: v[keep].float().cpu() for k, v in out["splats"][0].items()}
        merged = voxel_merge(voxel_size=voxel_size, **kept) if voxel_size > 0 else kept
        report("merging", 1.0)
    else:  # no Gaussian branch: empty arrays of the usual shapes
        merged = {"means": torch.zeros(0, 3), "scales": torch.zeros(0, 3), "quats": torch.zeros(0, 4),
                  "opacities": torch.zeros(0), "sh": torch.zeros(0, 1, 3)}

    info = {
        "frame": frame,
        "priors_used": {"poses": priors.c2w is not None, "intrinsics": priors.K is not None,
                        "depth": priors.depth is not None},
        "alignment": {"method": sim.method, "scale": sim.scale, "rotation": sim.R, "translation": sim.t,
                      "rotation_residual_deg": sim.rotation_residual_deg, "centre_residual": sim.centre_residual},
        "options": {"mode": mode, "target_size": target_size, "pose_output": pose_output,
                    "intrinsics_output": intrinsics_output, "voxel_size": voxel_size, "filters": asdict(filters),
                    "device": str(torch_device), "dtype": dtype,
                    "model": "default (small demo model)" if model is None else str(model)},
        "sources": [str(s) if s is not None else None for s in views.sources],
        "notes": notes,
    }
    return Reconstruction(
        names=views.names,
        original_sizes=np.array(views.sizes, dtype=np.int64),
        transforms=np.array([[tf.sx, tf.sy, tf.tx, tf.ty] for tf in tfs]),
        crop_boxes=np.array([tf.crop_box for tf in tfs]),
        c2w=np.asarray(c2w, dtype=np.float64),
        K=np.asarray(K, dtype=np.float64),
        K_processed=np.stack([tf.K_to_processed(k) for tf, k in zip(tfs, K)]),
        images=np.round(images * 255).astype(np.uint8),
        depth=(depth_pred * sim.scale).astype(np.float32),
        depth_conf=pred["depth_conf"],
        points=sim.points(pred["pts3d"]),
        points_conf=pred["pts3d_conf"],
        normals_cam=pred["normals"],
        normals_world=normals_world,
        normals_conf=pred["normals_conf"],
        mask=mask,
        gaussian_means=sim.points(merged["means"].numpy()),
        gaussian_scales=(merged["scales"].numpy() * sim.scale).astype(np.float32),
        gaussian_quats=sim.quaternions(merged["quats"].numpy()),
        gaussian_opacities=merged["opacities"].numpy(),
        gaussian_sh_dc=merged["sh"][:, 0].numpy(),
        info=info,
    )
