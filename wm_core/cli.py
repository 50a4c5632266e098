"""``python -m wm_core reconstruct INPUT --out DIR ...``: a reconstruction folder from images.

The output folder follows ``outdir.OutputFolder``: complete or absent, replacing only a previous
result, one run per folder. Every check that needs no decoded pixel runs first (options, output
folder, inputs from their headers, priors, model configuration, memory). Exit code 0 only on
success, 130 on Ctrl-C, 128 + N on SIGTERM / SIGHUP (cleaned up like Ctrl-C); a first Ctrl-C once
``--refine-gaussians`` has begun ends the refinement only, and the run writes its state so far (exit
0, with a note; ``RefineStop``). Errors print one line
naming the file or value (with ``--json-progress``, as a JSON object ``{"error": ..., "type": ...}``).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path

from .contract import LENS_MODELS, MAX_INPUT_SIZE, MAX_VIEWS, PREPROCESS_MODES, WINDOW_OVERLAP
from .outdir import OutputFolder
from .reconstruction.mesh import DEPTH_RANGE, MAX_POINTS, MIN_POINTS, NORMAL_SOURCES, MeshOptions
from .reconstruction.result import COLMAP_POINTS, DEFAULT_FORMATS, FORMATS
from .reconstruction.select import FilterOptions
from .solve.shot import SolveOptions


EPILOG = """\
priors: --cameras gives poses and/or intrinsics per image name (schema of the cameras.json this
tool writes); --depth-dir gives depth maps matched by file stem (.npy float, 16-bit .png with
--depth-scale metres per unit, .exr). With poses, every output lands in the cameras' frame and
scale; without them, in the first camera's frame (OpenCV axes: x right, y down, z forward).
"""


def _frame_range(text: str) -> range:
    try:
        parts = [int(p) for p in text.split(":")]
        if len(parts) not in (2, 3):
            raise ValueError
        frames = range(*parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP[:STEP] integers, got {text!r}") from None
    if len(frames) == 0 or frames.start < 0 or frames.step < 1:
        raise argparse.ArgumentTypeError(f"{text!r} selects no frame (need 0 <= START < STOP, STEP >= 1)")
    return frames


def _number(low: float, low_included: bool = True, high: float = math.inf, whole: bool = False):
    """An argparse type: a finite number (a whole one with ``whole``) in the given range."""
    bound = f"{'>=' if low_included else '>'} {low:g}" + (f" and <= {high:g}" if high < math.inf else "")

    def parse(text: str):
        try:
            value = int(text) if whole else float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and (value >= low if low_included else value > low) and value <= high):
            raise argparse.ArgumentTypeError(f"expected a {'whole' if whole else 'finite'} number {bound}, got {text!r}")
        return value

    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m wm_core reconstruct", description=__doc__.splitlines()[0],
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", type=Path, nargs="+", help="a folder of images, image files, or a video file")
    p.add_argument("--out", type=Path, required=True, help="output folder (refused if it exists, see --overwrite)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a previous result in --out (only on success; a folder holding anything else is refused)")
    p.add_argument("--model", default=None,
                   help="checkpoint folder (config.json or config.yaml + model.safetensors; a downloaded 2.0 "
                        "repository folder holding HY-WorldMirror-2.0/ too) or HuggingFace id: the official "
                        "tencent/HunyuanWorld-Mirror (1.0) or tencent/HY-World-2.0 (2.0) (default: the bundled small "
                        "demo model)")
    p.add_argument("--offline", action="store_true",
                   help="never download: a Hugging Face id only from the local cache (as HF_HUB_OFFLINE=1)")
    p.add_argument("--cameras", type=Path, help="cameras.json with pose and K priors per image name")
    p.add_argument("--depth-dir", type=Path, help="folder of depth priors matched to images by file stem")
    p.add_argument("--depth-scale", type=_number(0, False), default=0.001,
                   help="metres per unit of integer depth files (default 0.001: millimetres)")
    p.add_argument("--no-poses", action="store_true", help="ignore pose priors from --cameras")
    p.add_argument("--no-intrinsics", action="store_true", help="ignore intrinsics priors from --cameras")
    p.add_argument("--pose-output", choices=["aligned", "prior"], default="aligned",
                   help="cameras written: predicted ones aligned to the priors (default), or the prior poses")
    p.add_argument("--intrinsics-output", choices=["prior", "predicted"], default="prior",
                   help="K written when intrinsics are given: the given K (default) or the predicted one")
    p.add_argument("--mode", choices=PREPROCESS_MODES, default=None,
                   help="fit to the model size: centre crop, white pad, or resize (default: the model's; crop for "
                        "1.0, resize with the aspect kept for 2.0)")
    p.add_argument("--size", type=_number(14, high=MAX_INPUT_SIZE, whole=True), default=None,
                   help="model input size, a multiple of 14 (default: the model's; 518 for 1.0, 952 on the long "
                        "side and never above the images' for 2.0, 154 for the bundled demo model)")
    p.add_argument("--fps", type=_number(0, False), help="video input: frames per second to sample")
    p.add_argument("--max-frames", type=_number(1, whole=True), help="video input: at most this many frames, evenly spread")
    p.add_argument("--frames", type=_frame_range, metavar="START:STOP[:STEP]",
                   help="video input: exactly these 0-based frame indices (STOP excluded), instead of --fps")
    p.add_argument("--max-views", type=_number(1, high=MAX_VIEWS, whole=True), default=64,
                   help=f"refuse more views than this (default 64, at most {MAX_VIEWS})")
    p.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda", "mps"], help="default cpu")
    p.add_argument("--no-gaussians", action="store_true", help="skip the Gaussian branch (less memory and time)")
    p.add_argument("--memory-limit", type=_number(0, False), metavar="GIB",
                   help="refuse runs estimated to need more than this (default: the free memory)")
    p.add_argument("--dtype", default="auto", choices=["auto", "fp32", "bf16"],
                   help="precision: bf16 (fast where native; sensitive layers in fp32), fp32 (the reference path), "
                        "or auto (default: bf16 where the CPU has AMX/AVX512-BF16 or the GPU supports bf16, else "
                        "fp32; elsewhere bf16 is emulated, slower than fp32 but half the weight memory)")
    d = FilterOptions()
    p.add_argument("--conf-percentile", type=_number(0, high=99.999), default=None,
                   help="drop the lowest N %% point confidences per view (default: the model's; 10 for 1.0, 0 for 2.0)")
    p.add_argument("--no-edge-filter", action="store_true", help="keep depth/normal edge pixels")
    p.add_argument("--depth-edge", type=_number(0, False), default=d.depth_edge_threshold,
                   help=f"relative 3x3 depth range of an edge (default {d.depth_edge_threshold})")
    p.add_argument("--normal-edge", type=_number(0, False), default=None,
                   help="normal angle of an edge in degrees (default: the model's; 5 for 1.0, 1 for 2.0)")
    p.add_argument("--no-depth-mask", action="store_true",
                   help="keep the pixels a 2.0 model marks invalid or sky (its depth mask; 1.0 has none)")
    p.add_argument("--depth-mask-threshold", type=_number(0, high=0.999), default=None,
                   help="keep pixels whose depth-mask probability exceeds this (default: the model's, 0.45)")
    p.add_argument("--min-depth", type=_number(0), default=d.min_depth, help="drop pixels nearer than this (model units)")
    p.add_argument("--voxel-size", type=_number(0), default=0.002,
                   help="Gaussian merge voxel in model units (default 0.002, official; 0 = one per pixel)")
    p.add_argument("--window", type=_number(3, high=MAX_VIEWS, whole=True), metavar="N",
                   help="at most N views per forward pass: longer inputs run as overlapping windows chained into one "
                        "frame (memory of one window, time linear in the views; at most --max-views)")
    p.add_argument("--window-overlap", type=_number(2, high=MAX_VIEWS, whole=True), default=WINDOW_OVERLAP, metavar="K",
                   help=f"--window: views shared by consecutive windows (default {WINDOW_OVERLAP})")
    p.add_argument("--refine-cameras", action="store_true",
                   help="solve the cameras and one lens by bundle adjustment of feature tracks (frames of one size; "
                        "given poses and intrinsics stay fixed); result.json gets a solve section")
    p.add_argument("--solve-window", type=_number(1, high=64, whole=True), default=5, metavar="N",
                   help="--refine-cameras: match each frame with the next N frames (default 5)")
    p.add_argument("--lens", choices=list(LENS_MODELS), default="RADIAL",
                   help="--refine-cameras: lens model (default RADIAL: f, cx, cy, k1, k2)")
    p.add_argument("--fixed-focal", action="store_true", help="--refine-cameras: keep the focal length as started")
    p.add_argument("--nodal", action=argparse.BooleanOptionalAction, default=None,
                   help="--refine-cameras: a nodal (tripod) shot, rotations and lens about one optical centre "
                        "(--no-nodal: a free camera; default: detected from the tracks)")
    m = MeshOptions()
    p.add_argument("--mesh", action="store_true",
                   help="also write mesh.ply and mesh.glb: the watertight surface of the kept points by screened "
                        "Poisson, oriented by the predicted normals, trimmed where the points end, vertex-coloured "
                        "(2 or more views; needs pymeshlab)")
    p.add_argument("--mesh-depth", type=_number(DEPTH_RANGE[0], high=DEPTH_RANGE[1], whole=True), default=m.depth,
                   metavar="D", help=f"--mesh: octree depth, the finest cell 1/2^D of the scene (default {m.depth}; "
                                     "each level up: up to 4x the time and memory)")
    p.add_argument("--mesh-trim", type=_number(0, high=0.999), default=m.trim, metavar="Q",
                   help=f"--mesh: remove the vertices below this quantile of Poisson's sampling density, where it "
                        f"closed the surface without points (default {m.trim}; 0 keeps it watertight)")
    p.add_argument("--mesh-triangles", type=_number(0, whole=True), default=m.triangles, metavar="N",
                   help="--mesh: decimate to at most N triangles (default 0: as Poisson makes them)")
    p.add_argument("--mesh-views", type=_number(0, whole=True), nargs="+", metavar="I",
                   help="--mesh: only the points of these views (0-based, input order; default: all)")
    p.add_argument("--mesh-max-points", type=_number(MIN_POINTS, whole=True), default=MAX_POINTS, metavar="N",
                   help=f"--mesh: above N points, average them per voxel down to N first (default {MAX_POINTS}: "
                        "bounds the time and memory)")
    p.add_argument("--mesh-normals", choices=list(NORMAL_SOURCES), default=m.normals,
                   help="--mesh: orient Poisson by the model's predicted normals (default) or by normals estimated "
                        "from the points' neighbours (as tools without a normal-predicting model do)")
    p.add_argument("--refine-gaussians", type=_number(1, whole=True), default=None, metavar="N",
                   help="refine the Gaussians by N iterations of 3DGS optimisation (L1 + D-SSIM, densify / prune) "
                        "against the input views from the output cameras; one view per iteration (on a 2-core CPU 1-3 s "
                        "each at the demo model's size; gsplat on CUDA). Ctrl-C ends it and keeps the state so far")
    p.add_argument("--formats", nargs="*", choices=FORMATS, default=list(DEFAULT_FORMATS), metavar="FORMAT",
                   help=f"files to write besides result.npz/json: {' '.join(FORMATS)} (default: all but "
                        "colmap-text; colmap is the binary COLMAP model, colmap-text adds its .txt files; none "
                        "after --formats writes only the result files)")
    p.add_argument("--colmap-points", type=_number(0, whole=True), default=COLMAP_POINTS, metavar="N",
                   help=f"at most N points in the COLMAP model, a seeded random subset (default {COLMAP_POINTS}; "
                        "0 = all; points.ply keeps every point)")
    p.add_argument("--json-progress", action="store_true", help="print one JSON object per line (for tools)")
    return p


class Progress:
    """Stage reports as a text bar on stderr, or JSON lines on stdout."""

    def __init__(self, as_json: bool):
        self.as_json = as_json
        self.start = time.perf_counter()
        self.refining_began = False  # a "refining" stage was reported (RefineStop)

    def __call__(self, stage: str, fraction: float):
        self.refining_began = self.refining_began or stage == "refining"
        if self.as_json:
            print(json.dumps({"stage": stage, "fraction": round(float(fraction), 4),
                              "elapsed": round(time.perf_counter() - self.start, 2)}), flush=True)
        else:
            bar = "#" * int(20 * fraction)
            print(f"\r{stage:>9s} [{bar:<20s}] {100 * fraction:3.0f}% {time.perf_counter() - self.start:6.1f}s",
                  end="", file=sys.stderr, flush=True)

    def note(self, text: str):
        """A one-line remark for the user (``{"note": ...}`` in JSON mode)."""
        if self.as_json:
            print(json.dumps({"note": text}), flush=True)
        else:
            print(f"\nnote: {text}", file=sys.stderr, flush=True)

    def done(self, message: dict):
        if self.as_json:
            print(json.dumps({"stage": "done", **message}), flush=True)
        else:
            print(file=sys.stderr)
            print(f"wrote {message['out']}: {message['num_points']} points, {message['num_gaussians']} Gaussians, "
                  f"{message['num_views']} cameras (frame: {message['frame']})")

    def fail(self, error: BaseException):
        if self.as_json:
            print(json.dumps({"error": str(error) or type(error).__name__, "type": type(error).__name__}), flush=True)
        else:
            print(file=sys.stderr)
            print(f"error: {str(error) or type(error).__name__}", file=sys.stderr)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where the run is so that it cleans up as on Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise Terminated(signum)


def _catch_termination() -> dict:
    """Turn SIGTERM / SIGHUP into :class:`Terminated` (main thread only); returns the old handlers."""
    old = {}
    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            try:
                old[name] = signal.signal(getattr(signal, name), _raise_terminated)
            except ValueError:  # not the main thread: leave the handlers alone
                pass
    return old


class RefineStop:
    """The first SIGINT (Ctrl-C, the add-on's Cancel while refining) once the "refining" stage has
    begun asks the Gaussian refinement to end after its current iteration (a no-op when it has
    already ended: the run completes either way, so a Cancel that arrives late loses nothing);
    before it, or a second time, SIGINT interrupts the run as usual (KeyboardInterrupt: nothing is
    written). Called, it answers whether the refinement should end (the refinement polls it)."""

    def __init__(self, progress: Progress):
        self.progress, self.requested, self.noted = progress, False, False

    def handle(self, signum, frame):
        if not self.progress.refining_began or self.requested:
            raise KeyboardInterrupt
        self.requested = True  # no printing here: the handler may interrupt a print

    def __call__(self) -> bool:
        if self.requested and not self.noted:
            self.noted = True
            self.progress.note("ending the Gaussian refinement here (Ctrl-C again aborts the run)")
        return self.requested


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    progress = Progress(args.json_progress)
    handlers = _catch_termination()
    refine_stop = RefineStop(progress)
    try:
        handlers["SIGINT"] = signal.signal(signal.SIGINT, refine_stop.handle)
    except ValueError:  # not the main thread
        pass
    try:
        from .inputs import load_priors, load_views, plan_views
        from .reconstruction.gaussian_refine import RefineOptions
        from .reconstruction.pipeline import reconstruct
        from .reconstruction.result import write_outputs
        from .reconstruction.run import preflight
        from .weights import DEFAULT_MODEL_NOTE

        filters = FilterOptions(args.conf_percentile, not args.no_edge_filter, args.depth_edge, args.normal_edge,
                                args.min_depth, not args.no_depth_mask, args.depth_mask_threshold)
        model_path = Path(args.model) if args.model is not None and Path(args.model).exists() else None
        protect = [*args.input, args.cameras, args.depth_dir, model_path]
        with OutputFolder(args.out, args.overwrite, protect, note=progress.note) as out:
            if args.model is None:
                print(f"note: {DEFAULT_MODEL_NOTE}", file=sys.stderr)
            source = args.input[0] if len(args.input) == 1 else args.input
            plan = plan_views(source, fps=args.fps, max_frames=args.max_frames, frames=args.frames)
            checks = dict(model=args.model, mode=args.mode, max_views=args.max_views, device=args.device,
                          dtype=args.dtype, gaussians=not args.no_gaussians, memory_limit_gib=args.memory_limit,
                          offline=args.offline, refine_cameras=args.refine_cameras, window=args.window,
                          mesh=MeshOptions(args.mesh_depth, args.mesh_trim, args.mesh_triangles,
                                           None if args.mesh_views is None else tuple(args.mesh_views),
                                           args.mesh_max_points, args.mesh_normals) if args.mesh else None,
                          refine_gaussians=None if args.refine_gaussians is None else RefineOptions(args.refine_gaussians))
            size, checks["mode"] = preflight(plan, target_size=args.size, **checks)
            priors = load_priors(plan, cameras=args.cameras, depth=args.depth_dir, depth_scale=args.depth_scale)
            views = load_views(plan)
            recon = reconstruct(
                views, poses=priors.c2w, intrinsics=priors.K, depth=priors.depth,
                use_poses=not args.no_poses, use_intrinsics=not args.no_intrinsics, target_size=size,
                filters=filters, voxel_size=args.voxel_size, pose_output=args.pose_output,
                intrinsics_output=args.intrinsics_output, progress=progress,
                solve_options=SolveOptions(args.solve_window, args.lens, args.fixed_focal, args.nodal),
                window_overlap=args.window_overlap, stop_refining=refine_stop, **checks)
            for note in recon.info["notes"]:
                progress.note(note)
            progress("writing", 0.0)
            write_outputs(recon, out.tmp, args.formats, original_images=views.images,
                          colmap_points=args.colmap_points)
            progress("writing", 1.0)
            out.publish()
        progress.done({"out": str(args.out), "num_views": len(recon.names), "num_points": int(recon.mask.sum()),
                       "num_gaussians": int(len(recon.gaussian_means)), "frame": recon.frame})
        return 0
    except Terminated as e:
        progress.fail(RuntimeError(f"stopped by {e}; nothing was written"))
        return 128 + e.signum
    except KeyboardInterrupt:
        progress.fail(RuntimeError("interrupted; nothing was written"))
        return 130
    except MemoryError:
        progress.fail(MemoryError("out of memory; try fewer views, a smaller --size or --dtype bf16"))
        return 1
    except Exception as e:  # every failure ends as one clear line and a non-zero exit
        progress.fail(e)
        return 1
    finally:
        for name, handler in handlers.items():
            signal.signal(getattr(signal, name), handler)
