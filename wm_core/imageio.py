"""Reading images, video frames and depth maps; writing depth and normal maps (numpy/OpenCV/Pillow).

Conventions: images come back as float32 RGB [H, W, 3] in [0, 1], display-referred sRGB, sized as
displayed (EXIF orientation applied). Depth maps are float32 [h, w] in metres, 0 = invalid.
Only regular files are opened (os.stat first: a FIFO is never waited on, a device never read).
Problems with a file raise :class:`InputFileError` naming the file, what is wrong and what was
expected. Never imports torch or bpy (the Blender add-on uses this module).
"""

from __future__ import annotations

import io
import math
import os
import struct
import warnings
from pathlib import Path

# OpenCV reads this once, at its first EXR decode, so it only needs to precede that (not the import).
os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image, TiffImagePlugin  # noqa: E402

from .formats import DEPTH_SUFFIXES, IMAGE_SUFFIXES, VIDEO_SUFFIXES, InputFileError, regular_file_size  # noqa: E402

MAX_IMAGE_PIXELS = 150_000_000
MAX_IMAGE_SIDE = 32768
MAX_FILE_BYTES = 1 << 30  # images and depth maps are read whole; videos are streamed

_EXR_MAGIC = b"\x76\x2f\x31\x01"
_TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_PILLOW_FORMATS = ("PNG", "JPEG", "MPO", "WEBP", "BMP")


def _check_suffix(path: Path, suffixes: tuple[str, ...], kind: str) -> None:
    if path.suffix.lower() not in suffixes:
        raise InputFileError(f"{path}: unsupported {kind} file type {path.suffix!r}; "
                             f"expected one of {', '.join(suffixes)} (any case)")


def _check_file_bytes(path: Path, size: int, kind: str) -> None:
    if size > MAX_FILE_BYTES:
        raise InputFileError(f"{path}: {kind} file of {size:,} bytes, over the limit of {MAX_FILE_BYTES:,} bytes "
                             f"({MAX_FILE_BYTES / 2**30:g} GiB); expected a smaller file")


def _read_bytes(path: Path, kind: str) -> bytes:
    """The bytes of a regular file (checked before opening: never a FIFO or a device) of at most
    MAX_FILE_BYTES; as many as os.stat gave, even if the file grew since."""
    size = regular_file_size(path, kind)
    _check_file_bytes(path, size, kind)
    try:
        with open(path, "rb") as f:
            return f.read(size)
    except OSError as e:
        raise InputFileError(f"{path}: cannot read the file ({e.strerror or e}); expected a readable file") from e


def _check_size(path: Path, width: int, height: int) -> None:
    if width * height > MAX_IMAGE_PIXELS or max(width, height) > MAX_IMAGE_SIDE:
        raise InputFileError(f"{path}: image is {width}x{height} ({width * height:,} pixels), over the limit of "
                             f"{MAX_IMAGE_PIXELS:,} pixels and {MAX_IMAGE_SIDE} pixels per side; downscale it")


def _exr_size(path: Path, data: bytes) -> tuple[int, int]:
    """(width, height) of the EXR data window, from the header's attribute list."""
    try:
        pos = 8
        while data[pos] != 0:  # attributes: name\0 type\0 int32 size, value; an empty name ends the header
            name_end = data.index(b"\0", pos)
            type_end = data.index(b"\0", name_end + 1)
            (size,) = struct.unpack_from("<i", data, type_end + 1)
            if data[pos:name_end] == b"dataWindow":
                x0, y0, x1, y1 = struct.unpack_from("<4i", data, type_end + 5)
                return x1 - x0 + 1, y1 - y0 + 1
            pos = type_end + 5 + size
    except (IndexError, ValueError, struct.error):
        pass
    raise InputFileError(f"{path}: damaged OpenEXR header (no dataWindow); expected a valid .exr file")


def _png_exif(data: bytes) -> bytes | None:
    """Payload of the PNG eXIf chunk, wherever it sits (Pillow only sees one placed before IDAT)."""
    pos = 8
    while pos + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        if kind == b"eXIf":
            return data[pos + 8:pos + 8 + length]
        if kind == b"IEND":
            break
        pos += 12 + length
    return None


