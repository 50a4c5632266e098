"""Batch reconstruction in background mode:

    blender -b [scene.blend] --python <extension dir>/worldmirror_blender/batch.py -- \\
        (--input DIR_OR_VIDEO | --clip NAME) --out result.blend \\
        [--priors-from-camera NAME | --priors-from-cameras A,B,...] \\
        [--use-poses/--no-use-poses] [--use-lenses/--no-use-lenses] [--model PATH_OR_HUB_ID] \\
        [--refine-cameras [--lens MODEL] [--solve-window N] [--[no-]nodal]] [--mesh] [--refine-gaussians N] \\
        [--export-dir DIR] [--python-exe PYTHON]

The frames are --input (a folder of images or a video file) or --clip, a Movie Clip of the opened file
(its image sequence or movie from the clip's start frame, as the panel's Movie Clip source); exactly one
of them. --priors-from-camera takes one (animated) camera of the opened file over the frame range, one
scene frame per input frame (from the scene's start frame, or the clip's); --priors-from-cameras takes
one camera per input image, in the images' natural sort order. With either, poses and lenses are used
unless switched off. The add-on is enabled by this script. The worker Python comes from --python-exe,
then the add-on preference, then $WORLDMIRROR_PYTHON. --model is a Hugging Face id only when it
is unmistakably one (``owner/name`` that is no local path); anything else is a local folder. --out
and --export-dir are checked before the job (a new or empty export folder, outside the input), and
appear only once everything is written. --refine-cameras solves the cameras and one lens by bundle
adjustment after the model (frames of one size; the root records the solve); with --clip the clip's
tracking camera gets the solved lens and distortion, saved with it in --out. --mesh adds the Poisson
surface of the points under the root (the panel's Mesh, its depth and trim). --refine-gaussians N
(a whole number >= 1) optimises the Gaussians for N iterations against the input images after the
model (the panel's Refine Gaussians; slow on a CPU: 1 s or more per iteration for 77 000 Gaussians);
the root records the refinement's report. The opened .blend and the inputs are never written.
Exit code 0 on success, 1 with one line on stderr otherwise.
"""

import argparse
import contextlib
import importlib
import importlib.util
import os
import shutil
import sys
import tempfile
import uuid
from pathlib import Path

import addon_utils
import bpy

EXTENSION_DIR = Path(__file__).resolve().parents[1]


