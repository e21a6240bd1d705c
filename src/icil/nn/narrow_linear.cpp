// Member-batched affine map to a narrow output (at most 4 features): out = x @ weight + bias.
//
// A network's last layer (2 to 4 action logits, one energy or MINE score) is a matrix product
// whose output has 1 to 4 columns, a shape on which MKL's batched sgemm runs far below its speed
// for square ones, forward and backward. This op computes the forward with the rows in the lanes
// of a vector (AVX-512; without it the forward is torch's baddbmm) and the backward with loops
// that vectorise over the wide side.
//
// The loops reproduce MKL's results bit for bit: for every shape these networks use, MKL
// computes each output element as one chain of fused multiply-adds over the contraction index in
// ascending order, starting from zero, and baddbmm adds the bias after it; so do these loops,
// with std::fma and -ffp-contract=off (tests/test_narrow_linear.py checks the bits against torch).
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

constexpr int64_t kMaxOut = 4;  // widest output this op takes (wider ones gain nothing)
constexpr int64_t kTile = 64;   // columns of the wide side held in registers at once
// Longest contraction these loops take: up to it MKL sums in one ascending chain (checked up to
// this length); beyond it MKL may split the sum, so the op calls torch's matrix products instead.
constexpr int64_t kMaxChain = 128;

// acc[o][k] += sum over i (ascending) of x[i, k] * g[i, o] for k < cols; inlined, so that a constant
// cols (the full tile) gives fixed-length vector loops.
template <int O>
__attribute__((always_inline)) inline void accumulate(const float* __restrict__ x, const float* __restrict__ g,
                                                      float (&acc)[O][kTile], int64_t rows, int64_t width,
                                                      int64_t cols) {
  for (int64_t i = 0; i < rows; ++i) {
    const float* __restrict__ xr = x + i * width;
    for (int o = 0; o < O; ++o) {
      const float go = g[i * O + o];
      for (int64_t k = 0; k < cols; ++k) acc[o][k] = std::fma(xr[k], go, acc[o][k]);
    }
  }
}

// dweight[k, o] = sum over i (ascending) of x[i, k] * g[i, o]; x [N, K], g [N, O], dweight [K, O].
template <int O>
void weight_grad(const float* __restrict__ x, const float* __restrict__ g, float* __restrict__ dw, int64_t rows,
                 int64_t width) {
  for (int64_t k0 = 0; k0 < width; k0 += kTile) {
    const int64_t cols = std::min(kTile, width - k0);
    float acc[O][kTile] = {};
    if (cols == kTile)
      accumulate<O>(x + k0, g, acc, rows, width, kTile);
    else
      accumulate<O>(x + k0, g, acc, rows, width, cols);
    for (int64_t k = 0; k < cols; ++k)
      for (int o = 0; o < O; ++o) dw[(k0 + k) * O + o] = acc[o][k];
  }
}

// dx[i, k] = sum over o (ascending) of g[i, o] * weight[k, o]; wt is weight transposed [O, K].
template <int O>
void input_grad(const float* __restrict__ g, const float* __restrict__ wt, float* __restrict__ dx, int64_t rows,
                int64_t width) {
  for (int64_t i = 0; i < rows; ++i) {
    float* __restrict__ out = dx + i * width;
    const float g0 = g[i * O];
    for (int64_t k = 0; k < width; ++k) out[k] = std::fma(g0, wt[k], 0.0f);
    for (int o = 1; o < O; ++o) {
      const float go = g[i * O + o];
      const float* __restrict__ wo = wt + o * width;
      for (int64_t k = 0; k < width; ++k) out[k] = std::fma(go, wo[k], out[k]);
    }
  }
}

#if defined(__AVX512F__)
constexpr bool kHasForward = true;

// out[i, o] = (sum over k (ascending) of x[i, k] * weight[k, o]) + bias[o]. The rows go into the 16
// lanes of a vector (gathered at stride K), in groups of kBlocks * 16 rows for independent chains.
template <int O>
void forward_rows(const float* __restrict__ x, const float* __restrict__ w, const float* __restrict__ b,
                  float* __restrict__ out, int64_t rows, int64_t width) {
  constexpr int kBlocks = 4;
  const __m512i stride = _mm512_mullo_epi32(
      _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15), _mm512_set1_epi32(int(width)));
  for (int64_t i0 = 0; i0 < rows; i0 += 16 * kBlocks) {
    __mmask16 mask[kBlocks];
    for (int j = 0; j < kBlocks; ++j) {
      const int64_t left = std::clamp<int64_t>(rows - i0 - 16 * j, 0, 16);
      mask[j] = __mmask16((1u << left) - 1u);
    }
    __m512 acc[kBlocks][O];
    for (int j = 0; j < kBlocks; ++j)
      for (int o = 0; o < O; ++o) acc[j][o] = _mm512_setzero_ps();
    for (int64_t k = 0; k < width; ++k) {
      __m512 col[kBlocks];
      for (int j = 0; j < kBlocks; ++j)
        col[j] = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), mask[j], stride, x + (i0 + 16 * j) * width + k, 4);
      for (int o = 0; o < O; ++o) {
        const __m512 wk = _mm512_set1_ps(w[k * O + o]);
        for (int j = 0; j < kBlocks; ++j) acc[j][o] = _mm512_fmadd_ps(col[j], wk, acc[j][o]);
      }
    }
    for (int j = 0; j < kBlocks; ++j) {
      alignas(64) float lanes[O][16];
      for (int o = 0; o < O; ++o) _mm512_store_ps(lanes[o], _mm512_add_ps(acc[j][o], _mm512_set1_ps(b[o])));
      const int64_t first = i0 + 16 * j;
      const int64_t n = std::clamp<int64_t>(rows - first, 0, 16);
      for (int64_t r = 0; r < n; ++r)
        for (int o = 0; o < O; ++o) out[(first + r) * O + o] = lanes[o][r];
    }
  }
}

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
#else
constexpr bool kHasForward = false;  // without AVX-512 the forward stays torch's baddbmm

template <int O>
Tensor forward_members(const Tensor& x, const Tensor& w, const Tensor& b) {
  return at::baddbmm(b, x, w);
}
#endif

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
      for (int64_t k = 0; k < width; ++k)
        for (int o = 0; o < O; ++o) wt[o * width + k] = wm[k * O + o];
      input_grad<O>(gm, wt.data(), dxp + m * rows * width, rows, width);
    }
  }
}

// Where torch's bmm does not call MKL's batched sgemm, this op calls torch: for matrices whose
// contraction x rows x columns is below 400 torch runs its own loop, and for a single member it
// runs a matrix product whose one-column case is MKL's matrix-vector routine; both round differently.
bool torch_path(const Tensor& x, const Tensor& w) { return x.size(0) == 1 || x.size(1) * x.size(2) * w.size(2) < 400; }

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
    if (!kHasForward || x.size(2) > kMaxChain || torch_path(x, w)) return at::baddbmm(b, x, w);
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
    if (at::GradMode::is_enabled() || !grad.is_contiguous() || x.size(1) > kMaxChain || torch_path(x, w)) {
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
