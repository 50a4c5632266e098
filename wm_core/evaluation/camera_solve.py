"""``python -m wm_core eval-solve``: camera solves of synthetic shots scored against their exact
cameras, for each method on the same frames.

Shots: folders in the layout of ``tools/synth.py`` (``{i:06d}_rgb.png``, ``_depth.npy`` z-depth,
``_cam.npz`` with ``intrinsics`` K, ``pose`` c2w OpenCV and ``distortion`` [k1, k2] RADIAL), made
with ``--trajectory`` (walk, forward, orbit, handheld, nodal) and optionally ``--k1 --k2``; a
folder holding such folders is a set of shots.

Methods:
  feed-forward  the model's cameras (``reconstruct``, no solve)
  ours          ``reconstruct(refine_cameras=True)``: the model's cameras refined by ``wm_core.solve``
  perturbed-D   our solve started from the true cameras with every rotation turned by D degrees
                (random axes), the focal off by D per cent and the true depth guiding the matches:
                how far from the truth the solve still converges
  colmap        COLMAP through pycolmap: SIFT, sequential matching, incremental mapping, one RADIAL
                camera for the shot (its defaults otherwise)
  blender       Blender's own tracker (``tools/track_blender.py``: detect, track, solve with its
                defaults, the true focal typed in, focal and k1, k2 refined), run by ``--blender``
  blender-tuned the same with detect_features' threshold and spacing lowered (``BLENDER_TUNED_DETECT``),
                as an artist does where the defaults find a handful of features
  ...+nodal     ours or perturbed-D with the nodal (tripod) solve, as an artist picks it for a
                tripod shot (``SolveOptions.nodal``); without it the solve detects a nodal shot
  ...+free      ours or perturbed-D with a free camera, never nodal
  ...+lens      ours or perturbed-D with the true focal and principal point given (an intrinsics
                prior, held; the distortion still solved), as an artist types in the lens of the
                camera report: a camera that only moves does not fix its own (``solve.shot``)

Scores: frames solved; after the similarity that maps the method's solved cameras onto the true
ones (``geometry.fit_similarity``), rotation error (mean, degrees) and centre error relative to the
trajectory's length (mean; none for a nodal shot); focal error (per cent); k1 error; the "CG sticks"
error: each frame's true surface points (its depth on a grid, back-projected through the true lens)
projected by the method's camera with its lens, against the pixel they came from (mean and 95th
percentile, px, over the solved frames), with the true world placed in the solved one by the
similarity that makes it stick best (``cg_placement``: what an artist does when placing CG in a
solve; the camera similarity alone charges a solve for how its centres scatter along the gauge,
and its figure is kept as ``stick_camera_fit_mean_px``). Writes ``solve_metrics.json`` and
``solve_metrics.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..contract import WINDOW_OVERLAP
from ..geometry import Similarity, fit_similarity, project, quat_wxyz_to_rotmat, rotation_angle_deg, undistort_radial
from ..imageio import read_image

STICK_GRID_PX = 16  # spacing of the true surface points in each frame
REPO = Path(__file__).resolve().parents[2]
TRACK_BLENDER = REPO / "tools" / "track_blender.py"
BLENDER_TUNED_DETECT = "0.01,30"  # detect_features threshold, minimum distance px (defaults 0.5, 120)
MOTIONS = {"nodal": True, "free": False}  # method suffix -> SolveOptions.nodal (none: detected)
GIVEN_LENS = "lens"  # method suffix: the true intrinsics given
BASE_METHODS = ("feed-forward", "ours", "colmap", "blender", "blender-tuned")  # and perturbed-D


@dataclass
class Shot:
    """A synthetic shot: frame paths, true ``c2w`` [S, 4, 4], ``K`` [3, 3], ``distortion`` (k1, k2),
    z-depth [S, H, W]."""

    name: str
    frames: list
    c2w: np.ndarray
    K: np.ndarray
    distortion: tuple
    depth: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        return int(self.depth.shape[2]), int(self.depth.shape[1])


@dataclass
class Solved:
    """A method's cameras: ``c2w`` [S, 4, 4] (NaN rows for frames it did not solve), one ``K``, its
    ``distortion`` (k1, k2), wall ``seconds``, ``notes``, and the network's ``windows`` where it ran
    over windows (``reconstruction.windows``)."""

    c2w: np.ndarray
    K: np.ndarray
    distortion: tuple = (0.0, 0.0)
    seconds: float = 0.0
    notes: list = field(default_factory=list)
    windows: list = field(default_factory=list)

    @property
    def solved(self) -> np.ndarray:
        return np.isfinite(self.c2w).all(axis=(1, 2))


def load_shot(folder: Path) -> Shot:
    frames = sorted(folder.glob("*_rgb.png"))
    if not frames:
        raise FileNotFoundError(f"{folder}: no *_rgb.png frames (a shot of tools/synth.py's layout)")
    cams = [np.load(str(f).replace("_rgb.png", "_cam.npz")) for f in frames]
    distortion = tuple(float(v) for v in cams[0]["distortion"]) if "distortion" in cams[0] else (0.0, 0.0)
    return Shot(folder.name, frames, np.stack([c["pose"] for c in cams]), np.asarray(cams[0]["intrinsics"], float),
                distortion, np.stack([np.load(str(f).replace("_rgb.png", "_depth.npy")) for f in frames]))


def shot_folders(root: Path) -> list[Path]:
    """``root`` itself when it is a shot, else the shots inside it (sorted)."""
    if any(root.glob("*_rgb.png")):
        return [root]
    return sorted(p.parent for p in root.rglob("000000_rgb.png"))


def surface_points(shot: Shot, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(world points [N, 3], the pixel centres [N, 2] they were seen at) of one frame's true surface."""
    W, H = shot.size
    v, u = np.mgrid[STICK_GRID_PX // 2:H:STICK_GRID_PX, STICK_GRID_PX // 2:W:STICK_GRID_PX]
    z = shot.depth[frame][v, u]
    pixels = np.stack([u, v], -1)[z > 0] + 0.5
    z = z[z > 0]
    normalised = undistort_radial((pixels - shot.K[:2, 2]) / np.diag(shot.K)[:2], *shot.distortion)
    cam = np.column_stack([normalised * z[:, None], z])
    return cam @ shot.c2w[frame, :3, :3].T + shot.c2w[frame, :3, 3], pixels


def _surfaces(shot: Shot, solved: Solved) -> list:
    """(world points, pixels) of the true surface of each solved frame (``surface_points``)."""
    return [surface_points(shot, frame) for frame in np.flatnonzero(solved.solved)]


def _offsets(surfaces: list, solved: Solved, sim: Similarity) -> tuple[np.ndarray, np.ndarray]:
    """(projected minus true pixel [N, 2], depth in the solved camera [N]) of the ``surfaces`` of the
    solved frames, the true world placed in the solved one by ``sim`` (solved frame -> true frame)."""
    offsets, depths = [], []
    for camera, (points, pixels) in zip(sim.cameras(solved.c2w[solved.solved]), surfaces):
        projected, z = project(points, solved.K, camera, solved.distortion)
        offsets.append(projected - pixels)
        depths.append(z)
    return np.concatenate(offsets), np.concatenate(depths)


def stick_errors(shot: Shot, solved: Solved, sim: Similarity, surfaces: list | None = None) -> np.ndarray:
    """The CG-stick error (px) of every true surface point of the solved frames, the true world placed
    in the solved one by ``sim`` (solved frame -> true frame); inf behind the solved camera."""
    offsets, z = _offsets(_surfaces(shot, solved) if surfaces is None else surfaces, solved, sim)
    with np.errstate(invalid="ignore"):
        errors = np.where(z > 0, np.linalg.norm(offsets, axis=1), np.inf)
    return np.where(np.isfinite(errors), errors, np.inf)


def _similarity(start: Similarity, x: np.ndarray) -> Similarity:
    """``start`` changed by x = (rotation vector, translation, log scale), the rotation applied after."""
    return Similarity(scale=start.scale * float(np.exp(x[6])), R=cv2.Rodrigues(x[:3])[0] @ start.R, t=start.t + x[3:6],
                      method="CG placement")


def cg_placement(shot: Shot, solved: Solved, start: Similarity, iterations: int = 30,
                 surfaces: list | None = None) -> Similarity:
    """The similarity (solved frame -> true frame) under which the true surface sticks best: ``start``
    refined by Levenberg-Marquardt on the squared CG-stick errors of the points in front of every
    solved camera (7 parameters, forward-difference Jacobian); ``surfaces`` as ``_surfaces`` gives them."""
    surfaces = _surfaces(shot, solved) if surfaces is None else surfaces
    front = np.isfinite(stick_errors(shot, solved, start, surfaces))

    def residuals(x):
        return _offsets(surfaces, solved, _similarity(start, x))[0][front].ravel()

    x, damping = np.zeros(7), 1e-3
    r = residuals(x)
    for _ in range(iterations):
        steps = np.r_[np.full(3, 1e-6), np.full(3, 1e-6 * max(start.scale, 1e-9)), 1e-6]
        J = np.column_stack([(residuals(x + np.eye(7)[i] * steps[i]) - r) / steps[i] for i in range(7)])
        A, g = J.T @ J, J.T @ r
        while damping < 1e12:
            trial = x - np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), g)
            r_trial = residuals(trial)
            if np.all(np.isfinite(r_trial)) and r_trial @ r_trial < r @ r:
                converged = r @ r - r_trial @ r_trial < 1e-10 * (r @ r)
                x, r, damping = trial, r_trial, damping / 10
                break
            damping *= 10
        else:
            break
        if converged:
            break
    return _similarity(start, x)


