"""Shots longer than one forward pass: the model runs over overlapping windows of views, each in its
own model frame, and the windows are chained into the first window's frame by the similarity that
maps each window's cameras of the frames it shares with the ones before onto theirs
(``geometry.fit_similarity``: rotations averaged, the scale the median ratio of the shared frames'
depths, then the translation from the centres; a scale from the shared centres alone collapses a
slow shot, whose few shared frames barely move against their noise).
Every frame keeps the outputs of the first window that holds it. Memory is bounded by the window,
time grows linearly with the frames.

Conventions as ``run.Prediction``: c2w OpenCV camera-to-world; world-frame outputs (points,
Gaussian centres, scales, orientations) and depths are mapped by each window's similarity;
camera-frame outputs (normals, confidences, masks, K) are unchanged.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from ..geometry import Similarity, fit_similarity
from .prepare import ModelInputs
from .run import Prediction, ReconstructionError, run_model

DEPTH_KEYS = ("depth", "gs_depth")  # z-depths: scaled by the window's similarity
WORLD_POINT_KEYS = ("pts3d",)  # world points: mapped by it
DROPPED_KEYS = ("camera_params", "camera_poses")  # the window's own camera encoding: replaced by c2w


def check_window(window: int, overlap: int) -> None:
    """Consecutive windows must share 2 or more views (a similarity from cameras needs two)."""
    if isinstance(overlap, bool) or not isinstance(overlap, int) or not 2 <= overlap < window:
        raise ReconstructionError(f"window overlap must be at least 2 views and less than the window ({window}), "
                                  f"got {overlap!r}")


def window_starts(views: int, window: int, overlap: int) -> list[int]:
    """First view of each window of ``window`` views, consecutive windows sharing ``overlap`` views or
    more; the last window ends at the last view."""
    check_window(window, overlap)
    if views <= window:
        return [0]
    step = window - overlap
    starts = list(range(0, views - window, step)) + [views - window]
    return sorted(set(starts))


def _window_inputs(inputs: ModelInputs, a: int, b: int) -> ModelInputs:
    """The model inputs of views a..b-1, pose priors re-expressed relative to view a (the model's
    convention: poses relative to the first view)."""
    tensors = {k: v[:, a:b] for k, v in inputs.tensors.items()}
    if "camera_poses" in tensors:
        poses = tensors["camera_poses"][0].double()
        tensors["camera_poses"] = (torch.linalg.inv(poses[0]) @ poses).float()[None]
    prior_depth = None if inputs.prior_depth is None else inputs.prior_depth[a:b]
    return replace(inputs, images=inputs.images[a:b], transforms=inputs.transforms[a:b], tensors=tensors,
                   prior_depth=prior_depth)


def _depth_ratio(chained: np.ndarray, own: np.ndarray) -> float:
    """The median ratio of the shared frames' depths in the chain's frame to the window's own."""
    valid = np.isfinite(chained) & np.isfinite(own) & (chained > 0) & (own > 0)
    if not valid.any():
        raise ReconstructionError("the windows' shared views have no valid depth to chain their scale")
    return float(np.median(chained[valid] / own[valid]))


def _mapped_splats(splats: dict, sim: Similarity) -> dict:
    out = dict(splats)
    out["means"] = torch.from_numpy(sim.points(splats["means"].float().numpy()).astype(np.float32))
    out["scales"] = splats["scales"] * sim.scale
    out["quats"] = torch.from_numpy(sim.quaternions(splats["quats"].float().numpy()).astype(np.float32))
    return out


def run_windows(net, inputs: ModelInputs, device, gaussians: bool, memory_limit_gib, progress, window: int,
                overlap: int) -> tuple[Prediction, list[dict]]:
    """One :class:`Prediction` for all views from forward passes over windows of at most ``window``
    views (see the module docstring), and per window its views and the similarity that chained it
    (``{"views": [a, b], "scale", "rotation_residual_deg", "centre_residual", "seconds"}``, the
    forward pass's wall time)."""
    S, H, W = inputs.images.shape[:3]
    starts = window_starts(S, window, overlap)
    owner = np.full(S, -1)
    c2w = np.zeros((S, 4, 4))
    arrays: dict = {}
    splats: list = [None] * S
    report = []
    for k, a in enumerate(starts):
        b = min(a + window, S)
        stage = lambda name, fraction, k=k: progress(name, (k + fraction) / len(starts))
        began = time.perf_counter()
        pred = run_model(net, _window_inputs(inputs, a, b), device, gaussians, memory_limit_gib, stage)
        seconds = time.perf_counter() - began
        local = np.arange(a, b)
        shared = local[owner[local] >= 0]
        if k == 0:
            sim = Similarity(method="first window")
        elif len(shared) < 2:
            raise ReconstructionError(f"window {k} (views {a}..{b - 1}) shares {len(shared)} view(s) with the ones "
                                      "before; chaining needs 2 or more (raise the overlap)")
        else:
            sim = fit_similarity(pred.c2w[shared - a], c2w[shared],
                                 scale=_depth_ratio(arrays["depth"][shared], pred.arrays["depth"][shared - a]))
        new = local[owner[local] < 0]
        owner[new] = k
        c2w[new] = sim.cameras(pred.c2w[new - a])
        for key, value in pred.arrays.items():
            if key in DROPPED_KEYS:
                continue
            value = value[new - a]
            value = value * sim.scale if key in DEPTH_KEYS else sim.points(value) if key in WORLD_POINT_KEYS else value
            arrays.setdefault(key, np.zeros((S,) + value.shape[1:], value.dtype))[new] = value
        if pred.splats is not None:
            per_view = {key: v.reshape((b - a, H * W) + v.shape[1:]) for key, v in _mapped_splats(pred.splats, sim).items()}
            for i in new:
                splats[i] = {key: v[i - a] for key, v in per_view.items()}
        report.append({"views": [int(a), int(b)], "scale": float(sim.scale),
                       "rotation_residual_deg": float(sim.rotation_residual_deg),
                       "centre_residual": float(sim.centre_residual), "seconds": round(seconds, 3)})
    merged = None if splats[0] is None else {key: torch.cat([s[key] for s in splats]) for key in splats[0]}
    return Prediction(arrays, c2w, merged), report
