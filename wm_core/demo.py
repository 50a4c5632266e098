"""The README's main job, until a trained default model ships: the reconstruct CLI on the bundled
example images (with their true cameras as priors) using a tiny model with RANDOM weights.

It runs the whole path a user runs (loading, priors, preprocessing, every head, alignment into
the cameras' frame, filtering, the Gaussian merge, every export) in seconds; the geometry itself
is noise because the weights are random.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TINY_RANDOM_CONFIG = {
    "worldmirror": {"embed_dim": 48, "gs_dim": 32, "patch_embed": "conv"},
    "overrides": {
        "aggregator": {"depth": 4, "num_heads": 3, "intermediate_idxs": [0, 1, 2, 3]},
        "camera_head": {"trunk_depth": 1, "num_heads": 4},
        "dpt": {"features": 16, "out_channels": [8, 16, 32, 32]},
        "gs_dpt": {"out_channels": [8, 16, 32, 32]},
    },
}
WARNING = ("WARNING: this demo runs a tiny model with RANDOM weights: its cameras, depth, points and Gaussians are "
           "noise. It shows that the pipeline runs, not a reconstruction. Use --model with the official checkpoint "
           "folder (config.json + model.safetensors of tencent/HunyuanWorld-Mirror) for real results.")


def write_random_model(directory: Path) -> Path:
    """A checkpoint folder (config.json + model.safetensors) of the tiny config with seeded random weights."""
    import torch
    from safetensors.torch import save_file

    import wm_core

    torch.manual_seed(0)
    model = wm_core.build_model(TINY_RANDOM_CONFIG)
    (directory / "config.json").write_text(json.dumps(TINY_RANDOM_CONFIG))
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(directory / "model.safetensors"))
    return directory


def main(argv=None) -> int:
    from .cli import main as cli_main

    argv = list(sys.argv[1:] if argv is None else argv)
    print(WARNING, flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = write_random_model(Path(tmp))
        args = [str(REPO / "examples" / "images"), "--out", str(REPO / "demo_output"), "--overwrite",
                "--cameras", str(REPO / "examples" / "cameras.json"), "--model", str(model_dir), *argv]
        code = cli_main(args)
    print(WARNING)
    return code


if __name__ == "__main__":
    sys.exit(main())
