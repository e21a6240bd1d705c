// Cross entropy of rows of logits on class targets (float32, fewer than 16 classes):
//   cross_entropy_rows(logits [R, C], target [R]) = F.cross_entropy(logits, target, reduction="none"),
// bit for bit, forward and backward.
//
// torch computes it as log_softmax over the last dimension, then nll_loss; on C < 16 classes both
// kernels work row by row in a vector of which only C lanes are used (2 of 16 for CartPole's two
// actions), and the two ops and their backwards are four passes over memory. This op computes the
// same arithmetic with the rows in the 16 lanes of a vector instead, in one pass each way:
//   max = the running vec::maximum over the classes (NaN-propagating, as torch's);
//   sum = exp(x_0 - max) + exp(x_1 - max) + ... in class order, exp being SLEEF's expf16_u10, the
//         function torch's Vectorized<float>::exp calls (exported by libtorch_cpu);
//   out = (x - max) - log(sum), log being SLEEF's logf16_u10;  loss = -out[target];
//   backward from g: gl = -g at the target (0 elsewhere), s = the sum of gl over classes in order,
//   dx = gl - exp(out) * s (torch's log_softmax backward; see kFusedBackward).
// A target equal to ignore_index (-100) gives loss 0 and no gradient, as torch's. Other shapes,
// CPUs without AVX-512 and create_graph run torch's ops (tests/test_cross_entropy.py compares bits).
#include <ATen/ATen.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>

#if defined(__AVX512F__)
#include <immintrin.h>
#include <sleef.h>
#endif

namespace {

using at::Tensor;

constexpr int64_t kIgnoreIndex = -100;  // F.cross_entropy's default
constexpr int64_t kLanes = 16;

Tensor torch_cross_entropy(const Tensor& logits, const Tensor& target) {
  return at::cross_entropy_loss(logits, target, {}, at::Reduction::None, kIgnoreIndex, 0.0);
}

#if defined(__AVX512F__)
constexpr bool kHasRows = true;

// torch's vec::maximum: the larger lane, NaN where either lane is NaN.
inline __m512 maximum(__m512 a, __m512 b) {
  const __m512 larger = _mm512_max_ps(a, b);
  const __mmask16 nan = _mm512_cmp_ps_mask(a, b, _CMP_UNORD_Q);
  return _mm512_mask_mov_ps(larger, nan, _mm512_castsi512_ps(_mm512_set1_epi32(-1)));
}

// Rows [r0, r0 + n) of x [R, C] as C vectors of class values, unused lanes 0.
inline void load_rows(const float* x, int64_t r0, int64_t n, int64_t classes, __m512* columns) {
  const __mmask16 mask = __mmask16((1u << n) - 1u);
  const __m512i stride = _mm512_mullo_epi32(
      _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15), _mm512_set1_epi32(int(classes)));
  for (int64_t c = 0; c < classes; ++c)
    columns[c] = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), mask, stride, x + r0 * classes + c, 4);
}

// out [R, C] = log_softmax(x) and loss [R] = -out[target] (0 at ignore_index).
void log_softmax_rows(const float* x, const int64_t* target, float* out, float* loss, int64_t rows, int64_t classes) {
  __m512 columns[kLanes];
  for (int64_t r0 = 0; r0 < rows; r0 += kLanes) {
    const int64_t n = std::min(kLanes, rows - r0);
    load_rows(x, r0, n, classes, columns);
    __m512 max = columns[0];
    for (int64_t c = 1; c < classes; ++c) max = maximum(max, columns[c]);
    __m512 sum = Sleef_expf16_u10(_mm512_sub_ps(columns[0], max));
    for (int64_t c = 1; c < classes; ++c) sum = _mm512_add_ps(sum, Sleef_expf16_u10(_mm512_sub_ps(columns[c], max)));
    const __m512 log_sum = Sleef_logf16_u10(sum);
    alignas(64) float lanes[kLanes];
    for (int64_t c = 0; c < classes; ++c) {
      _mm512_store_ps(lanes, _mm512_sub_ps(_mm512_sub_ps(columns[c], max), log_sum));
      for (int64_t i = 0; i < n; ++i) out[(r0 + i) * classes + c] = lanes[i];
    }
    for (int64_t i = 0; i < n; ++i) {
      const int64_t t = target[r0 + i];
      loss[r0 + i] = t == kIgnoreIndex ? 0.0f : -out[(r0 + i) * classes + t];
    }
  }
}

