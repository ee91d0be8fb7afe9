// C++ (OpenMP) kernel of lidarreg::rotate_cells.
//
//   out[b, y, floor(c x - s v + G/2) + ci, floor(s x + c v + G/2) + cj] = true
//
// for every set cell (i, j) of cells[b], with x = i + 1/2 - G/2 and v = j + 1/2 - G/2 its
// centre in cells, (c, s) = (cos[b, y], sin[b, y]) and (ci, cj) = centre[b] (0 without one);
// what falls outside the G x G map is dropped. The arithmetic is that of the reference, in
// float32 and in its order (the build disables floating-point contraction), so the maps are
// identical bit for bit. The set cells of each map are listed once; the (b, y) maps are then
// written in parallel.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <cmath>
#include <cstdint>
#include <vector>

namespace lidarreg {

at::Tensor rotate_cells_cpu(const at::Tensor& cells, const at::Tensor& cos, const at::Tensor& sin,
                            const c10::optional<at::Tensor>& centre) {
  TORCH_CHECK(cells.device().is_cpu() && cos.device().is_cpu() && sin.device().is_cpu(),
              "rotate_cells_cpu: all inputs must be CPU tensors");
  TORCH_CHECK(cells.dim() == 3 && cells.scalar_type() == at::kBool && cells.size(1) == cells.size(2),
              "rotate_cells_cpu: cells must be (B, G, G) bool");
  TORCH_CHECK(cos.dim() == 2 && cos.scalar_type() == at::kFloat && sin.sizes() == cos.sizes() &&
                  sin.scalar_type() == at::kFloat && cos.size(0) == cells.size(0),
              "rotate_cells_cpu: cos and sin must be (B, Y) float32");
  const int64_t B = cells.size(0), G = cells.size(1), Y = cos.size(1);
  const int64_t* cen_p = nullptr;
  at::Tensor cen_c;
  if (centre.has_value()) {
    TORCH_CHECK(centre->device().is_cpu() && centre->scalar_type() == at::kLong && centre->dim() == 2 &&
                    centre->size(0) == B && centre->size(1) == 2,
                "rotate_cells_cpu: centre must be (B, 2) int64");
    cen_c = centre->contiguous();
    cen_p = cen_c.data_ptr<int64_t>();
  }
  auto out = at::zeros({B, Y, G, G}, cells.options());
  if (B * Y * G == 0) return out;
  const auto cells_c = cells.contiguous();
  const auto cos_c = cos.contiguous();
  const auto sin_c = sin.contiguous();
  const bool* in = cells_c.data_ptr<bool>();
  const float* cp = cos_c.data_ptr<float>();
  const float* sp = sin_c.data_ptr<float>();
  bool* o = out.data_ptr<bool>();
  // the set cells of every map, as (x, v) centres, in row-major order
  std::vector<std::vector<float>> xs(B), vs(B);
  const float half = 0.5f * static_cast<float>(G);
  for (int64_t b = 0; b < B; ++b) {
    const bool* m = in + b * G * G;
    for (int64_t i = 0; i < G; ++i)
      for (int64_t j = 0; j < G; ++j)
        if (m[i * G + j]) {
          xs[b].push_back(static_cast<float>(i) + 0.5f - half);
          vs[b].push_back(static_cast<float>(j) + 0.5f - half);
        }
  }
  at::parallel_for(0, B * Y, 1, [&](int64_t begin, int64_t end) {
    for (int64_t by = begin; by < end; ++by) {
      const int64_t b = by / Y;
      const float c = cp[by], s = sp[by];
      const int64_t ci = cen_p ? cen_p[2 * b] : 0, cj = cen_p ? cen_p[2 * b + 1] : 0;
      bool* ob = o + by * G * G;
      const std::vector<float>& x = xs[b];
      const std::vector<float>& v = vs[b];
      for (size_t p = 0; p < x.size(); ++p) {
        float a = c * x[p];
        float d = s * v[p];
        float r = a - d;
        r = r + half;
        float e = s * x[p];
        float f = c * v[p];
        float q = e + f;
        q = q + half;
        if (!(std::isfinite(r) && std::isfinite(q))) continue;  // a NaN or infinite rotation lands nowhere
        const int64_t ri = static_cast<int64_t>(std::floor(r)) + ci;
        const int64_t rj = static_cast<int64_t>(std::floor(q)) + cj;
        if (ri >= 0 && ri < G && rj >= 0 && rj < G) ob[ri * G + rj] = true;
      }
    }
  });
  return out;
}

}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) {
  m.impl("rotate_cells", &lidarreg::rotate_cells_cpu);
}
