"""Importing a reconstruction into the scene, all or nothing.

Layout: a collection "WorldMirror <name>" holding a root empty "<name>" that parents everything:
the point cloud, the Gaussians, a "Cameras" child collection (one camera per view, plus an animated
shot camera for sequences) and a "Depth" child collection (one mesh per view). Objects carry the
result's own frame; the root maps it into the scene:

* frame "prior" with priors taken from Blender cameras: the result already is in the scene's world
  (c2w_cv = c2w_blender · diag(1, −1, −1, 1)), so the root is the identity;
* otherwise (the first camera's OpenCV frame, or another prior world): the root turns OpenCV axes
  into Blender's (x, y, z) -> (x, z, −y): upright, Z up, looking along +Y, times a user scale.

The root and every object and collection made for it carry the same ``RECONSTRUCTION_ID``, so a
reconstruction's parts are found however the user renames or moves them. A result folder that does
not hold what ``reconstruction.Reconstruction`` describes raises ResultError naming the folder,
before anything is built.
"""

from __future__ import annotations

import contextlib
import json
import traceback
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from ..core import formats, reconstruction
from .cameras import create_shot_camera, create_view_camera
from .depth_meshes import create_depth_mesh
from .gaussians import create_gaussians
from .points import create_point_cloud

OPENCV_TO_BLENDER_WORLD = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
ROOT_TAG = "wm_reconstruction"
RECONSTRUCTION_ID = "wm_reconstruction_id"  # on the root and on every object and collection made for it
_ID_COLLECTIONS = ("objects", "meshes", "pointclouds", "cameras", "materials", "node_groups", "images", "movieclips",
                   "actions", "collections")


# Array shapes of a result (reconstruction.Reconstruction): S views, H x W processed pixels, N Gaussians.
_LAYOUT = {"original_sizes": ("S", 2), "transforms": ("S", 4), "crop_boxes": ("S", 4), "c2w": ("S", 4, 4),
           "K": ("S", 3, 3), "K_processed": ("S", 3, 3), "images": ("S", "H", "W", 3), "depth": ("S", "H", "W"),
           "depth_conf": ("S", "H", "W"), "points": ("S", "H", "W", 3), "points_conf": ("S", "H", "W"),
           "normals_cam": ("S", "H", "W", 3), "normals_world": ("S", "H", "W", 3), "normals_conf": ("S", "H", "W"),
           "mask": ("S", "H", "W"), "gaussian_means": ("N", 3), "gaussian_scales": ("N", 3),
           "gaussian_quats": ("N", 4), "gaussian_opacities": ("N",), "gaussian_sh_dc": ("N", 3)}
_PER_VIEW = ("original_sizes", "transforms", "c2w", "K")  # must be finite: cameras and texture mapping


class ResultError(ValueError):
    """A result folder that cannot be imported, with the reason (one line, naming the folder)."""


@dataclass
class ImportOptions:
    points: bool = True
    gaussians: bool = True
    cameras: bool = True
    shot_camera: bool = True
    depth_meshes: bool = True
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


def load_result(result_dir: Path):
    """The reconstruction in ``result_dir``, every array checked against ``_LAYOUT``; ResultError otherwise."""
    try:
        recon = reconstruction.Reconstruction.load(result_dir)
    except (OSError, ValueError, KeyError, TypeError, AttributeError, EOFError, zipfile.BadZipFile) as e:
        raise ResultError(f"{result_dir}: not a readable WorldMirror result ({type(e).__name__}: {e})") from e
    names = recon.names
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ResultError(f"{result_dir / 'result.json'}: names must be a non-empty list of image names")
    sizes = {"S": len(names)}
    for field, shape in _LAYOUT.items():
        array = getattr(recon, field)
        dtype = {"mask": "bool", "images": "uint8"}.get(field)
        if array.ndim != len(shape) or (array.dtype.name != dtype if dtype else array.dtype.kind not in "iuf"):
            raise ResultError(f"{result_dir / 'result.npz'}: {field} must be a {dtype or 'numeric'} array of "
                              f"{len(shape)} dimensions, got {array.dtype} {list(array.shape)}")
        for dim, size in zip(shape, array.shape):
            if size != (sizes.setdefault(dim, size) if isinstance(dim, str) else dim):
                raise ResultError(f"{result_dir / 'result.npz'}: {field} has shape {list(array.shape)}, expected "
                                  f"{[sizes.get(d, d) for d in shape]} ({len(names)} views in result.json)")
    for field in _PER_VIEW:
        if not np.isfinite(getattr(recon, field)).all():
            raise ResultError(f"{result_dir / 'result.npz'}: {field} has NaN or Inf values")
    sources = recon.info.get("sources")
    if sources is not None and (not isinstance(sources, list) or len(sources) != len(names)
                                or not all(x is None or isinstance(x, str) for x in sources)):
        raise ResultError(f"{result_dir / 'result.json'}: sources must list one path (or null) per name")
    return recon


def import_reconstruction(context, result_dir: Path, name: str, options: ImportOptions = ImportOptions()):
    """Build the reconstruction in ``result_dir`` (result.npz/json) into ``context.scene``, all or
    nothing; returns the root. Any failure is a ResultError naming the folder."""
    try:
        return _build(context, load_result(result_dir), name, options)
    except ResultError:
        raise
    except Exception as e:  # a value the checks let through or a bug: one line for the user, the trace in the console
        traceback.print_exc()
        raise ResultError(f"{result_dir}: could not import the result ({type(e).__name__}: {e})") from e


def _build(context, recon, name: str, options: ImportOptions):
    sources = recon.info.get("sources") or [None] * len(recon.names)
    key = uuid.uuid4().hex
    with all_or_nothing():
        collection = _new_collection(f"WorldMirror {name}", context.scene.collection, key)
        root = bpy.data.objects.new(name, None)
        root[RECONSTRUCTION_ID] = key
        root.empty_display_type = "ARROWS"
        collection.objects.link(root)
        to_scene = np.eye(4) if (options.in_scene_frame and recon.frame == "prior") else OPENCV_TO_BLENDER_WORLD
        root.matrix_world = Matrix((to_scene @ np.diag([options.scale] * 3 + [1.0])).tolist())
        root[ROOT_TAG] = json.dumps({"frame": recon.frame, "names": recon.names, "alignment": recon.info.get("alignment"),
                                     "priors_used": recon.info.get("priors_used"), "model": recon.info.get("options", {}).get("model"),
                                     "dtype": recon.info.get("options", {}).get("dtype"),
                                     "num_gaussians": int(len(recon.gaussian_means))},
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
    return root
