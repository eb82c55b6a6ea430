// Fused hit-pair multi-scale deformable attention for CPU (forward and backward).
//
// For each (point, camera) pair k and head h:
//   out[k, h, :] = sum_l sum_p A[q, h, l, p] * bilinear(V[c, level l, h], x, y)
// with q = point[k], c = cam[k], A the attention weights of row q (or the softmax over
// (l, p) of its logits, computed here: `logits`), and pixel coordinates
// x = uv[k, 0] * W_l + off[q, h, l, p, 0] - 0.5 (y alike): the offsets are the sampling-offset
// layer's raw output (units of level pixels), so no grid tensor, no gathered copy of the
// per-point rows and no (pairs x heads x points x channels) samples ever exist. Bilinear
// sampling is grid_sample's: align_corners=False, zero padding.
//
// value is (C, S, H, D) contiguous: the levels' h*w keys concatenated, channels innermost,
// so each tap reads D contiguous numbers. Pairs must be sorted by camera (the backward
// scatters into value by (head, camera) blocks that no two threads share).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <memory>
#include <vector>

#include "approx_math.h"

namespace {

using osp_math::exp_approx;

constexpr int64_t kMaxSamples = 1024;  // heads x levels x points (paper: 256)

// One head's attention weights: the row as given, or its softmax when it holds logits.
template <typename T>
inline void attention_row(const T* __restrict src, int64_t n, bool logits, T* __restrict a) {
  if (!logits) {
    for (int64_t s = 0; s < n; ++s) a[s] = src[s];
    return;
  }
  T m = src[0];
  for (int64_t s = 1; s < n; ++s) m = src[s] > m ? src[s] : m;
  T sum = 0;
  for (int64_t s = 0; s < n; ++s) {
    a[s] = exp_approx(src[s] - m);
    sum += a[s];
  }
  const T inv = T(1) / sum;
  for (int64_t s = 0; s < n; ++s) a[s] *= inv;
}

struct Geometry {
  int64_t C, S, H, D, L, P, K;
  std::vector<int64_t> heights, widths, starts;
};

Geometry check_inputs(const at::Tensor& value, at::IntArrayRef heights, at::IntArrayRef widths, const at::Tensor& cam,
                      const at::Tensor& point, const at::Tensor& uv, const at::Tensor& offsets,
                      const at::Tensor& weights) {
  TORCH_CHECK(value.dim() == 4 && value.is_contiguous(), "value must be a contiguous (C, S, H, D) tensor");
  TORCH_CHECK(heights.size() == widths.size() && !heights.empty(), "one height and one width per level");
  TORCH_CHECK(cam.dim() == 1 && point.dim() == 1 && cam.size(0) == point.size(0), "cam and point must be (K,)");
  TORCH_CHECK(cam.scalar_type() == at::kLong && point.scalar_type() == at::kLong, "cam and point must be int64");
  TORCH_CHECK(cam.is_contiguous() && point.is_contiguous(), "cam and point must be contiguous");
  TORCH_CHECK(uv.dim() == 2 && uv.size(0) == cam.size(0) && uv.size(1) == 2 && uv.is_contiguous(),
              "uv must be a contiguous (K, 2) tensor");
  TORCH_CHECK(offsets.dim() == 2 && weights.dim() == 2, "offsets and weights must be 2-d (rows, ...)");
  TORCH_CHECK(offsets.stride(1) == 1 && weights.stride(1) == 1, "offsets and weights rows must be contiguous");
  TORCH_CHECK(offsets.size(0) == weights.size(0), "offsets and weights need one row per reference point");
  TORCH_CHECK(value.scalar_type() == uv.scalar_type() && value.scalar_type() == offsets.scalar_type() &&
                  value.scalar_type() == weights.scalar_type(),
              "value, uv, offsets and weights must share one dtype");
  Geometry g;
  g.C = value.size(0);
  g.S = value.size(1);
  g.H = value.size(2);
  g.D = value.size(3);
  g.L = static_cast<int64_t>(heights.size());
  g.K = cam.size(0);
  TORCH_CHECK(weights.size(1) % (g.H * g.L) == 0, "weights must have heads x levels x points columns");
  g.P = weights.size(1) / (g.H * g.L);
  TORCH_CHECK(g.H * g.L * g.P <= kMaxSamples, "too many heads x levels x points");
  TORCH_CHECK(offsets.size(1) == 2 * weights.size(1), "offsets must have 2 x heads x levels x points columns");
  int64_t s = 0;
  for (int64_t l = 0; l < g.L; ++l) {
    g.heights.push_back(heights[l]);
    g.widths.push_back(widths[l]);
    g.starts.push_back(s);
    s += heights[l] * widths[l];
  }
  TORCH_CHECK(s == g.S, "value has ", g.S, " keys but the level shapes give ", s);
  const int64_t* cp = cam.data_ptr<int64_t>();
  const int64_t* pp = point.data_ptr<int64_t>();
  const int64_t rows = offsets.size(0);
  // The ranges first (a loop the compiler vectorises), the offending index only on failure.
  int64_t cmin = 0, cmax = 0, pmin = 0, pmax = 0;
  if (g.K > 0) {
    cmin = cmax = cp[0];
    pmin = pmax = pp[0];
  }
#pragma omp simd reduction(min : cmin, pmin) reduction(max : cmax, pmax)
  for (int64_t k = 0; k < g.K; ++k) {
    cmin = std::min(cmin, cp[k]);
    cmax = std::max(cmax, cp[k]);
    pmin = std::min(pmin, pp[k]);
    pmax = std::max(pmax, pp[k]);
  }
  if (cmin < 0 || cmax >= g.C || pmin < 0 || pmax >= rows) {
    for (int64_t k = 0; k < g.K; ++k) {
      TORCH_CHECK(cp[k] >= 0 && cp[k] < g.C, "camera index ", cp[k], " out of range [0, ", g.C, ")");
      TORCH_CHECK(pp[k] >= 0 && pp[k] < rows, "point index ", pp[k], " out of range [0, ", rows, ")");
    }
  }
  // Tap offsets within one camera's maps are int32 (vector-friendly).
  TORCH_CHECK(g.S * g.H * g.D < (int64_t(1) << 31) && g.S < (int64_t(1) << 24),
              "one camera's value maps are too large (2^24 keys, 2^31 numbers)");
  return g;
}

// The bilinear taps of the H*L*P samples of one pair, as arrays over the samples so that
// the compiler vectorises their arithmetic (one loop over all heads: per-head loops of L*P
// are too short): offset of each tap's numbers from the camera's first (key 0 of the
// sample's head when outside, so that every load is in bounds), its bilinear weight (0 when
// outside), and the fractions and validity the backward needs.
template <typename T>
struct SampleTaps {
  int32_t idx[4][kMaxSamples];
  T w[4][kMaxSamples];
  T fx[kMaxSamples], fy[kMaxSamples];
  T m[4][kMaxSamples];
};

// Per-sample constants (sample = (head, level, point)): level width, height and first key
// as T, and the head's channel offset.
template <typename T>
struct SampleLevels {
  T wf[kMaxSamples], hf[kMaxSamples], start[kMaxSamples];
  int32_t hoff[kMaxSamples];
};

template <typename T>
std::unique_ptr<SampleLevels<T>> sample_levels(const Geometry& g, int64_t D) {
  auto s = std::make_unique<SampleLevels<T>>();
  for (int64_t h = 0; h < g.H; ++h) {
    for (int64_t l = 0; l < g.L; ++l) {
      for (int64_t p = 0; p < g.P; ++p) {
        const int64_t i = (h * g.L + l) * g.P + p;
        s->wf[i] = T(g.widths[l]);
        s->hf[i] = T(g.heights[l]);
        s->start[i] = T(g.starts[l]);
        s->hoff[i] = static_cast<int32_t>(h * D);
      }
    }
  }
  return s;
}

// Branch-free so that it vectorises (with -fno-trapping-math): validity is a 0/1 factor.
// Samples first .. first + count - 1 of a pair at (u, v); o is its offsets row. The
// forward needs only idx and w (kFull = false), the backward all.
template <typename T, bool kFull>
inline void compute_taps(const SampleLevels<T>& __restrict lv, int first, int count, T u, T v, const T* __restrict o,
                         int32_t hd, SampleTaps<T>& __restrict t) {
  for (int s = first; s < first + count; ++s) {
    const T wf = lv.wf[s], hf = lv.hf[s];
    T x = u * wf + o[2 * s] - T(0.5);
    T y = v * hf + o[2 * s + 1] - T(0.5);
    // Far-away and NaN locations clamp to just outside the map, where no tap is inside,
    // which keeps the integer conversions below defined (a NaN fails `>` and becomes -2).
    x = x > T(-2) ? x : T(-2);
    x = x < wf + T(1) ? x : wf + T(1);
    y = y > T(-2) ? y : T(-2);
    y = y < hf + T(1) ? y : hf + T(1);
    const T x0 = std::floor(x), y0 = std::floor(y);
    const T fx = x - x0, fy = y - y0;
    const T vx0 = T(x0 >= T(0)) * T(x0 < wf), vx1 = T(x0 + 1 >= T(0)) * T(x0 + 1 < wf);
    const T vy0 = T(y0 >= T(0)) * T(y0 < hf), vy1 = T(y0 + 1 >= T(0)) * T(y0 + 1 < hf);
    const T m0 = vx0 * vy0, m1 = vx1 * vy0, m2 = vx0 * vy1, m3 = vx1 * vy1;
    const T row0 = lv.start[s] + y0 * wf + x0;  // exact: keys per camera < 2^24
    if constexpr (kFull) {
      t.fx[s] = fx;
      t.fy[s] = fy;
      t.m[0][s] = m0;
      t.m[1][s] = m1;
      t.m[2][s] = m2;
      t.m[3][s] = m3;
    }
    t.w[0][s] = (1 - fx) * (1 - fy) * m0;
    t.w[1][s] = fx * (1 - fy) * m1;
    t.w[2][s] = (1 - fx) * fy * m2;
    t.w[3][s] = fx * fy * m3;
    // A tap outside reads key 0 (in bounds) with weight 0.
    const int32_t ho = lv.hoff[s];
    t.idx[0][s] = static_cast<int32_t>(row0 * m0) * hd + ho;
    t.idx[1][s] = static_cast<int32_t>((row0 + 1) * m1) * hd + ho;
    t.idx[2][s] = static_cast<int32_t>((row0 + wf) * m2) * hd + ho;
    t.idx[3][s] = static_cast<int32_t>((row0 + wf + 1) * m3) * hd + ho;
  }
}

// The order to process pairs in: by camera, then by a 32 x 32 cell of the image, so that
// consecutive pairs sample nearby keys and hit the cache (counting sort, stable). Pairs of
// points the caller already put in that order (OSP.predict does) keep theirs, and so do those
// of its group points (a metre off their PoI, a fifth of the steps back to an earlier cell):
// the sort, single-threaded, cost more than it gained there (6 % of the default grid's kernel).
// Every 8th pair's cell tells; a random order steps back half of the time. The order changes
// no result: each pair's output is its own.
template <typename T>
std::vector<int64_t> locality_order(const int64_t* cam, const T* uv, int64_t K, int64_t C) {
  constexpr int64_t kCells = 32;
  auto cell = [&](int64_t k) {
    const T u = uv[2 * k], v = uv[2 * k + 1];
    if (!(u == u && v == v)) return cam[k] * kCells * kCells;  // NaN: first cell
    const int64_t cu = std::min<int64_t>(kCells - 1, std::max<int64_t>(0, static_cast<int64_t>(u * kCells)));
    const int64_t cv = std::min<int64_t>(kCells - 1, std::max<int64_t>(0, static_cast<int64_t>(v * kCells)));
    return (cam[k] * kCells + cv) * kCells + cu;
  };
  std::vector<int64_t> order(K);
  constexpr int64_t kStride = 8;
  int64_t samples = 0, descents = 0, last = -1;
  for (int64_t k = 0; k < K; k += kStride, ++samples) {
    const int64_t c = cell(k);
    descents += c < last;
    last = c;
  }
  if (descents * 8 <= samples * 3) {  // at most three sampled steps in eight go back
    for (int64_t k = 0; k < K; ++k) order[k] = k;
    return order;
  }
  std::vector<int64_t> start(C * kCells * kCells + 1, 0), key(K);
  for (int64_t k = 0; k < K; ++k) {
    key[k] = cell(k);
    start[key[k] + 1] += 1;
  }
  for (size_t i = 1; i < start.size(); ++i) start[i] += start[i - 1];
  for (int64_t k = 0; k < K; ++k) order[start[key[k]]++] = k;
  return order;
}

// Weighted sum of the four taps of every sample into dst[0:D]: four accumulators (one per
// tap) so that consecutive multiply-adds do not wait on each other.
template <typename T, int DC>
inline void gather_sum(const SampleTaps<T>& t, const T* __restrict a, int64_t first, int64_t n,
                       const T* __restrict base, int64_t dn, T* __restrict dst, const SampleTaps<T>* next = nullptr,
                       const T* next_base = nullptr, T scale = T(1)) {
  constexpr int64_t kBuf = DC > 0 ? DC : 1;
  const int64_t D = DC > 0 ? DC : dn;
  if constexpr (DC > 0) {
    T acc0[kBuf] = {}, acc1[kBuf] = {}, acc2[kBuf] = {}, acc3[kBuf] = {};
    constexpr int64_t kLines = (DC * static_cast<int64_t>(sizeof(T)) + 63) / 64;
    for (int64_t s = first; s < first + n; ++s) {
      if (next != nullptr) {  // the next pair's taps of this sample, a pair ahead of their use
        for (int i = 0; i < 4; ++i) {
          const char* p = reinterpret_cast<const char*>(next_base + next->idx[i][s]);
          for (int64_t c = 0; c < kLines; ++c) __builtin_prefetch(p + 64 * c, 0, 2);
        }
      }
      const T c0 = a[s] * t.w[0][s], c1 = a[s] * t.w[1][s], c2 = a[s] * t.w[2][s], c3 = a[s] * t.w[3][s];
      const T *v0 = base + t.idx[0][s], *v1 = base + t.idx[1][s], *v2 = base + t.idx[2][s], *v3 = base + t.idx[3][s];
#pragma omp simd
      for (int64_t d = 0; d < kBuf; ++d) {
        acc0[d] += c0 * v0[d];
        acc1[d] += c1 * v1[d];
        acc2[d] += c2 * v2[d];
        acc3[d] += c3 * v3[d];
      }
    }
#pragma omp simd
    for (int64_t d = 0; d < kBuf; ++d) dst[d] = ((acc0[d] + acc1[d]) + (acc2[d] + acc3[d])) * scale;
  } else {
    for (int64_t d = 0; d < D; ++d) dst[d] = 0;
    for (int64_t s = first; s < first + n; ++s) {
      for (int i = 0; i < 4; ++i) {
        const T c = a[s] * t.w[i][s];
        const T* v = base + t.idx[i][s];
        for (int64_t d = 0; d < D; ++d) dst[d] += c * v[d];
      }
    }
    for (int64_t d = 0; d < D; ++d) dst[d] *= scale;
  }
}

// The forward's attention weights of one pair, all heads at once so that the exponentials
// vectorise: a = exp(logit - the head's max), unnormalised, with inv[h] = 1 / the head's sum
// (applied to the head's output row); or the row as given with inv = 1.
template <typename T>
inline void attention_rows(const T* __restrict src, int64_t H, int64_t LP, bool logits, T* __restrict a,
                           T* __restrict inv) {
  const int64_t n = H * LP;
  if (!logits) {
    for (int64_t s = 0; s < n; ++s) a[s] = src[s];
    for (int64_t h = 0; h < H; ++h) inv[h] = T(1);
    return;
  }
  T shift[kMaxSamples];
  for (int64_t h = 0; h < H; ++h) {
    T m = src[h * LP];
    for (int64_t s = 1; s < LP; ++s) m = src[h * LP + s] > m ? src[h * LP + s] : m;
    for (int64_t s = 0; s < LP; ++s) shift[h * LP + s] = m;
  }
#pragma omp simd
  for (int64_t s = 0; s < n; ++s) a[s] = exp_approx(src[s] - shift[s]);
  for (int64_t h = 0; h < H; ++h) {
    T sum = 0;
    for (int64_t s = 0; s < LP; ++s) sum += a[h * LP + s];
    inv[h] = T(1) / sum;
  }
}

// Asks the cache for every tap of a pair's samples, a pair ahead of their use: on maps larger
// than the cache (the paper's: 32 MB per camera) the forward otherwise waits on memory at each
// tap. The vectorised channel counts prefetch inside gather_sum instead, one sample at a time
// between the loads (a burst of 2,048 prefetches per pair overruns the fill buffers: 1.27x
// against no prefetch on the paper's head; spread out, 2.3x).
template <typename T>
inline void prefetch_taps(const SampleTaps<T>& t, int n, const T* base, int64_t D) {
  const int64_t lines = (D * static_cast<int64_t>(sizeof(T)) + 63) / 64;
  for (int s = 0; s < n; ++s) {
    for (int i = 0; i < 4; ++i) {
      const char* p = reinterpret_cast<const char*>(base + t.idx[i][s]);
      for (int64_t c = 0; c < lines; ++c) __builtin_prefetch(p + 64 * c, 0, 2);
    }
  }
}

constexpr int64_t kRowsAhead = 4;

template <typename T>
inline void prefetch_row(const T* row, int64_t n) {
  const char* p = reinterpret_cast<const char*>(row);
  for (int64_t c = 0; c < (n * static_cast<int64_t>(sizeof(T)) + 63) / 64; ++c) __builtin_prefetch(p + 64 * c, 0, 1);
}

// DC > 0: the channel count known at compile time (vectorised inner loops); 0: runtime D.
template <typename T, int DC>
void forward_kernel(const Geometry& g, const T* value, const int64_t* cam, const int64_t* point, const T* uv,
                    const T* off, int64_t off_stride, const T* prob, int64_t prob_stride, bool logits, T* out,
                    const T* off_bias = nullptr, const T* prob_bias = nullptr, T* const* out_rows = nullptr) {
  const int64_t D = DC > 0 ? DC : g.D;
  const int64_t HD = g.H * D, LP = g.L * g.P;
  const auto lvp = sample_levels<T>(g, D);
  const SampleLevels<T>& lv = *lvp;
  const int n = static_cast<int>(g.H * LP);
  const std::vector<int64_t> order = locality_order(cam, uv, g.K, g.C);
  at::parallel_for(0, g.K, 16, [&](int64_t begin, int64_t end) {
    // Two tap buffers: the next pair's taps are computed (and prefetched) before this pair's sum.
    auto taps = std::make_unique<SampleTaps<T>[]>(2);
    T a[kMaxSamples], inv[kMaxSamples];
    // With biases (the linear's, left out of its matmul), a pair's rows are summed here.
    T orow[2 * kMaxSamples], prow[kMaxSamples];
    auto taps_of = [&](int64_t i, SampleTaps<T>& t) {
      const int64_t k = order[i];
      const T* o = off + point[k] * off_stride;
      if (off_bias != nullptr) {
#pragma omp simd
        for (int s = 0; s < 2 * n; ++s) orow[s] = o[s] + off_bias[s];
        o = orow;
      }
      compute_taps<T, false>(lv, 0, n, uv[2 * k], uv[2 * k + 1], o, static_cast<int32_t>(HD), t);
      if (DC == 0) prefetch_taps(t, n, value + cam[k] * g.S * HD, D);  // gather_sum prefetches for DC > 0
    };
    taps_of(begin, taps[0]);
    for (int64_t i = begin; i < end; ++i) {
      SampleTaps<T>& t = taps[(i - begin) & 1];
      // The offsets and logits rows of the pair kRowsAhead on: pairs run in image order, so
      // their rows are random rows of a matrix larger than the cache, and waiting on each
      // one cost a third of the kernel.
      if (i + kRowsAhead < end) {
        const int64_t q = point[order[i + kRowsAhead]];
        prefetch_row(off + q * off_stride, 2 * n);
        prefetch_row(prob + q * prob_stride, n);
      }
      if (i + 1 < end) taps_of(i + 1, taps[(i + 1 - begin) & 1]);
      const int64_t k = order[i];
      const T* pr = prob + point[k] * prob_stride;
      if (prob_bias != nullptr) {
#pragma omp simd
        for (int s = 0; s < n; ++s) prow[s] = pr[s] + prob_bias[s];
        pr = prow;
      }
      attention_rows(pr, g.H, LP, logits, a, inv);
      const T* base = value + cam[k] * g.S * HD;
      const bool more = i + 1 < end;
      const SampleTaps<T>* next = more ? &taps[(i + 1 - begin) & 1] : nullptr;
      const T* next_base = more ? value + cam[order[i + 1]] * g.S * HD : nullptr;
      T* row = out_rows != nullptr ? out_rows[k] : out + k * HD;
      for (int64_t h = 0; h < g.H; ++h) {
        gather_sum<T, DC>(t, a, h * LP, LP, base, D, row + h * D, next, next_base, inv[h]);
      }
    }
  });
}

template <typename T, int DC>
inline T dot(const T* a, const T* b, int64_t n) {
  const int64_t D = DC > 0 ? DC : n;
  T s = 0;
#pragma omp simd reduction(+ : s)
  for (int64_t d = 0; d < D; ++d) s += a[d] * b[d];
  return s;
}

// Per-pair gradients (no two pairs share a row): offsets, attention weights and uv.
template <typename T, int DC>
void backward_pairs(const Geometry& g, const T* gout, const T* value, const int64_t* cam, const int64_t* point,
                    const T* uv, const T* off, int64_t off_stride, const T* prob, int64_t prob_stride, bool logits,
                    T* g_off, T* g_prob, T* g_uv) {
  const int64_t D = DC > 0 ? DC : g.D;
  const int64_t HD = g.H * D, LP = g.L * g.P;
  const auto lvp = sample_levels<T>(g, D);
  const SampleLevels<T>& lv = *lvp;
  const int n = static_cast<int>(g.H * LP);
  at::parallel_for(0, g.K, 16, [&](int64_t begin, int64_t end) {
    auto taps = std::make_unique<SampleTaps<T>>();
    SampleTaps<T>& t = *taps;
    auto dvp = std::make_unique<T[]>(4 * kMaxSamples);
    T(*dv)[kMaxSamples] = reinterpret_cast<T(*)[kMaxSamples]>(dvp.get());
    T a_all[kMaxSamples];
    for (int64_t k = begin; k < end; ++k) {
      const int64_t q = point[k];
      T guv0 = 0, guv1 = 0;
      compute_taps<T, true>(lv, 0, n, uv[2 * k], uv[2 * k + 1], off + q * off_stride, static_cast<int32_t>(HD), t);
      const T* base = value + cam[k] * g.S * HD;
      for (int64_t h = 0; h < g.H; ++h) {
        T* a = a_all + h * LP;
        attention_row(prob + q * prob_stride + h * LP, LP, logits, a);
        const T* go = gout + k * HD + h * D;
        for (int64_t s = h * LP; s < (h + 1) * LP; ++s)
          for (int i = 0; i < 4; ++i) dv[i][s] = t.m[i][s] * dot<T, DC>(go, base + t.idx[i][s], D);
        T* gof = g_off + k * g.H * LP * 2;
        T* gp = g_prob + k * g.H * LP;
#pragma omp simd reduction(+ : guv0, guv1)
        for (int64_t s = h * LP; s < (h + 1) * LP; ++s) {
          const T fx = t.fx[s], fy = t.fy[s];
          gp[s] = t.w[0][s] * dv[0][s] + t.w[1][s] * dv[1][s] + t.w[2][s] * dv[2][s] + t.w[3][s] * dv[3][s];
          const T gx = a_all[s] * ((1 - fy) * (dv[1][s] - dv[0][s]) + fy * (dv[3][s] - dv[2][s]));
          const T gy = a_all[s] * ((1 - fx) * (dv[2][s] - dv[0][s]) + fx * (dv[3][s] - dv[1][s]));
          gof[2 * s] = gx;
          gof[2 * s + 1] = gy;
          guv0 += gx * lv.wf[s];
          guv1 += gy * lv.hf[s];
        }
        if (logits) {  // softmax backward: dlogit_s = a_s * (da_s - sum_j a_j da_j)
          T* gph = gp + h * LP;
          T dot_a = 0;
          for (int64_t s = 0; s < LP; ++s) dot_a += a[s] * gph[s];
          for (int64_t s = 0; s < LP; ++s) gph[s] = a[s] * (gph[s] - dot_a);
        }
      }
      g_uv[2 * k] = guv0;
      g_uv[2 * k + 1] = guv1;
    }
  });
}

// Scatter into grad_value: task t owns head t / C of camera t % C, so no two threads write
// the same key; the head-major order splits heads between threads evenly.
template <typename T, int DC>
void backward_value(const Geometry& g, const T* gout, const int64_t* cam_start, const int64_t* point, const T* uv,
                    const T* off, int64_t off_stride, const T* prob, int64_t prob_stride, bool logits, T* g_value) {
  const int64_t D = DC > 0 ? DC : g.D;
  const int64_t HD = g.H * D, LP = g.L * g.P;
  const auto lvp = sample_levels<T>(g, D);
  const SampleLevels<T>& lv = *lvp;
  at::parallel_for(0, g.H * g.C, 1, [&](int64_t begin, int64_t end) {
    auto taps = std::make_unique<SampleTaps<T>>();
    SampleTaps<T>& t = *taps;
    T a[kMaxSamples];
    for (int64_t task = begin; task < end; ++task) {
      const int64_t h = task / g.C, c = task % g.C;
      T* base = g_value + c * g.S * HD;
      const int first = static_cast<int>(h * LP);
      for (int64_t k = cam_start[c]; k < cam_start[c + 1]; ++k) {
        const int64_t q = point[k];
        attention_row(prob + q * prob_stride + h * LP, LP, logits, a);
        compute_taps<T, false>(lv, first, static_cast<int>(LP), uv[2 * k], uv[2 * k + 1], off + q * off_stride,
                               static_cast<int32_t>(HD), t);
        const T* go = gout + k * HD + h * D;
        for (int64_t s = 0; s < LP; ++s) {
          for (int i = 0; i < 4; ++i) {
            const T coef = a[s] * t.w[i][first + s];
            T* vp = base + t.idx[i][first + s];
#pragma omp simd
            for (int64_t d = 0; d < D; ++d) vp[d] += coef * go[d];
          }
        }
      }
    }
  });
}

#define OSP_DISPATCH_D(D, FN, ...)       \
  switch (D) {                           \
    case 8:                              \
      FN<scalar_t, 8>(__VA_ARGS__);      \
      break;                             \
    case 16:                             \
      FN<scalar_t, 16>(__VA_ARGS__);     \
      break;                             \
    case 32:                             \
      FN<scalar_t, 32>(__VA_ARGS__);     \
      break;                             \
    case 64:                             \
      FN<scalar_t, 64>(__VA_ARGS__);     \
      break;                             \
    default:                             \
      FN<scalar_t, 0>(__VA_ARGS__);      \
  }

// The per-pair forward of checked inputs; biases optional (added to every row). Pair k's
// row goes to out_rows[k] where given (scalar_t* each), else to row k of the (K, H*D) result.
at::Tensor forward_pairs(const Geometry& g, const at::Tensor& value, const at::Tensor& cam, const at::Tensor& point,
                         const at::Tensor& uv, const at::Tensor& offsets, const at::Tensor& weights, bool logits,
                         const c10::optional<at::Tensor>& offset_bias = c10::nullopt,
                         const c10::optional<at::Tensor>& weight_bias = c10::nullopt,
                         void* const* out_rows = nullptr) {
  at::Tensor out = at::empty({out_rows != nullptr ? 0 : g.K, g.H * g.D}, value.options());
  if (g.K == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "hits_attn_forward", [&] {
    const scalar_t* ob = offset_bias.has_value() ? offset_bias->data_ptr<scalar_t>() : nullptr;
    const scalar_t* wb = weight_bias.has_value() ? weight_bias->data_ptr<scalar_t>() : nullptr;
    auto rows = reinterpret_cast<scalar_t* const*>(out_rows);
    OSP_DISPATCH_D(g.D, forward_kernel, g, value.data_ptr<scalar_t>(), cam.data_ptr<int64_t>(),
                   point.data_ptr<int64_t>(), uv.data_ptr<scalar_t>(), offsets.data_ptr<scalar_t>(),
                   offsets.stride(0), weights.data_ptr<scalar_t>(), weights.stride(0), logits,
                   out.data_ptr<scalar_t>(), ob, wb, rows);
  });
  return out;
}

at::Tensor hits_attn_forward(const at::Tensor& value, at::IntArrayRef heights, at::IntArrayRef widths,
                             const at::Tensor& cam, const at::Tensor& point, const at::Tensor& uv,
                             const at::Tensor& offsets, const at::Tensor& weights, bool logits) {
  const Geometry g = check_inputs(value, heights, widths, cam, point, uv, offsets, weights);
  return forward_pairs(g, value, cam, point, uv, offsets, weights, logits);
}

// The forward averaged over the pairs of each row r = point / group (inference: the decoder's
// mean over the cameras a reference point hits, and over a query's group points): (rows, H*D),
// zero for a row without pairs. Sums in ascending pair order, then divides, as index_add_
// followed by a division does. offset_bias / weight_bias (optional): added to every row of
// offsets / weights, so that their linear layer runs without its bias (no broadcast copy).
at::Tensor hits_attn_mean(const at::Tensor& value, at::IntArrayRef heights, at::IntArrayRef widths,
                          const at::Tensor& cam, const at::Tensor& point, const at::Tensor& uv,
                          const at::Tensor& offsets, const at::Tensor& weights, bool logits, int64_t group,
                          int64_t rows, const c10::optional<at::Tensor>& offset_bias,
                          const c10::optional<at::Tensor>& weight_bias) {
  TORCH_CHECK(group >= 1 && rows >= 0, "group must be >= 1 and rows >= 0");
  const Geometry g = check_inputs(value, heights, widths, cam, point, uv, offsets, weights);
  auto check_bias = [&](const c10::optional<at::Tensor>& b, int64_t n, const char* name) {
    if (!b.has_value()) return;
    TORCH_CHECK(b->dim() == 1 && b->size(0) == n && b->is_contiguous() && b->scalar_type() == value.scalar_type(),
                name, " must be a contiguous (", n, ",) tensor of the value's dtype");
  };
  check_bias(offset_bias, offsets.size(1), "offset_bias");
  check_bias(weight_bias, weights.size(1), "weight_bias");
  const int64_t K = g.K, HD = g.H * g.D;
  at::Tensor out = at::empty({rows, HD}, value.options());
  const int64_t* pp = point.data_ptr<int64_t>();
  // Each pair's row, divided once (a 64-bit division costs tens of cycles; group 1 none).
  std::vector<int64_t> owner_buf;
  const int64_t* owner = pp;
  if (group > 1) {
    owner_buf.resize(K);
    for (int64_t k = 0; k < K; ++k) owner_buf[k] = pp[k] / group;
    owner = owner_buf.data();
  }
  int64_t top = -1;
#pragma omp simd reduction(max : top)
  for (int64_t k = 0; k < K; ++k) top = std::max(top, owner[k]);
  if (top >= rows) {
    for (int64_t k = 0; k < K; ++k)
      TORCH_CHECK(owner[k] < rows, "point ", pp[k], " / group ", group, " is not below rows ", rows);
  }
  std::vector<int64_t> count(rows, 0);
  for (int64_t k = 0; k < K; ++k) count[owner[k]] += 1;
  // A row with one pair (most: a point seen by one camera) takes the kernel's output as it
  // is; the pairs of the others go to a spill buffer, in ascending pair order, summed below.
  int64_t n_spill = 0;
  for (int64_t k = 0; k < K; ++k) n_spill += count[owner[k]] > 1;
  std::vector<int64_t> spilled_pair(n_spill);
  at::Tensor spilled = at::empty({n_spill, HD}, value.options());
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "hits_attn_mean", [&] {
    scalar_t* dst = out.data_ptr<scalar_t>();
    scalar_t* sp = spilled.data_ptr<scalar_t>();
    std::vector<void*> out_rows(K);
    for (int64_t k = 0, j = 0; k < K; ++k) {
      if (count[owner[k]] > 1) {
        spilled_pair[j] = k;
        out_rows[k] = sp + (j++) * HD;
      } else {
        out_rows[k] = dst + owner[k] * HD;
      }
    }
    forward_pairs(g, value, cam, point, uv, offsets, weights, logits, offset_bias, weight_bias, out_rows.data());
    // Each thread its rows: zero those without a pair, sum the spilled ones in pair order.
    at::parallel_for(0, rows, 256, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r)
        if (count[r] != 1) std::fill(dst + r * HD, dst + (r + 1) * HD, scalar_t(0));
      for (int64_t j = 0; j < n_spill; ++j) {
        const int64_t r = owner[spilled_pair[j]];
        if (r < begin || r >= end) continue;
        scalar_t* o = dst + r * HD;
        const scalar_t* row = sp + j * HD;
        for (int64_t d = 0; d < HD; ++d) o[d] += row[d];
      }
      for (int64_t r = begin; r < end; ++r) {
        if (count[r] < 2) continue;
        scalar_t* o = dst + r * HD;
        const scalar_t n = static_cast<scalar_t>(count[r]);
        for (int64_t d = 0; d < HD; ++d) o[d] /= n;
      }
    });
  });
  return out;
}

