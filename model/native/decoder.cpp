// The sampling decoder's autoregressive loop for one node type: `decode_rows`, one call per
// node type and model call, splits the rows into parts decoded on several threads without
// the GIL (`decode` runs one part as given); and the encoders' masked LSTMs (`masked_lstm`,
// at the end).
//
// Per step: the recurrent matmul (MKL, through ATen), ONE fused pass for the LSTM cell,
// the mixture head's matmul, and the sampling (`sample_step`: a few passes along the rows
// that pick a component, draw the correlated Gaussian and cap the speed). The TorchScript
// decoder spends ~45% of its time in ~30 separate small operations per step
// (benchmarks/results/decoder.md); here they are a handful of loops. Everything is
// feature-major (features, rows), like the TorchScript code, so every pass runs along
// contiguous rows and vectorizes (exp is `exp_gate`, inlined, for that reason).
//
// Rows never interact: each is computed by the same operations wherever it sits (the
// loops' vector bodies and their remainders do the same arithmetic per element), so a
// row's answer does not depend on how many rows share the call (tests pin this).
//
// bfloat16 (an inference option): the two matmuls take bfloat16 weights and hidden state
// and accumulate in float32, in this file's own kernel on the CPU's AVX-512 BF16
// dot-product instruction (2.5x MKL's float32 matmul on one Zen 4 core); everything else
// stays float32. Each output is one fixed sequence of dot products over its row, so here
// too a row's answer does not depend on the call's width.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <c10/core/InferenceMode.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <exception>
#include <mutex>
#include <memory>
#include <tuple>
#include <vector>

#if defined(__x86_64__) && (defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 11))
#include <immintrin.h>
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

// One step's sampling, rows [0, rows) of a part `width` wide, along the rows (vectorized,
// like the cell): raw (6M, width) is the head's product without its bias, laid out
// (logits, mean x, mean y, log sigma x, log sigma y, correlation) x M. Per row: the
// component (mode: the first of the largest logits; else the first whose CDF reaches
// u x the sum of exp(logit - max)), its mean plus its correlated Gaussian of the noise e,
// the speed capped at `limit`; written to the action (2, width) and out (2 rows `total`
// apart). The chosen component's parameters are picked by selection over the M
// components, not gathered, and every operation is one IEEE operation or exp_gate, so a
// row's answer does not depend on where in the part it sits.
// sample_step's scratch: these rows of the part's width (max or CDF, pick, sum, the chosen
// component's 5 parameters), then the M components' weights.
constexpr int64_t kSampleScratchRows = 8;

