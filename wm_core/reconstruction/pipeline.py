"""``reconstruct(...)``: the steps of the reconstruction package in order (see its docstring)."""

from __future__ import annotations

from dataclasses import asdict

import cv2
import numpy as np
import torch

from ..contract import DEMO_MODEL_SOURCE, WINDOW_OVERLAP
from ..geometry import Similarity
from ..inputs import ViewPlan, Views, load_priors, load_views, plan_views
from ..precision import emulation_note, precision_name
from ..preprocess import depth_to_original, inside_image
from ..solve.bundle import SolveError
from ..solve.shot import SolveOptions, solve_report, solve_shot
from .frame import fit_frame, output_cameras
from .gaussian_refine import RefineOptions, refine_gaussians as refine_splats
from .mesh import MeshOptions, reconstruction_mesh
from .prepare import ModelInputs, prepare
from .result import Reconstruction
from .run import (DEFAULT_MAX_VIEWS, Prediction, ReconstructionError, device_and_precision, get_model, preflight,
                  resolve_device, run_model)
from .select import FilterOptions, keep_mask, mask_probability, merge_gaussians
from .windows import check_window, run_windows


def reconstruct(inputs, *, model=None, cameras=None, poses=None, intrinsics=None, depth=None,
                depth_scale: float = 0.001, use_poses: bool = True, use_intrinsics: bool = True,
                use_depth: bool = True, mode: str | None = None, target_size: int | None = None,
                fps: float | None = None, max_frames: int | None = None, max_views: int = DEFAULT_MAX_VIEWS, device: str = "cpu",
                dtype: str = "fp32", filters: FilterOptions = FilterOptions(), voxel_size: float = 0.002,
                pose_output: str = "aligned", intrinsics_output: str = "prior", gaussians: bool = True,
                memory_limit_gib: float | None = None, offline: bool = False, window: int | None = None,
                window_overlap: int = WINDOW_OVERLAP, refine_cameras: bool = False, solve_options: SolveOptions | None = None,
                mesh: MeshOptions | None = None, refine_gaussians: int | RefineOptions | None = None,
                stop_refining=None, progress=None) -> Reconstruction:
    """Reconstruct a scene (see the package docstring).

    ``inputs``: folder, image paths, a video, arrays, or what ``inputs.plan_views`` / ``load_views``
    made of them. Every check of :func:`preflight` runs before any pixel is decoded or weight loaded.
    ``model``: a loaded WorldMirror, a checkpoint folder or hub id (``weights.model_folder``;
    ``offline``: the local cache only), or None for the bundled small demo model
    (``weights.DEFAULT_MODEL_NOTE``). Priors: ``cameras`` (cameras.json),
    ``poses`` [S,4,4] camera-to-world OpenCV, ``intrinsics`` [S,3,3] original pixels, ``depth``
    (folder matched by stem, or arrays); ``use_*`` switch given priors off. ``pose_output``:
    "aligned" (predicted cameras mapped into the prior frame) or "prior" (the prior poses
    themselves); ``intrinsics_output``: "prior" (given K) or "predicted". ``voxel_size`` merges
    Gaussians in model units (the model's scene is normalised to a mean distance of about 1);
    0 keeps one Gaussian per kept pixel, in (view, row, column) order; ``gaussians=False`` skips the
    Gaussian branch (empty Gaussian arrays; less memory and time). Before the forward pass the
    memory it needs is compared with what is free (or ``memory_limit_gib``): a
    ``memory.MemoryBudgetError`` names the largest view count that fits.
    ``target_size``, ``mode``: the model input size and how views fit it (``preprocess``); None takes
    the model's (``config.PipelineConfig``: 1.0 518 and crop, 2.0 952 on the long side, resize, never
    above the images' size; 154 for the demo model). ``filters``: None fields take the model's values;
    a 2.0 model's depth mask drops invalid and sky pixels from points, meshes and Gaussians
    (``select``), and its Gaussians merge by the 2.0 pipeline rule. ``dtype``:
    "auto", "fp32" or "bf16" (``precision.resolve``; emulated bf16 is noted in ``info["notes"]``).
    ``window``: at most this many views per forward pass; longer inputs run as overlapping windows
    (``window_overlap`` shared views) chained into one frame (``windows``; ``info["windows"]``).
    ``refine_cameras``: solve the cameras and one shared lens from feature tracks by bundle
    adjustment (``wm_core.solve``; ``solve_options``: window, lens model, fixed focal, nodal), starting
    from the output cameras; given poses and intrinsics stay fixed; frames must share one size. The
    cameras and K become the solve's, points and depth stay the network's; ``info["solve"]`` holds
    the lens, its distortion and the per-frame errors (a solve that fails keeps the feed-forward
    cameras, with the reason there and in ``info["notes"]``).
    ``mesh``: also make the watertight surface of the kept points, screened Poisson oriented by the
    predicted normals, density-trimmed, vertex-coloured (``mesh.py``: octree depth, trim quantile, a
    triangle budget, which views; 2 or more views) -> ``Reconstruction.mesh``, ``info["mesh"]``.
    ``refine_gaussians``: that many iterations (or ``RefineOptions``) of 3DGS optimisation of the kept
    Gaussians against the input views from the output cameras (``gaussian_refine``: L1 + D-SSIM,
    densify / prune; gsplat on CUDA) -> the refined Gaussians, ``info["gaussian_refinement"]``;
    ``stop_refining()``, polled after every iteration, True ends it with the state so far.
    ``progress(stage, fraction)`` reports "loading", "encoding", "heads", "merging", "solving", "refining",
    "meshing".
    """
    solve_options = solve_options or SolveOptions()  # unknown options first, before the inputs
    if refine_gaussians is not None and not isinstance(refine_gaussians, RefineOptions):
        refine_gaussians = RefineOptions(refine_gaussians)
    if pose_output not in ("aligned", "prior") or intrinsics_output not in ("prior", "predicted"):
        raise ReconstructionError(f"pose_output must be aligned|prior and intrinsics_output prior|predicted, "
                                  f"got {pose_output!r}, {intrinsics_output!r}")
    device_and_precision(device, dtype)  # unknown options first, before the inputs
    if window is not None:
        check_window(window, window_overlap)
    report = progress or (lambda stage, fraction: None)
    report("loading", 0.0)
    plan = inputs if isinstance(inputs, (Views, ViewPlan)) else plan_views(inputs, fps=fps, max_frames=max_frames)
    checks = dict(model=model, mode=mode, max_views=max_views, device=device, dtype=dtype, gaussians=gaussians,
                  memory_limit_gib=memory_limit_gib, offline=offline, refine_cameras=refine_cameras, window=window,
                  mesh=mesh, refine_gaussians=refine_gaussians)
    target_size, mode = preflight(plan, target_size=target_size, **checks)
    priors = load_priors(plan, poses=poses if use_poses else None, intrinsics=intrinsics if use_intrinsics else None,
                         depth=depth if use_depth else None, cameras=cameras, depth_scale=depth_scale)
    if not use_poses:
        priors.c2w = None
    if not use_intrinsics:
        priors.K = None
    views = load_views(plan)
    report("loading", 0.3)
    torch_device = resolve_device(device)
    net = get_model(model, torch_device, dtype, offline)
    model_inputs = prepare(views, priors, mode, target_size)
    report("loading", 1.0)

    windows = None
    if window is not None and len(views.names) > window:
        pred, windows = run_windows(net, model_inputs, torch_device, gaussians, memory_limit_gib, report, window,
                                    window_overlap)
    else:
        pred = run_model(net, model_inputs, torch_device, gaussians, memory_limit_gib, report)
    depth_pred = pred.arrays["depth"][..., 0]
    sim, frame = fit_frame(pred.c2w, priors.c2w, model_inputs.prior_depth, depth_pred)
    c2w, K = output_cameras(sim, pred.c2w, pred.arrays["camera_intrs"], priors, model_inputs.transforms,
                            pose_output, intrinsics_output)
    filters = filters.for_model(net.config.pipeline)
    inside = np.stack([inside_image(tf, w, h) for tf, (w, h) in zip(model_inputs.transforms, views.sizes)])
    mask = keep_mask(depth_pred, pred.arrays["pts3d_conf"], pred.arrays["normals"], filters, inside=inside,
                     valid=mask_probability(pred.arrays))
    merged = merge_gaussians(pred.splats, mask, voxel_size, report, keep_unshared=not net.config.gs_renderer.merge_in_model)

    solve, notes = None, []
    if refine_cameras:
        c2w, K, solve, notes = _refine_cameras(views, model_inputs, depth_pred * sim.scale, c2w, K, priors,
                                               solve_options, report)
    precision = precision_name(net)  # what really ran (a given model keeps its own precision)
    info = {
        "frame": frame,
        "priors_used": {"poses": priors.c2w is not None, "intrinsics": priors.K is not None,
                        "depth": priors.depth is not None},
        "alignment": {"method": sim.method, "scale": sim.scale, "rotation": sim.R, "translation": sim.t,
                      "rotation_residual_deg": sim.rotation_residual_deg, "centre_residual": sim.centre_residual},
        "options": {"mode": mode, "target_size": target_size, "pose_output": pose_output,
                    "intrinsics_output": intrinsics_output, "voxel_size": voxel_size, "filters": asdict(filters),
                    "device": str(torch_device), "dtype": precision},
        "model": {"version": net.version, "source": DEMO_MODEL_SOURCE if model is None else
                  model.__class__.__name__ if isinstance(model, torch.nn.Module) else str(model)},
        "sources": [str(s) if s is not None else None for s in views.sources],
        "notes": ([note] if precision == "bf16" and (note := emulation_note(torch_device)) else []) + notes,
    }
    if solve is not None:
        info["solve"] = solve
    if windows is not None:
        info["windows"] = windows
    recon = _result(views, model_inputs, pred, sim, c2w, K, mask, merged, info)
    if refine_gaussians is not None:
        _refine_gaussians(recon, inside, refine_gaussians, torch_device, report, stop_refining)
    if mesh is not None:
        recon.mesh, info["mesh"] = reconstruction_mesh(recon, mesh, report)
    return recon


