// The per-member loops of our layer operators (float32), shared by dense_layers.cpp,
// narrow_linear.cpp and dense_mlp.cpp: ELU and ReLU, the register-tiled matrix product that
// reproduces MKL's sums (see dense_layers.cpp) with its output sinks (stored as they are, or taken
// on through an ELU's backward), the narrow last layer's loops (see narrow_linear.cpp), and the
// shape tests that send a layer to torch's own products instead.
#pragma once

#include <ATen/ATen.h>

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace icil::kernels {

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

inline float elu(float x) {
  const float e = exp_nonpositive(x > 0.0f ? 0.0f : x);  // for every lane: the loops stay vectorised
  return x > 0.0f ? x : e - 1.0f;
}

inline float elu_slope(float y) { return (y > 0.0f ? 0.0f : y) + 1.0f; }

// torch's relu (clamp_min at 0): NaN and -0 pass through, as the vector max(0, v) does.
inline float relu(float v) { return 0.0f > v ? 0.0f : v; }

// torch's threshold_backward at 0 (relu's backward): zero where y <= 0, g elsewhere (NaN y passes g).
inline float relu_grad(float g, float y) { return y <= 0.0f ? 0.0f : g; }

// ---- the dense ops' matrix loops ----

constexpr int64_t kMaxChain = 128;  // longest contraction taken (MKL's single chain, as narrow_linear.cpp)
constexpr int64_t kMinRows = 16;    // fewest rows taken

#if defined(__AVX512F__)
constexpr bool kHasDense = true;

// Where a tile's sums go, one column vector q at a time: column(q, mask) gives a sink whose
// put(r, v) takes row r's sums v and whose done() ends the column. StoreOut stores them at c (row
// stride cs); EluGradOut takes them as the gradient g of an ELU layer's output y (same layout) and
// stores dz = g * elu'(y), adding dz's rows into db in ascending row order (elu_dz_member's
// arithmetic) while the tile is in registers. rows(r) and cols(j) give the policy for the block
// that starts r rows / j columns further on.
struct StoreOut {
  float* c;
  int64_t cs;
  StoreOut rows(int64_t r) const { return {c + r * cs, cs}; }
  StoreOut cols(int64_t j) const { return {c + j, cs}; }
  struct Column {
    float* c;
    int64_t cs;
    __mmask16 mask;
    __attribute__((always_inline)) void put(int r, __m512 v) const { _mm512_mask_storeu_ps(c + r * cs, mask, v); }
    __attribute__((always_inline)) void done() const {}
  };
  __attribute__((always_inline)) Column column(int q, __mmask16 mask) const { return {c + 16 * q, cs, mask}; }
};

struct EluGradOut {
  float* dz;
  const float* y;
  float* db;
  int64_t cs;
  EluGradOut rows(int64_t r) const { return {dz + r * cs, y + r * cs, db, cs}; }
  EluGradOut cols(int64_t j) const { return {dz + j, y + j, db + j, cs}; }
  struct Column {
    float* dz;
    const float* y;
    float* db;
    int64_t cs;
    __mmask16 mask;
    __m512 sum;
    __attribute__((always_inline)) void put(int r, __m512 g) {
      const __m512 yv = _mm512_maskz_loadu_ps(mask, y + r * cs);
      // elu_slope(y) = (y > 0 ? 0 : y) + 1
      const __mmask16 positive = _mm512_cmp_ps_mask(yv, _mm512_setzero_ps(), _CMP_GT_OQ);
      const __m512 slope = _mm512_add_ps(_mm512_mask_mov_ps(yv, positive, _mm512_setzero_ps()), _mm512_set1_ps(1.0f));
      const __m512 d = _mm512_mul_ps(g, slope);
      _mm512_mask_storeu_ps(dz + r * cs, mask, d);
      sum = _mm512_add_ps(sum, d);
    }
    __attribute__((always_inline)) void done() const { _mm512_mask_storeu_ps(db, mask, sum); }
  };
  __attribute__((always_inline)) Column column(int q, __mmask16 mask) const {
    return {dz + 16 * q, y + 16 * q, db + 16 * q, cs, mask, _mm512_maskz_loadu_ps(mask, db + 16 * q)};
  }
};

// out gets, for r < R and j < 16 * Q, the sum over k (ascending, from zero) of a[r * as + k * ak] *
// b[k * bs + j]; the last vector of columns is masked by `last`.
// GCC keeps a tile's accumulators in registers only when every loop over them is unrolled (else
// it stores them to the stack on each step of the depth loop): hence the pragmas.
template <int R, int Q, typename Out>
__attribute__((always_inline)) inline void tile(const float* __restrict__ a, int64_t as, int64_t ak,
                                                const float* __restrict__ b, int64_t bs, int64_t depth,
                                                const Out& out, __mmask16 last) {
  __m512 acc[R][Q];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 8
    for (int q = 0; q < Q; ++q) acc[r][q] = _mm512_setzero_ps();
  for (int64_t k = 0; k < depth; ++k) {
    const float* bk = b + k * bs;
    __m512 bv[Q];
#pragma GCC unroll 8
    for (int q = 0; q < Q - 1; ++q) bv[q] = _mm512_loadu_ps(bk + 16 * q);
    bv[Q - 1] = _mm512_maskz_loadu_ps(last, bk + 16 * (Q - 1));
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const __m512 av = _mm512_set1_ps(a[r * as + k * ak]);
#pragma GCC unroll 8
      for (int q = 0; q < Q; ++q) acc[r][q] = _mm512_fmadd_ps(av, bv[q], acc[r][q]);
    }
  }
#pragma GCC unroll 8
  for (int q = 0; q < Q; ++q) {
    auto column = out.column(q, q == Q - 1 ? last : __mmask16(0xffff));
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) column.put(r, acc[r][q]);
    column.done();
  }
}

