"""Solve the camera of an image sequence with Blender's motion tracker (libmv), as an artist would.

This is the incumbent in the camera-solve benchmark: Blender's own tracker driven through bpy with
its defaults. It loads the frames as a MovieClip, types in the camera an artist believes in, detects
features on the first frame, tracks them forward through the whole shot, solves the camera and
writes what Blender found as JSON.

Run it inside Blender (or the repo's bpy launcher):

    WM_BPY_VENV=.venv tools/blender -b --factory-startup --python-exit-code 1 \\
        --python tools/track_blender.py -- FRAMES_DIR OUT.json \\
        [--focal-px F] [--refine focal,k1,k2] [--keyframes auto|A,B] [--detect THRESHOLD,MIN_DISTANCE]

FRAMES_DIR  every *.png in the folder, sorted by name, is one frame (other files are ignored). The
            names must number a consecutive sequence (000000_rgb.png, 000001_rgb.png, ...), since
            Blender loads it as an image sequence from the first file.
--focal-px  the focal length the artist types in, in pixels. The tracking camera gets a 36 mm
            sensor, pixel aspect 1 and focal_length = F * 36 / width in millimetres (Blender's
            default unit). Without it Blender's default focal (24 mm) stays.
--refine    intrinsics that the solve refines, comma-separated: focal, principal_point, k1, k2, k3
            (Blender refines all radial coefficients together, so any k turns on radial
            refinement), p1, p2 (tangential, unused by the Polynomial model). Default: none, as in
            Blender.
--keyframes `auto` (default) lets Blender choose the two initial keyframes
            (use_keyframe_selection, the usual artist choice); `A,B` fixes them, as 0-based frame
            indices like everything in the output.
--detect    detect_features' threshold and minimum distance in px (default: its own, 0.5 and 120),
            what an artist lowers on a plate where the defaults find a handful of features.

Steps and settings. Everything is Blender's default except the camera above, the keyframes and the
refinement: distortion model Polynomial with k1 = k2 = k3 = 0, detect_features (its defaults unless
--detect) on the first frame, track_markers(backwards=False, sequence=True), solve_camera. Tracks that die are
handled the way an artist would do it with the fewest clicks: when fewer than MIN_TRACKS_AT_END
tracks reach the last frame, features are detected again on the middle frame and tracked backwards
to the start and forwards to the end, once. The operators run in a CLIP_EDITOR: the largest area of
the (hidden) window is turned into one showing the clip, under context.temp_override.

OUT.json holds:
    blender         bpy.app.version_string
    frames          N; frame i is the i-th PNG (Blender's clip frame i + 1)
    width, height   image size in pixels
    solved          per frame, whether Blender reconstructed a camera there
    c2w             per frame, the camera-to-world 4x4 (row-major lists) or null where unsolved. The
                    world is Blender's tracking world (arbitrary origin, rotation and scale); the
                    camera axes are OpenCV's: x right, y down, z forward (Blender's camera looks
                    down -z with y up, so c2w = matrix @ diag(1, -1, -1, 1)).
    K               3x3 intrinsics in pixels after the solve, OpenCV style (origin at the top-left
                    corner, y down). Pixel (i, j) covers [i, i+1] x [j, j+1], so the image centre is
                    (width/2, height/2): Blender's principal_point_pixels is measured the same way
                    but from the bottom-left corner, hence cy = height - its y.
    distortion      {"k1", "k2", "k3"}: Blender's Polynomial model after the solve
    solve_error_px  reconstruction.average_error, Blender's mean reprojection error in pixels
    tracks          number of tracks
    seconds         wall time of detect + track + solve
    settings        what was used
    error           only when the solve failed; then every frame is unsolved

A failed solve still writes OUT.json and exits 0; bad arguments exit non-zero.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import bpy
from mathutils import Matrix

SENSOR_WIDTH_MM = 36.0
# Fewer tracks than this reaching the last frame triggers the one re-detection pass (a solve needs
# at least 8 tracks common to both keyframes).
MIN_TRACKS_AT_END = 8
# --refine names -> the MovieTrackingSettings flag each one turns on (same names in 4.2 to 5.3).
REFINE_FLAGS = {
    "focal": "refine_intrinsics_focal_length",
    "principal_point": "refine_intrinsics_principal_point",
    "k1": "refine_intrinsics_radial_distortion",
    "k2": "refine_intrinsics_radial_distortion",
    "k3": "refine_intrinsics_radial_distortion",
    "p1": "refine_intrinsics_tangential_distortion",
    "p2": "refine_intrinsics_tangential_distortion",
}
# Blender camera axes (x right, y up, looking down -z) -> OpenCV camera axes: flip y and z.
BLENDER_TO_OPENCV_CAMERA = Matrix.Diagonal((1.0, -1.0, -1.0, 1.0))


def parse_args(argv):
    """Parse and check the arguments after `--`; exit non-zero with a message when they are bad."""
    parser = argparse.ArgumentParser(
        prog="track_blender.py", description="Solve a camera with Blender's motion tracker."
    )
    parser.add_argument("frames_dir", type=Path, help="folder of PNG frames")
    parser.add_argument("out_json", type=Path, help="result file to write")
    parser.add_argument("--focal-px", type=float, help="focal length in pixels typed in")
    parser.add_argument("--refine", default="", help="comma-separated: " + ",".join(REFINE_FLAGS))
    parser.add_argument("--keyframes", default="auto", help="auto, or A,B (0-based frames)")
    parser.add_argument("--detect", default="", metavar="THRESHOLD,MIN_DISTANCE",
                        help="detect_features' threshold and minimum distance (px) instead of its defaults "
                             "(0.5, 120), as an artist lowers them on a plate where the defaults find few features")
    args = parser.parse_args(argv)

    if not args.frames_dir.is_dir():
        parser.error(f"{args.frames_dir} is not a folder")
    args.frames = sorted(path for path in args.frames_dir.iterdir() if path.suffix.lower() == ".png")
    if not args.frames:
        parser.error(f"{args.frames_dir} holds no PNG files")
    if args.focal_px is not None and not args.focal_px > 0:
        parser.error("--focal-px must be positive")
    args.refine = [name.strip() for name in args.refine.split(",") if name.strip()]
    unknown = [name for name in args.refine if name not in REFINE_FLAGS]
    if unknown:
        parser.error(f"unknown --refine name(s) {unknown}; known: {', '.join(REFINE_FLAGS)}")
    try:
        args.detect = dict(zip(("threshold", "min_distance"), (float(args.detect.split(",")[0]),
                                                               int(args.detect.split(",")[1])))) if args.detect else {}
    except (ValueError, IndexError):
        parser.error(f"--detect {args.detect!r}: expected THRESHOLD,MIN_DISTANCE, e.g. 0.01,30")
    if args.keyframes != "auto":
        try:
            args.keyframes = [int(part) for part in args.keyframes.split(",")]
        except ValueError:
            parser.error("--keyframes must be auto or A,B")
        if len(args.keyframes) != 2 or not 0 <= args.keyframes[0] < args.keyframes[1] < len(args.frames):
            parser.error(f"--keyframes A,B needs 0 <= A < B < {len(args.frames)}")
    return args


def load_clip(frames):
    """Load the frames as an image-sequence MovieClip starting at frame 1, and fit the scene to it."""
    clip = bpy.data.movieclips.load(str(frames[0]))
    if clip.source != "SEQUENCE" or clip.frame_duration != len(frames):
        sys.exit(
            f"track_blender.py: Blender reads {frames[0].name} as a {clip.source.lower()} of "
            f"{clip.frame_duration} frames, but the folder has {len(frames)} PNGs; the names "
            "must number a consecutive sequence"
        )
    clip.frame_start = 1
    clip.frame_offset = 0
    scene = bpy.context.scene
    scene.frame_start = 1
    scene.frame_end = len(frames)
    return clip


def set_camera(clip, focal_px):
    """Type in the camera: 36 mm sensor, pixel aspect 1, the focal, Polynomial with no distortion."""
    camera = clip.tracking.camera
    camera.sensor_width = SENSOR_WIDTH_MM
    camera.pixel_aspect = 1.0
    if focal_px is not None:
        camera.focal_length = focal_px * SENSOR_WIDTH_MM / clip.size[0]
    camera.distortion_model = "POLYNOMIAL"
    camera.k1 = camera.k2 = camera.k3 = 0.0


def clip_editor(clip):
    """Turn the window's largest area into a CLIP_EDITOR showing the clip; return the override."""
    window = bpy.context.window_manager.windows[0]
    area = max(window.screen.areas, key=lambda candidate: candidate.width * candidate.height)
    area.type = "CLIP_EDITOR"
    area.spaces.active.clip = clip
    region = next(region for region in area.regions if region.type == "WINDOW")
    return {"window": window, "area": area, "region": region}


