"""``python -m wm_core download VERSION FOLDER`` (``weights.download_official``, what the add-on's Get
model weights runs in the worker Python) against a local HTTP server standing in for the Hugging
Face hub (``HF_ENDPOINT``, tests/fake_hub.py) that serves the tiny golden models in the official
repositories' layouts, beside files a checkpoint does not need."""

import os
import subprocess
import sys

import pytest

import wm_core
from fake_hub import COMMIT, FakeHub
from golden import GOLDEN
from paths import REPO
from wm_core.contract import OFFICIAL_MODELS
from wm_core.weights import download_official

WM1, WM2 = GOLDEN / "public", GOLDEN / "wm2_public"
SUB = OFFICIAL_MODELS["worldmirror-2.0"].subfolder


def wm2_repo(config=WM2 / "config.json", weights=WM2 / "weights.safetensors"):
    """tencent/HY-World-2.0 as on the hub: the checkpoint in its subfolder, other models and files beside it."""
    return {OFFICIAL_MODELS["worldmirror-2.0"].hub_id: {
        "README.md": b"# HY-World 2.0\n", ".gitattributes": b"*.safetensors filter=lfs\n",
        f"{SUB}/config.json": config, f"{SUB}/model.safetensors": weights,
        "HY-Pano-2.0/config.json": b"{}", "HY-Pano-2.0/model.safetensors": b"not this one" * 100}}


def wm1_repo():
    return {OFFICIAL_MODELS["worldmirror-1.0"].hub_id: {
        "README.md": b"# HunyuanWorld-Mirror\n", "config.json": WM1 / "config.json",
        "model.safetensors": WM1 / "weights.safetensors", "assets/teaser.png": b"\x89PNG" * 50}}


@pytest.fixture
def serve(tmp_path):
    hubs = []

    def start(repos):
        hubs.append(FakeHub(repos))
        return hubs[-1]
    yield start
    for hub in hubs:
        hub.close()


def download(hub, version, folder, tmp_path):
    env = {**os.environ, "HF_ENDPOINT": hub.url, "HF_HOME": str(tmp_path / "hf_home"), "HF_HUB_DISABLE_TELEMETRY": "1"}
    env.pop("HF_HUB_OFFLINE", None)
    return subprocess.run([sys.executable, "-m", "wm_core", "download", version, str(folder)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("version, repo, files", [
    ("worldmirror-2.0", wm2_repo, {f"{SUB}/config.json": WM2 / "config.json",
                                   f"{SUB}/model.safetensors": WM2 / "weights.safetensors"}),
    ("worldmirror-1.0", wm1_repo, {"config.json": WM1 / "config.json",
                                   "model.safetensors": WM1 / "weights.safetensors"}),
])
def test_download_fetches_only_the_checkpoint_files_and_verifies_them(serve, tmp_path, version, repo, files):
    hub = serve(repo())
    target = tmp_path / "models" / OFFICIAL_MODELS[version].hub_id.split("/")[1]
    run = download(hub, version, target, tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    resolved = target / SUB if OFFICIAL_MODELS[version].subfolder else target
    assert run.stdout.strip().splitlines()[-1] == str(resolved)
    hub_id = OFFICIAL_MODELS[version].hub_id
    assert hub.fetched() == sorted(f"/{hub_id}/resolve/{COMMIT}/{path}" for path in files)
    for path, source in files.items():  # byte for byte what the hub served
        assert (target / path).read_bytes() == source.read_bytes(), path
    assert not (target / "README.md").exists() and not (target / "HY-Pano-2.0").exists()
    model = wm_core.load_pretrained(target)  # the repository root resolves to the checkpoint folder
    assert model.version == version


def test_download_refuses_a_checkpoint_of_the_other_version(serve, tmp_path):
    hub = serve(wm2_repo(config=WM1 / "config.json", weights=WM1 / "weights.safetensors"))
    run = download(hub, "worldmirror-2.0", tmp_path / "m", tmp_path)
    assert run.returncode == 1 and run.stdout == ""
    assert run.stderr.strip().splitlines()[-1] == (
        f"error: {tmp_path / 'm' / SUB / 'config.json'}: declares worldmirror-1.0, but tencent/HY-World-2.0 should "
        "hold worldmirror-2.0")


def test_download_refuses_truncated_weights(serve, tmp_path):
    hub = serve(wm2_repo(weights=(WM2 / "weights.safetensors").read_bytes()[:-4096]))
    run = download(hub, "worldmirror-2.0", tmp_path / "m", tmp_path)
    last = run.stderr.strip().splitlines()[-1]
    assert run.returncode == 1 and last.startswith(f"error: {tmp_path / 'm' / SUB / 'model.safetensors'}"), last
    assert "Traceback" not in run.stderr


def test_download_from_a_hub_without_the_repository_names_it(serve, tmp_path):
    hub = serve({})
    run = download(hub, "worldmirror-2.0", tmp_path / "m", tmp_path)
    last = run.stderr.strip().splitlines()[-1]
    assert run.returncode == 1 and last.startswith("error: could not download 'tencent/HY-World-2.0' ("), last
    assert "https://huggingface.co/tencent/HY-World-2.0/tree/main/HY-WorldMirror-2.0" in last
    assert hub.requests and hub.fetched() == []


def test_download_official_refuses_an_unknown_version_and_a_file_target(tmp_path):
    with pytest.raises(wm_core.CheckpointError, match="'worldmirror-3.0' is not an official model; expected one of "
                                                      "worldmirror-1.0, worldmirror-2.0"):
        download_official("worldmirror-3.0", tmp_path)
    (tmp_path / "file").write_text("x")
    with pytest.raises(wm_core.CheckpointError, match="not a folder"):
        download_official("worldmirror-2.0", tmp_path / "file")
