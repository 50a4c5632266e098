"""COLMAP sparse model from known cameras and points: ``cameras``, ``images`` and ``points3D``,
in binary (``.bin``) and text (``.txt``) side by side, describing the same model.

One PINHOLE camera per image (fx fy cx cy at the original resolution; COLMAP's pixel convention is
ours, so cx, cy are copied unchanged), camera_id = image_id = index + 1, image poses
world-to-camera (qw qx qy qz, tx ty tz). Point i gets point3D_id i + 1, its colour, ERROR = 0
(not measured) and one track element: the pixel it came from, stored as a 2-D point of its image
(POINTS2D in point order). No rigs/frames files: COLMAP >= 3.12 makes trivial ones for such
models. Binary layout as COLMAP reads it: little-endian, uint64 counts, uint32 camera/image ids,
int32 model id, uint64 width/height, float64 values, NUL-terminated names, uint64 point3D ids.
"""

from pathlib import Path

import numpy as np

from ..geometry import rotmat_to_quat
from . import atomic_open, checked_array
from .cameras_json import check_names, check_view, checked_cameras

PINHOLE = 1  # COLMAP camera model id (4 params: fx fy cx cy)

_CAMERA = np.dtype([("camera_id", "<u4"), ("model_id", "<i4"), ("width", "<u8"),
                    ("height", "<u8"), ("params", "<f8", (4,))])
_IMAGE = np.dtype([("image_id", "<u4"), ("qvec", "<f8", (4,)), ("tvec", "<f8", (3,)),
                   ("camera_id", "<u4")])
