// The spiking DQN update, batch row by batch row: TD losses and their weight gradients.
//
// Same arithmetic as snnsweep.agents.dqn.td_losses + autograd through snnsweep.snn (LIF update,
// hard reset by masked fill, SuperSpike surrogate, readout in closed form, both timings), but
// each batch row runs its whole forward (target and online) and backward while its state is a
// few kilobytes in L1, and a product with binary spikes is a sum of the weight rows of the
// neurons that fired. Sums run in a fixed order, so results equal the batched matmuls' up to
// float rounding. No torch headers: plain pointers, called through ctypes.
//
// Hidden widths are padded to whole vectors of V floats inside (zero weights, threshold 1: padded
// neurons never fire and carry no gradient), so every loop runs on whole vectors, and
// products keep their accumulators in registers (a loop over memory accumulators is bound by
// store-to-load forwarding, about 4x slower here).
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>
#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace {

// GCC/Clang vectors of one machine register: 16 floats with AVX-512, 8 with AVX, else 4 (a wider vector
// type than the registers is lowered through memory, several times slower)
#if defined(__AVX512F__)
constexpr int V = 16;
#elif defined(__AVX__)
constexpr int V = 8;
#else
constexpr int V = 4;  // SSE, NEON
#endif
typedef float vec __attribute__((vector_size(V * sizeof(float))));
inline vec load(const float* p) { vec v; std::memcpy(&v, p, sizeof v); return v; }
inline void store(float* p, vec v) { std::memcpy(p, &v, sizeof v); }
inline vec splat(float x) { return vec{} + x; }
constexpr int kBlock = 4;  // vectors per register-blocked pass of sum_rows (2 x 4 accumulators)
inline int padded(int n) { return (n + V - 1) / V * V; }

struct Shape {
  int hidden;               // hidden layers L
  std::vector<int> width;   // L + 2 widths: input, hidden..., output
  std::vector<int> stride;  // L + 2: padded widths (the output's is its width: its products are scalar)
  int updates;              // U = T - 1
  bool chip;                // spikes reach the next layer one update late
  float surrogate;          // SuperSpike steepness
};

// One member's network, copied into padded rows: w[l] is [width[l], stride[l+1]] for l < L, the
// readout w[L] is W_L^T [out, stride[L]]; wt[l] (1 <= l < L) is W_l^T [width[l+1], stride[l]] for
// the source gradients; membranes [stride[l+1]].
struct Member {
  std::vector<std::vector<float>> w, wt, alpha, beta, theta;
  const float* gains = nullptr;  // [U]
};

void prepare(const Shape& sh, int p, const float* const* weights, const float* const* alpha,
             const float* const* beta, const float* const* theta, bool transposes, Member& m) {
  const int L = sh.hidden;
  m.w.resize(L + 1); m.wt.resize(L + 1); m.alpha.resize(L); m.beta.resize(L); m.theta.resize(L);
  for (int l = 0; l <= L; ++l) {
    const int rows = sh.width[l], cols = sh.width[l + 1], st = sh.stride[l + 1];
    const float* src = weights[l] + static_cast<size_t>(p) * rows * cols;
    if (l == L) {  // the readout, transposed: [out, stride[L]], so its products are vector dot products
      const int ts = sh.stride[L];
      m.w[L].assign(static_cast<size_t>(cols) * ts, 0.0f);
      for (int k = 0; k < rows; ++k)
        for (int a = 0; a < cols; ++a) m.w[L][static_cast<size_t>(a) * ts + k] = src[k * cols + a];
      continue;
    }
    m.w[l].assign(static_cast<size_t>(rows) * st, 0.0f);
    for (int k = 0; k < rows; ++k) std::copy(src + k * cols, src + (k + 1) * cols, m.w[l].begin() + k * st);
    if (transposes && l >= 1 && l < L) {
      const int ts = sh.stride[l];
      m.wt[l].assign(static_cast<size_t>(cols) * ts, 0.0f);
      for (int k = 0; k < rows; ++k)
        for (int j = 0; j < cols; ++j) m.wt[l][static_cast<size_t>(j) * ts + k] = src[k * cols + j];
    }
  }
  for (int l = 0; l < L; ++l) {
    const int n = sh.width[l + 1], st = sh.stride[l + 1];
    const size_t off = static_cast<size_t>(p) * n;
    m.alpha[l].assign(st, 0.0f); m.beta[l].assign(st, 0.0f); m.theta[l].assign(st, 1.0f);
    std::copy(alpha[l] + off, alpha[l] + off + n, m.alpha[l].begin());
    std::copy(beta[l] + off, beta[l] + off + n, m.beta[l].begin());
    std::copy(theta[l] + off, theta[l] + off + n, m.theta[l].begin());
  }
}

