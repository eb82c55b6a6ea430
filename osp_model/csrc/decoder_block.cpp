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
      const float* b = BT + k * ldb;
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
  for (int64_t i = 0; i < n; ++i) x[i] = x[i] > 0.f ? x[i] : 0.f;
}

at::Tensor transposed(const at::Tensor& w) { return w.t().contiguous(); }

template <int E, int F>
void block_kernel(const float* mean, const float* query, const float* woT, const float* bo, const float* g1,
                  const float* be1, double eps1, const float* w1T, const float* b1, const float* w2T,
                  const float* b2, const float* g2, const float* be2, double eps2, int64_t Q, float* out) {
  static_assert(F % E == 0, "the hidden layer runs in bands of E columns");
  struct Buffers {
    std::vector<float> a = std::vector<float>(kTile * E), x = std::vector<float>(kTile * E),
                       h = std::vector<float>(kTile * F), y = std::vector<float>(kTile * E);
  };
  parallel_tiles(Q, [] { return Buffers(); }, [&](Buffers& b, int64_t r0, int64_t rows) {
    gemm_rows<E, 6>(mean + r0 * E, E, rows, E, woT, bo, query + r0 * E, E, false, b.a.data(), E);
    layer_norm_rows(b.a.data(), rows, E, g1, be1, eps1, b.x.data(), E);
    // The hidden layer in bands of E columns: six rows of E / 16 accumulators each fit the
    // registers, where all F columns allowed only two rows per block.
    for (int j = 0; j < F / E; ++j) {
      gemm_rows<E, 6>(b.x.data(), E, rows, E, w1T + j * E, b1 + j * E, nullptr, 0, true, b.h.data() + j * E, F, F);
    }
    gemm_rows<E, 6>(b.h.data(), F, rows, F, w2T, b2, b.x.data(), E, false, b.y.data(), E);
    layer_norm_rows(b.y.data(), rows, E, g2, be2, eps2, out + r0 * E, E);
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
  parallel_tiles(Q, [] { return std::vector<float>(kTile * H); }, [&](std::vector<float>& h, int64_t r0, int64_t rows) {
    gemm_rows<H, 6>(x + r0 * K, K, rows, K, w1T, b1, nullptr, 0, true, h.data(), H);
    gemm_rows<N, 6>(h.data(), H, rows, H, w2T, b2, nullptr, 0, false, out + r0 * N, N);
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

// The point head, relu(LN2(relu(LN1(x @ W1^T + b1)) @ W2^T + b2)) @ W3^T + b3, in tiles. The
// classes' layer has its columns padded with zeros to NC, a multiple of 16 (18 Occ3D classes:
// 32), and only the first `classes` of them are written out.
template <int E, int NC>
void head_kernel(const float* x, const float* w1T, const float* b1, const float* g1, const float* be1, double eps1,
                 const float* w2T, const float* b2, const float* g2, const float* be2, double eps2, const float* w3T,
                 const float* b3, int64_t classes, int64_t Q, float* out) {
  struct Buffers {
    std::vector<float> a = std::vector<float>(kTile * E), y = std::vector<float>(kTile * E),
                       z = std::vector<float>(kTile * NC);
  };
  parallel_tiles(Q, [] { return Buffers(); }, [&](Buffers& b, int64_t r0, int64_t rows) {
    gemm_rows<E, 6>(x + r0 * E, E, rows, E, w1T, b1, nullptr, 0, false, b.a.data(), E);
    layer_norm_rows(b.a.data(), rows, E, g1, be1, eps1, b.y.data(), E);
    relu_rows(b.y.data(), rows * E);
    gemm_rows<E, 6>(b.y.data(), E, rows, E, w2T, b2, nullptr, 0, false, b.a.data(), E);
    layer_norm_rows(b.a.data(), rows, E, g2, be2, eps2, b.y.data(), E);
    relu_rows(b.y.data(), rows * E);
    gemm_rows<NC, 6>(b.y.data(), E, rows, E, w3T, b3, nullptr, 0, false, b.z.data(), NC);
    for (int64_t r = 0; r < rows; ++r) std::copy(b.z.data() + r * NC, b.z.data() + r * NC + classes, out + (r0 + r) * classes);
  });
}

at::Tensor point_head(const at::Tensor& x_in, const at::Tensor& w1, const at::Tensor& b1, const at::Tensor& g1,
                      const at::Tensor& be1, double eps1, const at::Tensor& w2, const at::Tensor& b2,
                      const at::Tensor& g2, const at::Tensor& be2, double eps2, const at::Tensor& w3,
                      const at::Tensor& b3) {
  TORCH_CHECK(x_in.dim() == 2 && x_in.scalar_type() == at::kFloat, "x must be a float32 (Q, E) tensor");
  const int64_t Q = x_in.size(0), E = x_in.size(1), classes = w3.size(0);
  check_matrix(w1, E, E, "the head's first weight");
  check_matrix(w2, E, E, "the head's second weight");
  check_matrix(w3, classes, E, "the head's class weight");
  for (const auto* v : {&b1, &g1, &be1, &b2, &g2, &be2}) check_vector(*v, E, "a head bias or LayerNorm parameter");
  check_vector(b3, classes, "the head's class bias");
  constexpr int64_t NC = 32;
  TORCH_CHECK(classes >= 1 && classes <= NC, "point_head has a kernel for 1 to ", NC, " classes, not ", classes);
  const at::Tensor x = x_in.contiguous(), w1T = transposed(w1), w2T = transposed(w2);
  at::Tensor w3T = at::zeros({E, NC}, x.options()), b3p = at::zeros({NC}, x.options());
  w3T.narrow(1, 0, classes).copy_(w3.t());
  b3p.narrow(0, 0, classes).copy_(b3);
  const at::Tensor c_b1 = b1.contiguous(), c_g1 = g1.contiguous(), c_be1 = be1.contiguous();
  const at::Tensor c_b2 = b2.contiguous(), c_g2 = g2.contiguous(), c_be2 = be2.contiguous();
  at::Tensor out = at::empty({Q, classes}, x.options());
  if (Q == 0) return out;
  auto run = [&](auto kernel) {
    kernel(x.data_ptr<float>(), w1T.data_ptr<float>(), c_b1.data_ptr<float>(), c_g1.data_ptr<float>(),
           c_be1.data_ptr<float>(), eps1, w2T.data_ptr<float>(), c_b2.data_ptr<float>(), c_g2.data_ptr<float>(),
           c_be2.data_ptr<float>(), eps2, w3T.data_ptr<float>(), b3p.data_ptr<float>(), classes, Q,
           out.data_ptr<float>());
  };
  if (E == 64) {
    run(head_kernel<64, NC>);
  } else if (E == 32) {
    run(head_kernel<32, NC>);
  } else {
    TORCH_CHECK(false, "point_head has no kernel for embed_dim ", E);
  }
  return out;
}

// (x + y) @ W^T for W (N, E), in tiles: the attention's offsets and logits of its queries plus
// their position embeddings, without the sum ever written out (biases: the kernel adds them).
// y null: x @ W^T (the first layer's queries are zero). N runs in bands of 64 columns, then
// of 16: N must be a multiple of 16.
template <int E>
void sum_linear_kernel(const float* x, const float* y, const float* wT, int64_t N, int64_t Q, float* out) {
  std::vector<float> zero(64, 0.f);
  parallel_tiles(Q, [] { return std::vector<float>(kTile * E); }, [&](std::vector<float>& a, int64_t r0, int64_t rows) {
    const float* in = x + r0 * E;
    if (y != nullptr) {
#pragma omp simd
      for (int64_t i = 0; i < rows * E; ++i) a[i] = x[r0 * E + i] + y[r0 * E + i];
      in = a.data();
    }
    int64_t n = 0;
    for (; n + 64 <= N; n += 64)
      gemm_rows<64, 6>(in, E, rows, E, wT + n, zero.data(), nullptr, 0, false, out + r0 * N + n, N, N);
    for (; n < N; n += 16)
      gemm_rows<16, 6>(in, E, rows, E, wT + n, zero.data(), nullptr, 0, false, out + r0 * N + n, N, N);
  });
}

at::Tensor sum_linear(const at::Tensor& x_in, const c10::optional<at::Tensor>& y_in, const at::Tensor& w) {
  TORCH_CHECK(x_in.dim() == 2 && x_in.scalar_type() == at::kFloat, "x must be a float32 (Q, E) tensor");
  TORCH_CHECK(!y_in.has_value() || (y_in->sizes() == x_in.sizes() && y_in->scalar_type() == at::kFloat),
              "x and y must be float32 (Q, E) tensors alike");
  const int64_t Q = x_in.size(0), E = x_in.size(1), N = w.size(0);
  check_matrix(w, N, E, "weight");
  TORCH_CHECK(N % 16 == 0 && N > 0, "sum_linear needs a multiple of 16 output columns, not ", N);
  const at::Tensor x = x_in.contiguous(), wT = transposed(w);
  const at::Tensor y = y_in.has_value() ? y_in->contiguous() : at::Tensor();
  at::Tensor out = at::empty({Q, N}, x.options());
  if (Q == 0) return out;
  const float* yp = y.defined() ? y.data_ptr<float>() : nullptr;
  if (E == 64) {
    sum_linear_kernel<64>(x.data_ptr<float>(), yp, wT.data_ptr<float>(), N, Q, out.data_ptr<float>());
  } else if (E == 32) {
    sum_linear_kernel<32>(x.data_ptr<float>(), yp, wT.data_ptr<float>(), N, Q, out.data_ptr<float>());
  } else {
    TORCH_CHECK(false, "sum_linear has no kernel for width ", E);
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(osp, m) {
  m.def(
      "decoder_block(Tensor mean, Tensor query, Tensor wo, Tensor bo, Tensor g1, Tensor be1, float eps1, Tensor w1, "
      "Tensor b1, Tensor w2, Tensor b2, Tensor g2, Tensor be2, float eps2) -> Tensor");
  m.def("mlp2(Tensor x, Tensor w1, Tensor b1, Tensor w2, Tensor b2) -> Tensor");
  m.def("sum_linear(Tensor x, Tensor? y, Tensor w) -> Tensor");
  m.def(
      "point_head(Tensor x, Tensor w1, Tensor b1, Tensor g1, Tensor be1, float eps1, Tensor w2, Tensor b2, Tensor g2, "
      "Tensor be2, float eps2, Tensor w3, Tensor b3) -> Tensor");
}

TORCH_LIBRARY_IMPL(osp, CPU, m) {
  m.impl("decoder_block", &decoder_block);
  m.impl("mlp2", &mlp2);
  m.impl("sum_linear", &sum_linear);
  m.impl("point_head", &point_head);
}
