"""WorldMirror 2.0 as a configuration of the one model (SPEC-WM2): structure, loading, and the
stages of its forward pass against the wm2_public fixtures (rtol = atol = 1e-4, FORMAT.md)."""

import json
from functools import lru_cache

import numpy as np
import pytest
import torch

import wm_core
from golden import GOLDEN, SHARED, flags_of, hf_layout, load_case, views_of
from wm_core.heads.gaussian_head import voxel_merge
from wm_core.layers.rope import NormalizedRotaryEmbedding2D, patch_positions
from wm_core.reconstruction.select import GAUSSIAN_KEYS, merge_gaussians

WM2 = "wm2_public"
WM2_CASES = [c["file"] for c in json.loads((GOLDEN / WM2 / "manifest.json").read_text())["cases"]]


def reference_tensors(file: str) -> dict:
    rows = {}
    for line in (SHARED / "reference" / file).read_text().splitlines()[1:]:
        if line and not line.startswith("#") and not line.startswith("name\t"):
            name, shape, _dtype, _numel = line.split("\t")
            rows[name] = tuple(int(x) for x in shape.strip("[]").split(",") if x.strip())
    return rows


@lru_cache(maxsize=None)
def wm2_model():
    m = wm_core.build_model(json.loads((GOLDEN / WM2 / "config.json").read_text()))
    return wm_core.load_weights(m, GOLDEN / WM2 / "weights.safetensors")


@pytest.mark.parametrize("config", [{"version": "worldmirror-2.0"}, {"model_size": "large"},
                                    {"version": "worldmirror-2.0", "worldmirror": {}, "overrides": {}}])
def test_default_wm2_has_official_state_dict_names_and_shapes(config):
    m = wm_core.build_model(config, device="meta")
    assert m.config.version == "worldmirror-2.0"
    mine = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    official = reference_tensors("state_dict_wm2.tsv")
    assert len(official) == 1593
    assert sorted(set(official) - set(mine)) == []
    assert sorted(set(mine) - set(official)) == []
    assert {k: v for k, v in mine.items() if official[k] != v} == {}
    assert sum(p.numel() for p in m.parameters()) == 1_263_337_068


def test_wm1_default_is_unchanged_by_the_version_field():
    cfg = wm_core.parse_config({})
    assert cfg.version == "worldmirror-1.0" and not cfg.enable_depth_mask and not cfg.aggregator.normalized_rope
    assert wm_core.parse_config(cfg.to_dict()) == cfg


def test_wm2_presets_and_type_checks():
    small = wm_core.parse_config({"model_size": "small", "patch_embed": "dinov2_vits14_reg", "embed_dim": 1})
    assert (small.embed_dim, small.gs_dim, small.aggregator.num_heads) == (384, 128, 6)  # the preset wins
    assert small.aggregator.intermediate_idxs == (2, 5, 8, 11)
    custom = wm_core.parse_config(json.loads((GOLDEN / WM2 / "config.json").read_text()))
    assert (custom.embed_dim, custom.aggregator.depth, custom.aggregator.intermediate_idxs) == (48, 5, (1, 2, 3, 4))
    assert wm_core.parse_config(custom.to_dict()) == custom
    for bad in ({"model_size": "huge"}, {"normalized_rope": "yes"}, {"rope_base": "100"}, {"sp_size": 1.5},
                {"enable_bf16": 1}, {"version": "worldmirror-3.0"}, {"rope_normalize_coords": "mean"}, {"sp_size": 0},
                {"depth": 0}):
        with pytest.raises(wm_core.ConfigError):
            wm_core.parse_config(bad)


def test_fixture_model_loads_strictly_and_knows_its_version(tmp_path):
    assert wm2_model().config.version == "worldmirror-2.0"
    m = wm_core.load_pretrained(hf_layout(tmp_path / "hf", WM2))
    assert m.config.version == "worldmirror-2.0"
    # save_pretrained drops the recomputable periods; loading recomputes them
    again = wm_core.load_pretrained(wm_core.save_pretrained(m, tmp_path / "saved"))
    assert again.config == m.config
    for k, v in m.state_dict().items():
        assert torch.equal(v, again.state_dict()[k]), k


