"""Geometry-node groups and materials for WorldMirror objects (bpy only).

Each is created once per .blend and then reused by name; names end in ``v{NODES_VERSION}`` so an
upgraded add-on whose groups change builds new ones instead of reusing old, incompatible ones
(bump NODES_VERSION whenever a group's inputs or behaviour change).

* ``points_group()`` "WorldMirror Points v1" on a vertex-only mesh: Mesh to Points of the vertices
  with ``wm_confidence >= Confidence Threshold``, radius ``Point Radius`` (scene units), a random
  ``Viewport Density`` fraction kept in the viewport only (all points render), Set Material ``Material``.
* ``gaussians_group()`` "WorldMirror Gaussians v1": Instance on Points of a 20-face ico sphere of
  radius 1 on the vertices with ``wm_opacity >= Opacity Threshold`` (same ``Viewport Density``),
  rotation = ``wm_rotation`` (QUATERNION w, x, y, z), scale = ``wm_scale`` (linear sigma) times
  ``Scale Factor`` (default 2: the sphere spans about 2 sigma). Instances stay instances (never
  realised); the point attributes (``wm_color``, ``wm_opacity``, ...) propagate to the INSTANCE
  domain, where the material's INSTANCER Attribute nodes read them.
* ``splats_group()`` "WorldMirror Splats v1" on a native Gaussian-splat point cloud (5.3+):
  keeps the points whose opacity (the alpha of ``radiance:base``, read as a colour) is
  ``>= Opacity Threshold`` (same ``Viewport Density``) and multiplies ``scale`` by ``Scale Factor``
  (default 1: the splats as they are). The output stays a Gaussian-splat point cloud, which the
  render engines draw as their own.
* Materials (emission, i.e. unlit: the colours already are the captured radiance):
  "WorldMirror Point Colour v1" (``wm_color``; the points and the Poisson mesh), "WorldMirror Gaussian v1" (INSTANCER ``wm_color``,
  alpha = INSTANCER ``wm_opacity`` on front faces, transparent back faces so one splat is seen
  once; BLENDED in EEVEE), and ``image_material(path)`` "WorldMirror Image <image> v1" (Image
  Texture on the "UVMap" UV map).

Modifier inputs are stored per socket identifier ("Socket_2"; where depends on the version, see
compat); users and the UI address them by socket name through ``set_modifier_input`` /
``get_modifier_input``.
"""

from pathlib import Path

import bpy

from .. import compat

NODES_VERSION = 1
POINTS_GROUP = f"WorldMirror Points v{NODES_VERSION}"
GAUSSIANS_GROUP = f"WorldMirror Gaussians v{NODES_VERSION}"
SPLATS_GROUP = f"WorldMirror Splats v{NODES_VERSION}"
POINT_MATERIAL = f"WorldMirror Point Colour v{NODES_VERSION}"
GAUSSIAN_MATERIAL = f"WorldMirror Gaussian v{NODES_VERSION}"


# --- modifier inputs by socket name -----------------------------------------------------------

def _input_identifier(group, name):
    for item in group.interface.items_tree:
        if item.item_type == "SOCKET" and item.in_out == "INPUT" and item.name == name:
            return item.identifier
    raise KeyError(f"node group {group.name!r} has no input {name!r}")


def set_modifier_input(modifier, name, value):
    """Set the geometry-nodes ``modifier``'s input socket called ``name`` (a float input keeps
    float values) and tag the object for re-evaluation."""
    compat.set_modifier_input(modifier, _input_identifier(modifier.node_group, name), value)
    modifier.id_data.update_tag()


def get_modifier_input(modifier, name):
    """The value of the geometry-nodes ``modifier``'s input socket called ``name``."""
    return compat.get_modifier_input(modifier, _input_identifier(modifier.node_group, name))


def add_modifier(obj, group, inputs):
    """Add a geometry-nodes modifier running ``group`` to ``obj``; ``inputs``: {socket name: value}."""
    modifier = obj.modifiers.new(group.name, "NODES")
    modifier.node_group = group
    for name, value in inputs.items():
        set_modifier_input(modifier, name, value)
    return modifier


# --- node-building helpers --------------------------------------------------------------------

