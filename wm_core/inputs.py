"""Resolving what a user hands over into views and priors (numpy; no torch).

Images: a folder (natural sort order), a list of files, a video file (frames by fps or a maximum
count), one image file, or arrays. Priors per view, all in the caller's own frame: camera-to-world
poses (OpenCV axes), intrinsics K in pixels of the ORIGINAL image (pixel-centre convention), and
depth maps (z-depth, 0 = invalid, any resolution of the image's aspect) — as arrays, a
``cameras.json`` (matched by image name) and a depth folder (matched by file stem).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .exporters.cameras_json import read_cameras_json
from .geometry import intrinsics_problem, pose_problem
from .imageio import (DEPTH_SUFFIXES, VIDEO_SUFFIXES, InputFileError, list_image_files, natural_key, read_depth,
                      read_image, read_video_frames)


class PriorError(ValueError):
    """A prior that cannot be used, naming the view, the file or the value."""


@dataclass
class Views:
    """Images as displayed (float32 RGB [h, w, 3] in [0, 1]) with their names and sources."""

    names: list
    images: list
    sources: list  # file path per view (the video for video frames), or None for arrays

    @property
    def sizes(self) -> list:
        return [(im.shape[1], im.shape[0]) for im in self.images]


def _array_image(a, name) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise InputFileError(f"{name}: image arrays must be [H, W, 3] (or RGBA / grey), got shape {list(a.shape)}")
    if a.dtype == np.uint8:
        a = a / 255.0
    elif a.dtype == np.uint16:
        a = a / 65535.0
    a = a.astype(np.float32)
    if a.shape[2] == 4:  # over white, like files
        a = a[..., :3] * a[..., 3:] + (1.0 - a[..., 3:])
    if not np.isfinite(a).all():
        raise InputFileError(f"{name}: image array has NaN/Inf values")
    return np.clip(a, 0.0, 1.0)


def load_views(inputs, fps: float | None = None, max_frames: int | None = None, frames: range | None = None) -> Views:
    """Read the images of ``inputs`` (see the module docstring; a :class:`Views` is returned as is);
    raises InputFileError naming the file."""
    if isinstance(inputs, Views):
        return inputs
    if isinstance(inputs, np.ndarray) and inputs.ndim == 4:
        inputs = list(inputs)
    if isinstance(inputs, (str, Path)):
        path = Path(inputs)
        if path.is_dir():
            files = list_image_files(path)
        elif not path.exists():
            raise InputFileError(f"{path}: no such file or directory")
        elif path.suffix.lower() in VIDEO_SUFFIXES:
            decoded = read_video_frames(path, fps=fps, max_frames=max_frames, frames=frames)
            return Views([n for n, _ in decoded], [im for _, im in decoded], [path] * len(decoded))
        else:
            files = [path]
        return Views([f.name for f in files], [read_image(f) for f in files], files)
    items = list(inputs)
    if not items:
        raise InputFileError("no images given")
    if all(isinstance(i, (str, Path)) for i in items):
        files = [Path(i) for i in items]
        names = [f.name for f in files]
        if len(set(names)) != len(names):
            raise InputFileError(f"image file names must be unique (priors are matched by name), got {names}")
        return Views(names, [read_image(f) for f in files], files)
    names = [f"view_{i:03d}.png" for i in range(len(items))]
    return Views(names, [_array_image(a, n) for a, n in zip(items, names)], [None] * len(items))


def _check_count(what: str, value, count: int):
    if len(value) != count:
        raise PriorError(f"{len(value)} {what} given for {count} images; give one per image")


def check_pose(c2w, name: str) -> np.ndarray:
    problem = pose_problem(c2w)
    if problem:
        raise PriorError(f"pose of {name}: {problem}")
    return np.asarray(c2w, dtype=np.float64)


def check_intrinsics(K, name: str) -> np.ndarray:
    problem = intrinsics_problem(K)
    if problem:
        raise PriorError(f"intrinsics of {name}: {problem}")
    return np.asarray(K, dtype=np.float64)


def check_depth(depth: np.ndarray, name: str, image_size: tuple, source: str = "array") -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2 or 0 in depth.shape:
        raise PriorError(f"depth of {name} ({source}): expected a 2-D map, got shape {list(depth.shape)}")
    depth = depth.astype(np.float32)
    bad = int((~np.isfinite(depth)).sum())
    if bad:
        raise PriorError(f"depth of {name} ({source}): {bad} NaN/Inf values; use 0 for invalid pixels")
    if (depth < 0).any():
        raise PriorError(f"depth of {name} ({source}): negative values (min {depth.min():g}); use 0 for invalid")
    if not (depth > 0).any():
        raise PriorError(f"depth of {name} ({source}): all values are 0 (no valid depth)")
    w, h = image_size
    dh, dw = depth.shape
    if abs(dw / dh - w / h) > max(1.0 / dh, 1.0 / dw) * (w / h) + 1e-6:
        raise PriorError(f"depth of {name} ({source}): {dw}x{dh} has another aspect ratio than the image {w}x{h}")
    return depth


@dataclass
class Priors:
    """Validated priors (None = not given): c2w [S, 4, 4], K [S, 3, 3] original pixels, depth list."""

    c2w: np.ndarray | None = None
    K: np.ndarray | None = None
    depth: list | None = None


def load_priors(views: Views, poses=None, intrinsics=None, depth=None, cameras=None,
                depth_scale: float = 0.001) -> Priors:
    """Collect and validate priors; ``cameras`` is a cameras.json path (poses and K by image name),
    ``depth`` a folder (by file stem) or one array per view."""
    S = len(views.names)
    out = Priors()
    if cameras is not None:
        table = read_cameras_json(cameras)["views"]
        unknown = sorted(set(table) - set(views.names))
        if unknown:
            raise PriorError(f"{cameras}: unknown image name(s) {unknown[:5]}; images are {views.names[:5]}"
                             + (" ..." if S > 5 else ""))
        missing = [n for n in views.names if n not in table]
        if missing:
            raise PriorError(f"{cameras}: no camera for image(s) {missing[:5]}; priors must cover every view")
        Ks = []
        for name, (w, h) in zip(views.names, views.sizes):
            entry = table[name]
            sx, sy = w / entry["width"], h / entry["height"]
            if abs(sx - sy) > 1.0 / min(w, h):
                raise PriorError(f"{cameras}: {name} is {entry['width']}x{entry['height']} in the file but the image "
                                 f"is {w}x{h} (another aspect ratio)")
            Ks.append(np.diag([sx, sy, 1.0]) @ entry["K"])  # K given for another resolution of the image
        poses = [table[n]["c2w"] for n in views.names] if poses is None else poses
        intrinsics = Ks if intrinsics is None else intrinsics
    if poses is not None:
        _check_count("poses", poses, S)
        out.c2w = np.stack([check_pose(p, n) for p, n in zip(poses, views.names)])
    if intrinsics is not None:
        _check_count("intrinsics", intrinsics, S)
        out.K = np.stack([check_intrinsics(k, n) for k, n in zip(intrinsics, views.names)])
    if depth is not None:
        if isinstance(depth, (str, Path)):
            folder = Path(depth)
            if not folder.is_dir():
                raise PriorError(f"{folder}: depth folder does not exist")
            files = {f.stem: f for f in sorted(folder.iterdir(), key=lambda p: natural_key(p.name))
                     if f.suffix.lower() in DEPTH_SUFFIXES}
            missing = [n for n in views.names if Path(n).stem not in files]
            if missing:
                raise PriorError(f"{folder}: no depth file for image(s) {missing[:5]} (matched by file stem, "
                                 f"suffixes {list(DEPTH_SUFFIXES)})")
            maps = [(read_depth(files[Path(n).stem], depth_scale=depth_scale), str(files[Path(n).stem]))
                    for n in views.names]
        else:
            _check_count("depth maps", depth, S)
            maps = [(d, "array") for d in depth]
        out.depth = [check_depth(d, n, size, src) for (d, src), n, size in zip(maps, views.names, views.sizes)]
    return out
