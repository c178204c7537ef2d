// Native CPU kernels for the NeRF method: hash-grid gather + scatter backward, occupancy-grid ray
// marching, volume compositing (forward, backward, and an inference variant with early termination).
// Each has a pure-torch reference in worker/nerf/kernels.py and a parity test.
#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

constexpr uint64_t P2 = 2654435761ull, P3 = 805459861ull;  // x's prime is 1

struct Level {
  float res;
  int64_t ires, res1, offset, size;
  bool hashed;
  uint64_t mask;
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
    v.mask = (v.size & (v.size - 1)) == 0 ? (uint64_t)(v.size - 1) : 0;
    TORCH_CHECK(!v.hashed || v.mask, "a hashed level's size is a power of two");
    L.push_back(v);
  }
  return L;
}

// The corners of HB points on one level at once, in 32-bit vector lanes (GCC vector extensions: AVX2 where
// the build has it, SSE pairs elsewhere). A scalar 64-bit loop per point bounded the encoder at ~4 M points/s
// even with the table inside L2: the arithmetic, not the memory. Exact: a hashed level's size is a power of
// two, so the low 32 bits of the 64-bit hash are its index, and the table's rows fit in 32 bits.
constexpr int HB = 8;
typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
typedef uint32_t v8u __attribute__((vector_size(32)));
typedef float v2f __attribute__((vector_size(8)));
struct BlockCorners {
  v8u idx[8];
  v8f w[8];
};

inline void block_corners(const v8f xs[3], const Level& lv, BlockCorners& bc) {
  v8u i0[3];
  v8f fr[3], om[3];
  const v8i top = (v8i){} + (int32_t)(lv.ires - 1);
  for (int d = 0; d < 3; ++d) {
    v8f x = xs[d];
    x = x < 0.0f ? 0.0f : x;
    x = x > 1.0f ? 1.0f : x;
    const v8f pos = x * lv.res;
    v8i fi = __builtin_convertvector(pos, v8i);  // pos >= 0: truncation is floor
    fi = fi > top ? top : fi;
    fi = fi < 0 ? 0 : fi;
    i0[d] = (v8u)fi;
    fr[d] = pos - __builtin_convertvector(fi, v8f);
    om[d] = 1.0f - fr[d];
  }
  const uint32_t off = (uint32_t)lv.offset, mask = (uint32_t)lv.mask, r1 = (uint32_t)lv.res1;
  const uint32_t r2 = r1 * r1;
  for (int c = 0; c < 8; ++c) {
    const uint32_t dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
    const v8u cx = i0[0] + dx, cy = i0[1] + dy, cz = i0[2] + dz;
    if (lv.hashed)
      bc.idx[c] = off + ((cx + cy * (uint32_t)P2 + cz * (uint32_t)P3) & mask);
    else
      bc.idx[c] = off + cx + cy * r1 + cz * r2;
    bc.w[c] = (dx ? fr[0] : om[0]) * (dy ? fr[1] : om[1]) * (dz ? fr[2] : om[2]);
  }
}

inline void load_block(const float* px, int64_t n0, int64_t N, v8f xs[3]) {
  for (int j = 0; j < HB; ++j)
    for (int d = 0; d < 3; ++d) xs[d][j] = n0 + j < N ? px[3 * (n0 + j) + d] : 0.0f;
}

}  // namespace

// x [N,3] in [0,1]; table [M,2]; offsets [L+1]; res [L] -> features [N, L*2]
// Blocks of HB points; the next level's corners are computed and prefetched while this level's are
// gathered (the fine levels are hashed over tables larger than the caches: a miss per corner otherwise).
torch::Tensor hash_encode_fwd(torch::Tensor x, torch::Tensor table, torch::Tensor offsets, torch::Tensor res) {
  TORCH_CHECK(x.is_contiguous() && table.is_contiguous(), "contiguous inputs");
  TORCH_CHECK(table.size(1) == 2, "2 features per level");
  TORCH_CHECK(table.size(0) < (int64_t(1) << 31), "table rows fit in 31 bits");
  const auto L = levels_of(offsets, res);
  const int64_t N = x.size(0), nl = (int64_t)L.size();
  auto out = torch::empty({N, nl * 2}, x.options());
  const float* px = x.data_ptr<float>();
  const float* tb = table.data_ptr<float>();
  float* po = out.data_ptr<float>();
  const int64_t nblocks = (N + HB - 1) / HB;
#pragma omp parallel for schedule(static)
  for (int64_t b = 0; b < nblocks; ++b) {
    const int64_t n0 = b * HB;
    const int nb = (int)std::min<int64_t>(HB, N - n0);
    v8f xs[3];
    load_block(px, n0, N, xs);
    BlockCorners bc[2];
    if (nl > 0) block_corners(xs, L[0], bc[0]);
    for (int64_t l = 0; l < nl; ++l) {
      const BlockCorners& cur = bc[l & 1];
      if (l + 1 < nl) {
        BlockCorners& nxt = bc[(l + 1) & 1];
        block_corners(xs, L[l + 1], nxt);
        for (int c = 0; c < 8; c += 2)  // corners c and c+1 differ in x only: mostly one cache line
          for (int j = 0; j < nb; ++j) __builtin_prefetch(tb + 2 * (size_t)nxt.idx[c][j]);
      }
      for (int j = 0; j < nb; ++j) {
        v2f f = {0.f, 0.f};
        for (int c = 0; c < 8; ++c) {
          v2f t;
          std::memcpy(&t, tb + 2 * (size_t)cur.idx[c][j], sizeof t);
          f += cur.w[c][j] * t;
        }
        std::memcpy(po + (n0 + j) * nl * 2 + 2 * l, &f, sizeof f);
      }
    }
  }
  return out;
}

