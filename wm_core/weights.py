"""Building models and loading checkpoints (safetensors only: nothing is ever unpickled).

Checkpoint layouts accepted by :func:`load_weights` and :func:`load_pretrained`:

* a single ``.safetensors`` file with the official key names;
* a directory in the HuggingFace layout: ``config.json`` (or ``config.yaml``, SPEC-WM2 §1.3) +
  ``model.safetensors`` (or a sharded ``model.safetensors.index.json`` with its shards), or a folder
  whose official subfolder (``HY-WorldMirror-2.0``) is one (``config.checkpoint_folder``).

The version (``worldmirror-1.0`` / ``worldmirror-2.0``) comes from the configuration
(``config.parse_config``); a loaded model says it as ``model.version``.

The 2.0 models' ``*.rope.periods`` buffers (one tensor, recomputable from the config) are optional in a
checkpoint: absent ones are recomputed, present ones must equal the recomputed values; they are not
written (SPEC-WM2 §1.3).
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .config import (DEFAULT_MODEL_DIR, ConfigError, checkpoint_folder, config_file, declared_config, hub_id,
                     parse_config, read_checkpoint_config)
from .contract import OFFICIAL_MODELS
from .formats import InputFileError, regular_file_size
from .layers.rope import NormalizedRotaryEmbedding2D, rope_periods
from .models.worldmirror import WorldMirror

CHECKPOINT_FILES = ("config.json", "model.safetensors")
DEFAULT_MODEL_NOTE = ("the bundled default model is a small demo model trained on synthetic scenes (see "
                      "wm_core/assets/default_model/MODEL_CARD.md); for real footage use an official checkpoint: "
                      + " or ".join(m.hub_id + (f"/{m.subfolder}" if m.subfolder else "") + f" ({m.label})"
                                    for m in OFFICIAL_MODELS.values()) + ", downloaded into a folder")


log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable or does not fit the model; the message names the file."""


def build_model(config: dict | None = None, device=None, dtype=None) -> WorldMirror:
    """Build a WorldMirror from a config dict (fixture form or flat official kwargs; ``{}`` = official).

    The model is returned in eval mode with gradients off, ready for inference; training code
    switches on what it trains. ``device="meta"`` builds without allocating weights.
    """
    cfg = parse_config(config)
    with torch.device(device or "cpu"):
        model = WorldMirror(cfg)
    if dtype is not None:
        model.set_precision(dtype)
    return model.eval().requires_grad_(False)


def _safetensors_files(path: Path) -> list[Path]:
    if path.is_dir():
        index = path / "model.safetensors.index.json"
        if os.path.lexists(path / "model.safetensors"):
            return [path / "model.safetensors"]
        if os.path.lexists(index):
            _regular(index, "safetensors index")
            try:
                shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
            except (ValueError, KeyError) as e:
                raise CheckpointError(f"{index}: not a valid safetensors index ({e})") from None
            return [path / s for s in shards]
        raise CheckpointError(f"{path}: no model.safetensors (or model.safetensors.index.json) in this directory")
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint file does not exist")
    if path.suffix != ".safetensors":
        raise CheckpointError(f"{path}: expected a .safetensors file or a directory holding model.safetensors "
                              "(pickled checkpoints are never loaded)")
    return [path]


def _regular(file: Path, kind: str) -> None:
    """Refuse what is not a regular file before opening it (a FIFO would block, a device never end)."""
    try:
        regular_file_size(file, kind)
    except InputFileError as e:
        raise CheckpointError(str(e)) from None