def score(shot: Shot, solved: Solved) -> dict:
    ok = solved.solved
    out = {"frames": len(shot.frames), "frames_solved": int(ok.sum()), "seconds": round(solved.seconds, 2),
           "notes": solved.notes, **({"windows": solved.windows} if solved.windows else {})}
    if ok.sum() < 2:
        return out
    sim = fit_similarity(solved.c2w[ok], shot.c2w[ok])
    mapped = sim.cameras(solved.c2w[ok])
    rotation = rotation_angle_deg(np.einsum("sji,sjk->sik", mapped[:, :3, :3], shot.c2w[ok, :3, :3]))
    centres = shot.c2w[:, :3, 3]
    length = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())
    surfaces = _surfaces(shot, solved)
    errors = stick_errors(shot, solved, cg_placement(shot, solved, sim, surfaces=surfaces), surfaces)
    out.update(rotation_deg=float(rotation.mean()),
               centre_rel=float(np.linalg.norm(mapped[:, :3, 3] - centres[ok], axis=1).mean() / length)
               if length > 1e-6 * np.linalg.norm(centres, axis=1).max() + 1e-12 else None,
               focal_pct=float(100 * (solved.K[0, 0] / shot.K[0, 0] - 1)),
               k1_err=float(solved.distortion[0] - shot.distortion[0]),
               stick_mean_px=float(np.mean(errors)), stick_p95_px=float(np.percentile(errors, 95)),
               stick_camera_fit_mean_px=float(np.mean(stick_errors(shot, solved, sim, surfaces))))
    return out


