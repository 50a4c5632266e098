"""What precision this machine really runs: the one home for that decision.

Precisions: "fp32" (the reference path, equal to the official outputs) and "bf16" (the fast path,
see ``WorldMirror.set_precision``); "auto" picks bf16 only where it is native: a CUDA device that
supports it, or a CPU with AMX or AVX512-BF16 (elsewhere oneDNN emulates bf16 with fp32 units: the
full model ran 3.5-4.6x slower than in fp32 on an AVX512 Xeon). An explicit "bf16" runs wherever
torch can compute it (it still halves the weights' memory), with a one-line note when emulated
(:func:`emulation_note`). oneDNN's fused linear + GELU kernel (``layers.mlp.linear_gelu``) is used
only where :func:`fused_linear_gelu_runs` saw it run on this process's CPU: on an AVX2-only CPU
oneDNN cannot create its bf16 primitive and the plain ops run.
Callers (reconstruct, the CLI, the bench, the worker's runtime report, tests) ask this module.
"""

from __future__ import annotations

import functools

import torch

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
CHOICES = ("auto", *DTYPES)


class PrecisionError(ValueError):
    """A precision name that is not one of :data:`CHOICES`."""


def bf16_is_native(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 in hardware (CUDA bf16 support; CPU AMX or AVX512-BF16)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        cpu = torch.cpu  # the private probes read CPUID; absent in a build without them: not native
        return getattr(cpu, "_is_amx_tile_supported", bool)() or getattr(cpu, "_is_avx512_bf16_supported", bool)()
    return False


@functools.cache
def fused_linear_gelu_runs() -> bool:
    """Whether oneDNN's fused bf16 linear + GELU kernel runs on this CPU: probed once per process by
    running it on a small input (on CPUs without bf16 support oneDNN refuses to create it)."""
    if not (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")):
        return False
    x = torch.ones(2, 16, dtype=torch.bfloat16)
    weight, bias = torch.ones(8, 16, dtype=torch.bfloat16), torch.zeros(8, dtype=torch.bfloat16)
    try:
        with torch.no_grad():
            out = torch.ops.mkldnn._linear_pointwise(x, weight, bias, "gelu", [], "none")
    except RuntimeError:
        return False
    return bool(torch.allclose(out.float(), torch.full((2, 8), 16.0)))  # GELU(16) == 16 in bf16


def resolve(requested: str, device: torch.device) -> str:
    """The precision ("fp32" | "bf16"; its torch dtype is ``DTYPES[name]``) a run on ``device`` uses
    for ``requested`` ("auto", "fp32" or "bf16")."""
    if requested not in CHOICES:
        raise PrecisionError(f"precision {requested!r} is not available; choose from {list(CHOICES)}")
    if requested == "auto":
        return "bf16" if bf16_is_native(device) else "fp32"
    return requested


def emulation_note(device: torch.device) -> str | None:
    """One line for a bf16 run on ``device`` where bf16 is not native (None where it is)."""
    if bf16_is_native(device):
        return None
    what = "this CPU has no AMX or AVX512-BF16" if device.type == "cpu" else f"{device.type} has no native bf16"
    return (f"bf16 is emulated here ({what}): several times slower than fp32, but it halves the weights' "
            "memory; --dtype fp32 (or auto) is faster")


def precision_name(model) -> str:
    """"bf16" or "fp32": what a WorldMirror computes in (``set_precision``)."""
    return "bf16" if model.compute_dtype == torch.bfloat16 else "fp32"


def runtime_report() -> dict:
    """What "auto" picks on each device here, and whether bf16 is native and the fused kernel runs
    (JSON-ready; the add-on's runtime check shows it and quotes the estimate for it)."""
    report = {}
    for name in ["cpu"] + (["cuda"] if torch.cuda.is_available() else []):
        device = torch.device(name)
        report[name] = {"auto": resolve("auto", device), "bf16_native": bf16_is_native(device)}
    report["cpu"]["fused_linear_gelu"] = fused_linear_gelu_runs()
    return report
