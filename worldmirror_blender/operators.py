"""Operators: reconstruct (modal with a UI, synchronous in background mode), cancel, import,
export, set active camera, align to floor."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.io_utils import ImportHelper
from mathutils import Matrix

from . import gather, scene_model, worker
from .build import scene as scene_build
from .build.cameras import apply_camera_to_scene, set_tracking_camera
from .build.export import FORMATS, export_reconstruction
from .build.floor import levelling
from .build.gaussians import import_gaussian_ply
from .core import contract
from .preferences import HUB_OFFLINE_NOTE, preferences

_RUNNING: dict = {}  # scene name -> the operator's run state (one reconstruction per scene at a time)
STOPPING_REFINEMENT = "stopping the refinement (Cancel again discards the run)"


class _Run:
    """A reconstruction in progress: the worker and what the import needs afterwards."""

    def __init__(self, context, job: gather.Job, python: str = ""):
        settings = context.scene.worldmirror
        prefs = preferences(context)
        self.job = job
        self.notes = []
        priors = gather.camera_priors_of(context, job)
        self.in_scene_frame = priors is not None and settings.use_poses
        interpreter = worker.resolve_python(python or prefs.worker_python)
        # The work folder comes after everything that can fail without it, and goes on any failure.
        self.workdir = Path(tempfile.mkdtemp(prefix="worldmirror-"))
        try:
            cameras_json = self.workdir / "cameras.json" if priors is not None else None
            if priors is not None:
                gather.write_camera_priors(cameras_json, job, priors)
            request = gather.reconstruct_request(context, job, self.workdir / "result", cameras_json)
            key = worker.worker_key(request) if prefs.resident_worker else None
            self.worker = worker.start_run(interpreter, request, key, 60 * prefs.worker_idle_minutes)
        except BaseException:
            self.cleanup()
            raise

    def finish(self, context, name: str):
        """Import the result on the main thread; always removes the work folder."""
        try:
            done = self.worker.outcome()
            s = context.scene.worldmirror
            options = scene_build.ImportOptions(
                points=s.import_points, gaussians=s.import_gaussians, cameras=s.import_cameras,
                shot_camera=s.import_shot_camera, depth_meshes=s.import_depth_meshes, mesh=s.import_mesh, scale=s.scale,
                in_scene_frame=self.in_scene_frame, frames=self.job.scene_frames, clip_path=self.job.clip_path)
            selected = scene_model.root_of(context.active_object) if s.replace_selected else None

            def build():
                return scene_build.import_reconstruction(context, Path(done["out"]), name, options)

            root = build() if selected is None else scene_model.replace(selected, context.scene, build)
        finally:
            self.cleanup()
        self.notes = self._solve_notes(root) + self._refinement_notes(root)
        return root

    @staticmethod
    def _refinement_notes(root) -> list[tuple[str, str]]:
        """After the import: (report type, message) on the Gaussian refinement (its panel line)."""
        summary = scene_model.refinement_summary(root)
        return [] if summary is None else [("INFO", summary)]

    def _solve_notes(self, root) -> list[tuple[str, str]]:
        """After the import: (report type, message) on the camera solve; a Movie Clip source gets the
        solved lens on its tracking camera."""
        solve = scene_model.metadata(root).get("solve")
        if not isinstance(solve, dict):
            return []
        if "error" in solve:
            return [("WARNING", f"camera solve failed ({solve['error']}); the cameras are the model's")]
        clip = bpy.data.movieclips.get(self.job.clip_name) if self.job.clip_name else None
        if clip is None:
            return []
        try:
            set_tracking_camera(clip, solve)
        except ValueError as e:
            return [("WARNING", str(e))]
        return [("INFO", f"clip {clip.name!r}: tracking camera set to the solved lens")]

    def cleanup(self):
        shutil.rmtree(self.workdir, ignore_errors=True)


def _camera(name: str):
    obj = bpy.data.objects.get(name)
    if obj is None or obj.type != "CAMERA":
        raise gather.GatherError(f"no camera object named {name!r} in this file")
    return obj


def _unique_name(base: str) -> str:
    name, i = base, 1
    while name in bpy.data.objects:
        i += 1
        name = f"{base}.{i:03d}"
    return name


class WORLDMIRROR_OT_reconstruct(bpy.types.Operator):
    """Reconstruct cameras, points, meshes and Gaussians from the chosen images with WorldMirror"""

    bl_idname = "worldmirror.reconstruct"
    bl_label = "Reconstruct"
    bl_options = {"REGISTER", "UNDO"}

    python_exe: bpy.props.StringProperty(name="Worker Python", options={"SKIP_SAVE", "HIDDEN"},
                                         description="Overrides the preference (batch mode)")
    cameras: bpy.props.StringProperty(name="Prior cameras", options={"SKIP_SAVE", "HIDDEN"},
                                      description="Comma-separated camera object names, in image order (batch mode)")

    @classmethod
    def poll(cls, context):
        if context.scene.name in _RUNNING:
            cls.poll_message_set("a reconstruction is already running in this scene")
            return False
        try:
            gather.gather_job(context, cached=True)
        except gather.GatherError as e:
            cls.poll_message_set(str(e))
            return False
        return True

    def _start(self, context):
        settings = context.scene.worldmirror
        try:
            job = gather.gather_job(context)
            job.camera_objects = [_camera(name) for name in self.cameras.split(",") if name]
            run = _Run(context, job, self.python_exe)
        except (gather.GatherError, worker.WorkerError, ValueError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return None
        settings.status, settings.progress = "starting", 0.0
        return run

    def _on_event(self, context, event):
        settings = context.scene.worldmirror
        stage, fraction = event.get("stage"), event.get("fraction", 0)
        if stage is not None and stage != contract.DONE:
            run = _RUNNING.get(context.scene.name)
            stopping = stage == "refining" and run is not None and run.worker.stop_requested
            settings.status = f"{stage} {100 * fraction:.0f}%" + (f": {STOPPING_REFINEMENT}" if stopping else "")
            settings.progress = contract.overall_progress(stage, fraction)
            if bpy.app.background:
                print(f"WorldMirror: {settings.status}", flush=True)

    def _end(self, context, run):
        settings = context.scene.worldmirror
        if run.worker.cancelled:
            run.cleanup()
            settings.status, settings.progress = "cancelled", 0.0
            self.report({"WARNING"}, "WorldMirror: reconstruction cancelled")
            return {"CANCELLED"}
        try:
            root = run.finish(context, _unique_name("WorldMirror"))
        except (worker.WorkerError, ValueError, RuntimeError, OSError) as e:
            offline = isinstance(e, worker.WorkerError) and preferences(context).hub_offline
            message = f"{e}; {HUB_OFFLINE_NOTE}" if offline else str(e)
            settings.status = f"failed: {message}"
            self.report({"ERROR"}, f"WorldMirror: {message}")
            return {"CANCELLED"}
        settings.status, settings.progress, settings.result = f"done: {root.name}", 1.0, root
        self.report({"INFO"}, f"WorldMirror: imported {root.name}")
        for kind, message in run.notes:
            self.report({kind}, f"WorldMirror: {message}")
        return {"FINISHED"}

    def execute(self, context):  # background mode (and INVOKE without a window): synchronous
        run = self._start(context)
        if run is None:
            return {"CANCELLED"}
        _RUNNING[context.scene.name] = run
        try:
            run.worker.wait(lambda e: self._on_event(context, e))
        except BaseException:  # Ctrl-C in a batch job, an error while reporting: stop the worker, drop its files
            run.worker.cancel()
            run.cleanup()
            raise
        finally:
            _RUNNING.pop(context.scene.name, None)
        return self._end(context, run)

    def invoke(self, context, event):
        if context.window is None:
            return self.execute(context)
        if not self._begin(context):
            return {"CANCELLED"}
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _begin(self, context) -> bool:
        """Start the run that :meth:`modal` follows on each timer tick, with the window manager's progress."""
        run = self._start(context)
        if run is None:
            return False
        _RUNNING[context.scene.name] = run
        self._run = run
        self._timer = context.window_manager.event_timer_add(0.25, window=context.window)
        context.window_manager.progress_begin(0, 1)
        return True

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        for e in self._run.worker.poll():
            self._on_event(context, e)
        context.window_manager.progress_update(context.scene.worldmirror.progress)
        for area in context.screen.areas if context.screen else []:
            area.tag_redraw()
        if not self._run.worker.finished:
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        context.window_manager.progress_end()
        _RUNNING.pop(context.scene.name, None)
        return self._end(context, self._run)


