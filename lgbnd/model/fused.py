"""Compiled CPU kernels for the step: each of the GNN's MLPs in one pass over its rows, and the neighbour search.

Each of the GNN's 64-wide MLPs (the two encoders, every round's edge and node updates) is three
GEMMs with passes over (rows, hidden) tensors between them: gathers, biases, ReLUs, the layer norm,
the residual, the scatter into the receivers. ``mlp_rows`` runs a whole MLP a block of rows at a
time with every intermediate in registers or L1, its GEMMs as FMA loops (AVX-512, else AVX2;
``mlp_rows_avx2`` is the AVX2 one on either); nothing between the layers reaches memory.
``mlp_rows_bf16`` is the same MLP on AMX tiles (``precision="bf16"``): bfloat16 weights,
activations split into a bfloat16 and the bfloat16 of its remainder, float32 sums, everything
else float32. Without AVX2, two smaller loops (``gather_add_relu``, ``layer_norm_residual_scatter``)
fuse the round's passes around torch's GEMMs instead.
``knn_step_graphs`` is the step's neighbour search (``lgbnd.model.graph.knn_graph_and_neighbours``) and
``neighbourhood_moments`` and ``smallest_eigenvectors`` the sums and the closed-form eigenvectors
behind its surface normals (``lgbnd.model.features.estimate_normals``), built here so that one compiled
module serves the step. Measured in docs/performance.md.

The kernels are compiled on first use with ``torch.utils.cpp_extension.load_inline`` (g++ and
ninja, ``-march=native``; about half a minute once, then cached on disk per CPU kind) and used only
for float32 CPU inference. Without a compiler, or with ``LGBND_FUSED_KERNELS=0``, the eager
GNN runs instead, each pass the same within float rounding; over a rollout those differences grow (a
particle's last bit decides whether it enters the RoI or rides in the scoop), so predicted heightmaps
differ by up to millimetres (docs/performance.md).
"""

from __future__ import annotations

import contextlib
import contextvars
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
#include <limits>
#include <vector>

// x[i] = relu(x[i] + at_receiver[receivers[i]] + at_sender[senders[i]]), in place
static void check(const torch::Tensor& t, c10::ScalarType type, int64_t dims) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == type && t.dim() == dims && t.is_contiguous(),
              "compiled CPU kernels need contiguous CPU tensors of the expected type");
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

// A whole MLP of the GNN (hidden width 64) over rows, with every intermediate in registers or L1:
// out[i] = residual[i] (if given) + layer_norm(mlp(x[i])), where the first layer is
// relu(x[i] @ w_first + table_a[index_a[i]] (+ table_b[index_b[i]])), then each (weights[l], biases[l])
// (transposed, (64, 64)) with a ReLU between them; if incoming is given, incoming[index_a[i]] += out[i].
// mlp_rows: float32 FMA loops (AVX-512, else AVX2). mlp_rows_bf16: the GEMMs on AMX tiles with
// bfloat16 inputs (float32 sums; the gathers, biases, layer norm, residual and scatter stay float32).
constexpr int64_t H = 64;

struct Mlp {  // the arguments, checked, as pointers
  int64_t rows, k_dim;
  const float *x, *w_first, *ta, *tb, *g, *beta, *res;
  const int64_t *ia, *ib;
  float *out, *inc;
  std::vector<const float*> w, b;
  float eps;
};

static Mlp unpack(torch::Tensor& x, torch::Tensor& w_first, torch::Tensor& table_a, torch::Tensor& index_a,
                  torch::Tensor& table_b, torch::Tensor& index_b, std::vector<torch::Tensor>& weights,
                  std::vector<torch::Tensor>& biases, torch::Tensor& ln_weight, torch::Tensor& ln_bias, double eps,
                  torch::Tensor& out, torch::Tensor& residual, torch::Tensor& incoming) {
  check(x, torch::kFloat, 2); check(w_first, torch::kFloat, 2); check(table_a, torch::kFloat, 2);
  check(index_a, torch::kLong, 1); check(ln_weight, torch::kFloat, 1); check(ln_bias, torch::kFloat, 1);
  check(out, torch::kFloat, 2);
  Mlp m;
  m.rows = x.size(0); m.k_dim = x.size(1); m.eps = (float)eps;
  TORCH_CHECK(m.k_dim <= H && w_first.size(0) == m.k_dim && w_first.size(1) == H && table_a.size(1) == H &&
              index_a.size(0) == m.rows && out.size(0) == m.rows && out.size(1) == H && ln_weight.size(0) == H &&
              ln_bias.size(0) == H && weights.size() == biases.size() && !weights.empty(), "mlp_rows: shapes differ");
  m.tb = nullptr; m.ib = nullptr; m.res = nullptr; m.inc = nullptr;
  if (table_b.numel() > 0) {
    check(table_b, torch::kFloat, 2); check(index_b, torch::kLong, 1);
    TORCH_CHECK(table_b.size(1) == H && index_b.size(0) == m.rows, "mlp_rows: shapes differ");
    m.tb = table_b.data_ptr<float>(); m.ib = index_b.data_ptr<int64_t>();
  }
  if (residual.numel() > 0) {
    check(residual, torch::kFloat, 2); TORCH_CHECK(residual.sizes() == out.sizes(), "mlp_rows: shapes differ");
    m.res = residual.data_ptr<float>();
  }
  if (incoming.numel() > 0) {
    check(incoming, torch::kFloat, 2); TORCH_CHECK(incoming.size(1) == H, "mlp_rows: shapes differ");
    m.inc = incoming.data_ptr<float>();
  }
  for (size_t l = 0; l < weights.size(); ++l) {
    check(weights[l], torch::kFloat, 2); check(biases[l], torch::kFloat, 1);
    TORCH_CHECK(weights[l].size(0) == H && weights[l].size(1) == H && biases[l].size(0) == H, "mlp_rows: shapes differ");
    m.w.push_back(weights[l].data_ptr<float>()); m.b.push_back(biases[l].data_ptr<float>());
  }
  m.x = x.data_ptr<float>(); m.w_first = w_first.data_ptr<float>();
  m.ta = table_a.data_ptr<float>(); m.ia = index_a.data_ptr<int64_t>();
  m.g = ln_weight.data_ptr<float>(); m.beta = ln_bias.data_ptr<float>(); m.out = out.data_ptr<float>();
  return m;
}

