"""``python -m wm_core serve [--idle-timeout S]``: a resident reconstruct worker that keeps its model
loaded between requests (the Blender add-on's resident worker).

Protocol, one JSON object per line. Requests on stdin:
``{"id": ID, "args": [...], "idle_timeout": S}`` runs ``python -m wm_core reconstruct ARGS
--json-progress`` in this process (the same code path, so the same outputs and one-line errors);
``idle_timeout`` (optional, seconds, 0 = none) replaces the idle timeout from then on.
``{"quit": true}`` ends the process. Replies on stdout: every line the CLI prints, with ``"id"``
added, then ``{"id": ID, "exit": CODE, "model_loads": N, "model_cached": BOOL}`` (CODE as the CLI's
exit code; N models loaded by this process so far; whether this request found its model loaded).
The process exits on stdin EOF (a run in progress is interrupted, as by Ctrl-C, and cleans up; during
a Gaussian refinement that ends the refinement and the run writes its result first), on SIGTERM or SIGHUP
(likewise), after the idle timeout without a request, and on ``quit``. Anything else written to stdout (libraries, C code)
goes to stderr, so stdout carries the protocol only.
"""

from __future__ import annotations

import argparse
import _thread
import gc
import io
import json
import os
import queue
import signal
import sys
import threading

from . import cli  # a runtime without the CLI's packages fails here, at start, as the CLI does

# The CLI's exit codes for SIGTERM / SIGHUP, which end this process too (between requests the
# default handlers end it at once: there is nothing to clean up then).
STOPPED_BY_SIGNAL = {128 + getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name)}


class _Tagged(io.TextIOBase):
    """A text stream for ``sys.stdout`` during a request: JSON lines go to the protocol with the
    request id, other text to stderr. A vanished reader (broken pipe) is ignored: EOF ends us."""

    def __init__(self, protocol, request_id):
        self.protocol, self.request_id, self.pending = protocol, request_id, ""

    def write(self, text: str) -> int:
        self.pending += text
        *lines, self.pending = self.pending.split("\n")
        for line in lines:
            try:
                event = json.loads(line)
            except ValueError:
                event = None
            if isinstance(event, dict):
                send(self.protocol, {**event, "id": self.request_id})
            elif line:
                print(line, file=sys.stderr, flush=True)
        return len(text)

    def fileno(self) -> int:
        return sys.__stdout__.fileno()  # redirected to stderr


def send(protocol, message: dict) -> None:
    try:
        protocol.write(json.dumps(message) + "\n")
        protocol.flush()
    except (BrokenPipeError, OSError, ValueError):
        pass


def _model_keys() -> set:
    """Keys of the models reconstruct keeps loaded (none before the first request imported it)."""
    module = sys.modules.get("wm_core.reconstruction.run")
    return set(module._MODEL_CACHE) if module is not None else set()


def _read_requests(lines: queue.Queue, busy: threading.Event, closed: threading.Event) -> None:
    for line in sys.stdin:
        lines.put(line)
    closed.set()
    lines.put(None)
    if busy.is_set():  # the client is gone: stop the run (it removes its partial output)
        _thread.interrupt_main()


def run_request(protocol, request: dict) -> tuple[int, bool]:
    """Run one request's reconstruct CLI with its output tagged; (exit code, whether a model was loaded)."""
    before, previous = _model_keys(), sys.stdout
    sys.stdout = _Tagged(protocol, request.get("id"))
    try:
        code = cli.main([*map(str, request.get("args", [])), "--json-progress"])
    except SystemExit as e:  # argparse: usage on stderr, code 2
        code = e.code if isinstance(e.code, int) else 1
    finally:
        sys.stdout = previous
    loaded = bool(_model_keys() - before)
    gc.collect()  # the run's arrays and activations, not the model
    if "torch" in sys.modules and sys.modules["torch"].cuda.is_initialized():
        sys.modules["torch"].cuda.empty_cache()
    return code, loaded


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m wm_core serve", description=__doc__.splitlines()[0])
    p.add_argument("--idle-timeout", type=float, default=600.0,
                   help="exit after this many seconds without a request (default 600; 0 = never)")
    idle = p.parse_args(argv).idle_timeout
    protocol = os.fdopen(os.dup(sys.stdout.fileno()), "w", encoding="utf-8")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # stray stdout (Python or C) now goes to stderr
    lines: queue.Queue = queue.Queue()
    busy, closed = threading.Event(), threading.Event()
    threading.Thread(target=_read_requests, args=(lines, busy, closed), daemon=True).start()
    loads = 0
    try:
        while True:
            try:
                line = lines.get(timeout=idle or None)
            except queue.Empty:
                print(f"wm_core serve: idle for {idle:g} s, exiting", file=sys.stderr, flush=True)
                return 0
            if line is None:
                return 0
            try:
                request = json.loads(line)
                if not isinstance(request, dict):
                    raise ValueError("a request is a JSON object")
            except ValueError as e:
                send(protocol, {"error": f"bad request: {e}", "type": "ProtocolError"})
                continue
            if request.get("quit"):
                return 0
            idle = float(request.get("idle_timeout", idle) or 0)
            busy.set()
            try:
                code, loaded = run_request(protocol, request)
            finally:
                busy.clear()
            loads += loaded
            send(protocol, {"id": request.get("id"), "exit": code, "model_loads": loads,
                            "model_cached": code == 0 and not loaded})
            if closed.is_set():  # nobody reads the next replies
                return 0
            if code in STOPPED_BY_SIGNAL:  # SIGTERM / SIGHUP mid-run: the run cleaned up, now end
                return code
    except KeyboardInterrupt:  # EOF between the end of a run and the loop
        return 0