class WORLDMIRROR_OT_cancel(bpy.types.Operator):
    """Stop the running reconstruction (the scene stays as it was); while it refines the Gaussians, end
    the refinement and import what it has made so far (Cancel again to stop the run)"""

    bl_idname = "worldmirror.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        if context.scene.name not in _RUNNING:
            cls.poll_message_set("no reconstruction is running")
            return False
        return True

    def execute(self, context):
        run = _RUNNING[context.scene.name].worker
        if run.stage == "refining" and not run.stop_requested:
            run.stop_refining()  # the run goes on to write and import the Gaussians refined so far
        else:
            run.cancel()
        context.scene.worldmirror.status = "cancelled" if run.cancelled else STOPPING_REFINEMENT
        return {"FINISHED"}


class WORLDMIRROR_OT_import_result(bpy.types.Operator, ImportHelper):
    """Import a WorldMirror result folder (result.json) or a 3D Gaussian Splatting PLY"""

    bl_idname = "worldmirror.import_result"
    bl_label = "Import WorldMirror / 3DGS"
    bl_options = {"REGISTER", "UNDO"}
    filter_glob: bpy.props.StringProperty(default="*.json;*.ply", options={"HIDDEN"})
    directory: bpy.props.StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})

    def execute(self, context):
        path = Path(self.filepath or self.directory)
        try:
            if path.suffix.lower() == ".ply":
                obj = import_gaussian_ply(path, context.scene.collection)
                self.report({"INFO"}, f"imported {obj.name}")
                return {"FINISHED"}
            folder = path.parent if path.is_file() else path
            if not (folder / "result.json").is_file():
                raise ValueError(f"{folder}: no result.json here; choose a WorldMirror result folder or a .ply")
            root = scene_build.import_reconstruction(context, folder, _unique_name("WorldMirror"),
                                                     scene_build.ImportOptions(scale=context.scene.worldmirror.scale))
        except (ValueError, OSError, KeyError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"imported {root.name}")
        return {"FINISHED"}


