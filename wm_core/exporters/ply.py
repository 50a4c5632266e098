"""PLY point clouds, 3D Gaussians and surface meshes (binary little-endian, packed numpy rows
written at once).

Gaussian files use the 3D Gaussian Splatting layout that splat viewers read, all float32:
``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3``
with normals 0, ``scale_i = log(scale)``, ``opacity = logit(clip(alpha, 1e-6, 1 - 1e-6))``,
``rot_0..3`` = the unit quaternion w, x, y, z, and ``f_dc`` the SH degree-0 coefficients
(colour = 0.5 + 0.28209479177387814 * f_dc).

Mesh files (``write_mesh_ply`` / ``read_mesh_ply``): vertex ``x y z`` float, ``red green blue``
uchar (sRGB); face ``vertex_indices`` as a uchar count (always 3) and int indices, counter-clockwise
seen from outside (the side the surface normals point to), as MeshLab, Blender and CloudCompare read.
"""

from pathlib import Path

import numpy as np

from . import atomic_open, checked_array

OPACITY_EPS = 1e-6  # opacities are clipped to [eps, 1 - eps] before the logit

_GAUSSIAN_PROPS = (
    ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
    + [f"scale_{i}" for i in range(3)]
    + [f"rot_{i}" for i in range(4)]
)
_PLY_TO_NUMPY = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
# Vertex rows exactly as written: little-endian, packed, in header order.
_POINT = np.dtype([("xyz", "<f4", (3,)), ("rgb", "u1", (3,)), ("confidence", "<f4"),
                   ("normal", "<f4", (3,))])
_POINT_PROPS = ([("float", k) for k in "xyz"] + [("uchar", k) for k in ("red", "green", "blue")]
                + [("float", k) for k in ("confidence", "nx", "ny", "nz")])
_GAUSSIAN_ROW = ["x", "y", "z", "nx", "ny", "nz", *_GAUSSIAN_PROPS[3:]]  # all float32
_MESH_VERTEX = np.dtype([("xyz", "<f4", (3,)), ("rgb", "u1", (3,))])
_MESH_VERTEX_PROPS = [("float", k) for k in "xyz"] + [("uchar", k) for k in ("red", "green", "blue")]
_MESH_FACE = np.dtype([("count", "u1"), ("vertices", "<i4", (3,))])
_MESH_FACE_HEADER = ["element face {}", "property list uchar int vertex_indices"]


def _write_vertex_ply(path, props, rows, faces=None):
    """Write ``rows`` (a C-contiguous array, one packed little-endian vertex per row) as the
    vertex element of a binary PLY whose properties are ``props`` [(PLY type, name)], in order;
    ``faces`` (packed ``_MESH_FACE`` rows) add the face element after it."""
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(rows)}"]
    header += [f"property {kind} {name}" for kind, name in props]
    if faces is not None:
        header += [_MESH_FACE_HEADER[0].format(len(faces)), _MESH_FACE_HEADER[1]]
    header.append("end_header\n")
    with atomic_open(path) as f:
        f.write("\n".join(header).encode("ascii"))
        f.write(rows)  # the array's buffer, no copy
        if faces is not None:
            f.write(faces)


def write_points_ply(path, xyz, rgb, confidence, normals):
    """Point cloud: ``x y z`` float, ``red green blue`` uchar, ``confidence`` float, ``nx ny nz``
    float. xyz [N,3], rgb [N,3] uint8, confidence [N], normals [N,3]; N = 0 gives an empty PLY."""
    xyz = checked_array("xyz", xyz, (None, 3))
    n = len(xyz)
    rows = np.empty(n, _POINT)
    rows["rgb"] = checked_array("rgb", rgb, (n, 3), np.uint8)
    rows["confidence"] = checked_array("confidence", confidence, (n,))
    rows["normal"] = checked_array("normals", normals, (n, 3))
    rows["xyz"] = xyz
    _write_vertex_ply(path, _POINT_PROPS, rows)


