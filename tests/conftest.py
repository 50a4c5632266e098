"""Shared fixtures: the tiny golden model in the HuggingFace layout, once per session."""

import pytest

from golden import hf_layout

# tests/blender runs inside Blender, through tools/blender (see test_blender_suite.py).
collect_ignore = ["blender"]


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    return hf_layout(tmp_path_factory.mktemp("tiny_model"))
