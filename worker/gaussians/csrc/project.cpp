// Fused per-gaussian stages for the CPU backend: EWA projection + SH colour (forward and backward) and Adam.
// Same maths as backends.project / backends.eval_sh (the torch reference used by the parity tests):
// colours use the view direction without gradient to the means, the Jacobian clamps x/z, y/z to the image
// plus 0.3 tan(fov/2) on each side.
#include <torch/extension.h>

#include <omp.h>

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

inline int sh_basis(int degree, float x, float y, float z, float* b) {
  b[0] = SH_C0;
  if (degree < 1) return 1;
  b[1] = -SH_C1 * y; b[2] = SH_C1 * z; b[3] = -SH_C1 * x;
  if (degree < 2) return 4;
  const float xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  b[4] = SH_C2[0] * xy; b[5] = SH_C2[1] * yz; b[6] = SH_C2[2] * (2 * zz - xx - yy); b[7] = SH_C2[3] * xz;
  b[8] = SH_C2[4] * (xx - yy);
  if (degree < 3) return 9;
  b[9] = SH_C3[0] * y * (3 * xx - yy); b[10] = SH_C3[1] * xy * z; b[11] = SH_C3[2] * y * (4 * zz - xx - yy);
  b[12] = SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy); b[13] = SH_C3[4] * x * (4 * zz - xx - yy);
  b[14] = SH_C3[5] * z * (xx - yy); b[15] = SH_C3[6] * x * (xx - 3 * yy);
  return 16;
}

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

inline void quat_rot(const float* q, float* Rq, float* qn) {
  const float nrm = std::max(std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12f);
  const float w = q[0] / nrm, x = q[1] / nrm, y = q[2] / nrm, z = q[3] / nrm;
  qn[0] = w; qn[1] = x; qn[2] = y; qn[3] = z;
  Rq[0] = 1 - 2 * (y * y + z * z); Rq[1] = 2 * (x * y - w * z); Rq[2] = 2 * (x * z + w * y);
  Rq[3] = 2 * (x * y + w * z); Rq[4] = 1 - 2 * (x * x + z * z); Rq[5] = 2 * (y * z - w * x);
  Rq[6] = 2 * (x * z - w * y); Rq[7] = 2 * (y * z + w * x); Rq[8] = 1 - 2 * (x * x + y * y);
}

}  // namespace

