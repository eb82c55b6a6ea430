// The decoder layer's work after the attention, fused for inference on CPU (float32), with
// the group points of its output where asked; the point head, the attention's rows
// (`sum_linear`) and the classes' maximum (`class_max`), each in row tiles:
//
//   a = mean @ Wo^T + bo + query        (output projection and residual)
//   x = LayerNorm1(a)
//   y = x + relu(x @ W1^T + b1) @ W2^T + b2
//   out = LayerNorm2(y)
//
// Rows run in tiles that stay in the L1 cache (`tile_gemm.h`), so the activations never make
// the round trips to memory that seven separate torch ops make (and no bias is broadcast into
// a fresh tensor first).
#include <torch/library.h>

#include "approx_math.h"
#include "tile_gemm.h"

namespace {

using namespace osp_tiles;
using osp_math::exp_approx;

// A decoder layer's weights after its attention, transposed where they multiply (in, out),
// and the optional group offsets' layer (wT (E, 16) and bias (16,) padded with zeros: 3M <= 16).
struct BlockWeights {
  const float *woT, *bo, *g1, *be1, *w1T, *b1, *w2T, *b2, *g2, *be2;
  double eps1, eps2;
  const float *gwT = nullptr, *gb = nullptr;
};

// query_ld: the distance between query rows (0: one row for all, the first layer's zeros).
// points (Q, 3) non-null: each output row's M group points, points + out @ GW^T + gb, go to
// group_out (Q * M, 3) while the row is in the cache.
template <int E, int F>
void block_kernel(const float* mean, const float* query, int64_t query_ld, const BlockWeights& w, int64_t Q,
                  float* out, const float* points, int64_t M, float* group_out) {
  static_assert(F % E == 0, "the hidden layer runs in bands of E columns");
  struct Buffers {
    std::vector<float> a = std::vector<float>(kTile * E), x = std::vector<float>(kTile * E),
                       h = std::vector<float>(kTile * F), y = std::vector<float>(kTile * E),
                       z = std::vector<float>(kTile * 16);
  };
  parallel_tiles(Q, [] { return Buffers(); }, [&](Buffers& b, int64_t r0, int64_t rows) {
    gemm_rows<E, 6>(mean + r0 * E, E, rows, E, w.woT, w.bo, query + r0 * query_ld, query_ld, false, b.a.data(), E);
    layer_norm_rows(b.a.data(), rows, E, w.g1, w.be1, w.eps1, b.x.data(), E);
    // The hidden layer in bands of E columns: six rows of E / 16 accumulators each fit the
    // registers, where all F columns allowed only two rows per block.
    for (int j = 0; j < F / E; ++j) {
      gemm_rows<E, 6>(b.x.data(), E, rows, E, w.w1T + j * E, w.b1 + j * E, nullptr, 0, true, b.h.data() + j * E, F, F);
    }
    gemm_rows<E, 6>(b.h.data(), F, rows, F, w.w2T, w.b2, b.x.data(), E, false, b.y.data(), E);
    float* o = out + r0 * E;
    layer_norm_rows(b.y.data(), rows, E, w.g2, w.be2, w.eps2, o, E);
    if (points == nullptr) return;
    gemm_rows<16, 6>(o, E, rows, E, w.gwT, w.gb, nullptr, 0, false, b.z.data(), 16);
    for (int64_t r = 0; r < rows; ++r) {
      const float* p = points + (r0 + r) * 3;
      float* g = group_out + (r0 + r) * M * 3;
      for (int64_t j = 0; j < 3 * M; ++j) g[j] = p[j % 3] + b.z[r * 16 + j];
    }
  });
}

// Weights come transposed, (in, out) contiguous (`inference_weights.transposed`), here and in
// the ops below. A query with row stride 0 is one row for all (the first layer's zeros).
// With points, gwT and gb (the GPCA's offsets layer, padded: `inference_weights.padded_columns`),
// also each output query's M group points; else the second result is empty.
std::tuple<at::Tensor, at::Tensor> decoder_block(
    const at::Tensor& mean_in, const at::Tensor& query_in, const at::Tensor& woT_in, const at::Tensor& bo,
    const at::Tensor& g1, const at::Tensor& be1, double eps1, const at::Tensor& w1T_in, const at::Tensor& b1,
    const at::Tensor& w2T_in, const at::Tensor& b2, const at::Tensor& g2, const at::Tensor& be2, double eps2,
    const c10::optional<at::Tensor>& points_in, const c10::optional<at::Tensor>& gwT_in,
    const c10::optional<at::Tensor>& gb_in, int64_t M) {
  TORCH_CHECK(mean_in.dim() == 2 && query_in.sizes() == mean_in.sizes(), "mean and query must be (Q, E) alike");
  const int64_t Q = mean_in.size(0), E = mean_in.size(1), F = w1T_in.size(-1);
  check_matrix(mean_in, Q, E, "mean");
  check_matrix(query_in, Q, E, "query");
  check_matrix(woT_in, E, E, "output_proj.weight^T");
  check_matrix(w1T_in, E, F, "ffn[0].weight^T");
  check_matrix(w2T_in, F, E, "ffn[3].weight^T");
  check_vector(bo, E, "output_proj.bias");
  check_vector(b1, F, "ffn[0].bias");
  check_vector(b2, E, "ffn[3].bias");
  for (const auto* v : {&g1, &be1, &g2, &be2}) check_vector(*v, E, "a LayerNorm's weight or bias");
  const bool grouped = points_in.has_value();
  TORCH_CHECK(grouped == gwT_in.has_value() && grouped == gb_in.has_value(),
              "points, gwT and gb come together or not at all");
  at::Tensor points, gwT, gb;
  if (grouped) {
    TORCH_CHECK(M >= 1 && 3 * M <= 16, "decoder_block has group points for M = 1 to 5, not ", M);
    check_matrix(*points_in, Q, 3, "points");
    check_matrix(*gwT_in, E, 16, "the group offsets' weight^T, padded to 16 columns,");
    check_vector(*gb_in, 16, "the group offsets' bias, padded to 16,");
    points = points_in->contiguous();
    gwT = gwT_in->contiguous();
    gb = gb_in->contiguous();
  }
  const bool one_query = Q > 0 && query_in.stride(0) == 0 && query_in.stride(1) == 1;
  const at::Tensor mean = mean_in.contiguous(), query = one_query ? query_in : query_in.contiguous();
  const at::Tensor woT = woT_in.contiguous(), w1T = w1T_in.contiguous(), w2T = w2T_in.contiguous();
  const at::Tensor c_bo = bo.contiguous(), c_b1 = b1.contiguous(), c_b2 = b2.contiguous();
  const at::Tensor c_g1 = g1.contiguous(), c_be1 = be1.contiguous(), c_g2 = g2.contiguous(), c_be2 = be2.contiguous();
  at::Tensor out = at::empty({Q, E}, mean.options());
  at::Tensor group_out = at::empty({grouped ? Q * M : 0, 3}, mean.options());
  if (Q == 0) return {out, group_out};
  BlockWeights w{woT.data_ptr<float>(), c_bo.data_ptr<float>(), c_g1.data_ptr<float>(), c_be1.data_ptr<float>(),
                 w1T.data_ptr<float>(), c_b1.data_ptr<float>(), w2T.data_ptr<float>(), c_b2.data_ptr<float>(),
                 c_g2.data_ptr<float>(), c_be2.data_ptr<float>(), eps1, eps2};
  if (grouped) {
    w.gwT = gwT.data_ptr<float>();
    w.gb = gb.data_ptr<float>();
  }
  auto run = [&](auto kernel) {
    kernel(mean.data_ptr<float>(), query.data_ptr<float>(), one_query ? 0 : E, w, Q, out.data_ptr<float>(),
           grouped ? points.data_ptr<float>() : nullptr, M, grouped ? group_out.data_ptr<float>() : nullptr);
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
  return {out, group_out};
}

// The point head, relu(LN2(relu(LN1(x @ W1^T + b1)) @ W2^T + b2)) @ W3^T + b3, in tiles. The
// classes' layer comes with its columns padded with zeros to NC, a multiple of 16 (18 Occ3D
// classes: 32), and only the first `classes` of them are written out: the logits, or with
// `softmax` their softmax (what inference needs, without a pass over the logits after).
template <int E, int NC>
void head_kernel(const float* x, const float* w1T, const float* b1, const float* g1, const float* be1, double eps1,
                 const float* w2T, const float* b2, const float* g2, const float* be2, double eps2, const float* w3T,
                 const float* b3, int64_t classes, bool softmax, int64_t Q, float* out) {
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
    for (int64_t r = 0; r < rows; ++r) {
      const float* z = b.z.data() + r * NC;
      float* o = out + (r0 + r) * classes;
      if (!softmax) {
        std::copy(z, z + classes, o);
        continue;
      }
      float m = z[0], sum = 0.f;
      int nan = 0;
#pragma omp simd reduction(max : m) reduction(| : nan)
      for (int64_t c = 0; c < classes; ++c) {
        m = z[c] > m ? z[c] : m;
        nan |= z[c] != z[c];
      }
      if (nan) {  // as torch's softmax: the row is NaN (the vector exp would clamp it)
        std::fill(o, o + classes, std::nanf(""));
        continue;
      }
#pragma omp simd reduction(+ : sum)
      for (int64_t c = 0; c < classes; ++c) {
        o[c] = exp_approx(z[c] - m);
        sum += o[c];
      }
      const float inv = 1.f / sum;
#pragma omp simd
      for (int64_t c = 0; c < classes; ++c) o[c] *= inv;
    }
  });
}

