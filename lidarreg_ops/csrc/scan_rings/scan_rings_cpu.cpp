// C++ kernel of lidarreg::scan_rings: the laser of every point of a scan stored laser by laser.
//
// One sequential pass over the points, in float64 as the reference computes it: the azimuth
// step between consecutive points wrapped into [-pi, pi) (the remainder of torch, fmod-based),
// the steps of the scan's direction summed into a phase (in order, as torch.cumsum), a new
// ring at every turn of the phase (kept monotone), then every ring boundary moved to the
// largest elevation jump within `reach` points (the first largest, as torch.argmax) and the
// boundaries kept in order. Every quantity rounds as the reference's, so both give the same
// rings bit for bit.
#include <torch/library.h>
#include <torch/types.h>

#include <algorithm>
#include <cmath>
#include <tuple>
#include <vector>

namespace lidarreg {
namespace {

inline double wrap_pi(double a) {  // torch.remainder(a + pi, 2 pi) - pi
  const double two_pi = 2 * M_PI;
  const double x = a + M_PI;
  if (x >= 0 && x < two_pi) return x - M_PI;  // fmod is exact: x itself (the common case)
  double m = std::fmod(x, two_pi);
  if (m != 0 && ((two_pi < 0) != (m < 0))) m += two_pi;
  return m - M_PI;
}

std::tuple<at::Tensor, at::Tensor> scan_rings_cpu(const at::Tensor& az, const at::Tensor& elev, double max_jump,
                                                  int64_t reach) {
  TORCH_CHECK(az.dim() == 1 && az.scalar_type() == at::kDouble && az.device().is_cpu(),
              "scan_rings: az must be a float64 CPU tensor (n,)");
  TORCH_CHECK(elev.dim() == 1 && elev.size(0) == az.size(0) && elev.scalar_type() == at::kDouble &&
                  elev.device().is_cpu(),
              "scan_rings: elev must be a float64 CPU tensor (n,) matching az");
  TORCH_CHECK(az.size(0) >= 2, "scan_rings: needs at least two points");
  TORCH_CHECK(reach >= 0, "scan_rings: reach must be non-negative");
  const int64_t n = az.size(0);
  auto a = az.contiguous();
  auto e = elev.contiguous();
  const double* A = a.data_ptr<double>();
  const double* E = e.data_ptr<double>();
  auto ring = at::empty({n}, az.options().dtype(at::kLong));
  auto stats = at::zeros({2}, az.options().dtype(at::kLong));  // jumps, turns (rings)
  int64_t* R = ring.data_ptr<int64_t>();
  int64_t* S = stats.data_ptr<int64_t>();
  std::vector<double> step(n - 1);
  int64_t jumps = 0, negative = 0;
  for (int64_t i = 0; i + 1 < n; ++i) {
    step[i] = wrap_pi(A[i + 1] - A[i]);
    if (std::fabs(step[i]) > max_jump) ++jumps;
    if (step[i] < 0) ++negative;
  }
  // the sign of the (lower) median step: s_m >= 0 for m = (n - 2) // 2 exactly when at most m
  // steps are negative
  const bool forward = negative <= (n - 2) / 2;
  const double two_pi = 2 * M_PI;
  double phase = 0.0;
  int64_t current = 0;  // floor(0 / 2 pi)
  R[0] = 0;
  for (int64_t i = 1; i < n; ++i) {
    phase = phase + (forward ? step[i - 1] : -step[i - 1]);
    const int64_t turn = static_cast<int64_t>(std::floor(phase / two_pi));
    current = std::max(current, turn);
    R[i] = current;
  }
  const int64_t count = R[n - 1] + 1;
  S[0] = jumps;
  S[1] = count;
  if (count > 1) {
    // every boundary (first point of a new ring) moves to the largest elevation jump within reach
    std::vector<int64_t> moved;
    int64_t last = 0;
    for (int64_t i = 1; i < n; ++i) {
      if (R[i] == R[i - 1]) continue;
      int64_t best = -1;
      double top = 0.0;
      for (int64_t o = -reach; o <= reach; ++o) {
        const int64_t c = std::min(std::max(i + o, int64_t(1)), n - 1);
        const double jump = std::fabs(E[c] - E[c - 1]);
        if (best < 0 || jump > top) {  // the first largest
          best = c;
          top = jump;
        }
      }
      last = std::max(last, best);  // the boundaries stay in order
      moved.push_back(last);
    }
    // the ring of a point: the number of boundaries at or before it
    std::vector<int64_t> at(n, 0);
    for (const int64_t b : moved) ++at[b];
    int64_t total = 0;
    for (int64_t i = 0; i < n; ++i) {
      total += at[i];
      R[i] = total;
    }
  }
  return {ring, stats};
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) { m.impl("scan_rings", &lidarreg::scan_rings_cpu); }
