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