#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif

#if defined(__AVX512F__)
namespace avx512 {
constexpr int64_t ROWS = 4, BLOCK = 32;

// the first layer's epilogue for row i: relu(v + table_a[index_a[i]] (+ table_b[index_b[i]])), 16 columns at q
static inline __m512 first_epilogue(const Mlp& m, int64_t i, int q, __m512 v) {
  v = _mm512_add_ps(v, _mm512_loadu_ps(m.ta + m.ia[i] * H + 16 * q));
  if (m.tb) v = _mm512_add_ps(v, _mm512_loadu_ps(m.tb + m.ib[i] * H + 16 * q));
  return _mm512_max_ps(v, _mm512_setzero_ps());
}

// the last layer's epilogue for row i (its 64 outputs in y): layer norm, residual, store, scatter
static inline void finish_row(const Mlp& m, int64_t i, const __m512 y[4]) {
  const float mean = _mm512_reduce_add_ps(_mm512_add_ps(_mm512_add_ps(y[0], y[1]), _mm512_add_ps(y[2], y[3]))) / H;
  const __m512 mu = _mm512_set1_ps(mean);
  __m512 sq = _mm512_setzero_ps();
  for (int q = 0; q < 4; ++q) { const __m512 d = _mm512_sub_ps(y[q], mu); sq = _mm512_fmadd_ps(d, d, sq); }
  const __m512 rstd = _mm512_set1_ps(1.f / std::sqrt(_mm512_reduce_add_ps(sq) / H + m.eps));
  float* o = m.out + i * H;
  float* dst = m.inc ? m.inc + m.ia[i] * H : nullptr;
  for (int q = 0; q < 4; ++q) {
    __m512 v = _mm512_add_ps(_mm512_mul_ps(_mm512_mul_ps(_mm512_sub_ps(y[q], mu), rstd),
                                           _mm512_loadu_ps(m.g + 16 * q)), _mm512_loadu_ps(m.beta + 16 * q));
    if (m.res) v = _mm512_add_ps(_mm512_loadu_ps(m.res + i * H + 16 * q), v);  // read before out's row is written
    _mm512_storeu_ps(o + 16 * q, v);
    if (dst) _mm512_storeu_ps(dst + 16 * q, _mm512_add_ps(_mm512_loadu_ps(dst + 16 * q), v));
  }
}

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

void run(const Mlp& m) {
  const int64_t last = (int64_t)m.w.size() - 1, k_dim = m.k_dim;
  // BLOCK rows go through one layer before the next, so each layer's weights (16 KB) are loaded
  // into L1 once per block, not once per ROWS rows; the block's two buffers (16 KB) stay there too
  alignas(64) float in[BLOCK * H];
  alignas(64) float hid[BLOCK * H];
  __m512 acc[ROWS][4];
  for (int64_t b0 = 0; b0 < m.rows; b0 += BLOCK) {
    const int64_t n = std::min(BLOCK, m.rows - b0);
    std::memcpy(in, m.x + b0 * k_dim, n * k_dim * sizeof(float));
    std::memset(in + n * k_dim, 0, (BLOCK - n) * k_dim * sizeof(float));
    for (int64_t r0 = 0; r0 < n; r0 += ROWS) {
      for (int64_t r = 0; r < ROWS; ++r) for (int q = 0; q < 4; ++q) acc[r][q] = _mm512_setzero_ps();
      block_gemm(in + r0 * k_dim, k_dim, m.w_first, acc);
      for (int64_t r = 0; r < ROWS; ++r) {
        const int64_t i = b0 + std::min(r0 + r, n - 1);  // rows past the end repeat the last one, unused
        for (int q = 0; q < 4; ++q) _mm512_store_ps(hid + (r0 + r) * H + 16 * q, first_epilogue(m, i, q, acc[r][q]));
      }
    }
    for (int64_t l = 0; l <= last; ++l) {
      for (int64_t r0 = 0; r0 < n; r0 += ROWS) {
        for (int64_t r = 0; r < ROWS; ++r) for (int q = 0; q < 4; ++q) acc[r][q] = _mm512_loadu_ps(m.b[l] + 16 * q);
        block_gemm(hid + r0 * H, H, m.w[l], acc);
        if (l < last) {  // each ROWS-row slice depends only on itself: overwritten in place
          for (int64_t r = 0; r < ROWS; ++r) for (int q = 0; q < 4; ++q)
            _mm512_store_ps(hid + (r0 + r) * H + 16 * q, _mm512_max_ps(acc[r][q], _mm512_setzero_ps()));
          continue;
        }
        for (int64_t r = 0; r < std::min(ROWS, n - r0); ++r) finish_row(m, b0 + r0 + r, acc[r]);
      }
    }
  }
}

}  // namespace avx512
#endif

