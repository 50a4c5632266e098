"""Helpers for the add-on tests: the built extension, installed into this test run's user profile."""

import importlib
import os
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import bpy

REPO = Path(__file__).resolve().parents[2]
MODULE = "bl_ext.user_default.worldmirror"
GOLDEN = REPO.parent / "shared" / "golden" / "public"


@lru_cache(maxsize=None)
def built_zip(out_dir: str) -> Path:
    """The extension zip built by Blender's own extension CLI from this checkout."""
    subprocess.run([str(REPO / "tools" / "blender"), "--command", "extension", "build", "--source-dir", str(REPO),
                    "--output-dir", out_dir], check=True, capture_output=True, text=True)
    (zip_path,) = Path(out_dir).glob("worldmirror-*.zip")
    return zip_path


def install(zip_path: Path):
    """Install and enable the zip in the user profile (BLENDER_USER_RESOURCES of this run); the add-on module."""
    if MODULE not in bpy.context.preferences.addons:
        bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default", enable_on_install=True)
    assert MODULE in bpy.context.preferences.addons, "the extension did not enable"
    return sys.modules[MODULE]


def tiny_model_dir(tmp: Path) -> Path:
    """The golden tiny model in the HuggingFace layout (links, as it is in ../shared)."""
    tmp.mkdir(parents=True, exist_ok=True)
    for name, target in (("config.json", "config.json"), ("model.safetensors", "weights.safetensors")):
        if not (tmp / name).exists():
            (tmp / name).symlink_to(GOLDEN / target)
    return tmp


def configure(model_dir: Path):
    prefs = bpy.context.preferences.addons[MODULE].preferences
    prefs.model_source, prefs.checkpoint_path = "CHECKPOINT", str(model_dir)
    prefs.worker_python = os.environ.get("WORLDMIRROR_PYTHON", "")
    prefs.device = "cpu"
    return prefs


def installed_addon(tmp_path_factory):
    """The built extension installed and set to the golden tiny model (a module fixture's body)."""
    assert os.environ.get("BLENDER_USER_RESOURCES"), "run through tests/test_blender_suite.py (isolated profile)"
    module = install(built_zip(str(tmp_path_factory.mktemp("zip"))))
    configure(tiny_model_dir(tmp_path_factory.mktemp("model")))
    return module


def addon_module(name: str):
    """A module of the installed add-on (``worldmirror_blender.<name>``)."""
    return importlib.import_module(f"{MODULE}.worldmirror_blender.{name}")


def scene_state():
    """Names of every datablock that an import could create: equal before/after a failed run."""
    pools = ("objects", "meshes", "pointclouds", "cameras", "materials", "node_groups", "images", "collections",
             "actions")
    return {p: sorted(x.name for x in getattr(bpy.data, p)) for p in pools}

