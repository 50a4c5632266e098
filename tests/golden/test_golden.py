"""The model reproduces every output of the official code on the golden fixtures (fp32, CPU)."""

import numpy as np
import pytest
import torch

from golden import DENSE_KEYS, SPLAT_KEYS, cases, flags_of, load_case, model, views_of
from wm_core.heads.gaussian_head import unproject_depth, voxel_merge
from wm_core.layers.rope import patch_positions
from wm_core.models.priors import normalize_depth_prior, normalize_intrinsics_prior, normalize_pose_prior

TOL = dict(rtol=1e-4, atol=1e-4)


def match_splats(mine: dict, ref: dict):
    """Compare merged Gaussians as sets, each reference Gaussian paired with our nearest centre
    (float64 distances). A centre within rounding of a voxel boundary may land in the neighbouring
    voxel: that one reassignment changes the count by at most one and the two voxels it touches;
    every other Gaussian must match at 1e-4."""
    a, b = mine["means"].double(), torch.from_numpy(ref["means"]).double()
    assert abs(len(a) - len(b)) <= 1, f"{len(a)} Gaussians after the merge, official {len(b)}"
    dist, nearest = torch.cat([torch.cdist(b[i:i + 2048], a) for i in range(0, len(b), 2048)]).min(dim=1)
    close = torch.ones(len(b), dtype=torch.bool)
    for key in SPLAT_KEYS:
        diff = (mine[key][nearest].double() - torch.from_numpy(ref[key]).double()).abs()
        close &= (diff <= 1e-4 + 1e-4 * torch.from_numpy(ref[key]).double().abs()).reshape(len(b), -1).all(dim=1)
    assert (~close).sum() <= 2, f"{int((~close).sum())} of {len(b)} merged Gaussians differ (max distance "\
                                f"{dist.max():.2e})"
    assert torch.unique(nearest[close]).numel() == int(close.sum()), "Gaussian centres do not pair up one to one"


@pytest.mark.parametrize("set_name,file", cases())
def test_outputs_match_official(set_name, file):
    case = load_case(set_name, file)
    with torch.no_grad():
        pred = model(set_name)(views_of(case), cond_flags=flags_of(case))
    for key in DENSE_KEYS:
        np.testing.assert_allclose(pred[key].numpy(), case["out_" + key], **TOL, err_msg=key)
    B = case["in_img"].shape[0]
    assert len(pred["splats"]) == B
    for b in range(B):
        ref = {k: case[f"out_splats_b{b}_{k}"] for k in SPLAT_KEYS}
        match_splats(pred["splats"][b], ref)


@pytest.mark.parametrize("set_name,file", cases())
def test_gaussians_before_the_merge_match_official(set_name, file):
    """The per-pixel Gaussians, element by element, before any voxel assignment."""
    case = load_case(set_name, file)
    with torch.no_grad():
        pred = model(set_name)(views_of(case), cond_flags=flags_of(case), merge_gaussians=False)
    for b, splats in enumerate(pred["splats"]):
        for key in ("means", "quats", "scales", "opacities"):
            ref = case[f"inter_splats_raw_{key}"][b]
            np.testing.assert_allclose(splats[key].numpy().reshape(ref.shape), ref, **TOL, err_msg=key)


@pytest.mark.parametrize("set_name,file", cases())
def test_intermediates_match_official(set_name, file):
    """Stage by stage: encoder tokens, aggregator levels, camera refinement steps, Gaussian parameters."""
    case = load_case(set_name, file)
    m = model(set_name)
    agg = m.visual_geometry_transformer
    img, priors = m.check_inputs(views_of(case), flags_of(case))
    B, S, _, H, W = img.shape
    views = views_of(case)
    if "inter_prior_pose_vec" in case:
        np.testing.assert_allclose(normalize_pose_prior(views["camera_poses"]).numpy(), case["inter_prior_pose_vec"], **TOL)
    if "inter_prior_rays" in case:
        np.testing.assert_allclose(normalize_intrinsics_prior(views["camera_intrs"], H, W).numpy(),
                                   case["inter_prior_rays"], **TOL)
    if "inter_prior_depth_norm" in case:
        np.testing.assert_allclose(normalize_depth_prior(views["depthmap"], H, W).numpy(),
                                   case["inter_prior_depth_norm"], **TOL)
    pos = patch_positions(B * S, H // 14, W // 14, agg.patch_start_idx, "cpu")
    np.testing.assert_array_equal(pos.numpy(), case["inter_rope_pos"])
    with torch.no_grad():
        mean = img.new_tensor([0.485, 0.456, 0.406]).view(1, 1, 3, 1, 1)
        std = img.new_tensor([0.229, 0.224, 0.225]).view(1, 1, 3, 1, 1)
        patches = agg.patch_embed(((img - mean) / std).flatten(0, 1))
        np.testing.assert_allclose(patches.numpy(), case["inter_patch_tokens"], **TOL)
        tokens = agg(img, priors)
        np.testing.assert_allclose(torch.stack(tokens).numpy(), case["inter_token_list"], **TOL)
        steps = m.cam_head(tokens[-1])
        np.testing.assert_allclose(torch.stack(steps).numpy(), case["inter_cam_seq"], **TOL)
        _, _, gs_feat = m.gs_head(tokens, img, agg.patch_start_idx)
        if "inter_gs_feat" in case:
            np.testing.assert_allclose(gs_feat.numpy(), case["inter_gs_feat"], **TOL)
        raw = m.gs_renderer.raw_params(gs_feat)
        np.testing.assert_allclose(raw.numpy(), case["inter_gs_params_raw"], **TOL)
        gs_depth = torch.from_numpy(case["out_gs_depth"][..., 0])
        c2w, K = torch.from_numpy(case["out_camera_poses"]), torch.from_numpy(case["out_camera_intrs"])
        means = unproject_depth(gs_depth, c2w, K).reshape(B, -1, 3)
        np.testing.assert_allclose(means.numpy(), case["inter_splats_raw_means"], **TOL)
    assert agg.patch_start_idx == int(case["inter_patch_start_idx"])


@pytest.mark.parametrize("set_name,file", cases())
@pytest.mark.parametrize("voxel", ["0p05", "0p25"])
def test_voxel_merge_reproduces_official_prune(set_name, file, voxel):
    case = load_case(set_name, file)
    B, S, _, H, W = case["in_img"].shape
    rgb = case["in_img"].transpose(0, 1, 3, 4, 2).reshape(B, S * H * W, 1, 3)
    for b in range(B):
        raw = {k: torch.from_numpy(case[f"inter_splats_raw_{k}"][b]) for k in
               ("means", "quats", "scales", "opacities", "weights")}
        sh = torch.from_numpy((rgb[b] - 0.5) / 0.28209479177387814 + case["inter_splats_raw_residual_sh"][b])
        merged = voxel_merge(sh=sh, voxel_size=float(voxel.replace("p", ".")), **raw)
        for key in SPLAT_KEYS:
            ref = case[f"prune_v{voxel}_b{b}_{key}"]
            assert merged[key].shape == ref.shape, key
            np.testing.assert_allclose(merged[key].numpy(), ref, rtol=1e-5, atol=1e-5, err_msg=key)
