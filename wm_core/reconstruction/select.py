"""What a reconstruction keeps: the per-pixel filters shared by points, depth meshes and Gaussians
(numpy + OpenCV), then the voxel merge of the kept per-pixel Gaussians (torch, imported on use).

Official defaults (SPEC §10.2, SPEC-WM2 §10.2), taken from the model (``config.PipelineConfig``):
drop the lowest 10 % point confidences of each view (1.0; the 2.0 pipeline leaves this off and uses
its mask instead); drop pixels that are both a depth edge (3x3 relative depth range > 0.03) and a normal edge
(largest angle to a 3x3 neighbour, max-pooled over 3x3, > the model's angle: 5 degrees for 1.0, 1 for
2.0). The official normal-edge code transposes its mask window (SPEC ODDITY-A7); here the window is
the same for normals and mask. A model with a depth-mask channel (2.0) also drops invalid and sky
pixels: those whose mask probability is at most the model's threshold (0.45).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from .mesh import DEPTH_EDGE_THRESHOLD

_KERNEL = np.ones((3, 3), np.uint8)
_OFFSETS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
# The mask outputs in the order the official pipeline reads them (first present; logits get a sigmoid).
MASK_KEYS = ("gs_depth_mask_logits", "gs_depth_mask", "depth_mask_logits", "depth_mask")


@dataclass(frozen=True)
class FilterOptions:
    """The per-pixel filters; None takes the model's value (``config.PipelineConfig``)."""

    confidence_percentile: float | None = None  # per view, of the point confidence; 0 keeps all (1.0: 10, 2.0: 0)
    edge_filter: bool = True
    depth_edge_threshold: float = DEPTH_EDGE_THRESHOLD  # relative 3x3 depth range
    normal_edge_threshold_deg: float | None = None  # 1.0: 5 degrees, 2.0: 1 degree
    min_depth: float = 0.0  # in model units (before any scale alignment)
    depth_mask: bool = True  # models with a mask channel (2.0): drop invalid and sky pixels
    depth_mask_threshold: float | None = None  # keep a mask probability above this (official 0.45)

    def __post_init__(self):
        if self.confidence_percentile is not None and not 0 <= self.confidence_percentile < 100:  # False for NaN
            raise ValueError(f"confidence percentile must be in [0, 100), got {self.confidence_percentile}")
        for name, value, low in (("min depth", self.min_depth, 0.0), ("depth edge threshold", self.depth_edge_threshold,
                                 None), ("normal edge threshold", self.normal_edge_threshold_deg, None)):
            if value is not None and (not math.isfinite(value) or (value < low if low is not None else value <= 0)):
                raise ValueError(f"{name} must be a finite number {'>= 0' if low is not None else '> 0'}, got {value}")
        if self.depth_mask_threshold is not None and not 0 <= self.depth_mask_threshold < 1:
            raise ValueError(f"depth mask threshold must be in [0, 1), got {self.depth_mask_threshold}")

    def for_model(self, pipeline) -> "FilterOptions":
        """These options with every None replaced by the model's value (a ``config.PipelineConfig``)."""
        names = ("confidence_percentile", "normal_edge_threshold_deg", "depth_mask_threshold")
        return replace(self, **{n: getattr(pipeline, n) for n in names if getattr(self, n) is None})


def mask_probability(arrays: dict) -> np.ndarray | None:
    """[S, H, W] "valid, not sky" probability from a model's mask outputs (the first of MASK_KEYS
    present, as the official pipeline), None for a model without a mask channel."""
    key = next((k for k in MASK_KEYS if k in arrays), None)
    if key is None:
        return None
    value = arrays[key].astype(np.float64)
    return (1 / (1 + np.exp(-value)) if key.endswith("_logits") else value).astype(np.float32)


def depth_edges(depth: np.ndarray, valid: np.ndarray, threshold: float) -> np.ndarray:
    """[H, W] bool: 3x3 range of valid depths relative to the depth exceeds ``threshold``."""
    d = depth.astype(np.float32)
    hi = cv2.dilate(np.where(valid, d, -np.inf).astype(np.float32), _KERNEL, borderType=cv2.BORDER_REPLICATE)
    lo = cv2.erode(np.where(valid, d, np.inf).astype(np.float32), _KERNEL, borderType=cv2.BORDER_REPLICATE)
    with np.errstate(invalid="ignore", divide="ignore"):
        return valid & ((hi - lo) / d > threshold)


