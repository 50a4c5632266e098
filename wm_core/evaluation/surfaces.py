"""Surface accuracy of a reconstruction's meshes against the ground truth (``python -m wm_core eval
--mesh``): the paper's claim ("Other Applications") that screened Poisson oriented by the predicted
normals gives a cleaner surface than the same Poisson with normals estimated from the points,
measured, beside the per-view depth meshes.

The three surfaces of one reconstruction, from the same kept points (``reconstruction.mesh``):
"poisson, predicted normals" (``MeshOptions()``, what ``--mesh`` makes), "poisson, estimated
normals" (``MeshOptions(normals="estimated")``) and "depth meshes" (``mesh.depth_meshes``, what
the add-on imports per view). All three are mapped into the ground truth's frame by one similarity:
the official point-map alignment (Umeyama then ICP, ``metrics.align_transform``) of the kept points
to the true points of the same pixels.

Ground truth: the surface the reconstructed views saw, their true z-depth back-projected through
their true cameras at the original resolution, with the true normals (camera frame, rotated into
the world). Metrics (scene units; ``SAMPLES`` points drawn uniformly by area on each mesh against as
many ground-truth points): accuracy, the mean distance from a mesh sample to the nearest
ground-truth point; completeness, the mean distance from a ground-truth point to the nearest mesh
sample; normal consistency, the mean |cos| between the normals of nearest counterparts, averaged
over both directions (Mescheder et al. 2019); F-score at ``TAU`` times the median true depth.

Fixtures of the mesher itself: ``ground_truth_reconstruction`` (what a perfect model would return
for the true views) and the analytic shape of a ``tools/synth.py --known-surface`` scene
(``known_surface_distance``, ``known_surface_samples``), which tests/cli/test_known_surface.py
meshes and scores.
"""

from __future__ import annotations

import numpy as np

from ..reconstruction.result import Reconstruction
from . import metrics

SAMPLES = 50_000
TAU = 0.02  # F-score distance, as a share of the median ground-truth depth
SURFACES = ("poisson, predicted normals", "poisson, estimated normals", "depth meshes")
REPORTED = ("accuracy", "completeness", "normal_consistency", "fscore", "faces")
LOWER_IS_BETTER = {"accuracy", "completeness"}