// grad_out [N, L*2] -> grad_table [M,2]. Parallel over levels: each level owns its rows, so no atomics
// and the result is deterministic.
torch::Tensor hash_encode_bwd(torch::Tensor x, torch::Tensor grad_out, int64_t table_rows, torch::Tensor offsets,
                              torch::Tensor res) {
  TORCH_CHECK(x.is_contiguous() && grad_out.is_contiguous(), "contiguous inputs");
  TORCH_CHECK(table_rows < (int64_t(1) << 31), "table rows fit in 31 bits");
  const auto L = levels_of(offsets, res);
  const int64_t N = x.size(0), nl = (int64_t)L.size();
  auto grad = torch::zeros({table_rows, 2}, x.options());
  const float* px = x.data_ptr<float>();
  const float* pg = grad_out.data_ptr<float>();
  float* gt = grad.data_ptr<float>();
  const int64_t nblocks = (N + HB - 1) / HB;
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t l = 0; l < nl; ++l) {
    // blocks of HB points; the next block's corners are computed and prefetched while this one scatters
    BlockCorners bc[2];
    v8f xs[3];
    if (nblocks > 0) {
      load_block(px, 0, N, xs);
      block_corners(xs, L[l], bc[0]);
    }
    for (int64_t b = 0; b < nblocks; ++b) {
      const BlockCorners& cur = bc[b & 1];
      if (b + 1 < nblocks) {
        BlockCorners& nxt = bc[(b + 1) & 1];
        load_block(px, (b + 1) * HB, N, xs);
        block_corners(xs, L[l], nxt);
        for (int c = 0; c < 8; c += 2)
          for (int j = 0; j < HB; ++j) __builtin_prefetch(gt + 2 * (size_t)nxt.idx[c][j], 1);
      }
      const int64_t n0 = b * HB;
      const int nb = (int)std::min<int64_t>(HB, N - n0);
      for (int j = 0; j < nb; ++j) {
        const int64_t n = n0 + j;
        const float g0 = pg[n * nl * 2 + 2 * l], g1 = pg[n * nl * 2 + 2 * l + 1];
        if (g0 == 0.f && g1 == 0.f) continue;
        for (int c = 0; c < 8; ++c) {
          float* t = gt + 2 * (size_t)cur.idx[c][j];
          t[0] += cur.w[c][j] * g0;
          t[1] += cur.w[c][j] * g1;
        }
      }
    }
  }
  return grad;
}

