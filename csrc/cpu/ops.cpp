// C++ (CPU) twins of the torch reference ops, parallel with at::parallel_for.
//
// Built lazily by lgu_recon/ops/_ext.py with torch.utils.cpp_extension.load; the Python side
// (lgu_recon/ops/_ext.py) keeps the reference signatures and passes the small per-edge inputs
// (G_ij, adjoints) computed with the reference se3 functions, so that only the per-pixel loops
// live here.  This file holds the geometry and BA ops and the module; correlation.cpp the
// correlation ops.  The maths is in csrc/include/lgu/kernels.h, shared with the CUDA kernels.
#include <ATen/Parallel.h>

#include <cstdint>
#include <vector>

#include "common.h"
#include "lgu/kernels.h"

namespace {

using lgu_cpu::check_cpu;
using lgu_cpu::check_float;
using lgu_cpu::check_index;

// Frame distance: G (E, 12) = G_ij as [R row-major, t] in the dtype of disps (P, h, w),
// intrinsics (4,), ii (E,) -> (E,).  Twin of projective.induced_flow.
at::Tensor induced_flow(const at::Tensor& G, const at::Tensor& disps, const at::Tensor& intr,
                        const at::Tensor& ii, double beta) {
  check_cpu(G, "G");
  check_cpu(disps, "disps");
  check_cpu(intr, "intrinsics");
  TORCH_CHECK(disps.dim() == 3, "disps must be (P, h, w)");
  const int64_t E = G.size(0), P = disps.size(0), h = disps.size(1), w = disps.size(2);
  TORCH_CHECK(G.dim() == 2 && G.size(1) == 12, "G must be (E, 12)");
  TORCH_CHECK(intr.numel() == 4, "intrinsics must have 4 values");
  check_float(G, disps, "G");
  check_float(intr, disps, "intrinsics");
  check_index(ii, E, "ii");
  auto out = at::empty({E}, disps.options());
  AT_DISPATCH_FLOATING_TYPES(disps.scalar_type(), "induced_flow", [&] {
    using T = scalar_t;
    const T* g = G.data_ptr<T>();
    const T* dp = disps.data_ptr<T>();
    const int64_t* ip = ii.data_ptr<int64_t>();
    const lgu::Intr<T> k = lgu::load_intr(intr.data_ptr<T>());
    const T b = T(beta), omb = T(1.0 - beta);
    T* o = out.data_ptr<T>();
    for (int64_t e = 0; e < E; ++e) TORCH_CHECK(ip[e] >= 0 && ip[e] < P, "ii out of range");
    at::parallel_for(0, E, 1, [&](int64_t e0, int64_t e1) {
      for (int64_t e = e0; e < e1; ++e) {
        const T* ge = g + 12 * e;
        const T* d = dp + ip[e] * h * w;
        double sum = 0.0;
        int64_t n = 0;
        for (int64_t v = 0; v < h; ++v) {
          for (int64_t u = 0; u < w; ++u) {
            T valid;
            const T mag = lgu::flow_pixel<T>(ge, k, int(u), int(v), d[v * w + u], b, omb, valid);
            sum += double(mag * valid);
            n += valid > T(0);
          }
        }
        o[e] = lgu::flow_finish<T>(sum, n, h * w);
      }
    });
  });
  return out;
}

// Depth filter counts: G (E, 12) as above, disps (K, H, W), intrinsics (4,), edges sorted by
// source frame with row pointers start (K + 1,) into jj (E,) -> counts (K, H, W) int32.
// Twin of recon.filter.depth_filter (the edges and G come from the reference functions).
at::Tensor depth_filter(const at::Tensor& G, const at::Tensor& disps, const at::Tensor& intr,
                        const at::Tensor& start, const at::Tensor& jj, double thresh) {
  check_cpu(G, "G");
  check_cpu(disps, "disps");
  check_cpu(intr, "intrinsics");
  TORCH_CHECK(disps.dim() == 3, "disps must be (K, H, W)");
  const int64_t K = disps.size(0), H = disps.size(1), W = disps.size(2), E = G.size(0);
  TORCH_CHECK(G.dim() == 2 && G.size(1) == 12, "G must be (E, 12)");
  TORCH_CHECK(intr.numel() == 4, "intrinsics must have 4 values");
  check_float(G, disps, "G");
  check_float(intr, disps, "intrinsics");
  check_index(start, K + 1, "start");
  check_index(jj, E, "jj");
  auto counts = at::zeros({K, H, W}, disps.options().dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(disps.scalar_type(), "depth_filter", [&] {
    using T = scalar_t;
    const T* g = G.data_ptr<T>();
    const T* dp = disps.data_ptr<T>();
    const int64_t* sp = start.data_ptr<int64_t>();
    const int64_t* jp = jj.data_ptr<int64_t>();
    const lgu::Intr<T> k = lgu::load_intr(intr.data_ptr<T>());
    const T th = T(thresh);
    int32_t* c = counts.data_ptr<int32_t>();
    TORCH_CHECK(sp[0] == 0 && sp[K] == E, "start must run from 0 to E");
    for (int64_t e = 0; e < E; ++e) TORCH_CHECK(jp[e] >= 0 && jp[e] < K, "jj out of range");
    // one task per (frame, row): each owns its counts
    at::parallel_for(0, K * H, 1, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        const int64_t f = r / H, v = r % H;
        const T* di = dp + f * H * W + v * W;
        int32_t* cr = c + f * H * W + v * W;
        for (int64_t e = sp[f]; e < sp[f + 1]; ++e) {
          const T* ge = g + 12 * e;
          const T* dj = dp + jp[e] * H * W;
          for (int64_t u = 0; u < W; ++u) {
            cr[u] += lgu::depth_agree<T>(ge, k, int(u), int(v), di[u], dj, int(H), int(W), th);
          }
        }
      }
    });
  });
  return counts;
}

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

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "lgu_recon C++ (CPU) ops: twins of the torch reference ops";
  m.def("induced_flow", &induced_flow, "frame distance per edge (projective.induced_flow)");
  m.def("depth_filter", &depth_filter, "depth-filter counts (recon.filter.depth_filter)");
  m.def("corr_lookup_forward", &lgu_cpu::corr_lookup_forward, "volume window lookup");
  m.def("corr_lookup_backward", &lgu_cpu::corr_lookup_backward, "volume window lookup, backward");
  m.def("corr_features_forward", &lgu_cpu::corr_features_forward,
        "on-the-fly correlation window (correlation.sample_features)");
  m.def("corr_features_backward", &lgu_cpu::corr_features_backward,
        "on-the-fly correlation window, backward");
  m.def("gaussian_mask_forward", &lgu_cpu::gaussian_mask_forward,
        "LGU Gaussian mask (correlation.gaussian_mask)");
  m.def("gaussian_mask_backward", &lgu_cpu::gaussian_mask_backward,
        "LGU Gaussian mask, backward");
  m.def("ba_linearize", &ba_linearize, "dense-BA linearisation (ops.ba._linearize)");
}
