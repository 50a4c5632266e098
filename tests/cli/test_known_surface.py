"""A known surface through the whole chain: ``tools/synth.py --known-surface`` renders one sphere and
one box on sky (Cycles, through bpy, in a process of its own), the views come back through the
evaluation's loader (``evaluate.load_scene``), the Reconstruction a perfect model would return
(``surfaces.ground_truth_reconstruction``: the true depth, normals and cameras) is meshed by the
project's screened Poisson (``reconstruction_mesh``), and the mesh is compared with the analytic
shape scene.json records (``surfaces.known_surface_distance``). World coordinates are the OpenCV
c2w poses' (synth's Blender world); distances are shares of the shape's scale: a sphere's radius,
a box's mean half-extent.

Measured (SEED 1 of the test split, VIEWS views at SIZE, SAMPLES samples; radius 0.68, half-extents
0.52-0.88; tolerances in brackets):
* the render is the record: a pixel has a depth exactly where its centre ray meets the analytic
  shape (0 and 0-1 pixels of 2 700-4 800 per view differ [0.2 % + 1]); the depth back-projects onto
  the analytic surface within mesh_error + 7.5e-6 x depth (sphere, mesh_error 4.9e-5) and 7e-6 x
  depth (box) [mesh_error + DEPTH_PRECISION x depth]; the true normals are the shape's: box median
  0.0, 99th percentile 0.04 degrees, sphere 0.35 and 1.9 (the Normal pass averages SAMPLES random
  positions within the 1.5-pixel filter on a curved surface) [median 1, 99th percentile 5]; every
  view holds the whole shape (no depth on the border) over 22-38 % of its pixels [10 %, synth's
  KNOWN_MIN_COVERAGE];
* Poisson at depth 8 without trim (the shape is closed and wholly seen: nothing was closed where no
  point was, and the default trim 0.1 would cut 10 % of the real surface away, leaving 89 % and 88 %
  of it within COMPLETE_WITHIN), distance from 50 000 mesh samples to the analytic surface, mean /
  95th percentile: sphere 0.0001 / 0.0002, box 0.0005 / 0.0013 (largest 0.015, its rounded edges)
  [0.002 / 0.005]; completeness over the 20 000 analytic surface points the views saw (all of
  them): within COMPLETE_WITHIN of one of 400 000 mesh samples, sphere 100 %, box 99.98 % [99 %],
  mean gap 0.0028 and 0.0041 (mostly the samples' own spacing) [0.01].
The module takes about 25 s on 2 shared cores (Poisson 4-6 s per shape).
"""

import json

import numpy as np
import pytest

from test_synth import synth
from wm_core.evaluation.evaluate import load_scene
from wm_core.evaluation.metrics import nearest_neighbors
from wm_core.evaluation.surfaces import (back_projected, ground_truth_reconstruction, known_surface_distance,
                                         known_surface_samples, sample_surface)
from wm_core.reconstruction.mesh import MeshOptions, reconstruction_mesh

VIEWS, SIZE, SAMPLES = 8, (128, 96), 2
DEPTH_PRECISION = 2e-5  # Cycles' float32 depth: back-projected points lie within this share of their depth
MIN_COVERAGE = 0.1  # the share of a view the shape covers at least (synth's KNOWN_MIN_COVERAGE)
ACCURACY_MEAN, ACCURACY_P95 = 0.002, 0.005  # mesh samples to the analytic surface, shares of the scale
COMPLETE_WITHIN, COMPLETE_SHARE, COMPLETE_MEAN = 0.02, 0.99, 0.01  # analytic points to the mesh, likewise


@pytest.fixture(scope="module", params=["sphere", "box"])
def known(request, tmp_path_factory):
    """(scene folder, its known_surface record, the shape's scale) of one rendered known surface."""
    scene = synth(tmp_path_factory.mktemp(request.param), split="test", views=VIEWS, size=SIZE, samples=SAMPLES,
                  options=["--known-surface", request.param])
    record = json.loads((scene / "scene.json").read_text())
    assert record["kind"] == "known_surface" and record["trajectory"] == "ring" and record["views"] == VIEWS
    shape = record["known_surface"]
    assert shape["shape"] == request.param
    scale = shape["radius"] if shape["shape"] == "sphere" else float(np.mean(shape["half_extents"]))
    return scene, shape, scale


def analytic_depth(shape, K, c2w, height, width):
    """z-depth [H, W] at which each pixel centre's ray (OpenCV camera, centres at i + 0.5) first meets
    the analytic shape, 0 where it misses it."""
    v, u = np.mgrid[0:height, 0:width] + 0.5
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
    origin = c2w[:3, 3] - shape["centre"]  # rays of camera z = 1: the ray parameter is the z-depth
    if shape["shape"] == "sphere":  # |origin + t ray| = radius
        a, b = (rays ** 2).sum(-1), rays @ origin
        disc = b * b - a * (origin @ origin - shape["radius"] ** 2)
        return np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    rotation, half = np.asarray(shape["rotation"]), np.asarray(shape["half_extents"])
    local_rays, local_origin = rays @ rotation, origin @ rotation  # box axes
    with np.errstate(divide="ignore", invalid="ignore"):
        low, high = (-half - local_origin) / local_rays, (half - local_origin) / local_rays
    near, far = np.minimum(low, high).max(-1), np.maximum(low, high).min(-1)
    return np.where((near <= far) & (near > 0), near, 0.0)


