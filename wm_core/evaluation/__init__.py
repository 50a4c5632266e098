"""Benchmark metrics (SPEC §13): point maps, camera poses, depth, normals, novel views (numpy only)."""

from .metrics import (align_points, ate, depth_metrics, icp_point_to_point, irls_scale,
                      nearest_neighbors, normal_metrics, pointmap_accuracy_completeness, pose_auc,
                      psnr, relative_pose_errors, rpe, rra_rta, ssim, umeyama_sim3)

__all__ = ["align_points", "ate", "depth_metrics", "icp_point_to_point", "irls_scale",
           "nearest_neighbors", "normal_metrics", "pointmap_accuracy_completeness", "pose_auc",
           "psnr", "relative_pose_errors", "rpe", "rra_rta", "ssim", "umeyama_sim3"]
