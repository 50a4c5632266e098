"""Procedural multi-view dataset generator: random textured scenes rendered with Cycles (CPU),
with exact z-depth, camera-frame normals and cameras per view.

Run:  tools/blender -b --python-exit-code 1 --python tools/synth.py -- --out DATA_DIR
          --scenes N --views V --seed S [--split train|test] [--width 256 --height 192 --samples 4]
          [--trajectory orbit|walk|handheld|forward|nodal] [--k1 K1 --k2 K2] [--denoise] [--detail]
          [--known-surface sphere|box]

Seed spaces: scene k (0 <= k < 1000) of a run with --seed S (0 <= S < 10**6) is built from the
integer seed S*1000 + k for --split train and TEST_SEED_OFFSET + S*1000 + k (TEST_SEED_OFFSET =
10**9) for --split test, so the held-out split never shares a scene with training data. One
numpy Generator per scene seed decides everything (scene, lights, lens, trajectory), and the
scene seed is also Cycles' sampling seed: the same seed gives the same files. A scene's trajectory
kind is drawn from TRAJECTORIES unless --trajectory forces one of SHOT_KINDS (which adds "nodal",
a pan and tilt about a fixed camera centre); neither option changes what other seeds produce.

Known surfaces (--known-surface sphere|box): instead of a room or an open scene, ONE textured
primitive of recorded place and size on sky (no ground: every surface pixel is the shape, so
the views' surface can be scored against the analytic shape), lit by a sun and the sky, seen
by a ring of cameras looking at its centre (``known_surface_ring``: even azimuths from a random
start, elevations alternating above and below it, each at the distance where the silhouette spans
KNOWN_FILL of the half width or height, so every view holds the whole shape, large). Centre,
size, rotation, material, lights, lens and ring are drawn from the scene seed's Generator in this
mode's own order (a seed's known surface shares nothing with its room or open scene, and runs
without the option are unchanged); --trajectory does not apply, --k1 --k2, --detail and
--denoise do. The sky check of the other scenes (a view must be at least half surface) becomes:
the shape covers at least KNOWN_MIN_COVERAGE of every view and touches no border pixel (sky
around it is the point: a ground would be surface that is not the shape). Shapes, in world
coordinates (Blender's world, which is the world of the OpenCV c2w poses: cv_from_blender changes
the camera axes only), recorded as Blender holds them (float32 matrices and vertices read back):
  box     exact (flat faces): {"shape": "box", "centre": [3], "half_extents": [3], "rotation":
          [3][3] world-from-box rows, "mesh_error": 0.0}; a world point p is inside where
          |rotation^T (p - centre)| <= half_extents on every axis
  sphere  an ico sphere of KNOWN_SPHERE_SUBDIVISIONS (81 920 triangles, vertices on the sphere),
          smooth shaded: {"shape": "sphere", "centre": [3], "radius", "mesh_error"}, mesh_error
          the rendered mesh's largest distance from the sphere, measured on the mesh (its faces
          sag inwards by about 7e-5 of the radius; its vertex normals are within 0.04 degrees of
          the radial direction, so the smooth shading is the sphere's up to the Normal pass's own
          averaging over the pixel filter)

Layout, under DATA_DIR/<split>/:
  index.json                     {"split", "seed", "width", "height", "views", "scenes": [...]}
  <scene_id>/scene.json          seed, kind (room|open|known_surface), trajectory (ring for a
                                 known surface), size, view count, lens, distortion {"model":
                                 "RADIAL", "k1", "k2"}, samples, denoised, detail; known_surface
                                 (the shape's record above) with --known-surface only
  <scene_id>/{i:06d}_rgb.png     8-bit sRGB ("Standard" view transform, no tone curve)
  <scene_id>/{i:06d}_depth.npy   float32 [H,W] z-depth along the optical axis (metres), 0 = sky
  <scene_id>/{i:06d}_normal.npy  float32 [H,W,3] unit normals, camera frame, OpenCV axes (x
                                 right, y down, z forward); zeros where invalid (sky, and pixels
                                 whose antialiased normal mixes surfaces, |mean| < 0.99)
  <scene_id>/{i:06d}_cam.npz     intrinsics (3x3 K, pixels, pixel (i,j) covers [i,i+1]x[j,j+1]),
                                 pose (4x4 camera-to-world, OpenCV axes) and distortion ([k1, k2])

Depth is Cycles' Depth pass, which is the distance to the camera plane (checked against a plane
at a known distance) taken from the first sample, which lies at the pixel centre (not averaged).
The Normal pass is world space and averaged over the pixel filter like colour.

Lens distortion (--k1, --k2; 0 = pinhole): COLMAP's RADIAL model, OpenCV's k1, k2. A camera-frame
point (X, Y, Z) has normalised coordinates (x, y) = (X/Z, Y/Z); it appears at
(x, y) * (1 + k1 r^2 + k2 r^4), r^2 = x^2 + y^2, and its pixel is K @ (that, 1), in the pixel
convention of wm_core/geometry.py and COLMAP (pixel (i, j) covers [i, i+1] x [j, j+1], its centre
is (i + 0.5, j + 0.5); OpenCV's pixel centres are integers: subtract 0.5 from cx, cy for it).
A distorted view is rendered undistorted with overscan (a margin added on every side, the same
focal in pixels, the principal point moved by the margin) so that every output pixel centre,
undistorted (``wm_core.geometry.undistort_radial``), lands inside the render; the render is resampled
there: colour bilinearly (in 8-bit sRGB values), depth and normals from the render pixel holding
that point (nearest), so each is one surface's value, seen at most half a pixel from the output
pixel's ray.
"""

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np
from mathutils import Euler, Matrix, Vector

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root, for the add-on
from worldmirror_blender.camera_math import K_from_camera_settings, cv_from_blender  # noqa: E402
from wm_core.geometry import undistort_radial  # noqa: E402  (numpy only)

