"""The frame of a result: the similarity that maps the model's frame into the caller's (numpy).

With pose priors: the similarity fitted from the predicted to the prior cameras (``geometry.
fit_similarity``; a depth prior's median depth ratio fixes the scale when the centres cannot);
without: the first predicted camera becomes the identity, at the model's scale or the depth
prior's. Cameras are OpenCV c2w [S, 4, 4]; K in original pixels, pixel-centre convention.
"""

from __future__ import annotations

import numpy as np

from ..geometry import K_from_model, Similarity, ViewTransform, fit_similarity
from ..inputs import PriorError, Priors


def anchor_first_camera(pred_c2w: np.ndarray, scale: float) -> Similarity:
    """The similarity that puts the first predicted camera at the identity, scaled by ``scale``."""
    R0, t0 = pred_c2w[0, :3, :3], pred_c2w[0, :3, 3]
    return Similarity(scale, R0.T, -scale * R0.T @ t0, "first camera" + (" + depth-prior scale" if scale != 1 else ""))


def median_depth_ratio(prior_depth: np.ndarray, pred_depth: np.ndarray) -> float:
    """Median of prior / predicted depth over the pixels valid in both ([S, H, W] each)."""
    valid = (prior_depth > 0) & np.isfinite(pred_depth) & (pred_depth > 0)
    if not valid.any():
        raise PriorError("the depth priors share no valid pixel with the predicted depth; cannot fix the scale")
    return float(np.median(prior_depth[valid] / pred_depth[valid]))


def fit_frame(pred_c2w: np.ndarray, prior_c2w: np.ndarray | None, prior_depth: np.ndarray | None,
              pred_depth: np.ndarray) -> tuple[Similarity, str]:
    """(similarity model -> result frame, frame name "prior" or "first_camera")."""
    fallback = median_depth_ratio(prior_depth, pred_depth) if prior_depth is not None else None
    if prior_c2w is not None:
        return fit_similarity(pred_c2w, prior_c2w, fallback_scale=fallback), "prior"
    return anchor_first_camera(pred_c2w, fallback if fallback is not None else 1.0), "first_camera"


def output_cameras(sim: Similarity, pred_c2w: np.ndarray, pred_K_model: np.ndarray, priors: Priors,
                   transforms: list[ViewTransform], pose_output: str,
                   intrinsics_output: str) -> tuple[np.ndarray, np.ndarray]:
    """The result's (c2w, K in original pixels): the prior poses (``pose_output`` "prior") or the
    predicted ones mapped by ``sim``; the prior K (``intrinsics_output`` "prior") or the predicted
    ``pred_K_model`` (processed pixels, engine convention) mapped back to the original images."""
    c2w = priors.c2w if (pose_output == "prior" and priors.c2w is not None) else sim.cameras(pred_c2w)
    if intrinsics_output == "prior" and priors.K is not None:
        return c2w, priors.K
    return c2w, np.stack([tf.K_to_original(k) for tf, k in zip(transforms, K_from_model(pred_K_model))])
