"""Batch reconstruction in background mode:

    blender -b [scene.blend] --python <extension dir>/worldmirror_blender/batch.py -- \\
        --input DIR_OR_VIDEO --out result.blend [--priors-from-camera NAME | --priors-from-cameras A,B,...] \\
        [--use-poses/--no-use-poses] [--use-lenses/--no-use-lenses] [--model PATH_OR_HUB_ID] \\
        [--export-dir DIR] [--python-exe PYTHON]

--priors-from-camera takes one (animated) camera of the opened file over the frame range, one scene
frame per input frame (from the scene's start frame); --priors-from-cameras takes one camera per
input image, in the images' natural sort order. With either, poses and lenses are used unless
switched off. The add-on is enabled by this script. The worker Python comes from --python-exe,
then the add-on preference, then $WORLDMIRROR_PYTHON. The opened .blend is never overwritten.
Exit code 0 on success, 1 with one line on stderr otherwise.
"""

import argparse
import importlib
import importlib.util
import sys
from pathlib import Path

import addon_utils
import bpy

EXTENSION_DIR = Path(__file__).resolve().parents[1]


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
    addon_utils.enable(name, default_set=True)
    if name not in bpy.context.preferences.addons:
        raise RuntimeError(f"could not enable the WorldMirror add-on ({name})")
    return importlib.import_module(f"{name}.worldmirror_blender")


def parse(argv):
    p = argparse.ArgumentParser(prog="batch.py", description=__doc__.splitlines()[0])
    p.add_argument("--input", required=True, type=Path, help="a folder of images or a video file")
    p.add_argument("--out", required=True, type=Path, help="the .blend to save the result into")
    priors = p.add_mutually_exclusive_group()
    priors.add_argument("--priors-from-camera", metavar="NAME", help="one animated camera over the frame range")
    priors.add_argument("--priors-from-cameras", metavar="A,B,...", help="one camera per image, in image order")
    p.add_argument("--use-poses", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--use-lenses", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--model", help="checkpoint folder or Hugging Face id (default: the preference, by default "
                                   "the bundled small demo model)")
    p.add_argument("--export-dir", type=Path, help="also write gaussians.ply, cameras.json and a COLMAP model here")
    p.add_argument("--python-exe", default="", help="the worker Python (a Python with torch)")
    return p.parse_args(argv)


def main(argv) -> int:
    args = parse(argv)
    opened = Path(bpy.data.filepath).resolve() if bpy.data.filepath else None
    if opened is not None and args.out.resolve() == opened:
        raise ValueError(f"--out {args.out} is the opened file; choose another path (inputs stay untouched)")
    addon = enable_addon()
    from_module = addon.preferences.preferences()
    if args.model:
        is_folder = Path(args.model).exists()
        from_module.model_source = "CHECKPOINT" if is_folder else "HUB"
        if is_folder:
            from_module.checkpoint_path = str(Path(args.model).resolve())
        else:
            from_module.hub_id = args.model
    scene = bpy.context.scene
    s = scene.worldmirror
    s.source = "FOLDER" if args.input.is_dir() else "VIDEO"
    s.folder, s.video = (str(args.input.resolve()), "") if args.input.is_dir() else ("", str(args.input.resolve()))
    s.use_poses, s.use_lenses = args.use_poses, args.use_lenses
    cameras = ""
    if args.priors_from_camera:
        s.camera_priors, cameras = "SCENE_CAMERA", args.priors_from_camera
    elif args.priors_from_cameras:
        s.camera_priors, cameras = "SELECTED", args.priors_from_cameras
    result = bpy.ops.worldmirror.reconstruct(python_exe=args.python_exe, cameras=cameras)
    if result != {"FINISHED"}:
        raise RuntimeError(f"reconstruction failed: {s.status}")
    root = bpy.data.objects[s.status.removeprefix("done: ")]
    if args.export_dir:
        for fmt in ("PLY", "CAMERAS", "COLMAP"):
            addon.operators.export_reconstruction(root, args.export_dir, fmt)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(args.out.resolve()), copy=True)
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
