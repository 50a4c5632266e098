"""Model configuration: the official constructor arguments plus the hyper-parameters that the
official code hard-codes, with their official values as defaults.

Pure Python (no torch) so that configuration files can be checked without loading torch.

Two on-disk forms are accepted:

* the flat official constructor kwargs (the released ``config.json``), and
* the fixture form ``{"worldmirror": {...official kwargs...}, "overrides": {...}}``.

Either form may carry ``"version"``: ``"worldmirror-1.0"`` (the default) or ``"worldmirror-2.0"``
(SPEC-WM2 §1). Without it, a flat config holding a 2.0-only constructor argument (``model_size``,
``normalized_rope``, ``enable_depth_mask``, ...) is read as 2.0. Both versions build the same model
code; 2.0 differs by configuration only: the aggregator sizes and RoPE options are constructor
arguments (``model_size`` presets override them), the normalised RoPE is on and the depth / GS
heads get a mask channel, the forward returns the Gaussians unmerged.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .contract import MAX_INPUT_SIZE, OFFICIAL_MODELS, PREPROCESS_MODES

# The bundled small demo model (config.json + model.safetensors + MODEL_CARD.md).
DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "assets" / "default_model"

# A Hugging Face repository id: owner/name, each starting with a letter or digit.
HUB_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*")


def hub_id(text: str) -> str | None:
    """``text`` when it is unmistakably a Hugging Face id, else None (it is a local path): of the form
    ``owner/name`` (so no leading ".", "/" or "~", no backslash, no trailing "/") with neither it nor
    ``owner`` existing here, so a mistyped local path such as ``mymodels/worldmirror`` beside a
    ``mymodels`` folder never reaches the network. The one rule of the engine and the add-on."""
    text = str(text)
    if not HUB_ID.fullmatch(text) or Path(text).exists() or Path(text.split("/")[0]).exists():
        return None
    return text


# Image-encoder variants: name -> (width, depth, heads); all use patch 14, 4 registers, MLP FFN.
DINOV2_VARIANTS = {
    "dinov2_vitl14_reg": (1024, 24, 16),
    "dinov2_vitb14_reg": (768, 12, 12),
    "dinov2_vits14_reg": (384, 12, 6),
    "dinov2_vitg2_reg": (1536, 40, 24),
}

OFFICIAL_CONDITION_STRATEGY = ("token", "pow3r", "token")


class ConfigError(ValueError):
    """A model configuration that cannot be built, with the offending key in the message."""


@dataclass(frozen=True)
class AggregatorConfig:
    depth: int = 24  # frame blocks = global blocks
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4  # also used by the DINOv2 encoder
    intermediate_idxs: tuple = (4, 11, 17, 23)
    rope_freq: float = 100.0  # <= 0 disables RoPE (2.0 argument: rope_base)
    normalized_rope: bool = False  # 2.0: coordinates in (-1, 1) (SPEC-WM2 §5.4); False = 1.0's integer RoPE
    rope_normalize_coords: str = "separate"  # "separate" | "max" | "min"
    rope_shift_coords: float | None = None  # training-time augmentations of the normalised RoPE
    rope_jitter_coords: float | None = None
    rope_rescale_coords: float | None = None
    init_values: float = 0.01
    qk_norm: bool = True


@dataclass(frozen=True)
class Dinov2Config:
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0


@dataclass(frozen=True)
class CameraHeadConfig:
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    num_iterations: int = 4
    trans_act: str = "linear"
    quat_act: str = "linear"
    fov_act: str = "relu"


@dataclass(frozen=True)
class DPTConfig:
    features: int = 256
    out_channels: tuple = (256, 512, 1024, 1024)
    hidden_features: int = 32  # width before the last 1x1 conv
    pos_embed: bool = True
    frames_chunk_size: int = 8  # views per chunk; numerically irrelevant


@dataclass(frozen=True)
class GSDPTConfig:
    out_channels: tuple = (256, 512, 1024, 1024)


@dataclass(frozen=True)
class GSRendererConfig:
    feature_dim: int | None = None  # official 256; tied to gs_dim here (SPEC ODDITY-1)
    sh_degree: int = 0
    voxel_size: float = 0.002
    enable_prune: bool = True
    merge_in_model: bool = True  # 2.0: False, the forward returns per-pixel Gaussians (SPEC-WM2 §8.1)


@dataclass(frozen=True)
class PipelineConfig:
    """Inference defaults a checkpoint declares (not part of the network), used by reconstruct where
    the caller sets none: ``target_size`` (pixels, a multiple of the patch size: the width in
    ``crop`` mode, the longer side otherwise), ``mode`` (``preprocess``), ``upscale`` (False: the
    default size never exceeds the images' own, ``preprocess.capped_target``), the filters'
    ``confidence_percentile`` and ``normal_edge_threshold_deg`` and, for models with a depth-mask
    channel, the probability above which a pixel is kept (``depth_mask_threshold``;
    ``reconstruction.select``). 1.0: 518, crop, upscaled, 10 %, 5 degrees; 2.0 (SPEC-WM2 §3, §10.1):
    952, resize (aspect kept), never upscaled, no confidence filter, 1 degree, 0.45. The bundled demo
    model runs at its training size."""

    target_size: int = 518
    mode: str = "crop"
    upscale: bool = True
    confidence_percentile: float = 10.0
    normal_edge_threshold_deg: float = 5.0
    depth_mask_threshold: float = 0.45


@dataclass(frozen=True)
class WorldMirrorConfig:
    version: str = "worldmirror-1.0"  # one of VERSIONS
    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    gs_dim: int = 256
    enable_cond: bool = True
    enable_cam: bool = True
    enable_pts: bool = True
    enable_depth: bool = True
    enable_norm: bool = True
    enable_gs: bool = True
    enable_depth_mask: bool = False  # 2.0: a third (mask logit) channel in the depth and GS heads
    patch_embed: str = "dinov2_vitl14_reg"
    fixed_patch_embed: bool = False
    sampling_strategy: str = "uniform"  # stored only, as in the official model
    dpt_gradient_checkpoint: bool = False  # stored only
    condition_strategy: tuple = OFFICIAL_CONDITION_STRATEGY
    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)
    dinov2: Dinov2Config = field(default_factory=Dinov2Config)
    camera_head: CameraHeadConfig = field(default_factory=CameraHeadConfig)
    dpt: DPTConfig = field(default_factory=DPTConfig)
    gs_dpt: GSDPTConfig = field(default_factory=GSDPTConfig)
    gs_renderer: GSRendererConfig = field(default_factory=GSRendererConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)

    @property
    def uses_dinov2(self) -> bool:
        return self.patch_embed.startswith("dinov2_")

    @property
    def patch_start_idx(self) -> int:
        """Index of the first patch token: camera + registers (+ pose and intrinsics tokens)."""
        return 1 + self.aggregator.num_register_tokens + (2 if self.enable_cond else 0)

    @property
    def gs_feature_dim(self) -> int:
        return self.gs_dim if self.gs_renderer.feature_dim is None else self.gs_renderer.feature_dim

    def to_dict(self) -> dict:
        """The fixture form: official kwargs under ``worldmirror``, the rest under ``overrides`` (a 2.0
        config with ``model_size`` null: the sizes are all recorded)."""
        data = dataclasses.asdict(self)
        version = data.pop("version")
        if version != VERSIONS[0]:
            data["model_size"] = None
        overrides = {name: data.pop(name) for name in _SECTIONS}
        return {"version": version, "worldmirror": data, "overrides": overrides}


_SECTIONS = {
    "aggregator": AggregatorConfig,
    "dinov2": Dinov2Config,
    "camera_head": CameraHeadConfig,
    "dpt": DPTConfig,
    "gs_dpt": GSDPTConfig,
    "gs_renderer": GSRendererConfig,
    "pipeline": PipelineConfig,
}
_OFFICIAL_KWARGS = {f.name for f in dataclasses.fields(WorldMirrorConfig)} - set(_SECTIONS) - {"version"}

VERSIONS = ("worldmirror-1.0", "worldmirror-2.0")
# 2.0 constructor arguments held in the aggregator section: argument -> AggregatorConfig field.
_WM2_AGGREGATOR_KWARGS = {
    "depth": "depth", "num_heads": "num_heads", "mlp_ratio": "mlp_ratio",
    "num_register_tokens": "num_register_tokens", "rope_base": "rope_freq", "normalized_rope": "normalized_rope",
    "rope_normalize_coords": "rope_normalize_coords", "rope_shift_coords": "rope_shift_coords",
    "rope_jitter_coords": "rope_jitter_coords", "rope_rescale_coords": "rope_rescale_coords",
}
# 2.0 arguments without effect on the network here (bf16 mode: set_precision; sequence parallelism;
# two legacy flags): type-checked, then ignored. model_size selects a preset (below).
_WM2_IGNORED_KWARGS = {"enable_bf16": "bool", "sp_size": "int", "set_sky_region_to_maxdepth": "bool",
                       "disable_gs_depth": "bool"}
_WM2_ONLY_KWARGS = set(_WM2_AGGREGATOR_KWARGS) | set(_WM2_IGNORED_KWARGS) | {"model_size", "enable_depth_mask"}
# model_size presets (SPEC-WM2 §1.1): they override the explicit arguments.
WM2_PRESETS = {
    "large": {"embed_dim": 1024, "gs_dim": 256, "aggregator": {"depth": 24, "num_heads": 16, "mlp_ratio": 4.0,
              "num_register_tokens": 4, "intermediate_idxs": (4, 11, 17, 23)}},
    "base": {"embed_dim": 768, "gs_dim": 256, "aggregator": {"depth": 12, "num_heads": 12, "mlp_ratio": 4.0,
             "num_register_tokens": 4, "intermediate_idxs": (2, 5, 8, 11)}},
    "small": {"embed_dim": 384, "gs_dim": 128, "aggregator": {"depth": 12, "num_heads": 6, "mlp_ratio": 4.0,
              "num_register_tokens": 4, "intermediate_idxs": (2, 5, 8, 11)}},
}
# 2.0 pipeline defaults (SPEC-WM2 §3, §10.1): 952 px on the long side, aspect kept, never upscaled; 1° edges.
WM2_PIPELINE = {"target_size": 952, "mode": "resize", "upscale": False, "confidence_percentile": 0.0,
                "normal_edge_threshold_deg": 1.0}
# 2.0 constructor defaults that differ from 1.0 (model_size "large" gives the 1.0 sizes).
_WM2_DEFAULTS = {"model_size": "large", "enable_depth_mask": True, "normalized_rope": True}


# Bounds of the whole-number fields (counts and sizes): values outside are refused, naming the key.
_INT_BOUNDS = {
    "depth": (1, 256), "num_heads": (1, 256), "num_register_tokens": (0, 64), "trunk_depth": (0, 64),
    "num_iterations": (1, 64), "frames_chunk_size": (1, 1024), "sh_degree": (0, 4),
    "img_size": (14, 8192), "patch_size": (1, 64), "embed_dim": (1, 16384), "gs_dim": (8, 16384),
    "features": (8, 16384), "hidden_features": (1, 16384), "target_size": (14, MAX_INPUT_SIZE), "feature_dim": (8, 16384),
    "sp_size": (1, 1 << 16),
}


def _checked(name: str, declared: str, default, value, where: str):
    """``value`` converted to the field's declared type, or ConfigError naming ``where.name``."""
    key = f"{where}.{name}"

    def fail(expected: str):
        raise ConfigError(f"{key} must be {expected}, got {value!r} ({type(value).__name__})")

    if declared.endswith("| None") and value is None:
        return None
    kind = declared.split("|")[0].strip()
    if kind == "bool":
        if not isinstance(value, bool):
            fail("true or false (a JSON boolean, not a string)")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            fail("a whole number")
        low, high = _INT_BOUNDS.get(name, (0, 1 << 31))
        if not low <= value <= high:
            fail(f"between {low} and {high}")
        return value
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            fail("a finite number")
        return float(value)
    if kind == "str":
        if not isinstance(value, str):
            fail("a string")
        return value
    if kind == "tuple":
        item = type(default[0]) if default else object  # lists hold what the default holds
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, item) and not isinstance(v, bool)
                                                           for v in value):
            fail(f"a list of {'whole numbers' if item is int else 'strings'}")
        return tuple(value)
    return value  # nested sections are checked by their own _section


