"""The "WorldMirror" tab of the 3D viewport's sidebar (N-panel)."""

import bpy

from . import compat, gather, model_info, scene_model
from .operators import _RUNNING
from .preferences import HUB_OFFLINE_NOTE, preferences


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "WorldMirror"


class WORLDMIRROR_PT_main(_Panel, bpy.types.Panel):
    bl_label = "WorldMirror"

    def draw(self, context):
        s = context.scene.worldmirror
        layout = self.layout
        layout.prop(s, "source")
        if s.source == "FOLDER":
            layout.prop(s, "folder")
        elif s.source == "VIDEO":
            layout.prop(s, "video")
        elif s.source == "CLIP":
            layout.prop(s, "clip")
            warning = s.clip and gather.clip_distortion_warning(s.clip, s.refine_cameras)
            if warning:
                layout.label(text=warning, icon="ERROR")
        row = layout.row(align=True)
        row.prop(s, "use_frame_range")
        sub = row.row(align=True)
        sub.active = s.use_frame_range
        sub.prop(s, "frame_start")
        sub.prop(s, "frame_end")
        layout.prop(s, "frame_step")
        row = layout.row(align=True)
        row.prop(s, "max_views")
        row.prop(s, "use_windows")
        try:
            job = gather.gather_job(context, cached=True)
            prefs = preferences(context)
            size = gather.model_input_size(prefs)
            target = f"{size} px model input" if size else "the model's own input size"
            layout.label(text=f"{len(job.names)} views -> {target}", icon="IMAGE_DATA")
            layout.label(text=gather.estimate(len(job.names), prefs), icon="TIME")
            if s.refine_gaussians:
                layout.label(text=gather.refine_estimate(s.refine_iterations), icon="TIME")
        except gather.GatherError as e:
            layout.label(text=str(e), icon="INFO")
        layout.label(text=f"Model: {model_info.model_label(preferences(context))}", icon="OUTLINER_DATA_LIGHTPROBE")
        if preferences(context).hub_offline:
            layout.label(text=HUB_OFFLINE_NOTE, icon="ERROR")


class WORLDMIRROR_PT_priors(_Panel, bpy.types.Panel):
    bl_label = "Priors"
    bl_parent_id = "WORLDMIRROR_PT_main"

    def draw(self, context):
        s = context.scene.worldmirror
        self.layout.prop(s, "camera_priors")
        row = self.layout.row()
        row.active = s.camera_priors != "NONE"
        row.prop(s, "use_poses")
        row.prop(s, "use_lenses")
        self.layout.prop(s, "depth_folder")
        if s.depth_folder:
            self.layout.prop(s, "depth_scale")


class WORLDMIRROR_PT_model(_Panel, bpy.types.Panel):
    bl_label = "Model"
    bl_parent_id = "WORLDMIRROR_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        prefs = preferences(context)
        self.layout.prop(prefs, "model_source")
        if prefs.model_source == "BUNDLED":
            self.layout.label(text="Small demo model: use the official checkpoint for real footage", icon="INFO")
        else:
            self.layout.prop(prefs, "checkpoint_path" if prefs.model_source == "CHECKPOINT" else "hub_id")
        self.layout.label(text=f"Version: {model_info.model_label(prefs)}")
        self.layout.prop(prefs, "device")
        self.layout.label(text=f"Runtime: {prefs.runtime_status}")


class WORLDMIRROR_PT_run(_Panel, bpy.types.Panel):
    bl_label = "Run"
    bl_parent_id = "WORLDMIRROR_PT_main"

    def draw(self, context):
        s = context.scene.worldmirror
        row = self.layout.row(align=True)
        row.scale_y = 1.4
        row.operator("worldmirror.reconstruct", icon="PLAY")
        if context.scene.name in _RUNNING:
            row.operator("worldmirror.cancel", icon="CANCEL")
            self.layout.prop(s, "progress", text=s.status)
        elif s.status:
            self.layout.label(text=s.status)


class WORLDMIRROR_PT_outputs(_Panel, bpy.types.Panel):
    bl_label = "Outputs"
    bl_parent_id = "WORLDMIRROR_PT_main"

    def draw(self, context):
        s = context.scene.worldmirror
        col = self.layout.column(align=True)
        col.prop(s, "import_points")
        col.prop(s, "import_gaussians")
        row = col.row(align=True)
        row.active = s.import_gaussians  # it refines the Gaussians the import shows
        row.prop(s, "refine_gaussians")
        if s.refine_gaussians:
            row.prop(s, "refine_iterations")
        for prop in ("import_cameras", "import_shot_camera", "import_depth_meshes", "import_mesh"):
            col.prop(s, prop)
        if s.import_mesh:
            row = self.layout.row(align=True)
            row.prop(s, "mesh_depth")
            row.prop(s, "mesh_trim")
        self.layout.prop(s, "scale")
        self.layout.prop(s, "replace_selected")
        self.layout.prop(s, "refine_cameras")
        if s.refine_cameras:
            col = self.layout.column(align=True)
            col.prop(s, "solve_lens")
            col.prop(s, "solve_window")
            col.prop(s, "solve_motion")


class WORLDMIRROR_PT_live(_Panel, bpy.types.Panel):
    """Modifier inputs of the selected reconstruction: changes apply live, without re-running the model."""

    bl_label = "Selected reconstruction"
    bl_parent_id = "WORLDMIRROR_PT_main"

    @classmethod
    def poll(cls, context):
        return scene_model.root_of(context.active_object) is not None

    def draw(self, context):
        root = scene_model.root_of(context.active_object)
        layout = self.layout
        layout.label(text=root.name, icon="EMPTY_ARROWS")
        layout.label(text=f"Made with {model_info.recorded_model_label(root)}")
        solve = scene_model.solve_summary(root)
        if solve:
            box = layout.box()
            failed = "error" in scene_model.metadata(root)["solve"]
            box.label(text=solve[0], icon="ERROR" if failed else "CON_CAMERASOLVER")
            for line in solve[1:]:
                box.label(text=line)
        refinement = scene_model.refinement_summary(root)
        if refinement:
            layout.box().label(text=refinement, icon="SHADERFX")
        for obj in root.children_recursive:
            for md in obj.modifiers:
                if md.type == "NODES" and md.node_group and md.node_group.name.startswith("WorldMirror"):
                    box = layout.box()
                    box.label(text=obj.name)
                    for item in md.node_group.interface.items_tree:
                        if getattr(item, "in_out", None) == "INPUT" and item.socket_type != "NodeSocketGeometry":
                            box.prop(*compat.modifier_input_ui(md, item.identifier), text=item.name)
        row = layout.row()
        row.operator("worldmirror.align_to_floor", icon="AXIS_TOP")
        row.operator("worldmirror.set_active_camera", icon="CAMERA_DATA")
        layout.operator("worldmirror.export", icon="EXPORT")


CLASSES = (WORLDMIRROR_PT_main, WORLDMIRROR_PT_priors, WORLDMIRROR_PT_model, WORLDMIRROR_PT_run,
           WORLDMIRROR_PT_outputs, WORLDMIRROR_PT_live)
