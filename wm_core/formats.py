"""File kinds the engine reads, the one rule for listing a folder of them, and the names of the files it writes
(pure Python: the add-on uses it too)."""

import os
import re
import stat
import unicodedata
from pathlib import Path

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff", ".exr")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".gif")
DEPTH_SUFFIXES = (".npy", ".png", ".exr")
SKIPPED_FILE_NAMES = ("thumbs.db", "desktop.ini")  # any case; so are names starting with "."


class InputFileError(ValueError):
    """An input file is missing, unreadable, damaged, too large or not in an accepted format."""


def natural_key(name: str) -> tuple:
    """Sort key putting "frame2" before "frame10" (digit runs compare as numbers, text caselessly)."""
    return tuple(int(part) if i % 2 else part.casefold() for i, part in enumerate(re.split(r"([0-9]+)", name)))


_NOT_REGULAR = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a named pipe (FIFO)"),
                (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _stat(path: Path, kind: str) -> os.stat_result:
    """os.stat following symlinks; a missing target, a broken link or an unreadable entry is an InputFileError."""
    try:
        return os.stat(path)
    except FileNotFoundError:
        if os.path.islink(path):
            raise InputFileError(f"{path}: cannot read it: a broken symbolic link (its target {os.readlink(path)} "
                                 f"does not exist); expected a regular {kind} file: fix or remove the link") from None
        raise InputFileError(f"{path}: no such file; expected a regular {kind} file") from None
    except OSError as e:
        raise InputFileError(f"{path}: cannot read it ({e.strerror or e}); expected a readable {kind} file") from None


def _what_it_is(mode: int) -> str:
    return next((what for test, what in _NOT_REGULAR if test(mode)), "not a regular file")


def regular_file_size(path, kind: str) -> int:
    """Size in bytes of ``path``, refused unless it is a regular file once symlinks are followed.

    Checked without opening it, so a FIFO is never waited on and a device (/dev/zero) never read.
    ``kind`` names the expected file in the message ("image", "video", "depth map").
    """
    path = Path(path)
    st = _stat(path, kind)
    if not stat.S_ISREG(st.st_mode):
        raise InputFileError(f"{path}: {_what_it_is(st.st_mode)}, not a regular file; expected a regular {kind} file")
    return st.st_size


def list_folder(folder, suffixes: tuple, kind: str) -> list:
    """The files of ``folder`` in natural order (ties: plain name), by the one listing rule of engine and add-on.

    Skipped: names starting with "." (macOS ``._a.png``, ``.DS_Store``), SKIPPED_FILE_NAMES (any case)
    and subfolders (even one named ``x.png``). Every other entry must be a regular file once symlinks are
    followed, with a suffix in ``suffixes`` (any case); anything else, or no file at all, is an
    InputFileError. ``kind`` names the files in messages ("image", "depth map").
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputFileError(f"{folder}: not a folder; expected a folder of {kind}s")
    try:
        entries = sorted(folder.iterdir(), key=lambda p: (natural_key(p.name), p.name))
    except OSError as e:
        raise InputFileError(f"{folder}: cannot list the folder ({e.strerror or e}); expected a readable "
                             f"folder of {kind}s") from None
    files = []
    for p in entries:
        if p.name.startswith(".") or p.name.lower() in SKIPPED_FILE_NAMES:
            continue
        mode = _stat(p, kind).st_mode
        if stat.S_ISDIR(mode):
            continue
        if not stat.S_ISREG(mode):
            raise InputFileError(f"{p}: {_what_it_is(mode)} in folder {folder}, not a regular file; expected only "
                                 f"{kind}s: move or remove it")
        if p.suffix.lower() not in suffixes:
            raise InputFileError(f"{p}: not a supported {kind} in folder {folder}; expected only {kind}s "
                                 f"({', '.join(suffixes)}, any case): move or remove this file")
        files.append(p)
    if not files:
        raise InputFileError(f"no {kind}s in {folder}; expected files ending in {', '.join(suffixes)}")
    return files


def video_frame_name(index: int) -> str:
    """The view name of a video's frame, from its 0-based index in the video: frame_000123.png."""
    return f"frame_{index:06d}.png"


def output_stems(names: list) -> list:
    """Stems of the per-view output files (depth/<stem>.npy, normals/<stem>.png): the names' stems, or the
    whole names with "." -> "_" when two stems are equal ignoring case (as on macOS and Windows)."""
    stems = [Path(n).stem for n in names]
    return stems if len({s.casefold() for s in stems}) == len(stems) else [n.replace(".", "_") for n in names]


def colmap_image_names(names: list) -> list:
    """COLMAP image names: output stems with whitespace -> "_" (COLMAP's text format splits on it), plus ".png"."""
    return [re.sub(r"\s", "_", s) + ".png" for s in output_stems(names)]


def _first_collision(names: list, outputs: list):
    """(name, other name, output) of the first two names whose outputs are equal ignoring case, or None."""
    seen = {}
    for name, out in zip(names, outputs):
        other = seen.setdefault(out.casefold(), name)
        if other != name:
            return other, name, out
    return None


def check_view_names(names: list, source_hint: str) -> None:
    """Refuse view names that cannot name output files: empty, with control characters or path
    separators, repeated, or two names giving the same output stem or COLMAP image name (ignoring
    case, as on macOS and Windows). ``source_hint`` (the folder, the video...) starts each message."""
    seen = {}
    for i, name in enumerate(names):
        if not name:
            raise InputFileError(f"{source_hint}: view {i} has an empty name; expected a file name")
        control = next((c for c in name if unicodedata.category(c) == "Cc"), None)
        if control is not None:
            raise InputFileError(f"{source_hint}: image name {name!r} contains the control character {control!r}; "
                                 f"expected a name without newlines, tabs or other control characters: rename it")
        separator = next((c for c in name if c in "/\\"), None)
        if separator is not None:
            raise InputFileError(f"{source_hint}: image name {name!r} contains the path separator {separator!r}; "
                                 f"expected a plain file name: rename it")
        if name in seen:
            raise InputFileError(f"{source_hint}: image name {name!r} is given twice (views {seen[name]} and {i}); "
                                 f"expected unique names (priors and output files are matched by name)")
        seen[name] = i
    for outputs, what in ((output_stems(names), "output file stem (depth/, normals/)"),
                          (colmap_image_names(names), "COLMAP image name (whitespace becomes _)")):
        collision = _first_collision(names, outputs)
        if collision:
            a, b, out = collision
            raise InputFileError(f"{source_hint}: images {a!r} and {b!r} both give the {what} {out!r}, ignoring "
                                 f"case; expected names that give distinct output files: rename one of them")
