"""The one place for differences between the supported Blender versions (4.2 LTS to 5.x).

Each section names the change and the versions; callers never test bpy.app.version themselves.
Prefer feature detection (does the API exist?) over version numbers.
"""

import bpy

# --- Animation: slotted actions (4.4+; 5.0 removed Action.fcurves) -------------------------------

try:
    from bpy_extras.anim_utils import action_get_channelbag_for_slot
    SLOTTED_ACTIONS = True
except ImportError:  # 4.2/4.3: an action holds its F-curves directly
    SLOTTED_ACTIONS = False


def fcurves_of(action_or_id):
    """The F-curves of an Action (all its slots), or of the action animating an ID ([] if none)."""
    if isinstance(action_or_id, bpy.types.Action):
        action = action_or_id
        slots = action.slots if SLOTTED_ACTIONS else ()
    else:
        animation = action_or_id.animation_data
        action = animation.action if animation else None
        if action is None:
            return []
        slots = [animation.action_slot] if SLOTTED_ACTIONS else ()
    if not SLOTTED_ACTIONS:
        return list(action.fcurves)
    bags = (action_get_channelbag_for_slot(action, slot) for slot in slots)
    return [fcurve for bag in bags if bag is not None for fcurve in bag.fcurves]


def set_linear_interpolation(obj):
    """Make every keyframe of an object and of its data (camera lens, ...) LINEAR."""
    for owner in filter(None, (obj, obj.data)):
        for fcurve in fcurves_of(owner):
            for key in fcurve.keyframe_points:
                key.interpolation = "LINEAR"


# --- Video Sequencer: 4.4 renamed sequences to strips; 5.0 removed ``sequences_all`` ---------------

def all_strips(sequence_editor):
    """Every strip of a scene's sequence editor, in meta-strips too."""
    if "strips_all" in sequence_editor.bl_rna.properties:
        return sequence_editor.strips_all
    return sequence_editor.sequences_all


# --- Evaluated geometry: ``Object.evaluated_geometry()`` (a GeometrySet) exists from 4.3 ----------

EVALUATED_GEOMETRY = "evaluated_geometry" in bpy.types.Object.bl_rna.functions


# --- Materials: 5.0 gives every new material a node tree and deprecates use_nodes ---------------

def new_node_material(name):
    """A new material with a node tree (4.2-4.5 need ``use_nodes = True`` for one)."""
    material = bpy.data.materials.new(name)
    if material.node_tree is None:
        material.use_nodes = True
    return material


# --- Geometry-nodes modifier inputs: 5.3 moved them from ID properties to RNA -------------------
# 4.2-5.2: ``modifier["Socket_2"]`` (an ID property per input socket identifier);
# 5.3+: ``modifier.properties.inputs.Socket_2.value``.

MODIFIER_INPUTS_IN_RNA = "properties" in bpy.types.NodesModifier.bl_rna.properties


def modifier_input_ui(modifier, identifier):
    """(owner, property path) of a geometry-nodes modifier's input socket ``identifier``, as
    ``layout.prop(owner, path)`` takes them."""
    if MODIFIER_INPUTS_IN_RNA:
        return getattr(modifier.properties.inputs, identifier), "value"
    return modifier, f'["{identifier}"]'


def get_modifier_input(modifier, identifier):
    """The value of a geometry-nodes modifier's input socket ``identifier``."""
    if MODIFIER_INPUTS_IN_RNA:
        return getattr(modifier.properties.inputs, identifier).value
    return modifier[identifier]


def set_modifier_input(modifier, identifier, value):
    """Set a geometry-nodes modifier's input socket ``identifier`` (a float input keeps float
    values: an ID property would otherwise change type)."""
    if MODIFIER_INPUTS_IN_RNA:
        getattr(modifier.properties.inputs, identifier).value = value
    else:
        modifier[identifier] = float(value) if isinstance(modifier.get(identifier), float) else value


# --- Native 3D Gaussian splats (5.3+): a POINTCLOUD whose data ``type`` is 'GAUSSIAN_SPLAT' -----
# Before 5.3 point clouds have no ``type`` and no ``resize()``: Gaussians are instanced meshes.

_POINTCLOUD = bpy.types.PointCloud.bl_rna
NATIVE_GAUSSIAN_SPLATS = ("resize" in _POINTCLOUD.functions and "type" in _POINTCLOUD.properties
                          and "GAUSSIAN_SPLAT" in _POINTCLOUD.properties["type"].enum_items.keys())
