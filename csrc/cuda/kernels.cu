// Raw CUDA twins of the torch reference ops (no torch headers: see launch.h).
// The per-pixel maths is shared with the CPU build (csrc/include/lgu/kernels.h).
#include <cuda_runtime.h>

#include "launch.h"
#include "lgu/kernels.h"

namespace lgu {
namespace cuda {
namespace {

constexpr int kThreads = 256;

inline unsigned blocks_for(int64_t n, int threads) {
  return unsigned((n + threads - 1) / threads);
}

// one block per edge; pixel sums reduced in shared memory
template <typename T>
__global__ void induced_flow_kernel(const T* __restrict__ G, const T* __restrict__ disps,
                                    const T* __restrict__ intr, const int64_t* __restrict__ ii,
                                    int h, int w, T beta, T omb, T* __restrict__ out) {
  __shared__ double s_sum[kThreads];
  __shared__ long long s_n[kThreads];
  const int e = blockIdx.x;
  const T* ge = G + 12 * e;
  const T* d = disps + ii[e] * int64_t(h) * w;
  const Intr<T> k = load_intr(intr);
  double sum = 0.0;
  long long n = 0;
  for (int p = threadIdx.x; p < h * w; p += blockDim.x) {
    T valid;
    const T mag = flow_pixel<T>(ge, k, p % w, p / w, d[p], beta, omb, valid);
    sum += double(mag * valid);
    n += valid > T(0);
  }
  s_sum[threadIdx.x] = sum;
  s_n[threadIdx.x] = n;
  __syncthreads();
  for (int step = blockDim.x / 2; step > 0; step >>= 1) {
    if (threadIdx.x < step) {
      s_sum[threadIdx.x] += s_sum[threadIdx.x + step];
      s_n[threadIdx.x] += s_n[threadIdx.x + step];
    }
    __syncthreads();
  }
  if (threadIdx.x == 0) out[e] = flow_finish<T>(s_sum[0], s_n[0], int64_t(h) * w);
}

// one thread per (edge, source pixel); integer counts, so the atomics are exact
template <typename T>
__global__ void depth_filter_kernel(const T* __restrict__ G, const T* __restrict__ disps,
                                    const T* __restrict__ intr, const int64_t* __restrict__ ii,
                                    const int64_t* __restrict__ jj, int64_t E, int H, int W,
                                    T thresh, int32_t* __restrict__ counts) {
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  const int64_t hw = int64_t(H) * W;
  if (t >= E * hw) return;
  const int64_t e = t / hw;
  const int p = int(t % hw);
  const int64_t i = ii[e];
  const T di = disps[i * hw + p];
  if (depth_agree<T>(G + 12 * e, load_intr(intr), p % W, p / W, di, disps + jj[e] * hw, H, W,
                     thresh)) {
    atomicAdd(counts + i * hw + p, 1);
  }
}

// one thread per (source pixel, window point)
template <typename T>
__global__ void corr_forward_kernel(const T* __restrict__ volume, const T* __restrict__ coords,
                                    const T* __restrict__ offsets, int64_t S, int H, int W,
                                    int r, T scale, bool top_left, T* __restrict__ out) {
  const int R = 2 * r + 1, KK = R * R;
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= S * KK) return;
  const int64_t s = t / KK;
  const int kk = int(t % KK);
  Corners<T> c;
  window_corners<T>(coords, offsets, s, kk, r, scale, H, W, top_left, c);
  out[t] = bilinear_sum<T>(volume + s * int64_t(H) * W, c);
}

// one thread per source pixel: it owns its slice of grad_volume (no atomics)
template <typename T>
__global__ void corr_backward_kernel(const T* __restrict__ volume, const T* __restrict__ coords,
                                     const T* __restrict__ offsets, const T* __restrict__ grad,
                                     int64_t S, int H, int W, int r, T scale, bool top_left,
                                     T* __restrict__ gvol, T* __restrict__ gcoords,
                                     T* __restrict__ goff) {
  const int R = 2 * r + 1, KK = R * R;
  const int64_t s = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (s >= S) return;
  const T* slice = volume + s * int64_t(H) * W;
  T* gslice = gvol ? gvol + s * int64_t(H) * W : nullptr;
  const bool need_points = gcoords != nullptr || goff != nullptr;
  T sx = T(0), sy = T(0);
  Corners<T> c;
  for (int kk = 0; kk < KK; ++kk) {
    const int i = kk / R, j = kk % R;
    const T g = grad[s * KK + kk];
    window_corners<T>(coords, offsets, s, kk, r, scale, H, W, top_left, c);
    T dx, dy;
    bilinear_backward<T>(slice, gslice, c, g, need_points, dx, dy);
    if (need_points) {
      sx += dx;
      sy += dy;
      if (goff) offset_grad<T>(dx, dy, i, j, r, goff + 2 * (s * KK + kk));
    }
  }
  if (gcoords) {
    gcoords[2 * s] = sx / scale;
    gcoords[2 * s + 1] = sy / scale;
  }
}

template <typename T>
__device__ __forceinline__ T feature_dot(const T* __restrict__ a, const T* __restrict__ b,
                                         int64_t C) {
  T s = T(0);
  for (int64_t c = 0; c < C; ++c) s += a[c] * b[c];
  return s;
}

// one thread per (source pixel, window point): 4 feature dot products
template <typename T>
__global__ void features_forward_kernel(const T* __restrict__ f1, const T* __restrict__ f2,
                                        const T* __restrict__ coords,
                                        const T* __restrict__ offsets, int64_t S, int64_t hw,
                                        int64_t C, int H, int W, int r, T scale, bool top_left,
                                        T* __restrict__ out) {
  const int R = 2 * r + 1, KK = R * R;
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= S * KK) return;
  const int64_t s = t / KK;
  const int kk = int(t % KK);
  Corners<T> c;
  window_corners<T>(coords, offsets, s, kk, r, scale, H, W, top_left, c);
  const T* fs = f1 + s * C;
  const T* ft = f2 + (s / hw) * int64_t(H) * W * C;
  T v = T(0);
  for (int q = 0; q < 4; ++q) {  // the reference's order: ((t0 + t1) + t2) + t3
    const T d = c.w[q] != T(0) ? feature_dot<T>(fs, ft + int64_t(c.idx[q]) * C, C) : T(0);
    v = q == 0 ? d * c.w[q] : v + d * c.w[q];
  }
  out[t] = v;
}

// one thread per (source pixel, window point): gradients to the point
template <typename T>
__global__ void features_points_kernel(const T* __restrict__ f1, const T* __restrict__ f2,
                                       const T* __restrict__ coords,
                                       const T* __restrict__ offsets,
                                       const T* __restrict__ grad, int64_t S, int64_t hw,
                                       int64_t C, int H, int W, int r, T scale, bool top_left,
                                       T* __restrict__ gcoords, T* __restrict__ goff) {
  const int R = 2 * r + 1, KK = R * R;
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= S * KK) return;
  const int64_t s = t / KK;
  const int kk = int(t % KK), i = kk / R, j = kk % R;
  Corners<T> c;
  window_corners<T>(coords, offsets, s, kk, r, scale, H, W, top_left, c);
  const T* fs = f1 + s * C;
  const T* ft = f2 + (s / hw) * int64_t(H) * W * C;
  T dx = T(0), dy = T(0);
  for (int q = 0; q < 4; ++q) {  // wx != 0 exactly for the corners inside
    if (c.wx[q] == T(0)) continue;
    const T d = feature_dot<T>(fs, ft + int64_t(c.idx[q]) * C, C);
    dx += d * c.wx[q];
    dy += d * c.wy[q];
  }
  const T g = grad[t];
  dx = g * dx;
  dy = g * dy;
  if (goff) offset_grad<T>(dx, dy, i, j, r, goff + 2 * t);
  if (gcoords) {
    atomicAdd(gcoords + 2 * s, dx / scale);
    atomicAdd(gcoords + 2 * s + 1, dy / scale);
  }
}

