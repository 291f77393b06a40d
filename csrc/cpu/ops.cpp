// C++ (CPU) twins of the torch reference ops, parallel with at::parallel_for.
//
// Built lazily by lgu_recon/ops/build.py with torch.utils.cpp_extension.load; the Python side
// (lgu_recon/ops/*_ext.py) keeps the reference signatures and passes the small per-edge inputs
// (G_ij, adjoints) computed with the reference se3 functions, so that only the per-pixel loops
// live here.  This file holds the geometry ops and the module; correlation.cpp the correlation
// ops, ba.cpp the dense bundle adjustment, point_to_plane.cpp the RGB-D depth term, lattice.cpp
// the tracks' warp field.  The per-pixel maths of the first three is in csrc/include/lgu/kernels.h,
// shared with the CUDA kernels.
#include <ATen/Parallel.h>
#include <torch/csrc/utils/pybind.h>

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
// Twin of ops.depth_filter.depth_filter (the edges and G come from the reference functions).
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

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "lgu_recon C++ (CPU) ops: twins of the torch reference ops";
  m.def("induced_flow", &induced_flow, "frame distance per edge (projective.induced_flow)");
  m.def("depth_filter", &depth_filter, "depth-filter counts (ops.depth_filter.depth_filter)");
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
  m.def("ba_linearize", &lgu_cpu::ba_linearize, "dense-BA linearisation (ops.ba._linearize)");
  m.def("ba_assemble", &lgu_cpu::ba_assemble,
        "dense-BA pose system with the depths eliminated (ops.ba._linearize and _schur_step)");
  m.def("ba_backsub", &lgu_cpu::ba_backsub, "dense-BA depth back-substitution");
  // called by the tracks' worker threads, which it must not serialise
  m.def("lattice_interp", &lgu_cpu::lattice_interp,
        "a lattice bilinearly at a box's pixels (ops.lattice.interpolate)",
        py::call_guard<py::gil_scoped_release>());
  m.def("p2p_linearize", &lgu_cpu::p2p_linearize,
        "point-to-plane term's pieces (ops.point_to_plane.linearize)");
}
