"""WorldMirror 2.0 in the add-on: Get model weights offers both official models (size and licence from
``contract.OFFICIAL_MODELS``) and downloads one from a local stand-in for the Hugging Face hub
(tests/fake_hub.py); the panel's version label, read without torch; the batch job with a 2.0
checkpoint in the Hugging Face layout (the repository folder and its ``HY-WorldMirror-2.0``
subfolder), built from the tiny 2.0 golden model."""

import json
import os
import shutil
import subprocess

import bpy
import numpy as np
import pytest

from addon import GOLDEN, MODULE, REPO, addon_module, tiny_model_dir
from fake_hub import FakeHub

EXAMPLES = REPO / "examples" / "images"
WM2 = GOLDEN.parent / "wm2_public"
SUB = "HY-WorldMirror-2.0"


@pytest.fixture
def prefs(addon):
    """The add-on preferences, restored after the test."""
    prefs = bpy.context.preferences.addons[MODULE].preferences
    names = ("model_source", "checkpoint_path", "hub_id")
    saved = {n: getattr(prefs, n) for n in names}
    yield prefs
    for n, value in saved.items():
        setattr(prefs, n, value)


@pytest.fixture(scope="module")
def wm2_repo(tmp_path_factory):
    """A 2.0 checkpoint as downloaded from tencent/HY-World-2.0: the repository folder holding the
    checkpoint subfolder (links to the tiny 2.0 golden model)."""
    root = tmp_path_factory.mktemp("models") / "HY-World-2.0"
    (root / SUB).mkdir(parents=True)
    (root / SUB / "config.json").symlink_to(WM2 / "config.json")
    (root / SUB / "model.safetensors").symlink_to(WM2 / "weights.safetensors")
    return root


@pytest.fixture
def online(addon):
    """Blender's Online Access switched on for the test (the bpy module starts offline)."""
    system = bpy.context.preferences.system
    system.use_online_access = True
    assert bpy.app.online_access
    yield
    system.use_online_access = False


def root_metadata(root) -> dict:
    return json.loads(root["wm_reconstruction"])


# 1. Get model weights ----------------------------------------------------------------------------------

def test_get_model_weights_offers_both_official_models_with_their_terms(addon):
    preferences, contract = addon_module("preferences"), addon_module("core").contract
    prop = bpy.ops.worldmirror.get_model_weights.get_rna_type().properties["model"]
    assert [item.identifier for item in prop.enum_items] == list(contract.OFFICIAL_MODELS) == [
        "worldmirror-1.0", "worldmirror-2.0"]
    assert prop.default == "worldmirror-2.0"
    for model in contract.OFFICIAL_MODELS.values():
        lines = preferences.download_notice(model, width=100)
        assert all(len(line) <= 100 for line in lines)
        shown = " ".join(lines)  # wrapped at spaces: every fact appears whole
        for fact in (model.label, model.download_size, model.licence, model.url):
            assert fact in shown, fact
        assert preferences.official_source(model) in shown
    assert preferences.official_source(contract.OFFICIAL_MODELS["worldmirror-2.0"]) == \
        "tencent/HY-World-2.0/HY-WorldMirror-2.0"
    assert not hasattr(preferences, "OFFICIAL_MODEL_NOTE")  # the facts live in the contract only


def test_get_model_weights_refuses_without_licence_or_online_access(prefs):
    assert not bpy.app.online_access
    before = prefs.model_source, prefs.checkpoint_path
    with pytest.raises(RuntimeError, match="accept the licence terms first: WorldMirror 2.0: tencent/HY-World-2.0/"):
        bpy.ops.worldmirror.get_model_weights(model="worldmirror-2.0")
    with pytest.raises(RuntimeError, match=r"online access is disabled in Blender's preferences \(System > Network\)"):
        bpy.ops.worldmirror.get_model_weights(model="worldmirror-1.0", accept_licence=True)
    assert (prefs.model_source, prefs.checkpoint_path) == before


