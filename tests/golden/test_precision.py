"""The bf16 fast path against the fp32 reference, the memory guard and geometry-only runs."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import golden
from paths import REPO
import wm_core
from wm_core import precision
from wm_core.config import parse_config
from wm_core.memory import MemoryBudgetError, activation_bytes, check_fits, head_chunk
from wm_core import ReconstructionError, reconstruct

CPU = torch.device("cpu")

IMAGES = [np.random.default_rng(i).uniform(0, 1, (84, 112, 3)).astype(np.float32) for i in range(3)]


@pytest.mark.parametrize("set_name, case_file", [("public", "cases_n3_all.npz"), ("public_conv", "cases_n2_all.npz")])
def test_bf16_stays_close_to_the_official_outputs(set_name, case_file, tmp_path):
    """Weights stored in bf16 straight from the checkpoint, the sensitive layers in fp32, outputs fp32."""
    fast = wm_core.load_pretrained(golden.hf_layout(tmp_path / set_name, set_name), dtype=torch.bfloat16)
    assert fast.visual_geometry_transformer.frame_blocks[0].attn.qkv.weight.dtype == torch.bfloat16
    cam = fast.cam_head  # trunk weights bf16; its norms, embeddings and predictor fp32
    assert cam.refine_net[0].attn.qkv.weight.dtype == torch.bfloat16 and cam.refine_net[0].norm1.weight.dtype == torch.float32
    assert all(p.dtype == torch.float32 for m in (cam.param_embed, cam.adapt_norm_gen, cam.param_predictor, cam.token_norm)
               for p in m.parameters())
    assert fast.depth_head.scratch.output_conv2[-1].weight.dtype == torch.float32  # the last 1x1 conv
    case = golden.load_case(set_name, case_file)
    with torch.no_grad():
        out = fast(golden.views_of(case), golden.flags_of(case))
        levels = fast.visual_geometry_transformer(golden.views_of(case)["img"].float(), {})
    # the heads' levels in bf16, the last one (the camera head's input) in fp32
    assert [t.dtype for t in levels] == [torch.bfloat16] * (len(levels) - 1) + [torch.float32]
    for key in ("depth", "pts3d", "normals", "camera_params", "gs_depth"):
        ref = torch.from_numpy(case[f"out_{key}"])
        assert out[key].dtype == torch.float32
        rel = ((out[key] - ref).norm() / ref.norm()).item()
        assert 0 < rel < 0.02, (key, rel)  # close to fp32, and really computed in bf16
    assert out["splats"][0]["means"].dtype == torch.float32


def test_precision_switches_back_to_the_exact_reference(tmp_path):
    model = wm_core.load_pretrained(golden.hf_layout(tmp_path / "m"), dtype=torch.bfloat16)
    model.set_precision(torch.float32)
    model.load_state_dict(golden.model("public").state_dict())
    case = golden.load_case("public", "cases_n3_all.npz")
    with torch.no_grad():
        out = model(golden.views_of(case), golden.flags_of(case))
    np.testing.assert_allclose(out["depth"].numpy(), case["out_depth"], rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="float32 or torch.bfloat16"):
        model.set_precision(torch.float16)


def test_reconstruct_in_bf16_records_it_and_matches_fp32(tiny_model_dir):
    ref = reconstruct(IMAGES, model=str(tiny_model_dir), dtype="fp32")
    fast = reconstruct(IMAGES, model=str(tiny_model_dir), dtype="bf16")
    assert fast.info["options"]["dtype"] == "bf16" and ref.info["options"]["dtype"] == "fp32"
    rel = np.abs(fast.depth - ref.depth) / ref.depth
    assert np.median(rel) < 0.01
    emulated = not precision.bf16_is_native(CPU)  # the same probe reconstruct asks
    assert fast.info["notes"] == ([precision.emulation_note(CPU)] if emulated else []) and ref.info["notes"] == []
    auto = reconstruct(IMAGES, model=str(tiny_model_dir), dtype="auto")
    assert auto.info["options"]["dtype"] == ("fp32" if emulated else "bf16") and auto.info["notes"] == []
    with pytest.raises(ReconstructionError, match="choose from"):
        reconstruct("/no/such/folder", model=str(tiny_model_dir), dtype="fp16")  # refused before the inputs


def test_geometry_only_skips_the_gaussians(tiny_model_dir, tmp_path):
    r = reconstruct(IMAGES, model=str(tiny_model_dir), gaussians=False)
    assert r.gaussian_means.shape == (0, 3) and r.gaussian_sh_dc.shape == (0, 3) and r.mask.any()
    from wm_core.reconstruction.result import write_outputs

    write_outputs(r, tmp_path / "out", ["points", "gaussians", "cameras"])
    assert (tmp_path / "out" / "points.ply").is_file() and not (tmp_path / "out" / "gaussians.ply").exists()


def test_memory_estimate_is_linear_in_views_and_heads_chunk_to_a_budget():
    cfg = parse_config({})  # the full-size architecture: no weights needed
    a, b, c = (activation_bytes(cfg, "bf16", n, 378, 518, gaussians=False, chunk=4) for n in (8, 16, 24))
    assert a < b < c and (c - b) == (b - a)  # the same cost per view, whatever the count
    assert head_chunk("bf16", 378, 518, 64, budget=2**30) < head_chunk("bf16", 378, 518, 64, budget=2**33)
    assert head_chunk("bf16", 378, 518, 64, budget=1) == 1 and head_chunk("bf16", 378, 518, 2, budget=2**40) == 2
    assert activation_bytes(cfg, "fp32", 16, 378, 518) > activation_bytes(cfg, "bf16", 16, 378, 518)


def test_memory_guard_names_the_largest_view_count_that_fits(tiny_model_dir):
    model = wm_core.load_pretrained(tiny_model_dir)
    cfg = model.config
    per_three = activation_bytes(cfg, "fp32", 3, 84, 112)
    check_fits(cfg, "fp32", 3, 84, 112, torch.device("cpu"), limit=2 * per_three)  # fits: no error
    with pytest.raises(MemoryBudgetError) as e:
        check_fits(cfg, "fp32", 3, 84, 112, torch.device("cpu"),
                   limit=int(activation_bytes(cfg, "fp32", 2, 84, 112) / 0.9) + 1)
    assert "3 views at 112x84 in fp32" in str(e.value) and "at most 2 views fit" in str(e.value)
    assert "--dtype bf16" in str(e.value)
    with pytest.raises(MemoryBudgetError, match="at most"):  # reconstruct checks before the forward pass
        reconstruct(IMAGES, model=model, target_size=112,
                    memory_limit_gib=(activation_bytes(cfg, "fp32", 2, 84, 112) / 0.9 + 1) / 2**30)


def test_memory_guard_before_loading_counts_the_weights_and_the_decoded_images():
    cfg = parse_config({})
    need = activation_bytes(cfg, "fp32", 4, 378, 518)
    check_fits(cfg, "fp32", 4, 378, 518, torch.device("cpu"), limit=int(2 * need))
    with pytest.raises(MemoryBudgetError, match=r"with 1\.0 GiB of weights and decoded images"):
        check_fits(cfg, "fp32", 4, 378, 518, torch.device("cpu"), limit=int(need / 0.9) + 2**28, weights=2**29,
                   images=2**29)


@pytest.mark.slow  # tools/test.sh --fast leaves it out
def test_bench_compares_both_precisions_in_one_run(tmp_path, capsys):
    from wm_core.bench import main

    out = tmp_path / "bench.json"
    assert main(["--model", "default", "--views", "1", "--height", "56", "--width", "70", "--repeats", "1",
                 "--accuracy-models", "default", "--accuracy-views", "2", "--accuracy-inputs", "2",
                 "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    times = [r for r in rows if r["kind"] == "time"]
    assert sorted(r["precision"] for r in times) == ["bf16", "fp32"]
    assert all(r["seconds"] > 0 and r["peak_gib"] > 0 and not r["cold"] for r in times)
    fast, official = [r for r in rows if r["kind"] == "accuracy"]
    assert fast["path"].startswith("bf16") and official["path"].startswith("official")
    for acc in (fast, official):  # both really differ from fp32, and stay close to it, on both input sets
        assert len(acc["depth_rel_mean_all"]) == 2 and acc["depth_rel_mean"] <= acc["depth_rel_mean_worst"]
        assert 0 < acc["depth_rel_mean"] < 0.02 and acc["points_rel_extent"] < 0.05 and acc["rotation_deg_max"] < 2
    assert fast["depth_rel_mean_all"][0] != fast["depth_rel_mean_all"][1]  # two different input sets
    printed = capsys.readouterr().out
    bf16 = "bf16" if precision.bf16_is_native(CPU) else "bf16 (emulated)"
    assert f"| default | 1.0 | 1 | 70x56 | {bf16} |" in printed and "| default | 1.0 | official GPU recipe" in printed
    assert "vs 1.0" not in printed and "bench: 2 timed rows" in printed  # one version: no 2.0-vs-1.0 column
    assert [r["fused_linear_gelu"] for r in sorted(times, key=lambda r: r["precision"])] == \
        [precision.fused_linear_gelu_runs(), False]


@pytest.mark.slow  # tools/test.sh --fast leaves it out
def test_bench_times_worldmirror_2_next_to_1_in_one_run(tmp_path, capsys, tiny_model_dir):
    """--model-version 2.0: the 2.0 model at each size and the 1.0 baseline, fp32 and bf16, one table
    (here the tiny golden 2.0 and 1.0 models at tiny sizes stand in for the full-size ones)."""
    from wm_core.bench import main

    wm2 = golden.hf_layout(tmp_path / "wm2", "wm2_public")
    out = tmp_path / "bench.json"
    assert main(["--model-version", "2.0", "--model", str(wm2), "--baseline", str(tiny_model_dir), "--sizes", "98x70",
                 "56x42", "--width", "70", "--height", "56", "--views", "2", "1", "--repeats", "1", "--skip-after", "0",
                 "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert all(r["kind"] == "time" for r in rows)  # no accuracy rows by default for 2.0
    skipped = [r for r in rows if "skipped" in r]  # --skip-after 0: every 1-view row was slower than that
    assert sorted((r["version"], r["width"], r["precision"], r["views"]) for r in skipped) == sorted(
        (v, w, p, 2) for v, w in (("2.0", 98), ("2.0", 56), ("1.0", 70)) for p in ("fp32", "bf16"))
    rows = [r for r in rows if "skipped" not in r]
    assert all(r["views"] == 1 for r in rows)
    grid = sorted((r["version"], r["width"], r["height"], r["precision"]) for r in rows)
    assert grid == sorted((v, w, h, p) for v, w, h in (("2.0", 98, 70), ("2.0", 56, 42), ("1.0", 70, 56))
                          for p in ("fp32", "bf16"))
    params = {r["version"]: r["parameters"] for r in rows}
    assert params == {"2.0": sum(p.numel() for p in golden.model("wm2_public").parameters()),
                      "1.0": sum(p.numel() for p in golden.model("public").parameters())}
    assert all(r["seconds"] > 0 and r["peak_gib"] > 0 and r["estimate_gib"] > 0 and not r["cold"] for r in rows)
    printed = capsys.readouterr().out
    assert "bench: 12 timed rows" in printed and "(at most 24 forwards in all)" in printed
    assert f"| {wm2} | 2.0 | 2 | 98x70 | fp32 | cpu | - | skipped (" in printed
    assert "| model | version | views | size |" in printed and "| vs 1.0 |" in printed
    bf16 = "bf16" if precision.bf16_is_native(CPU) else "bf16 (emulated)"
    for version, size in (("2.0", "98x70"), ("2.0", "56x42"), ("1.0", "70x56")):
        assert f"| {wm2 if version == '2.0' else tiny_model_dir} | {version} | 1 | {size} | {bf16} |" in printed
    # a 1.0 checkpoint given as the 2.0 model is refused, reported in the table, and the run says it failed
    assert main(["--model-version", "2.0", "--model", str(tiny_model_dir), "--baseline", "none", "--sizes", "56x42",
                 "--views", "1", "--precisions", "fp32", "--repeats", "0", "--json", str(out)]) == 1
    (row,) = json.loads(out.read_text())
    assert "a WorldMirror 1.0 model, not 2.0" in row["failed"] and "seconds" not in row
    assert f"| {tiny_model_dir} | 2.0 | 1 | 56x42 | fp32 | cpu | - | failed: " in capsys.readouterr().out


def test_bench_random_full_model_takes_the_version():
    """The full-size architectures the bench times (built on the meta device: no weights allocated)."""
    from wm_core.bench import random_full_model

    wm1, wm2 = (random_full_model(torch.float32, "meta", v) for v in ("1.0", "2.0"))
    assert (wm1.config.version, wm2.config.version) == ("worldmirror-1.0", "worldmirror-2.0")
    assert sum(p.numel() for p in wm2.parameters()) == 1_263_337_068
    assert sum(p.numel() for p in wm1.parameters()) == 1_263_337_002
    assert wm2.config.aggregator.normalized_rope and not wm1.config.aggregator.normalized_rope
    assert wm2.config.enable_depth_mask and not wm1.config.enable_depth_mask
    assert random_full_model(torch.bfloat16, "meta", "2.0").compute_dtype == torch.bfloat16


def test_fused_linear_gelu_matches_linear_then_gelu():
    """bf16 CPU inference takes oneDNN's fused linear+GELU where the probe saw it run; training,
    fp32 and CPUs where it cannot run take the plain ops."""
    from wm_core.layers.mlp import linear_gelu, uses_fused_linear_gelu

    torch.manual_seed(0)
    lin = torch.nn.Linear(64, 256).to(torch.bfloat16)
    x = torch.randn(2, 10, 64).to(torch.bfloat16)  # a bf16 model's activations are bf16
    with torch.no_grad():
        assert uses_fused_linear_gelu(lin) == precision.fused_linear_gelu_runs()
        fused = linear_gelu(x, lin)
        exact = torch.nn.functional.gelu(torch.nn.functional.linear(x, lin.weight, lin.bias).float())
        assert not uses_fused_linear_gelu(torch.nn.Linear(64, 256))  # fp32: the reference ops
    assert fused.dtype == torch.bfloat16 and fused.shape == (2, 10, 256)
    assert ((fused.float() - exact).abs() <= 0.01 * exact.abs() + 1e-2).all()
    assert not uses_fused_linear_gelu(lin)  # autograd on: plain ops (the fused kernel has no backward)


def _run(code_or_args, env_extra, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO), **env_extra)
    return subprocess.run([sys.executable, *code_or_args], cwd=REPO, env=env, capture_output=True, text=True, **kw)


def test_bf16_falls_back_to_the_plain_ops_where_the_fused_kernel_cannot_run(tmp_path):
    """oneDNN limited to AVX2 (what an AVX2-only CPU gives it) cannot create the bf16 kernel: the probe
    says so, and a bf16 reconstruction still runs, on the plain ops, instead of crashing."""
    avx2 = {"ONEDNN_MAX_CPU_ISA": "AVX2"}
    report = _run(["-c", "import json; from wm_core import precision; print(json.dumps(precision.runtime_report()))"],
                  avx2)
    assert report.returncode == 0, report.stderr
    cpu = json.loads(report.stdout)["cpu"]
    assert cpu["fused_linear_gelu"] is False and cpu["auto"] == ("bf16" if cpu["bf16_native"] else "fp32")
    import cv2

    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), rng.integers(0, 255, (84, 112, 3), dtype=np.uint8))
    out = _run(["-m", "wm_core", "reconstruct", str(tmp_path), "--out", str(tmp_path / "o"), "--dtype", "bf16",
                "--formats"], avx2)
    assert out.returncode == 0, out.stderr
    info = json.loads((tmp_path / "o" / "result.json").read_text())
    assert info["options"]["dtype"] == "bf16"
    assert len(info["notes"]) == (0 if cpu["bf16_native"] else 1)  # emulated bf16 is said, in one line
    assert all(f"note: {note}\n" in out.stderr and note.startswith("bf16 is emulated") for note in info["notes"])


def test_precision_choices_and_the_runtime_report():
    assert precision.resolve("auto", CPU) == ("bf16" if precision.bf16_is_native(CPU) else "fp32")
    assert precision.resolve("fp32", CPU) == "fp32"
    assert precision.DTYPES[precision.resolve("bf16", CPU)] == torch.bfloat16
    assert (precision.emulation_note(CPU) is None) == precision.bf16_is_native(CPU)
    with pytest.raises(precision.PrecisionError, match="choose from"):
        precision.resolve("fp16", CPU)
    report = precision.runtime_report()["cpu"]
    assert report == {"auto": precision.resolve("auto", CPU), "bf16_native": precision.bf16_is_native(CPU),
                      "fused_linear_gelu": precision.fused_linear_gelu_runs()}