def _section(cls, values: Mapping[str, Any], where: str, defaults=None):
    if not isinstance(values, Mapping):
        raise ConfigError(f"{where} must be a mapping, got {type(values).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in {where}; known keys: {sorted(known)}")
    base = defaults or cls()
    converted = {k: _checked(k, str(known[k].type), getattr(base, k), v, where) for k, v in values.items()}
    return dataclasses.replace(base, **converted)


def _version_of(config: dict, kwargs: Mapping[str, Any]) -> str:
    version = config.get("version")
    if version is None:
        return VERSIONS[1] if _WM2_ONLY_KWARGS & set(kwargs) else VERSIONS[0]
    if version not in VERSIONS:
        raise ConfigError(f"version must be one of {list(VERSIONS)}, got {version!r}")
    return version


def _wm2_kwargs(kwargs: dict, overrides: dict) -> tuple[dict, dict]:
    """2.0 constructor arguments -> (kwargs, overrides) of the common form: the presets applied, the
    aggregator arguments moved into ``overrides.aggregator``, the ignored ones checked and dropped."""
    kwargs = {**_WM2_DEFAULTS, **kwargs}
    for name, declared in {**_WM2_IGNORED_KWARGS, "model_size": "str | None"}.items():
        if name in kwargs:
            _checked(name, declared, None, kwargs[name], "worldmirror")
    for name in _WM2_IGNORED_KWARGS:
        kwargs.pop(name, None)
    size = kwargs.pop("model_size")
    aggregator = dict(overrides.get("aggregator") or {})
    fields = {f.name: f for f in dataclasses.fields(AggregatorConfig)}
    for name, target in _WM2_AGGREGATOR_KWARGS.items():
        if name in kwargs:  # checked under its constructor name, then held in the aggregator section
            default = getattr(AggregatorConfig(), target)
            aggregator[target] = _checked(name, str(fields[target].type), default, kwargs.pop(name), "worldmirror")
    if size is not None:
        if size not in WM2_PRESETS:
            raise ConfigError(f"worldmirror.model_size must be one of {sorted(WM2_PRESETS)} or null, got {size!r}")
        preset = WM2_PRESETS[size]
        kwargs.update({k: v for k, v in preset.items() if k != "aggregator"})
        aggregator.update(preset["aggregator"])
    gs_renderer = {"merge_in_model": False, **(overrides.get("gs_renderer") or {})}
    pipeline = {**WM2_PIPELINE, **(overrides.get("pipeline") or {})}
    return kwargs, {**overrides, "aggregator": aggregator, "gs_renderer": gs_renderer, "pipeline": pipeline}


