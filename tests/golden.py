"""Access to the golden fixtures in ../shared/golden (read in place, never copied)."""

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

import wm_core

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
GOLDEN = SHARED / "golden"
SETS = ("public", "public_conv")
DENSE_KEYS = ("camera_params", "camera_poses", "camera_intrs", "depth", "depth_conf", "pts3d", "pts3d_conf",
              "normals", "normals_conf", "gs_depth", "gs_depth_conf")
SPLAT_KEYS = ("means", "sh", "opacities", "scales", "quats")


def cases():
    """(set name, case file name) for every golden case."""
    out = []
    for name in SETS:
        manifest = json.loads((GOLDEN / name / "manifest.json").read_text())
        out += [(name, case["file"]) for case in manifest["cases"]]
    return out


@lru_cache(maxsize=None)
def model(set_name: str):
    d = GOLDEN / set_name
    m = wm_core.build_model(json.loads((d / "config.json").read_text()))
    return wm_core.load_weights(m, d / "weights.safetensors")


def load_case(set_name: str, file: str):
    return dict(np.load(GOLDEN / set_name / file))


def views_of(case: dict) -> dict:
    return {k[3:]: torch.from_numpy(v) for k, v in case.items() if k.startswith("in_") and k != "in_cond_flags"}


def flags_of(case: dict) -> list:
    return case["in_cond_flags"].tolist()


def hf_layout(directory: Path, set_name: str = "public") -> Path:
    """A model folder in the HuggingFace layout (config.json + model.safetensors) made of links to a
    golden set, so that load_pretrained / --model can use the tiny golden model as it is."""
    directory.mkdir(parents=True, exist_ok=True)
    for name, target in (("config.json", "config.json"), ("model.safetensors", "weights.safetensors")):
        link = directory / name
        if not link.exists():
            link.symlink_to(GOLDEN / set_name / target)
    return directory
