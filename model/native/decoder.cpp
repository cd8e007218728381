// The sampling decoder's autoregressive loop for one node type: `decode_rows`, one call per
// node type and model call, splits the rows into parts decoded on several threads without
// the GIL (`decode` runs one part as given); and, at the end, the encoders' masked LSTMs
// (`masked_lstm`), the whole encoding with the prior and the decoder's per-node start in one
// call (`encode_rows`), and the latent's draw (`inverse_cdf_latent`).
//
// float32 (`Decoder::run_fused`): a few dozen rows at a time run the whole horizon, their
// state in L1/L2; per step each hidden unit's four gates are dot products accumulated in
// registers and go straight through the cell, then the mixture head's M logits, the
// component's pick (`choose`), and only the chosen component's parameters (`chosen_params`:
// 5 of the head's 6M outputs, 2 for the mode) before the Gaussian draw and the speed cap
// (`draw`). Less work than the full head product, and no pass over a product in memory.
//
// Rows never interact: each output is one fixed sequence of FMAs along the hidden state
// and every other operation is per row, so a row's answer does not depend on how many
// rows share the call or where it sits (tests pin this).
//
// bfloat16 (an inference option, `run_products`): the recurrent and head products take
// bfloat16 weights and hidden state and accumulate in float32, in this file's own kernel
// on the CPU's AVX-512 BF16 dot-product instruction; everything else stays float32. Here
// too each output is one fixed sequence of dot products over its row.

#include <ATen/ATen.h>
#include <c10/core/InferenceMode.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <exception>
#include <functional>
#include <mutex>
#include <span>
#include <system_error>
#include <thread>
#include <memory>
#include <tuple>
#include <vector>

#if defined(__x86_64__)
#include <immintrin.h>
#endif
#if defined(__linux__)
#include <pthread.h>
#include <sched.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif

#if defined(__x86_64__) && (defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 11))
#define NHUMAN_BF16 1
#define NHUMAN_BF16_TARGET __attribute__((target("avx512f,avx512bw,avx512vl,avx512dq,avx512bf16")))
#else
#define NHUMAN_BF16 0
#endif

