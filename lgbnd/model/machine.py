"""The machine: one line describing it (tables must name it), and the allocator setting the step wants."""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import sys

import torch


def describe_machine(device: str = "cpu") -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    gpu = torch.cuda.get_device_name(0) if str(device).startswith("cuda") else "none used"
    return (f"{cpu}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}, torch {torch.__version__} "
            f"with {torch.get_num_threads()} thread(s), GPU: {gpu}, load average {os.getloadavg()[0]:.1f}")


@functools.cache  # read once per process: bf16 steps ask on every call
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags as Linux lists them (/proc/cpuinfo); empty where there is none."""
    try:
        with open("/proc/cpuinfo") as f:
            return frozenset(next((line for line in f if line.startswith("flags")), "").split(":", 1)[-1].split())
    except OSError:
        return frozenset()


def cpu_multiplies_bf16() -> bool:
    """Whether this CPU has bfloat16 dot products (AMX or AVX-512 BF16). Without them torch emulates
    bfloat16 and ``precision="bf16"`` is slower than fp32: 10-15x on an AVX2 EPYC (docs/performance.md)."""
    return bool({"amx_bf16", "avx512_bf16"} & cpu_flags())


# glibc mallopt parameters
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_allocator_tuned: bool | None = None


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to keep freed memory for reuse (once per process); True when it is set.

    A step allocates and frees tensors of a few MB about a hundred times; by default glibc gives
    such blocks back to the system and every new one page-faults its memory in again (measured
    on a one-sample step: ~3,100 page faults and 7 ms of system time, a quarter of the GNN's time).
    With blocks up to 32 MB served from the heap and up to 512 MB of freed heap kept, the faults
    are gone; the process keeps that much of its peak. ``LGBND_KEEP_FREED_MEMORY=0`` leaves the
    allocator alone; elsewhere than Linux with glibc this does nothing.
    """
    global _allocator_tuned
    if _allocator_tuned is None:
        _allocator_tuned = False
        if os.environ.get("LGBND_KEEP_FREED_MEMORY", "1") != "0" and sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL("libc.so.6")
                _allocator_tuned = all(libc.mallopt(param, value) == 1 for param, value in (
                    (_M_MMAP_THRESHOLD, 32 << 20), (_M_TRIM_THRESHOLD, 512 << 20), (_M_TOP_PAD, 64 << 20)))
            except (OSError, AttributeError):  # no glibc (musl, ...): nothing to tune
                pass
    return _allocator_tuned
