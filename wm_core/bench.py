"""Forward-pass benchmark of the full-size model with random weights.

Each view count runs in a fresh child process so that its peak RSS is its own. Prints one line per
view count and a summary table: wall time per forward (median of ``--repeats``) and peak RSS.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time


def random_full_model(dtype):
    """The official architecture with random weights, built without the slow default initialisers."""
    import torch

    from .weights import build_model

    model = build_model({}, device="meta").to_empty(device="cpu")
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("gamma"):
                p.fill_(0.01)
            elif "norm" in name and name.endswith("weight"):
                p.fill_(1.0)
            elif name.endswith("bias"):
                p.zero_()
            else:
                p.normal_(0.0, 0.02, generator=gen)
    return model.to(dtype)


def measure(views: int, height: int, width: int, repeats: int, threads: int | None) -> dict:
    import torch

    if threads:
        torch.set_num_threads(threads)
    model = random_full_model(torch.float32)
    img = torch.rand(1, views, 3, height, width, generator=torch.Generator().manual_seed(1))
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            start = time.perf_counter()
            model({"img": img})
            times.append(time.perf_counter() - start)
    return {"views": views, "height": height, "width": width, "dtype": "fp32", "threads": torch.get_num_threads(),
            "seconds": statistics.median(times), "all_seconds": times,
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m wm_core bench", description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[1, 2, 4], help="view counts (default 1 2 4)")
    parser.add_argument("--height", type=int, default=378, help="input height, multiple of 14 (default 378)")
    parser.add_argument("--width", type=int, default=518, help="input width, multiple of 14 (default 518)")
    parser.add_argument("--repeats", type=int, default=1, help="forwards per view count; the median is shown")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.views[0], args.height, args.width, args.repeats, args.threads)))
        return 0
    rows = []
    for views in args.views:
        cmd = [sys.executable, "-m", "wm_core", "bench", "--child", "--views", str(views), "--height",
               str(args.height), "--width", str(args.width), "--repeats", str(args.repeats)]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(out.stderr, file=sys.stderr)
            return out.returncode
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"{views} view(s) {args.width}x{args.height} fp32: {row['seconds']:.2f} s/forward, "
              f"peak RSS {row['peak_rss_gib']:.2f} GiB", flush=True)
    print("\n| views | size | dtype | threads | s / forward | peak RSS GiB |\n| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['views']} | {r['width']}x{r['height']} | {r['dtype']} | {r['threads']} | {r['seconds']:.2f} | "
              f"{r['peak_rss_gib']:.2f} |")
    return 0
