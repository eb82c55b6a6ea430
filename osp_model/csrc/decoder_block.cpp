// The decoder layer's work after the attention, fused for inference on CPU (float32), and the
// position encoder's MLP (`mlp2`):
//
//   a = mean @ Wo^T + bo + query        (output projection and residual)
//   x = LayerNorm1(a)
//   y = x + relu(x @ W1^T + b1) @ W2^T + b2
//   out = LayerNorm2(y)
//
// Rows run in tiles that stay in the L1 cache, so the activations never make the round trips
// to memory that seven separate torch ops make (and no bias is broadcast into a fresh tensor
// first). The matrix products use a register-blocked AVX-512 kernel where the compiler targets
// AVX-512 (-march=native), else plain loops the compiler vectorises.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <vector>

#ifdef __AVX512F__
#include <immintrin.h>
#endif

namespace {

constexpr int64_t kTile = 32;  // rows per tile: 32 x 128 floats of hidden units is 16 KB

// C[r, :] = A[r, :] @ BT (+ bias) (+ add[r, :]), optionally relu'd, for `rows` rows;
// BT is (K, N) row-major (the weight transposed), N a multiple of 16 on the AVX-512 path.
template <int N, int RB>
inline void gemm_block(const float* A, int64_t lda, int64_t K, const float* BT, const float* bias,
                       const float* add, int64_t ldadd, bool relu, float* C, int64_t ldc) {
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
    for (int j = 0; j < NV; ++j) b[j] = _mm512_loadu_ps(BT + k * N + 16 * j);
    for (int r = 0; r < RB; ++r) {
      const __m512 a = _mm512_set1_ps(A[r * lda + k]);
      for (int j = 0; j < NV; ++j) acc[r][j] = _mm512_fmadd_ps(a, b[j], acc[r][j]);
    }
  }
  const __m512 zero = _mm512_setzero_ps();
  for (int r = 0; r < RB; ++r) {
    for (int j = 0; j < NV; ++j) {
      const __m512 v = relu ? _mm512_max_ps(acc[r][j], zero) : acc[r][j];
      _mm512_storeu_ps(C + r * ldc + 16 * j, v);
    }
  }
#else
  for (int r = 0; r < RB; ++r) {
    float* c = C + r * ldc;
    for (int64_t n = 0; n < N; ++n) c[n] = bias[n] + (add != nullptr ? add[r * ldadd + n] : 0.f);
    for (int64_t k = 0; k < K; ++k) {
      const float a = A[r * lda + k];
      const float* b = BT + k * N;
#pragma omp simd
      for (int64_t n = 0; n < N; ++n) c[n] += a * b[n];
    }
    if (relu) {
      for (int64_t n = 0; n < N; ++n) c[n] = c[n] > 0.f ? c[n] : 0.f;
    }
  }
#endif
}