__attribute__((noinline)) void sample_step(const float* __restrict raw, const float* __restrict bias, int64_t m,
                                           int64_t width, int64_t rows, bool mode, const float* __restrict u,
                                           const float* __restrict e, int64_t total, float lo, float hi,
                                           float limit, float* __restrict scratch, float* __restrict action,
                                           float* __restrict out) {
  float* __restrict top = scratch;
  float* __restrict pick = scratch + width;  // the component's index, as a float (exact)
  float* __restrict sum = scratch + 2 * width;
  float* __restrict param = scratch + 3 * width;  // 5 x width: the chosen component's
  float* __restrict weight = scratch + kSampleScratchRows * width;  // M x width: exp(logit - max)
  for (int64_t r = 0; r < rows; ++r) {
    top[r] = raw[r] + bias[0];
    pick[r] = 0.0f;
  }
  for (int64_t k = 1; k < m; ++k) {
    const float* __restrict logit = raw + k * width;
    const float b = bias[k], index = static_cast<float>(k);
    for (int64_t r = 0; r < rows; ++r) {
      const float v = logit[r] + b;
      const bool larger = v > top[r];  // the first of equal maxima stays, as argmax
      top[r] = larger ? v : top[r];
      pick[r] = larger ? index : pick[r];
    }
  }
  if (!mode) {
    for (int64_t r = 0; r < rows; ++r) sum[r] = 0.0f;
    for (int64_t k = 0; k < m; ++k) {
      const float* __restrict logit = raw + k * width;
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
  const int64_t used = mode ? 2 : 5;  // the means; and the scales and the correlation
  for (int64_t p = 0; p < used; ++p) {
    float* __restrict chosen = param + p * width;
    for (int64_t r = 0; r < rows; ++r) chosen[r] = 0.0f;
    for (int64_t k = 0; k < m; ++k) {
      const float* __restrict v = raw + ((p + 1) * m + k) * width;
      const float b = bias[(p + 1) * m + k], index = static_cast<float>(k);
      for (int64_t r = 0; r < rows; ++r) chosen[r] = pick[r] == index ? v[r] + b : chosen[r];
    }
  }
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

// One node type's decoder: its weights, and the inputs of all its rows (R), which `run`
// decodes a part at a time. Each part's constant gates and initial state are gathered
// from per-node and per-latent parts (x and z projected once per call, not per row):
// gates_const[:, r] = gx[:, node[r]] + gz[:, latent[r]] as the network's `_start` does.
struct Decoder {
  int64_t hidden, m, steps, total, min_width;
  bool mode, bfloat16;
  float lo, hi, limit;
  at::Tensor gx, gz, hx, hz, node, latent, action0, uniform, normal;  // contiguous
  at::Tensor w_hidden, w_action, w_head, bias, w_hidden_pairs, w_head_pairs;
  at::Tensor out;  // (S, 2, R)

  // Rows [begin, end) into `out`. The state is at least `min_width` wide (MKL's products
  // of fewer columns round otherwise) and, in bfloat16, a multiple of 16 wide (the
  // kernel's vectors); the extra columns start at zero and are never read out.
  void run(int64_t begin, int64_t end) const {
    const int64_t rows = end - begin;
    int64_t width = std::max(rows, min_width);
    if (bfloat16) width = (width + 15) / 16 * 16;
    const auto options = gx.options();
    at::Tensor gc = at::zeros({4 * hidden, width}, options);
    at::Tensor h = at::zeros({hidden, width}, options);
    at::Tensor action = at::zeros({2, width}, options);
    {
      const int64_t* nodes = node.data_ptr<int64_t>() + begin;
      const int64_t* lat = latent.data_ptr<int64_t>() + begin;
      const int64_t nx = gx.size(1), nz = gz.size(1);
      const float *gxp = gx.data_ptr<float>(), *gzp = gz.data_ptr<float>();
      const float *hxp = hx.data_ptr<float>(), *hzp = hz.data_ptr<float>();
      float *gcp = gc.data_ptr<float>(), *h0p = h.data_ptr<float>(), *a0p = action.data_ptr<float>();
      const float* act = action0.data_ptr<float>();
      // Along the rows, feature by feature: contiguous writes, reads from one feature's
      // few node and latent columns.
      for (int64_t g = 0; g < 4 * hidden; ++g) {
        const float *x = gxp + g * nx, *z = gzp + g * nz;
        float* out = gcp + g * width;
        for (int64_t r = 0; r < rows; ++r) out[r] = x[nodes[r]] + z[lat[r]];
      }
      for (int64_t g = 0; g < hidden; ++g) {
        const float *x = hxp + g * nx, *z = hzp + g * nz;
        float* out = h0p + g * width;
        for (int64_t r = 0; r < rows; ++r) out[r] = x[nodes[r]] + z[lat[r]];
      }
      for (int64_t r = 0; r < rows; ++r) {
        a0p[r] = act[begin + r];
        a0p[width + r] = act[total + begin + r];
      }
    }
    at::Tensor c = at::zeros({hidden, width}, options);
    at::Tensor gates = at::empty({4 * hidden, width}, options);
    at::Tensor raw = at::empty({6 * m, width}, options);
    at::Tensor h_pairs;
    if (bfloat16) h_pairs = at::empty({hidden / 2, width}, options.dtype(at::kInt));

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
    std::vector<float> scratch(static_cast<size_t>((kSampleScratchRows + m) * width));

#if NHUMAN_BF16
    const auto pairs = [&] { bf16_pairs(hp, h_pairs.data_ptr<int32_t>(), hidden, width); };
    const auto bf16_product = [&](const at::Tensor& w, at::Tensor& result) {
      bf16_mm(w.data_ptr<int32_t>(), h_pairs.data_ptr<int32_t>(), result.data_ptr<float>(), w.size(0), hidden / 2,
              width);
    };
#else
    const auto pairs = [] {};
    const auto bf16_product = [](const at::Tensor&, at::Tensor&) {};
#endif
    if (bfloat16) pairs();
    for (int64_t s = 0; s < steps; ++s) {
      bfloat16 ? bf16_product(w_hidden_pairs, gates) : (void)at::mm_out(gates, w_hidden, h);
      lstm_cell(gp, kp, wap, ap, cp, hp, hidden, width);
      if (bfloat16) pairs();
      bfloat16 ? bf16_product(w_head_pairs, raw) : (void)at::mm_out(raw, w_head, h);
      sample_step(rp, bp, m, width, rows, mode, up + s * total, np_ + s * 2 * total, total, lo, hi, limit, scratch.data(),
                  ap, op + s * 2 * total);
    }
  }
};

Decoder make_decoder(const char* op, const at::Tensor& gx, const at::Tensor& gz, const at::Tensor& hx,
                     const at::Tensor& hz, const at::Tensor& node, const at::Tensor& latent,
                     const at::Tensor& action0, const at::Tensor& w_rec, const at::Tensor& w_head,
                     const at::Tensor& b_head, const at::Tensor& uniform, const at::Tensor& normal,
                     double log_sigma_min, double log_sigma_max, double speed_limit, bool mode, bool bfloat16,
                     int64_t min_width) {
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
  // The recurrent weights' hidden part for the matmul; their action part (4H, 2) goes
  // into the cell's pass (two multiply-adds per gate) and keeps the matmul's depth at H.
  const at::Tensor wr = w_rec.contiguous();
  d.w_hidden = wr.narrow(1, 0, hidden).contiguous();
  d.w_action = wr.narrow(1, hidden, 2).contiguous();
  d.w_head = w_head.contiguous();
  d.bias = b_head.reshape({-1}).contiguous();
  if (bfloat16) {  // both weights as pairs along their hidden dimension (round to nearest even)
    d.w_hidden_pairs = d.w_hidden.to(at::kBFloat16).contiguous().view(at::kInt);
    d.w_head_pairs = d.w_head.to(at::kBFloat16).contiguous().view(at::kInt);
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
                                 speed_limit, mode, bfloat16, 1);
  if (rows > 0) d.run(0, rows);
  return d.out;
}

// All rows of one node type, in `parts` consecutive parts taken one at a time by `threads`
// threads (this one and threads - 1 more), without the GIL: gates_const and h0 of row r
// are gx[:, node[r]] + gz[:, latent[r]] and hx[:, node[r]] + hz[:, latent[r]]. Each part's
// state is at least 16 wide. -> actions (S, 2, R), scaled like action0.
at::Tensor decode_rows(const at::Tensor& gx, const at::Tensor& gz, const at::Tensor& hx, const at::Tensor& hz,
                       const at::Tensor& node, const at::Tensor& latent, const at::Tensor& action0,
                       const at::Tensor& w_rec, const at::Tensor& w_head, const at::Tensor& b_head,
                       const at::Tensor& uniform, const at::Tensor& normal, double log_sigma_min,
                       double log_sigma_max, double speed_limit, bool mode, bool bfloat16, int64_t parts,
                       int64_t threads) {
  TORCH_CHECK(parts >= 1 && threads >= 1, "decode_rows: parts and threads must be at least 1");
  Decoder d = make_decoder("decode_rows", gx, gz, hx, hz, node, latent, action0, w_rec, w_head, b_head, uniform,
                                 normal, log_sigma_min, log_sigma_max, speed_limit, mode, bfloat16, 16);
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
    const int64_t rows = sh.d.total;
    for (int64_t i; (i = sh.next.fetch_add(1)) < sh.parts;) {
      if (!sh.failed) {  // after a failure the parts left are only counted
        try {
          sh.d.run(rows * i / sh.parts, rows * (i + 1) / sh.parts);
        } catch (...) {
          std::lock_guard<std::mutex> hold(sh.lock);
          if (!sh.failure) sh.failure = std::current_exception();
          sh.failed = true;
        }
      }
      if (sh.done.fetch_add(1) + 1 == sh.parts) {
        std::lock_guard<std::mutex> hold(sh.lock);
        sh.finished.notify_all();
      }
    }
  };
  // Helpers from torch's inter-op thread pool: long-lived threads (a thread made per call
  // would start cold under load, and MKL keeps buffers per thread).
  for (int64_t t = 1; t < threads; ++t) at::launch([shared, work] { work(*shared); });
  work(*shared);
  {
    std::unique_lock<std::mutex> hold(shared->lock);
    shared->finished.wait(hold, [&] { return shared->done.load() == shared->parts; });
  }
  if (shared->failure) std::rethrow_exception(shared->failure);
  return shared->d.out;
}

// model.network.TypedLSTM.forward: G independent LSTMs over B rows and T steps, the state
// carried over unchanged where the mask is False; the weights come unscaled, with the
// gate scale (4H) that doubles the cell part. -> final (h, c), each (G, B, H). Row by
// row: the weights are row-major (In or H, 4H), so each input or state value adds one
// contiguous row of 4H to the gates (vectorized); then the cell as in `lstm_cell`.
std::tuple<at::Tensor, at::Tensor> masked_lstm(const at::Tensor& x,          // (G, B, T, In)
                                               const at::Tensor& mask,       // (G, B, T) bool
                                               const at::Tensor& weight_ih,  // (G, In, 4H)
                                               const at::Tensor& weight_hh,  // (G, H, 4H)
                                               const at::Tensor& bias,       // (G, 1, 4H)
                                               const at::Tensor& gate_scale) {  // (4H,)
  TORCH_CHECK(x.dim() == 4 && mask.dim() == 3 && weight_ih.dim() == 3 && weight_hh.dim() == 3 && bias.dim() == 3,
              "masked_lstm: x must be 4-D, mask, weight_ih, weight_hh and bias 3-D");
  const int64_t groups = x.size(0), rows = x.size(1), steps = x.size(2), in = x.size(3);
  const int64_t hidden = weight_hh.size(1), width = 4 * hidden;
  TORCH_CHECK(mask.size(0) == groups && mask.size(1) == rows && mask.size(2) == steps && mask.scalar_type() == at::kBool,
              "masked_lstm: mask must be bool (G, B, T)");
  TORCH_CHECK(weight_ih.size(0) == groups && weight_ih.size(1) == in && weight_ih.size(2) == width,
              "masked_lstm: weight_ih must be (G, In, 4H)");
  TORCH_CHECK(weight_hh.size(0) == groups && weight_hh.size(2) == width, "masked_lstm: weight_hh must be (G, H, 4H)");
  TORCH_CHECK(bias.size(0) == groups && bias.numel() == groups * width, "masked_lstm: bias must be (G, 1, 4H)");
  TORCH_CHECK(gate_scale.numel() == width, "masked_lstm: gate_scale must hold 4H values");
  for (const at::Tensor* t : {&x, &weight_ih, &weight_hh, &bias, &gate_scale}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->device().is_cpu(), "masked_lstm: float32 CPU tensors only");
  }
  const at::Tensor xc = x.contiguous(), m = mask.contiguous(), wi = weight_ih.contiguous();
  const at::Tensor wh = weight_hh.contiguous(), bc = bias.contiguous(), sc = gate_scale.contiguous();
  at::Tensor h = at::zeros({groups, rows, hidden}, x.options());
  at::Tensor c = at::zeros({groups, rows, hidden}, x.options());
  const float* xp = xc.data_ptr<float>();
  const bool* mp = m.data_ptr<bool>();
  const float* scale = sc.data_ptr<float>();
  float* hp = h.data_ptr<float>();
  float* cp = c.data_ptr<float>();
  std::vector<float> w_in(static_cast<size_t>(in * width)), w_rec(static_cast<size_t>(hidden * width));
  std::vector<float> b_in(static_cast<size_t>(width)), gates(static_cast<size_t>(width));
  for (int64_t g = 0; g < groups; ++g) {
    const float* wig = wi.data_ptr<float>() + g * in * width;
    const float* whg = wh.data_ptr<float>() + g * hidden * width;
    const float* bg = bc.data_ptr<float>() + g * width;
    for (int64_t k = 0; k < in * width; ++k) w_in[k] = wig[k] * scale[k % width];
    for (int64_t k = 0; k < hidden * width; ++k) w_rec[k] = whg[k] * scale[k % width];
    for (int64_t n = 0; n < width; ++n) b_in[n] = bg[n] * scale[n];
    for (int64_t b = 0; b < rows; ++b) {
      const int64_t row = g * rows + b;
      float* __restrict hr = hp + row * hidden;
      float* __restrict cr = cp + row * hidden;
      for (int64_t t = 0; t < steps; ++t) {
        if (!mp[row * steps + t]) continue;
        const float* xt = xp + (row * steps + t) * in;
        float* __restrict gt = gates.data();
        for (int64_t n = 0; n < width; ++n) gt[n] = b_in[n];
        for (int64_t k = 0; k < in; ++k) {
          const float v = xt[k];
          const float* __restrict w = w_in.data() + k * width;
          for (int64_t n = 0; n < width; ++n) gt[n] = std::fma(v, w[n], gt[n]);
        }
        for (int64_t k = 0; k < hidden; ++k) {
          const float v = hr[k];
          const float* __restrict w = w_rec.data() + k * width;
          for (int64_t n = 0; n < width; ++n) gt[n] = std::fma(v, w[n], gt[n]);
        }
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
  return {h, c};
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
      "float log_sigma_max, float speed_limit, bool mode, bool bfloat16, int parts, int threads) -> Tensor",
      &decode_rows);
  lib.def("bfloat16_supported() -> bool", &bfloat16_supported);
  lib.def(
      "masked_lstm(Tensor x, Tensor mask, Tensor weight_ih, Tensor weight_hh, Tensor bias, Tensor gate_scale) "
      "-> (Tensor, Tensor)",
      &masked_lstm);
}
