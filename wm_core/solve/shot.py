"""A shot's camera solve: tracks guided by the predicted geometry, bundle adjustment, then tracks
guided again by the solved cameras with a tighter tolerance and a final adjustment.

Inputs are a reconstruction's frames in one frame of reference (``c2w`` OpenCV camera-to-world,
``K`` and pixels in the pixel-centre convention of ``geometry``, z-depth in the units of ``c2w``);
the solved cameras come back in that frame (``bundle.bundle_adjust``).
"""

from __future__ import annotations

import numpy as np

from .bundle import CameraSolve, bundle_adjust
from .tracks import chain_tracks, detect, match_pairs

FIRST_GUIDE = 0.05  # of the image diagonal: feed-forward cameras are off by degrees
SECOND_GUIDE_PX = 4.0  # once the cameras are solved


def solve_shot(images, c2w: np.ndarray, K: np.ndarray, depth: np.ndarray, *, window: int = 5, lens: str = "RADIAL",
               fixed_poses=None, fixed_intrinsics: bool = False, max_features: int = 4000) -> CameraSolve:
    """Solve the cameras of ``images`` (S frames of one size) from the predicted ``c2w`` [S, 4, 4],
    ``K`` [S, 3, 3] and ``depth`` [S, H, W] (see the module docstring)."""
    H, W = np.shape(images[0])[:2]
    features = detect(images, max_features)
    guide = FIRST_GUIDE * float(np.hypot(W, H))
    tracks = chain_tracks(features, match_pairs(features, window, c2w, K, depth, guide))
    first = bundle_adjust(tracks, c2w, K, (W, H), lens=lens, fixed_poses=fixed_poses,
                          fixed_intrinsics=fixed_intrinsics)
    # Guided again by the solved cameras (pinhole part; the distortion is small within the tolerance).
    solved_K = np.repeat(first.lens.K[None], len(c2w), axis=0)
    tracks = chain_tracks(features, match_pairs(features, window, first.c2w, solved_K, depth, SECOND_GUIDE_PX +
                                                _distortion_px(first, W, H)))
    final = bundle_adjust(tracks, first.c2w, solved_K, (W, H), lens=lens, fixed_poses=fixed_poses,
                          fixed_intrinsics=fixed_intrinsics)
    final.notes.append(f"tracks: {len(np.unique(tracks.track))} over {len(c2w)} frames (window {window})")
    return final


def _distortion_px(solve: CameraSolve, W: int, H: int) -> float:
    """The largest displacement the solved distortion causes in the image (at a corner), px."""
    k = solve.lens.distortion
    f = solve.lens.K[0, 0]
    r2 = ((W / 2) ** 2 + (H / 2) ** 2) / f ** 2
    return float(f * np.sqrt(r2) * abs(k["k1"] * r2 + k["k2"] * r2 ** 2))

