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

from . import gather, worker
from .build import scene as scene_build
from .build.cameras import apply_camera_to_scene
from .build.gaussians import export_gaussian_ply, import_gaussian_ply
from .build.points import KIND
from .core import exporters
from .preferences import HUB_OFFLINE_NOTE, preferences

_RUNNING: dict = {}  # scene name -> the operator's run state (one reconstruction per scene at a time)


def reconstruction_root(obj):
    """The root empty of the reconstruction ``obj`` belongs to, or None."""
    while obj is not None:
        if scene_build.ROOT_TAG in obj:
            return obj
        obj = obj.parent
    return None


def reconstruction_parts(root) -> tuple[list, list]:
    """(objects, collections) made for the reconstruction of ``root`` (tagged with its id by the
    importer), wherever the user moved or renamed them."""
    key = root.get(scene_build.RECONSTRUCTION_ID)
    if key is None:  # imported before reconstructions carried an id: the root and what it parents
        return [root, *root.children_recursive], []
    return ([o for o in bpy.data.objects if o.get(scene_build.RECONSTRUCTION_ID) == key],
            [c for c in bpy.data.collections if c.get(scene_build.RECONSTRUCTION_ID) == key])


def remove_reconstruction(root, scene) -> None:
    """Delete a reconstruction's objects, collections and their now unused data (no orphans left).
    Objects the user put into its collections, and linked nowhere else, move to ``scene``'s collection."""
    objects, collections = reconstruction_parts(root)
    for obj in {o for c in collections for o in c.objects if o not in objects}:  # the user's, put there
        if set(obj.users_collection) <= set(collections):
            scene.collection.objects.link(obj)
    for child in {c for parent in collections for c in parent.children if c not in collections}:
        if not _linked_outside(child, collections):
            scene.collection.children.link(child)
    pools = {bpy.types.Mesh: bpy.data.meshes, bpy.types.Camera: bpy.data.cameras,
             bpy.types.PointCloud: bpy.data.pointclouds}
    for obj in objects:
        data = obj.data
        # Object and data (e.g. an animated lens) each hold an action before slotted actions (4.4+).
        actions = {a for a in (_action(obj), _action(data)) if a is not None}
        bpy.data.objects.remove(obj)
        if data is not None and data.users == 0 and type(data) in pools:
            pools[type(data)].remove(data)
        for action in actions:
            if action.users == 0:
                bpy.data.actions.remove(action)
    for collection in collections:
        bpy.data.collections.remove(collection)


def _linked_outside(collection, collections) -> bool:
    """Whether ``collection`` is a child of a collection or scene other than ``collections``."""
    return (any(collection.name in c.children for c in bpy.data.collections if c not in collections)
            or any(collection.name in s.collection.children for s in bpy.data.scenes))


def _action(block):
    animation = getattr(block, "animation_data", None)
    return animation.action if animation is not None else None


