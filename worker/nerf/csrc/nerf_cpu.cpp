// Native CPU kernels for the NeRF method: hash-grid gather + scatter backward, occupancy-grid ray
// marching, volume compositing (forward, backward, and an inference variant with early termination).
// Each has a pure-torch reference in worker/nerf/kernels.py and a parity test.
#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

constexpr uint64_t P1 = 1ull, P2 = 2654435761ull, P3 = 805459861ull;

inline int64_t corner_index(int64_t x, int64_t y, int64_t z, int64_t res1, int64_t size, bool hashed) {
  if (!hashed) return x + y * res1 + z * res1 * res1;
  const uint64_t h = (uint64_t)x * P1 + (uint64_t)y * P2 + (uint64_t)z * P3;
  return (int64_t)(h % (uint64_t)size);
}

struct Level {
  float res;
  int64_t ires, res1, offset, size;
  bool hashed;
};

std::vector<Level> levels_of(const torch::Tensor& offsets, const torch::Tensor& res) {
  auto off = offsets.accessor<int64_t, 1>();
  auto rs = res.accessor<int64_t, 1>();
  std::vector<Level> L;
  for (int64_t l = 0; l < rs.size(0); ++l) {
    Level v;
    v.ires = rs[l];
    v.res = (float)rs[l];
    v.res1 = rs[l] + 1;
    v.offset = off[l];
    v.size = off[l + 1] - off[l];
    v.hashed = v.res1 * v.res1 * v.res1 > v.size;
    L.push_back(v);
  }
  return L;
}

// Trilinear corner weights and indices of one point on one level.
inline void corners(const float* p, const Level& lv, int64_t idx[8], float w[8]) {
  int64_t i0[3];
  float fr[3];
  for (int d = 0; d < 3; ++d) {
    float x = std::min(std::max(p[d], 0.0f), 1.0f);
    float pos = x * lv.res;
    int64_t fi = (int64_t)std::floor(pos);
    if (fi > lv.ires - 1) fi = lv.ires - 1;
    if (fi < 0) fi = 0;
    i0[d] = fi;
    fr[d] = pos - (float)fi;
  }
  for (int c = 0; c < 8; ++c) {
    const int dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
    const float wx = dx ? fr[0] : 1.0f - fr[0];
    const float wy = dy ? fr[1] : 1.0f - fr[1];
    const float wz = dz ? fr[2] : 1.0f - fr[2];
    w[c] = wx * wy * wz;
    idx[c] = lv.offset + corner_index(i0[0] + dx, i0[1] + dy, i0[2] + dz, lv.res1, lv.size, lv.hashed);
  }
}

}  // namespace

// x [N,3] in [0,1]; table [M,2]; offsets [L+1]; res [L] -> features [N, L*2]
torch::Tensor hash_encode_fwd(torch::Tensor x, torch::Tensor table, torch::Tensor offsets, torch::Tensor res) {
  TORCH_CHECK(x.is_contiguous() && table.is_contiguous(), "contiguous inputs");
  TORCH_CHECK(table.size(1) == 2, "2 features per level");
  const auto L = levels_of(offsets, res);
  const int64_t N = x.size(0), nl = (int64_t)L.size();
  auto out = torch::empty({N, nl * 2}, x.options());
  const float* px = x.data_ptr<float>();
  const float* tb = table.data_ptr<float>();
  float* po = out.data_ptr<float>();
#pragma omp parallel for schedule(static)
  for (int64_t n = 0; n < N; ++n) {
    int64_t idx[8];
    float w[8];
    for (int64_t l = 0; l < nl; ++l) {
      corners(px + 3 * n, L[l], idx, w);
      float f0 = 0.f, f1 = 0.f;
      for (int c = 0; c < 8; ++c) {
        f0 += w[c] * tb[2 * idx[c]];
        f1 += w[c] * tb[2 * idx[c] + 1];
      }
      po[n * nl * 2 + 2 * l] = f0;
      po[n * nl * 2 + 2 * l + 1] = f1;
    }
  }
  return out;
}

