"""Which model the preferences choose, as the panel and the preferences show it: its version label and
input size, read without torch from the checkpoint's configuration (``config.declared_config``;
``config.yaml`` or ``config.json``, in the folder or its official ``HY-WorldMirror-2.0`` subfolder),
read once per configuration file and modification time (the panel redraws often); and the version a
reconstruction in the scene records (its root's metadata, ``model`` -> ``version``)."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import bpy

from .build.scene import ROOT_TAG
from .core import config, contract

DEMO = " (demo)"  # the bundled small demo model is a 1.0 model trained on synthetic scenes
HUB_UNKNOWN = "version known after the first run"
BUNDLED_SOURCE = contract.DEMO_MODEL_SOURCE  # result.json model.source of the bundled model


def version_label(version: str) -> str:
    """"WorldMirror 2.0" for "worldmirror-2.0" (``contract.OFFICIAL_MODELS``); other text as it is."""
    official = contract.OFFICIAL_MODELS.get(version)
    return official.label if official else str(version)


def official_of_hub_id(hub_id: str):
    """The ``contract.OfficialModel`` whose Hugging Face id is ``hub_id``, or None."""
    return next((m for m in contract.OFFICIAL_MODELS.values() if m.hub_id == hub_id.strip()), None)


def model_folder(prefs) -> Path | None:
    """The folder the chosen model is read from here: the bundled demo model or the checkpoint
    folder as set (the worker resolves the official subfolder the same way); None for a hub id."""
    if prefs.model_source == "BUNDLED":
        return config.DEFAULT_MODEL_DIR
    if prefs.model_source == "CHECKPOINT":
        return Path(bpy.path.abspath(prefs.checkpoint_path)) if prefs.checkpoint_path else None
    return None


def declared(folder: Path):
    """The configuration ``folder`` declares (``config.WorldMirrorConfig``), cached per configuration
    file and mtime; OSError when there is none, ConfigError when it cannot be read."""
    file = config.config_file(config.checkpoint_folder(folder))
    return _declared(file, file.stat().st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _declared(file: Path, mtime_ns: int):
    return config.declared_config(file.parent)


def model_label(prefs) -> str:
    """The chosen model's version: "WorldMirror 2.0", "WorldMirror 1.0 (demo)" for the bundled one,
    the official label of an official hub id, else why it is not known here."""
    if prefs.model_source == "HUB":
        official = official_of_hub_id(prefs.hub_id)
        return official.label if official else HUB_UNKNOWN
    folder = model_folder(prefs)
    if folder is None:
        return "no checkpoint folder set"
    try:
        cfg = declared(folder)
    except OSError:
        return f"version unknown: no config.json (or config.yaml) in {folder}"
    except config.ConfigError as e:
        return f"version unknown: {e}"
    return version_label(cfg.version) + (DEMO if prefs.model_source == "BUNDLED" else "")


def recorded_model_label(root) -> str:
    """The version the reconstruction under ``root`` was made with, from its metadata; roots made
    before results recorded it say so."""
    try:
        model = json.loads(root.get(ROOT_TAG, "{}")).get("model")
    except (TypeError, ValueError, AttributeError):
        model = None
    if not isinstance(model, dict) or not model.get("version"):
        return "model version not recorded"
    return version_label(model["version"]) + (DEMO if model.get("source") == BUNDLED_SOURCE else "")