// Returns (grad_value or an empty tensor, grad_offsets per pair (K, H*L*P*2), grad_weights per
// pair (K, H*L*P), grad_uv (K, 2)); the caller sums the per-pair rows into their rows.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> hits_attn_backward(
    const at::Tensor& grad_out_in, const at::Tensor& value, at::IntArrayRef heights, at::IntArrayRef widths,
    const at::Tensor& cam, const at::Tensor& point, const at::Tensor& uv, const at::Tensor& offsets,
    const at::Tensor& weights, bool logits, bool need_value) {
  const Geometry g = check_inputs(value, heights, widths, cam, point, uv, offsets, weights);
  const at::Tensor grad_out = grad_out_in.contiguous();
  TORCH_CHECK(grad_out.size(0) == g.K && grad_out.numel() == g.K * g.H * g.D, "grad_out must be (K, H*D)");
  const int64_t LP = g.L * g.P;
  at::Tensor g_off = at::empty({g.K, g.H * LP * 2}, value.options());
  at::Tensor g_weight = at::empty({g.K, g.H * LP}, value.options());
  at::Tensor g_uv = at::empty({g.K, 2}, value.options());
  at::Tensor g_value = need_value ? at::zeros_like(value) : at::empty({0}, value.options());
  if (g.K == 0) return {g_value, g_off, g_weight, g_uv};
  const int64_t* cp = cam.data_ptr<int64_t>();
  std::vector<int64_t> cam_start(g.C + 1, 0);
  for (int64_t k = 0; k < g.K; ++k) {
    TORCH_CHECK(k == 0 || cp[k] >= cp[k - 1], "pairs must be sorted by camera");
    cam_start[cp[k] + 1] += 1;
  }
  for (int64_t c = 0; c < g.C; ++c) cam_start[c + 1] += cam_start[c];
  AT_DISPATCH_FLOATING_TYPES(value.scalar_type(), "hits_attn_backward", [&] {
    const scalar_t* go = grad_out.data_ptr<scalar_t>();
    OSP_DISPATCH_D(g.D, backward_pairs, g, go, value.data_ptr<scalar_t>(), cp, point.data_ptr<int64_t>(),
                   uv.data_ptr<scalar_t>(), offsets.data_ptr<scalar_t>(), offsets.stride(0),
                   weights.data_ptr<scalar_t>(), weights.stride(0), logits, g_off.data_ptr<scalar_t>(),
                   g_weight.data_ptr<scalar_t>(), g_uv.data_ptr<scalar_t>());
    if (need_value) {
      OSP_DISPATCH_D(g.D, backward_value, g, go, cam_start.data(), point.data_ptr<int64_t>(),
                     uv.data_ptr<scalar_t>(), offsets.data_ptr<scalar_t>(), offsets.stride(0),
                     weights.data_ptr<scalar_t>(), weights.stride(0), logits, g_value.data_ptr<scalar_t>());
    }
  });
  return {g_value, g_off, g_weight, g_uv};
}

}  // namespace

TORCH_LIBRARY(osp, m) {
  m.def(
      "hits_attn_forward(Tensor value, int[] heights, int[] widths, Tensor cam, Tensor point, Tensor uv, "
      "Tensor offsets, Tensor weights, bool logits) -> Tensor");
  m.def(
      "hits_attn_mean(Tensor value, int[] heights, int[] widths, Tensor cam, Tensor point, Tensor uv, "
      "Tensor offsets, Tensor weights, bool logits, int group, int rows, Tensor? offset_bias=None, "
      "Tensor? weight_bias=None) -> Tensor");
  m.def(
      "hits_attn_backward(Tensor grad_out, Tensor value, int[] heights, int[] widths, Tensor cam, Tensor point, "
      "Tensor uv, Tensor offsets, Tensor weights, bool logits, bool need_value) -> (Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(osp, CPU, m) {
  m.impl("hits_attn_forward", &hits_attn_forward);
  m.impl("hits_attn_mean", &hits_attn_mean);
  m.impl("hits_attn_backward", &hits_attn_backward);
}
