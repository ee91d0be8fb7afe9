// C++ (OpenMP) kernel of lidarreg::group_median: the lower median of the values of every group.
//
// A counting sort puts the values of each group side by side (one pass to count, one to
// place), then std::nth_element selects the (count - 1) / 2-th smallest of every group, the
// groups in parallel. The order is that of torch.sort (NaN above every number), so the
// selected value is the reference's: a selection, not arithmetic, and the same number.
#include <ATen/Dispatch.h>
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

template <typename scalar_t>
inline bool sorts_before(scalar_t a, scalar_t b) {  // a < b, NaN last (torch.sort's order)
  return a < b || (std::isnan(b) && !std::isnan(a));
}

std::tuple<at::Tensor, at::Tensor> group_median_cpu(const at::Tensor& values, const at::Tensor& groups,
                                                    int64_t num_groups) {
  TORCH_CHECK(values.device().is_cpu() && groups.device().is_cpu(), "group_median: inputs must be CPU tensors");
  TORCH_CHECK(values.dim() == 1 && (values.scalar_type() == at::kFloat || values.scalar_type() == at::kDouble),
              "group_median: values must be (n,) float32 or float64");
  TORCH_CHECK(groups.dim() == 1 && groups.scalar_type() == at::kLong && groups.size(0) == values.size(0),
              "group_median: groups must be (n,) int64 matching values");
  TORCH_CHECK(num_groups >= 0, "group_median: num_groups must be >= 0");
  const int64_t n = values.size(0);
  auto count = at::zeros({num_groups}, groups.options());
  auto median = at::full({num_groups}, std::numeric_limits<double>::quiet_NaN(), values.options());
  if (n == 0 || num_groups == 0) return {median, count};
  const auto g_c = groups.contiguous();
  const int64_t* g = g_c.data_ptr<int64_t>();
  int64_t* c = count.data_ptr<int64_t>();
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(g[i] >= 0 && g[i] < num_groups, "group_median: groups[", i, "] = ", g[i],
                " is outside [0, num_groups = ", num_groups, ")");
    ++c[g[i]];
  }
  std::vector<int64_t> start(num_groups + 1, 0);
  for (int64_t k = 0; k < num_groups; ++k) start[k + 1] = start[k] + c[k];
  AT_DISPATCH_FLOATING_TYPES(values.scalar_type(), "group_median_cpu", [&] {
    const auto v_c = values.contiguous();
    const scalar_t* v = v_c.data_ptr<scalar_t>();
    scalar_t* out = median.data_ptr<scalar_t>();
    std::vector<scalar_t> sorted(n);
    std::vector<int64_t> at_k(start.begin(), start.end() - 1);
    for (int64_t i = 0; i < n; ++i) sorted[at_k[g[i]]++] = v[i];
    at::parallel_for(0, num_groups, 1, [&](int64_t begin, int64_t end) {
      for (int64_t k = begin; k < end; ++k) {
        if (c[k] == 0) continue;
        scalar_t* first = sorted.data() + start[k];
        scalar_t* mid = first + (c[k] - 1) / 2;
        std::nth_element(first, mid, first + c[k], sorts_before<scalar_t>);
        out[k] = *mid;
      }
    });
  });
  return {median, count};
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) { m.impl("group_median", &lidarreg::group_median_cpu); }