def _tiff_header(path: Path, data: bytes) -> tuple[int, int, bool]:
    """(width, height, premultiplied) as OpenCV decodes it, from the first IFD (Pillow refuses float RGB TIFFs).

    OpenCV applies the TIFF orientation tag itself, and its 8-bit path (libtiff RGBA) premultiplies
    unassociated alpha, so colour comes premultiplied for associated alpha or for 8-bit samples.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow warns and skips tags it cannot read
            ifd = TiffImagePlugin.ImageFileDirectory_v2(data[:16] if data[2] == 43 else data[:8])
            fp = io.BytesIO(data)
            fp.seek(ifd.next)
            ifd.load(fp)
            width, height = int(ifd[256]), int(ifd[257])
            extra, bits = ifd.get(338, (0,)), ifd.get(258, (1,))
            premultiplied = 1 in extra or (2 in extra and max(bits) <= 8)
            transposed = ifd.get(274, 1) in (5, 6, 7, 8)
    except Exception as e:  # noqa: BLE001  (any parse failure means a damaged header)
        raise InputFileError(f"{path}: damaged or truncated TIFF header ({e!r}); expected a valid TIFF") from e
    return (height, width, premultiplied) if transposed else (width, height, premultiplied)


def _pillow_size(data: bytes) -> str:
    """'W x H' from a header Pillow refuses to open (its decompression-bomb guard)."""
    previous, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
    try:
        w, h = Image.open(io.BytesIO(data)).size
        return f"{w}x{h} = {w * h:,} pixels"
    finally:
        Image.MAX_IMAGE_PIXELS = previous


def _pillow_open(path: Path, data: bytes) -> Image.Image:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            im = Image.open(io.BytesIO(data))
        except Image.DecompressionBombError as e:
            raise InputFileError(f"{path}: image too large ({_pillow_size(data)}); the limit is {MAX_IMAGE_PIXELS:,} pixels "
                                 f"and {MAX_IMAGE_SIDE} pixels per side; downscale it") from e
        except (OSError, SyntaxError, ValueError) as e:
            reason = "unknown format" if isinstance(e, Image.UnidentifiedImageError) else str(e)
            raise InputFileError(f"{path}: not a readable image ({reason}); expected "
                                 f"PNG, JPEG, WEBP, BMP, TIFF or OpenEXR content") from e
    if im.format not in _PILLOW_FORMATS:
        raise InputFileError(f"{path}: {im.format} content is not supported; expected PNG, JPEG, WEBP, BMP, "
                             f"TIFF or OpenEXR")
    return im


def _inspect(path: Path, data: bytes) -> tuple[int, int, object, bool]:
    """(width, height as OpenCV decodes it, EXIF orientation left to apply, colour premultiplied by alpha).

    Reads only the header, and refuses oversized images before any decoding.
    """
    orientation = 1
    if data[:4] == _EXR_MAGIC:
        (width, height), premultiplied = _exr_size(path, data), True
    elif data[:4] in _TIFF_MAGICS:
        width, height, premultiplied = _tiff_header(path, data)
    else:
        im = _pillow_open(path, data)
        (width, height), premultiplied = im.size, False
        try:
            exif = im.getexif() if im.format != "PNG" else Image.Exif()
            if im.format == "PNG" and (raw := _png_exif(data)):
                exif.load(raw)
            orientation = exif.get(274, 1)
        except (OSError, SyntaxError, ValueError, struct.error):  # damaged EXIF: shown as stored, like viewers do
            pass
    _check_size(path, width, height)
    return width, height, orientation, premultiplied


def _decode(path: Path, data: bytes, width: int, height: int) -> np.ndarray:
    """OpenCV decode with bit depth and alpha kept: BGR[A] or grey, oriented only for TIFF.

    Decoding from memory matters: OpenCV's in-memory JPEG source fails on a truncated stream, whereas
    cv2.imread pads a truncated JPEG with grey and returns it.
    """
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise InputFileError(f"{path}: OpenCV cannot decode it ({e}); expected a readable image") from e
    if img is None or img.shape[:2] != (height, width):
        raise InputFileError(f"{path}: truncated or damaged image data (header says {width}x{height}); "
                             f"expected a complete file")
    return img


def _srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer function of values in [0, 1]."""
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)


