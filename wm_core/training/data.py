"""Multi-view training samples from a dataset in this project's layout (what tools/synth.py writes):

    ROOT/<split>/index.json                 {"scenes": [<scene id> or {"id": <scene id>, ...}, ...]}
    ROOT/<split>/<scene>/{i:06d}_rgb.png     8-bit sRGB
    ROOT/<split>/<scene>/{i:06d}_depth.npy   float32 [H, W] z-depth, 0 = invalid
    ROOT/<split>/<scene>/{i:06d}_normal.npy  float32 [H, W, 3] camera-frame unit normals (optional)
    ROOT/<split>/<scene>/{i:06d}_cam.npz     intrinsics [3, 3] (pixel-centre convention), pose [4, 4] c2w OpenCV

A sample: S views of one scene resampled to one W x H (multiples of 14, exact K mapping), poses
re-expressed relative to the first view, and everything divided by the mean distance of the valid
points from the first camera (SPEC §12.1). K is returned in the engine's integer-pixel
convention (what the model's intrinsics prior and camera head use).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..geometry import K_to_model
from ..imageio import read_image
from ..preprocess import resample_depth, resample_image, view_transform


@dataclass(frozen=True)
class SamplingOptions:
    views: tuple = (2, 4)  # min, max views per sample
    pixels: tuple = (20_000, 40_000)  # min, max pixels per view (dynamic resolution)
    aspect: tuple = (0.5, 2.0)  # min, max W / H
    max_interval: int = 3  # frame gap between consecutive sampled views


def scene_dirs(root: Path, split: str) -> list[Path]:
    folder = Path(root) / split
    index = folder / "index.json"
    if not index.is_file():
        raise FileNotFoundError(f"{index}: no dataset index; expected the layout of wm_core/training/data.py")
    return [folder / (s["id"] if isinstance(s, dict) else s) for s in json.loads(index.read_text())["scenes"]]


def frame_count(scene: Path) -> int:
    return len(list(scene.glob("*_cam.npz")))


def sample_size(rng: np.random.Generator, options: SamplingOptions) -> tuple[int, int]:
    """(W, H), multiples of 14, with a pixel count and aspect drawn uniformly from the options."""
    n = rng.uniform(*options.pixels)
    a = rng.uniform(*options.aspect)
    H = max(14, int(np.sqrt(n / a)) // 14 * 14)
    W = max(14, int(a * H) // 14 * 14)
    return W, H


def pick_frames(rng: np.random.Generator, count: int, views: int, max_interval: int) -> list[int]:
    """A reference frame and views-1 more at random gaps of 1..max_interval (wrapping, repeats if short)."""
    start = int(rng.integers(count))
    frames = [start]
    for _ in range(views - 1):
        frames.append((frames[-1] + int(rng.integers(1, max_interval + 1))) % count)
    return frames


def _resample_field(values: np.ndarray, tf, width: int, height: int) -> np.ndarray:
    return np.stack([resample_depth(values[..., c], tf, width, height) for c in range(values.shape[-1])], axis=-1)


def load_sample(scene: Path, frames: list[int], size: tuple[int, int]) -> dict:
    """Tensors with a leading view axis S: img [S,3,H,W], depth [S,H,W], normals [S,H,W,3] (zeros when the
    dataset has none), valid [S,H,W], c2w [S,4,4] (first view = identity), K [S,3,3] (model convention),
    points [S,H,W,3] (first camera frame), all scale-normalised; ``scale`` = the divisor used."""
    W, H = size
    imgs, depths, normals, Ks, c2ws = [], [], [], [], []
    for f in frames:
        image = read_image(scene / f"{f:06d}_rgb.png")
        h, w = image.shape[:2]
        tf = view_transform(w, h, (W, H), "crop")
        cam = np.load(scene / f"{f:06d}_cam.npz")
        depth = np.load(scene / f"{f:06d}_depth.npy").astype(np.float32)
        normal_file = scene / f"{f:06d}_normal.npy"
        normal = np.load(normal_file).astype(np.float32) if normal_file.is_file() else np.zeros((h, w, 3), np.float32)
        imgs.append(resample_image(image, tf).transpose(2, 0, 1))
        depths.append(resample_depth(depth, tf, w, h))
        normals.append(_resample_field(normal, tf, w, h))
        Ks.append(tf.K_to_processed(cam["intrinsics"]))
        c2ws.append(np.asarray(cam["pose"], np.float64))
    c2w = np.linalg.inv(c2ws[0]) @ np.stack(c2ws)
    K = np.stack(Ks)
    depth = np.stack(depths)
    valid = np.isfinite(depth) & (depth > 0)
    v, u = np.mgrid[0:H, 0:W] + 0.5
    rays = np.einsum("sij,jhw->shwi", np.linalg.inv(K), np.stack([u, v, np.ones_like(u)]))
    cam_points = rays * depth[..., None]
    points = np.einsum("sij,shwj->shwi", c2w[:, :3, :3], cam_points) + c2w[:, None, None, :3, 3]
    scale = float(np.linalg.norm(points[valid], axis=-1).mean()) if valid.any() else 1.0
    c2w[:, :3, 3] /= scale
    as_tensor = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    return {
        "img": as_tensor(np.stack(imgs)),
        "depth": as_tensor(depth / scale),
        "normals": as_tensor(np.stack(normals)),
        "valid": torch.from_numpy(valid),
        "c2w": as_tensor(c2w),
        "K": as_tensor(K_to_model(K)),
        "points": as_tensor(points / scale),
        "scale": scale,
    }


class SceneSampler:
    """Endless random samples (deterministic by seed) from the scenes of a split."""

    def __init__(self, root: Path, split: str, options: SamplingOptions = SamplingOptions(), seed: int = 0):
        self.scenes = [s for s in scene_dirs(root, split) if frame_count(s) > 0]
        if not self.scenes:
            raise FileNotFoundError(f"{Path(root) / split}: no scenes with frames")
        self.options = options
        self.rng = np.random.default_rng(seed)

    def __next__(self) -> dict:
        scene = self.scenes[int(self.rng.integers(len(self.scenes)))]
        views = int(self.rng.integers(self.options.views[0], self.options.views[1] + 1))
        frames = pick_frames(self.rng, frame_count(scene), views, self.options.max_interval)
        return load_sample(scene, frames, sample_size(self.rng, self.options))

    def __iter__(self):
        return self