// grad_out [N, L*2] -> grad_table [M,2]. Parallel over levels: each level owns its rows, so no atomics
// and the result is deterministic.
torch::Tensor hash_encode_bwd(torch::Tensor x, torch::Tensor grad_out, int64_t table_rows, torch::Tensor offsets,
                              torch::Tensor res) {
  TORCH_CHECK(x.is_contiguous() && grad_out.is_contiguous(), "contiguous inputs");
  const auto L = levels_of(offsets, res);
  const int64_t N = x.size(0), nl = (int64_t)L.size();
  auto grad = torch::zeros({table_rows, 2}, x.options());
  const float* px = x.data_ptr<float>();
  const float* pg = grad_out.data_ptr<float>();
  float* gt = grad.data_ptr<float>();
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t l = 0; l < nl; ++l) {
    int64_t idx[8];
    float w[8];
    for (int64_t n = 0; n < N; ++n) {
      const float g0 = pg[n * nl * 2 + 2 * l], g1 = pg[n * nl * 2 + 2 * l + 1];
      if (g0 == 0.f && g1 == 0.f) continue;
      corners(px + 3 * n, L[l], idx, w);
      for (int c = 0; c < 8; ++c) {
        gt[2 * idx[c]] += w[c] * g0;
        gt[2 * idx[c] + 1] += w[c] * g1;
      }
    }
  }
  return grad;
}

// Ray marching through an occupancy grid over the cube [-bound, bound]^3. Samples lie on the lattice
// t_min + k*dt (k integer); empty cells are skipped to the first lattice point past the cell's exit.
// Returns counts [R] int64, t of samples [S] float, ray index per sample [S] int64, t_next [R] float
// (the lattice point where marching stopped: max_per_ray reached or past t_max).
std::vector<torch::Tensor> march(torch::Tensor rays_o, torch::Tensor rays_d, torch::Tensor t_min,
                                 torch::Tensor t_max, torch::Tensor occ, double bound, double dt,
                                 int64_t max_per_ray) {
  TORCH_CHECK(rays_o.is_contiguous() && rays_d.is_contiguous() && occ.is_contiguous(), "contiguous");
  TORCH_CHECK(occ.scalar_type() == torch::kBool || occ.scalar_type() == torch::kUInt8, "occ bool/uint8");
  const int64_t R = rays_o.size(0), G = occ.size(0);
  const float* po = rays_o.data_ptr<float>();
  const float* pd = rays_d.data_ptr<float>();
  const float* p0 = t_min.data_ptr<float>();
  const float* p1 = t_max.data_ptr<float>();
  const uint8_t* og = (const uint8_t*)occ.data_ptr();
  auto counts = torch::zeros({R}, torch::dtype(torch::kInt64));
  auto t_next = torch::empty({R}, rays_o.options());
  int64_t* pc = counts.data_ptr<int64_t>();
  float* pn = t_next.data_ptr<float>();
  const double cell = 2.0 * bound / (double)G;

  auto run = [&](int64_t r, float* out_t, int64_t* out_ray) -> int64_t {
    const double ox = po[3 * r], oy = po[3 * r + 1], oz = po[3 * r + 2];
    const double dx = pd[3 * r], dy = pd[3 * r + 1], dz = pd[3 * r + 2];
    const double t0 = p0[r], t1 = p1[r];
    const double ix = 1.0 / (std::fabs(dx) > 1e-12 ? dx : (dx >= 0 ? 1e-12 : -1e-12));
    const double iy = 1.0 / (std::fabs(dy) > 1e-12 ? dy : (dy >= 0 ? 1e-12 : -1e-12));
    const double iz = 1.0 / (std::fabs(dz) > 1e-12 ? dz : (dz >= 0 ? 1e-12 : -1e-12));
    int64_t k = 0, n = 0;
    double t = t0;
    while (t < t1 && n < max_per_ray) {
      const double x = ox + t * dx, y = oy + t * dy, z = oz + t * dz;
      int64_t cx = (int64_t)std::floor((x + bound) / cell);
      int64_t cy = (int64_t)std::floor((y + bound) / cell);
      int64_t cz = (int64_t)std::floor((z + bound) / cell);
      cx = std::min<int64_t>(std::max<int64_t>(cx, 0), G - 1);
      cy = std::min<int64_t>(std::max<int64_t>(cy, 0), G - 1);
      cz = std::min<int64_t>(std::max<int64_t>(cz, 0), G - 1);
      if (og[(cx * G + cy) * G + cz]) {
        if (out_t) {
          out_t[n] = (float)t;
          out_ray[n] = r;
        }
        ++n;
        ++k;
      } else {
        const double bx = -bound + (cx + (dx > 0 ? 1 : 0)) * cell;
        const double by = -bound + (cy + (dy > 0 ? 1 : 0)) * cell;
        const double bz = -bound + (cz + (dz > 0 ? 1 : 0)) * cell;
        const double te = std::min(std::min((bx - ox) * ix, (by - oy) * iy), (bz - oz) * iz);
        int64_t skip = (int64_t)std::ceil((te - t) / dt);
        k += std::max<int64_t>(skip, 1);
      }
      t = t0 + (double)k * dt;
    }
    if (!out_t) pn[r] = (float)t;
    return n;
  };

#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t r = 0; r < R; ++r) pc[r] = run(r, nullptr, nullptr);
  auto offs = torch::cumsum(counts, 0);
  const int64_t S = R ? offs[R - 1].item<int64_t>() : 0;
  auto ts = torch::empty({S}, rays_o.options());
  auto ray_idx = torch::empty({S}, torch::dtype(torch::kInt64));
  const int64_t* pof = offs.data_ptr<int64_t>();
  float* pt = ts.data_ptr<float>();
  int64_t* pr = ray_idx.data_ptr<int64_t>();
#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t r = 0; r < R; ++r) {
    if (pc[r] == 0) continue;
    const int64_t start = pof[r] - pc[r];
    run(r, pt + start, pr + start);
  }
  return {counts, ts, ray_idx, t_next};
}

