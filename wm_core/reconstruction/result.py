"""The result of a reconstruction, as numpy arrays, and its result folder: the exchange files
``result.npz`` + ``result.json`` (read by the Blender add-on without torch or OpenCV) and every
export format (:func:`write_outputs`).

Conventions (also written into ``result.json``):

* camera frames OpenCV (x right, y down, z forward); ``c2w`` camera-to-world 4x4;
* pixels: pixel (i, j) covers [i, i+1] x [j, j+1], so a centred principal point is (W/2, H/2);
* K in pixels of the ORIGINAL image as displayed (after EXIF rotation) (``K``) and of the
  processed model input (``K_processed``); ``K_processed = A @ K`` with A from ``transforms``;
* dense maps are on the processed grid [S, H, W]; lengths in the result frame's units;
* Gaussians after the voxel merge: linear scales, quaternions (w, x, y, z), opacities in [0, 1],
  colour as SH DC coefficients (rgb = 0.5 + ``geometry.SH_C0`` * sh_dc);
* ``frame``: "first_camera" (no pose prior: the first predicted camera is exactly the identity, at
  the model's scale, or the depth prior's when given) or "prior" (the caller's world and scale).

Result folder (``formats`` picks the optional parts; ``result.npz``/``result.json`` are always written):

| file | content |
| --- | --- |
| ``result.npz``, ``result.json`` | every array; schema, conventions, frame, alignment, file list |
| ``points.ply`` | kept points: x y z, red green blue (uint8), confidence, nx ny nz (world normals) |
| ``gaussians.ply`` | standard 3DGS layout (opacity as a logit, log scales, rot = w x y z) |
| ``cameras.json`` | schema 1: per image name, width, height, K (original pixels), c2w (OpenCV) |
| ``colmap/sparse/0/*.bin`` + ``colmap/images/`` | COLMAP model (PINHOLE per image, OPENCV with a solved distortion; at most ``colmap_points`` points) and its images |
| ``colmap/sparse/0/*.txt`` | ``colmap-text`` only (not a default): the same model as COLMAP text files |
| ``depth/<stem>.npy``, ``depth/<stem>.png`` | z-depth float32, and 16-bit PNG (metres per unit in result.json) |
| ``normals/<stem>.png`` | camera-frame normals as (n + 1) / 2 * 255 |
| ``mesh.ply``, ``mesh.glb`` | with a mesh (``reconstruct(mesh=...)``, ``--mesh``): the Poisson surface, vertex-coloured (``mesh.py``); the glb in glTF's y-up axes |

The mesh is optional: a folder without ``mesh.ply`` (every folder written before it existed) loads
with ``mesh`` None; ``result.json`` ``mesh`` holds how it was made.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..contract import RESULT_SCHEMA
from ..exporters import (read_mesh_ply, write_cameras_json, write_colmap, write_gaussians_ply, write_mesh_glb,
                         write_mesh_ply, write_points_ply)
from ..formats import colmap_image_names, output_stems
from ..geometry import SH_C0

CONVENTIONS = {
    "camera": "OpenCV: x right, y down, z forward; c2w = camera-to-world",
    "pixels": "pixel (i, j) covers [i, i+1] x [j, j+1]; centred principal point = (W/2, H/2)",
    "K": "K in original-image pixels (as displayed, after EXIF rotation); K_processed = A @ K",
    "quaternions": "w, x, y, z",
    "gaussians": f"scales linear; opacities in [0, 1]; rgb = 0.5 + {SH_C0} * sh_dc",
    "dense": "[S, H, W] on the processed grid; normals_cam in each camera's frame, normals_world in the result frame",
}


# Array shapes of a result: S views, H x W processed pixels, N Gaussians (see Reconstruction).
LAYOUT = {"original_sizes": ("S", 2), "transforms": ("S", 4), "crop_boxes": ("S", 4), "c2w": ("S", 4, 4),
          "K": ("S", 3, 3), "K_processed": ("S", 3, 3), "images": ("S", "H", "W", 3), "depth": ("S", "H", "W"),
          "depth_conf": ("S", "H", "W"), "points": ("S", "H", "W", 3), "points_conf": ("S", "H", "W"),
          "normals_cam": ("S", "H", "W", 3), "normals_world": ("S", "H", "W", 3), "normals_conf": ("S", "H", "W"),
          "mask": ("S", "H", "W"), "gaussian_means": ("N", 3), "gaussian_scales": ("N", 3),
          "gaussian_quats": ("N", 4), "gaussian_opacities": ("N",), "gaussian_sh_dc": ("N", 3)}
_DTYPES = {"mask": "bool", "images": "uint8"}  # the others: any number
_FINITE = ("original_sizes", "transforms", "c2w", "K")  # cameras and texture mapping


FORMATS = ("points", "gaussians", "cameras", "colmap", "colmap-text", "depth", "normals")
DEFAULT_FORMATS = tuple(f for f in FORMATS if f != "colmap-text")  # COLMAP text only when asked
COLMAP_POINTS = 300_000  # default point budget of the COLMAP model (what 3DGS trainers start from)


class ResultError(ValueError):
    """A result folder that does not hold what :class:`Reconstruction` describes (names the file)."""


@dataclass
class SurfaceMesh:
    """A vertex-coloured triangle mesh in the result frame and units: ``vertices`` [V, 3] float32,
    ``faces`` [F, 3] int32 vertex indices, counter-clockwise seen from outside (the side the
    surface normals point to), ``colors`` [V, 3] uint8 sRGB."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray


