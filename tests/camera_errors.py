"""How far solved cameras are from the true ones, for the camera-solve tests (test_bundle, test_tracks)."""

import numpy as np

from wm_core.geometry import fit_similarity, rotation_angle_deg


def rotation_errors(solved, truth):
    """Degrees between each solved and true rotation (OpenCV c2w [S, 4, 4]), after the similarity that
    maps the solved cameras onto the true ones."""
    aligned = fit_similarity(solved, truth).cameras(solved)
    return rotation_angle_deg(np.einsum("sij,skj->sik", aligned[:, :3, :3], truth[:, :3, :3]))