class _OnReconstruction:
    """Poll of operators that act on the selected reconstruction."""

    @classmethod
    def poll(cls, context):
        if scene_model.root_of(context.active_object) is None:
            cls.poll_message_set("select an object of a WorldMirror reconstruction")
            return False
        return True


class WORLDMIRROR_OT_export(_OnReconstruction, bpy.types.Operator):
    """Export the selected reconstruction: Gaussians / points as PLY, cameras.json, or a COLMAP model"""

    bl_idname = "worldmirror.export"
    bl_label = "Export WorldMirror"
    directory: bpy.props.StringProperty(subtype="DIR_PATH")
    format: bpy.props.EnumProperty(items=list(zip(FORMATS, ("PLY", "cameras.json", "COLMAP"),
                                                  ("gaussians.ply", "", "colmap/sparse/0 (text and binary)"))))

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        root = scene_model.root_of(context.active_object)
        out = Path(bpy.path.abspath(self.directory))
        try:
            export_reconstruction(root, out, self.format)
        except (ValueError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"exported {root.name} to {out}")
        return {"FINISHED"}


class WORLDMIRROR_OT_set_active_camera(bpy.types.Operator):
    """Make this view's camera the scene camera and apply its resolution and pixel aspect"""

    bl_idname = "worldmirror.set_active_camera"
    bl_label = "Set Active Camera"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        if obj is None or obj.get(contract.ROLE) not in scene_model.CAMERA_ROLES:
            cls.poll_message_set("select a camera created by WorldMirror")
            return False
        return True

    def execute(self, context):
        apply_camera_to_scene(context.scene, context.active_object)
        return {"FINISHED"}


class WORLDMIRROR_OT_align_to_floor(_OnReconstruction, bpy.types.Operator):
    """Level the selected reconstruction on its dominant plane (the plane becomes the floor, Z up)"""

    bl_idname = "worldmirror.align_to_floor"
    bl_label = "Align to Floor"
    bl_options = {"REGISTER", "UNDO"}


    def execute(self, context):
        root = scene_model.root_of(context.active_object)
        clouds = scene_model.children_with_role(root, "points")
        if not clouds:
            self.report({"ERROR"}, "the reconstruction has no point cloud to find a floor in")
            return {"CANCELLED"}
        cloud = clouds[0]
        xyz = np.empty(len(cloud.data.vertices) * 3, np.float32)
        cloud.data.attributes["position"].data.foreach_get("vector", xyz)
        world = np.array(root.matrix_world) @ np.array(cloud.matrix_basis)
        cameras = [np.array(o.matrix_world)[:3, 3] for o in scene_model.children_with_role(root, *scene_model.CAMERA_ROLES)]
        try:
            transform = levelling(xyz.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3], np.reshape(cameras, (-1, 3)))
        except ValueError as e:
            self.report({"ERROR"}, f"{cloud.name}: cannot find a floor: {e}")
            return {"CANCELLED"}
        root.matrix_world = Matrix(transform.tolist()) @ root.matrix_world
        self.report({"INFO"}, f"levelled {root.name} on its dominant plane")
        return {"FINISHED"}


def menu_import(self, context):
    self.layout.operator(WORLDMIRROR_OT_import_result.bl_idname, text="WorldMirror result / 3DGS (.json, .ply)")


class WORLDMIRROR_FH_import(bpy.types.FileHandler):
    bl_idname = "WORLDMIRROR_FH_import"
    bl_label = "WorldMirror result / 3DGS PLY"
    bl_import_operator = "worldmirror.import_result"
    bl_file_extensions = ".json;.ply"

    @classmethod
    def poll_drop(cls, context):
        return context.area is not None and context.area.type == "VIEW_3D"


CLASSES = (WORLDMIRROR_OT_reconstruct, WORLDMIRROR_OT_cancel, WORLDMIRROR_OT_import_result, WORLDMIRROR_OT_export,
           WORLDMIRROR_OT_set_active_camera, WORLDMIRROR_OT_align_to_floor, WORLDMIRROR_FH_import)
