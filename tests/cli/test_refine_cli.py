"""``reconstruct --refine-gaussians N`` end to end with the bundled demo model on three of
examples/images: the refined Gaussians are written and fit the views better; Ctrl-C during the
refinement keeps its state so far, a second Ctrl-C aborts with nothing written; bad counts are
refused before anything runs."""

import json
import os
import signal
import subprocess
import sys

import numpy as np

from paths import EXAMPLES, REPO
from wm_core.exporters import read_gaussians_ply
from wm_core.reconstruction import Reconstruction

IMAGES = sorted(EXAMPLES.glob("*.png"))[:3]


def start(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "wm_core", "reconstruct", *map(str, IMAGES), *map(str, args)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(REPO)})


def test_refined_gaussians_are_written_and_fit_the_views_better(tmp_path):
    proc = start("--out", tmp_path / "out", "--refine-gaussians", "4", "--formats", "gaussians", "--json-progress")
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    events = [json.loads(line) for line in out.splitlines()]
    refining = [e["fraction"] for e in events if e.get("stage") == "refining"]
    assert refining[0] == 0.0 and refining[-1] == 1.0 and 0.25 in refining  # per iteration batch
    report = json.loads((tmp_path / "out" / "result.json").read_text())["gaussian_refinement"]
    assert report["iterations"] == report["iterations_done"] == 4 and report["stopped"] is None
    assert report["psnr_after"] > report["psnr_before"] and report["loss_last"] < report["loss_first"]
    recon = Reconstruction.load(tmp_path / "out")
    assert len(recon.gaussian_means) == report["gaussians_after"] == events[-1]["num_gaussians"]
    ply = read_gaussians_ply(tmp_path / "out" / "gaussians.ply")
    np.testing.assert_allclose(ply["means"], recon.gaussian_means, atol=1e-6)


def test_ctrl_c_while_refining_keeps_the_state_so_far_and_a_second_aborts(tmp_path):
    proc = start("--out", tmp_path / "kept", "--refine-gaussians", "1000", "--formats", "gaussians", "--json-progress")
    for line in proc.stdout:  # ten iterations done
        event = json.loads(line)
        if event.get("stage") == "refining" and event["fraction"] >= 0.01:
            break
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    notes = [json.loads(line)["note"] for line in out.splitlines() if '"note"' in line]
    assert any("ending the Gaussian refinement here" in n for n in notes), notes
    report = json.loads((tmp_path / "kept" / "result.json").read_text())["gaussian_refinement"]
    assert 10 <= report["iterations_done"] < 1000 and f"stopped after iteration {report['iterations_done']}" in report["stopped"]
    assert len(Reconstruction.load(tmp_path / "kept").gaussian_means) == report["gaussians_after"]

    proc = start("--out", tmp_path / "aborted", "--refine-gaussians", "1000", "--json-progress")
    for line in proc.stdout:
        if json.loads(line).get("stage") == "refining":
            break
    proc.send_signal(signal.SIGINT)
    for line in proc.stdout:  # the first Ctrl-C was heard
        if "ending the Gaussian refinement" in line:
            break
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "interrupted; nothing was written" in json.loads(out.strip().splitlines()[-1])["error"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"]


def test_bad_refine_counts_and_no_gaussians_are_refused_before_anything_runs(tmp_path):
    for count in ("0", "-2", "1.5"):
        proc = start("--out", tmp_path / "out", "--refine-gaussians", count)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 2 and f"--refine-gaussians: expected a whole number >= 1, got '{count}'" in err, err
    proc = start("--out", tmp_path / "out", "--refine-gaussians", "5", "--no-gaussians")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "refine_gaussians needs the Gaussians" in err and "--no-gaussians" in err, err
    assert list(tmp_path.iterdir()) == []