namespace {

bool bfloat16_supported() {
#if NHUMAN_BF16
  return __builtin_cpu_supports("avx512bf16");
#else
  return false;
#endif
}

#if NHUMAN_BF16
// out (N, R) = W (N, K) . h (K, R) for R a multiple of 16: w (N, K/2) and h (K/2, R) hold
// bfloat16 pairs along K (the low half the even k), the layout of the dot-product
// instruction, which adds both products of a pair to a float32 lane. Blocks of NB outputs
// by 16 * RV rows stay in registers over all of K.
template <int NB, int RV>
NHUMAN_BF16_TARGET inline void bf16_block(const int32_t* __restrict w, const int32_t* __restrict h,
                                          float* __restrict out, int64_t pairs, int64_t rows, int64_t n0,
                                          int64_t r0) {
  __m512 acc[NB][RV];
  for (int i = 0; i < NB; ++i)
    for (int v = 0; v < RV; ++v) acc[i][v] = _mm512_setzero_ps();
  for (int64_t p = 0; p < pairs; ++p) {
    __m512bh a[RV];
    for (int v = 0; v < RV; ++v) a[v] = (__m512bh)_mm512_loadu_si512(h + p * rows + r0 + 16 * v);
    for (int i = 0; i < NB; ++i) {
      const __m512bh b = (__m512bh)_mm512_set1_epi32(w[(n0 + i) * pairs + p]);
      for (int v = 0; v < RV; ++v) acc[i][v] = _mm512_dpbf16_ps(acc[i][v], a[v], b);
    }
  }
  for (int i = 0; i < NB; ++i)
    for (int v = 0; v < RV; ++v) _mm512_storeu_ps(out + (n0 + i) * rows + r0 + 16 * v, acc[i][v]);
}

template <int RV>
NHUMAN_BF16_TARGET void bf16_columns(const int32_t* w, const int32_t* h, float* out, int64_t n, int64_t pairs,
                                     int64_t rows, int64_t r0) {
  int64_t n0 = 0;
  for (; n0 + 8 <= n; n0 += 8) bf16_block<8, RV>(w, h, out, pairs, rows, n0, r0);
  for (; n0 < n; ++n0) bf16_block<1, RV>(w, h, out, pairs, rows, n0, r0);
}

NHUMAN_BF16_TARGET void bf16_mm(const int32_t* w, const int32_t* h, float* out, int64_t n, int64_t pairs,
                                int64_t rows) {
  int64_t r0 = 0;
  for (; r0 + 32 <= rows; r0 += 32) bf16_columns<2>(w, h, out, n, pairs, rows, r0);
  for (; r0 < rows; r0 += 16) bf16_columns<1>(w, h, out, n, pairs, rows, r0);
}

// h (K, R) float32 -> (K/2, R) bfloat16 pairs (round to nearest even), R a multiple of 16.
NHUMAN_BF16_TARGET void bf16_pairs(const float* __restrict h, int32_t* __restrict out, int64_t k, int64_t rows) {
  for (int64_t p = 0; p < k / 2; ++p) {
    for (int64_t r = 0; r < rows; r += 16) {
      const __m256i lo = (__m256i)_mm512_cvtneps_pbh(_mm512_loadu_ps(h + 2 * p * rows + r));
      const __m256i hi = (__m256i)_mm512_cvtneps_pbh(_mm512_loadu_ps(h + (2 * p + 1) * rows + r));
      const __m512i pair =
          _mm512_or_si512(_mm512_cvtepu16_epi32(lo), _mm512_slli_epi32(_mm512_cvtepu16_epi32(hi), 16));
      _mm512_storeu_si512(out + p * rows + r, pair);
    }
  }
}
#endif

// exp for float on the range the gates use: n = round(x / ln 2), exp(x) = 2^n exp(r) with
// |r| <= ln(2)/2 (ln 2 taken away in a high and a low part, the high first) and exp(r) by
// its degree-6 Taylor polynomial: relative error about 2e-7 over the whole range. Plain
// arithmetic (rounding by adding 1.5 x 2^23, whose low mantissa bits are then n), so the
// compiler vectorizes the loops that call it. A NaN stays NaN (no float-to-int conversion).
__attribute__((always_inline)) inline float exp_gate(float x) {
  constexpr float kRound = 12582912.0f;  // 1.5 x 2^23
  constexpr uint32_t kRoundBits = 0x4B400000u;
  x = std::min(std::max(x, -87.0f), 88.0f);
  const float shifted = x * 1.44269504088896341f + kRound;
  const float n = shifted - kRound;
  const float r = std::fma(n, -1.42860677e-6f, std::fma(n, -6.93145752e-1f, x));
  float p = 1.0f / 720.0f;
  p = std::fma(p, r, 1.0f / 120.0f);
  p = std::fma(p, r, 1.0f / 24.0f);
  p = std::fma(p, r, 1.0f / 6.0f);
  p = std::fma(p, r, 0.5f);
  p = std::fma(p, r, 1.0f);
  p = std::fma(p, r, 1.0f);
  uint32_t bits;
  std::memcpy(&bits, &shifted, sizeof bits);
  bits = (bits - kRoundBits + 127u) << 23;  // 2^n (unsigned: wraps, never undefined)
  float scale;
  std::memcpy(&scale, &bits, sizeof scale);
  return p * scale;
}

__attribute__((always_inline)) inline float sigmoid(float x) { return 1.0f / (1.0f + exp_gate(-x)); }

// The LSTM cell on this step's pre-activations: the recurrent product (4H, R) plus the
// constant input gates (4H, R) plus the previous action's part (two weights per gate
// times the action's two rows), laid out (input, forget, output, 2 x cell); the cell
// part comes doubled, tanh(x) = 2 sigmoid(2x) - 1. Updates c (H, R) in place, writes h.
// Not inlined: inlined into `decode`, GCC 12 no longer vectorizes it (2.2x slower).
__attribute__((noinline)) void lstm_cell(const float* __restrict product, const float* __restrict constant, const float* __restrict w_action,
               const float* __restrict action, float* __restrict c, float* __restrict h, int64_t hidden,
               int64_t rows) {
  const float* __restrict a0 = action;
  const float* __restrict a1 = action + rows;
  for (int64_t j = 0; j < hidden; ++j) {
    const int64_t gate[4] = {j, hidden + j, 2 * hidden + j, 3 * hidden + j};
    const float* __restrict pi = product + gate[0] * rows;
    const float* __restrict pf = product + gate[1] * rows;
    const float* __restrict po = product + gate[2] * rows;
    const float* __restrict pg = product + gate[3] * rows;
    const float* __restrict ki = constant + gate[0] * rows;
    const float* __restrict kf = constant + gate[1] * rows;
    const float* __restrict ko = constant + gate[2] * rows;
    const float* __restrict kg = constant + gate[3] * rows;
    const float wi0 = w_action[2 * gate[0]], wi1 = w_action[2 * gate[0] + 1];
    const float wf0 = w_action[2 * gate[1]], wf1 = w_action[2 * gate[1] + 1];
    const float wo0 = w_action[2 * gate[2]], wo1 = w_action[2 * gate[2] + 1];
    const float wg0 = w_action[2 * gate[3]], wg1 = w_action[2 * gate[3] + 1];
    float* __restrict cj = c + j * rows;
    float* __restrict hj = h + j * rows;
    for (int64_t r = 0; r < rows; ++r) {
      const float i = sigmoid(std::fma(wi1, a1[r], std::fma(wi0, a0[r], pi[r] + ki[r])));
      const float f = sigmoid(std::fma(wf1, a1[r], std::fma(wf0, a0[r], pf[r] + kf[r])));
      const float o = sigmoid(std::fma(wo1, a1[r], std::fma(wo0, a0[r], po[r] + ko[r])));
      const float g = sigmoid(std::fma(wg1, a1[r], std::fma(wg0, a0[r], pg[r] + kg[r])));
      const float cn = std::fma(2.0f * i, g, f * cj[r]) - i;
      cj[r] = cn;
      hj[r] = std::fma(2.0f * o, sigmoid(2.0f * cn), -o);
    }
  }
}

// One step's sampling in two halves, rows [0, rows) of a part `width` wide, along the rows
// (vectorized, like the cell). `choose`: from the M logits (M, width) of the mixture head
// (its product without the bias), the component (mode: the first of the largest logits;
// else the first whose CDF reaches u x the sum of exp(logit - max)), as a float index in
// `pick`. `draw`: from the chosen component's parameters (mean x, mean y, log sigma x,
// log sigma y, correlation; 5 x width, bias included) and the noise e, its mean plus its
// correlated Gaussian, the speed capped at `limit`; written to the action (2, width) and
// out (2 rows `total` apart). Every operation is one IEEE operation or exp_gate, so a
// row's answer does not depend on where in the part it sits.
// choose's scratch: these rows of the part's width (max or CDF, pick, sum), then the M
// components' weights.
constexpr int64_t kChooseScratchRows = 3;

__attribute__((noinline)) void choose(const float* __restrict logits, const float* __restrict bias, int64_t m,
                                      int64_t width, int64_t rows, bool mode, const float* __restrict u,
                                      float* __restrict scratch) {
  float* __restrict top = scratch;
  float* __restrict pick = scratch + width;  // the component's index, as a float (exact)
  float* __restrict sum = scratch + 2 * width;
  float* __restrict weight = scratch + kChooseScratchRows * width;  // M x width: exp(logit - max)
  for (int64_t r = 0; r < rows; ++r) {
    top[r] = logits[r] + bias[0];
    pick[r] = 0.0f;
  }
  for (int64_t k = 1; k < m; ++k) {
    const float* __restrict logit = logits + k * width;
    const float b = bias[k], index = static_cast<float>(k);
    for (int64_t r = 0; r < rows; ++r) {
      const float v = logit[r] + b;
      const bool larger = v > top[r];  // the first of equal maxima stays, as argmax
      top[r] = larger ? v : top[r];
      pick[r] = larger ? index : pick[r];
    }
  }
  if (mode) return;
  for (int64_t r = 0; r < rows; ++r) sum[r] = 0.0f;
  for (int64_t k = 0; k < m; ++k) {
    const float* __restrict logit = logits + k * width;
    float* __restrict w = weight + k * width;
    const float b = bias[k];
    for (int64_t r = 0; r < rows; ++r) {
      w[r] = exp_gate(logit[r] + b - top[r]);
      sum[r] += w[r];
    }
  }
  // The first component whose CDF reaches u x sum (the last if rounding leaves none).
  float* __restrict cdf = top;  // the maxima are no longer needed
  for (int64_t r = 0; r < rows; ++r) {
    sum[r] *= u[r];  // now the target
    cdf[r] = 0.0f;
    pick[r] = -1.0f;
  }
  for (int64_t k = 0; k < m; ++k) {
    const float* __restrict w = weight + k * width;
    const float index = static_cast<float>(k);
    for (int64_t r = 0; r < rows; ++r) {
      cdf[r] += w[r];
      pick[r] = (pick[r] < 0.0f && !(cdf[r] < sum[r])) ? index : pick[r];
    }
  }
  const float last = static_cast<float>(m - 1);
  for (int64_t r = 0; r < rows; ++r) pick[r] = pick[r] < 0.0f ? last : pick[r];
}

__attribute__((noinline)) void draw(const float* __restrict param, int64_t width, int64_t rows, bool mode,
                                    const float* __restrict e, int64_t total, float lo, float hi, float limit,
                                    float* __restrict action, float* __restrict out) {
  const float* __restrict mx = param;
  const float* __restrict my = param + width;
  const float* __restrict sx = param + 2 * width;
  const float* __restrict sy = param + 3 * width;
  const float* __restrict corr = param + 4 * width;
  const float* __restrict e0 = e;
  const float* __restrict e1 = e + total;
  for (int64_t r = 0; r < rows; ++r) {
    float a0 = mx[r], a1 = my[r];
    if (!mode) {
      const float s0 = exp_gate(std::min(std::max(sx[r], lo), hi));
      const float s1 = exp_gate(std::min(std::max(sy[r], lo), hi));
      const float rho = std::fma(2.0f, sigmoid(2.0f * corr[r]), -1.0f) * 0.999f;  // tanh
      const float ey = std::fma(std::sqrt(1.0f - rho * rho), e1[r], rho * e0[r]);
      a0 = std::fma(s0, e0[r], a0);
      a1 = std::fma(s1, ey, a1);
    }
    const float norm = std::sqrt(std::fma(a0, a0, a1 * a1));
    const float scale = limit / std::max(norm, limit);
    a0 *= scale;
    a1 *= scale;
    action[r] = a0;
    action[width + r] = a1;
    out[r] = a0;
    out[total + r] = a1;
  }
}

// float32: the fused decoder. Rows go in groups of up to kGroup vectors of kLanes rows
// (the vector type below: AVX2 or AVX-512 on x86, whatever the compiler targets
// elsewhere), and a group runs the whole horizon before the next starts: per step, each
// hidden unit's four gates are dot products over the group's hidden state, accumulated
// in registers (8 or 12 of them) and put through the cell there, so the gates never go
// to memory; then the head's M logits the same way; then `choose`; then only the chosen
// component's parameters, as dot products per row (`chosen_params`: 5 of the head's 6M
// outputs per row instead of all of them, the means alone for the mode). The group's
// state stays in L1 and L2. Each output is one fixed sequence of FMAs along the hidden
// state, whatever the group's width, so a row's answer does not depend on its company.
#if defined(__AVX512F__)
constexpr int64_t kLanes = 16;
#else
constexpr int64_t kLanes = 8;
#endif
constexpr int64_t kGroup = 3;  // vectors per group: 12 accumulators, 3 state vectors, 1 weight
typedef float vf __attribute__((vector_size(kLanes * sizeof(float))));
typedef float vf_u __attribute__((vector_size(kLanes * sizeof(float)), aligned(alignof(float))));
typedef uint32_t vu __attribute__((vector_size(kLanes * sizeof(float))));

__attribute__((always_inline)) inline vf vload(const float* p) { return *reinterpret_cast<const vf_u*>(p); }
__attribute__((always_inline)) inline void vstore(float* p, vf v) { *reinterpret_cast<vf_u*>(p) = v; }
__attribute__((always_inline)) inline vf vset(float x) {  // a broadcast (vf{} + x would add 0.0 first)
#if defined(__AVX512F__)
  return (vf)_mm512_set1_ps(x);
#elif defined(__AVX__)
  return (vf)_mm256_set1_ps(x);
#else
  vf v;
  for (int64_t i = 0; i < kLanes; ++i) v[i] = x;
  return v;
#endif
}
__attribute__((always_inline)) inline vf vfma(vf a, vf b, vf c) {
#if defined(__AVX512F__)
  return (vf)_mm512_fmadd_ps((__m512)a, (__m512)b, (__m512)c);
#elif defined(__FMA__)
  return (vf)_mm256_fmadd_ps((__m256)a, (__m256)b, (__m256)c);
#else
  vf out;
  for (int64_t i = 0; i < kLanes; ++i) out[i] = std::fma(a[i], b[i], c[i]);
  return out;
#endif
}
// std::min and std::max lane by lane (a NaN in x stays).
__attribute__((always_inline)) inline vf vmax(vf x, vf lo) { return x < lo ? lo : x; }
__attribute__((always_inline)) inline vf vmin(vf x, vf hi) { return hi < x ? hi : x; }

// exp_gate, lane by lane (the same steps, every multiply-add fused).
__attribute__((always_inline)) inline vf vexp(vf x) {
  constexpr float kRound = 12582912.0f;  // 1.5 x 2^23
  x = vmin(vmax(x, vset(-87.0f)), vset(88.0f));
  const vf shifted = vfma(x, vset(1.44269504088896341f), vset(kRound));
  const vf n = shifted - kRound;
  const vf r = vfma(n, vset(-1.42860677e-6f), vfma(n, vset(-6.93145752e-1f), x));
  vf p = vset(1.0f / 720.0f);
  p = vfma(p, r, vset(1.0f / 120.0f));
  p = vfma(p, r, vset(1.0f / 24.0f));
  p = vfma(p, r, vset(1.0f / 6.0f));
  p = vfma(p, r, vset(0.5f));
  p = vfma(p, r, vset(1.0f));
  p = vfma(p, r, vset(1.0f));
  const vu bits = ((vu)shifted - 0x4B400000u + 127u) << 23;  // 2^n
  return p * (vf)bits;
}
__attribute__((always_inline)) inline vf vsigmoid(vf x) { return 1.0f / (1.0f + vexp(-x)); }

// Four outputs over RV vectors of rows: w (H, 4) their weights, k-major; h (H, width) the
// state -> out (4, width), each output starting from start (4, width) (the constant gates
// of a hidden unit) or from zero (all at the group's first row).
template <int RV>
__attribute__((always_inline)) inline void dot4(const float* __restrict w, const float* __restrict start,
                                                const float* __restrict h, float* __restrict out, int64_t hidden,
                                                int64_t width) {
  vf acc[4][RV];
  for (int q = 0; q < 4; ++q)
    for (int v = 0; v < RV; ++v) acc[q][v] = start ? vload(start + q * width + v * kLanes) : vf{};
  for (int64_t j = 0; j < hidden; ++j) {
    vf x[RV];
    for (int v = 0; v < RV; ++v) x[v] = vload(h + j * width + v * kLanes);
    for (int q = 0; q < 4; ++q) {
      const vf b = vset(w[4 * j + q]);
      for (int v = 0; v < RV; ++v) acc[q][v] = vfma(b, x[v], acc[q][v]);
    }
  }
  for (int q = 0; q < 4; ++q)
    for (int v = 0; v < RV; ++v) vstore(out + q * width + v * kLanes, acc[q][v]);
}

// The cell of n units on their gates g (n, 4, width) plus the action's part (wa (n, 4, 2),
// a (2, width)): updates c (n, width), writes hn (n, width). Not inlined: its constants
// would take registers from the products' loop.
__attribute__((noinline)) void cells(const float* __restrict g, const float* __restrict wa,
                                     const float* __restrict a, float* __restrict c, float* __restrict hn, int64_t n,
                                     int64_t width) {
  for (int64_t u = 0; u < n; ++u) {
    const float* __restrict gu = g + u * 4 * width;
    const float* __restrict wu = wa + u * 8;
    for (int64_t r = 0; r < width; r += kLanes) {
      const vf a0 = vload(a + r), a1 = vload(a + width + r);
      vf pre[4];
      for (int q = 0; q < 4; ++q)
        pre[q] = vfma(vset(wu[2 * q + 1]), a1, vfma(vset(wu[2 * q]), a0, vload(gu + q * width + r)));
      const vf i = vsigmoid(pre[0]), f = vsigmoid(pre[1]), o = vsigmoid(pre[2]), cand = vsigmoid(pre[3]);
      const vf cn = vfma(i + i, cand, f * vload(c + u * width + r)) - i;
      vstore(c + u * width + r, cn);
      vstore(hn + u * width + r, vfma(o + o, vsigmoid(cn + cn), -o));
    }
  }
}

// A step of a group of RV vectors: the hidden units' gates, kChunk units at a time into
// an L1-sized buffer, and their cells (h -> hn); then the head's logits (rounded up to a
// multiple of 4) from hn.
constexpr int64_t kChunk = 16;

template <int RV>
__attribute__((noinline)) void group_step(const float* w_gates, const float* w_action, const float* constant,
                                          const float* h, const float* action, float* c, float* hn,
                                          const float* w_logits, float* logits, int64_t hidden, int64_t quads,
                                          int64_t width) {
  alignas(64) float g[kChunk * 4 * RV * kLanes];
  for (int64_t u0 = 0; u0 < hidden; u0 += kChunk) {
    const int64_t n = std::min(kChunk, hidden - u0);
    for (int64_t u = u0; u < u0 + n; ++u)
      dot4<RV>(w_gates + u * hidden * 4, constant + u * 4 * width, h, g + (u - u0) * 4 * width, hidden, width);
    cells(g, w_action + u0 * 8, action, c + u0 * width, hn + u0 * width, n, width);
  }
  for (int64_t q = 0; q < quads; ++q)
    dot4<RV>(w_logits + q * hidden * 4, nullptr, hn, logits + q * 4 * width, hidden, width);
}

// Eight rows' hidden states out of h (H, width), columns r0..r0+7, into rows (8, H); with
// AVX2 and H a multiple of 8, in 8 x 8 blocks transposed in registers.
__attribute__((always_inline)) inline void eight_rows(const float* __restrict h, int64_t hidden, int64_t width,
                                                      int64_t r0, float* __restrict rows) {
#if defined(__AVX2__)
  if (hidden % 8 == 0) {
    for (int64_t j0 = 0; j0 < hidden; j0 += 8) {
      __m256 r[8], t[8], u[8];
      for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(h + (j0 + i) * width + r0);
      for (int i = 0; i < 4; ++i) {
        t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
      }
      for (int i = 0; i < 2; ++i) {
        u[4 * i] = _mm256_shuffle_ps(t[4 * i], t[4 * i + 2], 0x44);
        u[4 * i + 1] = _mm256_shuffle_ps(t[4 * i], t[4 * i + 2], 0xEE);
        u[4 * i + 2] = _mm256_shuffle_ps(t[4 * i + 1], t[4 * i + 3], 0x44);
        u[4 * i + 3] = _mm256_shuffle_ps(t[4 * i + 1], t[4 * i + 3], 0xEE);
      }
      for (int k = 0; k < 4; ++k) {
        _mm256_storeu_ps(rows + k * hidden + j0, _mm256_permute2f128_ps(u[k], u[k + 4], 0x20));
        _mm256_storeu_ps(rows + (k + 4) * hidden + j0, _mm256_permute2f128_ps(u[k], u[k + 4], 0x31));
      }
    }
    return;
  }
#endif
  for (int64_t i = 0; i < 8; ++i)
    for (int64_t j = 0; j < hidden; ++j) rows[i * hidden + j] = h[j * width + r0 + i];
}

// The chosen component's `used` parameters per row, bias included: dot products of the
// row's hidden state (taken out of h (H, width), eight rows at a time, into contiguous
// rows (8, H)) with that component's weights, w (M, 5, H), b (M, 5) -> param (5, width).
__attribute__((noinline)) void chosen_params(const float* __restrict h, const float* __restrict pick,
                                             const float* __restrict w, const float* __restrict b, int64_t hidden,
                                             int64_t width, int64_t rows, int64_t used, float* __restrict row8,
                                             float* __restrict param) {
  const int64_t full = hidden / kLanes * kLanes;
  for (int64_t r0 = 0; r0 < rows; r0 += 8) {
    eight_rows(h, hidden, width, r0, row8);  // width is a multiple of 8: the columns exist
    for (int64_t r = r0; r < std::min(rows, r0 + 8); ++r) {
      const float* __restrict row = row8 + (r - r0) * hidden;
      const int64_t k = static_cast<int64_t>(pick[r]);
      for (int64_t p = 0; p < used; ++p) {
        const float* __restrict wp = w + (k * 5 + p) * hidden;
        vf acc = {};
        for (int64_t j = 0; j < full; j += kLanes) acc = vfma(vload(wp + j), vload(row + j), acc);
        float sum = b[k * 5 + p];
        for (int64_t i = 0; i < kLanes; ++i) sum += acc[i];
        for (int64_t j = full; j < hidden; ++j) sum = std::fma(wp[j], row[j], sum);
        param[p * width + r] = sum;
      }
    }
  }
}

// One node type's decoder: its weights, and the inputs of all its rows (R), which `run`
// decodes a part at a time. Each part's constant gates and initial state are gathered
// from per-node and per-latent parts (x and z projected once per call, not per row):
// gates_const[:, r] = gx[:, node[r]] + gz[:, latent[r]] as the network's `_start` does.
struct Decoder {
  int64_t hidden, m, steps, total, min_width;
  bool mode, bfloat16;
  float lo, hi, limit;
  at::Tensor gx, gz, hx, hz, node, latent, action0, uniform, normal;  // contiguous
  at::Tensor w_action, bias, w_hidden_pairs, w_head_pairs;  // the weights as `pack_weights` lays them out
  at::Tensor w_gates, w_gate_action, w_logits, w_chosen, b_chosen;
  at::Tensor out;  // (S, 2, R)