// Per-row scratch, reused across rows and members (all hidden arrays padded).
struct Scratch {
  std::vector<std::vector<float>> syn, mem, spk;       // per hidden layer [stride]
  std::vector<std::vector<int>> act, nact;              // per hidden layer: [U, stride + V] who fired, [U] how many
  std::vector<std::vector<float>> over;                  // per hidden layer [U * stride]: margins mem - theta
  std::vector<std::vector<float>> g_spk;                 // per hidden layer [U * stride]: dL/d spikes
  std::vector<float> inj, cur, readin, q, g_readin, g_in, g_mem, g_syn, g_sum;

  explicit Scratch(const Shape& sh) {
    const int L = sh.hidden, U = sh.updates;
    int widest = 0;
    for (int l = 1; l <= L; ++l) widest = std::max(widest, sh.stride[l]);
    for (int l = 0; l < L; ++l) {
      const int n = sh.stride[l + 1];
      syn.emplace_back(n); mem.emplace_back(n); spk.emplace_back(n);
      act.emplace_back(static_cast<size_t>(U) * (n + V)); nact.emplace_back(U);
      over.emplace_back(static_cast<size_t>(U) * n);
      g_spk.emplace_back(static_cast<size_t>(U) * n);
    }
    inj.resize(sh.stride[1]); cur.resize(widest); readin.resize(sh.stride[L]); q.resize(sh.width[L + 1]);
    g_readin.resize(sh.stride[L]); g_in.resize(static_cast<size_t>(U) * widest);
    g_mem.resize(widest); g_syn.resize(widest); g_sum.resize(widest);
  }
};

// out[0:n] = sum_i coef[i] * row(i) over `count` rows, row(i) = base + (idx ? idx[i] : i) * st
// (coef null: all ones), accumulated in registers kBlock vectors at a time, in two interleaved
// partial sums (even and odd i) so that two chains of vector adds run at once; n is a multiple of V.
template <bool kCoef>
inline void sum_rows(const float* base, int st, const int* idx, const float* coef, int count, int n,
                     float* __restrict out) {
  auto row = [&](int i) { return base + static_cast<size_t>(idx ? idx[i] : i) * st; };
  auto c = [&](int i) { return kCoef ? splat(coef[i]) : splat(1.0f); };
  int j = 0;
  for (; j + kBlock * V <= n; j += kBlock * V) {
    vec a[kBlock] = {}, b[kBlock] = {};
    int i = 0;
    for (; i + 2 <= count; i += 2) {
      const float* r = row(i) + j;
      const float* q = row(i + 1) + j;
      const vec ci = c(i), cq = c(i + 1);
#pragma GCC unroll 8
      for (int k = 0; k < kBlock; ++k) {
        a[k] += kCoef ? ci * load(r + k * V) : load(r + k * V);
        b[k] += kCoef ? cq * load(q + k * V) : load(q + k * V);
      }
    }
    if (i < count) {
      const float* r = row(i) + j;
      const vec ci = c(i);
#pragma GCC unroll 8
      for (int k = 0; k < kBlock; ++k) a[k] += ci * load(r + k * V);
    }
#pragma GCC unroll 8
    for (int k = 0; k < kBlock; ++k) store(out + j + k * V, a[k] + b[k]);
  }
  for (; j < n; j += V) {
    vec a{};
    for (int i = 0; i < count; ++i) a += c(i) * load(row(i) + j);
    store(out + j, a);
  }
}

