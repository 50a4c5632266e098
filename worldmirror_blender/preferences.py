"""Add-on preferences: where the model and the worker runtime come from (stored in userpref.blend)."""

from __future__ import annotations

import json
import subprocess
import textwrap
from pathlib import Path

import bpy

from . import model_info, worker
from .core import config, contract

ADDON_ID = __package__.rpartition(".")[0] or __package__  # the extension module (bl_ext.<repo>.worldmirror)
HUB_OFFLINE_NOTE = ("Online Access is off (Preferences > System > Network): a Hugging Face id can only be used "
                    "from the local cache; turn it on or choose a checkpoint folder")


def model_choice(text: str) -> tuple[str, str]:
    """The Model preference for a model given as text (batch ``--model``): ("HUB", id) when it is
    unmistakably a Hugging Face id (the engine's rule, ``config.hub_id``), else ("CHECKPOINT",
    folder), which must exist (so a mistyped local path never reaches the network)."""
    if config.hub_id(text) is not None:
        return "HUB", text
    path = Path(text).expanduser()
    if not path.is_dir():
        raise ValueError(f"no such folder: {text}" if not path.exists() else f"not a folder: {text}")
    return "CHECKPOINT", str(path.resolve())


def official_source(model: contract.OfficialModel) -> str:
    """Where on the hub an official checkpoint lives: its id, and its subfolder where it has one."""
    return model.hub_id + (f"/{model.subfolder}" if model.subfolder else "")


def download_notice(model: contract.OfficialModel, width: int = 0) -> list[str]:
    """What Get model weights shows before any download (all from ``contract.OFFICIAL_MODELS``):
    the model, where it comes from, its size, its licence and where to read it; lines wrapped at
    ``width`` characters for the dialog (0: one line per item)."""
    items = (f"{model.label}: {official_source(model)}", f"Download: {model.download_size}",
             f"Licence: {model.licence}", f"Read the licence at {model.url} before downloading")
    return [line for item in items for line in (textwrap.wrap(item, width) if width else [item])]


def download_folder(model: contract.OfficialModel) -> Path:
    """Where Get model weights puts an official repository: the extension's models folder / repo name."""
    return user_dir("models") / model.hub_id.split("/")[1]


def preferences(context=None) -> "WorldMirrorPreferences":
    return (context or bpy.context).preferences.addons[ADDON_ID].preferences


def user_dir(sub: str) -> Path:
    """A writable folder of this extension that survives upgrades (extension_path_user)."""
    try:
        return Path(bpy.utils.extension_path_user(ADDON_ID, path=sub, create=True))
    except ValueError:  # loaded as a legacy add-on / from a checkout: no extension user path
        path = Path(bpy.utils.user_resource("SCRIPTS", path="worldmirror")) / sub
        path.mkdir(parents=True, exist_ok=True)
        return path


def requirements_file() -> Path:
    return worker.PACKAGE_ROOT / "requirements" / "worker.txt"


def _resident_changed(prefs, context):
    if not prefs.resident_worker and not worker.RESIDENT.busy:
        worker.RESIDENT.close()


class WorldMirrorPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    model_source: bpy.props.EnumProperty(
        name="Model", items=[("BUNDLED", "Bundled demo model", "A small demo model trained on synthetic scenes: it "
                              "shows the pipeline, not WorldMirror's quality; use the official checkpoint for real work"),
                             ("CHECKPOINT", "Checkpoint folder", "A folder with config.json + model.safetensors"),
                             ("HUB", "Hugging Face id", "Downloaded by the worker (with Online Access on; "
                                                        "else only from the local Hugging Face cache)")],
        default="BUNDLED")
    checkpoint_path: bpy.props.StringProperty(name="Checkpoint folder", subtype="DIR_PATH")
    hub_id: bpy.props.StringProperty(name="Hub id", default=contract.OFFICIAL_HUB_ID)
    worker_python: bpy.props.StringProperty(
        name="Worker Python", subtype="FILE_PATH",
        description="A Python with torch (or its virtual environment folder); empty: $WORLDMIRROR_PYTHON")
    device: bpy.props.EnumProperty(name="Device", items=[(d, d.upper(), "") for d in ("auto", "cpu", "cuda", "mps")],
                                   default="auto")
    precision: bpy.props.EnumProperty(
        name="Precision", default="auto",
        items=[("auto", "Auto", "BF16 where the CPU (AMX / AVX512-BF16) or the GPU runs it natively, else FP32"),
               ("bf16", "BF16", "Fast: bfloat16 weights and maths, sensitive layers in FP32"),
               ("fp32", "FP32", "Reference precision (equals the official outputs; slower)")])
    runtime_status: bpy.props.StringProperty(name="Runtime", default="not tested")
    runtime_precision: bpy.props.StringProperty(
        options={"HIDDEN"}, description="The worker's precision report from Test runtime (JSON), for the estimate")
    resident_worker: bpy.props.BoolProperty(
        name="Keep the model loaded", default=True, update=_resident_changed,
        description="One worker process keeps the model in memory between Reconstructs, so only the first one "
                    "loads it. It ends with Blender, after the idle time, on Cancel, and when the model, device, "
                    "precision or worker Python change; off: a new worker process for every Reconstruct")
    worker_idle_minutes: bpy.props.IntProperty(
        name="Unload after (minutes)", default=10, min=0,
        description="End the resident worker (and free its memory) after this many minutes without a "
                    "Reconstruct; 0: keep it until Blender quits")

    @property
    def hub_offline(self) -> bool:
        """A Hugging Face id while Blender's Online Access is off: the worker may use its local cache only."""
        return self.model_source == "HUB" and not bpy.app.online_access

    def model_option(self) -> tuple[str | None, bool]:
        """(``Request.model``: None for the bundled demo model, ``Request.offline``: :attr:`hub_offline`)."""
        if self.model_source == "BUNDLED":
            return None, False
        if self.model_source == "CHECKPOINT":
            if not self.checkpoint_path:
                raise worker.WorkerError("no checkpoint folder is set in the WorldMirror preferences")
            return bpy.path.abspath(self.checkpoint_path), False
        return self.hub_id, self.hub_offline

    def draw(self, context):
        layout = self.layout
        col = layout.column()
        col.prop(self, "model_source")
        if self.model_source == "BUNDLED":
            col.label(text="A small demo model: use the official checkpoint for real footage", icon="INFO")
        else:
            col.prop(self, "checkpoint_path" if self.model_source == "CHECKPOINT" else "hub_id")
        col.label(text=f"Version: {model_info.model_label(self)}")
        if self.hub_offline:
            col.label(text=HUB_OFFLINE_NOTE, icon="ERROR")
        row = col.row()
        row.operator("worldmirror.get_model_weights", icon="IMPORT")
        col.separator()
        col.prop(self, "worker_python")
        row = col.row()
        row.operator("worldmirror.setup_runtime", icon="CONSOLE")
        row.operator("worldmirror.test_runtime", icon="CHECKMARK")
        col.label(text=f"Runtime: {self.runtime_status}")
        col.prop(self, "device")
        col.prop(self, "precision")
        row = col.row()
        row.prop(self, "resident_worker")
        sub = row.row()
        sub.active = self.resident_worker
        sub.prop(self, "worker_idle_minutes")


class WORLDMIRROR_OT_test_runtime(bpy.types.Operator):
    """Report the worker Python's torch version and devices"""

    bl_idname = "worldmirror.test_runtime"
    bl_label = "Test runtime"

    def execute(self, context):
        prefs = preferences(context)
        try:
            info = worker.check_runtime(worker.resolve_python(prefs.worker_python))
        except worker.WorkerError as e:
            prefs.runtime_status = str(e)
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        auto = info["precision"]["cpu"]["auto"]
        prefs.runtime_status = f"torch {info['torch']} ({', '.join(info['devices'])}; Auto runs {auto} on the CPU)"
        prefs.runtime_precision = json.dumps(info["precision"])
        self.report({"INFO"}, prefs.runtime_status)
        return {"FINISHED"}