// w3T (E, >= classes) and b3 (>= classes,) padded with zeros to a multiple of 16 columns
// (`inference_weights.padded_columns`); `classes` of them are the head's.
at::Tensor point_head(const at::Tensor& x_in, const at::Tensor& w1T_in, const at::Tensor& b1, const at::Tensor& g1,
                      const at::Tensor& be1, double eps1, const at::Tensor& w2T_in, const at::Tensor& b2,
                      const at::Tensor& g2, const at::Tensor& be2, double eps2, const at::Tensor& w3T_in,
                      const at::Tensor& b3_in, int64_t classes, bool softmax) {
  TORCH_CHECK(x_in.dim() == 2 && x_in.scalar_type() == at::kFloat, "x must be a float32 (Q, E) tensor");
  const int64_t Q = x_in.size(0), E = x_in.size(1);
  constexpr int64_t NC = 32;
  TORCH_CHECK(classes >= 1 && classes <= NC, "point_head has a kernel for 1 to ", NC, " classes, not ", classes);
  check_matrix(w1T_in, E, E, "the head's first weight^T");
  check_matrix(w2T_in, E, E, "the head's second weight^T");
  check_matrix(w3T_in, E, NC, "the head's class weight^T, padded to 32 columns,");
  for (const auto* v : {&b1, &g1, &be1, &b2, &g2, &be2}) check_vector(*v, E, "a head bias or LayerNorm parameter");
  check_vector(b3_in, NC, "the head's class bias, padded to 32,");
  const at::Tensor x = x_in.contiguous(), w1T = w1T_in.contiguous(), w2T = w2T_in.contiguous();
  const at::Tensor w3T = w3T_in.contiguous(), b3p = b3_in.contiguous();
  const at::Tensor c_b1 = b1.contiguous(), c_g1 = g1.contiguous(), c_be1 = be1.contiguous();
  const at::Tensor c_b2 = b2.contiguous(), c_g2 = g2.contiguous(), c_be2 = be2.contiguous();
  at::Tensor out = at::empty({Q, classes}, x.options());
  if (Q == 0) return out;
  auto run = [&](auto kernel) {
    kernel(x.data_ptr<float>(), w1T.data_ptr<float>(), c_b1.data_ptr<float>(), c_g1.data_ptr<float>(),
           c_be1.data_ptr<float>(), eps1, w2T.data_ptr<float>(), c_b2.data_ptr<float>(), c_g2.data_ptr<float>(),
           c_be2.data_ptr<float>(), eps2, w3T.data_ptr<float>(), b3p.data_ptr<float>(), classes, softmax, Q,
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

// One row's largest value and its first column; a NaN counts as largest, as in torch.max.
inline void row_max(const float* row, int64_t C, float* value, int64_t* index) {
  float m = row[0];
  int64_t at = 0;
  for (int64_t c = 1; c < C; ++c) {
    const float v = row[c];
    if (v > m || (v != v && m == m)) {
      m = v;
      at = c;
    }
  }
  *value = m;
  *index = at;
}

// Each row's largest value and its first column, as torch.max(-1): torch's reduction over 18
// classes took 0.3 ms per 16k rows. Rows of up to 32 columns take two masked vector loads,
// a vector max and the first lane equal to it (rows with a NaN go the scalar way).
std::tuple<at::Tensor, at::Tensor> class_max(const at::Tensor& x_in) {
  TORCH_CHECK(x_in.dim() == 2 && x_in.size(1) >= 1 && x_in.scalar_type() == at::kFloat,
              "x must be a float32 (Q, C) tensor, C >= 1");
  const at::Tensor x = x_in.contiguous();
  const int64_t Q = x.size(0), C = x.size(1);
  at::Tensor values = at::empty({Q}, x.options()), indices = at::empty({Q}, x.options().dtype(at::kLong));
  const float* xp = x.data_ptr<float>();
  float* vp = values.data_ptr<float>();
  int64_t* ip = indices.data_ptr<int64_t>();
  at::parallel_for(0, Q, 2048, [&](int64_t begin, int64_t end) {
#ifdef __AVX512F__
    if (C <= 32) {
      const __mmask16 m0 = C >= 16 ? 0xFFFF : static_cast<__mmask16>((1u << C) - 1);
      const __mmask16 m1 = C > 16 ? static_cast<__mmask16>((1u << (C - 16)) - 1) : 0;
      const __m512 low = _mm512_set1_ps(-INFINITY);
      for (int64_t q = begin; q < end; ++q) {
        const float* row = xp + q * C;
        const __m512 a = _mm512_mask_loadu_ps(low, m0, row), b = _mm512_mask_loadu_ps(low, m1, row + 16);
        if (_mm512_mask_cmp_ps_mask(m0, a, a, _CMP_UNORD_Q) | _mm512_mask_cmp_ps_mask(m1, b, b, _CMP_UNORD_Q)) {
          row_max(row, C, vp + q, ip + q);
          continue;
        }
        const float m = _mm512_reduce_max_ps(_mm512_max_ps(a, b));
        const __m512 vm = _mm512_set1_ps(m);
        const uint32_t eq = _mm512_mask_cmp_ps_mask(m0, a, vm, _CMP_EQ_OQ) |
                            (static_cast<uint32_t>(_mm512_mask_cmp_ps_mask(m1, b, vm, _CMP_EQ_OQ)) << 16);
        vp[q] = m;
        ip[q] = __builtin_ctz(eq);
      }
      return;
    }
#endif
    for (int64_t q = begin; q < end; ++q) row_max(xp + q * C, C, vp + q, ip + q);
  });
  return {values, indices};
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

at::Tensor sum_linear(const at::Tensor& x_in, const c10::optional<at::Tensor>& y_in, const at::Tensor& wT_in) {
  TORCH_CHECK(x_in.dim() == 2 && x_in.scalar_type() == at::kFloat, "x must be a float32 (Q, E) tensor");
  TORCH_CHECK(!y_in.has_value() || (y_in->sizes() == x_in.sizes() && y_in->scalar_type() == at::kFloat),
              "x and y must be float32 (Q, E) tensors alike");
  const int64_t Q = x_in.size(0), E = x_in.size(1), N = wT_in.size(-1);
  check_matrix(wT_in, E, N, "weight^T");
  TORCH_CHECK(N % 16 == 0 && N > 0, "sum_linear needs a multiple of 16 output columns, not ", N);
  const at::Tensor x = x_in.contiguous(), wT = wT_in.contiguous();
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
      "decoder_block(Tensor mean, Tensor query, Tensor woT, Tensor bo, Tensor g1, Tensor be1, float eps1, "
      "Tensor w1T, Tensor b1, Tensor w2T, Tensor b2, Tensor g2, Tensor be2, float eps2, Tensor? points=None, "
      "Tensor? gwT=None, Tensor? gb=None, int M=1) -> (Tensor, Tensor)");
  m.def("sum_linear(Tensor x, Tensor? y, Tensor wT) -> Tensor");
  m.def("class_max(Tensor x) -> (Tensor, Tensor)");
  m.def(
      "point_head(Tensor x, Tensor w1T, Tensor b1, Tensor g1, Tensor be1, float eps1, Tensor w2T, Tensor b2, "
      "Tensor g2, Tensor be2, float eps2, Tensor w3T, Tensor b3, int classes, bool softmax) -> Tensor");
}

TORCH_LIBRARY_IMPL(osp, CPU, m) {
  m.impl("decoder_block", &decoder_block);
  m.impl("sum_linear", &sum_linear);
  m.impl("class_max", &class_max);
  m.impl("point_head", &point_head);
}
