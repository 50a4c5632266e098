"""Point clouds, Gaussians and depth meshes built in Blender: attributes, live modifier inputs,
instances, materials, 3DGS PLY round trips and tiny Cycles renders.

The instanced-ellipsoid Gaussian tests ask for that path (``native=False``: the default before
Blender 5.3, still built on request after), so they run on every version; test_native_splats.py
covers native splats; the PLY round trips run on the default representation."""

import bpy
import numpy as np
import pytest
from mathutils import Matrix, Quaternion

from wm_core.geometry import SH_C0
from worldmirror_blender import compat
from worldmirror_blender.build import nodes
from worldmirror_blender.build.depth_meshes import create_depth_mesh
from worldmirror_blender.build.gaussians import (create_gaussians, export_gaussian_ply,
                                                 import_gaussian_ply, transform_gaussians)
from worldmirror_blender.build.points import create_point_cloud



def srgb_to_linear_reference(c):
    """The sRGB decoding formula, written independently of the add-on."""
    values = [x / 12.92 if x <= 0.04045 else ((x + 0.055) / 1.055) ** 2.4 for x in np.ravel(c)]
    return np.reshape(values, np.shape(c))


def read(mesh, name, width, key="value"):
    attr = mesh.attributes[name]
    out = np.empty(len(attr.data) * width, np.float32 if attr.data_type != "INT" else np.int32)
    attr.data.foreach_get(key, out)
    return out.reshape(len(attr.data), width) if width > 1 else out


