// Fused per-gaussian stages for the CPU backend: EWA projection + SH colour (forward and backward) and Adam.
// Same maths as backends.project / backends.eval_sh (the torch reference used by the parity tests):
// colours use the view direction without gradient to the means, the Jacobian clamps x/z, y/z to the image
// plus 0.3 tan(fov/2) on each side.
#include <torch/extension.h>

#include <omp.h>

#include "simd.h"

#include <algorithm>
#include <cmath>
#include <vector>

int threads();  // raster.cpp

namespace {

constexpr float SH_C0 = 0.28209479177387814f;
constexpr float SH_C1 = 0.4886025119029199f;
constexpr float SH_C2[5] = {1.0925484305920792f, -1.0925484305920792f, 0.31539156525252005f,
                            -1.0925484305920792f, 0.5462742152960396f};
constexpr float SH_C3[7] = {-0.5900435899266435f, 2.890611442640554f, -0.4570457994644658f, 0.3731763325901154f,
                            -0.4570457994644658f, 1.445305721320277f, -0.5900435899266435f};

struct Cam {
  float R[9], t[3], campos[3];
  float fx, fy, cx, cy, near, blur;
  float lx0, lx1, ly0, ly1;  // the Jacobian's clamp on x/z, y/z: [-lx0, lx1] x [-ly0, ly1]
  int W, H;
};

Cam make_cam(const torch::Tensor& viewmat, double fx, double fy, double cx, double cy, int64_t W, int64_t H,
             double near, double blur) {
  auto vm = viewmat.contiguous().to(torch::kFloat32);
  const float* v = vm.data_ptr<float>();
  Cam c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[3 * i + j] = v[4 * i + j];
    c.t[i] = v[4 * i + 3];
  }
  for (int j = 0; j < 3; ++j) c.campos[j] = -(c.R[j] * c.t[0] + c.R[3 + j] * c.t[1] + c.R[6 + j] * c.t[2]);
  c.fx = fx; c.fy = fy; c.cx = cx; c.cy = cy; c.W = W; c.H = H; c.near = near; c.blur = blur;
  // the image's own bounds around the principal point plus 0.3 of the half field of view (gsplat's rule;
  // 1.3 tan(fov/2) when the principal point is centred), so an off-centre view (a crop) clamps at its edges
  c.lx0 = cx / fx + 0.15f * W / fx; c.lx1 = (W - cx) / fx + 0.15f * W / fx;
  c.ly0 = cy / fy + 0.15f * H / fy; c.ly1 = (H - cy) / fy + 0.15f * H / fy;
  return c;
}

// 8 consecutive rows from i0, clamped to n - 1 (a tail block repeats its last row; only rows < n are stored)
inline int rows8(int64_t i0, int64_t n, int64_t* row) {
  for (int l = 0; l < 8; ++l) row[l] = std::min(i0 + l, n - 1);
  return static_cast<int>(std::min<int64_t>(8, n - i0));
}

inline int sh_basis8(int degree, v8f x, v8f y, v8f z, v8f* b) {
  b[0] = splat(SH_C0);
  if (degree < 1) return 1;
  b[1] = -SH_C1 * y; b[2] = SH_C1 * z; b[3] = -SH_C1 * x;
  if (degree < 2) return 4;
  const v8f xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  b[4] = SH_C2[0] * xy; b[5] = SH_C2[1] * yz; b[6] = SH_C2[2] * (2.f * zz - xx - yy); b[7] = SH_C2[3] * xz;
  b[8] = SH_C2[4] * (xx - yy);
  if (degree < 3) return 9;
  b[9] = SH_C3[0] * y * (3.f * xx - yy); b[10] = SH_C3[1] * xy * z; b[11] = SH_C3[2] * y * (4.f * zz - xx - yy);
  b[12] = SH_C3[3] * z * (2.f * zz - 3.f * xx - 3.f * yy); b[13] = SH_C3[4] * x * (4.f * zz - xx - yy);
  b[14] = SH_C3[5] * z * (xx - yy); b[15] = SH_C3[6] * x * (xx - 3.f * yy);
  return 16;
}

// unit view directions from the camera centre to 8 means
inline void view_dirs8(const Cam& cam, v8f px, v8f py, v8f pz, v8f& dx, v8f& dy, v8f& dz) {
  dx = px - cam.campos[0]; dy = py - cam.campos[1]; dz = pz - cam.campos[2];
  const v8f dn = vmax(splat(1e-9f), vsqrt(dx * dx + dy * dy + dz * dz));
  dx /= dn; dy /= dn; dz /= dn;
}

