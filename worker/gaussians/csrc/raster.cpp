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

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

namespace {

constexpr int TILE = 16;
constexpr int NPIX = TILE * TILE;
constexpr float ALPHA_MIN = 1.0f / 255.0f;
constexpr float ALPHA_MAX = 0.99f;
constexpr float T_MIN = 1e-4f;

// exp for x <= 0, vectorisable (no calls, no branches): 2^n * p(r), |rel err| ~ 2e-7.
static inline float fast_exp(float x) {
  x = std::max(x, -87.0f);
  const float fn = std::floor(x * 1.44269504088896341f + 0.5f);
  const float r = x - fn * 0.693359375f + fn * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  int32_t bits = (static_cast<int32_t>(fn) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(float));
  return p * scale;
}

struct Bins {
  int tiles_x, tiles_y;
  torch::Tensor offsets;  // [T+1] int32
  torch::Tensor ids;      // [M] int32, per tile front to back
};

Bins bin_gaussians(const torch::Tensor& means2d, const torch::Tensor& depths, const torch::Tensor& extents,
                   int width, int height) {
  const int64_t n = means2d.size(0);
  const int tx = (width + TILE - 1) / TILE, ty = (height + TILE - 1) / TILE;
  const int ntiles = tx * ty;
  const float* m = means2d.data_ptr<float>();
  const float* d = depths.data_ptr<float>();
  const float* e = extents.data_ptr<float>();

  // visible gaussians and their tile rectangles
  std::vector<int32_t> rect(4 * n);
  std::vector<std::pair<float, int32_t>> order;
  order.reserve(n);
  for (int64_t i = 0; i < n; ++i) {
    const float ex = e[2 * i], ey = e[2 * i + 1];
    if (!(ex > 0.f && ey > 0.f)) continue;
    const float mx = m[2 * i], my = m[2 * i + 1];
    int x0 = static_cast<int>(std::floor((mx - ex) / TILE)), x1 = static_cast<int>(std::floor((mx + ex) / TILE));
    int y0 = static_cast<int>(std::floor((my - ey) / TILE)), y1 = static_cast<int>(std::floor((my + ey) / TILE));
    x0 = std::max(x0, 0); y0 = std::max(y0, 0); x1 = std::min(x1, tx - 1); y1 = std::min(y1, ty - 1);
    if (x0 > x1 || y0 > y1) continue;
    rect[4 * i] = x0; rect[4 * i + 1] = y0; rect[4 * i + 2] = x1; rect[4 * i + 3] = y1;
    order.emplace_back(d[i], static_cast<int32_t>(i));
  }
  std::sort(order.begin(), order.end(), [](const auto& a, const auto& b) {
    return a.first < b.first || (a.first == b.first && a.second < b.second);
  });
  const int64_t nv = static_cast<int64_t>(order.size());

  // counting sort into tiles, in depth order, parallel over chunks of the depth-sorted list
  const int nthreads = std::max(1, omp_get_max_threads());
  std::vector<int32_t> counts(static_cast<size_t>(nthreads) * ntiles, 0);
#pragma omp parallel num_threads(nthreads)
  {
    const int t = omp_get_thread_num();
    const int64_t lo = nv * t / nthreads, hi = nv * (t + 1) / nthreads;
    int32_t* c = counts.data() + static_cast<size_t>(t) * ntiles;
    for (int64_t k = lo; k < hi; ++k) {
      const int32_t* r = rect.data() + 4 * order[k].second;
      for (int y = r[1]; y <= r[3]; ++y)
        for (int x = r[0]; x <= r[2]; ++x) c[y * tx + x]++;
    }
  }
  auto offsets = torch::empty({ntiles + 1}, torch::kInt32);
  int32_t* off = offsets.data_ptr<int32_t>();
  std::vector<int32_t> start(static_cast<size_t>(nthreads) * ntiles);
  int64_t total = 0;
  for (int tile = 0; tile < ntiles; ++tile) {
    off[tile] = static_cast<int32_t>(total);
    for (int t = 0; t < nthreads; ++t) {
      start[static_cast<size_t>(t) * ntiles + tile] = static_cast<int32_t>(total);
      total += counts[static_cast<size_t>(t) * ntiles + tile];
    }
  }
  off[ntiles] = static_cast<int32_t>(total);
  TORCH_CHECK(total < (int64_t(1) << 31), "too many gaussian-tile pairs");
  auto ids = torch::empty({total}, torch::kInt32);
  int32_t* idp = ids.data_ptr<int32_t>();
#pragma omp parallel num_threads(nthreads)
  {
    const int t = omp_get_thread_num();
    const int64_t lo = nv * t / nthreads, hi = nv * (t + 1) / nthreads;
    int32_t* s = start.data() + static_cast<size_t>(t) * ntiles;
    for (int64_t k = lo; k < hi; ++k) {
      const int32_t g = order[k].second;
      const int32_t* r = rect.data() + 4 * g;
      for (int y = r[1]; y <= r[3]; ++y)
        for (int x = r[0]; x <= r[2]; ++x) idp[s[y * tx + x]++] = g;
    }
  }
  return {tx, ty, offsets, ids};
}

}  // namespace

// Returns image [H,W,3], final_T [H,W], last [H,W] (index into ids of the last contributor, or start-1),
// tile offsets [T+1], ids [M].
std::vector<torch::Tensor> rasterize_forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor colors,
                                             torch::Tensor opacities, torch::Tensor depths, torch::Tensor extents,
                                             torch::Tensor background, int64_t width, int64_t height) {
  TORCH_CHECK(means2d.dtype() == torch::kFloat32, "float32 expected");
  means2d = means2d.contiguous(); conics = conics.contiguous(); colors = colors.contiguous();
  opacities = opacities.contiguous(); depths = depths.contiguous(); extents = extents.contiguous();
  background = background.contiguous();
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  Bins bins = bin_gaussians(means2d, depths, extents, W, H);
  auto image = torch::empty({H, W, 3}, torch::kFloat32);
  auto final_t = torch::empty({H, W}, torch::kFloat32);
  auto last = torch::empty({H, W}, torch::kInt32);
  const float* m = means2d.data_ptr<float>();
  const float* cn = conics.data_ptr<float>();
  const float* col = colors.data_ptr<float>();
  const float* op = opacities.data_ptr<float>();
  const float* bg = background.data_ptr<float>();
  const int32_t* off = bins.offsets.data_ptr<int32_t>();
  const int32_t* ids = bins.ids.data_ptr<int32_t>();
  float* img = image.data_ptr<float>();
  float* ft = final_t.data_ptr<float>();
  int32_t* lst = last.data_ptr<int32_t>();
  const int ntiles = bins.tiles_x * bins.tiles_y;
  const int tiles_x = bins.tiles_x;

#pragma omp parallel for schedule(dynamic, 1)
  for (int tile = 0; tile < ntiles; ++tile) {
    alignas(64) float px[NPIX], py[NPIX], T[NPIX], cr[NPIX], cg[NPIX], cb[NPIX], act[NPIX], lk[NPIX];
    const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
    for (int p = 0; p < NPIX; ++p) {
      px[p] = static_cast<float>(x0 + p % TILE) + 0.5f;
      py[p] = static_cast<float>(y0 + p / TILE) + 0.5f;
      T[p] = 1.f; cr[p] = cg[p] = cb[p] = 0.f;
      act[p] = (x0 + p % TILE < W && y0 + p / TILE < H) ? 1.f : 0.f;
      lk[p] = -1.f;
    }
    const int s = off[tile], e = off[tile + 1];
    for (int k = s; k < e; ++k) {
      const int g = ids[k];
      const float mx = m[2 * g], my = m[2 * g + 1];
      const float a = cn[3 * g], b = cn[3 * g + 1], c = cn[3 * g + 2];
      const float o = op[g];
      const float r = col[3 * g], gg = col[3 * g + 1], bb = col[3 * g + 2];
      const float kf = static_cast<float>(k - s);
      float any = 0.f;
#pragma omp simd reduction(+ : any)
      for (int p = 0; p < NPIX; ++p) {
        const float dx = px[p] - mx, dy = py[p] - my;
        const float power = -0.5f * (a * dx * dx + c * dy * dy) - b * dx * dy;
        const float alpha = std::min(ALPHA_MAX, o * fast_exp(std::min(power, 0.f)));
        const bool valid = (power <= 0.f) && (alpha >= ALPHA_MIN) && (act[p] > 0.f);
        const float next_t = T[p] * (1.f - alpha);
        const bool term = valid && (next_t <= T_MIN);
        const bool contrib = valid && !term;
        const float w = contrib ? alpha * T[p] : 0.f;
        cr[p] += w * r; cg[p] += w * gg; cb[p] += w * bb;
        T[p] = contrib ? next_t : T[p];
        lk[p] = contrib ? kf : lk[p];
        act[p] = term ? 0.f : act[p];
        any += act[p];
      }
      if (any == 0.f) break;
    }
    for (int p = 0; p < NPIX; ++p) {
      const int x = x0 + p % TILE, y = y0 + p / TILE;
      if (x >= W || y >= H) continue;
      const int pix = y * W + x;
      img[3 * pix] = cr[p] + T[p] * bg[0];
      img[3 * pix + 1] = cg[p] + T[p] * bg[1];
      img[3 * pix + 2] = cb[p] + T[p] * bg[2];
      ft[pix] = T[p];
      lst[pix] = s + static_cast<int>(lk[p]);
    }
  }
  return {image, final_t, last, bins.offsets, bins.ids};
}

// Returns grad means2d [N,2], conics [N,3], colors [N,3], opacities [N], background [3],
// and the per-gaussian sum over pixels of |dL/dmean2d| (AbsGS-style densification statistic) [N].
std::vector<torch::Tensor> rasterize_backward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor colors,
                                              torch::Tensor opacities, torch::Tensor background,
                                              torch::Tensor offsets, torch::Tensor ids, torch::Tensor final_t,
                                              torch::Tensor last, torch::Tensor grad_image, int64_t width,
                                              int64_t height) {
  means2d = means2d.contiguous(); conics = conics.contiguous(); colors = colors.contiguous();
  opacities = opacities.contiguous(); background = background.contiguous();
  grad_image = grad_image.contiguous().to(torch::kFloat32);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const int64_t n = means2d.size(0);
  const int tiles_x = (W + TILE - 1) / TILE, tiles_y = (H + TILE - 1) / TILE;
  const int ntiles = tiles_x * tiles_y;
  constexpr int NG = 10;  // mx, my, a, b, c, o, r, g, b, |dmean|
  const int nthreads = std::max(1, omp_get_max_threads());
  std::vector<float> buf(static_cast<size_t>(nthreads) * n * NG, 0.f);
  std::vector<double> gbg(static_cast<size_t>(nthreads) * 3, 0.0);

  const float* m = means2d.data_ptr<float>();
  const float* cn = conics.data_ptr<float>();
  const float* col = colors.data_ptr<float>();
  const float* op = opacities.data_ptr<float>();
  const float* bg = background.data_ptr<float>();
  const int32_t* off = offsets.data_ptr<int32_t>();
  const int32_t* idp = ids.data_ptr<int32_t>();
  const float* ft = final_t.data_ptr<float>();
  const int32_t* lst = last.data_ptr<int32_t>();
  const float* gi = grad_image.data_ptr<float>();

#pragma omp parallel num_threads(nthreads)
  {
    const int t = omp_get_thread_num();
    float* G = buf.data() + static_cast<size_t>(t) * n * NG;
    double* gb = gbg.data() + 3 * t;
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < ntiles; ++tile) {
      const int s = off[tile], e = off[tile + 1];
      if (e <= s) {
        // background only: dL/dbg = T (=1) * dL/dC
        const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
        for (int p = 0; p < NPIX; ++p) {
          const int x = x0 + p % TILE, y = y0 + p / TILE;
          if (x >= W || y >= H) continue;
          const int pix = y * W + x;
          for (int ch = 0; ch < 3; ++ch) gb[ch] += ft[pix] * gi[3 * pix + ch];
        }
        continue;
      }
      alignas(64) float px[NPIX], py[NPIX], T[NPIX], Tf[NPIX], sr[NPIX], sg[NPIX], sb[NPIX], dr[NPIX],
          dg[NPIX], db[NPIX], lk[NPIX], bgdot[NPIX];
      const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
      int kmax = s - 1;
      for (int p = 0; p < NPIX; ++p) {
        const int x = x0 + p % TILE, y = y0 + p / TILE;
        px[p] = static_cast<float>(x) + 0.5f;
        py[p] = static_cast<float>(y) + 0.5f;
        sr[p] = sg[p] = sb[p] = 0.f;
        if (x >= W || y >= H) {
          T[p] = Tf[p] = 1.f; dr[p] = dg[p] = db[p] = 0.f; lk[p] = -1.f; bgdot[p] = 0.f;
          continue;
        }
        const int pix = y * W + x;
        T[p] = Tf[p] = ft[pix];
        dr[p] = gi[3 * pix]; dg[p] = gi[3 * pix + 1]; db[p] = gi[3 * pix + 2];
        lk[p] = static_cast<float>(lst[pix] - s);
        bgdot[p] = Tf[p] * (bg[0] * dr[p] + bg[1] * dg[p] + bg[2] * db[p]);
        kmax = std::max(kmax, lst[pix]);
        for (int ch = 0; ch < 3; ++ch) gb[ch] += ft[pix] * gi[3 * pix + ch];
      }
      for (int k = kmax; k >= s; --k) {
        const int g = idp[k];
        const float mx = m[2 * g], my = m[2 * g + 1];
        const float a = cn[3 * g], b = cn[3 * g + 1], c = cn[3 * g + 2];
        const float o = op[g];
        const float r = col[3 * g], gg = col[3 * g + 1], bb = col[3 * g + 2];
        const float kf = static_cast<float>(k - s);
        float s_mx = 0.f, s_my = 0.f, s_a = 0.f, s_b = 0.f, s_c = 0.f, s_o = 0.f, s_r = 0.f, s_g = 0.f,
              s_bb = 0.f, s_abs = 0.f;
#pragma omp simd reduction(+ : s_mx, s_my, s_a, s_b, s_c, s_o, s_r, s_g, s_bb, s_abs)
        for (int p = 0; p < NPIX; ++p) {
          const float dx = px[p] - mx, dy = py[p] - my;
          const float power = -0.5f * (a * dx * dx + c * dy * dy) - b * dx * dy;
          const float ex = fast_exp(std::min(power, 0.f));
          const float raw = o * ex;
          const float alpha = std::min(ALPHA_MAX, raw);
          const bool valid = (power <= 0.f) && (alpha >= ALPHA_MIN) && (kf <= lk[p]);
          const float one_m = 1.f - alpha;
          const float tb = valid ? T[p] / one_m : T[p];  // transmittance in front of this gaussian
          const float w = valid ? alpha * tb : 0.f;
          s_r += w * dr[p]; s_g += w * dg[p]; s_bb += w * db[p];
          const float dl_dalpha = valid ? tb * ((r - sr[p]) * dr[p] + (gg - sg[p]) * dg[p] + (bb - sb[p]) * db[p]) -
                                              bgdot[p] / one_m
                                        : 0.f;
          sr[p] = valid ? alpha * r + one_m * sr[p] : sr[p];
          sg[p] = valid ? alpha * gg + one_m * sg[p] : sg[p];
          sb[p] = valid ? alpha * bb + one_m * sb[p] : sb[p];
          T[p] = tb;
          const bool live = valid && (raw <= ALPHA_MAX);
          const float dpow = live ? alpha * dl_dalpha : 0.f;
          s_o += live ? ex * dl_dalpha : 0.f;
          const float gmx = dpow * (a * dx + b * dy), gmy = dpow * (b * dx + c * dy);
          s_mx += gmx; s_my += gmy;
          s_abs += std::fabs(gmx) + std::fabs(gmy);
          s_a += -0.5f * dpow * dx * dx;
          s_b += -dpow * dx * dy;
          s_c += -0.5f * dpow * dy * dy;
        }
        float* q = G + static_cast<size_t>(g) * NG;
        q[0] += s_mx; q[1] += s_my; q[2] += s_a; q[3] += s_b; q[4] += s_c; q[5] += s_o;
        q[6] += s_r; q[7] += s_g; q[8] += s_bb; q[9] += s_abs;
      }
    }
  }
  auto g_means = torch::empty({n, 2}, torch::kFloat32);
  auto g_conics = torch::empty({n, 3}, torch::kFloat32);
  auto g_colors = torch::empty({n, 3}, torch::kFloat32);
  auto g_opac = torch::empty({n}, torch::kFloat32);
  auto g_abs = torch::empty({n}, torch::kFloat32);
  float* gm = g_means.data_ptr<float>();
  float* gc = g_conics.data_ptr<float>();
  float* gcol = g_colors.data_ptr<float>();
  float* go = g_opac.data_ptr<float>();
  float* ga = g_abs.data_ptr<float>();
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < n; ++i) {
    float acc[NG] = {0};
    for (int t = 0; t < nthreads; ++t) {
      const float* q = buf.data() + (static_cast<size_t>(t) * n + i) * NG;
      for (int j = 0; j < NG; ++j) acc[j] += q[j];
    }
    gm[2 * i] = acc[0]; gm[2 * i + 1] = acc[1];
    gc[3 * i] = acc[2]; gc[3 * i + 1] = acc[3]; gc[3 * i + 2] = acc[4];
    go[i] = acc[5];
    gcol[3 * i] = acc[6]; gcol[3 * i + 1] = acc[7]; gcol[3 * i + 2] = acc[8];
    ga[i] = acc[9];
  }
  auto g_bg = torch::zeros({3}, torch::kFloat32);
  for (int t = 0; t < nthreads; ++t)
    for (int ch = 0; ch < 3; ++ch) g_bg.data_ptr<float>()[ch] += static_cast<float>(gbg[3 * t + ch]);
  return {g_means, g_conics, g_colors, g_opac, g_bg, g_abs};
}

int64_t num_threads() { return omp_get_max_threads(); }

PYBIND11_MODULE(TORCH_EXTENSION_NAME, mod) {
  mod.def("rasterize_forward", &rasterize_forward, "tiled gaussian rasterizer, forward");
  mod.def("rasterize_backward", &rasterize_backward, "tiled gaussian rasterizer, backward");
  mod.def("num_threads", &num_threads);
}
