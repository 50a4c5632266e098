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


def data_extents(fd: int, size: int):
    """(start, end) of each data extent of an open file, holes of a sparse file skipped (Linux's
    SEEK_DATA / SEEK_HOLE; where a system has none, the whole file is one extent)."""
    if not hasattr(os, "SEEK_DATA"):
        yield 0, size
        return
    offset = 0
    while offset < size:
        try:
            start = os.lseek(fd, offset, os.SEEK_DATA)
        except OSError:  # ENXIO: only a hole from offset to the end
            return
        offset = os.lseek(fd, start, os.SEEK_HOLE)
        yield start, offset


def file_digest(path: Path) -> str:
    """sha256 of the file's size and of each data extent with its offset: a hole reads as zeros, so
    it is skipped, and a 3 GB sparse input is not read."""
    digest = hashlib.sha256()
    with path.open("rb") as f:
        size = os.fstat(f.fileno()).st_size
        digest.update(str(size).encode())
        for start, end in data_extents(f.fileno(), size):
            digest.update(str(start).encode())
            f.seek(start)
            while f.tell() < end:
                digest.update(f.read(min(1 << 24, end - f.tell())))
    return digest.hexdigest()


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
            state[rel] = file_digest(path)
        else:
            state[rel] = "special"
    return state


def leftovers(folder: Path) -> list:
    """Partial, old and lock entries of any output under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*")
                  if any(k in p.name for k in (".partial-", ".old-", ".lock")))
