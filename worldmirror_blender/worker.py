"""The inference worker: ``python -m wm_core reconstruct ... --json-progress`` in a child process
with a Python that has torch (never Blender's own), or one resident ``python -m wm_core serve``
process that keeps the model loaded between runs (see wm_core/serve.py). No bpy here, so it is
testable anywhere.

A run is a ``contract.Request``; its progress events and result folder are those of
wm_core/contract.py (``parse_event`` reads each stdout line). The resident worker adds the request
id to each line and ends each request with ``{"id", "exit", "model_loads", "model_cached"}``.
"""

from __future__ import annotations

import atexit
import itertools
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .core import contract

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
    """{"torch": version, "devices": [...], "precision": wm_core.precision.runtime_report()} from the
    worker Python, or WorkerError saying what is missing."""
    code = ("import json, torch; d = ['cpu'] + (['cuda'] if torch.cuda.is_available() else []) + "
            "(['mps'] if torch.backends.mps.is_available() else []); from wm_core import precision; "
            "print(json.dumps({'torch': torch.__version__, 'devices': d, 'precision': precision.runtime_report()}))")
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


def worker_key(request: contract.Request) -> tuple:
    """What a resident worker is started for: the request's model (for a folder also its newest file's
    time, so weights replaced in place are loaded again), offline, device and precision."""
    stamp = 0
    if request.model is not None and Path(request.model).is_dir():
        stamp = max((e.stat().st_mtime_ns for e in os.scandir(request.model) if e.is_file()), default=0)
    return (request.model, request.offline, stamp, request.device, request.dtype)


def reconstruct_command(python: Path, request: contract.Request) -> list[str]:
    """The command line of one reconstruction in a process of its own."""
    return [str(python), "-m", "wm_core", "reconstruct", *request.arguments(), "--json-progress"]


def _spawn(command: list[str], python: Path, stdin=subprocess.DEVNULL) -> subprocess.Popen:
    try:
        return subprocess.Popen(command, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=worker_env(), cwd=str(PACKAGE_ROOT))
    except OSError as e:
        raise WorkerError(f"could not start the worker {python}: {e}") from None


