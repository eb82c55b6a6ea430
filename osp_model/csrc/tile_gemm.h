// Row tiles and the small matrix products of the CPU inference kernels (`decoder_block.cpp`,
// `position_encoder.cpp`), float32. The products use a register-blocked AVX-512 kernel where
// the compiler targets AVX-512 (-march=native), else plain loops the compiler vectorises.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

#ifdef __AVX512F__
#include <immintrin.h>
#endif

namespace osp_tiles {

// Rows per tile: 36 x 128 floats of hidden units is 18 KB, and 36 rows are six register
// blocks of six (a remainder runs one row at a time, at a quarter of the speed).
constexpr int64_t kTile = 36;

// Rows [0, Q) in tiles of kTile rows, split between the threads: body(buffers, first row,
// rows) per tile, with `buffers` from one make_buffers() per thread.
template <typename MakeBuffers, typename Body>
void parallel_tiles(int64_t Q, const MakeBuffers& make_buffers, const Body& body) {
  at::parallel_for(0, (Q + kTile - 1) / kTile, 1, [&](int64_t t0, int64_t t1) {
    auto buffers = make_buffers();
    for (int64_t t = t0; t < t1; ++t) body(buffers, t * kTile, std::min<int64_t>(kTile, Q - t * kTile));
  });
}

// C[r, :] = A[r, :] @ BT (+ bias) (+ add[r, :]), optionally relu'd, for `rows` rows;
// BT is (K, N) of a row-major matrix with rows ldb apart (the weight transposed, or a band of
// its columns), N a multiple of 16 on the AVX-512 path.
template <int N, int RB>
inline void gemm_block(const float* A, int64_t lda, int64_t K, const float* BT, const float* bias,
                       const float* add, int64_t ldadd, bool relu, float* C, int64_t ldc, int64_t ldb = N) {
#ifdef __AVX512F__
  constexpr int NV = N / 16;
  __m512 acc[RB][NV];
  for (int r = 0; r < RB; ++r) {
    for (int j = 0; j < NV; ++j) {
      __m512 v = _mm512_loadu_ps(bias + 16 * j);
      if (add != nullptr) v = _mm512_add_ps(v, _mm512_loadu_ps(add + r * ldadd + 16 * j));
      acc[r][j] = v;
    }
  }
  for (int64_t k = 0; k < K; ++k) {
    __m512 b[NV];
    for (int j = 0; j < NV; ++j) b[j] = _mm512_loadu_ps(BT + k * ldb + 16 * j);
    for (int r = 0; r < RB; ++r) {
      const __m512 a = _mm512_set1_ps(A[r * lda + k]);
      for (int j = 0; j < NV; ++j) acc[r][j] = _mm512_fmadd_ps(a, b[j], acc[r][j]);
    }
  }
  const __m512 zero = _mm512_setzero_ps();
  for (int r = 0; r < RB; ++r) {
    for (int j = 0; j < NV; ++j) {
      // max(0, x) gives x where x is NaN (vmaxps returns its second operand): as torch's relu
      const __m512 v = relu ? _mm512_max_ps(zero, acc[r][j]) : acc[r][j];
      _mm512_storeu_ps(C + r * ldc + 16 * j, v);
    }
  }
#else
  for (int r = 0; r < RB; ++r) {
    float* c = C + r * ldc;
    for (int64_t n = 0; n < N; ++n) c[n] = bias[n] + (add != nullptr ? add[r * ldadd + n] : 0.f);
    for (int64_t k = 0; k < K; ++k) {
      const float a = A[r * lda + k];
      const float* b = BT + k * ldb;
#pragma omp simd
      for (int64_t n = 0; n < N; ++n) c[n] += a * b[n];
    }
    if (relu) {
      for (int64_t n = 0; n < N; ++n) c[n] = c[n] < 0.f ? 0.f : c[n];  // NaN stays NaN, as torch's relu
    }
  }
#endif
}

// All `rows` rows in blocks of RB (accumulators in registers: RB x N / 16 of them), the
// remainder one row at a time.
template <int N, int RB>
void gemm_rows(const float* A, int64_t lda, int64_t rows, int64_t K, const float* BT, const float* bias,
               const float* add, int64_t ldadd, bool relu, float* C, int64_t ldc, int64_t ldb = N) {
  int64_t r = 0;
  for (; r + RB <= rows; r += RB) {
    gemm_block<N, RB>(A + r * lda, lda, K, BT, bias, add ? add + r * ldadd : nullptr, ldadd, relu, C + r * ldc, ldc, ldb);
  }
  for (; r < rows; ++r) {
    gemm_block<N, 1>(A + r * lda, lda, K, BT, bias, add ? add + r * ldadd : nullptr, ldadd, relu, C + r * ldc, ldc, ldb);
  }
}

// torch's layer_norm of each row (biased variance, eps inside the square root).
inline void layer_norm_rows(const float* x, int64_t rows, int64_t E, const float* w, const float* b, double eps,
                            float* out, int64_t ldo) {
  for (int64_t r = 0; r < rows; ++r) {
    const float* xr = x + r * E;
    // simd reductions: 16 partial sums instead of one chain of E dependent adds
    float mean = 0.f;
#pragma omp simd reduction(+ : mean)
    for (int64_t e = 0; e < E; ++e) mean += xr[e];
    mean /= static_cast<float>(E);
    float var = 0.f;
#pragma omp simd reduction(+ : var)
    for (int64_t e = 0; e < E; ++e) var += (xr[e] - mean) * (xr[e] - mean);
    var /= static_cast<float>(E);
    const float rstd = 1.f / std::sqrt(var + static_cast<float>(eps));
    float* o = out + r * ldo;
#pragma omp simd
    for (int64_t e = 0; e < E; ++e) o[e] = (xr[e] - mean) * rstd * w[e] + b[e];
  }
}

inline void relu_rows(float* x, int64_t n) {
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) x[i] = x[i] < 0.f ? 0.f : x[i];  // NaN stays NaN, as torch's relu
}

inline void check_matrix(const at::Tensor& t, int64_t rows, int64_t cols, const char* name) {
  TORCH_CHECK(t.dim() == 2 && t.size(0) == rows && t.size(1) == cols, name, " must be (", rows, ", ", cols, ")");
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32");
}

inline void check_vector(const at::Tensor& t, int64_t n, const char* name) {
  TORCH_CHECK(t.dim() == 1 && t.size(0) == n && t.scalar_type() == at::kFloat, name, " must be a float32 (", n,
              ",) tensor");
}

}  // namespace osp_tiles