  void run(int64_t begin, int64_t end) const { bfloat16 ? run_products(begin, end) : run_fused(begin, end); }

  // The rows' constant gates (4H, width), unit-major (unit, gate) for the fused loop or
  // gate-major for bfloat16's, and initial state (H, width), from their node's and latent
  // value's parts; columns past the rows stay zero.
  void start(int64_t first, int64_t rows, int64_t width, bool unit_major, float* constant, float* h0) const {
    const int64_t* nodes = node.data_ptr<int64_t>() + first;
    const int64_t* lat = latent.data_ptr<int64_t>() + first;
    const int64_t nx = gx.size(1), nz = gz.size(1);
    const float *gxp = gx.data_ptr<float>(), *gzp = gz.data_ptr<float>();
    const float *hxp = hx.data_ptr<float>(), *hzp = hz.data_ptr<float>();
    // Along the rows, feature by feature: contiguous writes, reads from one feature's few
    // node and latent columns.
    for (int64_t g = 0; g < 4 * hidden; ++g) {
      const float *x = gxp + g * nx, *z = gzp + g * nz;
      const int64_t at_row = unit_major ? (g % hidden) * 4 + g / hidden : g;
      float* out = constant + at_row * width;
      for (int64_t r = 0; r < rows; ++r) out[r] = x[nodes[r]] + z[lat[r]];
    }
    for (int64_t g = 0; g < hidden; ++g) {
      const float *x = hxp + g * nx, *z = hzp + g * nz;
      float* out = h0 + g * width;
      for (int64_t r = 0; r < rows; ++r) out[r] = x[nodes[r]] + z[lat[r]];
    }
  }

  void start_action(int64_t first, int64_t rows, int64_t width, float* action) const {
    const float* act = action0.data_ptr<float>();
    for (int64_t r = 0; r < rows; ++r) {
      action[r] = act[first + r];
      action[width + r] = act[total + first + r];
    }
  }

  // float32: rows [begin, end) in groups of up to kGroup vectors (4 vectors left go as
  // 2 + 2, not 3 + 1: a group of one keeps too few sums in flight), each over the whole
  // horizon (see `group_step`).
  void run_fused(int64_t begin, int64_t end) const {
    const int64_t vectors = (end - begin + kLanes - 1) / kLanes, quads = (m + 3) / 4;
    const int64_t most = kGroup * kLanes;
    // One 64-byte aligned workspace (torch's allocator), each buffer at a multiple of 64
    // bytes in it: an unaligned vector load that crosses a cache line costs two.
    const int64_t sizes[9] = {4 * hidden * most, hidden * most,      hidden * most, hidden * most, 2 * most,
                              4 * quads * most,  (kChooseScratchRows + m) * most, 5 * most,      8 * hidden};
    int64_t offsets[9], used_floats = 0;
    for (int i = 0; i < 9; ++i) offsets[i] = used_floats, used_floats += (sizes[i] + 15) / 16 * 16;
    at::Tensor workspace = at::empty({used_floats}, gx.options());
    float* base = workspace.data_ptr<float>();
    const auto buffer = [&](int i) { return std::span<float>(base + offsets[i], sizes[i]); };
    const auto constant = buffer(0), h = buffer(1), hn = buffer(2), c = buffer(3), action = buffer(4);
    const auto logits = buffer(5), scratch = buffer(6), param = buffer(7), row = buffer(8);
    const float *wg = w_gates.data_ptr<float>(), *wa = w_gate_action.data_ptr<float>();
    const float *wl = w_logits.data_ptr<float>(), *wc = w_chosen.data_ptr<float>();
    const float *bc = b_chosen.data_ptr<float>(), *bp = bias.data_ptr<float>();
    const float* up = uniform.data_ptr<float>();
    const float* np_ = normal.data_ptr<float>();
    float* op = out.data_ptr<float>();
    const int64_t used = mode ? 2 : 5;  // the means; and the scales and the correlation
    for (int64_t v0 = 0; v0 < vectors;) {
      const int64_t left = vectors - v0;
      const int64_t rv = left == kGroup + 1 ? 2 : std::min(left, kGroup);
      const int64_t first = begin + v0 * kLanes, rows = std::min(end - first, rv * kLanes), width = rv * kLanes;
      std::fill(constant.begin(), constant.end(), 0.0f);
      std::fill(h.begin(), h.end(), 0.0f);
      std::fill(c.begin(), c.end(), 0.0f);
      std::fill(action.begin(), action.end(), 0.0f);
      start(first, rows, width, true, constant.data(), h.data());
      start_action(first, rows, width, action.data());
      float *hp = h.data(), *hnp = hn.data();
      for (int64_t s = 0; s < steps; ++s) {
        const auto step = rv == 3 ? group_step<3> : rv == 2 ? group_step<2> : group_step<1>;
        step(wg, wa, constant.data(), hp, action.data(), c.data(), hnp, wl, logits.data(), hidden, quads, width);
        choose(logits.data(), bp, m, width, rows, mode, up + s * total + first, scratch.data());
        chosen_params(hnp, scratch.data() + width, wc, bc, hidden, width, rows, used, row.data(), param.data());
        draw(param.data(), width, rows, mode, np_ + s * 2 * total + first, total, lo, hi, limit, action.data(),
             op + s * 2 * total + first);
        std::swap(hp, hnp);
      }
      v0 += rv;
    }
  }

