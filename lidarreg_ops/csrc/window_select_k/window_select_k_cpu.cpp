// C++ (OpenMP) kernel of lidarreg::window_select_k. See window_select_k.h.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <tuple>
#include <utility>
#include <vector>

#include "window_select_k.h"
#include "window_select_k_args.h"

namespace lidarreg {

namespace {

// up to this k the insertion is the faster: it rejects most candidates with one comparison
constexpr int64_t kInsertionMaxK = 4;

// The candidates' keys, ordered as key_less orders (dist2, flat): the pair itself, and for
// float one unsigned integer, the bits of dist2 then flat (a float dist2 is >= 0 and not NaN
// here, the bits of non-negative IEEE floats order as the floats do, +0 only: a sum of
// squares is never -0; flat < 2^32), compared in one instruction.
template <typename scalar_t>
struct Keys {
  using key_t = std::pair<scalar_t, int64_t>;
  static key_t pack(scalar_t d2, int64_t flat) { return {d2, flat}; }
  static scalar_t dist2(const key_t& key) { return key.first; }
  static int64_t index(const key_t& key) { return key.second; }
  static bool less(const key_t& a, const key_t& b) { return key_less(a.first, a.second, b.first, b.second); }
};

template <>
struct Keys<float> {
  using key_t = uint64_t;
  static key_t pack(float d2, int64_t flat) {
    uint32_t bits;
    std::memcpy(&bits, &d2, sizeof bits);
    return (static_cast<uint64_t>(bits) << 32) | static_cast<uint64_t>(flat);
  }
  static float dist2(key_t key) {
    const uint32_t bits = static_cast<uint32_t>(key >> 32);
    float d2;
    std::memcpy(&d2, &bits, sizeof d2);
    return d2;
  }
  static int64_t index(key_t key) { return static_cast<int64_t>(key & 0xffffffffu); }
  static bool less(key_t a, key_t b) { return a < b; }
};

// The C++ core for k > kInsertionMaxK: the candidates of window_candidates go into a buffer
// and the k smallest under the total order (dist2, flat index) are chosen by a partial
// selection, then sorted. The order is strict, so this is the selection of
// window_select_k_one (window_select_k.h) bit for bit; the insertion's data-dependent shifts
// cost most of its time for k = 32 among the 135 candidates of a 9 x 15 window.
template <typename scalar_t>
struct Selector {
  using K = Keys<scalar_t>;
  std::vector<typename K::key_t> cand;
  void operator()(const scalar_t* __restrict__ ref, int64_t H, int64_t W, int64_t row, int64_t col,
                  scalar_t qx, scalar_t qy, scalar_t qz, int64_t kh, int64_t kw, int64_t k, scalar_t r2,
                  bool wrap, int64_t* __restrict__ out_idx, scalar_t* __restrict__ out_d2) {
    cand.clear();
    auto push = [this](scalar_t d2, int64_t flat) { cand.push_back(K::pack(d2, flat)); };
    window_candidates(ref, H, W, row, col, qx, qy, qz, kh, kw, r2, wrap, push);
    const int64_t n = static_cast<int64_t>(cand.size()), count = std::min(n, k);
    if (n > k) std::nth_element(cand.begin(), cand.begin() + (k - 1), cand.end(), K::less);
    std::sort(cand.begin(), cand.begin() + count, K::less);
    for (int64_t j = 0; j < count; ++j) {
      out_d2[j] = K::dist2(cand[j]);
      out_idx[j] = K::index(cand[j]);
    }
    pad_selection(count, k, out_idx, out_d2);
  }
};

}  // namespace

std::tuple<at::Tensor, at::Tensor> window_select_k_cpu(
    const at::Tensor& ref, const at::Tensor& centers, const at::Tensor& query,
    int64_t kh, int64_t kw, int64_t k, double max_dist2, bool wrap) {
  TORCH_CHECK(ref.device().is_cpu() && centers.device().is_cpu() && query.device().is_cpu(),
              "window_select_k_cpu: all inputs must be CPU tensors");
  check_window_select_k_args(ref, centers, query, kh, kw, k);
  const auto ref_c = ref.contiguous();
  const auto cen_c = centers.contiguous();
  const auto q_c = query.contiguous();
  const int64_t B = ref.size(0), H = ref.size(1), W = ref.size(2), Q = centers.size(1);
  TORCH_CHECK(H * W < (int64_t(1) << 32), "window_select_k_cpu: images of 2^32 pixels or more are not supported, got ",
              H, " x ", W);
  auto idx = at::empty({B, Q, k}, centers.options());
  auto d2 = at::empty({B, Q, k}, ref.options());
  if (B * Q == 0) return {idx, d2};
  AT_DISPATCH_FLOATING_TYPES(ref.scalar_type(), "window_select_k_cpu", [&] {
    const scalar_t* ref_p = ref_c.data_ptr<scalar_t>();
    const int64_t* cen_p = cen_c.data_ptr<int64_t>();
    const scalar_t* q_p = q_c.data_ptr<scalar_t>();
    int64_t* idx_p = idx.data_ptr<int64_t>();
    scalar_t* d2_p = d2.data_ptr<scalar_t>();
    const scalar_t r2 = static_cast<scalar_t>(max_dist2);
    // one grain = a few dozen queries; windows are large, so work per query is high
    at::parallel_for(0, B * Q, 16, [&](int64_t begin, int64_t end) {
      Selector<scalar_t> select;  // one buffer per chunk of queries
      if (k > kInsertionMaxK) select.cand.reserve(static_cast<size_t>(kh * std::min(kw, W)));
      for (int64_t i = begin; i < end; ++i) {
        const int64_t b = i / Q;
        const scalar_t* ref_b = ref_p + b * H * W * 3;
        if (k <= kInsertionMaxK)
          window_select_k_one<scalar_t>(ref_b, H, W, cen_p[2 * i], cen_p[2 * i + 1], q_p[3 * i], q_p[3 * i + 1],
                                        q_p[3 * i + 2], kh, kw, k, r2, wrap, idx_p + i * k, d2_p + i * k);
        else
          select(ref_b, H, W, cen_p[2 * i], cen_p[2 * i + 1], q_p[3 * i], q_p[3 * i + 1], q_p[3 * i + 2], kh, kw,
                 k, r2, wrap, idx_p + i * k, d2_p + i * k);
      }
    });
  });
  return {idx, d2};
}

}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) {
  m.impl("window_select_k", &lidarreg::window_select_k_cpu);
}