// Volume compositing of packed samples (rays given by counts). sigma [S], rgb [S,3], dts [S].
// Returns color [R,3] (no background), opacity [R]. Stops a ray when transmittance < t_thresh.
std::vector<torch::Tensor> composite_fwd(torch::Tensor sigma, torch::Tensor rgb, torch::Tensor dts,
                                         torch::Tensor counts, double t_thresh) {
  TORCH_CHECK(sigma.is_contiguous() && rgb.is_contiguous() && dts.is_contiguous(), "contiguous");
  const int64_t R = counts.size(0);
  auto offs = torch::cumsum(counts, 0) - counts;
  auto color = torch::zeros({R, 3}, sigma.options());
  auto opacity = torch::zeros({R}, sigma.options());
  const float *ps = sigma.data_ptr<float>(), *pc = rgb.data_ptr<float>(), *pd = dts.data_ptr<float>();
  const int64_t *pn = counts.data_ptr<int64_t>(), *po = offs.data_ptr<int64_t>();
  float *oc = color.data_ptr<float>(), *oo = opacity.data_ptr<float>();
#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t r = 0; r < R; ++r) {
    float T = 1.f, c0 = 0.f, c1 = 0.f, c2 = 0.f;
    for (int64_t i = po[r], e = po[r] + pn[r]; i < e; ++i) {
      if (T < t_thresh) break;
      const float a = 1.f - std::exp(-ps[i] * pd[i]);
      const float w = T * a;
      c0 += w * pc[3 * i];
      c1 += w * pc[3 * i + 1];
      c2 += w * pc[3 * i + 2];
      T *= 1.f - a;
    }
    oc[3 * r] = c0;
    oc[3 * r + 1] = c1;
    oc[3 * r + 2] = c2;
    oo[r] = 1.f - T;
  }
  return {color, opacity};
}

