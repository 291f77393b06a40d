// C++ (CPU) correlation ops: window lookup of a correlation volume, the on-the-fly correlation
// window computed from features, and LGU's Gaussian mask; forward and backward of each.
// Twins of lgu_recon/ops/correlation.py; the per-sample maths is csrc/include/lgu/kernels.h.
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <limits>
#include <vector>

#include "common.h"
#include "lgu/kernels.h"

namespace lgu_cpu {
namespace {

struct WindowArgs {
  int64_t S, H, W, R, r;
  double scale;
  bool top_left;
};

// Checks coords (N, h, w, 2) and offsets (N, h, w, R, R, 2) or empty against the source grid
// (N, h, w) of `ref` and a target grid H x W; ref's dtype is the op's.
WindowArgs window_args(const at::Tensor& ref, const at::Tensor& coords, const at::Tensor& offsets,
                       int64_t H, int64_t W, int64_t radius, int64_t level, bool top_left) {
  check_cpu(coords, "coords");
  TORCH_CHECK(coords.dim() == 4 && coords.size(3) == 2, "coords must be (N, h, w, 2)");
  TORCH_CHECK(coords.size(0) == ref.size(0) && coords.size(1) == ref.size(1) &&
                  coords.size(2) == ref.size(2),
              "coords must match the source grid (N, h, w)");
  check_float(coords, ref, "coords");
  TORCH_CHECK(radius >= 0 && radius < (1 << 10) && level >= 0 && level < 30,
              "bad radius or level");
  const int64_t S = ref.size(0) * ref.size(1) * ref.size(2);
  const int64_t R = 2 * radius + 1;
  if (offsets.numel() > 0) {
    check_cpu(offsets, "offsets");
    check_float(offsets, ref, "offsets");
    TORCH_CHECK(offsets.numel() == S * R * R * 2, "offsets must be (N, h, w, 2r+1, 2r+1, 2)");
  }
  TORCH_CHECK(H > 0 && W > 0 && H < (1 << 20) && W < (1 << 20), "bad target grid size");
  return WindowArgs{S, H, W, R, radius, double(int64_t(1) << level), top_left};
}

WindowArgs volume_args(const at::Tensor& volume, const at::Tensor& coords,
                       const at::Tensor& offsets, int64_t radius, int64_t level, bool top_left) {
  check_cpu(volume, "volume");
  TORCH_CHECK(volume.dim() == 5, "volume must be (N, h, w, H, W)");
  return window_args(volume, coords, offsets, volume.size(3), volume.size(4), radius, level,
                     top_left);
}

template <typename T>
inline T dot(const T* a, const T* b, int64_t n) {
  T s = T(0);
#pragma omp simd reduction(+ : s)
  for (int64_t c = 0; c < n; ++c) s += a[c] * b[c];
  return s;
}

template <typename T>
inline void axpy(T alpha, const T* x, T* y, int64_t n) {
#pragma omp simd
  for (int64_t c = 0; c < n; ++c) y[c] += alpha * x[c];
}

// The target cells that the bilinear corners of one source pixel's window touch, merged: a
// square table of side 2r + 4 around the unmoved window holds per cell a feature dot product
// (computed once, on first use) and a gradient coefficient.  Without offsets every corner of
// the (2r+1)^2 points is in the table, (2r+2)^2 cells for 4 (2r+1)^2 corners; corners that
// offsets move outside it return slot -1 and are handled one by one.
template <typename T>
class CellTable {
 public:
  explicit CellTable(int64_t r)
      : side_(int(2 * r + 4)), dot_(side_ * side_), coef_(side_ * side_),
        have_(side_ * side_), used_(side_ * side_) {}

  // a new source pixel: the window of radius r around (cx, cy) on a grid of width W
  void reset(T cx, T cy, int r, int W) {
    bx_ = int(lgu::lgu_floor(lgu::far_clamp(cx))) - r - 1;
    by_ = int(lgu::lgu_floor(lgu::far_clamp(cy))) - r - 1;
    W_ = W;
    std::fill(have_.begin(), have_.end(), char(0));
    std::fill(used_.begin(), used_.end(), char(0));
  }

  // slot of corner q of c (inside the grid), or -1 outside the table
  int slot(const lgu::Corners<T>& c, int q) const {
    const int tx = c.x0 + (q & 1) - bx_, ty = c.y0 + (q >> 1) - by_;
    return (tx >= 0 && tx < side_ && ty >= 0 && ty < side_) ? tx + side_ * ty : -1;
  }

