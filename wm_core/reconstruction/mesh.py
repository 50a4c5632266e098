"""One surface for a reconstruction: screened Poisson surface reconstruction (Kazhdan & Hoppe 2013)
of the kept points, oriented by the model's predicted normals, trimmed where the points end and
coloured from the images (``reconstruct(mesh=MeshOptions(...))``, ``--mesh``).

Conventions: everything in the result frame and units. The input is ``Reconstruction.mask``'s
points of the chosen views with ``normals_world`` (unit, pointing out of the surface towards the
camera that saw it: 99.99 % of the demo model's kept points on examples/images do) and the sRGB
colours of their pixels. The output :class:`SurfaceMesh` has faces counter-clockwise seen from the
side the normals point to and colours interpolated by Poisson from the points' colours.

Steps (:func:`reconstruction_mesh`):
1. the kept points of ``views``; normals facing away from the camera of their view on most points
   are refused (Poisson would turn the surface inside out);
2. above ``max_points`` (default ``MAX_POINTS`` = 500 000) they are averaged per voxel, the voxel
   the smallest that leaves at most that many (position, colour, renormalised normal): this bounds
   the time and memory of step 3 whatever the number of views and the input size;
3. screened Poisson at octree ``depth`` (finest cell = 1.1 x the points' bounding cube / 2**depth;
   fewer points stop the adaptive octree earlier): a closed, watertight surface, open only where it
   leaves that cube (an open scene's invented closure);
4. the vertices whose Poisson sampling density is below its ``trim`` quantile are removed with
   their faces: the surface Poisson closed where no point was (0 keeps it watertight). The quantile
   must exceed the closure's share of the vertices: the default 0.1, on examples/images with the
   demo model at depth 8, leaves 0.1 % of the vertices further than 0.05 from any point (7 %
   untrimmed); coarse depths need more (at depth 6, 7 % stay outside the points' box);
5. with ``triangles``, quadric edge-collapse decimation to at most that many faces.

Library: PyMeshLab (MeshLab's screened Poisson, ``pymeshlab==2025.7.post1``), chosen over Open3D's
CPU build (``open3d-cpu==0.20.0``) on the same clouds (points with 0.005 noise and their true
normals on the unit sphere and on the [-1, 1] cube, same depth), measured here on 2 shared cores:
* quality: at depth 8 on 50 000 points PyMeshLab's sphere was watertight with Euler number 2, where
  Open3D's had non-manifold, self-intersecting edges (Euler number 44); both cubes were watertight;
  distance to the true surface, mean / max: sphere 0.0014 / 0.0085 against 0.0015 / 0.0145, cube
  0.0013 / 0.0121 against 0.0013 / 0.0130. At depth 9 on 1 M cube points PyMeshLab's mesh was
  watertight (max 0.0087) and Open3D's was not (max 0.0118); PyMeshLab's 500 000-point cube failed
  trimesh's watertight check too;
* install: both wheels are about 105 MB, but PyMeshLab needs numpy only (280 MB installed) where
  open3d-cpu pulls 62 packages (dash, flask, plotly, ipywidgets, nbformat, ...; 625 MB) and the
  system library libusb-1.0 (``import open3d`` fails without it, as on this machine);
* cost: Open3D is faster: one thread, 50 000 points, 4.5 / 6.7 s against 6.1 / 9.7 s (sphere /
  cube); 1 M points at depth 9 (2 threads), 109 s and 2.2 GB against 460 s and 4.1 GB: hence the
  point budget of step 2. Through this module the 1 M-point cube is averaged to 490 408 points
  (voxel 0.0096, 1.6 s), then Poisson at depth 9 and the trim take 101 s on one thread, 1.4 GB at
  the peak (distance to the cube 0.0012 mean, 0.0095 max).
"""

from __future__ import annotations

import importlib.util
from dataclasses import asdict, dataclass

import numpy as np

from .result import Reconstruction, SurfaceMesh