  // bfloat16: rows [begin, end) as one part, step by step: both products in this file's
  // kernel, the cell (`lstm_cell`), then the chosen component's parameters picked from
  // the head's full product. The state is at least `min_width` wide and a multiple of 16
  // (the kernel's vectors); the extra columns start at zero and are never read out.
  void run_products(int64_t begin, int64_t end) const {
#if NHUMAN_BF16
    const int64_t rows = end - begin;
    const int64_t width = (std::max(rows, min_width) + 15) / 16 * 16;
    const auto options = gx.options();
    at::Tensor gc = at::zeros({4 * hidden, width}, options);
    at::Tensor h = at::zeros({hidden, width}, options);
    at::Tensor action = at::zeros({2, width}, options);
    start(begin, rows, width, false, gc.data_ptr<float>(), h.data_ptr<float>());
    start_action(begin, rows, width, action.data_ptr<float>());
    at::Tensor c = at::zeros({hidden, width}, options);
    at::Tensor gates = at::empty({4 * hidden, width}, options);
    at::Tensor raw = at::empty({6 * m, width}, options);
    at::Tensor h_pairs = at::empty({hidden / 2, width}, options.dtype(at::kInt));
    float* hp = h.data_ptr<float>();
    float* ap = action.data_ptr<float>();
    float* cp = c.data_ptr<float>();
    const float* gp = gates.data_ptr<float>();
    const float* kp = gc.data_ptr<float>();
    const float* wap = w_action.data_ptr<float>();
    const float* bp = bias.data_ptr<float>();
    const float* rp = raw.data_ptr<float>();
    const float* up = uniform.data_ptr<float>() + begin;
    const float* np_ = normal.data_ptr<float>() + begin;
    float* op = out.data_ptr<float>() + begin;
    std::vector<float> scratch(static_cast<size_t>((kChooseScratchRows + m) * width)), param(5 * width);
    const int64_t used = mode ? 2 : 5;
    const auto pairs = [&] { bf16_pairs(hp, h_pairs.data_ptr<int32_t>(), hidden, width); };
    const auto product = [&](const at::Tensor& w, at::Tensor& result) {
      bf16_mm(w.data_ptr<int32_t>(), h_pairs.data_ptr<int32_t>(), result.data_ptr<float>(), w.size(0), hidden / 2,
              width);
    };
    pairs();
    for (int64_t s = 0; s < steps; ++s) {
      product(w_hidden_pairs, gates);
      lstm_cell(gp, kp, wap, ap, cp, hp, hidden, width);
      pairs();
      product(w_head_pairs, raw);
      choose(rp, bp, m, width, rows, mode, up + s * total, scratch.data());
      const float* pick = scratch.data() + width;
      for (int64_t p = 0; p < used; ++p) {  // the chosen component's, by selection over the M
        float* __restrict chosen = param.data() + p * width;
        for (int64_t r = 0; r < rows; ++r) chosen[r] = 0.0f;
        for (int64_t k = 0; k < m; ++k) {
          const float* __restrict v = rp + ((p + 1) * m + k) * width;
          const float b = bp[(p + 1) * m + k], index = static_cast<float>(k);
          for (int64_t r = 0; r < rows; ++r) chosen[r] = pick[r] == index ? v[r] + b : chosen[r];
        }
      }
      draw(param.data(), width, rows, mode, np_ + s * 2 * total, total, lo, hi, limit, ap, op + s * 2 * total);
    }
#else
    (void)begin, (void)end;
    TORCH_CHECK(false, "decode: bfloat16 needs a CPU with AVX-512 BF16");
#endif
  }
};

// The decoder's weights as its loops read them, from w_rec (4H, H + 2) with the cell part
// doubled, w_head (6M, H) and b_head (6M values): the recurrent weights' action part
// (4H, 2), which goes into the cell (two multiply-adds per gate), and the head's bias (6M);
// then bfloat16's hidden part (4H, H) and head as bfloat16 pairs along H (round to nearest
// even), or float32's layouts (see `group_step` and `chosen_params`). A loaded artifact's
// are packed once (`pack_decoder`); else on every call.
std::vector<at::Tensor> pack_weights(const char* op, const at::Tensor& w_rec, const at::Tensor& w_head,
                                     const at::Tensor& b_head, bool bfloat16) {
  TORCH_CHECK(w_rec.dim() == 2 && w_head.dim() == 2, op, ": w_rec and w_head must be 2-D");
  const int64_t hidden = w_rec.size(1) - 2, m = w_head.size(0) / 6;
  TORCH_CHECK(hidden > 0 && w_rec.size(0) == 4 * hidden, op, ": w_rec must be (4H, H + 2)");
  TORCH_CHECK(w_head.size(0) == 6 * m && w_head.size(1) == hidden && m > 0, op, ": w_head must be (6M, H)");
  TORCH_CHECK(b_head.numel() == 6 * m, op, ": b_head must hold 6M values");
  for (const at::Tensor* t : {&w_rec, &w_head, &b_head}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), op, ": float32 CPU tensors only");
  }
  TORCH_CHECK(!bfloat16 || hidden % 2 == 0, op, ": bfloat16 needs an even hidden size");
  const at::Tensor wr = w_rec.contiguous(), head = w_head.contiguous();
  const at::Tensor w_hidden = wr.narrow(1, 0, hidden).contiguous(), w_action = wr.narrow(1, hidden, 2).contiguous();
  const at::Tensor bias = b_head.reshape({-1}).contiguous();
  if (bfloat16) {
    return {w_action, bias, w_hidden.to(at::kBFloat16).contiguous().view(at::kInt),
            head.to(at::kBFloat16).contiguous().view(at::kInt)};
  }
  // (4, H units, H) -> (units, H, 4): a unit's four gates' weights side by side along k.
  const at::Tensor w_gates = w_hidden.view({4, hidden, hidden}).permute({1, 2, 0}).contiguous();
  const at::Tensor w_gate_action = w_action.view({4, hidden, 2}).permute({1, 0, 2}).contiguous();  // (units, 4, 2)
  const int64_t quads = (m + 3) / 4;
  at::Tensor logits = at::zeros({4 * quads, hidden}, head.options());  // rows past M stay zero
  logits.narrow(0, 0, m).copy_(head.narrow(0, 0, m));
  const at::Tensor w_logits = logits.view({quads, 4, hidden}).permute({0, 2, 1}).contiguous();  // (quads, H, 4)
  // The parameters (mean x, mean y, log sigma x, log sigma y, correlation) x M -> (M, 5, H).
  const at::Tensor w_chosen = head.narrow(0, m, 5 * m).view({5, m, hidden}).permute({1, 0, 2}).contiguous();
  const at::Tensor b_chosen = bias.narrow(0, m, 5 * m).view({5, m}).t().contiguous();  // (M, 5)
  return {w_action, bias, w_gates, w_gate_action, w_logits, w_chosen, b_chosen};
}

std::vector<at::Tensor> pack_decoder(const at::Tensor& w_rec, const at::Tensor& w_head, const at::Tensor& b_head,
                                     bool bfloat16) {
  TORCH_CHECK(!bfloat16 || bfloat16_supported(), "pack_decoder: bfloat16 needs a CPU with AVX-512 BF16");
  return pack_weights("pack_decoder", w_rec, w_head, b_head, bfloat16);
}

Decoder make_decoder(const char* op, const at::Tensor& gx, const at::Tensor& gz, const at::Tensor& hx,
                     const at::Tensor& hz, const at::Tensor& node, const at::Tensor& latent,
                     const at::Tensor& action0, const at::Tensor& w_rec, const at::Tensor& w_head,
                     const at::Tensor& b_head, const at::Tensor& uniform, const at::Tensor& normal,
                     double log_sigma_min, double log_sigma_max, double speed_limit, bool mode, bool bfloat16,
                     int64_t min_width, const std::vector<at::Tensor>& packed) {
  TORCH_CHECK(gx.dim() == 2 && gz.dim() == 2 && hx.dim() == 2 && hz.dim() == 2 && action0.dim() == 2 &&
                  w_rec.dim() == 2 && w_head.dim() == 2 && uniform.dim() == 2 && normal.dim() == 3,
              op, ": gates, initial states, action0, w_rec, w_head and uniform must be 2-D, normal 3-D");
  const int64_t hidden = hx.size(0), total = node.numel();
  const int64_t m = w_head.size(0) / 6, steps = uniform.size(0);
  TORCH_CHECK(gx.size(0) == 4 * hidden && gz.size(0) == 4 * hidden && hz.size(0) == hidden, op,
              ": constant gates must be (4H, .) and initial states (H, .)");
  TORCH_CHECK(gx.size(1) == hx.size(1) && gz.size(1) == hz.size(1) && gx.size(1) > 0 && gz.size(1) > 0, op,
              ": the gates' and initial states' columns must match");
  TORCH_CHECK(w_rec.size(0) == 4 * hidden && w_rec.size(1) == hidden + 2, op, ": w_rec must be (4H, H + 2)");
  TORCH_CHECK(w_head.size(0) == 6 * m && w_head.size(1) == hidden && m > 0, op, ": w_head must be (6M, H)");
  TORCH_CHECK(b_head.numel() == 6 * m, op, ": b_head must hold 6M values");
  TORCH_CHECK(node.dim() == 1 && latent.dim() == 1 && latent.numel() == total && node.scalar_type() == at::kLong &&
                  latent.scalar_type() == at::kLong,
              op, ": rows and latent must be int64 (R,)");
  TORCH_CHECK(action0.size(0) == 2 && action0.size(1) == total, op, ": action0 must be (2, R)");
  TORCH_CHECK(uniform.size(1) == total && normal.size(0) == steps && normal.size(1) == 2 && normal.size(2) == total,
              op, ": uniform must be (S, R) and normal (S, 2, R)");
  for (const at::Tensor* t : {&gx, &gz, &hx, &hz, &action0, &w_rec, &w_head, &b_head, &uniform, &normal}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), op, ": float32 CPU tensors only");
  }
  TORCH_CHECK(!bfloat16 || bfloat16_supported(), op, ": bfloat16 needs a CPU with AVX-512 BF16");
  TORCH_CHECK(!bfloat16 || hidden % 2 == 0, op, ": bfloat16 needs an even hidden size");
  Decoder d;
  d.hidden = hidden, d.m = m, d.steps = steps, d.total = total, d.min_width = min_width;
  d.mode = mode, d.bfloat16 = bfloat16;
  d.lo = static_cast<float>(log_sigma_min), d.hi = static_cast<float>(log_sigma_max);
  d.limit = static_cast<float>(speed_limit);
  d.gx = gx.contiguous(), d.gz = gz.contiguous(), d.hx = hx.contiguous(), d.hz = hz.contiguous();
  d.node = node.contiguous(), d.latent = latent.contiguous();
  const int64_t nx = gx.size(1), nz = gz.size(1);
  const int64_t* np = d.node.data_ptr<int64_t>();
  const int64_t* lp = d.latent.data_ptr<int64_t>();
  for (int64_t r = 0; r < total; ++r) {
    TORCH_CHECK(np[r] >= 0 && np[r] < nx && lp[r] >= 0 && lp[r] < nz, op, ": row ", r, " indexes outside the gates");
  }
  d.action0 = action0.contiguous(), d.uniform = uniform.contiguous(), d.normal = normal.contiguous();
  // The weights as packed (their shapes checked against `pack_weights`'), else packed now.
  const std::vector<at::Tensor> p = packed.empty() ? pack_weights(op, w_rec, w_head, b_head, bfloat16) : packed;
  const int64_t quads = (m + 3) / 4;
  using Shape = std::vector<int64_t>;
  const std::vector<Shape> shapes =
      bfloat16 ? std::vector<Shape>{{4 * hidden, 2}, {6 * m}, {4 * hidden, hidden / 2}, {6 * m, hidden / 2}}
               : std::vector<Shape>{{4 * hidden, 2}, {6 * m},         {hidden, hidden, 4}, {hidden, 4, 2},
                                    {quads, hidden, 4}, {m, 5, hidden}, {m, 5}};
  TORCH_CHECK(p.size() == shapes.size(), op, ": packed weights for the other precision");
  for (size_t i = 0; i < p.size(); ++i) {
    const bool pairs = bfloat16 && i >= 2;  // bfloat16 pairs travel as int32
    TORCH_CHECK(p[i].sizes() == at::IntArrayRef(shapes[i]) && p[i].is_contiguous() && p[i].device().is_cpu() &&
                    p[i].scalar_type() == (pairs ? at::kInt : at::kFloat),
                op, ": packed weight ", i, " does not fit this decoder");
  }
  d.w_action = p[0], d.bias = p[1];
  if (bfloat16) {
    d.w_hidden_pairs = p[2], d.w_head_pairs = p[3];
  } else {
    d.w_gates = p[2], d.w_gate_action = p[3], d.w_logits = p[4], d.w_chosen = p[5], d.b_chosen = p[6];
  }
  d.out = at::empty({steps, 2, total}, gx.options());
  return d;
}

