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
#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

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

// A whole MLP of the GNN (hidden width 64) over rows, ROWS at a time, with every intermediate in
// registers or L1: out[i] = residual[i] (if given) + layer_norm(mlp(x[i])), where the first layer is
// relu(x[i] @ w_first + table_a[index_a[i]] (+ table_b[index_b[i]])), then each (weights[l], biases[l])
// (transposed, (64, 64)) with a ReLU between them; if incoming is given, incoming[index_a[i]] += out[i].
// The GEMMs are AVX-512 FMA loops: the (rows, 64) tensors between layers never reach memory.
#if defined(__AVX512F__)
#include <immintrin.h>
constexpr int64_t H = 64, ROWS = 4, BLOCK = 32;

// acc[r] += sum_k in[r][k] * w[k][:] for the block's ROWS rows (in: ROWS x k_dim, w: k_dim x 64)
static inline void block_gemm(const float* in, int64_t k_dim, const float* w, __m512 acc[ROWS][4]) {
  // a local copy of the accumulators (registers after unrolling): gcc stores an array it was given
  // back to memory in every iteration
  __m512 c[ROWS][4];
  #pragma GCC unroll 8
  for (int64_t r = 0; r < ROWS; ++r) {
    #pragma GCC unroll 4
    for (int q = 0; q < 4; ++q) c[r][q] = acc[r][q];
  }
  for (int64_t k = 0; k < k_dim; ++k) {
    const float* wk = w + k * H;
    const __m512 w0 = _mm512_loadu_ps(wk), w1 = _mm512_loadu_ps(wk + 16);
    const __m512 w2 = _mm512_loadu_ps(wk + 32), w3 = _mm512_loadu_ps(wk + 48);
    #pragma GCC unroll 8
    for (int64_t r = 0; r < ROWS; ++r) {
      const __m512 v = _mm512_set1_ps(in[r * k_dim + k]);
      c[r][0] = _mm512_fmadd_ps(v, w0, c[r][0]); c[r][1] = _mm512_fmadd_ps(v, w1, c[r][1]);
      c[r][2] = _mm512_fmadd_ps(v, w2, c[r][2]); c[r][3] = _mm512_fmadd_ps(v, w3, c[r][3]);
    }
  }
  #pragma GCC unroll 8
  for (int64_t r = 0; r < ROWS; ++r) {
    #pragma GCC unroll 4
    for (int q = 0; q < 4; ++q) acc[r][q] = c[r][q];
  }
}

bool has_mlp_rows() { return true; }