def parse_config(config: Mapping[str, Any] | None) -> WorldMirrorConfig:
    """Build a :class:`WorldMirrorConfig` from either on-disk form (``None`` or ``{}`` = official 1.0)."""
    config = dict(config or {})
    if "worldmirror" in config or "overrides" in config:
        extra = sorted(set(config) - {"version", "worldmirror", "overrides"})
        if extra:
            raise ConfigError(f"unknown top-level key(s) {extra}; expected 'version', 'worldmirror' and 'overrides'")
        kwargs = dict(config.get("worldmirror") or {})
        overrides = dict(config.get("overrides") or {})
    else:
        kwargs, overrides = {k: v for k, v in config.items() if k != "version"}, {}
    version = _version_of(config, kwargs)
    if version == VERSIONS[1]:
        kwargs, overrides = _wm2_kwargs(kwargs, overrides)

    unknown = sorted(set(kwargs) - _OFFICIAL_KWARGS)
    if unknown:
        # The released config.json may carry bookkeeping keys; the official constructor takes none of them.
        warnings.warn(f"ignoring unknown WorldMirror constructor argument(s) {unknown}", stacklevel=2)
    cfg = _section(WorldMirrorConfig, {k: v for k, v in kwargs.items() if k in _OFFICIAL_KWARGS}, "worldmirror")
    cfg = dataclasses.replace(cfg, version=version)

    unknown = sorted(set(overrides) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"unknown overrides section(s) {unknown}; known: {sorted(_SECTIONS)}")
    sections = {}
    dinov2_default = None
    if cfg.patch_embed in DINOV2_VARIANTS:
        width, depth, heads = DINOV2_VARIANTS[cfg.patch_embed]
        dinov2_default = Dinov2Config(embed_dim=width, depth=depth, num_heads=heads)
    for name, cls in _SECTIONS.items():
        default = dinov2_default if name == "dinov2" else None
        sections[name] = _section(cls, overrides.get(name, {}), f"overrides.{name}", default)
    cfg = dataclasses.replace(cfg, **sections)
    validate_config(cfg)
    return cfg


