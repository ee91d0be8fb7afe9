// window_select_k: the per-query core shared by the C++ (OpenMP) and CUDA kernels.
//
// For one query it scans the kh x kw window of the (H, W, 3) xyz image `ref`
// around pixel (row, col), keeps non-empty pixels (xyz != (0,0,0)) whose squared
// distance to the query is < r2, and keeps the k smallest under the total order
// (dist2, flat index). Both backends compute the candidates and their distances with
// window_candidates (the build disables floating-point contraction); the CUDA kernel
// selects by insertion, the C++ kernel by a partial selection over a buffer of the
// candidates. The order is strict, so the k smallest are one sequence: the results are
// identical bit for bit.
#pragma once

#include <cstdint>

#include "../macros.h"

namespace lidarreg {

// (d, i) < (d2, i2) in the lexicographic order (distance first, then flat index).
template <typename scalar_t>
LIDARREG_HD bool key_less(scalar_t d, int64_t i, scalar_t d2, int64_t i2) {
  return d < d2 || (d == d2 && i < i2);
}

// Python-style modulo (result in [0, n)).
LIDARREG_HD int64_t pos_mod(int64_t a, int64_t n) {
  int64_t m = a % n;
  return m < 0 ? m + n : m;
}

// Visits the candidates of one query's window: every non-empty pixel of the kh x kw
// window of `ref` around pixel (row, col) whose squared distance to the query is < r2, in
// row-major window order, as visit(d2, flat). The one definition of the candidates and of
// their distances for both selections below.
template <typename scalar_t, typename Visit>
LIDARREG_HD void window_candidates(
    const scalar_t* __restrict__ ref,  // (H, W, 3) of this batch element
    int64_t H, int64_t W, int64_t row, int64_t col,
    scalar_t qx, scalar_t qy, scalar_t qz,
    int64_t kh, int64_t kw, scalar_t r2, bool wrap, Visit& visit) {
  const int64_t half_h = kh / 2;
  const int64_t r0 = row - half_h < 0 ? 0 : row - half_h;
  const int64_t r1 = row + half_h > H - 1 ? H - 1 : row + half_h;
  // Columns: with wrap a window at least as wide as the image covers every
  // column exactly once; otherwise columns col-kw/2 .. col+kw/2 (mod W).
  int64_t c_first, n_cols;
  if (wrap) {
    if (kw >= W) {
      c_first = 0;
      n_cols = W;
    } else {
      c_first = pos_mod(col - kw / 2, W);
      n_cols = kw;
    }
  } else {
    int64_t c0 = col - kw / 2 < 0 ? 0 : col - kw / 2;
    int64_t c1 = col + kw / 2 > W - 1 ? W - 1 : col + kw / 2;
    c_first = c0;
    n_cols = c1 - c0 + 1;
  }
  for (int64_t r = r0; r <= r1; ++r) {
    int64_t c = c_first;
    for (int64_t j = 0; j < n_cols; ++j, ++c) {
      if (c >= W) c -= W;
      const int64_t flat = r * W + c;
      const scalar_t* p = ref + flat * 3;
      const scalar_t px = p[0], py = p[1], pz = p[2];
      if (px == scalar_t(0) && py == scalar_t(0) && pz == scalar_t(0)) continue;
      const scalar_t dx = px - qx, dy = py - qy, dz = pz - qz;
      scalar_t d2 = dx * dx + dy * dy;
      d2 = d2 + dz * dz;
      if (!(d2 < r2)) continue;  // also rejects NaN
      visit(d2, flat);
    }
  }
}

// Pads a selection of `count` neighbours out to k: index -1, distance 0.
template <typename scalar_t>
LIDARREG_HD void pad_selection(int64_t count, int64_t k, int64_t* __restrict__ idx, scalar_t* __restrict__ d2) {
  for (int64_t j = count; j < k; ++j) {
    idx[j] = -1;
    d2[j] = scalar_t(0);
  }
}

// Keeps the k smallest candidates under (dist2, flat index) in a sorted prefix, by insertion
// (no buffer: the CUDA kernel's selection).
template <typename scalar_t>
struct InsertionTopK {
  int64_t k;
  int64_t* __restrict__ idx;
  scalar_t* __restrict__ d2;
  int64_t count;
  LIDARREG_HD void operator()(scalar_t d, int64_t flat) {
    if (count == k) {
      if (!key_less(d, flat, d2[k - 1], idx[k - 1])) return;
      count = k - 1;  // drop the current worst
    }
    int64_t pos = count;
    while (pos > 0 && key_less(d, flat, d2[pos - 1], idx[pos - 1])) {
      d2[pos] = d2[pos - 1];
      idx[pos] = idx[pos - 1];
      --pos;
    }
    d2[pos] = d;
    idx[pos] = flat;
    ++count;
  }
};

// Scans the window of one query and writes the selection into out_idx[0:k]
// and out_d2[0:k] (ascending; -1 / 0 padded). Returns the number found.
template <typename scalar_t>
LIDARREG_HD int64_t window_select_k_one(
    const scalar_t* __restrict__ ref,  // (H, W, 3) of this batch element
    int64_t H, int64_t W, int64_t row, int64_t col,
    scalar_t qx, scalar_t qy, scalar_t qz,
    int64_t kh, int64_t kw, int64_t k, scalar_t r2, bool wrap,
    int64_t* __restrict__ out_idx, scalar_t* __restrict__ out_d2) {
  InsertionTopK<scalar_t> top{k, out_idx, out_d2, 0};
  window_candidates(ref, H, W, row, col, qx, qy, qz, kh, kw, r2, wrap, top);
  pad_selection(top.count, k, out_idx, out_d2);
  return top.count;
}

}  // namespace lidarreg
