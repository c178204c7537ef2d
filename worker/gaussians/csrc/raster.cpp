// Tiled CPU rasterizer for 3D Gaussian splatting: binning, per-tile depth order, forward, backward.
//
// Inputs are projected 2D gaussians (means2d in pixels, conic = inverse 2D covariance (a, b, c),
// colours, opacities, depths, per-axis pixel extents; extent 0 = culled). Semantics match gsplat and
// the pure-torch reference (_torch_impl.py):
//   alpha = min(0.99, o * exp(-0.5 (a dx^2 + c dy^2) - b dx dy)), skipped below 1/255;
//   a pixel stops before the gaussian that would take its transmittance to <= 1e-4.
// Pixel centres are at (x + 0.5, y + 0.5). Work is split over 16x16 tiles with OpenMP; inside a tile the
// 256 pixels are SIMD lanes and gaussians are the outer loop (front to back). The backward pass keeps one
// gradient buffer per thread (no atomics) and reduces them at the end.
#include <torch/extension.h>

#include <omp.h>

#include "simd.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

// Threads for our parallel regions, independent of torch's intra-op setting (torch ops run best with one
// thread on a small shared machine; these kernels scale over tiles).
int g_threads = 0;
int threads() { return g_threads > 0 ? g_threads : omp_get_max_threads(); }

namespace {

constexpr int TILE = 16;
constexpr int NPIX = TILE * TILE;
constexpr float ALPHA_MIN = 1.0f / 255.0f;
constexpr float ALPHA_MAX = 0.99f;
constexpr float T_MIN = 1e-4f;

// A float's bits as an unsigned key with the same order (negatives flipped whole, positives' sign bit set).
static inline uint32_t float_key(float x) {
  uint32_t u;
  std::memcpy(&u, &x, sizeof(u));
  return u ^ ((u >> 31) ? 0xffffffffu : 0x80000000u);
}

// ids in ascending key order, ties in their input order: a stable LSD radix sort, 11 bits a pass, passes where
// every key shares the digit skipped. Given ids in ascending order it equals std::sort by (key, id); binning
// with it took 4.3 ms a step instead of 7.9 on 84k gaussians (docs/benchmarks/kernels). Each pass counts and
// scatters in parallel over contiguous chunks, chunk c's keys of a digit placed after those of chunks < c, which
// keeps it stable.
std::vector<int32_t> sort_by_key(std::vector<uint32_t>& key, std::vector<int32_t>& ids) {
  constexpr int BITS = 11, RADIX = 1 << BITS;
  const size_t n = key.size();
  const int nc = static_cast<int>(std::max<size_t>(1, std::min<size_t>(threads(), n / 16384)));
  std::vector<uint32_t> key2(n);
  std::vector<int32_t> ids2(n);
  std::vector<uint32_t> hist(static_cast<size_t>(nc) * RADIX);
  for (int shift = 0; shift < 32; shift += BITS) {
#pragma omp parallel for schedule(static, 1) num_threads(nc)
    for (int c = 0; c < nc; ++c) {
      uint32_t* h = hist.data() + static_cast<size_t>(c) * RADIX;
      std::fill(h, h + RADIX, 0u);
      for (size_t i = n * c / nc, hi = n * (c + 1) / nc; i < hi; ++i) h[(key[i] >> shift) & (RADIX - 1)]++;
    }
    if (n == 0) break;
    const uint32_t d0 = (key[0] >> shift) & (RADIX - 1);
    uint32_t same = 0;
    for (int c = 0; c < nc; ++c) same += hist[static_cast<size_t>(c) * RADIX + d0];
    if (same == n) continue;  // one digit: nothing moves
    uint32_t sum = 0;
    for (int b = 0; b < RADIX; ++b)
      for (int c = 0; c < nc; ++c) {
        uint32_t& h = hist[static_cast<size_t>(c) * RADIX + b];
        const uint32_t cnt = h;
        h = sum;
        sum += cnt;
      }
#pragma omp parallel for schedule(static, 1) num_threads(nc)
    for (int c = 0; c < nc; ++c) {
      uint32_t* h = hist.data() + static_cast<size_t>(c) * RADIX;
      for (size_t i = n * c / nc, hi = n * (c + 1) / nc; i < hi; ++i) {
        const uint32_t dst = h[(key[i] >> shift) & (RADIX - 1)]++;
        key2[dst] = key[i];
        ids2[dst] = ids[i];
      }
    }
    key.swap(key2);
    ids.swap(ids2);
  }
  return ids;
}

struct Bins {
  int tiles_x, tiles_y;
  torch::Tensor offsets;  // [T+1] int32
  torch::Tensor ids;      // [M] int32, per tile front to back
};

// tile_on: nullptr, or one byte a tile (0 = the tile is not rendered: its list stays empty)
Bins bin_gaussians(const torch::Tensor& means2d, const torch::Tensor& depths, const torch::Tensor& extents,
                   int width, int height, const uint8_t* tile_on) {
  const int64_t n = means2d.size(0);
  const int tx = (width + TILE - 1) / TILE, ty = (height + TILE - 1) / TILE;
  const int ntiles = tx * ty;
  const float* m = means2d.data_ptr<float>();
  const float* d = depths.data_ptr<float>();
  const float* e = extents.data_ptr<float>();

  // visible gaussians and their tile rectangles, found in parallel over chunks of the input and compacted in
  // input order (the sort's ties keep it)
  std::vector<int32_t> rect(4 * n);
  std::vector<uint8_t> on(n);
  const int nin = std::max(1, std::min<int>(8 * threads(), static_cast<int>(n / 4096) + 1));
  std::vector<int64_t> nvis(nin + 1, 0);
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads())
  for (int c = 0; c < nin; ++c) {
    int64_t cnt = 0;
    for (int64_t i = n * c / nin, hi = n * (c + 1) / nin; i < hi; ++i) {
      const float ex = e[2 * i], ey = e[2 * i + 1];
      on[i] = 0;
      if (!(ex > 0.f && ey > 0.f)) continue;
      const float mx = m[2 * i], my = m[2 * i + 1];
      int x0 = static_cast<int>(std::floor((mx - ex) / TILE)), x1 = static_cast<int>(std::floor((mx + ex) / TILE));
      int y0 = static_cast<int>(std::floor((my - ey) / TILE)), y1 = static_cast<int>(std::floor((my + ey) / TILE));
      x0 = std::max(x0, 0); y0 = std::max(y0, 0); x1 = std::min(x1, tx - 1); y1 = std::min(y1, ty - 1);
      if (x0 > x1 || y0 > y1) continue;
      rect[4 * i] = x0; rect[4 * i + 1] = y0; rect[4 * i + 2] = x1; rect[4 * i + 3] = y1;
      on[i] = 1;
      ++cnt;
    }
    nvis[c + 1] = cnt;
  }
  for (int c = 0; c < nin; ++c) nvis[c + 1] += nvis[c];
  std::vector<int32_t> vis(nvis[nin]);
  std::vector<uint32_t> key(nvis[nin]);
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads())
  for (int c = 0; c < nin; ++c) {
    int64_t j = nvis[c];
    for (int64_t i = n * c / nin, hi = n * (c + 1) / nin; i < hi; ++i)
      if (on[i]) {
        vis[j] = static_cast<int32_t>(i);
        key[j++] = float_key(d[i]);
      }
  }
  const std::vector<int32_t> order = sort_by_key(key, vis);
  const int64_t nv = static_cast<int64_t>(order.size());
  // the rectangles in depth order: both passes below read them in sequence, not at the gaussians' addresses
  std::vector<int32_t> srect(4 * nv);
