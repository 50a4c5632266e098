"""Hostile inputs are refused clearly, and before any pixel is decoded: folder listing, special files,
byte and size caps, header-only planning, view names, image arrays, depth folders, intrinsics priors."""

import json
import os
import signal
import socket
import subprocess
import sys

import cv2
import numpy as np
import pytest
from PIL import Image

from paths import REPO
from peak_memory import run_measured
from wm_core import formats, imageio, inputs
from wm_core.formats import InputFileError
from wm_core.inputs import PriorError, ViewPlan, load_priors, load_views, plan_views

RNG = np.random.default_rng(7)
W, H = 64, 48


@pytest.fixture(autouse=True)
def no_hang():
    """A regression that opens a FIFO would block forever: fail the test after 20 s instead."""
    def timeout(signum, frame):
        raise TimeoutError("blocked: a FIFO or a device was opened")
    previous = signal.signal(signal.SIGALRM, timeout)
    signal.alarm(20)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def _png(path, w=W, h=H):
    assert cv2.imwrite(str(path), RNG.integers(0, 256, (h, w, 3), dtype=np.uint8))
    return path


def _images(folder, n=2):
    folder.mkdir(exist_ok=True)
    return [_png(folder / f"img_{i}.png") for i in range(n)]


def _escaped(path):
    return str(path).replace(".", r"\.")


def _list(folder, suffixes=formats.IMAGE_SUFFIXES, kind="image"):
    return [p.name for p in formats.list_folder(folder, suffixes, kind)]


# ---------------------------------------------------------------- formats.list_folder

def test_list_folder_skips_hidden_system_files_and_subfolders(tmp_path):
    _images(tmp_path)
    for name in ("._img_0.png", ".DS_Store", "Thumbs.db", "THUMBS.DB", "desktop.ini", "Desktop.INI"):
        (tmp_path / name).write_bytes(b"\0junk")
    (tmp_path / "x.png").mkdir()  # a folder named like an image
    (tmp_path / "linked").symlink_to(tmp_path / "x.png")
    assert _list(tmp_path) == ["img_0.png", "img_1.png"]


def test_list_folder_natural_order_ties_by_plain_name(tmp_path):
    for name in ("a10.png", "a9.png", "A9.png", "b.png", "a09.png"):
        (tmp_path / name).write_bytes(b"x")
    assert _list(tmp_path) == ["A9.png", "a09.png", "a9.png", "a10.png", "b.png"]  # a09, A9, a9 tie: plain name


def test_list_folder_follows_symlinks_to_regular_files(tmp_path):
    (first,) = _images(tmp_path / "src", 1)
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "a.png").symlink_to(first)
    assert _list(tmp_path / "in") == ["a.png"]


def _special(tmp_path, what):
    """A folder holding one good image and the special entry ``b.png``."""
    folder = tmp_path / "in"
    _images(folder, 1)
    entry = folder / "b.png"
    if what == "fifo":
        os.mkfifo(entry)
    elif what == "device":
        entry.symlink_to("/dev/zero")
    elif what == "socket":
        sock = socket.socket(socket.AF_UNIX)
        sock.bind(str(entry))
        sock.close()
    else:
        entry.symlink_to(folder / "gone.png")
    return folder, entry


SPECIAL = {"fifo": "a named pipe \\(FIFO\\)", "device": "a character device", "socket": "a socket",
           "broken_link": "cannot read it: a broken symbolic link"}


@pytest.mark.parametrize("what", list(SPECIAL))
def test_list_folder_refuses_special_files(tmp_path, what):
    folder, entry = _special(tmp_path, what)
    with pytest.raises(InputFileError, match=f"^{_escaped(entry)}: {SPECIAL[what]}"):
        formats.list_folder(folder, formats.IMAGE_SUFFIXES, "image")


def test_list_folder_refusals(tmp_path):
    _images(tmp_path)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputFileError, match=f"^{_escaped(tmp_path / 'notes.txt')}: not a supported image in folder "
                                             ".*move or remove this file"):
        formats.list_folder(tmp_path, formats.IMAGE_SUFFIXES, "image")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "._a.png").write_bytes(b"x")
    with pytest.raises(InputFileError, match=f"^no depth maps in {tmp_path / 'empty'}; expected files ending in .npy"):
        formats.list_folder(tmp_path / "empty", formats.DEPTH_SUFFIXES, "depth map")