// The indices k < m with v[k] > 0 (positive margins: the neurons that fired) into active, which
// has room for m + V; returns their count. m is a multiple of V. Branch-free: a branch per
// neuron would mispredict at every irregular spike.
inline int fired(const float* __restrict v, int m, int* __restrict active) {
  int count = 0;
#if defined(__AVX512F__)
  __m512i idx = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  const __m512i step = _mm512_set1_epi32(V);
  for (int k = 0; k < m; k += V) {
    const __mmask16 mask = _mm512_cmp_ps_mask(_mm512_loadu_ps(v + k), _mm512_setzero_ps(), _CMP_GT_OQ);
    _mm512_storeu_si512(active + count, _mm512_maskz_compress_epi32(mask, idx));
    count += __builtin_popcount(mask);
    idx = _mm512_add_epi32(idx, step);
  }
#elif defined(__AVX2__)
  // 8 lanes: the mask picks one of 256 precomputed orders that put the firing lanes first
  static const auto orders = [] {
    std::array<std::array<int32_t, 8>, 256> o{};
    for (int mask = 0; mask < 256; ++mask)
      for (int lane = 0, n = 0; lane < 8; ++lane)
        if (mask >> lane & 1) o[mask][n++] = lane;
    return o;
  }();
  for (int k = 0; k < m; k += 8) {
    const int mask = _mm256_movemask_ps(_mm256_cmp_ps(_mm256_loadu_ps(v + k), _mm256_setzero_ps(), _CMP_GT_OQ));
    const __m256i order = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(orders[mask].data()));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(active + count), _mm256_add_epi32(order, _mm256_set1_epi32(k)));
    count += __builtin_popcount(mask);
  }
#else
  for (int k = 0; k < m; ++k) {
    active[count] = k;
    count += v[k] > 0.0f;
  }
#endif
  return count;
}

// One LIF update of n neurons (a null: the current is injected, syn = current); writes the margins.
inline void lif(int n, const float* a, const float* current, const float* b, const float* th,
                float* syn, float* mem, float* spk, float* over) {
  const vec zero{}, one = splat(1.0f);
  for (int j = 0; j < n; j += V) {
    const vec sy = a == nullptr ? load(current + j) : load(a + j) * load(syn + j) + load(current + j);
    const vec me = load(b + j) * load(mem + j) + sy;
    const vec o = me - load(th + j);
    const auto fire = o > zero;
    store(syn + j, sy);
    store(over + j, o);
    store(spk + j, fire ? one : zero);
    store(mem + j, fire ? zero : me);
  }
}

// One row's forward pass: the readout membrane into s.q; the margins and who fired into s.
void forward_row(const Shape& sh, const Member& m, const float* x, Scratch& s) {
  const int L = sh.hidden, U = sh.updates;
  // the observation is a constant current into the first hidden layer: one product per inference
  sum_rows<true>(m.w[0].data(), sh.stride[1], nullptr, x, sh.width[0], sh.stride[1], s.inj.data());
  for (int l = 0; l < L; ++l) {
    std::fill(s.syn[l].begin(), s.syn[l].end(), 0.0f);
    std::fill(s.mem[l].begin(), s.mem[l].end(), 0.0f);
  }
  std::fill(s.readin.begin(), s.readin.end(), 0.0f);
  const int last = sh.stride[L];
  for (int t = 0; t < U; ++t) {
    for (int l = 0; l < L; ++l) {
      const int n = sh.stride[l + 1];
      float* over = s.over[l].data() + static_cast<size_t>(t) * n;
      if (l == 0) {
        lif(n, nullptr, s.inj.data(), m.beta[0].data(), m.theta[0].data(), s.syn[0].data(), s.mem[0].data(),
            s.spk[0].data(), over);
      } else {
        // the current from binary spikes: the weight rows of the sources that fired (chip: one update ago)
        const int src_t = sh.chip ? t - 1 : t, ms = sh.stride[l];
        const int count = src_t < 0 ? 0 : s.nact[l - 1][src_t];
        const int* idx = s.act[l - 1].data() + static_cast<size_t>(std::max(src_t, 0)) * (ms + V);
        sum_rows<false>(m.w[l].data(), n, idx, nullptr, count, n, s.cur.data());
        lif(n, m.alpha[l].data(), s.cur.data(), m.beta[l].data(), m.theta[l].data(), s.syn[l].data(),
            s.mem[l].data(), s.spk[l].data(), over);
      }
      // who fired feeds the next hidden layer (the readout takes the dense spikes)
      if (l + 1 < L) s.nact[l][t] = fired(over, n, s.act[l].data() + static_cast<size_t>(t) * (n + V));
    }
    // the readout input: update t's spikes with gain g_t (chip: they arrive one update later, g_{t+1})
    const int gain_t = sh.chip ? t + 1 : t;
    if (gain_t < U) {
      const vec g = splat(m.gains[gain_t]);
      const float* spk = s.spk[L - 1].data();
      for (int j = 0; j < last; j += V) store(s.readin.data() + j, load(s.readin.data() + j) + g * load(spk + j));
    }
  }
  for (int a = 0; a < sh.width[L + 1]; ++a) {
    const float* row = m.w[L].data() + static_cast<size_t>(a) * last;
    vec acc{};
    for (int j = 0; j < last; j += V) acc += load(s.readin.data() + j) * load(row + j);
    float q = 0.0f;
    for (int k = 0; k < V; ++k) q += acc[k];
    s.q[a] = q;
  }
}

