"""wm_core.evaluation.metrics against hand-computed answers and independent direct formulas."""

import itertools
import math

import numpy as np
import pytest

from wm_core.evaluation import metrics as metrics_module
from wm_core.evaluation import (align_points, ate, depth_metrics, icp_point_to_point, irls_scale,
                                nearest_neighbors, normal_metrics, pointmap_accuracy_completeness,
                                pose_auc, psnr, relative_pose_errors, rpe, rra_rta, ssim,
                                umeyama_sim3)


def rot(axis, deg):
    """Rodrigues rotation about ``axis`` by ``deg`` degrees."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    th = math.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def c2w_of(Rs, cs):
    T = np.tile(np.eye(4), (len(Rs), 1, 1))
    T[:, :3, :3] = Rs
    T[:, :3, 3] = cs
    return T


def world_similarity(c2w, s, R, t):
    """Express camera-to-world poses in a world moved by x -> s R x + t (cameras stay rigid)."""
    out = c2w.copy()
    out[:, :3, :3] = R @ c2w[:, :3, :3]
    out[:, :3, 3] = s * c2w[:, :3, 3] @ R.T + t
    return out


def random_rotations(rng, n):
    return np.stack([rot(rng.normal(size=3), rng.uniform(0, 180)) for _ in range(n)])


# ------------------------------------------------------------------------------------------------
# Umeyama, nearest neighbours, point maps
# ------------------------------------------------------------------------------------------------

def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    R = rot([1, 2, 3], 40)
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 3.0])
    s, R_est, t = umeyama_sim3(src, dst)
    assert s == pytest.approx(2.5, abs=1e-12)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-12)
    s, R_est, t = umeyama_sim3(src, src @ R.T + 1.0, with_scale=False)
    assert s == 1.0
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, 1.0, 1.0], atol=1e-12)


def test_umeyama_reflection_fix_hand_case():
    # src on the axes (±1, ±2, ±3); dst = src mirrored in x. Cov = diag(-1/3, 4/3, 3): the
    # reflection fix flips the smallest singular value, so R = I, scale = (3 + 4/3 - 1/3) /
    # var_src with var_src = (2·1 + 2·4 + 2·9) / 6 = 14/3, i.e. 6/7, and t = 0.
    src = np.array([[1, 0, 0], [-1, 0, 0], [0, 2, 0], [0, -2, 0], [0, 0, 3], [0, 0, -3]], float)
    dst = src * np.array([-1.0, 1.0, 1.0])
    s, R, t = umeyama_sim3(src, dst)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert s == pytest.approx(6 / 7, abs=1e-12)
    np.testing.assert_allclose(t, 0.0, atol=1e-12)


def test_umeyama_rejects_degenerate_input():
    with pytest.raises(ValueError, match="spread"):
        umeyama_sim3(np.ones((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="paired"):
        umeyama_sim3(np.zeros((4, 3)), np.zeros((5, 3)))


def test_nearest_neighbors_match_a_direct_search_across_chunks():
    rng = np.random.default_rng(1)
    q, r = rng.normal(size=(301, 3)) + 100.0, rng.normal(size=(203, 3)) + 100.0
    dist, idx = nearest_neighbors(q, r, chunk_elems=1000)       # several chunks
    full = np.linalg.norm(q[:, None, :] - r[None, :, :], axis=-1)
    np.testing.assert_array_equal(idx, full.argmin(1))
    np.testing.assert_allclose(dist, full.min(1), rtol=0, atol=1e-12)


@pytest.fixture(params=["brute", "grid"])
def nn_path(request, monkeypatch):
    """Run a test through the brute-force and (forced) grid nearest-neighbour searches."""
    if request.param == "grid":
        monkeypatch.setattr(metrics_module, "_BRUTE_FORCE_PAIRS", 0)
    return request.param


@pytest.mark.parametrize("cloud", ["volume", "surface", "lattice", "duplicates", "far queries"])
def test_grid_nearest_neighbors_are_exact(cloud, monkeypatch):
    monkeypatch.setattr(metrics_module, "_BRUTE_FORCE_PAIRS", 0)
    rng = np.random.default_rng(14)
    if cloud == "volume":
        ref, q = rng.uniform(-1, 1, (3000, 3)), rng.uniform(-1.2, 1.2, (2000, 3))
    elif cloud == "surface":
        u = rng.uniform(0, 1, (3000, 2))
        ref = np.c_[u, 0.1 * np.sin(6 * u[:, 0])]
        q = ref[:2000] + rng.normal(0, 0.01, (2000, 3))
    elif cloud == "lattice":                          # queries on cell boundaries and ties
        ref = np.stack(np.meshgrid(*[np.arange(12.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
        q = rng.integers(0, 24, (2000, 3)) / 2.0
    elif cloud == "duplicates":
        ref = np.repeat(rng.uniform(0, 1, (300, 3)), 10, axis=0)
        q = rng.uniform(0, 1, (2000, 3))
    else:
        ref = rng.uniform(0, 1, (3000, 3))
        q = np.r_[rng.uniform(0, 1, (1000, 3)), rng.uniform(-1e6, 1e6, (1000, 3))]
    dist, idx = nearest_neighbors(q, ref, chunk_elems=5000)
    full = np.sqrt(((q[:, None, :] - ref[None, :, :]) ** 2).sum(-1))
    np.testing.assert_allclose(dist, full.min(1), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(full[np.arange(len(q)), idx], full.min(1), rtol=1e-12, atol=1e-12)


def test_accuracy_completeness_of_points_on_a_line(nn_path):
    # GT x = 0, 1, 2, 3; pred x = 0.1, 1.1, 5 (y = z = 0).
    # acc: 0.1, 0.1, 2 (5 -> 3)      -> mean 2.2/3, median 0.1
    # comp: 0.1, 0.1, 0.9, 1.9 (3 -> 1.1, not 5) -> mean 0.75, median 0.5
    gt = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)
    pred = np.array([[0.1, 0, 0], [1.1, 0, 0], [5, 0, 0]], float)
    m = pointmap_accuracy_completeness(pred, gt)
    assert m["acc_mean"] == pytest.approx(2.2 / 3, abs=1e-12)
    assert m["acc_median"] == pytest.approx(0.1, abs=1e-12)
    assert m["comp_mean"] == pytest.approx(0.75, abs=1e-12)
    assert m["comp_median"] == pytest.approx(0.5, abs=1e-12)


def test_accuracy_completeness_of_an_offset_grid(nn_path):
    # A unit grid shifted 0.1 off its plane: every nearest neighbour is its twin at 0.1.
    g = np.stack(np.meshgrid(np.arange(6.0), np.arange(5.0), [0.0], indexing="ij"), -1)
    gt = g.reshape(-1, 3)
    m = pointmap_accuracy_completeness(gt + [0, 0, 0.1], gt)
    for v in m.values():
        assert v == pytest.approx(0.1, abs=1e-12)


def test_align_points_undoes_a_similarity(nn_path):
    rng = np.random.default_rng(2)
    gt = rng.uniform(-1, 1, size=(200, 3))
    R = rot([0, 1, 1], 70)
    pred = (gt - [0.3, 0.1, 2.0]) @ R / 3.0                # gt = 3 R pred + (0.3, 0.1, 2)
    np.testing.assert_allclose(align_points(pred, gt, icp_threshold=None), gt, atol=1e-12)
    np.testing.assert_allclose(align_points(pred, gt), gt, atol=1e-10)      # ICP stays put


def test_icp_recovers_a_small_rigid_motion_without_correspondences(nn_path):
    rng = np.random.default_rng(3)
    dst = rng.uniform(-1, 1, size=(400, 3))
    R, t = rot([1, -1, 2], 3.0), np.array([0.02, -0.01, 0.015])
    src = ((dst - t) @ R)[rng.permutation(400)]         # dst = R src + t, rows shuffled
    T = icp_point_to_point(src, dst, threshold=0.3, max_iter=50)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], t, atol=1e-9)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


# ------------------------------------------------------------------------------------------------
# Camera poses
# ------------------------------------------------------------------------------------------------

def square_rig():
    """Four cameras with identity rotations on a unit square in their common x-y plane."""
    cs = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    return c2w_of(np.tile(np.eye(3), (4, 1, 1)), cs)


def test_relative_pose_errors_of_a_10_degree_roll_of_the_last_camera():
    # Camera 3 rolls 10° about its optical axis. Pairs (i, 3) (indices 2, 4, 5 of (0,1), (0,2),
    # (0,3), (1,2), (1,3), (2,3)): the relative rotation is off by 10°, and the relative
    # translation R_3ᵀ (c_i - c_3), which lies in the x-y plane, turns by 10° as well. Other pairs
    # are exact. A similarity of the predicted world changes nothing.
    gt = square_rig()
    pred = gt.copy()
    pred[3, :3, :3] = pred[3, :3, :3] @ rot([0, 0, 1], 10)
    pred = world_similarity(pred, 0.3, rot([1, 2, 0], 50), np.array([2.0, 0.0, -1.0]))
    r, t = relative_pose_errors(pred, gt)
    expected = np.array([0, 0, 10, 0, 10, 10], float)
    np.testing.assert_allclose(r, expected, atol=1e-5)   # arccos near 1: ~1e-6° round-off
    np.testing.assert_allclose(t, expected, atol=1e-5)


def test_relative_translation_error_is_folded_and_zero_length_is_90():
    gt = c2w_of(np.tile(np.eye(3), (2, 1, 1)), [[0, 0, 0], [1, 0, 0]])
    pred = gt.copy()
    pred[1, :3, 3] = [math.cos(math.radians(150)), math.sin(math.radians(150)), 0]
    r, t = relative_pose_errors(pred, gt)
    assert r[0] == pytest.approx(0.0, abs=1e-5) and t[0] == pytest.approx(30.0, abs=1e-9)
    pred[1, :3, 3] = [0.0, 0.0, 0.0]
    assert relative_pose_errors(pred, gt)[1][0] == pytest.approx(90.0)


def test_relative_rotation_error_equals_the_geodesic_angle():
    # Independent formula: angle of (R_rel,gtᵀ R_rel,pred) from its trace, R_rel = R_jᵀ R_i.
    rng = np.random.default_rng(4)
    S = 5
    gt = c2w_of(random_rotations(rng, S), rng.normal(size=(S, 3)))
    pred = c2w_of(random_rotations(rng, S), rng.normal(size=(S, 3)))
    r, t = relative_pose_errors(pred, gt)
    pairs = list(itertools.combinations(range(S), 2))
    assert len(r) == len(t) == len(pairs) == 10
    for k, (i, j) in enumerate(pairs):
        Rg = gt[j, :3, :3].T @ gt[i, :3, :3]
        Rp = pred[j, :3, :3].T @ pred[i, :3, :3]
        cos = np.clip((np.trace(Rg.T @ Rp) - 1) / 2, -1, 1)
        assert r[k] == pytest.approx(math.degrees(math.acos(cos)), abs=1e-5)
        tg = gt[j, :3, :3].T @ (gt[i, :3, 3] - gt[j, :3, 3])
        tp = pred[j, :3, :3].T @ (pred[i, :3, 3] - pred[j, :3, 3])
        e = math.degrees(math.acos(np.clip(tg @ tp / np.linalg.norm(tg) / np.linalg.norm(tp), -1, 1)))
        assert t[k] == pytest.approx(min(e, 180 - e), abs=1e-5)


def test_pose_auc_of_known_errors():
    # max errors 0, 15, 29.99, 45 -> bins (width 30/31) 0, 15, 30, outside:
    # scores 31/31, 16/31, 1/31, 0 -> AUC = (48/31) / 4 = 12/31.
    rot_e = [0.0, 15.0, 10.0, 45.0]
    trans_e = [0.0, 3.0, 29.99, 1.0]
    assert pose_auc(rot_e, trans_e) == pytest.approx(12 / 31, abs=1e-12)
    assert pose_auc([0.0, 0.0], [0.0, 0.0]) == pytest.approx(1.0)
    assert pose_auc([30.0], [0.0]) == pytest.approx(1 / 31)         # the upper edge: last bin
    assert pose_auc([1.0], [0.0], max_deg=5) == pytest.approx(5 / 6)  # bin 1 of 6
    # Independent formula: cumulative np.histogram.
    rng = np.random.default_rng(5)
    a, b = rng.uniform(0, 40, 200), rng.uniform(0, 40, 200)
    h, _ = np.histogram(np.maximum(a, b), bins=31, range=(0, 30))
    assert pose_auc(a, b) == pytest.approx(np.cumsum(h / 200).mean(), abs=1e-12)


def test_rra_rta_of_known_errors():
    m = rra_rta([1, 6, 20, 40], [10, 1, 1, 30])
    assert m == {"rra@5": 0.25, "rta@5": 0.5, "rra@15": 0.5, "rta@15": 0.75,
                 "rra@30": 0.75, "rta@30": 0.75}              # 30 is not < 30


def cube_trajectory(rng):
    """Eight cameras at the cube corners (±1)³ with random orientations; parity s = x·y·z."""
    cs = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
    return c2w_of(random_rotations(rng, 8), cs), cs.prod(1)


def test_ate_is_zero_for_a_trajectory_up_to_a_similarity():
    rng = np.random.default_rng(6)
    gt, _ = cube_trajectory(rng)
    pred = world_similarity(gt, 0.2, rot([3, 1, 0], 120), np.array([5.0, 1.0, 0.0]))
    assert ate(pred, gt) == pytest.approx(0.0, abs=1e-12)


def test_ate_of_known_perturbations():
    rng = np.random.default_rng(7)
    gt, parity = cube_trajectory(rng)
    eps = 0.1
    # GT centres moved by δ_i = ε s_i (1, 1, 1): Σδ = 0 and Σ δ xᵀ = 0, so the alignment of the
    # (similarity-moved) pred onto GT is exact on the unperturbed centres: ATE = RMS ‖δ‖ = ε√3.
    moved = gt.copy()
    moved[:, :3, 3] += eps * parity[:, None]
    pred = world_similarity(gt, 3.0, rot([0, 0, 1], 30), np.array([1.0, 2.0, 3.0]))
    assert ate(pred, moved) == pytest.approx(eps * math.sqrt(3), abs=1e-12)
    # Pred centres moved by δ_i = ε s_i (1, 0, 0) instead: R = I, scale = Vx / (Vx + Vδ) with
    # Vx = 3, Vδ = ε², residual (s-1) x + s δ, so ATE² = Vx Vδ / (Vx + Vδ).
    pred = gt.copy()
    pred[:, :3, 3] += eps * parity[:, None] * [1.0, 0.0, 0.0]
    assert ate(pred, gt) == pytest.approx(math.sqrt(3 * eps ** 2 / (3 + eps ** 2)), abs=1e-12)


def test_rpe_is_zero_for_a_trajectory_up_to_a_similarity():
    rng = np.random.default_rng(8)
    gt, _ = cube_trajectory(rng)
    pred = world_similarity(gt, 4.0, rot([1, 0, 1], 200), np.array([0.0, -3.0, 1.0]))
    trans, rot_deg = rpe(pred, gt)
    assert trans == pytest.approx(0.0, abs=1e-12)
    assert rot_deg == pytest.approx(0.0, abs=1e-5)


def test_rpe_of_a_10_degree_turn_of_one_camera():
    # Camera k turns by 10° about its own z axis, centres unchanged (alignment = identity up to
    # the similarity we add). Motions k-1 -> k and k -> k+1 are 10° off in rotation; only the
    # second changes its translation: v = R_kᵀ (c_{k+1} - c_k) is turned by Rzᵀ, error
    # 2 sin(5°) ‖v_xy‖. Over S - 1 = 7 motions: rot_mean = 20/7, trans_rmse = that / √7.
    rng = np.random.default_rng(9)
    gt, _ = cube_trajectory(rng)
    k = 3
    pred = gt.copy()
    pred[k, :3, :3] = pred[k, :3, :3] @ rot([0, 0, 1], 10)
    pred = world_similarity(pred, 0.5, rot([2, 1, 1], 80), np.array([1.0, 1.0, 1.0]))
    v = gt[k, :3, :3].T @ (gt[k + 1, :3, 3] - gt[k, :3, 3])
    trans, rot_deg = rpe(pred, gt)
    assert rot_deg == pytest.approx(20 / 7, abs=1e-6)
    assert trans == pytest.approx(2 * math.sin(math.radians(5)) * np.linalg.norm(v[:2]) / math.sqrt(7),
                                  abs=1e-9)


# ------------------------------------------------------------------------------------------------
# Depth
# ------------------------------------------------------------------------------------------------

def test_depth_metrics_of_a_constant_10_percent_error():
    gt = np.array([[1.0, 2.0], [3.0, 4.0]])
    m = depth_metrics(1.1 * gt, gt, align=None)
    assert m["abs_rel"] == pytest.approx(0.1, abs=1e-12)
    assert m["sq_rel"] == pytest.approx(0.01 * 2.5, abs=1e-12)          # 0.01 · mean(g)
    assert m["rmse"] == pytest.approx(0.1 * math.sqrt(30 / 4), abs=1e-12)
    assert m["log_rmse"] == pytest.approx(math.log(1.1), abs=1e-12)
    assert m["delta_1_25"] == 1.0 and m["scale"] == 1.0 and m["n_valid"] == 4


def test_depth_delta_and_validity():
    gt = np.array([[1.0, 2.0, 3.0], [4.0, 0.0, np.nan]])
    pred = np.array([[1.3, 2.0, 3.0 / 1.3], [4.0, 7.0, 7.0]])           # last two: invalid GT
    m = depth_metrics(pred, gt, align=None)
    assert m["n_valid"] == 4
    assert m["delta_1_25"] == pytest.approx(0.5)                      # 1.3 fails both ways
    assert m["delta_1_25_2"] == 1.0
    assert m["abs_rel"] == pytest.approx((0.3 + 0 + (1 - 1 / 1.3) + 0) / 4, abs=1e-12)
    m = depth_metrics(pred, gt, align=None, mask=np.array([[0, 1, 1], [1, 1, 1]], bool))
    assert m["n_valid"] == 3 and m["delta_1_25"] == pytest.approx(2 / 3)
    assert np.isnan(depth_metrics(pred, np.zeros_like(gt))["abs_rel"])


def test_depth_irls_and_median_alignment_by_hand():
    # Σ|s p - g| with p = (1, 1, 4), g = (1, 3, 4): weighted median of g/p = (1, 3, 1) with
    # weights p -> s = 1 (L1; 10 IRLS steps from 9/6 get there to 1e-7), abs_rel =
    # (0 + 2/3 + 0)/3 = 2/9; the median ratio 3/1 gives pred (3, 3, 12): abs_rel = (2 + 0 + 2)/3.
    pred, gt = np.array([[1.0, 1.0, 4.0]]), np.array([[1.0, 3.0, 4.0]])
    m = depth_metrics(pred, gt, align="irls")
    assert m["scale"] == pytest.approx(1.0, abs=1e-6)
    assert m["abs_rel"] == pytest.approx(2 / 9, abs=1e-6)
    m = depth_metrics(pred, gt, align="median")
    assert m["scale"] == pytest.approx(3.0) and m["abs_rel"] == pytest.approx(4 / 3)
    # 10 IRLS steps from mean ratio 13/3 reach the L1 optimum (the median 2) of (1, 2, 10).
    assert irls_scale([1.0, 1.0, 1.0], [1.0, 2.0, 10.0]) == pytest.approx(2.0, abs=1e-9)
    assert irls_scale([1.0, 1.0], [-5.0, -1.0]) == 1e-3                    # clamped


@pytest.mark.parametrize("align", ["median", "irls"])
def test_depth_alignment_is_scale_invariant(align):
    rng = np.random.default_rng(10)
    gt = rng.uniform(1, 10, size=(12, 16))
    pred = gt * rng.uniform(0.8, 1.25, size=gt.shape)
    ref = depth_metrics(pred, gt, align=align)
    scaled = depth_metrics(37.0 * pred, gt, align=align)
    for key in ("abs_rel", "sq_rel", "rmse", "log_rmse", "delta_1_25"):
        assert scaled[key] == pytest.approx(ref[key], rel=1e-6, abs=1e-9)
    exact = depth_metrics(0.25 * gt, gt, align=align)
    assert exact["abs_rel"] == pytest.approx(0.0, abs=1e-9) and exact["delta_1_25"] == 1.0


def test_depth_max_depth_masks_gt_and_clips_pred():
    gt = np.array([[10.0, 60.0, 80.0]])
    pred = np.array([[10.0, 90.0, 80.0]])             # 80 in GT is beyond 70: dropped
    m = depth_metrics(pred, gt, align=None, max_depth=70.0)
    assert m["n_valid"] == 2
    assert m["abs_rel"] == pytest.approx((0 + 10 / 60) / 2)    # 90 clipped to 70


# ------------------------------------------------------------------------------------------------
# Normals
# ------------------------------------------------------------------------------------------------

def test_normal_metrics_of_a_30_degree_tilt():
    gt = np.tile([0.0, 0.0, -1.0], (3, 4, 1))
    pred = 3.0 * np.tile(rot([1, 0, 0], 30) @ [0.0, 0.0, -1.0], (3, 4, 1))   # not unit length
    m = normal_metrics(pred, gt)
    for key in ("mean", "median", "rmse"):
        assert m[key] == pytest.approx(30.0, abs=1e-6)
    assert m["pct_22_5"] == 0.0 and m["n_valid"] == 12      # (30° itself sits on the last edge)
    assert normal_metrics(np.tile(rot([1, 0, 0], 31) @ [0.0, 0.0, -1.0], (3, 4, 1)), gt)["pct_30"] == 0.0


def test_normal_metrics_of_mixed_errors_and_validity():
    # Two valid pixels at 10° and 25°, one with |gt| = 2 and one with gt = 0 (both invalid).
    gt = np.array([[[0, 0, 1.0], [0, 0, 1.0], [0, 0, 2.0], [0, 0, 0.0]]])
    pred = np.stack([rot([0, 1, 0], 10) @ [0, 0, 1.0], rot([1, 1, 0], 25) @ [0, 0, 1.0],
                     [1.0, 0, 0], [1.0, 0, 0]])[None]
    m = normal_metrics(pred, gt)
    assert m["n_valid"] == 2
    assert m["mean"] == pytest.approx(17.5, abs=1e-6)
    assert m["median"] == pytest.approx(17.5, abs=1e-6)
    assert m["rmse"] == pytest.approx(math.sqrt((100 + 625) / 2), abs=1e-6)
    assert (m["pct_5"], m["pct_7_5"], m["pct_11_25"], m["pct_22_5"], m["pct_30"]) == \
        (0.0, 0.0, 50.0, 50.0, 100.0)
    m = normal_metrics(pred, gt, mask=np.array([[False, True, True, True]]))
    assert m["n_valid"] == 1 and m["mean"] == pytest.approx(25.0, abs=1e-6)
    assert normal_metrics(-gt, gt)["mean"] == pytest.approx(180.0)        # no negation inside


# ------------------------------------------------------------------------------------------------
# Novel views
# ------------------------------------------------------------------------------------------------

def test_psnr_of_a_known_mse():
    rng = np.random.default_rng(11)
    gt = rng.uniform(0.2, 0.8, size=(6, 7, 3))
    pred = gt + 0.1                                     # MSE 0.01
    expected = -10 * math.log10(0.01 * 126 / (126 + 1e-6) + 1e-8)
    assert psnr(pred, gt) == pytest.approx(expected, abs=1e-9)
    assert psnr(pred, gt) == pytest.approx(20.0, abs=1e-5)
    # Error only outside the mask: Σ = 0, PSNR = -10 log10(1e-8) = 80.
    mask = np.zeros((6, 7), bool)
    mask[:3] = True
    pred = gt.copy()
    pred[3:] += 0.5
    assert psnr(pred, gt, mask) == pytest.approx(80.0)
    pred[:3] += 0.2                                    # masked MSE = 0.04 on 21 pixels
    assert psnr(pred, gt, mask) == pytest.approx(-10 * math.log10(0.04 * 63 / (63 + 1e-6) + 1e-8))


def direct_ssim(p, g, m=None):
    """SSIM by explicit 2-D windows (zero outside the image), masked mean: the independent check."""
    H, W, C = p.shape
    m = np.ones((H, W)) if m is None else m.astype(float)
    p, g = p * m[..., None], g * m[..., None]
    x = np.arange(11) - 5
    k = np.exp(-x ** 2 / (2 * 1.5 ** 2))
    w2 = np.outer(k, k) / np.outer(k, k).sum()
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    total = 0.0
    for i in range(H):
        for j in range(W):
            for c in range(C):
                mp = mg = pp = gg = pg = 0.0
                for di in range(-5, 6):
                    for dj in range(-5, 6):
                        y, xx = i + di, j + dj
                        if 0 <= y < H and 0 <= xx < W:
                            w = w2[di + 5, dj + 5]
                            a, b = p[y, xx, c], g[y, xx, c]
                            mp += w * a
                            mg += w * b
                            pp += w * a * a
                            gg += w * b * b
                            pg += w * a * b
                vp, vg, cov = pp - mp ** 2, gg - mg ** 2, pg - mp * mg
                s = ((2 * mp * mg + C1) * (2 * cov + C2)) / ((mp ** 2 + mg ** 2 + C1) * (vp + vg + C2))
                total += s * m[i, j]
    return total / (m.sum() * C)


def test_ssim_of_identical_images_is_one():
    rng = np.random.default_rng(12)
    img = rng.uniform(0, 1, size=(20, 17, 3))
    assert ssim(img, img) == pytest.approx(1.0, abs=1e-12)
    assert ssim(img, img, rng.uniform(size=(20, 17)) > 0.5) == pytest.approx(1.0, abs=1e-12)
    assert ssim(img, 1 - img) < 0.5


def test_ssim_matches_a_direct_computation():
    rng = np.random.default_rng(13)
    p, g = rng.uniform(0, 1, size=(2, 5, 6, 3))
    assert ssim(p, g) == pytest.approx(direct_ssim(p, g), abs=1e-12)
    m = np.ones((5, 6), bool)
    m[1:3, 2:5] = False
    assert ssim(p, g, m) == pytest.approx(direct_ssim(p, g, m), abs=1e-12)


def test_ssim_of_one_pixel_in_closed_form():
    # A 1x1 image sees only the window centre w0: μ = w0 x, σ² = w0 (1 - w0) x², σ_pg likewise.
    k = np.exp(-(np.arange(11) - 5) ** 2 / 4.5)
    w0 = (1 / k.sum()) ** 2
    p, g = np.array([[[0.2, 0.5, 0.9]]]), np.array([[[0.4, 0.5, 0.1]]])
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    v = w0 * (1 - w0)
    vals = [((2 * w0 ** 2 * a * b + C1) * (2 * v * a * b + C2))
            / ((w0 ** 2 * (a * a + b * b) + C1) * (v * (a * a + b * b) + C2))
            for a, b in zip(p.ravel(), g.ravel())]
    assert ssim(p, g) == pytest.approx(np.mean(vals), abs=1e-12)