def _open(file: Path):
    if not file.exists():
        raise CheckpointError(f"{file}: checkpoint shard does not exist")
    _regular(file, "safetensors")
    try:
        return safe_open(str(file), framework="pt", device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{file}: not a readable safetensors file (truncated or corrupt?): {e}") from None


def _first(names, n=5) -> str:
    names = sorted(names)
    return ", ".join(names[:n]) + (f" ... ({len(names)} in all)" if len(names) > n else "")


def _tensor_index(path: Path):
    """Open handles of a checkpoint's files and the file that holds each tensor name."""
    handles = {f: _open(f) for f in _safetensors_files(path)}
    return handles, {name: f for f, h in handles.items() for name in h.keys()}


def _recomputable(model: torch.nn.Module) -> dict:
    """State-dict name -> recomputed value (CPU) of the buffers a checkpoint may omit (RoPE periods)."""
    return {f"{name}.periods" if name else "periods": rope_periods(m.base, m.head_dim)
            for name, m in model.named_modules(remove_duplicate=False) if isinstance(m, NormalizedRotaryEmbedding2D)}


def _checked_handles(model: torch.nn.Module, path: Path):
    """Open the checkpoint's files and compare every tensor name and shape with ``model`` (headers only)."""
    expected = model.state_dict()
    handles, where = _tensor_index(path)
    missing = set(expected) - set(where) - set(_recomputable(model))
    unexpected = set(where) - set(expected)
    shapes = {}
    for name in set(expected) & set(where):
        shape = tuple(handles[where[name]].get_slice(name).get_shape())
        if shape != tuple(expected[name].shape):
            shapes[name] = (shape, tuple(expected[name].shape))
    problems = []
    if missing:
        problems.append(f"missing tensors: {_first(missing)}")
    if unexpected:
        problems.append(f"unexpected tensors: {_first(unexpected)}")
    if shapes:
        shown = sorted(shapes)[:5]
        problems.append("mis-shaped tensors: " + ", ".join(f"{n} {list(shapes[n][0])} (model expects "
                                                            f"{list(shapes[n][1])})" for n in shown))
    if problems:
        raise CheckpointError(f"{path}: checkpoint does not fit the model; " + "; ".join(problems))
    return expected, handles, where


def load_weights(model: torch.nn.Module, path) -> torch.nn.Module:
    """Load a checkpoint strictly into ``model`` (in place; returns it).

    Every tensor of the model must be present with the same shape and no extra tensor may exist;
    otherwise a :class:`CheckpointError` names the file and the first missing / unexpected /
    mis-shaped tensors. Tensors are cast to each parameter's dtype. A model on the meta device
    gets its tensors assigned (no second copy of the weights).
    """
    path = Path(path)
    expected, handles, where = _checked_handles(model, path)
    meta = any(t.is_meta for t in expected.values())
    recomputable = _recomputable(model)
    state = {}
    for name, target in expected.items():
        if name in recomputable:
            value = recomputable[name]
            if name in where and not torch.allclose(handles[where[name]].get_tensor(name).float(), value, rtol=1e-6):
                raise CheckpointError(f"{where[name]}: {name} differs from the periods the config implies "
                                      f"(rope_base {model.config.aggregator.rope_freq})")
            state[name] = value.to(target.dtype)
            continue
        file = where[name]
        try:
            tensor = handles[file].get_tensor(name)
        except (SafetensorError, OSError, ValueError, RuntimeError) as e:
            raise CheckpointError(f"{file}: cannot read tensor {name} (truncated file?): {e}") from None
        state[name] = tensor.to(target.dtype) if meta else tensor
    model.load_state_dict(state, strict=True, assign=meta)
    return model


def stored_parameters(path) -> int:
    """The number of values a checkpoint (file or folder) stores, from its headers (nothing is read)."""
    handles, where = _tensor_index(Path(path))
    return sum(math.prod(handles[f].get_slice(name).get_shape()) for name, f in where.items())


def read_tensors(path, names) -> dict:
    """The named tensors of a checkpoint (file, folder or sharded folder) exactly as stored."""
    handles, where = _tensor_index(Path(path))
    missing = set(names) - set(where)
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {_first(missing)}")
    return {name: handles[where[name]].get_tensor(name) for name in names}


def verify_checkpoint(directory) -> int:
    """Check a HuggingFace-layout folder without loading its weights: config parses, every tensor name
    and shape fits. Returns the number of parameters; raises CheckpointError otherwise."""
    directory = Path(directory)
    try:
        model = build_model(read_config(directory), device="meta")
    except ConfigError as e:
        raise CheckpointError(f"{config_file(directory)}: {e}") from None
    _checked_handles(model, directory)
    return sum(p.numel() for p in model.parameters())


def save_pretrained(model: WorldMirror, directory, dtype=None) -> Path:
    """Write ``config.json`` (fixture form) + ``model.safetensors`` that :func:`load_pretrained` reads;
    ``dtype`` (e.g. torch.bfloat16) stores the weights smaller (they load back into fp32 or any dtype)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "config.json").write_text(json.dumps(model.config.to_dict(), indent=1))
    recomputable = _recomputable(model)
    state = {k: (v.to(dtype) if dtype is not None else v).detach().contiguous() for k, v in model.state_dict().items()
             if k not in recomputable}
    save_file(state, str(directory / "model.safetensors"))
    return directory


def read_config(directory) -> dict:
    """A checkpoint folder's configuration as a dict (``config.read_checkpoint_config``);
    CheckpointError naming the file otherwise."""
    try:
        return read_checkpoint_config(directory)
    except ConfigError as e:
        raise CheckpointError(str(e)) from None


def model_folder(name_or_path, offline: bool = False) -> Path:
    """The local folder for ``--model``: an existing path as is, else a Hugging Face id, fetched only
    when it is unmistakably one (``config.hub_id``); anything else is "no such folder", before any
    network. ``offline`` (or ``HF_HUB_OFFLINE=1``) uses the local Hugging Face cache only."""
    text = str(name_or_path)
    path = Path(text).expanduser()
    if path.exists():
        return checkpoint_folder(path)
    repo = hub_id(text)
    if repo is None:
        nearest = next((p for p in path.parents if p.is_dir()), Path("."))
        near = f"; the nearest existing folder is {nearest}" if nearest != Path(".") else ""
        raise CheckpointError(f"{text}: no such folder{near} (a model is a folder with {' + '.join(CHECKPOINT_FILES)}"
                              ", or a Hugging Face id owner/name)")
    return checkpoint_folder(_download(repo, offline or os.environ.get("HF_HUB_OFFLINE", "") not in ("", "0")))


def _checkpoint_patterns(subfolder: str | None) -> list[str]:
    """The files of a hub repository that a checkpoint needs (``allow_patterns``): its configuration and
    safetensors, in ``subfolder`` only when the checkpoint lives there."""
    patterns = ["config.json", "config.yaml", "*.safetensors", "*.safetensors.index.json"]
    return [f"{subfolder}/{p}" for p in patterns] if subfolder else patterns


def _instructions(repo_id: str, subfolder: str | None) -> str:
    page = f"https://huggingface.co/{repo_id}" + (f"/tree/main/{subfolder}" if subfolder else "")
    return f"put {' and '.join(CHECKPOINT_FILES)} from {page} into one directory and pass that directory's path"


def _download(repo_id: str, offline: bool) -> Path:
    """The local snapshot of ``repo_id``: only the files a checkpoint needs (an official repository's
    checkpoint subfolder only, ``contract.OFFICIAL_MODELS``)."""
    official = next((m for m in OFFICIAL_MODELS.values() if m.hub_id == repo_id), None)
    subfolder = official.subfolder if official else None
    instructions = _instructions(repo_id, subfolder)
    try:
        from huggingface_hub import snapshot_download
    except ImportError:
        raise CheckpointError(f"{repo_id!r} is no local folder and huggingface_hub is not installed; "
                              f"{instructions}") from None
    try:
        return Path(snapshot_download(repo_id, local_files_only=offline,
                                      allow_patterns=_checkpoint_patterns(subfolder)))
    except Exception as e:  # offline, unknown repo, gated, ...: the hub raises many types
        if offline:
            raise CheckpointError(f"{repo_id!r} is no local folder and not in the local Hugging Face cache, and "
                                  f"downloads are off (--offline / HF_HUB_OFFLINE); {instructions}") from None
        raise CheckpointError(f"could not download {repo_id!r} ({type(e).__name__}: {e}); {instructions}") from None


def download_official(version: str, folder) -> Path:
    """Download the official checkpoint ``version`` (a key of ``contract.OFFICIAL_MODELS``) from the
    Hugging Face hub (``HF_ENDPOINT``) into ``folder``: only the checkpoint's files (2.0: its
    ``HY-WorldMirror-2.0`` subfolder only), resumed where a previous download stopped. The result is
    checked without loading the weights (:func:`verify_checkpoint`) and must declare ``version``.
    Returns the checkpoint folder (``folder`` or its official subfolder); CheckpointError otherwise."""
    if version not in OFFICIAL_MODELS:
        raise CheckpointError(f"{version!r} is not an official model; expected one of {', '.join(OFFICIAL_MODELS)}")
    official = OFFICIAL_MODELS[version]
    folder = Path(folder).expanduser()
    if folder.exists() and not folder.is_dir():
        raise CheckpointError(f"{folder}: not a folder; the checkpoint is downloaded into a folder")
    instructions = _instructions(official.hub_id, official.subfolder)
    try:
        from huggingface_hub import snapshot_download
    except ImportError:
        raise CheckpointError(f"downloading {official.hub_id} needs huggingface_hub (pip install huggingface_hub); "
                              f"or {instructions}") from None
    try:
        snapshot_download(official.hub_id, local_dir=folder, allow_patterns=_checkpoint_patterns(official.subfolder))
    except Exception as e:  # unreachable, unknown repo, gated, disk full, ...: the hub raises many types
        said = " ".join(str(e).split())  # one line: the hub's messages span several
        raise CheckpointError(f"could not download {official.hub_id!r} ({type(e).__name__}: {said}); or "
                              f"{instructions}") from None
    resolved = checkpoint_folder(folder)
    verify_checkpoint(resolved)
    declared = declared_config(resolved).version
    if declared != version:
        raise CheckpointError(f"{config_file(resolved)}: declares {declared}, but {official.hub_id} should hold "
                              f"{version}")
    return resolved


def main(argv=None) -> int:
    """``python -m wm_core download VERSION FOLDER``: :func:`download_official`; prints the checkpoint
    folder on the last line of stdout (the add-on's Get model weights runs it in the worker Python)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m wm_core download",
                                description="Download an official checkpoint (its files only) and verify it")
    p.add_argument("version", choices=list(OFFICIAL_MODELS))
    p.add_argument("folder", type=Path, help="where to download it (created if needed)")
    args = p.parse_args(argv)
    try:
        resolved = download_official(args.version, args.folder)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{OFFICIAL_MODELS[args.version].label} verified in:", file=sys.stderr)
    print(resolved, flush=True)
    return 0