// One row's backward pass from dL/dq (g_q [out]); adds its weight gradients into grad[l] (padded like m.w).
void backward_row(const Shape& sh, const Member& m, const float* x, const float* g_q, Scratch& s,
                  std::vector<std::vector<float>>& grad) {
  const int L = sh.hidden, U = sh.updates, out = sh.width[L + 1], last = sh.stride[L];
  // readout: q = readin @ W_L (W_L^T and its gradient in rows [out, last])
  std::fill(s.g_readin.begin(), s.g_readin.end(), 0.0f);
  for (int a = 0; a < out; ++a) {
    const vec ga = splat(g_q[a]);
    const float* row = m.w[L].data() + static_cast<size_t>(a) * last;
    float* grow = grad[L].data() + static_cast<size_t>(a) * last;
    for (int j = 0; j < last; j += V) {
      store(s.g_readin.data() + j, load(s.g_readin.data() + j) + ga * load(row + j));
      store(grow + j, load(grow + j) + ga * load(s.readin.data() + j));
    }
  }
  // the last hidden layer's spikes of update t reach the readout with gain g_t (chip: g_{t+1})
  for (int t = 0; t < U; ++t) {
    const int src_t = sh.chip ? t + 1 : t;
    const vec g = splat(src_t < U ? m.gains[src_t] : 0.0f);
    float* gl = s.g_spk[L - 1].data() + static_cast<size_t>(t) * last;
    for (int j = 0; j < last; j += V) store(gl + j, g * load(s.g_readin.data() + j));
  }
  const vec zero{}, one = splat(1.0f), scale = splat(sh.surrogate);
  for (int l = L - 1; l >= 0; --l) {
    const int n = sh.stride[l + 1];
    const float* a = m.alpha[l].data();
    const float* b = m.beta[l].data();
    float* g_mem = s.g_mem.data();
    float* g_syn = s.g_syn.data();
    float* g_in = s.g_in.data();  // [U, n]: dL/d(input current) per update
    std::fill(g_mem, g_mem + n, 0.0f);
    std::fill(g_syn, g_syn + n, 0.0f);
    for (int t = U - 1; t >= 0; --t) {
      const float* over = s.over[l].data() + static_cast<size_t>(t) * n;
      const float* gst = s.g_spk[l].data() + static_cast<size_t>(t) * n;
      float* git = g_in + static_cast<size_t>(t) * n;
      for (int j = 0; j < n; j += V) {
        const vec o = load(over + j);
        const vec d = scale * (o > zero ? o : -o) + one;  // SuperSpike: 1 / (scale |x| + 1)^2
        // reset: no gradient through a reset membrane
        const vec pre = (o > zero ? zero : load(g_mem + j)) + load(gst + j) / (d * d);
        store(g_mem + j, load(b + j) * pre);
        if (l == 0) {
          store(git + j, pre);
        } else {
          const vec sy = pre + load(a + j) * load(g_syn + j);
          store(git + j, sy);
          store(g_syn + j, sy);
        }
      }
    }
    if (l == 0) {  // constant current: x @ W_0 feeds every update
      float* sum = s.g_sum.data();
      std::fill(sum, sum + n, 0.0f);
      for (int t = 0; t < U; ++t)
        for (int j = 0; j < n; j += V) store(sum + j, load(sum + j) + load(g_in + static_cast<size_t>(t) * n + j));
      for (int i = 0; i < sh.width[0]; ++i) {
        float* grow = grad[0].data() + static_cast<size_t>(i) * n;
        const vec xi = splat(x[i]);
        for (int j = 0; j < n; j += V) store(grow + j, load(grow + j) + xi * load(sum + j));
      }
      continue;
    }
    // the input of layer l: spikes of layer l-1 (at update t; chip: t - 1) through W_l
    const int ms = sh.stride[l];
    std::fill(s.g_spk[l - 1].begin(), s.g_spk[l - 1].end(), 0.0f);
    for (int t = 0; t < U; ++t) {
      const int src_t = sh.chip ? t - 1 : t;
      if (src_t < 0) continue;  // chip: the first update sees no spikes
      const float* git = g_in + static_cast<size_t>(t) * n;
      // weight gradient: the rows of the sources that fired collect the input gradient
      const int count = s.nact[l - 1][src_t];
      const int* idx = s.act[l - 1].data() + static_cast<size_t>(src_t) * (ms + V);
      for (int i = 0; i < count; ++i) {
        float* grow = grad[l].data() + static_cast<size_t>(idx[i]) * n;
        for (int j = 0; j < n; j += V) store(grow + j, load(grow + j) + load(git + j));
      }
      // source gradient: g_src = W_l git = sum_j git[j] W_l^T[j]
      sum_rows<true>(m.wt[l].data(), ms, nullptr, git, sh.width[l + 1], ms,
                     s.g_spk[l - 1].data() + static_cast<size_t>(src_t) * ms);
    }
  }
}

}  // namespace

