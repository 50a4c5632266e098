"""The add-on suite (tests/blender) runs inside Blender through the repo's `blender` launcher, on
every Blender of the supported matrix (each a PyPI bpy environment made by tools/venv.sh): 4.2 LTS
(our minimum), 4.5 LTS, 5.0 (.venv, the development environment) and 5.3 (the current release); or
on a real Blender ($BLENDER) instead."""

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ENVIRONMENTS = {"bpy-4.2": REPO / ".venv-bpy42", "bpy-4.5": REPO / ".venv-bpy45", "bpy-5.0": REPO / ".venv",
                "bpy-5.3": REPO / ".venv-bpy53"}


@pytest.mark.parametrize("name", [n for n in ENVIRONMENTS if not os.environ.get("BLENDER") or n == "bpy-5.0"])
def test_addon_suite_inside_blender(name, tmp_path):
    env = dict(os.environ, WM_BPY_VENV=str(ENVIRONMENTS[name]), WORLDMIRROR_PYTHON=str(REPO / ".venv" / "bin" / "python"),
               BLENDER_USER_RESOURCES=str(tmp_path / "profile"))  # a fresh user profile for the installed zip
    cmd = [str(REPO / "tools" / "blender"), "-b", "--factory-startup", "--python-exit-code", "1",
           "--python", str(REPO / "tests" / "blender" / "run.py"), "--", "-q"]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    print(out.stdout[-6000:], out.stderr[-3000:])
    assert out.returncode == 0, f"add-on suite failed on {name}:\n{out.stdout[-6000:]}\n{out.stderr[-3000:]}"
    assert " passed" in out.stdout.splitlines()[-1]
