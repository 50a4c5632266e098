"""Import benchmark: ``tools/blender -b --python tools/bench_import.py [-- --repeat N] [--instanced]``.

Builds, from random but plausible data, what a reconstruction of 8 views at 518x392 imports:
1 M points, 1 M Gaussians, 8 depth meshes and 8 view cameras, each with the add-on's builders,
and prints the time per part (first run and best of --repeat runs, each in a fresh empty file),
the totals and the peak RSS. Target: the whole import under 3 s. Then, apart from that total,
the File › Import of the same 1 M Gaussians as a 3DGS PLY (read + build + first evaluation)
and, where Blender has native splats, Blender's own ``wm.ply_import`` of that file. Gaussians are
native splats on Blender 5.3+ and instanced ellipsoids before; ``--instanced`` builds the
instanced ones everywhere, for comparison.
"""

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from worldmirror_blender import compat  # noqa: E402
from worldmirror_blender.build.cameras import create_view_camera  # noqa: E402
from worldmirror_blender.build.depth_meshes import create_depth_mesh  # noqa: E402
from worldmirror_blender.build.gaussians import create_gaussians, import_gaussian_ply  # noqa: E402
from wm_core.exporters import write_gaussians_ply  # noqa: E402
from worldmirror_blender.build.points import create_point_cloud  # noqa: E402

S, W, H = 8, 518, 392
N_POINTS = N_GAUSSIANS = 1_000_000


def make_views(rng):
    """Per view: K, c2w (cameras on an arc looking at the origin) and dense maps of a wavy wall
    with a box in front (depth steps), 10 % of the pixels masked out."""
    K = np.array([[400.0, 0, W / 2], [0, 400.0, H / 2], [0, 0, 1]])
    rows, cols = np.mgrid[0:H, 0:W]
    rays = np.stack([(cols + 0.5 - W / 2) / 400.0, (rows + 0.5 - H / 2) / 400.0, np.ones((H, W))], -1)
    views = []
    for s in range(S):
        angle = np.radians(10 * (s - S / 2))
        r = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = r, -3.0 * r[:, 2]
        depth = 3.0 + 0.1 * np.sin(cols / 30.0) * np.cos(rows / 25.0)
        depth[150:250, 200:320] -= 1.0
        cam_points = rays * depth[..., None]
        views.append({
            "K": K, "c2w": c2w, "depth": depth.astype(np.float32),
            "points": (cam_points @ r.T + c2w[:3, 3]).astype(np.float32),
            "normals": np.broadcast_to(-r[:, 2], (H, W, 3)).astype(np.float32),
            "conf": rng.uniform(1, 10, (H, W)).astype(np.float32),
            "mask": rng.random((H, W)) > 0.1,
        })
    return views


def make_image(path):
    """A W x H PNG the depth-mesh materials load."""
    image = bpy.data.images.new("bench", W, H)
    image.pixels.foreach_set(np.random.default_rng(1).random(W * H * 4, np.float32))
    image.filepath_raw, image.file_format = str(path), "PNG"
    image.save()
    bpy.data.images.remove(image)


def timed_ply_import(ply_path):
    """Seconds for the add-on's PLY import and (native splats only) Blender's own, each read +
    build + first depsgraph evaluation in a fresh empty file."""
    times = {}
    imports = {"gaussians.ply, add-on import (1 M)":
               lambda: import_gaussian_ply(ply_path, bpy.context.scene.collection)}
    if compat.NATIVE_GAUSSIAN_SPLATS:
        imports["gaussians.ply, Blender's wm.ply_import (1 M)"] = lambda: bpy.ops.wm.ply_import(filepath=str(ply_path))
    for part, run in imports.items():
        bpy.ops.wm.read_homefile(use_empty=True)
        t = time.perf_counter()
        run()
        bpy.context.evaluated_depsgraph_get()
        times[part] = time.perf_counter() - t
    return times


