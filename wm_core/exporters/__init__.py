"""Exporters (numpy only; no torch, no bpy): files other tools read.

* ``ply``: point clouds (``x y z red green blue confidence nx ny nz``), 3D Gaussians in the
  standard 3D Gaussian Splatting layout (write and read) and vertex-coloured triangle meshes (write
  and read).
* ``glb``: a vertex-coloured triangle mesh as binary glTF (y up; through trimesh, imported there only).
* ``cameras_json``: ``cameras.json`` (schema 1), K and camera-to-world per image (write and read).
* ``colmap``: a COLMAP sparse model, binary (and text unless ``text=False``), PINHOLE cameras, one
  track element per point, optionally a seeded random subset of the points (``max_points``).

Files are packed as numpy arrays and written with one buffer per array: no Python loop per point.

Conventions: OpenCV camera axes (x right, y down, z forward); ``c2w`` = camera-to-world 4x4;
``K`` in pixels of the original image, COLMAP's pixel convention (pixel (i, j) covers
[i, i+1] x [j, j+1]); quaternions w, x, y, z. Every file is written to ``<path>.tmp`` and moved
into place, so an error never leaves half a file.
"""

import contextlib
import os
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def atomic_open(path):
    """Binary file handle on ``path + ".tmp"``, moved onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        with open(tmp, "wb") as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def checked_array(name, value, shape, dtype=np.float32):
    """``value`` as a ``dtype`` array of ``shape`` (None = any size), else ValueError naming it.

    Float targets take any real numbers and must be finite; integer targets need integer input
    (uint8 colours must already be uint8, so 0..1 floats are never truncated silently).
    """
    arr = np.asarray(value)
    dtype = np.dtype(dtype)
    kinds = "iuf" if dtype.kind == "f" else ("u" if dtype == np.uint8 else "iu")
    if arr.dtype.kind not in kinds or (dtype == np.uint8 and arr.dtype != np.uint8):
        raise ValueError(f"{name}: expected {dtype.name} values, got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "[" + ", ".join("N" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(arr.shape)}")
    arr = arr.astype(dtype, copy=False)
    if dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    return arr


from .cameras_json import CamerasFileError, read_cameras_json, write_cameras_json  # noqa: E402
from .colmap import write_colmap  # noqa: E402
from .glb import write_mesh_glb  # noqa: E402
from .ply import (read_gaussians_ply, read_mesh_ply, write_gaussians_ply, write_mesh_ply,  # noqa: E402
                  write_points_ply)

__all__ = [
    "CamerasFileError",
    "atomic_open",
    "checked_array",
    "read_cameras_json",
    "read_gaussians_ply",
    "read_mesh_ply",
    "write_cameras_json",
    "write_colmap",
    "write_gaussians_ply",
    "write_mesh_glb",
    "write_mesh_ply",
    "write_points_ply",
]