def go_to_frame(editor, frame):
    """Make `frame` (1-based) current for the scene and for the clip editor the operators read.

    Headless, nothing redraws the editor, so scene.frame_set alone leaves its frame where it was.
    """
    bpy.context.scene.frame_set(frame)
    editor["area"].spaces.active.clip_user.frame_current = frame


def tracks_reaching(tracks, frame):
    """Number of tracks with an enabled marker on `frame`."""
    return sum(
        1
        for track in tracks
        if (marker := track.markers.find_frame(frame, exact=True)) is not None and not marker.mute
    )


def detect_and_track(clip, editor, detect):
    """Detect on the first frame and track forwards; re-detect on the middle frame if tracks die.

    ``detect``: detect_features' arguments (empty: its defaults). Returns how many tracks reached the
    last frame, for the settings. Operator failures raise RuntimeError, as bpy.ops does.
    """
    n_frames = clip.frame_duration
    tracks = clip.tracking.objects.active.tracks
    with bpy.context.temp_override(**editor):
        go_to_frame(editor, 1)
        bpy.ops.clip.detect_features(**detect)
        bpy.ops.clip.track_markers(backwards=False, sequence=True)
        reaching_end = tracks_reaching(tracks, n_frames)
        redetected = reaching_end < MIN_TRACKS_AT_END
        if redetected:
            middle = (n_frames + 1) // 2
            go_to_frame(editor, middle)
            bpy.ops.clip.detect_features(**detect)  # selects only the new tracks, which are then tracked
            bpy.ops.clip.track_markers(backwards=True, sequence=True)
            go_to_frame(editor, middle)
            bpy.ops.clip.track_markers(backwards=False, sequence=True)
    return {
        "tracks_reaching_end_first_pass": reaching_end,
        "redetected_at_middle_frame": redetected,
        "tracks_reaching_end": tracks_reaching(tracks, n_frames),
    }