extern "C" {

// Per-member TD losses [P] and d(sum_m weight_m loss_m)/dW_l [P, in_l, out_l] (overwritten).
//   width[L + 2]; online[l], target[l], grad[l]: [P, width[l], width[l+1]]; alpha/beta/theta[l]:
//   [P, width[l+1]]; gains [P, U]; x, x_next [P, B, width[0]]; action (int64), reward,
//   terminated [P, B]; weight [P]. Loss: mean_b (Q(x)[action] - y)^2 with
//   y = reward + gamma * max_a Qtarget(x_next) * (1 - terminated). Returns 1 on an action outside
//   the outputs (nothing is written past that member), else 0.
int snn_td_update(int P, int B, int hidden, const int* width, int updates, int chip,
                  const float* const* online, const float* const* target,
                  const float* const* alpha, const float* const* beta, const float* const* theta,
                  const float* gains, const float* x, const float* x_next, const int64_t* action,
                  const float* reward, const float* terminated, const float* weight, float gamma,
                  float surrogate, float* losses, float* const* grad) {
  Shape sh{hidden, std::vector<int>(width, width + hidden + 2), {}, updates, chip != 0, surrogate};
  const int L = hidden, n0 = width[0], out = width[L + 1];
  for (int l = 0; l < L + 2; ++l) sh.stride.push_back(l == 0 || l == L + 1 ? width[l] : padded(width[l]));
  Scratch s(sh);
  Member on, tg;
  std::vector<std::vector<float>> g(L + 1);
  std::vector<float> g_q(out);
  for (int p = 0; p < P; ++p) {
    prepare(sh, p, online, alpha, beta, theta, true, on);
    prepare(sh, p, target, alpha, beta, theta, false, tg);
    on.gains = tg.gains = gains + static_cast<size_t>(p) * updates;
    for (int l = 0; l <= L; ++l) g[l].assign(on.w[l].size(), 0.0f);
    // float, as torch's mean: a diverged member's loss overflows to inf and marks it unhealthy
    float loss = 0.0f;
    for (int r = 0; r < B; ++r) {
      const size_t row = static_cast<size_t>(p) * B + r;
      const int64_t act = action[row];
      if (act < 0 || act >= out) return 1;
      forward_row(sh, tg, x_next + row * n0, s);
      float best = s.q[0];
      for (int a = 1; a < out; ++a) best = std::max(best, s.q[a]);
      const float y = reward[row] + gamma * best * (1.0f - terminated[row]);
      forward_row(sh, on, x + row * n0, s);
      const float err = s.q[act] - y;
      loss += err * err;
      std::fill(g_q.begin(), g_q.end(), 0.0f);
      g_q[act] = 2.0f / B * err * weight[p];
      backward_row(sh, on, x + row * n0, g_q.data(), s, g);
    }
    losses[p] = loss / static_cast<float>(B);
    for (int l = 0; l <= L; ++l) {  // unpad into the caller's [in, out] rows
      const int rows = width[l], cols = width[l + 1], st = sh.stride[l + 1];
      float* dst = grad[l] + static_cast<size_t>(p) * rows * cols;
      if (l == L) {
        for (int k = 0; k < rows; ++k)
          for (int a = 0; a < cols; ++a) dst[k * cols + a] = g[L][static_cast<size_t>(a) * sh.stride[L] + k];
      } else {
        for (int k = 0; k < rows; ++k) std::copy(g[l].begin() + k * st, g[l].begin() + k * st + cols, dst + k * cols);
      }
    }
  }
  return 0;
}

}  // extern "C"