template <int Q, typename Out>
inline void tile_rows(const float* a, int64_t as, int64_t ak, const float* b, int64_t bs, int64_t depth,
                      const Out& out, int64_t rows, __mmask16 last) {
  constexpr int R = 6;  // 6 x 4 accumulators + 4 columns of b fit the 32 vector registers
  int64_t r = 0;
  for (; r + R <= rows; r += R) tile<R, Q>(a + r * as, as, ak, b, bs, depth, out.rows(r), last);
  const float* ar = a + r * as;
  const Out rest = out.rows(r);
  switch (rows - r) {
    case 1: tile<1, Q>(ar, as, ak, b, bs, depth, rest, last); break;
    case 2: tile<2, Q>(ar, as, ak, b, bs, depth, rest, last); break;
    case 3: tile<3, Q>(ar, as, ak, b, bs, depth, rest, last); break;
    case 4: tile<4, Q>(ar, as, ak, b, bs, depth, rest, last); break;
    case 5: tile<5, Q>(ar, as, ak, b, bs, depth, rest, last); break;
    default: break;
  }
}

// out [rows, cols] gets A [rows, depth] @ b [depth, cols] (row stride bs), where A[r, k] =
// a[r * as + k * ak]: each element one ascending chain of fused multiply-adds from zero.
template <typename Out>
inline void chain_matmul_to(const float* a, int64_t as, int64_t ak, const float* b, int64_t bs, const Out& out,
                            int64_t rows, int64_t depth, int64_t cols) {
  for (int64_t j = 0; j < cols; j += 64) {
    const int64_t width = std::min<int64_t>(64, cols - j);
    const int q = int((width + 15) / 16);
    const __mmask16 last = __mmask16((1u << (width - 16 * (q - 1))) - 1u);
    const Out block = out.cols(j);
    switch (q) {
      case 1: tile_rows<1>(a, as, ak, b + j, bs, depth, block, rows, last); break;
      case 2: tile_rows<2>(a, as, ak, b + j, bs, depth, block, rows, last); break;
      case 3: tile_rows<3>(a, as, ak, b + j, bs, depth, block, rows, last); break;
      default: tile_rows<4>(a, as, ak, b + j, bs, depth, block, rows, last); break;
    }
  }
}

// c [rows, cols] (row stride cs) = A [rows, depth] @ b [depth, cols], as chain_matmul_to.
inline void chain_matmul(const float* a, int64_t as, int64_t ak, const float* b, int64_t bs, float* c, int64_t cs,
                         int64_t rows, int64_t depth, int64_t cols) {
  chain_matmul_to(a, as, ak, b, bs, StoreOut{c, cs}, rows, depth, cols);
}

