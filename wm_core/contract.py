"""The contract between the engine and its callers (the Blender add-on, batch jobs, tools), in one
place. Pure Python: the add-on imports it without torch or numpy.

* **Stages** a run reports, in order, and the share of the whole run each one spans (progress bars).
* **Progress events**: one JSON object per stdout line of ``python -m wm_core reconstruct
  --json-progress``: ``{"stage", "fraction", "elapsed"}`` while running, ``{"note": text}``,
  ``{"stage": "done", "out", "num_views", "num_points", "num_gaussians", "frame"}`` at the end, or
  ``{"error", "type"}``; :func:`parse_event` reads one line.
* **Requests**: what a caller asks for, and the one place that turns it into the worker's command
  line (:meth:`Request.arguments`).
* **The result folder**: ``RESULT_SCHEMA`` of ``result.json`` (see ``reconstruction/result.py``).
* **Models**: the official checkpoints (:data:`OFFICIAL_MODELS`): Hugging Face id, subfolder,
  download size and licence, for the engine's loader and the add-on's download dialog.
* **Roles**: the ``wm_role`` custom property every scene object of a reconstruction carries, so
  the add-on finds its objects by role, never by their attribute names.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

RESULT_SCHEMA = 1  # version of result.json / result.npz (reconstruction.Reconstruction)

MAX_VIEWS = 1024  # views of one run, whatever --max-views says: global attention is quadratic in them
MAX_INPUT_SIZE = 4088  # pixels, the largest model input size (a multiple of 14) a run accepts
WINDOW_OVERLAP = 8  # views shared by consecutive windows of a long input (--window), by default
PREPROCESS_MODES = ("crop", "pad", "resize")  # how views fit the model input size (wm_core.preprocess)
# Lens models of the camera solve (COLMAP's camera models) -> their parameters in COLMAP's order;
# the first is the default (wm_core.solve.bundle explains the choice).
LENS_MODELS = {
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
}



@dataclass(frozen=True)
class OfficialModel:
    """An official checkpoint: its ``version`` (the config's, ``config.VERSIONS``), Hugging Face
    ``hub_id`` and the ``subfolder`` there that holds the config and ``model.safetensors`` (None: the
    repository root), the download size and the licence terms shown before any download."""

    version: str
    label: str
    hub_id: str
    subfolder: str | None
    download_size: str
    licence: str

    @property
    def url(self) -> str:
        return f"https://huggingface.co/{self.hub_id}"


OFFICIAL_MODELS = {
    "worldmirror-1.0": OfficialModel(
        "worldmirror-1.0", "WorldMirror 1.0", "tencent/HunyuanWorld-Mirror", None,
        "about 5 GB (1.26 B parameters, fp32 safetensors)",
        "Tencent Hunyuan Community License; it does not apply in the European Union, the United Kingdom and "
        "South Korea"),
    "worldmirror-2.0": OfficialModel(
        "worldmirror-2.0", "WorldMirror 2.0", "tencent/HY-World-2.0", "HY-WorldMirror-2.0",
        "about 2.5 GB (1.26 B parameters, bf16 safetensors; 5 GB in memory in fp32)",
        "Tencent HY-World 2.0 community licence (the terms on its model page; the 1.0 licence excludes the "
        "European Union, the United Kingdom and South Korea: check whether this one does)"),
}
OFFICIAL_HUB_ID = OFFICIAL_MODELS["worldmirror-1.0"].hub_id
DEMO_MODEL_SOURCE = "default (small demo model)"  # result.json model.source of the bundled demo model

# The stages of a run in order, each with the share of the whole run it spans: (start, end).
STAGES = {
    "loading": (0.0, 0.2),  # inputs, priors, the model
    "encoding": (0.2, 0.5),  # encoder + aggregator
    "heads": (0.5, 0.8),  # camera and dense heads (fraction = heads done)
    "merging": (0.8, 0.82),  # filters and the Gaussian voxel merge
    "solving": (0.82, 0.86),  # the camera solve (refine_cameras; skipped otherwise)
    "refining": (0.86, 0.93),  # the Gaussian refinement (refine_gaussians; skipped otherwise)
    "meshing": (0.93, 0.96),  # the Poisson surface (mesh; skipped otherwise)
    "writing": (0.96, 1.0),  # the result folder
}
DONE = "done"

# Scene roles (custom property ROLE on every object the add-on builds for a reconstruction).
ROLE = "wm_role"
ROLES = ("root", "points", "gaussians", "view_camera", "shot_camera", "depth", "mesh")


def overall_progress(stage: str, fraction: float) -> float:
    """The share of the whole run done at ``fraction`` of ``stage`` (0 for an unknown stage)."""
    start, end = STAGES.get(stage, (0.0, 0.0))
    return start + (end - start) * min(max(float(fraction), 0.0), 1.0)


def parse_event(line: str) -> dict | None:
    """One progress event from a line of the worker's stdout; None for anything else (libraries print)."""
    try:
        event = json.loads(line)
    except ValueError:
        return None
    return event if isinstance(event, dict) else None


@dataclass
class Request:
    """A reconstruction as a caller asks for it; :meth:`arguments` is the worker's command line after
    ``python -m wm_core reconstruct`` (the CLI's ``--help`` explains each option).

    ``model``: a checkpoint folder or Hugging Face id (None: the bundled demo model). ``frames``: for one
    video input, the 0-based frame indices as a range. ``formats``: files besides result.npz/json
    (None: the CLI's default set; [] writes only the result files). ``refine_cameras``: the camera solve
    (``--refine-cameras``; ``lens`` and ``solve_window``, None for the CLI's defaults, and ``nodal``,
    None to detect it, go with it only).
    ``window``: at most this many views per forward pass (``--window``: overlapping windows chained
    into one shot). ``mesh``: the Poisson surface too (``--mesh``; ``mesh_depth``, ``mesh_trim``,
    None for the CLI's defaults, go with it only). ``refine_gaussians``: that many iterations of
    Gaussian refinement (``--refine-gaussians N``; None: none).
    """

    inputs: list
    out: str
    model: str | None = None
    offline: bool = False
    device: str = "cpu"
    dtype: str = "auto"
    max_views: int | None = None
    cameras: str | None = None
    pose_output: str | None = None
    use_poses: bool = True
    use_intrinsics: bool = True
    depth_dir: str | None = None
    depth_scale: float | None = None
    frames: range | None = None
    gaussians: bool = True
    formats: list | None = None
    refine_cameras: bool = False
    lens: str | None = None
    solve_window: int | None = None
    nodal: bool | None = None
    window: int | None = None
    mesh: bool = False
    mesh_depth: int | None = None
    mesh_trim: float | None = None
    refine_gaussians: int | None = None
    extra: list = field(default_factory=list)  # further CLI options, as given

    def arguments(self) -> list[str]:
        args = [*map(str, self.inputs), "--out", str(self.out)]
        if self.formats is not None:
            args += ["--formats", *self.formats]
        if self.model is not None:
            args += ["--model", str(self.model)]
        if self.offline:
            args.append("--offline")
        args += ["--device", self.device, "--dtype", self.dtype]
        if self.max_views is not None:
            args += ["--max-views", str(self.max_views)]
        if self.cameras is not None:
            args += ["--cameras", str(self.cameras)]
            if self.pose_output is not None:
                args += ["--pose-output", self.pose_output]
            args += [] if self.use_poses else ["--no-poses"]
            args += [] if self.use_intrinsics else ["--no-intrinsics"]
        if self.depth_dir is not None:
            args += ["--depth-dir", str(self.depth_dir)]
            if self.depth_scale is not None:
                args += ["--depth-scale", str(self.depth_scale)]
        if not self.gaussians:
            args.append("--no-gaussians")
        if self.frames is not None:
            args += ["--frames", f"{self.frames.start}:{self.frames.stop}:{self.frames.step}"]
        if self.window is not None:
            args += ["--window", str(self.window)]
        if self.refine_cameras:
            args.append("--refine-cameras")
            if self.lens is not None:
                args += ["--lens", self.lens]
            if self.solve_window is not None:
                args += ["--solve-window", str(self.solve_window)]
            args += {True: ["--nodal"], False: ["--no-nodal"], None: []}[self.nodal]
        if self.mesh:
            args.append("--mesh")
            if self.mesh_depth is not None:
                args += ["--mesh-depth", str(self.mesh_depth)]
            if self.mesh_trim is not None:
                args += ["--mesh-trim", str(self.mesh_trim)]
        if self.refine_gaussians is not None:
            args += ["--refine-gaussians", str(self.refine_gaussians)]
        return args + list(map(str, self.extra))
