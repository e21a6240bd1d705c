// Dense layers of member-batched networks (float32, ELU with alpha = 1):
// - bias_elu(z, bias) = elu(z + bias): one memory pass forward, one backward;
// - dense_elu(x, weight, bias) = elu(x @ weight + bias): the whole hidden layer, member by member,
//   so that a member's pre-activations and gradients stay in the core's cache between the matrix
//   products and the activation (torch's bmm + bias_elu write and re-read them in memory);
// - dense_relu(x, weight, bias) = relu(baddbmm(bias, x, weight)), the same for ReLU layers;
// - dense_linear(x, weight, bias) = baddbmm(bias, x, weight), a last layer without activation.
//
// torch's ELU evaluates expm1 through SLEEF (about 7x the cost of exp here) and its backward
// evaluates it again; with the bias add of baddbmm that is four memory passes per hidden layer.
//
// exp is our own (member_kernels.h: Cephes-style range reduction and polynomial) in plain IEEE single precision,
// compiled with -ffp-contract=off and without -ffast-math: each element is the same sequence of
// correctly rounded operations whatever the vector width the compiler picks, so results do not
// depend on the CPU's vector extensions.
//
// ELU(x) = x for x > 0, exp(x) - 1 otherwise (alpha = 1). Its derivative is 1 for x > 0 and
// exp(x) = ELU(x) + 1 otherwise, so the backward needs only y: dz = g * (min(y, 0) + 1).
//
// The dense ops' matrix products reproduce MKL's (torch's bmm) bit for bit: for these shapes MKL
// computes each output element as one chain of fused multiply-adds over the contraction index in
// ascending order, starting from zero (see narrow_linear.cpp), and so does the register-tiled loop
// of member_kernels.h; their results are therefore torch's, forward and backward (tests/test_dense_layers.py
// checks the bits). Shapes on which torch does not call MKL's sgemm, or on which MKL may split
// the chain, run torch's products themselves.
#include "member_kernels.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <bit>
#include <cmath>
#include <cstdint>
#include <tuple>
#include <vector>

