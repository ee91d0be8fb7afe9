// C++ (OpenMP) kernel of lidarreg::range_columns: one pass over the points of a scan for the
// per-point part of a cylindrical projection (squared range, column, reason code, elevation
// in degrees).
//
// Every quantity is computed in float64 with the reference's operations in its order (true
// division by pi, the remainder of torch, the constant of torch.rad2deg; the build disables
// floating-point contraction), so both give the same values bit for bit.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <cmath>
#include <cstdint>
#include <tuple>

namespace lidarreg {
namespace {

constexpr int8_t kOk = 0, kNonFinite = 1, kOrigin = 2, kRange = 3;
// torch.rad2deg multiplies by this constant
constexpr double k180OverPi = 57.295779513082320876798154814105170332405472466564321549160243861;

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> range_columns_cpu(
    const at::Tensor& x, const at::Tensor& finite, const at::Tensor& az, const at::Tensor& elev, int64_t width,
    double min_range, double max_range) {
  TORCH_CHECK(x.device().is_cpu() && finite.device().is_cpu() && az.device().is_cpu() && elev.device().is_cpu(),
              "range_columns: inputs must be CPU tensors");
  TORCH_CHECK(x.dim() == 2 && x.size(0) == 3 && x.scalar_type() == at::kDouble,
              "range_columns: x must be (3, N) float64");
  const int64_t n = x.size(1);
  TORCH_CHECK(finite.dim() == 1 && finite.size(0) == n && finite.scalar_type() == at::kBool,
              "range_columns: finite must be (N,) bool");
  TORCH_CHECK(az.dim() == 1 && az.size(0) == n && az.scalar_type() == at::kDouble &&
                  elev.dim() == 1 && elev.size(0) == n && elev.scalar_type() == at::kDouble,
              "range_columns: az and elev must be (N,) float64");
  TORCH_CHECK(width > 0, "range_columns: width must be positive");
  const auto xc = x.contiguous(), fc = finite.contiguous(), ac = az.contiguous(), ec = elev.contiguous();
  auto key = at::empty({n}, x.options().dtype(at::kFloat));
  auto col = at::empty({n}, x.options().dtype(at::kLong));
  auto code = at::empty({n}, x.options().dtype(at::kChar));
  auto deg = at::empty({n}, x.options());
  const double* px = xc.data_ptr<double>();
  const double* py = px + n;
  const double* pz = py + n;
  const bool* pf = fc.data_ptr<bool>();
  const double* pa = ac.data_ptr<double>();
  const double* pe = ec.data_ptr<double>();
  float* pk = key.data_ptr<float>();
  int64_t* pc = col.data_ptr<int64_t>();
  int8_t* po = code.data_ptr<int8_t>();
  double* pd = deg.data_ptr<double>();
  const double w = static_cast<double>(width);
  at::parallel_for(0, n, 8192, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const double xx = px[i] * px[i];
      const double yy = py[i] * py[i];
      const double zz = pz[i] * pz[i];
      double r2 = xx + yy;
      r2 = r2 + zz;
      const double rng = std::sqrt(r2);
      int8_t c = rng > max_range ? kRange : kOk;
      if (r2 == 0 || rng <= min_range) c = kOrigin;
      if (!pf[i]) c = kNonFinite;
      po[i] = c;
      pk[i] = static_cast<float>(r2);
      const double q = pa[i] / M_PI;
      const double u = 1.0 - q;
      const double v = 0.5 * u;
      const double f = std::floor(v * w);
      // floor of a finite value as int64 (as Tensor.long()); NaN or inf (no such input from
      // atan2) would be undefined, so they take column 0
      int64_t k = std::isfinite(f) ? static_cast<int64_t>(f) : 0;
      if (k < 0 || k >= width) {  // (only az = -pi gives k = width: no division otherwise)
        k %= width;
        if (k < 0) k += width;  // torch.remainder: the sign of the divisor
      }
      pc[i] = k;
      pd[i] = pe[i] * k180OverPi;
    }
  });
  return {key, col, code, deg};
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) { m.impl("range_columns", &lidarreg::range_columns_cpu); }
