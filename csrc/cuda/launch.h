// Launchers of the raw CUDA kernels in kernels.cu: plain pointers, no torch types, so that
// nvcc never parses a torch header (0.8 s per .cu instead of about a minute).  The torch glue
// that checks tensors and passes pointers and the current stream is ops_cuda.cpp.
//
// Every launcher returns the cudaError_t of its launch as an int (0 = success); `stream` is a
// cudaStream_t.  T is float or double (explicit instantiations in kernels.cu).
#pragma once

#include <stdint.h>

namespace lgu {
namespace cuda {

// projective.induced_flow: G (E, 12), disps (P, h, w), intr (4), ii (E) -> out (E)
template <typename T>
int induced_flow(const T* G, const T* disps, const T* intr, const int64_t* ii, int64_t E,
                 int64_t h, int64_t w, double beta, T* out, void* stream);

// ops.depth_filter.depth_filter: counts (K, H, W) must be zeroed; edges (ii, jj) with G (E, 12)
template <typename T>
int depth_filter(const T* G, const T* disps, const T* intr, const int64_t* ii,
                 const int64_t* jj, int64_t E, int64_t K, int64_t H, int64_t W, double thresh,
                 int32_t* counts, void* stream);

// correlation window lookup, forward: volume (S, H, W) with S = N h w source pixels, coords
// (S, 2), offsets (S, R*R, 2) or null -> out (S, R*R)
template <typename T>
int corr_lookup_forward(const T* volume, const T* coords, const T* offsets, int64_t S,
                        int64_t H, int64_t W, int radius, int level, bool top_left, T* out,
                        void* stream);

// backward: grad (S, R*R); grad_volume (S, H, W) zeroed, or null; grad_coords (S, 2) or
// null; grad_offsets (S, R*R, 2) or null
template <typename T>
int corr_lookup_backward(const T* volume, const T* coords, const T* offsets, const T* grad,
                         int64_t S, int64_t H, int64_t W, int radius, int level, bool top_left,
                         T* grad_volume, T* grad_coords, T* grad_offsets, void* stream);

// on-the-fly correlation window, forward: f1 (S, C) source features and f2 (N, H, W, C)
// target features, channels last, hw source pixels per edge (S = N hw); coords (S, 2),
// offsets (S, R*R, 2) or null -> out (S, R*R)
template <typename T>
int corr_features_forward(const T* f1, const T* f2, const T* coords, const T* offsets,
                          int64_t S, int64_t hw, int64_t C, int64_t H, int64_t W, int radius,
                          int level, bool top_left, T* out, void* stream);

// backward: grad (S, R*R); grad_f1 (S, C) or null; grad_f2 (N, H, W, C) zeroed, or null;
// grad_coords (S, 2) zeroed, or null; grad_offsets (S, R*R, 2) or null
template <typename T>
int corr_features_backward(const T* f1, const T* f2, const T* coords, const T* offsets,
                           const T* grad, int64_t S, int64_t hw, int64_t C, int64_t H,
                           int64_t W, int radius, int level, bool top_left, T* grad_f1,
                           T* grad_f2, T* grad_coords, T* grad_offsets, void* stream);

// LGU Gaussian mask: out (S, H, W) holds a copy of the volume and is masked in place;
// mean, cov (S, 2)
template <typename T>
int gaussian_mask_forward(const T* mean, const T* cov, int64_t S, int64_t H, int64_t W,
                          int radius, double strength, double two_pi, T* out, void* stream);

// backward: grad (S, H, W); grad_volume holds a copy of grad (masked in place), or null;
// grad_mean, grad_cov (S, 2), or null
template <typename T>
int gaussian_mask_backward(const T* volume, const T* mean, const T* cov, const T* grad,
                           int64_t S, int64_t H, int64_t W, int radius, double strength,
                           double two_pi, T* grad_volume, T* grad_mean, T* grad_cov,
                           void* stream);

// ops.ba._linearize: G (E, 12), disps (P, h, w), intr (1 or E rows of 4, kstride 0 or 4),
// targets and weights (E, 2, hw), ii (E), huber < 0 off -> H (E, 6, 6) and g (E, 6) in double;
// Eij (E, 6, hw), Cz (E, hw), bz (E, hw) when not null
template <typename T>
int ba_linearize(const T* G, const T* disps, const T* intr, int kstride, const T* targets,
                 const T* weights, const int64_t* ii, int64_t E, int64_t h, int64_t w,
                 double huber, double* H, double* g, T* Eij, T* Cz, T* bz, void* stream);

}  // namespace cuda
}  // namespace lgu