@dataclass
class Reconstruction:
    """Everything a reconstruction produced (see the module docstring for conventions).

    Per view (S views): ``names`` (image file names), ``original_sizes`` [S, 2] (width, height),
    ``transforms`` [S, 4] (sx, sy, tx, ty: ``x_processed = s * x_original + t``), ``crop_boxes``
    [S, 4] (x0, y0, x1, y1 in original pixels), ``c2w`` [S, 4, 4], ``K`` [S, 3, 3] and
    ``K_processed`` [S, 3, 3]; dense maps on the processed grid: ``images`` [S, H, W, 3] uint8 (the
    model input), ``depth``/``depth_conf`` [S, H, W], ``points``/``points_conf`` [S, H, W, 3]/[S, H, W]
    (world), ``normals_cam``/``normals_world`` [S, H, W, 3], ``normals_conf``, ``mask`` [S, H, W]
    (pixels kept by the filters: applied to points, meshes and Gaussians). Gaussians (N):
    ``gaussian_means`` [N, 3], ``gaussian_scales`` [N, 3], ``gaussian_quats`` [N, 4] (w, x, y, z),
    ``gaussian_opacities`` [N], ``gaussian_sh_dc`` [N, 3]. ``info``: frame, priors used, alignment,
    options. ``mesh``: the Poisson surface (:class:`SurfaceMesh`, ``mesh.ply`` of the folder) or None.
    """

    names: list
    original_sizes: np.ndarray
    transforms: np.ndarray
    crop_boxes: np.ndarray
    c2w: np.ndarray
    K: np.ndarray
    K_processed: np.ndarray
    images: np.ndarray
    depth: np.ndarray
    depth_conf: np.ndarray
    points: np.ndarray
    points_conf: np.ndarray
    normals_cam: np.ndarray
    normals_world: np.ndarray
    normals_conf: np.ndarray
    mask: np.ndarray
    gaussian_means: np.ndarray
    gaussian_scales: np.ndarray
    gaussian_quats: np.ndarray
    gaussian_opacities: np.ndarray
    gaussian_sh_dc: np.ndarray
    info: dict = field(default_factory=dict)
    mesh: SurfaceMesh | None = None

    @property
    def processed_size(self) -> tuple:
        """(W, H) of the model input."""
        return int(self.depth.shape[2]), int(self.depth.shape[1])

    @property
    def frame(self) -> str:
        return self.info.get("frame", "first_camera")

    @property
    def distortion(self) -> dict | None:
        """The solved lens distortion {k1, k2, p1, p2} (OpenCV's, on normalised coordinates; one lens for
        every view) when the camera solve ran with a distorting lens model, else None (pinhole)."""
        solve = self.info.get("solve") or {}
        if "distortion" not in solve or solve.get("lens", {}).get("model") == "SIMPLE_PINHOLE":
            return None
        return solve["distortion"]

    def masked_points(self):
        """Kept points of all views: (xyz [N, 3], rgb uint8 [N, 3], confidence [N], world normals [N, 3],
        (view index, row, column) [N, 3])."""
        m = self.mask
        index = np.argwhere(m)
        return self.points[m], self.images[m], self.points_conf[m], self.normals_world[m], index

    def save(self, directory: Path, extra_files: dict | None = None) -> None:
        """Write ``result.npz`` and ``result.json`` into ``directory`` (which must exist)."""
        directory = Path(directory)
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("names", "info", "mesh")}
        np.savez(directory / "result.npz", **arrays)
        meta = {
            "schema": RESULT_SCHEMA,
            "conventions": CONVENTIONS,
            "names": list(self.names),
            "processed_size": list(self.processed_size),
            "num_gaussians": int(len(self.gaussian_means)),
            "num_points": int(self.mask.sum()),
            **self.info,
            "files": dict(sorted((extra_files or {}).items())),
        }
        (directory / "result.json").write_text(json.dumps(meta, indent=1, default=_json_default))

    @classmethod
    def load(cls, directory: Path) -> "Reconstruction":
        """Read a result folder written by :meth:`save` (numpy only), every array checked against
        ``LAYOUT``, and its mesh when ``result.json`` lists one; ResultError naming the file otherwise
        (a tampered or truncated folder)."""
        directory = Path(directory)
        try:
            meta = json.loads((directory / "result.json").read_text())
            if not isinstance(meta, dict) or meta.get("schema") != RESULT_SCHEMA:
                raise ValueError(f"result schema {meta.get('schema') if isinstance(meta, dict) else meta!r}, "
                                 f"expected {RESULT_SCHEMA}")
            with np.load(directory / "result.npz", allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            info = {k: v for k, v in meta.items() if k not in ("schema", "conventions", "names", "processed_size",
                                                              "num_gaussians", "num_points")}
            recon = cls(names=meta["names"], info=info, **arrays)
            if isinstance(meta.get("files"), dict) and "mesh" in meta["files"]:
                recon.mesh = SurfaceMesh(*read_mesh_ply(directory / "mesh.ply"))
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
            raise ResultError(f"{directory}: not a readable WorldMirror result ({type(e).__name__}: {e})") from e
        recon._check(directory)
        return recon

    def _check(self, directory: Path) -> None:
        names = self.names
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise ResultError(f"{directory / 'result.json'}: names must be a non-empty list of image names")
        sizes = {"S": len(names)}
        for name, shape in LAYOUT.items():
            array = getattr(self, name)
            dtype = _DTYPES.get(name)
            if array.ndim != len(shape) or (array.dtype.name != dtype if dtype else array.dtype.kind not in "iuf"):
                raise ResultError(f"{directory / 'result.npz'}: {name} must be a {dtype or 'numeric'} array of "
                                  f"{len(shape)} dimensions, got {array.dtype} {list(array.shape)}")
            for dim, size in zip(shape, array.shape):
                if size != (sizes.setdefault(dim, size) if isinstance(dim, str) else dim):
                    raise ResultError(f"{directory / 'result.npz'}: {name} has shape {list(array.shape)}, expected "
                                      f"{[sizes.get(d, d) for d in shape]} ({len(names)} views in result.json)")
        for name in _FINITE:
            if not np.isfinite(getattr(self, name)).all():
                raise ResultError(f"{directory / 'result.npz'}: {name} has NaN or Inf values")
        sources = self.info.get("sources")
        if sources is not None and (not isinstance(sources, list) or len(sources) != len(names)
                                    or not all(x is None or isinstance(x, str) for x in sources)):
            raise ResultError(f"{directory / 'result.json'}: sources must list one path (or null) per name")


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_outputs(recon: Reconstruction, directory: Path, formats=DEFAULT_FORMATS, original_images=None,
                  colmap_points=COLMAP_POINTS) -> dict:
    """Write the chosen ``formats`` and the result files into ``directory``; returns {kind: relative path(s)}.

    ``original_images``: the input images as displayed (float32 RGB, original size) for COLMAP.
    ``colmap-text`` writes the COLMAP model with its text files too (it implies ``colmap``).
    ``colmap_points``: at most this many points in the COLMAP model, a seeded uniformly random subset
    (0 = all; point3D_id = row in points.ply + 1 either way); points.ply keeps every point.
    A reconstruction with a mesh writes ``mesh.ply`` and ``mesh.glb`` whatever ``formats`` say.
    """
    import cv2  # OpenCV only here: reading a result (the add-on) needs numpy alone

    from ..imageio import write_depth_png16, write_normals_png

    directory = Path(directory)
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown:
        raise ValueError(f"unknown output format(s) {unknown}; choose from {list(FORMATS)}")
    files: dict = {}
    xyz, rgb, conf, normals, index = recon.masked_points()
    sizes = [tuple(int(v) for v in s) for s in recon.original_sizes]
    if "points" in formats:
        write_points_ply(directory / "points.ply", xyz, rgb, conf, normals)
        files["points"] = "points.ply"
    if "gaussians" in formats and len(recon.gaussian_means):  # none when the Gaussian branch was skipped
        write_gaussians_ply(directory / "gaussians.ply", recon.gaussian_means, recon.gaussian_scales,
                            recon.gaussian_quats, recon.gaussian_opacities, recon.gaussian_sh_dc)
        files["gaussians"] = "gaussians.ply"
    if "cameras" in formats:
        write_cameras_json(directory / "cameras.json", recon.names, sizes, recon.K, recon.c2w, recon.frame,
                           recon.distortion)
        files["cameras"] = "cameras.json"
    stems = output_stems(recon.names)
    if "colmap" in formats or "colmap-text" in formats:
        if original_images is None:
            raise ValueError("the COLMAP export needs the original images")
        image_dir = directory / "colmap" / "images"
        image_dir.mkdir(parents=True, exist_ok=True)
        colmap_names = colmap_image_names(recon.names)
        for name, image in zip(colmap_names, original_images):
            bgr = np.round(np.clip(image, 0, 1)[..., ::-1] * 255).astype(np.uint8)
            if not cv2.imwrite(str(image_dir / name), bgr):
                raise OSError(f"{image_dir / name}: could not write the image")
        # Each point's observation: its pixel centre mapped to original-image pixels.
        view, row, col = index.T
        tf = recon.transforms[view]
        x = (col + 0.5 - tf[:, 2]) / tf[:, 0]
        y = (row + 0.5 - tf[:, 3]) / tf[:, 1]
        write_colmap(directory / "colmap" / "sparse" / "0", colmap_names, sizes, recon.K, recon.c2w, xyz, rgb,
                     (view, x, y), max_points=colmap_points, text="colmap-text" in formats, distortion=recon.distortion)
        files["colmap"] = "colmap"
    if "depth" in formats:
        (directory / "depth").mkdir(exist_ok=True)
        files["depth"], files["depth_png_scale"] = [], {}
        for stem, d in zip(stems, recon.depth):
            np.save(directory / "depth" / f"{stem}.npy", d.astype(np.float32))
            files["depth_png_scale"][f"depth/{stem}.png"] = write_depth_png16(directory / "depth" / f"{stem}.png", d)
            files["depth"] += [f"depth/{stem}.npy", f"depth/{stem}.png"]
    if "normals" in formats:
        (directory / "normals").mkdir(exist_ok=True)
        files["normals"] = []
        for stem, n in zip(stems, recon.normals_cam):
            write_normals_png(directory / "normals" / f"{stem}.png", n)
            files["normals"].append(f"normals/{stem}.png")
    if recon.mesh is not None:
        mesh = recon.mesh
        write_mesh_ply(directory / "mesh.ply", mesh.vertices, mesh.faces, mesh.colors)
        write_mesh_glb(directory / "mesh.glb", mesh.vertices, mesh.faces, mesh.colors)
        files["mesh"], files["mesh_glb"] = "mesh.ply", "mesh.glb"
    recon.save(directory, extra_files=files)
    return files
