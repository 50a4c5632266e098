"""Render the example input views: a procedurally textured scene seen from 6 cameras on an arc.

Run:  tools/blender -b --python tools/render_examples.py -- --out examples/images

Writes view_00.png ... view_05.png (518x392, 8-bit RGB; Cycles on CPU, 16 samples, fixed seed,
OpenImageDenoise when built in) into --out, and the true cameras to --cameras (default:
cameras.json next to --out):
{"schema": 1, "frame": "blender_world_opencv", "views": [{"name", "width", "height", "K", "c2w"}]}
where c2w is camera-to-world in OpenCV camera axes (x right, y down, z forward) and K is in
pixels with pixel i spanning [i, i+1] (cx = W/2 without lens shift).
"""

import argparse
import json
import math
import sys
from pathlib import Path

import _cycles
import bpy
from mathutils import Matrix, Vector

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root, for the add-on
from worldmirror_blender.camera_math import K_from_camera_settings  # noqa: E402

WIDTH, HEIGHT = 518, 392
VIEW_COUNT = 6
SAMPLES = 16
TARGET = Vector((0.0, 0.0, 0.6))
CV_FROM_BLENDER_CAMERA = Matrix.Diagonal((1.0, -1.0, -1.0, 1.0))


def socket(sockets, identifier):
    """Return the node socket with this identifier (names are not unique, identifiers are)."""
    return next(s for s in sockets if s.identifier == identifier)


def textured_material(name, texture_type, output, colors, scale, coordinates="Generated",
                      **settings):
    """A Principled material whose colour is a two-colour ramp over a procedural texture
    (read at the given texture coordinates), multiplied by fine noise for detail."""
    material = bpy.data.materials.new(name)
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.6

    texture = nodes.new(texture_type)
    texture.inputs["Scale"].default_value = scale
    links.new(nodes.new("ShaderNodeTexCoord").outputs[coordinates], texture.inputs["Vector"])
    for key, value in settings.items():
        texture.inputs[key].default_value = value
    ramp = nodes.new("ShaderNodeValToRGB")
    for element, color in zip(ramp.color_ramp.elements, colors):
        element.color = (*color, 1.0)
    links.new(socket(texture.outputs, output), ramp.inputs["Fac"])

    detail = nodes.new("ShaderNodeTexNoise")
    detail.inputs["Scale"].default_value = 6.0 * scale
    detail.inputs["Detail"].default_value = 8.0
    mix = nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.blend_type = "MULTIPLY"
    socket(mix.inputs, "Factor_Float").default_value = 0.5
    links.new(ramp.outputs["Color"], socket(mix.inputs, "A_Color"))
    links.new(socket(detail.outputs, "Color"), socket(mix.inputs, "B_Color"))
    links.new(socket(mix.outputs, "Result_Color"), bsdf.inputs["Base Color"])
    return material


def add_object(add_operator, material, location, smooth=False, **kwargs):
    """Add a mesh primitive with a material, optionally smooth shaded."""
    add_operator(location=location, **kwargs)
    bpy.context.active_object.data.materials.append(material)
    if smooth:
        bpy.ops.object.shade_smooth()


def build_scene():
    """Create the objects, ground, lights and world of an otherwise empty scene."""
    bpy.ops.wm.read_homefile(use_empty=True)
    mesh = bpy.ops.mesh
    ground = textured_material("Ground", "ShaderNodeTexChecker", "Fac",
                               [(0.45, 0.35, 0.25), (0.8, 0.75, 0.65)], 70.0)
    add_object(mesh.primitive_plane_add, ground, (0, 0, 0), size=50.0)
    bricks = textured_material("Bricks", "ShaderNodeTexBrick", "Fac",
                               [(0.7, 0.15, 0.1), (0.9, 0.85, 0.75)], 3.0, "UV")
    add_object(mesh.primitive_cube_add, bricks, (-1.2, 0.4, 0.6), size=1.2)
    spots = textured_material("Spots", "ShaderNodeTexVoronoi", "Distance",
                              [(0.05, 0.2, 0.7), (0.6, 0.85, 0.95)], 8.0)
    add_object(mesh.primitive_uv_sphere_add, spots, (0.9, 0.9, 0.7), smooth=True, radius=0.7)
    waves = textured_material("Waves", "ShaderNodeTexWave", "Fac",
                              [(0.1, 0.45, 0.1), (0.9, 0.8, 0.15)], 6.0, "UV", Distortion=4.0)
    add_object(mesh.primitive_cylinder_add, waves, (0.6, -1.0, 0.75), radius=0.45, depth=1.5)
    magic = textured_material("Magic", "ShaderNodeTexMagic", "Fac",
                              [(0.35, 0.05, 0.45), (0.95, 0.6, 0.8)], 5.0)
    add_object(mesh.primitive_cone_add, magic, (-0.6, -1.3, 0.5), radius1=0.6, depth=1.0)
    clouds = textured_material("Clouds", "ShaderNodeTexNoise", "Fac",
                               [(0.9, 0.4, 0.05), (0.2, 0.1, 0.05)], 5.0, Detail=6.0)
    add_object(mesh.primitive_monkey_add, clouds, (-0.2, 1.7, 0.55), smooth=True, size=1.0)

    bpy.ops.object.light_add(type="SUN", rotation=(math.radians(40), 0, math.radians(30)))
    bpy.context.active_object.data.energy = 2.5
    bpy.ops.object.light_add(type="AREA", location=(3.0, -4.0, 5.0))
    area = bpy.context.active_object
    area.data.energy = 300.0
    area.data.size = 4.0
    area.rotation_euler = (TARGET - area.location).to_track_quat("-Z", "Y").to_euler()

    world = bpy.data.worlds.new("Sky")
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.6, 0.7, 0.85, 1.0)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.6
    bpy.context.scene.world = world


