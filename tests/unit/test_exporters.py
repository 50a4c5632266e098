"""Tests of wm_core.exporters: files are read back with independent readers (plyfile, pycolmap
when installed, and parsers of COLMAP's documented text and binary layouts written here)."""

import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from wm_core.exporters import (
    CamerasFileError,
    atomic_open,
    read_cameras_json,
    read_gaussians_ply,
    write_cameras_json,
    write_colmap,
    write_gaussians_ply,
    write_points_ply,
)
from wm_core.geometry import rotmat_to_quat_wxyz

GAUSSIAN_PROPS = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                  "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def quat_to_matrix(q):
    """Rotation matrix of a unit Hamilton quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def logit(p):
    return np.log(p / (1 - p))


@pytest.fixture
def scene():
    return make_scene(40)


def make_scene(n):
    """Three cameras of different sizes; n points unprojected from known pixels (none in view 2)."""
    rng = np.random.default_rng(0)
    names = ["a.png", "sub/b.jpg", "c.JPG"]
    sizes = [(640, 480), (500, 375), (518, 392)]
    K = np.array([[[fx, 0, w / 2 + dx], [0, fy, h / 2 + dy], [0, 0, 1]]
                  for (w, h), fx, fy, dx, dy in zip(sizes, (500, 420.5, 610), (505, 421, 600),
                                                    (3.25, -1, 0), (-2, 0.5, 0))], np.float64)
    c2w = np.tile(np.eye(4), (3, 1, 1))
    for i in range(3):
        q = rng.normal(size=4)
        c2w[i, :3, :3] = quat_to_matrix(q / np.linalg.norm(q))
        c2w[i, :3, 3] = rng.normal(size=3) * 2
    image_index = rng.integers(0, 2, n)
    px = rng.uniform(0, 1, n) * np.array(sizes)[image_index, 0]
    py = rng.uniform(0, 1, n) * np.array(sizes)[image_index, 1]
    depth = rng.uniform(0.5, 5, n)
    xyz = np.empty((n, 3))
    for i in range(n):
        cam = depth[i] * np.linalg.solve(K[image_index[i]], [px[i], py[i], 1.0])
        xyz[i] = c2w[image_index[i], :3, :3] @ cam + c2w[image_index[i], :3, 3]
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    return dict(names=names, sizes=sizes, K=K, c2w=c2w, points_xyz=xyz, points_rgb=rgb,
                tracks=(image_index, px, py))


def gaussians(n=30, seed=1):
    rng = np.random.default_rng(seed)
    opacities = rng.uniform(0, 1, n).astype(np.float32)
    opacities[:2] = [0.0, 1.0]
    return dict(means=rng.normal(size=(n, 3)).astype(np.float32),
                scales=rng.uniform(0.01, 2, (n, 3)).astype(np.float32),
                quats=rng.normal(size=(n, 4)).astype(np.float32) * 3,
                opacities=opacities,
                sh_dc=rng.normal(size=(n, 3)).astype(np.float32))


def test_package_imports_without_torch_or_bpy():
    code = ("import sys, wm_core.exporters; "
            "assert not {'torch', 'bpy', 'cv2'} & set(sys.modules), sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_atomic_open_keeps_old_file_on_error(tmp_path):
    path = tmp_path / "out.ply"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_open(path) as f:
            f.write(b"half")
            raise RuntimeError("boom")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"]


# ---------------------------------------------------------------- PLY points


def test_points_ply_read_back_with_plyfile(tmp_path):
    rng = np.random.default_rng(2)
    n = 25
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    conf = rng.uniform(1, 9, n).astype(np.float32)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    path = tmp_path / "points.ply"
    write_points_ply(path, xyz, rgb, conf, normals)
    ply = PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    v = ply["vertex"].data
    assert v.dtype.names == ("x", "y", "z", "red", "green", "blue", "confidence", "nx", "ny", "nz")
    assert [v.dtype[k].str for k in v.dtype.names] == ["<f4"] * 3 + ["|u1"] * 3 + ["<f4"] * 4
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), xyz)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), rgb)
    np.testing.assert_array_equal(v["confidence"], conf)
    np.testing.assert_array_equal(np.stack([v["nx"], v["ny"], v["nz"]], 1), normals)
    assert not path.with_suffix(".ply.tmp").exists()


def test_points_ply_empty(tmp_path):
    path = tmp_path / "empty.ply"
    write_points_ply(path, np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0),
                     np.zeros((0, 3)))
    ply = PlyData.read(str(path))
    assert ply["vertex"].count == 0 and len(ply["vertex"].properties) == 10


@pytest.mark.parametrize("bad, match", [
    (dict(rgb=np.zeros((4, 3), np.float32)), "rgb: expected uint8"),
    (dict(xyz=np.zeros((4, 2))), r"xyz: expected shape \[N, 3\]"),
    (dict(confidence=np.zeros(3)), r"confidence: expected shape \[4\]"),
    (dict(xyz=np.full((4, 3), np.nan)), "xyz: contains NaN"),
    (dict(normals=np.full((4, 3), np.inf)), "normals: contains NaN"),
])
def test_points_ply_rejects_bad_input(tmp_path, bad, match):
    args = dict(xyz=np.zeros((4, 3)), rgb=np.zeros((4, 3), np.uint8), confidence=np.ones(4),
                normals=np.zeros((4, 3))) | bad
    with pytest.raises(ValueError, match=match):
        write_points_ply(tmp_path / "p.ply", **args)
    assert list(tmp_path.iterdir()) == []


def test_points_ply_bytes(tmp_path):
    """The exact file: ASCII header, then one packed little-endian 31-byte record per point."""
    rng = np.random.default_rng(7)
    n = 5
    xyz, normals = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))  # float64, rounded to float32
    rgb, conf = rng.integers(0, 256, (n, 3), dtype=np.uint8), rng.uniform(1, 9, n)
    path = tmp_path / "points.ply"
    write_points_ply(path, xyz, rgb, conf, normals)
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 5\n"
              + "".join(f"property float {k}\n" for k in "xyz")
              + "".join(f"property uchar {k}\n" for k in ("red", "green", "blue"))
              + "".join(f"property float {k}\n" for k in ("confidence", "nx", "ny", "nz"))
              + "end_header\n").encode()
    body = b"".join(struct.pack("<3f3B4f", *xyz[i], *rgb[i], conf[i], *normals[i]) for i in range(n))
    assert path.read_bytes() == header + body


# ---------------------------------------------------------------- PLY Gaussians


def test_gaussians_ply_layout_read_with_plyfile(tmp_path):
    g = gaussians()
    path = tmp_path / "splats.ply"
    write_gaussians_ply(path, **g)
    ply = PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    v = ply["vertex"].data
    assert list(v.dtype.names) == GAUSSIAN_PROPS
    assert all(v.dtype[k].str == "<f4" for k in GAUSSIAN_PROPS)
    col = lambda *keys: np.stack([v[k] for k in keys], 1)  # noqa: E731
    np.testing.assert_array_equal(col("x", "y", "z"), g["means"])
    np.testing.assert_array_equal(col("nx", "ny", "nz"), 0)
    np.testing.assert_array_equal(col("f_dc_0", "f_dc_1", "f_dc_2"), g["sh_dc"])
    alpha = np.clip(g["opacities"].astype(np.float64), 1e-6, 1 - 1e-6)
    np.testing.assert_allclose(v["opacity"], logit(alpha), rtol=1e-6, atol=1e-5)
    assert v["opacity"][0] == pytest.approx(logit(1e-6), rel=1e-6)
    assert v["opacity"][1] == pytest.approx(-logit(1e-6), rel=1e-6)
    np.testing.assert_allclose(col("scale_0", "scale_1", "scale_2"), np.log(g["scales"]),
                               rtol=1e-6, atol=1e-6)
    q = g["quats"] / np.linalg.norm(g["quats"], axis=1, keepdims=True)
    np.testing.assert_allclose(col("rot_0", "rot_1", "rot_2", "rot_3"), q, atol=1e-6)


def test_gaussians_round_trip(tmp_path):
    g = gaussians()
    path = tmp_path / "splats.ply"
    write_gaussians_ply(path, **(g | {"sh_dc": g["sh_dc"][:, None, :]}))  # [N,1,3] as the model
    back = read_gaussians_ply(path)
    assert sorted(back) == ["means", "opacities", "quats", "scales", "sh_dc"]
    assert all(a.dtype == np.float32 for a in back.values())
    np.testing.assert_array_equal(back["means"], g["means"])
    np.testing.assert_array_equal(back["sh_dc"], g["sh_dc"])
    np.testing.assert_allclose(back["scales"], g["scales"], rtol=1e-5)
    np.testing.assert_allclose(back["opacities"], np.clip(g["opacities"], 1e-6, 1 - 1e-6),
                               atol=1e-6)
    q = g["quats"] / np.linalg.norm(g["quats"], axis=1, keepdims=True)
    np.testing.assert_allclose(back["quats"], q, atol=1e-6)


def test_gaussians_ply_bytes(tmp_path):
    """The exact file: ASCII header, then 17 little-endian float32 per Gaussian, each value
    computed in float64 and rounded once."""
    g = {k: v.astype(np.float64) for k, v in gaussians(6).items()}
    path = tmp_path / "splats.ply"
    write_gaussians_ply(path, **g)
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 6\n"
              + "".join(f"property float {k}\n" for k in GAUSSIAN_PROPS) + "end_header\n").encode()
    alpha = np.clip(g["opacities"], 1e-6, 1 - 1e-6)
    q = g["quats"] / np.linalg.norm(g["quats"], axis=1, keepdims=True)
    body = b"".join(struct.pack("<17f", *g["means"][i], 0, 0, 0, *g["sh_dc"][i], logit(alpha[i]),
                                *np.log(g["scales"][i]), *q[i]) for i in range(6))
    assert path.read_bytes() == header + body


def trainer_file(path, n, order, text=False, byte_order="<", extra=()):
    """A 3DGS-trainer-like file written by plyfile: f_rest_*, properties in ``order``."""
    rng = np.random.default_rng(3)
    raw = {k: rng.normal(size=n).astype(np.float32) for k in order}
    arr = np.empty(n, [(k, "f4") for k in order])
    for k in order:
        arr[k] = raw[k]
    PlyData([PlyElement.describe(arr, "vertex"), *extra], text=text,
            byte_order=byte_order).write(str(path))
    return raw


@pytest.mark.parametrize("text, byte_order", [(False, "<"), (False, ">"), (True, "=")])
def test_read_gaussians_trainer_layouts(tmp_path, text, byte_order):
    order = (GAUSSIAN_PROPS[:9] + [f"f_rest_{i}" for i in range(45)] + GAUSSIAN_PROPS[9:])
    order = order[::-1] if text else order  # any property order
    path = tmp_path / "point_cloud.ply"
    faces = PlyElement.describe(np.array([([0, 1, 2],)], [("vertex_indices", "i4", (3,))]),
                                "face")
    raw = trainer_file(path, 12, order, text, byte_order, extra=[faces])
    back = read_gaussians_ply(path)
    col = lambda *keys: np.stack([raw[k] for k in keys], 1).astype(np.float64)  # noqa: E731
    np.testing.assert_allclose(back["means"], col("x", "y", "z"), rtol=1e-6)
    np.testing.assert_allclose(back["sh_dc"], col("f_dc_0", "f_dc_1", "f_dc_2"), rtol=1e-6)
    np.testing.assert_allclose(back["scales"], np.exp(col("scale_0", "scale_1", "scale_2")),
                               rtol=1e-5)
    np.testing.assert_allclose(back["opacities"], 1 / (1 + np.exp(-raw["opacity"])), rtol=1e-5)
    q = col("rot_0", "rot_1", "rot_2", "rot_3")
    np.testing.assert_allclose(back["quats"], q / np.linalg.norm(q, axis=1, keepdims=True),
                               atol=1e-6)


def test_read_gaussians_errors_name_file_and_property(tmp_path):
    path = tmp_path / "norot.ply"
    trainer_file(path, 4, [k for k in GAUSSIAN_PROPS if k != "rot_3"])
    with pytest.raises(ValueError, match=r"norot\.ply: missing vertex property 'rot_3'"):
        read_gaussians_ply(path)
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply\n")
    with pytest.raises(ValueError, match=r"bad\.ply: not a PLY file"):
        read_gaussians_ply(bad)
    write_gaussians_ply(path, **gaussians(5))
    bad.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(ValueError, match=r"bad\.ply: truncated"):
        read_gaussians_ply(bad)


@pytest.mark.parametrize("key, value, match", [
    ("scales", np.zeros((30, 3)), "scales: must be > 0"),
    ("opacities", np.full(30, 1.5), r"opacities: must lie in \[0, 1\]"),
    ("quats", np.zeros((30, 4)), "quats: zero quaternion"),
    ("means", np.full((30, 3), np.nan), "means: contains NaN"),
    ("sh_dc", np.zeros((29, 3)), r"sh_dc: expected shape \[30, 3\]"),
    ("quats", np.ones((30, 3)), r"quats: expected shape \[30, 4\]"),
])
def test_gaussians_write_rejects_bad_input(tmp_path, key, value, match):
    path = tmp_path / "splats.ply"
    path.write_bytes(b"previous")
    with pytest.raises(ValueError, match=match):
        write_gaussians_ply(path, **(gaussians() | {key: value}))
    assert path.read_bytes() == b"previous" and len(list(tmp_path.iterdir())) == 1


# ---------------------------------------------------------------- cameras.json


def test_cameras_json_round_trip(tmp_path, scene):
    path = tmp_path / "cameras.json"
    write_cameras_json(path, scene["names"], scene["sizes"], scene["K"], scene["c2w"],
                       "opencv_view0")
    doc = json.loads(path.read_text())
    assert doc["schema"] == 1 and doc["frame"] == "opencv_view0"
    assert [v["name"] for v in doc["views"]] == scene["names"]
    assert sorted(doc["views"][0]) == ["K", "c2w", "height", "name", "width"]
    back = read_cameras_json(path)
    assert back["frame"] == "opencv_view0" and list(back["views"]) == scene["names"]
    for i, name in enumerate(scene["names"]):
        v = back["views"][name]
        assert (v["width"], v["height"]) == scene["sizes"][i]
        assert v["K"].dtype == np.float64 and v["c2w"].shape == (4, 4)
        np.testing.assert_array_equal(v["K"], scene["K"][i])
        np.testing.assert_array_equal(v["c2w"], scene["c2w"][i])


def _mutate(doc, what):
    v = doc["views"][1]
    if what == "schema":
        doc["schema"] = 2
    elif what == "schema_bool":
        doc["schema"] = True
    elif what == "no_views":
        del doc["views"]
    elif what == "no_K":
        del v["K"]
    elif what == "K_shape":
        v["K"] = v["K"][:2]
    elif what == "K_text":
        v["K"][0][0] = "500"
    elif what == "nan":
        v["c2w"][0][3] = float("nan")
    elif what == "fx":
        v["K"][0][0] = -1.0
    elif what == "fy":
        v["K"][1][1] = 0.0
    elif what == "scaled":
        v["c2w"] = (np.array(v["c2w"]) @ np.diag([1.01, 1, 1, 1])).tolist()
    elif what == "reflection":
        v["c2w"] = (np.array(v["c2w"]) @ np.diag([-1.0, 1, 1, 1])).tolist()
    elif what == "last_row":
        v["c2w"][3][0] = 0.5
    elif what == "duplicate":
        v["name"] = doc["views"][0]["name"]
    elif what == "width":
        v["width"] = 500.0
    return doc


@pytest.mark.parametrize("what, match", [
    ("schema", "schema must be 1"), ("schema_bool", "schema must be 1"),
    ("no_views", "missing key.*views"), ("no_K", r"view 1 \('sub/b.jpg'\): missing key.*K"),
    ("K_shape", "view 'sub/b.jpg': K must be 3x3"),
    ("K_text", "view 'sub/b.jpg': K is not a matrix of numbers"),
    ("nan", "view 'sub/b.jpg': c2w contains NaN"),
    ("fx", "view 'sub/b.jpg': K focal lengths must be > 0"),
    ("fy", "view 'sub/b.jpg': K focal lengths must be > 0"),
    ("scaled", "view 'sub/b.jpg': c2w rotation is not orthonormal"),
    ("reflection", "view 'sub/b.jpg': c2w rotation has det -1"),
    ("last_row", r"view 'sub/b.jpg': c2w last row must be \(0, 0, 0, 1\)"),
    ("duplicate", "duplicate image name 'a.png'"),
    ("width", "view 'sub/b.jpg': width must be a positive integer"),
])
def test_read_cameras_json_rejects(tmp_path, scene, what, match):
    path = tmp_path / "cameras.json"
    write_cameras_json(path, scene["names"], scene["sizes"], scene["K"], scene["c2w"], "w")
    path.write_text(json.dumps(_mutate(json.loads(path.read_text()), what)))
    with pytest.raises(CamerasFileError, match=r"cameras\.json: .*" + match):
        read_cameras_json(path)


def test_read_cameras_json_not_json(tmp_path):
    path = tmp_path / "cameras.json"
    path.write_text("{")
    with pytest.raises(CamerasFileError, match=r"cameras\.json: not valid JSON"):
        read_cameras_json(path)


def test_write_cameras_json_checks_like_the_reader(tmp_path, scene):
    c2w = scene["c2w"].copy()
    c2w[2, :3, 0] *= -1
    with pytest.raises(CamerasFileError, match="view 'c.JPG': c2w rotation has det -1"):
        write_cameras_json(tmp_path / "cameras.json", scene["names"], scene["sizes"],
                           scene["K"], c2w, "w")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- COLMAP


def parse_colmap_text(d):
    """Parse cameras.txt, images.txt, points3D.txt as COLMAP's format documentation describes."""
    def rows(name):
        lines = (d / name).read_text().split("\n")
        return [ln for ln in lines[:-1] if not ln.startswith("#")]

    cameras = {}
    for ln in rows("cameras.txt"):
        cid, model, w, h, *params = ln.split(" ")
        cameras[int(cid)] = (model, int(w), int(h), [float(p) for p in params])
    images = {}
    lines = rows("images.txt")
    assert len(lines) % 2 == 0
    for head, pts in zip(lines[::2], lines[1::2]):
        iid, *pose, cid, name = head.split(" ")
        p = pts.split(" ") if pts else []
        points2d = [(float(p[k]), float(p[k + 1]), int(p[k + 2])) for k in range(0, len(p), 3)]
        images[int(iid)] = (np.array(pose, float), int(cid), name, points2d)
    points = {}
    for ln in rows("points3D.txt"):
        pid, x, y, z, r, g, b, err, *track = ln.split(" ")
        points[int(pid)] = (np.array([x, y, z], float), (int(r), int(g), int(b)), float(err),
                            [(int(track[k]), int(track[k + 1])) for k in range(0, len(track), 2)])
    return cameras, images, points


