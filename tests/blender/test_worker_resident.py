"""The resident worker through the add-on in background mode: Reconstructs share one worker process
that keeps the model loaded; Cancel ends it, a precision change replaces it, and with the
preference off every Reconstruct has a process of its own. The worker is closed at the end."""

import sys
import threading
import time

import bpy
import pytest

from addon import MODULE, REPO, installed_addon, scene_state

pytestmark = pytest.mark.edges  # the worker's life, the same under every Blender


@pytest.fixture(scope="module")
def addon(tmp_path_factory):
    yield installed_addon(tmp_path_factory)
    resident().close()


@pytest.fixture
def scene(addon, empty_scene):
    s = empty_scene.worldmirror
    s.source, s.folder = "FOLDER", str(REPO / "examples" / "images")
    s.import_gaussians = False  # geometry only: quicker
    return empty_scene


def resident():
    return sys.modules[f"{MODULE}.worldmirror_blender.worker"].RESIDENT


def prefs():
    return bpy.context.preferences.addons[MODULE].preferences


def watch(scene_name, on_run=lambda run: None, delay=0.0):
    """A thread that calls ``on_run(run)`` ``delay`` seconds after the scene's reconstruction started;
    its list holds the run."""
    operators = sys.modules[f"{MODULE}.worldmirror_blender.operators"]
    seen = []

    def body():
        for _ in range(2400):
            run = operators._RUNNING.get(scene_name)
            if run is not None:
                seen.append(run.worker)
                time.sleep(delay)
                on_run(run.worker)
                return
            time.sleep(0.02)

    thread = threading.Thread(target=body, daemon=True)
    thread.start()
    return thread, seen


def test_two_reconstructs_use_one_worker_process(scene):
    resident().close()
    assert prefs().resident_worker and prefs().worker_idle_minutes == 10  # the defaults
    times = []
    for _ in range(2):
        start = time.perf_counter()
        assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
        times.append(time.perf_counter() - start)
        if _ == 0:
            pid = resident().process.pid
            assert resident().run.model_cached is False
    assert resident().process.pid == pid and resident().run.model_cached is True
    print(f"resident worker: first Reconstruct {times[0]:.1f} s, second {times[1]:.1f} s")


def test_cancel_ends_the_worker_and_leaves_the_scene(scene):
    before = scene_state()
    thread, seen = watch(scene.name, lambda run: run.cancel(), delay=1.0)  # what Cancel does
    assert bpy.ops.worldmirror.reconstruct() == {"CANCELLED"}
    thread.join()
    assert scene.worldmirror.status == "cancelled" and scene_state() == before
    assert seen[0].process.poll() is not None and not resident().alive


def test_a_precision_change_replaces_the_worker(scene):
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    process = resident().process
    saved = prefs().precision
    prefs().precision = "fp32" if saved != "fp32" else "auto"
    try:
        assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    finally:
        prefs().precision = saved
    assert resident().process is not process and process.poll() == 0  # the old one ended cleanly
    assert resident().run.model_cached is False


def test_preference_off_is_one_process_per_run(scene):
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    process = resident().process
    prefs().resident_worker = False
    try:
        assert process.poll() == 0 and not resident().alive  # switching it off ended the worker
        thread, seen = watch(scene.name)
        assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
        thread.join()
    finally:
        prefs().resident_worker = True
    assert type(seen[0]).__name__ == "WorkerRun" and seen[0].command[3] == "reconstruct"
    assert seen[0].process.poll() == 0 and not resident().alive