def _images(shot: Shot) -> list[np.ndarray]:
    return [np.round(read_image(f) * 255).astype(np.uint8) for f in shot.frames]


def _from_reconstruction(recon, seconds: float) -> Solved:
    d = recon.distortion or {}
    solve, notes = recon.info.get("solve"), []
    if solve is not None:
        notes.append(f"solve rms {solve['rms_px']:.3f} px" if "rms_px" in solve else
                     f"failed: {solve['error']} (the feed-forward cameras are kept)")
        notes += ([solve["nodal_detection"]] if solve.get("nodal_detection") else []) + solve.get("notes", [])
    return Solved(np.array(recon.c2w), np.array(recon.K[0]), (d.get("k1", 0.0), d.get("k2", 0.0)), seconds, notes,
                  recon.info.get("windows", []))


def run_feed_forward(shot: Shot, model, window: int | None = None) -> Solved:
    from ..reconstruction.pipeline import reconstruct

    start = time.perf_counter()
    recon = reconstruct([str(f) for f in shot.frames], model=model, gaussians=False, max_views=len(shot.frames),
                        window=window)
    return _from_reconstruction(recon, time.perf_counter() - start)


def run_ours(shot: Shot, model, lens: str, nodal: bool | None = None, given_lens: bool = False,
             window: int | None = None) -> Solved:
    from ..reconstruction.pipeline import reconstruct
    from ..solve.shot import SolveOptions

    start = time.perf_counter()
    recon = reconstruct([str(f) for f in shot.frames], model=model, gaussians=False, refine_cameras=True,
                        intrinsics=np.repeat(shot.K[None], len(shot.frames), 0) if given_lens else None,
                        solve_options=SolveOptions(lens=lens, nodal=nodal), max_views=len(shot.frames), window=window)
    return _from_reconstruction(recon, time.perf_counter() - start)


