"""Inputs the CLI tests build (140x112 images, cameras.json, depth folders) and the state of a folder
before and after a run (test_cli.py, test_reliability.py)."""

import hashlib
import json
import os
from pathlib import Path

import cv2
import numpy as np

W, H = 140, 112
K = [[100.0, 0.0, 70.0], [0.0, 100.0, 56.0], [0.0, 0.0, 1.0]]


def write_images(folder: Path, n: int = 2, seed: int = 0, names=None) -> list:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i, name in enumerate(names or [f"img_{i}.png" for i in range(n)]):
        path = folder / name
        assert cv2.imwrite(str(path.with_name("tmp.png")), (rng.random((H, W, 3)) * 255).astype(np.uint8))
        path.with_name("tmp.png").rename(path)  # any name, even one OpenCV cannot write to
        paths.append(path)
    return paths


def c2w(i: int) -> list:
    m = np.eye(4)
    m[:3, 3] = [0.3 * i, 0.05 * i, 0.1 * i]
    return m.tolist()


def camera_view(i: int, **changes) -> dict:
    return {"name": f"img_{i}.png", "width": W, "height": H, "K": K, "c2w": c2w(i), **changes}


def write_cameras(path: Path, views: list) -> Path:
    path.write_text(json.dumps({"schema": 1, "frame": "test rig", "views": views}))  # NaN/Inf as JSON allows
    return path


def write_depths(folder: Path, n: int = 2, value: float = 2.0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        np.save(folder / f"img_{i}.npy", np.full((H // 2, W // 2), value, np.float32))
    return folder


def tree_state(folder: Path) -> dict:
    """Relative path -> sha256 of each file (link target of links, kind of special files)."""
    state = {}
    for path in sorted(folder.rglob("*")):
        rel = str(path.relative_to(folder))
        if path.is_symlink():
            state[rel] = "link:" + os.readlink(path)
        elif path.is_dir():
            state[rel] = "dir"
        elif path.is_file():
            state[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
        else:
            state[rel] = "special"
    return state


def leftovers(folder: Path) -> list:
    """Partial, old and lock entries of any output under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*")
                  if any(k in p.name for k in (".partial-", ".old-", ".lock")))
