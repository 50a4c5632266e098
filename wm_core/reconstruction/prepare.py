"""Views and priors -> the model's input tensors, with the exact pixel map of every view.

Every view is resampled to one processed size (``preprocess``: an exact :class:`ViewTransform`
per view); priors follow the model's training distribution: poses relative to the first view
(OpenCV c2w), K in processed pixels of the engine's integer-pixel convention
(``geometry.K_to_model``), depth resampled to the processed grid (0 = invalid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry import ViewTransform, K_to_model
from ..inputs import Priors, Views
from ..preprocess import processed_size, resample_depth, resample_image, view_transform


@dataclass
class ModelInputs:
    """What the model runs on: ``images`` [S, H, W, 3] float32 in [0, 1] (processed grid),
    ``transforms`` (one :class:`ViewTransform` per view), ``tensors`` (the model's view dict, batch of
    one), ``cond_flags`` ([pose, depth, intrinsics]) and ``prior_depth`` [S, H, W] (or None)."""

    images: np.ndarray
    transforms: list[ViewTransform]
    tensors: dict
    cond_flags: list[int]
    prior_depth: np.ndarray | None


def prepare(views: Views, priors: Priors, mode: str, target_size: int) -> ModelInputs:
    """Resample ``views`` and ``priors`` to the processed size of ``mode`` at ``target_size``."""
    size = processed_size(views.sizes, mode, target_size)
    tfs = [view_transform(w, h, size, mode, target_size) for w, h in views.sizes]
    images = np.stack([resample_image(im, tf) for im, tf in zip(views.images, tfs)])
    tensors = {"img": torch.from_numpy(images.transpose(0, 3, 1, 2))[None]}
    flags = [int(priors.c2w is not None), int(priors.depth is not None), int(priors.K is not None)]
    if priors.c2w is not None:
        relative = np.linalg.inv(priors.c2w[0]) @ priors.c2w
        tensors["camera_poses"] = torch.from_numpy(relative.astype(np.float32))[None]
    if priors.K is not None:
        Kp = np.stack([K_to_model(tf.K_to_processed(K)) for tf, K in zip(tfs, priors.K)])
        tensors["camera_intrs"] = torch.from_numpy(Kp.astype(np.float32))[None]
    prior_depth = None
    if priors.depth is not None:
        prior_depth = np.stack([resample_depth(d, tf, w, h) for d, tf, (w, h) in zip(priors.depth, tfs, views.sizes)])
        tensors["depthmap"] = torch.from_numpy(prior_depth)[None]
    return ModelInputs(images, tfs, tensors, flags, prior_depth)
