"""3D Gaussians in Blender, and 3DGS PLY import / export (bpy + numpy).

Two representations, picked by ``compat.NATIVE_GAUSSIAN_SPLATS``; either object has the role
"gaussians".

* Native splats (Blender 5.3+): a POINTCLOUD whose data ``type`` is 'GAUSSIAN_SPLAT', with exactly
  the point attributes Blender's own PLY import (``wm.ply_import``) gives a 3DGS file:
  ``position`` FLOAT_VECTOR (the means), ``radiance:base`` FLOAT4 (the SH degree-0 coefficients
  f_dc, then the opacity in [0, 1]), ``scale`` FLOAT_VECTOR (linear standard deviations, object
  axes), ``rotation`` QUATERNION (unit w, x, y, z); no material (the render engines shade splats
  with their radiance). Live controls: the "WorldMirror Splats" modifier (``nodes.splats_group``).
* Instanced ellipsoids (before 5.3): a vertex-only mesh (vertex positions = the means) drawn by
  the "WorldMirror Gaussians" modifier, point attributes ``wm_scale`` FLOAT_VECTOR (linear sigma),
  ``wm_rotation`` QUATERNION (unit w, x, y, z), ``wm_opacity`` FLOAT in [0, 1], ``wm_color``
  FLOAT_COLOR (linear RGBA, alpha 1: sRGB ``clip(0.5 + SH_C0 * sh_dc, 0, 1)`` linearised),
  ``wm_sh_dc`` FLOAT_VECTOR (the SH degree-0 coefficients, kept so export is exact).
"""

from pathlib import Path

import bpy
import numpy as np

from .. import compat, core
from . import nodes
from .points import add_attribute, linear_rgba, new_mesh, new_object, srgb_to_linear

VIEWPORT_GAUSSIANS = 250_000  # instanced path: the default Viewport Density shows about this many


def create_gaussians(name, means, scales, quats_wxyz, opacities, sh_dc, collection, native=None):
    """A Gaussians object (module docstring): native splats where Blender has them (``native``
    None), or the representation ``native`` asks for (instanced ellipsoids work on every version).

    means [N, 3]; scales [N, 3] linear sigma; quats_wxyz [N, 4] (normalised here); opacities [N]
    in [0, 1] (clipped); sh_dc [N, 3] or [N, 1, 3]. Modifier defaults: Opacity Threshold 0;
    native: Scale Factor 1 (the splats as they are), Viewport Density 1; instanced: Scale Factor
    2 (an ellipsoid spanning 2 sigma), Viewport Density min(1, VIEWPORT_GAUSSIANS / N), the
    Gaussian material.
    """
    check = core.exporters.checked_array
    means = check("means", means, (None, 3))
    n = len(means)
    scales = check("scales", scales, (n, 3))
    quats = check("quats_wxyz", quats_wxyz, (n, 4))
    opacities = np.clip(check("opacities", opacities, (n,)), 0.0, 1.0)
    sh_dc = check("sh_dc", np.reshape(sh_dc, (n, 3)) if np.shape(sh_dc) == (n, 1, 3) else sh_dc, (n, 3))
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    if (norm == 0).any():
        raise ValueError("quats_wxyz: zero quaternion")
    if native and not compat.NATIVE_GAUSSIAN_SPLATS:
        raise ValueError("this Blender has no native Gaussian splats (5.3 and later do)")
    native = compat.NATIVE_GAUSSIAN_SPLATS if native is None else native
    build = _native_splats if native else _instanced_splats
    return build(name, means, scales, quats / norm, opacities, sh_dc, collection)


def _native_splats(name, means, scales, quats, opacities, sh_dc, collection):
    cloud = bpy.data.pointclouds.new(name)
    cloud.resize(len(means))
    cloud.type = "GAUSSIAN_SPLAT"
    if len(means):  # an empty point cloud has no position attribute
        cloud.attributes["position"].data.foreach_set("vector", np.ascontiguousarray(means, np.float32).ravel())
    add_attribute(cloud, "radiance:base", "FLOAT4", "POINT", np.column_stack([sh_dc, opacities]))
    add_attribute(cloud, "scale", "FLOAT_VECTOR", "POINT", scales)
    add_attribute(cloud, "rotation", "QUATERNION", "POINT", quats)
    obj = new_object(name, cloud, collection, "gaussians")
    nodes.add_modifier(obj, nodes.splats_group(), {
        "Opacity Threshold": 0.0, "Scale Factor": 1.0, "Viewport Density": 1.0})
    return obj


