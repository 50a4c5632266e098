"""wm_core: the WorldMirror engine (model, weights, reconstruction, exporters, CLI).

The front door: ``wm_core.reconstruct(inputs, ...)`` -> ``wm_core.Reconstruction`` (the pipeline:
``wm_core/reconstruction/``).

``import wm_core`` does not import torch: the torch-based names below are resolved lazily, so
numpy-only modules (formats, camera maths) stay usable from Blender's Python.
"""

_LAZY = {
    "build_model": "wm_core.weights",
    "load_weights": "wm_core.weights",
    "load_pretrained": "wm_core.weights",
    "CheckpointError": "wm_core.weights",
    "verify_checkpoint": "wm_core.weights",
    "save_pretrained": "wm_core.weights",
    "WorldMirror": "wm_core.models.worldmirror",
    "InputError": "wm_core.models.worldmirror",
    "reconstruct": "wm_core.reconstruction.pipeline",
    "ReconstructionError": "wm_core.reconstruction.run",
    "Reconstruction": "wm_core.reconstruction.result",
    "MeshOptions": "wm_core.reconstruction.mesh",
    "RefineOptions": "wm_core.reconstruction.gaussian_refine",
}

__all__ = sorted(_LAZY) + ["ConfigError", "parse_config"]

from .config import ConfigError, parse_config  # noqa: E402  (pure Python)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'wm_core' has no attribute {name!r}")
