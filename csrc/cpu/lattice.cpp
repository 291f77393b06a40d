// Bilinear interpolation of a coarse lattice at the pixels of a box: the dense warp field of the
// feature tracks (lgu_recon/recon/tracks.py), built from the depth prior's lattice.  Twin of
// lgu_recon/ops/lattice.py's interpolate (grid_sample, border padding): the same bilinear
// interpolation, separable here (columns on the lattice's rows first, then rows): 0.15-0.22 ms
// against the reference's 6.0-7.8 ms for a 1226x370 box on one thread.
//
// Serial on purpose: the tracks call it from their own worker threads (without the GIL, see
// ops.cpp), where a parallel region per call would oversubscribe the cores.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "common.h"

namespace lgu_cpu {

namespace {

// Each lattice coordinate clamped to [0, n - 1] -> its cell's first point and the weight of the
// next one (the last cell takes the coordinate n - 1, weight 1).
void cells(const float* c, int64_t count, int64_t n, std::vector<int64_t>& first,
           std::vector<float>& weight) {
  first.resize(count);
  weight.resize(count);
  for (int64_t k = 0; k < count; ++k) {
    const float x = std::min(std::max(c[k], 0.0f), float(n - 1));
    const int64_t i = std::min(int64_t(std::floor(x)), n - 2);
    first[k] = i;
    weight[k] = x - float(i);
  }
}

}  // namespace

at::Tensor lattice_interp(const at::Tensor& lattice, const at::Tensor& cols,
                          const at::Tensor& rows) {
  check_cpu(lattice, "lattice");
  check_cpu(cols, "cols");
  check_cpu(rows, "rows");
  TORCH_CHECK(lattice.scalar_type() == at::kFloat, "lattice must be float32");
  check_float(cols, lattice, "cols");
  check_float(rows, lattice, "rows");
  TORCH_CHECK(lattice.dim() == 3 && lattice.size(1) >= 2 && lattice.size(2) >= 2,
              "lattice must be (C, h, w) with h, w >= 2");
  TORCH_CHECK(cols.dim() == 1 && rows.dim() == 1, "cols and rows must be 1-D");
  const int64_t C = lattice.size(0), h = lattice.size(1), w = lattice.size(2);
  const int64_t Wb = cols.size(0), Hb = rows.size(0);
  auto out = at::empty({C, Hb, Wb}, lattice.options());
  std::vector<int64_t> j0, i0;
  std::vector<float> fx, fy;
  cells(cols.data_ptr<float>(), Wb, w, j0, fx);
  cells(rows.data_ptr<float>(), Hb, h, i0, fy);
  // columns first, on the lattice's rows (small), then rows, which streams over the box
  std::vector<float> across(h * Wb);
  const float* L = lattice.data_ptr<float>();
  float* o = out.data_ptr<float>();
  for (int64_t c = 0; c < C; ++c) {
    const float* Lc = L + c * h * w;
    for (int64_t i = 0; i < h; ++i) {
      const float* li = Lc + i * w;
      float* ai = across.data() + i * Wb;
      for (int64_t x = 0; x < Wb; ++x) {
        const float left = li[j0[x]];
        ai[x] = left + fx[x] * (li[j0[x] + 1] - left);
      }
    }
    for (int64_t y = 0; y < Hb; ++y) {
      const float* a = across.data() + i0[y] * Wb;
      const float* b = a + Wb;
      const float g = fy[y];
      float* oy = o + (c * Hb + y) * Wb;
      for (int64_t x = 0; x < Wb; ++x) oy[x] = a[x] + g * (b[x] - a[x]);
    }
  }
  return out;
}

}  // namespace lgu_cpu