def load_pretrained(name_or_path=None, device="cpu", dtype=torch.float32, offline: bool = False) -> WorldMirror:
    """Build and load a model from a HuggingFace-layout directory (``config.json`` + weights) or a hub id
    (:func:`model_folder`; ``offline``: the local cache only); ``None`` loads the bundled default model
    (a small demo model: see ``DEFAULT_MODEL_NOTE``).

    ``config.json`` may hold the official flat constructor kwargs or the fixture form
    (``worldmirror``/``overrides``).
    """
    if name_or_path is None:
        if not (DEFAULT_MODEL_DIR / "model.safetensors").is_file():
            raise CheckpointError(f"{DEFAULT_MODEL_DIR}: the bundled default model is missing; recreate it with "
                                  "tools/train_default.sh or pass a checkpoint folder")
        name_or_path = DEFAULT_MODEL_DIR
    path = model_folder(name_or_path, offline)
    if path.is_file():
        raise CheckpointError(f"{path}: load_pretrained needs a directory with {' + '.join(CHECKPOINT_FILES)}; "
                              "to load a bare .safetensors file use build_model + load_weights")
    try:
        model = build_model(read_config(path), device="meta", dtype=dtype)
    except ConfigError as e:
        raise CheckpointError(f"{config_file(path)}: {e}") from None
    load_weights(model, path)
    log.info("loaded %s from %s", model.version, path)
    return model.to(device)
