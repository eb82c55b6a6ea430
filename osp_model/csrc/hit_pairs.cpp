// The decoder's (point, camera) hit pairs in one pass, for inference on CPU (float32).
//
// What `decoder.make_hit_pairs` builds with torch's ops (a projection of every point into
// every camera of its frame, a mask, nonzero and three gathers: about 2 ms per 16k points on
// two cores, paid four times per chunk), with the same arithmetic as
// `geometry.project_points`: camera = R p + t (R, t ego-to-camera), pixel = K camera,
// (u, v) = pixel[:2] / max(depth, eps); a hit has depth > eps, 0 <= u < W and 0 <= v < H.
// Pairs come sorted by flat camera (frame * cameras + camera), then by point, as nonzero
// gives them, with (u / W, v / H). `locality_order`, from the same projection, is the order
// `OSP.predict` runs its points in.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <tuple>
#include <vector>

namespace {

// Every point in each camera of its frame: hit flags and (u / W, v / H) per (flat camera,
// point), C = B * N rows of Q.
struct Projected {
  int64_t B, N, C, Q;
  std::vector<uint8_t> hit;
  std::vector<float> un, vn;
};

Projected project(const at::Tensor& points_in, const at::Tensor& frame_in, const at::Tensor& rot_in,
                  const at::Tensor& trans_in, const at::Tensor& intrinsics_in, int64_t height, int64_t width,
                  double eps, const float* limit_hw = nullptr) {
  TORCH_CHECK(points_in.dim() == 2 && points_in.size(1) == 3 && points_in.scalar_type() == at::kFloat,
              "points must be a float32 (Q, 3) tensor");
  TORCH_CHECK(frame_in.dim() == 1 && frame_in.size(0) == points_in.size(0) && frame_in.scalar_type() == at::kLong,
              "frame must be an int64 (Q,) tensor");
  TORCH_CHECK(rot_in.dim() == 4 && rot_in.size(2) == 3 && rot_in.size(3) == 3, "rot must be (B, N, 3, 3)");
  Projected pr;
  const int64_t B = rot_in.size(0), N = rot_in.size(1), Q = points_in.size(0), C = B * N;
  pr.B = B, pr.N = N, pr.C = C, pr.Q = Q;
  TORCH_CHECK(trans_in.sizes() == at::IntArrayRef({B, N, 3}), "trans must be (B, N, 3)");
  TORCH_CHECK(intrinsics_in.sizes() == rot_in.sizes(), "intrinsics must be (B, N, 3, 3) like rot");
  for (const auto* t : {&rot_in, &trans_in, &intrinsics_in})
    TORCH_CHECK(t->scalar_type() == at::kFloat, "rot, trans and intrinsics must be float32");
  TORCH_CHECK(height > 0 && width > 0, "the image size must be positive");
  const at::Tensor points = points_in.contiguous(), frame = frame_in.contiguous();
  const at::Tensor rot = rot_in.contiguous(), trans = trans_in.contiguous(), kmat = intrinsics_in.contiguous();
  const float* p = points.data_ptr<float>();
  const int64_t* fr = frame.data_ptr<int64_t>();
  for (int64_t q = 0; q < Q; ++q) TORCH_CHECK(fr[q] >= 0 && fr[q] < B, "frame ", fr[q], " out of range [0, ", B, ")");
  const float* R = rot.data_ptr<float>();
  const float* T = trans.data_ptr<float>();
  const float* K = kmat.data_ptr<float>();
  const float fe = static_cast<float>(eps), fw = static_cast<float>(width), fh = static_cast<float>(height);
  pr.hit.resize(C * Q);
  pr.un.resize(C * Q);
  pr.vn.resize(C * Q);
  // Camera by camera, so that the loop over points vectorises.
  at::parallel_for(0, C, 1, [&](int64_t begin, int64_t end) {
    for (int64_t c = begin; c < end; ++c) {
      const int64_t b = c / N;
      // The camera's numbers in locals: through pointers the compiler would reload them
      // (they might alias the outputs) and not vectorise.
      float r[9], t[3], k[6];
      std::copy(R + 9 * c, R + 9 * c + 9, r);
      std::copy(T + 3 * c, T + 3 * c + 3, t);
      std::copy(K + 9 * c, K + 9 * c + 6, k);
      // A camera's limits (limit_hw: (height, width) per flat camera) narrow the image to the
      // part its picture fills; u < min(W, w) is u < W and u < w.
      const float lw = limit_hw != nullptr ? std::min(fw, limit_hw[2 * c + 1]) : fw;
      const float lh = limit_hw != nullptr ? std::min(fh, limit_hw[2 * c]) : fh;
      uint8_t* __restrict hc = pr.hit.data() + c * Q;
      float* __restrict uc = pr.un.data() + c * Q;
      float* __restrict vc = pr.vn.data() + c * Q;
#pragma omp simd
      for (int64_t q = 0; q < Q; ++q) {
        const float x = p[3 * q], y = p[3 * q + 1], z = p[3 * q + 2];
        const float cx = x * r[0] + y * r[1] + z * r[2] + t[0];
        const float cy = x * r[3] + y * r[4] + z * r[5] + t[1];
        const float cz = x * r[6] + y * r[7] + z * r[8] + t[2];
        const float px = cx * k[0] + cy * k[1] + cz * k[2];
        const float py = cx * k[3] + cy * k[4] + cz * k[5];
        const float safe = cz > fe ? cz : fe;
        const float u = px / safe, v = py / safe;
        const bool in = fr[q] == b && cz > fe && u >= 0.f && u < lw && v >= 0.f && v < lh;
        hc[q] = in ? 1 : 0;
        uc[q] = u / fw;
        vc[q] = v / fh;
      }
    }
  });
  return pr;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> hit_pairs(const at::Tensor& points, const at::Tensor& frame,
                                                         const at::Tensor& rot, const at::Tensor& trans,
                                                         const at::Tensor& intrinsics, int64_t height,
                                                         int64_t width, double eps) {
  const Projected pr = project(points, frame, rot, trans, intrinsics, height, width, eps);
  const int64_t C = pr.C, Q = pr.Q;
  const std::vector<uint8_t>& hit = pr.hit;
  const std::vector<float>&un = pr.un, &vn = pr.vn;
  // Count per flat camera, then fill each camera's run of pairs in point order.
  std::vector<int64_t> start(C + 1, 0);
  for (int64_t c = 0; c < C; ++c) {
    int64_t count = 0;
    const uint8_t* hc = hit.data() + c * Q;
#pragma omp simd reduction(+ : count)
    for (int64_t q = 0; q < Q; ++q) count += hc[q];
    start[c + 1] = start[c] + count;
  }
  const int64_t total = start[C];
  at::Tensor out_point = at::empty({total}, frame.options());
  at::Tensor out_cam = at::empty({total}, frame.options());
  at::Tensor out_uv = at::empty({total, 2}, points.options());
  int64_t* op = out_point.data_ptr<int64_t>();
  int64_t* oc = out_cam.data_ptr<int64_t>();
  float* ouv = out_uv.data_ptr<float>();
  at::parallel_for(0, C, 1, [&](int64_t begin, int64_t end) {
    for (int64_t c = begin; c < end; ++c) {
      const uint8_t* hc = hit.data() + c * Q;
      int64_t j = start[c];
      for (int64_t q = 0; q < Q; ++q) {
        if (!hc[q]) continue;
        op[j] = q;
        oc[j] = c;
        ouv[2 * j] = un[c * Q + q];
        ouv[2 * j + 1] = vn[c * Q + q];
        ++j;
      }
    }
  });
  return {out_point, out_cam, out_uv};
}

// A processing order of the points for the attention kernel's caches: by frame, by the first
// camera that sees the point, then by a cells x cells cell of its image, as the kernel orders
// its pairs (`locality_order` in hits_attn.cpp). In that order the rows of the offsets and
// logits a pair reads follow each other in memory, where in the caller's order they are
// random rows of a matrix larger than the cache. Points no camera sees come last, in order.
at::Tensor locality_order(const at::Tensor& points, const at::Tensor& frame, const at::Tensor& rot,
                          const at::Tensor& trans, const at::Tensor& intrinsics, int64_t height, int64_t width,
                          double eps, int64_t cells) {
  TORCH_CHECK(cells >= 1 && cells <= 1024, "cells must be in [1, 1024]");
  const Projected pr = project(points, frame, rot, trans, intrinsics, height, width, eps);
  const int64_t C = pr.C, Q = pr.Q;
  std::vector<int64_t> key(Q, C * cells * cells);
  for (int64_t c = C - 1; c >= 0; --c) {  // descending: the first camera's key stays
    const uint8_t* hc = pr.hit.data() + c * Q;
    const float *uc = pr.un.data() + c * Q, *vc = pr.vn.data() + c * Q;
    for (int64_t q = 0; q < Q; ++q) {
      if (!hc[q]) continue;
      const int64_t cu = std::min<int64_t>(cells - 1, static_cast<int64_t>(uc[q] * cells));
      const int64_t cv = std::min<int64_t>(cells - 1, static_cast<int64_t>(vc[q] * cells));
      key[q] = (c * cells + cv) * cells + cu;
    }
  }
  std::vector<int64_t> start(C * cells * cells + 2, 0);
  for (int64_t q = 0; q < Q; ++q) start[key[q] + 1] += 1;
  for (size_t i = 1; i < start.size(); ++i) start[i] += start[i - 1];
  at::Tensor order = at::empty({Q}, frame.options());
  int64_t* o = order.data_ptr<int64_t>();
  for (int64_t q = 0; q < Q; ++q) o[start[key[q]]++] = q;
  return order;
}

// Whether any camera sees each point (Q,) bool, inside the part of the image its picture fills:
// `limits` (B * N, 2) float32, the (height, width) of each flat camera's content. The node's
// frustum test of its PoIs, run on every set whose cameras ego motion moved.
at::Tensor visible_any(const at::Tensor& points, const at::Tensor& frame, const at::Tensor& rot,
                       const at::Tensor& trans, const at::Tensor& intrinsics, int64_t height, int64_t width,
                       double eps, const at::Tensor& limits_in) {
  TORCH_CHECK(limits_in.dim() == 2 && limits_in.size(0) == rot.size(0) * rot.size(1) && limits_in.size(1) == 2 &&
                  limits_in.scalar_type() == at::kFloat,
              "limits must be a float32 (B * N, 2) tensor of (height, width) per camera");
  const at::Tensor limits = limits_in.contiguous();
  const Projected pr = project(points, frame, rot, trans, intrinsics, height, width, eps, limits.data_ptr<float>());
  at::Tensor out = at::zeros({pr.Q}, points.options().dtype(at::kBool));
  bool* o = out.data_ptr<bool>();
  for (int64_t c = 0; c < pr.C; ++c) {
    const uint8_t* hc = pr.hit.data() + c * pr.Q;
    for (int64_t q = 0; q < pr.Q; ++q) o[q] = o[q] || hc[q];
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(osp, m) {
  m.def(
      "hit_pairs(Tensor points, Tensor frame, Tensor rot, Tensor trans, Tensor intrinsics, int height, int width, "
      "float eps) -> (Tensor, Tensor, Tensor)");
  m.def(
      "locality_order(Tensor points, Tensor frame, Tensor rot, Tensor trans, Tensor intrinsics, int height, "
      "int width, float eps, int cells) -> Tensor");
  m.def(
      "visible_any(Tensor points, Tensor frame, Tensor rot, Tensor trans, Tensor intrinsics, int height, int width, "
      "float eps, Tensor limits) -> Tensor");
}

TORCH_LIBRARY_IMPL(osp, CPU, m) {
  m.impl("hit_pairs", &hit_pairs);
  m.impl("locality_order", &locality_order);
  m.impl("visible_any", &visible_any);
}