def run_perturbed(shot: Shot, degrees: float, lens: str, seed: int = 0, nodal: bool | None = None,
                  given_lens: bool = False) -> Solved:
    from ..solve.bundle import SolveError
    from ..solve.shot import solve_shot

    rng = np.random.default_rng(seed)
    c2w = shot.c2w.copy()
    for i in range(len(c2w)):
        axis = rng.normal(size=3)
        half = np.radians(degrees) / 2
        c2w[i, :3, :3] = c2w[i, :3, :3] @ quat_wxyz_to_rotmat(np.r_[np.cos(half), np.sin(half) * axis / np.linalg.norm(axis)])
    K = shot.K.copy()
    if not given_lens:
        K[0, 0] *= 1 + degrees / 100
        K[1, 1] *= 1 + degrees / 100
    start = time.perf_counter()
    try:
        solve = solve_shot(_images(shot), c2w, np.repeat(K[None], len(c2w), 0), shot.depth, lens=lens, nodal=nodal,
                           fixed_intrinsics=given_lens)
    except SolveError as e:
        return Solved(np.full_like(c2w, np.nan), K, seconds=time.perf_counter() - start, notes=[f"failed: {e}"])
    c2w = solve.c2w.copy()
    c2w[~solve.solved] = np.nan
    d = solve.lens.distortion
    return Solved(c2w, solve.lens.K, (d["k1"], d["k2"]), time.perf_counter() - start,
                  [f"solve rms {solve.rms_px:.3f} px", *([solve.detection] if solve.detection else []), *solve.notes])


def _copy_frames(shot: Shot, folder: Path) -> Path:
    """The shot's frames alone in a new ``folder`` (the incumbents read every image there)."""
    folder.mkdir()
    for f in shot.frames:
        shutil.copy(f, folder / f.name)
    return folder


def run_colmap(shot: Shot) -> Solved:
    import pycolmap

    S = len(shot.frames)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        images = _copy_frames(shot, tmp / "images")
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "RADIAL"
        pycolmap.extract_features(tmp / "db.db", images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  device=pycolmap.Device.cpu)
        pycolmap.match_sequential(tmp / "db.db", device=pycolmap.Device.cpu)
        models = pycolmap.incremental_mapping(tmp / "db.db", images, tmp / "sparse")
    seconds = time.perf_counter() - start
    c2w = np.full((S, 4, 4), np.nan)
    if not models:
        return Solved(c2w, shot.K.copy(), seconds=seconds, notes=["failed: no model"])
    model = max(models.values(), key=lambda m: m.num_reg_images())
    index = {f.name: i for i, f in enumerate(shot.frames)}
    for image in model.images.values():
        pose = np.eye(4)
        pose[:3, :4] = image.cam_from_world().matrix()
        c2w[index[image.name]] = np.linalg.inv(pose)
    camera = next(iter(model.cameras.values()))
    f, cx, cy, k1, k2 = camera.params
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])  # COLMAP's pixel convention is ours
    return Solved(c2w, K, (float(k1), float(k2)), seconds, [f"{len(models)} model(s)"])


