"""The add-on suite (tests/blender) runs inside Blender through the repo's `blender` launcher, on
every Blender of the supported matrix (each a PyPI bpy environment made by tools/venv.sh): 4.2 LTS
(our minimum), 4.5 LTS, 5.0 (.venv, the development environment) and 5.3 (the current release); or
on a real Blender ($BLENDER) instead. The versions run side by side (each in its own process and
user profile; much of a suite waits on worker processes), and each is one test here. They start
with the session (``blender_suites`` in tests/conftest.py) and these tests run last, so the suites
run beside the rest of the session rather than after it. The matrix's
inner versions (4.5, 5.0) leave out the tests marked ``edges``: what those check runs in the worker,
the same engine under every Blender, and the edges (4.2, 5.3) run them."""

import os
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ENVIRONMENTS = {"bpy-4.2": REPO / ".venv-bpy42", "bpy-4.5": REPO / ".venv-bpy45", "bpy-5.0": REPO / ".venv",
                "bpy-5.3": REPO / ".venv-bpy53"}
NAMES = [n for n in ENVIRONMENTS if not os.environ.get("BLENDER") or n == "bpy-5.0"]
INNER = {"bpy-4.5", "bpy-5.0"}  # between the edges of the matrix: the tests marked `edges` are left out


def start_suites(names, tmp_path_factory) -> dict:
    """The suites of ``names`` started at once: {name: (process, stdout file, stderr file)}."""
    started = {}
    for name in names:
        tmp = tmp_path_factory.mktemp(name)
        env = dict(os.environ, WM_BPY_VENV=str(ENVIRONMENTS[name]),
                   WORLDMIRROR_PYTHON=str(REPO / ".venv" / "bin" / "python"),
                   BLENDER_USER_RESOURCES=str(tmp / "profile"))  # a fresh user profile for the installed zip
        cmd = [str(REPO / "tools" / "blender"), "-b", "--factory-startup", "--python-exit-code", "1",
               "--python", str(REPO / "tests" / "blender" / "run.py"), "--", "-q", f"--basetemp={tmp / 'pytest'}"]
        if name in INNER and not os.environ.get("BLENDER"):
            cmd += ["-m", "not edges"]
        out, err = tmp / "stdout.txt", tmp / "stderr.txt"
        with out.open("w") as o, err.open("w") as e:
            started[name] = (subprocess.Popen(cmd, cwd=REPO, env=env, stdout=o, stderr=e, text=True), out, err)
    return started


def stop_suites(started: dict) -> None:
    for process, _, _ in started.values():
        if process.poll() is None:
            process.kill()
            process.wait()


@pytest.mark.parametrize("name", NAMES)
def test_addon_suite_inside_blender(name, blender_suites):
    process, out_file, err_file = blender_suites[name]
    code = process.wait()
    stdout, stderr = out_file.read_text(), err_file.read_text()
    print(stdout[-6000:], stderr[-3000:])
    assert code == 0, f"add-on suite failed on {name}:\n{stdout[-6000:]}\n{stderr[-3000:]}"
    summary = [line for line in stdout.splitlines() if re.fullmatch(r"=* ?\d+ passed.* in [\d.]+s.*", line)]
    assert summary and "failed" not in summary[-1], stdout[-3000:]  # Blender may print after pytest's summary
