// C++ (OpenMP) kernels of lidarreg::cell_lowest_z and lidarreg::cell_plane_sums.
//
// The ground candidates of every cell of a G x G grid over [-r_max, r_max)^2 in x and y, from
// the points of a ring r_min <= hypot(x, y) < r_max (tested as r_min^2 <= x^2 + y^2 < r_max^2
// in float32) with a finite z:
//   cell_lowest_z:   the lowest z of the cell's points (+inf where none);
//   cell_plane_sums: the sums of x, y, z and the count of the cell's points within `band` of
//                    the plane z = a x + b y + c of their cloud (|z - plane| < band).
// Every quantity is computed in float32 as the reference computes it (no FP contraction); a
// minimum rounds nothing, and the sums add the points of a cloud in their order, as the
// reference's index_add_ does, so both give the same results bit for bit. The clouds run in
// parallel; cell_lowest_z also splits a cloud's points among the threads (a minimum does not
// depend on the order).
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <tuple>
#include <vector>

namespace lidarreg {
namespace {

struct Ring {
  float rr_min, rr_max, e, c;
  int64_t G;
  // the flat cell of a point of the ring with a finite z, else -1
  inline int64_t cell(const float* p) const {
    const float x = p[0], y = p[1], z = p[2];
    const float rr = x * x + y * y;
    if (!(rr >= rr_min && rr < rr_max) || !std::isfinite(z)) return -1;  // NaN fails too
    int64_t i = static_cast<int64_t>(std::floor((x + e) / c));
    int64_t j = static_cast<int64_t>(std::floor((y + e) / c));
    i = std::min<int64_t>(std::max<int64_t>(i, 0), G - 1);
    j = std::min<int64_t>(std::max<int64_t>(j, 0), G - 1);
    return i * G + j;
  }
};

void check_inputs(const at::Tensor& xyz, const at::Tensor& mask, const char* op) {
  TORCH_CHECK(xyz.dim() == 3 && xyz.size(2) == 3 && xyz.scalar_type() == at::kFloat && xyz.device().is_cpu(), op,
              ": xyz must be a float32 CPU tensor (B, N, 3)");
  TORCH_CHECK(mask.dim() == 2 && mask.size(0) == xyz.size(0) && mask.size(1) == xyz.size(1) &&
                  mask.scalar_type() == at::kBool && mask.device().is_cpu(),
              op, ": mask must be a bool CPU tensor (B, N) matching xyz");
}

Ring make_ring(double cell, double r_min, double r_max, int64_t grid) {
  TORCH_CHECK(grid > 0 && cell > 0 && r_min >= 0 && r_max > r_min, "ground cells: invalid grid");
  return Ring{static_cast<float>(r_min * r_min), static_cast<float>(r_max * r_max), static_cast<float>(r_max),
              static_cast<float>(cell), grid};
}

at::Tensor cell_lowest_z_cpu(const at::Tensor& xyz, const at::Tensor& mask, double cell, double r_min, double r_max,
                             int64_t grid) {
  check_inputs(xyz, mask, "cell_lowest_z");
  const Ring ring = make_ring(cell, r_min, r_max, grid);
  const int64_t B = xyz.size(0), N = xyz.size(1), GG = grid * grid;
  auto p = xyz.contiguous();
  auto m = mask.contiguous();
  auto out = at::empty({B, GG}, xyz.options());
  const float* P = p.data_ptr<float>();
  const bool* M = m.data_ptr<bool>();
  float* O = out.data_ptr<float>();
  const float inf = std::numeric_limits<float>::infinity();
  const int64_t T = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (N + 16383) / 16384));
  std::vector<float> lo(B * T * GG, inf);
  at::parallel_for(0, B * T, 1, [&](int64_t begin, int64_t end) {
    for (int64_t bt = begin; bt < end; ++bt) {
      const int64_t b = bt / T, t = bt % T;
      float* l = lo.data() + bt * GG;
      const float* pb = P + b * N * 3;
      const bool* mb = M + b * N;
      for (int64_t n = N * t / T, n1 = N * (t + 1) / T; n < n1; ++n) {
        if (!mb[n]) continue;
        const int64_t k = ring.cell(pb + n * 3);
        if (k >= 0) l[k] = std::min(l[k], pb[n * 3 + 2]);  // (branch-free minimum)
      }
    }
  });
  at::parallel_for(0, B * GG, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t q = begin; q < end; ++q) {
      const int64_t b = q / GG, k = q % GG;
      float low = inf;
      for (int64_t t = 0; t < T; ++t) low = std::min(low, lo[(b * T + t) * GG + k]);
      O[q] = low;
    }
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> cell_plane_sums_cpu(const at::Tensor& xyz, const at::Tensor& mask,
                                                       const at::Tensor& coef, double cell, double r_min,
                                                       double r_max, int64_t grid, double band) {
  check_inputs(xyz, mask, "cell_plane_sums");
  TORCH_CHECK(coef.dim() == 2 && coef.size(0) == xyz.size(0) && coef.size(1) == 3 &&
                  coef.scalar_type() == at::kFloat && coef.device().is_cpu(),
              "cell_plane_sums: coef must be a float32 CPU tensor (B, 3)");
  const Ring ring = make_ring(cell, r_min, r_max, grid);
  const int64_t B = xyz.size(0), N = xyz.size(1), GG = grid * grid;
  auto p = xyz.contiguous();
  auto m = mask.contiguous();
  auto cf = coef.contiguous();
  auto sums = at::zeros({B, GG, 3}, xyz.options());
  auto count = at::zeros({B, GG}, xyz.options().dtype(at::kLong));
  const float* P = p.data_ptr<float>();
  const bool* M = m.data_ptr<bool>();
  const float* C = cf.data_ptr<float>();
  float* S = sums.data_ptr<float>();
  int64_t* K = count.data_ptr<int64_t>();
  const float bd = static_cast<float>(band);
  at::parallel_for(0, B, 1, [&](int64_t begin, int64_t end) {
    for (int64_t b = begin; b < end; ++b) {
      const float a = C[b * 3], bb = C[b * 3 + 1], c = C[b * 3 + 2];
      const float* pb = P + b * N * 3;
      const bool* mb = M + b * N;
      float* s = S + b * GG * 3;
      int64_t* cnt = K + b * GG;
      for (int64_t n = 0; n < N; ++n) {  // in order: the sums round as the reference's
        if (!mb[n]) continue;
        const float* q = pb + n * 3;
        const int64_t k = ring.cell(q);
        if (k < 0) continue;
        const float plane = q[0] * a + q[1] * bb + c;
        if (!(std::fabs(q[2] - plane) < bd)) continue;
        s[k * 3] += q[0];
        s[k * 3 + 1] += q[1];
        s[k * 3 + 2] += q[2];
        cnt[k] += 1;
      }
    }
  });
  return {sums, count};
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) {
  m.impl("cell_lowest_z", &lidarreg::cell_lowest_z_cpu);
  m.impl("cell_plane_sums", &lidarreg::cell_plane_sums_cpu);
}
