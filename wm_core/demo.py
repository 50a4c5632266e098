"""The README's main job, until a trained default model ships: run a tiny WorldMirror with
RANDOM weights on the bundled example images and write its (meaningless) point cloud.

It exercises the whole engine path (loading, preprocessing, all heads, the voxel merge) in a few
seconds; the geometry is noise because the weights are random.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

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
WARNING = ("WARNING: this demo runs a tiny model with RANDOM weights. Its cameras, depth and points are noise; "
           "they show that the pipeline runs, not a reconstruction.")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=Path, default=REPO / "examples" / "images", help="folder of images")
    parser.add_argument("--out", type=Path, default=REPO / "demo_output", help="output folder")
    args = parser.parse_args(argv)

    import torch
    import trimesh

    import wm_core
    from wm_core.preprocess import list_images, load_crop_mode

    print(WARNING, flush=True)
    paths = list_images(args.images)
    if not paths:
        print(f"error: no images in {args.images}", file=sys.stderr)
        return 1
    images = np.stack([load_crop_mode(p) for p in paths])
    torch.manual_seed(0)
    model = wm_core.build_model(TINY_RANDOM_CONFIG)
    start = time.perf_counter()
    with torch.no_grad():
        out = model({"img": torch.from_numpy(images)[None]})
    seconds = time.perf_counter() - start
    S, _, H, W = images.shape
    print(f"{S} views at {W}x{H} -> forward in {seconds:.2f} s (random weights)")
    for key in ("camera_poses", "depth", "pts3d", "normals", "gs_depth"):
        print(f"  {key:13s} {list(out[key].shape)}")
    splats = out["splats"][0]
    print(f"  splats        {splats['means'].shape[0]} Gaussians after the voxel merge")

    args.out.mkdir(parents=True, exist_ok=True)
    points = out["pts3d"][0].reshape(-1, 3).numpy()
    colors = (images.transpose(0, 2, 3, 1).reshape(-1, 3) * 255).astype(np.uint8)
    ply = args.out / "points_random_weights.ply"
    trimesh.PointCloud(points, colors).export(ply)
    print(f"wrote {ply} ({len(points)} points)")
    print(WARNING)
    return 0


if __name__ == "__main__":
    sys.exit(main())