// Ray marching through an occupancy grid over grid space u in [-1, 1]^3. mode 0 (bounded): u = x / scale, the
// cube [-scale, scale]^3. mode 1 (contracted, R = scale / 2): y = x / R, n = |y|_inf, u = y / 2 inside the
// unit cube, (2 - 1/n) y / (2n) beyond it (the L-inf form of mip-NeRF 360's contraction).
// Steps: dt inside (the lattice t_min + k*dt when mode 0 and cone 0, so empty cells skip to the first lattice
// point past the cell's exit), otherwise max(dt * max(1, n^2), cone * t): a constant step in contracted
// space beyond the unit cube (samples linear in disparity) and cone stepping.
// mips: coarser grids (any cell occupied where one of its finer cells is, coarsest last), so where the map is
// linear one check skips the largest empty cell around the point.
// Returns counts [R] int64, t [S] float, dt of each sample [S] float, ray index [S] int64, t_next [R] float
// (where marching stopped: max_per_ray reached or past t_max).
std::vector<torch::Tensor> march(torch::Tensor rays_o, torch::Tensor rays_d, torch::Tensor t_min,
                                 torch::Tensor t_max, torch::Tensor occ, double scale, double dt,
                                 int64_t max_per_ray, int64_t mode, double cone,
                                 std::vector<torch::Tensor> mips) {
  TORCH_CHECK(rays_o.is_contiguous() && rays_d.is_contiguous() && occ.is_contiguous(), "contiguous");
  TORCH_CHECK(occ.scalar_type() == torch::kBool || occ.scalar_type() == torch::kUInt8, "occ bool/uint8");
  const int64_t R = rays_o.size(0);
  const float* po = rays_o.data_ptr<float>();
  const float* pd = rays_d.data_ptr<float>();
  const float* p0 = t_min.data_ptr<float>();
  const float* p1 = t_max.data_ptr<float>();
  // level 0 the grid itself, then the mips
  std::vector<const uint8_t*> lv_occ{(const uint8_t*)occ.data_ptr()};
  std::vector<int64_t> lv_G{occ.size(0)};
  for (auto& m : mips) {
    TORCH_CHECK(m.is_contiguous() && m.size(0) > 0 && occ.size(0) % m.size(0) == 0, "mips divide the grid");
    lv_occ.push_back((const uint8_t*)m.data_ptr());
    lv_G.push_back(m.size(0));
  }
  const int L = (int)lv_occ.size();
  const int64_t G = lv_G[0];
  auto counts = torch::zeros({R}, torch::dtype(torch::kInt64));
  auto t_next = torch::empty({R}, rays_o.options());
  int64_t* pc = counts.data_ptr<int64_t>();
  float* pn = t_next.data_ptr<float>();
  const double rad = scale / 2.0;
  const bool lattice = mode == 0 && cone <= 0.0;
  auto cell_of = [](double u, int64_t g) {
    return std::min<int64_t>(std::max<int64_t>((int64_t)std::floor((u + 1.0) * 0.5 * (double)g), 0), g - 1);
  };

  struct Out {
    std::vector<float> t, dt;
    std::vector<int64_t> ray;
  };
  auto run = [&](int64_t r, Out& out) {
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
      double u = x / scale, v = y / scale, w = z / scale, nrm = 1.0;
      if (mode == 1) {
        nrm = std::max(std::max(std::fabs(x), std::fabs(y)), std::fabs(z)) / rad;
        if (nrm > 1.0) {
          const double f = (2.0 - 1.0 / nrm) / nrm;
          u *= f, v *= f, w *= f;
        }
      }
      const double step = lattice ? dt : std::max(dt * std::max(1.0, nrm * nrm), cone * t);
      // the coarsest empty level at this point (-1: occupied at the finest)
      int lvl = -1;
      int64_t cx = 0, cy = 0, cz = 0;
      for (int l = (nrm <= 1.0 ? L - 1 : 0); l >= 0; --l) {
        const int64_t g = lv_G[l];
        cx = cell_of(u, g), cy = cell_of(v, g), cz = cell_of(w, g);
        if (!lv_occ[l][(cx * g + cy) * g + cz]) {
          lvl = l;
          break;
        }
      }
      if (lvl < 0) {
        out.t.push_back((float)t);
        out.dt.push_back((float)step);
        out.ray.push_back(r);
        ++n;
        if (lattice) ++k; else t += step;
      } else if (nrm <= 1.0) {  // a linear cell: skip to its exit
        const double cell = 2.0 / (double)lv_G[lvl];
        const double bx = scale * (-1.0 + (cx + (dx > 0 ? 1 : 0)) * cell);
        const double by = scale * (-1.0 + (cy + (dy > 0 ? 1 : 0)) * cell);
        const double bz = scale * (-1.0 + (cz + (dz > 0 ? 1 : 0)) * cell);
        const double te = std::min(std::min((bx - ox) * ix, (by - oy) * iy), (bz - oz) * iz);
        if (lattice) k += std::max<int64_t>((int64_t)std::ceil((te - t) / dt), 1);
        else t = std::max(te, t) + 1e-3 * dt;
      } else {
        t += step;
      }
      if (lattice) t = t0 + (double)k * dt;
    }
    pn[r] = (float)t;
    pc[r] = n;
  };

  // one pass: chunks of rays append to their own buffers, then one copy into the packed outputs
  const int64_t CH = 512, nch = (R + CH - 1) / CH;
  std::vector<Out> outs(nch);
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t c = 0; c < nch; ++c)
    for (int64_t r = c * CH, e = std::min(R, (c + 1) * CH); r < e; ++r) run(r, outs[c]);
  std::vector<int64_t> start(nch + 1, 0);
  for (int64_t c = 0; c < nch; ++c) start[c + 1] = start[c] + (int64_t)outs[c].t.size();
  const int64_t S = start[nch];
  auto ts = torch::empty({S}, rays_o.options());
  auto dts = torch::empty({S}, rays_o.options());
  auto ray_idx = torch::empty({S}, torch::dtype(torch::kInt64));
  float* pt = ts.data_ptr<float>();
  float* pdt = dts.data_ptr<float>();
  int64_t* pr = ray_idx.data_ptr<int64_t>();
