"""Fixtures for tests that run inside Blender (see run.py): a fresh empty scene per test, the built
extension installed once per test module (``addon``; a module may override it). Native
Gaussian-splat tests exist only for Blenders that have native splats (5.3+): elsewhere their module
is not collected, and the report header says which path this Blender tests."""

import bpy
import pytest

from addon import installed_addon
from worldmirror_blender import compat

collect_ignore = [] if compat.NATIVE_GAUSSIAN_SPLATS else ["test_native_splats.py"]


def pytest_report_header(config):
    splats = ("native Gaussian splats (test_native_splats.py)" if compat.NATIVE_GAUSSIAN_SPLATS
              else "no native Gaussian splats: instanced ellipsoids only, test_native_splats.py not collected")
    return f"Blender {bpy.app.version_string}: {splats}"


@pytest.fixture
def empty_scene():
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


@pytest.fixture(scope="module")
def addon(tmp_path_factory):
    return installed_addon(tmp_path_factory)
