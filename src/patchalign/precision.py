"""Numeric precision: which one a device runs fast, and the autocast context for it.

bf16 autocast pays only where the hardware multiplies bf16 natively: CUDA GPUs that report
bf16 support, and CPUs with AMX-BF16 or AVX512-BF16. On a CPU without them (AVX2-only, e.g.
AMD EPYC Zen 2/3) oneDNN has no bf16 kernels and PyTorch falls back to a reference path that is
tens of times slower than fp32 (docs/experiments/speed-bf16-without-native.md). ``"auto"``
therefore means bf16 where it is native and fp32 elsewhere; an explicit ``"bf16"`` is honoured
everywhere, with a warning where it will be slow.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import warnings
from pathlib import Path

from patchalign.errors import InvalidInputError

log = logging.getLogger(__name__)

PRECISIONS = ("fp32", "bf16")
# What a configuration or a command line may say: a precision, or "auto" (resolved per device).
PRECISION_CHOICES = ("auto", *PRECISIONS)
# /proc/cpuinfo flags of the x86 extensions with native bf16 matrix arithmetic.
CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def validate_precision(precision: str) -> str:
    """``precision`` itself, or a ValueError naming the allowed values."""
    if precision not in PRECISION_CHOICES:
        raise InvalidInputError(f"precision must be one of {PRECISION_CHOICES}, got {precision!r}")
    return precision


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> frozenset[str] | None:
    """The CPU feature flags of the first processor in ``cpuinfo``; None where there is no such
    file (not Linux) or it names no flags."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "flags":
            return frozenset(value.split())
    return None


@functools.lru_cache(maxsize=None)
def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bf16 natively (AMX-BF16 or AVX512-BF16).

    Linux: read from /proc/cpuinfo. Elsewhere: oneDNN's own check (AVX-512 at least), the best
    that is available without the flags.
    """
    flags = cpu_flags()
    if flags is not None:
        return any(flag in flags for flag in CPU_BF16_FLAGS)
    import torch

    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def has_native_bf16(device: "str | object" = "cpu") -> bool:
    """Whether bf16 autocast on ``device`` (a name or a ``torch.device``) runs on native kernels."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        return cpu_has_native_bf16()
    return False


def resolve_precision(precision: str, device: "str | object" = "cpu") -> str:
    """``"fp32"`` or ``"bf16"`` for ``precision`` on ``device``.

    ``"auto"``: bf16 where it is native, else fp32. ``"bf16"`` where it is not native: bf16 all
    the same (it may be what is being measured), with a warning that it will be slow.
    """
    validate_precision(precision)
    native = has_native_bf16(device)
    if precision == "auto":
        return "bf16" if native else "fp32"
    if precision == "bf16" and not native:
        _warn_slow_bf16(str(device))
    return precision


@functools.lru_cache(maxsize=None)
def _warn_slow_bf16(device: str) -> None:
    """Once per device and process: an evaluation resolves its precision, then each of its
    predictors resolves the same value again."""
    message = (f"bf16 was asked for on {device}, which has no native bf16 arithmetic (CPU flags "
               f"{' / '.join(CPU_BF16_FLAGS)} absent): PyTorch's fallback is far slower than fp32 here; "
               "use precision 'auto' or 'fp32'")
    warnings.warn(message, RuntimeWarning, stacklevel=3)
    log.warning(message)


def autocast(precision: str, device: "str | object" = "cpu"):
    """bf16 autocast on ``device`` for ``"bf16"``, nothing for ``"fp32"``; ``"auto"`` resolves first."""
    import torch

    device = torch.device(device)
    if resolve_precision(precision, device) == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