std::vector<torch::Tensor> composite_bwd(torch::Tensor grad_color, torch::Tensor grad_opacity, torch::Tensor sigma,
                                         torch::Tensor rgb, torch::Tensor dts, torch::Tensor counts,
                                         torch::Tensor color, torch::Tensor opacity, double t_thresh) {
  const int64_t R = counts.size(0), S = sigma.size(0);
  auto offs = torch::cumsum(counts, 0) - counts;
  auto g_sigma = torch::zeros({S}, sigma.options());
  auto g_rgb = torch::zeros({S, 3}, sigma.options());
  const float *ps = sigma.data_ptr<float>(), *pc = rgb.data_ptr<float>(), *pd = dts.data_ptr<float>();
  const float *gc = grad_color.data_ptr<float>(), *go = grad_opacity.data_ptr<float>();
  const float *cc = color.data_ptr<float>(), *co = opacity.data_ptr<float>();
  const int64_t *pn = counts.data_ptr<int64_t>(), *po = offs.data_ptr<int64_t>();
  float *gs = g_sigma.data_ptr<float>(), *gr = g_rgb.data_ptr<float>();
#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t r = 0; r < R; ++r) {
    const float g0 = gc[3 * r], g1 = gc[3 * r + 1], g2 = gc[3 * r + 2], gop = go[r];
    const float C0 = cc[3 * r], C1 = cc[3 * r + 1], C2 = cc[3 * r + 2];
    const float TN = 1.f - co[r];
    float T = 1.f, s0 = 0.f, s1 = 0.f, s2 = 0.f;
    for (int64_t i = po[r], e = po[r] + pn[r]; i < e; ++i) {
      if (T < t_thresh) break;
      const float a = 1.f - std::exp(-ps[i] * pd[i]);
      const float w = T * a;
      s0 += w * pc[3 * i];
      s1 += w * pc[3 * i + 1];
      s2 += w * pc[3 * i + 2];
      const float Tn = T * (1.f - a);
      gr[3 * i] = w * g0;
      gr[3 * i + 1] = w * g1;
      gr[3 * i + 2] = w * g2;
      const float dot = g0 * (Tn * pc[3 * i] - (C0 - s0)) + g1 * (Tn * pc[3 * i + 1] - (C1 - s1)) +
                        g2 * (Tn * pc[3 * i + 2] - (C2 - s2));
      gs[i] = pd[i] * (dot + gop * TN);
      T = Tn;
    }
  }
  return {g_sigma, g_rgb};
}

// Inference compositing with carried state: T [R] and color [R,3] are updated in place.
void composite_infer(torch::Tensor sigma, torch::Tensor rgb, torch::Tensor dts, torch::Tensor counts,
                     torch::Tensor T, torch::Tensor color, double t_thresh) {
  const int64_t R = counts.size(0);
  auto offs = torch::cumsum(counts, 0) - counts;
  const float *ps = sigma.data_ptr<float>(), *pc = rgb.data_ptr<float>(), *pd = dts.data_ptr<float>();
  const int64_t *pn = counts.data_ptr<int64_t>(), *po = offs.data_ptr<int64_t>();
  float *pT = T.data_ptr<float>(), *oc = color.data_ptr<float>();
#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t r = 0; r < R; ++r) {
    float Tr = pT[r];
    for (int64_t i = po[r], e = po[r] + pn[r]; i < e; ++i) {
      if (Tr < t_thresh) break;
      const float a = 1.f - std::exp(-ps[i] * pd[i]);
      const float w = Tr * a;
      oc[3 * r] += w * pc[3 * i];
      oc[3 * r + 1] += w * pc[3 * i + 1];
      oc[3 * r + 2] += w * pc[3 * i + 2];
      Tr *= 1.f - a;
    }
    pT[r] = Tr;
  }
}

void set_threads(int64_t n) { omp_set_num_threads((int)n); }

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("hash_encode_fwd", &hash_encode_fwd);
  m.def("hash_encode_bwd", &hash_encode_bwd);
  m.def("march", &march);
  m.def("composite_fwd", &composite_fwd);
  m.def("composite_bwd", &composite_bwd);
  m.def("composite_infer", &composite_infer);
  m.def("set_threads", &set_threads);
}
