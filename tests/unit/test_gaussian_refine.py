"""Refining Gaussians (wm_core.reconstruction.gaussian_refine) on a small scene drawn by the
renderer itself: known Gaussians seen by five cameras, four to refine against, one held out."""

import numpy as np
import pytest
import torch

from wm_core.evaluation import metrics
from wm_core.reconstruction.gaussian_refine import (GRAD_THRESHOLD, MIN_OPACITY, PERCENT_DENSE, SPLIT_SHRINK,
                                                    RefineError, RefineOptions, _densify, _Gaussians,
                                                    photometric_loss, refine_gaussians, ssim_map, view_order)
from wm_core.render import render

W, H = 48, 36


def look_at(centre, target=(0.0, 0.0, 0.0)):
    """OpenCV camera-to-world looking from ``centre`` at ``target`` (y down)."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    c2w[:3, 3] = centre
    return c2w


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    n = 300
    quats = rng.normal(size=(n, 4))
    truth = {"means": rng.uniform(-0.6, 0.6, (n, 3)), "scales": rng.uniform(0.03, 0.09, (n, 3)),
             "quats": quats / np.linalg.norm(quats, axis=1, keepdims=True), "opacities": rng.uniform(0.5, 0.95, n),
             "sh_dc": rng.normal(0, 1.2, (n, 3))}
    angles = np.radians([-30, -10, 10, 30, 0])
    c2w = np.stack([look_at(np.array([3 * np.sin(a), -0.3 + 0.6 * (a > 0), -3 * np.cos(a)])) for a in angles])
    K = np.tile(np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]]), (5, 1, 1))
    images = np.round(draw(truth, c2w, K) * 255).astype(np.uint8)
    start = {**truth, "means": truth["means"] + rng.normal(0, 0.03, (n, 3)),
             "sh_dc": truth["sh_dc"] + rng.normal(0, 0.8, (n, 3)), "opacities": np.full(n, 0.4)}
    return truth, start, images, c2w, K


def draw(g, c2w, K):
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32))
    with torch.no_grad():
        rgb = render(t(g["means"]), t(g["quats"]), t(g["scales"]), t(g["opacities"]), t(g["sh_dc"]),
                     torch.linalg.inv(t(c2w)), t(K), W, H, sh_degree=0)[0]
    return rgb.clamp(0, 1).numpy()


def mean_psnr(g, images, c2w, K):
    return np.mean([metrics.psnr(r, im / 255.0) for r, im in zip(draw(g, c2w, K), images)])


def test_ssim_map_is_the_evaluation_ssim():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 1, (2, 20, 26, 3))
    b = 0.6 * a + 0.4 * b
    mask = np.ones((20, 26), bool)
    mask[:, :5] = False
    ours = ssim_map(torch.tensor(a * mask[..., None])[None], torch.tensor(b * mask[..., None])[None])[0].numpy()
    assert (ours * mask[..., None]).sum() / (3 * mask.sum()) == pytest.approx(metrics.ssim(a, b, mask), abs=1e-9)
    same = photometric_loss(torch.tensor(a)[None], torch.tensor(a)[None], torch.ones(1, 20, 26, dtype=torch.bool))
    assert float(same) == pytest.approx(0.0, abs=1e-9)
    l1 = np.abs(a - b)[mask].mean()
    loss = photometric_loss(torch.tensor(a)[None], torch.tensor(b)[None], torch.tensor(mask)[None])
    assert float(loss) == pytest.approx(0.8 * l1 + 0.2 * (1 - metrics.ssim(a, b, mask)), rel=1e-6)


def test_refinement_fits_the_views_and_improves_a_held_out_one(scene):
    truth, start, images, c2w, K = scene
    train = slice(0, 4)
    refined, report = refine_gaussians(start, images[train], c2w[train], K[train], np.ones((4, H, W), bool),
                                       RefineOptions(120))
    before_train, after_train = mean_psnr(start, images[train], c2w[train], K[train]), mean_psnr(refined, images[train], c2w[train], K[train])
    before_novel, after_novel = mean_psnr(start, images[4:], c2w[4:], K[4:]), mean_psnr(refined, images[4:], c2w[4:], K[4:])
    assert after_train > before_train + 6
    assert after_novel > before_novel + 4
    assert report["psnr_before"] == pytest.approx(before_train, abs=0.05)
    assert report["psnr_after"] == pytest.approx(after_train, abs=0.05)
    assert report["iterations_done"] == 120 and report["stopped"] is None and report["rasteriser"] == "pytorch"
    assert report["loss_last"] < report["loss_first"]
    assert np.allclose(np.linalg.norm(refined["quats"], axis=1), 1, atol=1e-5)
    assert refined["opacities"].min() > 0 and refined["opacities"].max() < 1 and refined["scales"].min() > 0


def test_stopping_early_keeps_what_a_shorter_run_makes(scene):
    _, start, images, c2w, K = scene
    inside = np.ones((4, H, W), bool)
    inside[:, :, :6] = False  # pad borders are not compared
    short, _ = refine_gaussians(start, images[:4], c2w[:4], K[:4], inside, RefineOptions(7, seed=2))
    polls = []
    stopped, report = refine_gaussians(start, images[:4], c2w[:4], K[:4], inside, RefineOptions(30, seed=2),
                                       stop=lambda: polls.append(1) or len(polls) >= 7)
    assert report["iterations_done"] == 7 and "stopped after iteration 7 of 30" in report["stopped"]
    for name in short:
        np.testing.assert_array_equal(stopped[name], short[name])
    assert list(view_order(4, 7, 2)) == list(view_order(4, 30, 2)[:7])
    assert sorted(view_order(4, 8, 2)[:4]) == [0, 1, 2, 3]  # each view once per epoch


def test_a_non_finite_loss_stops_with_the_state_before_it(scene):
    _, start, images, c2w, K = scene
    bad = {**start, "sh_dc": start["sh_dc"].copy()}
    bad["sh_dc"][0] = np.nan
    refined, report = refine_gaussians(bad, images[:4], c2w[:4], K[:4], np.ones((4, H, W), bool), RefineOptions(5))
    assert report["iterations_done"] == 0 and "not finite at iteration 1" in report["stopped"]
    np.testing.assert_allclose(refined["means"], bad["means"], atol=1e-6)


def test_densify_clones_small_splits_large_prunes_faint_and_keeps_adam_in_step():
    n = 6
    g = _Gaussians({"means": np.zeros((n, 3)), "scales": np.array([[0.001] * 3, [0.5] * 3, [0.001] * 3,
                                                                     [0.5] * 3, [0.001] * 3, [0.001] * 3]),
                    "quats": np.tile([1.0, 0, 0, 0], (n, 1)), "opacities": [0.5, 0.5, 0.5, 0.5, 0.001, 0.5],
                    "sh_dc": np.arange(3 * n, dtype=float).reshape(n, 3)}, torch.device("cpu"), extent=1.0)
    sum(t.sum() for t in g.renderable()).backward()  # give Adam a state to carry
    g.optimizer.step()
    grad = torch.tensor([1.0, 1.0, 0.0, 0.0, 0.0, 0.0]) * 2 * GRAD_THRESHOLD
    counts = _densify(g, grad, 1.0, limit=100, generator=torch.Generator().manual_seed(0))
    # 0 (small, hot) cloned; 1 (large, hot) split in two; 4 (faint) pruned; 2, 3, 5 kept
    assert counts == {"cloned": 1, "split": 1, "pruned": 1}
    assert len(g) == 6 - 1 - 1 + 1 + 2
    colours = g.params["sh_dc"].detach().numpy()
    assert sorted(np.round(colours[:, 0]).tolist()) == [0, 0, 3, 3, 6, 9, 15]  # after one small Adam step
    halves = np.flatnonzero(np.round(colours[:, 0]) == 3)
    scales = torch.exp(g.params["log_scales"]).detach().numpy()
    np.testing.assert_allclose(scales[halves], 0.5 / SPLIT_SHRINK, rtol=0.01)  # (the Adam step)
    assert not np.allclose(g.params["means"].detach().numpy()[halves[0]], 0)  # drawn from the parent
    assert 0.5 > PERCENT_DENSE and torch.sigmoid(g.params["opacity_logits"]).min() >= MIN_OPACITY
    for group in g.optimizer.param_groups:
        state = g.optimizer.state[group["params"][0]]
        assert state["exp_avg"].shape == group["params"][0].shape
        assert torch.count_nonzero(state["exp_avg_sq"][-3:]) == 0  # the new ones start with zero moments
    sum(t.sum() for t in g.renderable()).backward()
    g.optimizer.step()  # the resized parameters keep optimising
    limited = _Gaussians({"means": np.zeros((4, 3)), "scales": np.full((4, 3), 0.001), "quats": np.tile([1.0, 0, 0, 0], (4, 1)),
                          "opacities": np.full(4, 0.5), "sh_dc": np.zeros((4, 3))}, torch.device("cpu"), extent=1.0)
    counts = _densify(limited, torch.tensor([1.0, 3.0, 2.0, 0.0]) * GRAD_THRESHOLD, 1.0, limit=6,
                      generator=torch.Generator().manual_seed(0))
    assert counts["cloned"] == 2 and len(limited) == 6  # the budget goes to the largest gradients


def test_render_meta_gives_the_screen_gradient_of_visible_gaussians():
    means = torch.tensor([[0.0, 0.0, 2.0], [0.3, 0.0, 2.0], [0.0, 0.0, -2.0]], requires_grad=True)
    args = (torch.tensor([[1.0, 0, 0, 0]] * 3), torch.full((3, 3), 0.05), torch.full((3,), 0.8), torch.rand(3, 3))
    K = torch.tensor([[[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]]])
    rgb, _, _, meta = render(means, *args, torch.eye(4)[None], K, 32, 24, return_meta=True)
    rgb.sum().backward()
    assert meta["visible"].tolist() == [[True, True, False]]  # the third is behind the camera
    assert meta["means2d"][0, 0].tolist() == pytest.approx([16.0, 12.0])
    grad = meta["means2d"].grad[0]
    assert grad[:2].abs().sum() > 0 and grad[2].abs().sum() == 0


@pytest.mark.parametrize("count", [0, -3, True, 2.5])
def test_bad_iteration_counts_are_refused(count):
    with pytest.raises(RefineError, match="whole number >= 1"):
        RefineOptions(count).check()