#pragma omp parallel for schedule(static) num_threads(threads())
  for (int64_t k = 0; k < nv; ++k) std::memcpy(&srect[4 * k], &rect[4 * order[k]], 4 * sizeof(int32_t));

  // counting sort into tiles, in depth order, parallel over chunks of the depth-sorted list (more chunks than
  // threads, dynamically scheduled, so a descheduled thread on a shared machine does not stall the rest)
  const int nchunks = std::max(1, std::min<int>(8 * threads(), static_cast<int>(nv / 256) + 1));
  std::vector<int32_t> counts(static_cast<size_t>(nchunks) * ntiles, 0);
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads())
  for (int t = 0; t < nchunks; ++t) {
    const int64_t lo = nv * t / nchunks, hi = nv * (t + 1) / nchunks;
    int32_t* c = counts.data() + static_cast<size_t>(t) * ntiles;
    for (int64_t k = lo; k < hi; ++k) {
      const int32_t* r = srect.data() + 4 * k;
      for (int y = r[1]; y <= r[3]; ++y)
        for (int x = r[0]; x <= r[2]; ++x)
          if (!tile_on || tile_on[y * tx + x]) c[y * tx + x]++;
    }
  }
  auto offsets = torch::empty({ntiles + 1}, torch::kInt32);
  int32_t* off = offsets.data_ptr<int32_t>();
  std::vector<int32_t> start(static_cast<size_t>(nchunks) * ntiles);
  int64_t total = 0;
  for (int tile = 0; tile < ntiles; ++tile) {
    off[tile] = static_cast<int32_t>(total);
    for (int t = 0; t < nchunks; ++t) {
      start[static_cast<size_t>(t) * ntiles + tile] = static_cast<int32_t>(total);
      total += counts[static_cast<size_t>(t) * ntiles + tile];
    }
  }
  off[ntiles] = static_cast<int32_t>(total);
  TORCH_CHECK(total < (int64_t(1) << 31), "too many gaussian-tile pairs");
  auto ids = torch::empty({total}, torch::kInt32);
  int32_t* idp = ids.data_ptr<int32_t>();
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads())
  for (int t = 0; t < nchunks; ++t) {
    const int64_t lo = nv * t / nchunks, hi = nv * (t + 1) / nchunks;
    int32_t* s = start.data() + static_cast<size_t>(t) * ntiles;
    for (int64_t k = lo; k < hi; ++k) {
      const int32_t g = order[k];
      const int32_t* r = srect.data() + 4 * k;
      for (int y = r[1]; y <= r[3]; ++y)
        for (int x = r[0]; x <= r[2]; ++x)
          if (!tile_on || tile_on[y * tx + x]) idp[s[y * tx + x]++] = g;
    }
  }
  return {tx, ty, offsets, ids};
}

}  // namespace