inline void quat_rot8(v8f q0, v8f q1, v8f q2, v8f q3, v8f* Rq, v8f* qn) {
  const v8f nrm = vmax(splat(1e-12f), vsqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3));
  const v8f w = q0 / nrm, x = q1 / nrm, y = q2 / nrm, z = q3 / nrm;
  qn[0] = w; qn[1] = x; qn[2] = y; qn[3] = z;
  Rq[0] = 1.f - 2.f * (y * y + z * z); Rq[1] = 2.f * (x * y - w * z); Rq[2] = 2.f * (x * z + w * y);
  Rq[3] = 2.f * (x * y + w * z); Rq[4] = 1.f - 2.f * (x * x + z * z); Rq[5] = 2.f * (y * z - w * x);
  Rq[6] = 2.f * (x * z - w * y); Rq[7] = 2.f * (y * z + w * x); Rq[8] = 1.f - 2.f * (x * x + y * y);
}

// The shared front of both passes for 8 gaussians: camera-space point, the clamped Jacobian times the view's
// rotation (JW), the rotation, scales and M = JW Rq diag(s), the 2D covariance's (a, b, c).
struct Ewa8 {
  v8f x, y, z, iz, u, v, uc, vc, JW[6], Rq[9], qn[4], s[3], M[6], a, b, c;
};

inline Ewa8 ewa8(const Cam& cam, v8f px, v8f py, v8f pz, const v8f* q, const v8f* ls) {
  Ewa8 e;
  const float* R = cam.R;
  e.x = R[0] * px + R[1] * py + R[2] * pz + cam.t[0];
  e.y = R[3] * px + R[4] * py + R[5] * pz + cam.t[1];
  e.z = R[6] * px + R[7] * py + R[8] * pz + cam.t[2];
  const v8f zc = vmax(splat(cam.near), e.z);  // the backward pass only sees visible gaussians: z > near
  e.iz = 1.f / zc;
  e.u = e.x * e.iz; e.v = e.y * e.iz;
  e.uc = vmin(splat(cam.lx1), vmax(splat(-cam.lx0), e.u));
  e.vc = vmin(splat(cam.ly1), vmax(splat(-cam.ly0), e.v));
  const v8f J00 = cam.fx * e.iz, J02 = -cam.fx * e.uc * e.iz, J11 = cam.fy * e.iz, J12 = -cam.fy * e.vc * e.iz;
  for (int j = 0; j < 3; ++j) {
    e.JW[j] = J00 * R[j] + J02 * R[6 + j];
    e.JW[3 + j] = J11 * R[3 + j] + J12 * R[6 + j];
  }
  quat_rot8(q[0], q[1], q[2], q[3], e.Rq, e.qn);
  for (int j = 0; j < 3; ++j) e.s[j] = vexp(ls[j]);
  for (int r = 0; r < 2; ++r)
    for (int j = 0; j < 3; ++j)
      e.M[3 * r + j] = (e.JW[3 * r] * e.Rq[j] + e.JW[3 * r + 1] * e.Rq[3 + j] + e.JW[3 * r + 2] * e.Rq[6 + j]) *
                       e.s[j];
  e.a = e.M[0] * e.M[0] + e.M[1] * e.M[1] + e.M[2] * e.M[2] + cam.blur;
  e.b = e.M[0] * e.M[3] + e.M[1] * e.M[4] + e.M[2] * e.M[5];
  e.c = e.M[3] * e.M[3] + e.M[4] * e.M[4] + e.M[5] * e.M[5] + cam.blur;
  return e;
}

}  // namespace