  // <a, b[cell]> of feature vectors of length n (b: the target map, channels last) for
  // corner q of c
  T dot_at(const lgu::Corners<T>& c, int q, const T* a, const T* b, int64_t n) {
    const T* bq = b + int64_t(c.idx[q]) * n;
    const int s = slot(c, q);
    if (s < 0) return dot(a, bq, n);
    if (!have_[s]) {
      dot_[s] = dot(a, bq, n);
      have_[s] = 1;
    }
    return dot_[s];
  }

  // adds v to the coefficient of corner q's cell; false (nothing added) off the table
  bool add_coef(const lgu::Corners<T>& c, int q, T v) {
    const int s = slot(c, q);
    if (s < 0) return false;
    coef_[s] = used_[s] ? coef_[s] + v : v;
    used_[s] = 1;
    return true;
  }

  // fn(flat index, coefficient) for every cell with a coefficient
  template <typename Fn>
  void for_each_coef(Fn&& fn) const {
    for (int ty = 0; ty < side_; ++ty) {
      for (int tx = 0; tx < side_; ++tx) {
        const int s = tx + side_ * ty;
        if (used_[s]) fn((by_ + ty) * W_ + bx_ + tx, coef_[s]);
      }
    }
  }

 private:
  int side_, bx_ = 0, by_ = 0, W_ = 1;
  std::vector<T> dot_, coef_;
  std::vector<char> have_, used_;
};

// The features of an on-the-fly window lookup: f1 (N, h, w, C) source features and f2
// (N, H, W, C) target features, channels last.
struct FeatureArgs {
  WindowArgs a;
  int64_t C, hw;
};

FeatureArgs feature_args(const at::Tensor& f1, const at::Tensor& f2, const at::Tensor& coords,
                         const at::Tensor& offsets, int64_t radius, int64_t level,
                         bool top_left) {
  check_cpu(f1, "f1");
  check_cpu(f2, "f2");
  TORCH_CHECK(f1.dim() == 4 && f2.dim() == 4, "f1, f2 must be (N, h, w, C), (N, H, W, C)");
  TORCH_CHECK(f2.size(0) == f1.size(0) && f2.size(3) == f1.size(3),
              "f1 and f2 must have the same N and C");
  check_float(f2, f1, "f2");
  return FeatureArgs{window_args(f1, coords, offsets, f2.size(1), f2.size(2), radius, level,
                                 top_left),
                     f1.size(3), f1.size(1) * f1.size(2)};
}

// Calls fn(kk, i, j, corners) for every window point of source pixel s.
template <typename T, typename Fn>
inline void for_window(const WindowArgs& a, const T* cp, const T* op, int64_t s, Fn&& fn) {
  const int64_t KK = a.R * a.R;
  const T scale = T(a.scale);
  lgu::Corners<T> c;
  for (int64_t i = 0; i < a.R; ++i) {
    for (int64_t j = 0; j < a.R; ++j) {
      const int64_t kk = i * a.R + j;
      lgu::window_corners<T>(cp, op, s, int(kk), int(a.r), scale, int(a.H), int(a.W),
                              a.top_left, c);
      fn(kk, i, j, c);
    }
  }
}

// The gradient coefficients g_k w_q of source pixel s's corners into `tab`; fn(idx, v) for
// those off the table.
template <typename T, typename Fn>
inline void window_coefs(const WindowArgs& a, const T* cp, const T* op, const T* gp, int64_t s,
                         CellTable<T>& tab, Fn&& off_table) {
  const int64_t KK = a.R * a.R;
  const T scale = T(a.scale);
  tab.reset(cp[2 * s] / scale, cp[2 * s + 1] / scale, int(a.r), int(a.W));
  for_window<T>(a, cp, op, s, [&](int64_t kk, int64_t, int64_t, const lgu::Corners<T>& c) {
    const T g = gp[s * KK + kk];
    for (int q = 0; q < 4; ++q) {
      if (c.w[q] == T(0)) continue;
      const T v = g * c.w[q];
      if (!tab.add_coef(c, q, v)) off_table(c.idx[q], v);
    }
  });
}
}  // namespace

// Window lookup of a correlation volume (N, h, w, H, W) around coords (N, h, w, 2) / 2^level,
// optionally moved by offsets (N, h, w, R, R, 2) (empty: none) -> (N, h, w, R*R).
// Twin of correlation.sample_volume(volume, sample_points(coords, radius, level, offsets)).
at::Tensor corr_lookup_forward(const at::Tensor& volume, const at::Tensor& coords,
                               const at::Tensor& offsets, int64_t radius, int64_t level,
                               bool top_left) {
  const WindowArgs a = volume_args(volume, coords, offsets, radius, level, top_left);
  const int64_t KK = a.R * a.R;
  auto out = at::empty({volume.size(0), volume.size(1), volume.size(2), KK}, volume.options());
  const bool has_off = offsets.numel() > 0;
  AT_DISPATCH_FLOATING_TYPES(volume.scalar_type(), "corr_lookup_forward", [&] {
    using T = scalar_t;
    const T* vol = volume.data_ptr<T>();
    const T* cp = coords.data_ptr<T>();
    const T* op = has_off ? offsets.data_ptr<T>() : nullptr;
    T* o = out.data_ptr<T>();
    const T scale = T(a.scale);
    at::parallel_for(0, a.S, 16, [&](int64_t s0, int64_t s1) {
      lgu::Corners<T> c;
      for (int64_t s = s0; s < s1; ++s) {
        const T* slice = vol + s * a.H * a.W;
        for (int64_t i = 0; i < a.R; ++i) {
          for (int64_t j = 0; j < a.R; ++j) {
            const int64_t kk = i * a.R + j;
            lgu::window_corners<T>(cp, op, s, int(kk), int(a.r), scale, int(a.H), int(a.W),
                                    a.top_left, c);
            o[s * KK + kk] = lgu::bilinear_sum<T>(slice, c);
          }
        }
      }
    });
  });
  return out;
}

// Backward of corr_lookup_forward: grad (N, h, w, R*R) -> (grad_volume, grad_coords,
// grad_offsets); each is computed only when its flag is set (else an empty tensor).
std::vector<at::Tensor> corr_lookup_backward(const at::Tensor& volume, const at::Tensor& coords,
                                             const at::Tensor& offsets, const at::Tensor& grad,
                                             int64_t radius, int64_t level, bool top_left,
                                             bool need_volume, bool need_coords,
                                             bool need_offsets) {
  const WindowArgs a = volume_args(volume, coords, offsets, radius, level, top_left);
  const int64_t KK = a.R * a.R;
  check_cpu(grad, "grad");
  check_float(grad, volume, "grad");
  TORCH_CHECK(grad.numel() == a.S * KK, "grad must be (N, h, w, (2r+1)^2)");
  const bool has_off = offsets.numel() > 0;
  need_offsets = need_offsets && has_off;
  at::Tensor gv = need_volume ? at::zeros_like(volume) : at::empty({0}, volume.options());
  at::Tensor gc = need_coords ? at::empty_like(coords) : at::empty({0}, volume.options());
  at::Tensor go = need_offsets ? at::empty_like(offsets) : at::empty({0}, volume.options());
  const bool need_points = need_coords || need_offsets;
  AT_DISPATCH_FLOATING_TYPES(volume.scalar_type(), "corr_lookup_backward", [&] {
    using T = scalar_t;
    const T* vol = volume.data_ptr<T>();
    const T* cp = coords.data_ptr<T>();
    const T* op = has_off ? offsets.data_ptr<T>() : nullptr;
    const T* gp = grad.data_ptr<T>();
    T* gvp = need_volume ? gv.data_ptr<T>() : nullptr;
    T* gcp = need_coords ? gc.data_ptr<T>() : nullptr;
    T* gop = need_offsets ? go.data_ptr<T>() : nullptr;
    const T scale = T(a.scale);
    // each source pixel s owns its slice of grad_volume: no atomics
    at::parallel_for(0, a.S, 16, [&](int64_t s0, int64_t s1) {
      lgu::Corners<T> c;
      for (int64_t s = s0; s < s1; ++s) {
        const T* slice = vol + s * a.H * a.W;
        T* gslice = gvp ? gvp + s * a.H * a.W : nullptr;
        T sx = T(0), sy = T(0);
        for (int64_t i = 0; i < a.R; ++i) {
          for (int64_t j = 0; j < a.R; ++j) {
            const int64_t kk = i * a.R + j;
            const T g = gp[s * KK + kk];
            lgu::window_corners<T>(cp, op, s, int(kk), int(a.r), scale, int(a.H), int(a.W),
                                    a.top_left, c);
            T dx, dy;
            lgu::bilinear_backward<T>(slice, gslice, c, g, need_points, dx, dy);
            if (need_points) {
              sx += dx;
              sy += dy;
              if (gop) {
                lgu::offset_grad<T>(dx, dy, int(i), int(j), int(a.r), gop + (s * KK + kk) * 2);
              }
            }
          }
        }
        if (gcp) {
          gcp[2 * s] = sx / scale;
          gcp[2 * s + 1] = sy / scale;
        }
      }
    });
  });
  return {gv, gc, go};
}

// On-the-fly correlation window: f1 (N, h, w, C) and f2 (N, H, W, C) channels last (already
// scaled), coords (N, h, w, 2) level-0 pixels, offsets (N, h, w, R, R, 2) or empty
// -> (N, h, w, R*R), <f1(s), bilinear f2 at each window point>.
// Twin of correlation.sample_features(f1, f2, sample_points(coords, radius, level, offsets)).
at::Tensor corr_features_forward(const at::Tensor& f1, const at::Tensor& f2,
                                 const at::Tensor& coords, const at::Tensor& offsets,
                                 int64_t radius, int64_t level, bool top_left) {
  const FeatureArgs fa = feature_args(f1, f2, coords, offsets, radius, level, top_left);
  const WindowArgs& a = fa.a;
  const int64_t KK = a.R * a.R, C = fa.C, HW = a.H * a.W;
  auto out = at::empty({f1.size(0), f1.size(1), f1.size(2), KK}, f1.options());
  const bool has_off = offsets.numel() > 0;
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "corr_features_forward", [&] {
    using T = scalar_t;
    const T* ap = f1.data_ptr<T>();
    const T* bp = f2.data_ptr<T>();
    const T* cp = coords.data_ptr<T>();
    const T* op = has_off ? offsets.data_ptr<T>() : nullptr;
    T* o = out.data_ptr<T>();
    const T scale = T(a.scale);
    at::parallel_for(0, a.S, 8, [&](int64_t s0, int64_t s1) {
      CellTable<T> tab(a.r);
      for (int64_t s = s0; s < s1; ++s) {
        const T* fs = ap + s * C;
        const T* ft = bp + (s / fa.hw) * HW * C;
        tab.reset(cp[2 * s] / scale, cp[2 * s + 1] / scale, int(a.r), int(a.W));
        for_window<T>(a, cp, op, s, [&](int64_t kk, int64_t, int64_t, const lgu::Corners<T>& c) {
          T v = T(0);
          for (int q = 0; q < 4; ++q) {  // the reference's order: ((t0 + t1) + t2) + t3
            const T d = c.w[q] != T(0) ? tab.dot_at(c, q, fs, ft, C) : T(0);
            v = q == 0 ? d * c.w[q] : v + d * c.w[q];
          }
          o[s * KK + kk] = v;
        });
      }
    });
  });
  return out;
}

