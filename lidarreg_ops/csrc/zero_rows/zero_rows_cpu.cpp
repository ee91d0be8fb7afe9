// C++ (OpenMP) kernel of lidarreg::zero_rows: x (R, C) with its rows where mask (R,) is False set
// to zero.
//
// Every element is moved as its bit pattern, ANDed with all ones (kept) or with zero (the row
// is dropped): no branch on the mask, a loop the compiler vectorises, and any dtype of 1, 2, 4
// or 8 bytes. The zero bit pattern is +0 in every floating-point and integer dtype, so the
// result is the reference's select bit for bit, NaN and infinities in dropped rows included.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <cstdint>

namespace lidarreg {
namespace {

template <typename word_t>
void zero_rows_words(const word_t* x, const bool* m, word_t* o, int64_t R, int64_t C) {
  at::parallel_for(0, R, std::max<int64_t>(1, 32768 / std::max<int64_t>(C, 1)), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const word_t keep = static_cast<word_t>(0) - static_cast<word_t>(m[r]);  // all ones or zero
      const word_t* xr = x + r * C;
      word_t* orow = o + r * C;
      for (int64_t c = 0; c < C; ++c) orow[c] = xr[c] & keep;
    }
  });
}

at::Tensor zero_rows_cpu(const at::Tensor& x, const at::Tensor& mask) {
  TORCH_CHECK(x.device().is_cpu() && mask.device().is_cpu(), "zero_rows: inputs must be CPU tensors");
  TORCH_CHECK(x.dim() >= 1 && mask.scalar_type() == at::kBool && mask.dim() == x.dim() - 1,
              "zero_rows: mask must be bool with the shape of x less its last dimension");
  for (int64_t d = 0; d < mask.dim(); ++d)
    TORCH_CHECK(mask.size(d) == x.size(d), "zero_rows: mask must have the shape of x less its last dimension");
  const auto xc = x.contiguous();
  const auto mc = mask.contiguous();
  auto out = at::empty_like(xc, at::MemoryFormat::Contiguous);
  const int64_t C = x.size(-1), R = C ? xc.numel() / C : 0;
  if (R == 0 || C == 0) return out;
  const bool* m = mc.data_ptr<bool>();
  switch (xc.element_size()) {
    case 1: zero_rows_words(static_cast<const uint8_t*>(xc.const_data_ptr()), m, static_cast<uint8_t*>(out.data_ptr()), R, C); break;
    case 2: zero_rows_words(static_cast<const uint16_t*>(xc.const_data_ptr()), m, static_cast<uint16_t*>(out.data_ptr()), R, C); break;
    case 4: zero_rows_words(static_cast<const uint32_t*>(xc.const_data_ptr()), m, static_cast<uint32_t*>(out.data_ptr()), R, C); break;
    case 8: zero_rows_words(static_cast<const uint64_t*>(xc.const_data_ptr()), m, static_cast<uint64_t*>(out.data_ptr()), R, C); break;
    default: TORCH_CHECK(false, "zero_rows: elements of ", xc.element_size(), " bytes are not supported");
  }
  return out;
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) { m.impl("zero_rows", &lidarreg::zero_rows_cpu); }
