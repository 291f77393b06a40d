// C++ (CPU) twin of lgu_recon/ops/point_to_plane.py's linearize: the point-to-plane term's
// per-edge normal-equation pieces, one pass over each edge's sampled source pixels (the torch
// reference makes a dozen (E, m) temporaries per step, and its gather of the bilinear taps
// dominates).  Per pixel pair the maths is the reference's, in the inputs' dtype; the sums over
// pairs are in double.  The adjoints and the surfaces come from the reference (Python side).
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "common.h"

namespace lgu_cpu {
namespace {

// point_to_plane.HUBER_SIGMAS and NORMAL_COS, passed in so that Python keeps the one definition
struct Consts {
  double weight, gate, huber, normal_cos;
};

// The pieces of one edge: Hjj (6x6), gj (6), Hjf (6 x nk), Hff (nk x nk), gf (nk), pairs.
template <typename T>
int64_t edge_pieces(const T* g, const T* src, int64_t m, const T* target, int64_t tbase,
                    const T* k, int64_t h, int64_t w, int nk, const Consts& c, double* H,
                    double* gv, double* Hjf, double* Hff, double* gf) {
  const T R[9] = {g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8]};
  const T t[3] = {g[9], g[10], g[11]};
  const T fx = k[0], fy = k[1], cx = k[2], cy = k[3];
  const T* sx = src;
  const T* sy = src + m;
  const T* sz = src + 2 * m;
  const T* snx = src + 3 * m;
  const T* sny = src + 4 * m;
  const T* snz = src + 5 * m;
  const T* ssig = src + 6 * m;
  const T* sflag = src + 7 * m;
  int64_t pairs = 0;
  for (int64_t q = 0; q < m; ++q) {
    if (!(sflag[q] > T(0))) continue;
    const T Xs[3] = {sx[q], sy[q], sz[q]};
    T X[3];
    for (int a = 0; a < 3; ++a) X[a] = R[3 * a] * Xs[0] + R[3 * a + 1] * Xs[1] + R[3 * a + 2] * Xs[2] + t[a];
    const T Z = X[2];
    if (!(Z > T(1e-6))) continue;
    const T u = fx * X[0] / Z + cx, v = fy * X[1] / Z + cy;
    const T u0 = std::floor(u), v0 = std::floor(v);
    if (!(u0 >= T(0) && u0 <= T(w - 2) && v0 >= T(0) && v0 <= T(h - 2))) continue;
    const T fu = u - u0, fv = v - v0;
    const int64_t base = tbase + int64_t(v0) * w + int64_t(u0);
    const T* tap[4] = {target + 6 * base, target + 6 * (base + 1), target + 6 * (base + w),
                       target + 6 * (base + w + 1)};
    const T bil[4] = {(T(1) - fu) * (T(1) - fv), fu * (T(1) - fv), (T(1) - fu) * fv, fu * fv};
    bool planar = true;
    T ti[6] = {0, 0, 0, 0, 0, 0};
    for (int s = 0; s < 4; ++s) {
      planar = planar && tap[s][5] > T(0);
      for (int ch = 0; ch < 6; ++ch) ti[ch] += tap[s][ch] * bil[s];
    }
    if (!planar) continue;
    const T nn = std::max(ti[1] * ti[1] + ti[2] * ti[2] + ti[3] * ti[3], T(1e-30));
    const T inv = T(1) / std::sqrt(nn);
    const T N[3] = {ti[1] * inv, ti[2] * inv, ti[3] * inv};
    const T scale = T(1) / std::max(Z * ti[0], T(1e-12)) - T(1);
    const T r = (N[0] * X[0] + N[1] * X[1] + N[2] * X[2]) * scale;
    if (!(std::abs(r) < T(c.gate) * Z)) continue;
    const T ns[3] = {snx[q], sny[q], snz[q]};
    T cosn = 0;
    for (int a = 0; a < 3; ++a) cosn += (R[3 * a] * ns[0] + R[3 * a + 1] * ns[1] + R[3 * a + 2] * ns[2]) * N[a];
    if (!(cosn > T(c.normal_cos))) continue;
    const T s2 = ssig[q] * ssig[q] + ti[4] * ti[4];
    const T dev = std::abs(r) / std::sqrt(s2);
    const T W = T(c.weight) / s2 * (dev > T(c.huber) ? T(c.huber) / std::max(dev, T(1e-30)) : T(1));
    ++pairs;
    const double J[6] = {N[0], N[1], N[2], X[1] * N[2] - X[2] * N[1], X[2] * N[0] - X[0] * N[2],
                         X[0] * N[1] - X[1] * N[0]};
    const double Wd = W, rd = r;
    for (int a = 0; a < 6; ++a) {
      const double wa = Wd * J[a];
      for (int b = a; b < 6; ++b) H[6 * a + b] += wa * J[b];
      gv[a] += wa * rd;
    }
    if (nk) {
      // d(n . X' - n . Y) / d log f per axis (point_to_plane.linearize's Jf)
      double Jf[2];
      for (int a = 0; a < 2; ++a) {
        const T nR = N[0] * R[a] + N[1] * R[3 + a] + N[2] * R[6 + a];  // n . R e_a
        Jf[a] = N[a] * X[a] * (scale + T(1)) - nR * Xs[a];
      }
      if (nk == 1) Jf[0] += Jf[1];
      for (int b = 0; b < nk; ++b) {
        for (int a = 0; a < 6; ++a) Hjf[nk * a + b] += Wd * J[a] * Jf[b];
        for (int b2 = 0; b2 < nk; ++b2) Hff[nk * b + b2] += Wd * Jf[b] * Jf[b2];
        gf[b] += Wd * Jf[b] * rd;
      }
    }
  }
  for (int a = 0; a < 6; ++a)
    for (int b = 0; b < a; ++b) H[6 * a + b] = H[6 * b + a];
  return pairs;
}

}  // namespace