TEST_SEED_OFFSET = 10**9
SCENES_PER_SEED = 1000
TEXTURES = ("Noise", "Voronoi", "Checker", "Wave", "Brick", "Magic")
SHAPES = ("cube", "sphere", "cylinder", "cone", "torus", "monkey")
TRAJECTORIES = ("orbit", "walk", "handheld", "forward")  # random draws: fixed, or seeds change
SHOT_KINDS = TRAJECTORIES + ("nodal",)  # the kinds --trajectory accepts
# --detail: every material's colour times a fine noise (DETAIL_SCALE per metre, stretched to full
# contrast between DETAIL_RANGE and taking DETAIL_DEPTH of the brightness), the surface grain of real
# plates that feature tracking lives on; no random draw, so a seed's scene and cameras are the same
# with or without it.
DETAIL_SCALE, DETAIL_RANGE, DETAIL_DEPTH = 25.0, (0.35, 0.65), 0.5
detail_texture = False
SKY_DEPTH = 1e9  # Cycles writes 1e10 where a ray hits nothing
CAMERA_MARGIN = 0.3  # metres between a camera and any object's bounding box or a room wall
KNOWN_SURFACES = ("sphere", "box")  # --known-surface (module docstring)
KNOWN_SPHERE_SUBDIVISIONS = 7  # Blender's ico sphere: 20 * 4**(n - 1) triangles
KNOWN_FILL = 0.8  # the known shape's silhouette spans at most this share of a view's half width and height
KNOWN_ELEVATION = 30.0  # degrees above and below the known shape's centre, alternating view by view
KNOWN_MIN_COVERAGE = 0.1  # the least share of a known-surface view the shape must cover


def scene_seed(split, seed, index):
    """The integer seed of scene `index` of a run (see the module docstring)."""
    return (0 if split == "train" else TEST_SEED_OFFSET) + seed * SCENES_PER_SEED + index


def random_color(rng, low=0.05, high=0.85):
    """A random linear RGBA colour."""
    return (*rng.uniform(low, high, 3), 1.0)


def textured_material(rng, name, scale=1.0):
    """A Principled material coloured by a random procedural texture in object coordinates
    (`scale` is the pattern frequency per metre) mapped through a two-colour ramp (times the fine
    noise of ``detail_texture``)."""
    material = bpy.data.materials.new(name)
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = rng.uniform(0.3, 0.9)
    kind = TEXTURES[rng.integers(len(TEXTURES))]
    texture = nodes.new(f"ShaderNodeTex{kind}")
    texture.inputs["Scale"].default_value = scale * rng.uniform(0.5, 3.0)
    if kind in ("Noise", "Wave"):
        texture.inputs["Distortion"].default_value = rng.uniform(0.0, 4.0)
    links.new(nodes.new("ShaderNodeTexCoord").outputs["Object"], texture.inputs["Vector"])
    ramp = nodes.new("ShaderNodeValToRGB")
    for element in ramp.color_ramp.elements:
        element.color = random_color(rng)
    links.new(texture.outputs["Fac" if kind != "Voronoi" else "Distance"], ramp.inputs["Fac"])
    colour = ramp.outputs["Color"]
    if detail_texture:
        grain = nodes.new("ShaderNodeTexNoise")
        grain.inputs["Scale"].default_value = DETAIL_SCALE
        grain.inputs["Detail"].default_value = 10.0
        grain.inputs["Roughness"].default_value = 0.7
        links.new(nodes["Texture Coordinate"].outputs["Object"], grain.inputs["Vector"])
        contrast = nodes.new("ShaderNodeValToRGB")
        for element, position in zip(contrast.color_ramp.elements, DETAIL_RANGE):
            element.position = position
        links.new(grain.outputs["Fac"], contrast.inputs["Fac"])
        multiply = nodes.new("ShaderNodeMix")
        multiply.data_type, multiply.blend_type = "RGBA", "MULTIPLY"
        multiply.inputs[0].default_value = DETAIL_DEPTH
        links.new(colour, multiply.inputs[6])
        links.new(contrast.outputs["Color"], multiply.inputs[7])
        colour = multiply.outputs[2]
    links.new(colour, bsdf.inputs["Base Color"])
    return material


def add_plane(rng, name, size, location, rotation=(0.0, 0.0, 0.0)):
    """A textured plane of size (x, y) metres."""
    bpy.ops.mesh.primitive_plane_add(size=1.0, location=location, rotation=rotation)
    plane = bpy.context.active_object
    plane.name = name
    plane.data.transform(Matrix.Diagonal((size[0], size[1], 1.0, 1.0)))  # metric object coords
    plane.data.materials.append(textured_material(rng, name))
    return plane