def _contract():
    """The engine's contract module read straight from the extension (pure Python), before the add-on
    is enabled: the options below are parsed first."""
    spec = importlib.util.spec_from_file_location("worldmirror_batch_contract", EXTENSION_DIR / "wm_core" / "contract.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


LENS_MODELS = tuple(_contract().LENS_MODELS)  # the Lens model setting's choices


def enable_addon():
    """Enable this extension (installed, or straight from its folder) and return its package."""
    for module in addon_utils.modules():
        if Path(module.__file__).resolve().parent == EXTENSION_DIR:
            name = module.__name__
            break
    else:  # an unpacked folder or a source checkout: import it under a fixed name
        name = "worldmirror_batch"
        spec = importlib.util.spec_from_file_location(name, EXTENSION_DIR / "__init__.py",
                                                      submodule_search_locations=[str(EXTENSION_DIR)])
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    if name not in bpy.context.preferences.addons:  # enabling an enabled add-on registers it again
        addon_utils.enable(name, default_set=True)
    if name not in bpy.context.preferences.addons:
        raise RuntimeError(f"could not enable the WorldMirror add-on ({name})")
    return importlib.import_module(f"{name}.worldmirror_blender")


def parse(argv):
    p = argparse.ArgumentParser(prog="batch.py", description=__doc__.splitlines()[0])
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--input", type=Path, help="a folder of images or a video file (or --clip)")
    source.add_argument("--clip", metavar="NAME", help="a Movie Clip of the opened file (or --input); with "
                                                       "--refine-cameras its tracking camera gets the solved lens")
    p.add_argument("--out", required=True, type=Path, help="the .blend to save the result into")
    priors = p.add_mutually_exclusive_group()
    priors.add_argument("--priors-from-camera", metavar="NAME", help="one animated camera over the frame range")
    priors.add_argument("--priors-from-cameras", metavar="A,B,...", help="one camera per image, in image order")
    p.add_argument("--use-poses", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--use-lenses", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--model", help="checkpoint folder (or a downloaded repository holding HY-WorldMirror-2.0/) or "
                                   "Hugging Face id (default: the preference, by default the bundled small demo model)")
    p.add_argument("--refine-cameras", action="store_true",
                   help="solve the cameras and one lens by bundle adjustment (frames of one size)")
    p.add_argument("--lens", choices=LENS_MODELS, default="RADIAL", help="--refine-cameras: the lens model")
    p.add_argument("--nodal", action=argparse.BooleanOptionalAction, default=None,
                   help="--refine-cameras: a nodal (tripod) shot, one optical centre (--no-nodal: a free camera; "
                        "default: detected)")
    p.add_argument("--solve-window", type=int, default=5, metavar="N",
                   help="--refine-cameras: match each frame with the next N frames (1 to 64)")
    p.add_argument("--mesh", action="store_true",
                   help="also build the Poisson surface of the points (2 or more views; pymeshlab in the worker)")
    p.add_argument("--refine-gaussians", type=int, metavar="N",
                   help="optimise the Gaussians for N iterations against the images (N >= 1; slow on a CPU)")
    p.add_argument("--export-dir", type=Path, help="also write gaussians.ply, cameras.json and a COLMAP model here")
    p.add_argument("--python-exe", default="", help="the worker Python (a Python with torch)")
    return p.parse_args(argv)


def _clip_file(clip) -> Path:
    """The clip's movie or first image, absolute (a path relative to the opened file resolved)."""
    return Path(bpy.path.abspath(clip.filepath)).resolve()


def movie_clip(name: str):
    """The opened file's Movie Clip ``name`` whose frames exist; ValueError naming it (and the clips there are)."""
    clip = bpy.data.movieclips.get(name)
    if clip is None:
        there = ", ".join(repr(c.name) for c in bpy.data.movieclips) or "none"
        raise ValueError(f"--clip {name!r}: no Movie Clip of that name in this file (its clips: {there})")
    if not _clip_file(clip).is_file():
        raise ValueError(f"--clip {name!r}: its file {_clip_file(clip)} is missing")
    return clip


def source_path(args, clip) -> Path:
    """What the job reads: --input, or the clip's image folder (a sequence) or movie file."""
    if clip is None:
        return args.input
    return _clip_file(clip).parent if clip.source == "SEQUENCE" else _clip_file(clip)


def check_targets(args, source: Path) -> None:
    """Refuse, before the job, an --out or --export-dir this run could not write or must not touch
    (``source``: what the job reads, see source_path)."""
    opened = Path(bpy.data.filepath).resolve() if bpy.data.filepath else None
    out = args.out.resolve()
    if out.suffix.lower() != ".blend":
        raise ValueError(f"--out {args.out}: expected a path ending in .blend")
    if out.is_dir():
        raise ValueError(f"--out {args.out} is a folder; expected the .blend file to write")
    if out == opened:
        raise ValueError(f"--out {args.out} is the opened file; choose another path (inputs stay untouched)")
    _check_creatable(out.parent, "--out")
    if args.export_dir is None:
        return
    export, read = args.export_dir.resolve(), source.resolve()
    if export == read or read in export.parents:
        raise ValueError(f"--export-dir {args.export_dir} is inside the input {source}; inputs stay untouched")
    if export.exists() and (not export.is_dir() or any(export.iterdir())):
        raise ValueError(f"--export-dir {args.export_dir} exists and is not an empty folder; choose a new one")
    if export in out.parents:
        raise ValueError(f"--out {args.out} is inside --export-dir {args.export_dir}; choose one outside it")
    _check_creatable(export.parent, "--export-dir")


def _check_creatable(folder: Path, option: str) -> None:
    """``folder`` exists or can be made: its nearest existing ancestor is a folder this user can write."""
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{option}: cannot write into {folder} ({existing} is not a writable folder)")


def _made_folder(folder: Path) -> list[Path]:
    """Create ``folder`` with its parents; the folders made (to remove on failure)."""
    missing = [p for p in (folder, *folder.parents) if not p.exists()]
    folder.mkdir(parents=True, exist_ok=True)
    return missing


def save_outputs(addon, root, out: Path, export_dir: Path | None) -> None:
    """Save the .blend (and the exports) all or nothing: each is written beside its target under a
    temporary name (the .blend in the target's folder, so relative paths stay right) and moved into
    place once everything is written; on failure what this run wrote is removed."""
    made, written = [], []
    staged_blend = out.with_name(f".{out.stem}-{uuid.uuid4().hex[:8]}.blend")
    try:
        made += _made_folder(out.parent)
        if export_dir is not None:
            made += _made_folder(export_dir.parent)
            staged_export = Path(tempfile.mkdtemp(prefix=f".{export_dir.name}-", dir=export_dir.parent))
            written.append(staged_export)
            for fmt in addon.build.export.FORMATS:
                addon.build.export.export_reconstruction(root, staged_export, fmt)
        written.append(staged_blend)
        bpy.ops.wm.save_as_mainfile(filepath=str(staged_blend), copy=True)
        if export_dir is not None:
            if export_dir.exists():
                export_dir.rmdir()  # empty (checked before the job): the staged folder takes its place
            staged_export.rename(export_dir)
            written[0] = export_dir  # in place now: still this run's until the .blend is
        os.replace(staged_blend, out)
    except BaseException:
        for path in written:
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
        for folder in sorted(made, key=lambda p: len(p.parts), reverse=True):
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


def main(argv) -> int:
    args = parse(argv)
    if args.input is not None and not args.input.exists():
        raise ValueError(f"--input {args.input}: no such file or folder")
    clip = movie_clip(args.clip) if args.clip is not None else None
    if not 1 <= args.solve_window <= 64:
        raise ValueError(f"--solve-window {args.solve_window}: expected 1 to 64 frames")
    if args.refine_gaussians is not None and args.refine_gaussians < 1:
        raise ValueError(f"--refine-gaussians {args.refine_gaussians}: expected a whole number of iterations >= 1")
    check_targets(args, source_path(args, clip))
    addon = enable_addon()
    model = addon.preferences.model_choice(args.model) if args.model else None
    from_module = addon.preferences.preferences()
    if model is not None:
        from_module.model_source = model[0]
        if model[0] == "CHECKPOINT":
            from_module.checkpoint_path = model[1]
        else:
            from_module.hub_id = model[1]
    scene = bpy.context.scene
    s = scene.worldmirror
    if clip is not None:
        s.source, s.clip, s.folder, s.video = "CLIP", clip, "", ""
    else:
        s.source = "FOLDER" if args.input.is_dir() else "VIDEO"
        s.folder, s.video = (str(args.input.resolve()), "") if args.input.is_dir() else ("", str(args.input.resolve()))
    s.use_poses, s.use_lenses = args.use_poses, args.use_lenses
    s.refine_cameras, s.solve_lens, s.solve_window = args.refine_cameras, args.lens, args.solve_window
    s.solve_motion = next(motion for motion, nodal in addon.gather.NODAL_OF_MOTION.items() if nodal is args.nodal)
    s.import_mesh = args.mesh
    s.refine_gaussians = args.refine_gaussians is not None
    if s.refine_gaussians:
        s.refine_iterations = args.refine_gaussians
    cameras = ""
    if args.priors_from_camera:
        s.camera_priors, cameras = "SCENE_CAMERA", args.priors_from_camera
    elif args.priors_from_cameras:
        s.camera_priors, cameras = "SELECTED", args.priors_from_cameras
    result = bpy.ops.worldmirror.reconstruct(python_exe=args.python_exe, cameras=cameras)
    if result != {"FINISHED"}:
        raise RuntimeError(f"reconstruction failed: {s.status}")
    root = s.result
    save_outputs(addon, root, args.out.resolve(), args.export_dir.resolve() if args.export_dir else None)
    print(f"WorldMirror: saved {root.name} into {args.out}", flush=True)
    return 0


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    try:
        code = main(argv)
    except Exception as e:  # one clear line and a non-zero exit, for batch pipelines
        print(f"WorldMirror batch: error: {e}", file=sys.stderr)
        code = 1
    sys.exit(code)
