"""Fused CPU kernels for the GNN's inference round: the memory passes eager PyTorch cannot merge.

A message-passing round over a slice of edges is three 64-wide GEMMs (oneDNN, near this CPU's
rate) and, between them, passes over the (edges, hidden) tensors: two gathers, their sum, a ReLU,
the layer norm, the residual and the scatter into the receivers. Two C++ loops do those in two
passes (``gather_add_relu`` after the first GEMM, ``layer_norm_residual_scatter`` after the last);
measured: the GNN 1.18-1.24x faster, within 3.4e-7 of the eager round (bench/RESULTS.md).

The loops are compiled on first use with ``torch.utils.cpp_extension.load_inline`` (g++ and
ninja; about a minute once, then cached on disk per CPU kind) and used only for float32 CPU
inference. Without a compiler, or with ``LGBND_FUSED_KERNELS=0``, the eager round runs instead,
with the same results within float rounding.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import threading

import torch

log = logging.getLogger(__name__)

_SOURCE = r"""
#include <torch/extension.h>
#include <cmath>

// x[i] = relu(x[i] + at_receiver[receivers[i]] + at_sender[senders[i]]), in place
static void check(const torch::Tensor& t, c10::ScalarType type, int64_t dims) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == type && t.dim() == dims && t.is_contiguous(),
              "fused GNN kernels need contiguous CPU tensors of the expected type");
}

void gather_add_relu(torch::Tensor x, torch::Tensor at_receiver, torch::Tensor receivers,
                     torch::Tensor at_sender, torch::Tensor senders) {
  check(x, torch::kFloat, 2); check(at_receiver, torch::kFloat, 2); check(at_sender, torch::kFloat, 2);
  check(receivers, torch::kLong, 1); check(senders, torch::kLong, 1);
  TORCH_CHECK(at_receiver.size(1) == x.size(1) && at_sender.size(1) == x.size(1) &&
              receivers.size(0) == x.size(0) && senders.size(0) == x.size(0), "gather_add_relu: shapes differ");
  const int64_t rows = x.size(0), h = x.size(1);
  float* out = x.data_ptr<float>();
  const float* r = at_receiver.data_ptr<float>();
  const float* s = at_sender.data_ptr<float>();
  const int64_t* ri = receivers.data_ptr<int64_t>();
  const int64_t* si = senders.data_ptr<int64_t>();
  for (int64_t i = 0; i < rows; ++i) {
    float* row = out + i * h;
    const float* a = r + ri[i] * h;
    const float* b = s + si[i] * h;
    #pragma omp simd
    for (int64_t j = 0; j < h; ++j) {
      const float v = row[j] + a[j] + b[j];
      row[j] = v > 0.f ? v : 0.f;
    }
  }
}

// edges[i] += layer_norm(y[i]); incoming[receivers[i]] += edges[i]
void layer_norm_residual_scatter(torch::Tensor y, torch::Tensor weight, torch::Tensor bias, double eps,
                                 torch::Tensor edges, torch::Tensor receivers, torch::Tensor incoming) {
  check(y, torch::kFloat, 2); check(weight, torch::kFloat, 1); check(bias, torch::kFloat, 1);
  check(edges, torch::kFloat, 2); check(receivers, torch::kLong, 1); check(incoming, torch::kFloat, 2);
  TORCH_CHECK(edges.sizes() == y.sizes() && receivers.size(0) == y.size(0) && incoming.size(1) == y.size(1) &&
              weight.size(0) == y.size(1) && bias.size(0) == y.size(1), "layer_norm_residual_scatter: shapes differ");
  const int64_t rows = y.size(0), h = y.size(1);
  const float* yp = y.data_ptr<float>();
  const float* g = weight.data_ptr<float>();
  const float* b = bias.data_ptr<float>();
  float* ep = edges.data_ptr<float>();
  float* ip = incoming.data_ptr<float>();
  const int64_t* ri = receivers.data_ptr<int64_t>();
  for (int64_t i = 0; i < rows; ++i) {
    const float* row = yp + i * h;
    float sum = 0.f, sq = 0.f;
    #pragma omp simd reduction(+:sum)
    for (int64_t j = 0; j < h; ++j) sum += row[j];
    const float mean = sum / h;
    #pragma omp simd reduction(+:sq)
    for (int64_t j = 0; j < h; ++j) { const float d = row[j] - mean; sq += d * d; }
    const float rstd = 1.f / std::sqrt(sq / h + (float)eps);
    float* e = ep + i * h;
    float* in = ip + ri[i] * h;
    #pragma omp simd
    for (int64_t j = 0; j < h; ++j) {
      const float v = e[j] + ((row[j] - mean) * rstd * g[j] + b[j]);
      e[j] = v;
      in[j] += v;
    }
  }
}
"""

_kernels = None
_loaded = False
_lock = threading.Lock()


def _cpu_kind() -> str:
    """A short hash of the CPU model and flags: the kernels are built for this CPU (-march=native)."""
    described = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            lines = [line for line in f if line.startswith(("model name", "flags"))][:2]
        described += "".join(lines)
    except OSError:
        pass
    return hashlib.sha1(described.encode()).hexdigest()[:10]


def edge_kernels():
    """The compiled kernels (``gather_add_relu``, ``layer_norm_residual_scatter``), or None when they
    are switched off or cannot be built here; built once per process (the first call compiles or
    loads them from the disk cache, later calls are free)."""
    global _kernels, _loaded
    if _loaded:
        return _kernels
    with _lock:  # service threads may ask at once: one builds, the others wait for it
        if not _loaded:
            _kernels = _build()
            _loaded = True
    return _kernels


def _build():
    if os.environ.get("LGBND_FUSED_KERNELS", "1") == "0":
        return None
    missing = [tool for tool in ("g++", "ninja") if shutil.which(tool) is None]
    if missing or not platform.system() == "Linux":
        log.info("fused GNN kernels off (no %s): the eager round runs", ", ".join(missing) or "Linux")
        return None
    try:
        from torch.utils.cpp_extension import load_inline

        return load_inline(
            f"lgbnd_fused_{_cpu_kind()}", cpp_sources=_SOURCE,
            functions=["gather_add_relu", "layer_norm_residual_scatter"],
            extra_cflags=["-O3", "-march=native", "-fopenmp-simd"], verbose=False)
    except Exception as e:  # a failed build leaves the eager round: same results, slower
        log.warning("fused GNN kernels could not be built (%s): the eager round runs", e)
        return None


def kernels_for(x: torch.Tensor):
    """The kernels when the fused round may run on ``x`` (float32 CPU inference outside autocast), else None."""
    if x.device.type != "cpu" or x.dtype != torch.float32 or torch.is_grad_enabled() or torch.is_autocast_enabled("cpu"):
        return None
    return edge_kernels()
