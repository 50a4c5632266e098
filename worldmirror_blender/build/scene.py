"""Importing a reconstruction into the scene, all or nothing.

Layout: a collection "WorldMirror <name>" holding a root empty "<name>" that parents everything:
the point cloud, the Gaussians, a "Cameras" child collection (one camera per view, plus an animated
shot camera for sequences), a "Depth" child collection (one mesh per view) and, when the result has
one, the Poisson surface "<name> Mesh" (``mesh.ply``, build/surface_mesh.py). Objects carry the
result's own frame; the root maps it into the scene:

* frame "prior" with priors taken from Blender cameras: the result already is in the scene's world
  (c2w_cv = c2w_blender · diag(1, −1, −1, 1)), so the root is the identity;
* otherwise (the first camera's OpenCV frame, or another prior world): the root turns OpenCV axes
  into Blender's (x, y, z) -> (x, z, −y): upright, Z up, looking along +Y, times a user scale.

Every object has its role (``contract.ROLE``: "root", "points", "gaussians", "view_camera",
"shot_camera", "depth", "mesh"); the root also holds the result's metadata as JSON (``ROOT_TAG``; with the
camera solve its ``solve`` section, or its error; with a Gaussian refinement its
``gaussian_refinement`` report). The root
and every object and collection made for it carry the same ``RECONSTRUCTION_ID``, so a
reconstruction's parts are found however the user renames or moves them (scene_model.py). A result folder that does
not hold what ``reconstruction.Reconstruction`` describes raises ResultError naming the folder
(``Reconstruction.load`` checks it) before anything is built.
"""

from __future__ import annotations

import contextlib
import json
import traceback
import uuid
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from ..core import formats, reconstruction
from .cameras import create_shot_camera, create_view_camera
from .depth_meshes import create_depth_mesh
from .gaussians import create_gaussians
from .points import create_point_cloud, new_object
from .surface_mesh import create_surface_mesh

OPENCV_TO_BLENDER_WORLD = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
ROOT_TAG = "wm_reconstruction"  # the root's metadata (JSON)
RECONSTRUCTION_ID = "wm_reconstruction_id"  # on the root and on every object and collection made for it
_ID_COLLECTIONS = ("objects", "meshes", "pointclouds", "cameras", "materials", "node_groups", "images", "movieclips",
                   "actions", "collections")


@dataclass
class ImportOptions:
    points: bool = True
    gaussians: bool = True
    cameras: bool = True
    shot_camera: bool = True
    depth_meshes: bool = True
    mesh: bool = True  # the result's Poisson surface, when it has one
    scale: float = 1.0
    in_scene_frame: bool = False  # poses came from this scene's cameras: the result is in its world
    frames: list | None = None  # scene frame per view, for the shot camera of a sequence
    clip_path: str | None = None  # the movie/sequence behind the shot camera's background


@contextlib.contextmanager
def all_or_nothing():
    """Remove every datablock created inside the block if it raises (the scene is left as before)."""
    before = {name: {id(x) for x in getattr(bpy.data, name)} for name in _ID_COLLECTIONS}
    try:
        yield
    except BaseException:
        for name in _ID_COLLECTIONS:  # objects first, so their data loses its users
            data = getattr(bpy.data, name)
            for block in [x for x in data if id(x) not in before[name]]:
                data.remove(block)
        raise


def _parent(obj, root):
    """Parent a built object (already in its collection) to the root, keeping its matrix as local,
    and give it the root's id."""
    obj[RECONSTRUCTION_ID] = root[RECONSTRUCTION_ID]
    basis = obj.matrix_basis.copy()
    obj.parent = root
    obj.matrix_parent_inverse = Matrix.Identity(4)
    obj.matrix_basis = basis
    return obj


def _new_collection(name: str, parent, key: str):
    collection = bpy.data.collections.new(name)
    collection[RECONSTRUCTION_ID] = key
    parent.children.link(collection)
    return collection