def parse_colmap_binary(d):
    """Parse the .bin files (documented layout) into the same structures as the text parser."""
    def reader(name):
        buf, pos = (d / name).read_bytes(), 0

        def read(fmt):
            nonlocal pos
            out = struct.unpack_from("<" + fmt, buf, pos)
            pos += struct.calcsize("<" + fmt)
            return out

        def read_name():
            nonlocal pos
            end = buf.index(b"\0", pos)
            name, pos = buf[pos:end].decode(), end + 1
            return name

        return read, read_name, lambda: pos == len(buf)

    read, _, done = reader("cameras.bin")
    model_names = {1: "PINHOLE"}
    cameras = {}
    for _ in range(read("Q")[0]):
        cid, model, w, h = read("IiQQ")
        cameras[cid] = (model_names[model], w, h, list(read("4d")))
    assert done()
    read, read_name, done = reader("images.bin")
    images = {}
    for _ in range(read("Q")[0]):
        iid, *pose = read("I7d")
        cid, = read("I")
        name = read_name()
        points2d = [read("ddQ") for _ in range(read("Q")[0])]
        images[iid] = (np.array(pose), cid, name, [(x, y, int(p)) for x, y, p in points2d])
    assert done()
    read, _, done = reader("points3D.bin")
    points = {}
    for _ in range(read("Q")[0]):
        pid, x, y, z, r, g, b, err, length = read("Q3d3BdQ")
        points[pid] = (np.array([x, y, z]), (r, g, b), err, [read("II") for _ in range(length)])
    assert done()
    return cameras, images, points