// -> means2d [N,2], conics [N,3], colors [N,3], opacities [N], depths [N], extents [N,2]. Eight gaussians at a
// time, one per vector lane: the scalar loop took 7.3 ms a step (forward) and 10.1 (backward) of lego `auto`'s
// ~104 at 139k gaussians.
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats, torch::Tensor log_scales,
                                           torch::Tensor opacity_logits, torch::Tensor sh0, torch::Tensor shN,
                                           int64_t sh_degree, torch::Tensor viewmat, double fx, double fy,
                                           double cx, double cy, int64_t W, int64_t H, double near, double blur) {
  means = means.contiguous(); quats = quats.contiguous(); log_scales = log_scales.contiguous();
  opacity_logits = opacity_logits.contiguous(); sh0 = sh0.contiguous(); shN = shN.contiguous();
  const Cam cam = make_cam(viewmat, fx, fy, cx, cy, W, H, near, blur);
  const int64_t n = means.size(0);
  const int K = static_cast<int>(shN.size(1));
  const int deg = static_cast<int>(sh_degree);
  TORCH_CHECK((deg + 1) * (deg + 1) - 1 <= K, "shN has too few coefficients for the degree");
  auto m2 = torch::empty({n, 2}, torch::kFloat32);
  auto cn = torch::empty({n, 3}, torch::kFloat32);
  auto col = torch::empty({n, 3}, torch::kFloat32);
  auto op = torch::empty({n}, torch::kFloat32);
  auto dep = torch::empty({n}, torch::kFloat32);
  auto ext = torch::empty({n, 2}, torch::kFloat32);
  if (n == 0) return {m2, cn, col, op, dep, ext};
  const float* P = means.data_ptr<float>();
  const float* Q = quats.data_ptr<float>();
  const float* LS = log_scales.data_ptr<float>();
  const float* OL = opacity_logits.data_ptr<float>();
  const float* S0 = sh0.data_ptr<float>();
  const float* SN = shN.data_ptr<float>();
  float* pm2 = m2.data_ptr<float>();
  float* pcn = cn.data_ptr<float>();
  float* pcol = col.data_ptr<float>();
  float* pop = op.data_ptr<float>();
  float* pdep = dep.data_ptr<float>();
  float* pext = ext.data_ptr<float>();
  const int64_t blocks = (n + 7) / 8;
#pragma omp parallel for schedule(dynamic, 256) num_threads(threads())
  for (int64_t blk = 0; blk < blocks; ++blk) {
    int64_t row[8];
    const int nl = rows8(8 * blk, n, row);
    const v8f px = gather8(P, row, 3, 0), py = gather8(P, row, 3, 1), pz = gather8(P, row, 3, 2);
    const v8f q[4] = {gather8(Q, row, 4, 0), gather8(Q, row, 4, 1), gather8(Q, row, 4, 2), gather8(Q, row, 4, 3)};
    const v8f ls[3] = {gather8(LS, row, 3, 0), gather8(LS, row, 3, 1), gather8(LS, row, 3, 2)};
    const Ewa8 e = ewa8(cam, px, py, pz, q, ls);
    const v8f mx = cam.fx * e.u + cam.cx, my = cam.fy * e.v + cam.cy;
    const v8f det = vmax(splat(1e-12f), e.a * e.c - e.b * e.b);
    const v8f A = e.c / det, B = -e.b / det, C = e.a / det;
    const v8f o = 1.f / (1.f + vexp(-gather8(OL, row, 1, 0)));
    const v8f k2 = 2.f * vlog(vmax(splat(1.f), 255.f * o));
    const v8f ex = vsqrt(k2 * e.a), ey = vsqrt(k2 * e.c);
    const v8i ok = (e.z > cam.near) & (o >= 1.f / 255.f) & (mx + ex > 0.f) & (mx - ex < static_cast<float>(cam.W)) &
                   (my + ey > 0.f) & (my - ey < static_cast<float>(cam.H));
    const v8f exo = ok ? ex : splat(0.f), eyo = ok ? ey : splat(0.f);
    v8f dx, dy, dz;
    view_dirs8(cam, px, py, pz, dx, dy, dz);
    v8f basis[16];
    const int nb = sh_basis8(deg, dx, dy, dz, basis);
    v8f rgb[3];
    for (int ch = 0; ch < 3; ++ch) {
      v8f acc = basis[0] * gather8(S0, row, 3, ch);
      for (int k = 1; k < nb; ++k) acc += basis[k] * gather8(SN, row, 3 * K, 3 * (k - 1) + ch);
      rgb[ch] = vmax(splat(0.f), acc + 0.5f);
    }
    for (int l = 0; l < nl; ++l) {
      const int64_t i = row[l];
      pm2[2 * i] = mx[l]; pm2[2 * i + 1] = my[l];
      pdep[i] = e.z[l];
      pcn[3 * i] = A[l]; pcn[3 * i + 1] = B[l]; pcn[3 * i + 2] = C[l];
      pop[i] = o[l];
      pext[2 * i] = exo[l]; pext[2 * i + 1] = eyo[l];
      pcol[3 * i] = rgb[0][l]; pcol[3 * i + 1] = rgb[1][l]; pcol[3 * i + 2] = rgb[2][l];
    }
  }
  return {m2, cn, col, op, dep, ext};
}