def test_formats_is_pure_python(tmp_path):
    """The add-on lists folders with formats.list_folder: it must import without numpy or OpenCV."""
    _images(tmp_path, 1)
    code = ("import sys; from wm_core import formats; "
            f"print([p.name for p in formats.list_folder({str(tmp_path)!r}, formats.IMAGE_SUFFIXES, 'image')]); "
            "assert not {'numpy', 'cv2', 'PIL', 'torch'} & set(sys.modules), sorted(sys.modules)")
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and run.stdout.strip() == "['img_0.png']", run.stderr


# ---------------------------------------------------------------- imageio: regular files only, byte cap

@pytest.mark.parametrize("what", ["fifo", "device"])
def test_readers_refuse_special_files_before_opening(tmp_path, what):
    folder, _ = _special(tmp_path, what)
    pattern = SPECIAL[what] + ", not a regular file"
    entries = {"b.png": (imageio.read_image, imageio.image_size, imageio.read_depth), "d.npy": (imageio.read_depth,),
               "v.mp4": (imageio.video_info, lambda p: imageio.read_video_frames(p, [0]))}
    for name, readers in entries.items():
        entry = folder / name
        if not os.path.lexists(entry):
            (folder / "b.png").rename(entry)  # the same FIFO / device link under another name
        for read in readers:
            with pytest.raises(InputFileError, match=f"^{_escaped(entry)}: {pattern}"):
                read(entry)
        entry.rename(folder / "b.png")
    with pytest.raises(InputFileError, match=f"{_escaped(folder / 'b.png')}: {SPECIAL[what]}"):
        plan_views(folder / "b.png")


def test_files_over_the_byte_cap_are_refused_unread(tmp_path):
    big = MAX = imageio.MAX_FILE_BYTES
    for name in ("big.png", "big.npy", "big.exr"):
        with open(tmp_path / name, "wb") as f:
            f.truncate(big + 1)  # sparse: no disk used, and nothing is read
    message = f"{MAX + 1:,} bytes, over the limit of {MAX:,} bytes \\(1 GiB\\)"
    for read, name in ((imageio.read_image, "big.png"), (imageio.image_size, "big.png"),
                       (imageio.read_depth, "big.npy"), (imageio.read_depth, "big.exr")):
        with pytest.raises(InputFileError, match=f"^{_escaped(tmp_path / name)}: .*{message}"):
            read(tmp_path / name)


def test_images_under_the_minimum_side_are_refused_before_decoding(tmp_path, monkeypatch):
    _png(tmp_path / "dot.png", 1, 1)
    _png(tmp_path / "thin.png", 200, 31)
    _png(tmp_path / "ok.png", 32, 32)
    monkeypatch.setattr(inputs, "read_image", lambda path: pytest.fail("decoded"))
    for name, size in (("dot.png", "1x1"), ("thin.png", "200x31")):
        with pytest.raises(InputFileError, match=f"^{_escaped(tmp_path / name)}: {size} pixels, under the minimum of "
                                                 "32 per side; expected an image of at least 32x32"):
            load_views(tmp_path / name)
    assert plan_views(tmp_path / "ok.png").sizes == [(32, 32)]
    with pytest.raises(InputFileError, match="view_000.png: 16x40 pixels, under the minimum"):
        plan_views([np.zeros((40, 16, 3), np.float32)])


# ---------------------------------------------------------------- plan_views: headers only

def _peak_rss_gb(code):
    """Peak resident memory of a fresh Python running ``code`` (tests/peak_memory.py), and its stdout."""
    run = run_measured("-c", code)
    assert run.code == 0, run.stderr
    return run.peak_mb / 1024, run.stdout.split()


@pytest.fixture(scope="module")
def long_video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "long.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (W, H))
    frame = np.zeros((H, W, 3), np.uint8)
    for i in range(1000):
        frame[:] = (i * 7) % 256
        writer.write(frame)
    writer.release()
    return path


def test_plan_of_a_1000_frame_video_decodes_nothing(long_video, video_calls):
    calls = video_calls
    plan = plan_views(long_video)
    assert calls == {"grab": 0, "retrieve": 0, "read": 0}
    assert len(plan.names) == 1000 and plan.video_frames == list(range(1000))
    assert plan.names[0] == "frame_000000.png" and plan.names[-1] == "frame_000999.png"
    assert plan.sizes == [(W, H)] * 1000 and plan.sources == [long_video] * 1000
    assert plan.decoded_bytes == 1000 * W * H * 3 * 4
    rss, out = _peak_rss_gb(f"from wm_core.inputs import plan_views; p = plan_views({str(long_video)!r}); "
                            "print(len(p.names), len(p.video_frames))")
    assert out == ["1000", "1000"] and rss < 0.5


