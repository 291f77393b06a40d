// C++ (CPU) dense bundle adjustment, twins of lgu_recon/ops/ba.py: the per-edge linearisation
// (ba_linearize), one Gauss-Newton system with the depths eliminated by the Schur complement
// (ba_assemble: linearisation, depth blocks and Schur complement in one pass) and the depth
// back-substitution (ba_backsub).  The pose solve stays in torch (a damped Cholesky of a
// (6F, 6F) matrix).  All three also take free log-focals (ops.ba.calibrating_ba: the pose system
// bordered by them, the depths eliminated).  The per-pixel maths is csrc/include/lgu/kernels.h.
#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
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

// Pixels per block of the linearisation (its per-pixel arrays stay in L1)
constexpr int kBlock = 128;

// SIMD vectors of the widest width the build targets, for the register-tiled sums
#if defined(__AVX512F__)
constexpr int kVecBytes = 64;
#else
constexpr int kVecBytes = 32;
#endif
template <typename T>
struct VecOf;
template <>
struct VecOf<float> {
  typedef float type __attribute__((vector_size(kVecBytes), aligned(4)));
};
template <>
struct VecOf<double> {
  typedef double type __attribute__((vector_size(kVecBytes), aligned(8)));
};
template <typename T>
using Vec = typename VecOf<T>::type;  // loads need no alignment

// The block sums of rows A0 <= a < A1 of edge_block's 27 (see there) from its per-pixel arrays:
// vector accumulators over the block (one load of each array per vector of pixels), reduced
// once at the end and added to acc in double.
template <typename T, int A0, int A1>
inline void row_sums(const T (*wJu)[kBlock], const T (*wJv)[kBlock], const T (*Ju)[kBlock],
                     const T (*Jv)[kBlock], const T* R0, const T* R1, int n, double* acc) {
  constexpr int L = kVecBytes / int(sizeof(T));
  constexpr int NS = (A1 - A0) * 7 - (A1 * (A1 - 1) - A0 * (A0 - 1)) / 2;  // sum of 7 - a
  using V = Vec<T>;
  auto ld = [](const T* x) { return *reinterpret_cast<const V*>(x); };
  V s[NS] = {};
  int q = 0;
  for (; q + L <= n; q += L) {
    V ju[6], jv[6];
#pragma GCC unroll 6
    for (int b = A0; b < 6; ++b) {
      ju[b] = ld(Ju[b] + q);
      jv[b] = ld(Jv[b] + q);
    }
    const V r0 = ld(R0 + q), r1 = ld(R1 + q);
    int i = 0;
#pragma GCC unroll 6
    for (int a = A0; a < A1; ++a) {
      const V wu = ld(wJu[a] + q), wv = ld(wJv[a] + q);
#pragma GCC unroll 6
      for (int b = a; b < 6; ++b) s[i++] += wu * ju[b] + wv * jv[b];
      s[i++] += wu * r0 + wv * r1;
    }
  }
  T t[NS];
  for (int i = 0; i < NS; ++i) {
    t[i] = T(0);
    for (int l = 0; l < L; ++l) t[i] += s[i][l];
  }
  for (; q < n; ++q) {  // the tail, one pixel at a time
    int i = 0;
    for (int a = A0; a < A1; ++a) {
      for (int b = a; b < 6; ++b) t[i++] += wJu[a][q] * Ju[b][q] + wJv[a][q] * Jv[b][q];
      t[i++] += wJu[a][q] * R0[q] + wJv[a][q] * R1[q];
    }
  }
  int i = 0;
  for (int a = A0; a < A1; ++a) {
    for (int b = a; b < 6; ++b) acc[lgu::tri(a, b)] += double(t[i++]);
    acc[21 + a] += double(t[i++]);
  }
}

// The per-edge sums of NK free log-focals (rows J_f), in double: J_j^T W J_f (6 x NK,
// row-major), the upper triangle of J_f^T W J_f (row by row), J_f^T W r, r^T W r, and the
// number of weights > 0
template <int NK>
struct FocalSums {
  static constexpr int kHff = 6 * NK, kGf = kHff + NK * (NK + 1) / 2, kChi2 = kGf + NK;
  static constexpr int kNobs = kChi2 + 1, kSize = kNobs + 1;
};

// The block sums of FocalSums from edge_block's per-pixel arrays and the rows F (unweighted
// J_f), as row_sums does them: vector accumulators over the block, the tail one pixel at a time,
// added to acc in double.
template <typename T, int NK>
inline void focal_sums(const T (*wJu)[kBlock], const T (*wJv)[kBlock], const T (*Fu)[kBlock],
                       const T (*Fv)[kBlock], const T* W0, const T* W1, const T* R0,
                       const T* R1, int n, double* acc) {
  using S = FocalSums<NK>;
  constexpr int L = kVecBytes / int(sizeof(T));
  using V = Vec<T>;
  // the sums over L pixels (ld: vectors, s: V[]) or one pixel (scalars, T[]) at q
  auto step = [&](auto ld, int q, auto* s) {
    const auto w0 = ld(W0 + q), w1 = ld(W1 + q), r0 = ld(R0 + q), r1 = ld(R1 + q);
    decltype(ld(W0)) fu[NK], fv[NK], wfu[NK], wfv[NK];
    for (int f = 0; f < NK; ++f) {
      fu[f] = ld(Fu[f] + q);
      fv[f] = ld(Fv[f] + q);
      wfu[f] = w0 * fu[f];
      wfv[f] = w1 * fv[f];
    }
#pragma GCC unroll 6
    for (int a = 0; a < 6; ++a) {
      const auto wu = ld(wJu[a] + q), wv = ld(wJv[a] + q);
      for (int f = 0; f < NK; ++f) s[a * NK + f] += wu * fu[f] + wv * fv[f];
    }
    int i = S::kHff;
    for (int f = 0; f < NK; ++f)
      for (int g = f; g < NK; ++g) s[i++] += wfu[f] * fu[g] + wfv[f] * fv[g];
    for (int f = 0; f < NK; ++f) s[S::kGf + f] += wfu[f] * r0 + wfv[f] * r1;
    s[S::kChi2] += w0 * r0 * r0 + w1 * r1 * r1;
  };
  V s[S::kNobs] = {};
  int q = 0;
  for (; q + L <= n; q += L) step([](const T* x) { return *reinterpret_cast<const V*>(x); }, q, s);
  T t[S::kNobs];
  for (int i = 0; i < S::kNobs; ++i) {
    t[i] = T(0);
    for (int l = 0; l < L; ++l) t[i] += s[i][l];
  }
  for (; q < n; ++q) step([](const T* x) { return *x; }, q, t);
  for (int i = 0; i < S::kNobs; ++i) acc[i] += double(t[i]);
  int count = 0;
  for (int p = 0; p < n; ++p) count += int(W0[p] > T(0)) + int(W1[p] > T(0));
  acc[S::kNobs] += count;
}