// one thread per (source pixel, channel): gradient to f1 (owned), to f2 (atomics)
template <typename T>
__global__ void features_maps_kernel(const T* __restrict__ f1, const T* __restrict__ f2,
                                     const T* __restrict__ coords, const T* __restrict__ offsets,
                                     const T* __restrict__ grad, int64_t S, int64_t hw,
                                     int64_t C, int H, int W, int r, T scale, bool top_left,
                                     T* __restrict__ gf1, T* __restrict__ gf2) {
  const int R = 2 * r + 1, KK = R * R;
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= S * C) return;
  const int64_t s = t / C, ch = t % C;
  const int64_t base = (s / hw) * int64_t(H) * W;
  const T a = f1[t];
  T acc = T(0);
  Corners<T> c;
  for (int kk = 0; kk < KK; ++kk) {
    window_corners<T>(coords, offsets, s, kk, r, scale, H, W, top_left, c);
    const T g = grad[s * KK + kk];
    for (int q = 0; q < 4; ++q) {
      if (c.w[q] == T(0)) continue;
      const T v = g * c.w[q];
      const int64_t at = (base + c.idx[q]) * C + ch;
      if (gf1) acc += v * f2[at];
      if (gf2) atomicAdd(gf2 + at, v * a);
    }
  }
  if (gf1) gf1[t] = acc;
}