def test_load_views_decodes_exactly_the_planned_video_frames(long_video):
    plan = plan_views(long_video, max_frames=3)
    assert plan.video_frames == [0, 500, 999]
    views = load_views(plan)
    assert views.names == ["frame_000000.png", "frame_000500.png", "frame_000999.png"]
    levels = [round(im.mean() * 255) for im in views.images]
    assert levels == pytest.approx([0, (500 * 7) % 256, (999 * 7) % 256], abs=3)
    assert load_views(plan, max_frames=1).names == views.names  # a plan is decoded as it is
    assert plan_views(long_video, frames=range(990, 2000, 4)).video_frames == [990, 994, 998]
    with pytest.raises(InputFileError, match=f"{_escaped(long_video)}: no decodable video frame in frames 1000..1999 "
                                             r"\(the video has 1000\)"):
        plan_views(long_video, frames=range(1000, 2000))
    with pytest.raises(InputFileError, match=f"^{_escaped(long_video)}: fps must be positive"):
        plan_views(long_video, fps=0)


def test_plan_of_70_4k_jpegs_decodes_nothing(tmp_path):
    ramp = np.linspace(0, 255, 3840).astype(np.uint8)[None, :, None].repeat(2160, 0).repeat(3, 2)
    Image.fromarray(ramp).save(tmp_path / "shot_01.jpg", quality=90)
    for i in range(2, 71):
        (tmp_path / f"shot_{i:02d}.jpg").symlink_to(tmp_path / "shot_01.jpg")
    plan = plan_views(tmp_path)
    assert len(plan.names) == 70 and plan.names[-1] == "shot_70.jpg" and plan.sizes == [(3840, 2160)] * 70
    assert plan.decoded_bytes == 70 * 3840 * 2160 * 12  # 7 GB, what the caller compares with free memory
    rss, out = _peak_rss_gb(f"from wm_core.inputs import plan_views; p = plan_views({str(tmp_path)!r}); "
                            "print(len(p.names), p.decoded_bytes)")
    assert out == ["70", str(70 * 3840 * 2160 * 12)] and rss < 0.5


def test_load_views_of_a_plan_lists_nothing_again(tmp_path):
    folder = tmp_path / "in"
    first, _ = _images(folder)
    plan = plan_views(folder)
    _png(folder / "img_2.png")  # added after planning: not in the plan, not decoded
    (folder / "notes.txt").write_text("x")  # would fail a second listing
    assert load_views(plan).names == ["img_0.png", "img_1.png"]
    _png(first, 80, 60)
    with pytest.raises(InputFileError, match=f"^{_escaped(first)}: img_0.png decoded as 80x60 pixels, but its header "
                                             "says 64x48"):
        load_views(plan)


def test_load_views_refuses_a_hostile_folder_before_decoding(tmp_path, monkeypatch):
    folder, entry = _special(tmp_path, "fifo")
    monkeypatch.setattr(inputs, "read_image", lambda path: pytest.fail("decoded before refusing"))
    with pytest.raises(InputFileError, match=f"^{_escaped(entry)}: a named pipe"):
        load_views(folder)


def test_video_options_apply_to_video_only(tmp_path):
    files = _images(tmp_path / "in")
    cases = ((tmp_path / "in", dict(fps=2), f"{tmp_path / 'in'} is a folder of images"),
             (files[0], dict(max_frames=3), f"{files[0]} is an image"),
             (files, dict(frames=range(2)), "the input is a list of images"),
             ([np.zeros((H, W, 3), np.float32)], dict(fps=1), "the input is image arrays"))
    for source, options, what in cases:
        with pytest.raises(InputFileError) as err:
            plan_views(source, **options)
        assert str(err.value) == f"--fps/--max-frames/--frames apply to video input only; {what}"
    with pytest.raises(InputFileError, match=f"^{tmp_path / 'nothing'}: no such file or directory$"):
        plan_views(tmp_path / "nothing")


# ---------------------------------------------------------------- view names

@pytest.mark.parametrize("name,what", [
    ("", "view 1 has an empty name"),
    ("a\nb.png", r"image name 'a\\nb.png' contains the control character '\\n'"),
    ("a\tb.png", r"contains the control character '\\t'"),
    ("a\x00b.png", r"contains the control character '\\x00'"),
    ("a\x7fb.png", r"contains the control character '\\x7f'"),
    ("a/b.png", "contains the path separator '/'"),
    ("a\\b.png", r"contains the path separator '\\\\'"),
    ("ok.png", r"image name 'ok.png' is given twice \(views 0 and 1\)"),
])
def test_check_view_names_refusals(name, what):
    with pytest.raises(InputFileError, match=f"^the source: .*{what}"):
        formats.check_view_names(["ok.png", name], "the source")


