"""``python -m wm_core bench``: the fp32 reference path against the bf16 fast path, in one run, on
the same inputs; with ``--model-version 2.0``, WorldMirror 2.0 next to 1.0.

Timing: for each model, input size, view count and precision a fresh child process builds the model
(default: the full-size architecture with random weights), runs one warm-up forward and
``--repeats`` timed ones on the same random images through ``wm_core.reconstruction.run.run_model``
(the forward a reconstruction runs: its memory check, ``merge_gaussians=False``, the dense heads
chunked by ``memory.head_chunk``, outputs to numpy), and reports the median wall time per forward,
the process's peak RSS (VmHWM; or peak CUDA memory) and, beside it, what ``memory.py`` estimates
for the run (weights + activations, as the preflight counts them). ``--repeats 0`` times one cold
forward (for view counts too slow to repeat); ``--cold-above SECONDS`` does so for each row whose
warm-up forward took longer. A row that fails (e.g. the memory check refuses it) is reported as
failed and the run goes on. The run starts by printing its plan: the rows and the forwards in all.

``--model-version 2.0`` times, in one run, the full-size WorldMirror 2.0 (random weights; or
``--model`` a 2.0 checkpoint folder) at each of ``--sizes`` (default 952x714, 2.0's pipeline size
for 4:3 images, and 518x378) and next to it ``--baseline`` (default the full-size 1.0, random
weights) at ``--width`` x ``--height`` (518x378), each at ``--views`` (default 2 4) in fp32 and
bf16; one table with the version and the input size per row, and each row's time against the 1.0
row with the same views and precision. The table in README.md ("WorldMirror 2.0 vs 1.0") is::

    python -m wm_core bench --model-version 2.0 --repeats 1 --cold-above 300 --json runs/bench_wm2.json

12 rows, each in its own process: a warm-up and one timed forward, or the warm-up alone where it
took over 300 s (on a 2-core AVX512 Xeon without bf16 units, where bf16 is emulated, the emulated
bf16 rows at 952x714). Expected there: about 1.5 hours, most of it the emulated bf16 rows at
952x714; ``--precisions fp32`` (the fp32 rows only) about 20 minutes; the default 3 repeats about
3.5 hours. ``--skip-after SECONDS`` skips the larger view counts of a model, size and precision once
one took longer per forward. Accuracy rows are not run by default for 2.0: no trained 2.0 model is
bundled, random weights are a harsh proxy for the cameras (README), and they would add tens of
minutes; ``--accuracy-models full`` (the full-size 2.0, random weights) or a 2.0 checkpoint folder
runs them at ``--width`` x ``--height``.

Accuracy: for each ``--accuracy-models`` entry ("full" = random full-size weights of
``--model-version``, "default" = the bundled demo model (1.0), or a checkpoint folder) and each of
``--accuracy-inputs`` input sets, the fast path and, for scale, the official code's GPU recipe
(fp32 weights, encoder and aggregator under bf16 autocast, heads fp32; SPEC §5) run against fp32
on the same inputs: depth relative error (mean and 99th
percentile of |d - d32| / d32), point error relative to the scene extent (mean distance / RMS
spread of the fp32 points), camera rotation error and translation-direction error in degrees
(relative poses of each view to the first); the table gives the median over the input sets and
the worst. Prints markdown tables; ``--json`` writes all rows (after each one). bf16 runs on every
machine: where it is not native (``precision.bf16_is_native``) its rows say "emulated", and the
rows record whether the fused linear + GELU kernel ran (``precision.fused_linear_gelu_runs``).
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
VERSIONS = {"1.0": "worldmirror-1.0", "2.0": "worldmirror-2.0"}  # --model-version -> config "version"
WM2_SIZE = (952, 714)  # (width, height): 2.0's pipeline size for 4:3 images


def random_full_model(dtype, device="cpu", version: str = "1.0"):
    """The official architecture of WorldMirror ``version`` ("1.0" or "2.0") with random weights,
    built without the slow default initialisers (on ``device="meta"``: the structure only)."""
    import torch

    from .weights import build_model

    model = build_model({"version": VERSIONS[version]}, device="meta", dtype=dtype)
    if device == "meta":
        return model
    model = model.to_empty(device=device)  # no fp32 copy in bf16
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


def _load(model: str, precision: str, device: str, version: str = "1.0"):
    """``model``: "full" (random weights, the architecture of ``version``), "default" or a folder."""
    from .weights import load_pretrained

    if model == "full":
        return random_full_model(DTYPES[precision], device, version)
    return load_pretrained(None if model == "default" else model, device=device, dtype=DTYPES[precision])


def _version(net) -> str:
    return next(short for short, name in VERSIONS.items() if name == net.config.version)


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
    """Peak CUDA memory, or this process's peak RSS: VmHWM where there is one (exec resets it;
    ru_maxrss after fork + exec can carry the parent's peak), else ru_maxrss (KiB on Linux)."""
    import torch

    if device == "cuda":
        return torch.cuda.max_memory_allocated() / 2**30
    status = Path("/proc/self/status")
    if status.is_file():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 2**20
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2**30 if sys.platform == "darwin" else rss / 2**20


