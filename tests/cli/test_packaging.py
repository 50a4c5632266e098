"""``pip install .``: a wheel holding wm_core with its bundled demo model and the ``worldmirror``
command, which runs from any folder (built offline from a copy of the sources, installed without
dependencies into a folder of its own: this environment provides torch and the rest)."""

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile

from paths import REPO


def test_the_wheel_installs_wm_core_and_the_worldmirror_command(tmp_path):
    source = tmp_path / "source"  # the build writes build/ and *.egg-info beside its sources
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    for name in ("wm_core", "requirements"):
        shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "dist"), str(source)], check=True, capture_output=True)
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "wm_core/assets/default_model/model.safetensors" in names and "wm_core/contract.py" in names
    assert not [n for n in names if n.startswith(("worldmirror_blender/", "tests/"))]
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert meta["scripts"] == {"worldmirror": "wm_core.__main__:main"} and meta["requires-python"] == ">=3.11,<3.14"

    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    run = subprocess.run([str(site / "bin" / "worldmirror"), "reconstruct", str(REPO / "examples" / "images" /
                          "view_00.png"), "--out", "out", "--formats", "points", "--size", "84"], cwd=elsewhere,
                         env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert (elsewhere / "out" / "points.ply").is_file() and "wrote out" in run.stdout
    where = subprocess.run([sys.executable, "-c", "import wm_core; print(wm_core.__file__)"], cwd=elsewhere, env=env,
                           capture_output=True, text=True, check=True).stdout
    assert where.startswith(str(site)), where  # the installed copy, not the checkout
