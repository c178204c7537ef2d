// Fused training loss (1 - w) * mean|x - y| + w * (1 - mean SSIM(x, y)) and its gradient wrt x in one call.
// SSIM exactly as worker.evaluate.ssim_map: 11-tap gaussian window (sigma 1.5), 'valid' convolution,
// C1 = 0.01^2, C2 = 0.03^2, mean over channels and the (H-10)×(W-10) map.
#include <torch/extension.h>

#include <omp.h>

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

// valid blur of k planes at once: in [k][H][W] -> out [k][H-10][W-10] (horizontal then vertical)
void blur_valid(const float* in, float* out, float* tmp, int k, int H, int W, const Window& win) {
  const int Wo = W - KW + 1, Ho = H - KW + 1;
#pragma omp parallel for schedule(dynamic, 16) num_threads(threads())
  for (int r = 0; r < k * H; ++r) {
    const float* src = in + static_cast<size_t>(r) * W;
    float* dst = tmp + static_cast<size_t>(r) * Wo;
    for (int x = 0; x < Wo; ++x) {
      float acc = 0.f;
      for (int j = 0; j < KW; ++j) acc += win.w[j] * src[x + j];
      dst[x] = acc;
    }
  }
#pragma omp parallel for schedule(dynamic, 16) num_threads(threads())
  for (int r = 0; r < k * Ho; ++r) {
    const int p = r / Ho, y = r % Ho;
    const float* src = tmp + (static_cast<size_t>(p) * H + y) * Wo;
    float* dst = out + static_cast<size_t>(r) * Wo;
    for (int x = 0; x < Wo; ++x) dst[x] = 0.f;
    for (int j = 0; j < KW; ++j) {
      const float wj = win.w[j];
      const float* s = src + static_cast<size_t>(j) * Wo;
#pragma omp simd
      for (int x = 0; x < Wo; ++x) dst[x] += wj * s[x];
    }
  }
}