def run_blender(shot: Shot, blender: str, detect: str = "") -> Solved:
    S = len(shot.frames)
    with tempfile.TemporaryDirectory() as tmp:
        frames = _copy_frames(shot, Path(tmp) / "frames")
        out = Path(tmp) / "blender.json"
        done = subprocess.run([*blender.split(), "-b", "--factory-startup", "--python-exit-code", "1", "--python",
                               str(TRACK_BLENDER), "--", str(frames), str(out), "--focal-px", str(shot.K[0, 0]),
                               "--refine", "focal,k1,k2", *(["--detect", detect] if detect else [])],
                              capture_output=True, text=True)
        if done.returncode != 0 or not out.is_file():
            raise RuntimeError(f"Blender's tracker did not run ({blender}): {done.stderr.strip()[-500:]}")
        result = json.loads(out.read_text())
    c2w = np.full((S, 4, 4), np.nan)
    for i, (ok, pose) in enumerate(zip(result["solved"], result["c2w"])):
        if ok:
            c2w[i] = pose
    d = result["distortion"]
    notes = [f"Blender {result['blender']}, {result['tracks']} tracks, solve error {result.get('solve_error_px')}"]
    if "error" in result:
        notes.append(f"failed: {result['error']}")
    return Solved(c2w, np.array(result["K"], float), (d["k1"], d["k2"]), result["seconds"], notes)


def parse_method(method: str) -> tuple[str, bool | None, bool]:
    """(base method, ``SolveOptions.nodal``, whether the true lens is given) of a method name with its
    suffixes (``+nodal`` or ``+free``, ``+lens``; ours and perturbed-D only); ValueError naming what
    is wrong with it."""
    base, *suffixes = method.split("+")
    perturbed = base.startswith("perturbed-")
    if perturbed:
        try:
            float(base.split("-", 1)[1])
        except ValueError:
            raise ValueError(f"{method!r}: perturbed-D takes a number of degrees, e.g. perturbed-1") from None
    elif base not in BASE_METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(BASE_METHODS)} or perturbed-D")
    motions = [s for s in suffixes if s in MOTIONS]
    if suffixes and (base != "ours" and not perturbed or len(motions) > 1 or len(set(suffixes)) < len(suffixes)
                     or any(s not in MOTIONS and s != GIVEN_LENS for s in suffixes)):
        raise ValueError(f"{method!r}: only ours and perturbed-D take suffixes, each once: +nodal or +free, "
                         f"and +{GIVEN_LENS}")
    return base, MOTIONS[motions[0]] if motions else None, GIVEN_LENS in suffixes


def evaluate_shots(root: Path, methods: list[str], model=None, lens: str = "RADIAL", blender: str | None = None,
                   window: int | None = None, log=print) -> dict:
    """Each method's ``score`` on each shot under ``root`` (``shot_folders``); ``window``: the network
    runs over windows of at most this many frames (``reconstruct(window=)``, a long shot)."""
    parsed = {method: parse_method(method) for method in methods}  # every name checked before any shot runs
    results = {}
    for folder in shot_folders(root):
        shot = load_shot(folder)
        scene = json.loads((folder / "scene.json").read_text()) if (folder / "scene.json").is_file() else {}
        label = f"{folder.parent.name}/{folder.name}" if folder != root else folder.name
        results[label] = {"trajectory": scene.get("trajectory"), "distortion": list(shot.distortion),
                          "frames": len(shot.frames), "size": list(shot.size), "methods": {}}
        for method, (base, nodal, given_lens) in parsed.items():
            if base == "feed-forward":
                solved = run_feed_forward(shot, model, window)
            elif base == "ours":
                solved = run_ours(shot, model, lens, nodal, given_lens, window)
            elif base.startswith("perturbed-"):
                solved = run_perturbed(shot, float(base.split("-", 1)[1]), lens, nodal=nodal, given_lens=given_lens)
            elif base == "colmap":
                solved = run_colmap(shot)
            else:
                solved = run_blender(shot, blender, BLENDER_TUNED_DETECT if base == "blender-tuned" else "")
            results[label]["methods"][method] = score(shot, solved)
            log(f"{label} {method}: {_row(results[label]['methods'][method])}")
    return results