def check_colmap_model(model, scene):
    """A parsed model against the scene: cameras, poses, points, tracks and projections."""
    cameras, images, points = model
    K, c2w, sizes = scene["K"], scene["c2w"], scene["sizes"]
    image_index, px, py = scene["tracks"]
    assert sorted(cameras) == sorted(images) == [1, 2, 3]
    for i in range(3):
        model_name, w, h, params = cameras[i + 1]
        assert (model_name, w, h) == ("PINHOLE", *sizes[i])
        assert params == [K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]]
        pose, cid, name, points2d = images[i + 1]
        assert (cid, name) == (i + 1, scene["names"][i])
        R = quat_to_matrix(pose[:4])
        np.testing.assert_allclose(R, c2w[i, :3, :3].T, atol=1e-12)
        np.testing.assert_allclose(-R.T @ pose[4:], c2w[i, :3, 3], atol=1e-12)
        mine = np.flatnonzero(image_index == i)
        assert [(x, y, p) for x, y, p in points2d] == [(px[j], py[j], j + 1) for j in mine]
    assert sorted(points) == list(range(1, len(px) + 1))
    for pid, (xyz, rgb, err, track) in points.items():
        j = pid - 1
        np.testing.assert_array_equal(xyz, scene["points_xyz"][j])
        assert rgb == tuple(scene["points_rgb"][j]) and err == 0.0
        assert len(track) == 1 and track[0][0] == image_index[j] + 1
        pose, _, _, points2d = images[track[0][0]]
        x, y, p = points2d[track[0][1]]
        assert p == pid
        fx, fy, cx, cy = cameras[track[0][0]][3]
        cam = quat_to_matrix(pose[:4]) @ xyz + pose[4:]
        assert abs(fx * cam[0] / cam[2] + cx - x) < 1e-6
        assert abs(fy * cam[1] / cam[2] + cy - y) < 1e-6


