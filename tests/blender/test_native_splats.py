"""Native Gaussian splats (Blender 5.3+, compat.NATIVE_GAUSSIAN_SPLATS): our point clouds match what
Blender's own PLY import makes of the same file, the "WorldMirror Splats" modifier's live
controls, export through transforms, and a tiny Cycles render. Collected only where Blender has
native splats (conftest.py; the report header says so); the instanced path and the choice between
the two are tested in test_geometry_build.py on every version."""

import bpy
import numpy as np
from mathutils import Matrix, Quaternion

from test_geometry_build import gaussian_arrays, pixel_at, random_gaussians, read, render, srgb_to_linear_reference
from wm_core.exporters import read_gaussians_ply, write_gaussians_ply
from wm_core.geometry import SH_C0
from worldmirror_blender.build import nodes
from worldmirror_blender.build.gaussians import create_gaussians, export_gaussian_ply, import_gaussian_ply

ULP = 2.4e-7  # float32 rounding: two units in the last place, relative


def attributes(cloud):
    """{name: (data type, domain)} of a point cloud's attributes."""
    return {a.name: (a.data_type, a.domain) for a in cloud.attributes}


def values(cloud, name):
    """A point attribute of a native splat point cloud, [N, width] float32."""
    attr = cloud.attributes[name]
    width = {"FLOAT_VECTOR": 3, "FLOAT4": 4, "QUATERNION": 4}[attr.data_type]
    return read(cloud, name, width, "value" if attr.data_type == "QUATERNION" else "vector")


def rna_settings(block):
    """The RNA property values of an object or its data that an importer could set (not names,
    users, modifiers, custom properties)."""
    skip = {"rna_type", "name", "name_full", "session_uid", "original", "users", "data", "modifiers"}
    out = {}
    for prop in block.bl_rna.properties:
        if prop.identifier in skip or prop.type == "POINTER":
            continue
        value = getattr(block, prop.identifier)
        out[prop.identifier] = len(value) if prop.type == "COLLECTION" else (
            tuple(np.ravel(value)) if getattr(prop, "is_array", False) else value)
    return out


def blender_import(path):
    bpy.ops.wm.ply_import(filepath=str(path))
    return bpy.context.view_layer.objects.active


def test_matches_blenders_own_ply_import(empty_scene, tmp_path):
    rng = np.random.default_rng(0)
    n = 5000
    means, scales, quats, opacities, sh_dc = random_gaussians(n, rng)
    scales[:10] = [1e-4, 0.5, 3.0]  # log scales far from 0
    opacities[:4] = [0.0, 1e-4, 0.9999, 1.0]  # the logit's clip at both ends
    write_gaussians_ply(tmp_path / "splats.ply", means, scales, quats, opacities, sh_dc)
    theirs = blender_import(tmp_path / "splats.ply")
    ours = import_gaussian_ply(tmp_path / "splats.ply", empty_scene.collection)
    assert (theirs.type, theirs.data.type) == (ours.type, ours.data.type) == ("POINTCLOUD", "GAUSSIAN_SPLAT")
    assert attributes(ours.data) == attributes(theirs.data) == {
        "position": ("FLOAT_VECTOR", "POINT"), "radiance:base": ("FLOAT4", "POINT"),
        "scale": ("FLOAT_VECTOR", "POINT"), "rotation": ("QUATERNION", "POINT")}
    differences = {}
    for name in attributes(theirs.data):
        a, b = values(theirs.data, name), values(ours.data, name)
        differences[name] = float(np.abs(a - b).max())
        np.testing.assert_allclose(b, a, rtol=ULP, atol=1e-37, err_msg=name)
    print("max |ours - Blender's| per attribute:", differences)
    assert differences["position"] == 0.0
    # The conventions: f_dc and the opacity in [0, 1] in radiance:base, linear scales, unit w-x-y-z.
    g = read_gaussians_ply(tmp_path / "splats.ply")
    np.testing.assert_allclose(values(theirs.data, "radiance:base"), np.column_stack([g["sh_dc"], g["opacities"]]),
                               rtol=ULP, atol=1e-37)
    np.testing.assert_allclose(values(theirs.data, "scale"), scales, rtol=1e-6)
    np.testing.assert_allclose(values(theirs.data, "rotation"), quats / np.linalg.norm(quats, axis=1, keepdims=True),
                               atol=1e-6)
    # The same data and object settings (no material either); ours adds its modifier and tag only.
    assert rna_settings(ours.data) == rna_settings(theirs.data) and len(ours.data.materials) == 0
    assert rna_settings(ours) == rna_settings(theirs)
    assert (len(theirs.modifiers), len(ours.modifiers), ours["wm_role"]) == (0, 1, "gaussians")