def test_get_model_weights_downloads_the_2_0_subfolder_and_selects_it(prefs, online, tmp_path, monkeypatch):
    hub = FakeHub({"tencent/HY-World-2.0": {
        "README.md": b"# HY-World 2.0\n", f"{SUB}/config.json": WM2 / "config.json",
        f"{SUB}/model.safetensors": WM2 / "weights.safetensors", "HY-Pano-2.0/model.safetensors": b"other" * 200}})
    monkeypatch.setenv("HF_ENDPOINT", hub.url)  # the worker Python inherits Blender's environment
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    preferences = addon_module("preferences")
    target = preferences.download_folder(addon_module("core").contract.OFFICIAL_MODELS["worldmirror-2.0"])
    try:
        prefs.model_source = "BUNDLED"
        with pytest.raises(RuntimeError, match="download failed: error: could not download "
                                               "'tencent/HunyuanWorld-Mirror' \\(RepositoryNotFoundError"):
            bpy.ops.worldmirror.get_model_weights(model="worldmirror-1.0", accept_licence=True)
        assert prefs.model_source == "BUNDLED"  # a failed download changes no preference
        assert bpy.ops.worldmirror.get_model_weights(model="worldmirror-2.0", accept_licence=True) == {"FINISHED"}
    finally:
        hub.close()
    assert target.name == "HY-World-2.0" and target.parent.name == "models"
    assert (prefs.model_source, prefs.checkpoint_path) == ("CHECKPOINT", str(target / SUB))
    assert (target / SUB / "model.safetensors").read_bytes() == (WM2 / "weights.safetensors").read_bytes()
    assert [p.rsplit("/", 2)[-2:] for p in hub.fetched()] == [[SUB, "config.json"], [SUB, "model.safetensors"]]
    assert not (target / "README.md").exists() and not (target / "HY-Pano-2.0").exists()
    assert addon_module("model_info").model_label(prefs) == "WorldMirror 2.0"
    shutil.rmtree(target)


# 2. The version label ----------------------------------------------------------------------------------