def test_colmap_text_and_binary_match_documented_layouts(tmp_path, scene):
    d = tmp_path / "colmap" / "sparse" / "0"
    write_colmap(d, **scene)
    assert sorted(p.name for p in d.iterdir()) == sorted(
        f"{n}.{e}" for n in ("cameras", "images", "points3D") for e in ("bin", "txt"))
    text, binary = parse_colmap_text(d), parse_colmap_binary(d)
    check_colmap_model(text, scene)
    check_colmap_model(binary, scene)
    for a, b in zip(text, binary):  # both forms hold the same numbers, bit for bit
        assert a.keys() == b.keys()
        for k in a:
            for x, y in zip(a[k], b[k]):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    lines = [ln for ln in (d / "images.txt").read_text().split("\n") if not ln.startswith("#")]
    assert lines[5] == ""  # image 3 observes no point: its POINTS2D line is empty


def test_colmap_read_by_pycolmap(tmp_path, scene):
    import pycolmap
    d = tmp_path / "sparse" / "0"
    write_colmap(d, **scene)
    text_only = tmp_path / "text"
    text_only.mkdir()
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        shutil.copy(d / name, text_only / name)
    image_index, px, py = scene["tracks"]
    recs = [pycolmap.Reconstruction(str(d)), pycolmap.Reconstruction(str(text_only))]
    for rec in recs:
        assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (3, 3, len(px))
        for i in range(3):
            cam, img = rec.cameras[i + 1], rec.images[i + 1]
            assert cam.model == pycolmap.CameraModelId.PINHOLE
            assert (cam.width, cam.height) == scene["sizes"][i]
            np.testing.assert_array_equal(cam.calibration_matrix(), scene["K"][i])
            assert img.name == scene["names"][i] and img.camera_id == i + 1
            w2c = np.linalg.inv(scene["c2w"][i])
            np.testing.assert_allclose(img.cam_from_world().matrix(), w2c[:3], atol=1e-12)
        for pid, pt in rec.points3D.items():
            j = pid - 1
            np.testing.assert_array_equal(pt.xyz, scene["points_xyz"][j])
            np.testing.assert_array_equal(pt.color, scene["points_rgb"][j])
            assert pt.error == 0.0 and pt.track.length() == 1
            el = pt.track.elements[0]
            assert el.image_id == image_index[j] + 1
            img = rec.images[el.image_id]
            p2d = img.points2D[el.point2D_idx]
            assert p2d.point3D_id == pid
            np.testing.assert_array_equal(p2d.xy, [px[j], py[j]])
            uv = img.camera.img_from_cam(img.cam_from_world() * pt.xyz)
            assert np.abs(uv - p2d.xy).max() < 1e-3
    for i in (1, 2, 3):  # binary and text give the same model
        a, b = recs[0].images[i], recs[1].images[i]
        np.testing.assert_array_equal(a.cam_from_world().matrix(), b.cam_from_world().matrix())
        np.testing.assert_array_equal(recs[0].cameras[i].params, recs[1].cameras[i].params)


