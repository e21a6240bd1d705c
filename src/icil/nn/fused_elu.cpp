// Fused bias + ELU for member-batched layers: y = elu(z + bias), one pass forward, one backward.
//
// torch's ELU evaluates expm1 through SLEEF (about 7x the cost of exp here) and its backward
// evaluates it again; with the bias add of baddbmm that is four memory passes per hidden layer.
// This op reads z once and writes y once; the backward reads the incoming gradient and y once.
//
// exp is our own (Cephes-style range reduction and polynomial) in plain IEEE single precision,
// compiled with -ffp-contract=off and without -ffast-math: each element is the same sequence of
// correctly rounded operations whatever the vector width the compiler picks, so results do not
// depend on the CPU's vector extensions.
//
// ELU(x) = x for x > 0, exp(x) - 1 otherwise (alpha = 1). Its derivative is 1 for x > 0 and
// exp(x) = ELU(x) + 1 otherwise, so the backward needs only y: dz = g * (min(y, 0) + 1).
#include <ATen/ATen.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <bit>
#include <cmath>
#include <cstdint>
#include <tuple>

namespace {

using at::Tensor;

// exp(x) for x <= 0 (NaN stays NaN); below -87 returns exp(-87), which ELU turns into -1 anyway.
inline float exp_nonpositive(float x) {
  constexpr float kLog2e = 1.44269504088896341f;
  constexpr float kRound = 12582912.0f;  // 1.5 * 2^23: adding it rounds to the nearest integer
  constexpr float kLn2Hi = 0.693359375f;  // ln 2 split in two (Cephes): kLn2Hi * n is exact
  constexpr float kLn2Lo = -2.12194440e-4f;
  x = x < -87.0f ? -87.0f : x;
  const float shifted = std::fma(x, kLog2e, kRound);
  const float n = shifted - kRound;  // round(x / ln 2), in [-126, 0]
  const float r = std::fma(n, -kLn2Lo, std::fma(n, -kLn2Hi, x));  // x - n ln 2, |r| <= ln 2 / 2
  float p = 1.9875691500e-4f;
  p = std::fma(p, r, 1.3981999507e-3f);
  p = std::fma(p, r, 8.3334519073e-3f);
  p = std::fma(p, r, 4.1665795894e-2f);
  p = std::fma(p, r, 1.6666665459e-1f);
  p = std::fma(p, r, 5.0000001201e-1f);
  p = std::fma(p, r * r, r) + 1.0f;
  // 2^n from the integer that sits in the low mantissa bits of `shifted`.
  const int32_t exponent = std::bit_cast<int32_t>(shifted) - std::bit_cast<int32_t>(kRound);
  return p * std::bit_cast<float>((exponent + 127) << 23);
}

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
        const float x = zr[h] + b[h];
        const float e = exp_nonpositive(x > 0.0f ? 0.0f : x);
        yr[h] = x > 0.0f ? x : e - 1.0f;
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
  Tensor dbias = at::zeros({members, 1, width}, y.options());
  const float* __restrict__ gp = grad.const_data_ptr<float>();
  const float* __restrict__ yp = y.const_data_ptr<float>();
  float* __restrict__ dp = dz.mutable_data_ptr<float>();
  float* __restrict__ bp = dbias.mutable_data_ptr<float>();
  for (int64_t m = 0; m < members; ++m) {
    float* __restrict__ db = bp + m * width;
    for (int64_t i = 0; i < rows; ++i) {
      const int64_t row = (m * rows + i) * width;
      for (int64_t h = 0; h < width; ++h) {
        const float slope = (yp[row + h] > 0.0f ? 0.0f : yp[row + h]) + 1.0f;
        const float d = gp[row + h] * slope;
        dp[row + h] = d;
        db[h] += d;
      }
    }
  }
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

}  // namespace

TORCH_LIBRARY(icil, m) { m.def("bias_elu(Tensor z, Tensor bias) -> Tensor"); }

TORCH_LIBRARY_IMPL(icil, CompositeImplicitAutograd, m) { m.impl("bias_elu", bias_elu); }
