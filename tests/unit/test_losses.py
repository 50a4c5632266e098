"""Training losses with hand-computed answers."""

import math
import sys

import numpy as np
import torch

from wm_core.training.losses import (camera_encoding, camera_loss, depth_gradient_consistency, load_lpips, masked_l1,
                                     masked_lpips, normal_angle_loss, normals_from_depth, regression_loss)


def field(B=1, S=2, H=12, W=16, C=3, seed=0):
    return torch.randn(B, S, H, W, C, generator=torch.Generator().manual_seed(seed))


def test_regression_loss_known_values():
    gt = field()
    valid = torch.ones(gt.shape[:-1], dtype=torch.bool)
    ones = torch.ones(gt.shape[:-1])
    assert regression_loss(gt, gt, ones, valid).item() == 0.0
    offset = torch.tensor([0.3, 0.0, -0.4])  # |offset| = 0.5 everywhere; gradients unchanged
    assert math.isclose(regression_loss(gt + offset, gt, ones, valid).item(), 0.5, rel_tol=1e-6)
    twos = 2 * ones
    expected = 2 * 0.5 - 0.2 * math.log(2)
    assert math.isclose(regression_loss(gt + offset, gt, twos, valid).item(), expected, rel_tol=1e-6)
    nothing = torch.zeros_like(valid)
    assert regression_loss(gt + offset, gt, ones, nothing).item() == 0.0


def test_regression_loss_sees_gradients():
    gt = field()
    valid = torch.ones(gt.shape[:-1], dtype=torch.bool)
    ramp = torch.arange(16.0).view(1, 1, 1, 16, 1) * torch.tensor([0.1, 0.0, 0.0])  # grad x = 0.1 per pixel
    loss = regression_loss(gt + ramp, gt, torch.ones(gt.shape[:-1]), valid, scales=(1,))
    residual = (ramp.norm(dim=-1)).mean().item()
    # residual term + mean |grad x| (0.1) and |grad y| (0) averaged over the two directions
    assert math.isclose(loss.item(), residual + (0.1 + 0.0) / 2, rel_tol=1e-5)


def test_camera_encoding_and_loss():
    c2w = torch.eye(4)[None]
    c2w[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
    K = torch.tensor([[[32.0, 0, 32], [0, 24.0, 24], [0, 0, 1]]])
    enc = camera_encoding(c2w, K, height=48, width=64)
    np.testing.assert_allclose(enc[0, :3].numpy(), [-1, -2, -3], atol=1e-6)  # w2c translation
    np.testing.assert_allclose(enc[0, 3:7].numpy(), [0, 0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(enc[0, 7:].numpy(), [math.pi / 2, math.pi / 2], atol=1e-6)  # fx = W/2 -> 90 deg
    assert camera_loss([enc, enc], enc).item() == 0.0
    off = enc + 0.2  # Huber with delta 1 on |0.2|: 0.5 * 0.04 per entry; weights 0.8 (first step) + 1 (last)
    assert math.isclose(camera_loss([off, off], enc).item(), (0.8 + 1.0) * 0.02, rel_tol=1e-5)


def test_pseudo_normals_of_planes():
    H, W = 10, 12
    K = torch.tensor([[[20.0, 0, 6], [0, 20.0, 5], [0, 0, 1]]])
    flat = torch.full((1, H, W), 3.0)
    n, ok = normals_from_depth(flat, K, torch.ones(1, H, W, dtype=torch.bool))
    np.testing.assert_allclose(n[ok].numpy(), np.tile([0, 0, -1.0], (int(ok.sum()), 1)), atol=1e-6)
    assert not ok[:, 0].any() and not ok[:, :, -1].any() and ok[:, 1:-1, 1:-1].all()
    # A plane z = 3 + 0.5 x (camera frame): normal ∝ (0.5, 0, -1), facing the camera.
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    a = (u - 6) / 20.0
    tilted = (3.0 / (1 - 0.5 * a))[None]
    n, ok = normals_from_depth(tilted, K, torch.ones(1, H, W, dtype=torch.bool))
    expected = np.array([0.5, 0.0, -1.0]) / math.sqrt(1.25)
    np.testing.assert_allclose(n[ok].numpy(), np.tile(expected, (int(ok.sum()), 1)), atol=1e-5)


def test_normal_angle_loss():
    a = torch.tensor([[0.0, 0.0, -1.0]] * 4)
    b = torch.tensor([[1.0, 0.0, 0.0]] * 4)
    valid = torch.ones(4, dtype=torch.bool)
    assert math.isclose(normal_angle_loss(a, b, valid).item(), math.pi / 2, rel_tol=1e-6)
    assert normal_angle_loss(a, a, valid).item() < 0.05  # acos(0.999): the clamp keeps gradients finite


def test_masked_l1_and_consistency():
    pred, gt = torch.zeros(2, 4, 5, 3), torch.full((2, 4, 5, 3), 0.25)
    mask = torch.zeros(2, 4, 5, dtype=torch.bool)
    mask[0, :2] = True
    assert math.isclose(masked_l1(pred, gt, mask).item(), 0.75, rel_tol=1e-6)
    reference = torch.rand(2, 8, 8)
    conf = torch.rand(2, 8, 8)
    assert depth_gradient_consistency(reference + 1.0, reference, conf).item() < 1e-6  # offsets have no gradient
    ramp = reference + torch.arange(8.0) * 0.1
    assert depth_gradient_consistency(ramp, reference, torch.ones(2, 8, 8)).item() > 0.04


def test_camera_loss_masks_frames_one_by_one():
    """ODDITY-T4 fixed: a frame without enough valid pixels drops out on its own, wherever it is."""
    target = torch.zeros(1, 3, 9)
    pred = target.clone()
    pred[0, 0] += 0.2  # only the first frame is wrong
    both = camera_loss([pred], target)
    assert math.isclose(both.item(), 0.5 * 0.04 / 3, rel_tol=1e-5)  # Huber over all 3 frames
    assert camera_loss([pred], target, torch.tensor([[False, True, True]])).item() == 0.0
    assert math.isclose(camera_loss([pred], target, torch.tensor([[True, False, False]])).item(), 0.02, rel_tol=1e-5)
    none = camera_loss([pred.requires_grad_()], target, torch.zeros(1, 3, dtype=torch.bool))
    assert none.item() == 0.0 and none.requires_grad


def test_lpips_is_off_without_local_weights_and_says_why(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "lpips", None)  # as on a machine without the package
    module, status = load_lpips()
    assert module is None and "lpips package is not installed" in status


def test_masked_lpips_averages_the_map_over_the_mask():
    spatial = lambda a, b: (a - b).abs().mean(dim=1, keepdim=True)  # any [N,1,H,W] distance map
    pred, gt = torch.zeros(1, 4, 4, 3), torch.zeros(1, 4, 4, 3)
    pred[0, :2] = 1.0  # top half differs by 2 in the [-1, 1] range the network sees
    mask = torch.zeros(1, 4, 4, dtype=torch.bool)
    mask[0, 1:3] = True  # one differing row, one equal row
    assert math.isclose(masked_lpips(spatial, pred, gt, mask).item(), 1.0)
