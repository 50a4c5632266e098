"""``python -m wm_core bench``: the fp32 reference path against the bf16 fast path, in one run, on
the same inputs.

Timing: for each precision and view count a fresh child process builds the model (default: the
full-size architecture with random weights), runs one warm-up forward and ``--repeats`` timed ones
on the same random images (dense heads chunked as ``wm_core.reconstruction.run`` chunks them), and reports
the median wall time per forward and the process's peak RSS (or peak CUDA memory); ``--repeats 0``
times one cold forward (for view counts too slow to repeat). Accuracy: for each
``--accuracy-models`` entry ("full" = random full-size weights, "default" = the bundled demo model,
or a checkpoint folder) and each of ``--accuracy-inputs`` input sets, the fast path and, for
scale, the official code's GPU recipe (fp32 weights, encoder and aggregator under bf16 autocast,
heads fp32; SPEC §5) run against fp32 on the same inputs: depth relative error (mean and 99th
percentile of |d - d32| / d32), point error relative to the scene extent (mean distance / RMS
spread of the fp32 points), camera rotation error and translation-direction error in degrees
(relative poses of each view to the first); the table gives the median over the input sets and
the worst. Prints markdown tables; ``--json`` writes all rows. bf16 runs on every machine: where it
is not native (``precision.bf16_is_native``) its rows say "emulated", and the rows record whether
the fused linear + GELU kernel ran (``precision.fused_linear_gelu_runs``).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

from .precision import DTYPES, bf16_is_native, fused_linear_gelu_runs, precision_name

PRECISIONS = tuple(DTYPES)


def random_full_model(dtype, device="cpu"):
    """The official architecture with random weights, built without the slow default initialisers."""
    import torch

    from .weights import build_model

    model = build_model({}, device="meta", dtype=dtype).to_empty(device=device)  # no fp32 copy in bf16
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
                p.copy_(torch.empty(p.shape).normal_(0.0, 0.02, generator=gen))
    return model


def _load(model: str, precision: str, device: str):
    from .weights import load_pretrained

    if model == "full":
        return random_full_model(DTYPES[precision], device)
    return load_pretrained(None if model == "default" else model, device=device, dtype=DTYPES[precision])


def _images(views: int, height: int, width: int, model: str, seed: int = 0):
    """The same inputs in every process for a given ``seed``: random images for random weights; for
    trained models the bundled example images (cycled from image ``seed``), resized to the bench size."""
    import numpy as np
    import torch

    files = []
    if model != "full":
        folder = Path(__file__).resolve().parents[1] / "examples" / "images"
        files = sorted(folder.glob("*.png")) + sorted(folder.glob("*.jpg"))
    if not files:
        return torch.rand(1, views, 3, height, width, generator=torch.Generator().manual_seed(1 + seed))
    import cv2

    from .imageio import read_image

    frames = [cv2.resize(read_image(files[(seed + i) % len(files)]), (width, height), interpolation=cv2.INTER_AREA)
              for i in range(views)]
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)[None].float()


def _peak_memory_gib(device: str) -> float:
    import torch

    if device == "cuda":
        return torch.cuda.max_memory_allocated() / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def measure(model: str, precision: str, views: int, height: int, width: int, repeats: int, device: str,
            gaussians: bool) -> dict:
    """One timing row (run in its own process so that the peak memory is its own)."""
    import torch

    from .memory import head_chunk

    net = _load(model, precision, device)
    img = _images(views, height, width, model).to(device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    times = []
    with torch.no_grad():
        for i in range(repeats + 1):  # the first forward warms up kernels and allocators
            sync()
            start = time.perf_counter()
            net({"img": img}, gaussians=gaussians, frames_chunk=head_chunk(precision_name(net), height, width, views))
            sync()
            if i or not repeats:
                times.append(time.perf_counter() - start)
    return {"kind": "time", "model": model, "precision": precision, "views": views, "height": height,
            "width": width, "device": device, "threads": torch.get_num_threads(), "gaussians": gaussians,
            "cold": not repeats, "seconds": statistics.median(times), "all_seconds": times,
            "peak_gib": _peak_memory_gib(device), "bf16_native": bf16_is_native(torch.device(device)),
            "fused_linear_gelu": precision == "bf16" and device == "cpu" and fused_linear_gelu_runs()}


def _relative_rotation_translation(c2w):
    """Poses of every view relative to the first: rotations [S,3,3] and unit translations [S,3]."""
    import torch

    rel = torch.linalg.inv(c2w[:1]) @ c2w
    t = rel[:, :3, 3]
    return rel[:, :3, :3], t / t.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def official_mixed_precision(net):
    """Run an fp32 model as the official code runs on a bf16 GPU: the encoder and the aggregator
    under bf16 autocast (for this model's device type), the heads in fp32 (SPEC §5)."""
    import torch

    autocast = torch.autocast(device_type=next(net.parameters()).device.type, dtype=torch.bfloat16)

    def enter(module, args):
        autocast.__enter__()

    def leave(module, args, out):
        autocast.__exit__(None, None, None)

    net.visual_geometry_transformer.register_forward_pre_hook(enter)
    net.visual_geometry_transformer.register_forward_hook(leave)
    return net


def _errors(ref: dict, out: dict) -> dict:
    """Depth, point and camera errors of ``out`` against ``ref`` (see the module docstring)."""
    import numpy as np
    import torch

    from .geometry import rotation_angle_deg

    d32, d16 = ref["depth"][..., 0], out["depth"][..., 0]
    depth_rel = ((d16 - d32).abs() / d32.abs().clamp_min(1e-12)).flatten().numpy()
    p32, p16 = ref["pts3d"].reshape(-1, 3), out["pts3d"].reshape(-1, 3)
    extent = (p32 - p32.mean(0)).norm(dim=-1).pow(2).mean().sqrt()
    R32, t32 = _relative_rotation_translation(ref["camera_poses"])
    R16, t16 = _relative_rotation_translation(out["camera_poses"])
    rot = rotation_angle_deg(torch.einsum("sji,sjk->sik", R16, R32).numpy())[1:]
    trans = np.degrees(np.arccos(np.clip((t16 * t32).sum(-1).numpy(), -1, 1)))[1:]
    worst = lambda x: float(x.max()) if len(x) else 0.0
    return {"depth_rel_mean": float(depth_rel.mean()), "depth_rel_p99": float(np.percentile(depth_rel, 99)),
            "points_rel_extent": float((p16 - p32).norm(dim=-1).mean() / extent),
            "rotation_deg_max": worst(rot), "translation_dir_deg_max": worst(trans)}


ACCURACY_PATHS = {"bf16": "bf16 (this engine)", "autocast": "official GPU recipe (bf16 autocast)"}


def accuracy(model: str, views: int, height: int, width: int, device: str, inputs: int) -> list[dict]:
    """The fast path and the official mixed-precision recipe against fp32 on ``inputs`` input sets:
    one row per path with the median and the worst of each error over the sets."""
    import torch

    images = [_images(views, height, width, model, seed).to(device) for seed in range(inputs)]

    def run(net):
        with torch.no_grad():
            return [{k: v[0].double().cpu() for k, v in net({"img": img}, gaussians=False).items()
                     if k in ("depth", "pts3d", "camera_poses")} for img in images]

    reference = _load(model, "fp32", device)
    outputs = {"fp32": run(reference)}
    outputs["autocast"] = run(official_mixed_precision(reference))  # the same fp32 weights
    del reference
    outputs["bf16"] = run(_load(model, "bf16", device))
    rows = []
    for path, label in ACCURACY_PATHS.items():
        errors = [_errors(ref, out) for ref, out in zip(outputs["fp32"], outputs[path])]
        row = {"kind": "accuracy", "model": model, "path": label, "views": views, "height": height,
               "width": width, "device": device, "inputs": inputs}
        for key in errors[0]:
            values = [e[key] for e in errors]
            row[key], row[key + "_worst"], row[key + "_all"] = statistics.median(values), max(values), values
        rows.append(row)
    return rows


def _child(args, *extra) -> dict:
    cmd = [sys.executable, "-m", "wm_core", "bench", "--child", *extra, "--height", str(args.height), "--width",
           str(args.width), "--repeats", str(args.repeats), "--device", args.device]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if args.geometry_only:
        cmd.append("--geometry-only")
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"bench child {' '.join(extra)} failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])  # a list of rows


def print_tables(rows: list[dict]) -> None:
    times = [r for r in rows if r["kind"] == "time"]
    if times:
        print("\n| model | views | size | precision | device | threads | s / forward (median) | peak GiB | speed-up |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        reference = {(r["model"], r["views"]): r["seconds"] for r in times if r["precision"] == "fp32"}
        for r in times:
            ref = reference.get((r["model"], r["views"]))
            speedup = f"{ref / r['seconds']:.2f}x" if ref else "-"
            seconds = f"{r['seconds']:.2f}" + (" (cold)" if r.get("cold") else "")
            label = r["precision"] + (" (emulated)" if r["precision"] == "bf16" and not r["bf16_native"] else "")
            print(f"| {r['model']} | {r['views']} | {r['width']}x{r['height']} | {label} | {r['device']} | "
                  f"{r['threads']} | {seconds} | {r['peak_gib']:.2f} | {speedup} |")
    acc = [r for r in rows if r["kind"] == "accuracy"]
    if acc:
        print("\n| model | against fp32 | views | size | inputs | depth rel. err mean / p99 | points err / extent | "
              "rotation err (deg) | translation dir. err (deg) |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        both = lambda r, key, fmt: f"{r[key]:{fmt}} ({r[key + '_worst']:{fmt}})"
        for r in acc:
            print(f"| {r['model']} | {r['path']} | {r['views']} | {r['width']}x{r['height']} | {r['inputs']} | "
                  f"{both(r, 'depth_rel_mean', '.2%')} / {both(r, 'depth_rel_p99', '.2%')} | "
                  f"{both(r, 'points_rel_extent', '.2%')} | {both(r, 'rotation_deg_max', '.3f')} | "
                  f"{both(r, 'translation_dir_deg_max', '.3f')} |")
        print("(median over the input sets, worst in brackets; rotation and translation: the worst view of a set)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m wm_core bench", description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[1, 2, 4, 8], help="view counts (default 1 2 4 8)")
    parser.add_argument("--height", type=int, default=378, help="input height, multiple of 14 (default 378)")
    parser.add_argument("--width", type=int, default=518, help="input width, multiple of 14 (default 518)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed forwards per row, after a warm-up (default 3; 0 = one cold forward)")
    parser.add_argument("--precisions", nargs="+", choices=PRECISIONS, default=list(PRECISIONS))
    parser.add_argument("--model", default="full",
                        help="timed model: 'full' (official size, random weights; default), 'default' or a folder")
    parser.add_argument("--accuracy-models", nargs="*", default=["full", "default"],
                        help="models for the bf16-vs-fp32 accuracy rows (default: full default; none to skip)")
    parser.add_argument("--accuracy-views", type=int, default=2, help="views for the accuracy rows (default 2)")
    parser.add_argument("--accuracy-inputs", type=int, default=3,
                        help="input sets per accuracy model; rows give the median and the worst (default 3)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--geometry-only", action="store_true", help="skip the Gaussian branch")
    parser.add_argument("--json", type=Path, help="also write every row to this file")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--child-accuracy", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        if args.child_accuracy:
            result = accuracy(args.model, args.views[0], args.height, args.width, args.device, args.accuracy_inputs)
        else:
            result = [measure(args.model, args.precisions[0], args.views[0], args.height, args.width, args.repeats,
                              args.device, not args.geometry_only)]
        print(json.dumps(result))
        return 0
    rows = []
    try:
        for views in args.views:
            for precision in args.precisions:
                (row,) = _child(args, "--model", args.model, "--precisions", precision, "--views", str(views))
                rows.append(row)
                print(f"{args.model} {views} view(s) {args.width}x{args.height} {precision}: {row['seconds']:.2f} "
                      f"s/forward, peak {row['peak_gib']:.2f} GiB", flush=True)
        for model in args.accuracy_models:
            rows += _child(args, "--child-accuracy", "--model", model, "--views", str(args.accuracy_views),
                           "--accuracy-inputs", str(args.accuracy_inputs))
    except RuntimeError as e:
        print(e, file=sys.stderr)
        return 1
    print_tables(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0