// Backward of corr_features_forward: grad (N, h, w, R*R) -> (grad_f1, grad_f2, grad_coords,
// grad_offsets), channels last like the inputs; each only when its flag is set (else empty).
// grad_f1, coords and offsets: one task per source pixel; grad_f2: one task per (edge,
// channel block), each owning its slice, so no atomics and a fixed summation order.
std::vector<at::Tensor> corr_features_backward(const at::Tensor& f1, const at::Tensor& f2,
                                               const at::Tensor& coords,
                                               const at::Tensor& offsets, const at::Tensor& grad,
                                               int64_t radius, int64_t level, bool top_left,
                                               bool need_f1, bool need_f2, bool need_coords,
                                               bool need_offsets) {
  const FeatureArgs fa = feature_args(f1, f2, coords, offsets, radius, level, top_left);
  const WindowArgs& a = fa.a;
  const int64_t KK = a.R * a.R, C = fa.C, HW = a.H * a.W, N = f1.size(0);
  check_cpu(grad, "grad");
  check_float(grad, f1, "grad");
  TORCH_CHECK(grad.numel() == a.S * KK, "grad must be (N, h, w, (2r+1)^2)");
  const bool has_off = offsets.numel() > 0;
  need_offsets = need_offsets && has_off;
  const auto none = at::empty({0}, f1.options());
  at::Tensor g1 = need_f1 ? at::empty_like(f1) : none;
  at::Tensor g2 = need_f2 ? at::zeros_like(f2) : none;
  at::Tensor gc = need_coords ? at::empty_like(coords) : none;
  at::Tensor go = need_offsets ? at::empty_like(offsets) : none;
  const bool need_points = need_coords || need_offsets;
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "corr_features_backward", [&] {
    using T = scalar_t;
    const T* ap = f1.data_ptr<T>();
    const T* bp = f2.data_ptr<T>();
    const T* cp = coords.data_ptr<T>();
    const T* op = has_off ? offsets.data_ptr<T>() : nullptr;
    const T* gp = grad.data_ptr<T>();
    T* g1p = need_f1 ? g1.data_ptr<T>() : nullptr;
    T* g2p = need_f2 ? g2.data_ptr<T>() : nullptr;
    T* gcp = need_coords ? gc.data_ptr<T>() : nullptr;
    T* gop = need_offsets ? go.data_ptr<T>() : nullptr;
    const T scale = T(a.scale);
    if (g1p || need_points) {
      at::parallel_for(0, a.S, 8, [&](int64_t s0, int64_t s1) {
        CellTable<T> tab(a.r);
        for (int64_t s = s0; s < s1; ++s) {
          const T* fs = ap + s * C;
          const T* ft = bp + (s / fa.hw) * HW * C;
          if (need_points) {
            tab.reset(cp[2 * s] / scale, cp[2 * s + 1] / scale, int(a.r), int(a.W));
            T sx = T(0), sy = T(0);
            for_window<T>(a, cp, op, s,
                          [&](int64_t kk, int64_t i, int64_t j, const lgu::Corners<T>& c) {
              T dx = T(0), dy = T(0);
              for (int q = 0; q < 4; ++q) {  // wx != 0 exactly for the corners inside
                if (c.wx[q] == T(0)) continue;
                const T d = tab.dot_at(c, q, fs, ft, C);
                dx += d * c.wx[q];
                dy += d * c.wy[q];
              }
              const T g = gp[s * KK + kk];
              dx = g * dx;
              dy = g * dy;
              sx += dx;
              sy += dy;
              if (gop) {
                lgu::offset_grad<T>(dx, dy, int(i), int(j), int(a.r), gop + (s * KK + kk) * 2);
              }
            });
            if (gcp) {
              gcp[2 * s] = sx / scale;
              gcp[2 * s + 1] = sy / scale;
            }
          }
          if (g1p) {
            T* out = g1p + s * C;
            std::fill(out, out + C, T(0));
            const auto add = [&](int idx, T v) { axpy(v, ft + int64_t(idx) * C, out, C); };
            window_coefs<T>(a, cp, op, gp, s, tab, add);
            tab.for_each_coef(add);
          }
        }
      });
    }
    if (g2p) {
      // channel blocks only as far as needed to give every thread two tasks
      const int64_t want = (2 * at::get_num_threads() + N - 1) / N;
      const int64_t nb = std::max<int64_t>(1, std::min<int64_t>(want, C / 16));
      const int64_t CB = (C + nb - 1) / nb;
      at::parallel_for(0, N * nb, 1, [&](int64_t t0, int64_t t1) {
        CellTable<T> tab(a.r);
        for (int64_t t = t0; t < t1; ++t) {
          const int64_t n = t / nb, c0 = (t % nb) * CB, nc = std::min(CB, C - c0);
          if (nc <= 0) continue;
          T* gt = g2p + n * HW * C + c0;
          for (int64_t s = n * fa.hw; s < (n + 1) * fa.hw; ++s) {
            const T* fs = ap + s * C + c0;
            const auto add = [&](int idx, T v) { axpy(v, fs, gt + int64_t(idx) * C, nc); };
            window_coefs<T>(a, cp, op, gp, s, tab, add);
            tab.for_each_coef(add);
          }
        }
      });
    }
  });
  return {g1, g2, gc, go};
}