// one thread per (source pixel, window cell); a bad slice is filled with NaN by cell 0
template <typename T>
__global__ void gauss_forward_kernel(const T* __restrict__ mean, const T* __restrict__ cov,
                                     int64_t S, int H, int W, int r, T strength, T two_pi,
                                     T* __restrict__ out) {
  const int R = 2 * r + 1;
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= S * R * R) return;
  const int64_t s = t / (R * R);
  const int cell = int(t % (R * R));
  const T mx = mean[2 * s], my = mean[2 * s + 1], vx = cov[2 * s], vy = cov[2 * s + 1];
  T* slice = out + s * int64_t(H) * W;
  bool bad;
  const T amp = gauss_amp<T>(mx, my, vx, vy, strength, two_pi, bad);
  if (bad) {
    if (cell == 0) {
      for (int64_t p = 0; p < int64_t(H) * W; ++p) slice[p] = T(NAN);
    }
    return;
  }
  int x0, x1, y0, y1;
  gauss_span<T>(mx, r, W, x0, x1);
  gauss_span<T>(my, r, H, y0, y1);
  const int x = x0 + cell % R, y = y0 + cell / R;
  if (x > x1 || y > y1) return;
  const T mk = (amp * gauss_factor<T>(y, my, vy)) * gauss_factor<T>(x, mx, vx);
  T* v = slice + int64_t(y) * W + x;
  *v = *v + *v * mk;
}

// one thread per source pixel: it owns its slice of grad_volume and its parameters' gradient
template <typename T>
__global__ void gauss_backward_kernel(const T* __restrict__ volume, const T* __restrict__ mean,
                                      const T* __restrict__ cov, const T* __restrict__ grad,
                                      int64_t S, int H, int W, int r, T strength, T two_pi,
                                      T* __restrict__ gvol, T* __restrict__ gmean,
                                      T* __restrict__ gcov) {
  const int64_t s = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (s >= S) return;
  const int64_t HW = int64_t(H) * W;
  gauss_backward<T>(volume + s * HW, grad + s * HW, gvol ? gvol + s * HW : nullptr, mean[2 * s],
                    mean[2 * s + 1], cov[2 * s], cov[2 * s + 1], r, H, W, strength, two_pi,
                    gmean ? gmean + 2 * s : nullptr, gcov ? gcov + 2 * s : nullptr);
}

