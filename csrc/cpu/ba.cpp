// C++ (CPU) dense bundle adjustment, twins of lgu_recon/ops/ba.py: the per-edge linearisation
// (ba_linearize), the pose system with the depths eliminated by the Schur complement
// (ba_reduce) and the depth back-substitution (ba_backsub).  The pose solve stays in torch
// (a damped Cholesky of a (6F, 6F) matrix).  The per-pixel maths is csrc/include/lgu/kernels.h.
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <vector>

#include "common.h"
#include "lgu/kernels.h"

namespace lgu_cpu {
namespace {

// Rays (x, y) of every pixel, interleaved as x[0..hw) then y[0..hw)
template <typename T>
std::vector<T> pixel_rays(const lgu::Intr<T>& k, int64_t hw, int64_t w) {
  std::vector<T> r(2 * hw);
  for (int64_t p = 0; p < hw; ++p) {
    r[p] = (T(p % w) - k.cx) / k.fx;
    r[hw + p] = (T(p / w) - k.cy) / k.fy;
  }
  return r;
}

// One edge of ba_linearize, in blocks of kBlock pixels: the per-pixel pieces into small
// arrays (a vectorisable loop), then the 27 sums of the block as SIMD dot products in T,
// added to double accumulators.
constexpr int kBlock = 128;

template <typename T>
void ba_edge(const T* G, lgu::Intr<T> k, const T* ray, const T* d, const T* tg, const T* wt,
             int64_t hw, double huber, double* Hout, double* gout, T* Ee, T* Cze, T* bze) {
  alignas(64) T Ju[6][kBlock], Jv[6][kBlock], wJu[6][kBlock], wJv[6][kBlock];
  alignas(64) T R0[kBlock], R1[kBlock], Z0[kBlock], Z1[kBlock], W0[kBlock], W1[kBlock];
  double acc[27] = {0};
  T Gl[12];
  for (int c = 0; c < 12; ++c) Gl[c] = G[c];
  for (int64_t p0 = 0; p0 < hw; p0 += kBlock) {
    const int n = int(hw - p0 < kBlock ? hw - p0 : kBlock);
#pragma omp simd
    for (int q = 0; q < n; ++q) {
      const int64_t p = p0 + q;
      lgu::BAPixel<T> px;
      lgu::ba_pixel_ray<T>(Gl, k, ray[p], ray[hw + p], d[p], tg[p], tg[hw + p], wt[p],
                           wt[hw + p], huber, px);
#pragma GCC unroll 6
      for (int a = 0; a < 6; ++a) {
        Ju[a][q] = px.Ju[a];
        Jv[a][q] = px.Jv[a];
        wJu[a][q] = px.w0 * px.Ju[a];
        wJv[a][q] = px.w1 * px.Jv[a];
      }
      R0[q] = px.r0;
      R1[q] = px.r1;
      Z0[q] = px.jz0;
      Z1[q] = px.jz1;
      W0[q] = px.w0;
      W1[q] = px.w1;
    }
    for (int a = 0; a < 6; ++a) {
      for (int b = a; b < 6; ++b) {
        T s = T(0);
#pragma omp simd reduction(+ : s)
        for (int q = 0; q < n; ++q) s += wJu[a][q] * Ju[b][q] + wJv[a][q] * Jv[b][q];
        acc[lgu::tri(a, b)] += double(s);
      }
      T s = T(0);
#pragma omp simd reduction(+ : s)
      for (int q = 0; q < n; ++q) s += wJu[a][q] * R0[q] + wJv[a][q] * R1[q];
      acc[21 + a] += double(s);
    }
    if (Ee) {
      for (int a = 0; a < 6; ++a) {
        T* out = Ee + a * hw + p0;
#pragma omp simd
        for (int q = 0; q < n; ++q) out[q] = wJu[a][q] * Z0[q] + wJv[a][q] * Z1[q];
      }
#pragma omp simd
      for (int q = 0; q < n; ++q) {
        const T wz0 = W0[q] * Z0[q], wz1 = W1[q] * Z1[q];
        Cze[p0 + q] = wz0 * Z0[q] + wz1 * Z1[q];
        bze[p0 + q] = wz0 * R0[q] + wz1 * R1[q];
      }
    }
  }
  for (int a = 0; a < 6; ++a) {
    for (int b = a; b < 6; ++b) Hout[a * 6 + b] = Hout[b * 6 + a] = acc[lgu::tri(a, b)];
    gout[a] = acc[21 + a];
  }
}

}  // namespace

// Dense-BA linearisation, twin of ops.ba._linearize: per edge the normal-equation pieces of
// J_j (J_i = -J_j Ad(G_ij) is applied by the caller).
//   G (E, 12) as above (dtype of disps), disps (P, h, w), intrinsics (1 or E, 4),
//   targets, weights (E, 2, hw) planar, ii (E,), huber < 0 for off, depth: also the per-pixel
//   depth pieces.
// Returns Hjj (E, 6, 6) float64, gj (E, 6) float64 and, when depth, Eij (E, 6, hw),
// Cz (E, hw), bz (E, hw) in the dtype of disps (empty tensors otherwise).
std::vector<at::Tensor> ba_linearize(const at::Tensor& G, const at::Tensor& disps,
                                     const at::Tensor& intr, const at::Tensor& targets,
                                     const at::Tensor& weights, const at::Tensor& ii,
                                     double huber, bool depth) {
  check_cpu(G, "G");
  check_cpu(disps, "disps");
  check_cpu(intr, "intrinsics");
  check_cpu(targets, "targets");
  check_cpu(weights, "weights");
  TORCH_CHECK(disps.dim() == 3, "disps must be (P, h, w)");
  const int64_t E = G.size(0), P = disps.size(0), hw = disps.size(1) * disps.size(2);
  const int64_t w = disps.size(2);
  TORCH_CHECK(G.dim() == 2 && G.size(1) == 12, "G must be (E, 12)");
  TORCH_CHECK(intr.dim() == 2 && intr.size(1) == 4 && (intr.size(0) == 1 || intr.size(0) == E),
              "intrinsics must be (1 or E, 4)");
  TORCH_CHECK(targets.numel() == E * 2 * hw && weights.numel() == E * 2 * hw,
              "targets and weights must be (E, 2, h*w)");
  for (const auto* t : {&G, &intr, &targets, &weights}) check_float(*t, disps, "inputs");
  check_index(ii, E, "ii");
  auto f64 = disps.options().dtype(at::kDouble);
  auto H = at::empty({E, 6, 6}, f64);
  auto gj = at::empty({E, 6}, f64);
  at::Tensor Eij = depth ? at::empty({E, 6, hw}, disps.options()) : at::empty({0}, disps.options());
  at::Tensor Cz = depth ? at::empty({E, hw}, disps.options()) : at::empty({0}, disps.options());
  at::Tensor bz = depth ? at::empty({E, hw}, disps.options()) : at::empty({0}, disps.options());
  const int64_t kstride = intr.size(0) == 1 ? 0 : 4;
  AT_DISPATCH_FLOATING_TYPES(disps.scalar_type(), "ba_linearize", [&] {
    using T = scalar_t;
    const T* g = G.data_ptr<T>();
    const T* dp = disps.data_ptr<T>();
    const T* kp = intr.data_ptr<T>();
    const T* tp = targets.data_ptr<T>();
    const T* wp = weights.data_ptr<T>();
    const int64_t* ip = ii.data_ptr<int64_t>();
    double* Hp = H.data_ptr<double>();
    double* gp = gj.data_ptr<double>();
    T* Ep = depth ? Eij.data_ptr<T>() : nullptr;
    T* Cp = depth ? Cz.data_ptr<T>() : nullptr;
    T* bp = depth ? bz.data_ptr<T>() : nullptr;
    for (int64_t e = 0; e < E; ++e) TORCH_CHECK(ip[e] >= 0 && ip[e] < P, "ii out of range");
    // rays of the shared intrinsics, computed once
    std::vector<T> rays;
    if (kstride == 0) rays = pixel_rays<T>(lgu::load_intr(kp), hw, w);
    at::parallel_for(0, E, 1, [&](int64_t e0, int64_t e1) {
      std::vector<T> own;
      for (int64_t e = e0; e < e1; ++e) {
        const lgu::Intr<T> k = lgu::load_intr(kp + kstride * e);
        if (kstride != 0) own = pixel_rays<T>(k, hw, w);
        const T* ray = kstride == 0 ? rays.data() : own.data();
        ba_edge<T>(g + 12 * e, k, ray, dp + ip[e] * hw, tp + e * 2 * hw, wp + e * 2 * hw, hw,
                   huber, Hp + 36 * e, gp + 6 * e, Ep ? Ep + e * 6 * hw : nullptr,
                   Cp ? Cp + e * hw : nullptr, bp ? bp + e * hw : nullptr);
      }
    });
  });
  return {H, gj, Eij, Cz, bz};
}

namespace {

// 6x6 row-major double helpers
inline void mat_tn(const double* A, const double* B, double* out) {  // A^T B
  for (int a = 0; a < 6; ++a)
    for (int b = 0; b < 6; ++b) {
      double s = 0.0;
      for (int c = 0; c < 6; ++c) s += A[c * 6 + a] * B[c * 6 + b];
      out[a * 6 + b] = s;
    }
}

inline void mat_nn(const double* A, const double* B, double* out) {  // A B
  for (int a = 0; a < 6; ++a)
    for (int b = 0; b < 6; ++b) {
      double s = 0.0;
      for (int c = 0; c < 6; ++c) s += A[a * 6 + c] * B[c * 6 + b];
      out[a * 6 + b] = s;
    }
}

// S (6F x 6F) += sign * block (transposed when `trans`) at pose pair (p, q); fixed poses (>= F)
// are skipped
inline void add_block(double* S, int64_t F, int64_t p, int64_t q, const double* blk,
                      double sign, bool trans = false) {
  if (p >= F || q >= F) return;
  const int64_t n = 6 * F;
  for (int a = 0; a < 6; ++a)
    for (int b = 0; b < 6; ++b)
      S[(6 * p + a) * n + 6 * q + b] += sign * (trans ? blk[b * 6 + a] : blk[a * 6 + b]);
}

inline void add_vec(double* v, int64_t F, int64_t p, const double* x, double sign) {
  if (p >= F) return;
  for (int a = 0; a < 6; ++a) v[6 * p + a] += sign * x[a];
}

// edges of each depth frame (CSR): start (K + 1), order (E) from kidx (E) in [0, K)
void frame_edges(const int64_t* kidx, int64_t E, int64_t K, std::vector<int64_t>& start,
                 std::vector<int64_t>& order) {
  start.assign(K + 1, 0);
  for (int64_t e = 0; e < E; ++e) {
    TORCH_CHECK(kidx[e] >= 0 && kidx[e] < K, "kidx out of range");
    ++start[kidx[e] + 1];
  }
  for (int64_t k = 0; k < K; ++k) start[k + 1] += start[k];
  std::vector<int64_t> fill(start.begin(), start.end() - 1);
  order.resize(E);
  for (int64_t e = 0; e < E; ++e) order[fill[kidx[e]]++] = e;
}

// The Gram blocks of one depth frame's m edges (edge numbers `edges`): G (6m x 6m) =
// E C^-1 E^T and u (6m) = E C^-1 bz, in float64 from float sums over blocks of 256 pixels.
// Qk, Qbzk: the frame's C^-1 and C^-1 bz (hw); scratch: a reused buffer.  (A register-tiled
// 4x4 kernel and MKL's GEMM, which needs a transposed copy, measured no faster here.)
template <typename T>
void frame_gram(const T* Eij, const T* Qk, const T* Qbzk, const int64_t* edges, int64_t m,
                int64_t hw, std::vector<T>& scratch, std::vector<double>& G,
                std::vector<double>& u) {
  constexpr int64_t kB = 256;
  const int64_t R = 6 * m;
  std::vector<const T*> rows(R);
  for (int64_t q = 0; q < m; ++q)
    for (int a = 0; a < 6; ++a) rows[6 * q + a] = Eij + (edges[q] * 6 + a) * hw;
  scratch.resize(R * hw);
  for (int64_t a = 0; a < R; ++a) {
    T* out = scratch.data() + a * hw;
    const T* in = rows[a];
#pragma omp simd
    for (int64_t p = 0; p < hw; ++p) out[p] = in[p] * Qk[p];
  }
  G.assign(R * R, 0.0);
  u.assign(R, 0.0);
  for (int64_t p0 = 0; p0 < hw; p0 += kB) {
    const int64_t n = std::min(kB, hw - p0);
    for (int64_t a = 0; a < R; ++a) {
      const T* wa = scratch.data() + a * hw + p0;
      for (int64_t b = a; b < R; ++b) {
        const T* eb = rows[b] + p0;
        T s = T(0);
#pragma omp simd reduction(+ : s)
        for (int64_t p = 0; p < n; ++p) s += wa[p] * eb[p];
        G[a * R + b] += double(s);
      }
      const T* ea = rows[a] + p0;
      const T* bq = Qbzk + p0;
      T s = T(0);
#pragma omp simd reduction(+ : s)
      for (int64_t p = 0; p < n; ++p) s += ea[p] * bq[p];
      u[a] += double(s);
    }
  }
  for (int64_t a = 0; a < R; ++a)
    for (int64_t b = 0; b < a; ++b) G[a * R + b] = G[b * R + a];
}

// dz of one depth frame: Qk (bzk - sum_e y_e^T E_e), y (m x 6) the edges' pose steps
template <typename T>
void frame_backsub(const T* Eij, const T* Qk, const T* bzk, const int64_t* edges,
                   const double* y, int64_t m, int64_t hw, std::vector<T>& acc, T* out) {
  acc.assign(hw, T(0));
  T* ap = acc.data();
  for (int64_t q = 0; q < m; ++q) {
    for (int a = 0; a < 6; ++a) {
      const T ya = T(y[6 * q + a]);
      const T* row = Eij + (edges[q] * 6 + a) * hw;
#pragma omp simd
      for (int64_t p = 0; p < hw; ++p) ap[p] += ya * row[p];
    }
  }
#pragma omp simd
  for (int64_t p = 0; p < hw; ++p) out[p] = Qk[p] * (bzk[p] - ap[p]);
}

struct ReduceArgs {
  int64_t E, K, hw, F;
};

ReduceArgs reduce_args(const at::Tensor& Ad, const at::Tensor& Eij, const at::Tensor& Q,
                       const at::Tensor& kidx, const at::Tensor& pi, const at::Tensor& pj,
                       const at::Tensor& pk, int64_t F) {
  check_cpu(Ad, "Ad");
  const int64_t E = Ad.size(0);
  TORCH_CHECK(Ad.scalar_type() == at::kDouble && Ad.numel() == 36 * E,
              "Ad must be (E, 6, 6) float64");
  TORCH_CHECK(F >= 0, "F must be >= 0");
  check_index(pi, E, "pi");
  check_index(pj, E, "pj");
  const int64_t K = Q.numel() > 0 ? Q.size(0) : 0;
  if (Eij.numel() > 0) {
    check_cpu(Eij, "Eij");
    check_cpu(Q, "Q");
    TORCH_CHECK(Q.dim() == 2, "Q must be (K, hw)");
    check_float(Q, Eij, "Q");
    TORCH_CHECK(Eij.numel() == E * 6 * Q.size(1), "Eij must be (E, 6, hw)");
    check_index(kidx, E, "kidx");
    check_index(pk, K, "pk");
  }
  return ReduceArgs{E, K, Q.numel() > 0 ? Q.size(1) : 0, F};
}

}  // namespace

// Dense-BA pose system with the depths eliminated, twin of ops.ba._pose_system followed by
// the Schur complement of ops.ba._schur_step:
//   S = H - E C^-1 E^T  (6F, 6F) and rhs = v - E C^-1 bz (6F,), both float64.
// Inputs are the linearisation (Hjj (E, 6, 6), gj (E, 6), Ad (E, 6, 6) float64; Eij (E, 6, hw)
// in the per-pixel dtype), Q = C^-1 and Qbz = C^-1 bz per depth frame (K, hw), the depth frame
// of each edge kidx (E,), and the window indices of the poses (F for a fixed one): pi, pj (E,)
// of each edge's source and target, pk (K,) of each depth frame.  Eij empty: no depth (motion
// only), S = H and rhs = v.
std::vector<at::Tensor> ba_reduce(const at::Tensor& Hjj, const at::Tensor& gj,
                                  const at::Tensor& Ad, const at::Tensor& Eij,
                                  const at::Tensor& Q, const at::Tensor& Qbz,
                                  const at::Tensor& kidx, const at::Tensor& pi,
                                  const at::Tensor& pj, const at::Tensor& pk, int64_t F) {
  const ReduceArgs r = reduce_args(Ad, Eij, Q, kidx, pi, pj, pk, F);
  check_cpu(Hjj, "Hjj");
  check_cpu(gj, "gj");
  TORCH_CHECK(Hjj.scalar_type() == at::kDouble && Hjj.numel() == 36 * r.E,
              "Hjj must be (E, 6, 6) float64");
  TORCH_CHECK(gj.scalar_type() == at::kDouble && gj.numel() == 6 * r.E,
              "gj must be (E, 6) float64");
  const bool depth = Eij.numel() > 0;
  if (depth) {
    check_cpu(Qbz, "Qbz");
    check_float(Qbz, Eij, "Qbz");
    TORCH_CHECK(Qbz.sizes() == Q.sizes(), "Qbz must be (K, hw)");
  }
  auto f64 = Ad.options();
  auto S = at::zeros({6 * F, 6 * F}, f64);
  auto rhs = at::zeros({6 * F}, f64);
  if (F == 0) return {S, rhs};
  double* Sp = S.data_ptr<double>();
  double* vp = rhs.data_ptr<double>();
  const double* Ap = Ad.data_ptr<double>();
  const int64_t* pip = pi.data_ptr<int64_t>();
  const int64_t* pjp = pj.data_ptr<int64_t>();
  {  // pose blocks: J_i = -J_j A, so H_ii = A^T H_jj A, H_ij = -A^T H_jj, g_i = -A^T g_j
    const double* Hp = Hjj.data_ptr<double>();
    const double* gp = gj.data_ptr<double>();
    double AtH[36], Hii[36], gi[6];
    for (int64_t e = 0; e < r.E; ++e) {
      const double* A = Ap + 36 * e;
      const double* H = Hp + 36 * e;
      mat_tn(A, H, AtH);
      mat_nn(AtH, A, Hii);
      add_block(Sp, F, pip[e], pip[e], Hii, 1.0);
      add_block(Sp, F, pip[e], pjp[e], AtH, -1.0);
      add_block(Sp, F, pjp[e], pip[e], AtH, -1.0, true);
      add_block(Sp, F, pjp[e], pjp[e], H, 1.0);
      for (int a = 0; a < 6; ++a) {
        double s = 0.0;
        for (int c = 0; c < 6; ++c) s += A[c * 6 + a] * gp[6 * e + c];
        gi[a] = s;
      }
      add_vec(vp, F, pip[e], gi, -1.0);
      add_vec(vp, F, pjp[e], gp + 6 * e, 1.0);
    }
  }
  if (!depth) return {S, rhs};

  std::vector<int64_t> start, order;
  frame_edges(kidx.data_ptr<int64_t>(), r.E, r.K, start, order);
  const int64_t* pkp = pk.data_ptr<int64_t>();
  const int64_t hw = r.hw;
  // per frame (in parallel): the Gram blocks G[e, f] = E_e C^-1 E_f^T of its m edges and
  // u_e = E_e C^-1 bz, as (6m, 6m) and (6m,) float64
  std::vector<char> needed(r.K, 0);  // frames whose depths touch a free pose
  for (int64_t e = 0; e < r.E; ++e) {
    if (pjp[e] < F) needed[kidx.data_ptr<int64_t>()[e]] = 1;
  }
  for (int64_t k = 0; k < r.K; ++k) needed[k] |= pkp[k] < F;
  std::vector<std::vector<double>> gram(r.K), ue(r.K);
  AT_DISPATCH_FLOATING_TYPES(Eij.scalar_type(), "ba_reduce", [&] {
    using T = scalar_t;
    at::parallel_for(0, r.K, 1, [&](int64_t k0, int64_t k1) {
      std::vector<T> scratch;
      for (int64_t k = k0; k < k1; ++k) {
        if (!needed[k] || start[k + 1] == start[k]) continue;
        frame_gram<T>(Eij.data_ptr<T>(), Q.data_ptr<T>() + k * hw, Qbz.data_ptr<T>() + k * hw,
                      order.data() + start[k], start[k + 1] - start[k], hw, scratch, gram[k],
                      ue[k]);
      }
    });
  });
  // the blocks into S and rhs (serial: they overlap)
  double Gef[36], AtG[36], Tf[36], Skk[36], tmp[36], ua[6];
  for (int64_t k = 0; k < r.K; ++k) {
    if (gram[k].empty()) continue;
    const int64_t m = start[k + 1] - start[k], R = 6 * m, pkk = pkp[k];
    const double* G = gram[k].data();
    for (int i = 0; i < 36; ++i) Skk[i] = 0.0;
    for (int64_t f = 0; f < m; ++f) {
      const int64_t ef = order[start[k] + f];
      for (int i = 0; i < 36; ++i) Tf[i] = 0.0;
      for (int64_t e = 0; e < m; ++e) {
        const int64_t ee = order[start[k] + e];
        for (int a = 0; a < 6; ++a)
          for (int b = 0; b < 6; ++b) Gef[a * 6 + b] = G[(6 * e + a) * R + 6 * f + b];
        add_block(Sp, F, pjp[ee], pjp[ef], Gef, -1.0);  // S_jj -= G
        mat_tn(Ap + 36 * ee, Gef, AtG);
        for (int i = 0; i < 36; ++i) Tf[i] += AtG[i];  // T_f = sum_e A_e^T G[e, f]
      }
      add_block(Sp, F, pkk, pjp[ef], Tf, 1.0);
      add_block(Sp, F, pjp[ef], pkk, Tf, 1.0, true);
      mat_nn(Tf, Ap + 36 * ef, tmp);
      for (int i = 0; i < 36; ++i) Skk[i] += tmp[i];
    }
    add_block(Sp, F, pkk, pkk, Skk, -1.0);
    for (int64_t e = 0; e < m; ++e) {  // rhs -= u: u_e at pose j, -A_e^T u_e at pose k
      const int64_t ee = order[start[k] + e];
      const double* u = ue[k].data() + 6 * e;
      add_vec(vp, F, pjp[ee], u, -1.0);
      const double* A = Ap + 36 * ee;
      for (int a = 0; a < 6; ++a) {
        double s = 0.0;
        for (int c = 0; c < 6; ++c) s += A[c * 6 + a] * u[c];
        ua[a] = s;
      }
      add_vec(vp, F, pkk, ua, 1.0);
    }
  }
  return {S, rhs};
}

// Depth back-substitution of ops.ba._schur_step: dz = C^-1 (bz - sum_e E_e^T (dx_j - A_e dx_k))
// per depth frame -> (K, hw) in the dtype of Eij.  dx (F, 6) float64 (fixed poses: a zero step);
// Q, bz (K, hw); other inputs as ba_reduce.
at::Tensor ba_backsub(const at::Tensor& dx, const at::Tensor& Ad, const at::Tensor& Eij,
                      const at::Tensor& Q, const at::Tensor& bz, const at::Tensor& kidx,
                      const at::Tensor& pi, const at::Tensor& pj, const at::Tensor& pk,
                      int64_t F) {
  const ReduceArgs r = reduce_args(Ad, Eij, Q, kidx, pi, pj, pk, F);
  check_cpu(dx, "dx");
  check_cpu(bz, "bz");
  TORCH_CHECK(dx.scalar_type() == at::kDouble && dx.numel() == 6 * F, "dx must be (F, 6) float64");
  TORCH_CHECK(Eij.numel() > 0, "ba_backsub needs the depth pieces");
  check_float(bz, Eij, "bz");
  TORCH_CHECK(bz.sizes() == Q.sizes(), "bz must be (K, hw)");
  auto dz = at::empty({r.K, r.hw}, Eij.options());
  std::vector<int64_t> start, order;
  frame_edges(kidx.data_ptr<int64_t>(), r.E, r.K, start, order);
  const double* xp = dx.data_ptr<double>();
  const double* Ap = Ad.data_ptr<double>();
  const int64_t* pip = pi.data_ptr<int64_t>();
  const int64_t* pjp = pj.data_ptr<int64_t>();
  const int64_t hw = r.hw;
  // the pose step of every edge, y_e = dx_j - A_e dx_i (zero steps for fixed poses), by frame
  std::vector<double> y(6 * r.E, 0.0);
  for (int64_t q = 0; q < r.E; ++q) {
    const int64_t e = order[q];
    double* ye = y.data() + 6 * q;
    if (pjp[e] < F)
      for (int a = 0; a < 6; ++a) ye[a] = xp[6 * pjp[e] + a];
    if (pip[e] < F) {
      const double* A = Ap + 36 * e;
      for (int a = 0; a < 6; ++a) {
        double s = 0.0;
        for (int c = 0; c < 6; ++c) s += A[a * 6 + c] * xp[6 * pip[e] + c];
        ye[a] -= s;
      }
    }
  }
  AT_DISPATCH_FLOATING_TYPES(Eij.scalar_type(), "ba_backsub", [&] {
    using T = scalar_t;
    at::parallel_for(0, r.K, 1, [&](int64_t k0, int64_t k1) {
      std::vector<T> acc;
      for (int64_t k = k0; k < k1; ++k) {
        frame_backsub<T>(Eij.data_ptr<T>(), Q.data_ptr<T>() + k * hw, bz.data_ptr<T>() + k * hw,
                         order.data() + start[k], y.data() + 6 * start[k],
                         start[k + 1] - start[k], hw, acc, dz.data_ptr<T>() + k * hw);
      }
    });
  });
  return dz;
}

}  // namespace lgu_cpu
