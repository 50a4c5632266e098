"""A hostile user against the installed extension: odd input folders, failures at every early stage,
moved and broken reconstructions, degenerate floors, tampered result folders, the network without
consent, bad batch targets and a dirty checkout's zip. Each failure is one line and leaves the
scene, the temporary folder and the user's files as they were."""

import json
import os
import re
import shutil
import subprocess
import tempfile
import zipfile
from pathlib import Path

import bpy
import numpy as np
import pytest

from addon import MODULE, REPO, addon_module, scene_state
from wm_core.reconstruction import Reconstruction

EXAMPLES = REPO / "examples" / "images"
GOLDEN = REPO.parent / "shared" / "golden" / "public"


# The rows of this suite for tools/reliability_table.py (surface, id, before issue 12, input, message
# contains, result, left afterwards, the test that asserts it), read without bpy: keep it a literal.
ROWS = [
    ('addon',
     'folder_listing_rule',
     'bug',
     'a folder with ._a.png, Thumbs.db and a subfolder x.png (the CLI accepts it)',
     '(none: the job lists the images only)',
     'FINISHED',
     'the images listed as the CLI lists them',
     'test_folder_listing_follows_the_engine_rule'),
    ('addon',
     'clip_sequence_listing_rule',
     'bug',
     'a Movie Clip image sequence beside ._ files and a subfolder',
     '(none)',
     'FINISHED',
     "the sequence's images only",
     'test_movie_clip_sequence_follows_the_engine_rule'),
    ('addon',
     'early_failure_camera_priors',
     'bug',
     'Reconstruct fails early: camera priors',
     '0 cameras for 2 images',
     'CANCELLED',
     'no worldmirror-* temporary folder; the scene as it was: no object, collection, mesh, material or camera data '
     'added',
     'test_early_failures_leave_no_temporary_folder[camera priors]'),
    ('addon',
     'early_failure_checkpoint_unset',
     'bug',
     'Reconstruct fails early: checkpoint unset',
     'no checkpoint folder',
     'CANCELLED',
     'no worldmirror-* temporary folder; the scene as it was: no object, collection, mesh, material or camera data '
     'added',
     'test_early_failures_leave_no_temporary_folder[checkpoint unset]'),
    ('addon',
     'early_failure_worker_Python_missing',
     'bug',
     'Reconstruct fails early: worker Python missing',
     'does not exist',
     'CANCELLED',
     'no worldmirror-* temporary folder; the scene as it was: no object, collection, mesh, material or camera data '
     'added',
     'test_early_failures_leave_no_temporary_folder[worker Python missing]'),
    ('addon',
     'early_failure_worker_does_not_start',
     'bug',
     'Reconstruct fails early: worker does not start',
     'could not start the worker',
     'CANCELLED',
     'no worldmirror-* temporary folder; the scene as it was: no object, collection, mesh, material or camera data '
     'added',
     'test_early_failures_leave_no_temporary_folder[worker does not start]'),
    ('addon',
     'early_failure_worker_does_not_start_one_process_per_run',
     'bug',
     'Reconstruct fails early: worker does not start (one process per run)',
     'could not start the worker',
     'CANCELLED',
     'no worldmirror-* temporary folder; the scene as it was: no object, collection, mesh, material or camera data '
     'added',
     'test_early_failures_leave_no_temporary_folder[worker does not start (one process per run)]'),
    ('addon',
     'replace_moved_root',
     'bug',
     'Replace selected after the user moved the root empty to another collection and renamed ours',
     '(none)',
     'FINISHED',
     "only the new reconstruction; the user's collection kept",
     'test_replace_selected_finds_a_root_the_user_moved'),
    ('addon',
     'replace_all_or_nothing',
     'bug',
     'Replace selected whose removal of the old one fails',
     'could not replace',
     'CANCELLED',
     'the old reconstruction only, as it was',
     'test_replace_selected_is_all_or_nothing'),
    ('addon',
     'align_floor_identical',
     'weak',
     'Align to Floor on identical points (a traceback)',
     'the point cloud',
     'CANCELLED',
     "the root's transform unchanged",
     'test_align_to_floor_refuses_degenerate_points[identical]'),
    ('addon',
     'align_floor_collinear',
     'weak',
     'Align to Floor on collinear points (a traceback)',
     'the point cloud',
     'CANCELLED',
     "the root's transform unchanged",
     'test_align_to_floor_refuses_degenerate_points[collinear]'),
    ('addon',
     'align_floor_two_distinct',
     'weak',
     'Align to Floor on two distinct points (a traceback)',
     'the point cloud',
     'CANCELLED',
     "the root's transform unchanged",
     'test_align_to_floor_refuses_degenerate_points[two distinct]'),
    ('addon',
     'align_floor_NaN',
     'weak',
     'Align to Floor on NaN points (a traceback)',
     'the point cloud',
     'CANCELLED',
     "the root's transform unchanged",
     'test_align_to_floor_refuses_degenerate_points[NaN]'),
    ('addon',
     'tampered_no_result_npz',
     'weak',
     'Import a result folder with no result.npz',
     'result.npz',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[no result.npz]'),
    ('addon',
     'tampered_result_npz_not_a_zip',
     'weak',
     'Import a result folder with result.npz not a zip',
     'not a readable',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[result.npz not a zip]'),
    ('addon',
     'tampered_result_json_not_an_object',
     'weak',
     'Import a result folder with result.json not an object',
     'not a readable',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[result.json not an object]'),
    ('addon',
     'tampered_names_missing',
     'weak',
     'Import a result folder with names missing',
     'names',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[names missing]'),
    ('addon',
     'tampered_names_not_a_list',
     'weak',
     'Import a result folder with names not a list',
     'names must be',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[names not a list]'),
    ('addon',
     'tampered_names_too_short',
     'weak',
     'Import a result folder with names too short',
     'expected [1',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[names too short]'),
    ('addon',
     'tampered_names_too_long',
     'weak',
     'Import a result folder with names too long',
     'expected [4',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[names too long]'),
    ('addon',
     'tampered_sources_of_another_length',
     'weak',
     'Import a result folder with sources of another length',
     'sources',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[sources of another length]'),
    ('addon',
     'tampered_options_not_an_object',
     'weak',
     'Import a result folder with options not an object',
     'could not import',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[options not an object]'),
    ('addon',
     'tampered_array_missing',
     'weak',
     'Import a result folder with array missing',
     'not a readable',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[array missing]'),
    ('addon',
     'tampered_array_unknown',
     'weak',
     'Import a result folder with array unknown',
     'not a readable',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[array unknown]'),
    ('addon',
     'tampered_K_of_a_wrong_shape',
     'weak',
     'Import a result folder with K of a wrong shape',
     'K has shape [2, 2, 3]',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[K of a wrong shape]'),
    ('addon',
     'tampered_points_of_a_wrong_shape',
     'weak',
     'Import a result folder with points of a wrong shape',
     'points',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[points of a wrong shape]'),
    ('addon',
     'tampered_mask_not_bool',
     'weak',
     'Import a result folder with mask not bool',
     'mask must be',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[mask not bool]'),
    ('addon',
     'tampered_images_not_uint8',
     'weak',
     'Import a result folder with images not uint8',
     'images must',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[images not uint8]'),
    ('addon',
     'tampered_text_array',
     'weak',
     'Import a result folder with text array',
     'depth must be',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[text array]'),
    ('addon',
     'tampered_Gaussians_of_two_lengths',
     'weak',
     'Import a result folder with Gaussians of two lengths',
     'gaussian_quats has shape [2, 4], expected [5, 4]',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[Gaussians of two lengths]'),
    ('addon',
     'tampered_NaN_camera',
     'weak',
     'Import a result folder with NaN camera',
     'c2w has NaN',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[NaN camera]'),
    ('addon',
     'tampered_NaN_points',
     'weak',
     'Import a result folder with NaN points',
     'NaN',
     'CANCELLED',
     'the scene as it was: no object, collection, mesh, material or camera data added',
     'test_tampered_result_is_refused_whole[NaN points]'),
    ('addon',
     'untampered_result_imports',
     'held',
     'Import the untampered result folder (the control for the rows above)',
     '(none)',
     'FINISHED',
     'the reconstruction',
     'test_untampered_synthetic_result_imports'),
    ('addon',
     'hub_id_online_access_off',
     'bug',
     "Model = a Hugging Face id while Blender's Online Access is off",
     'Online Access is off (Preferences > System > Network)',
     'CANCELLED',
     'no connection; a cached id loads from the cache',
     'test_hub_id_uses_only_the_local_cache_while_online_access_is_off'),
    ('batch',
     'batch_model_mistyped_local_path',
     'bug',
     'batch --model mymodels/worldmirror beside a mymodels/ folder',
     'no such folder: mymodels/worldmirror',
     1,
     'nothing; no connection',
     'test_batch_model_is_a_hub_id_only_when_unmistakably_one'),
    ('batch',
     'batch_out_is_a_folder',
     'bug',
     'batch with out is a folder',
     'is a folder',
     1,
     'nothing: no job ran, no file written, the inputs as they were',
     'test_batch_refuses_bad_targets_before_the_job[out is a folder]'),
    ('batch',
     'batch_out_not_blend',
     'weak',
     'batch with out not .blend',
     'ending in .blend',
     1,
     'nothing: no job ran, no file written, the inputs as they were',
     'test_batch_refuses_bad_targets_before_the_job[out not .blend]'),
    ('batch',
     'batch_out_under_a_file',
     'weak',
     'batch with out under a file',
     'cannot write into',
     1,
     'nothing: no job ran, no file written, the inputs as they were',
     'test_batch_refuses_bad_targets_before_the_job[out under a file]'),
    ('batch',
     'batch_export_not_empty',
     'bug',
     'batch with export not empty',
     'not an empty folder',
     1,
     'nothing: no job ran, no file written, the inputs as they were',
     'test_batch_refuses_bad_targets_before_the_job[export not empty]'),
    ('batch',
     'batch_export_is_the_input',
     'bug',
     'batch with export is the input',
     'inside the input',
     1,
     'nothing: no job ran, no file written, the inputs as they were',
     'test_batch_refuses_bad_targets_before_the_job[export is the input]'),
    ('batch',
     'batch_export_is_a_file',
     'weak',
     'batch with export is a file',
     'not an empty folder',
     1,
     'nothing: no job ran, no file written, the inputs as they were',
     'test_batch_refuses_bad_targets_before_the_job[export is a file]'),
    ('batch',
     'batch_model_mistyped',
     'bug',
     'batch with model mistyped',
     'no such folder: ',
     1,
     'nothing: no job ran, no file written, the inputs as they were',
     'test_batch_refuses_bad_targets_before_the_job[model mistyped]'),
    ('batch',
     'batch_failure_after_exports',
     'bug',
     'batch whose third export fails after two were written (62 MB stayed)',
     'COLMAP',
     1,
     'no export folder, no .blend',
     'test_batch_failure_after_exports_removes_them'),
    ('batch',
     'zip_without_build_artefacts',
     'weak',
     'the extension zip built from a checkout with build/lib, dist, *.egg-info, data/, configs/, and the '
     "engine's training/, evaluation/, bench.py",
     '(none)',
     0,
     'a zip with worldmirror_blender/build/ and none of those',
     'test_zip_of_a_checkout_ships_no_build_artefacts'),
]


@pytest.fixture(scope="module")
def two_images(tmp_path_factory):
    folder = tmp_path_factory.mktemp("two_images")
    for name in ("view_00.png", "view_01.png"):
        shutil.copy(EXAMPLES / name, folder / name)
    return folder


@pytest.fixture
def scene(addon, empty_scene, two_images):
    s = empty_scene.worldmirror
    s.source, s.folder = "FOLDER", str(two_images)
    return empty_scene


@pytest.fixture
def prefs(addon):
    """The add-on preferences, restored after the test."""
    prefs = bpy.context.preferences.addons[MODULE].preferences
    names = ("model_source", "checkpoint_path", "hub_id", "worker_python", "resident_worker")
    saved = {n: getattr(prefs, n) for n in names}
    yield prefs
    for n, value in saved.items():
        setattr(prefs, n, value)


@pytest.fixture
def own_tempdir(tmp_path, monkeypatch):
    """tempfile's folder pointed at an empty folder of this test, to count what is left there."""
    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


def data_counts():
    """How many datablocks of every kind the file holds (5.3's all_ids, their sum, left out)."""
    return {n: len(getattr(bpy.data, n)) for n in dir(bpy.data)
            if n != "all_ids" and isinstance(getattr(bpy.data, n, None), bpy.types.bpy_prop_collection)}


def one_line(err) -> str:
    message = str(err.value).strip()
    assert "\n" not in message and "Traceback" not in message, message
    return message


def reconstruct(scene):
    assert bpy.ops.worldmirror.reconstruct() == {"FINISHED"}
    return bpy.data.objects[scene.worldmirror.status.removeprefix("done: ")]


def synthetic_result(folder: Path, views: int = 2, size: int = 8, gaussians: int = 5) -> Path:
    """A small valid result folder (result.npz + result.json) written by the engine's own saver."""
    s, h, w, n = views, size, size, gaussians
    rng = np.random.default_rng(0)
    rows, cols = np.mgrid[0:h, 0:w]
    plane = np.stack([cols / w - 0.5, rows / h - 0.5, np.ones((h, w))], -1).astype(np.float32)
    c2w = np.repeat(np.eye(4)[None], s, 0)
    c2w[:, 0, 3] = np.arange(s) * 0.1
    K = np.repeat(np.array([[20.0, 0, 8], [0, 20, 8], [0, 0, 1]])[None], s, 0)
    ones = np.ones((s, h, w), np.float32)
    normals = np.broadcast_to(np.float32([0, 0, -1]), (s, h, w, 3)).copy()
    recon = Reconstruction(
        names=[f"view_{i}.png" for i in range(s)], original_sizes=np.full((s, 2), 16),
        transforms=np.tile([0.5, 0.5, 0.0, 0.0], (s, 1)), crop_boxes=np.tile([0, 0, 16, 16], (s, 1)),
        c2w=c2w, K=K, K_processed=K * [[0.5], [0.5], [1]], images=rng.integers(0, 255, (s, h, w, 3), np.uint8),
        depth=ones, depth_conf=ones, points=np.repeat(plane[None], s, 0), points_conf=ones, normals_cam=normals,
        normals_world=normals, normals_conf=ones, mask=np.ones((s, h, w), bool),
        gaussian_means=rng.normal(size=(n, 3)), gaussian_scales=np.full((n, 3), 0.01),
        gaussian_quats=np.tile([1.0, 0, 0, 0], (n, 1)), gaussian_opacities=np.full(n, 0.5),
        gaussian_sh_dc=np.zeros((n, 3)), info={"frame": "first_camera", "sources": [None] * s})
    folder.mkdir(parents=True)
    recon.save(folder)
    return folder


# 1. Folder listing: the engine's one rule ------------------------------------------------------------

def test_folder_listing_follows_the_engine_rule(scene, tmp_path):
    """macOS ._ files, Thumbs.db and a subfolder named like an image are skipped, as the CLI does."""
    gather = addon_module("gather")
    folder = tmp_path / "shots"
    folder.mkdir()
    for name in ("view_00.png", "view_01.png"):
        shutil.copy(EXAMPLES / name, folder / name)
    (folder / "._view_00.png").write_bytes(b"\x00\x05\x16\x07 AppleDouble")
    (folder / "Thumbs.db").write_bytes(b"thumbs")
    (folder / "x.png").mkdir()
    (folder / "x.png" / "inner.png").write_bytes(b"not looked at")
    scene.worldmirror.folder = str(folder)
    job = gather.gather_job(bpy.context)
    assert job.names == ["view_00.png", "view_01.png"]
    assert job.inputs == [str(folder / "view_00.png"), str(folder / "view_01.png")]
    assert bpy.ops.worldmirror.reconstruct.poll()
    os.mkfifo(folder / "pipe.png")
    with pytest.raises(gather.GatherError, match="pipe.png: a named pipe"):
        gather.gather_job(bpy.context)
    assert not bpy.ops.worldmirror.reconstruct.poll()
    (folder / "pipe.png").unlink()
    (folder / "notes.txt").write_text("shot list")
    with pytest.raises(gather.GatherError, match="notes.txt: not a supported image"):
        gather.gather_job(bpy.context)


def test_movie_clip_sequence_follows_the_engine_rule(scene, tmp_path):
    gather = addon_module("gather")
    folder = tmp_path / "sequence"
    folder.mkdir()
    for i, name in enumerate(("view_00.png", "view_01.png", "view_02.png"), 1):
        shutil.copy(EXAMPLES / name, folder / f"frame_{i:04d}.png")
    (folder / "._frame_0001.png").write_bytes(b"AppleDouble")
    (folder / "frame_9999.png").mkdir()
    clip = bpy.data.movieclips.load(str(folder / "frame_0001.png"))
    assert clip.source == "SEQUENCE"
    s = scene.worldmirror
    s.source, s.clip = "CLIP", clip
    job = gather.gather_job(bpy.context)
    assert job.names == ["frame_0001.png", "frame_0002.png", "frame_0003.png"]
    assert job.scene_frames == [clip.frame_start, clip.frame_start + 1, clip.frame_start + 2]


# 2. Early failures leave no temporary folder ----------------------------------------------------------

@pytest.mark.parametrize("stage", ["camera priors", "checkpoint unset", "worker Python missing",
                                   "worker does not start", "worker does not start (one process per run)"])
def test_early_failures_leave_no_temporary_folder(scene, prefs, own_tempdir, tmp_path, stage):
    expected = {"camera priors": "0 cameras for 2 images", "checkpoint unset": "no checkpoint folder",
                "worker Python missing": "does not exist", "worker does not start": "could not start the worker",
                "worker does not start (one process per run)": "could not start the worker"}[stage]
    if stage == "camera priors":
        scene.worldmirror.camera_priors = "SELECTED"  # and no camera selected
    elif stage == "checkpoint unset":
        prefs.checkpoint_path = ""
    elif stage == "worker Python missing":
        prefs.worker_python = str(tmp_path / "no-python")
    else:
        fake = tmp_path / "python"
        fake.write_text("not a program\n")
        fake.chmod(0o755)
        prefs.worker_python = str(fake)
        prefs.resident_worker = stage == "worker does not start"
    before = scene_state()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.worldmirror.reconstruct()
    assert expected in one_line(err)
    assert sorted(os.listdir(own_tempdir)) == []  # no worldmirror-* folder left
    assert scene_state() == before
    assert bpy.context.scene.name not in addon_module("operators")._RUNNING


# 3. Replace selected: found wherever the user moved it, all or nothing --------------------------------

def test_replace_selected_finds_a_root_the_user_moved(scene):
    first = reconstruct(scene)
    counts = data_counts()
    # The user moves the root into a collection of theirs, renames the reconstruction's collection
    # and puts an object and a collection of their own into it.
    props = bpy.data.collections.new("Props")
    scene.collection.children.link(props)
    (own,) = first.users_collection
    own.name = "My scan"
    own.objects.unlink(first)
    props.objects.link(first)
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    own.objects.link(lamp)
    notes = bpy.data.collections.new("Notes")
    own.children.link(notes)
    bpy.context.view_layer.objects.active = first
    scene.worldmirror.replace_selected = True
    second = reconstruct(scene)
    roots = [o for o in bpy.data.objects if "wm_reconstruction" in o]
    assert roots == [second]
    assert "My scan" not in bpy.data.collections and "Props" in bpy.data.collections
    assert list(props.objects) == []
    assert lamp.name in scene.collection.objects and notes.name in scene.collection.children  # kept, in the scene
    after = data_counts()
    assert {k: after[k] - counts[k] for k in after if after[k] != counts[k]} == {"collections": 2, "objects": 1,
                                                                                "lights": 1}


def test_replace_selected_is_all_or_nothing(scene, monkeypatch):
    first = reconstruct(scene)
    bpy.context.view_layer.objects.active = first
    scene.worldmirror.replace_selected = True
    before, counts = scene_state(), data_counts()
    scene_model = addon_module("scene_model")

    def removal_fails(root, target_scene):
        raise RuntimeError(f"{root.name} is locked")

    monkeypatch.setattr(scene_model, "remove", removal_fails)
    with pytest.raises(RuntimeError) as err:
        bpy.ops.worldmirror.reconstruct()
    assert f"could not replace {first.name}" in one_line(err)
    assert scene_state() == before and data_counts() == counts
    assert [o for o in bpy.data.objects if "wm_reconstruction" in o] == [first]


# 4. Align to Floor on degenerate points -----------------------------------------------------------------

@pytest.mark.parametrize("points", ["identical", "collinear", "two distinct", "NaN"])
def test_align_to_floor_refuses_degenerate_points(addon, empty_scene, tmp_path, points):
    assert bpy.ops.worldmirror.import_result(filepath=str(synthetic_result(tmp_path / "r") / "result.json")) \
        == {"FINISHED"}
    root = next(o for o in bpy.data.objects if "wm_reconstruction" in o)
    cloud = next(o for o in root.children_recursive if o.get("wm_role") == "points")
    n = len(cloud.data.vertices)
    scattered = np.random.default_rng(0).normal(size=(n, 3))
    xyz = {"identical": np.ones((n, 3)), "collinear": np.outer(np.arange(n), [1.0, 2.0, 3.0]),
           "two distinct": np.repeat([[0.0, 0, 0], [1, 1, 1]], [1, n - 1], 0),
           "NaN": np.where(np.arange(n)[:, None] % 7 == 0, np.nan, scattered)}[points]
    cloud.data.attributes["position"].data.foreach_set("vector", xyz.astype(np.float32).ravel())
    cloud.data.update()
    matrix = np.array(root.matrix_world)
    bpy.context.view_layer.objects.active = cloud
    with pytest.raises(RuntimeError) as err:
        bpy.ops.worldmirror.align_to_floor()
    message = one_line(err)
    assert "cannot find a floor" in message and cloud.name in message
    assert np.array_equal(np.array(root.matrix_world), matrix)


# 5. Tampered result folders ---------------------------------------------------------------------------

def _edit_json(folder, change):
    meta = json.loads((folder / "result.json").read_text())
    (folder / "result.json").write_text(json.dumps(change(meta)))


def _edit_npz(folder, change):
    with np.load(folder / "result.npz") as data:
        arrays = {k: data[k] for k in data.files}
    change(arrays)
    np.savez(folder / "result.npz", **arrays)


TAMPERINGS = {
    "no result.npz": (lambda f: (f / "result.npz").unlink(), "result.npz"),
    "result.npz not a zip": (lambda f: (f / "result.npz").write_bytes(b"PK but no zip"), "not a readable"),
    "result.json not an object": (lambda f: (f / "result.json").write_text("[1, 2]"), "not a readable"),
    "names missing": (lambda f: _edit_json(f, lambda m: {k: v for k, v in m.items() if k != "names"}), "names"),
    "names not a list": (lambda f: _edit_json(f, lambda m: {**m, "names": 5}), "names must be"),
    "names too short": (lambda f: _edit_json(f, lambda m: {**m, "names": m["names"][:1]}), "expected [1"),
    "names too long": (lambda f: _edit_json(f, lambda m: {**m, "names": m["names"] * 2}), "expected [4"),
    "sources of another length": (lambda f: _edit_json(f, lambda m: {**m, "sources": [None]}), "sources"),
    "options not an object": (lambda f: _edit_json(f, lambda m: {**m, "options": "fast"}), "could not import"),
    "array missing": (lambda f: _edit_npz(f, lambda a: a.pop("K")), "not a readable"),
    "array unknown": (lambda f: _edit_npz(f, lambda a: a.update(extra=np.zeros(3))), "not a readable"),
    "K of a wrong shape": (lambda f: _edit_npz(f, lambda a: a.update(K=a["K"][:, :2])), "K has shape [2, 2, 3]"),
    "points of a wrong shape": (lambda f: _edit_npz(f, lambda a: a.update(points=a["points"][..., :2])), "points"),
    "mask not bool": (lambda f: _edit_npz(f, lambda a: a.update(mask=a["mask"].astype(np.int64))), "mask must be"),
    "images not uint8": (lambda f: _edit_npz(f, lambda a: a.update(images=a["images"] / 255.0)), "images must"),
    "text array": (lambda f: _edit_npz(f, lambda a: a.update(depth=np.array(["a"] * 2))), "depth must be"),
    "Gaussians of two lengths": (lambda f: _edit_npz(f, lambda a: a.update(gaussian_quats=a["gaussian_quats"][:2])),
                                 "gaussian_quats has shape [2, 4], expected [5, 4]"),
    "NaN camera": (lambda f: _edit_npz(f, lambda a: a["c2w"].__setitem__((1, 0, 0), np.nan)), "c2w has NaN"),
    "NaN points": (lambda f: _edit_npz(f, lambda a: a["points"].__setitem__((0, 0, 0), np.nan)), "NaN"),
}


@pytest.mark.parametrize("tampering", list(TAMPERINGS))
def test_tampered_result_is_refused_whole(addon, empty_scene, tmp_path, tampering):
    folder = synthetic_result(tmp_path / "result")
    change, expected = TAMPERINGS[tampering]
    change(folder)
    before, counts = scene_state(), data_counts()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.worldmirror.import_result(filepath=str(folder / "result.json"))
    message = one_line(err)
    assert str(folder) in message and expected in message, message
    assert scene_state() == before and data_counts() == counts


def test_untampered_synthetic_result_imports(addon, empty_scene, tmp_path):
    """The tampering tests start from a result that imports."""
    assert bpy.ops.worldmirror.import_result(filepath=str(synthetic_result(tmp_path / "r") / "result.json")) \
        == {"FINISHED"}
    root = next(o for o in bpy.data.objects if "wm_reconstruction" in o)
    roles = sorted(o["wm_role"] for o in root.children_recursive)
    assert root["wm_role"] == "root" and roles == ["depth", "depth", "gaussians", "points", "view_camera", "view_camera"]


# 6. No network without consent --------------------------------------------------------------------------

def _hub_cache(folder: Path, repo_id: str) -> Path:
    """A local Hugging Face cache holding the golden tiny model as ``repo_id``."""
    repo = folder / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo / "snapshots" / "0123456789abcdef"
    snapshot.mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("0123456789abcdef")
    (snapshot / "config.json").symlink_to(GOLDEN / "config.json")
    (snapshot / "model.safetensors").symlink_to(GOLDEN / "weights.safetensors")
    return folder


def test_hub_id_uses_only_the_local_cache_while_online_access_is_off(scene, prefs, tmp_path, monkeypatch):
    assert not bpy.app.online_access  # the bpy module runs offline, as Blender does by default
    monkeypatch.setenv("HF_HUB_CACHE", str(_hub_cache(tmp_path / "hub", "wm-test/tiny")))
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    prefs.model_source, prefs.hub_id = "HUB", "wm-test/not-cached"
    assert prefs.hub_offline and prefs.model_option() == ("wm-test/not-cached", True)
    before = scene_state()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.worldmirror.reconstruct()
    message = one_line(err)
    assert "local Hugging Face cache" in message, message
    assert "Online Access is off (Preferences > System > Network): a Hugging Face id can only be used from the " \
           "local cache; turn it on or choose a checkpoint folder" in message
    assert scene_state() == before
    prefs.hub_id = "wm-test/tiny"  # in the cache: it loads offline
    root = reconstruct(scene)
    assert json.loads(root["wm_reconstruction"])["model"]


# 7. Batch: --model, --out and --export-dir checked before the job; nothing half-written -----------------

def test_batch_model_is_a_hub_id_only_when_unmistakably_one(addon, tmp_path, monkeypatch):
    prefs = addon_module("preferences")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mymodels").mkdir()
    (tmp_path / "checkpoint").mkdir()
    assert prefs.model_choice("tencent/HunyuanWorld-Mirror") == ("HUB", "tencent/HunyuanWorld-Mirror")
    assert prefs.model_choice("checkpoint") == ("CHECKPOINT", str(tmp_path / "checkpoint"))
    for text in ("mymodels/worldmirror", "./owner/name", "/owner/name", "~/owner/name", "owner\\x/name",
                 "owner/name/", "owner/name/sub", "nothing-here"):
        with pytest.raises(ValueError, match=f"^no such folder: {re.escape(text)}$"):
            prefs.model_choice(text)


def _batch_argv(two_images, tmp_path, **overrides):
    options = {"--input": str(two_images), "--out": str(tmp_path / "result.blend"),
               "--model": bpy.context.preferences.addons[MODULE].preferences.checkpoint_path, **overrides}
    return [x for k, v in options.items() if v is not None for x in (k, v)]


@pytest.mark.parametrize("case", ["out is a folder", "out not .blend", "out under a file", "export not empty",
                                  "export is the input", "export is a file", "model mistyped"])
def test_batch_refuses_bad_targets_before_the_job(addon, empty_scene, two_images, tmp_path, own_tempdir, case):
    batch = addon_module("batch")
    (tmp_path / "folder.blend").mkdir()
    (tmp_path / "a-file").write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "old.ply").write_text("x")
    overrides, expected = {
        "out is a folder": ({"--out": str(tmp_path / "folder.blend")}, "is a folder"),
        "out not .blend": ({"--out": str(tmp_path / "result.txt")}, "ending in .blend"),
        "out under a file": ({"--out": str(tmp_path / "a-file" / "r.blend")}, "cannot write into"),
        "export not empty": ({"--export-dir": str(tmp_path / "full")}, "not an empty folder"),
        "export is the input": ({"--export-dir": str(two_images)}, "inside the input"),
        "export is a file": ({"--export-dir": str(tmp_path / "a-file")}, "not an empty folder"),
        "model mistyped": ({"--model": str(tmp_path / "full" / "worldmirror")}, "no such folder: "),
    }[case]
    listing = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    inputs = sorted(os.listdir(two_images))
    with pytest.raises(ValueError, match=expected):
        batch.main(_batch_argv(two_images, tmp_path, **overrides))
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == listing
    assert sorted(os.listdir(two_images)) == inputs
    assert len(bpy.data.objects) == 0  # no job ran


def test_batch_failure_after_exports_removes_them(addon, prefs, empty_scene, two_images, tmp_path):
    """The COLMAP export needs the point cloud: with it off the third export fails after two were written."""
    batch = addon_module("batch")
    empty_scene.worldmirror.import_points = False
    listing = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    argv = _batch_argv(two_images, tmp_path, **{"--out": str(tmp_path / "new" / "result.blend"),
                                                 "--export-dir": str(tmp_path / "exports" / "run1")})
    with pytest.raises(ValueError, match="no point cloud to export"):
        batch.main(argv)
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == listing  # nothing this run wrote


# 8. The zip of a dirty checkout --------------------------------------------------------------------------

DEVELOPMENT_ONLY_ENGINE = ("wm_core/training/", "wm_core/evaluation/", "wm_core/bench.py")


def test_zip_of_a_checkout_ships_no_build_artefacts(tmp_path):
    source = tmp_path / "checkout"
    source.mkdir()
    for name in ("blender_manifest.toml", "__init__.py", "README.md"):
        shutil.copy(REPO / name, source / name)
    for name in ("wm_core", "worldmirror_blender", "requirements", "configs"):
        shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    for stale in ("build/lib/wm_core/reconstruction.py", "dist/worldmirror-0.0.1.whl",
                  "worldmirror.egg-info/PKG-INFO", "data/synth/view.png", "runs/eval/metrics.json"):
        (source / stale).parent.mkdir(parents=True, exist_ok=True)
        (source / stale).write_text("stale")
    subprocess.run([str(REPO / "tools" / "blender"), "--command", "extension", "build", "--source-dir", str(source),
                    "--output-dir", str(tmp_path)], check=True, capture_output=True, text=True)
    (zip_path,) = tmp_path.glob("worldmirror-*.zip")
    names = zipfile.ZipFile(zip_path).namelist()
    assert "worldmirror_blender/build/scene.py" in names and "wm_core/contract.py" in names
    assert "wm_core/cli.py" in names and "wm_core/serve.py" in names  # the worker's commands
    assert "wm_core/render.py" in names  # the rasteriser of --refine-gaussians
    assert "requirements/worker.txt" in names  # what Set up runtime installs
    assert not [n for n in names if n.split("/")[0] in ("build", "dist", "data", "runs", "configs")
                or ".egg-info" in n or n.startswith(("requirements/bpy", "requirements/dev"))]
    assert not [n for n in names if n.startswith(DEVELOPMENT_ONLY_ENGINE)]


def test_every_row_names_a_test_of_this_module():
    for row in ROWS:
        name, _, param = row[-1].partition("[")
        assert callable(globals().get(name)), row
        assert not param or param.rstrip("]") in Path(__file__).read_text(), row
