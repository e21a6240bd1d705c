// A whole member-batched network of two hidden layers in one op (float32):
//   mlp_elu(x, w1, b1, w2, b2, w3, b3)  = last(dense_elu(dense_elu(x, w1, b1), w2, b2), w3, b3)
//   mlp_relu(x, w1, b1, w2, b2, w3, b3) = last(dense_relu(dense_relu(x, w1, b1), w2, b2), w3, b3)
// where last is narrow_linear for at most kMaxOut outputs and dense_linear otherwise, the layers
// BatchedMLP would call one by one. x [M, N, K], w1 [M, K, H1], b1 [M, 1, H1], w2 [M, H1, H2],
// b2 [M, 1, H2], w3 [M, H2, O], b3 [M, 1, O] -> [M, N, O].
//
// The layer ops run each layer over all members in turn, so between layers every member's
// activations and gradients go out to memory and come back (a few MB at 50 members, beyond the
// core's L2). This op runs the whole network member by member, forward and backward, so a
// member's intermediate values stay in cache from one layer to the next. Each member's arithmetic
// is the layer ops' own (the same loops of member_kernels.h, in the same order), so the results
// are theirs bit for bit (tests/test_dense_mlp.py). In an ELU network's backward each layer's input
// gradient goes through elu' of the layer below as the loops produce it (input_grad_elu, the
// EluGradOut tile sink), not in a pass of its own: the same operations on the same values. Where a
// layer op would call torch's products (shapes, no AVX-512) this op is that composition of layer
// ops; with create_graph its backward recomputes the composition and differentiates it.
#include "member_kernels.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <type_traits>
#include <vector>