def validate_config(cfg: WorldMirrorConfig) -> None:
    """Refuse configurations that the official code would fail on at run time (or silently mis-build)."""
    if tuple(cfg.condition_strategy) != OFFICIAL_CONDITION_STRATEGY:
        raise ConfigError(
            f"condition_strategy must be {list(OFFICIAL_CONDITION_STRATEGY)} (pose, depth, intrinsics), "
            f"got {list(cfg.condition_strategy)}"
        )
    pe = cfg.patch_embed
    if pe.startswith("dinov2_"):
        if pe not in DINOV2_VARIANTS:
            raise ConfigError(f"unknown patch_embed {pe!r}; known: {sorted(DINOV2_VARIANTS)}, 'conv', 'conv+mlp'")
        if cfg.dinov2.embed_dim != cfg.embed_dim:
            raise ConfigError(
                f"the DINOv2 width (overrides.dinov2.embed_dim = {cfg.dinov2.embed_dim}) must equal "
                f"worldmirror.embed_dim = {cfg.embed_dim}"
            )
        if cfg.img_size % cfg.patch_size:
            raise ConfigError(f"img_size {cfg.img_size} must be a multiple of patch_size {cfg.patch_size}")
    elif "conv" not in pe:
        raise ConfigError(f"unknown patch_embed {pe!r}; known: {sorted(DINOV2_VARIANTS)}, 'conv', 'conv+mlp'")
    pipe = cfg.pipeline
    if pipe.target_size % cfg.patch_size:
        raise ConfigError(f"overrides.pipeline.target_size must be a positive multiple of patch_size "
                          f"{cfg.patch_size}, got {pipe.target_size!r}")
    if pipe.mode not in PREPROCESS_MODES:
        raise ConfigError(f"overrides.pipeline.mode must be one of {list(PREPROCESS_MODES)}, got {pipe.mode!r}")
    for name, low, high in (("confidence_percentile", 0, 99), ("normal_edge_threshold_deg", 1e-6, 180),
                            ("depth_mask_threshold", 0, 0.999)):
        if not low <= getattr(pipe, name) <= high:
            raise ConfigError(f"overrides.pipeline.{name} must be between {low} and {high}, got {getattr(pipe, name)!r}")
    agg = cfg.aggregator
    if cfg.embed_dim % agg.num_heads:
        raise ConfigError(f"embed_dim {cfg.embed_dim} is not divisible by aggregator.num_heads {agg.num_heads}")
    head_dim = cfg.embed_dim // agg.num_heads
    if agg.rope_freq > 0 and head_dim % 4:
        raise ConfigError(f"2-D RoPE needs a head dim divisible by 4, got {head_dim}")
    if agg.rope_normalize_coords not in ("separate", "max", "min"):
        raise ConfigError(f"rope_normalize_coords must be 'separate', 'max' or 'min', "
                          f"got {agg.rope_normalize_coords!r}")
    idxs = list(agg.intermediate_idxs)
    if len(idxs) != 4 or idxs != sorted(set(idxs)) or not all(0 <= i < agg.depth for i in idxs):
        raise ConfigError(f"aggregator.intermediate_idxs must be 4 increasing block indices in [0, {agg.depth}), "
                          f"got {idxs}")
    if (2 * cfg.embed_dim) % cfg.camera_head.num_heads:
        raise ConfigError(f"camera head width {2 * cfg.embed_dim} is not divisible by camera_head.num_heads")
    for name, section in (("dpt", cfg.dpt), ("gs_dpt", cfg.gs_dpt)):
        if len(section.out_channels) != 4:
            raise ConfigError(f"overrides.{name}.out_channels must have 4 entries, got {list(section.out_channels)}")
    for name, width in (("dpt.features", cfg.dpt.features), ("gs_dim", cfg.gs_dim)):
        if width % 8:  # features/2 channels carry a 4-way sin-cos positional embedding
            raise ConfigError(f"{name} = {width} must be a multiple of 8")
    if cfg.gs_feature_dim != cfg.gs_dim:
        raise ConfigError(
            f"overrides.gs_renderer.feature_dim ({cfg.gs_feature_dim}) must equal gs_dim ({cfg.gs_dim}): the "
            "Gaussian head reads the GS DPT's gs_dim/2-channel features (the official code fails at run time)"
        )
    if cfg.enable_gs and not cfg.enable_cam:
        raise ConfigError("enable_gs needs enable_cam: Gaussian centres are placed with the predicted cameras")
    for act in (cfg.camera_head.trans_act, cfg.camera_head.quat_act, cfg.camera_head.fov_act):
        if act not in ("linear", "relu", "exp"):
            raise ConfigError(f"camera head activation {act!r} is not one of 'linear', 'relu', 'exp'")


