"""COLMAP sparse model from known cameras and points: ``cameras``, ``images`` and ``points3D``,
in binary (``.bin``) and, when asked, text (``.txt``) side by side, describing the same model.

One PINHOLE camera per image (fx fy cx cy at the original resolution; COLMAP's pixel convention is
ours, so cx, cy are copied unchanged), or an OPENCV one (fx fy cx cy k1 k2 p1 p2) when a solved
lens distortion is given (``wm_core.solve``), camera_id = image_id = index + 1, image poses
world-to-camera (qw qx qy qz, tx ty tz). Input point i gets point3D_id i + 1 (also when the model
keeps a subset), its colour, ERROR = 0 (not measured) and one track element: the pixel it came
from, stored as a 2-D point of its image (POINTS2D in point order). No rigs/frames files: COLMAP
>= 3.12 makes trivial ones for such models. Binary layout as COLMAP reads it: little-endian, uint64
counts, uint32 camera/image ids, int32 model id, uint64 width/height, float64 values,
NUL-terminated names, uint64 point3D ids. Everything is packed with numpy structured arrays and
written buffer by buffer (no Python loop per point or observation).
"""

from pathlib import Path

import numpy as np

from ..geometry import rotmat_to_quat_wxyz
from . import atomic_open, checked_array
from .cameras_json import check_names, check_view, checked_cameras

PINHOLE = 1  # COLMAP camera model id (4 params: fx fy cx cy)
OPENCV = 4  # (8 params: fx fy cx cy k1 k2 p1 p2)
DISTORTION = ("k1", "k2", "p1", "p2")  # OpenCV's coefficients on normalised coordinates, COLMAP's order
SEED = 0  # of the random subset kept under a point budget



def _camera_dtype(num_params: int) -> np.dtype:
    return np.dtype([("camera_id", "<u4"), ("model_id", "<i4"), ("width", "<u8"), ("height", "<u8"),
                     ("params", "<f8", (num_params,))])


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


def decimate(n, max_points, seed=SEED):
    """Sorted indices of the points a budget of ``max_points`` keeps out of ``n``: all of them when
    ``max_points`` is 0 or >= n, else a uniformly random subset drawn with ``seed`` (the same
    input always gives the same subset; every region keeps the same share of its points)."""
    if max_points < 0:
        raise ValueError(f"max_points must be >= 0 (0 = all), got {max_points}")
    if max_points == 0 or max_points >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, max_points, replace=False))


def inside_image(x, y, sizes):
    """Whether pixel coordinates (x, y) [N] lie in their image of (width, height) ``sizes`` [N, 2]
    (the borders included: pixel i covers [i, i+1])."""
    return (x >= 0) & (y >= 0) & (x <= sizes[:, 0]) & (y <= sizes[:, 1])


def projected_tracks(points_xyz, image_index, sizes, K, c2w):
    """Each point observed where it projects in its own image: (indices of the points in front of
    that camera and inside that image, their tracks (image_index, x, y) for :func:`write_colmap`).

    points_xyz [N, 3] world, image_index [N] int, sizes [S] (width, height), K [S, 3, 3], c2w [S, 4, 4].
    """
    xyz = np.asarray(points_xyz, np.float64).reshape(-1, 3)
    view = np.asarray(image_index, np.int64)
    w2c = np.linalg.inv(np.asarray(c2w, np.float64))[view]
    camera = np.einsum("nij,nj->ni", w2c[:, :3, :3], xyz) + w2c[:, :3, 3]
    uvw = np.einsum("nij,nj->ni", np.asarray(K, np.float64)[view], camera)
    with np.errstate(divide="ignore", invalid="ignore"):  # behind or on the camera plane: dropped below
        x, y = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    wh = np.asarray(sizes, np.float64).reshape(-1, 2)[view]
    keep = np.flatnonzero((camera[:, 2] > 0) & inside_image(x, y, wh))
    return keep, (view[keep], x[keep], y[keep])