MAX_POINTS = 500_000  # points handed to Poisson, at most (step 2)
DEPTH_RANGE = (5, 12)  # octree depths accepted; each level up multiplies time and memory by up to 4
MIN_POINTS = 100  # fewer kept points make no surface
LIBRARY = "pymeshlab==2025.7.post1"
# One thread: the library's OpenMP threads spin while they wait, and torch (loaded first) brings the
# same libgomp, so OMP_WAIT_POLICY cannot be changed any more; on this shared 2-core machine 2 threads
# made Poisson 4-13x slower (3 000 points at depth 6: 10-37 s against 2.4-2.8 s on one).
POISSON_THREADS = 1
# The official relative depth-edge threshold (SPEC §10.2): the depth meshes' quads stop at it, and the
# pixel filter (select.FilterOptions.depth_edge_threshold) defaults to it.
DEPTH_EDGE_THRESHOLD = 0.03
NORMAL_SOURCES = ("predicted", "estimated")  # MeshOptions.normals
ESTIMATE_NEIGHBOURS = 10  # points per plane fit of the estimated normals (MeshLab's default)


class MeshError(ValueError):
    """A mesh that cannot be made (options, too few views or points, the library), with the reason."""


@dataclass(frozen=True)
class MeshOptions:
    """How the mesh is made (module docstring): octree ``depth``, ``trim`` quantile of the density in
    [0, 1), at most ``triangles`` faces (0: as Poisson makes them), ``views`` (0-based view indices,
    None: all), at most ``max_points`` points into Poisson; ``normals``: "predicted" (the model's) or
    "estimated" (fitted to each point's neighbours, ``estimated_normals``: the usual choice without
    a normal-predicting model, kept for comparison)."""

    depth: int = 9
    trim: float = 0.1
    triangles: int = 0
    views: tuple | None = None
    max_points: int = MAX_POINTS
    normals: str = "predicted"

    def check(self, num_views: int) -> None:
        """MeshError naming the first bad option, the library missing, or fewer than 2 views: the
        points of one view see one side of the scene only, so Poisson would close it with an
        invented back (that view's surface is its depth map, ``depth/`` or the add-on's depth mesh)."""
        def whole(value, low, high=None):
            return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and value >= low \
                and (high is None or value <= high)

        if not whole(self.depth, *DEPTH_RANGE):
            raise MeshError(f"mesh depth must be a whole number from {DEPTH_RANGE[0]} to {DEPTH_RANGE[1]}, "
                            f"got {self.depth!r}")
        if isinstance(self.trim, bool) or not isinstance(self.trim, (int, float)) or not 0 <= self.trim < 1:
            raise MeshError(f"mesh trim must be a quantile in [0, 1), got {self.trim!r}")
        if not whole(self.triangles, 0):
            raise MeshError(f"mesh triangles must be a whole number >= 0 (0: no decimation), got {self.triangles!r}")
        if self.normals not in NORMAL_SOURCES:
            raise MeshError(f"mesh normals must be one of {', '.join(NORMAL_SOURCES)}, got {self.normals!r}")
        if not whole(self.max_points, MIN_POINTS):
            raise MeshError(f"mesh max_points must be a whole number >= {MIN_POINTS}, got {self.max_points!r}")
        views = range(num_views) if self.views is None else self.views
        bad = [v for v in views if not whole(v, 0, num_views - 1)]
        if bad:
            raise MeshError(f"mesh views {bad} are not view indices of this input (0 to {num_views - 1})")
        if len(set(views)) < 2:
            raise MeshError(f"a mesh needs 2 or more views, got {len(set(views))}: the points of one view see one "
                            "side of the scene only, so Poisson would close it with an invented back (that view's "
                            "surface is its depth map)")
        if importlib.util.find_spec("pymeshlab") is None:
            raise MeshError(f"a mesh needs PyMeshLab in the engine's Python: pip install {LIBRARY}")


