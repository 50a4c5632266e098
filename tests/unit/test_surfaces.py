"""The surface evaluation (wm_core.evaluation.surfaces): uniform samples on known meshes, the
metrics on exact, shifted and partial surfaces, the ground-truth surface of known depth maps, and
the three surfaces of a reconstruction scored through one alignment."""

import numpy as np
import pytest
import trimesh

from wm_core.evaluation.surfaces import (SURFACES, ground_truth_surface, sample_surface, score_surfaces,
                                         surface_metrics)
from wm_core.reconstruction import Reconstruction


def test_samples_lie_on_the_mesh_uniformly_with_its_normals():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    points, normals = sample_surface(sphere.vertices, sphere.faces, 20000)
    radius = np.linalg.norm(points, axis=1)
    assert radius.max() <= 1 + 1e-9 and radius.min() > 0.99
    assert np.einsum("ij,ij->i", normals, points / radius[:, None]).min() > 0.99  # outward, unit
    assert np.abs(points.mean(0)).max() < 0.02  # no side favoured
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [1, 0, 0], [3, 0, 0], [3, 1, 0], [1, 1, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    points, _ = sample_surface(square, faces, 30000)
    assert np.mean(points[:, 0] > 1) == pytest.approx(2 / 3, abs=0.01)  # by area: the right part is twice as big


def test_metrics_of_exact_shifted_and_partial_surfaces():
    sphere = trimesh.creation.icosphere(subdivisions=5)
    gt, gt_normals = sample_surface(sphere.vertices, sphere.faces, 20000, seed=1)
    points, normals = sample_surface(sphere.vertices, sphere.faces, 20000, seed=2)
    exact = surface_metrics(points, normals, gt, gt_normals, tau=0.05)
    assert exact["accuracy"] < 0.02 and exact["completeness"] < 0.02  # the spacing of 20 000 samples: 0.025
    assert exact["normal_consistency"] > 0.99 and exact["fscore"] == 1.0
    shifted = surface_metrics(points + [0, 0, 0.2], normals, gt, gt_normals, tau=0.05)
    assert 0.05 < shifted["accuracy"] < 0.2 and shifted["fscore"] < 0.6
    half = points[:, 2] > 0
    partial = surface_metrics(points[half], normals[half], gt, gt_normals, tau=0.05)
    assert partial["accuracy"] < 0.02 and partial["completeness"] > 0.2  # what is there is right; half is missing
    assert partial["fscore"] == pytest.approx(2 * 0.5 / 1.5, abs=0.02)  # precision 1, recall 1/2


def test_the_ground_truth_surface_back_projects_depth_through_the_true_camera():
    h, w = 30, 40
    K = np.array([[50.0, 0, w / 2], [0, 50, h / 2], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, 3] = [1.0, 2.0, 3.0]
    depth = np.full((h, w), 4.0)
    depth[0, 0] = 0  # no depth: left out
    normal = np.broadcast_to([0, 0, -1.0], (h, w, 3))
    points, normals, median = ground_truth_surface({"depth": [depth], "normals": [normal], "K": [K], "c2w": [c2w]})
    assert len(points) == h * w - 1 and median == 4.0
    np.testing.assert_allclose(points[:, 2], 7.0)  # z-depth 4 in front of a camera at z = 3
    assert points[:, 0].min() == pytest.approx(1 + (0.5 - 20) / 50 * 4) and normals.tolist()[0] == [0, 0, -1]


def sphere_views(size=40, distance=3.0, focal=40.0):
    """A two-view Reconstruction of the unit sphere seen from z = -distance and z = +distance: each
    pixel whose ray meets the sphere is kept, at the hit (a grid on the surface, as a depth map is),
    normals outwards."""
    S, H, W = 2, size, size
    c2w = np.stack([np.eye(4), np.diag([1.0, -1, -1, 1])])
    c2w[:, 2, 3] = [-distance, distance]
    K = np.array([[focal, 0, W / 2], [0, focal, H / 2], [0, 0, 1]])
    v, u = np.mgrid[0:H, 0:W] + 0.5
    rays = np.stack([(u - W / 2) / focal, (v - H / 2) / focal, np.ones((H, W))], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    b = -distance * rays[..., 2]  # |o + t d|^2 = 1 with o = (0, 0, -distance) in the camera frame
    disc = b * b - (distance ** 2 - 1)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0))
    camera = rays * t[..., None]
    points = np.stack([camera @ c[:3, :3].T + c[:3, 3] for c in c2w]).astype(np.float32)
    mask = np.stack([hit, hit])
    ones = np.ones((S, H, W), np.float32)
    return Reconstruction(
        names=["a.png", "b.png"], original_sizes=np.array([[W, H]] * S), transforms=np.array([[1.0, 1, 0, 0]] * S),
        crop_boxes=np.array([[0, 0, W, H]] * S), c2w=c2w, K=np.stack([K, K]), K_processed=np.stack([K, K]),
        images=np.full((S, H, W, 3), 128, np.uint8), depth=np.stack([camera[..., 2]] * 2).astype(np.float32) * mask,
        depth_conf=ones, points=points, points_conf=ones, normals_cam=points, normals_world=points,
        normals_conf=ones, mask=mask, gaussian_means=np.zeros((0, 3)), gaussian_scales=np.zeros((0, 3)),
        gaussian_quats=np.zeros((0, 4)), gaussian_opacities=np.zeros(0), gaussian_sh_dc=np.zeros((0, 3)),
        info={"frame": "first_camera"})


def test_a_reconstruction_scores_its_three_surfaces_in_the_truths_frame():
    recon = sphere_views()
    # the truth: what the views saw, twice as large and moved; the surfaces are aligned onto it
    pred = recon.points[recon.mask].astype(np.float64)
    true = 2 * pred + [5.0, 0, 0]
    scores = score_surfaces(recon, (true, pred / np.linalg.norm(pred, axis=1, keepdims=True), 10.0), pred, true,
                            depth=7)
    assert list(scores) == list(SURFACES)
    # Measured: Poisson (either normals) covers what was seen (completeness 0.015) and closes the unseen
    # band between the two caps (accuracy 0.18); the depth meshes lie on it (0.045) but stop at the
    # rims' depth edges (completeness 0.15). All three would be ~5 away without the alignment.
    for name in SURFACES[:2]:
        assert scores[name]["completeness"] < 0.03 and scores[name]["accuracy"] < 0.3, scores[name]
    assert scores[SURFACES[2]]["accuracy"] < 0.08 and scores[SURFACES[2]]["completeness"] < 0.3, scores[SURFACES[2]]
    for name, values in scores.items():
        assert values["normal_consistency"] > 0.98 and values["fscore"] > 0.75 and values["faces"] > 1000, (name, values)