// Gradients of the outputs of project_forward -> grads of means, quats, log_scales, opacity_logits, sh0, shN.
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor log_scales,
                                            torch::Tensor opacity_logits, torch::Tensor sh0, torch::Tensor shN,
                                            int64_t sh_degree, torch::Tensor viewmat, double fx, double fy,
                                            double cx, double cy, int64_t W, int64_t H, double near, double blur,
                                            torch::Tensor colors, torch::Tensor opacities, torch::Tensor extents,
                                            torch::Tensor g_means2d, torch::Tensor g_conics, torch::Tensor g_colors,
                                            torch::Tensor g_opac) {
  means = means.contiguous(); quats = quats.contiguous(); log_scales = log_scales.contiguous();
  g_means2d = g_means2d.contiguous(); g_conics = g_conics.contiguous(); g_colors = g_colors.contiguous();
  g_opac = g_opac.contiguous();
  const Cam cam = make_cam(viewmat, fx, fy, cx, cy, W, H, near, blur);
  const int64_t n = means.size(0);
  const int K = static_cast<int>(shN.size(1));
  const int deg = static_cast<int>(sh_degree);
  // empty, not zeros: the loop writes every row (zeros for the culled), where torch's fill zeroed ~30 MB at
  // 120k gaussians with SH 3 on one thread before the loop overwrote most of it
  auto gP = torch::empty({n, 3}, torch::kFloat32);
  auto gQ = torch::empty({n, 4}, torch::kFloat32);
  auto gS = torch::empty({n, 3}, torch::kFloat32);
  auto gO = torch::empty({n}, torch::kFloat32);
  auto gS0 = torch::empty({n, 1, 3}, torch::kFloat32);
  auto gSN = torch::empty({n, K, 3}, torch::kFloat32);
  if (n == 0) return {gP, gQ, gS, gO, gS0, gSN};
  const float* P = means.data_ptr<float>();
  const float* Q = quats.data_ptr<float>();
  const float* LS = log_scales.data_ptr<float>();
  const float* COL = colors.contiguous().data_ptr<float>();
  const float* OP = opacities.contiguous().data_ptr<float>();
  const float* EXT = extents.contiguous().data_ptr<float>();
  const float* GM = g_means2d.data_ptr<float>();
  const float* GC = g_conics.data_ptr<float>();
  const float* GCOL = g_colors.data_ptr<float>();
  const float* GOP = g_opac.data_ptr<float>();
  float* pgP = gP.data_ptr<float>();
  float* pgQ = gQ.data_ptr<float>();
  float* pgS = gS.data_ptr<float>();
  float* pgO = gO.data_ptr<float>();
  float* pgS0 = gS0.data_ptr<float>();
  float* pgSN = gSN.data_ptr<float>();
  const int64_t blocks = (n + 7) / 8;
  const v8f zero = splat(0.f);
#pragma omp parallel for schedule(dynamic, 256) num_threads(threads())
  for (int64_t blk = 0; blk < blocks; ++blk) {
    int64_t row[8];
    const int nl = rows8(8 * blk, n, row);
    // opacity (sigmoid) gets its gradient even when culled only through the rasterizer, which is 0 then
    const v8f o = gather8(OP, row, 1, 0);
    const v8f g_o = gather8(GOP, row, 1, 0) * o * (1.f - o);
    const v8i vis = gather8(EXT, row, 2, 0) > 0.f;
    const v8f px = gather8(P, row, 3, 0), py = gather8(P, row, 3, 1), pz = gather8(P, row, 3, 2);
    // colour backward (direction has no gradient)
    v8f dx, dy, dz;
    view_dirs8(cam, px, py, pz, dx, dy, dz);
    v8f basis[16];
    const int nb = sh_basis8(deg, dx, dy, dz, basis);
    v8f gcol[3];
    for (int ch = 0; ch < 3; ++ch) gcol[ch] = gather8(COL, row, 3, ch) > 0.f ? gather8(GCOL, row, 3, ch) : zero;
    const v8f q[4] = {gather8(Q, row, 4, 0), gather8(Q, row, 4, 1), gather8(Q, row, 4, 2), gather8(Q, row, 4, 3)};
    const v8f ls[3] = {gather8(LS, row, 3, 0), gather8(LS, row, 3, 1), gather8(LS, row, 3, 2)};
    const Ewa8 e = ewa8(cam, px, py, pz, q, ls);
    const v8f iz = e.iz;
    const v8i inx = (e.u > -cam.lx0) & (e.u < cam.lx1), iny = (e.v > -cam.ly0) & (e.v < cam.ly1);
    const v8f* M = e.M;
    const v8f det_raw = e.a * e.c - e.b * e.b;
    const v8f idet = 1.f / vmax(splat(1e-12f), det_raw);
    // conic = (c, -b, a) / det. The gradient through det is a scalar times (c, -2b, a), so it keeps the shape
    // of the inverse covariance: for a needle that is ~ n n^T across it, and the rotation's gradient reads the
    // small rest. The entry-wise -Sinv G Sinv rounded each entry apart and lost that: quaternion gradients
    // 1e-4 off (relative) on needles, 10x the torch reference's error against float64. det clamped: no det term.
    const v8f GC0 = gather8(GC, row, 3, 0), GC1 = gather8(GC, row, 3, 1), GC2 = gather8(GC, row, 3, 2);
    const v8i unclamped = det_raw > 1e-12f;
    const v8f gdet = unclamped ? -(GC0 * e.c - GC1 * e.b + GC2 * e.a) * idet * idet : zero;
    const v8f ga = GC2 * idet + gdet * e.c, gc = GC0 * idet + gdet * e.a;
    const v8f gb = -GC1 * idet - 2.f * e.b * gdet;  // b appears at (0,1) and (1,0)
    // cov = M M^T: dL/dM = 2 Gs M with Gs = [[ga, gb/2], [gb/2, gc]]
    v8f gM[6];
    for (int j = 0; j < 3; ++j) {
      gM[j] = 2.f * ga * M[j] + gb * M[3 + j];
      gM[3 + j] = gb * M[j] + 2.f * gc * M[3 + j];
    }
    // M = JW RS with RS = Rq diag(s): dJW = gM RS^T, dRS = JW^T gM
    v8f RS[9];
    for (int r = 0; r < 3; ++r)
      for (int j = 0; j < 3; ++j) RS[3 * r + j] = e.Rq[3 * r + j] * e.s[j];
    v8f gJW[6];
    for (int r = 0; r < 2; ++r)
      for (int k = 0; k < 3; ++k)
        gJW[3 * r + k] = gM[3 * r] * RS[3 * k] + gM[3 * r + 1] * RS[3 * k + 1] + gM[3 * r + 2] * RS[3 * k + 2];
    v8f gRS[9];
    for (int k = 0; k < 3; ++k)
      for (int j = 0; j < 3; ++j) gRS[3 * k + j] = e.JW[k] * gM[j] + e.JW[3 + k] * gM[3 + j];
    v8f gRq[9], gls[3];
    for (int k = 0; k < 3; ++k)
      for (int j = 0; j < 3; ++j) gRq[3 * k + j] = gRS[3 * k + j] * e.s[j];
    for (int j = 0; j < 3; ++j) gls[j] = (gRS[j] * e.Rq[j] + gRS[3 + j] * e.Rq[3 + j] + gRS[6 + j] * e.Rq[6 + j]) * e.s[j];
    // quaternion
    v8f gq[4];
    {
      const v8f w = e.qn[0], qx = e.qn[1], qy = e.qn[2], qz = e.qn[3];
      const v8f* G = gRq;
      const v8f dw = 2.f * (-qz * G[1] + qy * G[2] + qz * G[3] - qx * G[5] - qy * G[6] + qx * G[7]);
      const v8f dxq = 2.f * (qy * G[1] + qz * G[2] + qy * G[3] - 2.f * qx * G[4] - w * G[5] + qz * G[6] +
                             w * G[7] - 2.f * qx * G[8]);
      const v8f dyq = 2.f * (-2.f * qy * G[0] + qx * G[1] + w * G[2] + qx * G[3] + qz * G[5] - w * G[6] +
                             qz * G[7] - 2.f * qy * G[8]);
      const v8f dzq = 2.f * (-2.f * qz * G[0] - w * G[1] + qx * G[2] + w * G[3] - 2.f * qz * G[4] +
                             qy * G[5] + qx * G[6] + qy * G[7]);
      const v8f nrm = vmax(splat(1e-12f), vsqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]));
      const v8f dot = w * dw + qx * dxq + qy * dyq + qz * dzq;
      gq[0] = (dw - w * dot) / nrm;
      gq[1] = (dxq - qx * dot) / nrm;
      gq[2] = (dyq - qy * dot) / nrm;
      gq[3] = (dzq - qz * dot) / nrm;
    }
    // JW = J R: dJ = gJW R^T (only the non-zero entries of J matter)
    const float* R = cam.R;
    const v8f gJ00 = gJW[0] * R[0] + gJW[1] * R[1] + gJW[2] * R[2];
    const v8f gJ02 = gJW[0] * R[6] + gJW[1] * R[7] + gJW[2] * R[8];
    const v8f gJ11 = gJW[3] * R[3] + gJW[4] * R[4] + gJW[5] * R[5];
    const v8f gJ12 = gJW[3] * R[6] + gJW[4] * R[7] + gJW[5] * R[8];
    // camera-space point gradient
    const v8f GM0 = gather8(GM, row, 2, 0), GM1 = gather8(GM, row, 2, 1);
    const v8f iz2 = iz * iz;
    v8f gx = GM0 * cam.fx * iz;
    v8f gy = GM1 * cam.fy * iz;
    v8f gz = -(GM0 * cam.fx * e.u + GM1 * cam.fy * e.v) * iz;
    gz += -gJ00 * cam.fx * iz2 - gJ11 * cam.fy * iz2;
    // J02 = -fx uc / z with uc = x / z when not clamped
    gx += inx ? -gJ02 * cam.fx * iz2 : zero;
    gz += (inx ? 2.f * gJ02 : gJ02) * cam.fx * e.uc * iz2;
    gy += iny ? -gJ12 * cam.fy * iz2 : zero;
    gz += (iny ? 2.f * gJ12 : gJ12) * cam.fy * e.vc * iz2;
    // world: p_c = R p + t
    v8f gp[3];
    for (int j = 0; j < 3; ++j) gp[j] = vis ? R[j] * gx + R[3 + j] * gy + R[6 + j] * gz : zero;
    for (int j = 0; j < 3; ++j) gls[j] = vis ? gls[j] : zero;
    for (int j = 0; j < 4; ++j) gq[j] = vis ? gq[j] : zero;
    for (int l = 0; l < nl; ++l) {
      const int64_t i = row[l];
      pgO[i] = g_o[l];
      for (int j = 0; j < 3; ++j) pgP[3 * i + j] = gp[j][l];
      for (int j = 0; j < 4; ++j) pgQ[4 * i + j] = gq[j][l];
      for (int j = 0; j < 3; ++j) pgS[3 * i + j] = gls[j][l];
      float* sn = pgSN + i * K * 3;
      const int kept = vis[l] ? nb : 0;  // SH rows written: none for the culled
      for (int ch = 0; ch < 3; ++ch) pgS0[3 * i + ch] = kept ? basis[0][l] * gcol[ch][l] : 0.f;
      for (int k = 1; k < kept; ++k)
        for (int ch = 0; ch < 3; ++ch) sn[3 * (k - 1) + ch] = basis[k][l] * gcol[ch][l];
      std::fill(sn + 3 * std::max(kept - 1, 0), sn + 3 * K, 0.f);  // bands above the degree
    }
  }
  return {gP, gQ, gS, gO, gS0, gSN};
}