def write_gaussians_ply(path, means, scales, quats, opacities, sh_dc):
    """3D Gaussians in the 3DGS layout (module docstring). means [N,3]; scales [N,3] linear, > 0;
    quats [N,4] w-x-y-z, any non-zero norm; opacities [N] in [0, 1]; sh_dc [N,3] or [N,1,3]."""
    means = checked_array("means", means, (None, 3))
    n = len(means)
    scales = checked_array("scales", scales, (n, 3), np.float64)
    quats = checked_array("quats", quats, (n, 4), np.float64)
    opacities = checked_array("opacities", opacities, (n,), np.float64)
    sh_dc = np.asarray(sh_dc)
    sh_dc = sh_dc.reshape(n, 3) if sh_dc.shape == (n, 1, 3) else sh_dc
    sh_dc = checked_array("sh_dc", sh_dc, (n, 3))
    if (scales <= 0).any():
        raise ValueError("scales: must be > 0 (linear scales; they are written as log)")
    if ((opacities < 0) | (opacities > 1)).any():
        raise ValueError("opacities: must lie in [0, 1] (they are written as logits)")
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    if (norm == 0).any():
        raise ValueError("quats: zero quaternion")
    alpha = np.clip(opacities, OPACITY_EPS, 1 - OPACITY_EPS)
    rows = np.empty((n, len(_GAUSSIAN_ROW)), "<f4")  # math in float64, rounded once on assignment
    rows[:, 0:3], rows[:, 3:6], rows[:, 6:9] = means, 0.0, sh_dc
    rows[:, 9] = np.log(alpha / (1 - alpha))
    rows[:, 10:13] = np.log(scales)
    rows[:, 13:17] = quats / norm
    _write_vertex_ply(path, [("float", k) for k in _GAUSSIAN_ROW], rows)


def _read_header(f):
    """-> (format, [(element name, count, [(property, numpy type, or None for a list)])])."""
    if f.readline().rstrip(b"\r\n") != b"ply":
        raise ValueError("not a PLY file")
    fmt, elements = None, []
    for _ in range(100_000):
        words = f.readline().decode("ascii", "replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            if fmt is None:
                raise ValueError("PLY header has no format line")
            return fmt, elements
        if words[0] == "format" and len(words) == 3:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) in (3, 5):
            np_type = None if words[1] == "list" else _PLY_TO_NUMPY.get(words[1])
            if words[1] != "list" and np_type is None:
                raise ValueError(f"unknown PLY property type {words[1]!r}")
            elements[-1][2].append((words[-1], np_type))
        else:
            raise ValueError(f"bad PLY header line {' '.join(words)!r}")
    raise ValueError("PLY header has no end_header")


def _read_vertices(f):
    """The vertex element of an open PLY file as {property: float64 [N]} (binary or ascii)."""
    fmt, elements = _read_header(f)
    order = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": ""}
    if fmt not in order:
        raise ValueError(f"unknown PLY format {fmt!r}")
    lines = f.read().splitlines() if fmt == "ascii" else None
    skipped = 0
    for name, count, props in elements:
        has_list = any(t is None for _, t in props)
        if has_list and (name == "vertex" or fmt != "ascii"):
            raise ValueError(f"cannot read list properties of element {name!r}")
        if fmt == "ascii" and name != "vertex":
            skipped += count
        elif fmt == "ascii":
            rows = [r.split() for r in lines[skipped:skipped + count]]
            if len(rows) != count or any(len(r) != len(props) for r in rows):
                raise ValueError(f"vertex data truncated or malformed ({count} vertices expected)")
            values = np.array(rows, np.float64).reshape(count, len(props))
            return {p: values[:, i] for i, (p, _) in enumerate(props)}
        else:
            dtype = np.dtype([(p, order[fmt] + t) for p, t in props])
            data = f.read(dtype.itemsize * count)
            if name == "vertex":
                if len(data) != dtype.itemsize * count:
                    raise ValueError(f"truncated: {count} vertices expected")
                data = np.frombuffer(data, dtype)
                return {p: data[p].astype(np.float64) for p, _ in props}
    raise ValueError("no vertex element")