def _instanced_splats(name, means, scales, quats, opacities, sh_dc, collection):
    mesh = new_mesh(name, means)
    add_attribute(mesh, "wm_scale", "FLOAT_VECTOR", "POINT", scales)
    add_attribute(mesh, "wm_rotation", "QUATERNION", "POINT", quats)
    add_attribute(mesh, "wm_opacity", "FLOAT", "POINT", opacities)
    add_attribute(mesh, "wm_color", "FLOAT_COLOR", "POINT",
                  linear_rgba(srgb_to_linear(np.clip(0.5 + core.geometry.SH_C0 * sh_dc, 0.0, 1.0))))
    add_attribute(mesh, "wm_sh_dc", "FLOAT_VECTOR", "POINT", sh_dc)
    obj = new_object(name, mesh, collection, "gaussians")
    nodes.add_modifier(obj, nodes.gaussians_group(), {
        "Opacity Threshold": 0.0,
        "Scale Factor": 2.0,
        "Viewport Density": min(1.0, VIEWPORT_GAUSSIANS / max(len(means), 1)),
        "Material": nodes.gaussian_material(),
    })
    return obj


def import_gaussian_ply(path, collection):
    """A Gaussians object named after the file from a 3DGS-layout PLY (extra properties such as
    f_rest_* are ignored)."""
    g = core.exporters.read_gaussians_ply(path)
    return create_gaussians(Path(path).stem, g["means"], g["scales"], g["quats"], g["opacities"],
                            g["sh_dc"], collection)


def export_gaussian_ply(obj, path):
    """Write ``obj``'s Gaussians (a native splat point cloud, ours or one Blender imported, or an
    instanced-path mesh; its own attributes, not the modifier's output) as a 3DGS PLY in Blender
    WORLD coordinates: with a non-identity ``matrix_world`` the means are transformed; a rotation
    times a uniform scale (e.g. a parent carrying the OpenCV -> Z-up turn and a scale) rotates
    the quaternions and scales the sigmas; any other matrix (non-uniform scale, shear, mirror)
    maps each covariance A R S^2 R^T A^T exactly and re-factors it by SVD (axes then come sorted
    by size). Colours are view-independent, so f_dc is written unchanged."""
    means = _read(obj, "position", "FLOAT_VECTOR", 3)
    if obj.type == "POINTCLOUD":
        scales = _read(obj, "scale", "FLOAT_VECTOR", 3)
        quats = _read(obj, "rotation", "QUATERNION", 4)
        radiance = _read(obj, "radiance:base", "FLOAT4", 4)
        sh_dc, opacities = radiance[:, :3], radiance[:, 3]
    else:
        scales = _read(obj, "wm_scale", "FLOAT_VECTOR", 3)
        quats = _read(obj, "wm_rotation", "QUATERNION", 4)
        opacities = _read(obj, "wm_opacity", "FLOAT", 1)[:, 0]
        sh_dc = _read(obj, "wm_sh_dc", "FLOAT_VECTOR", 3)
    matrix = np.array(obj.matrix_world, np.float64)
    if not np.allclose(matrix, np.eye(4), rtol=0, atol=1e-7):
        means, scales, quats = transform_gaussians(matrix, means, scales, quats)
    core.exporters.write_gaussians_ply(path, means, scales, quats, opacities, sh_dc)


def _read(obj, name, data_type, width):
    """A POINT attribute of ``obj``'s mesh or point cloud as float32 [N, width]."""
    attr = obj.data.attributes.get(name)
    if attr is None or attr.data_type != data_type or attr.domain != "POINT":
        raise ValueError(f"{obj.name}: no {data_type} point attribute {name!r} (not a Gaussians object)")
    out = np.empty(len(attr.data) * width, np.float32)
    attr.data.foreach_get("vector" if data_type in ("FLOAT_VECTOR", "FLOAT4") else "value", out)
    return out.reshape(-1, width)


def transform_gaussians(matrix, means, scales, quats):
    """Gaussians (means [N, 3], linear scales [N, 3], unit quats w-x-y-z [N, 4]) under the affine
    4x4 ``matrix`` -> (means, scales, quats) as float64 (see export_gaussian_ply)."""
    a, t = matrix[:3, :3], matrix[:3, 3]
    means = np.asarray(means, np.float64) @ a.T + t
    det = np.linalg.det(a)
    if det <= 0 or not np.allclose(a @ a.T, np.cbrt(det) ** 2 * np.eye(3), rtol=0, atol=1e-6 * np.cbrt(det) ** 2):
        b = a @ core.geometry.quat_wxyz_to_rotmat(quats) * np.asarray(scales, np.float64)[:, None, :]  # A R diag(s)
        u, sigma, _ = np.linalg.svd(b)
        u[np.linalg.det(u) < 0, :, 2] *= -1  # a proper rotation; the covariance is unchanged
        return means, sigma, core.geometry.rotmat_to_quat_wxyz(u)
    s = np.cbrt(det)
    rotation = core.geometry.rotmat_to_quat_wxyz(a[None] / s)
    return means, np.asarray(scales, np.float64) * s, core.geometry.quat_multiply(rotation, quats)