namespace {

using at::Tensor;
using namespace icil::kernels;

void check_shapes(const Tensor& z, const Tensor& bias) {
  TORCH_CHECK(z.scalar_type() == at::kFloat && bias.scalar_type() == at::kFloat,
              "icil::bias_elu: float32 tensors expected, got ", z.scalar_type(), " and ", bias.scalar_type());
  TORCH_CHECK(z.dim() == 3 && bias.dim() == 3 && bias.size(0) == z.size(0) && bias.size(1) == 1 &&
                  bias.size(2) == z.size(2),
              "icil::bias_elu: z [M, N, H] and bias [M, 1, H] expected, got ", z.sizes(), " and ", bias.sizes());
}

// y[m, i, h] = elu(z[m, i, h] + bias[m, 0, h]).
Tensor bias_elu_forward(const Tensor& z_in, const Tensor& bias_in) {
  check_shapes(z_in, bias_in);
  const Tensor z = z_in.contiguous();
  const Tensor bias = bias_in.contiguous();
  Tensor y = at::empty_like(z);
  const int64_t members = z.size(0), rows = z.size(1), width = z.size(2);
  const float* __restrict__ zp = z.const_data_ptr<float>();
  const float* __restrict__ bp = bias.const_data_ptr<float>();
  float* __restrict__ yp = y.mutable_data_ptr<float>();
  for (int64_t m = 0; m < members; ++m) {
    const float* __restrict__ b = bp + m * width;
    for (int64_t i = 0; i < rows; ++i) {
      const float* __restrict__ zr = zp + (m * rows + i) * width;
      float* __restrict__ yr = yp + (m * rows + i) * width;
      for (int64_t h = 0; h < width; ++h) {
        yr[h] = elu(zr[h] + b[h]);
      }
    }
  }
  return y;
}

// dz = g * (min(y, 0) + 1), with min propagating NaN like torch.clamp_max; dbias[m, 0, h] = the sum
// of dz[m, :, h], accumulated row by row.
std::tuple<Tensor, Tensor> elu_backward_from_output(const Tensor& grad_in, const Tensor& y) {
  const Tensor grad = grad_in.contiguous();
  Tensor dz = at::empty_like(y);
  const int64_t members = y.size(0), rows = y.size(1), width = y.size(2);
  Tensor dbias = at::empty({members, 1, width}, y.options());
  const float* gp = grad.const_data_ptr<float>();
  const float* yp = y.const_data_ptr<float>();
  float* dp = dz.mutable_data_ptr<float>();
  float* bp = dbias.mutable_data_ptr<float>();
  for (int64_t m = 0; m < members; ++m)
    elu_dz_member(gp + m * rows * width, yp + m * rows * width, dp + m * rows * width, bp + m * width, rows, width);
  return {dz, dbias};
}

class BiasELU : public torch::autograd::Function<BiasELU> {
 public:
  static Tensor forward(torch::autograd::AutogradContext* ctx, const Tensor& z, const Tensor& bias) {
    Tensor y = bias_elu_forward(z, bias);
    ctx->save_for_backward({y});
    return y;
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const Tensor y = ctx->get_saved_variables()[0];
    if (at::GradMode::is_enabled()) {
      // create_graph: the same formula in differentiable ops, so that second derivatives flow
      // through y (dz rounds the same; the bias sum may round differently from the loop's).
      const Tensor dz = grads[0] * (y.clamp_max(0) + 1);
      return {dz, dz.sum(1, /*keepdim=*/true)};
    }
    auto [dz, dbias] = elu_backward_from_output(grads[0], y);
    return {dz, dbias};
  }
};

Tensor bias_elu(const Tensor& z, const Tensor& bias) { return BiasELU::apply(z, bias); }

void check_dense_shapes(const Tensor& x, const Tensor& w, const Tensor& b, const char* op) {
  TORCH_CHECK(x.scalar_type() == at::kFloat && w.scalar_type() == at::kFloat && b.scalar_type() == at::kFloat,
              "icil::", op, ": float32 tensors expected");
  TORCH_CHECK(x.dim() == 3 && w.dim() == 3 && b.dim() == 3 && w.size(0) == x.size(0) && w.size(1) == x.size(2) &&
                  b.size(0) == x.size(0) && b.size(1) == 1 && b.size(2) == w.size(2),
              "icil::", op, ": x [M, N, K], weight [M, K, H] and bias [M, 1, H] expected, got ", x.sizes(), ", ",
              w.sizes(), " and ", b.sizes());
}

// ---- dense_elu: the matrix product and the activation of one hidden layer, member by member ----

// y[m] = act(x[m] @ w[m] + b[m]) for x [M, N, K], w [M, K, H], b [M, 1, H] (contiguous): the chain,
// then the bias added (baddbmm's rounding), then the activation, member by member while in cache.
template <typename Activation>
Tensor affine_forward(const Tensor& x, const Tensor& w, const Tensor& b, Activation act) {
  const int64_t members = x.size(0), rows = x.size(1), depth = x.size(2), width = w.size(2);
  Tensor y = at::empty({members, rows, width}, x.options());
  const float* xp = x.const_data_ptr<float>();
  const float* wp = w.const_data_ptr<float>();
  const float* bp = b.const_data_ptr<float>();
  float* yp = y.mutable_data_ptr<float>();
  at::parallel_for(0, members, 1, [&](int64_t begin, int64_t end) {
    for (int64_t m = begin; m < end; ++m)
      affine_member(xp + m * rows * depth, wp + m * depth * width, bp + m * width, yp + m * rows * width, rows, depth,
                    width, act);
  });
  return y;
}

Tensor dense_elu_forward(const Tensor& x, const Tensor& w, const Tensor& b) {
  return affine_forward(x, w, b, [](float v) { return elu(v); });
}

// From the incoming gradient g [M, N, H], per member: dz = g * elu'(.), db = the sum of dz's rows
// (row by row), dw = x^T @ dz (chain over rows), dx = dz @ w^T (chain over H); each only if asked.
std::vector<Tensor> dense_elu_backward(const Tensor& g_in, const Tensor& x, const Tensor& w, const Tensor& y,
                                       bool need_x, bool need_w, bool need_b) {
  const Tensor g = g_in.contiguous();
  const int64_t members = x.size(0), rows = x.size(1), depth = x.size(2), width = w.size(2);
  Tensor dx = need_x ? at::empty_like(x) : Tensor();
  Tensor dw = need_w ? at::empty_like(w) : Tensor();
  Tensor db = need_b ? at::empty({members, 1, width}, x.options()) : Tensor();
  const float* gp = g.const_data_ptr<float>();
  const float* xp = x.const_data_ptr<float>();
  const float* wp = w.const_data_ptr<float>();
  const float* yp = y.const_data_ptr<float>();
  at::parallel_for(0, members, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> dz(rows * width), wt(need_x ? width * depth : 0), sums(width);
    for (int64_t m = begin; m < end; ++m) {
      const float* __restrict__ gm = gp + m * rows * width;
      const float* __restrict__ ym = yp + m * rows * width;
      float* __restrict__ dzm = dz.data();
      float* __restrict__ dbm = need_b ? db.mutable_data_ptr<float>() + m * width : sums.data();
      elu_dz_member(gm, ym, dzm, dbm, rows, width);
      member_grads(xp + m * rows * depth, wp + m * depth * width, dzm,
                   need_w ? dw.mutable_data_ptr<float>() + m * depth * width : nullptr,
                   need_x ? dx.mutable_data_ptr<float>() + m * rows * depth : nullptr, wt.data(), rows, depth, width);
    }
  });
  return {dx, dw, db};
}