def _to_rgb(path: Path, img: np.ndarray, linear: bool, premultiplied: bool) -> np.ndarray:
    if img.ndim == 2:
        img = img[:, :, None]
    if img.dtype == np.uint8:
        x = img.astype(np.float32) / 255
    elif img.dtype == np.uint16:
        x = img.astype(np.float32) / 65535
    elif img.dtype.kind == "f":
        x = np.nan_to_num(img.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    else:
        raise InputFileError(f"{path}: unsupported sample type {img.dtype}; expected 8/16-bit integer or float")
    channels = x.shape[2]
    if channels > 4:
        raise InputFileError(f"{path}: {channels} channels; expected grey, grey+alpha, RGB or RGBA")
    rgb = np.repeat(x[..., :1], 3, axis=2) if channels < 3 else x[..., 2::-1]
    if not linear:
        rgb = np.clip(rgb, 0, 1)
    if channels in (2, 4):  # over opaque white
        alpha = np.clip(x[..., -1:], 0, 1)
        rgb = (rgb if premultiplied else rgb * alpha) + (1 - alpha)
    rgb = np.clip(rgb, 0, 1)
    return _srgb_encode(rgb) if linear else rgb


_ORIENT = {  # EXIF orientation -> stored array to displayed array
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.swapaxes(0, 1),
    6: lambda a: np.rot90(a, -1),
    7: lambda a: a.swapaxes(0, 1)[::-1, ::-1],
    8: lambda a: np.rot90(a, 1),
}
_TRANSPOSING = (5, 6, 7, 8)


def _image_header(path: Path) -> tuple[bytes, int, int, object, bool]:
    """(file bytes, then what _inspect finds): every refusal that needs no decoding."""
    _check_suffix(path, IMAGE_SUFFIXES, "image")
    data = _read_bytes(path, "image")
    return (data, *_inspect(path, data))


def image_size(path) -> tuple[int, int]:
    """(width, height) of an image file as displayed (EXIF orientation applied), from its header.

    The file is read (as read_image would) but no pixel is decoded; what read_image refuses before
    decoding is refused here too.
    """
    _, width, height, orientation, _ = _image_header(Path(path))
    return (height, width) if orientation in _TRANSPOSING else (width, height)


def read_image(path) -> np.ndarray:
    """Read a PNG/JPEG/WEBP/BMP/TIFF/EXR file -> float32 RGB [H, W, 3] in [0, 1], as displayed.

    EXIF orientation (the TIFF tag too) is applied; alpha is composited over opaque white; grey is
    replicated; 8/16-bit samples are divided by 255/65535; float TIFF is taken as display-referred
    and clipped (note: cv2.imwrite stores float RGB TIFF as lossy LogLuv by default). EXR is
    linear scene-referred: non-finite values -> 0, alpha (premultiplied) over white, then clipped to
    [0, 1] and encoded with the sRGB transfer function (IEC 61966-2-1 piecewise curve).
    Refused before decoding: anything but a regular file (checked before opening it), files over
    MAX_FILE_BYTES, images over MAX_IMAGE_PIXELS pixels or MAX_IMAGE_SIDE per side.
    """
    path = Path(path)
    data, width, height, orientation, premultiplied = _image_header(path)
    rgb = _to_rgb(path, _decode(path, data, width, height), data[:4] == _EXR_MAGIC, premultiplied)
    rgb = _ORIENT.get(orientation, lambda a: a)(rgb)
    return np.ascontiguousarray(rgb, dtype=np.float32)


def _spread(items: list, n: int) -> list:
    """n items evenly spread over the list, first and last included (all of them when n >= len)."""
    if n >= len(items):
        return list(items)
    return [items[i] for i in np.round(np.linspace(0, len(items) - 1, n)).astype(int)]


_ROTATE = {90: lambda a: np.rot90(a, -1), 180: lambda a: a[::-1, ::-1], 270: lambda a: np.rot90(a, 1)}


def _open_video(path: Path) -> tuple[cv2.VideoCapture, int]:
    """(opened capture of a regular video file, clockwise rotation from its metadata: 0, 90, 180 or 270).

    OpenCV's own rotation is switched off (its default differs between builds): frames are rotated here.
    """
    _check_suffix(path, VIDEO_SUFFIXES, "video")
    regular_file_size(path, "video")
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        cap.release()
        raise InputFileError(f"{path}: not a readable video; expected one of {', '.join(VIDEO_SUFFIXES)}")
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)
    rotation = round(cap.get(cv2.CAP_PROP_ORIENTATION_META)) % 360
    return cap, rotation if rotation in _ROTATE else 0