def _socket(sockets, name):
    """The enabled socket called ``name`` (nodes such as Compare or Random Value have one socket
    per data type under the same name)."""
    return next(s for s in sockets if s.name == name and s.enabled)


class _Builder:
    """Adds nodes to ``tree`` and links them by socket name: ``link(a, "Out", b, "In")``."""

    def __init__(self, tree):
        self.tree = tree

    def node(self, bl_idname, x, y, **props):
        node = self.tree.nodes.new(bl_idname)
        node.location = (x, y)
        for key, value in props.items():
            setattr(node, key, value)
        return node

    def link(self, a, output, b, input_):
        self.tree.links.new(_socket(a.outputs, output), _socket(b.inputs, input_))

    def set(self, node, input_, value):
        _socket(node.inputs, input_).default_value = value


def _new_group(name, inputs):
    """A modifier node group with Geometry in/out and float/material ``inputs``:
    [(name, socket type, default, min, max, description)]; None leaves Blender's default."""
    group = bpy.data.node_groups.new(name, "GeometryNodeTree")
    group.is_modifier = True
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    for socket_name, socket_type, default, lo, hi, description in inputs:
        socket = group.interface.new_socket(socket_name, in_out="INPUT", socket_type=socket_type,
                                            description=description)
        if default is not None:
            socket.default_value = default
        if lo is not None:
            socket.min_value, socket.max_value = lo, hi
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    return group


def _selection(b, group_in, value, threshold_input):
    """Boolean field: ``value`` (a float output socket) ``>= threshold`` and, in the viewport
    only, a random ``Viewport Density`` fraction of the points (stable per point index)."""
    compare = b.node("FunctionNodeCompare", -500, 200, data_type="FLOAT", operation="GREATER_EQUAL")
    b.tree.links.new(value, _socket(compare.inputs, "A"))
    b.link(group_in, threshold_input, compare, "B")
    viewport = b.node("GeometryNodeIsViewport", -700, 0)
    render = b.node("FunctionNodeBooleanMath", -500, 0, operation="NOT")
    b.link(viewport, "Is Viewport", render, "Boolean")
    sample = b.node("FunctionNodeRandomValue", -700, -150, data_type="BOOLEAN")
    b.link(group_in, "Viewport Density", sample, "Probability")
    keep = b.node("FunctionNodeBooleanMath", -300, 0, operation="OR")
    b.tree.links.new(render.outputs[0], keep.inputs[0])
    b.tree.links.new(_socket(sample.outputs, "Value"), keep.inputs[1])
    both = b.node("FunctionNodeBooleanMath", -100, 100, operation="AND")
    b.tree.links.new(compare.outputs[0], both.inputs[0])
    b.tree.links.new(keep.outputs[0], both.inputs[1])
    return both


_DENSITY = ("Viewport Density", "NodeSocketFloat", 1.0, 0.0, 1.0,
            "Fraction of the points shown in the viewport (renders always show all)")
_MATERIAL = ("Material", "NodeSocketMaterial", None, None, None, "Material to draw with")


def _float_attribute(b, name):
    """The output socket of a FLOAT Named Attribute node reading ``name``."""
    attr = b.node("GeometryNodeInputNamedAttribute", -700, 200, data_type="FLOAT")
    b.set(attr, "Name", name)
    return _socket(attr.outputs, "Attribute")


def points_group():
    """The "WorldMirror Points" group (module docstring), created on first use."""
    group = bpy.data.node_groups.get(POINTS_GROUP)
    if group is not None:
        return group
    group = _new_group(POINTS_GROUP, [
        ("Confidence Threshold", "NodeSocketFloat", 0.0, None, None,
         "Points whose wm_confidence is below this are hidden"),
        ("Point Radius", "NodeSocketFloat", 0.01, 0.0, 1e9, "Radius of every point, in scene units"),
        _DENSITY, _MATERIAL])
    b = _Builder(group)
    group_in = b.node("NodeGroupInput", -950, 0)
    group_out = b.node("NodeGroupOutput", 500, 0)
    to_points = b.node("GeometryNodeMeshToPoints", 100, 0, mode="VERTICES")
    b.link(group_in, "Geometry", to_points, "Mesh")
    b.link(_selection(b, group_in, _float_attribute(b, "wm_confidence"), "Confidence Threshold"), "Boolean",
           to_points, "Selection")
    b.link(group_in, "Point Radius", to_points, "Radius")
    material = b.node("GeometryNodeSetMaterial", 300, 0)
    b.link(to_points, "Points", material, "Geometry")
    b.link(group_in, "Material", material, "Material")
    b.link(material, "Geometry", group_out, "Geometry")
    return group