def point_count(obj):
    """Points in obj's evaluated geometry (a viewport depsgraph, so Is Viewport is true)."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    if compat.EVALUATED_GEOMETRY:
        geometry = obj.evaluated_get(depsgraph).evaluated_geometry()  # keep it referenced
        return len(geometry.pointcloud.points) if geometry.pointcloud else 0
    return sum(len(i.object.data.points) for i in depsgraph.object_instances
               if i.is_instance and i.parent.original == obj and i.object.type == "POINTCLOUD")


def instance_matrices(obj):
    depsgraph = bpy.context.evaluated_depsgraph_get()
    return [np.array(i.matrix_world) for i in depsgraph.object_instances
            if i.is_instance and i.parent.original == obj]


def linked(socket):
    return [(link.to_node, link.to_socket.name) for link in socket.links]


def random_cloud(n, rng):
    return (rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8),
            rng.uniform(1, 5, n).astype(np.float32), rng.normal(size=(n, 3)).astype(np.float32),
            rng.integers(0, 8, n))


def gaussian_arrays(obj):
    """(means, scales, unit quats w-x-y-z, opacities, sh_dc) stored on a Gaussians object of
    either representation (gaussians.py docstring)."""
    if obj.type == "POINTCLOUD":
        radiance = read(obj.data, "radiance:base", 4, "vector")
        return (read(obj.data, "position", 3, "vector"), read(obj.data, "scale", 3, "vector"),
                read(obj.data, "rotation", 4), radiance[:, 3], radiance[:, :3])
    return (read(obj.data, "position", 3, "vector"), read(obj.data, "wm_scale", 3, "vector"),
            read(obj.data, "wm_rotation", 4), read(obj.data, "wm_opacity", 1), read(obj.data, "wm_sh_dc", 3, "vector"))


def random_gaussians(n, rng):
    quats = rng.normal(size=(n, 4))
    return (rng.normal(size=(n, 3)), rng.uniform(0.01, 0.2, (n, 3)), quats, rng.random(n),
            rng.normal(0, 1.5, (n, 3)))


# --- point clouds -----------------------------------------------------------------------------

def test_point_cloud_attributes_and_defaults(empty_scene):
    rng = np.random.default_rng(0)
    xyz, rgb, conf, normals, view = random_cloud(300, rng)
    rgb[:4] = [[0, 0, 0], [10, 11, 12], [128, 64, 255], [255, 255, 255]]  # both sides of the sRGB knee
    obj = create_point_cloud("Cloud", xyz, rgb, conf, normals, view, empty_scene.collection)
    mesh = obj.data
    assert obj.name in empty_scene.collection.objects and len(mesh.vertices) == 300 and len(mesh.edges) == 0
    kinds = {a.name: (a.domain, a.data_type) for a in mesh.attributes}
    assert kinds["wm_color"] == ("POINT", "FLOAT_COLOR")
    assert kinds["wm_confidence"] == ("POINT", "FLOAT")
    assert kinds["wm_normal"] == ("POINT", "FLOAT_VECTOR")
    assert kinds["wm_view"] == ("POINT", "INT")
    np.testing.assert_allclose(read(mesh, "position", 3, "vector"), xyz)
    colour = read(mesh, "wm_color", 4, "color")
    np.testing.assert_allclose(colour[:, :3], srgb_to_linear_reference(rgb / 255.0), atol=1e-6)
    np.testing.assert_array_equal(colour[:, 3], 1.0)
    np.testing.assert_allclose(read(mesh, "wm_confidence", 1), conf)
    np.testing.assert_allclose(read(mesh, "wm_normal", 3, "vector"), normals)
    np.testing.assert_array_equal(read(mesh, "wm_view", 1), view)

    md = obj.modifiers[0]
    assert md.type == "NODES" and md.node_group.name == nodes.POINTS_GROUP == "WorldMirror Points v1"
    assert nodes.get_modifier_input(md, "Confidence Threshold") == pytest.approx(conf.min())
    assert nodes.get_modifier_input(md, "Viewport Density") == 1.0
    assert nodes.get_modifier_input(md, "Point Radius") > 0
    assert nodes.get_modifier_input(md, "Material").name == nodes.POINT_MATERIAL
    assert point_count(obj) == 300  # the default threshold hides nothing
    with pytest.raises(KeyError, match="no input 'Radius'"):
        nodes.get_modifier_input(md, "Radius")


def test_point_cloud_rejects_bad_input(empty_scene):
    xyz, rgb, conf, normals, view = random_cloud(10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rgb_u8: expected uint8"):
        create_point_cloud("Bad", xyz, rgb / 255.0, conf, normals, view, empty_scene.collection)
    with pytest.raises(ValueError, match=r"confidence: expected shape \[10\]"):
        create_point_cloud("Bad", xyz, rgb, conf[:5], normals, view, empty_scene.collection)


def test_point_radius_follows_the_spacing(empty_scene):
    for spacing in (0.02, 0.5):
        grid = np.stack(np.meshgrid(np.arange(150), np.arange(120)), -1).reshape(-1, 2) * spacing
        xyz = np.column_stack([grid, 0.1 * grid[:, 0]]).astype(np.float32)  # a slightly tilted plane
        n = len(xyz)
        obj = create_point_cloud("Grid", xyz, np.zeros((n, 3), np.uint8), np.ones(n), np.zeros((n, 3)),
                                 np.zeros(n, int), empty_scene.collection)
        radius = nodes.get_modifier_input(obj.modifiers[0], "Point Radius")
        assert 0.4 * spacing < radius < 0.65 * spacing


def test_modifier_inputs_change_the_evaluated_points(empty_scene):
    rng = np.random.default_rng(1)
    xyz, rgb, conf, normals, view = random_cloud(4000, rng)
    obj = create_point_cloud("Cloud", xyz, rgb, conf, normals, view, empty_scene.collection)
    md = obj.modifiers[0]
    counts = []
    for threshold in (2.0, 3.0, 4.5):
        nodes.set_modifier_input(md, "Confidence Threshold", threshold)
        assert nodes.get_modifier_input(md, "Confidence Threshold") == threshold
        counts.append(point_count(obj))
        assert counts[-1] == int((conf >= threshold).sum())
    assert counts[0] > counts[1] > counts[2] > 0
    nodes.set_modifier_input(md, "Confidence Threshold", 0)  # an int is stored as the float socket wants
    assert isinstance(nodes.get_modifier_input(md, "Confidence Threshold"), float)
    assert point_count(obj) == 4000
    nodes.set_modifier_input(md, "Viewport Density", 0.25)
    assert abs(point_count(obj) - 1000) < 120  # a random quarter, in the viewport only
    nodes.set_modifier_input(md, "Viewport Density", 1.0)
    nodes.set_modifier_input(md, "Point Radius", 0.123)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    radii = [np.array([p.radius for p in i.object.data.points[:5]]) for i in depsgraph.object_instances
             if i.is_instance and i.parent.original == obj and i.object.type == "POINTCLOUD"]
    np.testing.assert_allclose(radii[0], 0.123, rtol=1e-6)


def test_groups_and_materials_are_made_once(empty_scene):
    rng = np.random.default_rng(2)
    a = create_point_cloud("A", *random_cloud(5, rng), empty_scene.collection)
    b = create_point_cloud("B", *random_cloud(5, rng), empty_scene.collection)
    g1 = create_gaussians("G1", *random_gaussians(5, rng), empty_scene.collection)
    g2 = create_gaussians("G2", *random_gaussians(5, rng), empty_scene.collection)
    assert a.modifiers[0].node_group == b.modifiers[0].node_group
    assert g1.modifiers[0].node_group == g2.modifiers[0].node_group
    if compat.NATIVE_GAUSSIAN_SPLATS:  # native splats have no material
        assert sorted(g.name for g in bpy.data.node_groups) == [nodes.POINTS_GROUP, nodes.SPLATS_GROUP]
        assert sorted(m.name for m in bpy.data.materials) == [nodes.POINT_MATERIAL]
    else:
        assert sorted(g.name for g in bpy.data.node_groups) == [nodes.GAUSSIANS_GROUP, nodes.POINTS_GROUP]
        assert sorted(m.name for m in bpy.data.materials) == [nodes.GAUSSIAN_MATERIAL, nodes.POINT_MATERIAL]
    assert [o["wm_role"] for o in (a, g1)] == ["points", "gaussians"]


def test_modifier_inputs_resolve_for_the_ui(empty_scene):
    """The live panel draws each input as layout.prop(owner, path): that path reaches the value."""
    obj = create_point_cloud("A", *random_cloud(5, np.random.default_rng(2)), empty_scene.collection)
    md = obj.modifiers[0]
    nodes.set_modifier_input(md, "Point Radius", 0.25)
    for item in md.node_group.interface.items_tree:
        if item.item_type == "SOCKET" and item.in_out == "INPUT" and item.socket_type != "NodeSocketGeometry":
            owner, path = compat.modifier_input_ui(md, item.identifier)
            assert owner.path_resolve(path) == nodes.get_modifier_input(md, item.name)
    owner, path = compat.modifier_input_ui(md, nodes._input_identifier(md.node_group, "Point Radius"))
    assert owner.path_resolve(path) == pytest.approx(0.25)


def test_point_material_reads_wm_color(empty_scene):
    tree = nodes.point_material().node_tree
    (attribute,) = [n for n in tree.nodes if n.bl_idname == "ShaderNodeAttribute"]
    assert (attribute.attribute_type, attribute.attribute_name) == ("GEOMETRY", "wm_color")
    ((emission, socket),) = linked(attribute.outputs["Color"])
    assert (emission.bl_idname, socket) == ("ShaderNodeEmission", "Color")
    assert linked(emission.outputs[0])[0][0].bl_idname == "ShaderNodeOutputMaterial"


# --- Gaussians --------------------------------------------------------------------------------

def test_gaussian_attributes(empty_scene):
    rng = np.random.default_rng(3)
    means, scales, quats, opacities, sh_dc = random_gaussians(200, rng)
    obj = create_gaussians("Splats", means, scales, 3.0 * quats, opacities, sh_dc[:, None, :], empty_scene.collection,
                           native=False)
    mesh = obj.data
    kinds = {a.name: (a.domain, a.data_type) for a in mesh.attributes}
    assert kinds["wm_scale"] == ("POINT", "FLOAT_VECTOR")
    assert kinds["wm_rotation"] == ("POINT", "QUATERNION")
    assert kinds["wm_opacity"] == ("POINT", "FLOAT")
    assert kinds["wm_color"] == ("POINT", "FLOAT_COLOR")
    assert kinds["wm_sh_dc"] == ("POINT", "FLOAT_VECTOR")
    np.testing.assert_allclose(read(mesh, "position", 3, "vector"), means, rtol=1e-6)
    np.testing.assert_allclose(read(mesh, "wm_scale", 3, "vector"), scales, rtol=1e-6)
    unit = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    np.testing.assert_allclose(read(mesh, "wm_rotation", 4), unit, atol=1e-6)
    np.testing.assert_allclose(read(mesh, "wm_opacity", 1), opacities, atol=1e-7)
    np.testing.assert_allclose(read(mesh, "wm_sh_dc", 3, "vector"), sh_dc, rtol=1e-6)
    srgb = np.clip(0.5 + SH_C0 * sh_dc, 0, 1)
    assert (srgb == 0).any() and (srgb == 1).any()  # the clip is exercised
    colour = read(mesh, "wm_color", 4, "color")
    np.testing.assert_allclose(colour[:, :3], srgb_to_linear_reference(srgb), atol=1e-6)
    np.testing.assert_array_equal(colour[:, 3], 1.0)
    md = obj.modifiers[0]
    assert md.node_group.name == nodes.GAUSSIANS_GROUP == "WorldMirror Gaussians v1"
    assert nodes.get_modifier_input(md, "Scale Factor") == 2.0
    assert nodes.get_modifier_input(md, "Opacity Threshold") == 0.0
    assert nodes.get_modifier_input(md, "Viewport Density") == 1.0
    assert nodes.get_modifier_input(md, "Material").name == nodes.GAUSSIAN_MATERIAL


def test_gaussian_instances_rotate_and_scale(empty_scene):
    rng = np.random.default_rng(4)
    means, scales, quats, opacities, sh_dc = random_gaussians(6, rng)
    means = np.arange(18, dtype=float).reshape(6, 3)  # well apart, to pair instances with inputs
    opacities = np.array([0.05, 0.2, 0.4, 0.6, 0.8, 1.0])
    obj = create_gaussians("Splats", means, scales, quats, opacities, sh_dc, empty_scene.collection, native=False)
    md = obj.modifiers[0]
    quats = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    for factor in (2.0, 3.0):
        nodes.set_modifier_input(md, "Scale Factor", factor)
        matrices = instance_matrices(obj)
        assert len(matrices) == 6
        for m in matrices:
            i = int(np.argmin(np.linalg.norm(means - m[:3, 3], axis=1)))
            np.testing.assert_allclose(m[:3, 3], means[i], atol=1e-5)
            expected = np.array(Quaternion(quats[i]).to_matrix()) @ np.diag(scales[i] * factor)
            np.testing.assert_allclose(m[:3, :3], expected, atol=1e-5)
    nodes.set_modifier_input(md, "Opacity Threshold", 0.5)
    assert len(instance_matrices(obj)) == 3
    nodes.set_modifier_input(md, "Opacity Threshold", 0.0)
    nodes.set_modifier_input(md, "Viewport Density", 0.0)
    assert len(instance_matrices(obj)) == 0  # viewport only; renders keep them (test_render_splats)


def test_gaussian_instances_carry_colour_and_opacity(empty_scene):
    """Realizing the instances (a test-only modifier) shows each instance's wm_color / wm_opacity."""
    rng = np.random.default_rng(5)
    means, scales, quats, opacities, sh_dc = random_gaussians(50, rng)
    obj = create_gaussians("Splats", means, scales, quats, opacities, sh_dc, empty_scene.collection, native=False)
    nodes.set_modifier_input(obj.modifiers[0], "Viewport Density", 1.0)
    realize = bpy.data.node_groups.new("realize", "GeometryNodeTree")
    realize.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    realize.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    group_in, node, group_out = (realize.nodes.new(t) for t in ("NodeGroupInput", "GeometryNodeRealizeInstances",
                                                                 "NodeGroupOutput"))
    realize.links.new(group_in.outputs[0], node.inputs[0])
    realize.links.new(node.outputs[0], group_out.inputs[0])
    obj.modifiers.new("realize", "NODES").node_group = realize
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    try:
        kinds = {a.name: a.data_type for a in mesh.attributes}
        assert kinds["wm_color"] == "FLOAT_COLOR" and kinds["wm_opacity"] == "FLOAT"
        per_vertex = read(mesh, "wm_opacity", 1)
        np.testing.assert_allclose(np.unique(per_vertex), np.unique(opacities.astype(np.float32)), atol=1e-7)
        colours = np.unique(read(mesh, "wm_color", 4, "color").round(6), axis=0)
        np.testing.assert_allclose(colours, np.unique(read(obj.data, "wm_color", 4, "color").round(6), axis=0))
    finally:
        evaluated.to_mesh_clear()


