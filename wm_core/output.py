"""Writing a Reconstruction as a result folder: the exchange files plus every export format.

Folder layout (``formats`` picks the optional parts; ``result.npz``/``result.json`` are always written):

| file | content |
| --- | --- |
| ``result.npz``, ``result.json`` | every array; schema, conventions, frame, alignment, file list |
| ``points.ply`` | kept points: x y z, red green blue (uint8), confidence, nx ny nz (world normals) |
| ``gaussians.ply`` | standard 3DGS layout (opacity as a logit, log scales, rot = w x y z) |
| ``cameras.json`` | schema 1: per image name, width, height, K (original pixels), c2w (OpenCV) |
| ``colmap/sparse/0/*.bin`` + ``colmap/images/`` | COLMAP model (PINHOLE per image, at most ``colmap_points`` points) and its images |
| ``colmap/sparse/0/*.txt`` | ``colmap-text`` only (not a default): the same model as COLMAP text files |
| ``depth/<stem>.npy``, ``depth/<stem>.png`` | z-depth float32, and 16-bit PNG (metres per unit in result.json) |
| ``normals/<stem>.png`` | camera-frame normals as (n + 1) / 2 * 255 |
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .exporters import write_cameras_json, write_colmap, write_gaussians_ply, write_points_ply
from .formats import colmap_image_names, output_stems
from .imageio import write_depth_png16, write_normals_png
from .reconstruction import Reconstruction

FORMATS = ("points", "gaussians", "cameras", "colmap", "colmap-text", "depth", "normals")
DEFAULT_FORMATS = tuple(f for f in FORMATS if f != "colmap-text")  # COLMAP text only when asked
COLMAP_POINTS = 300_000  # default point budget of the COLMAP model (what 3DGS trainers start from)


def write_outputs(recon: Reconstruction, directory: Path, formats=DEFAULT_FORMATS, original_images=None,
                  colmap_points=COLMAP_POINTS) -> dict:
    """Write the chosen ``formats`` and the result files into ``directory``; returns {kind: relative path(s)}.

    ``original_images``: the input images as displayed (float32 RGB, original size) for COLMAP.
    ``colmap-text`` writes the COLMAP model with its text files too (it implies ``colmap``).
    ``colmap_points``: at most this many points in the COLMAP model, a seeded uniformly random subset
    (0 = all; point3D_id = row in points.ply + 1 either way); points.ply keeps every point.
    """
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
        write_cameras_json(directory / "cameras.json", recon.names, sizes, recon.K, recon.c2w, recon.frame)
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
                     (view, x, y), max_points=colmap_points, text="colmap-text" in formats)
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
    recon.save(directory, extra_files=files)
    return files
