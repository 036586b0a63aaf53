"""One line describing the machine a benchmark or evaluation ran on (tables must name it)."""

from __future__ import annotations

import os
import platform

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