// One part, the rows as given: gates_const (4H, R) and h0 (H, R) already per row.
at::Tensor decode(
    const at::Tensor& gates_const,  // (4H, R) constant input gates, cell part doubled
    const at::Tensor& h0,           // (H, R) initial hidden state
    const at::Tensor& action0,      // (2, R) present velocity / velocity scale
    const at::Tensor& w_rec,        // (4H, H + 2) recurrent weights, cell part doubled
    const at::Tensor& w_head,       // (6M, H) mixture head
    const at::Tensor& b_head,       // (6M, 1)
    const at::Tensor& uniform,      // (S, R) in [0, 1): mixture component by inverse CDF
    const at::Tensor& normal,       // (S, 2, R) standard normal
    double log_sigma_min,
    double log_sigma_max,
    double speed_limit,             // max speed / velocity scale
    bool mode,                      // most probable component's mean, noise ignored
    bool bfloat16) {                // the two matmuls in bfloat16 (see the top of the file)
  TORCH_CHECK(gates_const.dim() == 2 && h0.dim() == 2, "decode: gates_const and h0 must be 2-D");
  const int64_t rows = h0.size(1);
  TORCH_CHECK(gates_const.size(1) == rows, "decode: gates_const must be (4H, R)");
  if (rows == 0) return at::empty({uniform.size(0), 2, 0}, h0.options());  // nothing to decode
  const at::Tensor index = at::arange(rows, at::kLong);
  const Decoder d = make_decoder("decode", gates_const, at::zeros({gates_const.size(0), 1}, gates_const.options()),
                                 h0, at::zeros({h0.size(0), 1}, h0.options()), index, at::zeros({rows}, at::kLong),
                                 action0, w_rec, w_head, b_head, uniform, normal, log_sigma_min, log_sigma_max,
                                 speed_limit, mode, bfloat16, 1, {});
  if (rows > 0) d.run(0, rows);
  return d.out;
}

// The decoder's helper threads: long-lived (a thread made per call would start cold under
// load), each handed one task at a time. On Linux a helper is woken with the caller's CPU
// taken out of its affinity: once the process has slept (a planner's requests at 10 Hz),
// Linux may wake it onto the caller's own CPU (seen on a VM, where the idle vCPU counts as
// busy), and there it waits until the caller has decoded every part alone.
class HelperPool;
HelperPool& helper_pool();

class HelperPool {
 public:
  HelperPool() {
#if defined(__linux__)
    // The lock is held across a fork (a helper holding it then would leave the child's
    // locked for good), and the child, which has none of the parent's threads, starts afresh.
    pthread_atfork([] { helper_pool().lock_.lock(); }, [] { helper_pool().lock_.unlock(); },
                   [] {
                     HelperPool& pool = helper_pool();  // its one thread holds the lock
                     pool.idle_.clear();  // leaked: they belong to threads the child does not have
                     pool.count_ = 0;
                     pool.have_allowed_ = false;
                     current_ = nullptr;
                     pool.lock_.unlock();
                   });
#endif
  }

  std::atomic<bool> steering{true};  // off only to measure what it buys (decoder_bench.py)

  // Hands the task to an idle helper, or a new one -> false where none can take it (the
  // pool is at its bound, or no thread could be made): the caller does the work itself.
  bool launch(std::function<void()> task) {
    Helper* h = nullptr;
    bool have_mask = false;
#if defined(__linux__)
    cpu_set_t mask;
#endif
    {
      std::lock_guard<std::mutex> hold(lock_);
      if (!idle_.empty()) {
        h = idle_.back();
        idle_.pop_back();
      } else if (count_ >= bound()) {
        return false;
      } else {
        ++count_;
      }
#if defined(__linux__)
      if (!have_allowed_)  // the CPUs helpers may use: those of the first caller
        have_allowed_ = sched_getaffinity(0, sizeof allowed_, &allowed_) == 0;
      have_mask = have_allowed_;
      mask = allowed_;
#endif
    }
    int avoid = -1;
#if defined(__linux__)
    if (have_mask && steering) {
      avoid = sched_getcpu();
      if (avoid >= 0 && CPU_ISSET(avoid, &mask) && CPU_COUNT(&mask) >= 2) CPU_CLR(avoid, &mask);
    }
#endif
    if (h == nullptr) {  // a new helper; never freed: it may outlive static destruction
      h = new Helper;
      h->task = std::move(task);
      try {
        std::thread([=, this] {
#if defined(__linux__)
          pthread_setname_np(pthread_self(), "nhuman-decoder");  // so top -H and /proc name it
          if (have_mask && sched_setaffinity(0, sizeof mask, &mask) == 0) h->avoided = avoid;
#endif
          loop(h);
        }).detach();
      } catch (const std::system_error&) {
        delete h;
        std::lock_guard<std::mutex> hold(lock_);
        --count_;
        return false;
      }
      return true;
    }
#if defined(__linux__)
    if (have_mask && h->avoided != avoid) {
      h->avoided = sched_setaffinity(h->tid, sizeof mask, &mask) == 0 ? avoid : kUnknown;
    }
#endif
    {
      std::lock_guard<std::mutex> hold(h->lock);
      h->task = std::move(task);
    }
    h->wake.notify_one();
    return true;
  }

  // The calling helper back among the idle ones, once per task (no-op on other threads): a
  // task calls it before its caller can see the work done, so that the next call finds this
  // helper, steered and warm, rather than making another.
  void release() {
    Helper* const h = current_;
    if (h == nullptr) return;
    current_ = nullptr;
    std::lock_guard<std::mutex> hold(lock_);
    idle_.push_back(h);
  }

 private:
  static constexpr int kUnknown = -2;  // a helper's affinity after a failed change

  struct Helper {
    std::mutex lock;
    std::condition_variable wake;
    std::function<void()> task;
    int tid = 0;
    int avoided = kUnknown;  // the CPU left out of its affinity (-1: none left out)
  };

  // Helpers at most: some more than the CPUs, for calls at once and helpers late to wake.
  static int64_t bound() { return 2 * std::max<int64_t>(1, std::thread::hardware_concurrency()) + 2; }

  void loop(Helper* h) {
#if defined(__linux__)
    h->tid = static_cast<int>(syscall(SYS_gettid));
#endif
    for (;;) {
      std::function<void()> task;
      {
        std::unique_lock<std::mutex> hold(h->lock);
        h->wake.wait(hold, [h] { return static_cast<bool>(h->task); });
        task = std::move(h->task);
        h->task = nullptr;
      }
      current_ = h;
      task();  // never throws: decode_rows's work keeps its failure for the caller
      release();
    }
  }

  static thread_local Helper* current_;  // the task this helper runs, until released

  std::mutex lock_;
  std::vector<Helper*> idle_;
  int64_t count_ = 0;  // helpers made
  bool have_allowed_ = false;
#if defined(__linux__)
  cpu_set_t allowed_;
#endif
};

thread_local HelperPool::Helper* HelperPool::current_ = nullptr;

HelperPool& helper_pool() {
  static HelperPool* const pool = new HelperPool;  // never destroyed: helpers outlive exit
  return *pool;
}

bool launch_helper(std::function<void()> task) { return helper_pool().launch(std::move(task)); }
void release_helper() { helper_pool().release(); }

// Whether helpers are woken away from the caller's CPU (the default) -> the previous setting.
bool steer_helpers(bool on) { return helper_pool().steering.exchange(on); }

// All rows of one node type, in `parts` consecutive parts taken one at a time by `threads`
// threads (this one and threads - 1 more), without the GIL: gates_const and h0 of row r
// are gx[:, node[r]] + gz[:, latent[r]] and hx[:, node[r]] + hz[:, latent[r]]. Each part's
// state is at least 16 wide. -> actions (S, 2, R), scaled like action0.
at::Tensor decode_rows(const at::Tensor& gx, const at::Tensor& gz, const at::Tensor& hx, const at::Tensor& hz,
                       const at::Tensor& node, const at::Tensor& latent, const at::Tensor& action0,
                       const at::Tensor& w_rec, const at::Tensor& w_head, const at::Tensor& b_head,
                       const at::Tensor& uniform, const at::Tensor& normal, double log_sigma_min,
                       double log_sigma_max, double speed_limit, bool mode, bool bfloat16, int64_t parts,
                       int64_t threads, const std::vector<at::Tensor>& packed) {
  TORCH_CHECK(parts >= 1 && threads >= 1, "decode_rows: parts and threads must be at least 1");
  Decoder d = make_decoder("decode_rows", gx, gz, hx, hz, node, latent, action0, w_rec, w_head, b_head, uniform,
                           normal, log_sigma_min, log_sigma_max, speed_limit, mode, bfloat16, 16, packed);
  const int64_t total = d.total;
  parts = std::min(parts, std::max<int64_t>(total, 1));
  threads = std::min(threads, parts);
  // Shared with the helpers, which may start after this call has returned (they then find
  // no part left): the state lives as long as the last of them.
  struct Shared {
    Decoder d;
    int64_t parts;
    std::atomic<int64_t> next{0}, done{0};
    std::atomic<bool> failed{false};
    std::exception_ptr failure;
    std::mutex lock;
    std::condition_variable finished;
  };
  const auto shared = std::make_shared<Shared>();
  shared->d = std::move(d);
  shared->parts = parts;
  const auto work = [](Shared& sh) {
    c10::InferenceMode guard;  // thread-local
    for (int64_t i = sh.next.fetch_add(1); i < sh.parts;) {  // sh.d only with a part taken
      if (!sh.failed) {  // after a failure the parts left are only counted
        try {
          const int64_t rows = sh.d.total;
          sh.d.run(rows * i / sh.parts, rows * (i + 1) / sh.parts);
        } catch (...) {
          std::lock_guard<std::mutex> hold(sh.lock);
          if (!sh.failure) sh.failure = std::current_exception();
          sh.failed = true;
        }
      }
      const int64_t next = sh.next.fetch_add(1);  // taken before part i counts as done
      if (next >= sh.parts) release_helper();    // so a helper is idle again before its caller returns
      if (sh.done.fetch_add(1) + 1 == sh.parts) {
        std::lock_guard<std::mutex> hold(sh.lock);
        sh.finished.notify_all();
      }
      i = next;
    }
    release_helper();  // one that found no part left
  };
  for (int64_t t = 1; t < threads; ++t)  // with fewer helpers, the caller takes more parts
    if (!launch_helper([shared, work] { work(*shared); })) break;
  work(*shared);
  {
    std::unique_lock<std::mutex> hold(shared->lock);
    shared->finished.wait(hold, [&] { return shared->done.load() == shared->parts; });
  }
  // The inputs go with this call: a helper late to wake may hold `shared` last, and a tensor
  // made from a numpy array frees it under the GIL, which ends such a thread (and the
  // process) once Python is finalizing.
  at::Tensor out = std::move(shared->d.out);
  shared->d = Decoder{};
  if (shared->failure) std::rethrow_exception(shared->failure);
  return out;
}

