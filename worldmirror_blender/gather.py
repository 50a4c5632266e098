"""What to reconstruct, from the settings: input files, their frames and the camera priors."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import bpy

from . import compat, model_info
from .build.cameras import animated_camera_priors, camera_priors
from .core import config as config_module
from .core import contract, exporters, formats
from .preferences import preferences

NODAL_OF_MOTION = {"AUTO": None, "NODAL": True, "FREE": False}  # the solve_motion setting -> Request.nodal


class GatherError(ValueError):
    """Nothing usable to reconstruct, with the reason for the user."""


@dataclass
class Job:
    """Worker inputs: files (images, or one video with 0-based ``video_frames``), scene frames per view."""

    inputs: list
    names: list
    scene_frames: list
    video_frames: range | None = None
    clip_path: str | None = None
    clip_name: str | None = None  # the Movie Clip source (its tracking camera gets a camera solve's lens)
    camera_objects: list = field(default_factory=list)


def _frame_filter(settings, frames):
    if not settings.use_frame_range:
        return list(frames)[::settings.frame_step]
    return [f for f in frames if settings.frame_start <= f <= settings.frame_end][::settings.frame_step]


def _image_files(folder: Path, cached: bool) -> list[Path]:
    """The images of ``folder`` by the engine's own listing rule (formats.list_folder); ``cached``:
    as listed when the folder last changed (its mtime), for poll and draw, which run on every redraw."""
    if cached:
        try:
            mtime_ns = folder.stat().st_mtime_ns
        except OSError:
            mtime_ns = None  # listed once: the engine's rule says why
        files, error = _listing(folder, mtime_ns)
    else:
        files, error = _list_images(folder)
    if error is not None:
        raise GatherError(error)
    return list(files)


def _list_images(folder: Path) -> tuple[tuple[Path, ...], str | None]:
    """(the images of ``folder``, None), or ((), why it cannot be listed)."""
    try:
        return tuple(formats.list_folder(folder, formats.IMAGE_SUFFIXES, "image")), None
    except formats.InputFileError as e:
        return (), str(e)


@functools.lru_cache(maxsize=8)
def _listing(folder: Path, mtime_ns: int | None) -> tuple[tuple[Path, ...], str | None]:
    return _list_images(folder)


def forget_listings() -> None:
    """Drop the cached folder listings (when the folder setting is set)."""
    _listing.cache_clear()


def _sequence_job(files: list[Path], first_frame: int, settings, clip_path=None) -> Job:
    frames = _frame_filter(settings, range(first_frame, first_frame + len(files)))
    picked = [files[f - first_frame] for f in frames]
    return Job([str(f) for f in picked], [f.name for f in picked], frames, clip_path=clip_path)


def _video_job(path: str, first_frame: int, duration: int, settings) -> Job:
    frames = _frame_filter(settings, range(first_frame, first_frame + duration))
    if not frames:
        raise GatherError("the frame range selects no frame of the video")
    offsets = range(frames[0] - first_frame, frames[-1] - first_frame + 1, settings.frame_step)
    return Job([path], [f"frame_{o:06d}.png" for o in offsets], frames, video_frames=offsets, clip_path=path)


def gather_job(context, cached: bool = False) -> Job:
    """The images to reconstruct for the scene's WorldMirror settings; GatherError explains what is
    missing. ``cached``: folders as listed when they last changed (poll and draw)."""
    s = context.scene.worldmirror
    if s.refine_gaussians and not s.import_gaussians:
        raise GatherError("Refine Gaussians refines the imported Gaussians: tick Gaussians under Outputs, or untick "
                          "Refine Gaussians")
    if s.source == "FOLDER":
        folder = Path(bpy.path.abspath(s.folder))
        if not s.folder or not folder.is_dir():
            raise GatherError(f"choose an image folder (now {s.folder or 'empty'})")
        job = _sequence_job(_image_files(folder, cached), context.scene.frame_start, s)  # image i <-> scene frame start + i
    elif s.source == "VIDEO":
        path = bpy.path.abspath(s.video)
        if not s.video or not Path(path).is_file():
            raise GatherError(f"choose a video file (now {s.video or 'empty'})")
        # A bare video has no scene placement: its first frame is the scene's start frame.
        start = context.scene.frame_start
        job = _video_job(path, start, (s.frame_end if s.use_frame_range else context.scene.frame_end) - start + 1, s)
    elif s.source == "CLIP":
        clip = s.clip
        if clip is None:
            raise GatherError("choose a Movie Clip")
        path = Path(bpy.path.abspath(clip.filepath))
        if clip.source == "SEQUENCE":
            job = _sequence_job(_image_files(path.parent, cached), clip.frame_start, s, clip_path=str(path))
        else:
            job = _video_job(str(path), clip.frame_start, clip.frame_duration, s)
        job.clip_name = clip.name
    else:
        job = _strips_job(context, s)
    if len(job.inputs) == 0 or len(job.names) == 0:
        raise GatherError("the inputs select no frame")
    if len(job.names) > s.max_views and not windowed(s, len(job.names)):
        raise GatherError(f"{len(job.names)} views exceed Max views ({s.max_views}); raise it, use a stride"
                          + ("" if s.use_windows else " or turn Windows on"))
    return job


def windowed(settings, views: int) -> bool:
    """Whether ``views`` run as overlapping windows of Max views (Windows on, more views than Max views,
    at most contract.MAX_VIEWS, and windows of 9 or more: 8 views are shared)."""
    return settings.use_windows and settings.max_views > contract.WINDOW_OVERLAP and settings.max_views < views <= \
        contract.MAX_VIEWS


def _strips_job(context, settings) -> Job:
    editor = context.scene.sequence_editor
    strips = [] if editor is None else [st for st in compat.all_strips(editor)
                                        if st.select and st.type in ("IMAGE", "MOVIE")]
    if not strips:
        raise GatherError("select image or movie strips in the Video Sequencer")
    if len(strips) == 1 and strips[0].type == "MOVIE":
        st = strips[0]
        job = _video_job(bpy.path.abspath(st.filepath), int(st.frame_start), int(st.frame_duration), settings)
        return job
    inputs, names, frames = [], [], []
    for st in sorted(strips, key=lambda x: (x.frame_final_start, x.channel)):
        if st.type != "IMAGE":
            raise GatherError(f"strip {st.name!r}: mix movie strips one at a time, or convert them to images")
        directory = Path(bpy.path.abspath(st.directory))
        for offset, element in enumerate(st.elements):
            frame = int(st.frame_start) + offset
            if st.frame_final_start <= frame < st.frame_final_end:
                inputs.append(str(directory / element.filename))
                names.append(element.filename)
                frames.append(frame)
    keep = _frame_filter(settings, frames)
    picked = [i for i, f in enumerate(frames) if f in set(keep)]
    return Job([inputs[i] for i in picked], [names[i] for i in picked], [frames[i] for i in picked])


def camera_priors_of(context, job: Job) -> tuple | None:
    """(c2w [S,4,4], K [S,3,3], (W, H)) of the chosen scene cameras; None when no camera priors are asked for.

    SELECTED: one camera per image, ``job.camera_objects`` in order if given, else the selected
    cameras in natural name order. SCENE_CAMERA: ``job.camera_objects[0]`` or the scene camera,
    evaluated at each view's scene frame.
    """
    s = context.scene.worldmirror
    if s.camera_priors == "NONE" or not (s.use_poses or s.use_lenses):
        return None
    if s.camera_priors == "SELECTED":
        cams = job.camera_objects or sorted((o for o in context.selected_objects if o.type == "CAMERA"),
                                            key=lambda o: formats.natural_key(o.name))
        if len(cams) != len(job.names):
            raise GatherError(f"{len(cams)} cameras for {len(job.names)} images; give one camera per image")
        return camera_priors(cams, context.scene)
    cam = job.camera_objects[0] if job.camera_objects else context.scene.camera
    if cam is None:
        raise GatherError("the scene has no camera to take priors from")
    return animated_camera_priors(cam, context.scene, job.scene_frames)


def write_camera_priors(path: Path, job: Job, priors: tuple) -> None:
    """cameras.json for the job from :func:`camera_priors_of`."""
    c2w, K, size = priors
    exporters.write_cameras_json(path, job.names, [size] * len(job.names), K, c2w, "blender_world")


def reconstruct_request(context, job: Job, out: Path, cameras_json: Path | None) -> contract.Request:
    """The worker's request for ``job`` from the scene's settings and the preferences (result files
    only, into ``out``; ``cameras_json``: the priors written by :func:`write_camera_priors`)."""
    settings, prefs = context.scene.worldmirror, preferences(context)
    model, offline = prefs.model_option()
    return contract.Request(
        inputs=job.inputs, out=str(out), formats=[], model=model, offline=offline, device=prefs.device,
        dtype=prefs.precision, max_views=settings.max_views,
        cameras=None if cameras_json is None else str(cameras_json), pose_output="prior",
        use_poses=settings.use_poses, use_intrinsics=settings.use_lenses,
        depth_dir=bpy.path.abspath(settings.depth_folder) if settings.depth_folder else None,
        depth_scale=settings.depth_scale,
        gaussians=settings.import_gaussians,  # nothing will show them: skip the Gaussian branch (time, memory)
        frames=job.video_frames, refine_cameras=settings.refine_cameras,
        lens=settings.solve_lens if settings.refine_cameras else None,
        solve_window=settings.solve_window if settings.refine_cameras else None,
        nodal=NODAL_OF_MOTION[settings.solve_motion] if settings.refine_cameras else None,
        window=settings.max_views if windowed(settings, len(job.names)) else None, mesh=settings.import_mesh,
        mesh_depth=settings.mesh_depth if settings.import_mesh else None,
        mesh_trim=settings.mesh_trim if settings.import_mesh else None,
        refine_gaussians=settings.refine_iterations if settings.refine_gaussians else None)  # Gaussians on: gather_job checks


def model_input_size(prefs) -> int | None:
    """The input size the chosen model declares (its configuration, read without torch:
    ``model_info.declared``), which the worker uses; None where it cannot be known here (a hub id, an
    unreadable folder)."""
    folder = model_info.model_folder(prefs)
    if folder is None:
        return None
    try:
        return model_info.declared(folder).pipeline.target_size
    except (OSError, config_module.ConfigError):
        return None


def resolved_precision(prefs) -> tuple[str | None, bool]:
    """(precision the worker will run: "fp32", "bf16" or None if not known yet, whether bf16 is
    emulated there) from the Precision preference and the runtime report the worker gave on
    Test runtime (``wm_core.precision.runtime_report``, kept in ``prefs.runtime_precision``)."""
    try:
        report = json.loads(prefs.runtime_precision) if prefs.runtime_precision else None
    except ValueError:
        report = None
    device = prefs.device if prefs.device != "auto" else ("cuda" if report and "cuda" in report else "cpu")
    info = (report or {}).get(device)
    if prefs.precision == "fp32":
        return "fp32", False
    if prefs.precision == "bf16":
        return "bf16", info is not None and not info["bf16_native"]
    return (info["auto"], False) if info else (None, False)


def estimate(num_views: int, prefs) -> str:
    """A rough time and memory estimate for the full model on a 2-core CPU in the precision that will
    run (:func:`resolved_precision`), from ``python -m wm_core bench`` on an AMX Xeon (518x378:
    bf16 3.8 / 6.6 / 14.8 / 36 s and 3.1 / 3.4 / 4.0 / 4.7 GiB for 1 / 2 / 4 / 8 views; fp32 14.0 /
    25.9 / 59.9 / 133 s and 6.0 / 6.1 / 6.7 / 8.1 GiB). Emulated bf16 (no AMX / AVX512-BF16) is about
    4x slower than fp32 (bench on an AVX512 Xeon: 1 / 2 views 50.9 / 122 s against 14.7 / 26.4 s)."""
    fp32 = (14 * num_views ** 1.08, 5.6 + 0.3 * num_views)
    bf16 = (3.7 * num_views ** 1.1, 2.95 + 0.22 * num_views)
    precision, emulated = resolved_precision(prefs)
    if precision is None:
        return (f"~{bf16[0]:.0f}-{fp32[0]:.0f} s on a 2-core CPU (full model, Auto: bf16 or fp32, Test runtime "
                f"tells), ~{bf16[1]:.1f}-{fp32[1]:.1f} GB RAM")
    if emulated:
        return f"~{4 * fp32[0]:.0f} s on a 2-core CPU (full model, bf16 emulated: ~4x fp32), ~{bf16[1]:.1f} GB RAM"
    seconds, memory = fp32 if precision == "fp32" else bf16
    return f"~{seconds:.0f} s on a 2-core CPU (full model, {precision}), ~{memory:.1f} GB RAM"


def refine_estimate(iterations: int) -> str:
    """The Gaussian refinement's time on a CPU, at least: about 1 s per iteration for 77 000 Gaussians
    (the demo model's six examples/images views on 2 free cores; 3 to 17 s on cores shared with other
    work), growing with the Gaussians, which the run has yet to make (the full model makes many more
    per view)."""
    minutes = iterations / 60
    length = f"~{minutes:.0f} min" if minutes >= 1 else f"~{iterations} s"
    return f"+ refining {iterations} iterations: {length} or more on a CPU per 77 000 Gaussians"


def clip_distortion_warning(clip, refine_cameras: bool = False) -> str | None:
    """A warning when a Movie Clip's tracking camera has lens distortion (the model assumes a pinhole);
    None with ``refine_cameras``: the camera solve fits the lens distortion itself (and sets it there)."""
    if refine_cameras:
        return None
    cam = clip.tracking.camera
    coefficients = [getattr(cam, k, 0.0) for k in ("k1", "k2", "k3", "k4", "brown_k1", "brown_k2", "brown_k3")]
    if any(abs(c) > 1e-9 for c in coefficients):
        return (f"clip {clip.name!r} has lens distortion: WorldMirror assumes a pinhole camera; undistort the "
                "footage first (Movie Clip Editor > Clip > Render Undistorted) for accurate cameras")
    return None