// G (E, 12) = G_ij as [R row-major, t]; sample (P, 8, m) and target (P * h * w, 6) of
// point_to_plane.Surfaces, row (frames,) each frame's block; ii, jj (E,); intrinsics (4,) of the
// grid (h, w).  Returns Hjj (E, 6, 6), gj (E, 6), pairs (E,) int64 and, with nk free log-focals,
// Hjf (E, 6, nk), Hff (E, nk, nk), gf (E, nk), all float64.
std::vector<at::Tensor> p2p_linearize(const at::Tensor& G, const at::Tensor& sample,
                                      const at::Tensor& target, const at::Tensor& row,
                                      const at::Tensor& ii, const at::Tensor& jj,
                                      const at::Tensor& intr, int64_t h, int64_t w,
                                      double weight, double gate, double huber,
                                      double normal_cos, int64_t nk) {
  check_cpu(G, "G");
  check_cpu(sample, "sample");
  check_cpu(target, "target");
  check_cpu(intr, "intrinsics");
  TORCH_CHECK(sample.dim() == 3 && sample.size(1) == 8, "sample must be (P, 8, m)");
  const int64_t E = G.size(0), P = sample.size(0), m = sample.size(2), hw = h * w;
  TORCH_CHECK(G.dim() == 2 && G.size(1) == 12, "G must be (E, 12)");
  TORCH_CHECK(target.dim() == 2 && target.size(0) == P * hw && target.size(1) == 6,
              "target must be (P * h * w, 6)");
  TORCH_CHECK(intr.numel() == 4, "intrinsics must have 4 values");
  TORCH_CHECK(nk >= 0 && nk <= 2, "nk must be 0, 1 or 2");
  TORCH_CHECK(h >= 2 && w >= 2, "the grid must be at least 2x2");
  check_float(G, sample, "G");
  check_float(target, sample, "target");
  check_float(intr, sample, "intrinsics");
  check_index(ii, E, "ii");
  check_index(jj, E, "jj");
  check_cpu(row, "row");
  TORCH_CHECK(row.scalar_type() == at::kLong && row.dim() == 1, "row must be (frames,) int64");
  const int64_t frames = row.size(0);
  const int64_t* ip = ii.data_ptr<int64_t>();
  const int64_t* jp = jj.data_ptr<int64_t>();
  const int64_t* rp = row.data_ptr<int64_t>();
  for (int64_t e = 0; e < E; ++e) {
    TORCH_CHECK(ip[e] >= 0 && ip[e] < frames && jp[e] >= 0 && jp[e] < frames,
                "ii/jj out of range");
    TORCH_CHECK(rp[ip[e]] >= 0 && rp[ip[e]] < P && rp[jp[e]] >= 0 && rp[jp[e]] < P,
                "an edge's frame has no surface");
  }
  const auto f64 = sample.options().dtype(at::kDouble);
  auto H = at::zeros({E, 6, 6}, f64);
  auto gv = at::zeros({E, 6}, f64);
  auto pairs = at::zeros({E}, sample.options().dtype(at::kLong));
  const int64_t nf = std::max<int64_t>(nk, 1);  // non-empty buffers for the pointers
  auto Hjf = at::zeros({E, 6, nf}, f64), Hff = at::zeros({E, nf, nf}, f64), gf = at::zeros({E, nf}, f64);
  const Consts c{weight, gate, huber, normal_cos};
  AT_DISPATCH_FLOATING_TYPES(sample.scalar_type(), "p2p_linearize", [&] {
    using T = scalar_t;
    const T* g = G.data_ptr<T>();
    const T* sp = sample.data_ptr<T>();
    const T* tp = target.data_ptr<T>();
    const T* k = intr.data_ptr<T>();
    double* Hp = H.data_ptr<double>();
    double* gp = gv.data_ptr<double>();
    double* Hfp = Hjf.data_ptr<double>();
    double* Hffp = Hff.data_ptr<double>();
    double* gfp = gf.data_ptr<double>();
    int64_t* pp = pairs.data_ptr<int64_t>();
    at::parallel_for(0, E, 8, [&](int64_t e0, int64_t e1) {
      for (int64_t e = e0; e < e1; ++e) {
        pp[e] = edge_pieces<T>(g + 12 * e, sp + rp[ip[e]] * 8 * m, m, tp, rp[jp[e]] * hw, k, h,
                               w, int(nk), c, Hp + 36 * e, gp + 6 * e, Hfp + 6 * nf * e,
                               Hffp + nf * nf * e, gfp + nf * e);
      }
    });
  });
  if (!nk) return {H, gv, pairs};
  return {H, gv, pairs, Hjf, Hff, gf};
}

}  // namespace lgu_cpu