def test_rotmat_to_quat_edge_cases():
    rng = np.random.default_rng(4)
    Rs = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]),
          quat_to_matrix(np.array([1e-9, 0.6, 0.8, 0.0]))]
    Rs += [quat_to_matrix(q / np.linalg.norm(q)) for q in rng.normal(size=(50, 4))]
    q = rotmat_to_quat_wxyz(np.array(Rs))
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-12)
    for R, qi in zip(Rs, q):
        np.testing.assert_allclose(quat_to_matrix(qi), R, atol=1e-12)


@pytest.mark.parametrize("change, match", [
    (lambda s: s["names"].__setitem__(0, "a b.png"), "names with whitespace"),
    (lambda s: s["K"].__setitem__((1, 0, 1), 0.5), "K has skew"),
    (lambda s: s["tracks"][0].__setitem__(0, 3), r"image_index: values must lie in \[0, 3\)"),
    (lambda s: s["tracks"][1].__setitem__(0, 1e4), "tracks: point 0 .* lies outside image"),
    (lambda s: s["names"].__setitem__(2, "a.png"), "duplicate image name 'a.png'"),
    (lambda s: s["c2w"].__setitem__((0, 3, 3), 2.0), r"c2w last row must be \(0, 0, 0, 1\)"),
])
def test_colmap_rejects_bad_input_and_writes_nothing(tmp_path, scene, change, match):
    change(scene)
    with pytest.raises(ValueError, match=match):
        write_colmap(tmp_path / "sparse", **scene)
    assert not (tmp_path / "sparse").exists() or not any((tmp_path / "sparse").iterdir())


