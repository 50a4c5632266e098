"""The floor of a point cloud (numpy only, no bpy): its dominant plane by RANSAC and the transform
that levels it onto z = 0 with the cameras above."""

import numpy as np

SAMPLE = 20_000  # points the plane is fitted to (a seeded random subset of larger clouds)


def dominant_plane(points: np.ndarray, iterations: int = 200, seed: int = 0):
    """RANSAC plane (unit normal n, offset d: n·x = d) through most points, the threshold 1 % of the
    extent, then fitted by least squares to its inliers (twice: a plane through 3 of them tilts by up
    to the threshold over the extent). ValueError when the points are not finite or span no plane
    (fewer than 3 distinct, or collinear)."""
    if not np.isfinite(points).all():
        raise ValueError(f"{int((~np.isfinite(points).all(1)).sum())} of the {len(points)} points are not finite")
    spread = np.linalg.svd(points - points.mean(0), compute_uv=False) if len(points) >= 3 else np.zeros(2)
    if spread[1] <= 1e-6 * spread[0] or spread[0] == 0:  # float32 positions: collinear within rounding
        raise ValueError(f"the {len(points)} points span no plane (they are one point or lie on one line)")
    rng = np.random.default_rng(seed)
    threshold = 0.01 * np.linalg.norm(points.max(0) - points.min(0))
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        count = int((np.abs(points @ n - n @ a) < threshold).sum())
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    if best is None:
        raise ValueError(f"no plane found through the {len(points)} points")
    n, d = best
    for _ in range(2):
        inliers = points[np.abs(points @ n - d) < threshold]
        if len(inliers) < 3:
            break
        centre = inliers.mean(0)
        fitted = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
        n = fitted if fitted @ n >= 0 else -fitted
        d = float(n @ centre)
    return n, d


def rotation(angle: float, axis) -> np.ndarray:
    """The 3x3 right-handed rotation by ``angle`` radians about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def levelling(points: np.ndarray, camera_centres: np.ndarray) -> np.ndarray:
    """The 4x4 world transform that puts the dominant plane of ``points`` [N, 3] (world) onto z = 0
    with its normal along +Z, on the side of ``camera_centres`` [C, 3] (any side when C = 0).
    ValueError from :func:`dominant_plane`."""
    sample = points[np.random.default_rng(0).choice(len(points), min(len(points), SAMPLE), replace=False)]
    normal, offset = dominant_plane(sample)
    if len(camera_centres) and normal @ np.mean(camera_centres, axis=0) - offset < 0:
        normal, offset = -normal, -offset  # the cameras are above the floor
    axis = np.cross(normal, [0.0, 0.0, 1.0])
    length = np.linalg.norm(axis)
    transform = np.eye(4)
    transform[:3, :3] = rotation(np.arctan2(length, normal[2]), axis / length if length > 1e-9 else (1.0, 0.0, 0.0))
    transform[2, 3] = -offset
    return transform