def read_gaussians_ply(path):
    """Read a 3DGS-layout PLY (extra properties such as f_rest_* and any property order accepted)
    -> dict of float32 arrays with ACTIVATED values: means [N,3], scales [N,3] = exp(scale_i),
    quats [N,4] unit w-x-y-z, opacities [N] = sigmoid(opacity), sh_dc [N,3]."""
    path = Path(path)
    with open(path, "rb") as f:
        try:
            v = _read_vertices(f)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from e
    for name in _GAUSSIAN_PROPS:
        if name not in v:
            raise ValueError(f"{path}: missing vertex property {name!r} (a 3D Gaussian "
                             f"Splatting PLY needs {' '.join(_GAUSSIAN_PROPS)})")
        if not np.isfinite(v[name]).all():
            raise ValueError(f"{path}: vertex property {name!r} has NaN or Inf")

    def cols(prefix, k):
        return np.stack([v[f"{prefix}{i}"] for i in range(k)], axis=1)

    quats = cols("rot_", 4)
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    if (norm == 0).any():
        raise ValueError(f"{path}: zero quaternion in rot_0..rot_3")
    return {
        "means": np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32),
        "scales": np.exp(cols("scale_", 3)).astype(np.float32),
        "quats": (quats / norm).astype(np.float32),
        "opacities": (0.5 + 0.5 * np.tanh(0.5 * v["opacity"])).astype(np.float32),  # sigmoid
        "sh_dc": cols("f_dc_", 3).astype(np.float32),
    }


def write_mesh_ply(path, vertices, faces, colors):
    """A triangle mesh (module docstring): vertices [V, 3], faces [F, 3] vertex indices (0 <= i < V),
    colors [V, 3] uint8 sRGB."""
    vertices = checked_array("vertices", vertices, (None, 3))
    n = len(vertices)
    faces = checked_array("faces", faces, (None, 3), np.int32)
    if len(faces) and (faces.min() < 0 or faces.max() >= n):
        raise ValueError(f"faces: vertex indices must lie in [0, {n}), got {faces.min()}..{faces.max()}")
    rows = np.empty(n, _MESH_VERTEX)
    rows["xyz"] = vertices
    rows["rgb"] = checked_array("colors", colors, (n, 3), np.uint8)
    face_rows = np.empty(len(faces), _MESH_FACE)
    face_rows["count"] = 3
    face_rows["vertices"] = faces
    _write_vertex_ply(path, _MESH_VERTEX_PROPS, rows, face_rows)


def read_mesh_ply(path):
    """A mesh written by :func:`write_mesh_ply` -> (vertices float32 [V, 3], faces int32 [F, 3], colors
    uint8 [V, 3]); ValueError naming the file for any other layout, truncated data, non-finite
    vertices or face indices out of range."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            fmt, elements = _read_header(f)
            layout = [(name, [p for p, _ in props]) for name, _, props in elements]
            want = [("vertex", [k for _, k in _MESH_VERTEX_PROPS]), ("face", ["vertex_indices"])]
            if fmt != "binary_little_endian" or layout != want:
                raise ValueError("not a WorldMirror mesh (binary x y z red green blue vertices, triangle faces)")
            (_, n, _), (_, m, _) = elements
            data = f.read()
        if len(data) != n * _MESH_VERTEX.itemsize + m * _MESH_FACE.itemsize:
            raise ValueError(f"truncated or padded: {n} vertices and {m} faces expected")
        rows = np.frombuffer(data, _MESH_VERTEX, count=n)
        face_rows = np.frombuffer(data, _MESH_FACE, count=m, offset=n * _MESH_VERTEX.itemsize)
        faces = face_rows["vertices"].astype(np.int32)
        if (face_rows["count"] != 3).any():
            raise ValueError("faces must be triangles")
        if m and (faces.min() < 0 or faces.max() >= n):
            raise ValueError(f"face vertex indices must lie in [0, {n})")
        vertices = rows["xyz"].astype(np.float32)
        if not np.isfinite(vertices).all():
            raise ValueError("vertices have NaN or Inf")
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    return vertices, faces, rows["rgb"].copy()
