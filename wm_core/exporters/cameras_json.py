"""``cameras.json``: per-image intrinsics and poses at the ORIGINAL image resolution.

``{"schema": 1, "frame": <name of the world frame>, "views": [{"name": <image file name>,
"width": W, "height": H, "K": 3x3, "c2w": 4x4}, ...]}``; K in pixels (COLMAP's pixel convention,
pixel (i, j) covers [i, i+1] x [j, j+1]); c2w camera-to-world with OpenCV camera axes. A view may
carry ``"distortion": {"k1", "k2", "p1", "p2"}`` (OpenCV's coefficients on normalised coordinates,
a solved lens: ``wm_core.solve``); read back, it is returned with the view (as a prior only the
pinhole K is used).
"""

import json
from pathlib import Path

import numpy as np

from ..formats import InputFileError, regular_file_size
from ..geometry import intrinsics_problem, pose_problem
from . import atomic_open, checked_array

SCHEMA = 1


MAX_BYTES = 256 * 2**20  # a cameras.json of 100 000 views is about 60 MB


class CamerasFileError(ValueError):
    """A cameras.json file, or the cameras about to be written to one, is invalid."""


def check_view(where, width, height, K, c2w):
    """Check one camera (ints, float64 K [3,3] and c2w [4,4]); raise CamerasFileError(where: ...).

    K: finite, fx, fy > 0, last row (0, 0, 1). c2w: finite, rotation orthonormal
    (max |R^T R - I| < 1e-4) with det +1, last row (0, 0, 0, 1).
    """
    def fail(msg):
        raise CamerasFileError(f"{where}: {msg}")

    for key, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            fail(f"{key} must be a positive integer, got {v!r}")
    problem = intrinsics_problem(K) or pose_problem(c2w)
    if problem:
        fail(problem)


def checked_cameras(where, names, sizes, K, c2w):
    """(names list, K [S,3,3] float64, c2w [S,4,4] float64) for S names with S sizes, else an error."""
    names = list(names)
    s = len(names)
    K = checked_array("K", K, (s, 3, 3), np.float64)
    c2w = checked_array("c2w", c2w, (s, 4, 4), np.float64)
    if len(sizes) != s:
        raise CamerasFileError(f"{where}: {len(sizes)} sizes for {s} names")
    return names, K, c2w


DISTORTION_KEYS = ("k1", "k2", "p1", "p2")


def _checked_distortion(where, distortion) -> dict:
    if not isinstance(distortion, dict) or set(distortion) != set(DISTORTION_KEYS) or not all(
            type(distortion[k]) in (int, float) and np.isfinite(distortion[k]) for k in DISTORTION_KEYS):
        raise CamerasFileError(f"{where}: distortion must be {{k1, k2, p1, p2}} of finite numbers, got {distortion!r}")
    return {k: float(distortion[k]) for k in DISTORTION_KEYS}


def check_names(where, names):
    """Image names: non-empty strings without control characters, no duplicates."""
    seen = set()
    for i, name in enumerate(names):
        if not isinstance(name, str) or not name or any(ord(c) < 32 for c in name):
            raise CamerasFileError(f"{where}: view {i}: bad image name {name!r}")
        if name in seen:
            raise CamerasFileError(f"{where}: duplicate image name {name!r}")
        seen.add(name)


def write_cameras_json(path, names, sizes, K, c2w, frame, distortion: dict | None = None):
    """Write cameras.json: names [S] str, sizes [S] (width, height) of the original images,
    K [S,3,3], c2w [S,4,4], frame = the world frame's name, ``distortion`` {k1, k2, p1, p2} of every
    view (None: pinhole). Checked as read_cameras_json does."""
    path = Path(path)
    names, K, c2w = checked_cameras(path, names, sizes, K, c2w)
    if not isinstance(frame, str) or not frame:
        raise CamerasFileError(f"{path}: frame must be a non-empty string, got {frame!r}")
    check_names(path, names)
    views = []
    for name, (w, h), k, m in zip(names, sizes, K, c2w):
        check_view(f"{path}: view {name!r}", w, h, k, m)
        views.append({"name": name, "width": int(w), "height": int(h),
                      "K": k.tolist(), "c2w": m.tolist()})
        if distortion is not None:
            views[-1]["distortion"] = _checked_distortion(f"{path}: view {name!r}", distortion)
    text = json.dumps({"schema": SCHEMA, "frame": frame, "views": views}, indent=1)
    with atomic_open(path) as f:
        f.write((text + "\n").encode("utf-8"))


def read_cameras_json(path):
    """Read and check cameras.json -> {"frame": str, "views": {name: {"width", "height",
    "K" float64 [3,3], "c2w" float64 [4,4]}}}, views in file order. Raises CamerasFileError."""
    path = Path(path)
    try:
        size = regular_file_size(path, "cameras.json")  # never waits on a FIFO or reads a device
    except InputFileError as e:
        raise CamerasFileError(str(e)) from None
    if size > MAX_BYTES:
        raise CamerasFileError(f"{path}: {size:,} bytes, over the limit of {MAX_BYTES:,} for a cameras.json")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeError, json.JSONDecodeError) as e:
        raise CamerasFileError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(doc, dict):
        raise CamerasFileError(f"{path}: top level must be an object")
    missing = [k for k in ("schema", "frame", "views") if k not in doc]
    if missing:
        raise CamerasFileError(f"{path}: missing key(s) {', '.join(missing)}")
    if type(doc["schema"]) is not int or doc["schema"] != SCHEMA:
        raise CamerasFileError(f"{path}: schema must be {SCHEMA}, got {doc['schema']!r}")
    if not isinstance(doc["frame"], str) or not doc["frame"]:
        raise CamerasFileError(f"{path}: frame must be a non-empty string")
    if not isinstance(doc["views"], list):
        raise CamerasFileError(f"{path}: views must be a list")
    names = []
    for i, v in enumerate(doc["views"]):
        if not isinstance(v, dict):
            raise CamerasFileError(f"{path}: view {i} must be an object")
        missing = [k for k in ("name", "width", "height", "K", "c2w") if k not in v]
        if missing:
            raise CamerasFileError(f"{path}: view {i} ({v.get('name', '?')!r}): "
                                   f"missing key(s) {', '.join(missing)}")
        names.append(v["name"])
    check_names(path, names)
    views = {}
    for v in doc["views"]:
        where = f"{path}: view {v['name']!r}"
        mats = {}
        for key in ("K", "c2w"):
            try:
                m = np.array(v[key])
            except ValueError as e:  # ragged nesting
                raise CamerasFileError(f"{where}: {key} is not a matrix of numbers") from e
            if m.dtype.kind not in "iuf":
                raise CamerasFileError(f"{where}: {key} is not a matrix of numbers")
            mats[key] = m.astype(np.float64)
        check_view(where, v["width"], v["height"], mats["K"], mats["c2w"])
        views[v["name"]] = {"width": v["width"], "height": v["height"], **mats}
        if "distortion" in v:
            views[v["name"]]["distortion"] = _checked_distortion(where, v["distortion"])
    return {"frame": doc["frame"], "views": views}