_POINT2D = np.dtype([("xy", "<f8", (2,)), ("point3D_id", "<u8")])
_POINT3D = np.dtype([("point3D_id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)),
                     ("error", "<f8"), ("track_length", "<u8"), ("image_id", "<u4"),
                     ("point2D_idx", "<u4")])


def _u64(count):
    return np.array(count, "<u8").tobytes()


def _line(values):
    return " ".join(str(v) for v in values) + "\n"


def write_colmap(model_dir, names, sizes, K, c2w, points_xyz, points_rgb, tracks):
    """Write the model into ``model_dir`` (created if needed; e.g. ``<out>/colmap/sparse/0``).

    names [S] image file names (no whitespace: COLMAP's text format splits on spaces), sizes [S]
    (width, height) of the original images, K [S,3,3] without skew, c2w [S,4,4]; points_xyz
    [N,3], points_rgb [N,3] uint8, tracks = (image_index [N] int, x [N], y [N]) = the pixel of
    the original image each point came from.
    """
    model_dir = Path(model_dir)
    names, K, c2w = checked_cameras(model_dir, names, sizes, K, c2w)
    s = len(names)
    check_names(model_dir, names)
    for name, (w, h), k, m in zip(names, sizes, K, c2w):
        where = f"{model_dir}: image {name!r}"
        check_view(where, w, h, k, m)
        if k[0, 1] != 0 or k[1, 0] != 0:
            raise ValueError(f"{where}: K has skew, which a PINHOLE camera cannot store")
        if any(c.isspace() for c in name):
            raise ValueError(f"{where}: COLMAP's text format cannot hold names with whitespace")
    sizes = [(int(w), int(h)) for w, h in sizes]

    xyz = checked_array("points_xyz", points_xyz, (None, 3), np.float64)
    n = len(xyz)
    rgb = checked_array("points_rgb", points_rgb, (n, 3), np.uint8)
    if len(tracks) != 3:
        raise ValueError("tracks must be (image_index, x, y)")
    image_index = checked_array("tracks image_index", tracks[0], (n,), np.int64)
    px = checked_array("tracks x", tracks[1], (n,), np.float64)
    py = checked_array("tracks y", tracks[2], (n,), np.float64)
    if n and (image_index.min() < 0 or image_index.max() >= s):
        raise ValueError(f"tracks image_index: values must lie in [0, {s})")
    wh = np.array(sizes, np.float64).reshape(s, 2)[image_index]
    outside = np.flatnonzero((px < 0) | (py < 0) | (px > wh[:, 0]) | (py > wh[:, 1]))
    if len(outside):
        i = outside[0]
        raise ValueError(f"tracks: point {i} at ({px[i]}, {py[i]}) lies outside image "
                         f"{names[image_index[i]]!r} ({len(outside)} such points)")

    # 2-D points: each image lists its observations in point order.
    order = np.argsort(image_index, kind="stable")
    counts = np.bincount(image_index, minlength=s)
    starts = np.cumsum(counts) - counts
    point2d_idx = np.empty(n, np.int64)
    point2d_idx[order] = np.arange(n) - starts[image_index[order]]

    R_w2c = c2w[:, :3, :3].transpose(0, 2, 1)
    t_w2c = -np.einsum("sij,sj->si", R_w2c, c2w[:, :3, 3])
    qvec = rotmat_to_quat(R_w2c)
    params = np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], 1)

    cams = np.zeros(s, _CAMERA)
    cams["camera_id"] = np.arange(1, s + 1)
    cams["model_id"] = PINHOLE
    cams["width"], cams["height"] = np.array(sizes, np.int64).reshape(s, 2).T
    cams["params"] = params
    cam_txt = ["# Camera list with one line of data per camera:\n",
               "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n", f"# Number of cameras: {s}\n"]
    cam_txt += [_line([i + 1, "PINHOLE", w, h, *p]) for i, ((w, h), p)
                in enumerate(zip(sizes, params.tolist()))]

    img_bin = [_u64(s)]
    img_txt = ["# Image list with two lines of data per image:\n",
               "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n",
               "#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
               f"# Number of images: {s}, mean observations per image: {n / max(s, 1)}\n"]
    for i, name in enumerate(names):
        rec = np.zeros(1, _IMAGE)
        rec["image_id"] = rec["camera_id"] = i + 1
        rec["qvec"], rec["tvec"] = qvec[i], t_w2c[i]
        pts = order[starts[i]:starts[i] + counts[i]]
        p2d = np.zeros(len(pts), _POINT2D)
        p2d["xy"] = np.stack([px[pts], py[pts]], 1)
        p2d["point3D_id"] = pts + 1
        img_bin += [rec.tobytes(), name.encode("utf-8") + b"\0", _u64(len(pts)),
                    p2d.tobytes()]
        img_txt.append(_line([i + 1, *qvec[i].tolist(), *t_w2c[i].tolist(), i + 1, name]))
        img_txt.append(_line(v for x, y, p in zip(px[pts].tolist(), py[pts].tolist(),
                                                  (pts + 1).tolist()) for v in (x, y, p)))

    pts3d = np.zeros(n, _POINT3D)
    pts3d["point3D_id"] = np.arange(1, n + 1)
    pts3d["xyz"], pts3d["rgb"], pts3d["error"] = xyz, rgb, 0.0
    pts3d["track_length"], pts3d["image_id"] = 1, image_index + 1
    pts3d["point2D_idx"] = point2d_idx
    pt_txt = ["# 3D point list with one line of data per point:\n",
              "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
              f"# Number of points: {n}, mean track length: {1.0 if n else 0.0}\n"]
    pt_txt += [_line([i + 1, *p, *c, 0.0, im + 1, j]) for i, (p, c, im, j) in
               enumerate(zip(xyz.tolist(), rgb.tolist(), image_index.tolist(),
                             point2d_idx.tolist()))]

    files = {
        "cameras.bin": _u64(s) + cams.tobytes(),
        "images.bin": b"".join(img_bin),
        "points3D.bin": _u64(n) + pts3d.tobytes(),
        "cameras.txt": "".join(cam_txt).encode("utf-8"),
        "images.txt": "".join(img_txt).encode("utf-8"),
        "points3D.txt": "".join(pt_txt).encode("utf-8"),
    }
    for file_name, data in files.items():  # everything is encoded before the first write
        with atomic_open(model_dir / file_name) as f:
            f.write(data)
