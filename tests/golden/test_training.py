"""Training on a tiny analytic multi-view dataset: data layout and normalisation, loss going down,
checkpoints that load_pretrained reads, resume, and freezing."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import wm_core
from wm_core.training.data import load_sample
from wm_core.training.train import set_trainable, train

TINY = {
    "worldmirror": {"embed_dim": 32, "gs_dim": 16, "patch_embed": "conv"},
    "overrides": {
        "aggregator": {"depth": 4, "num_heads": 2, "intermediate_idxs": [0, 1, 2, 3]},
        "camera_head": {"trunk_depth": 1, "num_heads": 2},
        "dpt": {"features": 8, "out_channels": [4, 8, 16, 16]},
        "gs_dpt": {"out_channels": [4, 8, 16, 16]},
    },
}


def texture(x, y):
    return np.stack([0.5 + 0.5 * np.sin(3 * x) * np.cos(2 * y), 0.5 + 0.5 * np.sin(5 * y + x),
                     0.5 + 0.5 * np.cos(4 * x - 3 * y)], axis=-1)


def make_dataset(root: Path, scenes=2, views=4, W=56, H=42):
    """Cameras translated in front of a textured plane z = 4 (world, OpenCV axes): exact depth, normals, images."""
    split = root / "train"
    names = []
    for s in range(scenes):
        scene = split / f"scene_{s:03d}"
        scene.mkdir(parents=True)
        K = np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
        for i in range(views):
            c2w = np.eye(4)
            c2w[:3, 3] = [0.3 * i - 0.4, 0.1 * s, 0.2 * i]
            v, u = np.mgrid[0:H, 0:W] + 0.5
            depth = np.full((H, W), 4.0 - c2w[2, 3], np.float32)
            x = (u - K[0, 2]) / K[0, 0] * depth + c2w[0, 3]
            y = (v - K[1, 2]) / K[1, 1] * depth + c2w[1, 3]
            rgb = (texture(x, y) * 255).round().astype(np.uint8)
            cv2.imwrite(str(scene / f"{i:06d}_rgb.png"), rgb[..., ::-1])
            np.save(scene / f"{i:06d}_depth.npy", depth)
            np.save(scene / f"{i:06d}_normal.npy", np.broadcast_to([0, 0, -1.0], (H, W, 3)).astype(np.float32))
            np.savez(scene / f"{i:06d}_cam.npz", intrinsics=K, pose=c2w)
        names.append(scene.name)
    (split / "index.json").write_text(json.dumps({"scenes": names}))
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data"))


def test_samples_are_relative_to_the_first_view_and_normalised(dataset):
    sample = load_sample(dataset / "train" / "scene_000", [1, 3], (28, 28))
    np.testing.assert_allclose(sample["c2w"][0].numpy(), np.eye(4), atol=1e-6)
    norms = sample["points"][sample["valid"]].norm(dim=-1)
    assert abs(norms.mean().item() - 1.0) < 1e-4  # scale: mean point distance 1
    np.testing.assert_allclose(sample["depth"][0].numpy(), sample["points"][0, ..., 2].numpy(), rtol=1e-5)
    # The plane is one surface: view 1's points (in view 0's frame) lie at view 0's depth.
    np.testing.assert_allclose(sample["points"][1, ..., 2].numpy(), sample["depth"][0].mean().item(), rtol=1e-4)
    assert sample["img"].shape == (2, 3, 28, 28)


def test_training_reduces_the_loss_and_checkpoints(dataset, tmp_path):
    config = {"model": TINY, "data": {"root": str(dataset), "views": [2, 2], "pixels": [1500, 1600],
                                      "aspect": [1.3, 1.4]},
              "steps": 30, "log_every": 5, "checkpoint_every": 15, "lr": {"base": 1e-3, "new": 1e-3, "encoder": 1e-3},
              "prior_dropout": 0.5, "out": str(tmp_path / "run")}
    ckpt = train(config)
    history = json.loads((ckpt / "train_state.json").read_text())["history"]
    first, last = np.mean([h["total"] for h in history[:2]]), np.mean([h["total"] for h in history[-2:]])
    assert last < first, f"loss did not go down: {first} -> {last}"
    assert {"camera", "points", "depth", "normal"} <= set(history[0])
    assert (tmp_path / "run" / "loss_curves.png").stat().st_size > 1000
    model = wm_core.load_pretrained(ckpt)  # checkpoints are ordinary model folders
    assert not model.training
    config["steps"] = 35  # resume continues from step 30
    train(config)
    assert json.loads((ckpt / "train_state.json").read_text())["step"] == 35


def test_gaussian_stage_trains_only_the_gs_branch(dataset, tmp_path):
    torch.manual_seed(0)  # as train() does: the same initial weights
    model = wm_core.build_model(TINY)
    trained = set_trainable(model, "gaussians")
    assert trained and all(n.startswith(("gs_head.", "gs_renderer.")) for n in trained)
    heads_only = set_trainable(model, "geometry", freeze=["visual_geometry_transformer"])
    assert heads_only and not any(n.startswith("visual_geometry_transformer") for n in heads_only)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    config = {"model": TINY, "stage": "gaussians", "data": {"root": str(dataset), "views": [3, 3],
              "pixels": [1500, 1600], "aspect": [1.3, 1.4]}, "steps": 3, "log_every": 1, "out": str(tmp_path / "gs")}
    ckpt = train(config)
    after = wm_core.load_pretrained(ckpt).state_dict()
    changed = {n for n, v in after.items() if not torch.equal(v, before[n])}
    assert changed and all(n.startswith(("gs_head.", "gs_renderer.")) for n in changed), sorted(changed)[:5]
    history = json.loads((ckpt / "train_state.json").read_text())["history"]
    assert {"rgb", "gs_depth", "consistency"} <= set(history[0])


def test_golden_model_fine_tunes_heads_only_in_bf16(dataset, tmp_path, tiny_model_dir):
    """Fine-tuning from an official-layout checkpoint (the golden model): backbone frozen and stored
    in bf16, heads trained under bf16 autocast; the backbone comes back bit-identical."""
    before = wm_core.load_pretrained(tiny_model_dir).state_dict()
    config = {"init_from": str(tiny_model_dir), "freeze": ["visual_geometry_transformer"], "bf16": True,
              "data": {"root": str(dataset), "views": [2, 2], "pixels": [1500, 1600], "aspect": [1.3, 1.4]},
              "steps": 3, "log_every": 1, "out": str(tmp_path / "ft")}
    ckpt = train(config)
    after = wm_core.load_pretrained(ckpt).state_dict()
    backbone = [n for n in before if n.startswith("visual_geometry_transformer.")]
    assert backbone and all(torch.equal(after[n], before[n]) for n in backbone)
    heads = [n for n in before if n.startswith(("cam_head.", "depth_head.", "pts_head.", "norm_head."))]
    assert heads and sum(not torch.equal(after[n], before[n]) for n in heads) > len(heads) // 2
    history = json.loads((ckpt / "train_state.json").read_text())["history"]
    assert all(np.isfinite(h["total"]) for h in history)
    # The same first step in fp32 gives a close but different loss: autocast really ran in bf16.
    fp32 = train({**config, "bf16": False, "steps": 1, "out": str(tmp_path / "fp32")})
    first = json.loads((fp32 / "train_state.json").read_text())["history"][0]["total"]
    assert first != history[0]["total"] and abs(first - history[0]["total"]) < 0.05 * abs(first)


def test_reinit_starts_gaussian_scales_below_the_clamp(tmp_path):
    model = wm_core.build_model(TINY)
    last = model.gs_renderer.gs_head[-1]
    with torch.no_grad():
        last.bias.fill_(3.0)  # as if trained elsewhere: exp(3) is far above the 0.3 clamp
    from wm_core.training.train import reinitialise

    reinitialise(model, ["gs_renderer"])
    np.testing.assert_allclose(last.bias[4:7].detach().numpy(), np.log(0.01), rtol=1e-6)
    assert not torch.equal(last.bias[:4], torch.full((4,), 3.0))
    with pytest.raises(ValueError, match="no module 'gs_rendrer'"):
        reinitialise(model, ["gs_rendrer"])