# A checkpoint folder's configuration: config.yaml wins over config.json (SPEC-WM2 §1.3).
CONFIG_FILES = ("config.yaml", "config.json")
# Official subfolders that hold the checkpoint inside a downloaded repository (2.0: HY-WorldMirror-2.0).
CHECKPOINT_SUBFOLDERS = tuple(m.subfolder for m in OFFICIAL_MODELS.values() if m.subfolder)


def _has_config(folder: Path) -> bool:
    return any(os.path.lexists(folder / name) for name in CONFIG_FILES)


def checkpoint_folder(path) -> Path:
    """The folder that holds the checkpoint ``path`` names: ``path`` itself, or, for a folder without a
    configuration, its official subfolder (``HY-WorldMirror-2.0``) that has one (SPEC-WM2 §1.3)."""
    path = Path(path)
    if path.is_dir() and not _has_config(path):
        for sub in CHECKPOINT_SUBFOLDERS:
            if _has_config(path / sub):
                return path / sub
    return path


def config_file(folder) -> Path:
    """The configuration file of a checkpoint folder: ``config.yaml`` if present, else ``config.json``
    (which may not exist)."""
    folder = Path(folder)
    return next((folder / n for n in CONFIG_FILES if os.path.lexists(folder / n)), folder / CONFIG_FILES[-1])