// The lane sums of eight vectors, as one vector: {sum a, sum b, ..., sum h}. Ten one-vector sums were ~80
// instructions a gaussian-tile pair in the backward pass; this is nine for eight of them.
static inline v8f hsum8(v8f a, v8f b, v8f c, v8f d, v8f e, v8f f, v8f g, v8f h) {
#if defined(__AVX__)
  const __m256 u0 = _mm256_hadd_ps(_mm256_hadd_ps((__m256)a, (__m256)b), _mm256_hadd_ps((__m256)c, (__m256)d));
  const __m256 u1 = _mm256_hadd_ps(_mm256_hadd_ps((__m256)e, (__m256)f), _mm256_hadd_ps((__m256)g, (__m256)h));
  return (v8f)_mm256_add_ps(_mm256_permute2f128_ps(u0, u1, 0x20), _mm256_permute2f128_ps(u0, u1, 0x31));
#else
  return v8f{hsum(a), hsum(b), hsum(c), hsum(d), hsum(e), hsum(f), hsum(g), hsum(h)};
#endif
}

constexpr int NV = NPIX / 8;  // vectors per tile: row r, half h -> 2 r + h

// rows [r0, r1] and halves [h0, h1] of the tile that the gaussian's box may touch (0.5 px margin)
static inline bool tile_span(float mx, float my, float ex, float ey, int x0, int y0, int& r0, int& r1, int& h0,
                             int& h1) {
  const float lo_y = my - ey - 0.5f - static_cast<float>(y0) - 0.5f;
  const float hi_y = my + ey + 0.5f - static_cast<float>(y0) - 0.5f;
  r0 = std::max(0, static_cast<int>(std::ceil(lo_y)));
  r1 = std::min(TILE - 1, static_cast<int>(std::floor(hi_y)));
  const float lo_x = mx - ex - 0.5f - static_cast<float>(x0) - 0.5f;
  const float hi_x = mx + ex + 0.5f - static_cast<float>(x0) - 0.5f;
  h0 = lo_x > 7.0f ? 1 : 0;
  h1 = hi_x < 8.0f ? 0 : 1;
  return r0 <= r1 && h0 <= h1 && hi_x >= 0.f && lo_x <= 15.f;
}

// Lanes of a mask (0 or -1 each) as bits.
static inline uint32_t mask_bits(v8i m) {
#if defined(__AVX__)
  return static_cast<uint32_t>(_mm256_movemask_ps((__m256)m));
#else
  uint32_t bits = 0;
  for (int l = 0; l < 8; ++l) bits |= (m[l] ? 1u : 0u) << l;
  return bits;
#endif
}

// bit i of the low 16 to bit 2 i
static inline uint32_t spread16(uint32_t x) {
  x &= 0xffffu;
  x = (x | (x << 8)) & 0x00ff00ffu;
  x = (x | (x << 4)) & 0x0f0f0f0fu;
  x = (x | (x << 2)) & 0x33333333u;
  x = (x | (x << 1)) & 0x55555555u;
  return x;
}

// One cache line per gaussian: what a gaussian-tile pair reads, gathered once per pass so that a pair costs one
// line fetch (prefetched PF pairs ahead in the tile's list) instead of five, and the per-gaussian alpha bound
// k2 = 2 ln(255 o) is computed once instead of per pair. The lists visit gaussians in depth order, i.e. at
// random addresses: the first load of a gaussian's data was the forward pass's hottest instruction (perf).
struct alignas(64) Rec {
  float mx, my, ex, ey, a, b, c, o, r, g, bb, k2, pad[4];
};
constexpr int PF = 8;

