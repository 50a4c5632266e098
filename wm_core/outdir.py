"""The output-folder policy (no torch: the add-on's batch job uses it too).

A result folder appears complete or not at all:

* everything is written into a hidden sibling ``.NAME.partial-XXXX`` that is renamed into place
  at the end; a folder already at the target is replaced only with ``overwrite``, only when it
  holds a previous result (``result.json`` of this schema and nothing but result files) and only
  then; it never holds an input or the model (``protect``);
* one run at a time per target: a lock on ``.NAME.lock`` beside it (released by the OS when a run
  dies); a second run is refused at once, naming the first one's process id;
* partial or replaced folders of runs that crashed (killed, power loss) are swept by the next run
  for the same target, with a note;
* the parent folders a run created are removed again when it fails;
* the published folder gets the permissions of a folder created normally (umask), not the 0700 of
  a temporary folder.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

from .contract import RESULT_SCHEMA

RESULT_ENTRIES = frozenset({"result.json", "result.npz", "points.ply", "gaussians.ply", "cameras.json", "colmap",
                            "depth", "normals", "mesh.ply", "mesh.glb"})  # every name output.write_outputs can create

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None
    import msvcrt


class OutputFolderError(FileExistsError):
    """The output folder cannot be (re)placed: the message names it and why."""


def previous_result_problem(folder: Path) -> str | None:
    """None when ``folder`` holds a previous result and nothing else; otherwise why it does not."""
    marker = folder / "result.json"
    try:
        meta = json.loads(marker.read_text())
    except FileNotFoundError:
        return "it holds no result.json, so it is not a WorldMirror result"
    except (OSError, ValueError) as e:
        return f"its result.json cannot be read ({e})"
    if not isinstance(meta, dict) or meta.get("schema") != RESULT_SCHEMA:
        return "its result.json is not a WorldMirror result of this version"
    foreign = sorted(e.name for e in os.scandir(folder) if e.name not in RESULT_ENTRIES)
    if foreign:
        return f"it holds {', '.join(foreign[:3])}{' ...' if len(foreign) > 3 else ''}, which no result writes"
    return None


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


class OutputFolder:
    """``with OutputFolder(out, overwrite, protect) as folder: write into folder.tmp; folder.publish()``.

    ``protect``: paths (inputs, model, priors) that replacing ``out`` must never delete. ``note``:
    called with one-line remarks (swept leftovers). Leaving the block without ``publish()`` (an
    error, Ctrl-C, SIGTERM turned into an exception) removes the partial folder, the lock and the
    parents this run created.
    """

    def __init__(self, out, overwrite: bool = False, protect=(), note=None):
        self.out = Path(os.path.abspath(Path(out).expanduser()))
        self.overwrite = overwrite
        self.protect = [Path(os.path.abspath(p)) for p in protect if p is not None]
        self.note = note or (lambda text: None)
        self.tmp: Path | None = None
        self._lock = None
        self._created: list[Path] = []

    # Checks --------------------------------------------------------------------------------------
    def check(self) -> None:
        """Refuse now what publish would refuse later (called on entry, before any heavy work)."""
        out = self.out
        if out.name in ("", ".", "..") or out == out.parent:
            raise OutputFolderError(f"{out}: cannot be an output folder (the file system root)")
        real = Path(os.path.realpath(out))
        for path in self.protect:
            if _inside(Path(os.path.realpath(path)), real):
                raise OutputFolderError(f"{out}: holds the input {path}, which writing the result there would "
                                        "put at risk; choose another --out")
        if not os.path.lexists(out):
            return
        if not out.is_dir():
            raise OutputFolderError(f"{out}: exists and is not a folder; choose another --out")
        if not self.overwrite:
            raise OutputFolderError(f"{out}: output folder exists; pass --overwrite to replace a previous result")
        problem = previous_result_problem(out)
        if problem:
            raise OutputFolderError(f"{out}: --overwrite replaces only a previous WorldMirror result, and {problem}; "
                                    "nothing was changed, choose another --out")

    # Lifetime ------------------------------------------------------------------------------------
    def __enter__(self) -> "OutputFolder":
        self.check()
        try:
            self._make_parents()
            self._take_lock()
            self._sweep()
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.partial-", dir=self.out.parent))
        except BaseException as e:
            self._release()
            if isinstance(e, OSError) and not isinstance(e, OutputFolderError):
                raise OutputFolderError(f"{self.out}: cannot write the output folder here "
                                        f"({e.strerror or e})") from None
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._release()

    def publish(self) -> None:
        """Move the finished folder into place; a previous result there is replaced only now, after the
        same checks as at the start (the target may have changed meanwhile)."""
        out, tmp = self.out, self.tmp
        mode = 0o777 & ~_umask()
        for root, dirs, _ in os.walk(tmp):
            for d in dirs:
                os.chmod(os.path.join(root, d), mode)
        os.chmod(tmp, mode)
        old = None
        if os.path.lexists(out):
            if not self.overwrite:
                raise OutputFolderError(f"{out}: appeared while this run was writing (another program?); "
                                        "nothing was replaced, the result was not kept")
            self.check()
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            out.rename(old / "previous")
        try:
            _rename_no_replace(tmp, out)
        except OSError:
            if old is not None:
                (old / "previous").rename(out)  # put the previous result back
                shutil.rmtree(old, ignore_errors=True)
            raise
        self.tmp, self._created = None, []
        if old is not None:
            shutil.rmtree(old)

    # Helpers -------------------------------------------------------------------------------------
    def _make_parents(self) -> None:
        missing = []
        parent = self.out.parent
        while not parent.exists():
            missing.append(parent)
            parent = parent.parent
        for folder in reversed(missing):
            folder.mkdir()
            self._created.append(folder)

    @property
    def lock_path(self) -> Path:
        return self.out.parent / f".{self.out.name}.lock"

    def _take_lock(self) -> None:
        while True:
            handle = open(self.lock_path, "a+")
            try:
                if fcntl is not None:
                    fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                else:
                    msvcrt.locking(handle.fileno(), msvcrt.LK_NBLCK, 1)
            except OSError:
                handle.seek(0)
                owner = handle.read().strip() or "unknown"
                handle.close()
                raise OutputFolderError(f"{self.out}: another WorldMirror run (process {owner}) is writing this "
                                        "output folder; wait for it to finish or choose another --out") from None
            try:  # the lock of a run that just ended and unlinked its file does not count: take the new file's
                if os.path.samestat(os.fstat(handle.fileno()), os.stat(self.lock_path)):
                    break
            except FileNotFoundError:
                pass
            handle.close()
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        self._lock = handle

    def _sweep(self) -> None:
        """Remove the partial and old folders of earlier runs for this target (we hold its lock, so no
        live run owns them)."""
        for prefix in (f".{self.out.name}.partial-", f".{self.out.name}.old-"):
            for entry in self.out.parent.glob(f"{_glob_escape(prefix)}*"):
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry, ignore_errors=True)
                    self.note(f"removed {entry.name}, left by an earlier run for {self.out.name} that was killed")

    def _release(self) -> None:
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None
        if self._lock is not None:
            try:
                self.lock_path.unlink()
            except OSError:
                pass
            self._lock.close()
            self._lock = None
        for folder in reversed(self._created):
            try:
                folder.rmdir()  # only if still empty
            except OSError:
                break
        self._created = []


def _glob_escape(text: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in text)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _rename_no_replace(src: Path, dst: Path) -> None:
    """Rename ``src`` to ``dst``, failing if ``dst`` exists (os.rename would replace an empty folder)."""
    if os.path.lexists(dst):
        raise OutputFolderError(f"{dst}: appeared while this run was writing; the result was not kept")
    os.rename(src, dst)
