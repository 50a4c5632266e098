"""Image loading and resizing to the model's input size.

"crop" mode (the official default, target 518): width -> target, height -> the nearest multiple of
14 of the scaled height (``round(h * target / w / 14) * 14``, Python rounding), then the central
``target`` rows if taller. Images are RGB float32 in [0, 1], [3, H, W].
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")


def crop_mode_size(width: int, height: int, target: int = 518, patch: int = 14) -> tuple[int, int]:
    """(resized width, resized height) before the centre crop, in "crop" mode."""
    return target, round(height * (target / width) / patch) * patch


def list_images(folder: Path) -> list[Path]:
    """Image files of a folder (any case of suffix), sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def load_crop_mode(path: Path, target: int = 518) -> np.ndarray:
    """Read an image file and preprocess it in "crop" mode -> [3, H, W] float32 RGB in [0, 1]."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: not a readable image")
    h, w = bgr.shape[:2]
    new_w, new_h = crop_mode_size(w, h, target)
    rgb = cv2.resize(bgr, (new_w, new_h), interpolation=cv2.INTER_AREA if new_w < w else cv2.INTER_CUBIC)[..., ::-1]
    top = max(0, (new_h - target) // 2)
    rgb = rgb[top:top + target]
    return np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / 255.0
