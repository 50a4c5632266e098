"""Default configuration = the official checkpoint layout; structural invariants of the model."""

import dataclasses
import subprocess
import sys

import numpy as np
import torch

from paths import REPO
import wm_core
from golden import SHARED, load_case, model, views_of
from wm_core.models.priors import normalize_pose_prior


def official_tensors():
    rows = {}
    for line in (SHARED / "reference" / "state_dict_full.tsv").read_text().splitlines()[1:]:
        if line and not line.startswith("#"):
            name, shape, _dtype, _numel = line.split("\t")
            rows[name] = tuple(int(x) for x in shape.strip("[]").split(",") if x.strip())
    return rows


def test_default_config_has_official_state_dict_names_and_shapes():
    m = wm_core.build_model({}, device="meta")  # no 5 GB allocation
    mine = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    official = official_tensors()
    assert len(official) == 1544
    assert sorted(set(official) - set(mine)) == [], "missing tensors"
    assert sorted(set(mine) - set(official)) == [], "unexpected tensors"
    assert {k: v for k, v in mine.items() if official[k] != v} == {}
    assert sum(p.numel() for p in m.parameters()) == 1_263_337_002


def test_flat_official_kwargs_equal_fixture_form():
    flat = {"img_size": 518, "embed_dim": 1024, "enable_gs": True, "patch_embed": "dinov2_vitl14_reg"}
    a = wm_core.parse_config(flat)
    b = wm_core.parse_config({"worldmirror": flat, "overrides": {}})
    assert a == b == wm_core.parse_config(None)


def test_import_wm_core_does_not_import_torch():
    code = "import sys, wm_core; wm_core.parse_config({}); assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_pose_prior_uses_robust_quantiles_above_ten_views():
    """S > 10: centres are bounded by the 5 %/95 % quantiles (linear), checked against numpy."""
    rng = np.random.default_rng(1)
    c2w = np.tile(np.eye(4), (1, 12, 1, 1))
    c2w[0, :, :3, 3] = rng.normal(0, 2, (12, 3))
    c2w[0, 3, :3, 3] = [50, -40, 30]  # an outlier, clamped to [0, 1]
    vec = normalize_pose_prior(torch.from_numpy(c2w).float()).numpy()
    t = c2w[0, :, :3, 3]
    lo, hi = np.quantile(t, 0.05, axis=0), np.quantile(t, 0.95, axis=0)
    scale = np.max(hi - lo) / 0.8
    expected = np.clip((t - (lo + hi) / 2) / scale + 0.5, 0, 1)
    np.testing.assert_allclose(vec[0, :, :3], expected, atol=1e-5)
    np.testing.assert_allclose(vec[0, :, 3:], np.tile([0, 0, 0, 1.0], (12, 1)), atol=1e-6)


def test_batch_items_are_independent():
    """A batch of 2 gives exactly what each item gives alone (priors are normalised per item)."""
    case = load_case("public", "cases_n3_all.npz")
    views = views_of(case)
    other = {k: v.flip(1).contiguous() for k, v in views.items()}  # a different second item
    both = {k: torch.cat([views[k], other[k]]) for k in views}
    m = model("public")
    with torch.no_grad():
        batched = m(both, cond_flags=[1, 1, 1])
        singles = [m(v, cond_flags=[1, 1, 1]) for v in (views, other)]
    for key in ("camera_poses", "depth", "pts3d", "normals", "gs_depth"):
        np.testing.assert_allclose(batched[key].numpy(), torch.cat([s[key] for s in singles]).numpy(),
                                   rtol=1e-4, atol=1e-4, err_msg=key)
    for b in range(2):
        assert batched["splats"][b]["means"].shape == singles[b]["splats"][0]["means"].shape


def test_dense_heads_chunking_is_numerically_irrelevant():
    case = load_case("public", "cases_n3_none.npz")
    views = {"img": views_of(case)["img"].repeat(1, 3, 1, 1, 1)}  # 9 views: more than one chunk of 8
    m = model("public")
    with torch.no_grad():
        chunked = m(views)
        for head in (m.pts_head, m.depth_head, m.norm_head, m.gs_head):
            head.frames_chunk_size = 2
        try:
            small = m(views)
        finally:
            for head in (m.pts_head, m.depth_head, m.norm_head, m.gs_head):
                head.frames_chunk_size = m.config.dpt.frames_chunk_size
    for key in ("depth", "pts3d", "normals", "gs_depth_conf"):
        np.testing.assert_allclose(chunked[key].numpy(), small[key].numpy(), rtol=1e-5, atol=1e-6)


def test_caller_tensors_are_not_modified():
    case = load_case("public", "cases_n3_all.npz")
    views = views_of(case)
    views["camera_poses"][0, 1, 0, 3] = float("nan")
    views["depthmap"][0, 0, 0, 0] = float("inf")
    before = {k: v.clone() for k, v in views.items()}
    with torch.no_grad():
        out = model("public")(views, cond_flags=[1, 1, 1])
    for k in views:
        torch.testing.assert_close(views[k], before[k], equal_nan=True)
    assert torch.isfinite(out["depth"]).all()


def test_config_records_every_hard_coded_hyper_parameter():
    cfg = wm_core.parse_config({})
    assert cfg.aggregator.intermediate_idxs == (4, 11, 17, 23) and cfg.aggregator.rope_freq == 100
    assert cfg.camera_head.num_iterations == 4 and cfg.dpt.hidden_features == 32
    assert cfg.gs_feature_dim == cfg.gs_dim == 256 and cfg.gs_renderer.voxel_size == 0.002
    round_trip = wm_core.parse_config(cfg.to_dict())
    assert round_trip == cfg and dataclasses.is_dataclass(round_trip)
