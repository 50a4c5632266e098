"""Exporting a reconstruction as the scene holds it now (world = root matrix @ result frame):
Gaussians as a 3DGS PLY, the view cameras as cameras.json, or a COLMAP model of cameras and points."""

from pathlib import Path

import numpy as np

from .. import scene_model
from ..core import exporters
from .gaussians import export_gaussian_ply

FORMATS = ("PLY", "CAMERAS", "COLMAP")


def export_reconstruction(root, out: Path, fmt: str) -> None:
    """Write ``root``'s reconstruction into ``out`` in ``fmt`` (one of FORMATS); ValueError naming what it lacks."""
    out.mkdir(parents=True, exist_ok=True)
    if fmt == "PLY":
        export_gaussian_ply(scene_model.first_with_role(root, "gaussians", "Gaussians to export"), out / "gaussians.ply")
        return
    views = scene_model.view_cameras(root)
    if not views:
        raise ValueError(f"{root.name} has no view cameras to export")
    world = np.array(root.matrix_world)
    names = [v["wm_view_name"] for v in views]
    sizes = [(int(v["wm_width"]), int(v["wm_height"])) for v in views]
    Ks = np.array([np.reshape(v["wm_K"], (3, 3)) for v in views])
    c2w = np.array([world @ np.reshape(v["wm_c2w_cv"], (4, 4)) for v in views])
    c2w[:, :3, :3] /= np.cbrt(abs(np.linalg.det(world[:3, :3])))  # poses stay rigid; the root's scale moves the centres only
    if fmt == "CAMERAS":
        exporters.write_cameras_json(out / "cameras.json", names, sizes, Ks, c2w, "blender_world")
        return
    points = scene_model.first_with_role(root, "points", "point cloud to export")
    xyz, rgb, view = _point_cloud(points, world @ np.array(points.matrix_basis))
    keep, tracks = exporters.colmap.projected_tracks(xyz, view, sizes, Ks, c2w)
    exporters.write_colmap(out / "colmap" / "sparse" / "0", names, sizes, Ks, c2w, xyz[keep], rgb[keep], tracks)


def _point_cloud(obj, matrix):
    """(world positions [N, 3] under ``matrix``, sRGB uint8 colours [N, 3], source views [N]) of a points object."""
    attributes = obj.data.attributes
    n = len(obj.data.vertices)
    xyz, colour, view = np.empty(n * 3, np.float32), np.empty(n * 4, np.float32), np.empty(n, np.int32)
    attributes["position"].data.foreach_get("vector", xyz)
    attributes["wm_color"].data.foreach_get("color_srgb", colour)
    attributes["wm_view"].data.foreach_get("value", view)
    rgb = np.round(np.clip(colour.reshape(-1, 4)[:, :3], 0, 1) * 255).astype(np.uint8)
    return xyz.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3], rgb, view