// out (width) = bias + the sum over k of v1[k] w1[k, :] (k < k1), then of v2[k] w2[k, :]
// (k < k2), rows of w1 and w2 `width` apart: each output one sequence of FMAs in that
// order (a plain loop's), four vectors of outputs at a time kept in registers.
void accumulate_rows(const float* bias, const float* v1, const float* w1, int64_t k1, const float* v2,
                     const float* w2, int64_t k2, int64_t width, float* out) {
  int64_t n = 0;
  for (; n + 4 * kLanes <= width; n += 4 * kLanes) {
    vf a[4];
    for (int q = 0; q < 4; ++q) a[q] = vload(bias + n + q * kLanes);
    for (int64_t k = 0; k < k1; ++k) {
      const vf b = vset(v1[k]);
      const float* w = w1 + k * width + n;
      for (int q = 0; q < 4; ++q) a[q] = vfma(b, vload(w + q * kLanes), a[q]);
    }
    for (int64_t k = 0; k < k2; ++k) {
      const vf b = vset(v2[k]);
      const float* w = w2 + k * width + n;
      for (int q = 0; q < 4; ++q) a[q] = vfma(b, vload(w + q * kLanes), a[q]);
    }
    for (int q = 0; q < 4; ++q) vstore(out + n + q * kLanes, a[q]);
  }
  for (; n + kLanes <= width; n += kLanes) {
    vf a = vload(bias + n);
    for (int64_t k = 0; k < k1; ++k) a = vfma(vset(v1[k]), vload(w1 + k * width + n), a);
    for (int64_t k = 0; k < k2; ++k) a = vfma(vset(v2[k]), vload(w2 + k * width + n), a);
    vstore(out + n, a);
  }
  for (; n < width; ++n) {
    float a = bias[n];
    for (int64_t k = 0; k < k1; ++k) a = std::fma(v1[k], w1[k * width + n], a);
    for (int64_t k = 0; k < k2; ++k) a = std::fma(v2[k], w2[k * width + n], a);
    out[n] = a;
  }
}

// An LSTM's weights as its loop reads them: group g of (G, In, 4H), (G, H, 4H) and
// (G, 1, 4H) weights, each multiplied by the (4H) gate scale that doubles the cell part.
struct ScaledLstm {
  int64_t in = 0, hidden = 0;
  std::vector<float> w_in, w_rec, b_in;

  ScaledLstm(const at::Tensor& weight_ih, const at::Tensor& weight_hh, const at::Tensor& bias,
             const at::Tensor& gate_scale, int64_t g)
      : in(weight_ih.size(1)), hidden(weight_hh.size(1)) {
    const int64_t width = 4 * hidden;
    const float* wig = weight_ih.data_ptr<float>() + g * in * width;
    const float* whg = weight_hh.data_ptr<float>() + g * hidden * width;
    const float* bg = bias.data_ptr<float>() + g * width;
    const float* scale = gate_scale.data_ptr<float>();
    w_in.resize(static_cast<size_t>(in * width));
    w_rec.resize(static_cast<size_t>(hidden * width));
    b_in.resize(static_cast<size_t>(width));
    for (int64_t k = 0; k < in; ++k)
      for (int64_t n = 0; n < width; ++n) w_in[k * width + n] = wig[k * width + n] * scale[n];
    for (int64_t k = 0; k < hidden; ++k)
      for (int64_t n = 0; n < width; ++n) w_rec[k * width + n] = whg[k * width + n] * scale[n];
    for (int64_t n = 0; n < width; ++n) b_in[n] = bg[n] * scale[n];
  }

  // Final (h, c) (rows, H) of `rows` sequences x (rows, steps, In), from a zero state, the
  // state carried over unchanged where mask (rows, steps) is false. Row by row: each input
  // or state value adds one contiguous row of 4H to the gates (`accumulate_rows`), then
  // the cell as in `lstm_cell`.
  void run(const float* x, const bool* mask, int64_t rows, int64_t steps, float* h, float* c) const {
    const int64_t width = 4 * hidden;
    std::fill(h, h + rows * hidden, 0.0f);
    std::fill(c, c + rows * hidden, 0.0f);
    std::vector<float> gates(static_cast<size_t>(width));
    for (int64_t b = 0; b < rows; ++b) {
      float* __restrict hr = h + b * hidden;
      float* __restrict cr = c + b * hidden;
      for (int64_t t = 0; t < steps; ++t) {
        if (!mask[b * steps + t]) continue;
        const float* gt = gates.data();
        accumulate_rows(b_in.data(), x + (b * steps + t) * in, w_in.data(), in, hr, w_rec.data(), hidden, width,
                        gates.data());
        for (int64_t j = 0; j < hidden; ++j) {
          const float i = sigmoid(gt[j]);
          const float f = sigmoid(gt[hidden + j]);
          const float o = sigmoid(gt[2 * hidden + j]);
          const float gg = sigmoid(gt[3 * hidden + j]);
          const float cn = std::fma(2.0f * i, gg, f * cr[j]) - i;
          cr[j] = cn;
          hr[j] = std::fma(2.0f * o, sigmoid(2.0f * cn), -o);
        }
      }
    }
  }
};

void check_lstm(const at::Tensor& weight_ih, const at::Tensor& weight_hh, const at::Tensor& bias,
                const at::Tensor& gate_scale, int64_t groups, int64_t in, const char* op) {
  const int64_t width = 4 * weight_hh.size(1);
  TORCH_CHECK(weight_ih.dim() == 3 && weight_hh.dim() == 3 && bias.dim() == 3, op, ": LSTM weights must be 3-D");
  TORCH_CHECK(weight_ih.size(0) == groups && weight_ih.size(1) == in && weight_ih.size(2) == width, op,
              ": weight_ih must be (G, In, 4H)");
  TORCH_CHECK(weight_hh.size(0) == groups && weight_hh.size(2) == width, op, ": weight_hh must be (G, H, 4H)");
  TORCH_CHECK(bias.size(0) == groups && bias.numel() == groups * width, op, ": bias must be (G, 1, 4H)");
  TORCH_CHECK(gate_scale.numel() == width, op, ": gate_scale must hold 4H values");
  for (const at::Tensor* t : {&weight_ih, &weight_hh, &bias, &gate_scale}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu() && t->is_contiguous(), op,
                ": LSTM weights must be contiguous float32 CPU tensors");
  }
}

// model.network.TypedLSTM.forward: G independent LSTMs over B rows and T steps, the state
// carried over unchanged where the mask is False; the weights come unscaled, with the
// gate scale (4H) that doubles the cell part. -> final (h, c), each (G, B, H).
std::tuple<at::Tensor, at::Tensor> masked_lstm(const at::Tensor& x,          // (G, B, T, In)
                                               const at::Tensor& mask,       // (G, B, T) bool
                                               const at::Tensor& weight_ih,  // (G, In, 4H)
                                               const at::Tensor& weight_hh,  // (G, H, 4H)
                                               const at::Tensor& bias,       // (G, 1, 4H)
                                               const at::Tensor& gate_scale) {  // (4H,)
  TORCH_CHECK(x.dim() == 4 && mask.dim() == 3, "masked_lstm: x must be 4-D, mask 3-D");
  TORCH_CHECK(x.scalar_type() == at::kFloat && x.device().is_cpu(), "masked_lstm: float32 CPU tensors only");
  const int64_t groups = x.size(0), rows = x.size(1), steps = x.size(2);
  TORCH_CHECK(mask.size(0) == groups && mask.size(1) == rows && mask.size(2) == steps && mask.scalar_type() == at::kBool,
              "masked_lstm: mask must be bool (G, B, T)");
  const at::Tensor wi = weight_ih.contiguous(), wh = weight_hh.contiguous(), bc = bias.contiguous();
  const at::Tensor sc = gate_scale.contiguous();
  check_lstm(wi, wh, bc, sc, groups, x.size(3), "masked_lstm");
  const int64_t hidden = wh.size(1);
  const at::Tensor xc = x.contiguous(), m = mask.contiguous();
  at::Tensor h = at::empty({groups, rows, hidden}, x.options());
  at::Tensor c = at::empty({groups, rows, hidden}, x.options());
  for (int64_t g = 0; g < groups; ++g) {
    const ScaledLstm lstm(wi, wh, bc, sc, g);
    lstm.run(xc.data_ptr<float>() + g * rows * steps * lstm.in, m.data_ptr<bool>() + g * rows * steps, rows, steps,
             h.data_ptr<float>() + g * rows * hidden, c.data_ptr<float>() + g * rows * hidden);
  }
  return {h, c};
}

// out (rows, O) = in (rows, I) w^T + b for w (O, I), given transposed (I, O): per row, each
// input adds one row of it to the outputs (`accumulate_rows`).
void linear_rows(const float* in, int64_t rows, int64_t inputs, const float* wt, const float* b, int64_t outputs,
                 float* out, bool relu) {
  int64_t r = 0;
  // Four rows at a time where the outputs fill whole blocks: each weight vector is read once
  // for the four (wide weights come from L2), the sums in the same order as one row's.
  if (outputs % (4 * kLanes) == 0) {
    for (; r + 4 <= rows; r += 4) {
      for (int64_t n = 0; n < outputs; n += 4 * kLanes) {
        vf a[4][4];
        for (int i = 0; i < 4; ++i)
          for (int q = 0; q < 4; ++q) a[i][q] = vload(b + n + q * kLanes);
        for (int64_t k = 0; k < inputs; ++k) {
          const float* w = wt + k * outputs + n;
          const vf w0 = vload(w), w1 = vload(w + kLanes), w2 = vload(w + 2 * kLanes), w3 = vload(w + 3 * kLanes);
          for (int i = 0; i < 4; ++i) {
            const vf v = vset(in[(r + i) * inputs + k]);
            a[i][0] = vfma(v, w0, a[i][0]);
            a[i][1] = vfma(v, w1, a[i][1]);
            a[i][2] = vfma(v, w2, a[i][2]);
            a[i][3] = vfma(v, w3, a[i][3]);
          }
        }
        for (int i = 0; i < 4; ++i)
          for (int q = 0; q < 4; ++q) vstore(out + (r + i) * outputs + n + q * kLanes, a[i][q]);
      }
      if (relu)
        for (int64_t i = r * outputs; i < (r + 4) * outputs; ++i) out[i] = out[i] > 0.0f ? out[i] : 0.0f;
    }
  }
  for (; r < rows; ++r) {
    float* __restrict o = out + r * outputs;
    accumulate_rows(b, in + r * inputs, wt, inputs, nullptr, nullptr, 0, outputs, o);
    if (relu)
      for (int64_t n = 0; n < outputs; ++n) o[n] = o[n] > 0.0f ? o[n] : 0.0f;
  }
}