def add_cameras():
    """Add VIEW_COUNT cameras on a 100 degree arc, all looking at TARGET."""
    cameras = []
    for index in range(VIEW_COUNT):
        azimuth = math.radians(-50.0 + 100.0 * index / (VIEW_COUNT - 1))
        location = Vector((6.0 * math.sin(azimuth), -6.0 * math.cos(azimuth), 5.5))
        bpy.ops.object.camera_add(location=location)
        camera = bpy.context.active_object
        camera.name = f"view_{index:02d}"
        camera.data.lens = 30.0
        camera.rotation_euler = (TARGET - location).to_track_quat("-Z", "Y").to_euler()
        cameras.append(camera)
    bpy.context.view_layer.update()
    return cameras


def configure_render(scene):
    """Cycles on CPU, few samples, fixed seed, 8-bit RGB PNG at WIDTH x HEIGHT."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = SAMPLES
    scene.cycles.seed = 0
    scene.cycles.use_animated_seed = False
    scene.cycles.use_denoising = _cycles.with_openimagedenoise
    scene.render.resolution_x, scene.render.resolution_y = WIDTH, HEIGHT
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    settings = scene.render.image_settings
    settings.file_format = "PNG"
    settings.color_mode = "RGB"
    settings.color_depth = "8"
    settings.compression = 100


def intrinsics(camera, render):
    """K (nested lists, pixels; pixel i spans [i, i+1]) of a Blender perspective camera."""
    return K_from_camera_settings(
        camera.lens, camera.sensor_width, camera.sensor_height, camera.sensor_fit,
        camera.shift_x, camera.shift_y, render.resolution_x * render.resolution_percentage // 100,
        render.resolution_y * render.resolution_percentage // 100, render.pixel_aspect_x,
        render.pixel_aspect_y).tolist()


def camera_to_world_opencv(camera_object):
    """Camera-to-world matrix with OpenCV camera axes, as nested lists."""
    return [list(row) for row in camera_object.matrix_world @ CV_FROM_BLENDER_CAMERA]


def render_views(cameras, out_dir):
    """Render every camera to out_dir/<camera name>.png and return the cameras.json views."""
    scene = bpy.context.scene
    views = []
    for camera in cameras:
        name = f"{camera.name}.png"
        scene.camera = camera
        scene.render.filepath = str(out_dir / name)
        bpy.ops.render.render(write_still=True)
        views.append({
            "name": name,
            "width": WIDTH,
            "height": HEIGHT,
            "K": intrinsics(camera.data, scene.render),
            "c2w": camera_to_world_opencv(camera),
        })
    return views


def main(argv):
    """Build the scene, render the views and write cameras.json."""
    parser = argparse.ArgumentParser(prog="render_examples.py", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for the PNG views")
    parser.add_argument("--cameras", type=Path, help="cameras.json path (default: next to --out)")
    args = parser.parse_args(argv)
    out_dir = args.out.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    cameras_path = args.cameras or out_dir.parent / "cameras.json"

    build_scene()
    cameras = add_cameras()
    configure_render(bpy.context.scene)
    views = render_views(cameras, out_dir)
    view_lines = ",\n".join("  " + json.dumps(view) for view in views)
    cameras_path.write_text('{"schema": 1, "frame": "blender_world_opencv", "views": [\n'
                            f"{view_lines}\n]}}\n")
    total = sum((out_dir / view["name"]).stat().st_size for view in views)
    print(f"wrote {len(views)} views ({total / 1e6:.2f} MB) to {out_dir} and {cameras_path}")


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else [])