def test_version_label_of_each_model_choice(prefs, wm2_repo, tmp_path):
    label = addon_module("model_info").model_label
    prefs.model_source = "BUNDLED"
    assert label(prefs) == "WorldMirror 1.0 (demo)"
    prefs.model_source = "CHECKPOINT"
    for folder, expected in ((wm2_repo, "WorldMirror 2.0"), (wm2_repo / SUB, "WorldMirror 2.0"),
                             (tiny_model_dir(tmp_path / "wm1"), "WorldMirror 1.0")):
        prefs.checkpoint_path = str(folder)
        assert label(prefs) == expected, folder
    prefs.checkpoint_path = str(tmp_path / "empty")
    (tmp_path / "empty").mkdir()
    assert label(prefs) == f"version unknown: no config.json (or config.yaml) in {tmp_path / 'empty'}"
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{not json")
    prefs.checkpoint_path = str(tmp_path / "bad")
    assert label(prefs).startswith(f"version unknown: {tmp_path / 'bad' / 'config.json'}: not valid JSON")
    prefs.model_source = "HUB"
    for hub_id, expected in (("tencent/HY-World-2.0", "WorldMirror 2.0"),
                             ("tencent/HunyuanWorld-Mirror", "WorldMirror 1.0"),
                             ("someone/finetuned-mirror", "version known after the first run")):
        prefs.hub_id = hub_id
        assert label(prefs) == expected


def test_version_label_follows_the_config_file_that_counts(prefs, tmp_path):
    """Cached per configuration file and mtime: a config appearing in the repository folder itself
    (which then is the checkpoint) or an edited one is read afresh."""
    info = addon_module("model_info")
    repo = tmp_path / "HY-World-2.0"
    (repo / SUB).mkdir(parents=True)
    wm2 = (WM2 / "config.json").read_text()
    (repo / SUB / "config.json").write_text(wm2)
    prefs.model_source, prefs.checkpoint_path = "CHECKPOINT", str(repo)
    assert info.model_label(prefs) == "WorldMirror 2.0"
    (repo / "config.json").write_text((GOLDEN / "config.json").read_text())  # the tiny 1.0 model's
    assert info.model_label(prefs) == "WorldMirror 1.0"
    assert info.declared(repo).version == "worldmirror-1.0"
    stat = (repo / "config.json").stat()
    (repo / "config.json").write_text(wm2)
    os.utime(repo / "config.json", ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # a later edit
    assert info.model_label(prefs) == "WorldMirror 2.0"


# 3. The batch job with a 2.0 checkpoint folder -------------------------------------------------------------

@pytest.mark.edges
@pytest.mark.parametrize("where", ["repository folder", "checkpoint subfolder"])
def test_batch_reconstructs_with_a_2_0_checkpoint(addon, prefs, empty_scene, wm2_repo, tmp_path, monkeypatch, where):
    scene_build = addon_module("build.scene")
    imported = []
    original = scene_build.import_reconstruction

    def keep_result(context, result_dir, name, options=scene_build.ImportOptions()):
        """What the worker wrote, kept before the run's work folder goes; the import itself unchanged."""
        with np.load(result_dir / "result.npz") as arrays:
            kept = int(arrays["mask"].sum())
        imported.append((json.loads((result_dir / "result.json").read_text()), kept))
        return original(context, result_dir, name, options)

    monkeypatch.setattr(scene_build, "import_reconstruction", keep_result)
    model = wm2_repo if where == "repository folder" else wm2_repo / SUB
    argv = ["--input", str(EXAMPLES), "--out", str(tmp_path / "result.blend"), "--model", str(model),
            "--python-exe", os.environ["WORLDMIRROR_PYTHON"]]
    assert addon_module("batch").main(argv) == 0
    assert prefs.model_source == "CHECKPOINT" and prefs.checkpoint_path == str(model)
    ((result, kept),) = imported
    assert result["model"]["version"] == "worldmirror-2.0"
    assert result["model"]["source"] == str(model)
    root = bpy.context.scene.worldmirror.result
    assert root_metadata(root)["model"] == result["model"]
    assert addon_module("model_info").recorded_model_label(root) == "WorldMirror 2.0"
    scene_model = addon_module("scene_model")
    (points,) = scene_model.children_with_role(root, "points")
    assert len(points.data.vertices) == kept  # every pixel the 2.0 filters kept (random weights: few or none)
    cameras = scene_model.view_cameras(root)
    assert [c["wm_view_index"] for c in cameras] == list(range(len(os.listdir(EXAMPLES))))
    assert len({tuple(c.matrix_world.translation) for c in cameras}) == len(cameras)  # posed, not stacked
    assert len(scene_model.children_with_role(root, "shot_camera")) == 1
    assert (tmp_path / "result.blend").is_file()


@pytest.mark.edges
def test_batch_command_line_with_a_2_0_repository_folder(addon, wm2_repo, tmp_path):
    """blender -b --python <extension>/worldmirror_blender/batch.py -- --model <the repository folder>"""
    batch = addon.__file__.rpartition("/")[0] + "/worldmirror_blender/batch.py"
    cmd = [str(REPO / "tools" / "blender"), "-b", "--python", batch, "--", "--input", str(EXAMPLES),
           "--out", str(tmp_path / "result.blend"), "--model", str(wm2_repo),
           "--python-exe", os.environ["WORLDMIRROR_PYTHON"]]
    run = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ), timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "result.blend"))
    (root,) = [o for o in bpy.data.objects if o.get("wm_role") == "root"]
    assert root_metadata(root)["model"] == {"version": "worldmirror-2.0", "source": str(wm2_repo)}
    assert addon_module("model_info").recorded_model_label(root) == "WorldMirror 2.0"
    assert len([o for o in root.children_recursive if o.get("wm_role") == "view_camera"]) == len(os.listdir(EXAMPLES))
    assert [o.type for o in root.children_recursive if o.get("wm_role") == "points"] == ["MESH"]
    bpy.ops.wm.read_homefile(use_empty=True)
