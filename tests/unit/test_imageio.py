"""wm_core.imageio: image / video / depth readers and the depth / normal PNG writers."""

import os
import struct
import subprocess
import sys
import tracemalloc
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image, ImageOps

from paths import REPO
from wm_core import formats, imageio  # enables OpenCV's EXR codec (before the first EXR use, which is all it needs)
from wm_core.formats import InputFileError

RNG = np.random.default_rng(0)


def _rgb8(h=12, w=16):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _write_bgr(path, rgb):
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))
    return path


def _png_chunk(kind, payload):
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def _write_1bit_png(path, width, height):
    """A valid 1-bit grey PNG, all black, without building its pixels in memory."""
    comp, row = zlib.compressobj(9), b"\0" * (1 + (width + 7) // 8)
    idat = b"".join(comp.compress(row * 1000) for _ in range(height // 1000)) + comp.compress(row * (height % 1000))
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat + comp.flush())
                     + _png_chunk(b"IEND", b""))
    return path


# ---------------------------------------------------------------- read_image: formats and pixel types

@pytest.mark.parametrize("name", ["a.png", "a.PNG", "a.bmp", "a.tif", "a.TIFF", "a.webp"])
def test_lossless_formats_exact(tmp_path, name):
    rgb = _rgb8()
    path = tmp_path / name
    if name.lower().endswith(".webp"):
        Image.fromarray(rgb).save(path, lossless=True)
    else:
        _write_bgr(path, rgb)
    out = imageio.read_image(path)
    assert out.dtype == np.float32 and out.shape == (12, 16, 3) and out.flags.c_contiguous
    np.testing.assert_allclose(out, rgb / 255, atol=1e-6)


@pytest.mark.parametrize("name", ["a.jpg", "a.JPG", "a.jpeg"])
def test_jpeg_any_suffix_case(tmp_path, name):
    rgb = np.zeros((16, 32, 3), np.uint8)
    rgb[:, :16] = (200, 40, 10)
    rgb[:, 16:] = (10, 90, 220)
    Image.fromarray(rgb).save(tmp_path / name, quality=95)
    out = imageio.read_image(tmp_path / name)
    np.testing.assert_allclose(out[:, 4:12], rgb[:, 4:12] / 255, atol=4 / 255)  # away from the chroma edge
    np.testing.assert_allclose(out, np.asarray(Image.open(tmp_path / name)) / 255, atol=2 / 255)


def test_16bit_png_and_tiff(tmp_path):
    rgb16 = RNG.integers(0, 65536, (5, 7, 3), dtype=np.uint16)
    for name in ("d.png", "d.tif"):
        out = imageio.read_image(_write_bgr(tmp_path / name, rgb16))
        np.testing.assert_allclose(out, rgb16 / 65535, atol=1e-6)
    grey16 = np.array([[0, 1000, 65535]], np.uint16)
    cv2.imwrite(str(tmp_path / "g.png"), grey16)
    np.testing.assert_allclose(imageio.read_image(tmp_path / "g.png")[0], np.repeat(grey16[0, :, None] / 65535, 3, 1),
                               atol=1e-6)


def test_float_tiff_is_clipped(tmp_path):
    x = np.array([[[-0.5, 0.25, 2.0], [0.1, 0.2, 0.3]]], np.float32)  # RGB
    cv2.imwrite(str(tmp_path / "f.tif"), x[..., ::-1].copy(), [cv2.IMWRITE_TIFF_COMPRESSION, 1])  # not LogLuv
    out = imageio.read_image(tmp_path / "f.tif")
    np.testing.assert_allclose(out, np.clip(x, 0, 1), atol=1e-7)
    rgba = np.array([[[-1.0, 2.0, 0.5, 0.5]]], np.float32)  # clipped, then composited over white
    cv2.imwrite(str(tmp_path / "a.tif"), rgba[..., [2, 1, 0, 3]].copy(), [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    np.testing.assert_allclose(imageio.read_image(tmp_path / "a.tif")[0, 0], [0.5, 1.0, 0.75], atol=1e-7)


def test_grey_and_alpha_over_white(tmp_path):
    Image.fromarray(np.array([[0, 128, 255]], np.uint8), "L").save(tmp_path / "g.png")
    np.testing.assert_allclose(imageio.read_image(tmp_path / "g.png")[0], [[0] * 3, [128 / 255] * 3, [1] * 3],
                               atol=1e-6)
    rgba = np.array([[[255, 0, 0, 255], [255, 0, 0, 0], [0, 0, 255, 51]]], np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    a = 51 / 255
    np.testing.assert_allclose(imageio.read_image(tmp_path / "rgba.png")[0],
                               [[1, 0, 0], [1, 1, 1], [1 - a, 1 - a, 1]], atol=1e-6)
    Image.fromarray(np.array([[[0, 0], [0, 255], [100, 102]]], np.uint8), "LA").save(tmp_path / "la.png")
    v = 100 / 255 * 0.4 + 0.6
    np.testing.assert_allclose(imageio.read_image(tmp_path / "la.png")[0], [[1] * 3, [0] * 3, [v] * 3], atol=1e-6)


# ---------------------------------------------------------------- read_image: EXIF orientation

# where the stored top-left pixel is displayed, per orientation (TL, TR, BR, BL); 5-8 swap width and height
_CORNER = {1: (0, 0), 2: (0, -1), 3: (-1, -1), 4: (-1, 0), 5: (0, 0), 6: (0, -1), 7: (-1, -1), 8: (-1, 0)}


def _exif(orientation):
    exif = Image.Exif()
    exif[274] = orientation
    return exif.tobytes()


@pytest.mark.parametrize("name", ["o.png", "o.webp"])
@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_lossless(tmp_path, orientation, name):
    stored = _rgb8(6, 10)
    stored[0, 0] = (255, 0, 0)
    Image.fromarray(stored).save(tmp_path / name, exif=_exif(orientation), lossless=True)
    out = imageio.read_image(tmp_path / name)
    assert out.shape == ((6, 10, 3) if orientation < 5 else (10, 6, 3))
    r, c = _CORNER[orientation]
    np.testing.assert_array_equal(out[r, c], [1, 0, 0])
    with Image.open(tmp_path / name) as im:
        expected = np.asarray(ImageOps.exif_transpose(im).convert("RGB")) / 255
    np.testing.assert_allclose(out, expected, atol=1e-6)


def test_exif_orientation_png_chunk_after_idat(tmp_path):
    """An eXIf chunk after the pixel data (legal, and missed by Pillow's header parse) still counts."""
    stored = _rgb8(4, 8)
    _write_bgr(tmp_path / "o.png", stored)
    data = (tmp_path / "o.png").read_bytes()
    iend = data.rindex(b"IEND") - 4
    (tmp_path / "o.png").write_bytes(data[:iend] + _png_chunk(b"eXIf", _exif(6)[6:]) + data[iend:])
    np.testing.assert_allclose(imageio.read_image(tmp_path / "o.png"), np.rot90(stored, -1) / 255, atol=1e-6)


@pytest.mark.parametrize("orientation", [3, 6, 7])
@pytest.mark.parametrize("stored", [_rgb8(4, 8), _rgb8(4, 8)[..., 0],
                                    np.arange(0, 64000, 2000, np.uint16).reshape(4, 8),
                                    np.linspace(0, 1, 32, dtype=np.float32).reshape(4, 8)],
                         ids=["rgb8", "grey8", "grey16", "float"])
def test_tiff_orientation_tag(tmp_path, orientation, stored):
    """OpenCV applies the TIFF tag itself (8-bit and 16/32-bit paths): it must not be applied twice."""
    Image.fromarray(stored).save(tmp_path / "o.tif", tiffinfo={274: orientation})
    scale = {np.uint8: 255, np.uint16: 65535, np.float32: 1}[stored.dtype.type]
    expected = {3: stored[::-1, ::-1], 6: np.rot90(stored, -1), 7: stored.swapaxes(0, 1)[::-1, ::-1]}[orientation]
    if expected.ndim == 2:
        expected = np.repeat(expected[..., None], 3, axis=2)
    np.testing.assert_allclose(imageio.read_image(tmp_path / "o.tif"), expected / scale, atol=1e-6)


def test_rgba_tiff_over_white(tmp_path):
    """Pillow writes unassociated alpha, which OpenCV's 8-bit TIFF path premultiplies; cv2 writes straight."""
    rgba = np.array([[[255, 0, 0, 255], [0, 255, 0, 128], [0, 0, 255, 0], [10, 20, 30, 200]]], np.uint8)
    a = rgba[..., 3:] / 255
    expected = rgba[..., :3] / 255 * a + 1 - a
    Image.fromarray(rgba).save(tmp_path / "pil.tif")
    np.testing.assert_allclose(imageio.read_image(tmp_path / "pil.tif"), expected, atol=1 / 255)
    cv2.imwrite(str(tmp_path / "cv.tif"), rgba[..., [2, 1, 0, 3]])
    np.testing.assert_allclose(imageio.read_image(tmp_path / "cv.tif"), expected, atol=1e-6)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_jpeg(tmp_path, orientation):
    stored = np.zeros((32, 48, 3), np.uint8)
    stored[:16, :16] = (255, 0, 0)  # red top-left block, green elsewhere
    stored[stored[..., 0] == 0] = (0, 255, 0)
    Image.fromarray(stored).save(tmp_path / "o.JPG", quality=95, exif=_exif(orientation))
    out = imageio.read_image(tmp_path / "o.JPG")
    assert out.shape == ((32, 48, 3) if orientation < 5 else (48, 32, 3))
    r, c = _CORNER[orientation]
    np.testing.assert_allclose(out[r, c], [1, 0, 0], atol=0.05)
    with Image.open(tmp_path / "o.JPG") as im:
        expected = np.asarray(ImageOps.exif_transpose(im)) / 255
    np.testing.assert_allclose(out, expected, atol=3 / 255)


# ---------------------------------------------------------------- read_image: EXR

def test_exr_tone_mapping(tmp_path):
    linear = np.array([0.0, 0.001, 0.0031308, 0.18, 0.5, 1.0, 4.0, -1.0, np.nan, np.inf], np.float32)
    srgb = np.array([0.0, 0.01292, 0.04045, 0.461356, 0.735357, 1.0, 1.0, 0.0, 0.0, 0.0])
    img = np.repeat(linear[None, :, None], 3, axis=2)
    img[..., 0] = 0.0  # B channel (OpenCV order) zero: checks the channel order too
    assert cv2.imwrite(str(tmp_path / "p.EXR"), img)
    out = imageio.read_image(tmp_path / "p.EXR")
    assert out.dtype == np.float32 and out.shape == (1, 10, 3)
    np.testing.assert_allclose(out[0, :, 0], srgb, atol=1e-5)
    np.testing.assert_allclose(out[0, :, 2], 0.0, atol=1e-7)


def test_exr_premultiplied_alpha_over_white(tmp_path):
    bgra = np.array([[[0, 0, 0, 0], [0.1, 0.1, 0.1, 0.5], [0.18, 0.18, 0.18, 1]]], np.float32)
    assert cv2.imwrite(str(tmp_path / "a.exr"), bgra)
    out = imageio.read_image(tmp_path / "a.exr")[0, :, 0]
    np.testing.assert_allclose(out, [1.0, 0.797737, 0.461356], atol=1e-5)  # sRGB(0.6) = 0.797737


def test_exr_enabled_even_if_cv2_was_imported_first(tmp_path):
    """A fresh process that imports and uses cv2 before wm_core.imageio still reads EXR, without torch."""
    assert cv2.imwrite(str(tmp_path / "x.exr"), np.full((2, 3, 3), 0.18, np.float32))
    code = ("import cv2, numpy as np, sys; cv2.imdecode(cv2.imencode('.png', np.zeros((2, 2), np.uint8))[1], -1)\n"
            "from wm_core.imageio import read_image\n"
            f"v = read_image({str(tmp_path / 'x.exr')!r})[0, 0, 0]\n"
            "assert abs(v - 0.461356) < 1e-5, v\n"
            "assert 'torch' not in sys.modules and 'bpy' not in sys.modules\n")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_IO_ENABLE_OPENEXR"}
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr


def test_exr_size_read_from_header(tmp_path):
    assert cv2.imwrite(str(tmp_path / "x.exr"), np.zeros((2, 3, 3), np.float32))
    data = bytearray((tmp_path / "x.exr").read_bytes())
    at = data.index(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0") + 4
    data[at:at + 16] = struct.pack("<4i", 0, 0, 39999, 39999)
    (tmp_path / "x.exr").write_bytes(bytes(data))
    with pytest.raises(InputFileError, match=r"x\.exr.*40000x40000.*150,000,000"):
        imageio.read_image(tmp_path / "x.exr")


# ---------------------------------------------------------------- read_image: refusals

def test_huge_png_refused_before_decoding(tmp_path):
    path = _write_1bit_png(tmp_path / "huge.png", 20000, 20000)
    assert path.stat().st_size < 1_000_000
    tracemalloc.start()
    try:
        with pytest.raises(InputFileError) as err:
            imageio.read_image(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(path) in str(err.value) and "20000x20000" in str(err.value) and "150,000,000" in str(err.value)
    assert peak < 50e6  # the pixels (400 MB as 8-bit) were never allocated


def test_just_over_pixel_limit_refused(tmp_path):
    """Below Pillow's own bomb limit: refused by the header check, with the size in the message."""
    with pytest.raises(InputFileError, match=r"big\.png.*13000x12000 \(156,000,000 pixels\).*150,000,000"):
        imageio.read_image(_write_1bit_png(tmp_path / "big.png", 13000, 12000))


def test_long_side_refused(tmp_path):
    path = _write_1bit_png(tmp_path / "wide.png", 40000, 2)
    with pytest.raises(InputFileError, match=r"wide\.png.*40000x2.*32768"):
        imageio.read_image(path)
    _write_1bit_png(tmp_path / "ok.png", 300, 2)
    assert imageio.read_image(tmp_path / "ok.png").shape == (2, 300, 3)


@pytest.mark.parametrize("name", ["t.png", "t.jpg", "t.webp", "t.bmp", "t.tif", "t.exr"])
def test_truncated_files_refused(tmp_path, name):
    rgb = cv2.GaussianBlur(_rgb8(120, 160), (0, 0), 3)
    full = tmp_path / ("full" + Path(name).suffix)
    _write_bgr(full, rgb.astype(np.float32) / 255 if name.endswith(".exr") else rgb)
    imageio.read_image(full)
    data = full.read_bytes()
    (tmp_path / name).write_bytes(data[:len(data) // 2])
    with pytest.raises(InputFileError, match=str(tmp_path / name).replace(".", r"\.")):
        imageio.read_image(tmp_path / name)


def test_not_an_image(tmp_path):
    (tmp_path / "notes.png").write_text("this is text, not a PNG\n" * 20)
    (tmp_path / "empty.jpg").write_bytes(b"")
    (tmp_path / "dir.png").mkdir()
    Image.new("RGB", (4, 4)).save(tmp_path / "anim.png", format="GIF")
    for name in ("notes.png", "empty.jpg", "dir.png", "missing.png", "anim.png"):
        with pytest.raises(InputFileError, match=name.replace(".", r"\.")):
            imageio.read_image(tmp_path / name)
    with pytest.raises(InputFileError, match=r"x\.gif.*\.png"):
        imageio.read_image(tmp_path / "x.gif")


# ---------------------------------------------------------------- image_size

@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_image_size_as_displayed(tmp_path, orientation):
    Image.fromarray(_rgb8(6, 10)).save(tmp_path / "o.jpg", exif=_exif(orientation))
    Image.fromarray(_rgb8(6, 10)).save(tmp_path / "o.tif", tiffinfo={274: orientation})
    expected = (10, 6) if orientation < 5 else (6, 10)
    for name in ("o.jpg", "o.tif"):
        assert imageio.image_size(tmp_path / name) == expected
        assert imageio.read_image(tmp_path / name).shape[1::-1] == expected
    assert cv2.imwrite(str(tmp_path / "x.exr"), np.zeros((7, 9, 3), np.float32))
    assert imageio.image_size(tmp_path / "x.exr") == (9, 7)


def test_image_size_does_not_decode(tmp_path):
    path = _write_1bit_png(tmp_path / "big.png", 12000, 12000)  # 144M pixels: under the limit
    tracemalloc.start()
    try:
        size = imageio.image_size(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert size == (12000, 12000) and peak < 50e6  # decoded it would be 144 MB as 8-bit, 1.7 GB as float RGB
    with pytest.raises(InputFileError, match=r"huge\.png.*20000x20000"):
        imageio.image_size(_write_1bit_png(tmp_path / "huge.png", 20000, 20000))


# ---------------------------------------------------------------- list_folder (the rule itself: tests/unit/test_inputs_hostile.py)

def test_natural_key():
    names = ["frame10.png", "frame2.png", "Frame3.png", "frame02.png", "frame1.png", "a.png"]
    assert sorted(names, key=lambda n: (formats.natural_key(n), n)) == [
        "a.png", "frame1.png", "frame02.png", "frame2.png", "Frame3.png", "frame10.png"]


def test_list_folder_of_images(tmp_path):
    for name in ("frame10.PNG", "frame2.jpg", "frame1.exr", "img.TIF", ".hidden.txt", "Thumbs.db"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "notes.txt").write_text("ignored")
    listed = formats.list_folder(tmp_path, formats.IMAGE_SUFFIXES, "image")
    assert [p.name for p in listed] == ["frame1.exr", "frame2.jpg", "frame10.PNG", "img.TIF"]
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputFileError) as err:
        formats.list_folder(tmp_path, formats.IMAGE_SUFFIXES, "image")
    assert str(tmp_path / "notes.txt") in str(err.value) and ".png" in str(err.value)
    assert "move or remove this file" in str(err.value)


def test_list_folder_empty(tmp_path):
    (tmp_path / ".DS_Store").write_bytes(b"x")
    with pytest.raises(InputFileError, match=f"^no images in {tmp_path}"):
        formats.list_folder(tmp_path, formats.IMAGE_SUFFIXES, "image")
    with pytest.raises(InputFileError, match="not a folder"):
        formats.list_folder(tmp_path / "missing", formats.IMAGE_SUFFIXES, "image")


def test_input_file_error_is_one_type():
    """The add-on catches formats.InputFileError; imageio (and inputs) raise that very class."""
    assert imageio.InputFileError is formats.InputFileError


# ---------------------------------------------------------------- video: video_info, select_video_frames, read_video_frames

def _write_video(path, n, fps=30.0, fourcc="MJPG"):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (32, 24))
    assert writer.isOpened()
    for i in range(n):
        writer.write(np.dstack([np.zeros((24, 32)), np.full((24, 32), 8 * i), np.full((24, 32), 200)]).astype(np.uint8))
    writer.release()
    return path


def _read(path, fps=None, max_frames=None, frames=None):
    """[(index, RGB)] as the engine picks and decodes them: video_info -> select_video_frames -> read_video_frames."""
    count, source_fps, _, _ = imageio.video_info(path)
    indices = imageio.select_video_frames(count, source_fps, fps, max_frames, frames)
    return list(zip(indices, imageio.read_video_frames(path, indices)))


def _indices(frames):
    """Frame indices, each checked against the index encoded in its frame's green level."""
    for index, rgb in frames:
        assert rgb.dtype == np.float32 and rgb.shape == (24, 32, 3)
        assert abs(rgb[..., 0].mean() - 200 / 255) < 0.03 and rgb[..., 2].mean() < 0.03  # RGB order
        assert round(rgb[..., 1].mean() * 255 / 8) == index
    return [index for index, _ in frames]


def test_video_all_frames_and_sampling(tmp_path):
    path = _write_video(tmp_path / "v.avi", 30)
    assert imageio.video_info(path) == (30, 30.0, 32, 24)
    assert _indices(_read(path)) == list(range(30))
    assert _indices(_read(path, fps=10)) == list(range(0, 30, 3))
    assert _indices(_read(path, fps=7)) == list(range(0, 30, 4))  # round(30 / 7) = 4
    assert _indices(_read(path, fps=60)) == list(range(30))
    assert _indices(_read(path, max_frames=4)) == [0, 10, 19, 29]
    assert _indices(_read(path, fps=10, max_frames=4)) == [0, 9, 18, 27]
    assert _indices(_read(path, max_frames=100)) == list(range(30))
    assert _indices(_read(path, frames=range(5, 40, 10))) == [5, 15, 25]  # past the end: left out


def test_select_video_frames():
    assert imageio.select_video_frames(1000, 25.0) == list(range(1000))
    assert imageio.select_video_frames(10, 0.0, max_frames=3) == [0, 4, 9]  # no frame rate needed
    assert imageio.select_video_frames(10, 30.0, frames=range(8, 20), max_frames=5) == [8, 9]
    assert imageio.select_video_frames(10, 30.0, frames=range(10, 20)) == []
    assert imageio.select_video_frames(0, 30.0) == []
    for bad, what in ((dict(fps=0), "fps must be positive"), (dict(max_frames=0), "max_frames"),
                      (dict(frames=range(0)), "frames must be"), (dict(frames=range(3), fps=1), "without fps")):
        with pytest.raises(ValueError, match=what):
            imageio.select_video_frames(10, 30.0, **bad)
    with pytest.raises(ValueError, match="frame rate is unknown"):
        imageio.select_video_frames(10, 0.0, fps=5)


def test_video_unknown_frame_count(tmp_path, monkeypatch):
    """A container without a frame count: video_info counts with grab() and never retrieves a frame."""
    path = _write_video(tmp_path / "v.avi", 30)
    real, calls = cv2.VideoCapture, {"grab": 0, "retrieve": 0}

    class NoCount:
        def __init__(self, *args):
            self.cap = real(*args)

        def get(self, prop):
            return 0.0 if prop == cv2.CAP_PROP_FRAME_COUNT else self.cap.get(prop)

        def __getattr__(self, name):
            if name in calls:
                calls[name] += 1
            return getattr(self.cap, name)

    monkeypatch.setattr(imageio.cv2, "VideoCapture", NoCount)
    assert imageio.video_info(path)[0] == 30 and calls == {"grab": 31, "retrieve": 0}
    assert _indices(_read(path, fps=10, max_frames=4)) == [0, 9, 18, 27]


def test_video_known_count_retrieves_only_the_picked_frames(tmp_path, video_calls):
    path = _write_video(tmp_path / "v.avi", 30)
    calls = video_calls
    assert imageio.video_info(path)[0] == 30 and calls == {"grab": 0, "retrieve": 0, "read": 0}
    assert _indices(_read(path, max_frames=3)) == [0, 14, 29]
    assert calls == {"grab": 30, "retrieve": 3, "read": 0}
    calls.update(grab=0, retrieve=0)
    assert _indices(_read(path, max_frames=1)) == [0]
    assert calls == {"grab": 1, "retrieve": 1, "read": 0}  # stops decoding after the last picked frame


@pytest.mark.parametrize("name,fourcc", [("v.mp4", "mp4v"), ("v.MOV", "mp4v"), ("v.mkv", "FFV1")])
def test_video_containers(tmp_path, name, fourcc):
    assert _indices(_read(_write_video(tmp_path / name, 12, fourcc=fourcc), max_frames=3)) == [0, 6, 11]


def test_video_gif(tmp_path):
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255)]
    images = [Image.new("RGB", (8, 6), c) for c in colours]
    images[0].save(tmp_path / "a.gif", save_all=True, append_images=images[1:], duration=100)
    frames = _read(tmp_path / "a.gif")
    assert [i for i, _ in frames] == [0, 1, 2]
    for (_, rgb), colour in zip(frames, colours):
        np.testing.assert_allclose(rgb.mean(axis=(0, 1)), np.array(colour) / 255, atol=0.03)


def _rotate_mp4(path, degrees):
    """Set the clockwise display rotation of an mp4's video track (its tkhd matrix, version 0 box)."""
    data = bytearray(path.read_bytes())
    matrix = data.index(b"tkhd") + 4 + 24 + 16  # version/flags, times, track id, duration; reserved, layer...
    cos, sin = {90: (0, 1), 180: (-1, 0), 270: (0, -1)}[degrees]
    struct.pack_into(">9i", data, matrix, cos << 16, sin << 16, 0, -sin << 16, cos << 16, 0, 0, 0, 1 << 30)
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("degrees", [90, 180, 270])
def test_video_rotation_metadata(tmp_path, degrees):
    """Frames come as displayed whatever OpenCV's own default (it differs between builds), sized as video_info says."""
    writer = cv2.VideoWriter(str(tmp_path / "r.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (64, 48))
    marked = np.zeros((48, 64, 3), np.uint8)
    marked[:16, :16] = 255  # white top-left block
    for _ in range(3):
        writer.write(marked)
    writer.release()
    path = _rotate_mp4(tmp_path / "r.mp4", degrees)
    count, _, width, height = imageio.video_info(path)
    assert count == 3 and (width, height) == ((48, 64) if degrees != 180 else (64, 48))
    (frame,) = imageio.read_video_frames(path, [1])
    assert frame.shape == (height, width, 3)
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    assert cap.get(cv2.CAP_PROP_ORIENTATION_META) == degrees
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)  # OpenCV's own rotation, for comparison
    cap.grab()
    ok, bgr = cap.read()
    cap.release()
    np.testing.assert_allclose(frame, bgr[..., ::-1] / 255, atol=1e-6)
    corner = {90: (0, -1), 180: (-1, -1), 270: (-1, 0)}[degrees]  # where the top-left block is displayed
    assert frame[corner].mean() > 0.9 and frame[0, 0].mean() < 0.1


def test_video_refusals(tmp_path):
    (tmp_path / "bad.mp4").write_bytes(b"definitely not a video " * 50)
    for path, what in ((tmp_path / "bad.mp4", "not a readable video"), (tmp_path / "missing.mp4", "no such file"),
                       (tmp_path / "clip.txt", "unsupported video file type")):
        for read in (imageio.video_info, lambda p: imageio.read_video_frames(p, [0])):
            with pytest.raises(InputFileError, match=str(path).replace(".", r"\.") + ".*" + what):
                read(path)
    empty = _write_video(tmp_path / "empty.avi", 0)
    assert imageio.video_info(empty)[0] == 0
    short = _write_video(tmp_path / "short.avi", 5)
    for path, index, what in ((empty, 0, "0 decodable frames; expected a video with a decodable frame"),
                              (short, 7, "5 decodable frames; expected frames 0..4")):
        with pytest.raises(InputFileError, match=str(path).replace(".", r"\.") + f": frame {index} is past.*{what}"):
            imageio.read_video_frames(path, [0, index] if index else [0])
    with pytest.raises(ValueError, match="ascending"):
        imageio.read_video_frames(short, [3, 1])


# ---------------------------------------------------------------- read_depth

def test_depth_npy(tmp_path):
    d = RNG.random((4, 5)).astype(np.float32) * 10
    np.save(tmp_path / "a.npy", d)
    with open(tmp_path / "b.NPY", "wb") as f:
        np.save(f, d.astype(np.float64)[..., None])
    np.save(tmp_path / "c.npy", d[None])
    for name in ("a.npy", "b.NPY", "c.npy"):
        out = imageio.read_depth(tmp_path / name)
        assert out.dtype == np.float32 and out.shape == (4, 5)
        np.testing.assert_array_equal(out, d)
    np.save(tmp_path / "mm.npy", np.array([[0, 1500, 65535]], np.uint16))
    np.testing.assert_allclose(imageio.read_depth(tmp_path / "mm.npy"), [[0, 1.5, 65.535]], rtol=1e-6)
    np.testing.assert_allclose(imageio.read_depth(tmp_path / "mm.npy", depth_scale=0.01), [[0, 15, 655.35]], rtol=1e-6)


def test_depth_png16_and_exr(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.array([[0, 1234], [65534, 7], [65535, 1]], np.uint16))
    np.testing.assert_allclose(imageio.read_depth(tmp_path / "d.png"), [[0, 1.234], [65.534, 0.007], [0, 0.001]],
                               rtol=1e-6)  # 65535: saturated, "no return" -> invalid
    np.testing.assert_allclose(imageio.read_depth(tmp_path / "d.png", 0.0001),
                               [[0, 0.1234], [6.5534, 0.0007], [0, 0.0001]], rtol=1e-6)
    d = np.array([[0.0, 1.5, 1e3]], np.float32)
    cv2.imwrite(str(tmp_path / "one.exr"), d)
    cv2.imwrite(str(tmp_path / "rgb.exr"), np.dstack([d * 0 + 9, d * 0 + 9, d]))  # R (last in BGR) holds depth
    for name in ("one.exr", "rgb.exr"):
        np.testing.assert_array_equal(imageio.read_depth(tmp_path / name), d)


def test_depth_refusals(tmp_path):
    cv2.imwrite(str(tmp_path / "eight.png"), np.zeros((3, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "rgb16.png"), np.zeros((3, 3, 3), np.uint16))
    np.save(tmp_path / "nan.npy", np.array([[1, np.nan, np.inf], [-np.inf, 0, 2]], np.float32))
    np.save(tmp_path / "neg.npy", np.array([[1, -0.5]], np.float32))
    np.save(tmp_path / "rgb.npy", np.zeros((3, 3, 3), np.float32))
    np.save(tmp_path / "bool.npy", np.zeros((3, 3), bool))
    cv2.imwrite(str(tmp_path / "nan.exr"), np.array([[1, np.nan]], np.float32))
    (tmp_path / "bad.npy").write_bytes(b"not numpy")
    np.save(tmp_path / "cut.npy", np.zeros((50, 50), np.float32))
    (tmp_path / "cut.npy").write_bytes((tmp_path / "cut.npy").read_bytes()[:5000])
    (tmp_path / "d.jpg").write_bytes(b"x")
    cases = {"eight.png": "8-bit image is not a depth format", "rgb16.png": "single-channel",
             "nan.npy": "3 non-finite", "neg.npy": "1 negative", "rgb.npy": r"\(3, 3, 3\)", "bool.npy": "bool",
             "nan.exr": "1 non-finite", "bad.npy": "not a readable .npy", "cut.npy": "not a readable .npy",
             "d.jpg": "unsupported depth file type"}
    for name, what in cases.items():
        with pytest.raises(InputFileError, match=str(tmp_path / name).replace(".", r"\.") + ".*" + what):
            imageio.read_depth(tmp_path / name)


# ---------------------------------------------------------------- writers

def test_write_depth_png16_round_trip(tmp_path):
    depth = RNG.random((20, 30)) * 7.5 + 0.5
    depth[RNG.random((20, 30)) < 0.2] = 0
    depth[0, 0], depth[0, 1] = 8.0, 1e-6  # the maximum, and a tiny depth that must stay valid
    scale = imageio.write_depth_png16(tmp_path / "d.png", depth.astype(np.float32))
    assert scale == pytest.approx(8.0 / 65534)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (20, 30) and raw.max() == 65534 and raw[0, 1] == 1  # 65535 unused
    back = imageio.read_depth(tmp_path / "d.png", depth_scale=scale)
    np.testing.assert_array_equal(back > 0, depth > 0)
    big = depth >= scale / 2
    assert np.abs(back[big] - depth[big]).max() <= scale / 2 * 1.0001
    assert imageio.write_depth_png16(tmp_path / "z.png", np.zeros((2, 2))) > 0
    assert not imageio.read_depth(tmp_path / "z.png").any()
    with pytest.raises(ValueError):
        imageio.write_depth_png16(tmp_path / "n.png", np.array([[1.0, np.nan]]))


def test_write_normals_png(tmp_path):
    n = np.array([[[1, 0, -1], [-1, 0.5, 1]], [[0, -0.6, 0.8], [0, 0, 0]]], np.float32)
    imageio.write_normals_png(tmp_path / "n.png", n)
    rgb = np.asarray(Image.open(tmp_path / "n.png"))
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 2, 3)
    np.testing.assert_array_equal(rgb, [[[255, 128, 0], [0, 191, 255]], [[128, 51, 230], [128, 128, 128]]])