def test_splats_from_arrays(empty_scene):
    rng = np.random.default_rng(1)
    means, scales, quats, opacities, sh_dc = random_gaussians(300, rng)
    opacities[:2] = [-0.5, 1.5]  # clipped to [0, 1]
    obj = create_gaussians("Splats", means, scales, 3.0 * quats, opacities, sh_dc[:, None, :], empty_scene.collection)
    assert (obj.type, obj.data.type, obj["wm_role"], len(obj.data.points)) == ("POINTCLOUD", "GAUSSIAN_SPLAT",
                                                                                "gaussians", 300)
    m, s, q, o, sh = gaussian_arrays(obj)
    np.testing.assert_allclose(m, means, rtol=1e-6)
    np.testing.assert_allclose(s, scales, rtol=1e-6)
    np.testing.assert_allclose(q, quats / np.linalg.norm(quats, axis=1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(o, np.clip(opacities, 0, 1), atol=1e-7)
    np.testing.assert_allclose(sh, sh_dc, rtol=1e-6)
    md = obj.modifiers[0]
    assert md.node_group.name == nodes.SPLATS_GROUP == "WorldMirror Splats v1"
    assert [nodes.get_modifier_input(md, k) for k in ("Opacity Threshold", "Scale Factor", "Viewport Density")] == [
        0.0, 1.0, 1.0]
    empty = create_gaussians("None", np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0),
                             np.zeros((0, 3)), empty_scene.collection)
    assert len(empty.data.points) == 0 and empty.data.type == "GAUSSIAN_SPLAT"


def evaluated(obj):
    """obj's evaluated point cloud (viewport depsgraph) and its GeometrySet, which must stay referenced."""
    geometry = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).evaluated_geometry()
    return geometry.pointcloud, geometry


def test_modifier_controls_keep_native_splats(empty_scene):
    rng = np.random.default_rng(2)
    means, scales, quats, opacities, sh_dc = random_gaussians(4000, rng)
    obj = create_gaussians("Splats", means, scales, quats, opacities, sh_dc, empty_scene.collection)
    md = obj.modifiers[0]
    cloud, keep = evaluated(obj)  # the defaults change nothing
    assert cloud.type == "GAUSSIAN_SPLAT" and attributes(cloud) == attributes(obj.data)
    for name in ("position", "radiance:base", "scale", "rotation"):
        np.testing.assert_array_equal(values(cloud, name), values(obj.data, name))
    for threshold in (0.25, 0.5, 0.9):
        nodes.set_modifier_input(md, "Opacity Threshold", threshold)
        cloud, keep = evaluated(obj)
        assert cloud.type == "GAUSSIAN_SPLAT" and len(cloud.points) == int((opacities >= threshold).sum())
    nodes.set_modifier_input(md, "Opacity Threshold", 0)
    nodes.set_modifier_input(md, "Scale Factor", 3)
    cloud, keep = evaluated(obj)
    np.testing.assert_allclose(read(cloud, "scale", 3, "vector"), 3 * read(obj.data, "scale", 3, "vector"), rtol=1e-6)
    np.testing.assert_array_equal(read(obj.data, "scale", 3, "vector"), scales.astype(np.float32))  # data unchanged
    nodes.set_modifier_input(md, "Viewport Density", 0.25)
    cloud, keep = evaluated(obj)
    assert cloud.type == "GAUSSIAN_SPLAT" and abs(len(cloud.points) - 1000) < 120  # viewport only


def test_native_splats_survive_save_and_reopen(empty_scene, tmp_path):
    obj = create_gaussians("Splats", *random_gaussians(50, np.random.default_rng(4)), empty_scene.collection)
    nodes.set_modifier_input(obj.modifiers[0], "Scale Factor", 1.5)
    before = {name: values(obj.data, name) for name in attributes(obj.data)}
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "splats.blend"))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "splats.blend"))
    obj = bpy.data.objects["Splats"]
    assert (obj.data.type, obj["wm_role"]) == ("GAUSSIAN_SPLAT", "gaussians")
    for name, value in before.items():
        np.testing.assert_array_equal(values(obj.data, name), value)
    assert nodes.get_modifier_input(obj.modifiers[0], "Scale Factor") == 1.5