// dst [cols, rows] = src [rows, cols] transposed (both contiguous): 16 x 16 blocks in registers,
// the edges element by element.
inline void transpose(const float* __restrict__ src, int64_t rows, int64_t cols, float* __restrict__ dst) {
  const int64_t rows16 = rows - rows % 16, cols16 = cols - cols % 16;
  for (int64_t r0 = 0; r0 < rows16; r0 += 16)
    for (int64_t c0 = 0; c0 < cols16; c0 += 16) {
      __m512 r[16], t[16];
      for (int i = 0; i < 16; ++i) r[i] = _mm512_loadu_ps(src + (r0 + i) * cols + c0);
      for (int i = 0; i < 16; i += 2) {
        t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
        t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
      }
      for (int i = 0; i < 16; i += 4) {
        r[i] = _mm512_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(1, 0, 1, 0));
        r[i + 1] = _mm512_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(3, 2, 3, 2));
        r[i + 2] = _mm512_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(1, 0, 1, 0));
        r[i + 3] = _mm512_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(3, 2, 3, 2));
      }
      for (int h = 0; h < 2; ++h)
        for (int i = 0; i < 4; ++i) {
          t[8 * h + i] = _mm512_shuffle_f32x4(r[8 * h + i], r[8 * h + i + 4], 0x88);
          t[8 * h + i + 4] = _mm512_shuffle_f32x4(r[8 * h + i], r[8 * h + i + 4], 0xdd);
        }
      for (int i = 0; i < 8; ++i) {
        r[i] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0x88);
        r[i + 8] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0xdd);
      }
      for (int i = 0; i < 16; ++i) _mm512_storeu_ps(dst + (c0 + i) * rows + r0, r[i]);
    }
  for (int64_t i = 0; i < rows; ++i)
    for (int64_t j = (i < rows16 ? cols16 : 0); j < cols; ++j) dst[j * rows + i] = src[i * cols + j];
}
#else
constexpr bool kHasDense = false;  // without AVX-512 the dense ops run torch's products

inline void chain_matmul(const float*, int64_t, int64_t, const float*, int64_t, float*, int64_t, int64_t, int64_t,
                  int64_t) {}
inline void transpose(const float*, int64_t, int64_t, float*) {}
#endif

// One member's dz [N, K] = (g @ w^T) * elu'(y) and db [K] = the sum of dz's rows, for g [N, H],
// w [K, H] and y [N, K]: member_grads' input gradient, then elu_dz_member, while each tile is in
// registers (same arithmetic); wt a [H, K] scratch.
inline void elu_input_grad_member(const float* g, const float* w, const float* y, float* dz, float* db, float* wt,
                                  int64_t rows, int64_t depth, int64_t width) {
#if defined(__AVX512F__)
  for (int64_t k = 0; k < depth; ++k) db[k] = 0.0f;
  transpose(w, depth, width, wt);
  chain_matmul_to(g, width, 1, wt, depth, EluGradOut{dz, y, db, depth}, rows, width, depth);
#endif
}

// Shapes that run torch's products: no AVX-512; a contraction (K forward, N and H backward) longer
// than kMaxChain; and where torch's bmm does not reach MKL's sgemm or reaches its matrix-vector
// routine or small-matrix kernels (which sum in other orders): matrices with N * K * H below 400
// (torch's own loop), fewer than 16 rows (where MKL's input gradient differs) and a dimension of 1.
inline bool dense_torch_shape(int64_t n, int64_t k, int64_t h) {
  return !kHasDense || k > kMaxChain || n > kMaxChain || h > kMaxChain || n * k * h < 400 || n < kMinRows ||
         k == 1 || h == 1;
}

// The same for x [M, N, K] and w [M, K, H].
inline bool dense_torch_path(const Tensor& x, const Tensor& w) { return dense_torch_shape(x.size(1), x.size(2), w.size(2)); }

// ---- per-member steps of a dense layer ----

