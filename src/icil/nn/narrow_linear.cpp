// Member-batched affine map to a narrow output (at most 4 features): out = x @ weight + bias.
//
// A network's last layer (2 to 4 action logits, one energy or MINE score) is a matrix product
// whose output has 1 to 4 columns, a shape on which MKL's batched sgemm runs far below its speed
// for square ones, forward and backward. This op computes the forward with the rows in the lanes
// of a vector (AVX-512; without it the forward is torch's baddbmm) and the backward with loops
// that vectorise over the wide side (member_kernels.h).
//
// The loops reproduce MKL's results bit for bit: for every shape these networks use, MKL
// computes each output element as one chain of fused multiply-adds over the contraction index in
// ascending order, starting from zero, and baddbmm adds the bias after it; so do these loops,
// with std::fma and -ffp-contract=off (tests/test_narrow_linear.py checks the bits against torch).
#include "member_kernels.h"

#include <ATen/ATen.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <immintrin.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

using at::Tensor;
using namespace icil::kernels;

// Every member's forward through forward_rows (AVX-512 only: without it the op calls baddbmm).
template <int O>
Tensor forward_members(const Tensor& x, const Tensor& w, const Tensor& b) {
  const int64_t members = x.size(0), rows = x.size(1), width = x.size(2);
  Tensor out = at::empty({members, rows, O}, x.options());
  const float* xp = x.const_data_ptr<float>();
  const float* wp = w.const_data_ptr<float>();
  const float* bp = b.const_data_ptr<float>();
  float* op = out.mutable_data_ptr<float>();
  for (int64_t m = 0; m < members; ++m)
    forward_rows<O>(xp + m * rows * width, wp + m * width * O, bp + m * O, op + m * rows * O, rows, width);
  return out;
}

template <int O>
void backward_members(const Tensor& x, const Tensor& w, const Tensor& g, Tensor* dx, Tensor* dw) {
  const int64_t members = x.size(0), rows = x.size(1), width = x.size(2);
  const float* xp = x.const_data_ptr<float>();
  const float* wp = w.const_data_ptr<float>();
  const float* gp = g.const_data_ptr<float>();
  float* dwp = dw ? dw->mutable_data_ptr<float>() : nullptr;
  float* dxp = dx ? dx->mutable_data_ptr<float>() : nullptr;
  std::vector<float> wt(O * width);
  for (int64_t m = 0; m < members; ++m) {
    const float* gm = gp + m * rows * O;
    if (dwp) weight_grad<O>(xp + m * rows * width, gm, dwp + m * width * O, rows, width);
    if (dxp) {
      const float* wm = wp + m * width * O;
      transpose_narrow<O>(wm, wt.data(), width);
      input_grad<O>(gm, wt.data(), dxp + m * rows * width, rows, width);
    }
  }
}

void check_shapes(const Tensor& x, const Tensor& w, const Tensor& b) {
  TORCH_CHECK(x.scalar_type() == at::kFloat && w.scalar_type() == at::kFloat && b.scalar_type() == at::kFloat,
              "icil::narrow_linear: float32 tensors expected");
  TORCH_CHECK(x.dim() == 3 && w.dim() == 3 && b.dim() == 3 && w.size(0) == x.size(0) && w.size(1) == x.size(2) &&
                  w.size(2) >= 1 && w.size(2) <= kMaxOut && b.size(0) == x.size(0) && b.size(1) == 1 && b.size(2) == w.size(2),
              "icil::narrow_linear: x [M, N, K], weight [M, K, O <= ", kMaxOut, "] and bias [M, 1, O] expected, got ",
              x.sizes(), ", ", w.sizes(), " and ", b.sizes());
}

class NarrowLinear : public torch::autograd::Function<NarrowLinear> {
 public:
  static Tensor forward(torch::autograd::AutogradContext* ctx, const Tensor& x, const Tensor& w, const Tensor& b) {
    check_shapes(x, w, b);
    ctx->save_for_backward({x, w});
    if (!kHasForward || x.size(2) > kMaxChain || narrow_torch_path(x, w)) return at::baddbmm(b, x, w);
    const Tensor xc = x.contiguous(), wc = w.contiguous(), bc = b.contiguous();
    switch (w.size(2)) {
      case 1: return forward_members<1>(xc, wc, bc);
      case 2: return forward_members<2>(xc, wc, bc);
      case 3: return forward_members<3>(xc, wc, bc);
      default: return forward_members<4>(xc, wc, bc);
    }
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const Tensor& x = saved[0];
    const Tensor& w = saved[1];
    const Tensor& grad = grads[0];
    const std::array<int64_t, 3> bias_shape{w.size(0), 1, w.size(2)};
    const Tensor db = ctx->needs_input_grad(2) ? at::sum_to(grad, at::IntArrayRef(bias_shape))
                                               : Tensor();  // as baddbmm's backward
    if (at::GradMode::is_enabled() || !grad.is_contiguous() || x.size(1) > kMaxChain || narrow_torch_path(x, w)) {
      // create_graph, an expanded gradient (on which torch's bmm may take another path), a
      // contraction over more than kMaxChain rows, or tiny matrices: baddbmm's own backward
      // formulas, in differentiable ops (the loops below give the same bits where they apply).
      Tensor dx = ctx->needs_input_grad(0) ? grad.bmm(w.transpose(1, 2)) : Tensor();
      Tensor dw = ctx->needs_input_grad(1) ? x.transpose(1, 2).bmm(grad) : Tensor();
      return {dx, dw, db};
    }
    const Tensor& g = grad;
    const Tensor xc = x.contiguous();
    const Tensor wc = w.contiguous();
    Tensor dw = ctx->needs_input_grad(1) ? at::empty_like(wc) : Tensor();
    Tensor dx = ctx->needs_input_grad(0) ? at::empty_like(xc) : Tensor();
    Tensor* dxp = dx.defined() ? &dx : nullptr;
    Tensor* dwp = dw.defined() ? &dw : nullptr;
    switch (w.size(2)) {
      case 1: backward_members<1>(xc, wc, g, dxp, dwp); break;
      case 2: backward_members<2>(xc, wc, g, dxp, dwp); break;
      case 3: backward_members<3>(xc, wc, g, dxp, dwp); break;
      case 4: backward_members<4>(xc, wc, g, dxp, dwp); break;
      default: TORCH_CHECK(false, "icil::narrow_linear: 1 to ", kMaxOut, " output features expected");
    }
    return {dx, dw, db};
  }
};

Tensor narrow_linear(const Tensor& x, const Tensor& w, const Tensor& b) { return NarrowLinear::apply(x, w, b); }

}  // namespace

TORCH_LIBRARY_FRAGMENT(icil, m) { m.def("narrow_linear(Tensor x, Tensor weight, Tensor bias) -> Tensor"); }

TORCH_LIBRARY_IMPL(icil, CompositeImplicitAutograd, m) { m.impl("narrow_linear", narrow_linear); }
