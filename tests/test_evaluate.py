"""python -m wm_core eval on a tiny analytic held-out split, with the tiny golden model."""

import json

import numpy as np

from test_training import make_dataset
from wm_core.evaluation.evaluate import PRIOR_SETS, evaluate, main


def test_eval_runs_every_prior_configuration_and_baselines(tmp_path, tiny_model_dir):
    data = make_dataset(tmp_path / "data")
    (data / "test").symlink_to(data / "train")  # any split folder in the layout
    out = tmp_path / "report"
    assert main(["--data", str(data), "--model", str(tiny_model_dir), "--out", str(out), "--views", "3",
                 "--size", "56"]) == 0
    results = json.loads((out / "metrics.json").read_text())
    assert set(results) == set(PRIOR_SETS) | {"baseline"}
    for name, row in results.items():
        assert {"auc30", "ate", "abs_rel", "delta_1_25", "normal_mean"} <= set(row), name
        assert all(np.isfinite(v) for v in row.values()), name
    # The baseline is what it claims: constant fronto-parallel normals match this plane exactly,
    # a flat depth is exact for a fronto-parallel plane.
    assert results["baseline"]["normal_mean"] < 1e-3 and results["baseline"]["abs_rel"] < 1e-6
    assert "| metric |" in (out / "metrics.md").read_text()
    assert (out / "plots" / "abs_rel.png").stat().st_size > 1000


def test_pose_prior_scores_predicted_cameras(tmp_path, tiny_model_dir):
    data = make_dataset(tmp_path / "data")
    with_prior = evaluate(data, "train", str(tiny_model_dir), views=3, prior_sets=("pose",), target_size=56)
    # Returned prior cameras would score a perfect AUC; the random model's predicted ones do not.
    assert with_prior["pose"]["auc30"] < 0.99
