"""``reconstruct --mesh`` end to end: the bundled demo model on examples/images writes a vertex-coloured
mesh.ply on the result's points; one view and inverted normals are refused with nothing written."""

import json
import subprocess
import sys

import numpy as np
import plyfile

from paths import EXAMPLES, REPO
from wm_core.reconstruction import Reconstruction


def reconstruct(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "wm_core", "reconstruct", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=timeout)


def nearest(queries, points, chunk=256):
    """(distance, index) of each query's [Q, 3] nearest point [N, 3] (brute force, in chunks)."""
    d2 = [((q[:, None] - points[None]) ** 2).sum(-1) for q in np.array_split(queries, max(1, len(queries) // chunk))]
    index = np.concatenate([d.argmin(1) for d in d2])
    return np.sqrt(((queries - points[index]) ** 2).sum(-1)), index


def test_mesh_ply_is_coloured_and_lies_on_the_results_points(tmp_path):
    out = tmp_path / "out"
    run = reconstruct(EXAMPLES, "--out", out, "--formats", "points", "--no-gaussians", "--mesh", "--mesh-depth", "7",
                      "--mesh-max-points", "20000")
    assert run.returncode == 0, run.stderr
    ply = plyfile.PlyData.read(out / "mesh.ply")  # an independent reader
    vertex, faces = ply["vertex"], np.stack(ply["face"]["vertex_indices"])
    vertices = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1)
    colours = np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1).astype(int)
    assert len(vertices) > 1000 and faces.shape[1] == 3 and faces.max() < len(vertices)
    assert (out / "mesh.glb").stat().st_size > 0

    recon = Reconstruction.load(out)
    xyz, rgb, *_ = recon.masked_points()
    info = json.loads((out / "result.json").read_text())
    assert info["files"]["mesh"] == "mesh.ply" and info["mesh"]["points"] == len(xyz)
    assert info["mesh"]["points_used"] <= 20000 < len(xyz) and info["mesh"]["vertices"] == len(vertices)
    rng = np.random.default_rng(0)
    points = xyz[rng.choice(len(xyz), 20000, replace=False)]
    pick = rng.choice(len(vertices), 2000, replace=False)
    sample = vertices[pick]
    cell = 1.1 * (xyz.max(0) - xyz.min(0)).max() / 2 ** 7  # the finest octree cell at depth 7 (0.0225 here)
    # In the result's frame: the mesh lies on the points and covers them (the trim removed the closure).
    # Measured: vertex to point 0.9 / 2.8 cells (median / 90 %), point to vertex 0.6 / 1.0.
    distance, _ = nearest(sample, points)
    assert np.median(distance) < 1.5 * cell and np.percentile(distance, 90) < 4 * cell
    assert np.median(nearest(points[:2000], vertices)[0]) < cell
    # Coloured from the images: each channel follows the nearest kept pixel's (measured r = 0.67-0.71;
    # the examples' colours vary little, 15-23 levels, and Poisson blends over a cell).
    _, index = nearest(vertices[pick[:1000]], xyz, chunk=32)
    for channel in range(3):
        assert np.corrcoef(colours[pick[:1000], channel], rgb[index, channel])[0, 1] > 0.5, channel


def test_one_view_is_refused_before_the_model_with_nothing_written(tmp_path):
    run = reconstruct(EXAMPLES / "view_00.png", "--out", tmp_path / "out", "--mesh")
    assert run.returncode == 1 and "a mesh needs 2 or more views, got 1" in run.stderr, run.stderr
    assert "meshing" not in run.stderr and "encoding" not in run.stderr  # refused in the preflight
    assert list(tmp_path.iterdir()) == []


def test_inverted_normals_are_refused_with_nothing_written(tmp_path, tiny_model_dir):
    """The tiny golden model (random weights) predicts every normal facing away from its camera."""
    run = reconstruct(EXAMPLES, "--out", tmp_path / "out", "--model", tiny_model_dir, "--size", "140", "--mesh",
                      "--no-gaussians")
    assert run.returncode == 1 and "normals face away from their cameras" in run.stderr, run.stderr
    assert list(tmp_path.iterdir()) == []