// y = forward(x, w, b) on contiguous inputs; saves (x, w, y) for the backward.
template <typename Forward>
Tensor forward_saving_output(torch::autograd::AutogradContext* ctx, const Tensor& x, const Tensor& w, const Tensor& b,
                             Forward forward) {
  Tensor y = forward(x.contiguous(), w.contiguous(), b.contiguous());
  ctx->save_for_backward({x, w, y});
  return y;
}

class DenseELU : public torch::autograd::Function<DenseELU> {
 public:
  static Tensor forward(torch::autograd::AutogradContext* ctx, const Tensor& x, const Tensor& w, const Tensor& b) {
    return forward_saving_output(ctx, x, w, b, dense_elu_forward);
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const Tensor &x = saved[0], &w = saved[1], &y = saved[2];
    if (at::GradMode::is_enabled()) {
      // create_graph: the formulas of bmm's backward and bias_elu's, in differentiable ops (the
      // same ops, so the same bits, as bmm + bias_elu would give), so that second derivatives flow.
      const Tensor dz = grads[0] * (y.clamp_max(0) + 1);
      return {dz.bmm(w.transpose(1, 2)), x.transpose(1, 2).bmm(dz), dz.sum(1, /*keepdim=*/true)};
    }
    return dense_elu_backward(grads[0], x.contiguous(), w.contiguous(), y, ctx->needs_input_grad(0),
                              ctx->needs_input_grad(1), ctx->needs_input_grad(2));
  }
};

Tensor dense_elu(const Tensor& x, const Tensor& w, const Tensor& b) {
  check_dense_shapes(x, w, b, "dense_elu");
  if (dense_torch_path(x, w)) return BiasELU::apply(at::bmm(x, w), b);
  return DenseELU::apply(x, w, b);
}

// ---- dense_linear: a network's last layer without activation, as baddbmm ----

Tensor dense_linear_forward(const Tensor& x, const Tensor& w, const Tensor& b) {
  return affine_forward(x, w, b, [](float v) { return v; });
}

// dw = x^T @ g and dx = g @ w^T per member (g contiguous), each only if asked.
std::tuple<Tensor, Tensor> linear_backward(const Tensor& g, const Tensor& x, const Tensor& w, bool need_x,
                                           bool need_w) {
  const int64_t members = x.size(0), rows = x.size(1), depth = x.size(2), width = w.size(2);
  Tensor dx = need_x ? at::empty_like(x) : Tensor();
  Tensor dw = need_w ? at::empty_like(w) : Tensor();
  const float* gp = g.const_data_ptr<float>();
  const float* xp = x.const_data_ptr<float>();
  const float* wp = w.const_data_ptr<float>();
  at::parallel_for(0, members, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> wt(need_x ? width * depth : 0);
    for (int64_t m = begin; m < end; ++m)
      member_grads(xp + m * rows * depth, wp + m * depth * width, gp + m * rows * width,
                   need_w ? dw.mutable_data_ptr<float>() + m * depth * width : nullptr,
                   need_x ? dx.mutable_data_ptr<float>() + m * rows * depth : nullptr, wt.data(), rows, depth, width);
  });
  return {dx, dw};
}