def _source_image(path: str | None) -> str | None:
    return path if path and Path(path).is_file() and Path(path).suffix.lower() in formats.IMAGE_SUFFIXES else None


def import_reconstruction(context, result_dir: Path, name: str, options: ImportOptions = ImportOptions()):
    """Build the reconstruction in ``result_dir`` (result.npz/json) into ``context.scene``, all or
    nothing; returns the root. Any failure is a ResultError naming the folder."""
    try:
        return _build(context, reconstruction.Reconstruction.load(result_dir), name, options)
    except reconstruction.ResultError:
        raise
    except Exception as e:  # a value the checks let through or a bug: one line for the user, the trace in the console
        traceback.print_exc()
        raise reconstruction.ResultError(f"{result_dir}: could not import the result ({type(e).__name__}: {e})") from e


def _build(context, recon, name: str, options: ImportOptions):
    sources = recon.info.get("sources") or [None] * len(recon.names)
    key = uuid.uuid4().hex
    with all_or_nothing():
        collection = _new_collection(f"WorldMirror {name}", context.scene.collection, key)
        root = new_object(name, None, collection, "root")
        root[RECONSTRUCTION_ID] = key
        root.empty_display_type = "ARROWS"
        to_scene = np.eye(4) if (options.in_scene_frame and recon.frame == "prior") else OPENCV_TO_BLENDER_WORLD
        root.matrix_world = Matrix((to_scene @ np.diag([options.scale] * 3 + [1.0])).tolist())
        root[ROOT_TAG] = json.dumps({"frame": recon.frame, "names": recon.names, "alignment": recon.info.get("alignment"),
                                     "priors_used": recon.info.get("priors_used"), "model": recon.info.get("model"),
                                     "dtype": recon.info.get("options", {}).get("dtype"),
                                     "num_gaussians": int(len(recon.gaussian_means)),
                                     "solve": recon.info.get("solve"),
                                     "gaussian_refinement": recon.info.get("gaussian_refinement")},
                                    default=float)
        if options.points:
            xyz, rgb, conf, normals, index = recon.masked_points()
            _parent(create_point_cloud(f"{name} Points", xyz, rgb, conf, normals, index[:, 0], collection), root)
        if options.gaussians and len(recon.gaussian_means):
            _parent(create_gaussians(f"{name} Gaussians", recon.gaussian_means, recon.gaussian_scales,
                                     recon.gaussian_quats, recon.gaussian_opacities, recon.gaussian_sh_dc, collection), root)
        if options.cameras:
            cams = _new_collection(f"{name} Cameras", collection, key)
            for i, view in enumerate(recon.names):
                w, h = (int(v) for v in recon.original_sizes[i])
                cam = create_view_camera(f"{name} {view}", recon.K[i], recon.c2w[i], w, h, cams,
                                         image_path=_source_image(sources[i]))
                cam["wm_view_index"], cam["wm_view_name"] = i, view
                _parent(cam, root)
            if options.shot_camera and options.frames and len(options.frames) == len(recon.names) > 1:
                w, h = (int(v) for v in recon.original_sizes[0])
                shot = create_shot_camera(f"{name} Shot", recon.K, recon.c2w, options.frames, w, h, cams,
                                          clip_path=options.clip_path)
                _parent(shot, root)
        if options.depth_meshes:
            depth = _new_collection(f"{name} Depth", collection, key)
            for i, view in enumerate(recon.names):
                w, h = (int(v) for v in recon.original_sizes[i])
                mesh = create_depth_mesh(f"{name} Depth {view}", recon.points[i], recon.mask[i], recon.depth[i],
                                         recon.normals_world[i], recon.points_conf[i], _source_image(sources[i]), depth,
                                         image_transform=(*recon.transforms[i], w, h))
                _parent(mesh, root)
        if options.mesh and recon.mesh is not None:
            surface = recon.mesh
            _parent(create_surface_mesh(f"{name} Mesh", surface.vertices, surface.faces, surface.colors, collection),
                    root)
    return root
