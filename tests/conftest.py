"""The suite's tiers and shared fixtures (the tiny golden model in the HuggingFace layout, once per session).

Tiers, one folder each, marked by it: ``unit`` (no ../shared, no model run beyond the bundled demo
model), ``golden`` (the official fixtures in ../shared and the tiny golden model), ``cli`` (the
command line, the worker, packaging and tools, in processes of their own), ``blender`` (the add-on
inside each supported Blender, run by test_blender_suite.py). ``slow`` marks the tests that
``tools/test.sh --fast`` leaves out.
"""

import os

# The tiers and the four Blender suites run side by side on a machine's few cores, each process with
# as many OpenMP threads as the machine has; libgomp's threads spin while they wait (its default), and
# spinning threads take the cores from the other processes. Waiting passively keeps the thread count
# and gives the cores back: four refinement runs side by side on 2 cores took 95 s with spinning,
# 35 s without (each alone: the same). Set before torch loads, and inherited by every process started.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import cv2  # noqa: E402  (after the environment above)
import pytest

from golden import hf_layout
from wm_core import imageio

# tests/blender runs inside Blender, through tools/blender (see test_blender_suite.py).
collect_ignore = ["blender"]
TIERS = ("unit", "golden", "cli")
BLENDER_SUITE = "test_blender_suite.py"


def pytest_collection_modifyitems(items):
    for item in items:
        tier = item.path.parent.name
        item.add_marker(tier if tier in TIERS else "blender")
    items.sort(key=lambda item: item.path.name == BLENDER_SUITE)  # last: they wait on the suites (blender_suites)


@pytest.fixture(scope="session", autouse=True)
def blender_suites(request, tmp_path_factory):
    """The add-on suites of the session's selected test_blender_suite.py tests, started with the
    session (they run beside the other tests, whose order puts those last): {name: (process, stdout
    file, stderr file)}."""
    names = [item.callspec.params["name"] for item in request.session.items if item.path.name == BLENDER_SUITE]
    if not names:
        yield {}
        return
    from test_blender_suite import start_suites, stop_suites

    started = start_suites(names, tmp_path_factory)
    yield started
    stop_suites(started)


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    return hf_layout(tmp_path_factory.mktemp("tiny_model"))


@pytest.fixture
def video_calls(monkeypatch):
    """{"grab", "retrieve", "read"}: how often the engine called each on its OpenCV video captures
    (a counting wrapper around the real cv2.VideoCapture), to show what was decoded."""
    real, calls = cv2.VideoCapture, {"grab": 0, "retrieve": 0, "read": 0}

    class Counting:
        def __init__(self, *args):
            self.cap = real(*args)

        def __getattr__(self, name):
            if name in calls:
                calls[name] += 1
            return getattr(self.cap, name)

    monkeypatch.setattr(imageio.cv2, "VideoCapture", Counting)
    return calls
