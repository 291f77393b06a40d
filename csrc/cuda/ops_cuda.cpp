// Torch glue of the CUDA ops: checks the tensors, passes raw pointers and the current stream
// to the launchers of kernels.cu.  Same functions and arguments as the CPU module
// (csrc/cpu/ops.cpp), so lgu_recon/ops/_ext.py calls either the same way.
#include <torch/extension.h>

#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <vector>

#include "launch.h"

namespace {

void check_cuda(const at::Tensor& t, const at::Tensor& ref, const char* name) {
  TORCH_CHECK(t.is_cuda(), name, " must be a CUDA tensor");
  TORCH_CHECK(t.device() == ref.device(), name, " must be on ", ref.device());
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

void check_float(const at::Tensor& t, const at::Tensor& ref, const char* name) {
  check_cuda(t, ref, name);
  TORCH_CHECK(t.scalar_type() == ref.scalar_type(), name, " must have dtype ", ref.scalar_type());
}

void check_index(const at::Tensor& t, const at::Tensor& ref, int64_t n, const char* name) {
  check_cuda(t, ref, name);
  TORCH_CHECK(t.scalar_type() == at::kLong && t.dim() == 1 && t.size(0) == n, name,
              " must be a (", n, ",) int64 tensor");
}

void check_launch(int err, const char* op) {
  TORCH_CHECK(err == 0, op, ": CUDA launch failed with error ", err);
}

void* stream() { return static_cast<void*>(c10::cuda::getCurrentCUDAStream().stream()); }

template <typename T>
const T* ptr(const at::Tensor& t) { return t.numel() ? t.data_ptr<T>() : nullptr; }

at::Tensor induced_flow(const at::Tensor& G, const at::Tensor& disps, const at::Tensor& intr,
                        const at::Tensor& ii, double beta) {
  TORCH_CHECK(disps.dim() == 3, "disps must be (P, h, w)");
  TORCH_CHECK(G.dim() == 2 && G.size(1) == 12, "G must be (E, 12)");
  TORCH_CHECK(intr.numel() == 4, "intrinsics must have 4 values");
  check_float(disps, disps, "disps");
  check_float(G, disps, "G");
  check_float(intr, disps, "intrinsics");
  const int64_t E = G.size(0);
  check_index(ii, disps, E, "ii");
  const c10::cuda::CUDAGuard guard(disps.device());
  auto out = at::empty({E}, disps.options());
  AT_DISPATCH_FLOATING_TYPES(disps.scalar_type(), "induced_flow", [&] {
    check_launch(lgu::cuda::induced_flow<scalar_t>(
                     ptr<scalar_t>(G), ptr<scalar_t>(disps), ptr<scalar_t>(intr),
                     ptr<int64_t>(ii), E, disps.size(1), disps.size(2), beta,
                     out.data_ptr<scalar_t>(), stream()),
                 "induced_flow");
  });
  return out;
}

// same arguments as the CPU op (edges sorted by source, row pointers `start`)
at::Tensor depth_filter(const at::Tensor& G, const at::Tensor& disps, const at::Tensor& intr,
                        const at::Tensor& start, const at::Tensor& jj, double thresh) {
  TORCH_CHECK(disps.dim() == 3, "disps must be (K, H, W)");
  TORCH_CHECK(G.dim() == 2 && G.size(1) == 12, "G must be (E, 12)");
  TORCH_CHECK(intr.numel() == 4, "intrinsics must have 4 values");
  check_float(disps, disps, "disps");
  check_float(G, disps, "G");
  check_float(intr, disps, "intrinsics");
  const int64_t K = disps.size(0), E = G.size(0);
  check_index(start, disps, K + 1, "start");
  check_index(jj, disps, E, "jj");
  const c10::cuda::CUDAGuard guard(disps.device());
  // source frame of each edge from the row pointers
  auto ii = at::repeat_interleave(at::arange(K, start.options()), start.diff(), 0);
  auto counts = at::zeros({K, disps.size(1), disps.size(2)}, disps.options().dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(disps.scalar_type(), "depth_filter", [&] {
    check_launch(lgu::cuda::depth_filter<scalar_t>(
                     ptr<scalar_t>(G), ptr<scalar_t>(disps), ptr<scalar_t>(intr),
                     ptr<int64_t>(ii), ptr<int64_t>(jj), E, K, disps.size(1), disps.size(2),
                     thresh, counts.data_ptr<int32_t>(), stream()),
                 "depth_filter");
  });
  return counts;
}

void check_window(const at::Tensor& volume, const at::Tensor& coords, const at::Tensor& offsets,
                  int64_t radius, int64_t level) {
  TORCH_CHECK(volume.dim() == 5, "volume must be (N, h, w, H, W)");
  TORCH_CHECK(coords.dim() == 4 && coords.size(3) == 2, "coords must be (N, h, w, 2)");
  TORCH_CHECK(coords.size(0) == volume.size(0) && coords.size(1) == volume.size(1) &&
                  coords.size(2) == volume.size(2),
              "coords must match the volume's (N, h, w)");
  TORCH_CHECK(radius >= 0 && level >= 0 && level < 30, "bad radius or level");
  check_float(volume, volume, "volume");
  check_float(coords, volume, "coords");
  const int64_t R = 2 * radius + 1;
  if (offsets.numel() > 0) {
    check_float(offsets, volume, "offsets");
    TORCH_CHECK(offsets.numel() == coords.numel() / 2 * R * R * 2,
                "offsets must be (N, h, w, 2r+1, 2r+1, 2)");
  }
}

at::Tensor corr_lookup_forward(const at::Tensor& volume, const at::Tensor& coords,
                               const at::Tensor& offsets, int64_t radius, int64_t level,
                               bool top_left) {
  check_window(volume, coords, offsets, radius, level);
  const int64_t S = volume.size(0) * volume.size(1) * volume.size(2);
  const int64_t R = 2 * radius + 1;
  const c10::cuda::CUDAGuard guard(volume.device());
  auto out = at::empty({volume.size(0), volume.size(1), volume.size(2), R * R}, volume.options());
  AT_DISPATCH_FLOATING_TYPES(volume.scalar_type(), "corr_lookup_forward", [&] {
    check_launch(lgu::cuda::corr_lookup_forward<scalar_t>(
                     ptr<scalar_t>(volume), ptr<scalar_t>(coords), ptr<scalar_t>(offsets), S,
                     volume.size(3), volume.size(4), int(radius), int(level), top_left,
                     out.data_ptr<scalar_t>(), stream()),
                 "corr_lookup_forward");
  });
  return out;
}

std::vector<at::Tensor> corr_lookup_backward(const at::Tensor& volume, const at::Tensor& coords,
                                             const at::Tensor& offsets, const at::Tensor& grad,
                                             int64_t radius, int64_t level, bool top_left,
                                             bool need_volume, bool need_coords,
                                             bool need_offsets) {
  check_window(volume, coords, offsets, radius, level);
  check_float(grad, volume, "grad");
  const int64_t S = volume.size(0) * volume.size(1) * volume.size(2);
  const int64_t R = 2 * radius + 1;
  TORCH_CHECK(grad.numel() == S * R * R, "grad must be (N, h, w, (2r+1)^2)");
  need_offsets = need_offsets && offsets.numel() > 0;
  const c10::cuda::CUDAGuard guard(volume.device());
  at::Tensor gv = need_volume ? at::zeros_like(volume) : at::empty({0}, volume.options());
  at::Tensor gc = need_coords ? at::empty_like(coords) : at::empty({0}, volume.options());
  at::Tensor go = need_offsets ? at::empty_like(offsets) : at::empty({0}, volume.options());
  AT_DISPATCH_FLOATING_TYPES(volume.scalar_type(), "corr_lookup_backward", [&] {
    using T = scalar_t;
    check_launch(lgu::cuda::corr_lookup_backward<T>(
                     ptr<T>(volume), ptr<T>(coords), ptr<T>(offsets), ptr<T>(grad), S,
                     volume.size(3), volume.size(4), int(radius), int(level), top_left,
                     need_volume ? gv.data_ptr<T>() : nullptr,
                     need_coords ? gc.data_ptr<T>() : nullptr,
                     need_offsets ? go.data_ptr<T>() : nullptr, stream()),
                 "corr_lookup_backward");
  });
  return {gv, gc, go};
}

std::vector<at::Tensor> ba_linearize(const at::Tensor& G, const at::Tensor& disps,
                                     const at::Tensor& intr, const at::Tensor& targets,
                                     const at::Tensor& weights, const at::Tensor& ii,
                                     double huber, bool depth) {
  TORCH_CHECK(disps.dim() == 3, "disps must be (P, h, w)");
  TORCH_CHECK(G.dim() == 2 && G.size(1) == 12, "G must be (E, 12)");
  const int64_t E = G.size(0), hw = disps.size(1) * disps.size(2);
  TORCH_CHECK(intr.dim() == 2 && intr.size(1) == 4 && (intr.size(0) == 1 || intr.size(0) == E),
              "intrinsics must be (1 or E, 4)");
  TORCH_CHECK(targets.numel() == E * 2 * hw && weights.numel() == E * 2 * hw,
              "targets and weights must be (E, 2, h*w)");
  check_float(disps, disps, "disps");
  for (const auto* t : {&G, &intr, &targets, &weights}) check_float(*t, disps, "inputs");
  check_index(ii, disps, E, "ii");
  const c10::cuda::CUDAGuard guard(disps.device());
  auto f64 = disps.options().dtype(at::kDouble);
  auto H = at::empty({E, 6, 6}, f64);
  auto gj = at::empty({E, 6}, f64);
  auto none = at::empty({0}, disps.options());
  at::Tensor Eij = depth ? at::empty({E, 6, hw}, disps.options()) : none;
  at::Tensor Cz = depth ? at::empty({E, hw}, disps.options()) : none;
  at::Tensor bz = depth ? at::empty({E, hw}, disps.options()) : none;
  AT_DISPATCH_FLOATING_TYPES(disps.scalar_type(), "ba_linearize", [&] {
    using T = scalar_t;
    check_launch(lgu::cuda::ba_linearize<T>(
                     ptr<T>(G), ptr<T>(disps), ptr<T>(intr), intr.size(0) == 1 ? 0 : 4,
                     ptr<T>(targets), ptr<T>(weights), ptr<int64_t>(ii), E, disps.size(1),
                     disps.size(2), huber, H.data_ptr<double>(), gj.data_ptr<double>(),
                     depth ? Eij.data_ptr<T>() : nullptr, depth ? Cz.data_ptr<T>() : nullptr,
                     depth ? bz.data_ptr<T>() : nullptr, stream()),
                 "ba_linearize");
  });
  return {H, gj, Eij, Cz, bz};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "lgu_recon CUDA ops: twins of the torch reference ops";
  m.def("induced_flow", &induced_flow, "frame distance per edge (projective.induced_flow)");
  m.def("depth_filter", &depth_filter, "depth-filter counts (recon.filter.depth_filter)");
  m.def("corr_lookup_forward", &corr_lookup_forward, "volume window lookup");
  m.def("corr_lookup_backward", &corr_lookup_backward, "volume window lookup, backward");
  m.def("ba_linearize", &ba_linearize, "dense-BA linearisation (ops.ba._linearize)");
}
