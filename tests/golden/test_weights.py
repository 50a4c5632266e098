"""Checkpoint loading: local files in every accepted layout, the hub path from a local cache, and
errors that name the file and the offending tensors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from paths import REPO
import wm_core
from golden import GOLDEN, load_case, views_of

PUBLIC = GOLDEN / "public"


def hf_dir(tmp_path: Path, config: dict, set_dir: Path = PUBLIC) -> Path:
    d = tmp_path / "model"
    d.mkdir()
    (d / "config.json").write_text(json.dumps(config))
    (d / "model.safetensors").symlink_to(set_dir / "weights.safetensors")
    return d


def fixture_config(set_dir: Path = PUBLIC) -> dict:
    return json.loads((set_dir / "config.json").read_text())


def depth_of(model):
    case = load_case("public", "cases_n1_none.npz")
    with torch.no_grad():
        return model(views_of(case))["depth"].numpy(), case["out_depth"]


def test_load_pretrained_from_hf_layout_directory(tmp_path):
    model = wm_core.load_pretrained(hf_dir(tmp_path, fixture_config()))
    assert not model.training and not any(p.requires_grad for p in model.parameters())
    mine, ref = depth_of(model)
    np.testing.assert_allclose(mine, ref, rtol=1e-4, atol=1e-4)


def test_load_pretrained_accepts_flat_official_config(tmp_path):
    """The released config.json holds the flat constructor kwargs (official hyper-parameters)."""
    flat = {"patch_embed": "conv", "embed_dim": 64, "gs_dim": 32, "enable_pts": False, "enable_depth": False,
            "enable_norm": False, "enable_gs": False}
    torch.manual_seed(0)
    original = wm_core.build_model(flat)
    for p in original.parameters():
        p.copy_(torch.randn_like(p) * 0.05)
    d = tmp_path / "flat"
    d.mkdir()
    (d / "config.json").write_text(json.dumps(flat))
    save_file({k: v.contiguous() for k, v in original.state_dict().items()}, str(d / "model.safetensors"))
    loaded = wm_core.load_pretrained(d)
    assert len(loaded.visual_geometry_transformer.frame_blocks) == 24  # official depth, from no overrides
    views = {"img": torch.rand(1, 2, 3, 28, 42)}
    with torch.no_grad():
        torch.testing.assert_close(loaded(views)["camera_params"], original(views)["camera_params"])


def test_load_pretrained_bfloat16(tmp_path):
    """Loaded straight into bf16, except exactly the layers the precision policy keeps in fp32."""
    model = wm_core.load_pretrained(hf_dir(tmp_path, fixture_config()), dtype=torch.bfloat16)
    kept = {id(p) for m in model.fp32_modules() for p in m.parameters()}
    for p in model.parameters():
        assert p.dtype == (torch.float32 if id(p) in kept else torch.bfloat16)
    assert sum(p.numel() for p in model.parameters() if p.dtype == torch.bfloat16) > \
        sum(p.numel() for p in model.parameters() if p.dtype == torch.float32)


def test_sharded_checkpoint(tmp_path):
    state = wm_core.load_weights(wm_core.build_model(fixture_config()), PUBLIC / "weights.safetensors").state_dict()
    names = sorted(state)
    d = tmp_path / "sharded"
    d.mkdir()
    (d / "config.json").write_text(json.dumps(fixture_config()))
    halves = {"a.safetensors": names[::2], "b.safetensors": names[1::2]}
    for file, keys in halves.items():
        save_file({k: state[k].contiguous() for k in keys}, str(d / file))
    weight_map = {k: f for f, keys in halves.items() for k in keys}
    (d / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    mine, ref = depth_of(wm_core.load_pretrained(d))
    np.testing.assert_allclose(mine, ref, rtol=1e-4, atol=1e-4)


def test_hub_id_resolves_from_local_hub_cache(tmp_path):
    """The real huggingface_hub path, offline, with the files placed in a hub cache."""
    pytest.importorskip("huggingface_hub")
    snapshot = tmp_path / "hub" / "models--tiny--worldmirror" / "snapshots" / ("0" * 40)
    snapshot.mkdir(parents=True)
    (snapshot / "config.json").write_text(json.dumps(fixture_config()))
    (snapshot / "model.safetensors").symlink_to(PUBLIC / "weights.safetensors")
    (snapshot.parents[1] / "refs").mkdir()
    (snapshot.parents[1] / "refs" / "main").write_text("0" * 40)
    code = ("import wm_core; m = wm_core.load_pretrained('tiny/worldmirror'); "
            "print(sum(p.numel() for p in m.parameters()))")
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(tmp_path / "hub"), HF_HOME=str(tmp_path / "home"))
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) == 1_152_290


def test_hub_id_not_available_says_which_files_to_put_where(tmp_path):
    code = "import wm_core; wm_core.load_pretrained('tencent/HunyuanWorld-Mirror')"
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(tmp_path / "empty"), HF_HOME=str(tmp_path / "home"))
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env | {"PYTHONPATH": str(REPO)},
                         capture_output=True, text=True)
    assert out.returncode != 0
    assert "config.json and model.safetensors" in out.stderr
    assert "https://huggingface.co/tencent/HunyuanWorld-Mirror" in out.stderr


def test_missing_checkpoint_path_is_named(tmp_path):
    missing = tmp_path / "nope" / "model.safetensors"
    with pytest.raises(wm_core.CheckpointError, match=f"{missing}: checkpoint file does not exist"):
        wm_core.load_weights(wm_core.build_model(fixture_config()), missing)
    with pytest.raises(wm_core.CheckpointError, match="no such folder"):
        wm_core.load_pretrained(tmp_path / "nope")


def test_directory_without_config_or_weights(tmp_path):
    with pytest.raises(wm_core.CheckpointError, match="no config.json"):
        wm_core.load_pretrained(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(fixture_config()))
    with pytest.raises(wm_core.CheckpointError, match="no model.safetensors"):
        wm_core.load_pretrained(tmp_path)


def test_truncated_file_is_named(tmp_path):
    data = (PUBLIC / "weights.safetensors").read_bytes()
    bad = tmp_path / "truncated.safetensors"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(wm_core.CheckpointError, match=f"{bad}.*truncated"):
        wm_core.load_weights(wm_core.build_model(fixture_config()), bad)


def test_pickle_is_never_loaded(tmp_path):
    pt = tmp_path / "model.pt"
    pt.write_bytes(b"not looked at")
    with pytest.raises(wm_core.CheckpointError, match="pickled checkpoints are never loaded"):
        wm_core.load_weights(wm_core.build_model(fixture_config()), pt)


def test_mismatched_tensors_are_listed(tmp_path):
    state = wm_core.load_weights(wm_core.build_model(fixture_config()), PUBLIC / "weights.safetensors").state_dict()
    state = {k: v.contiguous() for k, v in state.items()}
    del state["cam_head.init_token"]
    state["cam_head.extra_tensor"] = torch.zeros(3)
    state["pts_head.norm.weight"] = torch.zeros(5)
    bad = tmp_path / "bad.safetensors"
    save_file(state, str(bad))
    with pytest.raises(wm_core.CheckpointError) as err:
        wm_core.load_weights(wm_core.build_model(fixture_config()), bad)
    msg = str(err.value)
    assert str(bad) in msg
    assert "missing tensors: cam_head.init_token" in msg
    assert "unexpected tensors: cam_head.extra_tensor" in msg
    assert "pts_head.norm.weight [5] (model expects [96])" in msg


def test_bad_config_is_named(tmp_path):
    cfg = fixture_config()
    cfg["overrides"]["aggregator"]["depht"] = 3
    with pytest.raises(wm_core.CheckpointError, match=r"config.json: unknown key\(s\) \['depht'\] in overrides.aggregator"):
        wm_core.load_pretrained(hf_dir(tmp_path, cfg))


def test_verify_checkpoint_reads_headers_only(tmp_path):
    d = hf_dir(tmp_path, fixture_config())
    assert wm_core.verify_checkpoint(d) == 1_152_290
    cfg = fixture_config()
    cfg["overrides"]["dpt"]["features"] = 24
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(wm_core.CheckpointError, match="mis-shaped tensors"):
        wm_core.verify_checkpoint(d)


def test_a_hub_id_is_only_an_unmistakable_one(tmp_path, monkeypatch):
    from wm_core.config import hub_id

    monkeypatch.chdir(tmp_path)
    (tmp_path / "mymodels").mkdir()
    assert hub_id("tencent/HunyuanWorld-Mirror") == "tencent/HunyuanWorld-Mirror"
    for local in ("mymodels/worldmirror", "./owner/name", "/owner/name", "~/owner/name", "owner\\x/name",
                  "owner/name/", "owner/name/sub", "plain-name", ".hidden/name"):
        assert hub_id(local) is None, local
        with pytest.raises(wm_core.CheckpointError, match="no such folder"):
            wm_core.load_pretrained(local)  # refused before any network