// The tile's vectors (bit 2 row + half) that one gaussian's ellipse {alpha >= 1/255} may touch: tile_span's rows
// and halves, and per row the halves that the ellipse's exact span on that row crosses (0.5 px margin; k2 =
// 2 ln(255 o), conic (a, b, c)), for all 16 rows at once in vector lanes. A pair then visits the set bits of one
// word instead of branching on its geometry per row and half.
static inline uint32_t span_mask(const Rec& q, int x0, int y0) {
  int r0, r1, h0, h1;
  if (!tile_span(q.mx, q.my, q.ex, q.ey, x0, y0, r0, r1, h0, h1)) return 0;
  const v8f lane = v8f{0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f};
  const float ia = 1.f / q.a, fx = q.mx - static_cast<float>(x0);
  uint32_t in0 = 0, in1 = 0;
  for (int j = 0; j < 2; ++j) {
    const v8f dy = lane + (static_cast<float>(y0 + 8 * j) - q.my);
    const v8f disc = q.b * q.b * dy * dy - q.a * (q.c * dy * dy - q.k2);
    const v8f sq = vsqrt(vmax(disc, splat(0.f)));
    const v8f xl = fx + (-q.b * dy - sq) * ia - 0.5f;
    const v8f xr = fx + (-q.b * dy + sq) * ia + 0.5f;
    const v8i ok = disc >= 0.f;
    in0 |= mask_bits(ok & (xl <= 7.5f) & (xr >= 0.5f)) << (8 * j);
    in1 |= mask_bits(ok & (xr >= 8.5f) & (xl <= 15.5f)) << (8 * j);
  }
  const uint32_t rows = ((2u << r1) - 1u) & ~((1u << r0) - 1u);
  in0 = h0 == 0 ? in0 & rows : 0u;
  in1 = h1 == 1 ? in1 & rows : 0u;
  return spread16(in0) | spread16(in1) << 1;
}

static void pack_records(Rec* rec, const float* m, const float* ext, const float* cn, const float* op,
                         const float* col, int64_t n) {
#pragma omp parallel for schedule(static) num_threads(threads())
  for (int64_t i = 0; i < n; ++i) {
    Rec& q = rec[i];
    q.mx = m[2 * i]; q.my = m[2 * i + 1]; q.ex = ext[2 * i]; q.ey = ext[2 * i + 1];
    q.a = cn[3 * i]; q.b = cn[3 * i + 1]; q.c = cn[3 * i + 2]; q.o = op[i];
    q.r = col[3 * i]; q.g = col[3 * i + 1]; q.bb = col[3 * i + 2];
    q.k2 = 2.f * std::log(std::max(255.f * q.o, 1.f)) * 1.001f + 1e-4f;
  }
}