def normal_edges(normals: np.ndarray, valid: np.ndarray, threshold_deg: float) -> np.ndarray:
    """[H, W] bool: largest angle between a pixel's normal and its valid 3x3 neighbours (edge-padded),
    max-pooled over 3x3, exceeds ``threshold_deg``."""
    n = np.pad(normals, ((1, 1), (1, 1), (0, 0)), mode="edge")
    v = np.pad(valid, 1, mode="edge")
    H, W = valid.shape
    angle = np.zeros((H, W), np.float32)
    for dy, dx in _OFFSETS:
        nb = n[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
        ok = v[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] & valid
        a = np.degrees(np.arccos(np.clip((normals * nb).sum(-1), -1.0, 1.0)))
        angle = np.maximum(angle, np.where(ok, a, 0.0))
    return cv2.dilate(angle, _KERNEL, borderType=cv2.BORDER_REPLICATE) > threshold_deg


def keep_mask(depth, points_conf, normals, options: FilterOptions, inside=None, valid=None) -> np.ndarray:
    """[S, H, W] bool of the pixels kept, from depth [S,H,W], point confidence [S,H,W] and
    camera-frame normals [S,H,W,3]; ``inside`` [S,H,W] marks pixels that show the image (not padding);
    ``valid`` [S,H,W] is the mask probability (:func:`mask_probability`; None: no mask channel).
    ``options`` must be resolved (:meth:`FilterOptions.for_model`). The depth mask applies last, as
    in the official pipeline: confidence quantiles and edges see the masked pixels too (an edge
    against the sky still drops its flying pixels)."""
    masks = []
    inside = np.ones(depth.shape, bool) if inside is None else inside
    for d, conf, nrm, m in zip(depth, points_conf, normals, inside):
        m = m & np.isfinite(d) & (d > options.min_depth) & np.isfinite(conf)
        if options.confidence_percentile > 0 and m.any():
            m &= conf >= np.quantile(conf[m], options.confidence_percentile / 100.0)
        if options.edge_filter:
            m &= ~(depth_edges(d, m, options.depth_edge_threshold) & normal_edges(nrm, m, options.normal_edge_threshold_deg))
        masks.append(m)
    keep = np.stack(masks)
    return keep & (valid > options.depth_mask_threshold) if valid is not None and options.depth_mask else keep


GAUSSIAN_KEYS = ("means", "scales", "quats", "opacities", "sh")


def merge_gaussians(splats: dict | None, mask: np.ndarray, voxel_size: float, progress,
                    keep_unshared: bool = False) -> dict:
    """The per-pixel Gaussians (torch, [S*H*W, ...] in (view, row, column) order) of the kept pixels
    ``mask`` [S, H, W], merged per voxel of ``voxel_size`` model units (0: unmerged), as numpy
    ``means``, ``scales``, ``quats`` (w, x, y, z), ``opacities``, ``sh``; empty arrays without
    Gaussians (``splats`` None: the Gaussian branch was skipped). The merge is 1.0's in-model one
    (``voxel_merge``: opacity = Σw²/Σw, voxel order); ``keep_unshared`` gives 2.0's pipeline rule
    (SPEC-WM2 §10.3, W6): when no two Gaussians share a voxel they come back unchanged, in pixel
    order with their predicted opacities. ``progress(stage, fraction)`` reports "merging"."""
    if splats is None:
        return {"means": np.zeros((0, 3), np.float32), "scales": np.zeros((0, 3), np.float32),
                "quats": np.zeros((0, 4), np.float32), "opacities": np.zeros(0, np.float32),
                "sh": np.zeros((0, 1, 3), np.float32)}
    import torch

    from ..heads.gaussian_head import voxel_merge

    progress("merging", 0.5)
    keep = torch.from_numpy(mask.reshape(-1))
    kept = {k: splats[k][keep].float().cpu() for k in (*GAUSSIAN_KEYS, "weights")}
    merged = voxel_merge(voxel_size=voxel_size, **kept) if voxel_size > 0 else kept
    if keep_unshared and len(merged["means"]) == len(kept["means"]):
        merged = kept
    progress("merging", 1.0)
    return {k: merged[k].numpy() for k in GAUSSIAN_KEYS}
