// Torch glue of the CUDA ops: checks the tensors, passes raw pointers and the current stream
// to the launchers of kernels.cu.  Same functions and arguments as the CPU module
// (csrc/cpu/), so lgu_recon/ops/*_ext.py call either the same way.
#include <ATen/ATen.h>
#include <torch/csrc/utils/pybind.h>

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

void check_features(const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& coords,
                    const at::Tensor& offsets, int64_t radius, int64_t level) {
  TORCH_CHECK(f1.dim() == 4 && f2.dim() == 4, "f1, f2 must be (N, h, w, C), (N, H, W, C)");
  TORCH_CHECK(f2.size(0) == f1.size(0) && f2.size(3) == f1.size(3),
              "f1 and f2 must have the same N and C");
  TORCH_CHECK(coords.dim() == 4 && coords.size(3) == 2 && coords.size(0) == f1.size(0) &&
                  coords.size(1) == f1.size(1) && coords.size(2) == f1.size(2),
              "coords must be (N, h, w, 2) of f1's grid");
  TORCH_CHECK(radius >= 0 && level >= 0 && level < 30, "bad radius or level");
  check_float(f1, f1, "f1");
  check_float(f2, f1, "f2");
  check_float(coords, f1, "coords");
  const int64_t R = 2 * radius + 1;
  if (offsets.numel() > 0) {
    check_float(offsets, f1, "offsets");
    TORCH_CHECK(offsets.numel() == coords.numel() / 2 * R * R * 2,
                "offsets must be (N, h, w, 2r+1, 2r+1, 2)");
  }
}

at::Tensor corr_features_forward(const at::Tensor& f1, const at::Tensor& f2,
                                 const at::Tensor& coords, const at::Tensor& offsets,
                                 int64_t radius, int64_t level, bool top_left) {
  check_features(f1, f2, coords, offsets, radius, level);
  const int64_t S = f1.size(0) * f1.size(1) * f1.size(2), R = 2 * radius + 1;
  const c10::cuda::CUDAGuard guard(f1.device());
  auto out = at::empty({f1.size(0), f1.size(1), f1.size(2), R * R}, f1.options());
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "corr_features_forward", [&] {
    using T = scalar_t;
    check_launch(lgu::cuda::corr_features_forward<T>(
                     ptr<T>(f1), ptr<T>(f2), ptr<T>(coords), ptr<T>(offsets), S,
                     f1.size(1) * f1.size(2), f1.size(3), f2.size(1), f2.size(2), int(radius),
                     int(level), top_left, out.data_ptr<T>(), stream()),
                 "corr_features_forward");
  });
  return out;
}

std::vector<at::Tensor> corr_features_backward(const at::Tensor& f1, const at::Tensor& f2,
                                               const at::Tensor& coords,
                                               const at::Tensor& offsets, const at::Tensor& grad,
                                               int64_t radius, int64_t level, bool top_left,
                                               bool need_f1, bool need_f2, bool need_coords,
                                               bool need_offsets) {
  check_features(f1, f2, coords, offsets, radius, level);
  check_float(grad, f1, "grad");
  const int64_t S = f1.size(0) * f1.size(1) * f1.size(2), R = 2 * radius + 1;
  TORCH_CHECK(grad.numel() == S * R * R, "grad must be (N, h, w, (2r+1)^2)");
  need_offsets = need_offsets && offsets.numel() > 0;
  const c10::cuda::CUDAGuard guard(f1.device());
  const auto none = at::empty({0}, f1.options());
  at::Tensor g1 = need_f1 ? at::empty_like(f1) : none;
  at::Tensor g2 = need_f2 ? at::zeros_like(f2) : none;
  at::Tensor gc = need_coords ? at::zeros_like(coords) : none;
  at::Tensor go = need_offsets ? at::empty_like(offsets) : none;
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "corr_features_backward", [&] {
    using T = scalar_t;
    check_launch(lgu::cuda::corr_features_backward<T>(
                     ptr<T>(f1), ptr<T>(f2), ptr<T>(coords), ptr<T>(offsets), ptr<T>(grad), S,
                     f1.size(1) * f1.size(2), f1.size(3), f2.size(1), f2.size(2), int(radius),
                     int(level), top_left, need_f1 ? g1.data_ptr<T>() : nullptr,
                     need_f2 ? g2.data_ptr<T>() : nullptr,
                     need_coords ? gc.data_ptr<T>() : nullptr,
                     need_offsets ? go.data_ptr<T>() : nullptr, stream()),
                 "corr_features_backward");
  });
  return {g1, g2, gc, go};
}