namespace {

struct MaskArgs {
  int64_t S, H, W;
};

MaskArgs mask_args(const at::Tensor& volume, const at::Tensor& mean, const at::Tensor& cov,
                   int64_t radius) {
  check_cpu(volume, "volume");
  check_cpu(mean, "mean");
  check_cpu(cov, "cov");
  TORCH_CHECK(volume.dim() == 5, "volume must be (N, h, w, H, W)");
  const int64_t S = volume.size(0) * volume.size(1) * volume.size(2);
  TORCH_CHECK(mean.numel() == 2 * S && cov.numel() == 2 * S, "mean and cov must be (N, h, w, 2)");
  check_float(mean, volume, "mean");
  check_float(cov, volume, "cov");
  TORCH_CHECK(radius >= 0 && radius < (1 << 20), "bad radius");
  return MaskArgs{S, volume.size(3), volume.size(4)};
}

}  // namespace

// LGU's Gaussian mask: volume (N, h, w, H, W), mean and cov (N, h, w, 2) -> the masked volume.
// Only the (2r+1)^2 window of each slice differs from a copy.  Twin of
// correlation.gaussian_mask.
at::Tensor gaussian_mask_forward(const at::Tensor& volume, const at::Tensor& mean,
                                 const at::Tensor& cov, int64_t radius, double strength,
                                 double two_pi) {
  const MaskArgs m = mask_args(volume, mean, cov, radius);
  at::Tensor out = volume.clone();
  AT_DISPATCH_FLOATING_TYPES(volume.scalar_type(), "gaussian_mask_forward", [&] {
    using T = scalar_t;
    const T* mp = mean.data_ptr<T>();
    const T* vp = cov.data_ptr<T>();
    T* o = out.data_ptr<T>();
    const int r = int(radius);
    at::parallel_for(0, m.S, 16, [&](int64_t s0, int64_t s1) {
      std::vector<T> gx(2 * r + 1);
      for (int64_t s = s0; s < s1; ++s) {
        const T mx = mp[2 * s], my = mp[2 * s + 1], vx = vp[2 * s], vy = vp[2 * s + 1];
        T* slice = o + s * m.H * m.W;
        bool bad;
        const T amp = lgu::gauss_amp<T>(mx, my, vx, vy, T(strength), T(two_pi), bad);
        if (bad) {
          std::fill(slice, slice + m.H * m.W, std::numeric_limits<T>::quiet_NaN());
          continue;
        }
        int x0, x1, y0, y1;
        lgu::gauss_span<T>(mx, r, int(m.W), x0, x1);
        lgu::gauss_span<T>(my, r, int(m.H), y0, y1);
        for (int x = x0; x <= x1; ++x) gx[x - x0] = lgu::gauss_factor<T>(x, mx, vx);
        for (int y = y0; y <= y1; ++y) {
          const T ay = amp * lgu::gauss_factor<T>(y, my, vy);
          T* row = slice + int64_t(y) * m.W;
          for (int x = x0; x <= x1; ++x) row[x] = row[x] + row[x] * (ay * gx[x - x0]);
        }
      }
    });
  });
  return out;
}