#pragma omp parallel for schedule(static)
  for (int64_t c = 0; c < nch; ++c) {
    const size_t m = outs[c].t.size();
    if (!m) continue;
    std::memcpy(pt + start[c], outs[c].t.data(), m * sizeof(float));
    std::memcpy(pdt + start[c], outs[c].dt.data(), m * sizeof(float));
    std::memcpy(pr + start[c], outs[c].ray.data(), m * sizeof(int64_t));
  }
  return {counts, ts, dts, ray_idx, t_next};
}

// Sample weights T_i * alpha_i of packed samples given each ray's carried transmittance T [R] (not updated):
// inference evaluates colour only where a weight is worth it.
torch::Tensor weights_infer(torch::Tensor sigma, torch::Tensor dts, torch::Tensor counts, torch::Tensor T) {
  const int64_t R = counts.size(0), S = sigma.size(0);
  auto offs = torch::cumsum(counts, 0) - counts;
  auto w = torch::empty({S}, sigma.options());
  const float *ps = sigma.data_ptr<float>(), *pd = dts.data_ptr<float>(), *pT = T.data_ptr<float>();
  const int64_t *pn = counts.data_ptr<int64_t>(), *po = offs.data_ptr<int64_t>();
  float* pw = w.data_ptr<float>();
#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t r = 0; r < R; ++r) {
    float Tr = pT[r];
    for (int64_t i = po[r], e = po[r] + pn[r]; i < e; ++i) {
      const float a = 1.f - std::exp(-ps[i] * pd[i]);
      pw[i] = Tr * a;
      Tr *= 1.f - a;
    }
  }
  return w;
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