// Returns image [H,W,3], final_T [H,W], last [H,W] (index into ids of the last contributor, or start-1),
// tile offsets [T+1], ids [M], seconds spent [binning+sort, rasterization] (float64 [2]), and for the backward
// pass: each pair's span mask (int32 [M]; 0 past where its tile's pixels all stopped) and the gaussians' records
// (float32 [N,16]). The backward reads them instead of recomputing them: the span masks' square roots and the
// records' gather were 16 % and 6 % of its time on lego (docs/benchmarks/kernels). tile_mask: empty
// (every tile), or uint8 [tiles_y * tiles_x] where 0 leaves a tile unrendered (its pixels the background, T = 1,
// no pairs), so that the backward pass skips it too.
std::vector<torch::Tensor> rasterize_forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor colors,
                                             torch::Tensor opacities, torch::Tensor depths, torch::Tensor extents,
                                             torch::Tensor background, int64_t width, int64_t height,
                                             torch::Tensor tile_mask) {
  TORCH_CHECK(means2d.dtype() == torch::kFloat32, "float32 expected");
  means2d = means2d.contiguous(); conics = conics.contiguous(); colors = colors.contiguous();
  opacities = opacities.contiguous(); depths = depths.contiguous(); extents = extents.contiguous();
  background = background.contiguous();
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const double t0 = omp_get_wtime();
  const uint8_t* tile_on = nullptr;
  if (tile_mask.defined() && tile_mask.numel() > 0) {
    TORCH_CHECK(tile_mask.dtype() == torch::kUInt8, "tile_mask: uint8 expected");
    TORCH_CHECK(tile_mask.numel() == static_cast<int64_t>(((W + TILE - 1) / TILE) * ((H + TILE - 1) / TILE)),
                "tile_mask: one byte a 16x16 tile expected");
    tile_mask = tile_mask.contiguous();
    tile_on = tile_mask.data_ptr<uint8_t>();
  }
  Bins bins = bin_gaussians(means2d, depths, extents, W, H, tile_on);
  const double t1 = omp_get_wtime();
  auto image = torch::empty({H, W, 3}, torch::kFloat32);
  auto final_t = torch::empty({H, W}, torch::kFloat32);
  auto last = torch::empty({H, W}, torch::kInt32);
  auto records = torch::empty({means2d.size(0), static_cast<int64_t>(sizeof(Rec) / sizeof(float))}, torch::kFloat32);
  Rec* rec = reinterpret_cast<Rec*>(records.data_ptr<float>());
  TORCH_CHECK(reinterpret_cast<uintptr_t>(rec) % alignof(Rec) == 0, "records: unaligned allocation");
  pack_records(rec, means2d.data_ptr<float>(), extents.data_ptr<float>(), conics.data_ptr<float>(),
               opacities.data_ptr<float>(), colors.data_ptr<float>(), means2d.size(0));
  const float* bg = background.data_ptr<float>();
  const int32_t* off = bins.offsets.data_ptr<int32_t>();
  const int32_t* ids = bins.ids.data_ptr<int32_t>();
  float* img = image.data_ptr<float>();
  float* ft = final_t.data_ptr<float>();
  int32_t* lst = last.data_ptr<int32_t>();
  auto masks = torch::empty({bins.ids.numel()}, torch::kInt32);
  uint32_t* mk = reinterpret_cast<uint32_t*>(masks.data_ptr<int32_t>());
  const int ntiles = bins.tiles_x * bins.tiles_y;
  const int tiles_x = bins.tiles_x;

#pragma omp parallel for schedule(dynamic, 1) num_threads(threads())
  for (int tile = 0; tile < ntiles; ++tile) {
    v8f T[NV], CR[NV], CG[NV], CB[NV], LK[NV];
    v8i ACT[NV];
    const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
    const v8f lane = v8f{0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f};
    const v8f pxh[2] = {lane + static_cast<float>(x0), lane + static_cast<float>(x0 + 8)};
    // bit v: vector v has a pixel still taking colour. A vector whose pixels all stopped (or lie outside the
    // image) is skipped, not evaluated with an all-false mask: the lists run on past it for the tile's other
    // pixels (an object's edge against the background).
    uint32_t live = 0;
    for (int v = 0; v < NV; ++v) {
      T[v] = splat(1.f); CR[v] = CG[v] = CB[v] = splat(0.f); LK[v] = splat(-1.f);
      const int y = y0 + v / 2;
      const v8f xs = pxh[v & 1] - 0.5f;
      ACT[v] = (xs < static_cast<float>(W)) & splati(y < H ? -1 : 0);
      if (any(ACT[v])) live |= 1u << v;
    }
    const int s = off[tile], e = off[tile + 1];
    int k = s;
    for (; k < e && live; ++k) {
      if (k + PF < e) __builtin_prefetch(&rec[ids[k + PF]]);
      const Rec& q = rec[ids[k]];
      const uint32_t span = span_mask(q, x0, y0);
      mk[k] = span;
      uint32_t todo = span & live;
      if (!todo) continue;
      const float mx = q.mx, my = q.my;
      const float a = q.a, b = q.b, c = q.c, o = q.o, r = q.r, gg = q.g, bb = q.bb;
      const v8f kf = splat(static_cast<float>(k - s));
      do {
        const int v = __builtin_ctz(todo);
        todo &= todo - 1;
        const float dy = static_cast<float>(y0 + (v >> 1)) + 0.5f - my;
        const float cdy = -0.5f * c * dy * dy;
        const v8f dx = pxh[v & 1] - mx;
        const v8f power = -0.5f * a * dx * dx - b * dy * dx + cdy;
        const v8f alpha = vmin(splat(ALPHA_MAX), o * vexp_le88(vmin(power, splat(0.f))));
        const v8i valid = (power <= 0.f) & (alpha >= ALPHA_MIN) & ACT[v];
        const v8f next_t = T[v] * (1.f - alpha);
        const v8i term = valid & (next_t <= T_MIN);
        const v8i contrib = valid & ~term;
        const v8f w = contrib ? alpha * T[v] : splat(0.f);
        CR[v] += w * r; CG[v] += w * gg; CB[v] += w * bb;
        T[v] = contrib ? next_t : T[v];
        LK[v] = contrib ? kf : LK[v];
        ACT[v] = ACT[v] & ~term;
        // a vector's bit clears without a branch on the pixel maths (3-7 % of this pass)
        live &= ~(static_cast<uint32_t>(mask_bits(ACT[v]) == 0) << v);
      } while (todo);
    }
    std::fill(mk + k, mk + e, 0u);  // pairs behind every pixel's last contributor: the backward never reaches them
    for (int v = 0; v < NV; ++v) {
      const int y = y0 + v / 2;
      if (y >= H) continue;
      for (int l = 0; l < 8; ++l) {
        const int x = x0 + 8 * (v & 1) + l;
        if (x >= W) continue;
        const int pix = y * W + x;
        img[3 * pix] = CR[v][l] + T[v][l] * bg[0];
        img[3 * pix + 1] = CG[v][l] + T[v][l] * bg[1];
        img[3 * pix + 2] = CB[v][l] + T[v][l] * bg[2];
        ft[pix] = T[v][l];
        lst[pix] = s + static_cast<int>(LK[v][l]);
      }
    }
  }
  auto times = torch::empty({2}, torch::kFloat64);
  times.data_ptr<double>()[0] = t1 - t0;
  times.data_ptr<double>()[1] = omp_get_wtime() - t1;
  return {image, final_t, last, bins.offsets, bins.ids, times, masks, records};
}

