// C++ (OpenMP) kernel of lidarreg::shift_overlap.
//
//   out[b, y, S + di, S + dj] = #{(u, v) : kernels[b, y, u, v] and image[b, u + di, v + dj]}
//
// for |di|, |dj| <= S, the image being false outside its H x W cells. Each (b, y) kernel is
// scanned once for its set cells; a row of 2S + 1 shifts then takes contiguous, vectorised
// byte adds of 64 shifts per set cell (from a zero-padded byte copy of the image), so the cost
// grows with the set cells, not with H x W: the rotated structure maps of a bird's-eye-view
// search are about a tenth set. Counts are exact (integers).
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <algorithm>
#include <cstring>
#include <vector>

namespace lidarreg {
namespace {

#if defined(__GNUC__)  // GCC and clang vector extensions; other compilers take the plain loop
// 64 shifts a vector: one AVX-512 add where the CPU has it, two AVX2 or four SSE adds elsewhere
typedef uint8_t u8x64 __attribute__((vector_size(64)));
constexpr int64_t kLanes = 64;

// Counts of the 2S + 1 = n shifts of every row si, for the set cells at_cell of one mask: per
// cell and row, CH byte vectors of 64 shifts are added into 8-bit counters (flushed into 32-bit
// totals every 255 cells, before they could wrap). The padded image has 64 CH - n readable
// bytes after every window.
template <int CH>
void count_rows(const uint8_t* pb, const int64_t* at_cell, int64_t cells, int64_t n, int64_t Wp, int32_t* ob) {
  for (int64_t si = 0; si < n; ++si) {  // di = si - S: the padded row u + si
    int32_t total[CH * kLanes] = {};
    const uint8_t* base = pb + si * Wp;
    for (int64_t c0 = 0; c0 < cells; c0 += 255) {
      const int64_t c1 = std::min(cells, c0 + 255);
      u8x64 acc[CH] = {};
      for (int64_t c = c0; c < c1; ++c) {
        const uint8_t* src = base + at_cell[c];  // padded[u + si, v + sj] for sj = 0 .. 64 CH - 1
        for (int q = 0; q < CH; ++q) {
          u8x64 x;
          std::memcpy(&x, src + kLanes * q, kLanes);
          acc[q] += x;
        }
      }
      for (int q = 0; q < CH; ++q)
        for (int l = 0; l < kLanes; ++l) total[kLanes * q + l] += acc[q][l];
    }
    std::memcpy(ob + si * n, total, n * sizeof(int32_t));
  }
}
#else
constexpr int64_t kLanes = 16;
#endif

// The same for any n, one shift at a time.
void count_rows_any(const uint8_t* pb, const int64_t* at_cell, int64_t cells, int64_t n, int64_t Wp, int32_t* ob) {
  for (int64_t si = 0; si < n; ++si) {
    int32_t* row = ob + si * n;
    for (int64_t sj = 0; sj < n; ++sj) row[sj] = 0;
    const uint8_t* base = pb + si * Wp;
    for (int64_t c = 0; c < cells; ++c) {
      const uint8_t* src = base + at_cell[c];
      for (int64_t sj = 0; sj < n; ++sj) row[sj] += src[sj];
    }
  }
}

at::Tensor shift_overlap_cpu(const at::Tensor& image, const at::Tensor& kernels, int64_t max_shift) {
  TORCH_CHECK(image.dim() == 3 && image.scalar_type() == at::kBool && image.device().is_cpu(),
              "shift_overlap: image must be a bool CPU tensor (B, H, W)");
  TORCH_CHECK(kernels.dim() == 4 && kernels.size(0) == image.size(0) && kernels.size(2) == image.size(1) &&
                  kernels.size(3) == image.size(2) && kernels.scalar_type() == at::kBool &&
                  kernels.device().is_cpu(),
              "shift_overlap: kernels must be a bool CPU tensor (B, Y, H, W) matching image (B, H, W)");
  TORCH_CHECK(max_shift >= 0, "shift_overlap: max_shift must be non-negative, got ", max_shift);
  const int64_t B = image.size(0), H = image.size(1), W = image.size(2), Y = kernels.size(1);
  const int64_t S = max_shift, n = 2 * S + 1, chunks = (n + kLanes - 1) / kLanes, Hp = H + 2 * S,
                Wp = W + kLanes * chunks;
  auto padded = at::zeros({B, Hp, Wp}, image.options().dtype(at::kByte));
  padded.narrow(1, S, H).narrow(2, S, W).copy_(image);
  auto k = kernels.contiguous();
  auto out = at::empty({B, Y, n, n}, image.options().dtype(at::kInt));
  const uint8_t* P = padded.data_ptr<uint8_t>();
  const bool* K = k.data_ptr<bool>();
  int32_t* O = out.data_ptr<int32_t>();
  at::parallel_for(0, B * Y, 1, [&](int64_t begin, int64_t end) {
    std::vector<int64_t> at_cell;  // offset of a set cell's shift window in the padded image
    for (int64_t by = begin; by < end; ++by) {
      const bool* kb = K + by * H * W;
      at_cell.clear();
      for (int64_t u = 0; u < H; ++u)
        for (int64_t v = 0; v < W; ++v)
          if (kb[u * W + v]) at_cell.push_back(u * Wp + v);  // image[u + di, v + dj] = padded[u + S + di, v + S + dj]
      const int64_t cells = static_cast<int64_t>(at_cell.size());
      const uint8_t* pb = P + (by / Y) * Hp * Wp;
      int32_t* ob = O + by * n * n;
#if defined(__GNUC__)
      switch (chunks) {
        case 1: count_rows<1>(pb, at_cell.data(), cells, n, Wp, ob); break;
        case 2: count_rows<2>(pb, at_cell.data(), cells, n, Wp, ob); break;
        default: count_rows_any(pb, at_cell.data(), cells, n, Wp, ob);
      }
#else
      count_rows_any(pb, at_cell.data(), cells, n, Wp, ob);
#endif
    }
  });
  return out;
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) { m.impl("shift_overlap", &lidarreg::shift_overlap_cpu); }