// One block of n <= kBlock pixels of one edge (pointers at the block's first pixel): the
// per-pixel pieces into small arrays (a vectorisable loop), then the block's 27 sums by
// row_sums, added to the double accumulators acc (21 of the upper triangle of
// J_j^T W J_j by lgu::tri, then 6 of J_j^T W r).  With E given: the 6 rows of J_j^T W J_z
// (row a at E + a * es) and the depth pieces J_z^T W J_z, J_z^T W r into Cz, bz (stored, or
// added when Accumulate).  With NK > 0 free log-focals also their FocalSums into facc and,
// with E, the NK rows of J_f^T W J_z (row f at Ef + f * es, stored or added as Cz).

template <typename T, bool Accumulate, int NK = 0>
void edge_block(const T* Gl, const lgu::Intr<T>& k, const T* rx, const T* ry, const T* d,
                const T* tu, const T* tv, const T* wu, const T* wv, int n, double huber,
                double* acc, T* E, int64_t es, T* Cz, T* bz, double* facc = nullptr,
                T* Ef = nullptr) {
  alignas(64) T Ju[6][kBlock], Jv[6][kBlock], wJu[6][kBlock], wJv[6][kBlock];
  alignas(64) T R0[kBlock], R1[kBlock], Z0[kBlock], Z1[kBlock], W0[kBlock], W1[kBlock];
  alignas(64) T Fu[NK > 0 ? NK : 1][kBlock], Fv[NK > 0 ? NK : 1][kBlock];  // unused at NK = 0
#pragma omp simd
  for (int q = 0; q < n; ++q) {
    lgu::BAPixel<T> px;
    lgu::ba_pixel_ray<T>(Gl, k, rx[q], ry[q], d[q], tu[q], tv[q], wu[q], wv[q], huber, px);
    if constexpr (NK > 0) {
      lgu::ba_focal_ray<T, NK>(Gl, k, rx[q], ry[q], d[q], &Fu[0][q], &Fv[0][q], kBlock);
    }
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
  // rows 0-2 (18 sums) and 3-5 (9): few enough accumulators to stay in registers
  row_sums<T, 0, 3>(wJu, wJv, Ju, Jv, R0, R1, n, acc);
  row_sums<T, 3, 6>(wJu, wJv, Ju, Jv, R0, R1, n, acc);
  if constexpr (NK > 0) focal_sums<T, NK>(wJu, wJv, Fu, Fv, W0, W1, R0, R1, n, facc);
  if (!E) return;
  for (int a = 0; a < 6; ++a) {
    T* out = E + a * es;
#pragma omp simd
    for (int q = 0; q < n; ++q) out[q] = wJu[a][q] * Z0[q] + wJv[a][q] * Z1[q];
  }
  if constexpr (NK > 0) {
    for (int f = 0; f < NK; ++f) {
      T* out = Ef + f * es;
#pragma omp simd
      for (int q = 0; q < n; ++q) {
        const T v = W0[q] * Fu[f][q] * Z0[q] + W1[q] * Fv[f][q] * Z1[q];
        out[q] = Accumulate ? out[q] + v : v;
      }
    }
  }
#pragma omp simd
  for (int q = 0; q < n; ++q) {
    const T wz0 = W0[q] * Z0[q], wz1 = W1[q] * Z1[q];
    const T c = wz0 * Z0[q] + wz1 * Z1[q], b = wz0 * R0[q] + wz1 * R1[q];
    Cz[q] = Accumulate ? Cz[q] + c : c;
    bz[q] = Accumulate ? bz[q] + b : b;
  }
}

// the 27 sums of edge_block as Hjj (6, 6) and gj (6,)
inline void unpack_sums(const double* acc, double* H, double* g) {
  for (int a = 0; a < 6; ++a) {
    for (int b = a; b < 6; ++b) H[a * 6 + b] = H[b * 6 + a] = acc[lgu::tri(a, b)];
    g[a] = acc[21 + a];
  }
}

// Where ba_linearize writes the focal pieces of one edge (nk > 0; see there)
template <typename T>
struct FocalRows {
  double *Hjf, *Hff, *gf, *chi2, *nobs;  // (6, nk), (nk, nk), (nk,), (1,), (1,)
  T* Ef;  // (nk, hw), null without depth
};

// the FocalSums of NK log-focals into their FocalRows
template <int NK, typename T>
void unpack_focal(const double* acc, const FocalRows<T>& o) {
  using S = FocalSums<NK>;
  for (int i = 0; i < 6 * NK; ++i) o.Hjf[i] = acc[i];
  int i = S::kHff;
  for (int f = 0; f < NK; ++f)
    for (int g = f; g < NK; ++g, ++i) o.Hff[f * NK + g] = o.Hff[g * NK + f] = acc[i];
  for (int f = 0; f < NK; ++f) o.gf[f] = acc[S::kGf + f];
  *o.chi2 = acc[S::kChi2];
  *o.nobs = acc[S::kNobs];
}

// One edge of ba_linearize with NK free log-focals (fo unused at NK = 0): targets and weights
// planar (2, hw), outputs at the edge's rows
template <typename T, int NK>
void ba_edge(const T* G, lgu::Intr<T> k, const T* ray, const T* d, const T* tg, const T* wt,
             int64_t hw, double huber, double* Hout, double* gout, T* Ee, T* Cze, T* bze,
             const FocalRows<T>& fo) {
  double acc[27] = {0};
  double facc[FocalSums<NK>::kSize] = {0};
  T Gl[12];
  for (int c = 0; c < 12; ++c) Gl[c] = G[c];
  for (int64_t p0 = 0; p0 < hw; p0 += kBlock) {
    const int n = int(hw - p0 < kBlock ? hw - p0 : kBlock);
    edge_block<T, false, NK>(Gl, k, ray + p0, ray + hw + p0, d + p0, tg + p0, tg + hw + p0,
                             wt + p0, wt + hw + p0, n, huber, acc, Ee ? Ee + p0 : nullptr, hw,
                             Cze ? Cze + p0 : nullptr, bze ? bze + p0 : nullptr, facc,
                             fo.Ef ? fo.Ef + p0 : nullptr);
  }
  unpack_sums(acc, Hout, gout);
  if constexpr (NK > 0) unpack_focal<NK>(facc, fo);
}

}  // namespace

