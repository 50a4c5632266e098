"""Peak memory of a child Python as the child itself saw it.

A child's rusage (wait4, RUSAGE_CHILDREN) is no use here: Linux counts the pages of the forked
copy of the parent before exec, so a child of a test process that holds 3 GB "peaks" at 3 GB.
The child writes the high-water mark of its own address space (VmHWM, reset by exec) at exit.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WRAPPER = """\
import atexit, os, runpy, sys
def _report():
    with open(os.environ["PEAK_MEMORY_FILE"], "w") as f:
        f.write(next(line.split()[1] for line in open("/proc/self/status") if line.startswith("VmHWM")))
atexit.register(_report)
mode, target, *rest = sys.argv[1:]
if mode == "-m":
    sys.argv = [target, *rest]
    runpy.run_module(target, run_name="__main__", alter_sys=True)
else:
    sys.argv = ["-c", *rest]
    exec(compile(target, "<code>", "exec"), {"__name__": "__main__"})
"""


@dataclass
class Measured:
    code: int
    stdout: str
    stderr: str
    peak_mb: float


def run_measured(mode: str, target: str, *args, cwd=ROOT, env=None, timeout: float = 300) -> Measured:
    """``python -m target args`` (mode "-m") or ``python -c target`` (mode "-c") with its peak RSS in MB."""
    with tempfile.NamedTemporaryFile("r", suffix=".peak") as peak:
        environment = {**os.environ, "PYTHONPATH": str(ROOT), "PEAK_MEMORY_FILE": peak.name, **(env or {})}
        proc = subprocess.run([sys.executable, "-c", WRAPPER, mode, target, *map(str, args)], cwd=cwd,
                              env=environment, capture_output=True, text=True, timeout=timeout,
                              stdin=subprocess.DEVNULL)
        kib = peak.read().strip()
    return Measured(proc.returncode, proc.stdout, proc.stderr, int(kib) / 1024 if kib else float("nan"))
