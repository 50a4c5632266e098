import bpy


def test_runs_inside_blender(empty_scene):
    assert bpy.app.background
    assert len(empty_scene.objects) == 0