void mlp_rows(torch::Tensor x, torch::Tensor w_first, torch::Tensor table_a, torch::Tensor index_a,
              torch::Tensor table_b, torch::Tensor index_b, std::vector<torch::Tensor> weights,
              std::vector<torch::Tensor> biases, torch::Tensor ln_weight, torch::Tensor ln_bias, double eps,
              torch::Tensor out, torch::Tensor residual, torch::Tensor incoming) {
  check(x, torch::kFloat, 2); check(w_first, torch::kFloat, 2); check(table_a, torch::kFloat, 2);
  check(index_a, torch::kLong, 1); check(ln_weight, torch::kFloat, 1); check(ln_bias, torch::kFloat, 1);
  check(out, torch::kFloat, 2);
  const int64_t rows = x.size(0), k_dim = x.size(1);
  const bool two = table_b.numel() > 0, scatter = incoming.numel() > 0, added = residual.numel() > 0;
  TORCH_CHECK(k_dim <= H && w_first.size(0) == k_dim && w_first.size(1) == H && table_a.size(1) == H &&
              index_a.size(0) == rows && out.size(0) == rows && out.size(1) == H && ln_weight.size(0) == H &&
              ln_bias.size(0) == H && weights.size() == biases.size() && !weights.empty(), "mlp_rows: shapes differ");
  if (two) { check(table_b, torch::kFloat, 2); check(index_b, torch::kLong, 1);
             TORCH_CHECK(table_b.size(1) == H && index_b.size(0) == rows, "mlp_rows: shapes differ"); }
  if (added) { check(residual, torch::kFloat, 2); TORCH_CHECK(residual.sizes() == out.sizes(), "mlp_rows: shapes differ"); }
  if (scatter) { check(incoming, torch::kFloat, 2); TORCH_CHECK(incoming.size(1) == H, "mlp_rows: shapes differ"); }
  std::vector<const float*> w, b;
  for (size_t l = 0; l < weights.size(); ++l) {
    check(weights[l], torch::kFloat, 2); check(biases[l], torch::kFloat, 1);
    TORCH_CHECK(weights[l].size(0) == H && weights[l].size(1) == H && biases[l].size(0) == H, "mlp_rows: shapes differ");
    w.push_back(weights[l].data_ptr<float>()); b.push_back(biases[l].data_ptr<float>());
  }
  const float* xp = x.data_ptr<float>(); const float* wf = w_first.data_ptr<float>();
  const float* ta = table_a.data_ptr<float>(); const int64_t* ia = index_a.data_ptr<int64_t>();
  const float* tb = two ? table_b.data_ptr<float>() : nullptr;
  const int64_t* ib = two ? index_b.data_ptr<int64_t>() : nullptr;
  const float* g = ln_weight.data_ptr<float>(); const float* beta = ln_bias.data_ptr<float>();
  const float* rp = added ? residual.data_ptr<float>() : nullptr;
  float* op = out.data_ptr<float>(); float* ip = scatter ? incoming.data_ptr<float>() : nullptr;
  const int64_t last = (int64_t)w.size() - 1;
  // BLOCK rows go through one layer before the next, so each layer's weights (16 KB) are loaded
  // into L1 once per block, not once per ROWS rows; the block's two buffers (16 KB) stay there too
  alignas(64) float in[BLOCK * H];
  alignas(64) float hid[BLOCK * H];
  __m512 acc[ROWS][4];
  for (int64_t b0 = 0; b0 < rows; b0 += BLOCK) {
    const int64_t n = std::min(BLOCK, rows - b0);
    std::memcpy(in, xp + b0 * k_dim, n * k_dim * sizeof(float));
    std::memset(in + n * k_dim, 0, (BLOCK - n) * k_dim * sizeof(float));
    for (int64_t r0 = 0; r0 < n; r0 += ROWS) {
      for (int64_t r = 0; r < ROWS; ++r) for (int q = 0; q < 4; ++q) acc[r][q] = _mm512_setzero_ps();
      block_gemm(in + r0 * k_dim, k_dim, wf, acc);
      for (int64_t r = 0; r < ROWS; ++r) {
        const int64_t i = b0 + std::min(r0 + r, n - 1);  // rows past the end repeat the last one, unused
        const float* a = ta + ia[i] * H;
        for (int q = 0; q < 4; ++q) {
          __m512 v = _mm512_add_ps(acc[r][q], _mm512_loadu_ps(a + 16 * q));
          if (two) v = _mm512_add_ps(v, _mm512_loadu_ps(tb + ib[i] * H + 16 * q));
          _mm512_store_ps(hid + (r0 + r) * H + 16 * q, _mm512_max_ps(v, _mm512_setzero_ps()));
        }
      }
    }
    for (int64_t l = 0; l <= last; ++l) {
      for (int64_t r0 = 0; r0 < n; r0 += ROWS) {
        for (int64_t r = 0; r < ROWS; ++r) for (int q = 0; q < 4; ++q) acc[r][q] = _mm512_loadu_ps(b[l] + 16 * q);
        block_gemm(hid + r0 * H, H, w[l], acc);
        if (l < last) {  // each ROWS-row slice depends only on itself: overwritten in place
          for (int64_t r = 0; r < ROWS; ++r) for (int q = 0; q < 4; ++q)
            _mm512_store_ps(hid + (r0 + r) * H + 16 * q, _mm512_max_ps(acc[r][q], _mm512_setzero_ps()));
          continue;
        }
        for (int64_t r = 0; r < std::min(ROWS, n - r0); ++r) {
          const int64_t i = b0 + r0 + r;
          const float mean = _mm512_reduce_add_ps(_mm512_add_ps(_mm512_add_ps(acc[r][0], acc[r][1]),
                                                                _mm512_add_ps(acc[r][2], acc[r][3]))) / H;
          const __m512 m = _mm512_set1_ps(mean);
          __m512 sq = _mm512_setzero_ps();
          for (int q = 0; q < 4; ++q) { const __m512 d = _mm512_sub_ps(acc[r][q], m); sq = _mm512_fmadd_ps(d, d, sq); }
          const __m512 rstd = _mm512_set1_ps(1.f / std::sqrt(_mm512_reduce_add_ps(sq) / H + (float)eps));
          float* o = op + i * H;
          float* dst = scatter ? ip + ia[i] * H : nullptr;
          for (int q = 0; q < 4; ++q) {
            __m512 v = _mm512_add_ps(_mm512_mul_ps(_mm512_mul_ps(_mm512_sub_ps(acc[r][q], m), rstd),
                                                   _mm512_loadu_ps(g + 16 * q)), _mm512_loadu_ps(beta + 16 * q));
            if (added) v = _mm512_add_ps(_mm512_loadu_ps(rp + i * H + 16 * q), v);  // read before out's row is written
            _mm512_storeu_ps(o + 16 * q, v);
            if (scatter) _mm512_storeu_ps(dst + 16 * q, _mm512_add_ps(_mm512_loadu_ps(dst + 16 * q), v));
          }
        }
      }
    }
  }
}
#else
bool has_mlp_rows() { return false; }

void mlp_rows(torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor,
              std::vector<torch::Tensor>, std::vector<torch::Tensor>, torch::Tensor, torch::Tensor, double,
              torch::Tensor, torch::Tensor, torch::Tensor) {
  TORCH_CHECK(false, "mlp_rows needs AVX-512 (this build has none)");
}
#endif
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
            functions=["gather_add_relu", "layer_norm_residual_scatter", "has_mlp_rows", "mlp_rows"],
            extra_cflags=["-O3", "-march=native", "-fopenmp-simd"], verbose=False)
    except Exception as e:  # a failed build leaves the eager round: same results, slower
        log.warning("fused GNN kernels could not be built (%s): the eager round runs", e)
        return None


def kernels_for(x: torch.Tensor):
    """The kernels when the fused round may run on ``x`` (float32 CPU inference outside autocast), else None."""
    if x.device.type != "cpu" or x.dtype != torch.float32 or torch.is_grad_enabled() or torch.is_autocast_enabled("cpu"):
        return None
    return edge_kernels()