namespace {

using at::Tensor;
using namespace icil::kernels;
using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

enum class Hidden { kElu, kRelu };

using LayerOp = c10::TypedOperatorHandle<Tensor(const Tensor&, const Tensor&, const Tensor&)>;

// The layer operators, looked up once (the composition runs every step where a layer would call
// torch, e.g. a single member's network).
struct LayerOps {
  LayerOp elu, relu, narrow, linear;
};

const LayerOps& layer_ops() {
  const auto find = [](const char* name) {
    return c10::Dispatcher::singleton().findSchemaOrThrow(name, "").typed<Tensor(const Tensor&, const Tensor&, const Tensor&)>();
  };
  static const LayerOps ops{find("icil::dense_elu"), find("icil::dense_relu"), find("icil::narrow_linear"),
                            find("icil::dense_linear")};
  return ops;
}

// The network as the layer ops compute it, one layer over all members at a time.
Tensor composed(Hidden hidden, const variable_list& t) {
  const LayerOps& ops = layer_ops();
  const LayerOp& op = hidden == Hidden::kElu ? ops.elu : ops.relu;
  const Tensor h1 = op.call(t[0], t[1], t[2]);
  const Tensor h2 = op.call(h1, t[3], t[4]);
  return (t[5].size(2) <= kMaxOut ? ops.narrow : ops.linear).call(h2, t[5], t[6]);
}

void check_network_shapes(const variable_list& t, const char* op) {
  const Tensor& x = t[0];
  TORCH_CHECK(x.dim() == 3, "icil::", op, ": x [M, N, K] expected, got ", x.sizes());
  int64_t fan_in = x.size(2);
  for (int layer = 0; layer < 3; ++layer) {
    const Tensor &w = t[1 + 2 * layer], &b = t[2 + 2 * layer];
    TORCH_CHECK(w.dim() == 3 && b.dim() == 3 && w.size(0) == x.size(0) && w.size(1) == fan_in && b.size(0) == x.size(0) &&
                    b.size(1) == 1 && b.size(2) == w.size(2),
                "icil::", op, ": layer ", layer + 1, " expects weight [M, ", fan_in, ", H] and bias [M, 1, H] for x ",
                x.sizes(), ", got ", w.sizes(), " and ", b.sizes());
    fan_in = w.size(2);
  }
  for (const Tensor& tensor : t)
    TORCH_CHECK(tensor.scalar_type() == at::kFloat, "icil::", op, ": float32 tensors expected, got ", tensor.scalar_type());
}

// Whether every layer runs our loops (none of the layer ops would call torch's products).
bool fused_shapes(const variable_list& t) {
  const int64_t members = t[0].size(0), rows = t[0].size(1), k = t[0].size(2);
  const int64_t h1 = t[1].size(2), h2 = t[3].size(2), out = t[5].size(2);
  if (dense_torch_shape(rows, k, h1) || dense_torch_shape(rows, h1, h2)) return false;
  if (out > kMaxOut) return !dense_torch_shape(rows, h2, out);
  return kHasForward && h2 <= kMaxChain && rows <= kMaxChain && !narrow_torch_shape(members, rows, h2, out);
}

template <Hidden H>
struct Activate {
  float operator()(float v) const {
    if constexpr (H == Hidden::kElu) return elu(v);
    return relu(v);
  }
};

// One member's last layer: out [N, O] = h2 [N, H2] @ w [H2, O] + b [O].
void last_forward_member(const float* h2, const float* w, const float* b, float* out, int64_t rows, int64_t width,
                         int64_t o) {
  switch (o) {
    case 1: forward_rows<1>(h2, w, b, out, rows, width); break;
    case 2: forward_rows<2>(h2, w, b, out, rows, width); break;
    case 3: forward_rows<3>(h2, w, b, out, rows, width); break;
    case 4: forward_rows<4>(h2, w, b, out, rows, width); break;
    default: affine_member(h2, w, b, out, rows, width, o, [](float v) { return v; }); break;
  }
}

// One member's last-layer gradients from g [N, O]: dw [H2, O] where set, and where dx is set its
// input gradient dh2 [N, H2], or for an ELU network (db set) dz2 = dh2 * elu'(h2) [N, H2] and
// db [H2] the sum of its rows (elu_dz_member's arithmetic) as the loops produce dh2; wt a scratch
// of H2 * O floats.
void last_backward_member(const float* h2, const float* w, const float* g, float* dw, float* dx, float* db,
                          float* wt, int64_t rows, int64_t width, int64_t o) {
  if (o > kMaxOut) {
    member_grads(h2, w, g, dw, db ? nullptr : dx, wt, rows, width, o);
    if (db && dx) elu_input_grad_member(g, w, h2, dx, db, wt, rows, width, o);
    return;
  }
  auto narrow = [&](auto out) {
    constexpr int O = decltype(out)::value;
    if (dw) weight_grad<O>(h2, g, dw, rows, width);
    if (!dx) return;
    transpose_narrow<O>(w, wt, width);
    if (db)
      input_grad_elu<O>(g, wt, h2, dx, db, rows, width);
    else
      input_grad<O>(g, wt, dx, rows, width);
  };
  switch (o) {
    case 1: narrow(std::integral_constant<int, 1>{}); break;
    case 2: narrow(std::integral_constant<int, 2>{}); break;
    case 3: narrow(std::integral_constant<int, 3>{}); break;
    default: narrow(std::integral_constant<int, 4>{}); break;
  }
}

struct Shapes {
  int64_t members, rows, k, h1, h2, out;
  explicit Shapes(const variable_list& t)
      : members(t[0].size(0)), rows(t[0].size(1)), k(t[0].size(2)), h1(t[1].size(2)), h2(t[3].size(2)),
        out(t[5].size(2)) {}
};

// {h1, h2, out} for contiguous t = {x, w1, b1, w2, b2, w3, b3}, member by member.
template <Hidden H>
std::array<Tensor, 3> network_forward(const variable_list& t) {
  const Shapes s(t);
  Tensor h1 = at::empty({s.members, s.rows, s.h1}, t[0].options());
  Tensor h2 = at::empty({s.members, s.rows, s.h2}, t[0].options());
  Tensor out = at::empty({s.members, s.rows, s.out}, t[0].options());
  std::array<const float*, 7> p;
  for (int i = 0; i < 7; ++i) p[i] = t[i].const_data_ptr<float>();
  float *h1p = h1.mutable_data_ptr<float>(), *h2p = h2.mutable_data_ptr<float>(), *op = out.mutable_data_ptr<float>();
  at::parallel_for(0, s.members, 1, [&](int64_t begin, int64_t end) {
    for (int64_t m = begin; m < end; ++m) {
      float* h1m = h1p + m * s.rows * s.h1;
      float* h2m = h2p + m * s.rows * s.h2;
      affine_member(p[0] + m * s.rows * s.k, p[1] + m * s.k * s.h1, p[2] + m * s.h1, h1m, s.rows, s.k, s.h1,
                    Activate<H>{});
      affine_member(h1m, p[3] + m * s.h1 * s.h2, p[4] + m * s.h2, h2m, s.rows, s.h1, s.h2, Activate<H>{});
      last_forward_member(h2m, p[5] + m * s.h2 * s.out, p[6] + m * s.out, op + m * s.rows * s.out, s.rows, s.h2,
                          s.out);
    }
  });
  return {h1, h2, out};
}

// ReLU's backward (threshold_backward's loop): dz [n] = g where y > 0, else 0.
void relu_dz(const float* g, const float* y, float* dz, int64_t n) {
  for (int64_t i = 0; i < n; ++i) dz[i] = relu_grad(g[i], y[i]);
}

// Whether g is a broadcast (a stride of 0, as the gradient of a sum arrives): on one, torch's
// products may sum in another order than on its contiguous copy; on a slice (a cat's gradient)
// they sum as on the copy (tests/test_dense_mlp.py compares).
bool broadcast(const Tensor& g) {
  for (int64_t d = 0; d < g.dim(); ++d)
    if (g.stride(d) == 0 && g.size(d) > 1) return true;
  return false;
}

// The seven gradients (undefined where not needed) from the upstream gradient g [M, N, O]. The
// layer ops' backward calls torch's products on a g that is not contiguous: on a broadcast g the
// last layer's backward here is those products too, and a slice is copied for the loops.
template <Hidden H>
variable_list network_backward(const variable_list& t, const Tensor& h1, const Tensor& h2, const Tensor& g_in,
                               const std::array<bool, 7>& need) {
  const bool torch_last = broadcast(g_in);
  const Tensor g = torch_last ? g_in : g_in.contiguous();
  const Shapes s(t);
  variable_list grads(7);
  for (int i = 0; i < 7; ++i)
    if (need[i] && (i == 0 || i % 2 == 1) && !(i == 5 && torch_last))
      grads[i] = at::empty_like(t[i]);  // x and weights; biases (and w3 from torch's product) below
  const bool need_dh1 = need[0] || need[1] || need[2];
  const bool need_dh2 = need_dh1 || need[3] || need[4];
  // ELU's biases are summed row by row in the loop; ReLU's with torch from the whole dz, as
  // dense_relu's backward (baddbmm's) does.
  constexpr bool kElu = H == Hidden::kElu;
  if (kElu) {
    if (need[2]) grads[2] = at::empty_like(t[2]);
    if (need[4]) grads[4] = at::empty_like(t[4]);
  }
  Tensor dz1_all, dz2_all;
  if (!kElu) {
    if (need[2]) dz1_all = at::empty_like(h1);
    if (need[4]) dz2_all = at::empty_like(h2);
  }
  std::array<const float*, 7> p;
  for (int i = 0; i < 7; ++i) p[i] = t[i].const_data_ptr<float>();
  std::array<float*, 7> d{};
  for (int i = 0; i < 7; ++i) d[i] = grads[i].defined() ? grads[i].mutable_data_ptr<float>() : nullptr;
  Tensor dh2_all;  // the last layer's input gradient from torch's product (broadcast g)
  if (torch_last) {
    if (need_dh2) dh2_all = g.bmm(t[5].transpose(1, 2));
    if (need[5]) grads[5] = h2.transpose(1, 2).bmm(g);
  }
  const float* dh2p = dh2_all.defined() ? dh2_all.const_data_ptr<float>() : nullptr;
  const float *h1p = h1.const_data_ptr<float>(), *h2p = h2.const_data_ptr<float>();
  const float* gp = torch_last ? nullptr : g.const_data_ptr<float>();
  float* dz1p = dz1_all.defined() ? dz1_all.mutable_data_ptr<float>() : nullptr;
  float* dz2p = dz2_all.defined() ? dz2_all.mutable_data_ptr<float>() : nullptr;
  at::parallel_for(0, s.members, 1, [&](int64_t begin, int64_t end) {
    const int64_t widest = std::max({s.k, s.h1, s.h2, s.out});
    // An ELU network's input gradients go on through elu' of the layer below as the loops produce
    // them (into dz, with the bias sums); a ReLU network's go to dh, then through relu'.
    std::vector<float> dh2(kElu ? 0 : s.rows * s.h2), dh1(kElu ? 0 : s.rows * s.h1), dz2(s.rows * s.h2),
        dz1(s.rows * s.h1), wt(widest * widest), sums(std::max(s.h1, s.h2));
    for (int64_t m = begin; m < end; ++m) {
      const float* xm = p[0] + m * s.rows * s.k;
      const float* h1m = h1p + m * s.rows * s.h1;
      const float* h2m = h2p + m * s.rows * s.h2;
      const float* w1m = p[1] + m * s.k * s.h1;
      const float* w2m = p[3] + m * s.h1 * s.h2;
      auto at_member = [m](float* base, int64_t size) { return base ? base + m * size : nullptr; };
      float* dz2m = dz2p ? dz2p + m * s.rows * s.h2 : dz2.data();
      float* dz1m = dz1p ? dz1p + m * s.rows * s.h1 : dz1.data();
      float* db2m = d[4] ? d[4] + m * s.h2 : sums.data();  // ELU's bias sums (a scratch where not asked)
      float* db1m = d[2] ? d[2] + m * s.h1 : sums.data();
      if (!torch_last)
        last_backward_member(h2m, p[5] + m * s.h2 * s.out, gp + m * s.rows * s.out, at_member(d[5], s.h2 * s.out),
                             need_dh2 ? (kElu ? dz2m : dh2.data()) : nullptr, kElu ? db2m : nullptr, wt.data(), s.rows,
                             s.h2, s.out);
      if (!need_dh2) continue;
      const float* dh2m = torch_last ? dh2p + m * s.rows * s.h2 : dh2.data();
      if (!kElu)
        relu_dz(dh2m, h2m, dz2m, s.rows * s.h2);
      else if (torch_last)
        elu_dz_member(dh2m, h2m, dz2m, db2m, s.rows, s.h2);
      member_grads(h1m, w2m, dz2m, at_member(d[3], s.h1 * s.h2), kElu || !need_dh1 ? nullptr : dh1.data(), wt.data(),
                   s.rows, s.h1, s.h2);
      if (!need_dh1) continue;
      if (kElu)
        elu_input_grad_member(dz2m, w2m, h1m, dz1m, db1m, wt.data(), s.rows, s.h1, s.h2);
      else
        relu_dz(dh1.data(), h1m, dz1m, s.rows * s.h1);
      member_grads(xm, w1m, dz1m, at_member(d[1], s.k * s.h1), at_member(d[0], s.rows * s.k), wt.data(), s.rows, s.k,
                   s.h1);
    }
  });
  const auto bias_sum = [](const Tensor& dz, const Tensor& bias) { return at::sum_to(dz, bias.sizes()); };
  if (need[6]) grads[6] = bias_sum(g_in, t[6]);  // as narrow_linear's and dense_linear's backward (on g as it came)
  if (!kElu) {
    if (need[4]) grads[4] = bias_sum(dz2_all, t[4]);
    if (need[2]) grads[2] = bias_sum(dz1_all, t[2]);
  }
  return grads;
}

template <Hidden H>
class Network : public torch::autograd::Function<Network<H>> {
 public:
  static Tensor forward(AutogradContext* ctx, const Tensor& x, const Tensor& w1, const Tensor& b1, const Tensor& w2,
                        const Tensor& b2, const Tensor& w3, const Tensor& b3) {
    ctx->save_for_backward({x, w1, b1, w2, b2, w3, b3});
    variable_list t{x, w1, b1, w2, b2, w3, b3};
    for (Tensor& tensor : t) tensor = tensor.contiguous();
    auto [h1, h2, out] = network_forward<H>(t);
    ctx->saved_data["h1"] = h1;
    ctx->saved_data["h2"] = h2;
    return out;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list saved = ctx->get_saved_variables();
    std::array<bool, 7> need;
    for (int i = 0; i < 7; ++i) need[i] = ctx->needs_input_grad(i);
    const Tensor& g = grads[0];
    if (at::GradMode::is_enabled()) return recomputed_grads(saved, g, need);
    variable_list t = saved;
    for (Tensor& tensor : t) tensor = tensor.contiguous();
    return network_backward<H>(t, ctx->saved_data["h1"].toTensor(), ctx->saved_data["h2"].toTensor(), g, need);
  }

