"""Binary glTF (``.glb``) of a vertex-coloured triangle mesh, written through trimesh (imported here
only: reading results needs numpy alone).

glTF's axes are y up and z towards the viewer: vertices are the result frame's OpenCV axes turned by
``OPENCV_TO_GLTF`` (x, -y, -z), a rotation, so the winding stays counter-clockwise from outside, a
first-camera result stands upright in glTF viewers, and Blender's glTF importer places it as the
add-on's root does. ``COLOR_0`` is linear (the glTF rule): the sRGB colours are converted, then
rounded to 8 bits.
"""

import io

import numpy as np

from . import atomic_open, checked_array

OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])


def write_mesh_glb(path, vertices, faces, colors):
    """vertices [V, 3] (result frame), faces [F, 3] counter-clockwise from outside, colors [V, 3] uint8 sRGB."""
    import trimesh

    vertices = checked_array("vertices", vertices, (None, 3), np.float64)
    faces = checked_array("faces", faces, (None, 3), np.int64)
    colors = checked_array("colors", colors, (len(vertices), 3), np.uint8) / 255.0
    linear = np.where(colors <= 0.04045, colors / 12.92, ((colors + 0.055) / 1.055) ** 2.4)
    rgba = np.concatenate([np.round(linear * 255), np.full((len(colors), 1), 255.0)], axis=1).astype(np.uint8)
    mesh = trimesh.Trimesh(vertices @ OPENCV_TO_GLTF.T, faces, vertex_colors=rgba, process=False)
    buffer = io.BytesIO()
    mesh.export(buffer, file_type="glb")
    with atomic_open(path) as f:
        f.write(buffer.getvalue())