def gaussians_group():
    """The "WorldMirror Gaussians" group (module docstring), created on first use."""
    group = bpy.data.node_groups.get(GAUSSIANS_GROUP)
    if group is not None:
        return group
    group = _new_group(GAUSSIANS_GROUP, [
        ("Opacity Threshold", "NodeSocketFloat", 0.0, 0.0, 1.0,
         "Gaussians whose wm_opacity is below this are hidden"),
        ("Scale Factor", "NodeSocketFloat", 2.0, 0.0, 1e9,
         "Splat radius in standard deviations (wm_scale)"),
        _DENSITY, _MATERIAL])
    b = _Builder(group)
    group_in = b.node("NodeGroupInput", -950, 0)
    group_out = b.node("NodeGroupOutput", 700, 0)
    sphere = b.node("GeometryNodeMeshIcoSphere", -100, -300)
    b.set(sphere, "Radius", 1.0)
    b.set(sphere, "Subdivisions", 1)
    material = b.node("GeometryNodeSetMaterial", 100, -300)
    b.link(sphere, "Mesh", material, "Geometry")
    b.link(group_in, "Material", material, "Material")
    rotation = b.node("GeometryNodeInputNamedAttribute", 100, -500, data_type="QUATERNION")
    b.set(rotation, "Name", "wm_rotation")
    scale = b.node("GeometryNodeInputNamedAttribute", -100, -650, data_type="FLOAT_VECTOR")
    b.set(scale, "Name", "wm_scale")
    scaled = b.node("ShaderNodeVectorMath", 100, -650, operation="SCALE")
    b.link(scale, "Attribute", scaled, "Vector")
    b.link(group_in, "Scale Factor", scaled, "Scale")
    instance = b.node("GeometryNodeInstanceOnPoints", 400, 0)
    b.link(group_in, "Geometry", instance, "Points")
    b.link(_selection(b, group_in, _float_attribute(b, "wm_opacity"), "Opacity Threshold"), "Boolean",
           instance, "Selection")
    b.link(material, "Geometry", instance, "Instance")
    b.link(rotation, "Attribute", instance, "Rotation")
    b.link(scaled, "Vector", instance, "Scale")
    b.link(instance, "Instances", group_out, "Geometry")
    return group


def splats_group():
    """The "WorldMirror Splats" group (module docstring), created on first use."""
    group = bpy.data.node_groups.get(SPLATS_GROUP)
    if group is not None:
        return group
    group = _new_group(SPLATS_GROUP, [
        ("Opacity Threshold", "NodeSocketFloat", 0.0, 0.0, 1.0,
         "Splats whose opacity (alpha of radiance:base) is below this are hidden"),
        ("Scale Factor", "NodeSocketFloat", 1.0, 0.0, 1e9, "Multiplies every splat's scale (sigma)"),
        _DENSITY])
    b = _Builder(group)
    group_in = b.node("NodeGroupInput", -950, 0)
    group_out = b.node("NodeGroupOutput", 700, 0)
    radiance = b.node("GeometryNodeInputNamedAttribute", -950, 300, data_type="FLOAT_COLOR")  # FLOAT4 as RGBA
    b.set(radiance, "Name", "radiance:base")
    channels = b.node("FunctionNodeSeparateColor", -750, 300)
    b.link(radiance, "Attribute", channels, "Color")
    keep = b.node("GeometryNodeSeparateGeometry", 100, 0, domain="POINT")
    b.link(group_in, "Geometry", keep, "Geometry")
    b.link(_selection(b, group_in, _socket(channels.outputs, "Alpha"), "Opacity Threshold"), "Boolean",
           keep, "Selection")
    scale = b.node("GeometryNodeInputNamedAttribute", 100, -300, data_type="FLOAT_VECTOR")
    b.set(scale, "Name", "scale")
    scaled = b.node("ShaderNodeVectorMath", 300, -300, operation="SCALE")
    b.link(scale, "Attribute", scaled, "Vector")
    b.link(group_in, "Scale Factor", scaled, "Scale")
    store = b.node("GeometryNodeStoreNamedAttribute", 500, 0, data_type="FLOAT_VECTOR", domain="POINT")
    b.set(store, "Name", "scale")
    b.link(keep, "Selection", store, "Geometry")
    b.link(scaled, "Vector", store, "Value")
    b.link(store, "Geometry", group_out, "Geometry")
    return group