// Returns grad means2d [N,2], conics [N,3], colors [N,3], opacities [N], background [3]. (AbsGS's per-pixel
// |dL/dmean2d| sum was computed here too and never used: growth ranked by it lost on fox, and
// dropping it took 5-14 % off this pass.)
std::vector<torch::Tensor> rasterize_backward(torch::Tensor records, torch::Tensor background, torch::Tensor offsets,
                                              torch::Tensor ids, torch::Tensor masks, torch::Tensor final_t,
                                              torch::Tensor last, torch::Tensor grad_image, int64_t width,
                                              int64_t height) {
  TORCH_CHECK(records.is_contiguous() && records.dtype() == torch::kFloat32 &&
                  records.size(1) == static_cast<int64_t>(sizeof(Rec) / sizeof(float)),
              "records: the forward pass's expected");
  TORCH_CHECK(masks.numel() == ids.numel(), "masks: the forward pass's expected (one a pair)");
  background = background.contiguous();
  grad_image = grad_image.contiguous().to(torch::kFloat32);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const int64_t n = records.size(0);
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  const int ntiles = tiles_x * tiles_y;
  constexpr int NG = 9;  // mx, my, a, b, c, o, r, g, b
  const int nthreads = std::max(1, threads());
  // Per-thread gradient rows, kept between calls and all zero between them (the reduction below zeroes what it
  // reads), instead of 10-29 MB allocated and zeroed every call at 140k-400k gaussians on 2 threads.
  // (thread_local: the caller's; inside the parallel regions the name would be each OpenMP thread's own)
  static thread_local std::vector<float> caller_buf;
  const size_t need = static_cast<size_t>(nthreads) * n * NG;
  if (caller_buf.size() < need) caller_buf.resize(need, 0.f);
  float* const buf = caller_buf.data();
  std::vector<double> gbg(static_cast<size_t>(nthreads) * 3, 0.0);

  const Rec* rec = reinterpret_cast<const Rec*>(records.data_ptr<float>());
  const uint32_t* mk = reinterpret_cast<const uint32_t*>(masks.data_ptr<int32_t>());
  const float* bg = background.data_ptr<float>();
  const int32_t* off = offsets.data_ptr<int32_t>();
  const int32_t* idp = ids.data_ptr<int32_t>();
  const float* ft = final_t.data_ptr<float>();
  const int32_t* lst = last.data_ptr<int32_t>();
  const float* gi = grad_image.data_ptr<float>();

#pragma omp parallel num_threads(nthreads)
  {
    const int t = omp_get_thread_num();
    float* G = buf + static_cast<size_t>(t) * n * NG;
    double* gb = gbg.data() + 3 * t;
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < ntiles; ++tile) {
      const int s = off[tile];
      const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
      v8f T[NV], SR[NV], SG[NV], SB[NV], DR[NV], DG[NV], DB[NV], LK[NV], BGD[NV];
      int kmax = s - 1;
      // the last contributor of each vector (relative to s; -1: none): a gaussian behind it is
      // invisible to all of that vector's pixels, so the vector is skipped instead of evaluated all-invalid
      int vlast[NV];
      for (int v = 0; v < NV; ++v) {
        SR[v] = SG[v] = SB[v] = splat(0.f);
        vlast[v] = -1;
        const int y = y0 + v / 2;
        for (int l = 0; l < 8; ++l) {
          const int x = x0 + 8 * (v & 1) + l;
          if (x >= W || y >= H) {
            T[v][l] = 1.f; DR[v][l] = DG[v][l] = DB[v][l] = 0.f; LK[v][l] = -1.f; BGD[v][l] = 0.f;
            continue;
          }
          const int pix = y * W + x;
          const float tf = ft[pix];
          const float d0 = gi[3 * pix], d1 = gi[3 * pix + 1], d2 = gi[3 * pix + 2];
          T[v][l] = tf; DR[v][l] = d0; DG[v][l] = d1; DB[v][l] = d2;
          LK[v][l] = static_cast<float>(lst[pix] - s);
          BGD[v][l] = tf * (bg[0] * d0 + bg[1] * d1 + bg[2] * d2);
          kmax = std::max(kmax, lst[pix]);
          vlast[v] = std::max(vlast[v], lst[pix] - s);
          gb[0] += tf * d0; gb[1] += tf * d1; gb[2] += tf * d2;
        }
      }
      v8i VL[4];  // vlast as vectors: the vectors a gaussian can still reach are one compare away
      for (int j = 0; j < 4; ++j)
        for (int l = 0; l < 8; ++l) VL[j][l] = vlast[8 * j + l];
      const v8f lane = v8f{0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f};
      const v8f pxh[2] = {lane + static_cast<float>(x0), lane + static_cast<float>(x0 + 8)};
      for (int k = kmax; k >= s; --k) {
        if (k - PF >= s) {
          __builtin_prefetch(&rec[idp[k - PF]]);
          __builtin_prefetch(G + static_cast<size_t>(idp[k - PF]) * NG, 1);
        }
        const int g = idp[k];
        const Rec& q = rec[g];
        const int kk = k - s;
        // vectors whose last contributor is at or behind k, and that the gaussian's ellipse may touch: else the
        // sums are zero and its gradient row is not touched
        const v8i kv = splati(kk);
        uint32_t todo = mask_bits(kv <= VL[0]) | mask_bits(kv <= VL[1]) << 8 | mask_bits(kv <= VL[2]) << 16 |
                        mask_bits(kv <= VL[3]) << 24;
        if (!todo) continue;
        todo &= mk[k];
        if (!todo) continue;
        const float mx = q.mx, my = q.my;
        const float a = q.a, b = q.b, c = q.c, o = q.o, r = q.r, gg = q.g, bb = q.bb;
        const v8f kf = splat(static_cast<float>(kk));
        v8f s_mx = splat(0.f), s_my = s_mx, s_a = s_mx, s_b = s_mx, s_c = s_mx, s_o = s_mx, s_r = s_mx,
            s_g = s_mx, s_bb = s_mx;
        const v8f zero = splat(0.f);
        do {
          const int v = __builtin_ctz(todo);
          todo &= todo - 1;
          const float dyf = static_cast<float>(y0 + (v >> 1)) + 0.5f - my;
          const v8f dy = splat(dyf);
          const float cdy = -0.5f * c * dyf * dyf;
          const v8f dx = pxh[v & 1] - mx;
          const v8f power = -0.5f * a * dx * dx - b * dyf * dx + cdy;
          const v8f ex = vexp_le88(vmin(power, zero));
          const v8f raw = o * ex;
          const v8f alpha = vmin(splat(ALPHA_MAX), raw);
          const v8i valid = (power <= 0.f) & (alpha >= ALPHA_MIN) & (kf <= LK[v]);
          const v8f one_m = 1.f - alpha;
          const v8f tb = valid ? T[v] / one_m : T[v];
          const v8f w = valid ? alpha * tb : zero;
          s_r += w * DR[v]; s_g += w * DG[v]; s_bb += w * DB[v];
          const v8f dla = tb * ((r - SR[v]) * DR[v] + (gg - SG[v]) * DG[v] + (bb - SB[v]) * DB[v]) -
                          BGD[v] / one_m;
          const v8f dl_dalpha = valid ? dla : zero;
          SR[v] = valid ? alpha * r + one_m * SR[v] : SR[v];
          SG[v] = valid ? alpha * gg + one_m * SG[v] : SG[v];
          SB[v] = valid ? alpha * bb + one_m * SB[v] : SB[v];
          T[v] = tb;
          const v8i live = valid & (raw <= ALPHA_MAX);
          const v8f dpow = live ? alpha * dl_dalpha : zero;
          s_o += live ? ex * dl_dalpha : zero;
          const v8f gmx = dpow * (a * dx + b * dy), gmy = dpow * (b * dx + c * dy);
          s_mx += gmx; s_my += gmy;
          s_a += -0.5f * dpow * dx * dx;
          s_b += -dpow * dx * dy;
          s_c += -0.5f * dpow * dy * dy;
        } while (todo);
        float* out = G + static_cast<size_t>(g) * NG;
        v8f acc;
        std::memcpy(&acc, out, sizeof(acc));
        acc += hsum8(s_mx, s_my, s_a, s_b, s_c, s_o, s_r, s_g);
        std::memcpy(out, &acc, sizeof(acc));
        out[8] += hsum(s_bb);
      }
    }
  }
  auto g_means = torch::empty({n, 2}, torch::kFloat32);
  auto g_conics = torch::empty({n, 3}, torch::kFloat32);
  auto g_colors = torch::empty({n, 3}, torch::kFloat32);
  auto g_opac = torch::empty({n}, torch::kFloat32);
  float* gm = g_means.data_ptr<float>();
  float* gc = g_conics.data_ptr<float>();
  float* gcol = g_colors.data_ptr<float>();
  float* go = g_opac.data_ptr<float>();
