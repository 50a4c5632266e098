"""Building Blender data from reconstruction arrays (bpy + numpy; no torch)."""
