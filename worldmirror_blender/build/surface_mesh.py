"""The reconstruction's Poisson surface (``mesh.ply`` of a result made with a mesh) as one mesh
object (bpy + numpy).

Vertices in the result frame (the root maps it into the scene), triangles counter-clockwise seen
from outside, so Blender's face normals point out of the surface. Point attribute ``wm_color``
FLOAT_COLOR (linear RGBA, alpha 1, from the file's sRGB uint8), the active and render colour
attribute, shown by the "WorldMirror Point Colour" material (emission of ``wm_color``: the colours
are the captured radiance, as for the points). Role "mesh".
"""

import numpy as np

from .. import core
from . import nodes
from .points import add_attribute, new_mesh, new_object, srgb_u8_to_linear_rgba


def create_surface_mesh(name, vertices, faces, colors, collection):
    """A mesh object (module docstring). vertices [V, 3], faces [F, 3] vertex indices, colors [V, 3] uint8 sRGB."""
    check = core.exporters.checked_array
    vertices = check("vertices", vertices, (None, 3))
    faces = check("faces", faces, (None, 3), np.int32)
    colors = check("colors", colors, (len(vertices), 3), np.uint8)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"faces: vertex indices must lie in [0, {len(vertices)})")
    mesh = new_mesh(name, vertices)
    if len(faces):
        mesh.loops.add(faces.size)
        mesh.polygons.add(len(faces))
        mesh.attributes[".corner_vert"].data.foreach_set("value", faces.ravel())
        mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    add_attribute(mesh, "wm_color", "FLOAT_COLOR", "POINT", srgb_u8_to_linear_rgba(colors))
    mesh.color_attributes.active_color_name = mesh.color_attributes.default_color_name = "wm_color"
    mesh.materials.append(nodes.point_material())
    return new_object(name, mesh, collection, "mesh")