// ------------------------------------------------------------------------------------------ fused MLPs
// The field's two tiny MLPs (no biases, ReLU hidden layers) evaluated block by block so activations stay
// in L1/L2 instead of streaming through memory between torch ops:
//   a1 = relu(enc W1^T); h = a1 W2^T; sigma = exp(clamp(h0, -15, 15))
//   b1 = relu([h, sh] C1^T); b2 = relu(b1 C2^T); rgb = sigmoid(b2 C3^T)
// Backward recomputes the block's forward, then accumulates weight grads per thread.
namespace {

constexpr int BLK = 64;

// y[b][j] = sum_k x[b][k] * Wt[k][j]   (Wt is [K][J]); J fixed at compile time so the row accumulator
// lives in registers.
template <int J>
inline void mm_t(const float* __restrict x, int B, int K, const float* __restrict Wt, float* __restrict y, bool relu) {
  int b = 0;
  for (; b + 1 < B; b += 2) {
    float a0[J], a1[J];
    for (int j = 0; j < J; ++j) a0[j] = a1[j] = 0.f;
    const float* x0 = x + (int64_t)b * K;
    const float* x1 = x0 + K;
    for (int k = 0; k < K; ++k) {
      const float v0 = x0[k], v1 = x1[k];
      const float* __restrict w = Wt + (int64_t)k * J;
      for (int j = 0; j < J; ++j) {
        a0[j] += v0 * w[j];
        a1[j] += v1 * w[j];
      }
    }
    float* y0 = y + (int64_t)b * J;
    float* y1 = y0 + J;
    for (int j = 0; j < J; ++j) {
      y0[j] = relu ? (a0[j] > 0.f ? a0[j] : 0.f) : a0[j];
      y1[j] = relu ? (a1[j] > 0.f ? a1[j] : 0.f) : a1[j];
    }
  }
  for (; b < B; ++b) {
    float a0[J];
    for (int j = 0; j < J; ++j) a0[j] = 0.f;
    const float* x0 = x + (int64_t)b * K;
    for (int k = 0; k < K; ++k) {
      const float v0 = x0[k];
      const float* __restrict w = Wt + (int64_t)k * J;
      for (int j = 0; j < J; ++j) a0[j] += v0 * w[j];
    }
    float* y0 = y + (int64_t)b * J;
    for (int j = 0; j < J; ++j) y0[j] = relu ? (a0[j] > 0.f ? a0[j] : 0.f) : a0[j];
  }
}

// The same product for J a multiple of 8, register-tiled: 4 rows × 16 columns of accumulators (8 vectors),
// each k loads two weight vectors and broadcasts 4 inputs (mm_t<64> kept 2 × 64 accumulators, more than the
// 16 AVX2 registers, and ran at ~10 % of the FMA peak).
template <int J>
inline void mm_tiled(const float* __restrict x, int B, int K, const float* __restrict Wt, float* __restrict y,
                     bool relu) {
  static_assert(J % 8 == 0, "J a multiple of 8");
  constexpr int JC = J % 16 == 0 ? 16 : 8;
  constexpr int NV = JC / 8;
  int b = 0;
  for (; b + 3 < B; b += 4) {
    const float* x0 = x + (int64_t)b * K;
    for (int jc = 0; jc < J; jc += JC) {
      v8f acc[4][NV];
      for (int r = 0; r < 4; ++r)
        for (int v = 0; v < NV; ++v) acc[r][v] = (v8f){};
      for (int k = 0; k < K; ++k) {
        v8f w[NV];
        for (int v = 0; v < NV; ++v) std::memcpy(&w[v], Wt + (int64_t)k * J + jc + 8 * v, sizeof(v8f));
        for (int r = 0; r < 4; ++r) {
          const float xv = x0[(int64_t)r * K + k];
          for (int v = 0; v < NV; ++v) acc[r][v] += xv * w[v];
        }
      }
      for (int r = 0; r < 4; ++r)
        for (int v = 0; v < NV; ++v) {
          v8f a = acc[r][v];
          if (relu) a = a > 0.f ? a : 0.f;
          std::memcpy(y + (int64_t)(b + r) * J + jc + 8 * v, &a, sizeof(v8f));
        }
    }
  }
  if (b < B) mm_t<J>(x + (int64_t)b * K, B - b, K, Wt, y + (int64_t)b * J, relu);
}

inline void mm_generic(const float* __restrict x, int B, int K, const float* __restrict Wt, int J,
                       float* __restrict y, bool relu) {
  for (int b = 0; b < B; ++b) {
    float* __restrict yr = y + (int64_t)b * J;
    for (int j = 0; j < J; ++j) yr[j] = 0.f;
    const float* xr = x + (int64_t)b * K;
    for (int k = 0; k < K; ++k) {
      const float xv = xr[k];
      const float* __restrict w = Wt + (int64_t)k * J;
      for (int j = 0; j < J; ++j) yr[j] += xv * w[j];
    }
    if (relu)
      for (int j = 0; j < J; ++j) yr[j] = yr[j] > 0.f ? yr[j] : 0.f;
  }
}

inline void mm(const float* x, int B, int K, const float* Wt, int J, float* y, bool relu) {
  switch (J) {
    case 3: return mm_t<3>(x, B, K, Wt, y, relu);
    case 8: return mm_tiled<8>(x, B, K, Wt, y, relu);
    case 16: return mm_tiled<16>(x, B, K, Wt, y, relu);
    case 24: return mm_tiled<24>(x, B, K, Wt, y, relu);
    case 32: return mm_tiled<32>(x, B, K, Wt, y, relu);
    case 48: return mm_tiled<48>(x, B, K, Wt, y, relu);
    case 64: return mm_tiled<64>(x, B, K, Wt, y, relu);
    default: return mm_generic(x, B, K, Wt, J, y, relu);
  }
}

// dW[j][k] += sum_b dy[b][j] * x[b][k]; the k-row accumulator in registers over all b.
template <int K>
inline void mm_w_t(const float* __restrict dy, const float* __restrict x, int B, int J, float* __restrict dW) {
  for (int j = 0; j < J; ++j) {
    float acc[K];
    float* __restrict d = dW + (int64_t)j * K;
    for (int k = 0; k < K; ++k) acc[k] = d[k];
    for (int b = 0; b < B; ++b) {
      const float g = dy[(int64_t)b * J + j];
      const float* __restrict xr = x + (int64_t)b * K;
      for (int k = 0; k < K; ++k) acc[k] += g * xr[k];
    }
    for (int k = 0; k < K; ++k) d[k] = acc[k];
  }
}

// The same for J a multiple of 4 and K of 8, register-tiled: 4 rows of dW × 16 (or 8) columns, each b loads
// the x vectors once for the 4 rows (mm_w_t reloaded a whole x row per row of dW).
template <int K>
inline void mm_w_tiled(const float* __restrict dy, const float* __restrict x, int B, int J, float* __restrict dW) {
  static_assert(K % 8 == 0, "K a multiple of 8");
  constexpr int KC = K % 16 == 0 ? 16 : 8;
  constexpr int NV = KC / 8;
  for (int j = 0; j < J; j += 4)
    for (int kc = 0; kc < K; kc += KC) {
      v8f acc[4][NV];
      for (int r = 0; r < 4; ++r)
        for (int v = 0; v < NV; ++v) std::memcpy(&acc[r][v], dW + (int64_t)(j + r) * K + kc + 8 * v, sizeof(v8f));
      for (int b = 0; b < B; ++b) {
        v8f xv[NV];
        for (int v = 0; v < NV; ++v) std::memcpy(&xv[v], x + (int64_t)b * K + kc + 8 * v, sizeof(v8f));
        for (int r = 0; r < 4; ++r) {
          const float g = dy[(int64_t)b * J + j + r];
          for (int v = 0; v < NV; ++v) acc[r][v] += g * xv[v];
        }
      }
      for (int r = 0; r < 4; ++r)
        for (int v = 0; v < NV; ++v) std::memcpy(dW + (int64_t)(j + r) * K + kc + 8 * v, &acc[r][v], sizeof(v8f));
    }
}

inline void mm_w_generic(const float* __restrict dy, const float* __restrict x, int B, int J, int K,
                         float* __restrict dW) {
  for (int b = 0; b < B; ++b) {
    const float* xr = x + (int64_t)b * K;
    for (int j = 0; j < J; ++j) {
      const float g = dy[(int64_t)b * J + j];
      float* __restrict d = dW + (int64_t)j * K;
      for (int k = 0; k < K; ++k) d[k] += g * xr[k];
    }
  }
}

inline void mm_w(const float* dy, const float* x, int B, int J, int K, float* dW) {
  if (J % 4 == 0) switch (K) {
    case 16: return mm_w_tiled<16>(dy, x, B, J, dW);
    case 24: return mm_w_tiled<24>(dy, x, B, J, dW);
    case 32: return mm_w_tiled<32>(dy, x, B, J, dW);
    case 48: return mm_w_tiled<48>(dy, x, B, J, dW);
    case 64: return mm_w_tiled<64>(dy, x, B, J, dW);
    default: break;
  }
  switch (K) {
    case 16: return mm_w_t<16>(dy, x, B, J, dW);
    case 24: return mm_w_t<24>(dy, x, B, J, dW);
    case 32: return mm_w_t<32>(dy, x, B, J, dW);
    case 48: return mm_w_t<48>(dy, x, B, J, dW);
    case 64: return mm_w_t<64>(dy, x, B, J, dW);
    default: return mm_w_generic(dy, x, B, J, K, dW);
  }
}

struct Net {
  int E, H, G, D;  // encoding width, hidden width, geo features, direction features
  bool two;        // two hidden colour layers (else one: C2 absent)
  const float *W1t, *W2t, *C1t, *C2t, *C3t;  // transposed [in][out] for the forward
  const float *W1, *W2, *C1, *C2, *C3;       // torch layout [out][in] for the backward
};

struct Act {
  std::vector<float> a1, h, x2, b1, b2, o;
  Act(const Net& n) : a1(BLK * n.H), h(BLK * n.G), x2(BLK * (n.G + n.D)), b1(BLK * n.H), b2(BLK * n.H), o(BLK * 3) {}
};

// Real spherical harmonics of degree 4 (16 values), same constants as field.sh_encode.
inline void sh16(const float* d, float* o) {
  const float x = d[0], y = d[1], z = d[2];
  const float xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  o[0] = 0.28209479177387814f;
  o[1] = -0.48860251190291987f * y;
  o[2] = 0.48860251190291987f * z;
  o[3] = -0.48860251190291987f * x;
  o[4] = 1.0925484305920792f * xy;
  o[5] = -1.0925484305920792f * yz;
  o[6] = 0.94617469575755997f * zz - 0.31539156525251999f;
  o[7] = -1.0925484305920792f * xz;
  o[8] = 0.54627421529603959f * (xx - yy);
  o[9] = 0.59004358992664352f * y * (-3.0f * xx + yy);
  o[10] = 2.8906114426405538f * xy * z;
  o[11] = 0.45704579946446572f * y * (1.0f - 5.0f * zz);
  o[12] = 0.3731763325901154f * z * (5.0f * zz - 3.0f);
  o[13] = 0.45704579946446572f * x * (1.0f - 5.0f * zz);
  o[14] = 1.4453057213202769f * z * (xx - yy);
  o[15] = 0.59004358992664352f * x * (-xx + 3.0f * yy);
}

// dirs: [B,3] unit directions (their SH encoding is computed here)
inline void forward_block(const Net& n, const float* enc, const float* dirs, int B, Act& A, float* sigma,
                          float* rgb) {
  mm(enc, B, n.E, n.W1t, n.H, A.a1.data(), true);
  mm(A.a1.data(), B, n.H, n.W2t, n.G, A.h.data(), false);
  const int X = n.G + n.D;
  for (int b = 0; b < B; ++b) {
    const float h0 = A.h[b * n.G];
    sigma[b] = std::exp(std::min(std::max(h0, -15.f), 15.f));
    for (int g = 0; g < n.G; ++g) A.x2[b * X + g] = A.h[b * n.G + g];
    sh16(dirs + (int64_t)b * 3, &A.x2[b * X + n.G]);
  }
  mm(A.x2.data(), B, X, n.C1t, n.H, A.b1.data(), true);
  const float* last = A.b1.data();
  if (n.two) {
    mm(A.b1.data(), B, n.H, n.C2t, n.H, A.b2.data(), true);
    last = A.b2.data();
  }
  mm(last, B, n.H, n.C3t, 3, A.o.data(), false);
  for (int i = 0; i < B * 3; ++i) rgb[i] = 1.f / (1.f + std::exp(-A.o[i]));
}

Net make_net(std::vector<torch::Tensor> w, std::vector<torch::Tensor> wt, int64_t D) {
  Net n;
  n.two = w.size() == 5;
  if (!n.two) {  // [W1, W2, C1, C3]: put C3 in the last slot, C2 unused
    w.insert(w.begin() + 3, w[2]);
    wt.insert(wt.begin() + 3, wt[2]);
  }
  n.H = (int)w[0].size(0);
  n.E = (int)w[0].size(1);
  n.G = (int)w[1].size(0);
  n.D = (int)D;
  n.W1 = w[0].data_ptr<float>(); n.W2 = w[1].data_ptr<float>(); n.C1 = w[2].data_ptr<float>();
  n.C2 = w[3].data_ptr<float>(); n.C3 = w[4].data_ptr<float>();
  n.W1t = wt[0].data_ptr<float>(); n.W2t = wt[1].data_ptr<float>(); n.C1t = wt[2].data_ptr<float>();
  n.C2t = wt[3].data_ptr<float>(); n.C3t = wt[4].data_ptr<float>();
  return n;
}

std::vector<torch::Tensor> contig(const std::vector<torch::Tensor>& v) {
  std::vector<torch::Tensor> o;
  for (auto& t : v) o.push_back(t.contiguous());
  return o;
}
std::vector<torch::Tensor> transposed(const std::vector<torch::Tensor>& v) {
  std::vector<torch::Tensor> o;
  for (auto& t : v) o.push_back(t.t().contiguous());
  return o;
}

}  // namespace