@pytest.mark.parametrize("names,a,b,what", [
    (["a b.png", "a_b.png"], "a b.png", "a_b.png", "COLMAP image name \\(whitespace becomes _\\) 'a_b.png'"),
    (["a.b.png", "a_b.png", "a.b.jpg"], "a.b.png", "a_b.png", "output file stem \\(depth/, normals/\\) 'a_b_png'"),
    (["Photo.png", "photo.png"], "Photo.png", "photo.png", "output file stem .* 'photo_png'"),
])
def test_check_view_names_refuses_colliding_outputs(names, a, b, what):
    with pytest.raises(InputFileError, match=f"^src: images '{a}' and '{b}' both give the {what}, ignoring case; "
                                             "expected names that give distinct output files: rename one of them"):
        formats.check_view_names(names, "src")


def test_output_names():
    assert formats.output_stems(["a.png", "b.jpg"]) == ["a", "b"]
    assert formats.output_stems(["a.png", "A.jpg"]) == ["a_png", "A_jpg"]  # equal ignoring case: names kept
    assert formats.colmap_image_names(["my photo.jpg", "b\u00a0c.png"]) == ["my_photo.png", "b_c.png"]
    formats.check_view_names(["a.png", "A.jpg", "my photo.png", "frame_000001.png"], "fine")


def test_plan_refuses_bad_names_in_a_folder(tmp_path):
    _png(tmp_path / "a b.png")
    _png(tmp_path / "a_b.png")
    with pytest.raises(InputFileError, match=f"^{tmp_path}: images 'a b.png' and 'a_b.png' both give the COLMAP"):
        plan_views(tmp_path)
    (tmp_path / "a b.png").rename(tmp_path / "new\nline.png")
    with pytest.raises(InputFileError, match="control character"):
        plan_views(tmp_path)
    (tmp_path / "x").mkdir()
    with pytest.raises(InputFileError, match=r"^the image list: image name 'a_b.png' is given twice"):
        plan_views([tmp_path / "a_b.png", _png(tmp_path / "x" / "a_b.png")])


# ---------------------------------------------------------------- image arrays

def test_integer_arrays_scaled_by_their_range():
    grey8 = np.array([[0, 51, 255]], np.uint8).repeat(32, 0).repeat(11, 1)
    rgb16 = np.full((32, 32, 3), 13107, np.uint16)
    rgba = np.zeros((32, 32, 4), np.uint8)
    rgba[..., 3] = 51  # 20 % opaque black over white
    views = load_views([grey8, rgb16, rgba])
    assert all(im.dtype == np.float32 and im.shape[2] == 3 for im in views.images)
    np.testing.assert_allclose(views.images[0][0, ::11, 0], [0, 0.2, 1], atol=1e-6)
    np.testing.assert_allclose(views.images[1], 0.2, atol=1e-6)
    np.testing.assert_allclose(views.images[2], 0.8, atol=1e-6)
    stacked = load_views(np.full((2, 32, 40, 3), 0.5, np.float64))
    assert stacked.names == ["view_000.png", "view_001.png"] and stacked.sizes == [(40, 32)] * 2


@pytest.mark.parametrize("array,what", [
    (np.full((32, 32, 3), 200, np.int64), "image array of dtype int64; expected uint8 \\(0..255\\), uint16 "
                                          "\\(0..65535\\) or floats in \\[0, 1\\]"),
    (np.ones((32, 32, 3), np.int32), "dtype int32"),
    (np.ones((32, 32, 3), bool), "dtype bool"),
    (np.full((32, 32, 3), 128.0), "float image array has values up to 128, above 1; expected floats in \\[0, 1\\] "
                                  "\\(divide 0..255 values by 255\\)"),
    (np.full((32, 32, 3), -0.25, np.float32), "values down to -0.25, below 0"),
    (np.full((32, 32, 3), np.nan, np.float32), "NaN/Inf"),
    (np.full((32, 32, 2), 0.5, np.float32), "must be \\[H, W, 3\\]"),
])
def test_bad_arrays_are_refused(array, what):
    with pytest.raises(InputFileError, match=f"^view_001.png: .*{what}"):
        plan_views([np.zeros((32, 32, 3), np.float32), array])