// All `rows` rows in blocks of RB (accumulators in registers: RB x N / 16 of them), the
// remainder one row at a time.
template <int N, int RB>
void gemm_rows(const float* A, int64_t lda, int64_t rows, int64_t K, const float* BT, const float* bias,
               const float* add, int64_t ldadd, bool relu, float* C, int64_t ldc) {
  int64_t r = 0;
  for (; r + RB <= rows; r += RB) {
    gemm_block<N, RB>(A + r * lda, lda, K, BT, bias, add ? add + r * ldadd : nullptr, ldadd, relu, C + r * ldc, ldc);
  }
  for (; r < rows; ++r) {
    gemm_block<N, 1>(A + r * lda, lda, K, BT, bias, add ? add + r * ldadd : nullptr, ldadd, relu, C + r * ldc, ldc);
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

at::Tensor transposed(const at::Tensor& w) { return w.t().contiguous(); }

template <int E, int F>
void block_kernel(const float* mean, const float* query, const float* woT, const float* bo, const float* g1,
                  const float* be1, double eps1, const float* w1T, const float* b1, const float* w2T,
                  const float* b2, const float* g2, const float* be2, double eps2, int64_t Q, float* out) {
  at::parallel_for(0, (Q + kTile - 1) / kTile, 1, [&](int64_t t0, int64_t t1) {
    std::vector<float> a(kTile * E), x(kTile * E), h(kTile * F), y(kTile * E);
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t r0 = t * kTile, rows = std::min<int64_t>(kTile, Q - r0);
      gemm_rows<E, 6>(mean + r0 * E, E, rows, E, woT, bo, query + r0 * E, E, false, a.data(), E);
      layer_norm_rows(a.data(), rows, E, g1, be1, eps1, x.data(), E);
      gemm_rows<F, 2>(x.data(), E, rows, E, w1T, b1, nullptr, 0, true, h.data(), F);
      gemm_rows<E, 6>(h.data(), F, rows, F, w2T, b2, x.data(), E, false, y.data(), E);
      layer_norm_rows(y.data(), rows, E, g2, be2, eps2, out + r0 * E, E);
    }
  });
}

void check_matrix(const at::Tensor& t, int64_t rows, int64_t cols, const char* name) {
  TORCH_CHECK(t.dim() == 2 && t.size(0) == rows && t.size(1) == cols, name, " must be (", rows, ", ", cols, ")");
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32");
}

void check_vector(const at::Tensor& t, int64_t n, const char* name) {
  TORCH_CHECK(t.dim() == 1 && t.size(0) == n && t.scalar_type() == at::kFloat, name, " must be a float32 (", n,
              ",) tensor");
}

at::Tensor decoder_block(const at::Tensor& mean_in, const at::Tensor& query_in, const at::Tensor& wo,
                         const at::Tensor& bo, const at::Tensor& g1, const at::Tensor& be1, double eps1,
                         const at::Tensor& w1, const at::Tensor& b1, const at::Tensor& w2, const at::Tensor& b2,
                         const at::Tensor& g2, const at::Tensor& be2, double eps2) {
  TORCH_CHECK(mean_in.dim() == 2 && query_in.sizes() == mean_in.sizes(), "mean and query must be (Q, E) alike");
  const int64_t Q = mean_in.size(0), E = mean_in.size(1), F = w1.size(0);
  check_matrix(mean_in, Q, E, "mean");
  check_matrix(query_in, Q, E, "query");
  check_matrix(wo, E, E, "output_proj.weight");
  check_matrix(w1, F, E, "ffn[0].weight");
  check_matrix(w2, E, F, "ffn[3].weight");
  check_vector(bo, E, "output_proj.bias");
  check_vector(b1, F, "ffn[0].bias");
  check_vector(b2, E, "ffn[3].bias");
  for (const auto* v : {&g1, &be1, &g2, &be2}) check_vector(*v, E, "a LayerNorm's weight or bias");
  const at::Tensor mean = mean_in.contiguous(), query = query_in.contiguous();
  const at::Tensor woT = transposed(wo), w1T = transposed(w1), w2T = transposed(w2);
  const at::Tensor c_bo = bo.contiguous(), c_b1 = b1.contiguous(), c_b2 = b2.contiguous();
  const at::Tensor c_g1 = g1.contiguous(), c_be1 = be1.contiguous(), c_g2 = g2.contiguous(), c_be2 = be2.contiguous();
  at::Tensor out = at::empty({Q, E}, mean.options());
  if (Q == 0) return out;
  auto run = [&](auto kernel) {
    kernel(mean.data_ptr<float>(), query.data_ptr<float>(), woT.data_ptr<float>(), c_bo.data_ptr<float>(),
           c_g1.data_ptr<float>(), c_be1.data_ptr<float>(), eps1, w1T.data_ptr<float>(), c_b1.data_ptr<float>(),
           w2T.data_ptr<float>(), c_b2.data_ptr<float>(), c_g2.data_ptr<float>(), c_be2.data_ptr<float>(), eps2, Q,
           out.data_ptr<float>());
  };
  // The tiny preset's widths (and the tests' half-size ones); the Python side runs torch's
  // ops for the others (`fused_attention.decoder_block_supported`).
  if (E == 64 && F == 128) {
    run(block_kernel<64, 128>);
  } else if (E == 32 && F == 64) {
    run(block_kernel<32, 64>);
  } else {
    TORCH_CHECK(false, "decoder_block has no kernel for embed_dim ", E, " and ffn_dim ", F);
  }
  return out;
}

// A two-layer MLP, relu(x @ W1^T + b1) @ W2^T + b2, in tiles (the position encoder's: the
// sine features of a point to its query embedding).
template <int H, int N>
void mlp2_kernel(const float* x, int64_t K, const float* w1T, const float* b1, const float* w2T, const float* b2,
                 int64_t Q, float* out) {
  at::parallel_for(0, (Q + kTile - 1) / kTile, 1, [&](int64_t t0, int64_t t1) {
    std::vector<float> h(kTile * H);
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t r0 = t * kTile, rows = std::min<int64_t>(kTile, Q - r0);
      gemm_rows<H, 6>(x + r0 * K, K, rows, K, w1T, b1, nullptr, 0, true, h.data(), H);
      gemm_rows<N, 6>(h.data(), H, rows, H, w2T, b2, nullptr, 0, false, out + r0 * N, N);
    }
  });
}

at::Tensor mlp2(const at::Tensor& x_in, const at::Tensor& w1, const at::Tensor& b1, const at::Tensor& w2,
                const at::Tensor& b2) {
  TORCH_CHECK(x_in.dim() == 2 && x_in.scalar_type() == at::kFloat, "x must be a float32 (Q, K) tensor");
  const int64_t Q = x_in.size(0), K = x_in.size(1), H = w1.size(0), N = w2.size(0);
  check_matrix(w1, H, K, "the first layer's weight");
  check_matrix(w2, N, H, "the second layer's weight");
  check_vector(b1, H, "the first layer's bias");
  check_vector(b2, N, "the second layer's bias");
  const at::Tensor x = x_in.contiguous(), w1T = transposed(w1), w2T = transposed(w2);
  const at::Tensor c_b1 = b1.contiguous(), c_b2 = b2.contiguous();
  at::Tensor out = at::empty({Q, N}, x.options());
  if (Q == 0) return out;
  auto run = [&](auto kernel) {
    kernel(x.data_ptr<float>(), K, w1T.data_ptr<float>(), c_b1.data_ptr<float>(), w2T.data_ptr<float>(),
           c_b2.data_ptr<float>(), Q, out.data_ptr<float>());
  };
  if (H == 64 && N == 64) {
    run(mlp2_kernel<64, 64>);
  } else if (H == 32 && N == 32) {
    run(mlp2_kernel<32, 32>);
  } else {
    TORCH_CHECK(false, "mlp2 has no kernel for widths ", H, " and ", N);
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(osp, m) {
  m.def(
      "decoder_block(Tensor mean, Tensor query, Tensor wo, Tensor bo, Tensor g1, Tensor be1, float eps1, Tensor w1, "
      "Tensor b1, Tensor w2, Tensor b2, Tensor g2, Tensor be2, float eps2) -> Tensor");
  m.def("mlp2(Tensor x, Tensor w1, Tensor b1, Tensor w2, Tensor b2) -> Tensor");
}

TORCH_LIBRARY_IMPL(osp, CPU, m) {
  m.impl("decoder_block", &decoder_block);
  m.impl("mlp2", &mlp2);
}