// weights: [W1 (H,E), W2 (G,H), C1 (H,G+D), C2 (H,H), C3 (3,H)] -> sigma [N], rgb [N,3]
std::vector<torch::Tensor> mlp_fwd(torch::Tensor enc, torch::Tensor sh, std::vector<torch::Tensor> weights) {
  TORCH_CHECK(sh.size(1) == 3, "directions [N,3]");
  enc = enc.contiguous();
  sh = sh.contiguous();
  auto w = contig(weights);
  auto wt = transposed(weights);
  const Net n = make_net(w, wt, 16);
  const int64_t N = enc.size(0);
  auto sigma = torch::empty({N}, enc.options());
  auto rgb = torch::empty({N, 3}, enc.options());
  const float *pe = enc.data_ptr<float>(), *ps = sh.data_ptr<float>();
  float *osg = sigma.data_ptr<float>(), *orgb = rgb.data_ptr<float>();
  const int64_t nb = (N + BLK - 1) / BLK;
#pragma omp parallel
  {
    Act A(n);
#pragma omp for schedule(static)
    for (int64_t blk = 0; blk < nb; ++blk) {
      const int64_t s0 = blk * BLK;
      const int B = (int)std::min<int64_t>(BLK, N - s0);
      forward_block(n, pe + s0 * n.E, ps + s0 * 3, B, A, osg + s0, orgb + s0 * 3);
    }
  }
  return {sigma, rgb};
}