#if defined(__AVX2__) && defined(__FMA__)
namespace avx2 {
// AVX2 has 16 vector registers of 8 floats, too few for a row's 64 accumulators: the GEMMs go
// ROWS rows x 16 columns at a time (2 * ROWS accumulators, two weight vectors, one broadcast) with
// the bias, gathers and ReLU applied in registers, each layer into an L1 buffer; the last layer's
// epilogue (layer norm, residual, scatter) needs whole rows and follows from that buffer row by row
constexpr int64_t ROWS = 6, BLOCK = 36, COLS = 16;

static inline float sum8(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}

// out[r] = in[r] @ w + bias (zero if null) + add_a[r] + add_b[r] (those given), then ReLU if relu, for ROWS
// rows (in: row stride k_dim; w: k_dim x 64; out: row stride 64)
static inline void block_gemm(const float* in, int64_t k_dim, const float* w, const float* bias,
                              const float* const* add_a, const float* const* add_b, bool relu, float* out) {
  const __m256 zero = _mm256_setzero_ps();
  for (int64_t ct = 0; ct < H; ct += COLS) {
    const __m256 init0 = bias ? _mm256_loadu_ps(bias + ct) : zero, init1 = bias ? _mm256_loadu_ps(bias + ct + 8) : zero;
    __m256 c[ROWS][2];
    #pragma GCC unroll 8
    for (int64_t r = 0; r < ROWS; ++r) { c[r][0] = init0; c[r][1] = init1; }
    for (int64_t k = 0; k < k_dim; ++k) {
      const __m256 w0 = _mm256_loadu_ps(w + k * H + ct), w1 = _mm256_loadu_ps(w + k * H + ct + 8);
      #pragma GCC unroll 8
      for (int64_t r = 0; r < ROWS; ++r) {
        const __m256 v = _mm256_broadcast_ss(in + r * k_dim + k);
        c[r][0] = _mm256_fmadd_ps(v, w0, c[r][0]); c[r][1] = _mm256_fmadd_ps(v, w1, c[r][1]);
      }
    }
    #pragma GCC unroll 8
    for (int64_t r = 0; r < ROWS; ++r) {
      if (add_a) {
        c[r][0] = _mm256_add_ps(c[r][0], _mm256_loadu_ps(add_a[r] + ct)); c[r][1] = _mm256_add_ps(c[r][1], _mm256_loadu_ps(add_a[r] + ct + 8));
      }
      if (add_b) {
        c[r][0] = _mm256_add_ps(c[r][0], _mm256_loadu_ps(add_b[r] + ct)); c[r][1] = _mm256_add_ps(c[r][1], _mm256_loadu_ps(add_b[r] + ct + 8));
      }
      if (relu) { c[r][0] = _mm256_max_ps(c[r][0], zero); c[r][1] = _mm256_max_ps(c[r][1], zero); }
      _mm256_store_ps(out + r * H + ct, c[r][0]); _mm256_store_ps(out + r * H + ct + 8, c[r][1]);
    }
  }
}

// the last layer's epilogue for row i (its 64 outputs at y): layer norm, residual, store, scatter
static inline void finish_row(const Mlp& m, int64_t i, const float* y) {
  __m256 v[8], s = _mm256_setzero_ps(), sq = _mm256_setzero_ps();
  for (int q = 0; q < 8; ++q) { v[q] = _mm256_load_ps(y + 8 * q); s = _mm256_add_ps(s, v[q]); }
  const __m256 mu = _mm256_set1_ps(sum8(s) / H);
  for (int q = 0; q < 8; ++q) { const __m256 d = _mm256_sub_ps(v[q], mu); sq = _mm256_fmadd_ps(d, d, sq); }
  const __m256 rstd = _mm256_set1_ps(1.f / std::sqrt(sum8(sq) / H + m.eps));
  float* o = m.out + i * H;
  float* dst = m.inc ? m.inc + m.ia[i] * H : nullptr;
  for (int q = 0; q < 8; ++q) {
    __m256 u = _mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(_mm256_sub_ps(v[q], mu), rstd),
                                           _mm256_loadu_ps(m.g + 8 * q)), _mm256_loadu_ps(m.beta + 8 * q));
    if (m.res) u = _mm256_add_ps(_mm256_loadu_ps(m.res + i * H + 8 * q), u);  // read before out's row is written
    _mm256_storeu_ps(o + 8 * q, u);
    if (dst) _mm256_storeu_ps(dst + 8 * q, _mm256_add_ps(_mm256_loadu_ps(dst + 8 * q), u));
  }
}

void run(const Mlp& m) {
  const int64_t last = (int64_t)m.w.size() - 1, k_dim = m.k_dim;
  alignas(32) float tail[BLOCK * H];  // the last block's inputs, zero past its last row
  alignas(32) float buf[2][BLOCK * H];
  for (int64_t b0 = 0; b0 < m.rows; b0 += BLOCK) {
    const int64_t n = std::min(BLOCK, m.rows - b0), groups = (n + ROWS - 1) / ROWS * ROWS;
    const float* in = m.x + b0 * k_dim;
    if (n < groups) {
      std::memcpy(tail, in, n * k_dim * sizeof(float));
      std::memset(tail + n * k_dim, 0, (groups - n) * k_dim * sizeof(float));
      in = tail;
    }
    float* y = buf[0];
    for (int64_t r0 = 0; r0 < groups; r0 += ROWS) {  // the first layer adds its gathered rows (its bias in table_a)
      const float* a[ROWS];
      const float* b[ROWS];
      for (int64_t r = 0; r < ROWS; ++r) {
        const int64_t i = b0 + std::min(r0 + r, n - 1);  // rows past the end repeat the last one, unused
        a[r] = m.ta + m.ia[i] * H;
        b[r] = m.tb ? m.tb + m.ib[i] * H : nullptr;
      }
      block_gemm(in + r0 * k_dim, k_dim, m.w_first, nullptr, a, m.tb ? b : nullptr, true, y + r0 * H);
    }
    for (int64_t l = 0; l <= last; ++l) {
      float* next = y == buf[0] ? buf[1] : buf[0];
      for (int64_t r0 = 0; r0 < groups; r0 += ROWS)
        block_gemm(y + r0 * H, H, m.w[l], m.b[l], nullptr, nullptr, l < last, next + r0 * H);
      y = next;
    }
    for (int64_t r = 0; r < n; ++r) finish_row(m, b0 + r, y + r * H);
  }
}
}  // namespace avx2
#endif