def _refine_cameras(views: Views, model_inputs: ModelInputs, depth: np.ndarray, c2w: np.ndarray, K: np.ndarray,
                    priors, options: SolveOptions, report) -> tuple:
    """(c2w, K, solve report, notes) after the camera solve of the output cameras; given poses and
    intrinsics are the start and stay fixed. ``depth`` [S, H, W]: the predicted z-depth on the
    processed grid in the result frame; a depth prior guides the matches instead where given."""
    report("solving", 0.0)
    (width, height), S = views.sizes[0], len(views.names)
    start_c2w = c2w if priors.c2w is None else priors.c2w
    start_K = K if priors.K is None else priors.K
    if priors.depth is not None:
        original_depth = np.stack([cv2.resize(np.asarray(d, np.float32), (width, height),
                                              interpolation=cv2.INTER_NEAREST_EXACT) for d in priors.depth])
    else:
        original_depth = np.stack([depth_to_original(d, tf, width, height)
                                   for d, tf in zip(depth, model_inputs.transforms)])
    try:
        solve = solve_shot([np.round(im * 255).astype(np.uint8) for im in views.images], start_c2w, start_K,
                           original_depth, window=options.window, lens=options.lens,
                           fixed_poses=np.full(S, priors.c2w is not None),
                           fixed_intrinsics=options.fixed_focal or priors.K is not None, nodal=options.nodal,
                           progress=lambda fraction: report("solving", fraction))
    except SolveError as e:
        report("solving", 1.0)
        return c2w, K, {"error": str(e)}, [f"camera solve failed ({e}); the cameras are the feed-forward ones"]
    unsolved = [views.names[i] for i in np.flatnonzero(~solve.solved)]
    notes = [f"camera solve: {len(unsolved)} frame(s) kept too few tracks and keep their starting cameras: "
             f"{', '.join(unsolved[:5])}" + (" ..." if len(unsolved) > 5 else "")] if unsolved else []
    return solve.c2w, np.repeat(solve.lens.K[None], S, axis=0), solve_report(solve, options), notes