def solve(editor):
    """Solve the camera with the clip's tracking settings (raises RuntimeError when it fails)."""
    with bpy.context.temp_override(**editor):
        bpy.ops.clip.solve_camera()


def intrinsics(camera, width, height):
    """The tracking camera's K in pixels, OpenCV style, with pixel (i, j) covering [i, i+1]."""
    focal = camera.focal_length_pixels
    principal_x, principal_y_from_bottom = camera.principal_point_pixels
    return [
        [focal, 0.0, principal_x],
        [0.0, focal * camera.pixel_aspect, height - principal_y_from_bottom],
        [0.0, 0.0, 1.0],
    ]


def camera_to_world_opencv(matrix):
    """A reconstructed camera's matrix (Blender camera axes) as an OpenCV-axes c2w list."""
    return [list(row) for row in matrix @ BLENDER_TO_OPENCV_CAMERA]


def main():
    args = parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else [])
    clip = load_clip(args.frames)
    n_frames = clip.frame_duration
    width, height = clip.size
    set_camera(clip, args.focal_px)

    tracking = clip.tracking
    tracking_object = tracking.objects.active
    tracking.settings.use_keyframe_selection = args.keyframes == "auto"
    if args.keyframes != "auto":
        tracking_object.keyframe_a, tracking_object.keyframe_b = (index + 1 for index in args.keyframes)
    refine_flags = sorted({REFINE_FLAGS[name] for name in args.refine})
    for flag in refine_flags:
        setattr(tracking.settings, flag, True)

    editor = clip_editor(clip)
    result = {"blender": bpy.app.version_string, "frames": n_frames, "width": width, "height": height}
    settings = {
        "sensor_width_mm": SENSOR_WIDTH_MM,
        "focal_px_typed": args.focal_px,
        "focal_mm_typed": tracking.camera.focal_length,
        "distortion_model": tracking.camera.distortion_model,
        "refine": args.refine,
        "refine_flags": refine_flags,
        "detect_features": args.detect or "operator defaults",
    }
    error = None
    start = time.perf_counter()
    try:
        settings.update(detect_and_track(clip, editor, args.detect))
        solve(editor)
    except RuntimeError as failure:
        error = str(failure).strip()
    seconds = time.perf_counter() - start

    reconstruction = tracking_object.reconstruction
    cameras = {}
    if error is None:
        cameras = {camera.frame - 1: camera.matrix.copy() for camera in reconstruction.cameras}
    if error is None and not cameras:
        error = "Blender reconstructed no cameras"
    settings["keyframes"] = "auto" if args.keyframes == "auto" else "given"
    # Blender writes the keyframes it chose back only when the solve succeeds.
    settings["keyframes_used"] = (
        [tracking_object.keyframe_a - 1, tracking_object.keyframe_b - 1] if cameras else None
    )
    result.update(
        solved=[index in cameras for index in range(n_frames)],
        c2w=[
            camera_to_world_opencv(cameras[index]) if index in cameras else None
            for index in range(n_frames)
        ],
        K=intrinsics(tracking.camera, width, height),
        distortion={"k1": tracking.camera.k1, "k2": tracking.camera.k2, "k3": tracking.camera.k3},
        solve_error_px=reconstruction.average_error if cameras else None,
        tracks=len(tracking_object.tracks),
        seconds=seconds,
        settings=settings,
    )
    if error is not None:
        result["error"] = error
    args.out_json.parent.mkdir(parents=True, exist_ok=True)
    args.out_json.write_text(json.dumps(result, indent=1))
    print(
        f"track_blender.py: Blender {result['blender']}: {result['tracks']} tracks, "
        f"{sum(result['solved'])}/{n_frames} frames solved, error {result['solve_error_px']} px, "
        f"{result['seconds']:.2f} s" + (f"; failed: {error}" if error else "")
    )


main()