def test_colmap_without_points(tmp_path, scene):
    import pycolmap
    empty = (np.zeros(0, int), np.zeros(0), np.zeros(0))
    write_colmap(tmp_path, **(scene | dict(points_xyz=np.zeros((0, 3)),
                                           points_rgb=np.zeros((0, 3), np.uint8), tracks=empty)))
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert (rec.num_images(), rec.num_points3D()) == (3, 0)
    assert Path(tmp_path / "points3D.bin").read_bytes() == bytes(8)


def test_colmap_binary_only_unless_text_is_asked(tmp_path, scene):
    write_colmap(tmp_path / "both", **scene)
    write_colmap(tmp_path / "bin", **scene, text=False)
    assert sorted(p.name for p in (tmp_path / "bin").iterdir()) == ["cameras.bin", "images.bin", "points3D.bin"]
    check_colmap_model(parse_colmap_binary(tmp_path / "bin"), scene)
    for name in ("cameras.bin", "images.bin", "points3D.bin"):  # the same binary model either way
        assert (tmp_path / "bin" / name).read_bytes() == (tmp_path / "both" / name).read_bytes()


def test_colmap_point_budget_keeps_a_consistent_spread_subset(tmp_path):
    import pycolmap
    n, budget = 3000, 600
    scene = make_scene(n)
    image_index, px, py = scene["tracks"]
    write_colmap(tmp_path / "a", **scene, max_points=budget)
    rec = pycolmap.Reconstruction(str(tmp_path / "a"))
    assert (rec.num_images(), rec.num_points3D()) == (3, budget)
    ids = np.array(sorted(rec.points3D))
    assert ids.min() >= 1 and ids.max() <= n  # the input's ids: point3D_id = input index + 1
    for pid, pt in rec.points3D.items():
        np.testing.assert_array_equal(pt.xyz, scene["points_xyz"][pid - 1])
        np.testing.assert_array_equal(pt.color, scene["points_rgb"][pid - 1])
        el, = pt.track.elements
        p2d = rec.images[el.image_id].points2D[el.point2D_idx]
        assert el.image_id == image_index[pid - 1] + 1 and p2d.point3D_id == pid
        np.testing.assert_array_equal(p2d.xy, [px[pid - 1], py[pid - 1]])
    observed = [p.point3D_id for img in rec.images.values() for p in img.points2D]
    assert sorted(observed) == ids.tolist()  # every observation names a kept point, once each
    # Spread: each image and each half of the input order keeps about its share.
    for i in (0, 1):
        share = (image_index == i).mean()
        assert abs(len(rec.images[i + 1].points2D) - share * budget) < 0.15 * share * budget
    assert abs((ids > n // 2).mean() - 0.5) < 0.1
    # Deterministic; a budget of 0 or >= N keeps every point, exactly as without one.
    write_colmap(tmp_path / "b", **scene, max_points=budget)
    write_colmap(tmp_path / "all", **scene)
    write_colmap(tmp_path / "big", **scene, max_points=n)
    for name in ("images.bin", "points3D.bin", "images.txt", "points3D.txt"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
        assert (tmp_path / "all" / name).read_bytes() == (tmp_path / "big" / name).read_bytes()
    assert pycolmap.Reconstruction(str(tmp_path / "all")).num_points3D() == n
    text, binary = parse_colmap_text(tmp_path / "a"), parse_colmap_binary(tmp_path / "a")
    assert sorted(text[2]) == sorted(binary[2]) == ids.tolist()  # text and binary keep the same points
    with pytest.raises(ValueError, match="max_points must be >= 0"):
        write_colmap(tmp_path / "c", **scene, max_points=-1)


# ---------------------------------------------------------------- a result folder (wm_core.reconstruction.result)


def small_reconstruction(seed=0):
    """A 2-view Reconstruction on a 24x20 grid from 48x40 originals (numpy only, no model)."""
    from wm_core.reconstruction import Reconstruction

    rng = np.random.default_rng(seed)
    s, h, w = 2, 20, 24
    K = np.tile(np.array([[40.0, 0, 24], [0, 40.0, 20], [0, 0, 1]]), (s, 1, 1))
    c2w = np.tile(np.eye(4), (s, 1, 1))
    c2w[1, :3, 3] = [0.3, 0, 0]
    dense = lambda *shape: rng.uniform(1, 3, (s, h, w, *shape)).astype(np.float32)  # noqa: E731
    normals = rng.normal(size=(s, h, w, 3)).astype(np.float32)
    return Reconstruction(
        names=["a.png", "b.png"], original_sizes=np.array([[48, 40]] * s), transforms=np.array([[0.5, 0.5, 0, 0]] * s),
        crop_boxes=np.array([[0, 0, 48, 40]] * s), c2w=c2w, K=K, K_processed=K * [[0.5], [0.5], [1]],
        images=rng.integers(0, 256, (s, h, w, 3), dtype=np.uint8), depth=dense(), depth_conf=dense(),
        points=dense(3), points_conf=dense(), normals_cam=normals, normals_world=normals, normals_conf=dense(),
        mask=rng.uniform(size=(s, h, w)) < 0.8, gaussian_means=np.zeros((0, 3), np.float32),
        gaussian_scales=np.zeros((0, 3), np.float32), gaussian_quats=np.zeros((0, 4), np.float32),
        gaussian_opacities=np.zeros(0, np.float32), gaussian_sh_dc=np.zeros((0, 3), np.float32))


def test_write_outputs_colmap_text_only_when_asked(tmp_path):
    from wm_core.reconstruction.result import DEFAULT_FORMATS, FORMATS, write_outputs

    assert "colmap-text" in FORMATS and "colmap-text" not in DEFAULT_FORMATS and "colmap" in DEFAULT_FORMATS
    recon = small_reconstruction()
    originals = np.random.default_rng(1).uniform(0, 1, (2, 40, 48, 3)).astype(np.float32)
    bins = ["cameras.bin", "images.bin", "points3D.bin"]
    txts = ["cameras.txt", "images.txt", "points3D.txt"]
    for formats, expected in ((DEFAULT_FORMATS, bins), (["colmap"], bins), (["colmap", "colmap-text"], bins + txts),
                              (["colmap-text"], bins + txts)):
        out = tmp_path / "-".join(formats)
        out.mkdir()
        files = write_outputs(recon, out, formats, original_images=originals)
        assert sorted(p.name for p in (out / "colmap" / "sparse" / "0").iterdir()) == sorted(expected), formats
        assert files["colmap"] == "colmap" and len(list((out / "colmap" / "images").iterdir())) == 2
    assert not (tmp_path / "points").exists()


def test_write_outputs_colmap_budget_and_full_points_ply(tmp_path):
    import pycolmap

    from wm_core.reconstruction.result import COLMAP_POINTS, write_outputs

    assert COLMAP_POINTS == 300_000
    recon = small_reconstruction()
    n = int(recon.mask.sum())
    originals = np.zeros((2, 40, 48, 3), np.float32)
    write_outputs(recon, tmp_path, ["points", "colmap"], original_images=originals, colmap_points=100)
    ply = PlyData.read(str(tmp_path / "points.ply"))["vertex"].data
    assert len(ply) == n > 100  # points.ply keeps every point
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "0"))
    assert rec.num_points3D() == 100
    for pid, pt in rec.points3D.items():  # point3D_id = row of points.ply + 1
        np.testing.assert_array_equal(pt.xyz, [ply["x"][pid - 1], ply["y"][pid - 1], ply["z"][pid - 1]])
    assert sum(len(img.points2D) for img in rec.images.values()) == 100


def test_a_solved_distortion_goes_into_cameras_json_and_opencv_colmap_cameras(tmp_path, scene):
    import pycolmap

    lens = {"k1": -0.08, "k2": 0.011, "p1": 0.0005, "p2": -0.0002}
    path = tmp_path / "cameras.json"
    write_cameras_json(path, scene["names"], scene["sizes"], scene["K"], scene["c2w"], "prior", distortion=lens)
    assert all(v["distortion"] == lens for v in read_cameras_json(path)["views"].values())
    for sub in ("bin", "text"):
        d = tmp_path / sub
        write_colmap(d, **scene, distortion=lens, text=sub == "text")
        if sub == "text":
            for name in ("cameras.bin", "images.bin", "points3D.bin"):
                (d / name).unlink()  # read the text files alone
        rec = pycolmap.Reconstruction(str(d))
        for i in range(3):
            cam = rec.cameras[i + 1]
            assert cam.model == pycolmap.CameraModelId.OPENCV
            k = scene["K"][i]
            np.testing.assert_array_equal(cam.params, [k[0, 0], k[1, 1], k[0, 2], k[1, 2], *lens.values()])
    doc = json.loads(path.read_text())
    doc["views"][0]["distortion"] = {"k1": "0.1", "k2": 0, "p1": 0, "p2": 0}
    path.write_text(json.dumps(doc))
    with pytest.raises(CamerasFileError, match="distortion must be"):
        read_cameras_json(path)
    with pytest.raises(ValueError, match="distortion coefficients must be finite"):
        write_colmap(tmp_path / "nan", **scene, distortion={**lens, "k2": float("nan")})