// Backward of gaussian_mask_forward: grad (N, h, w, H, W) -> (grad_volume, grad_mean,
// grad_cov), each only when asked (else empty).  The window's floor(mean) gets no gradient,
// as in the reference.
std::vector<at::Tensor> gaussian_mask_backward(const at::Tensor& volume, const at::Tensor& mean,
                                               const at::Tensor& cov, const at::Tensor& grad,
                                               int64_t radius, double strength, double two_pi,
                                               bool need_volume, bool need_params) {
  const MaskArgs m = mask_args(volume, mean, cov, radius);
  check_cpu(grad, "grad");
  check_float(grad, volume, "grad");
  TORCH_CHECK(grad.sizes() == volume.sizes(), "grad must have the volume's shape");
  const auto none = at::empty({0}, volume.options());
  at::Tensor gv = need_volume ? grad.clone() : none;
  at::Tensor gm = need_params ? at::empty_like(mean) : none;
  at::Tensor gc = need_params ? at::empty_like(cov) : none;
  AT_DISPATCH_FLOATING_TYPES(volume.scalar_type(), "gaussian_mask_backward", [&] {
    using T = scalar_t;
    const T* volp = volume.data_ptr<T>();
    const T* gp = grad.data_ptr<T>();
    const T* mp = mean.data_ptr<T>();
    const T* vp = cov.data_ptr<T>();
    T* gvp = need_volume ? gv.data_ptr<T>() : nullptr;
    T* gmp = need_params ? gm.data_ptr<T>() : nullptr;
    T* gcp = need_params ? gc.data_ptr<T>() : nullptr;
    const int r = int(radius);
    const int64_t HW = m.H * m.W;
    at::parallel_for(0, m.S, 16, [&](int64_t s0, int64_t s1) {
      for (int64_t s = s0; s < s1; ++s) {
        lgu::gauss_backward<T>(volp + s * HW, gp + s * HW, gvp ? gvp + s * HW : nullptr,
                               mp[2 * s], mp[2 * s + 1], vp[2 * s], vp[2 * s + 1], r,
                               int(m.H), int(m.W), T(strength), T(two_pi),
                               gmp ? gmp + 2 * s : nullptr, gcp ? gcp + 2 * s : nullptr);
      }
    });
  });
  return {gv, gm, gc};
}
}  // namespace lgu_cpu
