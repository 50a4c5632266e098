"""Writer benchmark: ``.venv/bin/python tools/bench_write.py [--points N] [--result DIR --images DIR]``.

Synthetic part: N points (default 1 M) observed by 8 cameras of 518x392, written with
``write_points_ply``, ``write_gaussians_ply`` (N Gaussians) and ``write_colmap`` (binary with all
points and within the CLI's default budget; the opt-in text files alone, all points). With
``--result`` (a result folder such as ``demo_output/``) and ``--images`` (its input images):
``write_outputs`` of that reconstruction per format and with the CLI's default formats. Prints the best of ``--repeat``
wall times, the bytes written and seconds per million points; files go to a temporary folder
under ``--tmp`` and are deleted.
"""

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from wm_core.exporters import write_colmap, write_gaussians_ply, write_points_ply  # noqa: E402
from wm_core.inputs import load_views  # noqa: E402
from wm_core.reconstruction.result import COLMAP_POINTS, DEFAULT_FORMATS, FORMATS, write_outputs  # noqa: E402
from wm_core.reconstruction import Reconstruction  # noqa: E402

S, W, H = 8, 518, 392


def synthetic(n, seed=0):
    """Cameras on an arc and n points unprojected from random pixels of random views:
    (names, sizes, K, c2w, xyz, rgb, confidence, normals, tracks, Gaussian kwargs)."""
    rng = np.random.default_rng(seed)
    K = np.tile(np.array([[450.0, 0, W / 2], [0, 450.0, H / 2], [0, 0, 1]]), (S, 1, 1))
    c2w = np.tile(np.eye(4), (S, 1, 1))
    for i, a in enumerate(np.linspace(-0.5, 0.5, S)):
        c, s = np.cos(a), np.sin(a)
        c2w[i, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        c2w[i, :3, 3] = [-3 * s, 0, 3 - 3 * c]
    view = rng.integers(0, S, n)
    x, y = rng.uniform(0, W, n), rng.uniform(0, H, n)
    depth = rng.uniform(1, 5, n)
    cam = np.stack([(x - W / 2) / 450 * depth, (y - H / 2) / 450 * depth, depth], 1)
    xyz = np.einsum("nij,nj->ni", c2w[view, :3, :3], cam) + c2w[view, :3, 3]
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    gaussians = dict(means=xyz.astype(np.float32), scales=rng.uniform(0.001, 0.1, (n, 3)).astype(np.float32),
                     quats=rng.normal(size=(n, 4)).astype(np.float32), opacities=rng.uniform(0, 1, n).astype(np.float32),
                     sh_dc=rng.normal(size=(n, 3)).astype(np.float32))
    names = [f"view_{i:02d}.png" for i in range(S)]
    return (names, [(W, H)] * S, K, c2w, xyz.astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8),
            rng.uniform(1, 10, n).astype(np.float32), normals, (view, x, y), gaussians)


def timed(fn, repeat, tmp):
    """(best seconds, bytes written) of ``fn(folder)`` over ``repeat`` runs, each in a fresh folder."""
    best, size = float("inf"), 0
    for _ in range(repeat):
        d = Path(tempfile.mkdtemp(dir=tmp))
        try:
            t0 = time.perf_counter()
            fn(d)
            best = min(best, time.perf_counter() - t0)
            size = sum(p.stat().st_size for p in d.rglob("*") if p.is_file())
        finally:
            shutil.rmtree(d)
    return best, size


def report(label, seconds, size, n=None):
    per = f"  {seconds / n * 1e6:6.3f} s / M points" if n else ""
    print(f"{label:<44s} {seconds:7.3f} s  {size / 1e6:8.1f} MB{per}", flush=True)


def bench_synthetic(n, repeat, tmp):
    names, sizes, K, c2w, xyz, rgb, conf, normals, tracks, g = synthetic(n)
    cams = (names, sizes, K, c2w, xyz, rgb, tracks)
    print(f"synthetic: {n} points, {S} views of {W}x{H}")
    report("points.ply", *timed(lambda d: write_points_ply(d / "points.ply", xyz, rgb, conf, normals), repeat, tmp), n)
    report("gaussians.ply", *timed(lambda d: write_gaussians_ply(d / "gaussians.ply", **g), repeat, tmp), n)
    binary = timed(lambda d: write_colmap(d, *cams, text=False), repeat, tmp)
    report("COLMAP binary, all points", *binary, n)
    report(f"COLMAP binary, {COLMAP_POINTS} points (default)",
           *timed(lambda d: write_colmap(d, *cams, max_points=COLMAP_POINTS, text=False), repeat, tmp))
    both = timed(lambda d: write_colmap(d, *cams), 1, tmp)
    report("COLMAP text alone (opt-in), all points", both[0] - binary[0], both[1] - binary[1], n)


def bench_result(result, images, repeat, tmp):
    recon = Reconstruction.load(result)
    originals = load_views(images).images
    n = int(recon.mask.sum())
    print(f"{result}: {n} points, {len(recon.gaussian_means)} Gaussians, {len(recon.names)} views")
    for formats in [[], *([f] for f in FORMATS), list(DEFAULT_FORMATS)]:
        label = "write_outputs " + (" ".join(formats) if formats else "(result files only)")
        label += " (default)" if formats == list(DEFAULT_FORMATS) else ""
        report(label, *timed(lambda d: write_outputs(recon, d, formats, original_images=originals), repeat, tmp))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=1_000_000, help="synthetic points (0 skips the synthetic part)")
    p.add_argument("--result", type=Path, help="a result folder to rewrite with write_outputs")
    p.add_argument("--images", type=Path, help="the input images of --result")
    p.add_argument("--repeat", type=int, default=3, help="runs per measurement (best reported)")
    p.add_argument("--tmp", type=Path, default=None, help="where to write (default: the system temp folder)")
    args = p.parse_args()
    if args.points:
        bench_synthetic(args.points, args.repeat, args.tmp)
    if args.result:
        if args.images is None:
            p.error("--result needs --images")
        bench_result(args.result, args.images, args.repeat, args.tmp)


if __name__ == "__main__":
    main()