def read_checkpoint_config(folder) -> dict:
    """The constructor configuration of a checkpoint folder (no torch): ``config.json`` as a whole, or
    of ``config.yaml`` the node ``wrapper.model`` if it exists, else ``model``, without ``_target_``
    (SPEC-WM2 §1.3). ConfigError naming the file for anything unreadable."""
    from .formats import InputFileError, regular_file_size

    file = config_file(folder)
    if not os.path.lexists(file):
        raise ConfigError(f"{folder}: no config.json (or config.yaml); a model folder holds a configuration "
                          "and model.safetensors")
    try:
        regular_file_size(file, file.name)
        text = file.read_text(encoding="utf-8")
    except (InputFileError, OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{file}: cannot read the model configuration ({e})") from None
    if file.suffix == ".json":
        try:
            config = json.loads(text)
        except ValueError as e:
            raise ConfigError(f"{file}: not valid JSON ({e})") from None
        if not isinstance(config, dict):
            raise ConfigError(f"{file}: expected a JSON object, got {type(config).__name__}")
        return config
    return _yaml_model_node(file, text)


def _yaml_model_node(file: Path, text: str) -> dict:
    try:
        import yaml
    except ImportError:
        raise ConfigError(f"{file}: reading config.yaml needs PyYAML (pip install pyyaml), or convert it to "
                          "config.json") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{file}: not valid YAML ({e})") from None
    wrapper = data.get("wrapper") if isinstance(data, dict) else None
    node = wrapper.get("model") if isinstance(wrapper, dict) and "model" in wrapper else \
        data.get("model") if isinstance(data, dict) else None
    if not isinstance(node, dict):
        raise ConfigError(f"{file}: expected the model's arguments under 'wrapper.model' or 'model'")
    node = {k: v for k, v in node.items() if k != "_target_"}
    interpolated = sorted(k for k, v in node.items() if isinstance(v, str) and "${" in v)
    if interpolated:
        raise ConfigError(f"{file}: OmegaConf interpolations are not resolved here ({', '.join(interpolated)}); "
                          "write their values")
    return node


def checkpoint_config(folder) -> WorldMirrorConfig:
    """The parsed configuration of a checkpoint folder (no torch); ConfigError naming the file."""
    raw = read_checkpoint_config(folder)
    try:
        return parse_config(raw)
    except ConfigError as e:
        raise ConfigError(f"{config_file(folder)}: {e}") from None


def declared_config(model_dir) -> WorldMirrorConfig:
    """The configuration a checkpoint folder (or its official subfolder) declares, read without torch
    and without warnings for bookkeeping keys: its ``version`` and the ``pipeline`` defaults
    (``target_size``, ...) that reconstruct uses; ConfigError if it cannot be read."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # bookkeeping keys of released configs
        return checkpoint_config(checkpoint_folder(model_dir))
