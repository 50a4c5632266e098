"""The bundled default model: loaded when no model is named, small, documented, and used by the CLI."""

import json
import subprocess
import sys

import cv2
import numpy as np

from paths import REPO
import wm_core
from wm_core.weights import DEFAULT_MODEL_DIR


def test_default_model_loads_and_is_small_and_documented():
    model = wm_core.load_pretrained()
    assert model.config.embed_dim == 128 and model.config.patch_embed == "conv"
    assert (DEFAULT_MODEL_DIR / "model.safetensors").stat().st_size <= 20 * 2**20
    card = (DEFAULT_MODEL_DIR / "MODEL_CARD.md").read_text()
    for needed in ("tools/train_default.sh", "seed", "steps", "baseline", "tencent/HunyuanWorld-Mirror"):
        assert needed in card, needed
    assert (DEFAULT_MODEL_DIR / "loss_curves.png").stat().st_size > 1000


def test_cli_uses_the_default_model_and_says_so(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), rng.integers(0, 255, (112, 140, 3), dtype=np.uint8))
    out = subprocess.run([sys.executable, "-m", "wm_core", "reconstruct", str(tmp_path), "--out", str(tmp_path / "o"),
                          "--size", "140", "--formats", "cameras"], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "small demo model" in out.stderr and "tencent/HunyuanWorld-Mirror" in out.stderr
    info = json.loads((tmp_path / "o" / "result.json").read_text())
    assert info["model"] == {"version": "worldmirror-1.0", "source": "default (small demo model)"}


def test_the_model_declares_its_input_size_and_reconstruct_uses_it(tmp_path):
    """The demo model runs at its training size unless the caller sets one; the official model at 518."""
    import pytest

    from wm_core.config import ConfigError
    from wm_core import reconstruct

    assert wm_core.parse_config({}).pipeline.target_size == 518
    images = [np.random.default_rng(i).uniform(0, 1, (120, 160, 3)).astype(np.float32) for i in range(2)]
    declared = json.loads((DEFAULT_MODEL_DIR / "config.json").read_text())["overrides"]["pipeline"]["target_size"]
    default = reconstruct(images, gaussians=False)
    assert default.info["options"]["target_size"] == declared and max(default.processed_size) == declared
    explicit = reconstruct(images, target_size=224, gaussians=False)
    assert explicit.info["options"]["target_size"] == 224 and max(explicit.processed_size) == 224
    with pytest.raises(ConfigError, match="pipeline.target_size"):
        wm_core.parse_config({"worldmirror": {}, "overrides": {"pipeline": {"target_size": 150}}})