def _fmt(value, spec):
    return "–" if value is None else format(value, spec)


def _row(m: dict) -> str:
    failed = next((n for n in m["notes"] if n.startswith("failed")), "")
    if "stick_mean_px" not in m:
        return f"{m['frames_solved']}/{m['frames']} | – | – | – | – | – | – | – | {m['seconds']:.1f} | {failed}"
    return (f"{m['frames_solved']}/{m['frames']} | {m['rotation_deg']:.3f} | {_fmt(m['centre_rel'], '.4f')} | "
            f"{m['focal_pct']:+.2f} | {m['k1_err']:+.4f} | {m['stick_mean_px']:.2f} | {m['stick_p95_px']:.2f} | "
            f"{m['stick_camera_fit_mean_px']:.2f} | {m['seconds']:.1f} | {failed}")


def write_report(results: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "solve_metrics.json").write_text(json.dumps(results, indent=1) + "\n")
    lines = ["| shot | method | frames solved | rot err ° | centre err (rel.) | focal err % | k1 err | "
             "CG-stick mean px | CG-stick p95 px | CG-stick mean px, camera fit | s | failure |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, shot in results.items():
        name = f"{label} ({shot['trajectory']}, {shot['size'][0]}×{shot['size'][1]}" + (
            f", k1 {shot['distortion'][0]:+g} k2 {shot['distortion'][1]:+g})" if any(shot["distortion"]) else ")")
        for method, m in shot["methods"].items():
            lines.append(f"| {name} | {method} | {_row(m)} |")
    (out / "solve_metrics.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m wm_core eval-solve", description=__doc__.split("\n")[0])
    parser.add_argument("shots", type=Path, help="a shot folder (tools/synth.py layout) or a folder of them")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--methods", default="feed-forward,ours,colmap",
                        help="comma-separated: feed-forward, ours, perturbed-D (D degrees), colmap, blender, blender-tuned; "
                             "ours+nodal, perturbed-D+nodal: with the nodal (tripod) solve (+free: never nodal; "
                             "neither: detected); +lens: the true intrinsics given, e.g. ours+lens, ours+free+lens")
    parser.add_argument("--model", default=None, help="checkpoint folder or hub id (default: the bundled demo model)")
    parser.add_argument("--lens", default="RADIAL", help="our solve's lens model")
    parser.add_argument("--window", type=int, default=None,
                        help="the network runs over overlapping windows of at most N frames (a long shot)")
    parser.add_argument("--blender", default=None,
                        help="command that runs Blender for the 'blender' method (default: $BLENDER, else the repo's "
                             "tools/blender)")
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for method in methods:
        try:
            parse_method(method)
        except ValueError as e:
            parser.error(str(e))
    if args.window is not None:
        from ..reconstruction.run import ReconstructionError
        from ..reconstruction.windows import check_window

        try:
            check_window(args.window, WINDOW_OVERLAP)
        except ReconstructionError as e:
            parser.error(f"--window {args.window}: {e}")
    blender = args.blender or os.environ.get("BLENDER") or f"{sys.executable} {REPO / 'tools' / 'blender'}"
    if not shot_folders(args.shots):
        parser.error(f"{args.shots}: no shot (a folder of *_rgb.png frames with _cam.npz and _depth.npy)")
    results = evaluate_shots(args.shots, methods, model=args.model, lens=args.lens, blender=blender,
                             window=args.window)
    write_report(results, args.out)
    print(f"wrote {args.out / 'solve_metrics.md'}")
    return 0