# ---------------------------------------------------------------- depth folder

def test_depth_folder_by_the_listing_rule(tmp_path):
    plan = plan_views(_images(tmp_path / "in"))
    depth = tmp_path / "depth"
    depth.mkdir()
    for i in range(2):
        np.save(depth / f"img_{i}.npy", np.full((H, W), 2.0, np.float32))
    (depth / "._img_0.npy").write_bytes(b"junk")  # macOS resource fork: skipped
    (depth / "img_0.png").mkdir()  # a subfolder: skipped
    priors = load_priors(plan, depth=depth)  # a plan will do: no image decoded
    assert [d.shape for d in priors.depth] == [(H, W)] * 2
    (depth / "img_0.png").rmdir()
    cv2.imwrite(str(depth / "img_0.png"), np.full((H, W), 2000, np.uint16))
    with pytest.raises(PriorError, match=f"^{_escaped(depth / 'img_0.npy')} and {_escaped(depth / 'img_0.png')}: two "
                                         "depth maps for the file stem 'img_0'; expected one per image"):
        load_priors(plan, depth=depth)
    (depth / "img_0.png").unlink()
    os.mkfifo(depth / "img_9.npy")
    with pytest.raises(InputFileError, match=f"^{_escaped(depth / 'img_9.npy')}: a named pipe"):
        load_priors(plan, depth=depth)
    (depth / "img_9.npy").unlink()
    (depth / "notes.txt").write_text("x")
    with pytest.raises(InputFileError, match="not a supported depth map in folder"):
        load_priors(plan, depth=depth)


def test_saturated_png_depth_is_invalid(tmp_path):
    plan = plan_views(_images(tmp_path / "in", 1))
    depth = tmp_path / "depth"
    depth.mkdir()
    cv2.imwrite(str(depth / "img_0.png"), np.full((H, W), 65535, np.uint16))
    with pytest.raises(PriorError, match="depth of img_0.png .*all values are 0"):
        load_priors(plan, depth=depth)
    half = np.full((H, W), 65535, np.uint16)
    half[:, : W // 2] = 3000
    cv2.imwrite(str(depth / "img_0.png"), half)
    (got,) = load_priors(plan, depth=depth).depth
    np.testing.assert_allclose(got[:, : W // 2], 3.0)
    assert not got[:, W // 2:].any()


# ---------------------------------------------------------------- intrinsics priors

def _K(fx, fy):
    return np.array([[fx, 0, W / 2], [0, fy, H / 2], [0, 0, 1]])


def test_plausible_intrinsics_are_kept():
    plan = ViewPlan(["a.png", "b.png"], [None, None], [(W, H)] * 2)
    for fx, fy in ((0.05 * W, 0.05 * W), (100 * W, 100 * W), (60, 12), (60, 300)):
        np.testing.assert_array_equal(load_priors(plan, intrinsics=[_K(60, 60), _K(fx, fy)]).K[1], _K(fx, fy))


@pytest.mark.parametrize("fx,fy,what", [
    (3.0, 3.0, "fx=3 px is implausible for a 64x48 image; expected 3.2 to 6400 px \\(0.05 to 100 times its longer side\\)"),
    (60.0, 7000.0, "fy=7000 px is implausible for a 64x48 image"),
    (60.0, 10.0, "fx/fy = 6 \\(fx=60, fy=10\\) is implausible; expected 0.2 to 5"),
])
def test_implausible_intrinsics_are_refused(fx, fy, what):
    plan = ViewPlan(["a.png", "b.png"], [None, None], [(W, H)] * 2)
    with pytest.raises(PriorError, match=f"^intrinsics of b.png \\(array\\): {what}"):
        load_priors(plan, intrinsics=[_K(60, 60), _K(fx, fy)])


def test_implausible_intrinsics_from_cameras_json_name_the_file(tmp_path):
    plan = ViewPlan(["a.png"], [None], [(W, H)])
    cameras = tmp_path / "cameras.json"
    view = {"name": "a.png", "width": W * 10, "height": H * 10, "K": _K(70000, 70000).tolist(),
            "c2w": np.eye(4).tolist()}
    cameras.write_text(json.dumps({"schema": 1, "frame": "rig", "views": [view]}))
    with pytest.raises(PriorError, match=f"^intrinsics of a.png \\({_escaped(cameras)}\\): fx=7000 px is implausible "
                                         "for a 64x48 image"):
        load_priors(plan, cameras=cameras)
