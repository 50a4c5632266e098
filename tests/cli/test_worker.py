"""The add-on's worker client (worldmirror_blender/worker.py, bpy-free) against the real
``python -m wm_core serve``: this environment's Python, the bundled demo model, two small views;
and its reading of the protocol (events, done, error, exit codes) from a stand-in worker.

Every test ends the processes it started.
"""

import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from paths import REPO
from wm_core import contract
from worldmirror_blender import worker

IMAGES = [str(REPO / "examples" / "images" / f"view_0{i}.png") for i in (0, 1)]
PYTHON = Path(sys.executable)
TIMEOUT_S = 120


def args(out, inputs=IMAGES):
    """A small request: 140 px, result.npz/json only."""
    return contract.Request(inputs=inputs, out=str(out), formats=[], extra=["--size", "140"])


def quick(tmp_path):
    """A request refused at once (its output folder exists): no model, a second or two."""
    (tmp_path / "exists").mkdir(exist_ok=True)
    return args(tmp_path / "exists")


def finish(run, timeout=TIMEOUT_S):
    """Wait for ``run`` (bounded) and return the events it reported."""
    events, deadline = [], time.monotonic() + timeout
    while not run.finished:
        assert time.monotonic() < deadline, "the run did not end"
        events += run.poll()
        time.sleep(0.05)
    return events + run.poll()


def wait_for(predicate, timeout=30):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


@pytest.fixture
def resident():
    client = worker.ResidentWorker()
    yield client
    client.kill()


def test_two_runs_share_one_process_and_the_model(resident, tmp_path):
    first = resident.submit(PYTHON, args(tmp_path / "a"), key=("demo",))
    stages = {e["stage"] for e in finish(first)}
    assert first.outcome()["out"] == str(tmp_path / "a") and first.model_cached is False
    assert {"loading", "encoding", "heads", "writing", "done"} <= stages
    pid = first.process.pid
    second = resident.submit(PYTHON, args(tmp_path / "b"), key=("demo",))
    finish(second)
    assert second.outcome()["num_views"] == 2
    assert second.process.pid == pid and second.model_cached is True  # no second load
    # The same numbers as a process of its own (the reconstruct CLI).
    alone = worker.WorkerRun(PYTHON, args(tmp_path / "c"))
    finish(alone)
    alone.outcome()
    served, single = np.load(tmp_path / "b" / "result.npz"), np.load(tmp_path / "c" / "result.npz")
    for name in ("points", "c2w", "depth", "gaussian_means"):
        np.testing.assert_array_equal(served[name], single[name], err_msg=name)


def test_an_error_is_the_clis_line_and_the_worker_stays(resident, tmp_path):
    bad = args(tmp_path / "x", [str(tmp_path / "missing")])
    alone = worker.WorkerRun(PYTHON, bad)
    finish(alone)
    with pytest.raises(worker.WorkerError) as expected:
        alone.outcome()
    run = resident.submit(PYTHON, bad)
    finish(run)
    with pytest.raises(worker.WorkerError) as got:
        run.outcome()
    assert str(got.value) == str(expected.value) == f"{tmp_path / 'missing'}: no such file or directory"
    assert run.returncode == alone.returncode == 1
    pid = run.process.pid
    good = resident.submit(PYTHON, args(tmp_path / "a"))
    finish(good)
    assert good.outcome()["num_views"] == 2 and good.process.pid == pid


def test_a_killed_worker_is_reported_and_replaced(resident, tmp_path):
    run = resident.submit(PYTHON, args(tmp_path / "a"))
    wait_for(lambda: any(e.get("stage") == "encoding" for e in run.poll()), TIMEOUT_S)
    run.process.send_signal(signal.SIGKILL)
    finish(run)
    with pytest.raises(worker.WorkerError, match=r"killed \(SIGKILL\); the next run starts a new one"):
        run.outcome()
    assert not resident.alive and not resident.busy
    again = resident.submit(PYTHON, args(tmp_path / "b"))
    finish(again)
    assert again.outcome()["num_views"] == 2 and again.process.pid != run.process.pid


