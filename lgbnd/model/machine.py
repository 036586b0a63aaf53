"""The machine: one line describing it (tables must name it), the device a model runs on, and the
allocator setting the step wants.

torch is imported inside the functions that need it: option parsers (``parse_device``) run in
processes that never load a model (``lgbnd --help``, the API in front of Redis workers).
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import re
import sys

DEVICE_ENV = "LGBND_DEVICE"
DEFAULT_DEVICE = "cpu"  # what ran before devices were selectable; "auto" is one word away where a GPU should be used
DEVICE_SYNTAX = "auto, cpu, cuda or cuda:N"
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


class DeviceUnavailable(ValueError):
    """A device that was asked for and cannot run here (no CUDA, or no GPU of that index): one line."""


def parse_device(text: str, option: str = "--device") -> str:
    """A device setting, spelled ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (case and spaces ignored), checked
    without torch; anything else is a ``ValueError`` naming ``option``."""
    value = str(text).strip().lower()
    if not _DEVICE.fullmatch(value):
        raise ValueError(f"{option}: expected {DEVICE_SYNTAX}, got {text!r}")
    return value


def resolve_device(text: str, option: str = "--device"):
    """The ``torch.device`` a device setting names on this machine: ``auto`` is the first GPU where CUDA is
    available, else the CPU; ``cuda`` is ``cuda:0``. CUDA asked for where it cannot run is
    ``DeviceUnavailable`` naming ``option``, never a quiet fallback to the CPU."""
    import torch

    value = parse_device(text, option)
    asked = f"{option}={text}" if option.startswith("LGBND_") else f"{option} {text}"  # a variable, or an option
    if value == "cpu" or (value == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if value == "auto":
        return torch.device("cuda", 0)
    if not torch.cuda.is_available():
        why = (f"torch {torch.__version__} is a CPU-only build: install a CUDA wheel, docs/service.md#gpu"
               if torch.version.cuda is None else
               f"torch {torch.__version__} is built for CUDA {torch.version.cuda} but sees no usable GPU (driver, "
               "CUDA_VISIBLE_DEVICES, the container's GPU reservation)")
        raise DeviceUnavailable(f"{asked}: CUDA is not available here ({why}); give cpu, or auto to take a "
                                "GPU only where there is one")
    index = int(value.partition(":")[2] or 0)
    count = torch.cuda.device_count()
    if index >= count:
        raise DeviceUnavailable(f"{asked}: no such GPU ({count} visible: cuda:0 to cuda:{count - 1})")
    return torch.device("cuda", index)


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, as a container's cpuset limits it), else all."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # no affinity call on this platform
        return os.cpu_count() or 1


def check_shards(shards: int, option: str = "--shards") -> int:
    """A count of processes to split MPPI batches over: 1 to :func:`usable_cores`. More processes than cores take
    turns on them, so a plan's budget buys fewer rollouts, never more: refused, naming ``option``."""
    cores = usable_cores()
    if not 1 <= int(shards) <= cores:
        given = f"{option}={shards}" if not option.startswith("-") else f"{option} {shards}"  # a variable, an option
        raise ValueError(f"{given}: give 1 to {cores}, the CPU cores this process may use "
                         "(each shard is one process on its own core)")
    return int(shards)


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def describe_device(device) -> dict:
    """What a started process says it runs on: ``{"device": "cuda:0", "device_name": "NVIDIA ..."}`` (for the
    CPU its model name), for start-up lines, heartbeats, /readyz and ``lgbnd info``."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        index = 0 if device.index is None else device.index
        return {"device": f"cuda:{index}", "device_name": torch.cuda.get_device_name(index)}
    return {"device": str(device), "device_name": cpu_name() if device.type == "cpu" else None}


def device_label(described: dict) -> str:
    """``describe_device``'s dict as one phrase: ``cuda:0 (NVIDIA H100 80GB HBM3)``."""
    name = described.get("device_name")
    return f"{described.get('device')} ({name})" if name else str(described.get("device"))


def describe_machine(device: str = "cpu") -> str:
    import torch

    gpu = describe_device(device)["device_name"] if str(device).startswith("cuda") else "none used"
    return (f"{cpu_name()}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}, torch {torch.__version__} "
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