def test_gaussian_material_reads_instancer_attributes(empty_scene):
    material = nodes.gaussian_material()
    assert material.surface_render_method == "BLENDED"
    attributes = {n.attribute_name: n for n in material.node_tree.nodes if n.bl_idname == "ShaderNodeAttribute"}
    assert sorted(attributes) == ["wm_color", "wm_opacity"]
    assert {n.attribute_type for n in attributes.values()} == {"INSTANCER"}
    ((emission, socket),) = linked(attributes["wm_color"].outputs["Color"])
    assert (emission.bl_idname, socket) == ("ShaderNodeEmission", "Color")
    ((alpha, _),) = linked(attributes["wm_opacity"].outputs["Fac"])
    (link,) = alpha.outputs[0].links
    mix = link.to_node
    assert mix.bl_idname == "ShaderNodeMixShader" and link.to_socket == mix.inputs[0]  # the factor
    assert linked(mix.outputs[0])[0][0].bl_idname == "ShaderNodeOutputMaterial"


# --- 3DGS PLY ---------------------------------------------------------------------------------

def splat_covariances(scales, quats):
    r = np.array([np.array(Quaternion(q).to_matrix()) for q in quats])
    return r @ (np.asarray(scales)[:, :, None] ** 2 * np.transpose(r, (0, 2, 1)))