def test_cancel_ends_the_worker(resident, tmp_path):
    run = resident.submit(PYTHON, args(tmp_path / "a"))
    wait_for(lambda: any(e.get("stage") == "encoding" for e in run.poll()), TIMEOUT_S)
    run.cancel()
    finish(run)
    assert run.process.poll() is not None and not resident.alive
    with pytest.raises(worker.WorkerError, match="cancelled"):
        run.outcome()


@pytest.mark.parametrize("on_resident", [False, True], ids=["own process", "resident worker"])
def test_stop_refining_writes_the_gaussians_refined_so_far(resident, on_resident, tmp_path):
    request = contract.Request(inputs=IMAGES, out=str(tmp_path / "a"), formats=[], refine_gaussians=100,
                               extra=["--size", "140"])
    run = resident.submit(PYTHON, request) if on_resident else worker.WorkerRun(PYTHON, request)
    try:  # an iteration done (100 iterations report after each one)
        wait_for(lambda: any(e.get("stage") == "refining" and e["fraction"] > 0 for e in run.poll()), TIMEOUT_S)
        assert run.stage == "refining"
        run.stop_refining()
        events = finish(run)
    finally:
        if not run.finished:
            run.cancel()
    assert run.stop_requested and run.outcome()["out"] == str(tmp_path / "a")
    assert any("ending the Gaussian refinement here" in e.get("note", "") for e in events)
    report = json.loads((tmp_path / "a" / "result.json").read_text())["gaussian_refinement"]
    assert 1 <= report["iterations_done"] < report["iterations"] == 100
    assert resident.alive == on_resident  # the resident worker stays for the next run


def test_another_key_or_python_starts_a_new_worker(resident, tmp_path):
    first = resident.submit(PYTHON, quick(tmp_path), key=("model A", "cpu", "fp32"))
    finish(first)
    again = resident.submit(PYTHON, quick(tmp_path), key=("model A", "cpu", "fp32"))
    finish(again)
    assert again.process is first.process
    other = resident.submit(PYTHON, quick(tmp_path), key=("model B", "cpu", "fp32"))
    finish(other)
    assert other.process is not first.process and first.process.poll() == 0  # ended cleanly
    python = tmp_path / "venv" / "bin" / "python"  # the same interpreter under another path
    python.parent.mkdir(parents=True)
    python.symlink_to(PYTHON)
    last = resident.submit(python, quick(tmp_path), key=("model B", "cpu", "fp32"))
    finish(last)
    assert last.process is not other.process and other.process.poll() == 0


