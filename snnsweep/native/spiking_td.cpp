// The spiking DQN in native code: the update, a block of batch rows at a time (TD losses and their
// weight gradients), and greedy action selection (snn_greedy: the same forward, one row per member).
//
// Same arithmetic as snnsweep.agents.dqn.td_losses + autograd through snnsweep.snn (LIF update,
// hard reset by masked fill, SuperSpike surrogate, readout in closed form, both timings). Each
// block of kRows batch rows runs phase by phase: target forward, online forward, then the backward
// layer by layer. In the forward a row's layer runs through all its updates with its LIF state in
// registers (a layer's updates need only the layer before it, in both timings), and so does the
// backward's LIF recurrence: only margins, spikes (as bits) and gradients go through memory. A
// product with binary spikes is a sum of the weight rows of the neurons that fired, and from one
// update to the next a layer's current changes by the rows of the sources that started or stopped
// firing; the weight gradient, grouped by source neuron, reads and writes each gradient row once
// per block; the dense product of the backward (input gradients through W^T) is a register-blocked
// product over all of the block's rows and updates, each weight vector loaded once for six rows.
// Sums run in a fixed order, so results equal the batched matmuls' up to float rounding. No torch
// headers: plain pointers, called through ctypes with the arguments snnsweep.native.boundary declares and checks.
//
// Hidden widths are padded to whole vectors of V floats inside (zero weights, threshold 1: padded
// neurons never fire and carry no gradient), so every loop runs on whole vectors, and
// products keep their accumulators in registers (a loop over memory accumulators is bound by
// store-to-load forwarding, about 4x slower here).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <new>
#include <type_traits>  // std::integral_constant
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

// The block's state: per hidden layer and update, at [(r * U + t) * stride], the margins mem - theta
// and dL/d spikes (all but the last hidden layer, whose backward forms them from the readout
// gradient), and who fired as bits at [(r * U + t) * words]; input gradients g_in at
// [(r * U + t) * n], row r's sum over its updates at [(kRows * U + r) * n]. All hidden arrays padded.
// (The LIF state itself stays in registers: layer_row.)
struct Block {
  int U;
  std::vector<int> stride;
  std::vector<floats> over, g_spk;
  std::vector<std::vector<uint64_t>> bits;  // per hidden layer [(r * U + t) * words]: who fired, as bits
  std::vector<uint64_t> every;                // sources that fired at every update of a row
  floats inj, readin, q, g_readin, g_in;
  ints by_source, source_count;  // per source neuron: the (row, update) pairs r * U + t where it fired
  std::vector<const float*> rows_in;
  std::vector<float*> rows_out;

  explicit Block(const Shape& sh) : U(sh.updates), stride(sh.stride) {
    const int L = sh.hidden;
    int widest = 0;
    for (int l = 1; l <= L; ++l) widest = std::max(widest, sh.stride[l]);
    for (int l = 0; l < L; ++l) {
      const size_t n = sh.stride[l + 1];
      over.emplace_back(kRows * U * n); g_spk.emplace_back(l + 1 < L ? kRows * U * n : 0);
      bits.emplace_back(kRows * U * ((n + 63) / 64));
    }
    inj.resize(kRows * sh.stride[1]); readin.resize(kRows * sh.stride[L]); q.resize(kRows * sh.width[L + 1]);
    g_readin.resize(kRows * sh.stride[L]); g_in.resize(static_cast<size_t>(kRows) * (U + 1) * widest);
    every.resize((widest + 63) / 64);
    rows_in.resize(kRows * U); rows_out.resize(kRows * U);
    by_source.resize(static_cast<size_t>(widest) * kRows * U); source_count.assign(widest, 0);
  }
  float* at(std::vector<floats>& a, int l, int r, int t) {
    return a[l].data() + static_cast<size_t>(r * U + t) * stride[l + 1];
  }
  uint64_t* bits_at(int l, int r, int t) {
    return bits[l].data() + static_cast<size_t>(r * U + t) * ((stride[l + 1] + 63) / 64);
  }
};

