// 8-wide float vectors for the CPU kernels (GCC/Clang vector extensions: AVX2 with -march=native/-mavx2, SSE
// pairs otherwise) and the few vector maths functions they need, without calls or branches.
#pragma once

#if defined(__AVX__)
#include <immintrin.h>
#endif

#include <cmath>
#include <cstdint>

typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
static inline v8f splat(float x) { return v8f{x, x, x, x, x, x, x, x}; }
static inline v8i splati(int32_t x) { return v8i{x, x, x, x, x, x, x, x}; }
static inline float hsum(v8f v) { return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7])); }
static inline int32_t hsumi(v8i v) { return v[0] + v[1] + v[2] + v[3] + v[4] + v[5] + v[6] + v[7]; }
// a mask (lanes 0 or -1) with a set lane
#if defined(__AVX__)
static inline bool any(v8i m) { return !_mm256_testz_si256((__m256i)m, (__m256i)m); }
#else
static inline bool any(v8i m) { return hsumi(m) != 0; }
#endif
// a NaN in b is returned, one in a is not: the projection puts its values second (std::max(x, c) keeps a NaN x)
static inline v8f vmin(v8f a, v8f b) { return a < b ? a : b; }
static inline v8f vmax(v8f a, v8f b) { return a > b ? a : b; }

// exp for x <= 88 (below -87: exp(-87)): 2^n * p(r), |rel err| ~ 2e-7. The rasterizer's arguments are <= 0.
static inline v8f vexp_le88(v8f x) {
  x = vmax(x, splat(-87.0f));
  const v8f y = x * 1.44269504088896341f + 0.5f;
  const v8i fi = __builtin_convertvector(y + 128.0f, v8i) - 128;  // floor (argument is positive)
  const v8f fn = __builtin_convertvector(fi, v8f);
  const v8f r = x - fn * 0.693359375f + fn * 2.12194440e-4f;
  v8f p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  return p * (v8f)((fi + 127) << 23);
}
// any x, NaN kept (the projection relies on it: a NaN parameter must reach the loss, TRAINING_DIVERGED)
static inline v8f vexp(v8f x) { return x == x ? vexp_le88(vmin(x, splat(88.0f))) : x; }

// natural log for normal x > 0 (Cephes' logf: mantissa in [sqrt(1/2), sqrt(2)) and a degree-9 polynomial),
// |rel err| ~ 1e-7
static inline v8f vlog(v8f x) {
  const v8i xi = (v8i)x;
  v8i e = ((xi >> 23) & 0xff) - 126;
  v8f m = (v8f)((xi & 0x007fffff) | 0x3f000000);  // [0.5, 1)
  const v8i small = m < 0.707106781186547524f;
  e += small;  // -1 where true
  m = small ? m + m - 1.f : m - 1.f;
  const v8f z = m * m;
  v8f p = splat(7.0376836292e-2f);
  p = p * m - 1.1514610310e-1f;
  p = p * m + 1.1676998740e-1f;
  p = p * m - 1.2420140846e-1f;
  p = p * m + 1.4249322787e-1f;
  p = p * m - 1.6668057665e-1f;
  p = p * m + 2.0000714765e-1f;
  p = p * m - 2.4999993993e-1f;
  p = p * m + 3.3333331174e-1f;
  const v8f fe = __builtin_convertvector(e, v8f);
  v8f y = p * m * z - fe * 2.12194440e-4f - 0.5f * z;
  return x == x ? m + y + fe * 0.693359375f : x;  // NaN kept
}

static inline v8f vsqrt(v8f x) {
#if defined(__AVX__)
  return (v8f)_mm256_sqrt_ps((__m256)x);
#else
  v8f r;
  for (int l = 0; l < 8; ++l) r[l] = std::sqrt(x[l]);
  return r;
#endif
}

// field `off` of 8 rows of an array of structs `stride` floats wide: {base[row[l] * stride + off]}
static inline v8f gather8(const float* base, const int64_t* row, int64_t stride, int64_t off) {
  return v8f{base[row[0] * stride + off], base[row[1] * stride + off], base[row[2] * stride + off],
             base[row[3] * stride + off], base[row[4] * stride + off], base[row[5] * stride + off],
             base[row[6] * stride + off], base[row[7] * stride + off]};
}
