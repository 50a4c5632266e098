"""``python -m wm_core eval``: the paper's metrics on a dataset in the layout of
wm_core/training/data.py (e.g. the held-out split of tools/synth.py), through ``wm_core.reconstruct``,
without priors and with each prior, next to trivial baselines.

Per scene, ``--views`` frames evenly spread over the scene are reconstructed. Scoring: cameras on
the model's PREDICTED cameras (pose_output "aligned", intrinsics "predicted" — never the returned
priors): RRA/RTA/AUC@30 over all pairs, ATE and RPE after a Sim(3) alignment; depth per frame
after the official L1-IRLS scale alignment (AbsRel, δ<1.25); normals in the camera frame (mean,
median, % under 11.25/22.5/30°); point maps after Umeyama + ICP (accuracy, completeness); novel
views: the frames between the reconstructed ones (never seen by the model) rendered from the
predicted Gaussians with their ground-truth cameras, after the similarity that maps the predicted
cameras of the reconstructed frames onto their ground truth (PSNR, SSIM on the processed grid;
LPIPS-AlexNet when its weights are on the machine, and the run prints whether).
Baselines: a flat plane at the median depth (constant depth, aligned the same way), identity
poses, constant fronto-parallel normals (0, 0, -1), random Gaussians (as many as predicted,
uniform in the predicted ones' bounding box, random colours and orientations). Writes ``metrics.json``, ``metrics.md`` and one
bar chart per metric (``plots/<metric>.png``). With ``--mesh``, ``surfaces.md``: the three surfaces
of ``surfaces.py`` scored against the true surface; with ``--refine-gaussians N ...``,
``refinement.md``: the novel views after N iterations of Gaussian refinement (``evaluate_refinement``)
with the refinement's wall time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..geometry import Similarity, ViewTransform, fit_similarity
from ..imageio import read_image
from ..preprocess import inside_image, resample_depth, resample_image, view_transform
from ..training.data import frame_count, scene_dirs
from . import metrics

PRIOR_SETS = {"none": {}, "pose": {"poses": True}, "depth": {"depth": True}, "intrinsics": {"intrinsics": True},
              "all": {"poses": True, "depth": True, "intrinsics": True}}
REPORTED = ("auc30", "rra15", "rta15", "ate", "rpe_trans", "abs_rel", "delta_1_25", "normal_mean", "normal_median",
            "normal_11_25", "normal_22_5", "normal_30", "acc", "comp", "psnr", "ssim", "lpips")
LOWER_IS_BETTER = {"ate", "rpe_trans", "abs_rel", "normal_mean", "normal_median", "acc", "comp", "lpips"}


def load_scene(scene: Path, views: int) -> dict:
    """Ground truth of ``views`` frames evenly spread over the scene, and under "novel" the frames
    between them (images and cameras only: the model never sees them)."""
    count = frame_count(scene)
    frames = np.unique(np.linspace(0, count - 1, views).round().astype(int))
    novel = [f for f in range(frames[0], frames[-1]) if f not in set(frames)]

    def cams(fs):
        c = [np.load(scene / f"{f:06d}_cam.npz") for f in fs]
        return {"K": np.stack([x["intrinsics"] for x in c]), "c2w": np.stack([x["pose"] for x in c])} if c else {}

    normal = lambda f: np.load(scene / f"{f:06d}_normal.npy") if (scene / f"{f:06d}_normal.npy").is_file() else None
    return {"images": [read_image(scene / f"{f:06d}_rgb.png") for f in frames],
            "depth": [np.load(scene / f"{f:06d}_depth.npy") for f in frames],
            "normals": [normal(f) for f in frames], **cams(frames),
            "novel": {"images": [read_image(scene / f"{f:06d}_rgb.png") for f in novel], **cams(novel)}}


def _gt_on_grid(recon, gt_maps, channels: int):
    out = []
    for i, m in enumerate(gt_maps):
        w, h = (int(v) for v in recon.original_sizes[i])
        tf = view_transform(w, h, recon.processed_size, recon.info["options"]["mode"], recon.info["options"]["target_size"])
        m = m[..., None] if channels == 1 else m
        out.append(np.stack([resample_depth(m[..., c], tf, w, h) for c in range(channels)], axis=-1))
    return np.stack(out)


def score(recon, gt: dict, pred_depth=None, pred_c2w=None, pred_normals=None) -> dict:
    """Every reported metric of one scene for a reconstruction (or baseline overrides)."""
    depth_gt = _gt_on_grid(recon, gt["depth"], 1)[..., 0]
    pred_depth = recon.depth if pred_depth is None else pred_depth
    pred_c2w = recon.c2w if pred_c2w is None else pred_c2w
    pred_normals = recon.normals_cam if pred_normals is None else pred_normals
    rot, trans = metrics.relative_pose_errors(pred_c2w, gt["c2w"])
    accuracy = metrics.rra_rta(rot, trans, thresholds=(15,))
    out = {"auc30": metrics.pose_auc(rot, trans, 30), "rra15": accuracy["rra@15"], "rta15": accuracy["rta@15"],
           "ate": metrics.ate(pred_c2w, gt["c2w"]), "rpe_trans": metrics.rpe(pred_c2w, gt["c2w"])[0]}
    d = [metrics.depth_metrics(p, g, align="irls") for p, g in zip(pred_depth, depth_gt)]
    out["abs_rel"] = float(np.nanmean([x["abs_rel"] for x in d]))
    out["delta_1_25"] = float(np.nanmean([x["delta_1_25"] for x in d]))
    if all(n is not None for n in gt["normals"]):
        normals_gt = _gt_on_grid(recon, gt["normals"], 3)
        n = [metrics.normal_metrics(p, g) for p, g in zip(pred_normals, normals_gt)]
        for key, name in (("mean", "normal_mean"), ("median", "normal_median"), ("pct_11_25", "normal_11_25"),
                          ("pct_22_5", "normal_22_5"), ("pct_30", "normal_30")):
            out[name] = float(np.nanmean([x[key] for x in n]))
    return out


def paired_points(recon, gt) -> tuple[np.ndarray, np.ndarray]:
    """(predicted, true) world points [N, 3] of the kept pixels with a true depth, pixel by pixel."""
    depth_gt = _gt_on_grid(recon, gt["depth"], 1)[..., 0]
    valid = (depth_gt > 0) & recon.mask
    W, H = recon.processed_size
    v, u = np.mgrid[0:H, 0:W] + 0.5
    gt_pts = []
    for i in range(len(depth_gt)):
        K = ViewTransform(*recon.transforms[i], (W, H)).K_to_processed(gt["K"][i])  # GT K on the processed grid
        rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        cam = (rays * depth_gt[i].ravel()).T
        gt_pts.append(cam @ gt["c2w"][i][:3, :3].T + gt["c2w"][i][:3, 3])
    return recon.points[valid].astype(np.float64), np.concatenate(gt_pts)[valid.ravel()]


def _points_metrics(recon, gt) -> dict:
    pred, gt_pts = paired_points(recon, gt)
    if len(pred) < 10:
        return {"acc": np.nan, "comp": np.nan}
    pick = np.random.default_rng(0).choice(len(pred), min(len(pred), 20000), replace=False)
    aligned = metrics.align_points(pred[pick], gt_pts[pick])
    ac = metrics.pointmap_accuracy_completeness(aligned, gt_pts[pick])
    return {"acc": ac["acc_mean"], "comp": ac["comp_mean"]}


def render_views(gaussians: dict, c2w: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """RGB [T, H, W, 3] in [0, 1] of Gaussians (reconstruction field names without the
    ``gaussian_`` prefix; ``rgb`` instead of ``sh_dc`` for plain colours) seen by OpenCV cameras
    ``c2w`` [T, 4, 4] with pixel-centre intrinsics ``K`` [T, 3, 3] on a ``size`` = (W, H) grid;
    black background."""
    import torch

    from ..render import render

    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32))
    colours, degree = (gaussians["rgb"], None) if "rgb" in gaussians else (gaussians["sh_dc"], 0)
    with torch.no_grad():
        rgb, _, _ = render(t(gaussians["means"]), t(gaussians["quats"]), t(gaussians["scales"]),
                           t(gaussians["opacities"]), t(colours), torch.linalg.inv(t(c2w)), t(K), *size,
                           sh_degree=degree)
    return rgb.clamp(0, 1).numpy()


def _novel_view_metrics(recon, gt, gaussians: dict | None = None, lpips=None) -> dict:
    """PSNR / SSIM (and LPIPS with an ``lpips`` module) of the novel frames rendered from the
    reconstruction's Gaussians (or the given ones, in the reconstruction's frame) after mapping the
    predicted cameras onto the ground truth."""
    novel = gt["novel"]
    if not novel["images"] or not len(recon.gaussian_means):
        return {}
    sim: Similarity = fit_similarity(recon.c2w, gt["c2w"])
    if gaussians is None:
        gaussians = {"means": recon.gaussian_means, "quats": recon.gaussian_quats, "scales": recon.gaussian_scales,
                     "opacities": recon.gaussian_opacities, "sh_dc": recon.gaussian_sh_dc}
    mapped = {**gaussians, "means": sim.points(gaussians["means"]), "quats": sim.quaternions(gaussians["quats"]),
              "scales": np.asarray(gaussians["scales"]) * sim.scale}
    targets, Ks, masks = [], [], []
    for image, K in zip(novel["images"], novel["K"]):
        h, w = image.shape[:2]
        tf = view_transform(w, h, recon.processed_size, recon.info["options"]["mode"], recon.info["options"]["target_size"])
        targets.append(resample_image(image, tf))
        Ks.append(tf.K_to_processed(K))
        masks.append(inside_image(tf, w, h))
    rendered = render_views(mapped, novel["c2w"], np.stack(Ks), recon.processed_size)
    out = {"psnr": float(np.mean([metrics.psnr(r, g, m) for r, g, m in zip(rendered, targets, masks)])),
           "ssim": float(np.mean([metrics.ssim(r, g, m) for r, g, m in zip(rendered, targets, masks)]))}
    if lpips is not None:
        import torch

        from ..training.losses import masked_lpips

        with torch.no_grad():
            t = lambda x: torch.as_tensor(np.stack(x), dtype=torch.float32)
            out["lpips"] = float(masked_lpips(lpips, t(rendered), t(targets), torch.as_tensor(np.stack(masks))))
    return out


def random_gaussians(recon, rng: np.random.Generator) -> dict:
    """The random-Gaussians baseline: as many as predicted, uniform in their bounding box, random
    colours and orientations, the predicted median scale, opacity 0.5."""
    means = np.asarray(recon.gaussian_means, dtype=np.float64)
    n = len(means)
    quats = rng.normal(size=(n, 4))
    return {"means": rng.uniform(means.min(axis=0), means.max(axis=0), size=(n, 3)),
            "quats": quats / np.linalg.norm(quats, axis=1, keepdims=True),
            "scales": np.broadcast_to(np.median(recon.gaussian_scales, axis=0), (n, 3)),
            "opacities": np.full(n, 0.5), "rgb": rng.uniform(0, 1, size=(n, 3))}


def evaluate(data_root: Path, split: str, model, views: int = 4, max_scenes: int | None = None,
             prior_sets=tuple(PRIOR_SETS), target_size: int | None = None, device: str = "cpu") -> dict:
    """Mean metrics per configuration ("none", "pose", ..., plus "baseline") over the scenes of a split."""
    from ..reconstruction.pipeline import reconstruct
    from ..reconstruction.run import get_model, resolve_device
    from ..training.losses import load_lpips

    net = get_model(model, resolve_device(device), "fp32")
    lpips, lpips_status = load_lpips("alex")  # the official NVS protocol's LPIPS network
    print(lpips_status, flush=True)
    scenes = scene_dirs(data_root, split)[:max_scenes]
    rows: dict = {name: [] for name in (*prior_sets, "baseline")}
    rng = np.random.default_rng(0)
    for scene in scenes:
        gt = load_scene(scene, views)
        for name in prior_sets:
            use = PRIOR_SETS[name]
            recon = reconstruct(gt["images"], model=net, target_size=target_size, pose_output="aligned",
                                intrinsics_output="predicted", poses=gt["c2w"] if use.get("poses") else None,
                                intrinsics=gt["K"] if use.get("intrinsics") else None,
                                depth=gt["depth"] if use.get("depth") else None)
            rows[name].append({**score(recon, gt), **_points_metrics(recon, gt),
                               **_novel_view_metrics(recon, gt, lpips=lpips)})
            if name == prior_sets[0]:
                flat = np.ones_like(recon.depth)  # a plane at the median depth, once aligned per frame
                identity = np.tile(np.eye(4), (len(recon.names), 1, 1))
                identity[:, :3, 3] = np.arange(len(recon.names))[:, None] * 1e-3  # distinct centres for ATE
                fronto = np.broadcast_to([0.0, 0.0, -1.0], recon.normals_cam.shape)
                rows["baseline"].append({**score(recon, gt, pred_depth=flat, pred_c2w=identity, pred_normals=fronto),
                                         **_novel_view_metrics(recon, gt, random_gaussians(recon, rng), lpips)})
    return {name: {k: float(np.nanmean([r[k] for r in rs if k in r])) for k in REPORTED if any(k in r for r in rs)}
            for name, rs in rows.items() if rs}


def evaluate_surfaces(scenes: list, net, views: int, target_size: int | None = None, depth: int = 8) -> dict:
    """``surfaces.SURFACES`` -> mean surface metrics over the scenes (``surfaces`` module docstring),
    each reconstructed without priors and aligned by its paired points."""
    from ..reconstruction.pipeline import reconstruct
    from .surfaces import ground_truth_surface, score_surfaces

    rows: dict = {}
    for scene in scenes:
        gt = load_scene(scene, views)
        recon = reconstruct(gt["images"], model=net, target_size=target_size, gaussians=False)
        for name, values in score_surfaces(recon, ground_truth_surface(gt), *paired_points(recon, gt), depth).items():
            rows.setdefault(name, []).append(values)
    return {name: {k: float(np.mean([r[k] for r in rs])) for k in rs[0]} for name, rs in rows.items()}


def evaluate_refinement(scenes: list, net, views: int, counts: tuple, target_size: int | None = None,
                        lpips=None, densify: bool = True) -> dict:
    """{iterations: mean novel-view PSNR / SSIM (/ LPIPS), refinement seconds, Gaussians} over the
    scenes, 0 being the feed-forward Gaussians: one refinement of max(counts) iterations per scene
    from the predicted cameras (no priors), scored when it has done each count (the first N
    iterations of a refinement are an N-iteration refinement, ``gaussian_refine``); the seconds
    leave out the scoring; ``densify`` as ``RefineOptions``."""
    import time

    from ..reconstruction.gaussian_refine import RefineOptions, refine_gaussians
    from ..reconstruction.pipeline import reconstruct

    rows: dict = {count: [] for count in (0, *counts)}
    for scene in scenes:
        gt = load_scene(scene, views)
        recon = reconstruct(gt["images"], model=net, target_size=target_size, pose_output="aligned",
                            intrinsics_output="predicted")
        fields = ("means", "quats", "scales", "opacities", "sh_dc")
        rows[0].append({**_novel_view_metrics(recon, gt, lpips=lpips), "seconds": 0.0,
                        "gaussians": len(recon.gaussian_means)})
        inside = np.stack([inside_image(ViewTransform(*tf, recon.processed_size), int(w), int(h))
                           for tf, (w, h) in zip(recon.transforms, recon.original_sizes)])
        clock = {"start": time.perf_counter(), "scoring": 0.0}

        def score_counts(done, current):
            if done in rows:
                began = time.perf_counter()
                gaussians = current()
                rows[done].append({**_novel_view_metrics(recon, gt, gaussians, lpips),
                                   "seconds": began - clock["start"] - clock["scoring"],
                                   "gaussians": len(gaussians["means"])})
                clock["scoring"] += time.perf_counter() - began
                print(f"{scene.name}: {done} iterations {rows[done][-1]}", flush=True)

        refine_gaussians({name: getattr(recon, f"gaussian_{name}") for name in fields}, recon.images, recon.c2w,
                         recon.K_processed, inside, RefineOptions(max(counts), densify=densify),
                         on_iteration=score_counts)
    return {count: {k: float(np.mean([r[k] for r in rs])) for k in rs[0]} for count, rs in rows.items() if rs}


def write_report(results: dict, out: Path) -> None:
    """metrics.json, metrics.md (a table, best value per metric in bold) and plots/<metric>.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(results, indent=1))
    names = list(results)
    keys = [k for k in REPORTED if any(k in results[n] for n in names)]
    lines = ["| metric | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
    for k in keys:
        values = [results[n].get(k, np.nan) for n in names]
        best = np.nanargmin(values) if k in LOWER_IS_BETTER else np.nanargmax(values)
        cells = [(f"**{v:.4g}**" if i == best else f"{v:.4g}") for i, v in enumerate(values)]
        lines.append(f"| {k}{' ↓' if k in LOWER_IS_BETTER else ' ↑'} | " + " | ".join(cells) + " |")
    (out / "metrics.md").write_text("\n".join(lines) + "\n")
    (out / "plots").mkdir(exist_ok=True)
    for k in keys:
        fig, ax = plt.subplots(figsize=(5, 3))
        ax.bar(names, [results[n].get(k, np.nan) for n in names], color="#4a7ab5")
        ax.set_title(f"{k} ({'lower' if k in LOWER_IS_BETTER else 'higher'} is better)")
        fig.tight_layout()
        fig.savefig(out / "plots" / f"{k}.png", dpi=90)
        plt.close(fig)


COUNTS = ("faces", "gaussians")  # columns that are sizes, not scores


def write_table(rows: dict, path: Path, first: str, lower_is_better=frozenset()) -> None:
    """A markdown table at ``path``: one row per key of ``rows`` ({name: {metric: value}}), the
    best value of each score in bold (lower for ``lower_is_better``), ``first`` heading the names."""
    keys = list(next(iter(rows.values())))
    lines = [f"| {first} | " + " | ".join(f"{k}{' ↓' if k in lower_is_better else ''}" for k in keys) + " |",
             "| --- |" + " --- |" * len(keys)]
    best = {k: (min if k in lower_is_better else max)(r[k] for r in rows.values()) for k in keys}
    bold = lambda k, v: len(rows) > 1 and k not in COUNTS and v == best[k]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"**{r[k]:.4g}**" if bold(k, r[k]) else f"{r[k]:.4g}" for k in keys)
                     + " |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m wm_core eval", description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="dataset root (layout of wm_core/training/data.py)")
    p.add_argument("--split", default="test", help="split folder (default: the held-out 'test')")
    p.add_argument("--model", required=True, help="checkpoint folder or hub id")
    p.add_argument("--out", type=Path, required=True, help="report folder")
    p.add_argument("--views", type=int, default=4, help="views per scene (default 4)")
    p.add_argument("--max-scenes", type=int, help="evaluate at most this many scenes")
    p.add_argument("--size", type=int, default=None,
                   help="model input size (multiple of 14; default: the size the model declares, as reconstruct)")
    p.add_argument("--priors", nargs="+", choices=list(PRIOR_SETS), default=list(PRIOR_SETS),
                   help="prior configurations to run (default all)")
    p.add_argument("--mesh", action="store_true",
                   help="also score the surfaces (surfaces.md): Poisson with the predicted normals, Poisson with "
                        "normals estimated from the points, the per-view depth meshes")
    p.add_argument("--mesh-depth", type=int, default=8, help="--mesh: Poisson octree depth (default 8)")
    p.add_argument("--refine-gaussians", type=int, nargs="+", metavar="N",
                   help="also score the novel views after refining the Gaussians for each N iterations "
                        "(refinement.md; one refinement of the largest N per scene)")
    p.add_argument("--no-densify", action="store_true", help="--refine-gaussians: without clone / split / prune")
    args = p.parse_args(argv)
    if args.refine_gaussians and min(args.refine_gaussians) < 1:
        p.error(f"--refine-gaussians: iteration counts must be >= 1, got {args.refine_gaussians}")
    results = evaluate(args.data, args.split, args.model, args.views, args.max_scenes, tuple(args.priors), args.size)
    write_report(results, args.out)
    print((args.out / "metrics.md").read_text())
    if args.mesh or args.refine_gaussians:
        from ..reconstruction.run import get_model, resolve_device
        from ..training.losses import load_lpips

        net = get_model(args.model, resolve_device("cpu"), "fp32")
        scenes = scene_dirs(args.data, args.split)[:args.max_scenes]
    if args.mesh:
        from .surfaces import LOWER_IS_BETTER

        rows = evaluate_surfaces(scenes, net, args.views, args.size, args.mesh_depth)
        (args.out / "surfaces.json").write_text(json.dumps(rows, indent=1))
        write_table(rows, args.out / "surfaces.md", "surface", LOWER_IS_BETTER)
        print((args.out / "surfaces.md").read_text())
    if args.refine_gaussians:
        rows = evaluate_refinement(scenes, net, args.views, tuple(sorted(set(args.refine_gaussians))), args.size,
                                   load_lpips("alex")[0], densify=not args.no_densify)
        (args.out / "refinement.json").write_text(json.dumps(rows, indent=1))
        write_table(rows, args.out / "refinement.md", "iterations", {"lpips"})
        print((args.out / "refinement.md").read_text())
    return 0