// -> means2d [N,2], conics [N,3], colors [N,3], opacities [N], depths [N], extents [N,2]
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
#pragma omp parallel for schedule(dynamic, 2048) num_threads(threads())
  for (int64_t i = 0; i < n; ++i) {
    const float* p = P + 3 * i;
    const float* R = cam.R;
    const float x = R[0] * p[0] + R[1] * p[1] + R[2] * p[2] + cam.t[0];
    const float y = R[3] * p[0] + R[4] * p[1] + R[5] * p[2] + cam.t[1];
    const float z = R[6] * p[0] + R[7] * p[1] + R[8] * p[2] + cam.t[2];
    const float zc = std::max(z, cam.near);
    const float u = x / zc, v = y / zc;
    pm2[2 * i] = cam.fx * u + cam.cx;
    pm2[2 * i + 1] = cam.fy * v + cam.cy;
    pdep[i] = z;
    const float uc = std::min(std::max(u, -cam.lx0), cam.lx1);
    const float vc = std::min(std::max(v, -cam.ly0), cam.ly1);
    const float iz = 1.f / zc;
    const float J00 = cam.fx * iz, J02 = -cam.fx * uc * iz, J11 = cam.fy * iz, J12 = -cam.fy * vc * iz;
    // JW (2x3) = J @ R
    float JW[6];
    for (int j = 0; j < 3; ++j) {
      JW[j] = J00 * R[j] + J02 * R[6 + j];
      JW[3 + j] = J11 * R[3 + j] + J12 * R[6 + j];
    }
    float Rq[9], qn[4];
    quat_rot(Q + 4 * i, Rq, qn);
    const float s[3] = {std::exp(LS[3 * i]), std::exp(LS[3 * i + 1]), std::exp(LS[3 * i + 2])};
    // M = JW @ Rq @ diag(s)
    float M[6];
    for (int r = 0; r < 2; ++r)
      for (int j = 0; j < 3; ++j)
        M[3 * r + j] = (JW[3 * r] * Rq[j] + JW[3 * r + 1] * Rq[3 + j] + JW[3 * r + 2] * Rq[6 + j]) * s[j];
    const float a = M[0] * M[0] + M[1] * M[1] + M[2] * M[2] + cam.blur;
    const float b = M[0] * M[3] + M[1] * M[4] + M[2] * M[5];
    const float c = M[3] * M[3] + M[4] * M[4] + M[5] * M[5] + cam.blur;
    const float det = std::max(a * c - b * b, 1e-12f);
    pcn[3 * i] = c / det; pcn[3 * i + 1] = -b / det; pcn[3 * i + 2] = a / det;
    const float o = 1.f / (1.f + std::exp(-OL[i]));
    pop[i] = o;
    const float k2 = 2.f * std::log(std::max(255.f * o, 1.f));
    const float ex = std::sqrt(k2 * a), ey = std::sqrt(k2 * c);
    const float mx = pm2[2 * i], my = pm2[2 * i + 1];
    const bool ok = z > cam.near && o >= 1.f / 255.f && mx + ex > 0 && mx - ex < cam.W && my + ey > 0 &&
                    my - ey < cam.H;
    pext[2 * i] = ok ? ex : 0.f;
    pext[2 * i + 1] = ok ? ey : 0.f;
    // colour
    float dx = p[0] - cam.campos[0], dy = p[1] - cam.campos[1], dz = p[2] - cam.campos[2];
    const float dn = std::max(std::sqrt(dx * dx + dy * dy + dz * dz), 1e-9f);
    dx /= dn; dy /= dn; dz /= dn;
    float basis[16];
    const int nb = sh_basis(deg, dx, dy, dz, basis);
    for (int ch = 0; ch < 3; ++ch) {
      float acc = basis[0] * S0[3 * i + ch];
      for (int k = 1; k < nb; ++k) acc += basis[k] * SN[(i * K + (k - 1)) * 3 + ch];
      pcol[3 * i + ch] = std::max(acc + 0.5f, 0.f);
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
#pragma omp parallel for schedule(dynamic, 2048) num_threads(threads())
  for (int64_t i = 0; i < n; ++i) {
    // opacity (sigmoid) gets its gradient even when culled only through the rasterizer, which is 0 then
    const float o = OP[i];
    pgO[i] = GOP[i] * o * (1.f - o);
    if (!(EXT[2 * i] > 0.f)) {
      std::fill_n(pgP + 3 * i, 3, 0.f); std::fill_n(pgQ + 4 * i, 4, 0.f); std::fill_n(pgS + 3 * i, 3, 0.f);
      std::fill_n(pgS0 + 3 * i, 3, 0.f); std::fill_n(pgSN + i * K * 3, K * 3, 0.f);
      continue;
    }
    const float* p = P + 3 * i;
    const float* R = cam.R;
    // colour backward (direction has no gradient)
    {
      float dx = p[0] - cam.campos[0], dy = p[1] - cam.campos[1], dz = p[2] - cam.campos[2];
      const float dn = std::max(std::sqrt(dx * dx + dy * dy + dz * dz), 1e-9f);
      dx /= dn; dy /= dn; dz /= dn;
      float basis[16];
      const int nb = sh_basis(deg, dx, dy, dz, basis);
      for (int ch = 0; ch < 3; ++ch) {
        const float g = COL[3 * i + ch] > 0.f ? GCOL[3 * i + ch] : 0.f;
        pgS0[3 * i + ch] = basis[0] * g;
        for (int k = 1; k < nb; ++k) pgSN[(i * K + (k - 1)) * 3 + ch] = basis[k] * g;
      }
      std::fill(pgSN + (i * K + std::max(nb - 1, 0)) * 3, pgSN + (i + 1) * K * 3, 0.f);  // bands above the degree
    }
    const float x = R[0] * p[0] + R[1] * p[1] + R[2] * p[2] + cam.t[0];
    const float y = R[3] * p[0] + R[4] * p[1] + R[5] * p[2] + cam.t[1];
    const float z = R[6] * p[0] + R[7] * p[1] + R[8] * p[2] + cam.t[2];
    const float iz = 1.f / z;
    const float u = x * iz, v = y * iz;
    const bool inx = u > -cam.lx0 && u < cam.lx1, iny = v > -cam.ly0 && v < cam.ly1;
    const float uc = std::min(std::max(u, -cam.lx0), cam.lx1);
    const float vc = std::min(std::max(v, -cam.ly0), cam.ly1);
    const float J00 = cam.fx * iz, J02 = -cam.fx * uc * iz, J11 = cam.fy * iz, J12 = -cam.fy * vc * iz;
    float JW[6];
    for (int j = 0; j < 3; ++j) {
      JW[j] = J00 * R[j] + J02 * R[6 + j];
      JW[3 + j] = J11 * R[3 + j] + J12 * R[6 + j];
    }
    float Rq[9], qn[4];
    quat_rot(Q + 4 * i, Rq, qn);
    const float s[3] = {std::exp(LS[3 * i]), std::exp(LS[3 * i + 1]), std::exp(LS[3 * i + 2])};
    float RS[9];  // Rq diag(s)
    for (int r = 0; r < 3; ++r)
      for (int j = 0; j < 3; ++j) RS[3 * r + j] = Rq[3 * r + j] * s[j];
    float M[6];
    for (int r = 0; r < 2; ++r)
      for (int j = 0; j < 3; ++j)
        M[3 * r + j] = JW[3 * r] * RS[j] + JW[3 * r + 1] * RS[3 + j] + JW[3 * r + 2] * RS[6 + j];
    const float a = M[0] * M[0] + M[1] * M[1] + M[2] * M[2] + cam.blur;
    const float b = M[0] * M[3] + M[1] * M[4] + M[2] * M[5];
    const float c = M[3] * M[3] + M[4] * M[4] + M[5] * M[5] + cam.blur;
    const float det_raw = a * c - b * b;
    const float det = std::max(det_raw, 1e-12f);
    const float A = c / det, B = -b / det, C = a / det;  // inverse covariance
    // dL/dSigma = -Sinv G Sinv with G = [[gA, gB/2], [gB/2, gC]]
    const float gA = GC[3 * i], gB = 0.5f * GC[3 * i + 1], gC = GC[3 * i + 2];
    float ga, gb, gc;
    if (det_raw > 1e-12f) {
      // X = Sinv G, then Y = X Sinv
      const float X00 = A * gA + B * gB, X01 = A * gB + B * gC, X10 = B * gA + C * gB, X11 = B * gB + C * gC;
      const float Y00 = X00 * A + X01 * B, Y01 = X00 * B + X01 * C, Y11 = X10 * B + X11 * C;
      ga = -Y00; gc = -Y11; gb = -2.f * Y01;  // b appears at (0,1) and (1,0)
    } else {
      // det clamped: conic = (c, -b, a) / const
      ga = GC[3 * i + 2] / det; gc = GC[3 * i] / det; gb = -GC[3 * i + 1] / det;
    }
    // cov = M M^T: dL/dM = 2 Gs M with Gs = [[ga, gb/2], [gb/2, gc]]
    float gM[6];
    for (int j = 0; j < 3; ++j) {
      gM[j] = 2.f * ga * M[j] + gb * M[3 + j];
      gM[3 + j] = gb * M[j] + 2.f * gc * M[3 + j];
    }
    // M = JW RS: dJW = gM RS^T, dRS = JW^T gM
    float gJW[6];
    for (int r = 0; r < 2; ++r)
      for (int k = 0; k < 3; ++k)
        gJW[3 * r + k] = gM[3 * r] * RS[3 * k] + gM[3 * r + 1] * RS[3 * k + 1] + gM[3 * r + 2] * RS[3 * k + 2];
    float gRS[9];
    for (int k = 0; k < 3; ++k)
      for (int j = 0; j < 3; ++j) gRS[3 * k + j] = JW[k] * gM[j] + JW[3 + k] * gM[3 + j];
    // RS = Rq diag(s)
    float gRq[9];
    for (int k = 0; k < 3; ++k)
      for (int j = 0; j < 3; ++j) gRq[3 * k + j] = gRS[3 * k + j] * s[j];
    for (int j = 0; j < 3; ++j) {
      const float gs = gRS[j] * Rq[j] + gRS[3 + j] * Rq[3 + j] + gRS[6 + j] * Rq[6 + j];
      pgS[3 * i + j] = gs * s[j];
    }
    // quaternion
    {
      const float w = qn[0], qx = qn[1], qy = qn[2], qz = qn[3];
      const float* G = gRq;
      const float dw = 2.f * (-qz * G[1] + qy * G[2] + qz * G[3] - qx * G[5] - qy * G[6] + qx * G[7]);
      const float dx = 2.f * (qy * G[1] + qz * G[2] + qy * G[3] - 2.f * qx * G[4] - w * G[5] + qz * G[6] +
                              w * G[7] - 2.f * qx * G[8]);
      const float dy = 2.f * (-2.f * qy * G[0] + qx * G[1] + w * G[2] + qx * G[3] + qz * G[5] - w * G[6] +
                              qz * G[7] - 2.f * qy * G[8]);
      const float dz = 2.f * (-2.f * qz * G[0] - w * G[1] + qx * G[2] + w * G[3] - 2.f * qz * G[4] +
                              qy * G[5] + qx * G[6] + qy * G[7]);
      const float* q = Q + 4 * i;
      const float nrm = std::max(std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12f);
      const float dot = w * dw + qx * dx + qy * dy + qz * dz;
      pgQ[4 * i] = (dw - w * dot) / nrm;
      pgQ[4 * i + 1] = (dx - qx * dot) / nrm;
      pgQ[4 * i + 2] = (dy - qy * dot) / nrm;
      pgQ[4 * i + 3] = (dz - qz * dot) / nrm;
    }
    // JW = J R: dJ = gJW R^T (only the non-zero entries of J matter)
    const float gJ00 = gJW[0] * R[0] + gJW[1] * R[1] + gJW[2] * R[2];
    const float gJ02 = gJW[0] * R[6] + gJW[1] * R[7] + gJW[2] * R[8];
    const float gJ11 = gJW[3] * R[3] + gJW[4] * R[4] + gJW[5] * R[5];
    const float gJ12 = gJW[3] * R[6] + gJW[4] * R[7] + gJW[5] * R[8];
    // camera-space point gradient
    float gx = GM[2 * i] * cam.fx * iz;
    float gy = GM[2 * i + 1] * cam.fy * iz;
    float gz = -(GM[2 * i] * cam.fx * u + GM[2 * i + 1] * cam.fy * v) * iz;
    gz += -gJ00 * cam.fx * iz * iz - gJ11 * cam.fy * iz * iz;
    // J02 = -fx uc / z with uc = x / z when not clamped
    if (inx) {
      gx += -gJ02 * cam.fx * iz * iz;
      gz += 2.f * gJ02 * cam.fx * uc * iz * iz;
    } else {
      gz += gJ02 * cam.fx * uc * iz * iz;
    }
    if (iny) {
      gy += -gJ12 * cam.fy * iz * iz;
      gz += 2.f * gJ12 * cam.fy * vc * iz * iz;
    } else {
      gz += gJ12 * cam.fy * vc * iz * iz;
    }
    // world: p_c = R p + t
    for (int j = 0; j < 3; ++j) pgP[3 * i + j] = R[j] * gx + R[3 + j] * gy + R[6 + j] * gz;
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