// Dense-BA linearisation, twin of ops.ba._linearize: per edge the normal-equation pieces of
// J_j (J_i = -J_j Ad(G_ij) is applied by the caller).
//   G (E, 12) as above (dtype of disps), disps (P, h, w), intrinsics (1 or E, 4),
//   targets, weights (E, 2, hw) planar, ii (E,), huber < 0 for off, depth: also the per-pixel
//   depth pieces, nk: 0, 1 or 2 free log-focals (J_f as projective.focal_jacobians_planar).
// Returns Hjj (E, 6, 6) float64, gj (E, 6) float64 and, when depth, Eij (E, 6, hw),
// Cz (E, hw), bz (E, hw) in the dtype of disps (empty tensors otherwise); with nk > 0 also
// Hjf (E, 6, nk), Hff (E, nk, nk), gf (E, nk), Ef (E, nk, hw) (dtype of disps; empty without
// depth), chi2 = r^T W r (E,) and nobs (E,), the weights > 0, all float64 but Ef.
std::vector<at::Tensor> ba_linearize(const at::Tensor& G, const at::Tensor& disps,
                                     const at::Tensor& intr, const at::Tensor& targets,
                                     const at::Tensor& weights, const at::Tensor& ii,
                                     double huber, bool depth, int64_t nk) {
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
  TORCH_CHECK(nk >= 0 && nk <= 2, "nk must be 0, 1 or 2");
  auto f64 = disps.options().dtype(at::kDouble);
  auto H = at::empty({E, 6, 6}, f64);
  auto gj = at::empty({E, 6}, f64);
  at::Tensor Eij = depth ? at::empty({E, 6, hw}, disps.options()) : at::empty({0}, disps.options());
  at::Tensor Cz = depth ? at::empty({E, hw}, disps.options()) : at::empty({0}, disps.options());
  at::Tensor bz = depth ? at::empty({E, hw}, disps.options()) : at::empty({0}, disps.options());
  at::Tensor Hjf = at::empty({E, 6, nk}, f64), Hff = at::empty({E, nk, nk}, f64);
  at::Tensor gf = at::empty({E, nk}, f64), chi2 = at::empty({nk ? E : 0}, f64);
  at::Tensor nobs = at::empty({nk ? E : 0}, f64);
  at::Tensor Ef = depth ? at::empty({E, nk, hw}, disps.options()) : at::empty({0}, disps.options());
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
    double* Hjfp = Hjf.data_ptr<double>();
    double* Hffp = Hff.data_ptr<double>();
    double* gfp = gf.data_ptr<double>();
    double* chi2p = chi2.data_ptr<double>();
    double* nobsp = nobs.data_ptr<double>();
    T* Efp = depth && nk ? Ef.data_ptr<T>() : nullptr;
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
        FocalRows<T> fo{};
        if (nk)
          fo = {Hjfp + 6 * nk * e, Hffp + nk * nk * e, gfp + nk * e, chi2p + e, nobsp + e,
                Efp ? Efp + e * nk * hw : nullptr};
        // nk picks the instantiation per edge, outside the loops over pixels
        auto edge = nk == 0 ? ba_edge<T, 0> : nk == 1 ? ba_edge<T, 1> : ba_edge<T, 2>;
        edge(g + 12 * e, k, ray, dp + ip[e] * hw, tp + e * 2 * hw, wp + e * 2 * hw, hw, huber,
             Hp + 36 * e, gp + 6 * e, Ep ? Ep + e * 6 * hw : nullptr, Cp ? Cp + e * hw : nullptr,
             bp ? bp + e * hw : nullptr, fo);
      }
    });
  });
  if (nk == 0) return {H, gj, Eij, Cz, bz};
  return {H, gj, Eij, Cz, bz, Hjf, Hff, gf, Ef, chi2, nobs};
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

// The system being assembled: S (n x n) and rhs (n,), n = 6F + nk: the F free poses, then the
// nk free log-focals
struct System {
  double *S, *rhs;
  int64_t F, n;
  double& at(int64_t r, int64_t c) const { return S[r * n + c]; }
};

// S += sign * block (transposed when `trans`) at pose pair (p, q); fixed poses (>= F) are skipped
inline void add_block(const System& s, int64_t p, int64_t q, const double* blk, double sign,
                      bool trans = false) {
  if (p >= s.F || q >= s.F) return;
  for (int a = 0; a < 6; ++a)
    for (int b = 0; b < 6; ++b)
      s.at(6 * p + a, 6 * q + b) += sign * (trans ? blk[b * 6 + a] : blk[a * 6 + b]);
}