def reconstruction_mesh(recon: Reconstruction, options: MeshOptions, progress=None) -> tuple[SurfaceMesh, dict]:
    """The mesh of ``recon`` (module docstring) and how it was made (``result.json`` ``mesh``):
    the options, the points used, the voxel of step 2 (0: none), the vertices trimmed, the counts."""
    report = progress or (lambda stage, fraction: None)
    options.check(len(recon.names))
    report("meshing", 0.0)
    views = sorted(set(range(len(recon.names)) if options.views is None else options.views))
    mask = np.zeros_like(recon.mask)
    mask[views] = recon.mask[views]
    points, colors, normals = recon.points[mask], recon.images[mask], recon.normals_world[mask]
    centres = recon.c2w[np.nonzero(mask)[0], :3, 3]
    usable = np.isfinite(points).all(1) & np.isfinite(normals).all(1) & (np.linalg.norm(normals, axis=1) > 0.5)
    points, colors, normals, centres = points[usable], colors[usable], normals[usable], centres[usable]
    if len(points) < MIN_POINTS:
        raise MeshError(f"only {len(points)} kept points with normals in views {views}: too few for a surface "
                        "(loosen the filters or add views)")
    if options.normals == "estimated":
        normals = estimated_normals(points, centres)
    facing = float(np.mean(np.einsum("ij,ij->i", normals, centres - points) > 0))
    if facing < 0.5:
        raise MeshError(f"the predicted normals face away from their cameras on {100 * (1 - facing):.0f} % of the "
                        "points: Poisson would turn the surface inside out (the model's normals are inverted)")
    points, normals, colors, voxel = voxel_average(points, normals, colors, options.max_points)
    report("meshing", 0.1)
    mesh, trimmed = poisson_mesh(points, normals, colors, options.depth, options.trim, options.triangles)
    report("meshing", 1.0)
    info = {"options": {**asdict(options), "views": views}, "points": int(usable.sum()), "points_used": len(points),
            "voxel_size": voxel, "normals_facing_camera": facing, "trimmed_vertices": trimmed,
            "vertices": len(mesh.vertices), "faces": len(mesh.faces)}
    return mesh, info


def estimated_normals(points, centres, neighbours: int = ESTIMATE_NEIGHBOURS) -> np.ndarray:
    """Unit normals [N, 3] of ``points`` [N, 3] fitted to their ``neighbours`` nearest points
    (MeshLab's plane fit), each turned towards the camera centre [N, 3] that saw its point: the
    orientation the predicted normals carry."""
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(points, np.float64)))
    meshes.compute_normal_for_point_clouds(k=neighbours, smoothiter=0, flipflag=False)
    normals = meshes.current_mesh().vertex_normal_matrix()
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    away = np.einsum("ij,ij->i", normals, np.asarray(centres) - points) < 0
    normals[away] *= -1
    return normals


def depth_grid_quads(mask, depth, edge_threshold: float = DEPTH_EDGE_THRESHOLD) -> np.ndarray:
    """[H-1, W-1] bool: the quads of one view's depth mesh (the add-on's depth meshes and
    ``depth_meshes``). A quad joins pixels (r, c), (r+1, c), (r+1, c+1), (r, c+1) when all four are
    kept (``mask`` [H, W]) with z-depth > 0 (``depth`` [H, W]) and their relative depth range
    ``(max - min) / min`` is at most ``edge_threshold``."""
    valid = np.asarray(mask, bool) & (np.asarray(depth) > 0)
    corners = (np.s_[:-1, :-1], np.s_[1:, :-1], np.s_[1:, 1:], np.s_[:-1, 1:])  # tl, bl, br, tr
    d = np.stack([depth[c] for c in corners])
    quads = np.logical_and.reduce([valid[c] for c in corners])
    return quads & (d.max(0) - d.min(0) <= edge_threshold * d.min(0))


def depth_meshes(recon: Reconstruction, views=None) -> SurfaceMesh:
    """The depth meshes of ``views`` (None: all) as one mesh: two triangles per quad of
    ``depth_grid_quads`` on each view's kept pixels, vertices at ``recon.points`` (a vertex per
    pixel, unused ones kept), coloured by the pixels; faces counter-clockwise seen from the camera."""
    vertices, faces, colors, offset = [], [], [], 0
    for i in range(len(recon.names)) if views is None else views:
        h, w = recon.mask[i].shape
        r, c = np.nonzero(depth_grid_quads(recon.mask[i], recon.depth[i]))
        tl, bl, br, tr = (rr * w + cc + offset for rr, cc in ((r, c), (r + 1, c), (r + 1, c + 1), (r, c + 1)))
        # image x right, y down, camera looking along +z: tl -> bl -> br turns counter-clockwise seen from it
        faces.append(np.concatenate([np.stack([tl, bl, br], 1), np.stack([tl, br, tr], 1)]))
        vertices.append(recon.points[i].reshape(-1, 3))
        colors.append(recon.images[i].reshape(-1, 3))
        offset += h * w
    return SurfaceMesh(np.concatenate(vertices).astype(np.float32), np.concatenate(faces).astype(np.int32),
                       np.concatenate(colors))