def add_shape(rng, shape, size):
    """A mesh primitive of about `size` metres, randomly stretched, smooth where curved."""
    mesh = bpy.ops.mesh
    {"cube": lambda: mesh.primitive_cube_add(size=1.0),
     "sphere": lambda: mesh.primitive_uv_sphere_add(radius=0.5, segments=32, ring_count=16),
     "cylinder": lambda: mesh.primitive_cylinder_add(radius=0.5, depth=1.0, vertices=32),
     "cone": lambda: mesh.primitive_cone_add(radius1=0.5, depth=1.0, vertices=32),
     "torus": lambda: mesh.primitive_torus_add(major_radius=0.35, minor_radius=0.15),
     "monkey": lambda: mesh.primitive_monkey_add(size=1.0)}[shape]()
    obj = bpy.context.active_object
    obj.name = shape
    obj.scale = size * rng.uniform(0.6, 1.4, 3)
    bpy.ops.object.shade_smooth_by_angle(angle=math.radians(40))
    obj.data.materials.append(textured_material(rng, shape, 2.0))
    return obj


def world_box(obj):
    """(min, max) corners of an object's world-space bounding box, numpy [3] each."""
    bpy.context.view_layer.update()
    corners = np.array([obj.matrix_world @ Vector(c) for c in obj.bound_box])
    return corners.min(0), corners.max(0)


def add_objects(rng, half_extent, largest):
    """4-12 objects of up to `largest` metres resting on the floor (z = 0) within |x|, |y| <
    half_extent, footprints disjoint; some stacked on upright cubes or cylinders."""
    objects, footprints, bases = [], [], []
    for _ in range(rng.integers(4, 13)):
        shape = SHAPES[rng.integers(len(SHAPES))]
        obj = add_shape(rng, shape, rng.uniform(0.35, largest))
        upright = rng.random() < 0.7
        tilt = (0.0, 0.0) if upright else rng.uniform(-0.5, 0.5, 2)
        obj.rotation_euler = Euler((*tilt, rng.uniform(0.0, 2 * math.pi)))
        low, high = world_box(obj)
        radius = 0.5 * np.linalg.norm(high[:2] - low[:2])
        if bases and rng.random() < 0.3:  # stack, centred, on an upright cube or cylinder
            base = bases.pop(rng.integers(len(bases)))
            base_low, base_high = world_box(base)
            xy, floor = 0.5 * (base_low[:2] + base_high[:2]), base_high[2]
        else:
            for _ in range(50):
                xy = rng.uniform(-half_extent, half_extent, 2)
                if all(np.linalg.norm(xy - c) > radius + r + 0.1 for c, r in footprints):
                    break
            else:
                bpy.data.objects.remove(obj)
                continue
            footprints.append((xy, radius))
            floor = 0.0
            if upright and shape in ("cube", "cylinder"):
                bases.append(obj)
        centre = 0.5 * (low + high)
        obj.location += Vector((*(xy - centre[:2]), floor - low[2]))
        objects.append(obj)
    return objects


def add_light(rng, kind, location, energy, target=(0.0, 0.0, 0.0)):
    """A light of a kind at a location, aimed at target, with a slightly tinted colour."""
    bpy.ops.object.light_add(type=kind, location=location)
    light = bpy.context.active_object
    light.data.energy = energy
    light.data.color = rng.uniform(0.8, 1.0, 3)
    light.rotation_euler = (Vector(target) - light.location).to_track_quat("-Z", "Y").to_euler()
    if kind == "AREA":
        light.data.size = rng.uniform(0.5, 2.5)
    return light


def set_world(rng, strength):
    """A uniform world (sky) colour."""
    world = bpy.data.worlds.new("Sky")
    background = world.node_tree.nodes["Background"]
    background.inputs["Color"].default_value = random_color(rng, 0.2, 0.9)
    background.inputs["Strength"].default_value = strength
    bpy.context.scene.world = world


def cluster(boxes):
    """Centre (mean box centre, at half the mean top height) and xy radius of (min, max) boxes."""
    centre = np.mean([0.5 * (low + high) for low, high in boxes], axis=0)
    centre[2] = 0.5 * np.mean([high[2] for _, high in boxes])
    radius = max(np.linalg.norm(0.5 * (low + high)[:2] - centre[:2])
                 + 0.5 * np.linalg.norm((high - low)[:2]) for low, high in boxes)
    return centre, radius