def test_ply_round_trip(empty_scene, tmp_path):
    rng = np.random.default_rng(6)
    means, scales, quats, opacities, sh_dc = random_gaussians(500, rng)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    obj = create_gaussians("Splats", means, scales, quats, opacities, sh_dc, empty_scene.collection)
    export_gaussian_ply(obj, tmp_path / "splats.ply")
    back = import_gaussian_ply(tmp_path / "splats.ply", empty_scene.collection)
    assert back.name == "splats" and back["wm_role"] == "gaussians"
    assert back.modifiers[0].node_group == obj.modifiers[0].node_group
    (m_in, s_in, q_in, o_in, sh_in), (m_out, s_out, q_out, o_out, sh_out) = gaussian_arrays(obj), gaussian_arrays(back)
    for a, b in ((m_in, m_out), (s_in, s_out), (o_in, o_out), (sh_in, sh_out)):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.sum(q_in * q_out, axis=1)), 1.0, atol=1e-6)  # q and -q are one rotation
    if obj.type == "MESH":
        np.testing.assert_allclose(read(back.data, "wm_color", 4, "color"), read(obj.data, "wm_color", 4, "color"),
                                   rtol=1e-5, atol=1e-6)


def test_ply_export_applies_the_world_matrix(empty_scene, tmp_path):
    rng = np.random.default_rng(7)
    means, scales, quats, opacities, sh_dc = random_gaussians(100, rng)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    obj = create_gaussians("Splats", means, scales, quats, opacities, sh_dc, empty_scene.collection)
    root = bpy.data.objects.new("Root", None)
    empty_scene.collection.objects.link(root)
    obj.parent = root
    turn = Matrix.Rotation(-np.pi / 2, 4, "X")  # the OpenCV -> Z-up turn, scaled by 2
    for parent, similarity in [(Matrix.Translation((1, 2, 3)) @ turn @ Matrix.Scale(2.0, 4), True),
                               (Matrix.Diagonal((1.0, 3.0, 0.5, 1.0)) @ turn, False)]:
        root.matrix_world = parent
        bpy.context.view_layer.update()
        export_gaussian_ply(obj, tmp_path / "world.ply")
        back = import_gaussian_ply(tmp_path / "world.ply", empty_scene.collection)
        m = np.array(obj.matrix_world)
        m_out, s_out, q_out, o_out, sh_out = gaussian_arrays(back)
        np.testing.assert_allclose(m_out, means @ m[:3, :3].T + m[:3, 3], rtol=1e-5, atol=1e-5)
        expected = m[:3, :3] @ splat_covariances(scales, quats) @ m[:3, :3].T
        np.testing.assert_allclose(splat_covariances(s_out, q_out), expected, rtol=1e-4, atol=1e-6)
        if similarity:  # the axes stay the same: quaternions rotated, sigmas scaled
            np.testing.assert_allclose(s_out, 2 * scales, rtol=1e-5)
        np.testing.assert_allclose(sh_out, sh_dc, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(o_out, opacities, atol=1e-6)


def test_transform_gaussians_handles_a_mirror():
    rng = np.random.default_rng(8)
    _, scales, quats, _, _ = random_gaussians(20, rng)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    _, s_out, q_out = transform_gaussians(mirror, np.zeros((20, 3)), scales, quats)
    np.testing.assert_allclose(np.linalg.norm(q_out, axis=1), 1.0)
    np.testing.assert_allclose(splat_covariances(s_out, q_out),
                               mirror[:3, :3] @ splat_covariances(scales, quats) @ mirror[:3, :3], rtol=1e-5, atol=1e-8)


# --- depth meshes -----------------------------------------------------------------------------

def depth_scene(depth):
    """World points of a camera at the origin looking down +z (OpenCV), f = 10, for ``depth``."""
    h, w = depth.shape
    rows, cols = np.mgrid[0:h, 0:w]
    rays = np.stack([(cols + 0.5 - w / 2) / 10, (rows + 0.5 - h / 2) / 10, np.ones((h, w))], -1)
    return rays * depth[..., None]


def save_png(path, width, height):
    image = bpy.data.images.new("tmp", width, height)
    image.filepath_raw, image.file_format = str(path), "PNG"
    image.save()
    bpy.data.images.remove(image)


def test_depth_mesh_cuts_depth_steps_and_masked_pixels(empty_scene):
    h, w = 4, 6
    depth = np.full((h, w), 2.0)
    depth[:, 3:] = 2.5  # a 25 % step between columns 2 and 3
    mask = np.ones((h, w), bool)
    mask[0, 0] = False
    points = depth_scene(depth)
    normals = np.broadcast_to([0, 0, -1.0], (h, w, 3))
    conf = np.arange(h * w, dtype=float).reshape(h, w)
    obj = create_depth_mesh("Depth", points, mask, depth, normals, conf, None, empty_scene.collection)
    mesh = obj.data
    assert not mesh.validate()  # consistent topology: nothing to correct
    kept = np.argwhere(mask)  # every pixel but (0, 0) is in a face: vertices in row-major order
    assert len(mesh.vertices) == len(kept) == 23
    np.testing.assert_allclose(read(mesh, "position", 3, "vector"), points[mask], rtol=1e-6)
    np.testing.assert_allclose(read(mesh, "wm_confidence", 1), conf[mask])
    np.testing.assert_allclose(read(mesh, "wm_normal", 3, "vector"), normals[mask])
    pixel = [tuple(p) for p in kept]
    faces = {frozenset(pixel[v] for v in p.vertices) for p in mesh.polygons}
    expected = {frozenset({(r, c), (r + 1, c), (r, c + 1), (r + 1, c + 1)})
                for r in range(h - 1) for c in range(w - 1) if c != 2 and (r, c) != (0, 0)}
    assert faces == expected and len(mesh.polygons) == 11 and all(p.loop_total == 4 for p in mesh.polygons)
    edges = {frozenset(e.vertices) for e in mesh.edges}
    assert edges == {frozenset(k) for p in mesh.polygons for k in p.edge_keys}
    centres = np.array([p.center for p in mesh.polygons])
    normals_out = np.array([p.normal for p in mesh.polygons])
    assert (np.sum(centres * normals_out, axis=1) < 0).all()  # every face faces the camera at the origin
    uv = read(mesh, "UVMap", 2, "vector")
    assert mesh.uv_layers.active.name == "UVMap"
    loop_pixels = np.array([pixel[v] for v in read(mesh, ".corner_vert", 1)])
    np.testing.assert_allclose(uv[:, 0], (loop_pixels[:, 1] + 0.5) / w, atol=1e-7)
    np.testing.assert_allclose(uv[:, 1], 1 - (loop_pixels[:, 0] + 0.5) / h, atol=1e-7)
    # With the view's transform the UVs land on the original image (here: a 2x resize plus a
    # 3-row crop), so the source file textures the mesh through any crop or pad.
    cropped = create_depth_mesh("Depth crop", points, mask, depth, normals, conf, None, empty_scene.collection,
                                image_transform=(0.5, 0.5, 0.0, -3.0, 2 * w, 2 * h + 12))
    uv = read(cropped.data, "UVMap", 2, "vector")
    np.testing.assert_allclose(uv[:, 0], (loop_pixels[:, 1] + 0.5) / 0.5 / (2 * w), atol=1e-6)
    np.testing.assert_allclose(uv[:, 1], 1 - (loop_pixels[:, 0] + 0.5 + 3.0) / 0.5 / (2 * h + 12), atol=1e-6)


def test_depth_mesh_threshold_and_invalid_depth(empty_scene):
    h, w = 3, 3
    depth = np.full((h, w), 2.0)
    depth[:, 2] = 2.04  # a 2 % step: kept by the official 0.03, cut at 0.01
    args = (depth_scene(depth), np.ones((h, w), bool), depth, np.zeros((h, w, 3)), np.ones((h, w)), None,
            empty_scene.collection)
    assert len(create_depth_mesh("A", *args).data.polygons) == 4
    assert len(create_depth_mesh("B", *args, depth_edge_threshold=0.01).data.polygons) == 2
    depth[1, 1] = 0  # invalid depth, even when the mask keeps it
    empty = create_depth_mesh("C", *args)
    assert len(empty.data.polygons) == 0 and len(empty.data.vertices) == 0


def test_depth_mesh_image_material(empty_scene, tmp_path):
    save_png(tmp_path / "view 0.png", 6, 4)
    depth = np.full((4, 6), 2.0)
    args = (depth_scene(depth), np.ones((4, 6), bool), depth, np.zeros((4, 6, 3)), np.ones((4, 6)),
            tmp_path / "view 0.png", empty_scene.collection)
    a, b = create_depth_mesh("A", *args), create_depth_mesh("B", *args)
    assert len(bpy.data.images) == 1 and a.data.materials[0] == b.data.materials[0]
    material = a.data.materials[0]
    assert material.name == "WorldMirror Image view 0.png v1"
    tree = material.node_tree
    (texture,) = [n for n in tree.nodes if n.bl_idname == "ShaderNodeTexImage"]
    assert bpy.path.abspath(texture.image.filepath) == str(tmp_path / "view 0.png")
    (uv,) = [link.from_node for link in texture.inputs["Vector"].links]
    assert uv.bl_idname == "ShaderNodeUVMap" and uv.uv_map == "UVMap"
    ((emission, socket),) = linked(texture.outputs["Color"])
    assert (emission.bl_idname, socket) == ("ShaderNodeEmission", "Color")


# --- Cycles renders ---------------------------------------------------------------------------

def render(scene, tmp_path, samples=16):
    """Render a 32 x 24 Cycles CPU frame (``samples`` per pixel) through an orthographic camera
    looking down -z at the 4 x 3 units around the origin (8 px per unit, x to the right); ->
    linear RGBA [24, 32, 4], top row first, as stored in the EXR (premultiplied alpha,
    transparent film)."""
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    camera.data.type, camera.data.ortho_scale = "ORTHO", 4.0
    camera.location = (0, 0, 10)
    scene.collection.objects.link(camera)
    scene.camera = camera
    scene.render.engine = "CYCLES"
    scene.cycles.device, scene.cycles.samples, scene.cycles.use_denoising = "CPU", samples, False
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 32, 24, 100
    scene.render.film_transparent = True
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.filepath = str(tmp_path / "frame.exr")
    bpy.ops.render.render(write_still=True)
    image = bpy.data.images.load(str(tmp_path / "frame.exr"))
    pixels = np.empty(32 * 24 * 4, np.float32)
    image.pixels.foreach_get(pixels)
    return pixels.reshape(24, 32, 4)[::-1]


def pixel_at(frame, x, y):
    """The pixel whose centre is nearest to world (x, y) in render()'s frame."""
    return frame[int(12 - 8 * y), int(16 + 8 * x)]


def test_render_points(empty_scene, tmp_path):
    xyz = np.array([[-1.0, 0, 0], [1.0, 0, 0]], np.float32)
    obj = create_point_cloud("Two", xyz, np.array([[255, 0, 0], [0, 255, 0]], np.uint8), [1.0, 1.0],
                             np.zeros((2, 3)), [0, 1], empty_scene.collection)
    nodes.set_modifier_input(obj.modifiers[0], "Point Radius", 0.6)
    nodes.set_modifier_input(obj.modifiers[0], "Viewport Density", 0.0)  # renders ignore it
    frame = render(empty_scene, tmp_path)
    np.testing.assert_allclose(pixel_at(frame, -1, 0), [1, 0, 0, 1], atol=0.02)
    np.testing.assert_allclose(pixel_at(frame, 1, 0), [0, 1, 0, 1], atol=0.02)
    np.testing.assert_allclose(pixel_at(frame, 0, 1.2), [0, 0, 0, 0], atol=0.02)  # background


def test_render_splats_colour_and_opacity(empty_scene, tmp_path):
    srgb = np.array([[1.0, 0.5, 0.0], [1.0, 1.0, 1.0]])
    sh_dc = (srgb - 0.5) / SH_C0
    obj = create_gaussians("Two", [[-1.2, 0, 0], [1.2, 0, 0]], np.full((2, 3), 0.3), [[1, 0, 0, 0]] * 2,
                           [1.0, 0.1], sh_dc, empty_scene.collection, native=False)
    nodes.set_modifier_input(obj.modifiers[0], "Viewport Density", 0.0)  # renders ignore it
    frame = render(empty_scene, tmp_path)
    linear = srgb_to_linear_reference(srgb)
    np.testing.assert_allclose(pixel_at(frame, -1.2, 0), [*linear[0], 1.0], atol=0.02)
    # opacity 0.1 over the transparent film: seen once (the back faces are transparent)
    np.testing.assert_allclose(pixel_at(frame, 1.2, 0), [*(0.1 * linear[1]), 0.1], atol=0.02)
    np.testing.assert_allclose(pixel_at(frame, 0, 0), [0, 0, 0, 0], atol=0.02)


def test_gaussians_default_to_native_splats_exactly_where_blender_has_them(empty_scene):
    rng = np.random.default_rng(11)
    obj = create_gaussians("Default", *random_gaussians(4, rng), empty_scene.collection)
    native = obj.type == "POINTCLOUD" and obj.data.type == "GAUSSIAN_SPLAT"
    assert native == compat.NATIVE_GAUSSIAN_SPLATS and obj["wm_role"] == "gaussians"
    assert create_gaussians("Instanced", *random_gaussians(4, rng), empty_scene.collection, native=False).type == "MESH"
    if not compat.NATIVE_GAUSSIAN_SPLATS:
        with pytest.raises(ValueError, match="no native Gaussian splats"):
            create_gaussians("Native", *random_gaussians(4, rng), empty_scene.collection, native=True)