bool has_mlp_rows() {
#if defined(__AVX512F__) || (defined(__AVX2__) && defined(__FMA__))
  return true;
#else
  return false;
#endif
}

// the AVX-512 kernel where the build has it, else the AVX2 one
void mlp_rows(torch::Tensor x, torch::Tensor w_first, torch::Tensor table_a, torch::Tensor index_a,
              torch::Tensor table_b, torch::Tensor index_b, std::vector<torch::Tensor> weights,
              std::vector<torch::Tensor> biases, torch::Tensor ln_weight, torch::Tensor ln_bias, double eps,
              torch::Tensor out, torch::Tensor residual, torch::Tensor incoming) {
  const Mlp m = unpack(x, w_first, table_a, index_a, table_b, index_b, weights, biases, ln_weight, ln_bias, eps,
                       out, residual, incoming);
#if defined(__AVX512F__)
  avx512::run(m);
#elif defined(__AVX2__) && defined(__FMA__)
  avx2::run(m);
#else
  TORCH_CHECK(false, "mlp_rows needs AVX-512 or AVX2 with FMA (this build has neither)");
#endif
}

// the AVX2 kernel on any CPU that has it (AVX-512 ones too), so that tests and benchmarks reach it there
void mlp_rows_avx2(torch::Tensor x, torch::Tensor w_first, torch::Tensor table_a, torch::Tensor index_a,
                   torch::Tensor table_b, torch::Tensor index_b, std::vector<torch::Tensor> weights,
                   std::vector<torch::Tensor> biases, torch::Tensor ln_weight, torch::Tensor ln_bias, double eps,
                   torch::Tensor out, torch::Tensor residual, torch::Tensor incoming) {
  const Mlp m = unpack(x, w_first, table_a, index_a, table_b, index_b, weights, biases, ln_weight, ln_bias, eps,
                       out, residual, incoming);
#if defined(__AVX2__) && defined(__FMA__)
  avx2::run(m);
#else
  TORCH_CHECK(false, "mlp_rows_avx2 needs AVX2 with FMA (this build has none)");
#endif
}

#if defined(__AVX512F__) && defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__)
#include <sys/syscall.h>
#include <unistd.h>
using avx512::ROWS, avx512::block_gemm, avx512::first_epilogue, avx512::finish_row;
constexpr int64_t TILE = 16;  // rows per AMX tile

static bool amx_permitted() {  // Linux hands out the tile registers' state on request, once per process
  static const bool ok = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XTILEDATA */) == 0;
  return ok;
}

bool has_mlp_rows_bf16() { return amx_permitted(); }

static inline uint16_t to_bf16(float f) {  // round to nearest even, as the AVX-512 conversions do
  uint32_t u; std::memcpy(&u, &f, 4);
  return (uint16_t)((u + 0x7fff + ((u >> 16) & 1)) >> 16);
}

// w (64 x 64, float32) as AMX B tiles: for each 32-row K slice and 16-column N slice, 16 rows of
// (k, k + 1) pairs
static void pack_b(const float* w, uint16_t* packed) {
  for (int64_t kb = 0; kb < 2; ++kb)
    for (int64_t nb = 0; nb < 4; ++nb)
      for (int64_t p = 0; p < 16; ++p)
        for (int64_t j = 0; j < 16; ++j)
          for (int64_t t = 0; t < 2; ++t)
            packed[(((kb * 4 + nb) * 16 + p) * 16 + j) * 2 + t] = to_bf16(w[(kb * 32 + 2 * p + t) * H + nb * 16 + j]);
}

// the four C tiles (16 x 64 float32) += a (16 x 64 bf16, row stride 64) @ packed
static inline void tile_dots(const uint16_t* a, const uint16_t* packed) {
  _tile_loadd(4, a, 2 * H);
  _tile_loadd(5, a + 32, 2 * H);
  const uint16_t* b0 = packed;
  const uint16_t* b1 = packed + 4 * 512;
  _tile_loadd(6, b0, 64); _tile_dpbf16ps(0, 4, 6);
  _tile_loadd(7, b0 + 512, 64); _tile_dpbf16ps(1, 4, 7);
  _tile_loadd(6, b0 + 1024, 64); _tile_dpbf16ps(2, 4, 6);
  _tile_loadd(7, b0 + 1536, 64); _tile_dpbf16ps(3, 4, 7);
  _tile_loadd(6, b1, 64); _tile_dpbf16ps(0, 5, 6);
  _tile_loadd(7, b1 + 512, 64); _tile_dpbf16ps(1, 5, 7);
  _tile_loadd(6, b1 + 1024, 64); _tile_dpbf16ps(2, 5, 6);
  _tile_loadd(7, b1 + 1536, 64); _tile_dpbf16ps(3, 5, 7);
}

// c (16 x 64 float32, row stride 64) = (a_hi + a_lo) @ packed: each activation as a bfloat16 and the
// bfloat16 of its remainder (16 of float32's 24 mantissa bits; the weights keep bfloat16's 8). Measured
// over planner-style scoops: cost ranking 0.992 against fp32, 0.989 with a_hi alone (docs/performance.md, docs/findings.md)
static inline void tile_gemm(const uint16_t* a_hi, const uint16_t* a_lo, const uint16_t* packed, float* c) {
  _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
  tile_dots(a_hi, packed);
  tile_dots(a_lo, packed);
  _tile_stored(0, c, 4 * H); _tile_stored(1, c + 16, 4 * H); _tile_stored(2, c + 32, 4 * H); _tile_stored(3, c + 48, 4 * H);
}

