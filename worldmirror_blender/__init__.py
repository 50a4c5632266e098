"""WorldMirror add-on for Blender (registration stub).

The UI (panels, operators, preferences) arrives with the Blender extension issue. This
package may import bpy and bpy-free code only, never torch: inference runs out of process.
"""


def register():
    """Register the add-on's Blender classes (none yet)."""


def unregister():
    """Unregister what register() added (nothing yet)."""