def voxel_average(points, normals, colors, max_points: int):
    """(points, normals, colors, voxel): unchanged with voxel 0 when at most ``max_points``; else the
    mean of each occupied cube of the smallest voxel (grown from an estimate by the square root of the
    excess, as for a surface) that leaves at most ``max_points``: positions and colours averaged,
    normals averaged and renormalised (cells whose normals cancel are dropped)."""
    points = np.asarray(points, np.float64)
    if len(points) <= max_points:
        return points, np.asarray(normals, np.float64), np.asarray(colors), 0.0
    low = points.min(0)
    extent = float((points.max(0) - low).max())
    voxel = extent / np.sqrt(max_points)
    for _ in range(50):
        cells = np.floor((points - low) / voxel).astype(np.int64)  # at most sqrt(max_points) + 1 a side
        side = int(cells.max()) + 1
        _, inverse, counts = np.unique((cells[:, 0] * side + cells[:, 1]) * side + cells[:, 2], return_inverse=True,
                                       return_counts=True)
        if len(counts) <= max_points:
            break
        voxel *= max(1.05, float(np.sqrt(len(counts) / max_points)))

    def mean(values):
        return np.stack([np.bincount(inverse, values[:, k], len(counts)) for k in range(values.shape[1])], 1) \
            / counts[:, None]

    normal = mean(np.asarray(normals, np.float64))
    length = np.linalg.norm(normal, axis=1)
    keep = length > 1e-3
    rgb = np.round(mean(np.asarray(colors, np.float64))).astype(np.uint8)
    return mean(points)[keep], normal[keep] / length[keep, None], rgb[keep], voxel


def poisson_mesh(points, normals, colors, depth: int, trim: float, triangles: int = 0) -> tuple[SurfaceMesh, int]:
    """(mesh, vertices trimmed): screened Poisson of oriented points [N, 3] with unit ``normals``
    [N, 3] (outwards) and ``colors`` [N, 3] uint8 at octree ``depth``, the vertices below the
    ``trim`` quantile of the sampling density removed with their faces, decimated to at most
    ``triangles`` faces when given (steps 3-5 of the module docstring), on ``POISSON_THREADS``."""
    import pymeshlab

    rgba = np.concatenate([np.asarray(colors, np.float64) / 255.0, np.ones((len(colors), 1))], axis=1)
    meshes = pymeshlab.MeshSet()
    try:
        meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(points, np.float64),
                                       v_normals_matrix=np.asarray(normals, np.float64), v_color_matrix=rgba))
        meshes.generate_surface_reconstruction_screened_poisson(depth=depth, preclean=False, threads=POISSON_THREADS)
        surface = meshes.current_mesh()
        vertices, faces = surface.vertex_matrix(), surface.face_matrix()
        rgb, density = surface.vertex_color_matrix()[:, :3], surface.vertex_scalar_array()
        keep = density >= np.quantile(density, trim) if trim > 0 else np.ones(len(vertices), bool)
        faces = faces[keep[faces].all(1)]
        used = np.zeros(len(vertices), bool)
        used[faces] = True
        index = np.cumsum(used) - 1
        vertices, faces, rgb = vertices[used], index[faces], rgb[used]
        if triangles and len(faces) > triangles:
            meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces,
                                           v_color_matrix=np.concatenate([rgb, np.ones((len(rgb), 1))], 1)))
            meshes.meshing_decimation_quadric_edge_collapse(targetfacenum=int(triangles), preservenormal=True,
                                                            preserveboundary=True, optimalplacement=True)
            meshes.meshing_remove_unreferenced_vertices()
            decimated = meshes.current_mesh()
            vertices, faces, rgb = decimated.vertex_matrix(), decimated.face_matrix(), \
                decimated.vertex_color_matrix()[:, :3]
    except pymeshlab.PyMeshLabException as e:
        raise MeshError(f"Poisson surface reconstruction failed: {e}") from None
    mesh = SurfaceMesh(vertices.astype(np.float32), faces.astype(np.int32),
                       np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    return mesh, int((~used).sum())
