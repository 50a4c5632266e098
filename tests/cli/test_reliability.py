"""The reliability suite of the engine: hostile but realistic inputs to ``python -m wm_core
reconstruct`` and ``wm_core.reconstruct``, each a row of :data:`CASES`.

Every row states the input, the words the message must contain, the exit code, and what is left
afterwards, and the test asserts all of it: the exit code, the message (one line, no traceback),
that the input folder, priors and model are byte-identical afterwards (the whole case folder is
hashed before and after), that no output, partial, old or lock folder is left, and for the rows
that need a process of their own (signals, peak memory, two runs at once, the network) what that
process did. ``before`` records how the row ended before the reliability work (issue 12): "bug",
"weak" (a poor message or a late refusal) or "held"; ``python tools/reliability_table.py`` prints
the table with the add-on's rows (tests/blender/test_addon_hostile.py).

Most rows run the CLI in this process (``cli.main``), which is what the resident worker does too;
the tiny golden model makes a full run a second or two.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from PIL import Image

from paths import REPO
from peak_memory import run_measured
from run_inputs import (H, K, W, c2w, camera_view, leftovers, tree_state, write_cameras, write_depths,  # noqa: F401
                        write_images)
from wm_core import cli
from wm_core.contract import RESULT_SCHEMA

FAST = ["--size", "140", "--formats", "points"]
NOTHING = "nothing: no output, partial or lock folder; inputs, priors and model byte-identical"


def previous_result(folder: Path) -> Path:
    folder.mkdir(parents=True)
    (folder / "result.json").write_text(json.dumps({"schema": RESULT_SCHEMA}))
    (folder / "points.ply").write_bytes(b"the previous result")
    return folder


def copy_model(model_dir: Path, target: Path) -> Path:
    target.mkdir(parents=True)
    for f in ("config.json", "model.safetensors"):
        (target / f).write_bytes((model_dir / f).read_bytes())
    return target


# --- the table -------------------------------------------------------------------------------------------------------

@dataclass
class Setup:
    """What a row runs: CLI ``args`` (``--out`` and ``--model`` are added unless given) or an API ``call``."""

    args: list = field(default_factory=list)
    needles: list = field(default_factory=list)
    code: int = 1
    model: object = "tiny"  # "tiny" = the golden tiny model; None = no --model (the bundled demo model)
    out: Path | None = None  # default: <case>/out
    call: Callable | None = None  # API rows: raises (code 1) or returns (code 0)
    changes: set = field(default_factory=set)  # paths (relative to the case folder) that may change on success


@dataclass(frozen=True)
class Case:
    """A row: ``setup`` for the rows run by :func:`test_row`; for a row with a process of its own,
    ``test`` names the test that runs it ("file.py::name[param]") and ``expect`` / ``code`` say what it asserts."""

    id: str
    before: str  # "bug" | "weak" | "held"
    what: str
    setup: Callable | None = None  # (case folder, tiny model folder) -> Setup
    left: str = NOTHING
    test: str = ""
    expect: str = ""
    code: int | None = None


CASES: list[Case] = []


def case(id: str, before: str, what: str, left: str = NOTHING):
    def register(setup):
        CASES.append(Case(id, before, what, setup, left))
        return setup
    return register


# Output folder --------------------------------------------------------------------------------------------------------

@case("out_exists", "held", "--out is an existing folder, no --overwrite", "the folder as it was")
def _(tmp, model):
    write_images(tmp / "images")
    previous_result(tmp / "out")
    return Setup([tmp / "images"], ["output folder exists", "--overwrite"])


@case("overwrite_foreign_folder", "bug", "--overwrite on a folder holding thesis.txt and a subfolder",
      "thesis.txt and the subfolder intact")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "out" / "chapters").mkdir(parents=True)
    (tmp / "out" / "thesis.txt").write_text("three years of work")
    return Setup([tmp / "images", "--overwrite"], ["replaces only a previous WorldMirror result", "no result.json"])


@case("overwrite_result_plus_foreign_file", "bug", "--overwrite on a previous result someone added notes.txt to",
      "the folder as it was")
def _(tmp, model):
    write_images(tmp / "images")
    previous_result(tmp / "out")
    (tmp / "out" / "notes.txt").write_text("mine")
    return Setup([tmp / "images", "--overwrite"], ["notes.txt", "which no result writes"])


@case("overwrite_model_inside_out", "bug", "--overwrite with the --model checkpoint inside --out",
      "the checkpoint byte-identical")
def _(tmp, model):
    write_images(tmp / "images")
    out = previous_result(tmp / "out")
    inside = copy_model(model, out / "depth")  # even under a name results use
    return Setup([tmp / "images", "--overwrite"], ["holds the input", str(inside)], model=inside)


@case("overwrite_input_folder", "held", "--overwrite with --out = the input folder")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--overwrite"], ["holds the input"], out=tmp / "images")


@case("overwrite_cameras_inside_out", "held", "--overwrite with --cameras inside --out")
def _(tmp, model):
    write_images(tmp / "images")
    out = previous_result(tmp / "out")
    cameras = write_cameras(out / "cameras.json", [camera_view(i) for i in range(2)])
    return Setup([tmp / "images", "--overwrite", "--cameras", cameras], ["holds the input", "cameras.json"])


@case("overwrite_depth_inside_out", "held", "--overwrite with --depth-dir inside --out")
def _(tmp, model):
    write_images(tmp / "images")
    out = previous_result(tmp / "out")
    depth = write_depths(out / "depth")
    return Setup([tmp / "images", "--overwrite", "--depth-dir", depth], ["holds the input", str(depth)])


@case("overwrite_other_schema", "weak", "--overwrite on a result.json of another tool or version")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "out").mkdir()
    (tmp / "out" / "result.json").write_text(json.dumps({"schema": "colmap"}))
    return Setup([tmp / "images", "--overwrite"], ["not a WorldMirror result of this version"])


@case("overwrite_previous_result", "held", "--overwrite on a previous result", "the new result in its place")
def _(tmp, model):
    write_images(tmp / "images")
    previous_result(tmp / "out")
    return Setup([tmp / "images", "--overwrite", *FAST], ["wrote"], code=0, changes={"out"})


@case("overwrite_failed_run_keeps_previous", "held", "--overwrite on a previous result, and the run fails",
      "the previous result as it was")
def _(tmp, model):
    (tmp / "images").mkdir()
    previous_result(tmp / "out")
    return Setup([tmp / "images", "--overwrite"], ["no images"])


@case("overwrite_dot_in_foreign_cwd", "bug", "--out . --overwrite in a folder that holds other things",
      "the folder as it was, no ..old- folder")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "work").mkdir()
    (tmp / "work" / "todo.txt").write_text("x")
    return Setup([tmp / "images", "--overwrite"], ["replaces only a previous", str(tmp / "work")],
                 out=Path("."))  # run from tmp/work (see run_row)


@case("out_is_a_file", "held", "--out is an existing file")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "out").write_text("a file")
    return Setup([tmp / "images"], ["exists"])


@case("out_under_a_file", "held", "--out below a regular file")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "blocker").write_text("a regular file")
    return Setup([tmp / "images"], ["cannot write", "blocker"], out=tmp / "blocker" / "out")


@case("out_root", "weak", "--out /")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--overwrite"], ["file system root"], out=Path("/"))


@case("failed_run_removes_created_parents", "bug", "--out new/deeper/out with a bad input",
      "no new/ folder")
def _(tmp, model):
    (tmp / "images").mkdir()
    return Setup([tmp / "images"], ["no images"], out=tmp / "new" / "deeper" / "out")


@case("stale_partial_swept", "bug", "a .out.partial- folder left by a killed run, then a new run",
      "the new result; the stale folder removed with a note")
def _(tmp, model):
    write_images(tmp / "images")
    stale = tmp / ".out.partial-killed"
    stale.mkdir()
    (stale / "points.ply").write_bytes(b"x" * 1000)
    return Setup([tmp / "images", *FAST], ["removed .out.partial-killed", "wrote"], code=0,
                 changes={"out", ".out.partial-killed", ".out.partial-killed/points.ply"})


@case("result_permissions", "weak", "a result is created with the umask's permissions, not 0700",
      "the result, mode 0777 & ~umask")
def _(tmp, model):
    write_images(tmp / "images")

    def check():
        umask = os.umask(0)
        os.umask(umask)
        assert ((tmp / "out").stat().st_mode & 0o777) == 0o777 & ~umask
    return Setup([tmp / "images", *FAST], ["wrote"], code=0, changes={"out"}, call=check)


# Network consent ------------------------------------------------------------------------------------------------------

@case("model_missing_relative", "held", "--model ./mymodel that does not exist")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images"], ["./mymodel", "no such folder"], model="./mymodel")


@case("model_missing_absolute", "held", "--model /nonexistent/dir")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images"], ["/nonexistent/dir", "no such folder"], model="/nonexistent/dir")


@case("model_three_segments", "held", "--model owner/name/extra that does not exist")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images"], ["a/b/c", "no such folder"], model="a/b/c")


@case("model_backslash", "weak", "--model models\\wm (a Windows path) that does not exist")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images"], ["models\\wm", "no such folder"], model="models\\wm")


@case("model_file_not_folder", "held", "--model is a .safetensors file")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images"], ["config.json"], model=model / "model.safetensors")


# Limits before decoding -----------------------------------------------------------------------------------------------

@case("size_14000", "bug", "--size 14000")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--size", "14000"], ["--size", "<= 4088"], code=2)


@case("size_not_multiple", "held", "--size 150 (not a multiple of 14)")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--size", "150"], ["150", "multiple of 14"])


@case("fifo_image", "bug", "a FIFO named b.png in the folder (would block for ever)")
def _(tmp, model):
    write_images(tmp / "images")
    os.mkfifo(tmp / "images" / "b.png")
    return Setup([tmp / "images"], [str(tmp / "images" / "b.png"), "regular file"])


@case("dev_zero_image", "bug", "a symlink z.png -> /dev/zero (endless bytes)")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "images" / "z.png").symlink_to("/dev/zero")
    return Setup([tmp / "images"], [str(tmp / "images" / "z.png"), "regular file"])


@case("sparse_huge_file", "weak", "a 3 GB (sparse) file named big.png")
def _(tmp, model):
    write_images(tmp / "images")
    with open(tmp / "images" / "big.png", "wb") as f:
        f.truncate(3 * 2**30)
    return Setup([tmp / "images"], [str(tmp / "images" / "big.png")])


@case("one_pixel_image", "weak", "a 1x1 image (became 41k points)")
def _(tmp, model):
    (tmp / "images").mkdir()
    assert cv2.imwrite(str(tmp / "images" / "dot.png"), np.zeros((1, 1, 3), np.uint8))
    return Setup([tmp / "images"], [str(tmp / "images" / "dot.png"), "1x1"])


@case("decompression_bomb", "held", "a 20000x20000 1-bit PNG of 50 kB")
def _(tmp, model):
    (tmp / "images").mkdir()
    Image.new("1", (20000, 20000)).save(tmp / "images" / "huge.png")
    return Setup([tmp / "images"], [str(tmp / "images" / "huge.png"), "too large"])


@case("too_many_views", "held", "3 images with --max-views 2")
def _(tmp, model):
    write_images(tmp / "images", 3)
    return Setup([tmp / "images", "--max-views", "2"], ["3 views", "maximum of 2", "--max-views"])


@case("max_views_zero", "weak", "--max-views 0")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--max-views", "0"], ["--max-views", ">= 1"], code=2)


@case("max_views_huge", "weak", "--max-views 100000")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--max-views", "100000"], ["--max-views", "<= 1024"], code=2)


@case("memory_limit_tiny", "held", "--memory-limit 0.01 (GiB): refused before the model loads")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--memory-limit", "0.01", *FAST], ["need about", "is the limit", "GiB"])


@case("memory_limit_zero", "weak", "--memory-limit 0")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--memory-limit", "0"], ["--memory-limit", "> 0"], code=2)


# Names ------------------------------------------------------------------------------------------------------------------

@case("colmap_name_collision", "bug", "a b.png and a_b.png (one COLMAP image name): failed after inference")
def _(tmp, model):
    write_images(tmp / "images", names=["a b.png", "a_b.png"])
    return Setup([tmp / "images", "--size", "140"], ["a b.png", "a_b.png"])


@case("newline_in_name", "weak", "an image named 'a\\nb.png': failed after inference")
def _(tmp, model):
    write_images(tmp / "images", names=["ok.png", "a\nb.png"])
    return Setup([tmp / "images", "--size", "140"], ["control character"])


@case("same_stem_two_suffixes", "held", "a.png and a.jpg (same stem): outputs named apart", "the result")
def _(tmp, model):
    write_images(tmp / "images", names=["a.png", "a.jpg"])
    return Setup([tmp / "images", "--size", "140", "--formats", "depth"], ["wrote"], code=0, changes={"out"})


@case("duplicate_names_from_two_folders", "held", "x/a.png and y/a.png given as files")
def _(tmp, model):
    a, = write_images(tmp / "x", names=["a.png"])
    b, = write_images(tmp / "y", names=["a.png"], seed=1)
    return Setup([a, b], ["unique"])


@case("macos_dot_underscore_skipped", "held", "a macOS ._a.png beside the images", "the result")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "images" / "._img_0.png").write_bytes(b"\x00\x05\x16\x07 AppleDouble")
    return Setup([tmp / "images", *FAST], ["wrote"], code=0, changes={"out"})


@case("subfolder_named_png_skipped", "held", "a subfolder named x.png", "the result")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "images" / "x.png").mkdir()
    return Setup([tmp / "images", *FAST], ["wrote"], code=0, changes={"out"})


@case("thumbs_db_skipped", "held", "a Thumbs.db beside the images", "the result")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "images" / "Thumbs.db").write_bytes(b"\xd0\xcf\x11\xe0")
    return Setup([tmp / "images", *FAST], ["wrote"], code=0, changes={"out"})


@case("notes_txt_in_folder", "held", "notes.txt among the images")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "images" / "notes.txt").write_text("sunny")
    return Setup([tmp / "images"], [str(tmp / "images" / "notes.txt")])


# Image files ------------------------------------------------------------------------------------------------------------

@case("garbage_png", "held", "x.png holding text")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "images" / "x.png").write_bytes(b"this is not a PNG at all" * 40)
    return Setup([tmp / "images"], [str(tmp / "images" / "x.png"), "not a readable image"])


@case("broken_symlink", "held", "x.png, a symlink to nowhere")
def _(tmp, model):
    write_images(tmp / "images")
    (tmp / "images" / "x.png").symlink_to(tmp / "nowhere.png")
    return Setup([tmp / "images"], [str(tmp / "images" / "x.png")])


@case("truncated_png", "held", "a PNG cut in half")
def _(tmp, model):
    first, _ = write_images(tmp / "images")
    data = first.read_bytes()
    first.write_bytes(data[:len(data) // 2])
    return Setup([tmp / "images"], [str(first), "truncated"])


@case("truncated_jpeg", "held", "a JPEG cut in half")
def _(tmp, model):
    (tmp / "images").mkdir()
    path = tmp / "images" / "a.jpg"
    assert cv2.imwrite(str(path), (np.random.default_rng(0).random((H, W, 3)) * 255).astype(np.uint8))
    path.write_bytes(path.read_bytes()[:600])
    return Setup([tmp / "images"], [str(path)])


@case("empty_folder", "held", "an empty folder")
def _(tmp, model):
    (tmp / "images").mkdir()
    return Setup([tmp / "images"], [str(tmp / "images"), "no images"])


@case("missing_input", "held", "an input path that does not exist")
def _(tmp, model):
    return Setup([tmp / "nothing_here"], [str(tmp / "nothing_here")])


@case("unsupported_suffix", "held", "a single file photo.heic")
def _(tmp, model):
    (tmp / "photo.heic").write_bytes(b"ftypheic")
    return Setup([tmp / "photo.heic"], [str(tmp / "photo.heic"), "unsupported"])


@case("undecodable_video", "held", "clip.mp4 of random bytes")
def _(tmp, model):
    video = tmp / "clip.mp4"
    video.write_bytes(np.random.default_rng(1).integers(0, 256, 20_000, dtype=np.uint8).tobytes())
    return Setup([video], [str(video)])


@case("fifo_video", "bug", "a FIFO named clip.mp4")
def _(tmp, model):
    os.mkfifo(tmp / "clip.mp4")
    return Setup([tmp / "clip.mp4"], [str(tmp / "clip.mp4"), "regular file"])


# Options ----------------------------------------------------------------------------------------------------------------

@case("min_depth_nan", "weak", "--min-depth nan (exited 0 with 0 points)")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--min-depth", "nan"], ["--min-depth", "'nan'"], code=2)


@case("fps_on_folder", "weak", "--fps 5 on a folder of images (ignored silently)")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--fps", "5"], ["video input only"])


@case("max_frames_on_folder", "weak", "--max-frames 3 on a folder of images (ignored silently)")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--max-frames", "3"], ["video input only"])


@case("frames_on_folder", "weak", "--frames 0:2 on a folder of images")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--frames", "0:2"], ["video input only"])


@case("frames_empty_range", "held", "--frames 5:2")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--frames", "5:2"], ["selects no frame"], code=2)


@case("fps_zero", "weak", "--fps 0")
def _(tmp, model):
    return Setup([tmp / "clip.mp4", "--fps", "0"], ["--fps", "> 0"], code=2)


@case("conf_percentile_100", "held", "--conf-percentile 100 (would drop every point)")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--conf-percentile", "100"], ["--conf-percentile"], code=2)


@case("depth_scale_zero", "weak", "--depth-scale 0")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--depth-scale", "0"], ["--depth-scale", "> 0"], code=2)


@case("voxel_size_negative", "weak", "--voxel-size -1")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--voxel-size", "-1"], ["--voxel-size", ">= 0"], code=2)


@case("colmap_points_negative", "held", "--colmap-points -1")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--colmap-points", "-1"], ["--colmap-points"], code=2)


@case("device_mps_missing", "held", "--device mps on Linux (no such device)")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--device", "mps"], ["mps", "--device cpu"])


@case("unknown_format", "held", "--formats obj")
def _(tmp, model):
    write_images(tmp / "images")
    return Setup([tmp / "images", "--formats", "obj"], ["--formats", "obj"], code=2)


# Model files ------------------------------------------------------------------------------------------------------------

def _model_with(tmp, model, config=None, weights: bytes | None = None) -> Path:
    folder = copy_model(model, tmp / "model")
    if config is not None:
        (folder / "config.json").write_text(config if isinstance(config, str) else json.dumps(config))
    if weights is not None:
        (folder / "model.safetensors").write_bytes(weights)
    return folder


def _tiny_config(model, **changes) -> dict:
    config = json.loads((model / "config.json").read_text())
    for path, value in changes.items():
        section, _, key = path.rpartition(".")
        target = config
        for part in section.split(".") if section else []:
            target = target.setdefault(part, {})
        target[key] = value
    return config


@case("config_bool_as_string", "weak", 'config.json with "enable_gs": "false" (counted as true)')
def _(tmp, model):
    write_images(tmp / "images")
    folder = _model_with(tmp, model, _tiny_config(model, **{"worldmirror.enable_gs": "false"}))
    return Setup([tmp / "images"], ["worldmirror.enable_gs", "true or false"], model=folder)


@case("config_huge_iterations", "weak", "config.json with camera_head.num_iterations 1e9 (hung)")
def _(tmp, model):
    write_images(tmp / "images")
    folder = _model_with(tmp, model, _tiny_config(model, **{"overrides.camera_head.num_iterations": 10**9}))
    return Setup([tmp / "images"], ["overrides.camera_head.num_iterations", "between 1 and 64"], model=folder)


@case("config_not_json", "held", "config.json that is not JSON")
def _(tmp, model):
    write_images(tmp / "images")
    folder = _model_with(tmp, model, "{not json")
    return Setup([tmp / "images"], [str(folder / "config.json"), "JSON"], model=folder)


@case("config_unknown_section", "held", "config.json with an unknown overrides section")
def _(tmp, model):
    write_images(tmp / "images")
    folder = _model_with(tmp, model, _tiny_config(model, **{"overrides.bogus.x": 1}))
    return Setup([tmp / "images"], ["bogus"], model=folder)


@case("pickle_as_safetensors", "held", "a pickle renamed model.safetensors (never unpickled)")
def _(tmp, model):
    write_images(tmp / "images")
    import pickle

    class Boom:
        def __reduce__(self):
            return (os.system, (f"touch {tmp / 'pwned'}",))
    folder = _model_with(tmp, model, weights=pickle.dumps(Boom()))
    return Setup([tmp / "images", *FAST], [str(folder / "model.safetensors"), "safetensors"], model=folder)


@case("truncated_weights", "held", "model.safetensors cut in half")
def _(tmp, model):
    write_images(tmp / "images")
    data = (model / "model.safetensors").read_bytes()
    folder = _model_with(tmp, model, weights=data[:len(data) // 2])
    return Setup([tmp / "images", *FAST], [str(folder / "model.safetensors")], model=folder)


@case("weights_of_another_model", "held", "config.json of one model, weights of a wider one")
def _(tmp, model):
    write_images(tmp / "images")
    folder = _model_with(tmp, model, _tiny_config(model, **{"worldmirror.embed_dim": 2 * _tiny_config(model).get(
        "worldmirror", {}).get("embed_dim", 64)}))
    return Setup([tmp / "images", *FAST], [str(folder)], model=folder)


@case("no_weights_file", "held", "a model folder without model.safetensors")
def _(tmp, model):
    write_images(tmp / "images")
    folder = _model_with(tmp, model)
    (folder / "model.safetensors").unlink()
    return Setup([tmp / "images", *FAST], ["no model.safetensors"], model=folder)


@case("config_fifo", "bug", "a FIFO named config.json in the model folder (would block for ever)")
def _(tmp, model):
    write_images(tmp / "images")
    folder = _model_with(tmp, model)
    (folder / "config.json").unlink()
    os.mkfifo(folder / "config.json")
    return Setup([tmp / "images"], [str(folder / "config.json"), "regular file"], model=folder)


@case("weights_dev_zero", "bug", "model.safetensors, a symlink to /dev/zero")
def _(tmp, model):
    write_images(tmp / "images")
    folder = _model_with(tmp, model)
    (folder / "model.safetensors").unlink()
    (folder / "model.safetensors").symlink_to("/dev/zero")
    return Setup([tmp / "images", *FAST], [str(folder / "model.safetensors"), "regular file"], model=folder)


# Priors -----------------------------------------------------------------------------------------------------------------

def _cameras_row(views, needles, before="held"):
    def setup(tmp, model):
        write_images(tmp / "images", 3)
        cameras = write_cameras(tmp / "cameras.json", views)
        return Setup([tmp / "images", "--cameras", cameras], [str(cameras), *needles])
    return setup


def _depth_row(name, bad, needles, write=np.save):
    def setup(tmp, model):
        write_images(tmp / "images", 3)
        depth_dir = write_depths(tmp / "depth", 3)
        write(depth_dir / name, bad)
        return Setup([tmp / "images", "--depth-dir", depth_dir], [str(depth_dir / name), *needles])
    return setup


def _set(matrix, i, j, value):
    m = np.array(matrix, dtype=float)
    m[i, j] = value
    return m.tolist()


_scaled = np.eye(4)
_scaled[:3, :3] *= 2.0
_depth = np.full((H // 2, W // 2), 2.0, np.float32)
_eye = np.eye(H // 2, W // 2, dtype=bool)

for _id, _what, _views, _needles in [
    ("cameras_lack_a_view", "cameras.json without img_2.png", [camera_view(0), camera_view(1)], ["img_2.png"]),
    ("cameras_unknown_name", "cameras.json with an unknown name",
     [camera_view(i) for i in range(3)] + [camera_view(0, name="ghost.png")], ["ghost.png"]),
    ("pose_nan", "a pose with NaN", [camera_view(0), camera_view(1, c2w=_set(c2w(1), 0, 3, float("nan"))),
                                     camera_view(2)], ["img_1.png", "NaN"]),
    ("pose_inf", "a pose with Inf", [camera_view(0), camera_view(1, c2w=_set(c2w(1), 1, 1, float("inf"))),
                                     camera_view(2)], ["img_1.png", "Inf"]),
    ("K_nan", "a K with NaN", [camera_view(0), camera_view(1), camera_view(2, K=_set(K, 0, 2, float("nan")))],
     ["img_2.png", "NaN"]),
    ("focal_zero", "fx = 0", [camera_view(0), camera_view(1, K=_set(K, 0, 0, 0.0)), camera_view(2)],
     ["img_1.png", "fx=0"]),
    ("focal_negative", "fy = -100", [camera_view(0), camera_view(1), camera_view(2, K=_set(K, 1, 1, -100.0))],
     ["img_2.png", "fy=-100"]),
    ("rotation_with_scale", "a pose whose rotation is scaled by 2",
     [camera_view(0), camera_view(1, c2w=_scaled.tolist()), camera_view(2)], ["img_1.png", "orthonormal"]),
]:
    case(_id, "held", _what)(_cameras_row(_views, _needles))

_far = np.eye(4)
_far[:3, 3] = [1e30, 0.0, 0.0]
case("translation_implausible", "weak", "a camera 1e30 units from the origin (finished with collapsed centres)")(
    _cameras_row([camera_view(0), camera_view(1, c2w=_far.tolist()), camera_view(2)], ["img_1.png", "1e+30"]))
case("focal_implausible", "weak", "fx = fy = 1e6 for a 140 px image (failed late or gave nonsense)")(
    _cameras_row([camera_view(0), camera_view(1, K=_set(_set(K, 0, 0, 1e6), 1, 1, 1e6)), camera_view(2)],
                 ["img_1.png", "1e+06"]))
case("focal_aspect_implausible", "weak", "fx = 100, fy = 2000 (pixel aspect 20)")(
    _cameras_row([camera_view(0), camera_view(1, K=_set(K, 1, 1, 2000.0)), camera_view(2)], ["img_1.png"]))


@case("cameras_not_json", "held", "cameras.json that is not JSON")
def _(tmp, model):
    write_images(tmp / "images", 3)
    (tmp / "cameras.json").write_text("{nope")
    return Setup([tmp / "images", "--cameras", tmp / "cameras.json"], [str(tmp / "cameras.json")])


@case("cameras_fifo", "bug", "--cameras naming a FIFO (would block for ever)")
def _(tmp, model):
    write_images(tmp / "images", 3)
    os.mkfifo(tmp / "cameras.json")
    return Setup([tmp / "images", "--cameras", tmp / "cameras.json"], [str(tmp / "cameras.json"), "regular file"])


@case("cameras_missing_file", "held", "--cameras pointing nowhere")
def _(tmp, model):
    write_images(tmp / "images", 3)
    return Setup([tmp / "images", "--cameras", tmp / "nope.json"], [str(tmp / "nope.json")])


for _id, _what, _name, _bad, _needles in [
    ("depth_nan", "a depth map with NaN", "img_1.npy", np.where(_eye, np.nan, _depth), ["NaN"]),
    ("depth_inf", "a depth map with Inf", "img_2.npy", np.where(_eye, np.inf, _depth), ["Inf"]),
    ("depth_negative", "a depth map with negative values", "img_1.npy", np.where(_eye, -1.0, _depth), ["negative"]),
    ("depth_all_zero", "a depth map of zeros", "img_1.npy", np.zeros_like(_depth), ["all values are 0"]),
    ("depth_other_aspect", "a 70x70 depth map for a 140x112 image", "img_0.npy", np.full((70, 70), 2.0, np.float32),
     ["70x70", "aspect"]),
    ("depth_object_array", "a depth .npy holding Python objects (never unpickled)", "img_1.npy",
     np.array([{"a": 1}], dtype=object), ["img_1.npy"]),
]:
    case(_id, "held", _what)(_depth_row(_name, _bad, _needles,
                                        write=(lambda p, a: np.save(p, a, allow_pickle=True)) if _bad.dtype == object
                                        else np.save))


@case("depth_8bit_png", "held", "an 8-bit PNG as depth")
def _(tmp, model):
    write_images(tmp / "images", 2)
    depth = write_depths(tmp / "depth", 1)
    assert cv2.imwrite(str(depth / "img_1.png"), np.full((H, W), 9, np.uint8))
    return Setup([tmp / "images", "--depth-dir", depth], [str(depth / "img_1.png"), "8-bit"])


@case("depth_saturated_png16", "weak", "a 16-bit depth PNG of 65535 everywhere (sensor 'no return')")
def _(tmp, model):
    write_images(tmp / "images", 2)
    depth = write_depths(tmp / "depth", 1)
    assert cv2.imwrite(str(depth / "img_1.png"), np.full((H, W), 65535, np.uint16))
    return Setup([tmp / "images", "--depth-dir", depth], ["img_1.png", "all values are 0"])


@case("depth_duplicate_stems", "weak", "img_0.npy and img_0.png in the depth folder (one picked at random)")
def _(tmp, model):
    write_images(tmp / "images", 2)
    depth = write_depths(tmp / "depth", 2)
    assert cv2.imwrite(str(depth / "img_0.png"), np.full((H, W), 2000, np.uint16))
    return Setup([tmp / "images", "--depth-dir", depth], ["img_0.npy", "img_0.png"])


@case("depth_missing_for_a_view", "held", "a depth folder without img_1's map")
def _(tmp, model):
    write_images(tmp / "images", 2)
    depth = write_depths(tmp / "depth", 1)
    return Setup([tmp / "images", "--depth-dir", depth], [str(depth), "img_1.png"])


@case("depth_folder_missing", "held", "--depth-dir pointing nowhere")
def _(tmp, model):
    write_images(tmp / "images", 2)
    return Setup([tmp / "images", "--depth-dir", tmp / "nope"], [str(tmp / "nope")])


@case("depth_fifo", "bug", "a FIFO named img_1.npy in the depth folder")
def _(tmp, model):
    write_images(tmp / "images", 2)
    depth = write_depths(tmp / "depth", 1)
    os.mkfifo(depth / "img_1.npy")
    return Setup([tmp / "images", "--depth-dir", depth], [str(depth / "img_1.npy"), "regular file"])


# Array inputs (the Python API) ----------------------------------------------------------------------------------------

def _array_row(make, needles):
    def setup(tmp, model):
        from wm_core import reconstruct

        return Setup(needles=needles, call=lambda: reconstruct(make(), model=str(model), target_size=140))
    return setup


_rng = np.random.default_rng(3)
for _id, _before, _what, _make, _needles in [
    ("array_int64_0_255", "bug", "int64 arrays of 0..255 (became white)",
     lambda: [_rng.integers(0, 256, (H, W, 3))] * 2, ["int64", "uint8"]),
    ("array_float_0_255", "bug", "float arrays of 0..255 (became white)",
     lambda: [_rng.random((H, W, 3)) * 255] * 2, ["255"]),
    ("array_negative_float", "weak", "float arrays with values below 0",
     lambda: [_rng.random((H, W, 3)) - 0.5] * 2, ["below 0"]),
    ("array_bool", "weak", "bool arrays", lambda: [np.ones((H, W, 3), bool)] * 2, ["bool"]),
    ("array_nan", "held", "float arrays with NaN", lambda: [np.full((H, W, 3), np.nan, np.float32)] * 2, ["NaN"]),
    ("array_wrong_shape", "held", "arrays of shape [H, W, 5]", lambda: [np.zeros((H, W, 5), np.float32)] * 2,
     ["[H, W, 3]"]),
]:
    case(_id, _before, _what)(_array_row(_make, _needles))


@case("array_uint16", "held", "uint16 arrays: scaled by 65535", "the reconstruction")
def _(tmp, model):
    from wm_core import reconstruct

    images = [(_rng.random((H, W, 3)) * 65535).astype(np.uint16) for _ in range(2)]

    def call():
        r = reconstruct(images, model=str(model), target_size=140)
        assert r.images.max() > 128, "uint16 input was not scaled by its range"
    return Setup(code=0, call=call)


# --- running a row -----------------------------------------------------------------------------------------------------

def run_row(row: Case, tmp: Path, model: Path, capsys):
    setup = row.setup(tmp, model)
    before = tree_state(tmp)
    model_state = tree_state(model)
    if setup.args:
        out = setup.out if setup.out is not None else tmp / "out"
        args = [*setup.args, "--out", out]
        if setup.model is not None:
            args += ["--model", model if setup.model == "tiny" else setup.model]
        cwd = os.getcwd()
        os.chdir(tmp / "work" if out == Path(".") else tmp)
        try:
            code = cli.main([str(a) for a in args])
        except SystemExit as e:  # argparse
            code = e.code
        finally:
            os.chdir(cwd)
        captured = capsys.readouterr()
        output = captured.out + captured.err
        if setup.call is not None:
            setup.call()
    else:
        try:
            setup.call()
            code, output = 0, ""
        except Exception as e:  # noqa: BLE001  (API rows: the exception is the message)
            code, output = 1, f"{type(e).__name__}: {e}"
    return setup, before, model_state, code, output


@pytest.mark.parametrize("row", CASES, ids=[c.id for c in CASES])
def test_row(row, tmp_path, tiny_model_dir, capsys):
    tmp = tmp_path / "case"
    tmp.mkdir()
    setup, before, model_state, code, output = run_row(row, tmp, tiny_model_dir, capsys)
    assert code == setup.code, f"{row.id}: exit {code}, expected {setup.code}\n{output}"
    assert "Traceback" not in output, output
    for needle in setup.needles:
        assert str(needle) in output, f"{row.id}: the message does not name {str(needle)!r}:\n{output}"
    if code == 1 and setup.args:
        last = [line for line in output.splitlines() if line.startswith("error: ")]
        assert len(last) == 1 and len(last[0]) > len("error: ") + 10, f"{row.id}: not one clear error line:\n{output}"
    after = tree_state(tmp)
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
    allowed = {k for k in changed if any(k == c or k.startswith(c + "/") for c in setup.changes)}
    assert changed == allowed, f"{row.id}: files changed or were left behind: {sorted(changed - allowed)}"
    assert leftovers(tmp) == [], f"{row.id}: left {leftovers(tmp)}"
    assert tree_state(tiny_model_dir) == model_state
    assert not (tmp / "pwned").exists(), "a pickle was executed"
    if code == 0 and setup.args:
        assert (tmp / "out" / "result.json").is_file(), f"{row.id}: no result"


# --- rows that need a process of their own ----------------------------------------------------------------------------

def start_cli(*args, env=None, cwd=REPO) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "wm_core", "reconstruct", *map(str, args)], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
                            env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})})


HERE = "test_reliability.py::"
PROCESS_CASES = [
    Case("sigterm_while_running", "bug", "SIGTERM during a run (timeouts, docker stop, schedulers); 94 MB left",
         test=HERE + "test_a_signal_mid_run_leaves_nothing[SIGTERM]", expect="stopped by SIGTERM; nothing was written",
         code=143),
    Case("sighup_while_running", "bug", "SIGHUP during a run (terminal closed)",
         test=HERE + "test_a_signal_mid_run_leaves_nothing[SIGHUP]", expect="stopped by SIGHUP", code=129),
    Case("sigint_while_running", "held", "Ctrl-C during a run", test=HERE + "test_a_signal_mid_run_leaves_nothing[SIGINT]",
         expect="interrupted; nothing was written", code=130),
    Case("sigterm_resident_worker", "bug", "SIGTERM to the add-on's resident worker mid-run",
         test="test_worker.py::test_sigterm_mid_run_cleans_up_and_ends_it", expect="stopped by SIGTERM", code=143,
         left=NOTHING + "; the worker ended"),
    Case("two_runs_one_out", "bug", "two runs started together on one --out (both exited 0)",
         test=HERE + "test_two_runs_on_one_out_one_wins_and_the_other_says_so",
         expect="another WorldMirror run (process N) is writing this output folder", code=1,
         left="one result, from the run that won"),
    Case("refused_70_4k_jpegs", "bug", "70 4K JPEGs (7.3 GB before the 64-view refusal)",
         test=HERE + "test_refused_70_4k_jpegs_stay_under_half_a_gigabyte", expect="70 views exceed the maximum of 64",
         code=1, left=NOTHING + "; peak RSS < 0.5 GB"),
    Case("refused_1000_frame_video", "bug", "a 1000-frame video without --max-frames (4.8 GB)",
         test=HERE + "test_refused_1000_frame_video_stays_under_half_a_gigabyte",
         expect="1000 views exceed the maximum of 64 ... --max-frames", code=1, left=NOTHING + "; peak RSS < 0.5 GB"),
    Case("mistyped_local_model", "bug", "--model mymodels/worldmirror beside a mymodels/ folder, HF_HUB_OFFLINE unset",
         test=HERE + "test_the_network_is_reached_only_for_an_unmistakable_hub_id[mistyped_local_path]",
         expect="mymodels/worldmirror: no such folder", code=1, left=NOTHING + "; no connection to the hub"),
    Case("hub_id_control", "held", "--model someone/some-model (a hub id: the control for the row above)",
         test=HERE + "test_the_network_is_reached_only_for_an_unmistakable_hub_id[hub_id_control]",
         expect="could not download 'someone/some-model'", code=1, left=NOTHING + "; the hub was asked"),
    Case("hub_id_offline_flag", "weak", "--model someone/some-model --offline, not in the local cache",
         test=HERE + "test_the_network_is_reached_only_for_an_unmistakable_hub_id[offline_flag]",
         expect="not in the local Hugging Face cache ... --offline", code=1, left=NOTHING + "; no connection"),
    Case("hub_id_hf_hub_offline", "weak", "--model someone/some-model with HF_HUB_OFFLINE=1",
         test=HERE + "test_the_network_is_reached_only_for_an_unmistakable_hub_id[hf_hub_offline]",
         expect="not in the local Hugging Face cache ... HF_HUB_OFFLINE", code=1, left=NOTHING + "; no connection"),
]


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP", "SIGINT"])
def test_a_signal_mid_run_leaves_nothing(tmp_path, tiny_model_dir, signame):
    write_images(tmp_path / "images", 4)
    before = tree_state(tmp_path)
    proc = start_cli(tmp_path / "images", "--out", tmp_path / "out", "--model", tiny_model_dir, "--size", "280",
                     "--json-progress")
    for line in proc.stdout:  # the run is under way: its partial folder exists
        if '"stage": "encoding"' in line:
            break
    assert any(".out.partial-" in p.name for p in tmp_path.iterdir())
    proc.send_signal(getattr(signal, signame))
    rest, err = proc.communicate(timeout=60)
    expected = 130 if signame == "SIGINT" else 128 + getattr(signal, signame)
    assert proc.returncode == expected, (proc.returncode, err)
    message = json.loads(rest.strip().splitlines()[-1])
    assert ("stopped by " + signame if signame != "SIGINT" else "interrupted") in message["error"], message
    assert tree_state(tmp_path) == before and leftovers(tmp_path) == []


def test_two_runs_on_one_out_one_wins_and_the_other_says_so(tmp_path, tiny_model_dir):
    write_images(tmp_path / "images", 6)
    args = [tmp_path / "images", "--out", tmp_path / "out", "--model", tiny_model_dir, "--size", "560",
            "--formats", "points", "--json-progress"]
    runs = [start_cli(*args), start_cli(*args)]  # started together: whichever takes the folder's lock wins
    results = [(p, *p.communicate(timeout=300)) for p in runs]
    winners = [r for r in results if r[0].returncode == 0]
    losers = [r for r in results if r[0].returncode != 0]
    assert len(winners) == 1 and len(losers) == 1, [(p.returncode, out) for p, out, _ in results]
    (winner, _, _), (_, said, _) = winners[0], losers[0]
    # Still running when the loser asked: the lock names it; already done: the folder exists.
    assert f"another WorldMirror run (process {winner.pid})" in said or "output folder exists" in said, said
    print("the loser said:", json.loads(said.strip().splitlines()[-1])["error"])
    assert json.loads((tmp_path / "out" / "result.json").read_text())["names"][0] == "img_0.png"
    assert leftovers(tmp_path) == []


def _links_to_one_image(folder: Path, n: int, width: int, height: int) -> None:
    folder.mkdir()
    first = folder / "frame_000.jpg"
    image = (np.random.default_rng(0).random((height // 8, width // 8, 3)) * 255).astype(np.uint8)
    assert cv2.imwrite(str(first), cv2.resize(image, (width, height)))
    for i in range(1, n):
        os.link(first, folder / f"frame_{i:03d}.jpg")


def test_refused_70_4k_jpegs_stay_under_half_a_gigabyte(tmp_path, tiny_model_dir):
    _links_to_one_image(tmp_path / "images", 70, 3840, 2160)
    before = tree_state(tmp_path)
    run = run_measured("-m", "wm_core", "reconstruct", tmp_path / "images", "--out", tmp_path / "out", "--model",
                       tiny_model_dir)
    code, rss, err = run.code, run.peak_mb, run.stderr
    print(f"refused 70 x 4K JPEGs: peak RSS {rss:.0f} MB")
    assert code == 1 and "70 views exceed the maximum of 64" in err, err
    assert rss < 512, f"peak RSS {rss:.0f} MB: the images were decoded before the refusal"
    assert tree_state(tmp_path) == before and leftovers(tmp_path) == []


def test_refused_1000_frame_video_stays_under_half_a_gigabyte(tmp_path, tiny_model_dir):
    video = tmp_path / "long.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 25, (640, 360))
    frame = (np.random.default_rng(0).random((360, 640, 3)) * 255).astype(np.uint8)
    for i in range(1000):
        writer.write(np.roll(frame, i, axis=1))
    writer.release()
    before = tree_state(tmp_path)
    run = run_measured("-m", "wm_core", "reconstruct", video, "--out", tmp_path / "out", "--model", tiny_model_dir)
    code, rss, err = run.code, run.peak_mb, run.stderr
    print(f"refused 1000-frame video: peak RSS {rss:.0f} MB")
    assert code == 1 and "1000 views exceed the maximum of 64" in err and "--max-frames" in err, err
    assert rss < 512, f"peak RSS {rss:.0f} MB: the frames were decoded before the refusal"
    assert tree_state(tmp_path) == before and leftovers(tmp_path) == []


class CountingServer:
    """A local HTTP endpoint standing in for the Hugging Face hub (HF_ENDPOINT): counts connections and
    answers 404, so a client that reaches it fails fast."""

    def __init__(self):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.connections = 0
        threading.Thread(target=self._serve, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.sock.getsockname()[1]}"

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            with conn:
                conn.settimeout(2)
                try:
                    conn.recv(65536)
                    conn.sendall(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
                except OSError:
                    pass


@pytest.fixture
def hub(tmp_path):
    server = CountingServer()
    env = {"HF_ENDPOINT": server.url, "HF_HOME": str(tmp_path / "hf_home"), "HF_HUB_DISABLE_TELEMETRY": "1"}
    os.environ.pop("HF_HUB_OFFLINE", None)
    yield server, env
    server.sock.close()


@pytest.mark.parametrize("model, extra, env_offline, reaches_hub, needles", [
    ("mymodels/worldmirror", [], False, False, ["mymodels/worldmirror", "no such folder"]),
    ("someone/some-model", [], False, True, ["could not download 'someone/some-model'"]),
    ("someone/some-model", ["--offline"], False, False, ["not in the local Hugging Face cache", "--offline"]),
    ("someone/some-model", [], True, False, ["not in the local Hugging Face cache", "HF_HUB_OFFLINE"]),
], ids=["mistyped_local_path", "hub_id_control", "offline_flag", "hf_hub_offline"])
def test_the_network_is_reached_only_for_an_unmistakable_hub_id(tmp_path, hub, model, extra, env_offline,
                                                               reaches_hub, needles):
    server, env = hub
    (tmp_path / "mymodels").mkdir()  # the folder the user meant: mymodels/worldmirror is a typo of a local path
    write_images(tmp_path / "images", 2)
    before = tree_state(tmp_path)
    if env_offline:
        env = {**env, "HF_HUB_OFFLINE": "1"}
    proc = start_cli("images", "--out", "out", "--model", model, *extra, env=env, cwd=tmp_path)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    for needle in needles:
        assert needle in err, err
    assert (server.connections > 0) == reaches_hub, f"{server.connections} connections to the hub\n{err}"
    assert {k: v for k, v in tree_state(tmp_path).items() if not k.startswith("hf_home")} == {
        k: v for k, v in before.items() if not k.startswith("hf_home")} and leftovers(tmp_path) == []


def test_the_case_table_has_every_row_once():
    ids = [c.id for c in CASES + PROCESS_CASES]
    assert len(ids) == len(set(ids)), "duplicate row ids"
    assert all(c.before in ("bug", "weak", "held") for c in CASES + PROCESS_CASES)
    assert all(c.setup is not None for c in CASES)
    for row in PROCESS_CASES:  # each names a test that exists, so the table lists nothing untested
        file, _, name = row.test.partition("::")
        assert f"def {name.split('[')[0]}(" in (Path(__file__).parent / file).read_text(), row.test