def video_info(path) -> tuple[int, float, int, int]:
    """(frame_count, fps, width, height) of a video, from its container; no frame is retrieved.

    width, height: of the frames as read_video_frames returns them (rotation metadata applied, so
    swapped for 90 and 270 degrees); fps: 0 when the container does not say. When the container
    does not give the frame count, the frames are counted with grab() (FFmpeg demuxes and decodes
    each one internally, but none is converted or copied out: memory stays at one frame).
    Frames over MAX_IMAGE_PIXELS pixels or MAX_IMAGE_SIDE per side are refused.
    """
    path = Path(path)
    cap, rotation = _open_video(path)
    try:
        count, fps = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), cap.get(cv2.CAP_PROP_FPS)
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if count <= 0:
            count = 0
            while cap.grab():
                count += 1
    finally:
        cap.release()
    _check_size(path, width, height)
    if rotation in (90, 270):
        width, height = height, width
    return count, fps if fps > 0 else 0.0, width, height


def select_video_frames(count: int, source_fps: float, fps: float | None = None, max_frames: int | None = None,
                        frames: range | None = None) -> list[int]:
    """The 0-based indices of the frames to read from a video of ``count`` frames at ``source_fps``.

    ``frames``: exactly these indices (a range: start, stop, step — e.g. a Blender strip's frame
    range), those past the end left out, instead of fps; ``fps``: every max(1, round(source_fps /
    fps))-th frame; ``max_frames``: then at most that many, evenly spread (first and last included).
    The one selection rule of planning and decoding; ValueError for invalid arguments.
    """
    if frames is not None and (fps is not None or len(frames) == 0 or frames.start < 0 or frames.step < 1):
        raise ValueError(f"frames must be a non-empty range of indices >= 0 with step >= 1, without fps; got {frames}")
    if fps is not None and not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames must be at least 1, got {max_frames}")
    if fps is not None and not source_fps > 0:
        raise ValueError(f"the video's frame rate is unknown, so it cannot be sampled at {fps} fps; "
                         f"expected a frame rate in the file, or no fps")
    if frames is not None:
        candidates = range(frames.start, min(frames.stop, count), frames.step)
    else:
        candidates = range(0, count, 1 if fps is None else max(1, round(source_fps / fps)))
    return _spread(list(candidates), max_frames) if max_frames else list(candidates)


def read_video_frames(path, indices: list[int]) -> list[np.ndarray]:
    """Decode the frames at these 0-based ``indices`` (ascending, as select_video_frames gives them)
    -> float32 RGB [H, W, 3] in [0, 1] each, rotation metadata applied (as video_info sizes them).

    Frames are grabbed up to the last index and only the listed ones retrieved; a listed frame that
    cannot be decoded, or lies past the video's end, is an InputFileError.
    """
    path = Path(path)
    indices = list(indices)
    if not indices or indices != sorted(set(indices)) or indices[0] < 0:
        raise ValueError(f"indices must be ascending, distinct and >= 0, got {indices[:10]}")
    wanted = set(indices)
    cap, rotation = _open_video(path)
    rotate = _ROTATE.get(rotation, lambda a: a)
    decoded, index = [], 0
    try:
        while index <= indices[-1] and cap.grab():
            if index in wanted:
                ok, bgr = cap.retrieve()
                if not ok:
                    raise InputFileError(f"{path}: frame {index} cannot be decoded; expected a complete video")
                decoded.append(np.ascontiguousarray(rotate(bgr[..., ::-1]), dtype=np.float32) / 255)
            index += 1
    finally:
        cap.release()
    if len(decoded) < len(indices):
        readable = f"frames 0..{index - 1}" if index else "a video with a decodable frame"
        raise InputFileError(f"{path}: frame {indices[len(decoded)]} is past the end of the video, which has "
                             f"{index} decodable frames; expected {readable}")
    return decoded


def _validate_depth(path: Path, depth: np.ndarray) -> np.ndarray:
    bad = int(np.count_nonzero(~np.isfinite(depth)))
    if bad:
        raise InputFileError(f"{path}: {bad} non-finite depth values (NaN/Inf); expected finite depths "
                             f"with 0 for invalid pixels")
    negative = int(np.count_nonzero(depth < 0))
    if negative:
        raise InputFileError(f"{path}: {negative} negative depth values (min {depth.min():g}); "
                             f"expected depths >= 0 with 0 for invalid pixels")
    return np.ascontiguousarray(depth, dtype=np.float32)


