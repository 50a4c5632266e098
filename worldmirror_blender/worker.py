"""The inference worker: ``python -m wm_core reconstruct ... --json-progress`` in a child process
with a Python that has torch (never Blender's own). No bpy here, so it is testable anywhere.

Protocol: one JSON object per stdout line: ``{"stage", "fraction", "elapsed"}`` while running,
``{"stage": "done", ...}`` at the end, or ``{"error", "type"}``; the result folder holds
``result.npz`` + ``result.json`` (see wm_core.reconstruction).
"""

from __future__ import annotations

import json
import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

# The folder that holds wm_core: the extension's root when installed, the repo root in a checkout.
PACKAGE_ROOT = Path(__file__).resolve().parents[1]


class WorkerError(RuntimeError):
    """The worker could not run or failed; the message says why, for the user."""


def venv_python(venv: Path) -> Path:
    """The interpreter inside a virtual environment, on Linux/macOS (bin/python) or Windows."""
    venv = Path(venv)
    return venv / "Scripts" / "python.exe" if os.name == "nt" else venv / "bin" / "python"


def resolve_python(preference: str = "") -> Path:
    """The worker interpreter: the preference, else $WORLDMIRROR_PYTHON. A folder means a venv."""
    value = preference or os.environ.get("WORLDMIRROR_PYTHON", "")
    if not value:
        raise WorkerError("no worker Python is configured: set one in the add-on preferences (a Python with torch, "
                          "or use 'Set up runtime'), or set WORLDMIRROR_PYTHON")
    path = Path(value).expanduser()
    if path.is_dir():
        path = venv_python(path)
    if not path.is_file() or not os.access(path, os.X_OK):
        raise WorkerError(f"worker Python {path} does not exist or is not executable")
    return path


def worker_env() -> dict:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(PACKAGE_ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    return env


def check_runtime(python: Path, timeout: float = 120) -> dict:
    """{"torch": version, "devices": [...]} from the worker Python, or WorkerError saying what is missing."""
    code = ("import json, torch; d = ['cpu'] + (['cuda'] if torch.cuda.is_available() else []) + "
            "(['mps'] if torch.backends.mps.is_available() else []); import wm_core; "
            "print(json.dumps({'torch': torch.__version__, 'devices': d}))")
    try:
        out = subprocess.run([str(python), "-c", code], capture_output=True, text=True, timeout=timeout,
                             env=worker_env())
    except (OSError, subprocess.TimeoutExpired) as e:
        raise WorkerError(f"worker Python {python} could not run: {e}") from None
    if out.returncode != 0:
        last = (out.stderr.strip().splitlines() or ["no output"])[-1]
        if "No module named 'torch'" in out.stderr:
            raise WorkerError(f"worker Python {python} has no torch; use 'Set up runtime' or point the preference "
                              "to a Python with torch")
        raise WorkerError(f"worker Python {python} failed: {last}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def setup_commands(venv: Path, requirements: Path, base_python: str = sys.executable) -> list[list[str]]:
    """The commands 'Set up runtime' runs (and shows): create the venv, install the worker requirements."""
    return [[base_python, "-m", "venv", str(venv)],
            [str(venv_python(venv)), "-m", "pip", "install", "-r", str(requirements)]]


class WorkerRun:
    """One reconstruction in a child process; poll it (UI) or wait for it (background mode)."""

    def __init__(self, python: Path, args: list[str]):
        self.python = python
        self.command = [str(python), "-m", "wm_core", "reconstruct", *args, "--json-progress"]
        self.events: queue.Queue = queue.Queue()
        self.done: dict | None = None
        self.error: str | None = None
        self._stderr: list[str] = []
        try:
            self.process = subprocess.Popen(self.command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                            env=worker_env(), cwd=str(PACKAGE_ROOT))
        except OSError as e:
            raise WorkerError(f"could not start the worker {python}: {e}") from None
        self._threads = [threading.Thread(target=self._read_stdout, daemon=True),
                         threading.Thread(target=self._read_stderr, daemon=True)]
        for t in self._threads:
            t.start()

    def _read_stdout(self):
        for line in self.process.stdout:
            try:
                event = json.loads(line)
            except ValueError:
                continue  # stray prints from libraries
            self.events.put(event)

    def _read_stderr(self):
        for line in self.process.stderr:
            self._stderr.append(line.rstrip())
            del self._stderr[:-50]

    def poll(self) -> list[dict]:
        """Events since the last call; updates ``done``/``error``."""
        events = []
        while True:
            try:
                event = self.events.get_nowait()
            except queue.Empty:
                break
            if event.get("stage") == "done":
                self.done = event
            elif "error" in event:
                self.error = event["error"]
            events.append(event)
        return events

    @property
    def finished(self) -> bool:
        return self.process.poll() is not None and not any(t.is_alive() for t in self._threads)

    def outcome(self) -> dict:
        """The final ``done`` event of a finished run, or WorkerError with the reason."""
        self.poll()
        code = self.process.returncode
        if code == 0 and self.done is not None:
            return self.done
        if self.error:
            raise WorkerError(self.error)
        if code is not None and code < 0:
            raise WorkerError(f"the worker was killed (signal {-code})")
        missing = next((m.group(1) for line in self._stderr if (m := re.search(r"No module named '([\w.]+)'", line))), None)
        if missing:
            raise WorkerError(f"the worker Python {self.python} lacks the runtime (no module {missing!r}): use "
                              "'Set up runtime', or point the preference to a Python with torch and "
                              "requirements/worker.txt installed")
        tail = "; ".join(self._stderr[-3:]) or "no output"
        raise WorkerError(f"the worker exited with code {code}: {tail}")

    def wait(self, on_event=None) -> None:
        """Block until the run ends, passing events to ``on_event``; then read ``outcome()``."""
        report = on_event or (lambda event: None)
        while not self.finished:
            for event in self.poll():
                report(event)
            time.sleep(0.05)
        for event in self.poll():
            report(event)

    def cancel(self):
        """End the child (terminate, then kill)."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
