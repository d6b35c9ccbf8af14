// The spiking DQN in native code: the update, a block of batch rows at a time (TD losses and their
// weight gradients), and greedy action selection (snn_greedy: the same forward, one row per member).
//
// Same arithmetic as snnsweep.agents.dqn.td_losses + autograd through snnsweep.snn (LIF update,
// hard reset by masked fill, SuperSpike surrogate, readout in closed form, both timings). Each
// block of kRows batch rows runs phase by phase: target forward, online forward, then the backward
// layer by layer. A product with binary spikes is a sum of the weight rows of the neurons that
// fired, and from one update to the next a layer's current changes by the rows of the sources that
// started or stopped firing; the weight gradient, grouped by source neuron, reads and writes each
// gradient row once per block; the dense product of the backward (input gradients through W^T) is a register-blocked
// product over all of the block's rows and updates, each weight vector loaded once for six rows.
// Sums run in a fixed order, so results equal the batched matmuls' up to float rounding. No torch
// headers: plain pointers, called through ctypes.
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
#include <new>
#include <vector>
#if defined(__SSE__)
#include <immintrin.h>
#endif

namespace {

// 64-byte aligned storage: a vector load that straddles two cache lines costs two loads
template <typename T>
struct Aligned {
  using value_type = T;
  Aligned() = default;
  template <typename U> Aligned(const Aligned<U>&) {}
  T* allocate(size_t n) { return static_cast<T*>(::operator new(n * sizeof(T), std::align_val_t(64))); }
  void deallocate(T* p, size_t) { ::operator delete(p, std::align_val_t(64)); }
  template <typename U> bool operator==(const Aligned<U>&) const { return true; }
  template <typename U> bool operator!=(const Aligned<U>&) const { return false; }
};
using floats = std::vector<float, Aligned<float>>;
using ints = std::vector<int, Aligned<int>>;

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
// x in every lane: one broadcast (vec{} + x is a scalar add and a broadcast, as 0 + x is not x
// for x = -0; a lane-by-lane loop becomes a chain of inserts)
inline vec splat(float x) {
#if defined(__AVX512F__)
  return reinterpret_cast<vec>(_mm512_set1_ps(x));
#elif defined(__AVX__)
  return reinterpret_cast<vec>(_mm256_set1_ps(x));
#elif defined(__SSE__)
  return reinterpret_cast<vec>(_mm_set1_ps(x));
#else
  return vec{} + x;
#endif
}
inline int padded(int n) { return (n + V - 1) / V * V; }

struct Shape {
  int hidden;               // hidden layers L
  std::vector<int> width;   // L + 2 widths: input, hidden..., output
  std::vector<int> stride;  // L + 2: padded widths (the output's is its width: its products are scalar)
  int updates;              // U = T - 1
  bool chip;                // spikes reach the next layer one update late
  float surrogate;          // SuperSpike steepness
};

// One member's network in padded rows: w[l] is [width[l], stride[l+1]] for l < L, the readout w[L]
// is W_L^T [out, stride[L]]; wt[l] (1 <= l < L) is W_l^T [width[l+1], stride[l]] for the source
// gradients; membranes [stride[l+1]]. Where a width needs no padding the caller's rows are read
// in place (action selection would otherwise copy every member's weights at every step).
struct Member {
  std::vector<const float*> w, wt, alpha, beta, theta;  // what the kernel reads
  std::vector<floats> w_copy, wt_copy, alpha_copy, beta_copy, theta_copy;  // padded copies, where needed
  const float* gains = nullptr;  // [U]
};

// [rows, cols] at src as [rows, st] rows: the caller's memory itself where no padding is needed,
// else a copy with `fill` in the padding
const float* padded_rows(const float* src, int rows, int cols, int st, float fill, floats& copy) {
  if (cols == st) return src;
  copy.assign(static_cast<size_t>(rows) * st, fill);
  for (int k = 0; k < rows; ++k) std::copy(src + k * cols, src + (k + 1) * cols, copy.begin() + k * st);
  return copy.data();
}

void prepare(const Shape& sh, int p, const float* const* weights, const float* const* alpha,
             const float* const* beta, const float* const* theta, bool transposes, Member& m) {
  const int L = sh.hidden;
  for (auto* v : {&m.w, &m.wt}) v->resize(L + 1);
  for (auto* v : {&m.alpha, &m.beta, &m.theta}) v->resize(L);
  for (auto* v : {&m.w_copy, &m.wt_copy}) v->resize(L + 1);
  for (auto* v : {&m.alpha_copy, &m.beta_copy, &m.theta_copy}) v->resize(L);
  for (int l = 0; l <= L; ++l) {
    const int rows = sh.width[l], cols = sh.width[l + 1], st = sh.stride[l + 1];
    const float* src = weights[l] + static_cast<size_t>(p) * rows * cols;
    if (l == L) {  // the readout, transposed: [out, stride[L]], so its products are vector dot products
      const int ts = sh.stride[L];
      m.w_copy[L].assign(static_cast<size_t>(cols) * ts, 0.0f);
      for (int k = 0; k < rows; ++k)
        for (int a = 0; a < cols; ++a) m.w_copy[L][static_cast<size_t>(a) * ts + k] = src[k * cols + a];
      m.w[L] = m.w_copy[L].data();
      continue;
    }
    m.w[l] = padded_rows(src, rows, cols, st, 0.0f, m.w_copy[l]);
    if (transposes && l >= 1 && l < L) {
      const int ts = sh.stride[l];
      m.wt_copy[l].assign(static_cast<size_t>(cols) * ts, 0.0f);
      for (int k = 0; k < rows; ++k)
        for (int j = 0; j < cols; ++j) m.wt_copy[l][static_cast<size_t>(j) * ts + k] = src[k * cols + j];
      m.wt[l] = m.wt_copy[l].data();
    }
  }
  for (int l = 0; l < L; ++l) {
    const int n = sh.width[l + 1], st = sh.stride[l + 1];
    const size_t off = static_cast<size_t>(p) * n;
    m.alpha[l] = padded_rows(alpha[l] + off, 1, n, st, 0.0f, m.alpha_copy[l]);
    m.beta[l] = padded_rows(beta[l] + off, 1, n, st, 0.0f, m.beta_copy[l]);
    m.theta[l] = padded_rows(theta[l] + off, 1, n, st, 1.0f, m.theta_copy[l]);  // padded neurons never fire
  }
}

// Batch rows per block: the backward's dense product covers kRows x (T - 1) rows at once, and the
// weight gradient's rows are written once per block. Each phase works on one weight matrix, and
// consecutive operations belong to different rows (independent chains for the out-of-order core).
constexpr int kRows = 8;

// The block's state: per hidden layer, slot r's arrays at [r * stride] (syn, mem, spk, cur) or
// per update at [(r * U + t) * stride] (margins mem - theta, dL/d spikes), who fired at
// [(r * U + t) * (stride + V)] with counts at [r * U + t]; input gradients g_in at [(r * U + t) * n],
// row r's sum over its updates at [(kRows * U + r) * n]. All hidden arrays padded.
struct Block {
  int U;
  std::vector<int> stride;
  std::vector<floats> syn, mem, spk, cur, over, g_spk;
  std::vector<ints> act, nact;
  std::vector<std::vector<uint64_t>> bits;  // per hidden layer [(r * U + t) * words]: who fired, as bits
  ints started, stopped;                      // sources that began / ceased firing since the last update
  std::vector<uint64_t> every;                // sources that fired at every update of a row
  floats inj, readin, q, g_readin, g_in, g_mem, g_syn, g_sum;
  ints by_source, source_count;  // per source neuron: the (row, update) pairs r * U + t where it fired
  std::vector<const float*> rows_in;
  std::vector<float*> rows_out;