def build_scene(rng):
    """Build a room (a closed box seen from inside) or an open ground plane with objects and
    lights. Returns a description: kind, size (x, y, z extent), objects, their world boxes and
    centre, camera bounds and the cameras' typical distance from the centre (reach)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    if rng.random() < 0.5:
        hx, hy, height = rng.uniform(2.5, 5.0), rng.uniform(2.5, 5.0), rng.uniform(2.6, 3.6)
        add_plane(rng, "floor", (2 * hx, 2 * hy), (0, 0, 0))
        add_plane(rng, "ceiling", (2 * hx, 2 * hy), (0, 0, height), (math.pi, 0, 0))
        for sign in (-1, 1):
            add_plane(rng, "wall", (2 * hx, height), (0, sign * hy, height / 2),
                      (math.pi / 2, 0, 0))
            add_plane(rng, "wall", (height, 2 * hy), (sign * hx, 0, height / 2),
                      (0, math.pi / 2, 0))
        objects = add_objects(rng, min(hx, hy) - 1.2, 1.1)
        for _ in range(rng.integers(1, 4)):
            kind = "AREA" if rng.random() < 0.6 else "POINT"
            location = (rng.uniform(-hx, hx) * 0.7, rng.uniform(-hy, hy) * 0.7, height - 0.2)
            add_light(rng, kind, location, rng.uniform(40, 120) * hx * hy / 10)
        set_world(rng, rng.uniform(0.05, 0.3))
        bounds = np.array([[-hx, -hy, 0.0], [hx, hy, height]]) + [[CAMERA_MARGIN], [-CAMERA_MARGIN]]
        boxes = [world_box(obj) for obj in objects]
        return {"kind": "room", "size": [2 * hx, 2 * hy, height], "objects": objects,
                "boxes": boxes, "centre": cluster(boxes)[0], "bounds": bounds,
                "reach": min(hx, hy) - CAMERA_MARGIN}
    spread = rng.uniform(1.5, 3.5)
    add_plane(rng, "ground", (80.0, 80.0), (0, 0, 0))
    objects = add_objects(rng, spread, 1.5)
    sun = add_light(rng, "SUN", (0, 0, 10), rng.uniform(1.0, 2.5))
    sun.rotation_euler = Euler((rng.uniform(0.2, 1.2), 0.0, rng.uniform(0, 2 * math.pi)))
    for _ in range(rng.integers(0, 3)):
        kind = "AREA" if rng.random() < 0.5 else "POINT"
        location = (*rng.uniform(-spread - 2, spread + 2, 2), rng.uniform(2.0, 5.0))
        add_light(rng, kind, location, rng.uniform(200, 1000))
    set_world(rng, rng.uniform(0.2, 0.8))
    bounds = np.array([[-30.0, -30.0, 0.3], [30.0, 30.0, 10.0]])
    boxes = [world_box(obj) for obj in objects]
    centre, radius = cluster(boxes)
    return {"kind": "open", "size": [80.0, 80.0, 0.0], "objects": objects, "boxes": boxes,
            "centre": centre, "bounds": bounds, "reach": radius + rng.uniform(1.0, 3.0)}


def build_known_scene(rng, shape):
    """ONE textured primitive of KNOWN_SURFACES on sky, lit by a sun and the sky (module
    docstring). Returns build_scene's description (kind "known_surface", no camera bounds) with
    the shape's record under "known_surface"."""
    bpy.ops.wm.read_homefile(use_empty=True)
    centre = rng.uniform(-0.5, 0.5, 3)
    if shape == "sphere":
        radius = rng.uniform(0.5, 1.0)
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=KNOWN_SPHERE_SUBDIVISIONS, radius=radius,
                                              location=centre)
        obj = bpy.context.active_object
        bpy.ops.object.shade_smooth()
    else:
        half_extents = rng.uniform(0.3, 0.9, 3)
        bpy.ops.mesh.primitive_cube_add(size=2.0, location=centre,
                                        rotation=rng.uniform(0, 2 * math.pi, 3))
        obj = bpy.context.active_object
        obj.data.transform(Matrix.Diagonal((*half_extents, 1.0)))  # metric object coordinates
    obj.name = shape
    obj.data.materials.append(textured_material(rng, shape, 2.0))
    bpy.context.view_layer.update()
    vertices = np.empty(3 * len(obj.data.vertices), np.float32)
    obj.data.vertices.foreach_get("co", vertices)
    vertices = vertices.reshape(-1, 3).astype(np.float64)  # object coordinates, as rendered
    world = np.array(obj.matrix_world, np.float64)
    record = {"shape": shape, "centre": world[:3, 3].tolist()}
    if shape == "sphere":
        faces = np.empty(3 * len(obj.data.polygons), np.int32)
        obj.data.polygons.foreach_get("vertices", faces)
        triangles = vertices[faces.reshape(-1, 3)]
        normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
        planes = np.abs(np.einsum("ij,ij->i", normals / np.linalg.norm(normals, axis=1, keepdims=True),
                                  triangles[:, 0]))  # each face's distance from the centre
        lengths = np.linalg.norm(vertices, axis=1)
        record.update(radius=float(radius), mesh_error=float(max(radius - planes.min(),
                                                                 np.abs(lengths - radius).max())))
    else:
        record.update(half_extents=np.abs(vertices).max(0).tolist(), rotation=world[:3, :3].tolist(),
                      mesh_error=0.0)
    sun = add_light(rng, "SUN", (0, 0, 10), rng.uniform(1.5, 3.0))
    sun.rotation_euler = Euler((rng.uniform(0.2, 1.2), 0.0, rng.uniform(0, 2 * math.pi)))
    set_world(rng, rng.uniform(0.4, 0.8))  # the side the sun misses stays lit
    low, high = world_box(obj)
    return {"kind": "known_surface", "size": (high - low).tolist(), "objects": [obj],
            "centre": world[:3, 3], "known_surface": record}