// Whether a sum of rows is added to its accumulators or subtracted from them.
enum class Into { kAdd, kSub };

// out[0:NV V] += the sum of rows base + idx[i] * st, i < count: NV accumulators in registers
// (at most 8: half the AVX2 registers), each row's vectors added straight from memory.
template <int NV>
inline void add_rows(const float* base, int st, const int* idx, int count, float* __restrict out) {
  vec a[NV];
#pragma GCC unroll 16
  for (int k = 0; k < NV; ++k) a[k] = load(out + k * V);
  for (int i = 0; i < count; ++i) {
    const float* r = base + static_cast<size_t>(idx[i]) * st;
#pragma GCC unroll 16
    for (int k = 0; k < NV; ++k) a[k] += load(r + k * V);
  }
#pragma GCC unroll 16
  for (int k = 0; k < NV; ++k) store(out + k * V, a[k]);
}

// out[0:n] += the sum of the rows idx[0:count) of [., st] rows at base; n a multiple of V, taken
// 8 vectors per pass.
inline void add_rows(const float* base, int st, const int* idx, int count, int n, float* __restrict out) {
  int j = 0;
  for (; j + 8 * V <= n; j += 8 * V) add_rows<8>(base + j, st, idx, count, out + j);
  switch ((n - j) / V) {
    case 7: add_rows<7>(base + j, st, idx, count, out + j); break;
    case 6: add_rows<6>(base + j, st, idx, count, out + j); break;
    case 5: add_rows<5>(base + j, st, idx, count, out + j); break;
    case 4: add_rows<4>(base + j, st, idx, count, out + j); break;
    case 3: add_rows<3>(base + j, st, idx, count, out + j); break;
    case 2: add_rows<2>(base + j, st, idx, count, out + j); break;
    case 1: add_rows<1>(base + j, st, idx, count, out + j); break;
    default: break;
  }
}

// The lanes of o that are positive (the neurons that fired), as bits.
inline unsigned fired_lanes(vec o) {
#if defined(__AVX512F__)
  return _mm512_cmp_ps_mask(reinterpret_cast<__m512>(o), _mm512_setzero_ps(), _CMP_GT_OQ);
#elif defined(__AVX__)
  return _mm256_movemask_ps(_mm256_cmp_ps(reinterpret_cast<__m256>(o), _mm256_setzero_ps(), _CMP_GT_OQ));
#elif defined(__SSE__)
  return _mm_movemask_ps(_mm_cmpgt_ps(reinterpret_cast<__m128>(o), _mm_setzero_ps()));
#else
  unsigned mask = 0;
  for (int k = 0; k < V; ++k) mask |= static_cast<unsigned>(o[k] > 0.0f) << k;
  return mask;
#endif
}

// chunk(std::integral_constant<int, NV>{}, j) over columns [0, n), n a multiple of V: four vectors
// at a time (what a row's state in registers leaves room for), the remainder in one call.
template <typename Chunk>
inline void by_chunks(int n, Chunk chunk) {
  int j = 0;
  for (; j + 4 * V <= n; j += 4 * V) chunk(std::integral_constant<int, 4>{}, j);
  switch ((n - j) / V) {
    case 3: chunk(std::integral_constant<int, 3>{}, j); break;
    case 2: chunk(std::integral_constant<int, 2>{}, j); break;
    case 1: chunk(std::integral_constant<int, 1>{}, j); break;
    default: break;
  }
}

// f(std::integral_constant<int, kind>{}) for a kind of three flag bits: each combination its own
// loop, with nothing to test inside it.
template <typename F>
inline void with_kind(int kind, F f) {
  switch (kind) {
    case 0: f(std::integral_constant<int, 0>{}); break;
    case 1: f(std::integral_constant<int, 1>{}); break;
    case 2: f(std::integral_constant<int, 2>{}); break;
    case 3: f(std::integral_constant<int, 3>{}); break;
    case 4: f(std::integral_constant<int, 4>{}); break;
    case 5: f(std::integral_constant<int, 5>{}); break;
    case 6: f(std::integral_constant<int, 6>{}); break;
    default: f(std::integral_constant<int, 7>{}); break;
  }
}