#pragma omp parallel for schedule(dynamic, 4096) num_threads(nthreads)
  for (int64_t i = 0; i < n; ++i) {
    float acc[NG] = {0};
    for (int t = 0; t < nthreads; ++t) {
      float* q = buf + (static_cast<size_t>(t) * n + i) * NG;
      for (int j = 0; j < NG; ++j) acc[j] += q[j];
      std::fill(q, q + NG, 0.f);
    }
    gm[2 * i] = acc[0]; gm[2 * i + 1] = acc[1];
    gc[3 * i] = acc[2]; gc[3 * i + 1] = acc[3]; gc[3 * i + 2] = acc[4];
    go[i] = acc[5];
    gcol[3 * i] = acc[6]; gcol[3 * i + 1] = acc[7]; gcol[3 * i + 2] = acc[8];
  }
  auto g_bg = torch::zeros({3}, torch::kFloat32);
  for (int t = 0; t < nthreads; ++t)
    for (int ch = 0; ch < 3; ++ch) g_bg.data_ptr<float>()[ch] += static_cast<float>(gbg[3 * t + ch]);
  return {g_means, g_conics, g_colors, g_opac, g_bg};
}

int64_t num_threads() { return threads(); }
void set_num_threads(int64_t n) { g_threads = static_cast<int>(n); }