inline void add_vec(const System& s, int64_t p, const double* x, double sign) {
  if (p >= s.F) return;
  for (int a = 0; a < 6; ++a) s.rhs[6 * p + a] += sign * x[a];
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

// The Gram matrix of one depth frame from its rows over all hw pixels:
//   G[a * ld + b] = sum_p Q[p] X_a[p] X_b[p]  for a < n - 1, b >= (a's tile of 4 rows),
// with rows X (n pointers, hw each): the frame's 6m rows of E, its nk rows of Ef, then bz, so
// that the last column is E C^-1 bz (and Ef C^-1 bz).  Tiles of 4 x 4 rows, each lane summing its pixels in T (16 vector accumulators);
// the lower triangle of diagonal tiles is written too, the rest of it is left to the caller.
template <typename T>
void frame_gram(const T* const* X, const T* Q, int64_t n, int64_t hw, double* G, int64_t ld) {
  constexpr int L = kVecBytes / int(sizeof(T));
  const int64_t R = n - 1, nv = hw / L * L;
  for (int64_t a0 = 0; a0 < R; a0 += 4) {
    for (int64_t b0 = a0; b0 < n; b0 += 4) {
      const int na = int(std::min<int64_t>(4, R - a0)), nb = int(std::min<int64_t>(4, n - b0));
      const T *A[4], *B[4];
      for (int i = 0; i < 4; ++i) {  // a short tile repeats its last row
        A[i] = X[a0 + std::min(i, na - 1)];
        B[i] = X[b0 + std::min(i, nb - 1)];
      }
      Vec<T> acc[4][4] = {};
      for (int64_t p = 0; p < nv; p += L) {
        const Vec<T> q = *reinterpret_cast<const Vec<T>*>(Q + p);
        Vec<T> xa[4], xb[4];
        for (int i = 0; i < 4; ++i) {
          xa[i] = *reinterpret_cast<const Vec<T>*>(A[i] + p) * q;
          xb[i] = *reinterpret_cast<const Vec<T>*>(B[i] + p);
        }
        for (int i = 0; i < 4; ++i)
          for (int j = 0; j < 4; ++j) acc[i][j] += xa[i] * xb[j];
      }
      for (int i = 0; i < na; ++i)
        for (int j = 0; j < nb; ++j) {
          T s = T(0);
          for (int l = 0; l < L; ++l) s += acc[i][j][l];
          for (int64_t p = nv; p < hw; ++p) s += Q[p] * A[i][p] * B[j][p];
          G[(a0 + i) * ld + b0 + j] = double(s);
        }
    }
  }
}

// What ba_assemble's per-frame kernel reads and writes (see there)
template <typename T>
struct Assembly {
  const T *G, *intr, *rays, *disps, *targets, *weights, *eta, *sens;
  int64_t kstride, hw, w;
  double sensor_weight, huber;
  const int64_t* kx;
  double *H, *g;  // (E, 36), (E, 6)
  T *Q, *bz;      // (K, hw), (K, hw); null without depth
  double* facc;   // (E, FocalSums<NK>::kSize) each edge's focal sums (NK > 0)
  T* Ef;          // (K, NK, hw) the depth frames' J_f^T W J_z (NK > 0)
};

// One depth frame k with m edges (edge numbers `edges`): linearise its edges block by block,
// sum their depth pieces into C = sum Cz + eta + 1e-7 (+ the sensor prior) and bz, and, when
// `gram`, the frame's Gram matrix G (6m + NK rows, 6m + NK + 1 columns, see frame_gram) from
// its rows while they are in cache.  Writes the edges' Hjj, gj, the frame's C^-1 and bz and,
// with depth, its E rows into Ek (m, 6, hw) (the frame's own: the rows of all edges at once
// would be 28.8 KB an edge at 40x30, 96 MB for a global BA's 3330 edges); with NK free
// log-focals also the edges' focal sums and the frame's Ef rows.
template <typename T, int NK>
void frame_assemble(const Assembly<T>& c, int64_t k, const int64_t* edges, int64_t m, bool gram,
                    std::vector<double>& G, T* Ek) {
  constexpr int FS = FocalSums<NK>::kSize;
  const int64_t hw = c.hw, f = c.kx[k], R = 6 * m;
  const T* d = c.disps + f * hw;
  const bool depth = c.Q != nullptr;
  T* Efk = NK > 0 ? c.Ef + k * NK * hw : nullptr;  // NK > 0 needs depth
  std::vector<double> acc(27 * m, 0.0), facc(FS * m, 0.0);
  std::vector<T> Gl(12 * m);
  std::vector<lgu::Intr<T>> K(m);
  for (int64_t q = 0; q < m; ++q) {
    for (int i = 0; i < 12; ++i) Gl[12 * q + i] = c.G[12 * edges[q] + i];
    K[q] = lgu::load_intr(c.intr + c.kstride * edges[q]);
  }
  alignas(64) T tu[kBlock], tv[kBlock], wu[kBlock], wv[kBlock], lx[kBlock], ly[kBlock];
  alignas(64) T Cz[kBlock], bz[kBlock];
  for (int64_t p0 = 0; p0 < hw; p0 += kBlock) {
    const int n = int(hw - p0 < kBlock ? hw - p0 : kBlock);
    if (depth) {
      for (int i = 0; i < n; ++i) Cz[i] = bz[i] = T(0);
      for (int r = 0; r < NK; ++r)
        for (int i = 0; i < n; ++i) Efk[r * hw + p0 + i] = T(0);
    }
    for (int64_t q = 0; q < m; ++q) {
      const int64_t e = edges[q];
      const T* t = c.targets + (e * hw + p0) * 2;
      const T* wt = c.weights + (e * hw + p0) * 2;
      for (int i = 0; i < n; ++i) {
        tu[i] = t[2 * i];
        tv[i] = t[2 * i + 1];
        wu[i] = wt[2 * i];
        wv[i] = wt[2 * i + 1];
      }
      const T *rx = lx, *ry = ly;
      if (c.kstride == 0) {  // the shared rays
        rx = c.rays + p0;
        ry = c.rays + hw + p0;
      } else {  // per-edge intrinsics
        for (int i = 0; i < n; ++i) {
          lx[i] = (T((p0 + i) % c.w) - K[q].cx) / K[q].fx;
          ly[i] = (T((p0 + i) / c.w) - K[q].cy) / K[q].fy;
        }
      }
      edge_block<T, true, NK>(Gl.data() + 12 * q, K[q], rx, ry, d + p0, tu, tv, wu, wv, n,
                              c.huber, acc.data() + 27 * q,
                              depth ? Ek + q * 6 * hw + p0 : nullptr, hw, Cz, bz,
                              facc.data() + FS * q, NK > 0 ? Efk + p0 : nullptr);
    }
    if (!depth) continue;
    const T* eta = c.eta + f * hw + p0;
    T* Qo = c.Q + k * hw + p0;
    T* bo = c.bz + k * hw + p0;
    for (int i = 0; i < n; ++i) {
      T C = Cz[i] + eta[i] + T(1e-7), b = bz[i];
      if (c.sens) {
        const T s = c.sens[f * hw + p0 + i];
        const T has = s > T(0) ? T(c.sensor_weight) : T(0);
        C += has;
        b -= has * (d[p0 + i] - s);
      }
      Qo[i] = T(1) / C;
      bo[i] = b;
    }
  }
  for (int64_t q = 0; q < m; ++q) {
    unpack_sums(acc.data() + 27 * q, c.H + 36 * edges[q], c.g + 6 * edges[q]);
    for (int i = 0; i < FS && NK > 0; ++i) c.facc[FS * edges[q] + i] = facc[FS * q + i];
  }
  if (!gram) return;
  const int64_t Rg = R + NK, ld = Rg + 1;
  std::vector<const T*> rows(ld);
  for (int64_t q = 0; q < m; ++q)
    for (int a = 0; a < 6; ++a) rows[6 * q + a] = Ek + (q * 6 + a) * hw;
  for (int r = 0; r < NK; ++r) rows[R + r] = Efk + r * hw;
  rows[Rg] = c.bz + k * hw;
  G.assign(Rg * ld, 0.0);
  frame_gram<T>(rows.data(), c.Q + k * hw, ld, hw, G.data(), ld);
  for (int64_t a = 0; a < Rg; ++a)  // the lower triangle
    for (int64_t b = 0; b < a; ++b) G[a * ld + b] = G[b * ld + a];
}

// The pose blocks of every edge into S and rhs: J_i = -J_j A, so H_ii = A^T H_jj A,
// H_ij = -A^T H_jj, g_i = -A^T g_j
void add_pose_blocks(const System& s, int64_t E, const double* Ad, const double* Hjj,
                     const double* gj, const int64_t* pi, const int64_t* pj) {
  double AtH[36], Hii[36], gi[6];
  for (int64_t e = 0; e < E; ++e) {
    const double* A = Ad + 36 * e;
    const double* H = Hjj + 36 * e;
    mat_tn(A, H, AtH);
    mat_nn(AtH, A, Hii);
    add_block(s, pi[e], pi[e], Hii, 1.0);
    add_block(s, pi[e], pj[e], AtH, -1.0);
    add_block(s, pj[e], pi[e], AtH, -1.0, true);
    add_block(s, pj[e], pj[e], H, 1.0);
    for (int a = 0; a < 6; ++a) {
      double sum = 0.0;
      for (int c = 0; c < 6; ++c) sum += A[c * 6 + a] * gj[6 * e + c];
      gi[a] = sum;
    }
    add_vec(s, pi[e], gi, -1.0);
    add_vec(s, pj[e], gj + 6 * e, 1.0);
  }
}

// The Schur complement of one depth frame (pose window index pk) from its Gram matrix G (row
// length ld, see frame_assemble): the coupling of edge e = (k -> j) is E_e for pose j and
// -A_e^T E_e for pose k, so S_jj -= G[e, f], S_kj += T_f = sum_e A_e^T G[e, f],
// S_kk -= sum_f T_f A_f; rhs -= u_e at pose j, += A_e^T u_e at pose k (u_e = G[e, ld - 1]).
void add_frame_schur(const System& s, const double* G, int64_t ld, const int64_t* edges,
                     int64_t m, int64_t pk, const double* Ad, const int64_t* pj) {
  double Gef[36], AtG[36], Tf[36], Skk[36] = {0}, tmp[36], ua[6];
  for (int64_t f = 0; f < m; ++f) {
    const int64_t ef = edges[f];
    for (int i = 0; i < 36; ++i) Tf[i] = 0.0;
    for (int64_t e = 0; e < m; ++e) {
      const int64_t ee = edges[e];
      for (int a = 0; a < 6; ++a)
        for (int b = 0; b < 6; ++b) Gef[a * 6 + b] = G[(6 * e + a) * ld + 6 * f + b];
      add_block(s, pj[ee], pj[ef], Gef, -1.0);
      mat_tn(Ad + 36 * ee, Gef, AtG);
      for (int i = 0; i < 36; ++i) Tf[i] += AtG[i];
    }
    add_block(s, pk, pj[ef], Tf, 1.0);
    add_block(s, pj[ef], pk, Tf, 1.0, true);
    mat_nn(Tf, Ad + 36 * ef, tmp);
    for (int i = 0; i < 36; ++i) Skk[i] += tmp[i];
  }
  add_block(s, pk, pk, Skk, -1.0);
  for (int64_t e = 0; e < m; ++e) {
    const int64_t ee = edges[e];
    double u[6];
    for (int a = 0; a < 6; ++a) u[a] = G[(6 * e + a) * ld + ld - 1];
    add_vec(s, pj[ee], u, -1.0);
    const double* A = Ad + 36 * ee;
    for (int a = 0; a < 6; ++a) {
      double sum = 0.0;
      for (int c = 0; c < 6; ++c) sum += A[c * 6 + a] * u[c];
      ua[a] = sum;
    }
    add_vec(s, pk, ua, 1.0);
  }
}

// The focal border of one depth frame (pose window index pk) with NK free log-focals (rows
// 6F.. of the system), from its Gram matrix G (rows 6m of E, NK of Ef; row length ld) and the
// edges' focal sums facc (E, FocalSums<NK>::kSize): per edge B = H_jf - E_e C^-1 Ef_k^T at
// pose j and -A_e^T B at pose k (and their transposes), the focal block gets H_ff and loses
// Ef_k C^-1 Ef_k^T, the focal gradient g_f and loses Ef_k C^-1 bz_k.  Adds r^T W r and the
// number of weights > 0 of the frame's edges to stats.
template <int NK>
void add_frame_focal(const System& s, const double* G, int64_t ld, const int64_t* edges,
                     int64_t m, int64_t pk, const double* Ad, const int64_t* pj,
                     const double* facc, double* stats) {
  using FSm = FocalSums<NK>;
  const int64_t R = 6 * m, o = 6 * s.F;
  for (int64_t q = 0; q < m; ++q) {
    const int64_t e = edges[q];
    const double* acc = facc + FSm::kSize * e;
    double B[6][NK];
    for (int a = 0; a < 6; ++a)
      for (int f = 0; f < NK; ++f) B[a][f] = acc[a * NK + f] - G[(6 * q + a) * ld + R + f];
    if (pj[e] < s.F)
      for (int a = 0; a < 6; ++a)
        for (int f = 0; f < NK; ++f) {
          s.at(6 * pj[e] + a, o + f) += B[a][f];
          s.at(o + f, 6 * pj[e] + a) += B[a][f];
        }
    if (pk < s.F) {
      const double* A = Ad + 36 * e;
      for (int a = 0; a < 6; ++a)
        for (int f = 0; f < NK; ++f) {
          double AtB = 0.0;
          for (int c = 0; c < 6; ++c) AtB += A[c * 6 + a] * B[c][f];
          s.at(6 * pk + a, o + f) -= AtB;
          s.at(o + f, 6 * pk + a) -= AtB;
        }
    }
    int i = FSm::kHff;
    for (int f = 0; f < NK; ++f)
      for (int g = f; g < NK; ++g, ++i) {
        s.at(o + f, o + g) += acc[i];
        if (g != f) s.at(o + g, o + f) += acc[i];
      }
    for (int f = 0; f < NK; ++f) s.rhs[o + f] += acc[FSm::kGf + f];
    stats[0] += acc[FSm::kChi2];
    stats[1] += acc[FSm::kNobs];
  }
  for (int f = 0; f < NK; ++f) {
    for (int g = 0; g < NK; ++g) s.at(o + f, o + g) -= G[(R + f) * ld + R + g];
    s.rhs[o + f] -= G[(R + f) * ld + ld - 1];
  }
}

// dz of one depth frame: Qk (bzk - sum_e y_e^T E_e - df^T Efk), Ek (m, 6, hw) its edges' E rows,
// y (m x 6) their pose steps, df (nk,) the focal step and Efk (nk, hw) the frame's focal rows
template <typename T>
void frame_backsub(const T* Ek, const T* Qk, const T* bzk, const double* y, int64_t m,
                   int64_t hw, const T* Efk, const double* df, int64_t nk, std::vector<T>& acc,
                   T* out) {
  acc.assign(hw, T(0));
  T* ap = acc.data();
  for (int64_t f = 0; f < nk; ++f) {
    const T dfv = T(df[f]);
    const T* row = Efk + f * hw;
#pragma omp simd
    for (int64_t p = 0; p < hw; ++p) ap[p] += dfv * row[p];
  }
  for (int64_t q = 0; q < m; ++q) {
    for (int a = 0; a < 6; ++a) {
      const T ya = T(y[6 * q + a]);
      const T* row = Ek + (q * 6 + a) * hw;
#pragma omp simd
      for (int64_t p = 0; p < hw; ++p) ap[p] += ya * row[p];
    }
  }
#pragma omp simd
  for (int64_t p = 0; p < hw; ++p) out[p] = Qk[p] * (bzk[p] - ap[p]);
}

}  // namespace