// One hidden layer of one batch row over all its updates. Its input: a constant injected current
// (the first layer) or the binary spikes of the layer before it, as bits per update.
struct LayerRow {
  int U;                      // updates
  int n;                      // padded width of the layer
  const float* injected;      // [n] the constant current, or null: the current comes from spikes
  const float* w;             // [width[l], n] weight rows, with spikes
  const uint64_t* bits_in;    // [U][words_in] who fired in the layer before, with spikes
  int words_in;
  int delay;                  // updates before a spike reaches this layer (chip: 1)
  const float *alpha, *beta, *theta;  // alpha null: no synaptic state (the injected current)
  float* over;                // [U][n] margins mem - theta, or null (the target network keeps none)
  uint64_t* bits_out;         // [U][words_out] who fired, or null (the last hidden layer)
  int words_out;
  float* readin;              // [n] sum_t gain_t spikes_t, or null (not the last hidden layer)
  const float* gains;         // [U]
  int gain_shift;             // update t's spikes meet gain t + gain_shift (chip: 1)
};

// acc[0:NV] (op)= the weight rows (columns [0, NV V) from w) of the sources whose bits word_of(i)
// sets in words i < words, ascending.
template <int NV, Into kInto, typename Words>
inline void add_set_rows(const float* w, int st, int words, Words word_of, vec* acc) {
  for (int i = 0; i < words; ++i)
    for (uint64_t on = word_of(i); on; on &= on - 1) {
      const float* row = w + static_cast<size_t>(i * 64 + __builtin_ctzll(on)) * st;
#pragma GCC unroll 16
      for (int k = 0; k < NV; ++k) acc[k] = kInto == Into::kSub ? acc[k] - load(row + k * V) : acc[k] + load(row + k * V);
    }
}

// What a LayerRow does, as template flags (with_kind).
enum LayerKind { kInjected = 1, kMargins = 2, kReadin = 4 };  // kReadin: the last hidden layer (else bits out)

