"""Memory planning for a forward pass: how many bytes a run of S views needs beyond the weights, how
many views fit in what the machine has free, and how many views the dense heads take at once.

The estimate is linear in the number of views: per view, the tokens of the kept aggregator levels
and the block working set (global attention runs through scaled_dot_product_attention, whose CPU
and CUDA kernels never hold the S·T x S·T score matrix), the image and the dense outputs; once per
run, the dense heads' working set for one chunk of views. The per-element constants were measured
with ``python -m wm_core bench`` on the full-size model (README, "Speed and memory").
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

GIB = 2**30
# Bytes per (token x channel) per view held during the aggregator (kept levels + working set), by
# storage precision; bytes per pixel per view of image, dense outputs and per-pixel Gaussians; bytes
# per pixel per view of one dense-head chunk's working set; and a fixed allowance (kernel scratch,
# cached position embeddings). Against the bench's peaks (full model, 518x378, 1-16 views) the
# estimate was within -5 % .. +35 % of the measured activation memory. At 952x714 (2.0's input size)
# an fp32 run holds about 1.6 kB more per pixel and view than at 518x378 predicted (peaks, weights
# included: 4 views 10.12 GiB against 7.89 predicted with 300 B; bf16 runs matched): the fp32
# per-pixel figure is set from that run (4 views 952x714 fp32 now 10.1 GiB, 2 views 8.4 against 7.94
# measured; at 518x378 2 / 4 views 6.4 / 7.9 against 6.1 / 6.75: over, on the safe side).
FIXED_BYTES = GIB // 4
TOKEN_BYTES = {"fp32": 40, "bf16": 24}
PIXEL_BYTES = {"fp32": {"geometry": 64, "gaussians": 1180}, "bf16": {"geometry": 64, "gaussians": 300}}
HEAD_PIXEL_BYTES = {"fp32": 2600, "bf16": 1500}
HEAD_BUDGET = 2 * GIB  # the dense heads take as many views at once as fit in this
SAFETY = 0.9  # plan for at most this share of the free memory


class MemoryBudgetError(RuntimeError):
    """The run would not fit in memory; the message says how much it needs and how many views fit."""


def available_bytes(device) -> int | None:
    """Free memory for a new allocation on ``device`` (torch.device): CUDA's free memory, or the
    system's available physical memory; None where it cannot be read."""
    if device.type == "cuda":
        import torch

        return int(torch.cuda.mem_get_info(device)[0])
    if device.type != "cpu":
        return None
    meminfo = Path("/proc/meminfo")
    if meminfo.is_file():
        for line in meminfo.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    if sys.platform == "win32":
        class Status(ctypes.Structure):
            _fields_ = [("length", ctypes.c_ulong), ("load", ctypes.c_ulong), ("total", ctypes.c_ulonglong),
                        ("avail", ctypes.c_ulonglong), ("total_page", ctypes.c_ulonglong),
                        ("avail_page", ctypes.c_ulonglong), ("total_virtual", ctypes.c_ulonglong),
                        ("avail_virtual", ctypes.c_ulonglong), ("extended", ctypes.c_ulonglong)]
        status = Status(length=ctypes.sizeof(Status))
        if ctypes.windll.kernel32.GlobalMemoryStatusEx(ctypes.byref(status)):
            return int(status.avail)
        return None
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def head_chunk(precision: str, height: int, width: int, views: int, budget: int = HEAD_BUDGET) -> int:
    """Views the dense heads process at once: as many as fit in ``budget`` bytes (at least 1)."""
    per_view = HEAD_PIXEL_BYTES[precision] * height * width
    return max(1, min(views, budget // per_view))


def activation_bytes(config, precision: str, views: int, height: int, width: int, gaussians: bool = True,
                     chunk: int | None = None) -> int:
    """Estimated peak bytes of a forward pass beyond the weights (see the module docstring), from the
    model's configuration (``config.WorldMirrorConfig``) alone: no weights need to be loaded."""
    p = config.patch_size
    tokens = (height // p) * (width // p) + config.patch_start_idx
    chunk = chunk or head_chunk(precision, height, width, views)
    per_view = (TOKEN_BYTES[precision] * tokens * config.embed_dim
                + PIXEL_BYTES[precision]["gaussians" if gaussians and config.enable_gs else "geometry"] * height * width)
    return FIXED_BYTES + views * per_view + min(chunk, views) * HEAD_PIXEL_BYTES[precision] * height * width


def check_fits(config, precision: str, views: int, height: int, width: int, device, gaussians: bool = True,
               limit: int | None = None, weights: int = 0, images: int = 0) -> None:
    """Raise :class:`MemoryBudgetError` before a forward that would not fit in ``limit`` bytes (default:
    the free memory of ``device``), naming the need, what is free and the largest view count that fits.
    Checked before loading anything, ``weights`` and ``images`` (the decoded inputs of all ``views``)
    are the bytes still to be allocated besides the activations."""
    free = limit if limit is not None else available_bytes(device)
    if free is None:
        return

    def need_for(n: int) -> float:
        return activation_bytes(config, precision, n, height, width, gaussians) + weights + images * n / views

    need = need_for(views)
    budget = SAFETY * free
    if need <= budget:
        return
    fit = max((n for n in range(1, views) if need_for(n) <= budget), default=0)
    hints = ["fewer views", "a smaller --size"]
    if precision == "fp32":
        hints.insert(0, "--dtype bf16")
    if gaussians:
        hints.append("no Gaussians (--no-gaussians)")
    resident = weights + images
    loading = f" (with {resident / GIB:.1f} GiB of weights and decoded images)" if resident else " beyond the weights"
    raise MemoryBudgetError(
        f"{views} views at {width}x{height} in {precision} need about {need / GIB:.1f} GiB{loading}, "
        f"but {free / GIB:.1f} GiB {'is the limit' if limit is not None else f'are free on {device}'}; "
        + (f"at most {fit} view{'s' if fit != 1 else ''} fit" if fit else "not even one view fits")
        + f" (try {', '.join(hints)})")