  explicit Block(const Shape& sh) : U(sh.updates), stride(sh.stride) {
    const int L = sh.hidden;
    int widest = 0;
    for (int l = 1; l <= L; ++l) widest = std::max(widest, sh.stride[l]);
    for (int l = 0; l < L; ++l) {
      const size_t n = sh.stride[l + 1];
      syn.emplace_back(kRows * n); mem.emplace_back(kRows * n); spk.emplace_back(kRows * n); cur.emplace_back(kRows * n);
      over.emplace_back(kRows * U * n); g_spk.emplace_back(kRows * U * n);
      act.emplace_back(kRows * U * (n + V)); nact.emplace_back(kRows * U);
      bits.emplace_back(kRows * U * ((n + 63) / 64));
    }
    started.resize(widest); stopped.resize(widest);
    inj.resize(kRows * sh.stride[1]); readin.resize(kRows * sh.stride[L]); q.resize(kRows * sh.width[L + 1]);
    g_readin.resize(kRows * sh.stride[L]); g_in.resize(static_cast<size_t>(kRows) * (U + 1) * widest);
    every.resize((widest + 63) / 64);
    g_mem.resize(widest); g_syn.resize(widest); g_sum.resize(widest);
    rows_in.resize(kRows * U); rows_out.resize(kRows * U);
    by_source.resize(static_cast<size_t>(widest) * kRows * U); source_count.assign(widest, 0);
  }
  float* at(std::vector<floats>& a, int l, int r, int t) {
    return a[l].data() + static_cast<size_t>(r * U + t) * stride[l + 1];
  }
  int* fired_at(int l, int r, int t) { return act[l].data() + static_cast<size_t>(r * U + t) * (stride[l + 1] + V); }
  int& count_at(int l, int r, int t) { return nact[l][r * U + t]; }
  uint64_t* bits_at(int l, int r, int t) {
    return bits[l].data() + static_cast<size_t>(r * U + t) * ((stride[l + 1] + 63) / 64);
  }
};

// What a sum of rows does with out: overwrite it, add to it, or subtract from it.
enum class Into { kSet, kAdd, kSub };

// out[0:NV V] (op)= the sum of rows base + idx[i] * st, i < count: NV accumulators in registers
// (at most 8: half the AVX2 registers), each row's vectors added straight from memory.
template <int NV, Into kInto>
inline void add_rows(const float* base, int st, const int* idx, int count, float* __restrict out) {
  vec a[NV];
#pragma GCC unroll 16
  for (int k = 0; k < NV; ++k) a[k] = kInto == Into::kSet ? vec{} : load(out + k * V);
  for (int i = 0; i < count; ++i) {
    const float* r = base + static_cast<size_t>(idx[i]) * st;
#pragma GCC unroll 16
    for (int k = 0; k < NV; ++k) a[k] = kInto == Into::kSub ? a[k] - load(r + k * V) : a[k] + load(r + k * V);
  }
#pragma GCC unroll 16
  for (int k = 0; k < NV; ++k) store(out + k * V, a[k]);
}

// out[0:n] (op)= the sum of the rows idx[0:count) of [., st] rows at base; n a multiple of V,
// taken 8 vectors per pass.
template <Into kInto>
inline void add_rows(const float* base, int st, const int* idx, int count, int n, float* __restrict out) {
  int j = 0;
  for (; j + 8 * V <= n; j += 8 * V) add_rows<8, kInto>(base + j, st, idx, count, out + j);
  switch ((n - j) / V) {
    case 7: add_rows<7, kInto>(base + j, st, idx, count, out + j); break;
    case 6: add_rows<6, kInto>(base + j, st, idx, count, out + j); break;
    case 5: add_rows<5, kInto>(base + j, st, idx, count, out + j); break;
    case 4: add_rows<4, kInto>(base + j, st, idx, count, out + j); break;
    case 3: add_rows<3, kInto>(base + j, st, idx, count, out + j); break;
    case 2: add_rows<2, kInto>(base + j, st, idx, count, out + j); break;
    case 1: add_rows<1, kInto>(base + j, st, idx, count, out + j); break;
    default: break;
  }
}

// The indices k < m with v[k] > 0 (positive margins: the neurons that fired) into active, which
// has room for m + V, and as bits into bits[(m + 63) / 64]; returns their count. m is a multiple
// of V. Branch-free: a branch per neuron would mispredict at every irregular spike.
inline int fired(const float* __restrict v, int m, int* __restrict active, uint64_t* __restrict bits) {
  int count = 0;
  std::fill(bits, bits + (m + 63) / 64, uint64_t{0});
#if defined(__AVX512F__)
  __m512i idx = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  const __m512i step = _mm512_set1_epi32(V);
  for (int k = 0; k < m; k += V) {
    const __mmask16 mask = _mm512_cmp_ps_mask(_mm512_loadu_ps(v + k), _mm512_setzero_ps(), _CMP_GT_OQ);
    _mm512_storeu_si512(active + count, _mm512_maskz_compress_epi32(mask, idx));
    bits[k >> 6] |= static_cast<uint64_t>(mask) << (k & 63);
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
    bits[k >> 6] |= static_cast<uint64_t>(mask) << (k & 63);
    count += __builtin_popcount(mask);
  }
#else
  for (int k = 0; k < m; ++k) {
    active[count] = k;
    const bool on = v[k] > 0.0f;
    bits[k >> 6] |= static_cast<uint64_t>(on) << (k & 63);
    count += on;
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

// out[k][0:ms] = sum_j in[k][j] * wt[j][0:ms] for KR rows k at once: each weight vector loaded
// feeds KR rows (2 x KR accumulators in registers; a row at a time is bound by the loads).
template <int KR>
inline void rows_times_block(const float* wt, int ms, int nj, const float* const* in, float* const* out) {
  int c = 0;
  for (; c + 2 * V <= ms; c += 2 * V) {
    vec s0[KR] = {}, s1[KR] = {};
    for (int j = 0; j < nj; ++j) {
      const vec w0 = load(wt + static_cast<size_t>(j) * ms + c), w1 = load(wt + static_cast<size_t>(j) * ms + c + V);
#pragma GCC unroll 8
      for (int k = 0; k < KR; ++k) {
        const vec a = splat(in[k][j]);
        s0[k] += a * w0;
        s1[k] += a * w1;
      }
    }
#pragma GCC unroll 8
    for (int k = 0; k < KR; ++k) { store(out[k] + c, s0[k]); store(out[k] + c + V, s1[k]); }
  }
  for (; c < ms; c += V) {
    vec s0[KR] = {};
    for (int j = 0; j < nj; ++j) {
      const vec w0 = load(wt + static_cast<size_t>(j) * ms + c);
#pragma GCC unroll 8
      for (int k = 0; k < KR; ++k) s0[k] += splat(in[k][j]) * w0;
    }
#pragma GCC unroll 8
    for (int k = 0; k < KR; ++k) store(out[k] + c, s0[k]);
  }
}

// rows_times_block over `count` rows, six at a time (12 accumulators + 2 weights + 1 broadcast: the
// 16 AVX2 registers), the remainder in one smaller block.
void rows_times(const float* wt, int ms, int nj, const float* const* in, float* const* out, int count) {
  int k = 0;
  for (; k + 6 <= count; k += 6) rows_times_block<6>(wt, ms, nj, in + k, out + k);
  switch (count - k) {
    case 5: rows_times_block<5>(wt, ms, nj, in + k, out + k); break;
    case 4: rows_times_block<4>(wt, ms, nj, in + k, out + k); break;
    case 3: rows_times_block<3>(wt, ms, nj, in + k, out + k); break;
    case 2: rows_times_block<2>(wt, ms, nj, in + k, out + k); break;
    case 1: rows_times_block<1>(wt, ms, nj, in + k, out + k); break;
    default: break;
  }
}

// Layer l's current at source update src_t from the one before it (in cur), where fewer sources
// started or stopped firing than fired: under a constant input a source that fires tends to fire
// at every update, so a few of some 25 change. Returns false where the full sum is cheaper.
bool changed_current(const Shape& sh, const Member& m, Block& b, int l, int r, int src_t, int count, float* cur) {
  if (src_t < 1) return false;
  const int words = (sh.stride[l] + 63) / 64, n = sh.stride[l + 1];
  const uint64_t* now = b.bits_at(l - 1, r, src_t);
  const uint64_t* before = b.bits_at(l - 1, r, src_t - 1);
  int changes = 0;
  for (int w = 0; w < words; ++w) changes += __builtin_popcountll(now[w] ^ before[w]);
  if (changes >= count) return false;
  int up = 0, down = 0;
  for (int w = 0; w < words; ++w) {
    for (uint64_t on = now[w] & ~before[w]; on; on &= on - 1) b.started[up++] = w * 64 + __builtin_ctzll(on);
    for (uint64_t off = before[w] & ~now[w]; off; off &= off - 1) b.stopped[down++] = w * 64 + __builtin_ctzll(off);
  }
  add_rows<Into::kAdd>(m.w[l], n, b.started.data(), up, n, cur);
  add_rows<Into::kSub>(m.w[l], n, b.stopped.data(), down, n, cur);
  return true;
}

// The forward pass of R <= kRows rows x [R, width[0]]: readout membranes into b.q [R, out]; margins
// and who fired into b. Update by update, layer by layer, row by row.
void forward_block(const Shape& sh, const Member& m, const float* x, int R, Block& b) {
  const int L = sh.hidden, U = sh.updates, n0 = sh.width[0], n1 = sh.stride[1], last = sh.stride[L];
  const int out = sh.width[L + 1];
  // the observation is a constant current into the first hidden layer: one product per inference
  for (int r = 0; r < R; ++r) {
    b.rows_in[r] = x + static_cast<size_t>(r) * n0;
    b.rows_out[r] = b.inj.data() + r * n1;
  }
  rows_times(m.w[0], n1, n0, b.rows_in.data(), b.rows_out.data(), R);
  for (int l = 0; l < L; ++l) {
    std::fill_n(b.syn[l].begin(), R * sh.stride[l + 1], 0.0f);
    std::fill_n(b.mem[l].begin(), R * sh.stride[l + 1], 0.0f);
  }
  std::fill_n(b.readin.begin(), R * last, 0.0f);
  for (int t = 0; t < U; ++t) {
    for (int l = 0; l < L; ++l) {
      const int n = sh.stride[l + 1];
      for (int r = 0; r < R; ++r) {
        float* over = b.at(b.over, l, r, t);
        float* syn = b.syn[l].data() + r * n;
        float* mem = b.mem[l].data() + r * n;
        float* spk = b.spk[l].data() + r * n;
        if (l == 0) {
          lif(n, nullptr, b.inj.data() + r * n1, m.beta[0], m.theta[0], syn, mem, spk, over);
        } else {
          // the current from binary spikes: the weight rows of the sources that fired (chip: one update ago)
          const int src_t = sh.chip ? t - 1 : t;
          const int count = src_t < 0 ? 0 : b.count_at(l - 1, r, src_t);
          float* cur = b.cur[l].data() + r * n;
          if (!changed_current(sh, m, b, l, r, src_t, count, cur))
            add_rows<Into::kSet>(m.w[l], n, b.fired_at(l - 1, r, std::max(src_t, 0)), count, n, cur);
          lif(n, m.alpha[l], cur, m.beta[l], m.theta[l], syn, mem, spk, over);
        }
        // who fired feeds the next hidden layer (the readout takes the dense spikes)
        if (l + 1 < L) b.count_at(l, r, t) = fired(over, n, b.fired_at(l, r, t), b.bits_at(l, r, t));
      }
    }
    // the readout input: update t's spikes with gain g_t (chip: they arrive one update later, g_{t+1})
    const int gain_t = sh.chip ? t + 1 : t;
    if (gain_t < U) {
      const vec g = splat(m.gains[gain_t]);
      for (int r = 0; r < R; ++r) {
        float* readin = b.readin.data() + r * last;
        const float* spk = b.spk[L - 1].data() + r * last;
        for (int j = 0; j < last; j += V) store(readin + j, load(readin + j) + g * load(spk + j));
      }
    }
  }
  for (int r = 0; r < R; ++r) {
    const float* readin = b.readin.data() + r * last;
    for (int a = 0; a < out; ++a) {
      const float* row = m.w[L] + static_cast<size_t>(a) * last;
      vec acc{};
      for (int j = 0; j < last; j += V) acc += load(readin + j) * load(row + j);
      float q = 0.0f;
      for (int k = 0; k < V; ++k) q += acc[k];
      b.q[r * out + a] = q;
    }
  }
}

// The backward pass of the block's R rows from dL/dq (g_q [R, out]); adds their weight gradients
// into grad[l] (padded like m.w).
void backward_block(const Shape& sh, const Member& m, const float* x, const float* g_q, int R, Block& b,
                    std::vector<floats>& grad) {
  const int L = sh.hidden, U = sh.updates, out = sh.width[L + 1], last = sh.stride[L], n0 = sh.width[0];
  // readout: q = readin @ W_L (W_L^T and its gradient in rows [out, last])
  std::fill(b.g_readin.begin(), b.g_readin.end(), 0.0f);
  for (int r = 0; r < R; ++r) {
    float* g_readin = b.g_readin.data() + r * last;
    const float* readin = b.readin.data() + r * last;
    for (int a = 0; a < out; ++a) {
      const vec ga = splat(g_q[r * out + a]);
      const float* row = m.w[L] + static_cast<size_t>(a) * last;
      float* grow = grad[L].data() + static_cast<size_t>(a) * last;
      for (int j = 0; j < last; j += V) {
        store(g_readin + j, load(g_readin + j) + ga * load(row + j));
        store(grow + j, load(grow + j) + ga * load(readin + j));
      }
    }
    // the last hidden layer's spikes of update t reach the readout with gain g_t (chip: g_{t+1})
    for (int t = 0; t < U; ++t) {
      const int src_t = sh.chip ? t + 1 : t;
      const vec g = splat(src_t < U ? m.gains[src_t] : 0.0f);
      float* gl = b.at(b.g_spk, L - 1, r, t);
      for (int j = 0; j < last; j += V) store(gl + j, g * load(g_readin + j));
    }
  }
  const vec zero{}, one = splat(1.0f), scale = splat(sh.surrogate);
  for (int l = L - 1; l >= 0; --l) {
    const int n = sh.stride[l + 1];
    const float* a = m.alpha[l];
    const float* be = m.beta[l];
    float* g_mem = b.g_mem.data();
    float* g_syn = b.g_syn.data();
    // dL/d(input current) per row and update: g_in [(r * U + t) * n]
    auto g_in = [&](int r, int t) { return b.g_in.data() + static_cast<size_t>(r * U + t) * n; };
    for (int r = 0; r < R; ++r) {
      std::fill(g_mem, g_mem + n, 0.0f);
      std::fill(g_syn, g_syn + n, 0.0f);
      for (int t = U - 1; t >= 0; --t) {
        const float* over = b.at(b.over, l, r, t);
        const float* gst = b.at(b.g_spk, l, r, t);
        float* git = g_in(r, t);
        for (int j = 0; j < n; j += V) {
          const vec o = load(over + j);
          const vec d = scale * (o > zero ? o : -o) + one;  // SuperSpike: 1 / (scale |x| + 1)^2
          // reset: no gradient through a reset membrane
          const vec pre = (o > zero ? zero : load(g_mem + j)) + load(gst + j) / (d * d);
          store(g_mem + j, load(be + j) * pre);
          if (l == 0) {
            store(git + j, pre);
          } else {
            const vec sy = pre + load(a + j) * load(g_syn + j);
            store(git + j, sy);
            store(g_syn + j, sy);
          }
        }
      }
    }
    if (l == 0) {  // constant current: x @ W_0 feeds every update
      float* sum = b.g_sum.data();
      for (int r = 0; r < R; ++r) {
        std::fill(sum, sum + n, 0.0f);
        for (int t = 0; t < U; ++t)
          for (int j = 0; j < n; j += V) store(sum + j, load(sum + j) + load(g_in(r, t) + j));
        const float* xr = x + static_cast<size_t>(r) * n0;
        for (int i = 0; i < n0; ++i) {
          float* grow = grad[0].data() + static_cast<size_t>(i) * n;
          const vec xi = splat(xr[i]);
          for (int j = 0; j < n; j += V) store(grow + j, load(grow + j) + xi * load(sum + j));
        }
      }
      continue;
    }
    // the input of layer l: spikes of layer l-1 (at update t; chip: t - 1) through W_l
    const int ms = sh.stride[l], words = (ms + 63) / 64;
    int rows = 0;
    for (int r = 0; r < R; ++r) {
      // sources that fired at every update this row's input reads: their gradient row collects the
      // row's summed input gradient once (under a constant input most firing sources are such)
      uint64_t* every = b.every.data();
      std::fill(every, every + words, ~uint64_t{0});
      for (int t = sh.chip ? 1 : 0; t < U; ++t) {
        const uint64_t* now = b.bits_at(l - 1, r, sh.chip ? t - 1 : t);
        for (int w = 0; w < words; ++w) every[w] &= now[w];
      }
      if (U < (sh.chip ? 2 : 1)) std::fill(every, every + words, uint64_t{0});  // no update reads spikes
      bool any = false;
      for (int w = 0; w < words; ++w) any |= every[w] != 0;
      if (any) {
        float* total = b.g_in.data() + static_cast<size_t>(kRows * U + r) * n;  // after the block's rows
        std::fill(total, total + n, 0.0f);
        for (int t = sh.chip ? 1 : 0; t < U; ++t)
          for (int j = 0; j < n; j += V) store(total + j, load(total + j) + load(g_in(r, t) + j));
        for (int w = 0; w < words; ++w)
          for (uint64_t on = every[w]; on; on &= on - 1) {
            const int i = w * 64 + __builtin_ctzll(on);
            b.by_source[i * kRows * U + b.source_count[i]++] = kRows * U + r;
          }
      }
      for (int t = 0; t < U; ++t) {
        const int src_t = sh.chip ? t - 1 : t;
        if (src_t < 0) continue;  // chip: the first update sees no spikes
        // the other sources that fired: this update's input gradient
        const uint64_t* now = b.bits_at(l - 1, r, src_t);
        for (int w = 0; w < words; ++w)
          for (uint64_t on = now[w] & ~every[w]; on; on &= on - 1) {
            const int i = w * 64 + __builtin_ctzll(on);
            b.by_source[i * kRows * U + b.source_count[i]++] = r * U + t;
          }
        b.rows_in[rows] = g_in(r, t);
        b.rows_out[rows++] = b.at(b.g_spk, l - 1, r, src_t);
      }
      if (sh.chip) {  // no later input reads the last update's spikes
        float* g = b.at(b.g_spk, l - 1, r, U - 1);
        std::fill(g, g + ms, 0.0f);
      }
    }
    // weight gradient: row i collects the input gradients of every (row, update) where source i fired
    // (a row's total where it fired at every update); grouped by source, each gradient row is read
    // and written once per block
    for (int i = 0; i < sh.width[l]; ++i) {
      if (b.source_count[i] == 0) continue;
      add_rows<Into::kAdd>(b.g_in.data(), n, b.by_source.data() + i * kRows * U, b.source_count[i], n,
                     grad[l].data() + static_cast<size_t>(i) * n);
      b.source_count[i] = 0;
    }
    // source gradient: g_src = W_l git = sum_j git[j] W_l^T[j], as one product over the block's rows
    rows_times(m.wt[l], ms, sh.width[l + 1], b.rows_in.data(), b.rows_out.data(), rows);
  }
}

Shape make_shape(int hidden, const int* width, int updates, int chip, float surrogate) {
  Shape sh{hidden, std::vector<int>(width, width + hidden + 2), {}, updates, chip != 0, surrogate};
  for (int l = 0; l < hidden + 2; ++l) sh.stride.push_back(l == 0 || l == hidden + 1 ? width[l] : padded(width[l]));
  return sh;
}

}  // namespace

extern "C" {

// Greedy actions for one observation per member: action[p] = argmax_a Q_p(x[p]) (the first of
// equal values, a NaN counting as the largest, as torch.argmax), and spikes[p, l] the spikes of
// hidden layer l summed over its neurons and the updates of this inference.
//   weights[l]: [P, width[l], width[l+1]]; alpha/beta/theta[l]: [P, width[l+1]]; gains [P, U];
//   x [P, width[0]].
void snn_greedy(int P, int hidden, const int* width, int updates, int chip, const float* const* weights,
                const float* const* alpha, const float* const* beta, const float* const* theta,
                const float* gains, const float* x, int64_t* action, float* spikes) {
  const Shape sh = make_shape(hidden, width, updates, chip, 0.0f);
  const int L = hidden, n0 = width[0], out = width[L + 1];
  Block blk(sh);
  Member m;
  for (int p = 0; p < P; ++p) {
    prepare(sh, p, weights, alpha, beta, theta, false, m);
    m.gains = gains + static_cast<size_t>(p) * updates;
    forward_block(sh, m, x + static_cast<size_t>(p) * n0, 1, blk);
    int best = 0;
    for (int a = 1; a < out; ++a) {
      const float q = blk.q[a], top = blk.q[best];
      if (q > top || (std::isnan(q) && !std::isnan(top))) best = a;
    }
    action[p] = best;
    for (int l = 0; l < L; ++l) {  // the margins of the real neurons that are positive: the spikes
      int fired_total = 0;
      for (int t = 0; t < updates; ++t) {
        const float* over = blk.at(blk.over, l, 0, t);
        for (int j = 0; j < width[l + 1]; ++j) fired_total += over[j] > 0.0f;
      }
      spikes[static_cast<size_t>(p) * L + l] = static_cast<float>(fired_total);
    }
  }
}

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
  const Shape sh = make_shape(hidden, width, updates, chip, surrogate);
  const int L = hidden, n0 = width[0], out = width[L + 1];
  Block blk(sh);
  Member on, tg;
  std::vector<floats> g(L + 1);
  floats g_q(static_cast<size_t>(kRows) * out);
  for (int p = 0; p < P; ++p) {
    prepare(sh, p, online, alpha, beta, theta, true, on);
    prepare(sh, p, target, alpha, beta, theta, false, tg);
    on.gains = tg.gains = gains + static_cast<size_t>(p) * updates;
    for (int l = 0; l <= L; ++l) g[l].assign(static_cast<size_t>(l == L ? out : width[l]) * sh.stride[l == L ? L : l + 1], 0.0f);
    for (int r = 0; r < B; ++r) {
      const int64_t act = action[static_cast<size_t>(p) * B + r];
      if (act < 0 || act >= out) return 1;
    }
    // float, as torch's mean: a diverged member's loss overflows to inf and marks it unhealthy
    float loss = 0.0f;
    for (int r0 = 0; r0 < B; r0 += kRows) {
      const int R = std::min(kRows, B - r0);
      const size_t row = static_cast<size_t>(p) * B + r0;
      forward_block(sh, tg, x_next + row * n0, R, blk);
      float y[kRows];
      for (int r = 0; r < R; ++r) {
        float best = blk.q[r * out];
        for (int a = 1; a < out; ++a) best = std::max(best, blk.q[r * out + a]);
        y[r] = reward[row + r] + gamma * best * (1.0f - terminated[row + r]);
      }
      forward_block(sh, on, x + row * n0, R, blk);
      std::fill(g_q.begin(), g_q.end(), 0.0f);
      for (int r = 0; r < R; ++r) {
        const int64_t act = action[row + r];
        const float err = blk.q[r * out + act] - y[r];
        loss += err * err;
        g_q[r * out + act] = 2.0f / B * err * weight[p];
      }
      backward_block(sh, on, x + row * n0, g_q.data(), R, blk, g);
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