// y = act(x @ w + b) for one member: x [N, K], w [K, H], b [H], y [N, H]; the chain, then the bias
// added (baddbmm's rounding), then the activation, while the member is in cache.
template <typename Activation>
inline void affine_member(const float* __restrict__ x, const float* __restrict__ w, const float* __restrict__ b,
                          float* __restrict__ y, int64_t rows, int64_t depth, int64_t width, Activation act) {
  chain_matmul(x, depth, 1, w, width, y, width, rows, depth, width);
  for (int64_t i = 0; i < rows; ++i)
    for (int64_t h = 0; h < width; ++h) y[i * width + h] = act(y[i * width + h] + b[h]);
}

// ELU's backward for one member from its output y [N, H] and incoming gradient g [N, H]:
// dz = g * elu'(.) and db [H] = the sum of dz's rows, row by row.
inline void elu_dz_member(const float* __restrict__ g, const float* __restrict__ y, float* __restrict__ dz,
                          float* __restrict__ db, int64_t rows, int64_t width) {
  for (int64_t h = 0; h < width; ++h) db[h] = 0.0f;
  for (int64_t i = 0; i < rows; ++i)
    for (int64_t h = 0; h < width; ++h) {
      const float d = g[i * width + h] * elu_slope(y[i * width + h]);
      dz[i * width + h] = d;
      db[h] += d;
    }
}

// One member's dw = x^T @ dz (chain over rows) and dx = dz @ w^T (chain over H), each where its
// pointer is set; x [N, K], w [K, H], dz [N, H], wt a [H, K] scratch for w transposed.
inline void member_grads(const float* xm, const float* wm, const float* dzm, float* dwm, float* dxm, float* wt,
                         int64_t rows, int64_t depth, int64_t width) {
  if (dwm) chain_matmul(xm, 1, depth, dzm, width, dwm, width, depth, rows, width);  // A = x^T, stride depth
  if (dxm) {
    transpose(wm, depth, width, wt);
    chain_matmul(dzm, width, 1, wt, depth, dxm, depth, rows, width, depth);
  }
}

// ---- the narrow last layer's loops (at most kMaxOut outputs) ----

constexpr int64_t kMaxOut = 4;  // widest output this op takes (wider ones gain nothing)
constexpr int64_t kTile = 64;   // columns of the wide side held in registers at once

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

// input_grad's sums taken straight on through elu_dz_member, one pass per row: dz [N, K] =
// dx * elu'(y) and db [K] the sum of dz's rows, for y [N, K].
template <int O>
void input_grad_elu(const float* __restrict__ g, const float* __restrict__ wt, const float* __restrict__ y,
                    float* __restrict__ dz, float* __restrict__ db, int64_t rows, int64_t width) {
  for (int64_t k = 0; k < width; ++k) db[k] = 0.0f;
  for (int64_t i = 0; i < rows; ++i) {
    const float* __restrict__ gi = g + i * O;
    for (int64_t k = 0; k < width; ++k) {
      float v = std::fma(gi[0], wt[k], 0.0f);
      for (int o = 1; o < O; ++o) v = std::fma(gi[o], wt[o * width + k], v);
      const float d = v * elu_slope(y[i * width + k]);
      dz[i * width + k] = d;
      db[k] += d;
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

#else
constexpr bool kHasForward = false;  // without AVX-512 the narrow forward runs torch's baddbmm

template <int O>
void forward_rows(const float*, const float*, const float*, float*, int64_t, int64_t) {}
#endif

// wt [O, K] = w [K, O] transposed (one member's narrow weight, for input_grad).
template <int O>
inline void transpose_narrow(const float* __restrict__ w, float* __restrict__ wt, int64_t width) {
  for (int64_t k = 0; k < width; ++k)
    for (int o = 0; o < O; ++o) wt[o * width + k] = w[k * O + o];
}

// Where torch's bmm does not call MKL's batched sgemm, this op calls torch: for matrices whose
// contraction x rows x columns is below 400 torch runs its own loop, and for a single member it
// runs a matrix product whose one-column case is MKL's matrix-vector routine; both round differently.
inline bool narrow_torch_shape(int64_t members, int64_t n, int64_t k, int64_t o) { return members == 1 || n * k * o < 400; }

inline bool narrow_torch_path(const Tensor& x, const Tensor& w) {
  return narrow_torch_shape(x.size(0), x.size(1), x.size(2), w.size(2));
}

}  // namespace icil::kernels
