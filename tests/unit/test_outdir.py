"""The output-folder policy (wm_core.outdir): replaces only a previous result, one run per folder,
nothing left behind by a failed or killed run, normal permissions."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from paths import REPO
from wm_core.outdir import OutputFolder, OutputFolderError
from wm_core.contract import RESULT_SCHEMA

def previous_result(folder):
    folder.mkdir(parents=True)
    (folder / "result.json").write_text(json.dumps({"schema": RESULT_SCHEMA}))
    (folder / "points.ply").write_bytes(b"old")
    return folder


def leftovers(parent):
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def test_a_new_folder_appears_complete_with_normal_permissions(tmp_path):
    out = tmp_path / "out"
    with OutputFolder(out) as folder:
        (folder.tmp / "result.json").write_text("{}")
        (folder.tmp / "depth").mkdir()
        assert not out.exists()
        folder.publish()
    assert (out / "result.json").is_file()
    umask = os.umask(0)
    os.umask(umask)
    assert (out.stat().st_mode & 0o777) == 0o777 & ~umask, "the result kept the temporary folder's 0700"
    assert ((out / "depth").stat().st_mode & 0o777) == 0o777 & ~umask
    assert leftovers(tmp_path) == []


def test_overwrite_refuses_a_folder_holding_anything_but_a_result(tmp_path):
    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "thesis.txt").write_text("three years")
    (thesis / "figures").mkdir()
    with pytest.raises(OutputFolderError, match="holds no result.json"):
        OutputFolder(thesis, overwrite=True).__enter__()
    (thesis / "result.json").write_text(json.dumps({"schema": RESULT_SCHEMA}))
    with pytest.raises(OutputFolderError, match="figures, thesis.txt, which no result writes"):
        OutputFolder(thesis, overwrite=True).__enter__()
    assert (thesis / "thesis.txt").read_text() == "three years" and (thesis / "figures").is_dir()
    assert leftovers(tmp_path) == []


def test_overwrite_refuses_a_result_of_another_tool_or_version(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.json").write_text(json.dumps({"schema": RESULT_SCHEMA + 1}))
    with pytest.raises(OutputFolderError, match="not a WorldMirror result of this version"):
        OutputFolder(out, overwrite=True).__enter__()
    (out / "result.json").write_text("{broken")
    with pytest.raises(OutputFolderError, match="cannot be read"):
        OutputFolder(out, overwrite=True).__enter__()


def test_a_protected_input_or_model_inside_the_target_is_refused(tmp_path):
    out = previous_result(tmp_path / "out")
    model = out / "depth" / "model"  # a name a result uses: the protect list still catches it
    model.mkdir(parents=True)
    with pytest.raises(OutputFolderError, match=f"holds the input {model}"):
        OutputFolder(out, overwrite=True, protect=[model]).__enter__()
    with pytest.raises(OutputFolderError, match="holds the input"):  # the input folder itself as --out
        OutputFolder(out, overwrite=True, protect=[out]).__enter__()
    assert model.is_dir()


def test_overwrite_replaces_a_previous_result_only_on_publish(tmp_path):
    out = previous_result(tmp_path / "out")
    with OutputFolder(out, overwrite=True) as folder:
        (folder.tmp / "result.json").write_text(json.dumps({"schema": RESULT_SCHEMA}))
        assert (out / "points.ply").read_bytes() == b"old"
        folder.publish()
    assert not (out / "points.ply").exists() and leftovers(tmp_path) == []
    with pytest.raises(RuntimeError):  # a failing run keeps the previous result
        with OutputFolder(out, overwrite=True) as folder:
            raise RuntimeError("the run failed")
    assert (out / "result.json").is_file() and leftovers(tmp_path) == []


def test_a_target_that_appears_meanwhile_is_not_replaced(tmp_path):
    out = tmp_path / "out"
    with OutputFolder(out) as folder:
        out.mkdir()  # another program; an empty folder that os.rename would silently replace
        (out / "theirs.txt").write_text("theirs")
        with pytest.raises(OutputFolderError, match="appeared while this run was writing"):
            folder.publish()
    assert (out / "theirs.txt").read_text() == "theirs" and leftovers(tmp_path) == []


def test_a_target_that_changed_meanwhile_is_checked_again(tmp_path):
    out = previous_result(tmp_path / "out")
    with OutputFolder(out, overwrite=True) as folder:
        (out / "notes.txt").write_text("written during the run")
        with pytest.raises(OutputFolderError, match="notes.txt"):
            folder.publish()
    assert (out / "notes.txt").is_file() and (out / "points.ply").read_bytes() == b"old"


def test_parents_created_by_a_failed_run_are_removed(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    with pytest.raises(RuntimeError):
        with OutputFolder(out):
            assert (tmp_path / "a" / "b").is_dir()
            raise RuntimeError("failed")
    assert list(tmp_path.iterdir()) == []


def test_the_file_system_root_and_dot_names_are_resolved_or_refused(tmp_path, monkeypatch):
    with pytest.raises(OutputFolderError, match="file system root"):
        OutputFolder("/").__enter__()
    work = previous_result(tmp_path / "work")
    monkeypatch.chdir(work)
    folder = OutputFolder(".", overwrite=True)
    assert folder.out == work  # "." is the folder itself, with its real name and parent


HOLD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    from wm_core.outdir import OutputFolder
    with OutputFolder({out!r}) as folder:
        print("holding", flush=True)
        time.sleep(60)
""")


def test_a_second_run_on_the_same_folder_is_refused_while_the_first_runs(tmp_path):
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-c", HOLD.format(root=str(REPO), out=str(out))], stdout=subprocess.PIPE,
                             text=True)
    try:
        assert first.stdout.readline().strip() == "holding"
        with pytest.raises(OutputFolderError, match=f"another WorldMirror run \\(process {first.pid}\\)"):
            OutputFolder(out).__enter__()
    finally:
        first.kill()
        first.wait()
    # Killed: its partial folder stays until the next run for this target sweeps it, with a note.
    assert any(".out.partial-" in name for name in leftovers(tmp_path))
    notes = []
    with OutputFolder(out, note=notes.append) as folder:
        folder.publish()
    assert len(notes) == 1 and "left by an earlier run" in notes[0], notes
    assert leftovers(tmp_path) == [], "the sweep or the lock left something behind"
