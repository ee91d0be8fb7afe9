// C++ (OpenMP) kernels of lidarreg::neighbour_mlp_max and its backward.
//
// For every centre s of batch element b and every valid slot j of idx[b, s, :] (index >= 0):
//   x_j = [points[b, p, :3] - centers[b, s], points[b, p, 3:]]     (p = idx[b, s, j])
//   a_j = ReLU(W_L ... ReLU(W_1 x_j + b_1) ... + b_L)
//   out[b, s, c] = max_j a_j[c]  (0 without a valid slot), arg[b, s, c] = the first slot of the max
// The per-neighbour activations are never stored: the backward recomputes the MLP for the
// slots that won a channel and back-propagates into the parameters only.
// Weights come transposed, (in, out) row-major, so that the products vectorise over the outputs
// without reassociating any sum.
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <torch/types.h>

#include <limits>
#include <vector>

namespace lidarreg {
namespace {

constexpr int64_t kMaxWidth = 1024;

struct Net {
  std::vector<const float*> wt;  // layer l: (width[l], width[l + 1]) row-major
  std::vector<const float*> b;   // layer l: (width[l + 1])
  std::vector<int64_t> width;    // width[0] = D, width[l + 1] = outputs of layer l
  int64_t total = 0;             // sum of the layer output widths
};

Net make_net(int64_t D, const std::vector<at::Tensor>& wt, const std::vector<at::Tensor>& b) {
  TORCH_CHECK(!wt.empty() && wt.size() == b.size(), "neighbour_mlp_max: weights and biases of every layer expected");
  Net n;
  n.width.push_back(D);
  for (size_t l = 0; l < wt.size(); ++l) {
    TORCH_CHECK(wt[l].dim() == 2 && wt[l].size(0) == n.width.back() && wt[l].scalar_type() == at::kFloat &&
                    wt[l].is_contiguous() && wt[l].device().is_cpu(),
                "neighbour_mlp_max: transposed weight ", l, " must be a contiguous float32 CPU tensor (",
                n.width.back(), ", out)");
    const int64_t out = wt[l].size(1);
    TORCH_CHECK(out >= 1 && out <= kMaxWidth, "neighbour_mlp_max: layer widths must be in [1, ", kMaxWidth, "]");
    TORCH_CHECK(b[l].dim() == 1 && b[l].size(0) == out && b[l].scalar_type() == at::kFloat && b[l].is_contiguous() &&
                    b[l].device().is_cpu(),
                "neighbour_mlp_max: bias ", l, " must be a contiguous float32 CPU tensor (", out, ")");
    n.wt.push_back(wt[l].data_ptr<float>());
    n.b.push_back(b[l].data_ptr<float>());
    n.width.push_back(out);
    n.total += out;
  }
  TORCH_CHECK(D >= 3 && D <= kMaxWidth, "neighbour_mlp_max: points must have 3 to ", kMaxWidth, " channels");
  return n;
}

void check_inputs(const at::Tensor& points, const at::Tensor& centers, const at::Tensor& idx) {
  TORCH_CHECK(points.dim() == 3 && points.scalar_type() == at::kFloat && points.device().is_cpu(),
              "neighbour_mlp_max: points must be a float32 CPU tensor (B, N, D)");
  TORCH_CHECK(centers.dim() == 3 && centers.size(2) == 3 && centers.size(0) == points.size(0) &&
                  centers.scalar_type() == at::kFloat && centers.device().is_cpu(),
              "neighbour_mlp_max: centers must be a float32 CPU tensor (B, S, 3)");
  TORCH_CHECK(idx.dim() == 3 && idx.size(0) == points.size(0) && idx.size(1) == centers.size(1) &&
                  idx.scalar_type() == at::kLong && idx.device().is_cpu(),
              "neighbour_mlp_max: idx must be an int64 CPU tensor (B, S, k)");
}

// the input row of a neighbour
inline void input_row(const float* pt, const float* c, int64_t D, float* x) {
  x[0] = pt[0] - c[0];
  x[1] = pt[1] - c[1];
  x[2] = pt[2] - c[2];
  for (int64_t i = 3; i < D; ++i) x[i] = pt[i];
}

// forward of one row; z holds every layer's pre-activation (layer after layer), a the
// activations; returns the pointer to the last activation
inline const float* forward_row(const Net& n, const float* x, float* z, float* a) {
  const float* in = x;
  int64_t off = 0;
  for (size_t l = 0; l < n.wt.size(); ++l) {
    const int64_t ni = n.width[l], no = n.width[l + 1];
    float* zl = z + off;
    float* al = a + off;
    const float* bl = n.b[l];
    for (int64_t o = 0; o < no; ++o) zl[o] = bl[o];
    const float* w = n.wt[l];
    for (int64_t i = 0; i < ni; ++i) {
      const float v = in[i];
      const float* wi = w + i * no;
      for (int64_t o = 0; o < no; ++o) zl[o] += wi[o] * v;
    }
    for (int64_t o = 0; o < no; ++o) al[o] = zl[o] > 0.f ? zl[o] : 0.f;
    in = al;
    off += no;
  }
  return in;
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> neighbour_mlp_max_cpu(const at::Tensor& points, const at::Tensor& centers,
                                                          const at::Tensor& idx, at::TensorList weights_t,
                                                          at::TensorList biases) {
  check_inputs(points, centers, idx);
  const std::vector<at::Tensor> wt(weights_t.begin(), weights_t.end()), bs(biases.begin(), biases.end());
  const int64_t B = points.size(0), N = points.size(1), D = points.size(2);
  const int64_t S = centers.size(1), K = idx.size(2);
  const Net net = make_net(D, wt, bs);
  const int64_t C = net.width.back();
  const auto pts = points.contiguous();
  const auto cen = centers.contiguous();
  const auto ix = idx.contiguous();
  auto out = at::zeros({B, S, C}, points.options());
  auto arg = at::full({B, S, C}, -1, idx.options());
  const float* P = pts.data_ptr<float>();
  const float* Cn = cen.data_ptr<float>();
  const int64_t* I = ix.data_ptr<int64_t>();
  float* O = out.data_ptr<float>();
  int64_t* A = arg.data_ptr<int64_t>();
  at::parallel_for(0, B * S, 64, [&](int64_t begin, int64_t end) {
    std::vector<float> x(D), z(net.total), a(net.total), best(C);
    for (int64_t bs_ = begin; bs_ < end; ++bs_) {
      const int64_t b = bs_ / S;
      const float* c = Cn + bs_ * 3;
      const int64_t* slots = I + bs_ * K;
      int64_t* arg_row = A + bs_ * C;
      for (int64_t o = 0; o < C; ++o) best[o] = -std::numeric_limits<float>::infinity();
      for (int64_t j = 0; j < K; ++j) {
        const int64_t p = slots[j];
        if (p < 0) continue;
        TORCH_CHECK(p < N, "neighbour_mlp_max: idx values must be in [-1, ", N, ")");
        input_row(P + (b * N + p) * D, c, D, x.data());
        const float* last = forward_row(net, x.data(), z.data(), a.data());
        for (int64_t o = 0; o < C; ++o) {
          if (last[o] > best[o]) {
            best[o] = last[o];
            arg_row[o] = j;
          }
        }
      }
      float* out_row = O + bs_ * C;
      for (int64_t o = 0; o < C; ++o) out_row[o] = arg_row[o] >= 0 ? best[o] : 0.f;
    }
  });
  return {out, arg};
}

std::vector<at::Tensor> neighbour_mlp_max_backward_cpu(const at::Tensor& points, const at::Tensor& centers,
                                                       const at::Tensor& idx, const at::Tensor& arg,
                                                       const at::Tensor& grad_out, at::TensorList weights_t,
                                                       at::TensorList biases) {
  check_inputs(points, centers, idx);
  const std::vector<at::Tensor> wt(weights_t.begin(), weights_t.end()), bs(biases.begin(), biases.end());
  const int64_t B = points.size(0), N = points.size(1), D = points.size(2);
  const int64_t S = centers.size(1), K = idx.size(2);
  const Net net = make_net(D, wt, bs);
  const int64_t C = net.width.back();
  const int64_t L = static_cast<int64_t>(net.wt.size());
  TORCH_CHECK(arg.sizes() == at::IntArrayRef({B, S, C}) && arg.scalar_type() == at::kLong,
              "neighbour_mlp_max_backward: arg must be int64 (B, S, C)");
  TORCH_CHECK(grad_out.sizes() == at::IntArrayRef({B, S, C}) && grad_out.scalar_type() == at::kFloat,
              "neighbour_mlp_max_backward: grad_out must be float32 (B, S, C)");
  // parameter layout of one accumulator: per layer the transposed weight, then the bias
  std::vector<int64_t> w_off(L), b_off(L);
  int64_t n_par = 0;
  for (int64_t l = 0; l < L; ++l) {
    w_off[l] = n_par;
    n_par += net.width[l] * net.width[l + 1];
    b_off[l] = n_par;
    n_par += net.width[l + 1];
  }
  const auto pts = points.contiguous();
  const auto cen = centers.contiguous();
  const auto ix = idx.contiguous();
  const auto ag = arg.contiguous();
  const auto go = grad_out.contiguous();
  const float* P = pts.data_ptr<float>();
  const float* Cn = cen.data_ptr<float>();
  const int64_t* I = ix.data_ptr<int64_t>();
  const int64_t* A = ag.data_ptr<int64_t>();
  const float* G = go.data_ptr<float>();
  const int64_t threads = at::get_num_threads();
  std::vector<std::vector<double>> acc(threads, std::vector<double>(n_par, 0.0));
  int64_t max_w = 0;
  for (auto w : net.width) max_w = std::max(max_w, w);
  at::parallel_for(0, B * S, 64, [&](int64_t begin, int64_t end) {
    std::vector<double>& g = acc[at::get_thread_num()];
    std::vector<float> x(D), z(net.total), a(net.total), delta(max_w), prev(max_w);
    std::vector<int64_t> done;
    done.reserve(C);
    for (int64_t bs_ = begin; bs_ < end; ++bs_) {
      const int64_t b = bs_ / S;
      const float* c = Cn + bs_ * 3;
      const int64_t* slots = I + bs_ * K;
      const int64_t* arg_row = A + bs_ * C;
      const float* g_row = G + bs_ * C;
      done.clear();
      for (int64_t o0 = 0; o0 < C; ++o0) {
        const int64_t j = arg_row[o0];
        if (j < 0 || j >= K) continue;
        bool seen = false;
        for (int64_t d : done) seen = seen || d == j;
        if (seen) continue;
        done.push_back(j);
        const int64_t p = slots[j];
        if (p < 0 || p >= N) continue;
        input_row(P + (b * N + p) * D, c, D, x.data());
        forward_row(net, x.data(), z.data(), a.data());
        // the gradient reaching this slot: the channels it won, through the last ReLU
        int64_t off = net.total - C;
        bool any = false;
        for (int64_t o = 0; o < C; ++o) {
          delta[o] = (arg_row[o] == j && z[off + o] > 0.f) ? g_row[o] : 0.f;
          any = any || delta[o] != 0.f;
        }
        if (!any) continue;
        for (int64_t l = L - 1; l >= 0; --l) {
          const int64_t ni = net.width[l], no = net.width[l + 1];
          const int64_t in_off = off - ni;  // activations of layer l - 1 (when l > 0)
          const float* in = l == 0 ? x.data() : a.data() + in_off;
          double* gw = g.data() + w_off[l];
          double* gb = g.data() + b_off[l];
          for (int64_t o = 0; o < no; ++o) gb[o] += delta[o];
          for (int64_t i = 0; i < ni; ++i) {
            const double v = in[i];
            if (v == 0.0) continue;
            double* gwi = gw + i * no;
            for (int64_t o = 0; o < no; ++o) gwi[o] += v * delta[o];
          }
          if (l == 0) break;
          const float* w = net.wt[l];
          for (int64_t i = 0; i < ni; ++i) {
            const float* wi = w + i * no;
            float s = 0.f;
            for (int64_t o = 0; o < no; ++o) s += wi[o] * delta[o];
            prev[i] = z[in_off + i] > 0.f ? s : 0.f;
          }
          for (int64_t i = 0; i < ni; ++i) delta[i] = prev[i];
          off = in_off;
        }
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
    for (int64_t o = 0; o < no; ++o) {
      for (int64_t i = 0; i < ni; ++i) {
        double s = 0.0;
        for (int64_t t = 0; t < threads; ++t) s += acc[t][w_off[l] + i * no + o];
        gwp[o * ni + i] = static_cast<float>(s);
      }
      double s = 0.0;
      for (int64_t t = 0; t < threads; ++t) s += acc[t][b_off[l] + o];
      gbp[o] = static_cast<float>(s);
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
