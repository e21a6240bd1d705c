// A member-batched multilayer perceptron, forward and backward, member by member (float32).
//
//   member_mlp_forward(x [G, N, K], weights [G, K_l, H_l], biases [G, 1, H_l], activation)
//     -> [output [G, N, H_L], hidden outputs y_l [G, N, H_l] for every hidden layer l]
//   member_mlp_backward(grad [G, N, H_L], x, weights, hidden outputs, activation, input_grad, weight_grads)
//     -> [dx (empty unless input_grad), dW_l..., db_l... (empty unless weight_grads)]
//
// with y_l = act(y_{l-1} @ W_l + b_l) for the hidden layers and a linear last layer. G is the
// member axis (members times copies). Torch runs such a network one layer over all members at a
// time, so every member's activations leave the core's cache between layers; here each member's
// whole network runs at once (forward, then backward), so its values stay in cache.
//
// Why our own loops: the matrices are tiny (64 x 64), where a BLAS spends more on set-up and
// packing than on arithmetic. The product is a register-tiled loop written with GCC's portable
// vector extensions: the compiler picks the instructions for the CPU it builds on (AVX-512, AVX2,
// SSE or NEON), so no intrinsic and no x86-only flag is needed. The results agree with torch's
// to float rounding (each sum runs in one fixed order); they do not depend on which members share
// the call, since each member's loops read only that member's data.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

using at::Tensor;

#if defined(__AVX512F__)
constexpr int kLanes = 16;  // floats per vector
constexpr int kQ = 4;       // vectors of columns per tile: 6 x 4 accumulators fit 32 registers
#else
constexpr int kLanes = 8;
constexpr int kQ = 2;  // 6 x 2 accumulators fit 16 registers
#endif
constexpr int kR = 6;  // rows per tile

typedef float vec __attribute__((vector_size(kLanes * sizeof(float))));