def _refine_gaussians(recon: Reconstruction, inside: np.ndarray, options: RefineOptions, device, report,
                      stop) -> None:
    """Replace the result's Gaussians by their refinement (``gaussian_refine``), its report in ``info``."""
    report("refining", 0.0)
    fields = ("means", "scales", "quats", "opacities", "sh_dc")
    refined, recon.info["gaussian_refinement"] = refine_splats(
        {name: getattr(recon, f"gaussian_{name}") for name in fields}, recon.images, recon.c2w, recon.K_processed,
        inside, options, device, progress=lambda fraction: report("refining", fraction), stop=stop)
    for name in fields:
        setattr(recon, f"gaussian_{name}", refined[name])
    if recon.info["gaussian_refinement"]["stopped"]:
        recon.info["notes"].append(f"Gaussian refinement {recon.info['gaussian_refinement']['stopped']}")
    report("refining", 1.0)


def _result(views: Views, model_inputs: ModelInputs, pred: Prediction, sim: Similarity, c2w: np.ndarray,
            K: np.ndarray, mask: np.ndarray, merged: dict, info: dict) -> Reconstruction:
    """The :class:`Reconstruction` of the model's outputs mapped by ``sim`` into the result frame."""
    tfs, arrays = model_inputs.transforms, pred.arrays
    return Reconstruction(
        names=views.names,
        original_sizes=np.array(views.sizes, dtype=np.int64),
        transforms=np.array([[tf.sx, tf.sy, tf.tx, tf.ty] for tf in tfs]),
        crop_boxes=np.array([tf.crop_box for tf in tfs]),
        c2w=np.asarray(c2w, dtype=np.float64),
        K=np.asarray(K, dtype=np.float64),
        K_processed=np.stack([tf.K_to_processed(k) for tf, k in zip(tfs, K)]),
        images=np.round(model_inputs.images * 255).astype(np.uint8),
        depth=(arrays["depth"][..., 0] * sim.scale).astype(np.float32),
        depth_conf=arrays["depth_conf"],
        points=sim.points(arrays["pts3d"]),
        points_conf=arrays["pts3d_conf"],
        normals_cam=arrays["normals"],
        normals_world=np.einsum("sij,shwj->shwi", sim.R @ pred.c2w[:, :3, :3], arrays["normals"]).astype(np.float32),
        normals_conf=arrays["normals_conf"],
        mask=mask,
        gaussian_means=sim.points(merged["means"]),
        gaussian_scales=(merged["scales"] * sim.scale).astype(np.float32),
        gaussian_quats=sim.quaternions(merged["quats"]),
        gaussian_opacities=merged["opacities"],
        gaussian_sh_dc=merged["sh"][:, 0],
        info=info,
    )
