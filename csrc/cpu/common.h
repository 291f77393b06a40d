// Shared by the C++ (CPU) op files: argument checks and the ops each file defines for the
// module (ops.cpp holds the pybind11 module).
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <vector>

namespace lgu_cpu {

inline void check_cpu(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

inline void check_float(const at::Tensor& t, const at::Tensor& ref, const char* name) {
  TORCH_CHECK(t.scalar_type() == ref.scalar_type(), name, " must have dtype ", ref.scalar_type());
}

inline void check_index(const at::Tensor& t, int64_t n, const char* name) {
  check_cpu(t, name);
  TORCH_CHECK(t.scalar_type() == at::kLong && t.dim() == 1 && t.size(0) == n, name,
              " must be a (", n, ",) int64 tensor");
}

// correlation.cpp
at::Tensor corr_lookup_forward(const at::Tensor& volume, const at::Tensor& coords,
                               const at::Tensor& offsets, int64_t radius, int64_t level,
                               bool top_left);
std::vector<at::Tensor> corr_lookup_backward(const at::Tensor& volume, const at::Tensor& coords,
                                             const at::Tensor& offsets, const at::Tensor& grad,
                                             int64_t radius, int64_t level, bool top_left,
                                             bool need_volume, bool need_coords,
                                             bool need_offsets);
at::Tensor corr_features_forward(const at::Tensor& f1, const at::Tensor& f2,
                                 const at::Tensor& coords, const at::Tensor& offsets,
                                 int64_t radius, int64_t level, bool top_left);
std::vector<at::Tensor> corr_features_backward(const at::Tensor& f1, const at::Tensor& f2,
                                               const at::Tensor& coords,
                                               const at::Tensor& offsets, const at::Tensor& grad,
                                               int64_t radius, int64_t level, bool top_left,
                                               bool need_f1, bool need_f2, bool need_coords,
                                               bool need_offsets);
at::Tensor gaussian_mask_forward(const at::Tensor& volume, const at::Tensor& mean,
                                 const at::Tensor& cov, int64_t radius, double strength,
                                 double two_pi);
std::vector<at::Tensor> gaussian_mask_backward(const at::Tensor& volume, const at::Tensor& mean,
                                               const at::Tensor& cov, const at::Tensor& grad,
                                               int64_t radius, double strength, double two_pi,
                                               bool need_volume, bool need_params);

// ba.cpp
std::vector<at::Tensor> ba_linearize(const at::Tensor& G, const at::Tensor& disps,
                                     const at::Tensor& intr, const at::Tensor& targets,
                                     const at::Tensor& weights, const at::Tensor& ii,
                                     double huber, bool depth, int64_t nk);
std::vector<at::Tensor> ba_assemble(const at::Tensor& G, const at::Tensor& Ad,
                                    const at::Tensor& disps, const at::Tensor& intr,
                                    const at::Tensor& targets, const at::Tensor& weights,
                                    const at::Tensor& kidx, const at::Tensor& kx,
                                    const at::Tensor& eta, const at::Tensor& sens,
                                    double sensor_weight, double huber, const at::Tensor& pi,
                                    const at::Tensor& pj, const at::Tensor& pk, int64_t F,
                                    bool depth, int64_t nk, bool keep_rows,
                                    const at::Tensor& rows_out);
at::Tensor ba_backsub(const at::Tensor& G, const at::Tensor& Ad, const at::Tensor& disps,
                      const at::Tensor& intr, const at::Tensor& targets,
                      const at::Tensor& weights, const at::Tensor& kidx, const at::Tensor& kx,
                      const at::Tensor& eta, double huber, const at::Tensor& pi,
                      const at::Tensor& pj, const at::Tensor& pk, int64_t F,
                      const at::Tensor& dx, const at::Tensor& Q, const at::Tensor& bz,
                      const at::Tensor& rows, const at::Tensor& Ef, const at::Tensor& df);

// point_to_plane.cpp
std::vector<at::Tensor> p2p_linearize(const at::Tensor& G, const at::Tensor& sample,
                                      const at::Tensor& target, const at::Tensor& row,
                                      const at::Tensor& ii, const at::Tensor& jj,
                                      const at::Tensor& intr, int64_t h, int64_t w,
                                      double weight, double gate, double huber,
                                      double normal_cos, int64_t nk);

// lattice.cpp
at::Tensor lattice_interp(const at::Tensor& lattice, const at::Tensor& cols, const at::Tensor& rows);

}  // namespace lgu_cpu