// density only (occupancy updates, meshing): W1, W2 -> sigma [N]
torch::Tensor mlp_density(torch::Tensor enc, torch::Tensor W1, torch::Tensor W2) {
  enc = enc.contiguous();
  auto W1t = W1.t().contiguous(), W2t = W2.t().contiguous();
  const int H = (int)W1.size(0), E = (int)W1.size(1), G = (int)W2.size(0);
  const int64_t N = enc.size(0);
  auto sigma = torch::empty({N}, enc.options());
  const float* pe = enc.data_ptr<float>();
  float* os = sigma.data_ptr<float>();
  const float *w1 = W1t.data_ptr<float>(), *w2 = W2t.data_ptr<float>();
  const int64_t nb = (N + BLK - 1) / BLK;
#pragma omp parallel
  {
    std::vector<float> a1(BLK * H), h(BLK * G);
#pragma omp for schedule(static)
    for (int64_t blk = 0; blk < nb; ++blk) {
      const int64_t s0 = blk * BLK;
      const int B = (int)std::min<int64_t>(BLK, N - s0);
      mm(pe + s0 * E, B, E, w1, H, a1.data(), true);
      mm(a1.data(), B, H, w2, G, h.data(), false);
      for (int b = 0; b < B; ++b) os[s0 + b] = std::exp(std::min(std::max(h[b * G], -15.f), 15.f));
    }
  }
  return sigma;
}