def known_surface_ring(rng, scene, K, width, height, views):
    """Blender camera matrices of a ring of views around a known surface (module docstring): even
    azimuths from a random start, elevations alternating +-KNOWN_ELEVATION (jittered by up to 5
    degrees), looking at the centre, each at the nearest distance where the shape's silhouette
    spans at most KNOWN_FILL of the frame's half width and half height (tangents from the optical
    axis): for a sphere of radius r and a side of tangent t, d = r sqrt(1 + t^2) / t; for a box,
    the largest over its corners q (from the centre) of |q . side| / t + q . towards_camera."""
    record = scene["known_surface"]
    tangents = KNOWN_FILL * width / (2 * K[0, 0]), KNOWN_FILL * height / (2 * K[1, 1])
    if record["shape"] == "box":
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        corners = (signs * record["half_extents"]) @ np.array(record["rotation"]).T
    centre, start = np.array(record["centre"]), rng.uniform(0, 2 * math.pi)
    poses = []
    for index in range(views):
        azimuth = start + 2 * math.pi * index / views
        elevation = math.radians((1 if index % 2 == 0 else -1) * KNOWN_ELEVATION + rng.uniform(-5, 5))
        towards = np.array([math.cos(elevation) * math.cos(azimuth),
                            math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
        axes = np.array(look_at(centre + towards, centre).to_3x3())  # columns: right, up, backwards
        if record["shape"] == "sphere":
            distance = max(record["radius"] * math.sqrt(1 + t * t) / t for t in tangents)
        else:
            distance = max((np.abs(corners @ axes[:, axis]) / t + corners @ towards).max()
                           for axis, t in enumerate(tangents))
        poses.append(look_at(centre + distance * towards, centre))
    return poses


def look_at(position, target):
    """Blender camera matrix_world at position looking at target, image up towards +z."""
    rotation = (Vector(target) - Vector(position)).to_track_quat("-Z", "Y").to_matrix()
    return Matrix.Translation(Vector(position)) @ rotation.to_4x4()


def smooth_noise(rng, t, amplitude):
    """A smooth random signal over t in [0, 1] (two sinusoids), one column per amplitude."""
    amplitude = np.atleast_1d(amplitude)
    out = np.zeros((len(t), len(amplitude)))
    for _ in range(2):
        frequency = rng.uniform(0.5, 2.0, len(amplitude))
        phase = rng.uniform(0, 2 * math.pi, len(amplitude))
        out += 0.5 * amplitude * np.sin(2 * math.pi * frequency * t[:, None] + phase)
    return out


def sample_trajectory(rng, kind, scene, views):
    """Blender camera matrices (world) of one trajectory of a kind (SHOT_KINDS) around the scene
    centre."""
    t = np.linspace(0.0, 1.0, views)
    target = scene["centre"]
    reach, room = scene["reach"], scene["kind"] == "room"
    azimuth = rng.uniform(0, 2 * math.pi)
    height = rng.uniform(1.2, 2.2) if room else rng.uniform(1.0, 3.0)
    if kind == "orbit":
        radius = rng.uniform(0.6, 1.0) * reach
        span = min(rng.uniform(math.pi / 2, 2 * math.pi), math.radians(45) * max(views - 1, 1))
        angles = azimuth + span * (t - 0.5) * rng.choice([-1, 1])
        heights = height + smooth_noise(rng, t, 0.3)[:, 0]
        return [look_at(target + [radius * math.cos(a), radius * math.sin(a), h - target[2]],
                        target) for a, h in zip(angles, heights)]
    direction = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    side = np.array([-direction[1], direction[0], 0.0])
    if kind == "walk":  # from the edge towards the centre, looking ahead, with small yaw
        start = target - reach * direction + rng.uniform(-0.15, 0.15) * reach * side
        length = rng.uniform(0.2, 0.5) * reach
        yaw = azimuth + smooth_noise(rng, t, math.radians(8))[:, 0]
        pitch = rng.uniform(0, 15) if room else rng.uniform(12, 20)
        eye = rng.uniform(1.4, 1.8)
        poses = []
        for s, y, (sway, bob) in zip(t, yaw, smooth_noise(rng, t, [0.3, 0.05])):
            position = start + s * length * direction + sway * side
            position[2] = eye + bob
            rotation = Euler((math.radians(90 - pitch), 0.0, y - math.pi / 2)).to_matrix()
            poses.append(Matrix.Translation(Vector(position)) @ rotation.to_4x4())
        return poses
    if kind == "handheld":  # a smooth drifting path looking at the target, with rotation jitter
        anchor = target + rng.uniform(0.6, 1.0) * reach * direction
        anchor[2] = height
        drift = rng.uniform(-1, 1, 3) * [0.8, 0.8, 0.2]
        path = anchor + np.outer(t - 0.5, drift) + smooth_noise(rng, t, [0.2, 0.2, 0.1])
        jitter = smooth_noise(rng, t, [math.radians(4)] * 3)
        return [look_at(p, target) @ Euler(j).to_matrix().to_4x4() for p, j in zip(path, jitter)]
    if kind == "nodal":  # a tripod shot: constant pan and tilt rates about a fixed camera centre
        position = Vector(target + rng.uniform(0.6, 1.0) * reach * direction)
        position.z = height
        to_target = Vector(target) - position
        heading = math.atan2(to_target.y, to_target.x)
        down = math.atan2(-to_target.z, to_target.xy.length)
        pan = math.radians(rng.uniform(20, 40)) * rng.choice([-1, 1])
        tilt = math.radians(rng.uniform(2, 6)) * rng.choice([-1, 1])
        poses = []
        for s in t - 0.5:
            rotation = Euler((math.pi / 2 - down - tilt * s, 0.0, heading + pan * s - math.pi / 2))
            poses.append(Matrix.Translation(position) @ rotation.to_matrix().to_4x4())
        return poses
    start = target + rng.uniform(0.8, 1.0) * reach * direction  # forward: dolly in
    start[2] = height
    length = np.linalg.norm(target - start) * rng.uniform(0.25, 0.5)
    start_pose = look_at(start, target + rng.uniform(-0.3, 0.3, 3))
    forward = start_pose.to_3x3() @ Vector((0.0, 0.0, -1.0))
    return [Matrix.Translation(forward * (s * length)) @ start_pose for s in t]


def pixel_rays(K, width, height, c2w_cv, grid):
    """World-space unit rays through a grid x grid*(H/W) lattice of pixel centres."""
    u = np.linspace(0.5, width - 0.5, grid)
    v = np.linspace(0.5, height - 0.5, max(2, grid * height // width))
    u, v = np.meshgrid(u, v)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays = rays.reshape(-1, 3) @ c2w_cv[:3, :3].T
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def views_ok(scene_info, poses, K, width, height):
    """Whether every camera is inside the camera bounds, clear of objects, and sees at least
    60 % surfaces (not sky) and 4 % objects on a coarse grid of ray casts."""
    scene = bpy.context.scene
    depsgraph = bpy.context.evaluated_depsgraph_get()
    low, high = scene_info["bounds"]
    objects = set(obj.name for obj in scene_info["objects"])
    for pose in poses:
        position = np.array(pose.translation)
        if np.any(position < low) or np.any(position > high):
            return False
        if any(np.all(position > a - CAMERA_MARGIN) and np.all(position < b + CAMERA_MARGIN)
               for a, b in scene_info["boxes"]):
            return False
        rays = pixel_rays(K, width, height, cv_from_blender(pose), 24)
        hits = [scene.ray_cast(depsgraph, Vector(position), Vector(ray)) for ray in rays]
        if (np.mean([h[0] for h in hits]) < 0.6
                or np.mean([h[0] and h[4].name in objects for h in hits]) < 0.04):
            return False
    return True


def valid_trajectory(rng, scene_info, K, width, height, views, kind=None, tries=100):
    """(kind, poses) of the first trajectory passing views_ok in `tries` tries of the given kind
    or, with kind None, of a random kind of TRAJECTORIES, then of the others in random order."""
    for candidate in rng.permutation(TRAJECTORIES) if kind is None else [kind]:
        for _ in range(tries):
            poses = sample_trajectory(rng, candidate, scene_info, views)
            if views_ok(scene_info, poses, K, width, height):
                return str(candidate), poses
    raise RuntimeError(f"no valid trajectory in {tries} tries of each kind" if kind is None
                       else f"no valid {kind} trajectory in {tries} tries")


def distortion_sources(K, width, height, k1, k2):
    """Where each output pixel centre of a distorted width x height view of intrinsics K looks:
    the undistorted normalised coordinates (x, y), each [H, W], and the overscan margin (pixels,
    x and y, added on each side) that puts every K @ (x, y, 1) at least half a pixel inside."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    try:
        x, y = np.moveaxis(undistort_radial(np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], -1), k1, k2),
                           -1, 0)
    except ValueError as error:
        raise RuntimeError(str(error)) from error
    px, py = K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2]
    margin = [max(0, math.ceil(max(0.5 - p.min(), p.max() - (size - 0.5))))
              for p, size in ((px, width), (py, height))]
    return x, y, margin


def resample(image, x, y, bilinear):
    """image [H', W', ...] at pixel coordinates x, y (each [H, W]): interpolated between the four
    nearest pixel centres, or the value of the pixel containing the point."""
    height, width = image.shape[:2]
    if not bilinear:
        return image[np.clip(np.floor(y).astype(int), 0, height - 1),
                     np.clip(np.floor(x).astype(int), 0, width - 1)]
    x, y = x - 0.5, y - 0.5  # in units of pixel centres
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, x1 = np.clip(x0, 0, width - 1), np.clip(x0 + 1, 0, width - 1)
    y0, y1 = np.clip(y0, 0, height - 1), np.clip(y0 + 1, 0, height - 1)
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x1])
            + fy * ((1 - fx) * image[y1, x0] + fx * image[y1, x1]))


def configure_render(scene, width, height, samples, seed, exr_dir, denoise=False):
    """Cycles CPU with few bounces (nothing is transparent or glass), denoised by OpenImageDenoise
    only with ``denoise`` (a clean plate for camera tracking: training wants the raw samples),
    sRGB PNG output, and a compositor that writes the Depth and Normal passes to
    exr_dir/depth.exr and exr_dir/normal.exr (float32; the PNG is written regardless)."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = denoise
    if denoise:
        scene.cycles.denoiser = "OPENIMAGEDENOISE"
    scene.cycles.seed = seed % 2**31
    scene.cycles.use_animated_seed = False
    scene.cycles.use_light_tree = False  # a handful of lights: cheaper without
    scene.cycles.max_bounces, scene.cycles.diffuse_bounces, scene.cycles.glossy_bounces = 3, 2, 1
    scene.cycles.transmission_bounces = scene.cycles.transparent_max_bounces = 0
    scene.cycles.caustics_reflective = scene.cycles.caustics_refractive = False
    scene.cycles.sample_clamp_indirect = 3.0
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.view_settings.view_transform = "Standard"
    settings = scene.render.image_settings
    settings.file_format, settings.color_mode, settings.color_depth = "PNG", "RGB", "8"
    layer = scene.view_layers[0]
    layer.use_pass_z = layer.use_pass_normal = True

    tree = bpy.data.node_groups.new("passes", "CompositorNodeTree")
    scene.compositing_node_group = tree
    passes = tree.nodes.new("CompositorNodeRLayers")
    output = tree.nodes.new("CompositorNodeOutputFile")
    output.directory, output.file_name = str(exr_dir), ""
    output.format.media_type, output.format.file_format = "IMAGE", "OPEN_EXR"
    output.format.color_depth = "32"
    for name, kind, socket in (("depth", "FLOAT", "Depth"), ("normal", "VECTOR", "Normal")):
        output.file_output_items.new(kind, name)
        tree.links.new(passes.outputs[socket], output.inputs[name])


def read_image(path, channels):
    """The first `channels` channels of an image file as float32 [H, W, channels], top row first,
    values as stored (an EXR's floats, a PNG's bytes / 255)."""
    image = bpy.data.images.load(str(path))
    image.colorspace_settings.is_data = True
    width, height = image.size
    pixels = np.empty(width * height * image.channels, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    bpy.data.images.remove(image)
    return pixels.reshape(height, width, -1)[::-1, :, :channels]


def write_png(path, rgb):
    """Write uint8 [H, W, 3] (top row first) as an 8-bit RGB PNG."""
    height, width = rgb.shape[:2]
    image = bpy.data.images.new("rgb", width, height, alpha=False)
    rgba = np.concatenate([rgb, np.full((height, width, 1), 255, np.uint8)], -1)
    image.pixels.foreach_set((rgba[::-1] / np.float32(255)).ravel())
    image.filepath_raw, image.file_format = str(path), "PNG"
    image.save()
    bpy.data.images.remove(image)


def render_view(scene, pose, rgb_path, exr_dir):
    """Render one view: write rgb_path (PNG) and return (z-depth [H,W], camera-frame normals)."""
    scene.camera.matrix_world = pose
    scene.render.filepath = str(rgb_path)
    bpy.ops.render.render(write_still=True)
    depth = read_image(exr_dir / "depth.exr", 1)[..., 0]
    depth[depth >= SKY_DEPTH] = 0.0
    normal = read_image(exr_dir / "normal.exr", 3) @ cv_from_blender(pose)[:3, :3]  # R^T n
    length = np.linalg.norm(normal, axis=-1, keepdims=True)
    valid = (length > 0.99) & (depth[..., None] > 0)
    return depth, np.where(valid, normal / np.maximum(length, 1e-12), 0.0).astype(np.float32)


def generate_scene(seed, views, width, height, samples, out_dir, trajectory=None, k1=0.0, k2=0.0, denoise=False,
                   known_surface=None):
    """Build, check and render one scene into out_dir, with a random trajectory kind or the given
    one, distorted by k1, k2, or a known surface (KNOWN_SURFACES) on its camera ring (see the
    module docstring); return its scene.json record."""
    rng = np.random.default_rng(seed)
    info = build_scene(rng) if known_surface is None else build_known_scene(rng, known_surface)
    bpy.ops.object.camera_add()
    camera = bpy.context.active_object
    camera.data.lens = rng.uniform(18.0, 35.0)
    camera.data.clip_start = 0.05
    scene = bpy.context.scene
    scene.camera = camera
    c = camera.data
    K = K_from_camera_settings(c.lens, c.sensor_width, c.sensor_height, c.sensor_fit,
                               c.shift_x, c.shift_y, width, height)
    if known_surface is None:
        trajectory, poses = valid_trajectory(rng, info, K, width, height, views, trajectory)
    else:
        trajectory, poses = "ring", known_surface_ring(rng, info, K, width, height, views)
    render_size, distorted = (width, height), k1 != 0 or k2 != 0
    if distorted:  # overscan: the same focal in pixels over a frame grown by the margin
        x, y, margin = distortion_sources(K, width, height, k1, k2)
        render_size = (width + 2 * margin[0], height + 2 * margin[1])
        c.sensor_fit, c.sensor_width = "HORIZONTAL", c.lens * render_size[0] / K[0, 0]
        K_render = K_from_camera_settings(c.lens, c.sensor_width, c.sensor_height, c.sensor_fit,
                                          c.shift_x, c.shift_y, *render_size)
        source_x = K_render[0, 0] * x + K_render[0, 2]  # render pixel coordinates, [H, W]
        source_y = K_render[1, 1] * y + K_render[1, 2]

    out_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as exr_dir:
        exr_dir = Path(exr_dir)
        configure_render(scene, *render_size, samples, seed, exr_dir, denoise)
        for index, pose in enumerate(poses):
            stem = out_dir / f"{index:06d}"
            if distorted:
                depth, normal = render_view(scene, pose, exr_dir / "overscan.png", exr_dir)
                rgb = resample(read_image(exr_dir / "overscan.png", 3) * 255, source_x, source_y,
                               bilinear=True)
                write_png(f"{stem}_rgb.png", np.clip(np.rint(rgb), 0, 255).astype(np.uint8))
                depth, normal = (resample(image, source_x, source_y, bilinear=False)
                                 for image in (depth, normal))
            else:
                depth, normal = render_view(scene, pose, f"{stem}_rgb.png", exr_dir)
            coverage = np.mean(depth > 0)
            if known_surface is None:
                if coverage < 0.5:
                    raise RuntimeError(f"view {index} is mostly sky")
            else:  # the shape alone on sky (module docstring): whole, and not too small
                border = np.concatenate([depth[0], depth[-1], depth[:, 0], depth[:, -1]]) > 0
                if coverage < KNOWN_MIN_COVERAGE or border.any():
                    raise RuntimeError(f"view {index}: the {known_surface} covers {coverage:.0%} of the view "
                                       f"(at least {KNOWN_MIN_COVERAGE:.0%}) and "
                                       f"{'touches' if border.any() else 'clears'} the border (must clear it)")
            np.save(f"{stem}_depth.npy", depth)
            np.save(f"{stem}_normal.npy", normal)
            np.savez(f"{stem}_cam.npz", intrinsics=K, pose=cv_from_blender(pose),
                     distortion=np.array([k1, k2], dtype=np.float64))
    record = {"seed": int(seed), "kind": info["kind"], "trajectory": trajectory,
              "size": [round(float(s), 4) for s in info["size"]], "views": views,
              "width": width, "height": height, "lens": c.lens, "objects": len(info["objects"]),
              "distortion": {"model": "RADIAL", "k1": k1, "k2": k2}, "samples": samples, "denoised": denoise,
              "detail": detail_texture}
    if known_surface is not None:
        record["known_surface"] = info["known_surface"]
    (out_dir / "scene.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"{out_dir.name}: seed {seed}, {info['kind']}/{trajectory}, {views} views, "
          f"{(time.perf_counter() - start) / views:.3f} s per view (render and write)")
    return record


def main(argv):
    """Generate --scenes scenes of --views views into --out/--split."""
    parser = argparse.ArgumentParser(prog="synth.py", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="dataset root folder")
    parser.add_argument("--scenes", type=int, required=True, help=f"1..{SCENES_PER_SEED}")
    parser.add_argument("--views", type=int, required=True, help="views per scene")
    parser.add_argument("--seed", type=int, required=True, help="run seed, 0 <= S < 10**6")
    parser.add_argument("--split", default="train", choices=("train", "test"))
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=192)
    parser.add_argument("--samples", type=int, default=4, help="Cycles samples per pixel")
    parser.add_argument("--trajectory", choices=SHOT_KINDS,
                        help="the trajectory kind of every scene (default: random per scene)")
    parser.add_argument("--k1", type=float, default=0.0, help="RADIAL lens distortion k1")
    parser.add_argument("--k2", type=float, default=0.0, help="RADIAL lens distortion k2")
    parser.add_argument("--detail", action="store_true",
                        help="fine surface noise on every material (the texture real plates are tracked on)")
    parser.add_argument("--denoise", action="store_true",
                        help="denoise the colour with OpenImageDenoise (clean plates for the camera-solve benchmark)")
    parser.add_argument("--known-surface", choices=KNOWN_SURFACES,
                        help="one primitive of recorded place and size on sky, seen by a ring of cameras, "
                             "instead of a random scene (recorded in scene.json as known_surface)")
    args = parser.parse_args(argv)
    if args.known_surface and args.trajectory:
        parser.error("--known-surface has its own camera ring: --trajectory does not apply")
    global detail_texture
    detail_texture = args.detail
    if not (1 <= args.scenes <= SCENES_PER_SEED and 0 <= args.seed < 10**6 and args.views >= 1):
        parser.error(f"need 1 <= --scenes <= {SCENES_PER_SEED}, 0 <= --seed < 10**6, --views >= 1")

    split_dir = args.out / args.split
    records = []
    for index in range(args.scenes):
        seed = scene_seed(args.split, args.seed, index)
        try:
            record = generate_scene(seed, args.views, args.width, args.height, args.samples,
                                    split_dir / f"scene_{index:04d}", args.trajectory, args.k1,
                                    args.k2, args.denoise, args.known_surface)
        except RuntimeError as error:
            raise RuntimeError(f"scene_{index:04d} (seed {seed}): {error}") from error
        records.append({"id": f"scene_{index:04d}", **record})
    index = {"split": args.split, "seed": args.seed, "width": args.width, "height": args.height,
             "views": args.views, "scenes": records}
    (split_dir / "index.json").write_text(json.dumps(index, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else [])
