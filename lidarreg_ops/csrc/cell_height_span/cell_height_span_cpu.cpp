// C++ (OpenMP) kernel of lidarreg::cell_height_span.
//
// The vertical span (highest minus lowest z) of the points of every cell of a G x G grid over
// [-extent, extent)^2 in x and y: one pass over the points of each cloud, keeping the highest
// and lowest z of every cell side by side. The cell of a point is floor((x + extent) / cell)
// in float32, exactly as the reference computes it (no FP contraction), and a maximum or a
// minimum rounds nothing, so both give the same spans bit for bit. The points of each cloud are
// split among the threads, each keeping its own highest and lowest z per cell, then merged.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace lidarreg {
namespace {

at::Tensor cell_height_span_cpu(const at::Tensor& xyz, const at::Tensor& mask, double cell, double extent,
                                int64_t grid) {
  TORCH_CHECK(xyz.dim() == 3 && xyz.size(2) == 3 && xyz.scalar_type() == at::kFloat && xyz.device().is_cpu(),
              "cell_height_span: xyz must be a float32 CPU tensor (B, N, 3)");
  TORCH_CHECK(mask.dim() == 2 && mask.size(0) == xyz.size(0) && mask.size(1) == xyz.size(1) &&
                  mask.scalar_type() == at::kBool && mask.device().is_cpu(),
              "cell_height_span: mask must be a bool CPU tensor (B, N) matching xyz");
  TORCH_CHECK(grid > 0, "cell_height_span: the grid must have at least one cell");
  const int64_t B = xyz.size(0), N = xyz.size(1), G = grid;
  auto p = xyz.contiguous();
  auto m = mask.contiguous();
  auto out = at::empty({B, G, G}, xyz.options());
  const float* P = p.data_ptr<float>();
  const bool* M = m.data_ptr<bool>();
  float* O = out.data_ptr<float>();
  const float e = static_cast<float>(extent), c = static_cast<float>(cell), g = static_cast<float>(G);
  const float inf = std::numeric_limits<float>::infinity();
  // every cloud's points in T slices, one per thread, each with its own highest / lowest z per
  // cell; the slices are merged (a maximum and a minimum do not depend on the order)
  const int64_t T = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (N + 16383) / 16384));
  std::vector<float> hi(B * T * G * G, -inf), lo(B * T * G * G, inf);
  at::parallel_for(0, B * T, 1, [&](int64_t begin, int64_t end) {
    for (int64_t bt = begin; bt < end; ++bt) {
      const int64_t b = bt / T, t = bt % T;
      const int64_t n0 = N * t / T, n1 = N * (t + 1) / T;
      float* h = hi.data() + bt * G * G;
      float* l = lo.data() + bt * G * G;
      const float* pb = P + b * N * 3;
      const bool* mb = M + b * N;
      for (int64_t n = n0; n < n1; ++n) {
        if (!mb[n]) continue;
        const float z = pb[n * 3 + 2];
        if (!std::isfinite(z)) continue;
        const float u = (pb[n * 3] + e) / c, v = (pb[n * 3 + 1] + e) / c;
        if (!(u >= 0.0f && u < g && v >= 0.0f && v < g)) continue;  // NaN fails too
        const int64_t k = static_cast<int64_t>(std::floor(u)) * G + static_cast<int64_t>(std::floor(v));
        h[k] = std::max(h[k], z);  // (branch-free: the new z is above or below at random)
        l[k] = std::min(l[k], z);
      }
    }
  });
  at::parallel_for(0, B * G * G, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t q = begin; q < end; ++q) {
      const int64_t b = q / (G * G), k = q % (G * G);
      float top = -inf, bottom = inf;
      for (int64_t t = 0; t < T; ++t) {
        top = std::max(top, hi[(b * T + t) * G * G + k]);
        bottom = std::min(bottom, lo[(b * T + t) * G * G + k]);
      }
      O[q] = top - bottom;
    }
  });
  return out;
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) { m.impl("cell_height_span", &lidarreg::cell_height_span_cpu); }
