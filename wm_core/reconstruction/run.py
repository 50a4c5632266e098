"""Running the model: the device, the precision, the one model kept per process, the checks before
any pixel is decoded or weight loaded (:func:`preflight`), and the forward pass (:func:`run_model`),
whose outputs come back as numpy arrays with the cameras decoded in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..config import DEFAULT_MODEL_DIR, ConfigError, config_file, parse_config
from ..contract import MAX_INPUT_SIZE, MAX_VIEWS
from ..inputs import ViewPlan
from ..memory import GIB, check_fits, head_chunk
from ..models.cameras import camera_params_to_matrices
from ..precision import DTYPES, PrecisionError, precision_name, resolve as resolve_precision
from ..preprocess import capped_target, processed_size
from ..weights import CheckpointError, load_pretrained, model_folder, read_config, stored_parameters
from .prepare import ModelInputs

DEFAULT_MAX_VIEWS = 64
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


def device_and_precision(device: str, dtype: str) -> tuple[torch.device, str]:
    torch_device = resolve_device(device)
    try:
        return torch_device, resolve_precision(dtype, torch_device)
    except PrecisionError as e:
        raise ReconstructionError(str(e)) from None


def preflight(views, *, model=None, target_size: int | None = None, mode: str | None = None,
              max_views: int = DEFAULT_MAX_VIEWS, device: str = "cpu", dtype: str = "fp32", gaussians: bool = True,
              memory_limit_gib: float | None = None, offline: bool = False,
              refine_cameras: bool = False, window: int | None = None, mesh=None,
              refine_gaussians=None) -> tuple[int, str]:
    """Every check that needs no decoded pixel and no loaded weight, before either: the view count, the
    model folder and its configuration, the input size, one frame size for ``refine_cameras``, the
    ``mesh`` options (``mesh.MeshOptions.check``: 2 or more views, the library), the
    ``refine_gaussians`` options (``gaussian_refine.RefineOptions.check``, the Gaussian branch on), and the
    memory the whole run needs (weights,
    decoded images and activations) against what is free. ``views``: a :class:`ViewPlan` (headers
    only) or decoded :class:`Views`. Returns the input size and the preprocessing mode the run will
    use: those given, else the model's (``config.PipelineConfig``: 1.0 518 crop; 2.0 952 resize,
    never above the images' own size). With ``window`` (views per forward pass, ``windows``) the
    view limit and the activations are those of one window."""
    if not 1 <= max_views <= MAX_VIEWS:
        raise ReconstructionError(f"max_views must be between 1 and {MAX_VIEWS}, got {max_views}")
    S = len(views.names)
    if window is not None and (isinstance(window, bool) or not isinstance(window, int) or not 3 <= window <= max_views):
        raise ReconstructionError(f"window must be a whole number of views between 3 and max_views ({max_views}), "
                                  f"got {window!r}")
    per_pass = S if window is None else min(S, window)
    if S > MAX_VIEWS or per_pass > max_views:
        raise ReconstructionError(f"{S} views exceed the maximum of {max_views if window is None else MAX_VIEWS}; "
                                  + ("raise --max-views (memory grows with the number of views), run overlapping "
                                     "--window passes" if window is None else "split the shot")
                                  + " or subsample the input (a video: --max-frames, --fps)")
    if refine_cameras and (S < 2 or len(set(views.sizes)) != 1):
        raise ReconstructionError(f"refine_cameras needs 2 or more frames of one size (one lens), got {S} frame(s) "
                                  f"of sizes {sorted(set(views.sizes))}")
    if mesh is not None:
        mesh.check(S)
    if refine_gaussians is not None:
        refine_gaussians.check()
        if not gaussians:
            raise ReconstructionError("refine_gaussians needs the Gaussians: it cannot run with gaussians=False "
                                      "(--no-gaussians)")
    torch_device, precision = device_and_precision(device, dtype)
    weights = 0
    if isinstance(model, torch.nn.Module):
        config, precision = model.config, precision_name(model)
    else:
        folder = DEFAULT_MODEL_DIR if model is None else model_folder(model, offline)
        try:
            config = parse_config(read_config(folder))
        except ConfigError as e:
            raise CheckpointError(f"{config_file(folder)}: {e}") from None
        if _cache_key(model, torch_device, precision) not in _MODEL_CACHE:
            weights = stored_parameters(folder) * DTYPES[precision].itemsize
    mode = config.pipeline.mode if mode is None else mode
    size = config.pipeline.target_size if target_size is None else target_size
    if target_size is None and not config.pipeline.upscale:
        size = capped_target(views.sizes, mode, size)
    if isinstance(size, bool) or not isinstance(size, int) or not config.patch_size <= size <= MAX_INPUT_SIZE \
            or size % config.patch_size:
        raise ReconstructionError(f"input size {size!r} must be a multiple of {config.patch_size} between "
                                  f"{config.patch_size} and {MAX_INPUT_SIZE} (the model was trained at {config.img_size})")
    W, H = processed_size(views.sizes, mode, size)
    images = views.decoded_bytes if isinstance(views, ViewPlan) else 0
    limit = None if memory_limit_gib is None else int(memory_limit_gib * GIB)
    check_fits(config, precision, per_pass, H, W, torch_device, gaussians, limit=limit, weights=weights, images=images)
    return size, mode


@dataclass
class Prediction:
    """The model's outputs for one scene: ``arrays`` (every output but the Gaussians, numpy float32,
    batch dimension dropped), ``c2w`` [S, 4, 4] float64 camera-to-world decoded from
    ``camera_params`` (orthonormal to float64 precision), ``splats`` (the per-pixel Gaussians as
    torch tensors, None without the Gaussian branch)."""

    arrays: dict
    c2w: np.ndarray
    splats: dict | None


def run_model(net, inputs: ModelInputs, device: torch.device, gaussians: bool, memory_limit_gib: float | None,
              progress) -> Prediction:
    """The forward pass on ``inputs`` after the memory check against what is free (or the limit)."""
    precision = precision_name(net)
    S, H, W = inputs.images.shape[:3]
    limit = None if memory_limit_gib is None else int(memory_limit_gib * GIB)
    check_fits(net.config, precision, S, H, W, device, gaussians, limit=limit)
    with torch.no_grad():
        out = net(inputs.tensors, cond_flags=inputs.cond_flags, merge_gaussians=False, progress=progress,
                  gaussians=gaussians, frames_chunk=head_chunk(precision, H, W, S))
    arrays = {k: v[0].float().cpu().numpy() for k, v in out.items() if k != "splats"}
    params = torch.from_numpy(arrays["camera_params"]).double()
    c2w = camera_params_to_matrices(params, H, W)[0].numpy()
    return Prediction(arrays, c2w, out["splats"][0] if "splats" in out else None)