// 32 values (v0: the first 16, v1: the next) as bfloat16 in hi and the bfloat16 of their remainders in lo
static inline void store_split(uint16_t* hi, uint16_t* lo, __m512 v0, __m512 v1) {
  const __m512bh h = _mm512_cvtne2ps_pbh(v1, v0);
  _mm512_store_si512((__m512i*)hi, (__m512i)h);
  // the rounded values back in float32: a bfloat16 is the top half of a float32's bits
  const __m512i bits = (__m512i)h;
  const __m512 h0 = _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm512_castsi512_si256(bits)), 16));
  const __m512 h1 = _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm512_extracti64x4_epi64(bits, 1)), 16));
  _mm512_store_si512((__m512i*)lo, (__m512i)_mm512_cvtne2ps_pbh(_mm512_sub_ps(v1, h1), _mm512_sub_ps(v0, h0)));
}

struct TileConfig { uint8_t palette, start_row, reserved[14]; uint16_t colsb[16]; uint8_t rows[16]; };

void mlp_rows_bf16(torch::Tensor x, torch::Tensor w_first, torch::Tensor table_a, torch::Tensor index_a,
                   torch::Tensor table_b, torch::Tensor index_b, std::vector<torch::Tensor> weights,
                   std::vector<torch::Tensor> biases, torch::Tensor ln_weight, torch::Tensor ln_bias, double eps,
                   torch::Tensor out, torch::Tensor residual, torch::Tensor incoming) {
  TORCH_CHECK(amx_permitted(), "mlp_rows_bf16: Linux did not grant this process AMX");
  const Mlp m = unpack(x, w_first, table_a, index_a, table_b, index_b, weights, biases, ln_weight, ln_bias, eps,
                       out, residual, incoming);
  const int64_t last = (int64_t)m.w.size() - 1, k_dim = m.k_dim;
  std::vector<uint16_t> packed((m.w.size() + 1) * 2 * 4 * 512);  // every layer's B tiles
  if (k_dim == H) pack_b(m.w_first, packed.data());
  for (size_t l = 0; l < m.w.size(); ++l) pack_b(m.w[l], packed.data() + (l + 1) * 4096);
  TileConfig cfg = {};
  cfg.palette = 1;
  for (int t = 0; t < 8; ++t) { cfg.rows[t] = TILE; cfg.colsb[t] = 64; }
  _tile_loadconfig(&cfg);
  alignas(64) uint16_t a[TILE * H], a_lo[TILE * H];
  alignas(64) float c[TILE * H];
  alignas(64) float in[TILE * H];
  __m512 y[4], acc[ROWS][4];
  for (int64_t b0 = 0; b0 < m.rows; b0 += TILE) {
    const int64_t n = std::min(TILE, m.rows - b0);
    if (k_dim < H) {  // an encoder's few input features: float32 FMA, cheap, and the inputs keep their precision
      std::memcpy(in, m.x + b0 * k_dim, n * k_dim * sizeof(float));
      std::memset(in + n * k_dim, 0, (TILE - n) * k_dim * sizeof(float));
      for (int64_t r0 = 0; r0 < TILE; r0 += ROWS) {
        for (int64_t r = 0; r < ROWS; ++r) for (int q = 0; q < 4; ++q) acc[r][q] = _mm512_setzero_ps();
        block_gemm(in + r0 * k_dim, k_dim, m.w_first, acc);
        for (int64_t r = 0; r < ROWS; ++r) for (int q = 0; q < 4; ++q) _mm512_store_ps(c + (r0 + r) * H + 16 * q, acc[r][q]);
      }
    } else {
      for (int64_t r = 0; r < TILE; ++r) {  // the rows as bf16, zero past the last row
        for (int q = 0; q < 4; ++q) y[q] = r < n ? _mm512_loadu_ps(m.x + (b0 + r) * H + 16 * q) : _mm512_setzero_ps();
        store_split(a + r * H, a_lo + r * H, y[0], y[1]); store_split(a + r * H + 32, a_lo + r * H + 32, y[2], y[3]);
      }
      tile_gemm(a, a_lo, packed.data(), c);
    }
    for (int64_t r = 0; r < TILE; ++r) {
      const int64_t i = b0 + std::min(r, n - 1);  // rows past the end repeat the last one, unused
      for (int q = 0; q < 4; ++q) y[q] = first_epilogue(m, i, q, _mm512_load_ps(c + r * H + 16 * q));
      store_split(a + r * H, a_lo + r * H, y[0], y[1]); store_split(a + r * H + 32, a_lo + r * H + 32, y[2], y[3]);
    }
    for (int64_t l = 0; l <= last; ++l) {
      tile_gemm(a, a_lo, packed.data() + (l + 1) * 4096, c);
      for (int64_t r = 0; r < (l < last ? TILE : n); ++r) {
        for (int q = 0; q < 4; ++q) y[q] = _mm512_add_ps(_mm512_load_ps(c + r * H + 16 * q), _mm512_loadu_ps(m.b[l] + 16 * q));
        if (l == last) { finish_row(m, b0 + r, y); continue; }
        const __m512 zero = _mm512_setzero_ps();
        store_split(a + r * H, a_lo + r * H, _mm512_max_ps(y[0], zero), _mm512_max_ps(y[1], zero));
        store_split(a + r * H + 32, a_lo + r * H + 32, _mm512_max_ps(y[2], zero), _mm512_max_ps(y[3], zero));
      }
    }
  }
  _tile_release();
}
#else
bool has_mlp_rows_bf16() { return false; }
void mlp_rows_bf16(torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor,
                   std::vector<torch::Tensor>, std::vector<torch::Tensor>, torch::Tensor, torch::Tensor, double,
                   torch::Tensor, torch::Tensor, torch::Tensor) {
  TORCH_CHECK(false, "mlp_rows_bf16 needs AMX (this CPU or build has none)");
}
#endif