 private:
  // create_graph (second derivatives, e.g. ValueDICE's gradient penalty): the layer ops'
  // composition, recomputed from the saved inputs and differentiated, so that the gradients and
  // their graph are exactly the layer ops'.
  static variable_list recomputed_grads(const variable_list& saved, const Tensor& g, const std::array<bool, 7>& need) {
    const bool create_graph = at::GradMode::is_enabled();
    at::AutoGradMode enable(true);
    const Tensor out = composed(H, saved);
    variable_list inputs;
    for (int i = 0; i < 7; ++i)
      if (need[i]) inputs.push_back(saved[i]);
    const variable_list found = torch::autograd::grad({out}, inputs, {g}, /*retain_graph=*/create_graph, create_graph,
                                                      /*allow_unused=*/true);
    variable_list grads(7);
    for (int i = 0, j = 0; i < 7; ++i)
      if (need[i]) grads[i] = found[j++];
    return grads;
  }
};

template <Hidden H>
Tensor network(const Tensor& x, const Tensor& w1, const Tensor& b1, const Tensor& w2, const Tensor& b2,
               const Tensor& w3, const Tensor& b3) {
  const variable_list t{x, w1, b1, w2, b2, w3, b3};
  check_network_shapes(t, H == Hidden::kElu ? "mlp_elu" : "mlp_relu");
  if (!fused_shapes(t)) return composed(H, t);
  return Network<H>::apply(x, w1, b1, w2, b2, w3, b3);
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(icil, m) {
  m.def("mlp_elu(Tensor x, Tensor w1, Tensor b1, Tensor w2, Tensor b2, Tensor w3, Tensor b3) -> Tensor");
  m.def("mlp_relu(Tensor x, Tensor w1, Tensor b1, Tensor w2, Tensor b2, Tensor w3, Tensor b3) -> Tensor");
}

TORCH_LIBRARY_IMPL(icil, CompositeImplicitAutograd, m) {
  m.impl("mlp_elu", network<Hidden::kElu>);
  m.impl("mlp_relu", network<Hidden::kRelu>);
}