constexpr int kBAThreads = 128;
constexpr int kBAVals = 27;  // 21 (upper triangle of H) + 6 (g)

// one block per edge: per-pixel outputs written directly, H and g reduced in shared memory
template <typename T>
__global__ void ba_linearize_kernel(const T* __restrict__ G, const T* __restrict__ disps,
                                    const T* __restrict__ intr, int kstride,
                                    const T* __restrict__ targets, const T* __restrict__ weights,
                                    const int64_t* __restrict__ ii, int h, int w, double huber,
                                    double* __restrict__ Hout, double* __restrict__ gout,
                                    T* __restrict__ Eij, T* __restrict__ Cz, T* __restrict__ bz) {
  __shared__ double s_acc[kBAVals][kBAThreads];
  const int e = blockIdx.x;
  const int64_t hw = int64_t(h) * w;
  const T* ge = G + 12 * e;
  const Intr<T> k = load_intr(intr + int64_t(kstride) * e);
  const T* d = disps + ii[e] * hw;
  const T* tu = targets + int64_t(e) * 2 * hw;
  const T* wu = weights + int64_t(e) * 2 * hw;
  double acc[kBAVals];
  for (int q = 0; q < kBAVals; ++q) acc[q] = 0.0;
  BAPixel<T> px;
  for (int64_t p = threadIdx.x; p < hw; p += blockDim.x) {
    ba_pixel<T>(ge, k, int(p % w), int(p / w), d[p], tu[p], tu[hw + p], wu[p], wu[hw + p], huber,
                px);
    T wJu[6], wJv[6];
#pragma unroll
    for (int a = 0; a < 6; ++a) {
      wJu[a] = px.w0 * px.Ju[a];
      wJv[a] = px.w1 * px.Jv[a];
    }
#pragma unroll
    for (int a = 0; a < 6; ++a) {
#pragma unroll
      for (int b = a; b < 6; ++b) acc[tri(a, b)] += double(wJu[a] * px.Ju[b] + wJv[a] * px.Jv[b]);
      acc[21 + a] += double(wJu[a] * px.r0 + wJv[a] * px.r1);
    }
    if (Eij) {
      T* Ee = Eij + int64_t(e) * 6 * hw;
#pragma unroll
      for (int a = 0; a < 6; ++a) Ee[a * hw + p] = wJu[a] * px.jz0 + wJv[a] * px.jz1;
      const T wz0 = px.w0 * px.jz0, wz1 = px.w1 * px.jz1;
      Cz[int64_t(e) * hw + p] = wz0 * px.jz0 + wz1 * px.jz1;
      bz[int64_t(e) * hw + p] = wz0 * px.r0 + wz1 * px.r1;
    }
  }
  for (int q = 0; q < kBAVals; ++q) s_acc[q][threadIdx.x] = acc[q];
  __syncthreads();
  if (threadIdx.x < kBAVals) {
    double sum = 0.0;
    for (int t = 0; t < blockDim.x; ++t) sum += s_acc[threadIdx.x][t];
    const int q = threadIdx.x;
    if (q < 21) {
      // invert tri(): row a, column b
      int a = 0;
      while (a < 5 && tri(a + 1, a + 1) <= q) ++a;
      const int b = a + (q - tri(a, a));
      Hout[36 * e + 6 * a + b] = sum;
      Hout[36 * e + 6 * b + a] = sum;
    } else {
      gout[6 * e + (q - 21)] = sum;
    }
  }
}

inline cudaStream_t as_stream(void* s) { return static_cast<cudaStream_t>(s); }

}  // namespace

template <typename T>
int induced_flow(const T* G, const T* disps, const T* intr, const int64_t* ii, int64_t E,
                 int64_t h, int64_t w, double beta, T* out, void* stream) {
  if (E == 0) return 0;
  induced_flow_kernel<T><<<unsigned(E), kThreads, 0, as_stream(stream)>>>(
      G, disps, intr, ii, int(h), int(w), T(beta), T(1.0 - beta), out);
  return int(cudaGetLastError());
}