// -> [d_enc [N,E], dW1, dW2, dC1, dC2, dC3]
std::vector<torch::Tensor> mlp_bwd(torch::Tensor enc, torch::Tensor sh, std::vector<torch::Tensor> weights,
                                   torch::Tensor g_sigma, torch::Tensor g_rgb) {
  TORCH_CHECK(sh.size(1) == 3, "directions [N,3]");
  enc = enc.contiguous();
  sh = sh.contiguous();
  g_sigma = g_sigma.contiguous();
  g_rgb = g_rgb.contiguous();
  auto w = contig(weights);
  auto wt = transposed(weights);
  const Net n = make_net(w, wt, 16);
  const int64_t N = enc.size(0);
  const int X = n.G + n.D;
  const int nw = (int)w.size();
  auto d_enc = torch::empty({N, n.E}, enc.options());
  std::vector<torch::Tensor> gw;
  for (auto& t : w) gw.push_back(torch::zeros_like(t));
  if (nw == 4) gw.insert(gw.begin() + 3, torch::zeros({0}, enc.options()));
  const float *pe = enc.data_ptr<float>(), *ps = sh.data_ptr<float>();
  const float *gs = g_sigma.data_ptr<float>(), *gr = g_rgb.data_ptr<float>();
  float* de = d_enc.data_ptr<float>();
  const int64_t nb = (N + BLK - 1) / BLK;
  const int64_t sizes[5] = {n.H * n.E, n.G * n.H, n.H * X, n.two ? n.H * n.H : 0, 3 * n.H};
  const int nt = omp_get_max_threads();
  std::vector<std::vector<std::vector<float>>> per(nt);
#pragma omp parallel num_threads(nt)
  {
    Act A(n);
    std::vector<float> sig(BLK), rgb(BLK * 3), dout(BLK * 3), db2(BLK * n.H), db1(BLK * n.H), dx2(BLK * X),
        dh(BLK * n.G), da1(BLK * n.H);
    std::vector<std::vector<float>>& lg = per[omp_get_thread_num()];
    lg.resize(5);
    for (int i = 0; i < 5; ++i) lg[i].assign(sizes[i], 0.f);
#pragma omp for schedule(static)
    for (int64_t blk = 0; blk < nb; ++blk) {
      const int64_t s0 = blk * BLK;
      const int B = (int)std::min<int64_t>(BLK, N - s0);
      forward_block(n, pe + s0 * n.E, ps + s0 * 3, B, A, sig.data(), rgb.data());
      for (int i = 0; i < B * 3; ++i) dout[i] = gr[s0 * 3 + i] * rgb[i] * (1.f - rgb[i]);
      if (n.two) {
        mm_w(dout.data(), A.b2.data(), B, 3, n.H, lg[4].data());
        mm(dout.data(), B, 3, n.C3, n.H, db2.data(), false);
        for (int i = 0; i < B * n.H; ++i) db2[i] = A.b2[i] > 0.f ? db2[i] : 0.f;
        mm_w(db2.data(), A.b1.data(), B, n.H, n.H, lg[3].data());
        mm(db2.data(), B, n.H, n.C2, n.H, db1.data(), false);
      } else {
        mm_w(dout.data(), A.b1.data(), B, 3, n.H, lg[4].data());
        mm(dout.data(), B, 3, n.C3, n.H, db1.data(), false);
      }
      for (int i = 0; i < B * n.H; ++i) db1[i] = A.b1[i] > 0.f ? db1[i] : 0.f;
      mm_w(db1.data(), A.x2.data(), B, n.H, X, lg[2].data());
      mm(db1.data(), B, n.H, n.C1, X, dx2.data(), false);
      for (int b = 0; b < B; ++b) {
        for (int g = 0; g < n.G; ++g) dh[b * n.G + g] = dx2[b * X + g];
        const float h0 = A.h[b * n.G];
        if (h0 > -15.f && h0 < 15.f) dh[b * n.G] += gs[s0 + b] * sig[b];
      }
      mm_w(dh.data(), A.a1.data(), B, n.G, n.H, lg[1].data());
      mm(dh.data(), B, n.G, n.W2, n.H, da1.data(), false);
      for (int i = 0; i < B * n.H; ++i) da1[i] = A.a1[i] > 0.f ? da1[i] : 0.f;
      mm_w(da1.data(), pe + s0 * n.E, B, n.H, n.E, lg[0].data());
      mm(da1.data(), B, n.H, n.W1, n.E, de + s0 * n.E, false);
    }
  }
  for (int t = 0; t < nt; ++t) {  // fixed order: deterministic
    if (per[t].empty()) continue;
    for (int i = 0; i < 5; ++i) {
      float* g = gw[i].data_ptr<float>();
      for (int64_t k = 0; k < sizes[i]; ++k) g[k] += per[t][i][k];
    }
  }
  if (nw == 4) return {d_enc, gw[0], gw[1], gw[2], gw[4]};
  return {d_enc, gw[0], gw[1], gw[2], gw[3], gw[4]};
}

void set_threads(int64_t n) { omp_set_num_threads((int)n); }

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("hash_encode_fwd", &hash_encode_fwd);
  m.def("hash_encode_bwd", &hash_encode_bwd);
  m.def("march", &march);
  m.def("composite_fwd", &composite_fwd);
  m.def("composite_bwd", &composite_bwd);
  m.def("composite_infer", &composite_infer);
  m.def("weights_infer", &weights_infer);
  m.def("mlp_fwd", &mlp_fwd);
  m.def("mlp_bwd", &mlp_bwd);
  m.def("mlp_density", &mlp_density);
  m.def("set_threads", &set_threads);
}
