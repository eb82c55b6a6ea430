// The position encoder's inference on CPU: normalise points to the scene box, sine/cosine
// features per axis, the two-layer MLP, in row tiles (`tile_gemm.h`), so that the features
// (3F numbers a point: 96 in the tiny preset, six times a query's width) never leave the L1
// cache; and the features alone (`sine_encoding`, training's points without gradients).
#include <torch/library.h>

#include <cmath>
#include <vector>

#include "approx_math.h"
#include "tile_gemm.h"

namespace {

using namespace osp_tiles;
using osp_math::sincos_approx;

constexpr int64_t kAxes[3] = {1, 0, 2};  // the features' axis order (y, x, z), the official code's

// One point's 3F features from its normalised coordinates n[3]; inv holds each frequency once.
template <typename T>
inline void sine_row(const T* n, const T* inv, int64_t F, T* dst) {
  const T two_pi = static_cast<T>(2 * M_PI);
  for (int64_t i = 0; i < 3; ++i) {
    const T scaled = n[kAxes[i]] * two_pi;
    T* d = dst + i * F;
    for (int64_t j = 0; j < F / 2; ++j) sincos_approx(scaled / inv[j], d[2 * j], d[2 * j + 1]);
  }
}

template <typename T>
std::vector<T> frequencies(const at::Tensor& dim_t) {
  const T* dt = dim_t.data_ptr<T>();
  std::vector<T> inv(dim_t.size(0) / 2);
  for (size_t j = 0; j < inv.size(); ++j) inv[j] = dt[2 * j];
  return inv;
}

void check_dim_t(const at::Tensor& dim_t, const at::Tensor& like) {
  TORCH_CHECK(dim_t.dim() == 1 && dim_t.size(0) % 2 == 0 && dim_t.is_contiguous(), "dim_t must be (F,), F even");
  TORCH_CHECK(dim_t.scalar_type() == like.scalar_type(), "the points and dim_t must share one dtype");
}

// The sine/cosine position features in one pass: normalised (Q, 3) -> (Q, 3F), the axes in
// the order (y, x, z), per axis sin(a_0), cos(a_0), sin(a_1), ... with a_j = 2 pi n / dim_t[2j]
// (dim_t holds each frequency twice, as the torch version).
at::Tensor sine_encoding(const at::Tensor& normalized, const at::Tensor& dim_t) {
  TORCH_CHECK(normalized.dim() == 2 && normalized.size(1) == 3 && normalized.is_contiguous(),
              "normalized must be a contiguous (Q, 3) tensor");
  check_dim_t(dim_t, normalized);
  const int64_t q_count = normalized.size(0), F = dim_t.size(0);
  at::Tensor out = at::empty({q_count, 3 * F}, normalized.options());
  AT_DISPATCH_FLOATING_TYPES(normalized.scalar_type(), "sine_encoding", [&] {
    const scalar_t* n = normalized.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    const std::vector<scalar_t> inv = frequencies<scalar_t>(dim_t);
    at::parallel_for(0, q_count, 512, [&](int64_t begin, int64_t end) {
      for (int64_t q = begin; q < end; ++q) sine_row(n + 3 * q, inv.data(), F, o + q * 3 * F);
    });
  });
  return out;
}

// points -> relu(sine((points - lo) / size) @ W1^T + b1) @ W2^T + b2, a tile at a time: the
// numbers of `normalize_points`, `sine_encoding` and the MLP, without their tensors between.
template <int H, int N>
void encoder_kernel(const float* points, const float* lo, const float* size, const float* inv, int64_t F,
                    const float* w1T, const float* b1, const float* w2T, const float* b2, int64_t Q, float* out) {
  const int64_t K = 3 * F;
  struct Buffers {
    std::vector<float> feats, h;
  };
  auto make = [&] { return Buffers{std::vector<float>(kTile * K), std::vector<float>(kTile * H)}; };
  parallel_tiles(Q, make, [&](Buffers& b, int64_t r0, int64_t rows) {
    for (int64_t r = 0; r < rows; ++r) {
      const float* p = points + (r0 + r) * 3;
      const float n[3] = {(p[0] - lo[0]) / size[0], (p[1] - lo[1]) / size[1], (p[2] - lo[2]) / size[2]};
      sine_row(n, inv, F, b.feats.data() + r * K);
    }
    gemm_rows<H, 6>(b.feats.data(), K, rows, K, w1T, b1, nullptr, 0, true, b.h.data(), H);
    gemm_rows<N, 6>(b.h.data(), H, rows, H, w2T, b2, nullptr, 0, false, out + r0 * N, N);
  });
}

// lo, size (3,): the scene box's low corner and extent; dim_t (F,) as `sine_encoding`'s;
// w1T (3F, H), w2T (H, N): the MLP's weights transposed.
at::Tensor position_encoding(const at::Tensor& points_in, const at::Tensor& lo_in, const at::Tensor& size_in,
                             const at::Tensor& dim_t, const at::Tensor& w1T_in, const at::Tensor& b1,
                             const at::Tensor& w2T_in, const at::Tensor& b2) {
  TORCH_CHECK(points_in.dim() == 2 && points_in.size(1) == 3 && points_in.scalar_type() == at::kFloat,
              "points must be a float32 (Q, 3) tensor");
  check_dim_t(dim_t, points_in);
  check_vector(lo_in, 3, "lo");
  check_vector(size_in, 3, "size");
  const int64_t Q = points_in.size(0), F = dim_t.size(0), H = w1T_in.size(-1), N = w2T_in.size(-1);
  check_matrix(w1T_in, 3 * F, H, "the first layer's weight^T");
  check_matrix(w2T_in, H, N, "the second layer's weight^T");
  check_vector(b1, H, "the first layer's bias");
  check_vector(b2, N, "the second layer's bias");
  const at::Tensor points = points_in.contiguous(), lo = lo_in.contiguous(), size = size_in.contiguous();
  const at::Tensor w1T = w1T_in.contiguous(), w2T = w2T_in.contiguous(), c_b1 = b1.contiguous(), c_b2 = b2.contiguous();
  at::Tensor out = at::empty({Q, N}, points.options());
  if (Q == 0) return out;
  const std::vector<float> inv = frequencies<float>(dim_t);
  auto run = [&](auto kernel) {
    kernel(points.data_ptr<float>(), lo.data_ptr<float>(), size.data_ptr<float>(), inv.data(), F,
           w1T.data_ptr<float>(), c_b1.data_ptr<float>(), w2T.data_ptr<float>(), c_b2.data_ptr<float>(), Q,
           out.data_ptr<float>());
  };
  if (H == 64 && N == 64) {
    run(encoder_kernel<64, 64>);
  } else if (H == 32 && N == 32) {
    run(encoder_kernel<32, 32>);
  } else {
    TORCH_CHECK(false, "position_encoding has no kernel for widths ", H, " and ", N);
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(osp, m) {
  m.def("sine_encoding(Tensor normalized, Tensor dim_t) -> Tensor");
  m.def(
      "position_encoding(Tensor points, Tensor lo, Tensor size, Tensor dim_t, Tensor w1T, Tensor b1, Tensor w2T, "
      "Tensor b2) -> Tensor");
}

TORCH_LIBRARY_IMPL(osp, CPU, m) {
  m.impl("sine_encoding", &sine_encoding);
  m.impl("position_encoding", &position_encoding);
}