template <typename T>
int depth_filter(const T* G, const T* disps, const T* intr, const int64_t* ii,
                 const int64_t* jj, int64_t E, int64_t K, int64_t H, int64_t W, double thresh,
                 int32_t* counts, void* stream) {
  (void)K;
  const int64_t n = E * H * W;
  if (n == 0) return 0;
  depth_filter_kernel<T><<<blocks_for(n, kThreads), kThreads, 0, as_stream(stream)>>>(
      G, disps, intr, ii, jj, E, int(H), int(W), T(thresh), counts);
  return int(cudaGetLastError());
}

template <typename T>
int corr_lookup_forward(const T* volume, const T* coords, const T* offsets, int64_t S,
                        int64_t H, int64_t W, int radius, int level, bool top_left, T* out,
                        void* stream) {
  const int64_t R = 2 * radius + 1;
  const int64_t n = S * R * R;
  if (n == 0) return 0;
  corr_forward_kernel<T><<<blocks_for(n, kThreads), kThreads, 0, as_stream(stream)>>>(
      volume, coords, offsets, S, int(H), int(W), radius, T(double(int64_t(1) << level)),
      top_left, out);
  return int(cudaGetLastError());
}

template <typename T>
int corr_lookup_backward(const T* volume, const T* coords, const T* offsets, const T* grad,
                         int64_t S, int64_t H, int64_t W, int radius, int level, bool top_left,
                         T* grad_volume, T* grad_coords, T* grad_offsets, void* stream) {
  if (S == 0) return 0;
  corr_backward_kernel<T><<<blocks_for(S, 128), 128, 0, as_stream(stream)>>>(
      volume, coords, offsets, grad, S, int(H), int(W), radius,
      T(double(int64_t(1) << level)), top_left, grad_volume, grad_coords, grad_offsets);
  return int(cudaGetLastError());
}

template <typename T>
int corr_features_forward(const T* f1, const T* f2, const T* coords, const T* offsets,
                          int64_t S, int64_t hw, int64_t C, int64_t H, int64_t W, int radius,
                          int level, bool top_left, T* out, void* stream) {
  const int64_t R = 2 * radius + 1;
  const int64_t n = S * R * R;
  if (n == 0) return 0;
  features_forward_kernel<T><<<blocks_for(n, kThreads), kThreads, 0, as_stream(stream)>>>(
      f1, f2, coords, offsets, S, hw, C, int(H), int(W), radius,
      T(double(int64_t(1) << level)), top_left, out);
  return int(cudaGetLastError());
}

template <typename T>
int corr_features_backward(const T* f1, const T* f2, const T* coords, const T* offsets,
                           const T* grad, int64_t S, int64_t hw, int64_t C, int64_t H,
                           int64_t W, int radius, int level, bool top_left, T* grad_f1,
                           T* grad_f2, T* grad_coords, T* grad_offsets, void* stream) {
  const int64_t R = 2 * radius + 1;
  const T scale = T(double(int64_t(1) << level));
  if (S == 0) return 0;
  if (grad_coords || grad_offsets) {
    const int64_t n = S * R * R;
    features_points_kernel<T><<<blocks_for(n, kThreads), kThreads, 0, as_stream(stream)>>>(
        f1, f2, coords, offsets, grad, S, hw, C, int(H), int(W), radius, scale, top_left,
        grad_coords, grad_offsets);
    const int err = int(cudaGetLastError());
    if (err) return err;
  }
  if (grad_f1 || grad_f2) {
    const int64_t n = S * C;
    features_maps_kernel<T><<<blocks_for(n, kThreads), kThreads, 0, as_stream(stream)>>>(
        f1, f2, coords, offsets, grad, S, hw, C, int(H), int(W), radius, scale, top_left,
        grad_f1, grad_f2);
  }
  return int(cudaGetLastError());
}

