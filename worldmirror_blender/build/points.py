"""Point clouds as vertex-only meshes (bpy + numpy), and the mesh/attribute helpers the other
builders share.

Point attributes (POINT domain): ``wm_color`` FLOAT_COLOR (linear RGBA, alpha 1, converted from
sRGB uint8), ``wm_confidence`` FLOAT, ``wm_normal`` FLOAT_VECTOR (world normals, result frame),
``wm_view`` INT (source view index). The "WorldMirror Points" modifier (``nodes.points_group``)
turns the vertices into render points. Every object the importer builds is made by
``new_object``, which gives it its role (``obj[contract.ROLE]``, one of ``contract.ROLES``).

Arrays are written with ``foreach_set`` from contiguous float32 / int32 buffers, positions
through the ``position`` attribute; attributes are looked up by name after each creation (a
Python reference dies when another attribute is added).
"""

import bpy
import numpy as np

from .. import core
from . import nodes

_FOREACH_KEY = {"FLOAT": "value", "INT": "value", "QUATERNION": "value",
                "FLOAT_VECTOR": "vector", "FLOAT2": "vector", "FLOAT4": "vector", "FLOAT_COLOR": "color"}


def srgb_to_linear(c):
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1), float32."""
    c = np.asarray(c, np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


_SRGB_U8_TO_LINEAR = srgb_to_linear(np.arange(256) / 255.0)


def linear_rgba(rgb):
    """[N, 3] linear colours -> [N, 4] float32 with alpha 1 (FLOAT_COLOR layout)."""
    out = np.ones((len(rgb), 4), np.float32)
    out[:, :3] = rgb
    return out


def srgb_u8_to_linear_rgba(rgb_u8):
    """[N, 3] uint8 sRGB -> [N, 4] float32 linear RGBA, alpha 1 (what ``wm_color`` holds)."""
    return linear_rgba(_SRGB_U8_TO_LINEAR[rgb_u8])


def new_mesh(name, positions):
    """A new mesh datablock with ``len(positions)`` vertices at ``positions`` [N, 3]."""
    mesh = bpy.data.meshes.new(name)
    if len(positions):  # an empty mesh has no position attribute yet
        mesh.vertices.add(len(positions))
        mesh.attributes["position"].data.foreach_set("vector", np.ascontiguousarray(positions, np.float32).ravel())
    return mesh


def add_attribute(geometry, name, data_type, domain, values):
    """Create attribute ``name`` (FLOAT, INT, QUATERNION, FLOAT_VECTOR, FLOAT2, FLOAT4 or
    FLOAT_COLOR) on ``domain`` of a mesh or point cloud and fill it from ``values`` (one row per
    element)."""
    geometry.attributes.new(name, data_type, domain)
    dtype = np.int32 if data_type == "INT" else np.float32
    geometry.attributes[name].data.foreach_set(_FOREACH_KEY[data_type], np.ascontiguousarray(values, dtype).ravel())


def new_object(name, data, collection, role):
    """A new object for ``data`` (None: an empty) with ``obj[contract.ROLE] = role``, linked into ``collection``."""
    if role not in core.contract.ROLES:
        raise ValueError(f"role {role!r} is none of {core.contract.ROLES}")
    obj = bpy.data.objects.new(name, data)
    obj[core.contract.ROLE] = role
    collection.objects.link(obj)
    return obj


def estimate_point_spacing(xyz):
    """Typical distance between neighbouring points of a surface-like cloud (no neighbour search):
    the robust extent (1st..99th percentile box) is cut into cubic cells, about 8 points per
    occupied cell for a surface filling the box (at most 256 cells a side); a surface that
    occupies ``k`` cells of side ``h`` holds N points at a spacing of about ``h * sqrt(k / N)``.
    Returns 0.01 for fewer than 2 points or a degenerate box."""
    xyz = np.asarray(xyz, np.float32)
    n = len(xyz)
    if n < 2:
        return 0.01
    sample = xyz[:: max(1, n // 100_000)]
    lo, hi = np.percentile(sample, [1, 99], axis=0)
    extent = float((hi - lo).max())
    if not extent > 0:
        return 0.01
    cells = int(np.clip(np.sqrt(n / 8), 1, 256))
    h = extent / cells
    index = np.clip(((xyz - lo) / h).astype(np.int64), 0, cells - 1)
    occupied = np.zeros(cells ** 3, bool)
    occupied[(index[:, 0] * cells + index[:, 1]) * cells + index[:, 2]] = True
    return h * float(np.sqrt(occupied.sum() / n))


def create_point_cloud(name, xyz, rgb_u8, confidence, normals, view_index, collection):
    """A vertex-only mesh object (module docstring) with the "WorldMirror Points" modifier.

    xyz [N, 3] (result frame), rgb_u8 [N, 3] uint8 sRGB, confidence [N], normals [N, 3],
    view_index [N] int. Modifier defaults: Confidence Threshold = the lowest confidence (nothing
    hidden), Point Radius = half the estimated spacing, Viewport Density 1, the point material.
    """
    xyz = core.exporters.checked_array("xyz", xyz, (None, 3))
    n = len(xyz)
    rgb_u8 = core.exporters.checked_array("rgb_u8", rgb_u8, (n, 3), np.uint8)
    confidence = core.exporters.checked_array("confidence", confidence, (n,))
    normals = core.exporters.checked_array("normals", normals, (n, 3))
    view_index = core.exporters.checked_array("view_index", view_index, (n,), np.int32)
    mesh = new_mesh(name, xyz)
    add_attribute(mesh, "wm_color", "FLOAT_COLOR", "POINT", srgb_u8_to_linear_rgba(rgb_u8))
    add_attribute(mesh, "wm_confidence", "FLOAT", "POINT", confidence)
    add_attribute(mesh, "wm_normal", "FLOAT_VECTOR", "POINT", normals)
    add_attribute(mesh, "wm_view", "INT", "POINT", view_index)
    obj = new_object(name, mesh, collection, "points")
    nodes.add_modifier(obj, nodes.points_group(), {
        "Confidence Threshold": float(confidence.min()) if n else 0.0,
        "Point Radius": 0.5 * estimate_point_spacing(xyz),
        "Viewport Density": 1.0,
        "Material": nodes.point_material(),
    })
    return obj