// The checks of ba_assemble's linearisation inputs (see there), shared with ba_backsub, which
// linearises again.  Returns K.
static int64_t check_assembly(const at::Tensor& G, const at::Tensor& Ad,
                              const at::Tensor& disps, const at::Tensor& intr,
                              const at::Tensor& targets, const at::Tensor& weights,
                              const at::Tensor& kidx, const at::Tensor& kx, const at::Tensor& eta,
                              const at::Tensor& pi, const at::Tensor& pj, const at::Tensor& pk,
                              int64_t F) {
  for (const auto* t : {&G, &Ad, &disps, &intr, &targets, &weights, &eta}) check_cpu(*t, "inputs");
  TORCH_CHECK(disps.dim() == 3, "disps must be (P, h, w)");
  const int64_t E = G.size(0), P = disps.size(0), hw = disps.size(1) * disps.size(2);
  const int64_t K = kx.numel();
  TORCH_CHECK(G.dim() == 2 && G.size(1) == 12, "G must be (E, 12)");
  TORCH_CHECK(Ad.scalar_type() == at::kDouble && Ad.numel() == 36 * E,
              "Ad must be (E, 6, 6) float64");
  TORCH_CHECK(intr.dim() == 2 && intr.size(1) == 4 && (intr.size(0) == 1 || intr.size(0) == E),
              "intrinsics must be (1 or E, 4)");
  TORCH_CHECK(targets.numel() == E * hw * 2 && weights.numel() == E * hw * 2,
              "targets and weights must be (E, h, w, 2)");
  TORCH_CHECK(eta.sizes() == disps.sizes(), "eta must be (P, h, w)");
  for (const auto* t : {&G, &intr, &targets, &weights, &eta}) check_float(*t, disps, "inputs");
  check_index(kidx, E, "kidx");
  check_index(kx, K, "kx");
  check_index(pi, E, "pi");
  check_index(pj, E, "pj");
  check_index(pk, K, "pk");
  TORCH_CHECK(F >= 0, "F must be >= 0");
  const int64_t* kxp = kx.data_ptr<int64_t>();
  for (int64_t k = 0; k < K; ++k) TORCH_CHECK(kxp[k] >= 0 && kxp[k] < P, "kx out of range");
  return K;
}