constexpr int64_t kNodeWeights = 24;  // per node type in `encode_rows`' weights

// The encoders, p(z|x) and the decoder's per-node start of every row in one call, the
// rows sorted by node type (`counts` rows of each): model.network's `encode` (history,
// edge and edge-influence encoders, the plan's bidirectional LSTM) -> x (B, X), the
// prior's logits (B, N_K * K_z), and per type its rows' decoder input gates (4H, n) and
// initial state (H, n) from x (`decoder_start_nodes`; zero-size where the type's decoder
// weights are not given). Every output is a function of its own row alone.
//
// weights, per type: history LSTM (4: `masked_lstm`'s), edge LSTMs (4, one group per edge
// type), edge-influence forward and backward LSTMs (4 + 4), the prior's two layers TRANSPOSED
// with their biases ((X, Hp), (Hp), (Hp, Z), (Z)), the decoder start (its input and
// initial-state weights' x part TRANSPOSED, (X, 4H) and (X, H), and their biases); then the plan encoder's two directions (4: two groups).
// flags, per type: combine the neighbours by mean (1) or sum (0); edge influence by
// bidirectional LSTM (0), sum (1) or max (2).
std::vector<at::Tensor> encode_rows(const at::Tensor& history, const at::Tensor& history_mask,
                                    const at::Tensor& neighbors, const at::Tensor& neighbor_count,
                                    const at::Tensor& edge_mask, const at::Tensor& plan, const at::Tensor& plan_mask,
                                    const at::Tensor& state_scale, at::IntArrayRef counts, at::IntArrayRef flags,
                                    const std::vector<at::Tensor>& weights) {
  const char* op = "encode_rows";
  TORCH_CHECK(history.dim() == 3 && history_mask.dim() == 2 && neighbors.dim() == 4 && neighbor_count.dim() == 3 &&
                  edge_mask.dim() == 2 && plan.dim() == 3 && plan_mask.dim() == 1,
              op, ": history (B, T, D), history_mask (B, T), neighbors (B, K, T, D), neighbor_count (B, K, T), "
                  "edge_mask (B, K), plan (B, S, D), plan_mask (B,)");
  const int64_t rows = history.size(0), steps = history.size(1), dim = history.size(2);
  const int64_t kinds = neighbors.size(1), plan_steps = plan.size(1), types = static_cast<int64_t>(counts.size());
  TORCH_CHECK(history_mask.size(0) == rows && history_mask.size(1) == steps && neighbors.size(0) == rows &&
                  neighbors.size(2) == steps && neighbors.size(3) == dim && neighbor_count.size(0) == rows &&
                  neighbor_count.size(1) == kinds && neighbor_count.size(2) == steps && edge_mask.size(0) == rows &&
                  edge_mask.size(1) == kinds && plan.size(0) == rows && plan.size(2) == dim &&
                  plan_mask.size(0) == rows && state_scale.numel() == dim,
              op, ": the inputs' sizes do not match");
  for (const at::Tensor* t : {&history, &neighbors, &neighbor_count, &plan, &state_scale}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), op, ": float32 CPU tensors only");
  }
  for (const at::Tensor* t : {&history_mask, &edge_mask, &plan_mask}) {
    TORCH_CHECK(t->scalar_type() == at::kBool && t->device().is_cpu(), op, ": masks must be bool CPU tensors");
  }
  TORCH_CHECK(types >= 1, op, ": at least one node type");
  TORCH_CHECK(static_cast<int64_t>(flags.size()) == 2 * types, op, ": two flags per node type");
  TORCH_CHECK(static_cast<int64_t>(weights.size()) == kNodeWeights * types + 4, op, ": ", kNodeWeights,
              " weights per node type and 4 for the plan");
  int64_t total = 0;
  for (const int64_t n : counts) {
    TORCH_CHECK(n >= 0, op, ": negative row count");
    total += n;
  }
  TORCH_CHECK(total == rows, op, ": the node types' row counts must add up to the rows");
  std::vector<at::Tensor> w;
  for (const at::Tensor& t : weights) {
    TORCH_CHECK(t.scalar_type() == at::kFloat && t.device().is_cpu(), op, ": float32 CPU weights only");
    w.push_back(t.contiguous());
  }
  const at::Tensor hist = history.contiguous(), nb = neighbors.contiguous(), cnt = neighbor_count.contiguous();
  const at::Tensor hm = history_mask.contiguous(), em = edge_mask.contiguous();
  const at::Tensor pl = plan.contiguous(), pm = plan_mask.contiguous(), sc = state_scale.contiguous();
  const float* scale = sc.data_ptr<float>();

  // The plan encoder's two directions (hidden Hp each), over the connected rows only.
  const at::Tensor* pw = &w[kNodeWeights * types];
  check_lstm(pw[0], pw[1], pw[2], pw[3], 2, dim, op);
  const int64_t plan_hidden = pw[1].size(1);
  const int64_t history_hidden = w[1].size(1);
  int64_t edge_out = 0;  // the edge influence's width, the same for every type
  {
    const int64_t he = w[5].size(1), hi = w[9].size(1);
    edge_out = flags[1] == 0 ? 4 * hi : he;
  }
  const int64_t x_dim = history_hidden + edge_out + 2 * plan_hidden;
  at::Tensor x = at::zeros({rows, x_dim}, history.options());
  float* xp = x.data_ptr<float>();
  {
    const ScaledLstm forward(pw[0], pw[1], pw[2], pw[3], 0), backward(pw[0], pw[1], pw[2], pw[3], 1);
    const float* pp = pl.data_ptr<float>();
    const bool* pmp = pm.data_ptr<bool>();
    std::vector<float> seq(static_cast<size_t>(2 * plan_steps * dim)), h(2 * plan_hidden), c(2 * plan_hidden);
    const int64_t ones_size = std::max<int64_t>(plan_steps, 1);
    const std::unique_ptr<bool[]> ones(new bool[static_cast<size_t>(ones_size)]);
    std::fill(ones.get(), ones.get() + ones_size, true);
    for (int64_t b = 0; b < rows && plan_steps > 0; ++b) {
      if (!pmp[b]) continue;
      for (int64_t t = 0; t < plan_steps; ++t)
        for (int64_t d = 0; d < dim; ++d) {
          const float v = pp[(b * plan_steps + t) * dim + d] / scale[d];
          seq[t * dim + d] = v;                                     // forward
          seq[(plan_steps + plan_steps - 1 - t) * dim + d] = v;     // backward: time reversed
        }
      const bool* mask = ones.get();
      forward.run(seq.data(), mask, 1, plan_steps, h.data(), c.data());
      backward.run(seq.data() + plan_steps * dim, mask, 1, plan_steps, h.data() + plan_hidden, c.data());
      float* out = xp + b * x_dim + history_hidden + edge_out;
      std::copy(h.begin(), h.end(), out);
    }
  }

  at::Tensor logits;
  std::vector<at::Tensor> starts;
  int64_t first = 0;
  for (int64_t type = 0; type < types; ++type) {
    const int64_t n = counts[type];
    const at::Tensor* tw = &w[kNodeWeights * type];
    const bool mean = flags[2 * type] != 0;
    const int64_t influence = flags[2 * type + 1];
    TORCH_CHECK(influence >= 0 && influence <= 2, op, ": edge influence flag must be 0, 1 or 2");
    check_lstm(tw[0], tw[1], tw[2], tw[3], 1, dim, op);
    check_lstm(tw[4], tw[5], tw[6], tw[7], kinds, 2 * dim, op);
    const int64_t he = tw[5].size(1), hi = tw[9].size(1);
    check_lstm(tw[8], tw[9], tw[10], tw[11], 1, he, op);
    check_lstm(tw[12], tw[13], tw[14], tw[15], 1, he, op);
    TORCH_CHECK(tw[1].size(1) == history_hidden && (influence == 0 ? 4 * hi : he) == edge_out, op,
                ": every node type's encoders must have the same widths");
    const int64_t prior_hidden = tw[16].size(1), z = tw[18].size(1);
    TORCH_CHECK(tw[16].dim() == 2 && tw[16].size(0) == x_dim && tw[17].numel() == prior_hidden &&
                    tw[18].dim() == 2 && tw[18].size(0) == prior_hidden && tw[19].numel() == z,
                op, ": prior weights must be (X, Hp), (Hp), (Hp, Z), (Z)");
    if (type == 0) logits = at::empty({rows, z}, history.options());
    TORCH_CHECK(logits.size(1) == z, op, ": every node type's prior must have the same number of logits");
    if (n == 0) {
      starts.push_back(at::empty({0}, history.options()));
      starts.push_back(at::empty({0}, history.options()));
      continue;
    }
    // Scaled history and neighbours of the type's rows.
    std::vector<float> own(static_cast<size_t>(n * steps * dim));
    const float* hp = hist.data_ptr<float>() + first * steps * dim;
    for (int64_t i = 0; i < n * steps * dim; ++i) own[i] = hp[i] / scale[i % dim];
    const bool* own_mask = hm.data_ptr<bool>() + first * steps;
    std::vector<float> h(static_cast<size_t>(n * std::max({history_hidden, he, hi}))), c(h.size());
    const ScaledLstm history_lstm(tw[0], tw[1], tw[2], tw[3], 0);
    history_lstm.run(own.data(), own_mask, n, steps, h.data(), c.data());
    for (int64_t b = 0; b < n; ++b)
      std::copy(h.data() + b * history_hidden, h.data() + (b + 1) * history_hidden, xp + (first + b) * x_dim);
    // Edge encoders: per edge type, the node's history beside its combined neighbours.
    std::vector<float> edge_in(static_cast<size_t>(n * steps * 2 * dim));
    std::vector<float> encoded(static_cast<size_t>(n * kinds * he));  // (n, K, He)
    const float* np_ = nb.data_ptr<float>() + first * kinds * steps * dim;
    const float* cp = cnt.data_ptr<float>() + first * kinds * steps;
    for (int64_t k = 0; k < kinds; ++k) {
      for (int64_t b = 0; b < n; ++b)
        for (int64_t t = 0; t < steps; ++t) {
          float* e = edge_in.data() + (b * steps + t) * 2 * dim;
          const float count = std::max(cp[(b * kinds + k) * steps + t], 1.0f);
          for (int64_t d = 0; d < dim; ++d) {
            e[d] = own[(b * steps + t) * dim + d];
            const float v = np_[((b * kinds + k) * steps + t) * dim + d] / scale[d];
            e[dim + d] = mean ? v / count : v;
          }
        }
      const ScaledLstm edge_lstm(tw[4], tw[5], tw[6], tw[7], k);
      edge_lstm.run(edge_in.data(), own_mask, n, steps, h.data(), c.data());
      for (int64_t b = 0; b < n; ++b) std::copy(h.data() + b * he, h.data() + (b + 1) * he, &encoded[(b * kinds + k) * he]);
    }
    const bool* present = em.data_ptr<bool>() + first * kinds;
    if (influence == 0) {  // bidirectional LSTM over the edge types
      std::vector<float> reversed(encoded.size());
      const std::unique_ptr<bool[]> reversed_mask(new bool[static_cast<size_t>(n * kinds)]);
      for (int64_t b = 0; b < n; ++b)
        for (int64_t k = 0; k < kinds; ++k) {
          std::copy(&encoded[(b * kinds + k) * he], &encoded[(b * kinds + k) * he] + he,
                    &reversed[(b * kinds + kinds - 1 - k) * he]);
          reversed_mask[b * kinds + kinds - 1 - k] = present[b * kinds + k];
        }
      std::vector<float> fh(static_cast<size_t>(n * hi)), fc(fh.size()), bh(fh.size()), bc(fh.size());
      const ScaledLstm forward(tw[8], tw[9], tw[10], tw[11], 0), backward(tw[12], tw[13], tw[14], tw[15], 0);
      forward.run(encoded.data(), present, n, kinds, fh.data(), fc.data());
      backward.run(reversed.data(), reversed_mask.get(), n, kinds, bh.data(), bc.data());
      for (int64_t b = 0; b < n; ++b) {
        float* out = xp + (first + b) * x_dim + history_hidden;
        for (const std::vector<float>* part : {&fh, &bh, &fc, &bc}) {
          std::copy(part->data() + b * hi, part->data() + (b + 1) * hi, out);
          out += hi;
        }
      }
    } else {  // sum, or max (zero without edges), over the present edge types
      for (int64_t b = 0; b < n; ++b) {
        float* out = xp + (first + b) * x_dim + history_hidden;
        bool any = false;
        for (int64_t k = 0; k < kinds; ++k) any = any || present[b * kinds + k];
        for (int64_t j = 0; j < he; ++j) {
          float acc = influence == 1 ? 0.0f : -1e9f;
          for (int64_t k = 0; k < kinds; ++k) {
            const float v = encoded[(b * kinds + k) * he + j];
            if (influence == 1)
              acc += present[b * kinds + k] ? v : 0.0f;
            else if (present[b * kinds + k])
              acc = std::max(acc, v);
          }
          out[j] = influence == 2 && !any ? 0.0f : acc;
        }
      }
    }
    // p(z|x) of the type's rows.
    const float* xt = xp + first * x_dim;
    std::vector<float> hidden(static_cast<size_t>(n * prior_hidden));
    linear_rows(xt, n, x_dim, tw[16].data_ptr<float>(), tw[17].data_ptr<float>(), prior_hidden, hidden.data(), true);
    linear_rows(hidden.data(), n, prior_hidden, tw[18].data_ptr<float>(), tw[19].data_ptr<float>(), z,
                logits.data_ptr<float>() + first * z, false);
    // The decoder's start from x: input gates (4H, n) and initial state (H, n).
    for (int i = 0; i < 2; ++i) {
      const at::Tensor &wt = tw[20 + 2 * i], &bias = tw[21 + 2 * i];
      if (wt.numel() == 0) {
        starts.push_back(at::empty({0}, history.options()));
        continue;
      }
      TORCH_CHECK(wt.dim() == 2 && wt.size(0) == x_dim && bias.numel() == wt.size(1), op,
                  ": decoder start weights must be (X, O) with O biases");
      const int64_t outs = wt.size(1);
      std::vector<float> rowwise(static_cast<size_t>(n * outs));
      linear_rows(xt, n, x_dim, wt.data_ptr<float>(), bias.data_ptr<float>(), outs, rowwise.data(), false);
      at::Tensor start = at::empty({outs, n}, history.options());
      float* sp = start.data_ptr<float>();
      for (int64_t b = 0; b < n; ++b)
        for (int64_t o = 0; o < outs; ++o) sp[o * n + b] = rowwise[b * outs + o];
      starts.push_back(start);
    }
    first += n;
  }
  std::vector<at::Tensor> out{x, logits};
  out.insert(out.end(), starts.begin(), starts.end());
  return out;
}