def run_once(views, points, gaussians, image_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    collection = bpy.context.scene.collection
    times = {}
    t = time.perf_counter()
    create_gaussians("Gaussians", *gaussians, collection)
    times["gaussians (1 M)"] = time.perf_counter() - t
    t = time.perf_counter()
    bpy.context.evaluated_depsgraph_get()  # the Gaussians' modifier runs once
    times["gaussians' first evaluation"] = time.perf_counter() - t
    t = time.perf_counter()
    create_point_cloud("Points", *points, collection)
    times["points (1 M)"] = time.perf_counter() - t
    t = time.perf_counter()
    for s, v in enumerate(views):
        create_depth_mesh(f"Depth {s}", v["points"], v["mask"], v["depth"], v["normals"], v["conf"], image_path,
                          collection)
    times[f"depth meshes ({S} x {W}x{H})"] = time.perf_counter() - t
    t = time.perf_counter()
    for s, v in enumerate(views):
        create_view_camera(f"Camera {s}", v["K"], v["c2w"], W, H, collection, image_path=image_path)
    times[f"cameras ({S})"] = time.perf_counter() - t
    t = time.perf_counter()
    bpy.context.evaluated_depsgraph_get()  # first evaluation of everything else: the modifiers run once
    times["first depsgraph evaluation (the rest)"] = time.perf_counter() - t
    return times


def main():
    parser = argparse.ArgumentParser(prog="bench_import.py")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--instanced", action="store_true", help="instanced ellipsoids even where native splats exist")
    args = parser.parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else [])
    if args.instanced:
        compat.NATIVE_GAUSSIAN_SPLATS = False
    rng = np.random.default_rng(0)
    views = make_views(rng)
    kept = np.concatenate([v["points"][v["mask"]] for v in views])
    pick = rng.choice(len(kept), N_POINTS, replace=False)
    points = (kept[pick], rng.integers(0, 256, (N_POINTS, 3), dtype=np.uint8),
              rng.uniform(1, 10, N_POINTS).astype(np.float32), rng.normal(size=(N_POINTS, 3)).astype(np.float32),
              rng.integers(0, S, N_POINTS, dtype=np.int32))
    quats = rng.normal(size=(N_GAUSSIANS, 4)).astype(np.float32)
    gaussians = (kept[pick] + rng.normal(0, 0.002, (N_GAUSSIANS, 3)).astype(np.float32),
                 rng.uniform(0.001, 0.01, (N_GAUSSIANS, 3)).astype(np.float32),
                 quats / np.linalg.norm(quats, axis=1, keepdims=True), rng.random(N_GAUSSIANS, np.float32),
                 rng.normal(0, 1, (N_GAUSSIANS, 3)).astype(np.float32))
    with tempfile.TemporaryDirectory() as tmp:
        image_path = Path(tmp) / "view.png"
        make_image(image_path)
        ply_path = Path(tmp) / "gaussians.ply"
        write_gaussians_ply(ply_path, *gaussians)
        rss_data = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        runs = [run_once(views, points, gaussians, image_path) for _ in range(args.repeat)]
        ply_runs = [timed_ply_import(ply_path) for _ in range(args.repeat)]
    best = {part: min(r[part] for r in runs) for part in runs[0]}
    kind = "native splats" if compat.NATIVE_GAUSSIAN_SPLATS else "instanced ellipsoids"
    print(f"Blender {bpy.app.version_string}, Gaussians as {kind}: {'first run':>10s} {f'best of {args.repeat}':>10s}")
    for part in best:
        print(f"  {part:44s} {runs[0][part]:8.3f} s {best[part]:8.3f} s")
    print(f"  {'total (build + first evaluation)':44s} {sum(runs[0].values()):8.3f} s {sum(best.values()):8.3f} s"
          "   (target < 3 s)")
    for part in ply_runs[0]:
        print(f"  {part:44s} {ply_runs[0][part]:8.3f} s {min(r[part] for r in ply_runs):8.3f} s")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak RSS {rss:.0f} MB ({rss_data:.0f} MB with only the generated input data)")


main()
