// C++ (OpenMP) kernel of lidarreg::window_moments.
//
// For every centre (b, r, c) of a (B, h, w) grid of blocks of (sh, sw) image pixels: the image
// points of the window of kr x kc pixels, every dh-th row and dw-th column from the pixel
// (r sh - ph, c sw - pw) (columns wrapped around the block grid's width w sw, or outside it,
// when wrap is false), that are valid and within radius of the centre. Their count, the mean
// of their offsets d from the centre, the covariance E[d d^T] - E[d] E[d]^T (xx, xy, xz, yy,
// yz, zz) and how many of the window's rows hold one. One pass over the window per centre, in
// float64 (the offsets of float32 points are exact); the reference unfolds the whole image
// (a dozen passes over a tensor of every window).
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <tuple>

namespace lidarreg {
namespace {

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> window_moments_cpu(
    const at::Tensor& image, const at::Tensor& mask, const at::Tensor& centres, double radius, int64_t sh,
    int64_t sw, int64_t kr, int64_t kc, int64_t dh, int64_t dw, int64_t ph, int64_t pw, bool wrap) {
  TORCH_CHECK(image.dim() == 4 && image.size(3) == 3 && image.scalar_type() == at::kFloat && image.device().is_cpu(),
              "window_moments: image must be a float32 CPU tensor (B, H, W, 3)");
  TORCH_CHECK(mask.dim() == 3 && mask.size(0) == image.size(0) && mask.size(1) == image.size(1) &&
                  mask.size(2) == image.size(2) && mask.scalar_type() == at::kBool && mask.device().is_cpu(),
              "window_moments: mask must be a bool CPU tensor (B, H, W) matching image");
  TORCH_CHECK(centres.dim() == 4 && centres.size(0) == image.size(0) && centres.size(3) == 3 &&
                  centres.scalar_type() == at::kFloat && centres.device().is_cpu(),
              "window_moments: centres must be a float32 CPU tensor (B, h, w, 3)");
  TORCH_CHECK(sh > 0 && sw > 0 && kr > 0 && kc > 0 && dh > 0 && dw > 0 && ph >= 0 && pw >= 0,
              "window_moments: block, window and dilation must be positive, offset non-negative");
  const int64_t B = image.size(0), H = image.size(1), W = image.size(2), h = centres.size(1), w = centres.size(2);
  const int64_t Wp = std::max(w * sw, W);  // the block grid's width (the image padded to whole blocks)
  auto img = image.contiguous();
  auto msk = mask.contiguous();
  auto cen = centres.contiguous();
  auto f64 = image.options().dtype(at::kDouble);
  auto i32 = image.options().dtype(at::kInt);
  auto count = at::empty({B, h, w}, i32);
  auto mean = at::empty({B, h, w, 3}, f64);
  auto cov = at::empty({B, h, w, 6}, f64);
  auto rows = at::empty({B, h, w}, i32);
  const float* X = img.data_ptr<float>();
  const bool* M = msk.data_ptr<bool>();
  const float* C = cen.data_ptr<float>();
  int32_t* N = count.data_ptr<int32_t>();
  double* MU = mean.data_ptr<double>();
  double* CV = cov.data_ptr<double>();
  int32_t* R = rows.data_ptr<int32_t>();
  const double r2 = radius * radius;
  at::parallel_for(0, B * h * w, 64, [&](int64_t begin, int64_t end) {
    for (int64_t q = begin; q < end; ++q) {
      const int64_t b = q / (h * w), rc = q % (h * w), r = rc / w, c = rc % w;
      const double cx = C[q * 3], cy = C[q * 3 + 1], cz = C[q * 3 + 2];
      int64_t n = 0, nrows = 0;
      double s[3] = {0, 0, 0}, ss[6] = {0, 0, 0, 0, 0, 0};
      for (int64_t a = 0; a < kr; ++a) {
        const int64_t y = r * sh - ph + a * dh;
        if (y < 0 || y >= H) continue;
        bool held = false;
        for (int64_t e = 0; e < kc; ++e) {
          int64_t x = c * sw - pw + e * dw;
          if (wrap) {
            x %= Wp;
            if (x < 0) x += Wp;
          } else if (x < 0 || x >= Wp) {
            continue;
          }
          if (x >= W) continue;  // the padding of the last block
          const int64_t p = (b * H + y) * W + x;
          if (!M[p]) continue;
          const double dx = static_cast<double>(X[p * 3]) - cx;
          const double dy = static_cast<double>(X[p * 3 + 1]) - cy;
          const double dz = static_cast<double>(X[p * 3 + 2]) - cz;
          if (dx * dx + dy * dy + dz * dz > r2) continue;
          held = true;
          ++n;
          s[0] += dx, s[1] += dy, s[2] += dz;
          ss[0] += dx * dx, ss[1] += dx * dy, ss[2] += dx * dz, ss[3] += dy * dy, ss[4] += dy * dz, ss[5] += dz * dz;
        }
        nrows += held;
      }
      const double inv = 1.0 / static_cast<double>(n > 0 ? n : 1);
      const double m[3] = {s[0] * inv, s[1] * inv, s[2] * inv};
      N[q] = static_cast<int32_t>(n);
      R[q] = static_cast<int32_t>(nrows);
      MU[q * 3] = m[0], MU[q * 3 + 1] = m[1], MU[q * 3 + 2] = m[2];
      CV[q * 6] = ss[0] * inv - m[0] * m[0];
      CV[q * 6 + 1] = ss[1] * inv - m[0] * m[1];
      CV[q * 6 + 2] = ss[2] * inv - m[0] * m[2];
      CV[q * 6 + 3] = ss[3] * inv - m[1] * m[1];
      CV[q * 6 + 4] = ss[4] * inv - m[1] * m[2];
      CV[q * 6 + 5] = ss[5] * inv - m[2] * m[2];
    }
  });
  return {count, mean, cov, rows};
}

}  // namespace
}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) { m.impl("window_moments", &lidarreg::window_moments_cpu); }
