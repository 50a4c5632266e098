"""Per-view depth meshes: a grid mesh over the processed pixels (bpy + numpy).

Vertex (row, col) of view s sits at ``points[row, col]`` (world, result frame). The quads are
``wm_core.reconstruction.mesh.depth_grid_quads`` (pixels (r, c), (r+1, c), (r+1, c+1), (r, c+1), all
kept with depth > 0 and a relative depth range at most ``depth_edge_threshold``, 0.03, the official
edge threshold, SPEC §10.2), wound to face the camera; vertices no face uses
are dropped. UV map "UVMap" puts each vertex on its pixel centre: on the processed grid,
u = (col + 0.5) / W, v = 1 - (row + 0.5) / H; or, given ``image_transform`` = (sx, sy, tx, ty, width,
height) of the view (x_processed = s * x_original + t), on the ORIGINAL image, so the source file
textures the mesh exactly through any crop or pad. Point attributes ``wm_confidence`` FLOAT and
``wm_normal`` FLOAT_VECTOR (world normals). Role "depth".
"""

import numpy as np

from .. import core
from . import nodes
from .points import add_attribute, new_mesh, new_object


def create_depth_mesh(name, points, mask, depth, normals_world, confidence, image_path, collection,
                      depth_edge_threshold=core.reconstruction.mesh.DEPTH_EDGE_THRESHOLD,
                      image_transform=None):
    """A depth-mesh object (module docstring). points [H, W, 3], mask [H, W] bool, depth [H, W]
    z-depth, normals_world [H, W, 3], confidence [H, W]; ``image_path``: the view's image on the
    processed grid (e.g. the output's colmap/images/), textured through ``nodes.image_material``,
    or None for no material."""
    check = core.exporters.checked_array
    mask = np.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"mask: expected shape [H, W], got {list(mask.shape)}")
    h, w = mask.shape
    points = check("points", points, (h, w, 3))
    depth = check("depth", depth, (h, w))
    normals_world = check("normals_world", normals_world, (h, w, 3))
    confidence = check("confidence", confidence, (h, w))

    faces = core.reconstruction.mesh.depth_grid_quads(mask, depth, depth_edge_threshold)
    corners = (np.s_[:-1, :-1], np.s_[1:, :-1], np.s_[1:, 1:], np.s_[:-1, 1:])  # tl, bl, br, tr

    used = np.zeros((h, w), bool)
    for c in corners:
        used[c] |= faces
    index = np.cumsum(used.ravel(), dtype=np.int32).reshape(h, w) - 1
    rows, cols = np.nonzero(used)

    # edges: horizontal (r, c)-(r, c+1) [h, w-1] and vertical (r, c)-(r+1, c) [h-1, w]
    horizontal = np.zeros((h, w - 1), bool)
    horizontal[:-1] |= faces
    horizontal[1:] |= faces
    vertical = np.zeros((h - 1, w), bool)
    vertical[:, :-1] |= faces
    vertical[:, 1:] |= faces
    h_index = np.cumsum(horizontal.ravel(), dtype=np.int32).reshape(horizontal.shape) - 1
    v_index = np.cumsum(vertical.ravel(), dtype=np.int32).reshape(vertical.shape) + int(horizontal.sum()) - 1
    hr, hc = np.nonzero(horizontal)
    vr, vc = np.nonzero(vertical)
    edge_vertices = np.concatenate([np.stack([index[hr, hc], index[hr, hc + 1]], 1),
                                    np.stack([index[vr, vc], index[vr + 1, vc]], 1)])

    fr, fc = np.nonzero(faces)
    corner_vertices = np.stack([index[fr, fc], index[fr + 1, fc], index[fr + 1, fc + 1], index[fr, fc + 1]], 1)
    corner_edges = np.stack([v_index[fr, fc], h_index[fr + 1, fc], v_index[fr, fc + 1], h_index[fr, fc]], 1)

    mesh = new_mesh(name, points[rows, cols])
    if len(corner_vertices):
        mesh.edges.add(len(edge_vertices))
        mesh.loops.add(corner_vertices.size)
        mesh.polygons.add(len(corner_vertices))
        # Topology through its attributes (the storage behind edges.vertices, loops.vertex_index
        # and loops.edge_index in 4.2 and 5.0): ~0.5 ms instead of 30-60 ms each for 0.2 M faces.
        mesh.attributes[".edge_verts"].data.foreach_set("value", edge_vertices.ravel())
        mesh.attributes[".corner_vert"].data.foreach_set("value", corner_vertices.ravel())
        mesh.attributes[".corner_edge"].data.foreach_set("value", corner_edges.ravel())
        mesh.polygons.foreach_set("loop_start", np.arange(0, corner_vertices.size, 4, dtype=np.int32))
    add_attribute(mesh, "wm_confidence", "FLOAT", "POINT", confidence[rows, cols])
    add_attribute(mesh, "wm_normal", "FLOAT_VECTOR", "POINT", normals_world[rows, cols])
    if image_transform is None:
        uv = np.stack([(cols + 0.5) / w, 1.0 - (rows + 0.5) / h], 1).astype(np.float32)
    else:
        sx, sy, tx, ty, width, height = image_transform
        uv = np.stack([(cols + 0.5 - tx) / sx / width, 1.0 - (rows + 0.5 - ty) / sy / height], 1).astype(np.float32)
    mesh.uv_layers.new(name="UVMap")
    mesh.attributes["UVMap"].data.foreach_set("vector", uv[corner_vertices.ravel()].ravel())
    mesh.update()
    if image_path is not None:
        mesh.materials.append(nodes.image_material(image_path))
    return new_object(name, mesh, collection, "depth")