// baddbmm's backward from the gradient g of its output: db = g summed to the bias (torch's sum, as
// baddbmm's), dx and dw from the loops, or, with create_graph or an expanded g (on which torch's
// bmm may take another path), baddbmm's own formulas in differentiable ops.
torch::autograd::variable_list affine_backward(torch::autograd::AutogradContext* ctx, const Tensor& g,
                                               const Tensor& x, const Tensor& w) {
  const std::array<int64_t, 3> bias_shape{w.size(0), 1, w.size(2)};
  const Tensor db = ctx->needs_input_grad(2) ? at::sum_to(g, at::IntArrayRef(bias_shape)) : Tensor();
  if (at::GradMode::is_enabled() || !g.is_contiguous())
    return {ctx->needs_input_grad(0) ? g.bmm(w.transpose(1, 2)) : Tensor(),
            ctx->needs_input_grad(1) ? x.transpose(1, 2).bmm(g) : Tensor(), db};
  auto [dx, dw] = linear_backward(g, x.contiguous(), w.contiguous(), ctx->needs_input_grad(0), ctx->needs_input_grad(1));
  return {dx, dw, db};
}

class DenseLinear : public torch::autograd::Function<DenseLinear> {
 public:
  static Tensor forward(torch::autograd::AutogradContext* ctx, const Tensor& x, const Tensor& w, const Tensor& b) {
    ctx->save_for_backward({x, w});
    return dense_linear_forward(x.contiguous(), w.contiguous(), b.contiguous());
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    return affine_backward(ctx, grads[0], saved[0], saved[1]);
  }
};

Tensor dense_linear(const Tensor& x, const Tensor& w, const Tensor& b) {
  check_dense_shapes(x, w, b, "dense_linear");
  if (dense_torch_path(x, w)) return at::baddbmm(b, x, w);
  return DenseLinear::apply(x, w, b);
}

// ---- dense_relu: a hidden layer with ReLU, as baddbmm + torch.relu ----

Tensor dense_relu_forward(const Tensor& x, const Tensor& w, const Tensor& b) {
  return affine_forward(x, w, b, [](float v) { return relu(v); });
}

class DenseReLU : public torch::autograd::Function<DenseReLU> {
 public:
  static Tensor forward(torch::autograd::AutogradContext* ctx, const Tensor& x, const Tensor& w, const Tensor& b) {
    return forward_saving_output(ctx, x, w, b, dense_relu_forward);
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    // relu's backward (torch's threshold_backward: zero where y <= 0), then baddbmm's.
    return affine_backward(ctx, at::threshold_backward(grads[0], saved[2], 0), saved[0], saved[1]);
  }
};

Tensor dense_relu(const Tensor& x, const Tensor& w, const Tensor& b) {
  check_dense_shapes(x, w, b, "dense_relu");
  if (dense_torch_path(x, w)) return at::relu(at::baddbmm(b, x, w));
  return DenseReLU::apply(x, w, b);
}

}  // namespace

TORCH_LIBRARY(icil, m) {
  m.def("bias_elu(Tensor z, Tensor bias) -> Tensor");
  m.def("dense_elu(Tensor x, Tensor weight, Tensor bias) -> Tensor");
  m.def("dense_linear(Tensor x, Tensor weight, Tensor bias) -> Tensor");
  m.def("dense_relu(Tensor x, Tensor weight, Tensor bias) -> Tensor");
}

TORCH_LIBRARY_IMPL(icil, CompositeImplicitAutograd, m) {
  m.impl("bias_elu", bias_elu);
  m.impl("dense_elu", dense_elu);
  m.impl("dense_linear", dense_linear);
  m.impl("dense_relu", dense_relu);
}