def measure(model: str, precision: str, views: int, height: int, width: int, repeats: int, device: str,
            gaussians: bool, version: str = "1.0", cold_above: float | None = None) -> dict:
    """One timing row (run in its own process so that the peak memory is its own): the forward of
    ``reconstruction.run.run_model``, the one a reconstruction runs."""
    import torch

    from .memory import GIB, activation_bytes
    from .reconstruction.prepare import ModelInputs
    from .reconstruction.run import run_model

    net = _load(model, precision, device, version)
    if _version(net) != version:
        raise ValueError(f"{model}: a WorldMirror {_version(net)} model, not {version} (--model-version, --baseline)")
    img = _images(views, height, width, model)
    inputs = ModelInputs(images=img[0].permute(0, 2, 3, 1).numpy(), transforms=[], tensors={"img": img.to(device)},
                         cond_flags=[0, 0, 0], prior_depth=None)  # no priors
    torch_device = torch.device(device)
    parameters = sum(p.numel() for p in net.parameters())
    estimate = activation_bytes(net.config, precision_name(net), views, height, width, gaussians) \
        + parameters * DTYPES[precision].itemsize  # as the preflight counts a checkpoint's weights
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    times, cold = [], False
    for i in range(repeats + 1):  # the first forward warms up kernels and allocators
        sync()
        start = time.perf_counter()
        run_model(net, inputs, torch_device, gaussians, None, None)
        sync()
        elapsed = time.perf_counter() - start
        if i:
            times.append(elapsed)
        elif not repeats or (cold_above is not None and elapsed > cold_above):
            times, cold = [elapsed], True  # one cold forward stands for the row
            break
    return {"kind": "time", "model": model, "version": version, "parameters": parameters, "precision": precision,
            "views": views, "height": height, "width": width, "device": device, "threads": torch.get_num_threads(),
            "gaussians": gaussians, "cold": cold, "seconds": statistics.median(times), "all_seconds": times,
            "peak_gib": _peak_memory_gib(device), "estimate_gib": estimate / GIB,
            "bf16_native": bf16_is_native(torch_device),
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


def accuracy(model: str, views: int, height: int, width: int, device: str, inputs: int,
             version: str = "1.0") -> list[dict]:
    """The fast path and the official mixed-precision recipe against fp32 on ``inputs`` input sets:
    one row per path with the median and the worst of each error over the sets (``version``: the
    architecture of ``model="full"``; the rows give the version of the model that ran)."""
    import torch

    images = [_images(views, height, width, model, seed).to(device) for seed in range(inputs)]

    def run(net):
        with torch.no_grad():
            return [{k: v[0].double().cpu() for k, v in net({"img": img}, gaussians=False).items()
                     if k in ("depth", "pts3d", "camera_poses")} for img in images]

    reference = _load(model, "fp32", device, version)
    version = _version(reference)
    outputs = {"fp32": run(reference)}
    outputs["autocast"] = run(official_mixed_precision(reference))  # the same fp32 weights
    del reference
    outputs["bf16"] = run(_load(model, "bf16", device, version))
    rows = []
    for path, label in ACCURACY_PATHS.items():
        errors = [_errors(ref, out) for ref, out in zip(outputs["fp32"], outputs[path])]
        row = {"kind": "accuracy", "model": model, "version": version, "path": label, "views": views, "height": height,
               "width": width, "device": device, "inputs": inputs}
        for key in errors[0]:
            values = [e[key] for e in errors]
            row[key], row[key + "_worst"], row[key + "_all"] = statistics.median(values), max(values), values
        rows.append(row)
    return rows


def _child(args, version: str, height: int, width: int, *extra) -> list[dict]:
    cmd = [sys.executable, "-m", "wm_core", "bench", "--child", *extra, "--height", str(height), "--width",
           str(width), "--repeats", str(args.repeats), "--device", args.device, "--model-version", version]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if args.cold_above is not None:
        cmd += ["--cold-above", str(args.cold_above)]
    if args.geometry_only:
        cmd.append("--geometry-only")
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        lines = out.stderr.strip().splitlines()
        raise RuntimeError(f"bench child {' '.join(extra)} {width}x{height} failed:\n{out.stderr[-4000:]}",
                           lines[-1] if lines else f"exit status {out.returncode}")
    return json.loads(out.stdout.strip().splitlines()[-1])  # a list of rows


def _size(text: str) -> tuple[int, int]:
    """"WxH" -> (width, height)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT (e.g. 952x714), got {text!r}") from None
    if width <= 0 or height <= 0:
        raise argparse.ArgumentTypeError(f"sizes must be positive, got {text!r}")
    return width, height


def timing_plan(args) -> list[tuple[str, str, int, int]]:
    """The timed (model, version, width, height) entries, each run at every view count and precision."""
    sizes = args.sizes or ([WM2_SIZE, (args.width, args.height)] if args.model_version == "2.0"
                           else [(args.width, args.height)])
    plan = [(args.model, args.model_version, w, h) for w, h in dict.fromkeys(sizes)]
    if args.model_version == "2.0" and args.baseline != "none":
        plan.append((args.baseline, "1.0", args.width, args.height))
    return plan


def _precision_label(precision: str, native: bool) -> str:
    return precision + (" (emulated)" if precision == "bf16" and not native else "")


def print_tables(rows: list[dict]) -> None:
    times = [r for r in rows if r["kind"] == "time"]
    if times:
        done = [r for r in times if "seconds" in r]
        key = lambda r: (r["model"], r["version"], r["views"], r["width"], r["height"])
        reference = {key(r): r["seconds"] for r in done if r["precision"] == "fp32"}
        baseline = {}  # 2.0 against 1.0: the first 1.0 row with the same views and precision
        if {r["version"] for r in done} >= {"1.0", "2.0"}:
            for r in done:
                if r["version"] == "1.0":
                    baseline.setdefault((r["views"], r["precision"]), r)
        print("\n| model | version | views | size | precision | device | threads | s / forward (median) | peak GiB | "
              "estimate GiB | speed-up |" + (" vs 1.0 |" if baseline else ""))
        print("| --- " * (11 + bool(baseline)) + "|")
        for r in times:
            size = f"{r['width']}x{r['height']}"
            label = _precision_label(r["precision"], r["bf16_native"])
            if "seconds" not in r:
                why = f"failed: {r['failed']}" if "failed" in r else f"skipped ({r['skipped']})"
                print(f"| {r['model']} | {r['version']} | {r['views']} | {size} | {label} | {r['device']} | - | "
                      f"{why} |" + " - |" * (3 + bool(baseline)))
                continue
            ref = reference.get(key(r))
            speedup = f"{ref / r['seconds']:.2f}x" if ref else "-"
            seconds = f"{r['seconds']:.2f}" + (" (cold)" if r.get("cold") else "")
            line = (f"| {r['model']} | {r['version']} | {r['views']} | {size} | {label} | {r['device']} | "
                    f"{r['threads']} | {seconds} | {r['peak_gib']:.2f} | {r['estimate_gib']:.2f} | {speedup} |")
            if baseline:
                base = baseline.get((r["views"], r["precision"]))
                line += f" {r['seconds'] / base['seconds']:.2f}x |" if base and r["version"] != "1.0" else " - |"
            print(line)
        if baseline:
            sizes = sorted({f"{b['width']}x{b['height']}" for b in baseline.values()})
            print(f"(vs 1.0: time per forward against the 1.0 row with the same views and precision, at "
                  f"{', '.join(sizes)}; estimate: memory.py's peak for the run, weights + activations)")
    acc = [r for r in rows if r["kind"] == "accuracy"]
    if acc:
        print("\n| model | version | against fp32 | views | size | inputs | depth rel. err mean / p99 | "
              "points err / extent | rotation err (deg) | translation dir. err (deg) |")
        print("| --- " * 10 + "|")
        both = lambda r, key, fmt: f"{r[key]:{fmt}} ({r[key + '_worst']:{fmt}})"
        for r in acc:
            print(f"| {r['model']} | {r['version']} | {r['path']} | {r['views']} | {r['width']}x{r['height']} | "
                  f"{r['inputs']} | {both(r, 'depth_rel_mean', '.2%')} / {both(r, 'depth_rel_p99', '.2%')} | "
                  f"{both(r, 'points_rel_extent', '.2%')} | {both(r, 'rotation_deg_max', '.3f')} | "
                  f"{both(r, 'translation_dir_deg_max', '.3f')} |")
        print("(median over the input sets, worst in brackets; rotation and translation: the worst view of a set)")


def _print_plan(args, plan) -> None:
    import torch

    native = bf16_is_native(torch.device(args.device))
    rows = len(plan) * len(args.views) * len(args.precisions)
    per_row = 1 if args.repeats == 0 else args.repeats + 1
    print(f"bench: {rows} timed rows, each in its own process: "
          + ("one cold forward" if args.repeats == 0 else f"1 warm-up + {args.repeats} timed forwards")
          + f" ({'at most ' if args.cold_above is not None or args.skip_after is not None else ''}"
          f"{rows * per_row} forwards in all)", flush=True)
    if args.cold_above is not None and args.repeats:
        print(f"  a row whose warm-up forward takes over {args.cold_above:g} s reports that one cold forward",
              flush=True)
    if args.skip_after is not None:
        print(f"  once a row takes over {args.skip_after:g} s per forward, the larger view counts of its model, "
              "size and precision are skipped", flush=True)
    for model, version, w, h in plan:
        print(f"  {model} {version}: {w}x{h}, views {' '.join(map(str, args.views))}, "
              f"{' '.join(_precision_label(p, native) for p in args.precisions)}", flush=True)
    if args.accuracy_models:
        print(f"  accuracy: {' '.join(args.accuracy_models)} ({args.model_version} for 'full'), "
              f"{args.accuracy_views} views at {args.width}x{args.height}, {args.accuracy_inputs} input sets, "
              "3 forwards each in fp32, autocast and bf16", flush=True)
    else:
        print("  accuracy: none", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m wm_core bench", description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--model-version", choices=list(VERSIONS), default="1.0",
                        help="1.0 (default): the model alone; 2.0: the 2.0 model at --sizes next to --baseline (1.0)")
    parser.add_argument("--views", type=int, nargs="+", default=None,
                        help="view counts (default 1 2 4 8; with --model-version 2.0: 2 4)")
    parser.add_argument("--height", type=int, default=378,
                        help="input height, multiple of 14 (default 378): of the 1.0 rows and the accuracy rows")
    parser.add_argument("--width", type=int, default=518, help="input width, multiple of 14 (default 518)")
    parser.add_argument("--sizes", type=_size, nargs="+", default=None, metavar="WxH",
                        help="input sizes of the timed model (default: --width x --height; with --model-version 2.0: "
                             "952x714 and --width x --height)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed forwards per row, after a warm-up (default 3; 0 = one cold forward)")
    parser.add_argument("--cold-above", type=float, default=None, metavar="SECONDS",
                        help="a row whose warm-up forward takes longer reports that one cold forward (skips repeats)")
    parser.add_argument("--skip-after", type=float, default=None, metavar="SECONDS",
                        help="skip the larger view counts of a model, size and precision once one took longer "
                             "per forward")
    parser.add_argument("--precisions", nargs="+", choices=PRECISIONS, default=list(PRECISIONS))
    parser.add_argument("--model", default="full",
                        help="timed model: 'full' (official size of --model-version, random weights; default), "
                             "'default' (the bundled 1.0 demo model) or a folder")
    parser.add_argument("--baseline", default="full",
                        help="with --model-version 2.0: the 1.0 model timed next to it ('full' = full-size 1.0, "
                             "random weights; default), 'default', a 1.0 folder, or 'none'")
    parser.add_argument("--accuracy-models", nargs="*", default=None,
                        help="models for the bf16-vs-fp32 accuracy rows (default: full default; with "
                             "--model-version 2.0: none; pass nothing to skip)")
    parser.add_argument("--accuracy-views", type=int, default=2, help="views for the accuracy rows (default 2)")
    parser.add_argument("--accuracy-inputs", type=int, default=3,
                        help="input sets per accuracy model; rows give the median and the worst (default 3)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--geometry-only", action="store_true", help="skip the Gaussian branch")
    parser.add_argument("--json", type=Path, help="also write every row to this file (after each row)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--child-accuracy", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    wm2 = args.model_version == "2.0"
    if args.views is None:
        args.views = [2, 4] if wm2 else [1, 2, 4, 8]
    if args.accuracy_models is None:
        args.accuracy_models = [] if wm2 else ["full", "default"]
    if args.child:
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        if args.child_accuracy:
            result = accuracy(args.model, args.views[0], args.height, args.width, args.device, args.accuracy_inputs,
                              args.model_version)
        else:
            result = [measure(args.model, args.precisions[0], args.views[0], args.height, args.width, args.repeats,
                              args.device, not args.geometry_only, args.model_version, args.cold_above)]
        print(json.dumps(result))
        return 0
    import torch

    plan = timing_plan(args)
    _print_plan(args, plan)
    rows, failed, begin = [], False, time.perf_counter()

    def save():
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rows, indent=1))

    total, slow = len(plan) * len(args.views) * len(args.precisions), {}
    native = bf16_is_native(torch.device(args.device))
    for model, version, width, height in plan:
        for views in sorted(args.views):
            for precision in args.precisions:
                label = f"{model} {version} {views} view(s) {width}x{height} {precision}"
                row = {"kind": "time", "model": model, "version": version, "precision": precision, "views": views,
                       "height": height, "width": width, "device": args.device, "bf16_native": native}
                entry = (model, version, width, height, precision)
                if entry in slow:  # --skip-after: fewer views already took longer than that
                    row["skipped"] = f"{slow[entry]['seconds']:.0f} s at {slow[entry]['views']} view(s)"
                    note = f"skipped ({row['skipped']} > --skip-after {args.skip_after:g} s)"
                else:
                    try:
                        (row,) = _child(args, version, height, width, "--model", model, "--precisions", precision,
                                        "--views", str(views))
                        note = f"{row['seconds']:.2f} s/forward{' (cold)' if row['cold'] else ''}, peak " \
                               f"{row['peak_gib']:.2f} GiB (estimate {row['estimate_gib']:.2f})"
                        if args.skip_after is not None and row["seconds"] > args.skip_after:
                            slow[entry] = row
                    except RuntimeError as e:
                        failed = True
                        print(e.args[0], file=sys.stderr)
                        row["failed"], note = e.args[1], f"failed: {e.args[1]}"
                rows.append(row)
                save()
                elapsed = (time.perf_counter() - begin) / 60
                print(f"[{len(rows)}/{total}, {elapsed:.1f} min] {label}: {note}", flush=True)
    try:
        for model in args.accuracy_models:
            rows += _child(args, args.model_version, args.height, args.width, "--child-accuracy", "--model", model,
                           "--views", str(args.accuracy_views), "--accuracy-inputs", str(args.accuracy_inputs))
            save()
    except RuntimeError as e:
        print(e.args[0], file=sys.stderr)
        failed = True
    print_tables(rows)
    save()
    return 1 if failed else 0