@pytest.mark.parametrize("file", WM2_CASES)
def test_normalized_rope_tables(file):
    case = load_case(WM2, file)
    rope = wm2_model().visual_geometry_transformer.rope
    grid_h, grid_w = case["inter_rope_grid_hw"].tolist()
    sin, cos = rope.grid_tables(grid_h, grid_w, "cpu")
    np.testing.assert_allclose(sin.numpy(), case["inter_rope_sin"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(cos.numpy(), case["inter_rope_cos"], rtol=1e-4, atol=1e-4)


def _run_with_raw_outputs(case):
    """The forward pass plus each head's ``scratch.output_conv2`` output."""
    m, raw = wm2_model(), {}
    hooks = [getattr(m, name).scratch.output_conv2.register_forward_hook(
        lambda _m, _i, out, name=name: raw.setdefault(name, []).append(out)) for name in ("depth_head", "gs_head")]
    try:
        with torch.no_grad():
            out = m(views_of(case), flags_of(case))
    finally:
        for h in hooks:
            h.remove()
    return out, raw


@pytest.mark.parametrize("file", WM2_CASES)
def test_wm2_outputs_match_official(file):
    case = load_case(WM2, file)
    out, raw = _run_with_raw_outputs(case)
    tol = dict(rtol=1e-4, atol=1e-4)
    for name, key in (("depth_head", "inter_depth_head_raw"), ("gs_head", "inter_gs_head_raw")):
        np.testing.assert_allclose(torch.cat(raw[name]).numpy(), case[key], **tol, err_msg=key)
    dense = [k for k in case if k.startswith("out_") and not k.startswith("out_splats_")]
    assert {"out_depth_mask", "out_gs_depth_mask_logits"} <= set(dense)
    for k in dense:
        np.testing.assert_allclose(out[k[4:]].numpy(), case[k], **tol, err_msg=k)
    for b, splats in enumerate(out["splats"]):  # per pixel (2.0 does not merge in the model)
        assert set(splats) == {k.split("_", 3)[3] for k in case if k.startswith(f"out_splats_b{b}_")}
        for key, value in splats.items():
            np.testing.assert_allclose(value.numpy(), case[f"out_splats_b{b}_{key}"], **tol, err_msg=key)


@pytest.mark.parametrize("file", [f for f in WM2_CASES if "prune_v0p05_b0_means" in np.load(GOLDEN / WM2 / f).files])
@pytest.mark.parametrize("voxel", [0.05, 0.25])
def test_voxel_merge_reproduces_official_prune_gs(file, voxel):
    """2.0's model-side prune_gs has 1.0's arithmetic: voxel_merge on the stored per-pixel splats."""
    case, tag = load_case(WM2, file), f"v{voxel:g}".replace(".", "p")
    b = 0
    while f"prune_{tag}_b{b}_means" in case:
        splats = {k: torch.from_numpy(case[f"out_splats_b{b}_{k}"])
                  for k in ("means", "quats", "scales", "opacities", "sh", "weights")}
        merged = voxel_merge(voxel_size=voxel, **splats)
        for k in ("means", "sh", "opacities", "scales", "quats"):
            np.testing.assert_allclose(merged[k].numpy(), case[f"prune_{tag}_b{b}_{k}"], rtol=1e-4, atol=1e-4,
                                       err_msg=k)
        b += 1


@pytest.mark.parametrize("file", [f for f in WM2_CASES if "pipeprune_v0p05_b0_means" in np.load(GOLDEN / WM2 / f).files])
@pytest.mark.parametrize("voxel", [0.002, 0.05])
def test_pipeline_merge_reproduces_official_pipeline(file, voxel):
    """reconstruct's 2.0 merge (keep_unshared) is the official pipeline's: at 0.002 no voxel is shared in
    the stored cases and the Gaussians come back unchanged (pixel order, predicted opacities: W6)."""
    case, tag = load_case(WM2, file), f"v{voxel:g}".replace(".", "p")
    b = 0
    while f"pipeprune_{tag}_b{b}_means" in case:
        splats = {k: torch.from_numpy(case[f"out_splats_b{b}_{k}"]) for k in (*GAUSSIAN_KEYS, "weights")}
        n = len(splats["means"])
        merged = merge_gaussians(splats, np.ones(n, bool), voxel, lambda *_: None, keep_unshared=True)
        merged["colors"] = merged.pop("sh")[:, 0]
        for k in ("means", "scales", "quats", "colors", "opacities"):
            np.testing.assert_allclose(merged[k], case[f"pipeprune_{tag}_b{b}_{k}"], rtol=1e-4, atol=1e-4, err_msg=k)
        if voxel == 0.002:
            np.testing.assert_array_equal(merged["opacities"], case[f"out_splats_b{b}_opacities"])
        else:
            assert len(merged["means"]) < n
        b += 1


def test_wm2_switches_give_wm1_shaped_model():
    """enable_depth_mask=False and normalized_rope=False: 1.0's tensors (2-channel heads, no periods)."""
    m = wm_core.build_model({"version": "worldmirror-2.0", "enable_depth_mask": False, "normalized_rope": False},
                            device="meta")
    assert {k: tuple(v.shape) for k, v in m.state_dict().items()} == reference_tensors("state_dict_full.tsv")


@pytest.mark.parametrize("file", WM2_CASES)
def test_wm2_intermediates_match_official(file):
    """Stage by stage: RoPE positions and grid, encoder tokens, the 4 distinct aggregator levels,
    camera refinement steps, the GS feature map (with its mask logits before it)."""
    case, m = load_case(WM2, file), wm2_model()
    agg, tol = m.visual_geometry_transformer, dict(rtol=1e-4, atol=1e-4)
    img, priors = m.check_inputs(views_of(case), flags_of(case))
    B, S, _, H, W = img.shape
    pos = patch_positions(B * S, H // 14, W // 14, agg.patch_start_idx, "cpu")
    np.testing.assert_array_equal(pos.numpy(), case["inter_rope_pos"])
    assert [H // 14 + 1, W // 14 + 1] == case["inter_rope_grid_hw"].tolist()
    assert agg.patch_start_idx == int(case["inter_patch_start_idx"])
    with torch.no_grad():
        mean = img.new_tensor([0.485, 0.456, 0.406]).view(1, 1, 3, 1, 1)
        std = img.new_tensor([0.229, 0.224, 0.225]).view(1, 1, 3, 1, 1)
        np.testing.assert_allclose(agg.patch_embed(((img - mean) / std).flatten(0, 1)).numpy(),
                                   case["inter_patch_tokens"], **tol)
        tokens = agg(img, priors)
        np.testing.assert_allclose(torch.stack(tokens).numpy(), case["inter_token_list"], **tol)
        np.testing.assert_allclose(torch.stack(m.cam_head(tokens[-1])).numpy(), case["inter_cam_seq"], **tol)
        _, _, _, gs_feat = m.gs_head(tokens, img, agg.patch_start_idx)
        if "inter_gs_feat" in case:
            np.testing.assert_allclose(gs_feat.numpy(), case["inter_gs_feat"], **tol)


def test_rope_coordinate_options():
    """SPEC-WM2 §5.4: "max" / "min" divide both axes by the larger / smaller grid side; the
    augmentations act in training mode only."""
    for mode, size in (("separate", None), ("max", 4), ("min", 2)):
        rope = NormalizedRotaryEmbedding2D(100.0, 16, mode, shift=0.5, jitter=2.0, rescale=2.0).eval()
        coords = rope.cell_coords(2, 4, torch.float32, "cpu")
        ys, xs = (torch.arange(2) + 0.5), (torch.arange(4) + 0.5)
        expect_y = 2 * ys / (size or 2) - 1
        expect_x = 2 * xs / (size or 4) - 1
        torch.testing.assert_close(coords[:, 0], expect_y.repeat_interleave(4))
        torch.testing.assert_close(coords[:, 1], expect_x.repeat(2))
        assert not torch.equal(rope.train().cell_coords(2, 4, torch.float32, "cpu"), coords)


def test_wm2_bf16_keeps_the_official_fp32_islands_and_stays_close(tmp_path):
    """2.0 in bf16 (SPEC-WM2 §5.5 on the precision module's terms): every dense head's whole output_conv2
    (the mask logit is thresholded), the camera predictor and embeddings and the RoPE periods stay fp32;
    the caller's views are not converted (W9); outputs fp32 and close to the official fp32 ones."""
    fast = wm_core.load_pretrained(hf_layout(tmp_path / "m", WM2), dtype=torch.bfloat16)
    assert fast.visual_geometry_transformer.global_blocks[0].attn.qkv.weight.dtype == torch.bfloat16
    for head in ("depth_head", "gs_head", "pts_head", "norm_head"):
        assert {p.dtype for p in getattr(fast, head).scratch.output_conv2.parameters()} == {torch.float32}, head
        assert getattr(fast, head).scratch.output_conv1.weight.dtype == torch.bfloat16, head
    assert {p.dtype for p in fast.cam_head.param_predictor.parameters()} == {torch.float32}
    assert {p.dtype for p in fast.cam_head.param_embed.parameters()} == {torch.float32}
    assert fast.visual_geometry_transformer.rope.periods.dtype == torch.float32
    case = load_case(WM2, "cases_n3_all.npz")
    views = views_of(case)
    before = {k: v.clone() for k, v in views.items()}
    with torch.no_grad():
        out = fast(views, flags_of(case))
    for k, v in views.items():
        assert v.dtype == before[k].dtype and torch.equal(v, before[k]), k
    for key in ("depth", "pts3d", "normals", "camera_params", "gs_depth", "depth_mask_logits", "gs_depth_mask_logits"):
        ref = torch.from_numpy(case[f"out_{key}"])
        assert out[key].dtype == torch.float32
        rel = ((out[key] - ref).norm() / ref.norm()).item()
        assert 0 < rel < (0.05 if "logits" in key else 0.02), (key, rel)  # close, and really computed in bf16
    agree = ((out["gs_depth_mask"] > 0.45) == torch.from_numpy(case["out_gs_depth_mask"] > 0.45)).float().mean()
    assert agree > 0.98
