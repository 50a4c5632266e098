"""Fixtures for tests that run inside Blender (see run.py): a fresh empty scene per test."""

import bpy
import pytest


@pytest.fixture
def empty_scene():
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene
