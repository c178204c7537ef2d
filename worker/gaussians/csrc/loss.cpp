// Fused training loss (1 - w) * mean|x - y| + w * (1 - mean SSIM(x, y)) and its gradient wrt x in one call.
// SSIM exactly as worker.evaluate.ssim_map: 11-tap gaussian window (sigma 1.5), 'valid' convolution,
// C1 = 0.01^2, C2 = 0.03^2, mean over channels and the (H-10)×(W-10) map.
#include <torch/extension.h>

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <vector>

int threads();  // raster.cpp

namespace {

constexpr int KW = 11;

struct Window {
  float w[KW];
  Window() {
    float s = 0.f;
    for (int i = 0; i < KW; ++i) {
      const float x = static_cast<float>(i) - (KW - 1) / 2.0f;
      w[i] = std::exp(-(x * x) / (2.f * 1.5f * 1.5f));
      s += w[i];
    }
    for (float& v : w) v /= s;
  }
};

// Both blurs run over strips of STRIP output rows of one plane at a time, so a strip's intermediate rows stay in
// cache, and each loop is tap-outer, pixel-inner, which vectorises over x (the per-pixel tap sums and the
// scatter through memory did not; with the pointwise loops below, the loss went from 44 to 11 ms at 400²).
constexpr int STRIP = 16;

static inline void row_blur(const float* src, float* dst, int Wo, const Window& win) {  // dst[x] = sum_j w_j src[x+j]
#pragma omp simd
  for (int x = 0; x < Wo; ++x) dst[x] = win.w[0] * src[x];
  for (int j = 1; j < KW; ++j) {
    const float wj = win.w[j];
    const float* s = src + j;
#pragma omp simd
    for (int x = 0; x < Wo; ++x) dst[x] += wj * s[x];
  }
}

// valid blur of k planes at once: in [k][H][W] -> out [k][H-10][W-10] (horizontal then vertical)
void blur_valid(const float* in, float* out, int k, int H, int W, const Window& win) {
  const int Wo = W - KW + 1, Ho = H - KW + 1;
  const int nstrips = (Ho + STRIP - 1) / STRIP;
#pragma omp parallel num_threads(threads())
  {
    std::vector<float> rows(static_cast<size_t>(STRIP + KW - 1) * Wo);
#pragma omp for schedule(dynamic, 1)
    for (int job = 0; job < k * nstrips; ++job) {
      const int p = job / nstrips, y0 = (job % nstrips) * STRIP, y1 = std::min(Ho, y0 + STRIP);
      const float* plane = in + static_cast<size_t>(p) * H * W;
      for (int r = y0; r < y1 + KW - 1; ++r)
        row_blur(plane + static_cast<size_t>(r) * W, rows.data() + static_cast<size_t>(r - y0) * Wo, Wo, win);
      for (int y = y0; y < y1; ++y) {
        float* dst = out + (static_cast<size_t>(p) * Ho + y) * Wo;
        const float* s0 = rows.data() + static_cast<size_t>(y - y0) * Wo;
#pragma omp simd
        for (int x = 0; x < Wo; ++x) dst[x] = win.w[0] * s0[x];
        for (int j = 1; j < KW; ++j) {
          const float wj = win.w[j];
          const float* s = s0 + static_cast<size_t>(j) * Wo;
#pragma omp simd
          for (int x = 0; x < Wo; ++x) dst[x] += wj * s[x];
        }
      }
    }
  }
}

// transpose of blur_valid: in [k][H-10][W-10] -> out [k][H][W]
void blur_full(const float* in, float* out, int k, int H, int W, const Window& win) {
  const int Wo = W - KW + 1, Ho = H - KW + 1;
  const int nstrips = (H + STRIP - 1) / STRIP;
#pragma omp parallel num_threads(threads())
  {
    std::vector<float> col(static_cast<size_t>(Wo));
#pragma omp for schedule(dynamic, 1)
    for (int job = 0; job < k * nstrips; ++job) {
      const int p = job / nstrips, y0 = (job % nstrips) * STRIP, y1 = std::min(H, y0 + STRIP);
      for (int y = y0; y < y1; ++y) {
        // vertical transpose of one row, then its horizontal transpose (each output gets 11 vector adds)
        float* v = col.data();
        for (int x = 0; x < Wo; ++x) v[x] = 0.f;
        for (int j = 0; j < KW; ++j) {
          const int yo = y - j;
          if (yo < 0 || yo >= Ho) continue;
          const float wj = win.w[j];
          const float* s = in + (static_cast<size_t>(p) * Ho + yo) * Wo;
#pragma omp simd
          for (int x = 0; x < Wo; ++x) v[x] += wj * s[x];
        }
        float* dst = out + (static_cast<size_t>(p) * H + y) * W;
        for (int x = 0; x < W; ++x) dst[x] = 0.f;
        for (int j = 0; j < KW; ++j) {
          const float wj = win.w[j];
          float* d = dst + j;
#pragma omp simd
          for (int xo = 0; xo < Wo; ++xo) d[xo] += wj * v[xo];
        }
      }
    }
  }
}

// The per-channel pointwise loops run as jobs of (channel, CH-pixel chunk): one channel plane each, so a
// chunk's inner loop is contiguous and vectorises.
constexpr int64_t CH = 4096;
struct Chunk {
  int c;
  int64_t i0, i1;
};
static inline int64_t chunk_jobs(int64_t n) { return 3 * ((n + CH - 1) / CH); }
static inline Chunk chunk_of(int64_t job, int64_t n) {
  const int64_t i0 = (job / 3) * CH;
  return {static_cast<int>(job % 3), i0, std::min(n, i0 + CH)};
}

}  // namespace

// pred, gt: H×W×3 float32. Returns {loss [] float32, grad_pred H×W×3, l1 [], ssim []}.
std::vector<torch::Tensor> l1_ssim_loss(torch::Tensor pred, torch::Tensor gt, double ssim_weight) {
  pred = pred.contiguous(); gt = gt.contiguous();
  const int H = static_cast<int>(pred.size(0)), W = static_cast<int>(pred.size(1));
  TORCH_CHECK(pred.size(2) == 3 && gt.sizes() == pred.sizes(), "H×W×3 images of the same size expected");
  const float* X = pred.data_ptr<float>();
  const float* Y = gt.data_ptr<float>();
  auto grad = torch::empty({H, W, 3}, torch::kFloat32);
  float* G = grad.data_ptr<float>();
  const float w = static_cast<float>(ssim_weight);
  const size_t hw = static_cast<size_t>(H) * W;
  const float inv_n = 1.f / static_cast<float>(3 * hw);
  // the pointwise loops run over chunks with a float sum inside each (vectorised; a double running sum over
  // the whole image was one dependent chain) and a double sum across them
  const int64_t n3 = static_cast<int64_t>(3 * hw);
  double l1 = 0.0;
#pragma omp parallel for reduction(+ : l1) schedule(dynamic, 4) num_threads(threads())
  for (int64_t c0 = 0; c0 < n3; c0 += CH) {
    const int64_t c1 = std::min(n3, c0 + CH);
    float acc = 0.f;
    const float gpos = (1.f - w) * inv_n;
#pragma omp simd reduction(+ : acc)
    for (int64_t i = c0; i < c1; ++i) {
      const float d = X[i] - Y[i];
      acc += std::fabs(d);
      G[i] = d > 0.f ? gpos : (d < 0.f ? -gpos : 0.f);
    }
    l1 += acc;
  }
  l1 /= static_cast<double>(3 * hw);
  double ssim_mean = 0.0;
  if (w > 0.f && H >= KW && W >= KW) {
    static const Window win;
    const int Ho = H - KW + 1, Wo = W - KW + 1;
    const size_t ho_wo = static_cast<size_t>(Ho) * Wo;
    // planes: x, y, xx, yy, xy for 3 channels = 15 planes; scratch kept between calls (~30 MB at 400×400)
    // (thread_local: one set per calling thread; the parallel loops below use the caller's through pointers)
    static thread_local std::vector<float> planes_buf, blurred_buf, gm_buf, full_buf;
    planes_buf.resize(15 * hw); blurred_buf.resize(15 * ho_wo); gm_buf.resize(9 * ho_wo);
    full_buf.resize(9 * hw);
    float* planes = planes_buf.data();
    float* blurred = blurred_buf.data();
    float* gm = gm_buf.data();
    float* full = full_buf.data();
    const int64_t nhw = static_cast<int64_t>(hw), nho = static_cast<int64_t>(ho_wo);
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads())
    for (int64_t job = 0; job < chunk_jobs(nhw); ++job) {
      const auto [c, i0, i1] = chunk_of(job, nhw);
      float* px = planes + (0 * 3 + c) * hw;
      float* py = planes + (1 * 3 + c) * hw;
      float* pxx = planes + (2 * 3 + c) * hw;
      float* pyy = planes + (3 * 3 + c) * hw;
      float* pxy = planes + (4 * 3 + c) * hw;
#pragma omp simd
      for (int64_t i = i0; i < i1; ++i) {
        const float x = X[3 * i + c], y = Y[3 * i + c];
        px[i] = x; py[i] = y; pxx[i] = x * x; pyy[i] = y * y; pxy[i] = x * y;
      }
    }
    blur_valid(planes, blurred, 15, H, W, win);
    // gradient maps wrt mu_x, E[xx], E[xy] per channel: 9 planes of Ho×Wo
    const float C1 = 0.01f * 0.01f, C2 = 0.03f * 0.03f;
    const float scale = -w / static_cast<float>(3 * ho_wo);
    double ssum = 0.0;
#pragma omp parallel for reduction(+ : ssum) schedule(dynamic, 1) num_threads(threads())
    for (int64_t job = 0; job < chunk_jobs(nho); ++job) {
      const auto [c, i0, i1] = chunk_of(job, nho);
      const float* bmx = blurred + (0 * 3 + c) * ho_wo;
      const float* bmy = blurred + (1 * 3 + c) * ho_wo;
      const float* bxx = blurred + (2 * 3 + c) * ho_wo;
      const float* byy = blurred + (3 * 3 + c) * ho_wo;
      const float* bxy = blurred + (4 * 3 + c) * ho_wo;
      float* g0 = gm + (0 * 3 + c) * ho_wo;
      float* g1 = gm + (1 * 3 + c) * ho_wo;
      float* g2 = gm + (2 * 3 + c) * ho_wo;
      float acc = 0.f;
#pragma omp simd reduction(+ : acc)
      for (int64_t i = i0; i < i1; ++i) {
        const float mx = bmx[i], my = bmy[i];
        const float sxx = bxx[i] - mx * mx, syy = byy[i] - my * my, sxy = bxy[i] - mx * my;
        const float A1 = 2.f * mx * my + C1, A2 = 2.f * sxy + C2;
        const float B1 = mx * mx + my * my + C1, B2 = sxx + syy + C2;
        const float S = (A1 * A2) / (B1 * B2);
        acc += S;
        const float dS_dmx = S * (2.f * my / A1 - 2.f * mx / B1);
        const float dS_dsxy = 2.f * A1 / (B1 * B2);
        const float dS_dsxx = -S / B2;
        g0[i] = scale * (dS_dmx - 2.f * mx * dS_dsxx - my * dS_dsxy);
        g1[i] = scale * dS_dsxx;
        g2[i] = scale * dS_dsxy;
      }
      ssum += acc;
    }
    ssim_mean = ssum / static_cast<double>(3 * ho_wo);
    blur_full(gm, full, 9, H, W, win);
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads())
    for (int64_t job = 0; job < chunk_jobs(nhw); ++job) {
      const auto [c, i0, i1] = chunk_of(job, nhw);
      const float* f0 = full + (0 * 3 + c) * hw;
      const float* f1 = full + (1 * 3 + c) * hw;
      const float* f2 = full + (2 * 3 + c) * hw;
#pragma omp simd
      for (int64_t i = i0; i < i1; ++i)
        G[3 * i + c] += f0[i] + 2.f * X[3 * i + c] * f1[i] + Y[3 * i + c] * f2[i];
    }
  }
  const double loss = (1.0 - w) * l1 + w * (1.0 - ssim_mean);
  auto out = torch::empty({3}, torch::kFloat32);
  out.data_ptr<float>()[0] = static_cast<float>(loss);
  out.data_ptr<float>()[1] = static_cast<float>(l1);
  out.data_ptr<float>()[2] = static_cast<float>(ssim_mean);
  return {out[0], grad, out[1], out[2]};
}
