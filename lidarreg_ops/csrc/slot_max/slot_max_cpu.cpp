// C++ (OpenMP) kernels of lidarreg::slot_max and its backward.
//
//   values[i, c] = max_j x[i, j, c],   index[i, c] = the first j that reaches it
//
// over the k slots j of every row i of an (n, k, C) tensor, as torch.max(x, dim=1) defines it
// (a NaN is the maximum, the first NaN wins). One pass reads x once and writes both outputs;
// the backward writes the gradient of every (i, c) to its winning slot and 0 elsewhere, also
// in one pass.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <cstring>
#include <vector>

namespace lidarreg {
namespace {

// the running maximum of one row over its slots (v, sl: the values and winning slots so far).
// GCC if-converts (vectorises) the selects only when comparisons may not trap.
#if defined(__GNUC__) && !defined(__clang__)
__attribute__((optimize("no-trapping-math")))
#endif
void max_row(const float* __restrict row, int64_t k, int64_t C, float* __restrict v, float* __restrict sl) {
  for (int64_t c = 0; c < C; ++c) {
    v[c] = row[c];
    sl[c] = 0.f;
  }
  for (int64_t j = 1; j < k; ++j) {
    const float* __restrict s = row + j * C;
    const float fj = static_cast<float>(j);
    for (int64_t c = 0; c < C; ++c) {
      const float b = v[c], a = s[c];
      // a new maximum, or the first NaN (after which the NaN stays): !(a <= b) holds for
      // a > b and for either NaN, b == b for b not NaN
      const bool take = !(a <= b) && b == b;
      v[c] = take ? a : b;
      sl[c] = take ? fj : sl[c];
    }
  }
}

std::tuple<at::Tensor, at::Tensor> slot_max_cpu(const at::Tensor& x) {
  TORCH_CHECK(x.dim() == 3 && x.scalar_type() == at::kFloat && x.device().is_cpu(),
              "slot_max: x must be a float32 CPU tensor (n, k, C)");
  TORCH_CHECK(x.size(1) >= 1 && x.size(1) <= (1 << 24), "slot_max: x must have 1 to 2^24 slots (n, k, C)");
  const auto xc = x.contiguous();
  const int64_t n = x.size(0), k = x.size(1), C = x.size(2);
  auto values = at::empty({n, C}, x.options());
  auto index = at::empty({n, C}, x.options().dtype(at::kLong));
  const float* X = xc.data_ptr<float>();
  float* V = values.data_ptr<float>();
  int64_t* I = index.data_ptr<int64_t>();
  at::parallel_for(0, n, 64, [&](int64_t begin, int64_t end) {
    std::vector<float> slot(C);  // the winning slot, as a float (exact below 2^24): vectorises with the values
    for (int64_t i = begin; i < end; ++i) {
      max_row(X + i * k * C, k, C, V + i * C, slot.data());
      int64_t* ix = I + i * C;
      for (int64_t c = 0; c < C; ++c) ix[c] = static_cast<int64_t>(slot[c]);
    }
  });
  return {values, index};
}

at::Tensor slot_max_backward_cpu(const at::Tensor& grad, const at::Tensor& index, int64_t k) {
  TORCH_CHECK(grad.dim() == 2 && grad.scalar_type() == at::kFloat && grad.device().is_cpu(),
              "slot_max_backward: grad must be a float32 CPU tensor (n, C)");
  TORCH_CHECK(index.sizes() == grad.sizes() && index.scalar_type() == at::kLong && index.device().is_cpu(),
              "slot_max_backward: index must be an int64 CPU tensor of the shape of grad (n, C)");
  TORCH_CHECK(k >= 1, "slot_max_backward: k must be positive, got ", k);
  TORCH_CHECK(index.numel() == 0 || (index.min().item<int64_t>() >= 0 && index.max().item<int64_t>() < k),
              "slot_max_backward: index values must be in [0, ", k, ")");
  const auto gc = grad.contiguous();
  const auto ic = index.contiguous();
  const int64_t n = grad.size(0), C = grad.size(1);
  auto out = at::empty({n, k, C}, grad.options());
  const float* G = gc.data_ptr<float>();
  const int64_t* I = ic.data_ptr<int64_t>();
  float* O = out.data_ptr<float>();
  at::parallel_for(0, n, 64, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const float* g = G + i * C;
      const int64_t* ix = I + i * C;
      float* o = O + i * k * C;
      std::memset(o, 0, sizeof(float) * k * C);
      for (int64_t c = 0; c < C; ++c) o[ix[c] * C + c] = g[c];
    }
  });
  return out;
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) {
  m.impl("slot_max", &lidarreg::slot_max_cpu);
  m.impl("slot_max_backward", &lidarreg::slot_max_backward_cpu);
}