def _end_process(process: subprocess.Popen, grace: float = 5.0) -> None:
    """Terminate, then kill after ``grace`` seconds."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    if process.stdin is not None:
        try:
            process.stdin.close()
        except OSError:
            pass


class _Run:
    """One reconstruction as the operator sees it: poll it (UI) or wait for it (background mode).
    ``returncode`` is set once every event of the run is queued (the CLI's exit code, negative for a
    signal); ``stage``: the latest stage polled (None before the first)."""

    def __init__(self, python: Path):
        self.python = python
        self.events: queue.Queue = queue.Queue()
        self.done: dict | None = None
        self.error: str | None = None
        self.stage: str | None = None
        self.cancelled = False
        self.stop_requested = False
        self.returncode: int | None = None
        self._stderr: list[str] = []

    def _stderr_line(self, line: str) -> None:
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
            if "stage" in event:
                self.stage = event["stage"]
            if event.get("stage") == contract.DONE:
                self.done = event
            elif "error" in event:
                self.error = event["error"]
            events.append(event)
        return events

    @property
    def finished(self) -> bool:
        return self.returncode is not None

    def outcome(self) -> dict:
        """The final ``done`` event of a finished run, or WorkerError with the reason."""
        self.poll()
        code = self.returncode
        if code == 0 and self.done is not None:
            return self.done
        if self.cancelled:
            raise WorkerError("cancelled")
        if self.error:
            raise WorkerError(self.error)
        if code is not None and code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            raise WorkerError(f"the worker was killed ({name}); the next run starts a new one")
        missing = next((m.group(1) for line in self._stderr if (m := re.search(r"No module named '([\w.]+)'", line))), None)
        if missing:
            raise WorkerError(f"the worker Python {self.python} lacks the runtime (no module {missing!r}): use "
                              "'Set up runtime', or point the preference to a Python with torch and "
                              "requirements/worker.txt installed")
        tail = "; ".join(self._stderr[-3:]) or "no output"
        raise WorkerError(f"the worker exited with code {code}: {tail}")

    def _interrupt(self, process: subprocess.Popen) -> None:
        """Ask ``process`` to end the Gaussian refinement after its current iteration and write the
        result (the CLI's first SIGINT once the "refining" stage has begun, ``wm_core.cli.RefineStop``;
        after the refinement it changes nothing). Before it SIGINT ends the run with nothing written,
        as a second one does. Windows has
        no SIGINT for a child process: there this is :meth:`cancel`."""
        if os.name == "nt":
            self.cancel()
            return
        self.stop_requested = True
        if process.poll() is None:
            process.send_signal(signal.SIGINT)

    def wait(self, on_event=None) -> None:
        """Block until the run ends, passing events to ``on_event``; then read ``outcome()``."""
        report = on_event or (lambda event: None)
        while not self.finished:
            for event in self.poll():
                report(event)
            time.sleep(0.05)
        for event in self.poll():
            report(event)


class WorkerRun(_Run):
    """One reconstruction in a child process of its own."""

    def __init__(self, python: Path, request: contract.Request):
        super().__init__(python)
        self.command = reconstruct_command(python, request)
        self.process = _spawn(self.command, python)
        stderr = threading.Thread(target=self._read_stderr, daemon=True)
        stderr.start()
        threading.Thread(target=self._read_stdout, args=(stderr,), daemon=True).start()

    def _read_stdout(self, stderr: threading.Thread):
        for line in self.process.stdout:
            event = contract.parse_event(line)
            if event is not None:  # else a stray print from a library
                self.events.put(event)
        stderr.join()
        self.process.stdout.close()
        self.process.stderr.close()
        self.returncode = self.process.wait()

    def _read_stderr(self):
        for line in self.process.stderr:
            self._stderr_line(line)

    def cancel(self):
        """End the child (terminate, then kill)."""
        self.cancelled = True
        _end_process(self.process)

    def stop_refining(self):
        """End the Gaussian refinement after its current iteration; the run then writes its result
        (``_Run._interrupt``: SIGINT to the child; on Windows, :meth:`cancel`)."""
        self._interrupt(self.process)


class ResidentRun(_Run):
    """One reconstruction on the resident worker; ``model_cached`` says whether it found its model loaded."""

    def __init__(self, owner: ResidentWorker, python: Path, run_id: int):
        super().__init__(python)
        self.owner, self.id = owner, run_id
        self.process: subprocess.Popen | None = None
        self.model_cached: bool | None = None

    def cancel(self):
        """End the resident worker itself: a stuck run cannot be trusted (the next run starts a new one)."""
        self.cancelled = True
        if self.owner.process is self.process:
            self.owner.kill()

    def stop_refining(self):
        """End the Gaussian refinement after its current iteration; the run then writes its result and
        the worker stays (``_Run._interrupt``: SIGINT to the serve process, which runs the CLI in its
        main thread; on Windows, :meth:`cancel`)."""
        if self.owner.process is self.process:
            self._interrupt(self.process)


class ResidentWorker:
    """One ``python -m wm_core serve`` process kept between runs, for the worker Python and key it was
    started for. A run with another Python or key, or after the process ended (idle timeout, crash,
    cancel), starts a new one; one run at a time."""

    IDLE_MARGIN = 5.0  # seconds: start afresh rather than race the worker's own idle timeout

    def __init__(self):
        self.process: subprocess.Popen | None = None
        self.key: tuple | None = None
        self.run: ResidentRun | None = None  # the latest run
        self._ids = itertools.count(1)
        self._idle_since = 0.0
        self._idle_timeout = 0.0

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    @property
    def busy(self) -> bool:
        return self.alive and self.run is not None and not self.run.finished

    def submit(self, python: Path, request: contract.Request, key: tuple = (), idle_timeout: float = 600) -> ResidentRun:
        """Start ``request`` on the resident worker (``idle_timeout`` seconds, 0 = none)."""
        if self.busy:
            raise WorkerError("the resident worker is busy with another reconstruction")
        key = (str(python), *key)
        stale = self._idle_timeout and time.monotonic() - self._idle_since > self._idle_timeout - self.IDLE_MARGIN
        if not self.alive or key != self.key or stale:
            self.close()
        run = self.run = ResidentRun(self, python, next(self._ids))
        if self.process is None:
            command = [str(python), "-m", "wm_core", "serve", "--idle-timeout", str(idle_timeout)]
            self.process, self.key = _spawn(command, python, stdin=subprocess.PIPE), key
            stderr = threading.Thread(target=self._read_stderr, args=(self.process,), daemon=True)
            stderr.start()
            threading.Thread(target=self._read_stdout, args=(self.process, stderr), daemon=True).start()
        run.process, self._idle_timeout = self.process, idle_timeout
        try:
            self.process.stdin.write(json.dumps({"id": run.id, "args": request.arguments(), "idle_timeout": idle_timeout}) + "\n")
            self.process.stdin.flush()
        except OSError:
            pass  # the worker is gone; its reader reports why
        return run

    def _current(self, process) -> ResidentRun | None:
        run = self.run
        return run if run is not None and run.process is process else None

    def _read_stdout(self, process: subprocess.Popen, stderr: threading.Thread):
        for line in process.stdout:
            event = contract.parse_event(line)
            run = self._current(process)
            if event is None or run is None or event.get("id") != run.id:
                continue
            if "exit" in event:
                self._idle_since = time.monotonic()
                run.model_cached = event.get("model_cached")
                run.returncode = event["exit"]
            else:
                event.pop("id")
                run.events.put(event)
        stderr.join(timeout=5)
        process.stdout.close()
        code = process.wait()
        run = self._current(process)
        if run is not None and run.returncode is None:
            run.returncode = code

    def _read_stderr(self, process: subprocess.Popen):
        for line in process.stderr:
            run = self._current(process)
            if run is not None:
                run._stderr_line(line)
        process.stderr.close()

    def close(self) -> None:
        """End the worker: EOF on its stdin (a run in progress stops and cleans up), then terminate."""
        process, self.process, self.key = self.process, None, None
        if process is not None:
            try:
                process.stdin.close()
            except OSError:
                pass
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                _end_process(process)

    def kill(self) -> None:
        """End the worker now (terminate, then kill)."""
        process, self.process, self.key = self.process, None, None
        if process is not None:
            _end_process(process)


RESIDENT = ResidentWorker()  # the add-on's one resident worker
atexit.register(RESIDENT.close)


def start_run(python: Path, request: contract.Request, key: tuple | None = None, idle_timeout: float = 600) -> _Run:
    """A reconstruction on the resident worker for ``key``, or with ``key`` None (the preference off) in a
    process of its own, as it is too while the resident worker is busy with another scene's run."""
    if key is not None and not RESIDENT.busy:
        return RESIDENT.submit(python, request, key, idle_timeout)
    if key is None and not RESIDENT.busy:
        RESIDENT.close()
    return WorkerRun(python, request)