class WORLDMIRROR_OT_setup_runtime(bpy.types.Operator):
    """Create a virtual environment for the worker and install its requirements (needs online access)"""

    bl_idname = "worldmirror.setup_runtime"
    bl_label = "Set up runtime"

    base_python: bpy.props.StringProperty(name="Base Python", subtype="FILE_PATH",
                                          description="A Python 3.11 to create the environment with")

    def commands(self):
        return worker.setup_commands(user_dir("runtime") / "venv", requirements_file(), self.base_python or "python3")

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self, width=600)

    def draw(self, context):
        for cmd in self.commands():
            self.layout.label(text=" ".join(cmd))

    def execute(self, context):
        commands = self.commands()
        for cmd in commands:
            print("WorldMirror:", " ".join(cmd))
        if not bpy.app.online_access:
            self.report({"ERROR"}, "online access is disabled in Blender's preferences (System > Network); run "
                                   "these commands yourself: " + " && ".join(" ".join(c) for c in commands))
            return {"CANCELLED"}
        for cmd in commands:
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                self.report({"ERROR"}, f"{' '.join(cmd)} failed: {(done.stderr.strip().splitlines() or ['?'])[-1]}")
                return {"CANCELLED"}
        preferences(context).worker_python = str(worker.venv_python(user_dir("runtime") / "venv"))
        return bpy.ops.worldmirror.test_runtime()


# The official models to download (2.0 first chosen: the newer model, and half the download of 1.0).
OFFICIAL_ITEMS = [(key, m.label, f"{official_source(m)}: {m.download_size}")
                  for key, m in contract.OFFICIAL_MODELS.items()]


class WORLDMIRROR_OT_get_model_weights(bpy.types.Operator):
    """Download an official checkpoint into the extension's user folder (shows size and licence first)"""

    bl_idname = "worldmirror.get_model_weights"
    bl_label = "Get model weights"

    model: bpy.props.EnumProperty(name="Model", items=OFFICIAL_ITEMS, default="worldmirror-2.0")
    accept_licence: bpy.props.BoolProperty(name="I have read and accept the licence terms")

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self, width=640)

    def draw(self, context):
        model = contract.OFFICIAL_MODELS[self.model]
        layout = self.layout
        layout.prop(self, "model", expand=True)
        col = layout.column(align=True)
        for line in download_notice(model, width=100):
            col.label(text=line)
        col.label(text=f"Into: {download_folder(model)}")
        layout.operator("wm.url_open", text="Open the model page and licence", icon="URL").url = model.url
        layout.prop(self, "accept_licence")

    def execute(self, context):
        model = contract.OFFICIAL_MODELS[self.model]
        notice = " ".join(download_notice(model))
        print("WorldMirror:", notice)
        if not self.accept_licence:
            self.report({"ERROR"}, "accept the licence terms first: " + notice)
            return {"CANCELLED"}
        if not bpy.app.online_access:
            self.report({"ERROR"}, "online access is disabled in Blender's preferences (System > Network)")
            return {"CANCELLED"}
        prefs = preferences(context)
        try:
            python = worker.resolve_python(prefs.worker_python)
        except worker.WorkerError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        # The engine downloads the checkpoint's files only and verifies every tensor name and shape
        # without loading them (wm_core.weights.download_official); the last stdout line is its folder.
        target = download_folder(model)
        done = subprocess.run([str(python), "-m", "wm_core", "download", model.version, str(target)],
                              capture_output=True, text=True, env=worker.worker_env())
        if done.returncode != 0:
            self.report({"ERROR"}, f"download failed: {(done.stderr.strip().splitlines() or ['?'])[-1]}")
            return {"CANCELLED"}
        folder = done.stdout.strip().splitlines()[-1]
        prefs.model_source, prefs.checkpoint_path = "CHECKPOINT", folder
        self.report({"INFO"}, f"{model.label} verified and stored in {folder}")
        return {"FINISHED"}


CLASSES = (WorldMirrorPreferences, WORLDMIRROR_OT_test_runtime, WORLDMIRROR_OT_setup_runtime,
           WORLDMIRROR_OT_get_model_weights)