class _Run:
    """A reconstruction in progress: the worker and what the import needs afterwards."""

    def __init__(self, context, job: gather.Job, python: str = ""):
        settings = context.scene.worldmirror
        prefs = preferences(context)
        self.job = job
        priors = gather.camera_priors_of(context, job)
        self.in_scene_frame = priors is not None and settings.use_poses
        model = prefs.model_arguments()
        interpreter = worker.resolve_python(python or prefs.worker_python)
        key = worker.worker_key(model, prefs.device, prefs.precision) if prefs.resident_worker else None
        # The work folder comes last, after everything that can fail without it, and goes on any failure.
        self.workdir = Path(tempfile.mkdtemp(prefix="worldmirror-"))
        try:
            cameras_json = self.workdir / "cameras.json"
            if priors is not None:
                gather.write_camera_priors(cameras_json, job, priors)
            args = [*job.inputs, "--out", str(self.workdir / "result"), "--formats", *model,
                    "--device", prefs.device, "--dtype", prefs.precision, "--max-views", str(settings.max_views),
                    *gather.prior_arguments(settings, cameras_json if priors is not None else None)]
            if not settings.import_gaussians:  # nothing will show them: skip the Gaussian branch (time, memory)
                args.append("--no-gaussians")
            if job.video_frames is not None:
                args += ["--frames", f"{job.video_frames.start}:{job.video_frames.stop}:{job.video_frames.step}"]
            self.worker = worker.start_run(interpreter, args, key, 60 * prefs.worker_idle_minutes)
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
                shot_camera=s.import_shot_camera, depth_meshes=s.import_depth_meshes, scale=s.scale,
                in_scene_frame=self.in_scene_frame, frames=self.job.scene_frames, clip_path=self.job.clip_path)
            selected = reconstruction_root(context.active_object) if s.replace_selected else None
            if selected is None:
                return scene_build.import_reconstruction(context, Path(done["out"]), name, options)
            replaced = selected.name
            with scene_build.all_or_nothing():  # Replace: the new one stays only once the old one is gone
                root = scene_build.import_reconstruction(context, Path(done["out"]), name, options)
                try:
                    remove_reconstruction(selected, context.scene)
                except Exception as e:
                    raise RuntimeError(f"could not replace {replaced} ({type(e).__name__}: {e}); it stays as it "
                                       "was and the new reconstruction is not added") from e
            return root
        finally:
            self.cleanup()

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
            gather.gather_job(context)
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
        if "stage" in event and event["stage"] != "done":
            settings.status = f"{event['stage']} {100 * event.get('fraction', 0):.0f}%"
            settings.progress = {"loading": 0.0, "encoding": 0.2, "heads": 0.5, "merging": 0.8, "writing": 0.9}.get(
                event["stage"], 0.0) + 0.1 * event.get("fraction", 0)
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
        settings.status, settings.progress = f"done: {root.name}", 1.0
        self.report({"INFO"}, f"WorldMirror: imported {root.name}")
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
        run = self._start(context)
        if run is None:
            return {"CANCELLED"}
        _RUNNING[context.scene.name] = run
        self._run = run
        self._timer = context.window_manager.event_timer_add(0.25, window=context.window)
        context.window_manager.modal_handler_add(self)
        context.window_manager.progress_begin(0, 1)
        return {"RUNNING_MODAL"}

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
    """Stop the running reconstruction (the scene stays as it was)"""

    bl_idname = "worldmirror.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        if context.scene.name not in _RUNNING:
            cls.poll_message_set("no reconstruction is running")
            return False
        return True

    def execute(self, context):
        _RUNNING[context.scene.name].worker.cancel()
        context.scene.worldmirror.status = "cancelled"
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
        if reconstruction_root(context.active_object) is None:
            cls.poll_message_set("select an object of a WorldMirror reconstruction")
            return False
        return True


class WORLDMIRROR_OT_export(_OnReconstruction, bpy.types.Operator):
    """Export the selected reconstruction: Gaussians / points as PLY, cameras.json, or a COLMAP model"""

    bl_idname = "worldmirror.export"
    bl_label = "Export WorldMirror"
    directory: bpy.props.StringProperty(subtype="DIR_PATH")
    format: bpy.props.EnumProperty(items=[("PLY", "PLY", "gaussians.ply"), ("CAMERAS", "cameras.json", ""),
                                          ("COLMAP", "COLMAP", "colmap/sparse/0 (text and binary)")])


    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        root = reconstruction_root(context.active_object)
        out = Path(bpy.path.abspath(self.directory))
        try:
            export_reconstruction(root, out, self.format)
        except (ValueError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"exported {root.name} to {out}")
        return {"FINISHED"}


def _parts(root):
    children = list(root.children_recursive)
    views = sorted((o for o in children if o.type == "CAMERA" and "wm_view_index" in o), key=lambda o: o["wm_view_index"])
    return children, views


def export_reconstruction(root, out: Path, fmt: str) -> None:
    """Write the root's data as seen in the scene now (world = root matrix @ result frame)."""
    children, views = _parts(root)
    out.mkdir(parents=True, exist_ok=True)
    world = np.array(root.matrix_world)
    if fmt == "PLY":
        splats = [o for o in children if o.get(KIND) == "gaussians"]
        if not splats:
            raise ValueError(f"{root.name} has no Gaussians to export")
        export_gaussian_ply(splats[0], out / "gaussians.ply")
        return
    if not views:
        raise ValueError(f"{root.name} has no view cameras to export")
    names = [v["wm_view_name"] for v in views]
    sizes = [(int(v["wm_width"]), int(v["wm_height"])) for v in views]
    Ks = np.array([np.reshape(v["wm_K"], (3, 3)) for v in views])
    c2w = np.array([world @ np.reshape(v["wm_c2w_cv"], (4, 4)) for v in views])
    scale = np.cbrt(abs(np.linalg.det(world[:3, :3])))
    c2w[:, :3, :3] /= scale  # poses stay rigid; the root's scale moves the centres only
    if fmt == "CAMERAS":
        exporters.write_cameras_json(out / "cameras.json", names, sizes, Ks, c2w, "blender_world")
        return
    points = [o for o in children if o.get(KIND) == "points"]
    if not points:
        raise ValueError(f"{root.name} has no point cloud to export")
    mesh = points[0].data
    n = len(mesh.vertices)
    xyz, col, view = np.empty(n * 3, np.float32), np.empty(n * 4, np.float32), np.empty(n, np.int32)
    mesh.attributes["position"].data.foreach_get("vector", xyz)
    mesh.attributes["wm_color"].data.foreach_get("color_srgb", col)
    mesh.attributes["wm_view"].data.foreach_get("value", view)
    xyz = (xyz.reshape(-1, 3) @ (world @ np.array(points[0].matrix_basis))[:3, :3].T
           + (world @ np.array(points[0].matrix_basis))[:3, 3])
    # Each point is observed where it projects in its own view.
    w2c = np.linalg.inv(c2w[view])
    cam = np.einsum("nij,nj->ni", w2c[:, :3, :3], xyz) + w2c[:, :3, 3]
    uv = np.einsum("nij,nj->ni", Ks[view], cam)
    x, y = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    W, H = np.array(sizes)[view].T
    inside = (cam[:, 2] > 0) & (x >= 0) & (x <= W) & (y >= 0) & (y <= H)
    rgb = np.round(np.clip(col.reshape(-1, 4)[:, :3], 0, 1) * 255).astype(np.uint8)
    exporters.write_colmap(out / "colmap" / "sparse" / "0", names, sizes, Ks, c2w, xyz[inside], rgb[inside],
                           (view[inside], x[inside], y[inside]))