def write_colmap(model_dir, names, sizes, K, c2w, points_xyz, points_rgb, tracks, *,
                 max_points=0, text=True, distortion: dict | None = None):
    """Write the model into ``model_dir`` (created if needed; e.g. ``<out>/colmap/sparse/0``).

    names [S] image file names (no whitespace: COLMAP's text format splits on spaces), sizes [S]
    (width, height) of the original images, K [S,3,3] without skew, c2w [S,4,4]; points_xyz
    [N,3], points_rgb [N,3] uint8, tracks = (image_index [N] int, x [N], y [N]) = the pixel of
    the original image each point came from. ``max_points``: keep at most this many points (a
    seeded random subset, see ``decimate``; 0 = all); ``text``: also write the ``.txt`` files;
    ``distortion``: {k1, k2, p1, p2} of every camera (OPENCV cameras; None: PINHOLE).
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
    outside = np.flatnonzero(~inside_image(px, py, wh))
    if len(outside):
        i = outside[0]
        raise ValueError(f"tracks: point {i} at ({px[i]}, {py[i]}) lies outside image "
                         f"{names[image_index[i]]!r} ({len(outside)} such points)")

    keep = decimate(n, max_points)
    ids = keep + 1
    view = image_index[keep]
    m = len(keep)
    # 2-D points: each image lists its observations in point order.
    order = np.argsort(view, kind="stable")
    counts = np.bincount(view, minlength=s)
    starts = np.cumsum(counts) - counts
    point2d_idx = np.empty(m, np.int64)
    point2d_idx[order] = np.arange(m) - starts[view[order]]
    p2d = np.empty(m, _POINT2D)
    p2d["xy"][:, 0], p2d["xy"][:, 1] = px[keep[order]], py[keep[order]]
    p2d["point3D_id"] = ids[order]

    R_w2c = c2w[:, :3, :3].transpose(0, 2, 1)
    t_w2c = -np.einsum("sij,sj->si", R_w2c, c2w[:, :3, 3])
    qvec = rotmat_to_quat_wxyz(R_w2c)
    params = np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], 1)
    model = "PINHOLE"
    if distortion is not None:
        coefficients = np.array([float(distortion[k]) for k in DISTORTION])
        if not np.isfinite(coefficients).all():
            raise ValueError(f"{model_dir}: distortion coefficients must be finite, got {distortion}")
        params, model = np.concatenate([params, np.tile(coefficients, (s, 1))], 1), "OPENCV"

    cams = np.zeros(s, _camera_dtype(params.shape[1]))
    cams["camera_id"] = np.arange(1, s + 1)
    cams["model_id"] = OPENCV if model == "OPENCV" else PINHOLE
    cams["width"], cams["height"] = np.array(sizes, np.int64).reshape(s, 2).T
    cams["params"] = params
    imgs = np.zeros(s, _IMAGE)
    imgs["image_id"] = imgs["camera_id"] = np.arange(1, s + 1)
    imgs["qvec"], imgs["tvec"] = qvec, t_w2c
    images_bin = [_u64(s)]  # per image: record, name, observation count, its slice of p2d
    for i, name in enumerate(names):
        images_bin += [imgs[i:i + 1], name.encode("utf-8") + b"\0", _u64(counts[i]),
                       p2d[starts[i]:starts[i] + counts[i]]]

    pts3d = np.empty(m, _POINT3D)
    pts3d["point3D_id"] = ids
    pts3d["xyz"], pts3d["rgb"], pts3d["error"] = xyz[keep], rgb[keep], 0.0
    pts3d["track_length"], pts3d["image_id"] = 1, view + 1
    pts3d["point2D_idx"] = point2d_idx

    files = {
        "cameras.bin": [_u64(s), cams],
        "images.bin": images_bin,
        "points3D.bin": [_u64(m), pts3d],
    }
    if text:
        files |= _text_files(names, sizes, model, params, qvec, t_w2c, p2d, counts, starts, pts3d)
    for file_name, chunks in files.items():  # everything is packed before the first write
        with atomic_open(model_dir / file_name) as f:
            for chunk in chunks:
                f.write(chunk)


def _text_files(names, sizes, model, params, qvec, t_w2c, p2d, counts, starts, pts3d):
    """{file name: [bytes]} of cameras.txt, images.txt and points3D.txt for the packed model
    (values as Python's shortest round-trip repr, so the text holds the binary's numbers)."""
    s, m = len(names), len(pts3d)
    cam_txt = ["# Camera list with one line of data per camera:\n",
               "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n", f"# Number of cameras: {s}\n"]
    cam_txt += [_line([i + 1, model, w, h, *p]) for i, ((w, h), p)
                in enumerate(zip(sizes, params.tolist()))]
    img_txt = ["# Image list with two lines of data per image:\n",
               "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n",
               "#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
               f"# Number of images: {s}, mean observations per image: {m / max(s, 1)}\n"]
    xs, ys, pid = *p2d["xy"].T.tolist(), p2d["point3D_id"].tolist()
    for i, name in enumerate(names):
        img_txt.append(_line([i + 1, *qvec[i].tolist(), *t_w2c[i].tolist(), i + 1, name]))
        rows = slice(starts[i], starts[i] + counts[i])
        img_txt.append(" ".join(map("%r %r %d".__mod__, zip(xs[rows], ys[rows], pid[rows]))) + "\n")
    pt_txt = ["# 3D point list with one line of data per point:\n",
              "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
              f"# Number of points: {m}, mean track length: {1.0 if m else 0.0}\n"]
    columns = (pts3d["point3D_id"].tolist(), *pts3d["xyz"].T.tolist(), *pts3d["rgb"].T.tolist(),
               pts3d["image_id"].tolist(), pts3d["point2D_idx"].tolist())
    pt_txt += map("%d %r %r %r %d %d %d 0.0 %d %d\n".__mod__, zip(*columns))
    return {name: ["".join(lines).encode("utf-8")] for name, lines in
            (("cameras.txt", cam_txt), ("images.txt", img_txt), ("points3D.txt", pt_txt))}