def test_worker_key_follows_the_model_files(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    folder = contract.Request([], "", model=str(tmp_path))
    key = worker.worker_key(folder)
    assert key == worker.worker_key(folder)
    os.utime(tmp_path / "config.json", ns=(0, time.time_ns() + 10**9))
    assert key != worker.worker_key(folder)
    assert worker.worker_key(contract.Request([], "")) != worker.worker_key(contract.Request([], "", dtype="bf16"))


def test_eof_ends_it_even_mid_run(resident, tmp_path):
    idle = resident.submit(PYTHON, quick(tmp_path))
    finish(idle)
    idle_process = resident.process
    resident.close()
    assert idle_process.poll() == 0  # close() waited for it
    run = resident.submit(PYTHON, args(tmp_path / "a"))
    wait_for(lambda: any(e.get("stage") == "encoding" for e in run.poll()), TIMEOUT_S)
    run.process.stdin.close()  # as when Blender ends, even by a crash
    assert run.process.wait(timeout=60) == 0
    finish(run)
    assert run.returncode == 130 and "interrupted" in (run.error or "")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists"]  # no partial output left


def test_sigterm_mid_run_cleans_up_and_ends_it(resident, tmp_path):
    run = resident.submit(PYTHON, args(tmp_path / "a"))
    wait_for(lambda: any(e.get("stage") == "encoding" for e in run.poll()), TIMEOUT_S)
    run.process.send_signal(signal.SIGTERM)  # a job scheduler, docker stop, a session logout
    assert run.process.wait(timeout=60) == 128 + signal.SIGTERM
    finish(run)
    assert "stopped by SIGTERM" in (run.error or "") and not resident.alive
    assert list(tmp_path.iterdir()) == [], "the run left its partial output or lock"


def test_idle_timeout_ends_it(resident, tmp_path):
    run = resident.submit(PYTHON, quick(tmp_path), idle_timeout=1)
    finish(run)
    assert run.process.wait(timeout=30) == 0 and not resident.alive
    later = resident.submit(PYTHON, quick(tmp_path), idle_timeout=1)
    finish(later)
    assert later.process is not run.process


def test_the_idle_margin_starts_afresh_before_the_worker_would_time_out(resident, tmp_path):
    run = resident.submit(PYTHON, quick(tmp_path), idle_timeout=worker.ResidentWorker.IDLE_MARGIN + 30)
    finish(run)
    resident._idle_since -= 31  # as if 31 s had passed: 4 s before the worker's own timeout
    later = resident.submit(PYTHON, quick(tmp_path))
    finish(later)
    assert later.process is not run.process and run.process.poll() == 0


def test_start_run_without_a_key_is_todays_one_process_per_run(tmp_path, monkeypatch):
    monkeypatch.setattr(worker, "RESIDENT", worker.ResidentWorker())
    resident = worker.start_run(PYTHON, quick(tmp_path), key=())
    try:
        finish(resident)
        assert isinstance(resident, worker.ResidentRun) and worker.RESIDENT.alive
        alone = worker.start_run(PYTHON, quick(tmp_path), key=None)
        finish(alone)
        assert isinstance(alone, worker.WorkerRun) and resident.process.poll() == 0  # the resident one ended
        assert alone.process.args[2:4] == ["wm_core", "reconstruct"]
    finally:
        worker.RESIDENT.kill()


def test_serve_without_the_runtime_says_what_is_missing(resident, tmp_path):
    python = REPO / ".venv-bpy42" / "bin" / "python"  # Blender's kind of Python: numpy, no cv2/torch
    if not python.exists():
        pytest.skip("no .venv-bpy42 here")
    run = resident.submit(python, args(tmp_path / "a"))
    finish(run)
    with pytest.raises(worker.WorkerError, match="lacks the runtime"):
        run.outcome()


def fake_worker(tmp_path, stdout_lines, exit_code=0, stderr=""):
    """An executable standing in for the worker Python: prints ``stdout_lines``, then exits ``exit_code``."""
    script = tmp_path / "fake-python"
    script.write_text(f"#!{sys.executable}\nimport sys\nprint({chr(10).join(stdout_lines)!r})\n"
                      f"sys.stderr.write({stderr!r})\nsys.exit({exit_code})\n")
    script.chmod(0o755)
    return script


def test_a_run_is_the_requests_command_line(tmp_path):
    request = args(tmp_path / "a")
    run = worker.WorkerRun(fake_worker(tmp_path, []), request)
    finish(run)
    assert run.command[1:4] == ["-m", "wm_core", "reconstruct"]
    assert run.command[4:] == [*request.arguments(), "--json-progress"]


def test_only_json_objects_are_events_and_done_is_the_outcome(tmp_path):
    lines = ["a library's print", "[1, 2]", '{"stage": "loading", "fraction": 0.5, "elapsed": 0.1}', '{"note": "n"}',
             '{"stage": "done", "out": "r", "num_views": 2, "num_points": 3, "num_gaussians": 0, "frame": "prior"}']
    run = worker.WorkerRun(fake_worker(tmp_path, lines), args(tmp_path / "a"))
    events = finish(run)
    assert [e.get("stage") for e in events] == ["loading", None, contract.DONE]
    assert run.returncode == 0 and run.outcome()["out"] == "r"


def test_an_error_event_is_the_outcome_and_the_exit_code_is_kept(tmp_path):
    run = worker.WorkerRun(fake_worker(tmp_path, ['{"error": "x.png: unreadable", "type": "InputFileError"}'], 1),
                           args(tmp_path / "a"))
    finish(run)
    assert run.returncode == 1 and run.error == "x.png: unreadable"
    with pytest.raises(worker.WorkerError, match=r"^x\.png: unreadable$"):
        run.outcome()


def test_an_exit_without_done_names_the_code_and_the_last_lines(tmp_path):
    run = worker.WorkerRun(fake_worker(tmp_path, ['{"stage": "loading", "fraction": 0}'], 3, "Traceback\nBoom\n"),
                           args(tmp_path / "a"))
    finish(run)
    with pytest.raises(worker.WorkerError, match=r"^the worker exited with code 3: Traceback; Boom$"):
        run.outcome()