// Each point's neighbourhood moments for lgbnd.model.features.estimate_normals, as its torch code computes
// them (float32, index_add_'s order, no fused multiply-adds; measured bit-identical): count = 1 + the
// number of its neighbours, centroid = (point + sum of neighbours) / count, rel_self = point -
// centroid, cov = (rel_self rel_self^T + sum of (neighbour - centroid)(neighbour - centroid)^T) / count
// as (xx, xy, xz, yy, yz, zz). Returns {count (n,), rel_self (n, 3), cov (n, 6)}.
__attribute__((optimize("fp-contract=off")))
std::vector<torch::Tensor> neighbourhood_moments(torch::Tensor pos, torch::Tensor senders, torch::Tensor receivers) {
  check(pos, torch::kFloat, 2); check(senders, torch::kLong, 1); check(receivers, torch::kLong, 1);
  TORCH_CHECK(pos.size(1) == 3 && senders.size(0) == receivers.size(0), "neighbourhood_moments: shapes differ");
  const int64_t n = pos.size(0), e = senders.size(0);
  const float* p = pos.data_ptr<float>();
  const int64_t* snd = senders.data_ptr<int64_t>();
  const int64_t* rcv = receivers.data_ptr<int64_t>();
  for (int64_t j = 0; j < e; ++j)
    TORCH_CHECK(snd[j] >= 0 && snd[j] < n && rcv[j] >= 0 && rcv[j] < n, "neighbourhood_moments: id out of range");
  torch::Tensor count = torch::ones({n}, torch::kFloat), rel_self = torch::empty({n, 3}, torch::kFloat);
  torch::Tensor cov = torch::empty({n, 6}, torch::kFloat);
  float* cnt = count.data_ptr<float>();
  float* rs = rel_self.data_ptr<float>();
  float* cv = cov.data_ptr<float>();
  std::vector<float> centroid(p, p + 3 * n);
  for (int64_t j = 0; j < e; ++j) {
    cnt[rcv[j]] += 1.f;
    for (int a = 0; a < 3; ++a) centroid[3 * rcv[j] + a] += p[3 * snd[j] + a];
  }
  static const int row[6] = {0, 0, 0, 1, 1, 2}, col[6] = {0, 1, 2, 1, 2, 2};
  for (int64_t i = 0; i < n; ++i) {
    for (int a = 0; a < 3; ++a) { centroid[3 * i + a] /= cnt[i]; rs[3 * i + a] = p[3 * i + a] - centroid[3 * i + a]; }
    for (int q = 0; q < 6; ++q) cv[6 * i + q] = rs[3 * i + row[q]] * rs[3 * i + col[q]];
  }
  for (int64_t j = 0; j < e; ++j) {
    float d[3];
    for (int a = 0; a < 3; ++a) d[a] = p[3 * snd[j] + a] - centroid[3 * rcv[j] + a];
    for (int q = 0; q < 6; ++q) cv[6 * rcv[j] + q] += d[row[q]] * d[col[q]];
  }
  for (int64_t i = 0; i < n; ++i)
    for (int q = 0; q < 6; ++q) cv[6 * i + q] /= cnt[i];
  return {count, rel_self, cov};
}

// lgbnd.model.features._smallest_eigenvectors' closed form, row by row in float64 with the torch code's
// operations in its order (no fused multiply-adds; acos and cos are the C library's): for each
// symmetric 3 x 3 matrix given as (xx, xy, xz, yy, yz, zz), the unit eigenvector of its smallest
// eigenvalue and whether that eigenvalue is well separated (gap above gap_ratio x the largest).
// Returns {vectors (n, 3), well_posed (n,)}.
__attribute__((optimize("fp-contract=off")))
static void null_vector(const double* a, double lam, double* v) {
  const double a00 = a[0], a01 = a[1], a02 = a[2], a11 = a[3], a12 = a[4], a22 = a[5];
  const double r00 = a00 - lam, r11 = a11 - lam, r22 = a22 - lam;
  const double c[3][3] = {
      {a01 * a12 - a02 * r11, a02 * a01 - r00 * a12, r00 * r11 - a01 * a01},  // row 0 x row 1
      {a01 * r22 - a02 * a12, a02 * a02 - r00 * r22, r00 * a12 - a01 * a02},  // row 0 x row 2
      {r11 * r22 - a12 * a12, a12 * a02 - a01 * r22, a01 * a12 - r11 * a02}};  // row 1 x row 2
  int best = 0;
  double best_sq = c[0][0] * c[0][0] + c[0][1] * c[0][1] + c[0][2] * c[0][2];
  for (int t = 1; t < 3; ++t) {
    const double sq = c[t][0] * c[t][0] + c[t][1] * c[t][1] + c[t][2] * c[t][2];
    if (sq > best_sq) { best = t; best_sq = sq; }
  }
  const double norm = std::max(std::sqrt(c[best][0] * c[best][0] + c[best][1] * c[best][1] + c[best][2] * c[best][2]),
                               std::numeric_limits<double>::min());
  for (int i = 0; i < 3; ++i) v[i] = c[best][i] / norm;
}

