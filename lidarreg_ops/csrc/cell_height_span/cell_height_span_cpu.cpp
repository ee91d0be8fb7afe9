// C++ (OpenMP) kernel of lidarreg::cell_height_span.
//
// The vertical span (highest minus lowest z) of the points of every cell of a G x G grid over
// [-extent, extent)^2 in x and y: one pass over the points of each cloud, keeping the highest
// and lowest z of every cell side by side. The cell of a point is floor((x + extent) / cell)
// in float32, exactly as the reference computes it (no FP contraction), and a maximum or a
// minimum rounds nothing, so both give the same spans bit for bit. Clouds run in parallel.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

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
  at::parallel_for(0, B, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> hi(G * G), lo(G * G);
    for (int64_t b = begin; b < end; ++b) {
      std::fill(hi.begin(), hi.end(), -inf);
      std::fill(lo.begin(), lo.end(), inf);
      const float* pb = P + b * N * 3;
      const bool* mb = M + b * N;
      for (int64_t n = 0; n < N; ++n) {
        if (!mb[n]) continue;
        const float z = pb[n * 3 + 2];
        if (!std::isfinite(z)) continue;
        const float u = (pb[n * 3] + e) / c, v = (pb[n * 3 + 1] + e) / c;
        if (!(u >= 0.0f && u < g && v >= 0.0f && v < g)) continue;  // NaN fails too
        const int64_t k = static_cast<int64_t>(std::floor(u)) * G + static_cast<int64_t>(std::floor(v));
        if (z > hi[k]) hi[k] = z;
        if (z < lo[k]) lo[k] = z;
      }
      float* ob = O + b * G * G;
      for (int64_t k = 0; k < G * G; ++k) ob[k] = hi[k] - lo[k];
    }
  });
  return out;
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) { m.impl("cell_height_span", &lidarreg::cell_height_span_cpu); }
