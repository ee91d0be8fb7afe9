// C++ (OpenMP) kernels of lidarreg::neighbour_mlp_max and its backward.
//
// For every centre s of batch element b and every valid slot j of idx[b, s, :] (index >= 0):
//   x_j = [points[b, p, :3] - centers[b, s], points[b, p, 3:]]     (p = idx[b, s, j])
//   a_j = ReLU(W_L ... ReLU(W_1 x_j + b_1) ... + b_L)
//   out[b, s, c] = max_j a_j[c]  (0 without a valid slot), arg[b, s, c] = the first slot of the max
// The per-neighbour activations are never stored: the backward recomputes the MLP for the
// slots that won a channel (those of a block of centres side by side) and back-propagates
// into the parameters only.
// Weights in nn.Linear's layout: (out, in) row-major.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <algorithm>
#include <limits>
#include <vector>

namespace lidarreg {
namespace {

constexpr int64_t kMaxWidth = 1024;

struct Net {
  std::vector<const float*> w;  // layer l: (width[l + 1], width[l]) row-major
  std::vector<const float*> b;  // layer l: (width[l + 1])
  std::vector<int64_t> width;   // width[0] = D, width[l + 1] = outputs of layer l
  int64_t total = 0;            // sum of the layer output widths
};

// The checked, contiguous inputs of both kernels and their raw pointers.
struct Problem {
  at::Tensor points, centers, idx;
  std::vector<at::Tensor> weights, biases;
  Net net;
  int64_t B, N, D, S, K, C;
  const float* P;
  const float* Cn;
  const int64_t* I;
};

Problem prepare(const at::Tensor& points, const at::Tensor& centers, const at::Tensor& idx, at::TensorList weights,
                at::TensorList biases) {
  TORCH_CHECK(points.dim() == 3 && points.scalar_type() == at::kFloat && points.device().is_cpu(),
              "neighbour_mlp_max: points must be a float32 CPU tensor (B, N, D)");
  TORCH_CHECK(centers.dim() == 3 && centers.size(2) == 3 && centers.size(0) == points.size(0) &&
                  centers.scalar_type() == at::kFloat && centers.device().is_cpu(),
              "neighbour_mlp_max: centers must be a float32 CPU tensor (B, S, 3)");
  TORCH_CHECK(idx.dim() == 3 && idx.size(0) == points.size(0) && idx.size(1) == centers.size(1) &&
                  idx.scalar_type() == at::kLong && idx.device().is_cpu(),
              "neighbour_mlp_max: idx must be an int64 CPU tensor (B, S, k)");
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(),
              "neighbour_mlp_max: weights and biases of every layer expected");
  Problem q;
  q.points = points.contiguous();
  q.centers = centers.contiguous();
  q.idx = idx.contiguous();
  q.B = points.size(0), q.N = points.size(1), q.D = points.size(2), q.S = centers.size(1), q.K = idx.size(2);
  TORCH_CHECK(q.D >= 3 && q.D <= kMaxWidth, "neighbour_mlp_max: points must have 3 to ", kMaxWidth, " channels");
  q.net.width.push_back(q.D);
  for (size_t l = 0; l < weights.size(); ++l) {
    const int64_t in = q.net.width.back();
    const at::Tensor& w = weights[l];
    const at::Tensor& b = biases[l];
    TORCH_CHECK(w.dim() == 2 && w.size(1) == in && w.size(0) >= 1 && w.size(0) <= kMaxWidth &&
                    w.scalar_type() == at::kFloat && w.device().is_cpu(),
                "neighbour_mlp_max: weight ", l, " must be a float32 CPU tensor (out, ", in, "), out in [1, ",
                kMaxWidth, "]");
    const int64_t out = w.size(0);
    TORCH_CHECK(b.dim() == 1 && b.size(0) == out && b.scalar_type() == at::kFloat && b.device().is_cpu(),
                "neighbour_mlp_max: bias ", l, " must be a float32 CPU tensor (", out, ")");
    q.weights.push_back(w.contiguous());
    q.biases.push_back(b.contiguous());
    q.net.w.push_back(q.weights.back().data_ptr<float>());
    q.net.b.push_back(q.biases.back().data_ptr<float>());
    q.net.width.push_back(out);
    q.net.total += out;
  }
  q.C = q.net.width.back();
  q.P = q.points.data_ptr<float>();
  q.Cn = q.centers.data_ptr<float>();
  q.I = q.idx.data_ptr<int64_t>();
  int64_t bad = 0;
  const int64_t count = q.B * q.S * q.K;
  for (int64_t i = 0; i < count; ++i) bad |= (q.I[i] < -1) | (q.I[i] >= q.N);
  TORCH_CHECK(!bad, "neighbour_mlp_max: idx values must be in [-1, ", q.N, ")");
  return q;
}

// The K neighbour slots of one centre are evaluated together, channel-major ([channel][slot]),
// so that every multiply-add runs over the slots (contiguous, vectorised); invalid slots are
// computed too and ignored by the max. Sums run over the inputs in order from the bias, as
// a row-by-row evaluation would.

// the input of one lane q of Kw, channel-major (x[d * Kw + q]): point pt (D channels) seen from
// centre c (its xyz offset, then its features as they are)
inline void put_input(const float* pt, const float* c, int64_t D, int64_t Kw, int64_t q, float* x) {
  x[0 * Kw + q] = pt[0] - c[0];
  x[1 * Kw + q] = pt[1] - c[1];
  x[2 * Kw + q] = pt[2] - c[2];
  for (int64_t d = 3; d < D; ++d) x[d * Kw + q] = pt[d];
}

// the inputs of the K slots of centre (b, s): x[d * K + j], 0 for an empty slot
inline void gather_inputs(const float* P, int64_t D, const float* c, const int64_t* slots, int64_t K, float* x) {
  for (int64_t j = 0; j < K; ++j) {
    if (slots[j] < 0) {
      for (int64_t d = 0; d < D; ++d) x[d * K + j] = 0.f;
    } else {
      put_input(P + slots[j] * D, c, D, K, j, x);
    }
  }
}

// forward of the K slots: z and a hold every layer's pre-activations and activations,
// layer after layer ([channel][slot]); returns the last activations
inline const float* forward_slots(const Net& n, const float* x, int64_t K, float* z, float* a) {
  const float* in = x;
  int64_t off = 0;
  for (size_t l = 0; l < n.w.size(); ++l) {
    const int64_t ni = n.width[l], no = n.width[l + 1];
    const float* W = n.w[l];  // (no, ni)
    for (int64_t o = 0; o < no; ++o) {
      float* __restrict zo = z + (off + o) * K;
      float* __restrict ao = a + (off + o) * K;
      const float bo = n.b[l][o];
      for (int64_t j = 0; j < K; ++j) zo[j] = bo;
      for (int64_t i = 0; i < ni; ++i) {
        const float wv = W[o * ni + i];
        const float* __restrict ai = in + i * K;
        for (int64_t j = 0; j < K; ++j) zo[j] += wv * ai[j];
      }
      for (int64_t j = 0; j < K; ++j) ao[j] = zo[j] > 0.f ? zo[j] : 0.f;
    }
    in = a + off * K;
    off += no;
  }
  return in;
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> neighbour_mlp_max_cpu(const at::Tensor& points, const at::Tensor& centers,
                                                          const at::Tensor& idx, at::TensorList weights,
                                                          at::TensorList biases) {
  const Problem q = prepare(points, centers, idx, weights, biases);
  const Net& net = q.net;
  const int64_t B = q.B, N = q.N, D = q.D, S = q.S, K = q.K, C = q.C;
  const float* P = q.P;
  const float* Cn = q.Cn;
  const int64_t* I = q.I;
  auto out = at::zeros({B, S, C}, points.options());
  auto arg = at::full({B, S, C}, -1, idx.options());
  float* O = out.data_ptr<float>();
  int64_t* A = arg.data_ptr<int64_t>();
  at::parallel_for(0, B * S, 16, [&](int64_t begin, int64_t end) {
    std::vector<float> x(D * K), z(net.total * K), a(net.total * K);
    for (int64_t bs_ = begin; bs_ < end; ++bs_) {
      const int64_t b = bs_ / S;
      const int64_t* slots = I + bs_ * K;
      bool any = false;
      for (int64_t j = 0; j < K; ++j) any = any || slots[j] >= 0;
      if (!any) continue;  // out 0, arg -1
      gather_inputs(P + b * N * D, D, Cn + bs_ * 3, slots, K, x.data());
      const float* last = forward_slots(net, x.data(), K, z.data(), a.data());
      float* out_row = O + bs_ * C;
      int64_t* arg_row = A + bs_ * C;
      for (int64_t o = 0; o < C; ++o) {
        const float* lo = last + o * K;
        float best = -std::numeric_limits<float>::infinity();
        int64_t arg_o = -1;
        for (int64_t j = 0; j < K; ++j) {
          if (slots[j] >= 0 && lo[j] > best) {
            best = lo[j];
            arg_o = j;
          }
        }
        out_row[o] = best;
        arg_row[o] = arg_o;
      }
    }
  });
  return {out, arg};
}

std::vector<at::Tensor> neighbour_mlp_max_backward_cpu(const at::Tensor& points, const at::Tensor& centers,
                                                       const at::Tensor& idx, const at::Tensor& arg,
                                                       const at::Tensor& grad_out, at::TensorList weights,
                                                       at::TensorList biases) {
  const Problem q = prepare(points, centers, idx, weights, biases);
  const Net& net = q.net;
  const int64_t B = q.B, N = q.N, D = q.D, S = q.S, K = q.K, C = q.C;
  const float* P = q.P;
  const float* Cn = q.Cn;
  const int64_t* I = q.I;
  const int64_t L = static_cast<int64_t>(net.w.size());
  TORCH_CHECK(arg.sizes() == at::IntArrayRef({B, S, C}) && arg.scalar_type() == at::kLong,
              "neighbour_mlp_max_backward: arg must be int64 (B, S, C)");
  TORCH_CHECK(grad_out.sizes() == at::IntArrayRef({B, S, C}) && grad_out.scalar_type() == at::kFloat,
              "neighbour_mlp_max_backward: grad_out must be float32 (B, S, C)");
  // one accumulator per thread: per layer the weight (out, in), then the bias
  std::vector<int64_t> w_off(L), b_off(L);
  int64_t n_par = 0;
  for (int64_t l = 0; l < L; ++l) {
    w_off[l] = n_par;
    n_par += net.width[l] * net.width[l + 1];
    b_off[l] = n_par;
    n_par += net.width[l + 1];
  }
  const auto ag = arg.contiguous();
  const auto go = grad_out.contiguous();
  const int64_t* A = ag.data_ptr<int64_t>();
  const float* G = go.data_ptr<float>();
  const int64_t threads = at::get_num_threads();
  std::vector<std::vector<double>> acc(threads, std::vector<double>(n_par, 0.0));
  int64_t max_w = 0;
  for (auto wd : net.width) max_w = std::max(max_w, wd);
  // the winning slots of kBlock centres at a time are recomputed side by side (one lane per
  // (centre, slot) that won a channel with a gradient): long, vectorised loops over the lanes,
  // and one accumulation into the double sums per block
  constexpr int64_t kBlock = 32;
  const int64_t max_lanes = kBlock * std::min(K, C);
  at::parallel_for(0, B * S, kBlock, [&](int64_t begin, int64_t end) {
    std::vector<double>& g = acc[at::get_thread_num()];
    std::vector<float> x(D * max_lanes), z(net.total * max_lanes), a(net.total * max_lanes),
        delta(max_w * max_lanes), prev(max_w * max_lanes);
    std::vector<int64_t> lane_centre, lane_slot, lane_point, row_lanes;
    lane_centre.reserve(max_lanes);
    lane_slot.reserve(max_lanes);
    lane_point.reserve(max_lanes);
    for (int64_t start = begin; start < end; start += kBlock) {
      const int64_t stop = std::min(end, start + kBlock);
      lane_centre.clear();
      lane_slot.clear();
      lane_point.clear();
      for (int64_t bs_ = start; bs_ < stop; ++bs_) {
        const int64_t* slots = I + bs_ * K;
        const int64_t* arg_row = A + bs_ * C;
        const float* g_row = G + bs_ * C;
        const size_t first = lane_slot.size();
        for (int64_t o = 0; o < C; ++o) {
          const int64_t j = arg_row[o];
          if (j < 0 || j >= K || g_row[o] == 0.f || slots[j] < 0) continue;
          bool seen = false;
          for (size_t q = first; q < lane_slot.size(); ++q) seen = seen || lane_slot[q] == j;
          if (!seen) {
            lane_centre.push_back(bs_);
            lane_slot.push_back(j);
            lane_point.push_back(slots[j]);
          }
        }
      }
      const int64_t Kw = static_cast<int64_t>(lane_slot.size());
      if (Kw == 0) continue;
      for (int64_t q = 0; q < Kw; ++q) {
        const int64_t bs_ = lane_centre[q];
        put_input(P + ((bs_ / S) * N + lane_point[q]) * D, Cn + bs_ * 3, D, Kw, q, x.data());
      }
      forward_slots(net, x.data(), Kw, z.data(), a.data());
      // the gradient reaching each lane: the channels its slot won, through the last ReLU
      int64_t off = net.total - C;
      for (int64_t o = 0; o < C; ++o) {
        float* d = delta.data() + o * Kw;
        const float* zo = z.data() + (off + o) * Kw;
        for (int64_t q = 0; q < Kw; ++q) {
          const int64_t bs_ = lane_centre[q];
          d[q] = (A[bs_ * C + o] == lane_slot[q] && zo[q] > 0.f) ? G[bs_ * C + o] : 0.f;
        }
      }
      for (int64_t l = L - 1; l >= 0; --l) {
        const int64_t ni = net.width[l], no = net.width[l + 1];
        const int64_t in_off = off - ni;  // activations of layer l - 1 (when l > 0)
        const float* in = l == 0 ? x.data() : a.data() + in_off * Kw;
        double* gw = g.data() + w_off[l];
        double* gb = g.data() + b_off[l];
        for (int64_t o = 0; o < no; ++o) {
          const float* __restrict d = delta.data() + o * Kw;
          // a block's lanes are summed in float, the blocks in double
          float sb = 0.f;
          for (int64_t j = 0; j < Kw; ++j) sb += d[j];
          gb[o] += sb;
          for (int64_t i = 0; i < ni; ++i) {
            const float* __restrict ai = in + i * Kw;
            float sw = 0.f;
            for (int64_t j = 0; j < Kw; ++j) sw += d[j] * ai[j];
            gw[o * ni + i] += sw;
          }
        }
        if (l == 0) break;
        const float* W = net.w[l];
        for (int64_t i = 0; i < ni; ++i) {
          float* __restrict pi = prev.data() + i * Kw;
          for (int64_t j = 0; j < Kw; ++j) pi[j] = 0.f;
          for (int64_t o = 0; o < no; ++o) {
            const float wv = W[o * ni + i];
            const float* __restrict d = delta.data() + o * Kw;
            for (int64_t j = 0; j < Kw; ++j) pi[j] += wv * d[j];
          }
          const float* zi = z.data() + (in_off + i) * Kw;
          for (int64_t j = 0; j < Kw; ++j) pi[j] = zi[j] > 0.f ? pi[j] : 0.f;
        }
        std::swap(delta, prev);
        off = in_off;
      }
    }
  });
  std::vector<at::Tensor> grads;
  for (int64_t l = 0; l < L; ++l) {
    const int64_t ni = net.width[l], no = net.width[l + 1];
    auto gw = at::zeros({no, ni}, points.options());  // (out, in): the layout of nn.Linear.weight
    auto gb = at::zeros({no}, points.options());
    float* gwp = gw.data_ptr<float>();
    float* gbp = gb.data_ptr<float>();
    for (int64_t e = 0; e < no * ni; ++e) {
      double sum = 0.0;
      for (int64_t t = 0; t < threads; ++t) sum += acc[t][w_off[l] + e];
      gwp[e] = static_cast<float>(sum);
    }
    for (int64_t o = 0; o < no; ++o) {
      double sum = 0.0;
      for (int64_t t = 0; t < threads; ++t) sum += acc[t][b_off[l] + o];
      gbp[o] = static_cast<float>(sum);
    }
    grads.push_back(gw);
    grads.push_back(gb);
  }
  return grads;
}

}  // namespace lidarreg

TORCH_LIBRARY_IMPL(lidarreg, CPU, m) {
  m.impl("neighbour_mlp_max", &lidarreg::neighbour_mlp_max_cpu);
  m.impl("neighbour_mlp_max_backward", &lidarreg::neighbour_mlp_max_backward_cpu);
}