def analytic_normals(shape, points):
    """Outward unit normals [N, 3] of the analytic shape at world points [N, 3] on it (a box's: of
    the face nearest to each point)."""
    offset = points - shape["centre"]
    if shape["shape"] == "sphere":
        return offset / np.linalg.norm(offset, axis=1, keepdims=True)
    rotation = np.asarray(shape["rotation"])
    local = offset @ rotation
    face = np.argmax(np.abs(local) - shape["half_extents"], axis=1)
    normals = np.zeros_like(local)
    normals[np.arange(len(local)), face] = np.sign(local[np.arange(len(local)), face])
    return normals @ rotation.T


def test_the_analytic_shape_samples_lie_on_it_and_distances_are_signed(known):
    """The record's analytic shape itself: its samples lie on it with outward normals, and a sample
    moved along its normal is that far outside (and at most that far inside)."""
    _, shape, scale = known
    points, normals = known_surface_samples(shape, 5000)
    exact = 1e-6 * scale  # a box's rotation is Blender's float32 matrix: orthonormal to about 1e-7
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    assert np.abs(known_surface_distance(shape, points)).max() < exact
    step = 0.01 * scale
    np.testing.assert_allclose(known_surface_distance(shape, points + step * normals), step, rtol=0, atol=exact)
    inside = known_surface_distance(shape, points - step * normals)
    assert np.all(inside < 0) and np.all(inside >= -step - exact)
    assert np.median(inside) == pytest.approx(-step, abs=exact)
    np.testing.assert_allclose(analytic_normals(shape, points), normals, atol=1e-6)


def test_the_render_is_the_recorded_shape(known):
    """Each view shows the whole shape, large, on sky; depth exactly where the analytic shape is, on
    its surface; normals the shape's."""
    scene, shape, scale = known
    gt = load_scene(scene, VIEWS)
    assert len(gt["depth"]) == VIEWS
    for depth, normal, K, c2w in zip(gt["depth"], gt["normals"], gt["K"], gt["c2w"]):
        height, width = depth.shape
        assert (width, height) == SIZE
        has_depth = depth > 0
        border = np.concatenate([has_depth[0], has_depth[-1], has_depth[:, 0], has_depth[:, -1]])
        assert has_depth.mean() >= MIN_COVERAGE and not border.any()  # the whole silhouette, large
        differ = has_depth != (analytic_depth(shape, K, c2w, height, width) > 0)
        assert differ.sum() <= 0.002 * has_depth.sum() + 1, (differ.sum(), has_depth.sum())
        points = back_projected(depth, K, c2w)[has_depth]
        excess = np.abs(known_surface_distance(shape, points)) - shape["mesh_error"]
        assert np.all(excess <= DEPTH_PRECISION * depth[has_depth]), (excess / depth[has_depth]).max()
        valid = np.linalg.norm(normal, axis=-1)[has_depth] > 0
        assert valid.mean() > 0.9
        cosine = np.einsum("ij,ij->i", normal[has_depth][valid] @ c2w[:3, :3].T,
                           analytic_normals(shape, points[valid]))
        angle = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
        assert np.median(angle) < 1 and np.percentile(angle, 99) < 5, (np.median(angle), np.percentile(angle, 99))


def test_the_poisson_mesh_of_the_true_views_is_the_shape(known):
    """The project's Poisson mesh of a perfect reconstruction of the views lies on the analytic
    shape and covers what the views saw, within the tolerances of the module docstring."""
    scene, shape, scale = known
    gt = load_scene(scene, VIEWS)
    recon = ground_truth_reconstruction(gt)
    np.testing.assert_array_equal(recon.mask, (np.stack(gt["depth"]) > 0) & np.any(np.stack(gt["normals"]) != 0, -1))
    mesh, info = reconstruction_mesh(recon, MeshOptions(depth=8, trim=0))
    points, _ = sample_surface(mesh.vertices, mesh.faces, 50_000)
    distance = np.abs(known_surface_distance(shape, points)) / scale
    assert distance.mean() < ACCURACY_MEAN and np.percentile(distance, 95) < ACCURACY_P95, \
        (distance.mean(), np.percentile(distance, 95), info["faces"])

    truth, truth_normals = known_surface_samples(shape, 20_000, seed=1)
    seen = np.zeros(len(truth), bool)  # a convex shape: a point is seen where it faces a camera that frames it
    for depth, K, c2w in zip(gt["depth"], gt["K"], gt["c2w"]):
        camera = (truth - c2w[:3, 3]) @ c2w[:3, :3]
        pixel = camera[:, :2] / camera[:, 2:] @ K[:2, :2].T + K[:2, 2]
        framed = (camera[:, 2] > 0) & np.all((pixel >= 0) & (pixel < depth.shape[::-1]), axis=1)
        seen |= framed & (np.einsum("ij,ij->i", truth_normals, c2w[:3, 3] - truth) > 0)
    assert seen.mean() > 0.95  # the ring sees the shape from all round
    dense, _ = sample_surface(mesh.vertices, mesh.faces, 400_000, seed=2)
    gap = nearest_neighbors(truth[seen], dense)[0] / scale
    assert np.mean(gap < COMPLETE_WITHIN) > COMPLETE_SHARE and gap.mean() < COMPLETE_MEAN, \
        (np.mean(gap < COMPLETE_WITHIN), gap.mean())