// One Gauss-Newton system of dense BA with the depths eliminated, twin of ops.ba._linearize
// followed by the system of ops.ba._schur_step (in one pass over each depth frame's pixels):
//   S = H - E C^-1 E^T (6F, 6F) and rhs = v - E C^-1 bz (6F,), both float64.
// Inputs: G (E, 12) and Ad (E, 6, 6) float64 of every edge's G_ij, disps (P, h, w),
// intrinsics (1 or E, 4), targets and weights (E, h, w, 2) as the BA takes them, the depth frame
// of each edge kidx (E,) and the frame number of each depth frame kx (K,), eta (P, h, w),
// sens (P, h, w) or empty (no sensor prior), huber < 0 for off, the window indices of the poses
// (F for a fixed one): pi, pj (E,) of each edge's source and target, pk (K,) of each depth frame.
// nk: 0, 1 or 2 free log-focals (as ba_linearize; they need depth and shared intrinsics),
// which border the system: S (6F + nk, 6F + nk), rhs (6F + nk,), the focal rows last.
// keep_rows: keep every edge's E rows for ba_backsub, in the frames' order (rows_out: those of
// an earlier call, overwritten, or anything else: a new buffer); without, ba_backsub linearises
// each frame again.
// Returns S, rhs and, when depth, what ba_backsub needs besides the inputs: C^-1 and bz (K, hw)
// and the kept rows (E, 6, hw) (empty where not kept); with nk also the depth frames' Ef (K, nk, hw) and stats (2,) float64: r^T W r and the number
// of weights > 0 over all edges.  Without depth (motion only) S = H and rhs = v.  Frames run in
// parallel, largest first.
std::vector<at::Tensor> ba_assemble(const at::Tensor& G, const at::Tensor& Ad,
                                    const at::Tensor& disps, const at::Tensor& intr,
                                    const at::Tensor& targets, const at::Tensor& weights,
                                    const at::Tensor& kidx, const at::Tensor& kx,
                                    const at::Tensor& eta, const at::Tensor& sens,
                                    double sensor_weight, double huber, const at::Tensor& pi,
                                    const at::Tensor& pj, const at::Tensor& pk, int64_t F,
                                    bool depth, int64_t nk, bool keep_rows,
                                    const at::Tensor& rows_out) {
  const int64_t K = check_assembly(G, Ad, disps, intr, targets, weights, kidx, kx, eta, pi, pj,
                                   pk, F);
  const int64_t E = G.size(0), w = disps.size(2), hw = disps.size(1) * w;
  const bool has_sens = sens.numel() > 0;
  if (has_sens) {
    check_cpu(sens, "sens");
    TORCH_CHECK(sens.sizes() == disps.sizes(), "sens must be (P, h, w)");
    check_float(sens, disps, "sens");
  }
  TORCH_CHECK(nk >= 0 && nk <= 2, "nk must be 0, 1 or 2");
  TORCH_CHECK(nk == 0 || (depth && intr.size(0) == 1),
              "free focals need the depths and one (1, 4) intrinsics shared by all edges");
  const int64_t* kxp = kx.data_ptr<int64_t>();

  auto f64 = Ad.options();
  const int64_t n = 6 * F + nk;
  auto S = at::zeros({n, n}, f64);
  auto rhs = at::zeros({n}, f64);
  auto stats = at::zeros({2}, f64);
  auto H = at::empty({E, 36}, f64);
  auto gj = at::empty({E, 6}, f64);
  auto opt = disps.options();
  at::Tensor Q = depth ? at::empty({K, hw}, opt) : at::empty({0}, opt);
  at::Tensor bz = depth ? at::empty({K, hw}, opt) : at::empty({0}, opt);
  at::Tensor Ef = at::empty({K, nk, hw}, opt);
  const bool keep = depth && keep_rows;
  const bool reuse = keep && rows_out.defined() && rows_out.numel() == E * 6 * hw &&
                     rows_out.scalar_type() == disps.scalar_type() && rows_out.is_contiguous() &&
                     rows_out.device().is_cpu();
  at::Tensor rows = reuse ? rows_out : keep ? at::empty({E, 6, hw}, opt) : at::empty({0}, opt);
  static constexpr int64_t kFocalSize[3] = {FocalSums<0>::kSize, FocalSums<1>::kSize,
                                            FocalSums<2>::kSize};
  std::vector<double> facc(E * kFocalSize[nk]);
  std::vector<int64_t> start, order;
  frame_edges(kidx.data_ptr<int64_t>(), E, K, start, order);
  const int64_t* pip = pi.data_ptr<int64_t>();
  const int64_t* pjp = pj.data_ptr<int64_t>();
  const int64_t* pkp = pk.data_ptr<int64_t>();
  // the Gram matrix is needed where the frame's depths touch a free pose or a free focal
  std::vector<char> gram_needed(K, 0);
  for (int64_t k = 0; k < K; ++k) {
    gram_needed[k] = depth && (pkp[k] < F || nk > 0);
    for (int64_t q = start[k]; q < start[k + 1]; ++q) gram_needed[k] |= depth && pjp[order[q]] < F;
  }
  // frames by decreasing edge count, handed out one at a time
  std::vector<int64_t> work(K);
  for (int64_t k = 0; k < K; ++k) work[k] = k;
  std::stable_sort(work.begin(), work.end(), [&](int64_t a, int64_t b) {
    return start[a + 1] - start[a] > start[b + 1] - start[b];
  });
  std::vector<std::vector<double>> gram(K);
  AT_DISPATCH_FLOATING_TYPES(disps.scalar_type(), "ba_assemble", [&] {
    using T = scalar_t;
    const int64_t kstride = intr.size(0) == 1 ? 0 : 4;
    std::vector<T> rays;
    if (kstride == 0) rays = pixel_rays<T>(lgu::load_intr(intr.data_ptr<T>()), hw, w);
    const Assembly<T> c{G.data_ptr<T>(), intr.data_ptr<T>(), rays.data(), disps.data_ptr<T>(),
                        targets.data_ptr<T>(), weights.data_ptr<T>(), eta.data_ptr<T>(),
                        has_sens ? sens.data_ptr<T>() : nullptr, kstride, hw, w, sensor_weight,
                        huber, kxp, H.data_ptr<double>(), gj.data_ptr<double>(),
                        depth ? Q.data_ptr<T>() : nullptr, depth ? bz.data_ptr<T>() : nullptr,
                        facc.data(), nk ? Ef.data_ptr<T>() : nullptr};
    // nk picks the instantiation, outside the loops over pixels
    auto assemble = nk == 0 ? frame_assemble<T, 0> : nk == 1 ? frame_assemble<T, 1>
                                                             : frame_assemble<T, 2>;
    std::atomic<int64_t> next{0};
    at::parallel_for(0, at::get_num_threads(), 1, [&](int64_t, int64_t) {
      std::vector<T> own;  // the frame's E rows where they are not kept, this thread's
      for (int64_t i = next++; i < K; i = next++) {
        const int64_t k = work[i], m = start[k + 1] - start[k];
        T* Ek = nullptr;
        if (keep) {
          Ek = rows.data_ptr<T>() + start[k] * 6 * hw;
        } else if (depth) {
          own.resize(m * 6 * hw);
          Ek = own.data();
        }
        assemble(c, k, order.data() + start[k], m, gram_needed[k], gram[k], Ek);
      }
    });
  });
  auto result = [&]() -> std::vector<at::Tensor> {
    if (nk == 0) return {S, rhs, Q, bz, rows};
    return {S, rhs, Q, bz, rows, Ef, stats};
  };
  if (n == 0) return result();
  const System sys{S.data_ptr<double>(), rhs.data_ptr<double>(), F, n};
  const double* Ap = Ad.data_ptr<double>();
  add_pose_blocks(sys, E, Ap, H.data_ptr<double>(), gj.data_ptr<double>(), pip, pjp);
  auto focal = nk == 1 ? add_frame_focal<1> : add_frame_focal<2>;
  for (int64_t k = 0; k < K; ++k) {  // serial: the frames' blocks overlap
    if (!gram_needed[k]) continue;
    const int64_t m = start[k + 1] - start[k], ld = 6 * m + nk + 1;
    const int64_t* edges = order.data() + start[k];
    add_frame_schur(sys, gram[k].data(), ld, edges, m, pkp[k], Ap, pjp);
    if (nk)
      focal(sys, gram[k].data(), ld, edges, m, pkp[k], Ap, pjp, facc.data(),
            stats.data_ptr<double>());
  }
  return result();
}

