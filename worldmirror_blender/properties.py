"""Per-file settings: one PropertyGroup on the Scene (saved in the .blend)."""

import bpy

from . import gather


def _folder_set(settings, context):
    gather.forget_listings()


class WorldMirrorSettings(bpy.types.PropertyGroup):
    source: bpy.props.EnumProperty(
        name="Source",
        items=[("STRIPS", "Selected strips", "Selected image or movie strips of the Video Sequencer"),
               ("CLIP", "Movie Clip", "A Movie Clip (video or image sequence)"),
               ("FOLDER", "Folder", "A folder of images"),
               ("VIDEO", "Video file", "A video file")],
        default="FOLDER")
    folder: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH", update=_folder_set)
    video: bpy.props.StringProperty(name="Video", subtype="FILE_PATH")
    clip: bpy.props.PointerProperty(name="Clip", type=bpy.types.MovieClip)
    use_frame_range: bpy.props.BoolProperty(name="Frame range", description="Only frames in this range (sequences)")
    frame_start: bpy.props.IntProperty(name="Start", default=1)
    frame_end: bpy.props.IntProperty(name="End", default=250)
    frame_step: bpy.props.IntProperty(name="Stride", default=1, min=1)
    max_views: bpy.props.IntProperty(name="Max views", default=32, min=1, max=1024,
                                     description="Views per forward pass of the model (memory grows with them)")
    use_windows: bpy.props.BoolProperty(
        name="Windows", default=True,
        description="Longer inputs run as overlapping windows of Max views (8 shared), chained into one shot: "
                    "the memory of one window, the time linear in the frames")

    camera_priors: bpy.props.EnumProperty(
        name="Camera priors",
        items=[("NONE", "None", "Let the model estimate the cameras"),
               ("SELECTED", "Selected cameras", "One selected camera per image, in name order"),
               ("SCENE_CAMERA", "Scene camera", "The scene camera, animated over the input frames")],
        default="NONE")
    use_poses: bpy.props.BoolProperty(name="Poses", default=True, description="Use the cameras' poses")
    use_lenses: bpy.props.BoolProperty(name="Lenses", default=True, description="Use the cameras' focal and shift")
    depth_folder: bpy.props.StringProperty(name="Depth priors", subtype="DIR_PATH",
                                           description="Depth maps matched to the images by file stem")
    depth_scale: bpy.props.FloatProperty(name="Depth scale", default=0.001, min=1e-9,
                                         description="Metres per unit of 16-bit depth images")

    import_points: bpy.props.BoolProperty(name="Points", default=True)
    import_gaussians: bpy.props.BoolProperty(name="Gaussians", default=True)
    refine_gaussians: bpy.props.BoolProperty(
        name="Refine Gaussians", default=False,
        description="After the model, optimise the Gaussians against the input images (3D Gaussian splatting's "
                    "loss, one view per iteration) for sharper splats: slow on a CPU, 1 s or more per iteration for "
                    "77 000 Gaussians. Cancel while refining keeps the Gaussians refined so far")
    refine_iterations: bpy.props.IntProperty(
        name="Iterations", default=1000, min=1, soft_max=30000,
        description="Refinement iterations (one input view each); 1000 to 3000 in the WorldMirror paper")
    import_cameras: bpy.props.BoolProperty(name="Cameras", default=True)
    import_shot_camera: bpy.props.BoolProperty(name="Shot camera", default=True)
    import_depth_meshes: bpy.props.BoolProperty(name="Depth meshes", default=False)
    import_mesh: bpy.props.BoolProperty(
        name="Mesh", default=False,
        description="One watertight surface of the points (screened Poisson oriented by the predicted normals, "
                    "trimmed where the points end, vertex-coloured): slower; needs 2 or more views and pymeshlab "
                    "in the worker Python")
    mesh_depth: bpy.props.IntProperty(name="Mesh depth", default=9, min=5, max=12,
                                      description="Octree depth: the finest cell is 1/2^depth of the scene (each "
                                                  "level up: up to 4x the time and memory)")
    mesh_trim: bpy.props.FloatProperty(name="Trim", default=0.1, min=0.0, max=0.999,
                                       description="Remove the vertices below this quantile of the sampling density, "
                                                   "where the surface was closed without points (0: watertight)")
    scale: bpy.props.FloatProperty(name="Scale", default=1.0, min=1e-6, description="Scale of results without poses")
    replace_selected: bpy.props.BoolProperty(name="Replace selected", description="Replace the selected reconstruction")
    refine_cameras: bpy.props.BoolProperty(
        name="Refine cameras", default=False,
        description="After the model, solve the cameras and one shared lens by bundle adjustment of feature tracks "
                    "(slower; needs 2 or more frames of one size; given poses and lenses stay fixed). A Movie Clip "
                    "source gets the solved focal length, optical centre and distortion")
    solve_lens: bpy.props.EnumProperty(
        name="Lens model", default="RADIAL",
        description="The lens the camera solve fits (COLMAP's camera models)",
        items=[("RADIAL", "Radial", "Focal length, optical centre, k1 and k2: most photographic lenses"),
               ("SIMPLE_RADIAL", "Simple radial", "Focal length, optical centre and k1: short or low-texture shots"),
               ("OPENCV", "OpenCV", "Separate x and y focal lengths, k1, k2 and tangential p1, p2: anamorphic "
                                    "or decentred lenses"),
               ("SIMPLE_PINHOLE", "Pinhole", "Focal length and optical centre, no distortion")])
    solve_window: bpy.props.IntProperty(name="Match window", default=5, min=1, max=64,
                                        description="The camera solve matches each frame with the next N frames")
    solve_motion: bpy.props.EnumProperty(
        name="Camera motion", default="AUTO",
        description="How the camera moved, for the camera solve",
        items=[("AUTO", "Detect", "Solve a nodal shot as one where a fit about one optical centre explains the "
                                  "tracks as well as a free camera does"),
               ("NODAL", "Nodal (tripod)", "The camera only turned about one point (a tripod pan or tilt): solve "
                                           "rotations and lens about one optical centre (not with camera priors' poses)"),
               ("FREE", "Free", "The camera moved: solve positions too")])

    status: bpy.props.StringProperty(name="Status", default="")
    progress: bpy.props.FloatProperty(name="Progress", subtype="FACTOR", min=0, max=1)
    result: bpy.props.PointerProperty(name="Result", type=bpy.types.Object,
                                      description="The root of the reconstruction the last Reconstruct imported")


CLASSES = (WorldMirrorSettings,)