// project.cpp
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats, torch::Tensor log_scales,
                                           torch::Tensor opacity_logits, torch::Tensor sh0, torch::Tensor shN,
                                           int64_t sh_degree, torch::Tensor viewmat, double fx, double fy,
                                           double cx, double cy, int64_t W, int64_t H, double near, double blur);
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor log_scales,
                                            torch::Tensor opacity_logits, torch::Tensor sh0, torch::Tensor shN,
                                            int64_t sh_degree, torch::Tensor viewmat, double fx, double fy,
                                            double cx, double cy, int64_t W, int64_t H, double near, double blur,
                                            torch::Tensor colors, torch::Tensor opacities, torch::Tensor extents,
                                            torch::Tensor g_means2d, torch::Tensor g_conics, torch::Tensor g_colors,
                                            torch::Tensor g_opac);
void adam_step(torch::Tensor param, torch::Tensor grad, torch::Tensor m, torch::Tensor v, double lr, double b1,
               double b2, double eps, int64_t t);
// loss.cpp
std::vector<torch::Tensor> l1_ssim_loss(torch::Tensor pred, torch::Tensor gt, double ssim_weight);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, mod) {
  mod.def("rasterize_forward", &rasterize_forward, "tiled gaussian rasterizer, forward", pybind11::arg("means2d"),
          pybind11::arg("conics"), pybind11::arg("colors"), pybind11::arg("opacities"), pybind11::arg("depths"),
          pybind11::arg("extents"), pybind11::arg("background"), pybind11::arg("width"), pybind11::arg("height"),
          pybind11::arg("tile_mask") = torch::empty({0}, torch::kUInt8));
  mod.def("rasterize_backward", &rasterize_backward, "tiled gaussian rasterizer, backward");
  mod.def("num_threads", &num_threads);
  mod.def("set_num_threads", &set_num_threads);
  mod.def("project_forward", &project_forward, "EWA projection + SH colour, forward");
  mod.def("project_backward", &project_backward, "EWA projection + SH colour, backward");
  mod.def("adam_step", &adam_step, "fused in-place Adam step");
  mod.def("l1_ssim_loss", &l1_ssim_loss, "(1-w) L1 + w (1 - SSIM) and its gradient");
}