// Positions from the decoder's actions: each node type's (S, 2, m) actions (S = steps),
// scaled like action0, in row order -> (R, S, 2) metres, each row's cumulative sum of action x scale x
// dt, as torch computes `cumsum(actions * scale * dt, dim=1)` (products in float32, sums
// in double).
at::Tensor integrate(const std::vector<at::Tensor>& parts, int64_t steps, double scale, double dt) {
  TORCH_CHECK(steps >= 0, "integrate: steps must not be negative");
  int64_t total = 0;
  for (const at::Tensor& a : parts) {
    TORCH_CHECK(a.dim() == 3 && a.size(1) == 2 && a.scalar_type() == at::kFloat && a.device().is_cpu(),
                "integrate: each part must be float32 (S, 2, m)");
    TORCH_CHECK(a.size(0) == steps, "integrate: a part's horizon is not steps");
    total += a.size(2);
  }
  at::Tensor out = at::empty({total, steps, 2}, at::kFloat);
  float* op = out.data_ptr<float>();
  const float fs = static_cast<float>(scale), fdt = static_cast<float>(dt);
  int64_t row = 0;
  for (const at::Tensor& part : parts) {
    const at::Tensor a = part.contiguous();
    const float* ap = a.data_ptr<float>();
    const int64_t m = a.size(2);
    for (int64_t r = 0; r < m; ++r, ++row) {
      double sum[2] = {0.0, 0.0};
      for (int64_t t = 0; t < steps; ++t)
        for (int d = 0; d < 2; ++d) {
          sum[d] += static_cast<double>((ap[(t * 2 + d) * m + r] * fs) * fdt);
          op[(row * steps + t) * 2 + d] = static_cast<float>(sum[d]);
        }
    }
  }
  return out;
}

// z ~ p(z|x) by the inverse CDF for each sample (model.network.latent_from_uniform):
// logits (B, N_K, K_z), sample_row (R) the row each sample draws for, uniform (R) in
// [0, 1), digits (N_K) each variable's place value -> the joint latent value (R). The
// probabilities and their running sums by the same torch kernels as the network's code,
// then per sample and variable the same float steps: u on the variable's total (kept below
// it), the value whose interval holds it (never one of probability 0), u rescaled within it.
at::Tensor inverse_cdf_latent(const at::Tensor& logits, const at::Tensor& sample_row, const at::Tensor& uniform,
                              const at::Tensor& digits) {
  TORCH_CHECK(logits.dim() == 3 && uniform.dim() == 1 && sample_row.dim() == 1 && digits.dim() == 1,
              "inverse_cdf_latent: logits (B, N_K, K_z), sample_row (R), uniform (R), digits (N_K)");
  const int64_t rows = logits.size(0), nk = logits.size(1), kz = logits.size(2), samples = sample_row.size(0);
  TORCH_CHECK(uniform.size(0) == samples && digits.size(0) == nk, "inverse_cdf_latent: sizes do not match");
  TORCH_CHECK(logits.scalar_type() == at::kFloat && uniform.scalar_type() == at::kFloat &&
                  sample_row.scalar_type() == at::kLong && digits.scalar_type() == at::kLong,
              "inverse_cdf_latent: float32 logits and uniforms, int64 rows and digits");
  for (const at::Tensor* t : {&logits, &sample_row, &uniform, &digits}) {
    TORCH_CHECK(t->device().is_cpu(), "inverse_cdf_latent: CPU tensors only");
  }
  TORCH_CHECK(kz >= 1, "inverse_cdf_latent: each latent variable needs at least one value");
  const at::Tensor prob = at::log_softmax(logits, -1).exp().contiguous();
  const at::Tensor cdf_t = at::cumsum(prob, -1).contiguous();
  const at::Tensor un = uniform.contiguous(), sr = sample_row.contiguous(), dg = digits.contiguous();
  at::Tensor latent = at::empty({samples}, sr.options());
  int64_t* out = latent.data_ptr<int64_t>();
  const int64_t* rowp = sr.data_ptr<int64_t>();
  const int64_t* dp = dg.data_ptr<int64_t>();
  const float* up = un.data_ptr<float>();
  const float* cp = cdf_t.data_ptr<float>();
  const float top = 1.0f - 1e-7f;
  for (int64_t r = 0; r < samples; ++r) {
    const int64_t b = rowp[r];
    TORCH_CHECK(b >= 0 && b < rows, "inverse_cdf_latent: sample ", r, " draws for a row outside the logits");
    float u = up[r];
    int64_t value = 0;
    for (int64_t k = 0; k < nk; ++k) {
      const float* c = cp + (b * nk + k) * kz;
      const float total = c[kz - 1];
      const float ut = std::min(u * total, std::nextafter(total, 0.0f));
      int64_t j = 0;
      for (int64_t i = 0; i < kz; ++i) j += c[i] <= ut;
      const float lower = j > 0 ? c[j - 1] : 0.0f;
      u = std::min(std::max((ut - lower) / (c[j] - lower), 0.0f), top);
      value += j * dp[k];
    }
    out[r] = value;
  }
  return latent;
}

}  // namespace

TORCH_LIBRARY(nhuman, lib) {
  lib.def(
      "decode(Tensor gates_const, Tensor h0, Tensor action0, Tensor w_rec, Tensor w_head, Tensor b_head, "
      "Tensor uniform, Tensor normal, float log_sigma_min, float log_sigma_max, float speed_limit, bool mode, "
      "bool bfloat16=False) -> Tensor",
      &decode);
  lib.def(
      "decode_rows(Tensor gx, Tensor gz, Tensor hx, Tensor hz, Tensor node, Tensor latent, Tensor action0, "
      "Tensor w_rec, Tensor w_head, Tensor b_head, Tensor uniform, Tensor normal, float log_sigma_min, "
      "float log_sigma_max, float speed_limit, bool mode, bool bfloat16, int parts, int threads, "
      "Tensor[] packed) -> Tensor",
      &decode_rows);
  lib.def("pack_decoder(Tensor w_rec, Tensor w_head, Tensor b_head, bool bfloat16) -> Tensor[]", &pack_decoder);
  lib.def("bfloat16_supported() -> bool", &bfloat16_supported);
  lib.def("steer_helpers(bool on) -> bool", &steer_helpers);
  lib.def(
      "masked_lstm(Tensor x, Tensor mask, Tensor weight_ih, Tensor weight_hh, Tensor bias, Tensor gate_scale) "
      "-> (Tensor, Tensor)",
      &masked_lstm);
  lib.def(
      "encode_rows(Tensor history, Tensor history_mask, Tensor neighbors, Tensor neighbor_count, Tensor edge_mask, "
      "Tensor plan, Tensor plan_mask, Tensor state_scale, int[] counts, int[] flags, Tensor[] weights) -> Tensor[]",
      &encode_rows);
  lib.def("integrate(Tensor[] parts, int steps, float scale, float dt) -> Tensor", &integrate);
  lib.def("inverse_cdf_latent(Tensor logits, Tensor sample_row, Tensor uniform, Tensor digits) -> Tensor",
          &inverse_cdf_latent);
}