// In-place Adam on one tensor (single pass over memory), p -= lr/bc1 * m / (sqrt(v/bc2) + eps).
void adam_step(torch::Tensor param, torch::Tensor grad, torch::Tensor m, torch::Tensor v, double lr, double b1,
               double b2, double eps, int64_t t) {
  TORCH_CHECK(param.is_contiguous() && grad.is_contiguous() && m.is_contiguous() && v.is_contiguous(),
              "adam_step: contiguous tensors expected");
  const int64_t n = param.numel();
  float* p = param.data_ptr<float>();
  const float* g = grad.data_ptr<float>();
  float* pm = m.data_ptr<float>();
  float* pv = v.data_ptr<float>();
  const float fb1 = b1, fb2 = b2, feps = eps;
  const float step = lr / (1.0 - std::pow(b1, static_cast<double>(t)));
  const float ibc2 = 1.0 / (1.0 - std::pow(b2, static_cast<double>(t)));
#pragma omp parallel for simd schedule(dynamic, 16384) num_threads(threads())
  for (int64_t i = 0; i < n; ++i) {
    const float gi = g[i];
    const float mi = fb1 * pm[i] + (1.f - fb1) * gi;
    const float vi = fb2 * pv[i] + (1.f - fb2) * gi * gi;
    pm[i] = mi;
    pv[i] = vi;
    p[i] -= step * mi / (std::sqrt(vi * ibc2) + feps);
  }
}