class WORLDMIRROR_OT_set_active_camera(bpy.types.Operator):
    """Make this view's camera the scene camera and apply its resolution and pixel aspect"""

    bl_idname = "worldmirror.set_active_camera"
    bl_label = "Set Active Camera"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        if obj is None or obj.type != "CAMERA" or "wm_width" not in obj:
            cls.poll_message_set("select a camera created by WorldMirror")
            return False
        return True

    def execute(self, context):
        apply_camera_to_scene(context.scene, context.active_object)
        return {"FINISHED"}


def dominant_plane(points: np.ndarray, iterations: int = 200, seed: int = 0):
    """RANSAC plane (unit normal n, offset d: n·x = d) through most points; the threshold is 1 % of the
    extent. ValueError when the points are not finite or span no plane (fewer than 3 distinct, or collinear)."""
    if not np.isfinite(points).all():
        raise ValueError(f"{int((~np.isfinite(points).all(1)).sum())} of the {len(points)} points are not finite")
    spread = np.linalg.svd(points - points.mean(0), compute_uv=False) if len(points) >= 3 else np.zeros(2)
    if spread[1] <= 1e-6 * spread[0] or spread[0] == 0:  # float32 positions: collinear within rounding
        raise ValueError(f"the {len(points)} points span no plane (they are one point or lie on one line)")
    rng = np.random.default_rng(seed)
    threshold = 0.01 * np.linalg.norm(points.max(0) - points.min(0))
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        count = int((np.abs(points @ n - n @ a) < threshold).sum())
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    if best is None:
        raise ValueError(f"no plane found through the {len(points)} points")
    return best


class WORLDMIRROR_OT_align_to_floor(_OnReconstruction, bpy.types.Operator):
    """Level the selected reconstruction on its dominant plane (the plane becomes the floor, Z up)"""

    bl_idname = "worldmirror.align_to_floor"
    bl_label = "Align to Floor"
    bl_options = {"REGISTER", "UNDO"}


    def execute(self, context):
        root = reconstruction_root(context.active_object)
        pts_obj = next((o for o in root.children_recursive if o.type == "MESH" and "wm_view" in o.data.attributes), None)
        if pts_obj is None:
            self.report({"ERROR"}, "the reconstruction has no point cloud to find a floor in")
            return {"CANCELLED"}
        n = len(pts_obj.data.vertices)
        xyz = np.empty(n * 3, np.float32)
        pts_obj.data.attributes["position"].data.foreach_get("vector", xyz)
        xyz = xyz.reshape(-1, 3)[np.random.default_rng(0).choice(n, min(n, 20000), replace=False)]
        world = np.array(root.matrix_world) @ np.array(pts_obj.matrix_basis)
        pts = xyz @ world[:3, :3].T + world[:3, 3]
        try:
            normal, offset = dominant_plane(pts)
        except ValueError as e:
            self.report({"ERROR"}, f"{pts_obj.name}: cannot find a floor: {e}")
            return {"CANCELLED"}
        camera_side = np.mean([np.array(o.matrix_world)[:3, 3] for o in root.children_recursive if o.type == "CAMERA"]
                              or [pts.mean(0) + normal], axis=0)
        if normal @ camera_side - offset < 0:  # the cameras are above the floor
            normal, offset = -normal, -offset
        z = np.array([0.0, 0.0, 1.0])
        axis = np.cross(normal, z)
        angle = np.arctan2(np.linalg.norm(axis), normal @ z)
        rot = Matrix.Rotation(angle, 4, axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-9 else (1, 0, 0))
        lift = Matrix.Translation((0.0, 0.0, -offset))
        root.matrix_world = lift @ rot @ root.matrix_world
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