__attribute__((optimize("fp-contract=off")))
std::vector<torch::Tensor> smallest_eigenvectors(torch::Tensor upper, double gap_ratio) {
  check(upper, torch::kDouble, 2);
  TORCH_CHECK(upper.size(1) == 6, "smallest_eigenvectors: rows of 6 entries expected");
  const int64_t n = upper.size(0);
  const double* u = upper.data_ptr<double>();
  torch::Tensor vectors = torch::empty({n, 3}, torch::kDouble), well_posed = torch::empty({n}, torch::kBool);
  double* out = vectors.data_ptr<double>();
  bool* ok = well_posed.data_ptr<bool>();
  const double third = 2 * M_PI / 3;
  for (int64_t i = 0; i < n; ++i) {
    const double* a = u + 6 * i;
    const double a00 = a[0], a01 = a[1], a02 = a[2], a11 = a[3], a12 = a[4], a22 = a[5];
    const double q = (a00 + a11 + a22) / 3;
    const double d00 = a00 - q, d11 = a11 - q, d22 = a22 - q;
    const double p = std::sqrt((d00 * d00 + d11 * d11 + d22 * d22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6);
    const double inv_p = 1 / (p > 0 ? p : 1.0);
    const double b00 = d00 * inv_p, b11 = d11 * inv_p, b22 = d22 * inv_p, b01 = a01 * inv_p, b02 = a02 * inv_p,
                 b12 = a12 * inv_p;
    const double det_b = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02);
    const double phi = std::acos(std::min(1.0, std::max(-1.0, det_b / 2))) / 3;
    const double largest = q + 2 * p * std::cos(phi);
    const double smallest = q + 2 * p * std::cos(phi + third);
    const double middle = 3 * q - largest - smallest;
    ok[i] = middle - smallest > gap_ratio * largest;
    double v[3];
    null_vector(a, smallest, v);
    const double rayleigh = a00 * v[0] * v[0] + a11 * v[1] * v[1] + a22 * v[2] * v[2] +
                            2 * (a01 * v[0] * v[1] + a02 * v[0] * v[2] + a12 * v[1] * v[2]);
    null_vector(a, rayleigh, out + 3 * i);
  }
  return {vectors, well_posed};
}

// The step's two neighbour graphs on packed, shifted float64 points whose first n_terrain rows are
// terrain and the rest tool (lgbnd.model.graph.knn_graph_and_neighbours' CPU contract): a uniform grid of
// cells as wide as the larger radius, each query scanning its 27 cells and keeping its nearest in a
// sorted array (ties by index). Returns {graph senders, graph receivers, neighbour senders,
// neighbour receivers}, each graph in receiver order and each receiver's edges in distance order;
// an empty list when the grid would have more than max_cells cells (the caller then uses KD-trees).
struct Nearest {  // the (up to) k nearest candidates seen so far, ascending by (distance^2, index)
  int64_t k, n = 0;
  double d2[16]; int64_t id[16];
  explicit Nearest(int64_t k_) : k(k_) {}
  void offer(double d, int64_t j) {
    if (n == k && (d > d2[n - 1] || (d == d2[n - 1] && j > id[n - 1]))) return;
    int64_t at = n < k ? n++ : n - 1;
    while (at > 0 && (d2[at - 1] > d || (d2[at - 1] == d && id[at - 1] > j))) { d2[at] = d2[at - 1]; id[at] = id[at - 1]; --at; }
    d2[at] = d; id[at] = j;
  }
};

