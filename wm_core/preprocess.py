"""Resampling of images and priors to the model's input size, with the exact pixel mapping.

Modes (``target`` a multiple of 14, default 518):

* ``crop`` (the official default): width -> target, height -> ``round(h * target / w / 14) * 14``
  (Python rounding), then the central ``target`` rows when taller (portrait -> square crop).
* ``pad``: the longer side -> target, the shorter rounded to a multiple of 14 the same way, then
  centred white padding to ``target x target``.
* ``resize``: the longer side -> target, the shorter rounded to a multiple of 14; no crop or pad
  (the rounding stretches by under 7 px, and K records it).

Mixed sizes: all views go to the processed size of the most common original size (ties: the
first view's). Views of that size follow the mode's formula exactly; others are scaled uniformly
to cover (crop), fit inside (pad) or stretched to (resize) that size and centred. Every view's
mapping is an exact :class:`~wm_core.geometry.ViewTransform` (integer resize, integer offsets),
so K maps exactly: ``K_processed = A @ K_original``.
"""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np

from .contract import PREPROCESS_MODES as MODES
from .geometry import ViewTransform

PATCH = 14
PAD_VALUE = 1.0  # white, as the official pad mode


def _round14(x: float) -> int:
    return max(PATCH, round(x / PATCH) * PATCH)


def _own_layout(width: int, height: int, mode: str, target: int):
    """(resized w, h) and (processed W, H) of one view by the mode's formula."""
    if mode == "crop":
        rw, rh = target, _round14(height * (target / width))
        return (rw, rh), (target, min(rh, target))
    if width >= height:
        rw, rh = target, _round14(height * (target / width))
    else:
        rw, rh = _round14(width * (target / height)), target
    return (rw, rh), ((target, target) if mode == "pad" else (rw, rh))


def check_mode(mode: str, target: int) -> None:
    if mode not in MODES:
        raise ValueError(f"unknown preprocessing mode {mode!r}; expected one of {list(MODES)}")
    if target < PATCH or target % PATCH:
        raise ValueError(f"target size {target} must be a positive multiple of {PATCH}")


def _reference(sizes: list[tuple[int, int]]) -> tuple[int, int]:
    """The original (width, height) that sets the processed size: the most common (ties: the first)."""
    counts = Counter(sizes)
    return max(sizes, key=lambda s: (counts[s], -sizes.index(s)))


def capped_target(sizes: list[tuple[int, int]], mode: str, target: int) -> int:
    """``target`` without upscaling: at most the side of the reference view that ``target`` sets (the
    width in ``crop``, the longer side otherwise), floored to a multiple of 14, at least 28 (the
    WorldMirror 2.0 rule, SPEC-WM2 §3)."""
    width, height = _reference(sizes)
    side = width if mode == "crop" else max(width, height)
    return min(target, max(2 * PATCH, side // PATCH * PATCH))


def processed_size(sizes: list[tuple[int, int]], mode: str = "crop", target: int = 518) -> tuple[int, int]:
    """The one (W, H) all views go to: that of the most common original (width, height)."""
    check_mode(mode, target)
    return _own_layout(*_reference(sizes), mode, target)[1]


def view_transform(width: int, height: int, size: tuple[int, int], mode: str = "crop",
                   target: int = 518) -> ViewTransform:
    """The exact original -> processed pixel map of one view of ``width x height`` into ``size``."""
    W, H = size
    (rw, rh), own = _own_layout(width, height, mode, target)
    if own != (W, H):
        if mode == "resize":
            rw, rh = W, H
        else:
            pick = max if mode == "crop" else min  # cover or fit inside
            s = pick(W / width, H / height)
            rw, rh = pick(W, round(width * s)), pick(H, round(height * s))
    return ViewTransform(rw / width, rh / height, float((W - rw) // 2 if rw <= W else -((rw - W) // 2)),
                         float((H - rh) // 2 if rh <= H else -((rh - H) // 2)), (W, H))


def _place(resized: np.ndarray, tf: ViewTransform, fill: float) -> np.ndarray:
    """Crop or pad a resized array into the processed frame by the transform's integer offsets."""
    W, H = tf.processed_size
    out = np.full((H, W) + resized.shape[2:], fill, dtype=resized.dtype)
    tx, ty = int(tf.tx), int(tf.ty)
    src = resized[max(0, -ty):, max(0, -tx):]
    h, w = min(H - max(0, ty), src.shape[0]), min(W - max(0, tx), src.shape[1])
    out[max(0, ty):max(0, ty) + h, max(0, tx):max(0, tx) + w] = src[:h, :w]
    return out


def _resized_size(tf: ViewTransform, width: int, height: int) -> tuple[int, int]:
    return round(tf.sx * width), round(tf.sy * height)


def resample_image(image: np.ndarray, tf: ViewTransform) -> np.ndarray:
    """[h, w, 3] float32 in [0, 1] -> [H, W, 3] on the processed grid (area filter when shrinking,
    bicubic when enlarging; white padding)."""
    h, w = image.shape[:2]
    rw, rh = _resized_size(tf, w, h)
    interp = cv2.INTER_AREA if rw * rh < w * h else cv2.INTER_CUBIC
    resized = np.clip(cv2.resize(image, (rw, rh), interpolation=interp), 0.0, 1.0)
    return _place(resized, tf, PAD_VALUE)


def resample_depth(depth: np.ndarray, tf: ViewTransform, width: int, height: int) -> np.ndarray:
    """A depth map [dh, dw] covering the original ``width x height`` image (any resolution of the
    same aspect) -> [H, W] on the processed grid, nearest-neighbour (centre-aligned) so invalid
    zeros never blend into valid depths; padding is invalid (0)."""
    rw, rh = _resized_size(tf, width, height)
    resized = cv2.resize(depth.astype(np.float32), (rw, rh), interpolation=cv2.INTER_NEAREST_EXACT)
    return _place(resized, tf, 0.0)


def depth_to_original(depth: np.ndarray, tf: ViewTransform, width: int, height: int) -> np.ndarray:
    """A processed-grid map [H, W] -> [height, width] on the original pixels: the processed pixel
    under each original pixel centre (nearest), 0 where it falls outside the processed frame."""
    H, W = depth.shape
    cols = np.floor((np.arange(width) + 0.5) * tf.sx + tf.tx).astype(int)
    rows = np.floor((np.arange(height) + 0.5) * tf.sy + tf.ty).astype(int)
    inside = ((rows >= 0) & (rows < H))[:, None] & ((cols >= 0) & (cols < W))[None, :]
    return np.where(inside, depth[np.clip(rows, 0, H - 1)][:, np.clip(cols, 0, W - 1)], 0).astype(np.float32)


def inside_image(tf: ViewTransform, width: int, height: int) -> np.ndarray:
    """[H, W] bool: processed pixels whose centre maps inside the original ``width x height`` image
    (False on padding)."""
    W, H = tf.processed_size
    n = max(W, H)
    x, y = tf.to_original(np.stack([np.arange(n) + 0.5] * 2, axis=1)).T
    return ((y[:H] >= 0) & (y[:H] <= height))[:, None] & ((x[:W] >= 0) & (x[:W] <= width))[None, :]