def test_export_native_splats_through_transforms(empty_scene, tmp_path):
    """Blender's own import of our export equals the splats moved by the object's world matrix."""
    rng = np.random.default_rng(3)
    means, scales, quats, opacities, sh_dc = random_gaussians(200, rng)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    obj = create_gaussians("Splats", means, scales, quats, opacities, sh_dc, empty_scene.collection)
    root = bpy.data.objects.new("Root", None)
    empty_scene.collection.objects.link(root)
    obj.parent = root
    root.matrix_world = Matrix.Translation((1, 2, 3)) @ Matrix.Rotation(-np.pi / 2, 4, "X") @ Matrix.Scale(2.0, 4)
    bpy.context.view_layer.update()
    export_gaussian_ply(obj, tmp_path / "world.ply")
    back = blender_import(tmp_path / "world.ply")
    m = np.array(obj.matrix_world)
    np.testing.assert_allclose(values(back.data, "position"), means @ m[:3, :3].T + m[:3, 3], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(values(back.data, "scale"), 2 * scales, rtol=1e-5)
    turn = np.array(Matrix.Rotation(-np.pi / 2, 3, "X"))
    rotations = [np.array([Quaternion(q).to_matrix() for q in qs]) for qs in (quats, values(back.data, "rotation"))]
    np.testing.assert_allclose(rotations[1], turn @ rotations[0], atol=1e-5)
    np.testing.assert_allclose(values(back.data, "radiance:base"), np.column_stack([sh_dc, opacities]),
                               rtol=1e-5, atol=1e-6)
    # Blender's own import exports back unchanged (identity matrix).
    export_gaussian_ply(back, tmp_path / "again.ply")
    a, b = read_gaussians_ply(tmp_path / "world.ply"), read_gaussians_ply(tmp_path / "again.ply")
    for key in a:
        np.testing.assert_allclose(b[key], a[key], rtol=1e-5, atol=1e-6, err_msg=key)


def test_render_native_splats_colour_and_opacity(empty_scene, tmp_path):
    """Flat splats (thinnest along z, facing the camera): an opaque orange one and a white one of
    opacity 0.1. Cycles shades the splats' own radiance (no material) and keeps a ray with
    probability opacity * exp(-d^2 / 2 sigma^2); the modifier's output is what it draws."""
    srgb = np.array([[1.0, 0.5, 0.0], [1.0, 1.0, 1.0]])
    centres = np.array([[-1.1875, -0.0625, 0.0], [1.1875, -0.0625, 0.0]])  # pixel centres
    obj = create_gaussians("Two", centres, [[0.5, 0.5, 0.05]] * 2, [[1, 0, 0, 0]] * 2, [1.0, 0.1],
                           (srgb - 0.5) / SH_C0, empty_scene.collection)
    md = obj.modifiers[0]
    nodes.set_modifier_input(md, "Viewport Density", 0.0)  # renders ignore it
    linear = srgb_to_linear_reference(srgb)

    def block(frame, x, y):
        """Mean premultiplied RGBA of the 3 x 3 pixels around world (x, y)."""
        r, c = int(12 - 8 * y), int(16 + 8 * x)
        return frame[r - 1:r + 2, c - 1:c + 2].reshape(-1, 4).mean(0)

    def falloff(x, y, centre, sigma):
        """exp(-d^2 / 2 sigma^2) from a splat at ``centre``, averaged over block()'s pixel centres."""
        r, c = int(12 - 8 * y), int(16 + 8 * x)
        d2 = [((cc + 0.5 - 16) / 8 - centre[0]) ** 2 + ((12 - rr - 0.5) / 8 - centre[1]) ** 2
              for rr in (r - 1, r, r + 1) for cc in (c - 1, c, c + 1)]
        return float(np.mean(np.exp(-0.5 * np.array(d2) / sigma ** 2)))

    (x0, y0), (x1, _) = centres[0, :2], centres[1, :2]
    frame = render(empty_scene, tmp_path, samples=256)
    f = falloff(x0, y0, centres[0], 0.5)
    np.testing.assert_allclose(block(frame, x0, y0), [*(f * linear[0]), f], atol=0.02)
    np.testing.assert_allclose(block(frame, x1, y0), [*(0.1 * f * linear[1]), 0.1 * f], atol=0.02)
    edge = block(frame, x0 + 1.0, y0)  # about 2 sigma out
    np.testing.assert_allclose(edge[3], falloff(x0 + 1.0, y0, centres[0], 0.5), atol=0.03)
    np.testing.assert_allclose(pixel_at(frame, 0, 1.4), [0, 0, 0, 0], atol=0.01)  # background
    nodes.set_modifier_input(md, "Opacity Threshold", 0.5)  # hides the faint splat
    nodes.set_modifier_input(md, "Scale Factor", 2.0)  # sigma 1 instead of 0.5
    (tmp_path / "b").mkdir()
    frame = render(empty_scene, tmp_path / "b", samples=256)
    for x, atol in ((x0 + 1.0, 0.03), (x1, 0.01)):  # about 1 sigma out; where the faint one was, only orange
        f = falloff(x, y0, centres[0], 1.0)
        np.testing.assert_allclose(block(frame, x, y0), [*(f * linear[0]), f], atol=atol)