template <typename T>
int gaussian_mask_forward(const T* mean, const T* cov, int64_t S, int64_t H, int64_t W,
                          int radius, double strength, double two_pi, T* out, void* stream) {
  const int64_t R = 2 * radius + 1;
  const int64_t n = S * R * R;
  if (n == 0) return 0;
  gauss_forward_kernel<T><<<blocks_for(n, kThreads), kThreads, 0, as_stream(stream)>>>(
      mean, cov, S, int(H), int(W), radius, T(strength), T(two_pi), out);
  return int(cudaGetLastError());
}

template <typename T>
int gaussian_mask_backward(const T* volume, const T* mean, const T* cov, const T* grad,
                           int64_t S, int64_t H, int64_t W, int radius, double strength,
                           double two_pi, T* grad_volume, T* grad_mean, T* grad_cov,
                           void* stream) {
  if (S == 0) return 0;
  gauss_backward_kernel<T><<<blocks_for(S, 128), 128, 0, as_stream(stream)>>>(
      volume, mean, cov, grad, S, int(H), int(W), radius, T(strength), T(two_pi), grad_volume,
      grad_mean, grad_cov);
  return int(cudaGetLastError());
}

template <typename T>
int ba_linearize(const T* G, const T* disps, const T* intr, int kstride, const T* targets,
                 const T* weights, const int64_t* ii, int64_t E, int64_t h, int64_t w,
                 double huber, double* H, double* g, T* Eij, T* Cz, T* bz, void* stream) {
  if (E == 0) return 0;
  ba_linearize_kernel<T><<<unsigned(E), kBAThreads, 0, as_stream(stream)>>>(
      G, disps, intr, kstride, targets, weights, ii, int(h), int(w), huber, H, g, Eij, Cz, bz);
  return int(cudaGetLastError());
}

#define LGU_INSTANTIATE(T)                                                                    \
  template int induced_flow<T>(const T*, const T*, const T*, const int64_t*, int64_t, int64_t, \
                               int64_t, double, T*, void*);                                   \
  template int depth_filter<T>(const T*, const T*, const T*, const int64_t*, const int64_t*,   \
                               int64_t, int64_t, int64_t, int64_t, double, int32_t*, void*);   \
  template int corr_lookup_forward<T>(const T*, const T*, const T*, int64_t, int64_t, int64_t, \
                                      int, int, bool, T*, void*);                             \
  template int corr_lookup_backward<T>(const T*, const T*, const T*, const T*, int64_t,       \
                                       int64_t, int64_t, int, int, bool, T*, T*, T*, void*);   \
  template int corr_features_forward<T>(const T*, const T*, const T*, const T*, int64_t,      \
                                        int64_t, int64_t, int64_t, int64_t, int, int, bool, T*, \
                                        void*);                                               \
  template int corr_features_backward<T>(const T*, const T*, const T*, const T*, const T*,    \
                                         int64_t, int64_t, int64_t, int64_t, int64_t, int, int, \
                                         bool, T*, T*, T*, T*, void*);                        \
  template int gaussian_mask_forward<T>(const T*, const T*, int64_t, int64_t, int64_t, int,   \
                                        double, double, T*, void*);                           \
  template int gaussian_mask_backward<T>(const T*, const T*, const T*, const T*, int64_t,     \
                                         int64_t, int64_t, int, double, double, T*, T*, T*,    \
                                         void*);                                              \
  template int ba_linearize<T>(const T*, const T*, const T*, int, const T*, const T*,         \
                               const int64_t*, int64_t, int64_t, int64_t, double, double*,    \
                               double*, T*, T*, T*, void*);

LGU_INSTANTIATE(float)
LGU_INSTANTIATE(double)

}  // namespace cuda
}  // namespace lgu
