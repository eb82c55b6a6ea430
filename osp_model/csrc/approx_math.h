// exp and sincos that gcc vectorises (libm's are scalar calls): Cephes' range reductions and
// polynomials, ~1e-7 relative (exp) and absolute (sincos) in float; double uses libm (the
// tests' float64 and gradcheck).
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

namespace osp_math {

inline float exp_approx(float x) {
  x = x > -87.0f ? x : -87.0f;
  x = x < 88.0f ? x : 88.0f;
  const float j = std::nearbyint(x * 1.44269504088896341f);
  const float r = (x - j * 0.693359375f) + j * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t e = (static_cast<int32_t>(j) + 127) << 23;
  float two;
  std::memcpy(&two, &e, 4);
  return p * two;
}
inline double exp_approx(double x) { return std::exp(x); }


inline void sincos_approx(float x, float& s, float& c) {
  const float j = std::nearbyint(x * 0.636619772367581343f);  // x = j * pi/2 + r, |r| <= pi/4
  const float r = ((x - j * 1.5703125f) - j * 4.837512969970703125e-4f) - j * 7.54978995489188216e-8f;
  const float r2 = r * r;
  const float ps = ((-1.9515295891e-4f * r2 + 8.3321608736e-3f) * r2 - 1.6666654611e-1f) * r2 * r + r;
  const float pc =
      ((2.443315711809948e-5f * r2 - 1.388731625493765e-3f) * r2 + 4.166664568298827e-2f) * r2 * r2 - 0.5f * r2 + 1;
  const int32_t q = static_cast<int32_t>(j) & 3;
  const float swap = (q & 1) ? 1.f : 0.f;
  const float sn = (q & 2) ? -1.f : 1.f, cn = ((q + 1) & 2) ? -1.f : 1.f;
  s = sn * (swap * pc + (1 - swap) * ps);
  c = cn * (swap * ps + (1 - swap) * pc);
}
inline void sincos_approx(double x, double& s, double& c) {
  s = std::sin(x);
  c = std::cos(x);
}


}  // namespace osp_math
