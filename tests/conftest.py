"""Shared fixtures: the tiny golden model in the HuggingFace layout, once per session."""

import pytest

from golden import hf_layout


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    return hf_layout(tmp_path_factory.mktemp("tiny_model"))