// Neurons [j0, j0 + NV V) of a LayerRow, their state (current, synaptic current, membrane) in
// registers through all updates: only the margins (for the backward), who fired and the readout
// input leave them. The current from spikes is the weight rows of the sources that fired; from
// one update to the next it changes by the rows of those that started or stopped firing, taken
// where that is fewer rows (under a constant input a few of some 25 change). The fields are
// copied to locals: a store through memcpy may alias anything, so fields would be reloaded.
template <int NV, int kKind>
void layer_row_chunk(const LayerRow& io, int j0) {
  constexpr bool injected = kKind & kInjected, margins = kKind & kMargins, readin_out = kKind & kReadin;
  const int U = io.U, n = io.n, words_in = io.words_in, words_out = io.words_out, delay = io.delay;
  const int gain_shift = io.gain_shift;
  auto from_j0 = [j0](auto* p) { return p ? p + j0 : p; };  // null stays null
  const float *w = from_j0(io.w), *alpha = from_j0(io.alpha), *beta = io.beta + j0, *theta = io.theta + j0;
  const float* gains = io.gains;
  const uint64_t* bits_in = io.bits_in;
  float* over = from_j0(io.over);
  float* readin = from_j0(io.readin);
  uint64_t* bits_out = io.bits_out;
  const vec zero{};
  vec cur[NV], syn[NV], mem[NV];
#pragma GCC unroll 16
  for (int k = 0; k < NV; ++k) {
    cur[k] = injected ? load(io.injected + j0 + k * V) : zero;
    syn[k] = mem[k] = zero;
  }
  for (int t = 0; t < U; ++t) {
    if (!injected && t >= delay) {
      const int src_t = t - delay;
      const uint64_t* now = bits_in + static_cast<size_t>(src_t) * words_in;
      const uint64_t* before = now - words_in;
      int changes = 0, count = 0;
      if (src_t >= 1)
        for (int i = 0; i < words_in; ++i) {
          changes += __builtin_popcountll(now[i] ^ before[i]);
          count += __builtin_popcountll(now[i]);
        }
      if (changes < count) {  // the previous update's current plus who started, minus who stopped
        add_set_rows<NV, Into::kAdd>(w, n, words_in, [&](int i) { return now[i] & ~before[i]; }, cur);
        add_set_rows<NV, Into::kSub>(w, n, words_in, [&](int i) { return before[i] & ~now[i]; }, cur);
      } else {
#pragma GCC unroll 16
        for (int k = 0; k < NV; ++k) cur[k] = zero;
        add_set_rows<NV, Into::kAdd>(w, n, words_in, [&](int i) { return now[i]; }, cur);
      }
    }
    const int gain_t = t + gain_shift;
    const bool gained = readin_out && gain_t < U;
    const vec g = splat(gained ? gains[gain_t] : 0.0f);
    uint64_t* fired = readin_out ? nullptr : bits_out + static_cast<size_t>(t) * words_out;
#pragma GCC unroll 16
    for (int k = 0; k < NV; ++k) {
      const vec sy = injected ? cur[k] : load(alpha + k * V) * syn[k] + cur[k];
      const vec me = load(beta + k * V) * mem[k] + sy;
      const vec o = me - load(theta + k * V);
      const auto fire = o > zero;
      if (margins) store(over + static_cast<size_t>(t) * n + k * V, o);
      syn[k] = sy;
      mem[k] = fire ? zero : me;
      const int j = j0 + k * V;
      if (!readin_out) fired[j >> 6] |= static_cast<uint64_t>(fired_lanes(o)) << (j & 63);
      if (gained) store(readin + k * V, load(readin + k * V) + (fire ? g : zero));
    }
  }
}