def _emission_material(name):
    """A new material whose surface is an Emission shader -> (material, builder, emission, output)."""
    material = compat.new_node_material(name)
    material.node_tree.nodes.clear()
    b = _Builder(material.node_tree)
    emission = b.node("ShaderNodeEmission", 100, 0)
    output = b.node("ShaderNodeOutputMaterial", 500, 0)
    b.link(emission, "Emission", output, "Surface")
    return material, b, emission, output


def point_material():
    """"WorldMirror Point Colour": emission coloured by the ``wm_color`` attribute (points and the mesh)."""
    material = bpy.data.materials.get(POINT_MATERIAL)
    if material is None:
        material, b, emission, _ = _emission_material(POINT_MATERIAL)
        colour = b.node("ShaderNodeAttribute", -200, 0, attribute_type="GEOMETRY", attribute_name="wm_color")
        b.link(colour, "Color", emission, "Color")
    return material


def gaussian_material():
    """"WorldMirror Gaussian": INSTANCER ``wm_color`` emission with alpha ``wm_opacity`` on front
    faces (back faces transparent), blended in EEVEE."""
    material = bpy.data.materials.get(GAUSSIAN_MATERIAL)
    if material is not None:
        return material
    material, b, emission, output = _emission_material(GAUSSIAN_MATERIAL)
    material.surface_render_method = "BLENDED"
    colour = b.node("ShaderNodeAttribute", -200, 0, attribute_type="INSTANCER", attribute_name="wm_color")
    b.link(colour, "Color", emission, "Color")
    opacity = b.node("ShaderNodeAttribute", -500, 300, attribute_type="INSTANCER", attribute_name="wm_opacity")
    geometry = b.node("ShaderNodeNewGeometry", -500, 550)
    front = b.node("ShaderNodeMath", -300, 450, operation="SUBTRACT")
    front.inputs[0].default_value = 1.0
    b.tree.links.new(geometry.outputs["Backfacing"], front.inputs[1])
    alpha = b.node("ShaderNodeMath", -100, 350, operation="MULTIPLY")
    b.tree.links.new(opacity.outputs["Fac"], alpha.inputs[0])
    b.tree.links.new(front.outputs[0], alpha.inputs[1])
    transparent = b.node("ShaderNodeBsdfTransparent", 100, 200)
    mix = b.node("ShaderNodeMixShader", 300, 100)
    b.tree.links.new(alpha.outputs[0], mix.inputs[0])
    b.tree.links.new(transparent.outputs[0], mix.inputs[1])
    b.tree.links.new(emission.outputs[0], mix.inputs[2])
    b.tree.links.new(mix.outputs[0], output.inputs["Surface"])
    return material


def image_material(image_path):
    """"WorldMirror Image <image> v1": emission from the image (loaded once per file) on the
    "UVMap" UV map, clamped at the borders."""
    image = bpy.data.images.load(str(Path(image_path)), check_existing=True)
    name = f"WorldMirror Image {image.name} v{NODES_VERSION}"
    material = bpy.data.materials.get(name)
    if material is None:
        material, b, emission, _ = _emission_material(name)
        uv = b.node("ShaderNodeUVMap", -500, 0, uv_map="UVMap")
        texture = b.node("ShaderNodeTexImage", -250, 0, image=image, extension="EXTEND")
        b.link(uv, "UV", texture, "Vector")
        b.link(texture, "Color", emission, "Color")
    return material
