"""File kinds the engine reads, and the order it reads them in (pure Python: the add-on uses it too)."""

import re

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff", ".exr")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".gif")
DEPTH_SUFFIXES = (".npy", ".png", ".exr")


def natural_key(name: str) -> tuple:
    """Sort key putting "frame2" before "frame10" (digit runs compare as numbers, text caselessly)."""
    return tuple(int(part) if i % 2 else part.casefold() for i, part in enumerate(re.split(r"([0-9]+)", name)))
