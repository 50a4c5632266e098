"""Resolving what a user hands over into views and priors (numpy; no torch).

Images: a folder (``formats.list_folder``: natural order), a list of files, a video file (frames by
fps, a maximum count or exact indices), one image file, or arrays. :func:`plan_views` resolves them
from headers alone (names, sizes, video frame indices), so that every refusal and the memory
estimate come before any pixel is decoded; :func:`load_views` then decodes exactly the plan.
Priors per view, all in the caller's own frame: camera-to-world poses (OpenCV axes), intrinsics K
in pixels of the ORIGINAL image (pixel-centre convention), and depth maps (z-depth, 0 = invalid,
any resolution of the image's aspect) — as arrays, a ``cameras.json`` (matched by image name) and
a depth folder (matched by file stem).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .exporters.cameras_json import read_cameras_json
from .formats import (DEPTH_SUFFIXES, IMAGE_SUFFIXES, VIDEO_SUFFIXES, InputFileError, check_view_names, list_folder,
                      video_frame_name)
from .geometry import intrinsics_problem, pose_problem
from .imageio import image_size, read_depth, read_image, read_video_frames, select_video_frames, video_info

MIN_IMAGE_SIDE = 32  # pixels; from fewer the model invents a whole surface (a 1x1 image gave 41k points)
FOCAL_RANGE = (0.05, 100.0)  # plausible focal lengths, in multiples of the image's longer side
FOCAL_RATIO_RANGE = (0.2, 5.0)  # plausible fx / fy
MAX_TRANSLATION = 1e12  # scene units; beyond, float64 centres keep less than a millimetre in a metre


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


@dataclass
class ViewPlan:
    """What :func:`load_views` will decode, resolved from file headers (no pixel decoded yet).

    ``sizes``: (width, height) per view as displayed; ``sources``: file path per view (the video for
    its frames), or None for arrays; ``video_frames``: the 0-based frame indices to decode, for a
    video (else None); ``arrays``: the image arrays as given, for arrays (else None).
    """

    names: list
    sources: list
    sizes: list
    video_frames: list | None = None
    arrays: list | None = None

    @property
    def decoded_bytes(self) -> int:
        """Bytes of every view decoded as float32 RGB at its size: w * h * 3 * 4, summed."""
        return sum(w * h * 3 * 4 for w, h in self.sizes)


def _array_size(a: np.ndarray, name: str) -> tuple[int, int]:
    """(width, height) of an image array, refused unless _array_image can take it as it is."""
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)) or 0 in a.shape:
        raise InputFileError(f"{name}: image arrays must be [H, W, 3] (or RGBA / grey), got shape {list(a.shape)}")
    if a.dtype.kind != "f" and a.dtype not in (np.uint8, np.uint16):
        raise InputFileError(f"{name}: image array of dtype {a.dtype}; expected uint8 (0..255), uint16 "
                             f"(0..65535) or floats in [0, 1]")
    if a.dtype.kind == "f":
        if not np.isfinite(a).all():
            raise InputFileError(f"{name}: image array has NaN/Inf values; expected floats in [0, 1]")
        if a.max() > 1:
            raise InputFileError(f"{name}: float image array has values up to {a.max():g}, above 1; expected "
                                 f"floats in [0, 1] (divide 0..255 values by 255)")
        if a.min() < 0:
            raise InputFileError(f"{name}: float image array has values down to {a.min():g}, below 0; expected "
                                 f"floats in [0, 1]")
    return a.shape[1], a.shape[0]


def _array_image(a: np.ndarray) -> np.ndarray:
    """An image array that _array_size accepts -> float32 RGB [H, W, 3] in [0, 1]; alpha over white, like files."""
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    x = a.astype(np.float32) / {np.uint8: 255, np.uint16: 65535}.get(a.dtype.type, 1)
    if x.shape[2] == 4:
        x = x[..., :3] * x[..., 3:] + (1.0 - x[..., 3:])
    return np.ascontiguousarray(x)


def _plan_video(path: Path, fps, max_frames, frames) -> ViewPlan:
    count, source_fps, width, height = video_info(path)
    try:
        indices = select_video_frames(count, source_fps, fps=fps, max_frames=max_frames, frames=frames)
    except ValueError as e:
        raise InputFileError(f"{path}: {e}") from None
    if not indices:
        asked = f" in frames {frames.start}..{frames.stop - 1}" if frames is not None else ""
        raise InputFileError(f"{path}: no decodable video frame{asked} (the video has {count}); expected a video "
                             f"with at least one frame{asked}")
    return ViewPlan([video_frame_name(i) for i in indices], [path] * len(indices), [(width, height)] * len(indices),
                    video_frames=indices)


_NOT_VIDEO = {"folder": "{} is a folder of images", "image": "{} is an image",
              "files": "the input is a list of images", "arrays": "the input is image arrays"}


def plan_views(inputs, fps: float | None = None, max_frames: int | None = None,
               frames: range | None = None) -> ViewPlan:
    """What :func:`load_views` will decode from ``inputs`` (see the module docstring), from headers alone.

    Refused here, before any pixel is decoded (InputFileError naming the file): what list_folder,
    image_size and video_info refuse, names that check_view_names refuses, views under
    MIN_IMAGE_SIDE pixels per side, bad image arrays, and fps / max_frames / frames for input that
    is not a video. Array inputs are only checked (the plan holds them as given).
    """
    if isinstance(inputs, np.ndarray) and inputs.ndim == 4:
        inputs = list(inputs)
    if isinstance(inputs, (str, Path)):
        path = hint = Path(inputs)
        if not path.exists():
            raise InputFileError(f"{path}: no such file or directory")
        kind = "folder" if path.is_dir() else "video" if path.suffix.lower() in VIDEO_SUFFIXES else "image"
    else:
        items = list(inputs)
        if not items:
            raise InputFileError("no images given")
        kind = "files" if all(isinstance(i, (str, Path)) for i in items) else "arrays"
        hint = "the image list" if kind == "files" else "the image arrays"
    if kind != "video" and (fps, max_frames, frames) != (None, None, None):
        raise InputFileError(f"--fps/--max-frames/--frames apply to video input only; {_NOT_VIDEO[kind].format(hint)}")
    if kind == "video":
        plan = _plan_video(path, fps, max_frames, frames)
    elif kind == "arrays":
        arrays = [np.asarray(a) for a in items]
        names = [f"view_{i:03d}.png" for i in range(len(arrays))]
        plan = ViewPlan(names, [None] * len(arrays), [_array_size(a, n) for a, n in zip(arrays, names)],
                        arrays=arrays)
    else:
        files = (list_folder(path, IMAGE_SUFFIXES, "image") if kind == "folder" else [path] if kind == "image"
                 else [Path(i) for i in items])
        plan = ViewPlan([f.name for f in files], files, [image_size(f) for f in files])
    check_view_names(plan.names, str(hint))
    for name, source, (w, h) in zip(plan.names, plan.sources, plan.sizes):
        if min(w, h) < MIN_IMAGE_SIDE:
            raise InputFileError(f"{source or name}: {w}x{h} pixels, under the minimum of {MIN_IMAGE_SIDE} per side; "
                                 f"expected an image of at least {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE} pixels")
    return plan


def load_views(inputs, fps: float | None = None, max_frames: int | None = None, frames: range | None = None) -> Views:
    """Decode exactly what a :class:`ViewPlan` lists, or what ``plan_views(inputs, fps, max_frames,
    frames)`` lists (fps, max_frames and frames are not used with a plan); a :class:`Views` is returned
    as is. Raises InputFileError naming the file."""
    if isinstance(inputs, Views):
        return inputs
    plan = inputs if isinstance(inputs, ViewPlan) else plan_views(inputs, fps=fps, max_frames=max_frames, frames=frames)
    if plan.arrays is not None:
        images = [_array_image(a) for a in plan.arrays]
    elif plan.video_frames is not None:
        images = read_video_frames(plan.sources[0], plan.video_frames)
    else:
        images = [read_image(f) for f in plan.sources]
    for name, source, image, (w, h) in zip(plan.names, plan.sources, images, plan.sizes):
        if image.shape[:2] != (h, w):
            raise InputFileError(f"{source}: {name} decoded as {image.shape[1]}x{image.shape[0]} pixels, but its "
                                 f"header says {w}x{h}; expected the size the file declares (was it changed?)")
    return Views(list(plan.names), images, list(plan.sources))


def _check_count(what: str, value, count: int):
    if len(value) != count:
        raise PriorError(f"{len(value)} {what} given for {count} images; give one per image")


def check_pose(c2w, name: str, source: str = "array") -> np.ndarray:
    """c2w as float64, refused unless a rigid pose (geometry.pose_problem) with a plausible translation."""
    problem = pose_problem(c2w)
    if problem:
        raise PriorError(f"pose of {name} ({source}): {problem}")
    c2w = np.asarray(c2w, dtype=np.float64)
    far = float(np.abs(c2w[:3, 3]).max())
    if far > MAX_TRANSLATION:
        raise PriorError(f"pose of {name} ({source}): translation {far:.3g} is implausible; expected at most {MAX_TRANSLATION:.0e} "
                         "scene units (camera spreads lose their precision there): move the poses nearer the origin")
    return c2w


def check_intrinsics(K, name: str, image_size: tuple, source: str = "array") -> np.ndarray:
    """K as float64, refused unless usable (geometry.intrinsics_problem) and plausible for an image of
    ``image_size`` (width, height): fx and fy within FOCAL_RANGE times its longer side, fx / fy within
    FOCAL_RATIO_RANGE."""
    problem = intrinsics_problem(K)
    if problem:
        raise PriorError(f"intrinsics of {name} ({source}): {problem}")
    K = np.asarray(K, dtype=np.float64)
    w, h = image_size
    low, high = (factor * max(w, h) for factor in FOCAL_RANGE)
    for axis, focal in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not low <= focal <= high:
            raise PriorError(f"intrinsics of {name} ({source}): {axis}={focal:g} px is implausible for a {w}x{h} "
                             f"image; expected {low:g} to {high:g} px ({FOCAL_RANGE[0]:g} to {FOCAL_RANGE[1]:g} "
                             f"times its longer side)")
    ratio = K[0, 0] / K[1, 1]
    if not FOCAL_RATIO_RANGE[0] <= ratio <= FOCAL_RATIO_RANGE[1]:
        raise PriorError(f"intrinsics of {name} ({source}): fx/fy = {ratio:g} (fx={K[0, 0]:g}, fy={K[1, 1]:g}) is "
                         f"implausible; expected {FOCAL_RATIO_RANGE[0]:g} to {FOCAL_RATIO_RANGE[1]:g}")
    return K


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


def load_priors(views: Views | ViewPlan, poses=None, intrinsics=None, depth=None, cameras=None,
                depth_scale: float = 0.001) -> Priors:
    """Collect and validate priors for ``views`` (a :class:`ViewPlan` will do: only names and sizes are
    used, so priors can be refused before any image is decoded); ``cameras`` is a cameras.json path
    (poses and K by image name), ``depth`` a folder (``formats.list_folder``; matched by file stem) or
    one array per view."""
    S = len(views.names)
    out = Priors()
    k_source = pose_source = "array"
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
        if poses is None:
            poses, pose_source = [table[n]["c2w"] for n in views.names], str(cameras)
        if intrinsics is None:
            intrinsics, k_source = Ks, str(cameras)
    if poses is not None:
        _check_count("poses", poses, S)
        out.c2w = np.stack([check_pose(p, n, pose_source) for p, n in zip(poses, views.names)])
    if intrinsics is not None:
        _check_count("intrinsics", intrinsics, S)
        out.K = np.stack([check_intrinsics(k, n, size, k_source)
                          for k, n, size in zip(intrinsics, views.names, views.sizes)])
    if depth is not None:
        if isinstance(depth, (str, Path)):
            folder = Path(depth)
            files = {}
            for f in list_folder(folder, DEPTH_SUFFIXES, "depth map"):
                other = files.setdefault(f.stem, f)
                if other != f:
                    raise PriorError(f"{other} and {f}: two depth maps for the file stem {f.stem!r}; expected one "
                                     f"per image: remove one of them")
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
