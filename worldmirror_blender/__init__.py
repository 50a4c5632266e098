"""WorldMirror for Blender: reconstruct cameras, points, depth meshes, normals and Gaussians from
images in the 3D viewport's sidebar (tab "WorldMirror"), from File > Import, or in batch mode.

This package imports bpy and numpy only, never torch: inference runs in a worker process
(see worker.py) whose result files are imported on Blender's main thread. bpy is imported in
register() only, so the bpy-free modules (camera_math, worker) load anywhere.
"""


def _classes():
    from . import operators, panels, preferences, properties

    return (*preferences.CLASSES, *properties.CLASSES, *operators.CLASSES, *panels.CLASSES)


def register():
    import bpy

    from . import operators, properties

    for cls in _classes():
        bpy.utils.register_class(cls)
    bpy.types.Scene.worldmirror = bpy.props.PointerProperty(type=properties.WorldMirrorSettings)
    bpy.types.TOPBAR_MT_file_import.append(operators.menu_import)


def unregister():
    import bpy

    from . import operators, worker

    for run in list(operators._RUNNING.values()):
        run.worker.cancel()
    operators._RUNNING.clear()
    worker.RESIDENT.close()
    bpy.types.TOPBAR_MT_file_import.remove(operators.menu_import)
    del bpy.types.Scene.worldmirror
    for cls in reversed(_classes()):
        bpy.utils.unregister_class(cls)