int64_t check_mask(const at::Tensor& volume, const at::Tensor& mean, const at::Tensor& cov,
                   int64_t radius) {
  TORCH_CHECK(volume.dim() == 5, "volume must be (N, h, w, H, W)");
  const int64_t S = volume.size(0) * volume.size(1) * volume.size(2);
  TORCH_CHECK(mean.numel() == 2 * S && cov.numel() == 2 * S, "mean and cov must be (N, h, w, 2)");
  TORCH_CHECK(radius >= 0 && radius < (1 << 20), "bad radius");
  check_float(volume, volume, "volume");
  check_float(mean, volume, "mean");
  check_float(cov, volume, "cov");
  return S;
}

at::Tensor gaussian_mask_forward(const at::Tensor& volume, const at::Tensor& mean,
                                 const at::Tensor& cov, int64_t radius, double strength,
                                 double two_pi) {
  const int64_t S = check_mask(volume, mean, cov, radius);
  const c10::cuda::CUDAGuard guard(volume.device());
  at::Tensor out = volume.clone();
  AT_DISPATCH_FLOATING_TYPES(volume.scalar_type(), "gaussian_mask_forward", [&] {
    using T = scalar_t;
    check_launch(lgu::cuda::gaussian_mask_forward<T>(ptr<T>(mean), ptr<T>(cov), S,
                                                     volume.size(3), volume.size(4), int(radius),
                                                     strength, two_pi, out.data_ptr<T>(),
                                                     stream()),
                 "gaussian_mask_forward");
  });
  return out;
}

std::vector<at::Tensor> gaussian_mask_backward(const at::Tensor& volume, const at::Tensor& mean,
                                               const at::Tensor& cov, const at::Tensor& grad,
                                               int64_t radius, double strength, double two_pi,
                                               bool need_volume, bool need_params) {
  const int64_t S = check_mask(volume, mean, cov, radius);
  check_float(grad, volume, "grad");
  TORCH_CHECK(grad.sizes() == volume.sizes(), "grad must have the volume's shape");
  const c10::cuda::CUDAGuard guard(volume.device());
  const auto none = at::empty({0}, volume.options());
  at::Tensor gv = need_volume ? grad.clone() : none;
  at::Tensor gm = need_params ? at::empty_like(mean) : none;
  at::Tensor gc = need_params ? at::empty_like(cov) : none;
  AT_DISPATCH_FLOATING_TYPES(volume.scalar_type(), "gaussian_mask_backward", [&] {
    using T = scalar_t;
    check_launch(lgu::cuda::gaussian_mask_backward<T>(
                     ptr<T>(volume), ptr<T>(mean), ptr<T>(cov), ptr<T>(grad), S, volume.size(3),
                     volume.size(4), int(radius), strength, two_pi,
                     need_volume ? gv.data_ptr<T>() : nullptr,
                     need_params ? gm.data_ptr<T>() : nullptr,
                     need_params ? gc.data_ptr<T>() : nullptr, stream()),
                 "gaussian_mask_backward");
  });
  return {gv, gm, gc};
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
  m.def("depth_filter", &depth_filter, "depth-filter counts (ops.depth_filter.depth_filter)");
  m.def("corr_lookup_forward", &corr_lookup_forward, "volume window lookup");
  m.def("corr_lookup_backward", &corr_lookup_backward, "volume window lookup, backward");
  m.def("corr_features_forward", &corr_features_forward, "on-the-fly correlation window");
  m.def("corr_features_backward", &corr_features_backward,
        "on-the-fly correlation window, backward");
  m.def("gaussian_mask_forward", &gaussian_mask_forward, "LGU Gaussian mask");
  m.def("gaussian_mask_backward", &gaussian_mask_backward, "LGU Gaussian mask, backward");
  m.def("ba_linearize", &ba_linearize, "dense-BA linearisation (ops.ba._linearize)");
}