inline vec load(const float* p) {
  vec v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

inline void store(float* p, vec v) { std::memcpy(p, &v, sizeof v); }

inline int64_t padded(int64_t n) { return (n + kLanes - 1) / kLanes * kLanes; }

// c[r, :Q*kLanes] = sum over k of A[r, k] * b[k, :], A[r, k] = a[r * as + k * ak], for R rows.
template <int R, int Q>
inline void tile(const float* __restrict__ a, int64_t as, int64_t ak, const float* __restrict__ b, int64_t bs,
                 int64_t depth, float* __restrict__ c, int64_t cs) {
  vec acc[R][Q];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 8
    for (int q = 0; q < Q; ++q) acc[r][q] = vec{};
  for (int64_t k = 0; k < depth; ++k) {
    vec bv[Q];
#pragma GCC unroll 8
    for (int q = 0; q < Q; ++q) bv[q] = load(b + k * bs + q * kLanes);
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const float av = a[r * as + k * ak];  // a scalar operand: one broadcast load (vec{} + x would add)
#pragma GCC unroll 8
      for (int q = 0; q < Q; ++q) acc[r][q] += av * bv[q];
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 8
    for (int q = 0; q < Q; ++q) store(c + r * cs + q * kLanes, acc[r][q]);
}

template <int Q>
inline void tile_rows(const float* a, int64_t as, int64_t ak, const float* b, int64_t bs, int64_t depth, float* c,
                      int64_t cs, int64_t rows) {
  int64_t r = 0;
  for (; r + kR <= rows; r += kR) tile<kR, Q>(a + r * as, as, ak, b, bs, depth, c + r * cs, cs);
  const float* ar = a + r * as;
  float* cr = c + r * cs;
  switch (rows - r) {
    case 1: tile<1, Q>(ar, as, ak, b, bs, depth, cr, cs); break;
    case 2: tile<2, Q>(ar, as, ak, b, bs, depth, cr, cs); break;
    case 3: tile<3, Q>(ar, as, ak, b, bs, depth, cr, cs); break;
    case 4: tile<4, Q>(ar, as, ak, b, bs, depth, cr, cs); break;
    case 5: tile<5, Q>(ar, as, ak, b, bs, depth, cr, cs); break;
    default: break;
  }
}

// c [rows, cols] (row stride cs) = A [rows, depth] @ b [depth, cols] (row stride bs), where
// A[r, k] = a[r * as + k * ak]; cols, bs and cs are multiples of kLanes.
void matmul(const float* a, int64_t as, int64_t ak, const float* b, int64_t bs, float* c, int64_t cs, int64_t rows,
            int64_t depth, int64_t cols) {
  for (int64_t j = 0; j < cols; j += kQ * kLanes) {
    const int q = int(std::min<int64_t>(kQ, (cols - j) / kLanes));
    switch (q) {
#if defined(__AVX512F__)
      case 4: tile_rows<4>(a, as, ak, b + j, bs, depth, c + j, cs, rows); break;
      case 3: tile_rows<3>(a, as, ak, b + j, bs, depth, c + j, cs, rows); break;
#endif
      case 2: tile_rows<2>(a, as, ak, b + j, bs, depth, c + j, cs, rows); break;
      default: tile_rows<1>(a, as, ak, b + j, bs, depth, c + j, cs, rows); break;
    }
  }
}

// dst [rows, padded(cols)] = src [rows, cols], the padding zero (a matrix the products read whole).
void pad_columns(const float* src, int64_t rows, int64_t cols, float* dst) {
  const int64_t wide = padded(cols);
  for (int64_t i = 0; i < rows; ++i) {
    std::memcpy(dst + i * wide, src + i * cols, cols * sizeof(float));
    std::fill(dst + i * wide + cols, dst + (i + 1) * wide, 0.0f);
  }
}

// dst [cols, padded(rows)] = src [rows, cols] transposed, the padding zero.
void transpose_padded(const float* src, int64_t rows, int64_t cols, float* dst) {
  const int64_t wide = padded(rows);
  std::fill(dst, dst + cols * wide, 0.0f);
  for (int64_t i = 0; i < rows; ++i)
    for (int64_t j = 0; j < cols; ++j) dst[j * wide + i] = src[i * cols + j];
}

enum Activation : int64_t { kElu = 0, kRelu = 1, kTanh = 2 };

typedef int32_t ivec __attribute__((vector_size(kLanes * sizeof(int32_t))));

// exp(x) for x <= 0 in every lane (below -87: exp(-87)); Cephes' polynomial, ~1 ulp.
inline vec exp_nonpositive(vec x) {
  const vec lowest = vec{} - 87.0f;
  x = x < lowest ? lowest : x;
  const vec round = vec{} + 12582912.0f;  // 1.5 * 2^23: adding it rounds to an integer
  const vec shifted = x * 1.44269504088896341f + round;
  const vec n = shifted - round;
  const vec r = (x - n * 0.693359375f) - n * -2.12194440e-4f;  // x - n ln 2, ln 2 in two parts
  vec p = vec{} + 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * (r * r) + r + 1.0f;
  const ivec scale = (((ivec)shifted) - 0x4B400000 + 127) << 23;  // 2^n from the integer in shifted's mantissa
  return p * (vec)scale;
}

inline vec activate(vec v, int64_t act) {
  const vec zero = vec{};
  switch (act) {
    case kElu: return v > zero ? v : exp_nonpositive(v > zero ? zero : v) - 1.0f;
    case kRelu: return v > zero ? v : zero;
    default: {
      float lanes[kLanes];
      store(lanes, v);
      for (float& f : lanes) f = std::tanh(f);
      return load(lanes);
    }
  }
}

// d act / d z from the activation's output y.
inline vec slope(vec y, int64_t act) {
  const vec zero = vec{}, one = vec{} + 1.0f;
  switch (act) {
    case kElu: return y > zero ? one : y + 1.0f;
    case kRelu: return y > zero ? one : zero;
    default: return one - y * y;
  }
}

// out [rows, cols] = act(z + b) (no activation for the last layer); z [rows, padded(cols)] is
// overwritten, bias b [padded(cols)] (its padding zero).
void bias_activation(float* __restrict__ z, const float* __restrict__ b, float* __restrict__ out, int64_t rows,
                     int64_t cols, int64_t act, bool last) {
  const int64_t wide = padded(cols);
  for (int64_t i = 0; i < rows; ++i) {
    float* zi = z + i * wide;
    for (int64_t h = 0; h < wide; h += kLanes) {
      const vec v = load(zi + h) + load(b + h);
      store(zi + h, last ? v : activate(v, act));
    }
    std::memcpy(out + i * cols, zi, cols * sizeof(float));
  }
}

void check_inputs(const Tensor& x, const std::vector<Tensor>& weights, const std::vector<Tensor>& biases) {
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(), "member_mlp: one bias per weight");
  TORCH_CHECK(x.dim() == 3 && x.scalar_type() == at::kFloat && x.device().is_cpu(), "member_mlp: x must be float32 [G, N, K] on the CPU");
  int64_t fan_in = x.size(2);
  for (size_t l = 0; l < weights.size(); ++l) {
    const Tensor& w = weights[l];
    TORCH_CHECK(w.dim() == 3 && w.size(0) == x.size(0) && w.size(1) == fan_in && w.scalar_type() == at::kFloat,
                "member_mlp: weight ", l, " must be float32 [G, ", fan_in, ", H]");
    TORCH_CHECK(biases[l].numel() == x.size(0) * w.size(2), "member_mlp: bias ", l, " must be [G, 1, H]");
    fan_in = w.size(2);
  }
}

std::vector<Tensor> contiguous_all(const std::vector<Tensor>& ts) {
  std::vector<Tensor> out;
  out.reserve(ts.size());
  for (const Tensor& t : ts) out.push_back(t.contiguous());
  return out;
}

std::vector<Tensor> member_mlp_forward(const Tensor& x_in, const std::vector<Tensor>& weights_in,
                                       const std::vector<Tensor>& biases_in, int64_t act) {
  check_inputs(x_in, weights_in, biases_in);
  const Tensor x = x_in.contiguous();
  const std::vector<Tensor> weights = contiguous_all(weights_in), biases = contiguous_all(biases_in);
  const int64_t g = x.size(0), n = x.size(1), layers = int64_t(weights.size());
  std::vector<Tensor> outs;
  for (int64_t l = 0; l < layers; ++l) outs.push_back(at::empty({g, n, weights[l].size(2)}, x.options()));
  int64_t widest = 0;
  for (const Tensor& w : weights) widest = std::max(widest, padded(w.size(2)) * std::max(w.size(1), n));
  std::vector<float> z(widest), wp(widest), bp;
  for (int64_t m = 0; m < g; ++m) {
    const float* h = x.data_ptr<float>() + m * n * x.size(2);
    int64_t k = x.size(2);
    for (int64_t l = 0; l < layers; ++l) {
      const int64_t cols = weights[l].size(2), wide = padded(cols);
      const float* w = weights[l].data_ptr<float>() + m * k * cols;
      if (wide != cols) {
        pad_columns(w, k, cols, wp.data());
        w = wp.data();
      }
      matmul(h, k, 1, w, wide, z.data(), wide, n, k, wide);
      float* y = outs[l].data_ptr<float>() + m * n * cols;
      const float* b = biases[l].data_ptr<float>() + m * cols;
      bp.assign(b, b + cols);
      bp.resize(wide, 0.0f);
      bias_activation(z.data(), bp.data(), y, n, cols, act, l == layers - 1);
      h = y;
      k = cols;
    }
  }
  return outs;
}

std::vector<Tensor> member_mlp_backward(const Tensor& grad_in, const Tensor& x_in, const std::vector<Tensor>& weights_in,
                                        const std::vector<Tensor>& hidden_in, int64_t act, bool input_grad,
                                        bool weight_grads) {
  const Tensor grad = grad_in.contiguous(), x = x_in.contiguous();
  const std::vector<Tensor> weights = contiguous_all(weights_in), hidden = contiguous_all(hidden_in);
  const int64_t g = x.size(0), n = x.size(1), layers = int64_t(weights.size());
  TORCH_CHECK(int64_t(hidden.size()) == layers - 1, "member_mlp_backward: one saved output per hidden layer");
  std::vector<Tensor> dws, dbs;
  for (const Tensor& w : weights) {
    dws.push_back(weight_grads ? at::empty_like(w) : at::empty({0}, w.options()));
    dbs.push_back(weight_grads ? at::empty({g, 1, w.size(2)}, w.options()) : at::empty({0}, w.options()));
  }
  Tensor dx = input_grad ? at::empty_like(x) : Tensor();
  int64_t widest = padded(x.size(2)) * n;
  for (const Tensor& w : weights) widest = std::max({widest, padded(w.size(2)) * std::max(w.size(1), n), padded(w.size(1)) * std::max(w.size(2), n)});
  std::vector<float> dz(widest), tmp(widest), wt(widest), dh(widest);
  for (int64_t m = 0; m < g; ++m) {
    // dz of the last layer: the incoming gradient, with padded columns.
    const int64_t out_cols = weights[layers - 1].size(2);
    pad_columns(grad.data_ptr<float>() + m * n * out_cols, n, out_cols, dz.data());
    for (int64_t l = layers - 1; l >= 0; --l) {
      const int64_t k = weights[l].size(1), cols = weights[l].size(2), wide = padded(cols);
      const float* h = l == 0 ? x.data_ptr<float>() + m * n * k : hidden[l - 1].data_ptr<float>() + m * n * k;
      if (weight_grads) {
        // db = the sum of dz's rows
        float* db = dbs[l].data_ptr<float>() + m * cols;
        std::fill(db, db + cols, 0.0f);
        for (int64_t i = 0; i < n; ++i)
          for (int64_t c = 0; c < cols; ++c) db[c] += dz[i * wide + c];
        // dW = h^T @ dz: A[r, i] = h[i * k + r]
        float* dw = dws[l].data_ptr<float>() + m * k * cols;
        if (wide == cols) {
          matmul(h, 1, k, dz.data(), wide, dw, cols, k, n, wide);
        } else {
          matmul(h, 1, k, dz.data(), wide, tmp.data(), wide, k, n, wide);
          for (int64_t r = 0; r < k; ++r) std::memcpy(dw + r * cols, tmp.data() + r * wide, cols * sizeof(float));
        }
      }
      if (l == 0 && !input_grad) break;
      // dh = dz @ W^T, then through the activation of the layer below
      const int64_t kw = padded(k);
      transpose_padded(weights[l].data_ptr<float>() + m * k * cols, k, cols, wt.data());
      matmul(dz.data(), wide, 1, wt.data(), kw, dh.data(), kw, n, cols, kw);
      if (l == 0) {
        float* out = dx.data_ptr<float>() + m * n * k;
        for (int64_t i = 0; i < n; ++i) std::memcpy(out + i * k, dh.data() + i * kw, k * sizeof(float));
        break;
      }
      const float* y = hidden[l - 1].data_ptr<float>() + m * n * k;
      std::vector<float>& yp = tmp;  // y with padded rows (dW's scratch is free again here)
      pad_columns(y, n, k, yp.data());
      for (int64_t i = 0; i < n * kw; i += kLanes) store(dz.data() + i, load(dh.data() + i) * slope(load(yp.data() + i), act));
    }
  }
  std::vector<Tensor> result{input_grad ? dx : at::empty({0}, x.options())};
  result.insert(result.end(), dws.begin(), dws.end());
  result.insert(result.end(), dbs.begin(), dbs.end());
  return result;
}

}  // namespace

TORCH_LIBRARY(icil_accel, m) {
  m.def("member_mlp_forward(Tensor x, Tensor[] weights, Tensor[] biases, int activation) -> Tensor[]");
  m.def("member_mlp_backward(Tensor grad, Tensor x, Tensor[] weights, Tensor[] hidden, int activation, bool input_grad, "
        "bool weight_grads) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(icil_accel, CPU, m) {
  m.impl("member_mlp_forward", &member_mlp_forward);
  m.impl("member_mlp_backward", &member_mlp_backward);
}