// transpose of blur_valid: in [k][H-10][W-10] -> out [k][H][W]
void blur_full(const float* in, float* out, float* tmp, int k, int H, int W, const Window& win) {
  const int Wo = W - KW + 1, Ho = H - KW + 1;
  // vertical transpose: tmp [k][H][Wo]
#pragma omp parallel for schedule(dynamic, 16) num_threads(threads())
  for (int r = 0; r < k * H; ++r) {
    const int p = r / H, y = r % H;
    float* dst = tmp + static_cast<size_t>(r) * Wo;
    for (int x = 0; x < Wo; ++x) dst[x] = 0.f;
    for (int j = 0; j < KW; ++j) {
      const int yo = y - j;
      if (yo < 0 || yo >= Ho) continue;
      const float wj = win.w[j];
      const float* s = in + (static_cast<size_t>(p) * Ho + yo) * Wo;
#pragma omp simd
      for (int x = 0; x < Wo; ++x) dst[x] += wj * s[x];
    }
  }
#pragma omp parallel for schedule(dynamic, 16) num_threads(threads())
  for (int r = 0; r < k * H; ++r) {
    const float* src = tmp + static_cast<size_t>(r) * Wo;
    float* dst = out + static_cast<size_t>(r) * W;
    for (int x = 0; x < W; ++x) dst[x] = 0.f;
    for (int xo = 0; xo < Wo; ++xo) {
      const float v = src[xo];
      for (int j = 0; j < KW; ++j) dst[xo + j] += win.w[j] * v;
    }
  }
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
  double l1 = 0.0;
#pragma omp parallel for reduction(+ : l1) schedule(dynamic, 8192) num_threads(threads())
  for (int64_t i = 0; i < static_cast<int64_t>(3 * hw); ++i) {
    const float d = X[i] - Y[i];
    l1 += std::fabs(d);
    G[i] = (1.f - w) * inv_n * (d > 0.f ? 1.f : (d < 0.f ? -1.f : 0.f));
  }
  l1 /= static_cast<double>(3 * hw);
  double ssim_mean = 0.0;
  if (w > 0.f && H >= KW && W >= KW) {
    static const Window win;
    const int Ho = H - KW + 1, Wo = W - KW + 1;
    const size_t ho_wo = static_cast<size_t>(Ho) * Wo;
    // planes: x, y, xx, yy, xy for 3 channels = 15 planes
    std::vector<float> planes(15 * hw), tmp(15 * hw), blurred(15 * ho_wo);
#pragma omp parallel for schedule(dynamic, 8192) num_threads(threads())
    for (int64_t i = 0; i < static_cast<int64_t>(hw); ++i) {
      for (int c = 0; c < 3; ++c) {
        const float x = X[3 * i + c], y = Y[3 * i + c];
        planes[(0 * 3 + c) * hw + i] = x;
        planes[(1 * 3 + c) * hw + i] = y;
        planes[(2 * 3 + c) * hw + i] = x * x;
        planes[(3 * 3 + c) * hw + i] = y * y;
        planes[(4 * 3 + c) * hw + i] = x * y;
      }
    }
    blur_valid(planes.data(), blurred.data(), tmp.data(), 15, H, W, win);
    // gradient maps wrt mu_x, E[xx], E[xy] per channel: 9 planes of Ho×Wo
    std::vector<float> gm(9 * ho_wo);
    const float C1 = 0.01f * 0.01f, C2 = 0.03f * 0.03f;
    const float scale = -w / static_cast<float>(3 * ho_wo);
    double ssum = 0.0;
#pragma omp parallel for reduction(+ : ssum) schedule(dynamic, 8192) num_threads(threads())
    for (int64_t i = 0; i < static_cast<int64_t>(ho_wo); ++i) {
      for (int c = 0; c < 3; ++c) {
        const float mx = blurred[(0 * 3 + c) * ho_wo + i], my = blurred[(1 * 3 + c) * ho_wo + i];
        const float exx = blurred[(2 * 3 + c) * ho_wo + i], eyy = blurred[(3 * 3 + c) * ho_wo + i];
        const float exy = blurred[(4 * 3 + c) * ho_wo + i];
        const float sxx = exx - mx * mx, syy = eyy - my * my, sxy = exy - mx * my;
        const float A1 = 2.f * mx * my + C1, A2 = 2.f * sxy + C2;
        const float B1 = mx * mx + my * my + C1, B2 = sxx + syy + C2;
        const float S = (A1 * A2) / (B1 * B2);
        ssum += S;
        const float dS_dmx = S * (2.f * my / A1 - 2.f * mx / B1);
        const float dS_dsxy = 2.f * A1 / (B1 * B2);
        const float dS_dsxx = -S / B2;
        gm[(0 * 3 + c) * ho_wo + i] = scale * (dS_dmx - 2.f * mx * dS_dsxx - my * dS_dsxy);
        gm[(1 * 3 + c) * ho_wo + i] = scale * dS_dsxx;
        gm[(2 * 3 + c) * ho_wo + i] = scale * dS_dsxy;
      }
    }
    ssim_mean = ssum / static_cast<double>(3 * ho_wo);
    std::vector<float> full(9 * hw);
    blur_full(gm.data(), full.data(), tmp.data(), 9, H, W, win);
#pragma omp parallel for schedule(dynamic, 8192) num_threads(threads())
    for (int64_t i = 0; i < static_cast<int64_t>(hw); ++i) {
      for (int c = 0; c < 3; ++c) {
        const float x = X[3 * i + c], y = Y[3 * i + c];
        G[3 * i + c] += full[(0 * 3 + c) * hw + i] + 2.f * x * full[(1 * 3 + c) * hw + i] +
                        y * full[(2 * 3 + c) * hw + i];
      }
    }
  }
  const double loss = (1.0 - w) * l1 + w * (1.0 - ssim_mean);
  auto out = torch::empty({3}, torch::kFloat32);
  out.data_ptr<float>()[0] = static_cast<float>(loss);
  out.data_ptr<float>()[1] = static_cast<float>(l1);
  out.data_ptr<float>()[2] = static_cast<float>(ssim_mean);
  return {out[0], grad, out[1], out[2]};
}