// dx [R, C] from g [R] and out = log_softmax(x) [R, C].
void cross_entropy_grad_rows(const float* out, const int64_t* target, const float* g, float* dx, int64_t rows,
                   int64_t classes) {
  __m512 columns[kLanes];
  for (int64_t r0 = 0; r0 < rows; r0 += kLanes) {
    const int64_t n = std::min(kLanes, rows - r0);
    load_rows(out, r0, n, classes, columns);
    alignas(64) float upstream[kLanes] = {};
    alignas(64) int32_t picked[kLanes];
    for (int64_t i = 0; i < kLanes; ++i) picked[i] = -1;
    for (int64_t i = 0; i < n; ++i) {
      const int64_t t = target[r0 + i];
      if (t == kIgnoreIndex) continue;
      picked[i] = int32_t(t);
      upstream[i] = -1.0f * g[r0 + i];  // nll_loss's backward: -weight * g, weight 1
    }
    const __m512 gl_target = _mm512_load_ps(upstream);
    const __m512i picked_class = _mm512_load_si512(picked);
    const auto gl = [&](int64_t c) {  // nll_loss's gradient for class c: -g at the target, 0 elsewhere
      const __mmask16 at_target = _mm512_cmpeq_epi32_mask(picked_class, _mm512_set1_epi32(int(c)));
      return _mm512_maskz_mov_ps(at_target, gl_target);
    };
    __m512 sum = gl(0);
    for (int64_t c = 1; c < classes; ++c) sum = _mm512_add_ps(sum, gl(c));
    alignas(64) float lanes[kLanes];
    for (int64_t c = 0; c < classes; ++c) {
      _mm512_store_ps(lanes, _mm512_fnmadd_ps(Sleef_expf16_u10(columns[c]), sum, gl(c)));
      for (int64_t i = 0; i < n; ++i) dx[(r0 + i) * classes + c] = lanes[i];
    }
  }
}
#else
constexpr bool kHasRows = false;  // without AVX-512: torch's ops

void log_softmax_rows(const float*, const int64_t*, float*, float*, int64_t, int64_t) {}
void cross_entropy_grad_rows(const float*, const int64_t*, const float*, float*, int64_t, int64_t) {}
#endif

void check_targets(const Tensor& target, int64_t classes) {
  const int64_t* t = target.const_data_ptr<int64_t>();
  for (int64_t i = 0; i < target.numel(); ++i)
    TORCH_CHECK_INDEX(t[i] == kIgnoreIndex || (t[i] >= 0 && t[i] < classes), "icil::cross_entropy_rows: target ",
                      t[i], " is out of bounds for ", classes, " classes");
}

class CrossEntropyRows : public torch::autograd::Function<CrossEntropyRows> {
 public:
  static Tensor forward(torch::autograd::AutogradContext* ctx, const Tensor& logits_in, const Tensor& target_in) {
    const Tensor logits = logits_in.contiguous(), target = target_in.contiguous();
    check_targets(target, logits.size(1));
    Tensor out = at::empty_like(logits);
    Tensor loss = at::empty({logits.size(0)}, logits.options());
    log_softmax_rows(logits.const_data_ptr<float>(), target.const_data_ptr<int64_t>(), out.mutable_data_ptr<float>(),
                 loss.mutable_data_ptr<float>(), logits.size(0), logits.size(1));
    ctx->save_for_backward({logits_in, target});
    ctx->saved_data["log_softmax"] = out;
    return loss;
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const Tensor &logits = saved[0], &target = saved[1];
    if (at::GradMode::is_enabled()) {
      // create_graph (IRMv1's penalty): torch's ops recomputed and differentiated, so that the
      // gradient and its graph are torch's own.
      const Tensor loss = torch_cross_entropy(logits, target);
      return {torch::autograd::grad({loss}, {logits}, {grads[0]}, true, true)[0], Tensor()};
    }
    const Tensor out = ctx->saved_data["log_softmax"].toTensor();
    const Tensor g = grads[0].contiguous();
    Tensor dx = at::empty_like(out);
    cross_entropy_grad_rows(out.const_data_ptr<float>(), target.const_data_ptr<int64_t>(), g.const_data_ptr<float>(),
                  dx.mutable_data_ptr<float>(), out.size(0), out.size(1));
    return {dx, Tensor()};
  }
};

Tensor cross_entropy_rows(const Tensor& logits, const Tensor& target) {
  TORCH_CHECK(logits.dim() == 2 && target.dim() == 1 && target.size(0) == logits.size(0),
              "icil::cross_entropy_rows: logits [R, C] and target [R] expected, got ", logits.sizes(), " and ",
              target.sizes());
  TORCH_CHECK(target.scalar_type() == at::kLong, "icil::cross_entropy_rows: int64 targets expected, got ",
              target.scalar_type());
  const int64_t classes = logits.size(1);
  if (!kHasRows || logits.scalar_type() != at::kFloat || classes < 2 || classes >= kLanes || logits.size(0) == 0)
    return torch_cross_entropy(logits, target);
  return CrossEntropyRows::apply(logits, target);
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(icil, m) { m.def("cross_entropy_rows(Tensor logits, Tensor target) -> Tensor"); }

TORCH_LIBRARY_IMPL(icil, CompositeImplicitAutograd, m) { m.impl("cross_entropy_rows", cross_entropy_rows); }