std::vector<torch::Tensor> knn_step_graphs(torch::Tensor points, int64_t n_terrain, double radius, int64_t k,
                                           double neighbour_radius, int64_t neighbour_k, int64_t max_cells) {
  check(points, torch::kDouble, 2);
  TORCH_CHECK(points.size(1) == 3 && n_terrain >= 0 && n_terrain <= points.size(0) && k >= 1 && k <= 16 &&
              neighbour_k >= 1 && neighbour_k <= 16 && radius > 0 && neighbour_radius > 0, "knn_step_graphs: bad arguments");
  const int64_t n = points.size(0);
  const double* p = points.data_ptr<double>();
  const double wide = std::max(radius, neighbour_radius), bound = 1 + 1e-12;
  // the comparisons lgbnd.model.graph makes on cKDTree's distances: d < r * (1 + 1e-12)
  const double r_graph = radius * bound, r_normal = neighbour_radius * bound, r_wide = wide * bound;
  double lo[3] = {0, 0, 0}, hi[3] = {0, 0, 0};
  for (int64_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) {
      const double v = p[i * 3 + a];
      if (i == 0 || v < lo[a]) lo[a] = v;
      if (i == 0 || v > hi[a]) hi[a] = v;
    }
  int64_t dims[3];
  double cells = 1;
  for (int a = 0; a < 3; ++a) { dims[a] = (int64_t)std::floor((hi[a] - lo[a]) / wide) + 1; cells *= (double)dims[a]; }
  if (n == 0 || cells > (double)max_cells) return {};
  const int64_t n_cells = dims[0] * dims[1] * dims[2];
  std::vector<int64_t> cell_of(n);
  std::vector<int64_t> coord(3 * n);
  for (int64_t i = 0; i < n; ++i) {
    for (int a = 0; a < 3; ++a)
      coord[3 * i + a] = std::min<int64_t>(dims[a] - 1, (int64_t)std::floor((p[i * 3 + a] - lo[a]) / wide));
    cell_of[i] = (coord[3 * i] * dims[1] + coord[3 * i + 1]) * dims[2] + coord[3 * i + 2];
  }
  // counting sort of each kind's points by cell: start[kind][c] .. start[kind][c + 1] in order[kind]
  std::vector<int64_t> start[2], order[2];
  for (int kind = 0; kind < 2; ++kind) {
    const int64_t b = kind ? n_terrain : 0, e = kind ? n : n_terrain;
    start[kind].assign(n_cells + 1, 0);
    for (int64_t i = b; i < e; ++i) ++start[kind][cell_of[i] + 1];
    for (int64_t c = 0; c < n_cells; ++c) start[kind][c + 1] += start[kind][c];
    order[kind].resize(e - b);
    std::vector<int64_t> fill(start[kind].begin(), start[kind].end() - 1);
    for (int64_t i = b; i < e; ++i) order[kind][fill[cell_of[i]]++] = i;
  }
  auto scan = [&](int64_t i, int kind, double reach, Nearest& best) {
    const double x = p[i * 3], y = p[i * 3 + 1], z = p[i * 3 + 2];
    const double reach2 = reach * reach * 1.0000001;  // a coarse prefilter; the exact test is on the distance
    for (int64_t cx = std::max<int64_t>(0, coord[3 * i] - 1); cx <= std::min(dims[0] - 1, coord[3 * i] + 1); ++cx)
      for (int64_t cy = std::max<int64_t>(0, coord[3 * i + 1] - 1); cy <= std::min(dims[1] - 1, coord[3 * i + 1] + 1); ++cy)
        for (int64_t cz = std::max<int64_t>(0, coord[3 * i + 2] - 1); cz <= std::min(dims[2] - 1, coord[3 * i + 2] + 1); ++cz) {
          const int64_t c = (cx * dims[1] + cy) * dims[2] + cz;
          for (int64_t t = start[kind][c]; t < start[kind][c + 1]; ++t) {
            const int64_t j = order[kind][t];
            if (j == i) continue;
            const double dx = p[j * 3] - x, dy = p[j * 3 + 1] - y, dz = p[j * 3 + 2] - z;
            const double d2 = dx * dx + dy * dy + dz * dz;
            if (d2 <= reach2 && std::sqrt(d2) < reach) best.offer(d2, j);
          }
        }
  };
  std::vector<int64_t> g_send, g_recv, n_send, n_recv;
  g_send.reserve(n * k); g_recv.reserve(n * k); n_send.reserve(n_terrain * neighbour_k); n_recv.reserve(n_terrain * neighbour_k);
  const int64_t wide_k = std::max(k, neighbour_k);
  for (int64_t i = 0; i < n_terrain; ++i) {
    Nearest terrain(wide_k), tool(k);
    scan(i, 0, r_wide, terrain);
    scan(i, 1, r_graph, tool);
    int64_t used = 0;
    for (int64_t t = 0; t < terrain.n && used < neighbour_k; ++t)
      if (std::sqrt(terrain.d2[t]) < r_normal) { n_send.push_back(terrain.id[t]); n_recv.push_back(i); ++used; }
    // the k nearest of the terrain's (within radius) and the tool's, terrain first on equal distances
    int64_t a = 0, b = 0, taken = 0, a_n = 0;
    while (a_n < terrain.n && a_n < k && std::sqrt(terrain.d2[a_n]) < r_graph) ++a_n;
    while (taken < k && (a < a_n || b < tool.n)) {
      const bool from_terrain = b >= tool.n || (a < a_n && terrain.d2[a] <= tool.d2[b]);
      g_send.push_back(from_terrain ? terrain.id[a++] : tool.id[b++]); g_recv.push_back(i); ++taken;
    }
  }
  for (int64_t i = n_terrain; i < n; ++i) {  // tool receivers hear terrain only
    Nearest terrain(k);
    scan(i, 0, r_graph, terrain);
    for (int64_t t = 0; t < terrain.n; ++t) { g_send.push_back(terrain.id[t]); g_recv.push_back(i); }
  }
  auto tensor = [](const std::vector<int64_t>& v) {
    torch::Tensor t = torch::empty({(int64_t)v.size()}, torch::kLong);
    std::memcpy(t.data_ptr<int64_t>(), v.data(), v.size() * sizeof(int64_t));
    return t;
  };
  return {tensor(g_send), tensor(g_recv), tensor(n_send), tensor(n_recv)};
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


def cpu_kernels():
    """The compiled module (``mlp_rows``, ``mlp_rows_avx2``, ``mlp_rows_bf16``, ``knn_step_graphs``,
    ``neighbourhood_moments``, ``smallest_eigenvectors``, the two round loops),
    or None when it is switched off or cannot be built here; built once per process (the first call compiles or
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
        log.info("compiled CPU kernels off (no %s): the eager GNN and KD-trees run", ", ".join(missing) or "Linux")
        return None
    try:
        from torch.utils.cpp_extension import load_inline

        return load_inline(
            f"lgbnd_fused_{_cpu_kind()}", cpp_sources=_SOURCE,
            functions=["gather_add_relu", "layer_norm_residual_scatter", "has_mlp_rows", "mlp_rows", "mlp_rows_avx2",
                       "has_mlp_rows_bf16", "mlp_rows_bf16", "knn_step_graphs", "neighbourhood_moments", "smallest_eigenvectors"],
            extra_cflags=["-O3", "-march=native", "-fopenmp-simd"], verbose=False)
    except Exception as e:  # a failed build leaves the eager round: same results, slower
        log.warning("compiled CPU kernels could not be built (%s): the eager GNN and KD-trees run", e)
        return None


_BF16 = contextvars.ContextVar("lgbnd_bf16_matmuls", default=False)


@contextlib.contextmanager
def bf16_matmuls():
    """Within it (this thread / task), ``mlp_kernel`` is the AMX one: the fused MLPs' GEMMs take
    bfloat16 inputs (float32 sums; gathers, biases, layer norms, residuals and scatters stay float32)."""
    token = _BF16.set(True)
    try:
        yield
    finally:
        _BF16.reset(token)


def mlp_kernel(kernels):
    """``kernels.mlp_rows``, or ``mlp_rows_bf16`` inside ``bf16_matmuls``."""
    return kernels.mlp_rows_bf16 if _BF16.get() else kernels.mlp_rows


def kernels_for(x: torch.Tensor):
    """The compiled module when its GNN kernels may run on ``x`` (float32 CPU inference outside autocast), else None."""
    if x.device.type != "cpu" or x.dtype != torch.float32 or torch.is_grad_enabled() or torch.is_autocast_enabled("cpu"):
        return None
    return cpu_kernels()