def read_depth(path, depth_scale: float = 0.001) -> np.ndarray:
    """Read a depth map -> float32 [h, w] in metres, 0 = invalid.

    .npy: float arrays as is, integer arrays times depth_scale; 2-D, or 3-D with one channel.
    .png: single-channel 16-bit, times depth_scale (metres per unit; 0.001 = millimetres); 65535
    (saturated: the sensors' usual "no return") is taken as 0 = invalid; 8-bit refused.
    .exr: float, the only channel or the R channel. NaN/Inf or negative values are errors.
    Anything but a regular file, or a file over MAX_FILE_BYTES, is refused before it is opened.
    """
    path = Path(path)
    _check_suffix(path, DEPTH_SUFFIXES, "depth")
    if not (depth_scale > 0 and math.isfinite(depth_scale)):
        raise ValueError(f"depth_scale must be a positive number of metres per unit, got {depth_scale}")
    if path.suffix.lower() == ".npy":
        _check_file_bytes(path, regular_file_size(path, "depth map"), "depth map")
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise InputFileError(f"{path}: not a readable .npy array ({e}); expected a numeric array") from e
        if arr.ndim == 3 and 1 in (arr.shape[0], arr.shape[2]):
            arr = arr[..., 0] if arr.shape[2] == 1 else arr[0]
        if arr.ndim != 2 or arr.dtype.kind not in "fiu":
            raise InputFileError(f"{path}: {arr.dtype} array of shape {arr.shape}; expected a float or integer "
                                 f"array [h, w] or with one channel")
        _check_size(path, arr.shape[1], arr.shape[0])
        depth = np.array(arr, np.float64) * depth_scale if arr.dtype.kind in "iu" else np.array(arr)
        return _validate_depth(path, depth)
    data = _read_bytes(path, "depth map")
    width, height, _, _ = _inspect(path, data)
    img = _decode(path, data, width, height)
    if img.dtype.kind == "f" and img.ndim == 3:
        img = img[..., 2] if img.shape[2] >= 3 else img[..., 0]
    if img.dtype == np.uint8:
        raise InputFileError(f"{path}: an 8-bit image is not a depth format; expected a single-channel 16-bit "
                             f"PNG (units of depth_scale metres), .npy or .exr")
    if img.ndim != 2 or img.dtype.kind not in "fu":
        raise InputFileError(f"{path}: {img.dtype} image with shape {img.shape}; expected a single-channel "
                             f"16-bit PNG or a float EXR")
    return _validate_depth(path, np.where(img == 65535, 0, img) * depth_scale if img.dtype == np.uint16 else img)


def _write_png(path, array: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", array)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the PNG")
    Path(path).write_bytes(buf.tobytes())


def write_depth_png16(path, depth) -> float:
    """Write depth (metres, 0 = invalid, [H, W]) as a 16-bit PNG; returns the scale in metres per unit.

    scale = max depth / 65534, so read_depth(path, depth_scale=scale) gives the depth back to within
    scale / 2; positive depths below that are stored as 1 unit so that they stay valid, and 65535
    (which read_depth takes as "no return") is never written.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2 or not np.isfinite(depth).all() or (depth < 0).any():
        raise ValueError(f"depth must be a finite, non-negative [H, W] array, got shape {depth.shape}")
    peak = float(depth.max(initial=0.0))
    scale = peak / 65534 if peak > 0 else 0.001
    units = np.where(depth > 0, np.clip(np.rint(depth / scale), 1, 65534), 0).astype(np.uint16)
    _write_png(path, units)
    return scale


def write_normals_png(path, normals_cam) -> None:
    """Write normals [H, W, 3] in [-1, 1] as an 8-bit RGB PNG: round((n + 1) / 2 * 255), R = x, G = y, B = z."""
    normals = np.asarray(normals_cam, dtype=np.float64)
    if normals.ndim != 3 or normals.shape[2] != 3 or not np.isfinite(normals).all():
        raise ValueError(f"normals must be a finite [H, W, 3] array, got shape {normals.shape}")
    rgb = np.rint((np.clip(normals, -1, 1) + 1) / 2 * 255).astype(np.uint8)
    _write_png(path, np.ascontiguousarray(rgb[..., ::-1]))