// A whole LayerRow, four vectors of neurons at a time (12 state registers of AVX2's 16).
void layer_row(const LayerRow& io) {
  if (io.readin) std::fill(io.readin, io.readin + io.n, 0.0f);
  else std::fill(io.bits_out, io.bits_out + static_cast<size_t>(io.U) * io.words_out, uint64_t{0});
  const int kind = (io.injected ? kInjected : 0) | (io.over ? kMargins : 0) | (io.readin ? kReadin : 0);
  with_kind(kind, [&](auto k) {
    by_chunks(io.n, [&](auto nv, int j) { layer_row_chunk<decltype(nv)::value, decltype(k)::value>(io, j); });
  });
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

// The forward pass of R <= kRows rows x [R, width[0]]: readout membranes into b.q [R, out]; who
// fired into b, and with `margins` (the online network, whose backward reads them) the margins.
// Row by row, layer by layer (a layer's updates need only the layer before it).
void forward_block(const Shape& sh, const Member& m, const float* x, int R, Block& b, bool margins) {
  const int L = sh.hidden, U = sh.updates, n0 = sh.width[0], n1 = sh.stride[1], last = sh.stride[L];
  const int out = sh.width[L + 1];
  // the observation is a constant current into the first hidden layer: one product per inference
  for (int r = 0; r < R; ++r) {
    b.rows_in[r] = x + static_cast<size_t>(r) * n0;
    b.rows_out[r] = b.inj.data() + r * n1;
  }
  rows_times(m.w[0], n1, n0, b.rows_in.data(), b.rows_out.data(), R);
  for (int r = 0; r < R; ++r) {
    for (int l = 0; l < L; ++l) {
      const int n = sh.stride[l + 1];
      LayerRow io{};
      io.U = U;
      io.n = n;
      if (l == 0) {
        io.injected = b.inj.data() + r * n1;
      } else {
        io.w = m.w[l];
        io.bits_in = b.bits_at(l - 1, r, 0);
        io.words_in = (sh.stride[l] + 63) / 64;
        io.delay = sh.chip ? 1 : 0;  // chip: spikes reach the next layer one update late
        io.alpha = m.alpha[l];
      }
      io.beta = m.beta[l];
      io.theta = m.theta[l];
      io.over = margins ? b.at(b.over, l, r, 0) : nullptr;
      if (l + 1 < L) {  // who fired feeds the next hidden layer
        io.bits_out = b.bits_at(l, r, 0);
        io.words_out = (n + 63) / 64;
      } else {  // the readout input: update t's spikes with gain g_t (chip: they arrive one update later, g_{t+1})
        io.readin = b.readin.data() + r * last;
        io.gains = m.gains;
        io.gain_shift = sh.chip ? 1 : 0;
      }
      layer_row(io);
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

// One hidden layer of one batch row, backwards through all its updates: from dL/d spikes to
// dL/d input current.
struct LayerRowBack {
  int U, n;
  float surrogate;                    // SuperSpike steepness
  const float *alpha, *beta;          // alpha null: no synaptic state (the injected current)
  const float* over;                  // [U][n] the forward's margins
  const float* g_spk;                 // [U][n] dL/d spikes, or null: the last hidden layer, whose
  const float* g_readin;              //   dL/d spikes at update t are gain * g_readin [n]
  const float* gains;                 // [U]
  int gain_shift;                     // update t's spikes meet gain t + gain_shift (chip: 1)
  float* g_in;                        // [U][n] dL/d input current, or null (not needed: the first layer)
  float* total;                       // [n] its sum over updates first..U-1
  int first;
};

enum BackKind { kSynaptic = 1, kFromReadout = 2, kInputs = 4 };

// Neurons [j0, j0 + NV V) of a LayerRowBack, the state (dL/d membrane, dL/d synaptic current) and
// the sum over updates in registers. Fields copied to locals as in layer_row_chunk.
template <int NV, int kKind>
void layer_row_back_chunk(const LayerRowBack& io, int j0) {
  constexpr bool syn = kKind & kSynaptic, from_readout = kKind & kFromReadout, inputs = kKind & kInputs;
  const int U = io.U, n = io.n, first = io.first, gain_shift = io.gain_shift;
  const float* alpha = syn ? io.alpha + j0 : nullptr;
  const float* beta = io.beta + j0;
  const float* over = io.over + j0;
  const float* g_spk = from_readout ? nullptr : io.g_spk + j0;
  const float* g_readin = from_readout ? io.g_readin + j0 : nullptr;
  const float* gains = io.gains;
  float* g_in = inputs ? io.g_in + j0 : nullptr;
  const vec zero{}, one = splat(1.0f), scale = splat(io.surrogate);
  vec g_mem[NV], g_syn[NV], total[NV];
#pragma GCC unroll 16
  for (int k = 0; k < NV; ++k) g_mem[k] = g_syn[k] = total[k] = zero;
  for (int t = U - 1; t >= 0; --t) {
    const size_t row = static_cast<size_t>(t) * n;
    const vec gain = splat(from_readout && t + gain_shift < U ? gains[t + gain_shift] : 0.0f);
#pragma GCC unroll 16
    for (int k = 0; k < NV; ++k) {
      const vec o = load(over + row + k * V);
      const vec d = scale * (o > zero ? o : -o) + one;  // SuperSpike: 1 / (scale |x| + 1)^2
      const vec gs = from_readout ? gain * load(g_readin + k * V) : load(g_spk + row + k * V);
      // reset: no gradient through a reset membrane
      const vec pre = (o > zero ? zero : g_mem[k]) + gs / (d * d);
      g_mem[k] = load(beta + k * V) * pre;
      const vec gi = syn ? pre + load(alpha + k * V) * g_syn[k] : pre;
      if (syn) g_syn[k] = gi;
      if (inputs) store(g_in + row + k * V, gi);
      if (t >= first) total[k] += gi;
    }
  }
#pragma GCC unroll 16
  for (int k = 0; k < NV; ++k) store(io.total + j0 + k * V, total[k]);
}

// A whole LayerRowBack, four vectors of neurons at a time (12 state registers).
void layer_row_back(const LayerRowBack& io) {
  const int kind = (io.alpha ? kSynaptic : 0) | (io.g_readin ? kFromReadout : 0) | (io.g_in ? kInputs : 0);
  with_kind(kind, [&](auto k) {
    by_chunks(io.n, [&](auto nv, int j) { layer_row_back_chunk<decltype(nv)::value, decltype(k)::value>(io, j); });
  });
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
  }
  for (int l = L - 1; l >= 0; --l) {
    const int n = sh.stride[l + 1];
    // dL/d(input current) per row and update: g_in [(r * U + t) * n]; row r's sum over the updates
    // whose input reads spikes (all, for the first layer's constant current) after the block's rows
    auto g_in = [&](int r, int t) { return b.g_in.data() + static_cast<size_t>(r * U + t) * n; };
    auto total = [&](int r) { return b.g_in.data() + static_cast<size_t>(kRows * U + r) * n; };
    for (int r = 0; r < R; ++r) {
      LayerRowBack io{};
      io.U = U;
      io.n = n;
      io.surrogate = sh.surrogate;
      io.alpha = l == 0 ? nullptr : m.alpha[l];
      io.beta = m.beta[l];
      io.over = b.at(b.over, l, r, 0);
      if (l == L - 1) {  // the last hidden layer's spikes of update t reach the readout with gain g_t (chip: g_{t+1})
        io.g_readin = b.g_readin.data() + r * last;
        io.gains = m.gains;
        io.gain_shift = sh.chip ? 1 : 0;
      } else {
        io.g_spk = b.at(b.g_spk, l, r, 0);
      }
      io.g_in = l == 0 ? nullptr : g_in(r, 0);  // the first layer's gradient needs only the sum
      io.total = total(r);
      io.first = l == 0 || !sh.chip ? 0 : 1;  // chip: the first update's input reads no spikes
      layer_row_back(io);
    }
    if (l == 0) {  // constant current: x @ W_0 feeds every update
      for (int r = 0; r < R; ++r) {
        const float* sum = total(r);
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
      for (int w = 0; w < words; ++w)
        for (uint64_t on = every[w]; on; on &= on - 1) {
          const int i = w * 64 + __builtin_ctzll(on);
          b.by_source[i * kRows * U + b.source_count[i]++] = kRows * U + r;  // the row's total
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
      add_rows(b.g_in.data(), n, b.by_source.data() + i * kRows * U, b.source_count[i], n,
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

// Member p's padded gradients g (as backward_block adds them) into the caller's [P, in, out] rows.
void unpad_gradients(const Shape& sh, int p, const std::vector<floats>& g, float* const* grad) {
  const int L = sh.hidden;
  for (int l = 0; l <= L; ++l) {
    const int rows = sh.width[l], cols = sh.width[l + 1], st = sh.stride[l + 1];
    float* dst = grad[l] + static_cast<size_t>(p) * rows * cols;
    if (l == L) {  // the readout's gradient is kept transposed, [out, stride[L]]
      for (int k = 0; k < rows; ++k)
        for (int a = 0; a < cols; ++a) dst[k * cols + a] = g[L][static_cast<size_t>(a) * sh.stride[L] + k];
    } else {
      for (int k = 0; k < rows; ++k) std::copy(g[l].begin() + k * st, g[l].begin() + k * st + cols, dst + k * cols);
    }
  }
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
    forward_block(sh, m, x + static_cast<size_t>(p) * n0, 1, blk, true);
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
      forward_block(sh, tg, x_next + row * n0, R, blk, false);
      float y[kRows];
      for (int r = 0; r < R; ++r) {
        float best = blk.q[r * out];
        for (int a = 1; a < out; ++a) best = std::max(best, blk.q[r * out + a]);
        y[r] = reward[row + r] + gamma * best * (1.0f - terminated[row + r]);
      }
      forward_block(sh, on, x + row * n0, R, blk, true);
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
    unpad_gradients(sh, p, g, grad);
  }
  return 0;
}

// The readout membranes of B rows per member (a spiking actor: TD3's inference, its target actor,
// the first half of its actor loss): out[p, b, a]. With `spikes` [P, B, L], also each row's spikes
// of hidden layer l summed over its neurons and updates (the margins are then kept to count them).
//   weights[l]: [P, width[l], width[l+1]]; alpha/beta/theta[l]: [P, width[l+1]]; gains [P, U];
//   x [P, B, width[0]].
void snn_forward(int P, int B, int hidden, const int* width, int updates, int chip, const float* const* weights,
                 const float* const* alpha, const float* const* beta, const float* const* theta,
                 const float* gains, const float* x, float* out, float* spikes) {
  const Shape sh = make_shape(hidden, width, updates, chip, 0.0f);
  const int L = hidden, n0 = width[0], n_out = width[L + 1];
  Block blk(sh);
  Member m;
  for (int p = 0; p < P; ++p) {
    prepare(sh, p, weights, alpha, beta, theta, false, m);
    m.gains = gains + static_cast<size_t>(p) * updates;
    for (int r0 = 0; r0 < B; r0 += kRows) {
      const int R = std::min(kRows, B - r0);
      const size_t row = static_cast<size_t>(p) * B + r0;
      forward_block(sh, m, x + row * n0, R, blk, spikes != nullptr);
      std::copy(blk.q.begin(), blk.q.begin() + static_cast<size_t>(R) * n_out, out + row * n_out);
      if (spikes == nullptr) continue;
      for (int r = 0; r < R; ++r)
        for (int l = 0; l < L; ++l) {  // the margins of the real neurons that are positive: the spikes
          int fired_total = 0;
          for (int t = 0; t < updates; ++t) {
            const float* over = blk.at(blk.over, l, r, t);
            for (int j = 0; j < width[l + 1]; ++j) fired_total += over[j] > 0.0f;
          }
          spikes[(row + r) * L + l] = static_cast<float>(fired_total);
        }
    }
  }
}

// d(sum_{p,b,a} g_out[p, b, a] out[p, b, a])/dW_l [P, in_l, out_l] (overwritten) for the readout
// membranes `out` that snn_forward gives for x: the spiking actor's backward from dL/d readout
// (TD3's actor loss through tanh). Arguments as snn_forward's, g_out [P, B, out].
void snn_backward(int P, int B, int hidden, const int* width, int updates, int chip, const float* const* weights,
                  const float* const* alpha, const float* const* beta, const float* const* theta,
                  const float* gains, const float* x, const float* g_out, float surrogate, float* const* grad) {
  const Shape sh = make_shape(hidden, width, updates, chip, surrogate);
  const int L = hidden, n0 = width[0], n_out = width[L + 1];
  Block blk(sh);
  Member m;
  std::vector<floats> g(L + 1);
  for (int p = 0; p < P; ++p) {
    prepare(sh, p, weights, alpha, beta, theta, true, m);
    m.gains = gains + static_cast<size_t>(p) * updates;
    for (int l = 0; l <= L; ++l)
      g[l].assign(static_cast<size_t>(l == L ? n_out : width[l]) * sh.stride[l == L ? L : l + 1], 0.0f);
    for (int r0 = 0; r0 < B; r0 += kRows) {
      const int R = std::min(kRows, B - r0);
      const size_t row = static_cast<size_t>(p) * B + r0;
      forward_block(sh, m, x + row * n0, R, blk, true);
      backward_block(sh, m, x + row * n0, g_out + row * n_out, R, blk, g);
    }
    unpad_gradients(sh, p, g, grad);
  }
}

}  // extern "C"
