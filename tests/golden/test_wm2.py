"""WorldMirror 2.0 as a configuration of the one model (SPEC-WM2): structure, loading, and the
stages of its forward pass against the wm2_public fixtures (rtol = atol = 1e-4, FORMAT.md)."""

import json
from functools import lru_cache

import numpy as np
import pytest
import torch

import wm_core
from golden import GOLDEN, SHARED, hf_layout, load_case, views_of, flags_of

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
                {"enable_bf16": 1}, {"version": "worldmirror-3.0"}, {"rope_normalize_coords": "mean"}):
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
    sin, cos = rope.grid_tables(grid_h, grid_w, torch.float32, "cpu")
    np.testing.assert_allclose(sin.numpy(), case["inter_rope_sin"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(cos.numpy(), case["inter_rope_cos"], rtol=1e-4, atol=1e-4)
