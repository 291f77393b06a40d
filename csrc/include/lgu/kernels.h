// Per-pixel maths shared by the C++ (CPU) and CUDA twins of the reference ops.
//
// Plain C++ (no torch, no CUDA headers): nvcc compiles it in well under a second, and the
// CPU and GPU builds run the same expressions.  Every function mirrors, operation for
// operation, the torch reference named in its comment (lgu_recon/...), so that the compiled
// ops compute the same function in the same precision (float32 or float64).
//
// Conventions (as in the reference):
//   * a rigid transform of an edge i -> j is 12 numbers: R row-major (9), then t (3);
//   * intrinsics are [fx, fy, cx, cy] of the grid the depth lives on;
//   * a pixel (u, v) with inverse depth d is the ray [(u - cx)/fx, (v - cy)/fy, 1] scaled by d.
#pragma once

#include <math.h>
#include <stdint.h>

#if defined(__CUDACC__)
#define LGU_HD __host__ __device__ __forceinline__
#else
#define LGU_HD inline
#endif

namespace lgu {

LGU_HD float lgu_floor(float x) { return floorf(x); }
LGU_HD double lgu_floor(double x) { return floor(x); }
LGU_HD float lgu_sqrt(float x) { return sqrtf(x); }
LGU_HD double lgu_sqrt(double x) { return sqrt(x); }
LGU_HD float lgu_abs(float x) { return fabsf(x); }
LGU_HD double lgu_abs(double x) { return fabs(x); }
LGU_HD float lgu_exp(float x) { return expf(x); }
LGU_HD double lgu_exp(double x) { return exp(x); }
// round half to even (torch.round); the default rounding mode
LGU_HD float lgu_rint(float x) { return rintf(x); }
LGU_HD double lgu_rint(double x) { return rint(x); }

// x - x is 0 exactly for finite x, NaN for inf and NaN
template <typename T>
LGU_HD bool is_finite(T x) { return x - x == T(0); }

template <typename T>
struct Intr {
  T fx, fy, cx, cy;
};

template <typename T>
LGU_HD Intr<T> load_intr(const T* k) { return Intr<T>{k[0], k[1], k[2], k[3]}; }

constexpr double kMinDepth = 0.2;  // projective.MIN_DEPTH
constexpr double kWeightScale = 1e-3;  // ba.WEIGHT_SCALE

// ---------------------------------------------------------------------------------------------
// frame distance: lgu_recon.geometry.projective.induced_flow, one pixel.
// Returns beta |full flow| + (1 - beta) |translation-only flow| and sets `valid`.
template <typename T>
LGU_HD T flow_pixel(const T* G, Intr<T> k, int u, int v, T d, T beta, T omb, T& valid) {
  const T x = (T(u) - k.cx) / k.fx;
  const T y = (T(v) - k.cy) / k.fy;
  // full transform (projective._reproject_planar)
  const T X = G[0] * x + G[1] * y + G[2] + G[9] * d;
  const T Y = G[3] * x + G[4] * y + G[5] + G[10] * d;
  const T Z = G[6] * x + G[7] * y + G[8] + G[11] * d;
  const T a = Z < T(0.1) ? T(1) : T(1) / Z;
  const T pu = k.cx + k.fx * (X * a);
  const T pv = k.cy + k.fy * (Y * a);
  // translation only: Xt = [x, y, 1] + t d, projected by projective.proj
  const T Xt = x + G[9] * d;
  const T Yt = y + G[10] * d;
  const T Zt = T(1) + G[11] * d;
  const T Zc = Zt < T(0.1) ? T(1) : Zt;
  const T qu = k.fx * Xt / Zc + k.cx;
  const T qv = k.fy * Yt / Zc + k.cy;
  valid = (Z > T(kMinDepth) && Zt > T(kMinDepth)) ? T(1) : T(0);
  const T du = pu - T(u), dv = pv - T(v);
  const T eu = qu - T(u), ev = qv - T(v);
  return beta * lgu_sqrt(du * du + dv * dv) + omb * lgu_sqrt(eu * eu + ev * ev);
}

// the per-edge result of induced_flow from the pixel sums
template <typename T>
LGU_HD T flow_finish(double sum, int64_t n_valid, int64_t hw) {
  const T nv = T(n_valid);
  const T dist = T(sum) / (nv < T(1) ? T(1) : nv);
  return nv > T(0.75 * double(hw)) ? dist : T(1000);
}

// ---------------------------------------------------------------------------------------------
// depth filter: lgu_recon.ops.depth_filter.reproject + agreement, one source pixel and one edge.
// G is G_ij cast to the depth dtype; dj points at the (H, W) inverse depth of frame j.
template <typename T>
LGU_HD bool depth_agree(const T* G, Intr<T> k, int u, int v, T di, const T* dj, int H, int W,
                        T thresh) {
  if (!(di > T(0))) return false;  // valid_i
  const T x = (T(u) - k.cx) / k.fx;
  const T y = (T(v) - k.cy) / k.fy;
  const T X = G[0] * x + G[1] * y + G[2] + G[9] * di;
  const T Y = G[3] * x + G[4] * y + G[5] + G[10] * di;
  const T Z = G[6] * x + G[7] * y + G[8] + G[11] * di;
  const T Zs = lgu_abs(Z) < T(1e-9) ? T(1e-9) : Z;
  const T pu = k.fx * X / Zs + k.cx;
  const T pv = k.fy * Y / Zs + k.cy;
  const T depth = Z / (di < T(1e-12) ? T(1e-12) : di);
  const T ur = lgu_rint(pu), vr = lgu_rint(pv);
  if (!(ur >= T(0) && ur <= T(W - 1) && vr >= T(0) && vr <= T(H - 1) && depth > T(0)))
    return false;
  const T d = dj[int(vr) * W + int(ur)];
  if (!(d > T(0))) return false;
  const T z = T(1) / (d < T(1e-12) ? T(1e-12) : d);
  return lgu_abs(z - depth) <= thresh * depth;
}

// ---------------------------------------------------------------------------------------------
// correlation-volume window lookup: lgu_recon.ops.correlation._corners / sample_volume.
constexpr double kFar = 1e6;  // correlation._FAR

// nan_to_num(nan=-FAR, posinf=FAR, neginf=-FAR).clamp(-FAR, FAR)
template <typename T>
LGU_HD T far_clamp(T p) {
  if (p != p) return T(-kFar);
  if (p > T(kFar)) return T(kFar);
  if (p < T(-kFar)) return T(-kFar);
  return p;
}

// The 4 bilinear corners (order 00, 10, 01, 11) of point (px, py) on an H x W map: flat index
// (clamped into range, as the reference gathers), weight (0 where skipped) and the weight's
// derivatives in x and y (0 where skipped).  top_left: border="top_left", else "corner".
template <typename T>
struct Corners {
  int x0, y0;  // the top-left corner's (unclamped) grid position; corner q is at
               // (x0 + (q & 1), y0 + (q >> 1))
  int idx[4];
  T w[4];
  T wx[4];
  T wy[4];
};

template <typename T>
LGU_HD void bilinear_corners(T px, T py, int H, int W, bool top_left, Corners<T>& c) {
  px = far_clamp(px);
  py = far_clamp(py);
  const T x0f = lgu_floor(px), y0f = lgu_floor(py);
  const T fx = px - x0f, fy = py - y0f;
  const int x0 = int(x0f), y0 = int(y0f);
  c.x0 = x0;
  c.y0 = y0;
  const bool tl = x0 >= 0 && x0 < W && y0 >= 0 && y0 < H;
  const T gx = T(1) - fx, gy = T(1) - fy;
  const T w[4] = {gx * gy, fx * gy, gx * fy, fx * fy};
  const T wx[4] = {-gy, gy, -fy, fy};
  const T wy[4] = {-gx, -fx, gx, fx};
#if defined(__CUDACC__)
#pragma unroll
#endif
  for (int q = 0; q < 4; ++q) {
    const int xi = x0 + (q & 1), yi = y0 + (q >> 1);
    bool ok = xi >= 0 && xi < W && yi >= 0 && yi < H;
    if (top_left) ok = ok && tl;
    const int xc = xi < 0 ? 0 : (xi > W - 1 ? W - 1 : xi);
    const int yc = yi < 0 ? 0 : (yi > H - 1 ? H - 1 : yi);
    c.idx[q] = yc * W + xc;
    c.w[q] = ok ? w[q] : T(0);
    c.wx[q] = ok ? wx[q] : T(0);
    c.wy[q] = ok ? wy[q] : T(0);
  }
}

// Backward of one bilinear sample with upstream gradient g: adds g * w into gslice (when given)
// and, with need_point, sets (dx, dy) to g times the sample's derivative in x and y.
template <typename T>
LGU_HD void bilinear_backward(const T* slice, T* gslice, const Corners<T>& c, T g,
                              bool need_point, T& dx, T& dy) {
  if (gslice) {
    for (int q = 0; q < 4; ++q) {
      if (c.w[q] != T(0)) gslice[c.idx[q]] += g * c.w[q];
    }
  }
  dx = T(0);
  dy = T(0);
  if (need_point) {
    for (int q = 0; q < 4; ++q) {
      const T val = slice[c.idx[q]];
      dx += val * c.wx[q];
      dy += val * c.wy[q];
    }
    dx = g * dx;
    dy = g * dy;
  }
}

// Sample point k = i * R + j of the window of radius r around coords / scale
// (correlation.sample_points): (c / scale + (i - r), ...) + offset * keep, keep = 0 at the centre.
// off: the (dx, dy) of this window point, or null.
template <typename T>
LGU_HD void window_point(T cx, T cy, T scale, int i, int j, int r, const T* off, T& px, T& py) {
  px = cx / scale + T(i - r);
  py = cy / scale + T(j - r);
  if (off != nullptr) {
    const T keep = (i == r && j == r) ? T(0) : T(1);
    px = px + off[0] * keep;
    py = py + off[1] * keep;
  }
}

// The corners of window point kk = i (2r+1) + j of source pixel s: coords (S, 2), offsets
// (S, (2r+1)^2, 2) or null, on an H x W grid of the level with scale 2^level
template <typename T>
LGU_HD void window_corners(const T* coords, const T* offsets, int64_t s, int kk, int r, T scale,
                           int H, int W, bool top_left, Corners<T>& c) {
  const int R = 2 * r + 1;
  T px, py;
  window_point<T>(coords[2 * s], coords[2 * s + 1], scale, kk / R, kk % R, r,
                  offsets ? offsets + 2 * (s * R * R + kk) : nullptr, px, py);
  bilinear_corners<T>(px, py, H, W, top_left, c);
}

// out = ((v00 w00 + v10 w10) + v01 w01) + v11 w11, the reference's order
template <typename T>
LGU_HD T bilinear_sum(const T* slice, const Corners<T>& c) {
  T out = slice[c.idx[0]] * c.w[0];
  out = out + slice[c.idx[1]] * c.w[1];
  out = out + slice[c.idx[2]] * c.w[2];
  out = out + slice[c.idx[3]] * c.w[3];
  return out;
}

// ---------------------------------------------------------------------------------------------
// LGU Gaussian mask: lgu_recon.ops.correlation.gaussian_mask, one source pixel.
// mask(y, x) = (amp * gy(y)) * gx(x) inside the window |x - floor(mx)| <= r, |y - floor(my)| <= r,
// 0 outside; out = v + v * mask.

// The window's span [lo, hi] of one axis on a grid of n cells (lo > hi: empty).
template <typename T>
LGU_HD void gauss_span(T m, int r, int n, int& lo, int& hi) {
  const T f = lgu_floor(far_clamp(m));
  if (!(f >= T(-r) && f <= T(n - 1 + r))) {
    lo = 1;
    hi = 0;
    return;
  }
  const int fi = int(f);
  lo = fi - r < 0 ? 0 : fi - r;
  hi = fi + r > n - 1 ? n - 1 : fi + r;
}

// exp(-0.5 (x - m)^2 / var), the reference's order of operations
template <typename T>
LGU_HD T gauss_factor(int x, T m, T var) {
  const T d = T(x) - m;
  return lgu_exp((T(-0.5) * (d * d)) / var);
}

// strength / (two_pi sqrt(vx vy)); the whole slice of the reference is NaN when it (or a
// mean) is not finite, since its 0 outside the window is then NaN * 0
template <typename T>
LGU_HD T gauss_amp(T mx, T my, T vx, T vy, T strength, T two_pi, bool& bad) {
  const T amp = strength / (two_pi * lgu_sqrt(vx * vy));
  bad = !is_finite(amp) || mx != mx || my != my;
  return amp;
}

// Backward of the mask for one source pixel: vol, grad (H, W) -> gvol (H, W) (when given; it
// holds a copy of grad, the window is scaled in place) and the gradients of the mean (mx, my)
// and variances (vx, vy) into gm[2], gc[2] (when given).  floor(mean) gets no gradient, as in
// the reference.
template <typename T>
LGU_HD void gauss_backward(const T* vol, const T* grad, T* gvol, T mx, T my, T vx, T vy, int r,
                           int H, int W, T strength, T two_pi, T* gm, T* gc) {
  bool bad;
  const T amp = gauss_amp<T>(mx, my, vx, vy, strength, two_pi, bad);
  if (bad) {
    if (gvol) {
      for (int64_t p = 0; p < int64_t(H) * W; ++p) gvol[p] = T(NAN);
    }
    if (gm) gm[0] = gm[1] = gc[0] = gc[1] = T(NAN);
    return;
  }
  int x0, x1, y0, y1;
  gauss_span<T>(mx, r, W, x0, x1);
  gauss_span<T>(my, r, H, y0, y1);
  // sums of t = grad * volume * mask, times 1, dx, dx^2, dy, dy^2
  double t0 = 0, tx1 = 0, tx2 = 0, ty1 = 0, ty2 = 0;
  for (int y = y0; y <= y1; ++y) {
    const T ay = amp * gauss_factor<T>(y, my, vy);
    const int64_t row = int64_t(y) * W;
    const double dy = double(T(y) - my);
    double ry0 = 0, ry1 = 0, ry2 = 0;
    for (int x = x0; x <= x1; ++x) {
      const T mk = ay * gauss_factor<T>(x, mx, vx);
      const T g = grad[row + x];
      if (gvol) gvol[row + x] = g + g * mk;
      const double t = double(g) * double(vol[row + x]) * double(mk);
      const double dx = double(T(x) - mx);
      ry0 += t;
      ry1 += t * dx;
      ry2 += t * dx * dx;
    }
    t0 += ry0;
    tx1 += ry1;
    tx2 += ry2;
    ty1 += ry0 * dy;
    ty2 += ry0 * dy * dy;
  }
  if (gm) {
    const double ivx = 1.0 / double(vx), ivy = 1.0 / double(vy);
    gm[0] = T(tx1 * ivx);
    gm[1] = T(ty1 * ivy);
    gc[0] = T(0.5 * tx2 * ivx * ivx - 0.5 * t0 * ivx);
    gc[1] = T(0.5 * ty2 * ivy * ivy - 0.5 * t0 * ivy);
  }
}

// Gradient of window point (i, j) of radius r moved by an offset: (dx, dy), except the centre,
// whose offset is not used -> go[2]
template <typename T>
LGU_HD void offset_grad(T dx, T dy, int i, int j, int r, T* go) {
  const T keep = (i == r && j == r) ? T(0) : T(1);
  go[0] = dx * keep;
  go[1] = dy * keep;
}

// ---------------------------------------------------------------------------------------------
// dense BA linearisation: lgu_recon.ops.ba._linearize, one pixel of one edge.
// J_j rows for u (Ju) and v (Jv), dcoords/ddisp (jz0, jz1), residual target - coords (r0, r1)
// and the weights W = 1e-3 * weight * valid (w0, w1) after the non-finite and Huber rules.
template <typename T>
struct BAPixel {
  T Ju[6], Jv[6];
  T jz0, jz1, r0, r1, w0, w1;
};

// The pixel's point in frame j, G [x, y, 1, d] (homogeneous, W = d), and its perspective
// factors with 1 / Z taken as 1 where Z < 0.1 (lgu_recon.geometry.projective.reproject_planar):
// shared by the rows of ba_pixel_ray and ba_focal_ray.
template <typename T>
struct RayPoint {
  T X, Y, Z, fxa, fya, Xa, Ya;  // fxa = fx / Z, Xa = X / Z
};

template <typename T>
LGU_HD RayPoint<T> ray_point(const T* G, Intr<T> k, T x, T y, T d) {
  const T X = G[0] * x + G[1] * y + G[2] + G[9] * d;
  const T Y = G[3] * x + G[4] * y + G[5] + G[10] * d;
  const T Z = G[6] * x + G[7] * y + G[8] + G[11] * d;
  const T a = Z < T(0.1) ? T(1) : T(1) / Z;
  return {X, Y, Z, k.fx * a, k.fy * a, X * a, Y * a};
}

// huber < 0: off.  (x, y) is the pixel's ray, (u - cx) / fx and (v - cy) / fy.
template <typename T>
LGU_HD void ba_pixel_ray(const T* G, Intr<T> k, T x, T y, T d, T tu, T tv, T wu, T wv,
                         double huber, BAPixel<T>& o) {
  const RayPoint<T> q = ray_point<T>(G, k, x, y, d);
  const T X = q.X, Y = q.Y, Z = q.Z, fxa = q.fxa, fya = q.fya, Xa = q.Xa, Ya = q.Ya;
  const T pu = k.cx + k.fx * Xa, pv = k.cy + k.fy * Ya;
  const T valid = Z > T(kMinDepth) ? T(kWeightScale) : T(0);
  T r0 = tu - pu, r1 = tv - pv;
  T w0 = wu * valid, w1 = wv * valid;
  // branch-free (selects only), so that the CPU loop over pixels vectorises
  const bool good = is_finite(r0) & is_finite(r1) & is_finite(w0) & is_finite(w1);
  r0 = good ? r0 : T(0);
  r1 = good ? r1 : T(0);
  w0 = good ? w0 : T(0);
  w1 = good ? w1 : T(0);
  // Huber: n > huber ? huber / max(n, 1e-12) : 1 (= huber / max(n, huber) for huber > 1e-12);
  // off (huber < 0) is huber = inf.  Lane-wise selects only, so that the loop vectorises.
  const T n = lgu_sqrt(r0 * r0 + r1 * r1);
  const T hb = huber < 0.0 ? T(INFINITY) : T(huber);
  const T f = n > hb ? hb / (n < T(1e-12) ? T(1e-12) : n) : T(1);
  w0 = w0 * f;
  w1 = w1 * f;
  const T fxXa = fxa * Xa, fyYa = fya * Ya;
  const T fxd = fxa * d, fyd = fya * d;
  o.Ju[0] = fxd;
  o.Ju[1] = T(0);
  o.Ju[2] = -(fxd * Xa);
  o.Ju[3] = -(fxXa * Y);
  o.Ju[4] = fxa * Z + fxXa * X;
  o.Ju[5] = -(fxa * Y);
  o.Jv[0] = T(0);
  o.Jv[1] = fyd;
  o.Jv[2] = -(fyd * Ya);
  o.Jv[3] = -(fya * Z + fyYa * Y);
  o.Jv[4] = fyYa * X;
  o.Jv[5] = fya * X;
  o.jz0 = fxa * G[9] - fxXa * G[11];
  o.jz1 = fya * G[10] - fyYa * G[11];
  o.r0 = r0;
  o.r1 = r1;
  o.w0 = w0;
  o.w1 = w1;
}

template <typename T>
LGU_HD void ba_pixel(const T* G, Intr<T> k, int u, int v, T d, T tu, T tv, T wu, T wv,
                     double huber, BAPixel<T>& o) {
  ba_pixel_ray<T>(G, k, (T(u) - k.cx) / k.fx, (T(v) - k.cy) / k.fy, d, tu, tv, wu, wv, huber, o);
}

// d uv / d log f of one pixel, the rows J_f of lgu_recon.ops.ba._linearize with NK free
// log-focals: lgu_recon.geometry.projective.focal_jacobians_planar (NK = 1: fx and fy scaled
// together, NK = 2: log fx, log fy).  The focal enters through the source ray [x, y, 1]
// (d ray / d log fx = -[x, 0, 0], so the point moves by -R[:, 0] x) and through the projection
// fx X/Z + cx (d / d log fx = fx X/Z).  Unweighted; the point from ray_point, as for
// ba_pixel_ray.  Row f (u and v) goes to fu[f * fs], fv[f * fs]: straight into planar rows, so
// that a loop over pixels vectorises (a local array per pixel kept the CPU loop scalar).
template <typename T, int NK>
LGU_HD void ba_focal_ray(const T* G, Intr<T> k, T x, T y, T d, T* fu, T* fv, int64_t fs) {
  const RayPoint<T> q = ray_point<T>(G, k, x, y, d);
  const T X = q.X, Y = q.Y, fxa = q.fxa, fya = q.fya, Xa = q.Xa, Ya = q.Ya;
  // the point's derivative along each ray coordinate: R[:, 0] x and R[:, 1] y
  const T Dx0 = G[0] * x, Dx1 = G[3] * x, Dx2 = G[6] * x;
  const T Dy0 = G[1] * y, Dy1 = G[4] * y, Dy2 = G[7] * y;
  if (NK == 1) {
    const T D0 = Dx0 + Dy0, D1 = Dx1 + Dy1, D2 = Dx2 + Dy2;
    fu[0] = fxa * (X - D0 + Xa * D2);
    fv[0] = fya * (Y - D1 + Ya * D2);
  } else {
    fu[0] = fxa * (X - Dx0 + Xa * Dx2);
    fv[0] = fya * (Ya * Dx2 - Dx1);
    fu[fs] = fxa * (Xa * Dy2 - Dy0);
    fv[fs] = fya * (Y - Dy1 + Ya * Dy2);
  }
}

// index of (a, b), a <= b < 6, in the packed upper triangle (21 entries)
LGU_HD int tri(int a, int b) { return a * 6 - (a * (a - 1)) / 2 + (b - a); }

}  // namespace lgu