def back_projected(depth, K, c2w) -> np.ndarray:
    """World points [H, W, 3] of a z-depth map [H, W] through an OpenCV camera (K in pixels, pixel
    (i, j)'s centre at (i + 0.5, j + 0.5); ``c2w`` camera-to-world 4x4), one per pixel centre:
    depth 0 gives the camera centre, so callers keep the pixels with a depth."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w] + 0.5
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1 in the camera
    return (rays * np.asarray(depth, np.float64)[..., None]) @ c2w[:3, :3].T + c2w[:3, 3]


def ground_truth_surface(gt: dict, samples: int = SAMPLES, seed: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """(points [N, 3], unit normals [N, 3], median depth) of the views' true depth back-projected
    (``gt``: ``evaluate.load_scene``'s depth, normals, K, c2w; OpenCV cameras, pixel centres at
    i + 0.5), a seeded random subset of at most ``samples``."""
    points, normals, depths = [], [], []
    for depth, normal, K, c2w in zip(gt["depth"], gt["normals"], gt["K"], gt["c2w"]):
        valid = np.isfinite(depth) & (depth > 0)
        points.append(back_projected(np.where(valid, depth, 0), K, c2w)[valid])
        normals.append(normal[valid] @ c2w[:3, :3].T)
        depths.append(depth[valid])
    points, normals = np.concatenate(points), np.concatenate(normals)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    pick = np.random.default_rng(seed).choice(len(points), min(samples, len(points)), replace=False)
    return points[pick], normals[pick], float(np.median(np.concatenate(depths)))


def ground_truth_reconstruction(gt: dict) -> Reconstruction:
    """The :class:`Reconstruction` a perfect model would return for the views of ``gt``
    (``evaluate.load_scene``'s images, depth, normals, K, c2w; one image size; true normals
    needed): the true cameras (frame "prior": the truth's world and units), the processed grid =
    the original one, points = the true depth back-projected (``back_projected``), world normals =
    the true camera-frame ones rotated by c2w, kept = every pixel with a depth and a normal,
    confidences 1, no Gaussians. What ``reconstruction.mesh`` makes of it is the mesher's own error."""
    depth = np.stack(gt["depth"]).astype(np.float32)
    S, H, W = depth.shape
    c2w, K = np.asarray(gt["c2w"], np.float64), np.asarray(gt["K"], np.float64)
    normals_cam = np.stack(gt["normals"]).astype(np.float32)
    mask = (depth > 0) & (np.linalg.norm(normals_cam, axis=-1) > 0.5)
    ones = np.ones((S, H, W), np.float32)
    return Reconstruction(
        names=[f"{i:06d}_rgb.png" for i in range(S)], original_sizes=np.array([[W, H]] * S),
        transforms=np.array([[1.0, 1.0, 0.0, 0.0]] * S), crop_boxes=np.array([[0, 0, W, H]] * S), c2w=c2w, K=K,
        K_processed=K.copy(), images=np.round(np.stack(gt["images"]) * 255).astype(np.uint8),
        depth=np.where(mask, depth, 0), depth_conf=ones,
        points=np.stack([back_projected(d, k, c) for d, k, c in zip(depth, K, c2w)]).astype(np.float32),
        points_conf=ones, normals_cam=normals_cam,
        normals_world=np.einsum("sij,shwj->shwi", c2w[:, :3, :3], normals_cam).astype(np.float32),
        normals_conf=ones, mask=mask, gaussian_means=np.zeros((0, 3)), gaussian_scales=np.zeros((0, 3)),
        gaussian_quats=np.zeros((0, 4)), gaussian_opacities=np.zeros(0), gaussian_sh_dc=np.zeros((0, 3)),
        info={"frame": "prior"})


def known_surface_distance(record: dict, points) -> np.ndarray:
    """Signed distance [N] (scene units, negative inside) of world points [N, 3] from the analytic
    shape of a ``tools/synth.py --known-surface`` scene (its scene.json ``known_surface``: a
    sphere's centre and radius, or a box's centre, half_extents and world-from-box rotation)."""
    offset = np.asarray(points, np.float64) - record["centre"]
    if record["shape"] == "sphere":
        return np.linalg.norm(offset, axis=1) - record["radius"]
    excess = np.abs(offset @ np.asarray(record["rotation"])) - record["half_extents"]  # box axes
    return np.linalg.norm(np.maximum(excess, 0), axis=1) + np.minimum(excess.max(1), 0)


def known_surface_samples(record: dict, samples: int = SAMPLES, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(points [samples, 3], outward unit normals [samples, 3]) drawn uniformly by area on the
    analytic shape of a known-surface record (``known_surface_distance``), world coordinates."""
    rng = np.random.default_rng(seed)
    if record["shape"] == "sphere":
        normals = rng.normal(size=(samples, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return record["centre"] + record["radius"] * normals, normals
    half = np.asarray(record["half_extents"], np.float64)
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])  # the faces across x, y, z
    axis = rng.choice(3, samples, p=areas / areas.sum())
    sign = rng.choice([-1.0, 1.0], samples)
    local = rng.uniform(-half, half, (samples, 3))
    local[np.arange(samples), axis] = sign * half[axis]
    normals = np.zeros((samples, 3))
    normals[np.arange(samples), axis] = sign
    rotation = np.asarray(record["rotation"], np.float64)
    return record["centre"] + local @ rotation.T, normals @ rotation.T


def sample_surface(vertices, faces, samples: int = SAMPLES, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(points [samples, 3], unit face normals [samples, 3]) drawn uniformly by area on a triangle mesh."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    rng = np.random.default_rng(seed)
    face = rng.choice(len(tri), samples, p=area / area.sum())
    a, b = rng.uniform(size=(2, samples))
    flip = a + b > 1  # fold the unit square onto the triangle
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[face]
    points = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
    return points, cross[face] / np.maximum(area[face, None], 1e-30)


def surface_metrics(points, normals, gt_points, gt_normals, tau: float) -> dict:
    """Accuracy, completeness, normal consistency and F-score at ``tau`` (module docstring) of
    samples (points, normals) of a surface against the ground-truth samples."""
    to_gt, index_gt = metrics.nearest_neighbors(points, gt_points)
    to_pred, index_pred = metrics.nearest_neighbors(gt_points, points)
    consistency = 0.5 * (np.abs(np.einsum("ij,ij->i", normals, gt_normals[index_gt])).mean()
                         + np.abs(np.einsum("ij,ij->i", gt_normals, normals[index_pred])).mean())
    precision, recall = float(np.mean(to_gt < tau)), float(np.mean(to_pred < tau))
    return {"accuracy": float(to_gt.mean()), "completeness": float(to_pred.mean()),
            "normal_consistency": float(consistency),
            "fscore": 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)}


def reconstruction_surfaces(recon, depth: int = 8) -> dict:
    """{name: SurfaceMesh} of the three surfaces of ``recon`` (``SURFACES``; Poisson at octree ``depth``)."""
    from ..reconstruction.mesh import MeshOptions, depth_meshes, reconstruction_mesh

    return {SURFACES[0]: reconstruction_mesh(recon, MeshOptions(depth=depth))[0],
            SURFACES[1]: reconstruction_mesh(recon, MeshOptions(depth=depth, normals="estimated"))[0],
            SURFACES[2]: depth_meshes(recon)}


def score_surfaces(recon, truth: tuple, pred_points, true_points, depth: int = 8) -> dict:
    """{surface name: metrics (+ "faces")} of one reconstruction against ``truth`` (points, normals,
    median depth: ``ground_truth_surface``), aligned by its kept points ``pred_points`` [N, 3]
    paired with the true ``true_points`` [N, 3] of the same pixels."""
    gt_points, gt_normals, median_depth = truth
    pick = np.random.default_rng(0).choice(len(pred_points), min(len(pred_points), 20000), replace=False)
    scale, R, t = metrics.align_transform(pred_points[pick], true_points[pick])
    out = {}
    for name, mesh in reconstruction_surfaces(recon, depth).items():
        points, normals = sample_surface(scale * mesh.vertices.astype(np.float64) @ R.T + t, mesh.faces)
        out[name] = {**surface_metrics(points, normals, gt_points, gt_normals, TAU * median_depth),
                     "faces": len(mesh.faces)}
    return out