// Depth back-substitution of ops.ba._schur_step: dz = C^-1 (bz - sum_e E_e^T (dx_j - A_e dx_k)
// - Ef_k^T df) per depth frame -> (K, hw) in the dtype of disps.  The linearisation inputs G ..
// pk, F as ba_assemble took them (the same linearisation point); dx (F, 6) float64 (fixed poses:
// a zero step); Q, bz (K, hw), the kept rows (E, 6, hw) (empty: each frame's E rows are computed
// again from the inputs) and, with free focals, Ef (K, nk, hw) from ba_assemble, and their step
// df (nk,) float64 (both empty without).
at::Tensor ba_backsub(const at::Tensor& G, const at::Tensor& Ad, const at::Tensor& disps,
                      const at::Tensor& intr, const at::Tensor& targets,
                      const at::Tensor& weights, const at::Tensor& kidx, const at::Tensor& kx,
                      const at::Tensor& eta, double huber, const at::Tensor& pi,
                      const at::Tensor& pj, const at::Tensor& pk, int64_t F,
                      const at::Tensor& dx, const at::Tensor& Q, const at::Tensor& bz,
                      const at::Tensor& rows, const at::Tensor& Ef, const at::Tensor& df) {
  const int64_t K = check_assembly(G, Ad, disps, intr, targets, weights, kidx, kx, eta, pi, pj,
                                   pk, F);
  const int64_t E = G.size(0), w = disps.size(2), hw = disps.size(1) * w;
  for (const auto* t : {&dx, &Q, &bz}) check_cpu(*t, "inputs");
  TORCH_CHECK(dx.scalar_type() == at::kDouble && dx.numel() == 6 * F, "dx must be (F, 6) float64");
  TORCH_CHECK(Q.dim() == 2 && Q.size(0) == K && Q.size(1) == hw && bz.sizes() == Q.sizes(),
              "Q and bz must be (K, hw)");
  for (const auto* t : {&Q, &bz}) check_float(*t, disps, "Q and bz");
  TORCH_CHECK(E > 0, "no edges");
  const bool kept = rows.numel() > 0;
  if (kept) {
    check_cpu(rows, "rows");
    check_float(rows, disps, "rows");
    TORCH_CHECK(rows.numel() == E * 6 * hw && rows.is_contiguous(), "rows must be (E, 6, hw)");
  }
  const int64_t nk = df.numel();
  if (nk) {
    check_cpu(Ef, "Ef");
    check_cpu(df, "df");
    TORCH_CHECK(df.scalar_type() == at::kDouble && nk <= 2, "df must be (nk,) float64, nk <= 2");
    TORCH_CHECK(Ef.numel() == K * nk * hw && Ef.is_contiguous(), "Ef must be (K, nk, hw)");
    check_float(Ef, disps, "Ef");
  }
  auto dz = at::empty({K, hw}, disps.options());
  std::vector<int64_t> start, order;
  frame_edges(kidx.data_ptr<int64_t>(), E, K, start, order);
  const double* xp = dx.data_ptr<double>();
  const double* Ap = Ad.data_ptr<double>();
  const int64_t* pip = pi.data_ptr<int64_t>();
  const int64_t* pjp = pj.data_ptr<int64_t>();
  // the pose step of every edge, y_e = dx_j - A_e dx_i (zero steps for fixed poses), by frame
  std::vector<double> y(6 * E, 0.0);
  for (int64_t q = 0; q < E; ++q) {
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
  // what the linearisation writes besides the E rows, discarded (each frame its own rows)
  std::vector<double> Hs(kept ? 0 : 36 * E), gs(kept ? 0 : 6 * E);
  AT_DISPATCH_FLOATING_TYPES(disps.scalar_type(), "ba_backsub", [&] {
    using T = scalar_t;
    const int64_t kstride = intr.size(0) == 1 ? 0 : 4;
    std::vector<T> rays, Qs(kept ? 0 : K * hw), bs(kept ? 0 : K * hw);
    if (kstride == 0) rays = pixel_rays<T>(lgu::load_intr(intr.data_ptr<T>()), hw, w);
    const Assembly<T> c{G.data_ptr<T>(), intr.data_ptr<T>(), rays.data(), disps.data_ptr<T>(),
                        targets.data_ptr<T>(), weights.data_ptr<T>(), eta.data_ptr<T>(),
                        nullptr, kstride, hw, w, 0.0, huber, kx.data_ptr<int64_t>(), Hs.data(),
                        gs.data(), Qs.data(), bs.data(), nullptr, nullptr};
    at::parallel_for(0, K, 1, [&](int64_t k0, int64_t k1) {
      std::vector<T> acc, Ek;
      std::vector<double> unused;
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t m = start[k + 1] - start[k];
        const T* rk = kept ? rows.data_ptr<T>() + start[k] * 6 * hw : nullptr;
        if (!kept) {
          Ek.resize(m * 6 * hw);
          frame_assemble<T, 0>(c, k, order.data() + start[k], m, false, unused, Ek.data());
          rk = Ek.data();
        }
        frame_backsub<T>(rk, Q.data_ptr<T>() + k * hw, bz.data_ptr<T>() + k * hw,
                         y.data() + 6 * start[k], m, hw,
                         nk ? Ef.data_ptr<T>() + k * nk * hw : nullptr,
                         nk ? df.data_ptr<double>() : nullptr, nk, acc,
                         dz.data_ptr<T>() + k * hw);
      }
    });
  });
  return dz;
}

}  // namespace lgu_cpu
