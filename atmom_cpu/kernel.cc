// Loss and gradient of the BC policy (atmom.bc.policy) for a batch of models, as one XLA FFI call
// (atmom_cpu builds, registers and calls it).
//
// Each model is an MLP of L hidden blocks Linear -> LayerNorm -> ReLU and a linear head giving the
// mean and the raw log-std of a Gaussian over A actions (log_std = lo + (hi - lo)(tanh(raw) + 1)/2),
// trained on the mean negative log-likelihood of B weighted samples. The call computes, for every
// model, the loss and the gradients of every parameter: the forward and backward passes run over
// one model's activations at a time, which stay in the core's caches, with LayerNorm, ReLU and the
// NLL fused into the passes. Models are spread over XLA's intra-op thread pool.
//
// Layout: inside a model, activations are feature-major (features x B), so the batch (a multiple
// of 8) is the vector axis: the forward product H^T = W^T X^T, the input gradient dX^T = W dH^T
// and the LayerNorm statistics (per sample, over features) all run on whole 8-sample vectors. The
// weight gradient dW = X^T dH takes dH batch-major, one 8x8 transpose per block.
//
// Arguments (all float32, every one with the same leading model axes):
//   x (.., B, D) normalised observations, y (.., B, A) actions, w (.., B) sample weights, then per
//   hidden layer l: kernel (.., K_l, H_l), bias (.., H_l), LayerNorm scale (.., H_l), LayerNorm
//   bias (.., H_l), then the head's kernel (.., H_L, 2A) and bias (.., 2A).
// Results: loss (..), then one gradient per parameter, in the parameters' order and shapes.

#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kMaxLayers = 16;

inline int Round8(int n) { return (n + 7) & ~7; }
// n floats rounded up to 64 bytes: each leaf's slot in the step call's gradient buffer.
inline int64_t Pad16(int64_t n) { return (n + 15) & ~int64_t{15}; }

// ------------------------------------------------------------------------------------ products
//
// C (M x N) = A (M x K) B (K x N) [+ a bias per row of C]. A's element (i, p) is at
// A[i * ars + p * acs] (any strides: it is broadcast one scalar at a time); B is row-major with
// leading dimension ldb and readable up to N rounded up to 8 columns; C is row-major with leading
// dimension ldc, and only its N columns are written.

// How a tile writes C: plainly; its last vector masked (a partial one); or with non-temporal
// stores of 4-float halves (C 16-byte aligned, the last vector whole or a half), which skip
// reading C's lines into the cache for lines that are only written.
enum Store { kPlain, kMasked, kStream, kStreamHalf };

template <int MR, int NV, Store ST>
inline void Tile(int K, const float* __restrict A, long ars, long acs, const float* __restrict B,
                 long ldb, float* __restrict C, long ldc, const float* __restrict row_bias,
                 __m256i mask) {
  __m256 acc[MR][NV];
#pragma GCC unroll 16
  for (int i = 0; i < MR; ++i) {
    const __m256 init = row_bias ? _mm256_broadcast_ss(row_bias + i) : _mm256_setzero_ps();
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) acc[i][v] = init;
  }
  for (int p = 0; p < K; ++p) {
    const float* bp = B + p * ldb;
    __m256 b[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) b[v] = _mm256_loadu_ps(bp + 8 * v);
    const float* ap = A + p * acs;
#pragma GCC unroll 16
    for (int i = 0; i < MR; ++i) {
      const __m256 a = _mm256_broadcast_ss(ap + i * ars);
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) acc[i][v] = _mm256_fmadd_ps(a, b[v], acc[i][v]);
    }
  }
#pragma GCC unroll 16
  for (int i = 0; i < MR; ++i) {
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) {
      float* c = C + i * ldc + 8 * v;
      const bool last = v == NV - 1;
      if (ST == kMasked && last) {
        _mm256_maskstore_ps(c, mask, acc[i][v]);
      } else if (ST == kStream || ST == kStreamHalf) {
        _mm_stream_ps(c, _mm256_castps256_ps128(acc[i][v]));
        if (ST == kStream || !last) _mm_stream_ps(c + 4, _mm256_extractf128_ps(acc[i][v], 1));
      } else {
        _mm256_storeu_ps(c, acc[i][v]);
      }
    }
  }
}

// Tile shape: MR x NV accumulators, plus NV loaded vectors and a broadcast, must fit the vector
// registers: 32 with AVX-512VL (which also encodes 256-bit operations on the upper 16), else 16.
#ifdef __AVX512VL__
constexpr int kMR = 5, kNV = 4;
#else
constexpr int kMR = 6, kNV = 2;
#endif

using TileFn = void (*)(int, const float*, long, long, const float*, long, float*, long,
                        const float*, __m256i);

template <int MR, int NV>
TileFn PickStore(Store st) {
  switch (st) {
    case kPlain: return &Tile<MR, NV, kPlain>;
    case kMasked: return &Tile<MR, NV, kMasked>;
    case kStream: return &Tile<MR, NV, kStream>;
    default: return &Tile<MR, NV, kStreamHalf>;
  }
}

template <int MR>
TileFn PickNV(int nv, Store st) {
  static_assert(kNV <= 4, "tiles of at most 4 vectors");
  switch (nv) {
    case 1: return PickStore<MR, 1>(st);
    case 2: return PickStore<MR, (kNV >= 2 ? 2 : 1)>(st);
    case 3: return PickStore<MR, (kNV >= 3 ? 3 : 1)>(st);
    default: return PickStore<MR, (kNV >= 4 ? 4 : 1)>(st);
  }
}

TileFn PickTile(int mr, int nv, Store st) {
  static_assert(kMR <= 8, "tiles of at most 8 rows");
  switch (mr) {
    case 1: return PickNV<1>(nv, st);
    case 2: return PickNV<(kMR >= 2 ? 2 : 1)>(nv, st);
    case 3: return PickNV<(kMR >= 3 ? 3 : 1)>(nv, st);
    case 4: return PickNV<(kMR >= 4 ? 4 : 1)>(nv, st);
    case 5: return PickNV<(kMR >= 5 ? 5 : 1)>(nv, st);
    case 6: return PickNV<(kMR >= 6 ? 6 : 1)>(nv, st);
    case 7: return PickNV<(kMR >= 7 ? 7 : 1)>(nv, st);
    default: return PickNV<(kMR >= 8 ? 8 : 1)>(nv, st);
  }
}

inline __m256i TailMask(int n) {  // the first n lanes (1..8) on
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(n), lane);
}

// Brings the next model's inputs and parameters towards this core while the current one computes: a cache line after every kWorkPerLine vector FMAs of the
// products, so that the loads spread over the model's work instead of stalling its first passes.
class Prefetcher {
 public:
  void Clear() { n_ = i_ = 0, line_ = 0, credit_ = 0; }

  void Add(const void* p, size_t bytes) {
    if (n_ == kMaxRanges || bytes == 0) return;
    const auto start = reinterpret_cast<uintptr_t>(p) & ~uintptr_t{63};
    const auto end = reinterpret_cast<uintptr_t>(p) + bytes;
    ranges_[n_++] = {reinterpret_cast<const char*>(start), (end - start + 63) / 64};
  }

  void Step(long work) {
    credit_ += work;
    while (credit_ >= kWorkPerLine && i_ < n_) {
      credit_ -= kWorkPerLine;
      const Range& r = ranges_[i_];
      __builtin_prefetch(r.p + 64 * line_, 0, 2);
      if (++line_ == r.lines) line_ = 0, ++i_;
    }
  }

 private:
  static constexpr long kWorkPerLine = 32;
  static constexpr int kMaxRanges = 8 * (kMaxLayers + 1) + 3;
  struct Range {
    const char* p;
    size_t lines;
  };
  Range ranges_[kMaxRanges];
  int n_ = 0, i_ = 0;
  size_t line_ = 0;
  long credit_ = 0;
};

// stream: write C with non-temporal stores where its alignment allows (C is not read again here).
void MatMul(int M, int N, int K, const float* A, long ars, long acs, const float* B, long ldb,
            float* C, long ldc, const float* row_bias, Prefetcher* pf, bool stream = false) {
  const int nvec = (N + 7) / 8;
  const int tail = N - 8 * (nvec - 1);
  const __m256i mask = TailMask(tail);
  stream = stream && reinterpret_cast<uintptr_t>(C) % 16 == 0 && ldc % 4 == 0 &&
           (tail == 8 || tail == 4);
  // Column blocks of as equal a number of vectors as kNV allows (13 vectors: 4, 3, 3, 3).
  const int blocks = (nvec + kNV - 1) / kNV;
  for (int q = 0, j = 0; q < blocks; ++q) {
    const int nv = nvec / blocks + (q < nvec % blocks);
    const bool last = j + nv == nvec;
    const Store st = stream ? (last && tail == 4 ? kStreamHalf : kStream)
                            : (last && tail != 8 ? kMasked : kPlain);
    for (int i = 0; i < M; i += kMR) {
      const int mr = std::min(kMR, M - i);
      PickTile(mr, nv, st)(K, A + i * ars, ars, acs, B + 8 * j, ldb, C + i * ldc + 8 * j,
                               ldc, row_bias ? row_bias + i : nullptr, mask);
      pf->Step(static_cast<long>(K) * mr * nv);
    }
    j += nv;
  }
}

// dst (cols x rows, leading dimension ldd) = src (rows x cols, leading dimension lds)^T, for rows
// and cols multiples of 8.
void Transpose(int rows, int cols, const float* src, long lds, float* dst, long ldd) {
  for (int r = 0; r < rows; r += 8) {
    for (int c = 0; c < cols; c += 8) {
      const float* s = src + r * lds + c;
      __m256 r0 = _mm256_loadu_ps(s), r1 = _mm256_loadu_ps(s + lds);
      __m256 r2 = _mm256_loadu_ps(s + 2 * lds), r3 = _mm256_loadu_ps(s + 3 * lds);
      __m256 r4 = _mm256_loadu_ps(s + 4 * lds), r5 = _mm256_loadu_ps(s + 5 * lds);
      __m256 r6 = _mm256_loadu_ps(s + 6 * lds), r7 = _mm256_loadu_ps(s + 7 * lds);
      __m256 t0 = _mm256_unpacklo_ps(r0, r1), t1 = _mm256_unpackhi_ps(r0, r1);
      __m256 t2 = _mm256_unpacklo_ps(r2, r3), t3 = _mm256_unpackhi_ps(r2, r3);
      __m256 t4 = _mm256_unpacklo_ps(r4, r5), t5 = _mm256_unpackhi_ps(r4, r5);
      __m256 t6 = _mm256_unpacklo_ps(r6, r7), t7 = _mm256_unpackhi_ps(r6, r7);
      __m256 u0 = _mm256_shuffle_ps(t0, t2, 0x44), u1 = _mm256_shuffle_ps(t0, t2, 0xEE);
      __m256 u2 = _mm256_shuffle_ps(t1, t3, 0x44), u3 = _mm256_shuffle_ps(t1, t3, 0xEE);
      __m256 u4 = _mm256_shuffle_ps(t4, t6, 0x44), u5 = _mm256_shuffle_ps(t4, t6, 0xEE);
      __m256 u6 = _mm256_shuffle_ps(t5, t7, 0x44), u7 = _mm256_shuffle_ps(t5, t7, 0xEE);
      float* d = dst + c * ldd + r;
      _mm256_storeu_ps(d, _mm256_permute2f128_ps(u0, u4, 0x20));
      _mm256_storeu_ps(d + ldd, _mm256_permute2f128_ps(u1, u5, 0x20));
      _mm256_storeu_ps(d + 2 * ldd, _mm256_permute2f128_ps(u2, u6, 0x20));
      _mm256_storeu_ps(d + 3 * ldd, _mm256_permute2f128_ps(u3, u7, 0x20));
      _mm256_storeu_ps(d + 4 * ldd, _mm256_permute2f128_ps(u0, u4, 0x31));
      _mm256_storeu_ps(d + 5 * ldd, _mm256_permute2f128_ps(u1, u5, 0x31));
      _mm256_storeu_ps(d + 6 * ldd, _mm256_permute2f128_ps(u2, u6, 0x31));
      _mm256_storeu_ps(d + 7 * ldd, _mm256_permute2f128_ps(u3, u7, 0x31));
    }
  }
}

inline float HSum(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}

// exp(x) for float32 to about 2 ulp: x = n ln 2 + r with |r| <= ln 2 / 2, exp(r) by its Taylor
// series to r^7 (truncation below 1e-8 relative), times 2^n built in the exponent bits.
inline __m256 Exp(__m256 x) {
  // NaN stays NaN: MAXPS and MINPS return their second operand when either is NaN.
  x = _mm256_min_ps(_mm256_set1_ps(88.0f), _mm256_max_ps(_mm256_set1_ps(-87.0f), x));
  const __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504f)),
                                   _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  // ln 2 split in two so that n * ln2_hi is exact.
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 p = _mm256_set1_ps(1.0f / 5040.0f);
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.0f / 720.0f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.0f / 120.0f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.0f / 24.0f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.0f / 6.0f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(0.5f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.0f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.0f));
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n),
                                                       _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(p, _mm256_castsi256_ps(e));
}

// ------------------------------------------------------------------------------------- layers

// h (H x B, the pre-activations) -> xh (in place: (h - mean) / std per sample), a = relu(xh *
// scale + beta) and r (B: 1 / std).
void LayerNormRelu(int H, int B, float eps, float* xh, float* a, float* r, const float* scale,
                   const float* beta) {
  const __m256 inv_h = _mm256_set1_ps(1.0f / static_cast<float>(H));
  const __m256 veps = _mm256_set1_ps(eps), zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.f);
  for (int s = 0; s < B; s += 8) {
    __m256 s1 = zero, s2 = zero;
    for (int n = 0; n < H; ++n) {
      const __m256 h = _mm256_loadu_ps(xh + n * B + s);
      s1 = _mm256_add_ps(s1, h);
      s2 = _mm256_fmadd_ps(h, h, s2);
    }
    const __m256 mu = _mm256_mul_ps(s1, inv_h);
    const __m256 var = _mm256_max_ps(zero, _mm256_fnmadd_ps(mu, mu, _mm256_mul_ps(s2, inv_h)));
    const __m256 rs = _mm256_div_ps(one, _mm256_sqrt_ps(_mm256_add_ps(var, veps)));
    _mm256_storeu_ps(r + s, rs);
    for (int n = 0; n < H; ++n) {
      float* p = xh + n * B + s;
      const __m256 x = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(p), mu), rs);
      _mm256_storeu_ps(p, x);
      const __m256 o = _mm256_fmadd_ps(x, _mm256_broadcast_ss(scale + n),
                                       _mm256_broadcast_ss(beta + n));
      _mm256_storeu_ps(a + n * B + s, _mm256_max_ps(zero, o));  // NaN stays NaN
    }
  }
}

// out[i] = the sum of the 8 lanes of v[i], for 8 vectors at once.
inline __m256 HSum8(const float* v) {
  const __m256 a0 = _mm256_hadd_ps(_mm256_loadu_ps(v), _mm256_loadu_ps(v + 8));
  const __m256 a1 = _mm256_hadd_ps(_mm256_loadu_ps(v + 16), _mm256_loadu_ps(v + 24));
  const __m256 a2 = _mm256_hadd_ps(_mm256_loadu_ps(v + 32), _mm256_loadu_ps(v + 40));
  const __m256 a3 = _mm256_hadd_ps(_mm256_loadu_ps(v + 48), _mm256_loadu_ps(v + 56));
  const __m256 b0 = _mm256_hadd_ps(a0, a1), b1 = _mm256_hadd_ps(a2, a3);
  return _mm256_add_ps(_mm256_permute2f128_ps(b0, b1, 0x20), _mm256_permute2f128_ps(b0, b1, 0x31));
}

// out[n] = the lane sum of the 8-float row n of acc, n < H (acc has H rounded up to 8 rows).
void RowSums(int H, const float* acc, float* out) {
  for (int n = 0; n < H; n += 8) {
    const __m256 sums = HSum8(acc + 8 * n);
    if (n + 8 <= H) {
      _mm256_storeu_ps(out + n, sums);
    } else {
      _mm256_maskstore_ps(out + n, TailMask(H - n), sums);
    }
  }
}

// LayerNormReluBack on G 8-sample strips from s0: per-feature sums into acc (8 lanes a row,
// added to what is there unless first).
template <int G>
void LayerNormReluBackStrips(int H, int B, int s0, bool first, float* da, const float* a,
                             const float* xh, const float* r, const float* scale, float* dh,
                             float* acc_s, float* acc_b, float* acc_d) {
  const __m256 zero = _mm256_setzero_ps();
  const __m256 inv_h = _mm256_set1_ps(1.0f / static_cast<float>(H));
  __m256 m1[G], m2[G];
#pragma GCC unroll 8
  for (int v = 0; v < G; ++v) m1[v] = m2[v] = zero;
  for (int n = 0; n < H; ++n) {
    const __m256 sc = _mm256_broadcast_ss(scale + n);
    __m256 ts = zero, tb = zero;
#pragma GCC unroll 8
    for (int v = 0; v < G; ++v) {
      const long o = n * B + s0 + 8 * v;
      const __m256 pos = _mm256_cmp_ps(_mm256_loadu_ps(a + o), zero, _CMP_GT_OQ);
      const __m256 g = _mm256_and_ps(_mm256_loadu_ps(da + o), pos);
      const __m256 x = _mm256_loadu_ps(xh + o);
      ts = _mm256_fmadd_ps(g, x, ts);
      tb = _mm256_add_ps(tb, g);
      const __m256 gs = _mm256_mul_ps(g, sc);
      _mm256_storeu_ps(da + o, gs);
      m1[v] = _mm256_add_ps(m1[v], gs);
      m2[v] = _mm256_fmadd_ps(gs, x, m2[v]);
    }
    if (!first) {
      ts = _mm256_add_ps(ts, _mm256_loadu_ps(acc_s + 8 * n));
      tb = _mm256_add_ps(tb, _mm256_loadu_ps(acc_b + 8 * n));
    }
    _mm256_storeu_ps(acc_s + 8 * n, ts);
    _mm256_storeu_ps(acc_b + 8 * n, tb);
  }
  __m256 rs[G];
#pragma GCC unroll 8
  for (int v = 0; v < G; ++v) {
    m1[v] = _mm256_mul_ps(m1[v], inv_h);
    m2[v] = _mm256_mul_ps(m2[v], inv_h);
    rs[v] = _mm256_loadu_ps(r + s0 + 8 * v);
  }
  for (int n = 0; n < H; ++n) {
    __m256 td = zero;
#pragma GCC unroll 8
    for (int v = 0; v < G; ++v) {
      const long o = n * B + s0 + 8 * v;
      const __m256 x = _mm256_loadu_ps(xh + o);
      const __m256 t = _mm256_fnmadd_ps(x, m2[v], _mm256_sub_ps(_mm256_loadu_ps(da + o), m1[v]));
      const __m256 d = _mm256_mul_ps(rs[v], t);
      _mm256_storeu_ps(dh + o, d);
      td = _mm256_add_ps(td, d);
    }
    if (!first) td = _mm256_add_ps(td, _mm256_loadu_ps(acc_d + 8 * n));
    _mm256_storeu_ps(acc_d + 8 * n, td);
  }
}

// Backward of LayerNormRelu: da (H x B, the gradient of a; overwritten) -> dh (H x B), and the
// gradients of scale, beta and the layer's bias (the row sums of dh). acc: 3 x H8 x 8 scratch,
// H8 = H rounded up to 8.
void LayerNormReluBack(int H, int B, float* da, const float* a, const float* xh, const float* r,
                       const float* scale, float* dh, float* g_scale, float* g_beta,
                       float* g_bias, float* acc) {
  const int H8 = Round8(H);
  float* acc_s = acc;
  float* acc_b = acc + 8 * H8;
  float* acc_d = acc + 16 * H8;
  for (int s0 = 0; s0 < B; s0 += 32) {
    const bool first = s0 == 0;
    switch (std::min(4, (B - s0) / 8)) {
      case 1: LayerNormReluBackStrips<1>(H, B, s0, first, da, a, xh, r, scale, dh, acc_s, acc_b,
                                         acc_d); break;
      case 2: LayerNormReluBackStrips<2>(H, B, s0, first, da, a, xh, r, scale, dh, acc_s, acc_b,
                                         acc_d); break;
      case 3: LayerNormReluBackStrips<3>(H, B, s0, first, da, a, xh, r, scale, dh, acc_s, acc_b,
                                         acc_d); break;
      default: LayerNormReluBackStrips<4>(H, B, s0, first, da, a, xh, r, scale, dh, acc_s, acc_b,
                                          acc_d);
    }
  }
  RowSums(H, acc_s, g_scale);
  RowSums(H, acc_b, g_beta);
  RowSums(H, acc_d, g_bias);
}

// ------------------------------------------------------------------------------------- models

struct Net {
  int L = 0, B = 0, D = 0, A = 0;
  int H[kMaxLayers + 1] = {};  // H[l]: width of hidden layer l; H[L] = 2A (the head)
  int K(int l) const { return l == 0 ? D : H[l - 1]; }
};

// One model's inputs and outputs.
struct Model {
  const float *x, *y, *w;
  const float *W[kMaxLayers + 1], *b[kMaxLayers + 1], *scale[kMaxLayers], *beta[kMaxLayers];
  float* loss;
  float *gW[kMaxLayers + 1], *gb[kMaxLayers + 1], *gscale[kMaxLayers], *gbeta[kMaxLayers];
  // Write the weight gradients with non-temporal stores: they go to the results and are not read
  // again here. Off for the step call, which reads them right after, from the cache.
  bool stream_grads = true;
};

struct Scratch {
  std::vector<float> buf;
  float *xT, *yT, *o, *dout, *doutT, *da, *dh, *dhT, *acc;
  float *xh[kMaxLayers], *act[kMaxLayers], *r[kMaxLayers];

  void Fit(const Net& net) {
    const int B = net.B, L = net.L;
    int hmax = 8;
    for (int l = 0; l < L; ++l) hmax = std::max(hmax, Round8(net.H[l]));
    const int P = Round8(net.H[L]);
    size_t need = static_cast<size_t>(net.D) * B + static_cast<size_t>(net.A) * B +
                  2 * static_cast<size_t>(P) * B + static_cast<size_t>(B) * P +
                  3 * static_cast<size_t>(hmax) * B + 24 * static_cast<size_t>(hmax);
    for (int l = 0; l < L; ++l) need += 2 * static_cast<size_t>(net.H[l]) * B + B;
    need += 16 * (12 + 3 * L);  // room to align every array to 64 bytes
    if (buf.size() < need) buf.assign(need, 0.0f);
    float* p = buf.data();
    auto take = [&p](size_t n) {
      float* q = p;
      p += (n + 15) & ~static_cast<size_t>(15);
      return q;
    };
    xT = take(static_cast<size_t>(net.D) * B);
    yT = take(static_cast<size_t>(net.A) * B);
    o = take(static_cast<size_t>(P) * B);
    dout = take(static_cast<size_t>(P) * B);
    doutT = take(static_cast<size_t>(B) * P);
    da = take(static_cast<size_t>(hmax) * B);
    dh = take(static_cast<size_t>(hmax) * B);
    dhT = take(static_cast<size_t>(hmax) * B);
    acc = take(24 * static_cast<size_t>(hmax));
    for (int l = 0; l < L; ++l) {
      xh[l] = take(static_cast<size_t>(net.H[l]) * B);
      act[l] = take(static_cast<size_t>(net.H[l]) * B);
      r[l] = take(B);
    }
    // Rows beyond a layer's width in dh and dout stay zero: they pad the transposes to 8.
    std::fill(dh, dh + static_cast<size_t>(hmax) * B, 0.0f);
    std::fill(dout, dout + static_cast<size_t>(P) * B, 0.0f);
  }
};

void RunModel(const Net& net, const Model& m, float lo, float hi, float eps, Scratch& s,
              Prefetcher* pf) {
  const int L = net.L, B = net.B, D = net.D, A = net.A;
  for (int b = 0; b < B; ++b) {
    for (int d = 0; d < D; ++d) s.xT[d * B + b] = m.x[b * D + d];
    for (int j = 0; j < A; ++j) s.yT[j * B + b] = m.y[b * A + j];
  }
  // Forward.
  const float* in = s.xT;
  for (int l = 0; l < L; ++l) {
    const int H = net.H[l];
    MatMul(H, B, net.K(l), m.W[l], 1, H, in, B, s.xh[l], B, m.b[l], pf);
    LayerNormRelu(H, B, eps, s.xh[l], s.act[l], s.r[l], m.scale[l], m.beta[l]);
    in = s.act[l];
  }
  const int O = 2 * A, P = Round8(O);
  MatMul(O, B, net.H[L - 1], m.W[L], 1, O, in, B, s.o, B, m.b[L], pf);
  // Gaussian NLL of the actions and its gradient with respect to the head's outputs.
  const __m256 half_span = _mm256_set1_ps(0.5f * (hi - lo)), vlo = _mm256_set1_ps(lo);
  const __m256 half = _mm256_set1_ps(0.5f), one = _mm256_set1_ps(1.0f), two = _mm256_set1_ps(2.f);
  const __m256 half_log_2pi = _mm256_set1_ps(0.5f * std::log(2.0f * static_cast<float>(M_PI)));
  const __m256 sign = _mm256_set1_ps(-0.0f);
  __m256 loss_acc = _mm256_setzero_ps();
  for (int b = 0; b < B; b += 8) {
    const __m256 wb = _mm256_mul_ps(_mm256_loadu_ps(m.w + b),
                                    _mm256_set1_ps(1.0f / static_cast<float>(B)));
    __m256 nll = _mm256_setzero_ps();
    for (int j = 0; j < A; ++j) {
      const __m256 mean = _mm256_loadu_ps(s.o + j * B + b);
      // tanh(u) = 1 - 2 / (exp(2u) + 1): accurate to float rounding in absolute terms, which is
      // what the log-std (an affine function of it) needs.
      const __m256 e2 = Exp(_mm256_mul_ps(two, _mm256_loadu_ps(s.o + (A + j) * B + b)));
      const __m256 t = _mm256_sub_ps(one, _mm256_div_ps(two, _mm256_add_ps(e2, one)));
      const __m256 log_std = _mm256_fmadd_ps(half_span, _mm256_add_ps(t, one), vlo);
      const __m256 inv_std = Exp(_mm256_xor_ps(log_std, sign));
      const __m256 z = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(s.yT + j * B + b), mean),
                                     inv_std);
      const __m256 zz = _mm256_mul_ps(z, z);
      nll = _mm256_add_ps(nll, _mm256_fmadd_ps(half, zz, _mm256_add_ps(log_std, half_log_2pi)));
      _mm256_storeu_ps(s.dout + j * B + b,
                       _mm256_xor_ps(_mm256_mul_ps(wb, _mm256_mul_ps(z, inv_std)), sign));
      const __m256 dlog_std = _mm256_mul_ps(wb, _mm256_sub_ps(one, zz));
      const __m256 dt = _mm256_mul_ps(half_span, _mm256_fnmadd_ps(t, t, one));
      _mm256_storeu_ps(s.dout + (A + j) * B + b, _mm256_mul_ps(dlog_std, dt));
    }
    loss_acc = _mm256_fmadd_ps(wb, nll, loss_acc);
  }
  const float loss = HSum(loss_acc);
  *m.loss = loss;
  // Backward: the head.
  Transpose(P, B, s.dout, B, s.doutT, P);
  for (int j = 0; j < O; ++j) {
    __m256 acc = _mm256_setzero_ps();
    for (int b = 0; b < B; b += 8) acc = _mm256_add_ps(acc, _mm256_loadu_ps(s.dout + j * B + b));
    m.gb[L][j] = HSum(acc);
  }
  MatMul(net.H[L - 1], O, B, s.act[L - 1], B, 1, s.doutT, P, m.gW[L], O, nullptr, pf,
         m.stream_grads);
  MatMul(net.H[L - 1], B, O, m.W[L], O, 1, s.dout, B, s.da, B, nullptr, pf);
  // Backward: the hidden blocks.
  for (int l = L - 1; l >= 0; --l) {
    const int H = net.H[l], K = net.K(l), Hp = Round8(H);
    LayerNormReluBack(H, B, s.da, s.act[l], s.xh[l], s.r[l], m.scale[l], s.dh, m.gscale[l],
                      m.gbeta[l], m.gb[l], s.acc);
    Transpose(Hp, B, s.dh, B, s.dhT, Hp);
    const float* x = l == 0 ? s.xT : s.act[l - 1];
    MatMul(K, H, B, x, B, 1, s.dhT, Hp, m.gW[l], H, nullptr, pf, m.stream_grads);
    if (l > 0) MatMul(K, B, H, m.W[l], H, 1, s.dh, B, s.da, B, nullptr, pf);
  }
}

// ------------------------------------------------------------------------------ the optimizer
//
// The step call applies the optimizer to each model right after its gradients, while they are in
// the core's caches: per leaf (parameter tensor) of size d, with Adam's m and v of the previous
// step (atmom.optim.tmomentum and optax.scale_by_adam give the same equations):
//   t-Adam / At-Adam: D = sum (g - m)^2 / (v + eps), saturated at the largest float;
//     At-Adam: z = log(D + eps), z_var <- lam z_var + lam (1 - lam)(z - z_mean)^2,
//     z_mean <- lam z_mean + (1 - lam) z, b = max(eps, z_var - psi_1(d/2)), k = (1 + sqrt(1 + 4b))/b;
//     w = (k d + d) / (k d + D) (1 where k d is infinite); m <- W/(W+w) m + w/(W+w) g;
//     W <- b1 (W + w) ("iros2021") or (2 b1 - 1)/b1 W + w ("tnnls2020"), floored at the smallest
//     normal float;
//   Adam: m <- (1 - b1) g + b1 m;
//   all: v <- (1 - b2) g^2 + b2 v (saturated for the t family, as atmom's optimizers do);
//     theta <- theta - lr (m / bc1) / (sqrt(v / bc2) + eps), bc = 1 - b^t from the caller.

enum OptMode { kAdam = 0, kTAdam = 1, kAtAdam = 2 };

struct Opt {
  int mode = kAdam;
  int rule = 0;  // 0: W <- b1 (W + w); 1: W <- (2 b1 - 1) / b1 W + w
  // one_minus_b1/b2 are 1 - b computed in double and rounded, as optax's Python floats give them.
  float b1 = 0, b2 = 0, one_minus_b1 = 0, one_minus_b2 = 0, eps = 0, lr = 0, k_dof = 0, decay = 0;
  const float* trigamma = nullptr;  // psi_1(d/2) per leaf, in the call's leaf order
};

constexpr float kFloatMax = 3.40282347e38f;
constexpr float kFloatTiny = 1.17549435e-38f;

// NaN-propagating scalar max / min (jnp.maximum / jnp.minimum).
inline float MaxNaN(float a, float b) { return std::isnan(a) || a > b ? a : b; }
inline float MinNaN(float a, float b) { return std::isnan(a) || a < b ? a : b; }

float Mahalanobis(int64_t n, const float* g, const float* m, const float* v, float eps) {
  const __m256 ve = _mm256_set1_ps(eps);
  __m256 a0 = _mm256_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
  int64_t i = 0;
  auto term = [&](int64_t j) {
    const __m256 d = _mm256_sub_ps(_mm256_loadu_ps(g + j), _mm256_loadu_ps(m + j));
    return _mm256_div_ps(_mm256_mul_ps(d, d), _mm256_add_ps(_mm256_loadu_ps(v + j), ve));
  };
  for (; i + 32 <= n; i += 32) {
    a0 = _mm256_add_ps(a0, term(i));
    a1 = _mm256_add_ps(a1, term(i + 8));
    a2 = _mm256_add_ps(a2, term(i + 16));
    a3 = _mm256_add_ps(a3, term(i + 24));
  }
  for (; i + 8 <= n; i += 8) a0 = _mm256_add_ps(a0, term(i));
  float sum = HSum(_mm256_add_ps(_mm256_add_ps(a0, a1), _mm256_add_ps(a2, a3)));
  for (; i < n; ++i) {
    const float d = g[i] - m[i];
    sum += d * d / (v[i] + eps);
  }
  return MinNaN(sum, kFloatMax);
}

// One leaf: p, m, v are read from *_in and written to *_out (the same buffers when XLA aliases
// them). beta / omb are the first moment's mixing coefficients; saturate caps v.
void UpdateLeaf(int64_t n, const float* g, const float* p_in, const float* m_in,
                const float* v_in, float* p_out, float* m_out, float* v_out, float beta,
                float omb, const Opt& o, float inv_bc1, float inv_bc2, bool saturate) {
  const __m256 vb = _mm256_set1_ps(beta), vomb = _mm256_set1_ps(omb);
  const __m256 vb2 = _mm256_set1_ps(o.b2), vomb2 = _mm256_set1_ps(o.one_minus_b2);
  const __m256 vi1 = _mm256_set1_ps(inv_bc1), vi2 = _mm256_set1_ps(inv_bc2);
  const __m256 ve = _mm256_set1_ps(o.eps), vlr = _mm256_set1_ps(-o.lr);
  const __m256 vmax = _mm256_set1_ps(kFloatMax);
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) {
    const __m256 gi = _mm256_loadu_ps(g + i);
    const __m256 mi = _mm256_fmadd_ps(vb, _mm256_loadu_ps(m_in + i), _mm256_mul_ps(vomb, gi));
    __m256 vi = _mm256_fmadd_ps(vb2, _mm256_loadu_ps(v_in + i),
                                _mm256_mul_ps(vomb2, _mm256_mul_ps(gi, gi)));
    if (saturate) vi = _mm256_min_ps(vmax, vi);  // MINPS returns its second operand on NaN
    const __m256 dir = _mm256_div_ps(_mm256_mul_ps(mi, vi1),
                                     _mm256_add_ps(_mm256_sqrt_ps(_mm256_mul_ps(vi, vi2)), ve));
    _mm256_storeu_ps(m_out + i, mi);
    _mm256_storeu_ps(v_out + i, vi);
    _mm256_storeu_ps(p_out + i, _mm256_fmadd_ps(vlr, dir, _mm256_loadu_ps(p_in + i)));
  }
  for (; i < n; ++i) {
    const float gi = g[i];
    const float mi = beta * m_in[i] + omb * gi;
    float vi = o.b2 * v_in[i] + o.one_minus_b2 * (gi * gi);
    if (saturate) vi = MinNaN(vi, kFloatMax);
    m_out[i] = mi;
    v_out[i] = vi;
    p_out[i] = p_in[i] + -o.lr * ((mi * inv_bc1) / (std::sqrt(vi * inv_bc2) + o.eps));
  }
}

// Per-leaf t-momentum statistics of one model (nullptr for those its optimizer does not keep).
struct Stats {
  const float *W_in = nullptr, *zm_in = nullptr, *zv_in = nullptr;
  float *W_out = nullptr, *zm_out = nullptr, *zv_out = nullptr, *k_out = nullptr;
};

// The mixing coefficients of leaf j (and its new statistics) from its D, as
// atmom.optim.tmomentum's aeschliman_step, student_t_weight and momentum_coefficients give them.
void Coefficients(int j, int64_t size, float D, const Opt& o, const Stats& st, float* beta,
                  float* omb) {
  float k = o.k_dof;
  if (o.mode == kAtAdam) {
    const float z = std::log(D + o.eps);
    const float dz = z - st.zm_in[j];
    const float zv = o.decay * st.zv_in[j] + o.decay * (1.0f - o.decay) * (dz * dz);
    const float zm = o.decay * st.zm_in[j] + (1.0f - o.decay) * z;
    const float b = MaxNaN(zv - o.trigamma[j], o.eps);
    k = (1.0f + std::sqrt(1.0f + 4.0f * b)) / b;
    st.zm_out[j] = zm;
    st.zv_out[j] = zv;
    st.k_out[j] = k;
  }
  const float d = static_cast<float>(size), nu = k * d, W = st.W_in[j];
  if (std::isinf(k)) {
    *beta = o.b1, *omb = o.one_minus_b1;
    st.W_out[j] = W;
    return;
  }
  const float w = std::isinf(nu) ? 1.0f : (nu + d) / (nu + D);
  const float total = W + w;
  *beta = W / total;
  *omb = w / total;
  const float grown = o.rule == 0 ? o.b1 * total : (2.0f * o.b1 - 1.0f) / o.b1 * W + w;
  st.W_out[j] = MaxNaN(grown, kFloatTiny);
}

// ------------------------------------------------------------------------------------- the call

ffi::Error Fail(const std::string& what) {
  return ffi::Error(ffi::ErrorCode::kInvalidArgument, "atmom cpu grad kernel: " + what);
}

struct Buf {
  float* data = nullptr;
  int64_t per_model = 0;  // elements per model
};

// Argument and result positions. The gradient call: args x, y, w, params; results loss, grads.
// The step call: args x, y, w, bc (1 - b1^t, 1 - b2^t), params, m, v, then W (t family) and
// z_mean, z_var (At-Adam); results loss, params, m, v, then W and z_mean, z_var, k.
struct Slots {
  bool step = false;
  int leaves = 0;
  size_t params_in = 3, m_in = 0, v_in = 0, stats_in = 0;
  size_t params_out = 1, m_out = 0, v_out = 0, stats_out = 0;
  int n_stats_in = 0, n_stats_out = 0;
};

struct Job {
  Net net;
  Slots slots;
  Opt opt;
  float lo = 0, hi = 0, eps = 0;
  int64_t n_models = 0;
  std::vector<Buf> in, out;
  std::atomic<int64_t> next{0}, done{0};
  std::mutex mu;
  std::condition_variable cv;

  const float* In(size_t i, int64_t k) const { return in[i].data + k * in[i].per_model; }
  float* Out(size_t i, int64_t k) const { return out[i].data + k * out[i].per_model; }

  // Where model k's gradients go: the results (gradient call) or the thread's buffer g (step).
  void Point(int64_t k, Model& m, float* g) const {
    m.x = In(0, k);
    m.y = In(1, k);
    m.w = In(2, k);
    m.loss = Out(0, k);
    m.stream_grads = !slots.step;
    auto grad = [&](int leaf) {
      if (!slots.step) return Out(slots.params_out + leaf, k);
      float* q = g;
      g += Pad16(in[slots.params_in + leaf].per_model);
      return q;
    };
    for (int l = 0; l <= net.L; ++l) {
      const int leaf = 4 * l;  // the layer's kernel; then bias, LayerNorm scale and bias
      m.W[l] = In(slots.params_in + leaf, k);
      m.b[l] = In(slots.params_in + leaf + 1, k);
      m.gW[l] = grad(leaf);
      m.gb[l] = grad(leaf + 1);
      if (l < net.L) {
        m.scale[l] = In(slots.params_in + leaf + 2, k);
        m.beta[l] = In(slots.params_in + leaf + 3, k);
        m.gscale[l] = grad(leaf + 2);
        m.gbeta[l] = grad(leaf + 3);
      }
    }
  }

  // Floats of the step call's gradient buffer (each leaf 64-byte aligned).
  int64_t GradFloats() const {
    int64_t n = 0;
    for (int i = 0; i < slots.leaves; ++i) n += Pad16(in[slots.params_in + i].per_model);
    return n + 16;
  }

  // The optimizer on model k, whose gradients Point put at g.
  void Update(int64_t k, const float* g) const {
    const float* bc = In(3, k);
    const float inv_bc1 = 1.0f / bc[0], inv_bc2 = 1.0f / bc[1];
    Stats st;
    if (opt.mode != kAdam) {
      st.W_in = In(slots.stats_in, k);
      st.W_out = Out(slots.stats_out, k);
    }
    if (opt.mode == kAtAdam) {
      st.zm_in = In(slots.stats_in + 1, k);
      st.zv_in = In(slots.stats_in + 2, k);
      st.zm_out = Out(slots.stats_out + 1, k);
      st.zv_out = Out(slots.stats_out + 2, k);
      st.k_out = Out(slots.stats_out + 3, k);
    }
    for (int j = 0; j < slots.leaves; ++j) {
      const int64_t n = in[slots.params_in + j].per_model;
      const float* m_in = In(slots.m_in + j, k);
      const float* v_in = In(slots.v_in + j, k);
      float beta = opt.b1, omb = opt.one_minus_b1;
      if (opt.mode != kAdam)
        Coefficients(j, n, Mahalanobis(n, g, m_in, v_in, opt.eps), opt, st, &beta, &omb);
      UpdateLeaf(n, g, In(slots.params_in + j, k), m_in, v_in, Out(slots.params_out + j, k),
                 Out(slots.m_out + j, k), Out(slots.v_out + j, k), beta, omb, opt, inv_bc1,
                 inv_bc2, opt.mode != kAdam);
      g += Pad16(n);
    }
  }

  // Queue model k's inputs and parameters (and in the step call its moments and statistics) for
  // prefetching. Its gradients need no lines fetched: the gradient call writes the weight
  // gradients with non-temporal stores, the step call into this thread's cached buffer.
  void Queue(int64_t k, Prefetcher& pf) const {
    for (size_t i = 0; i < in.size(); ++i) pf.Add(In(i, k), 4 * in[i].per_model);
  }

  void Work() {
    if (next.load() >= n_models) return;
    thread_local Scratch scratch;
    thread_local std::vector<float> grads;
    scratch.Fit(net);
    float* g = nullptr;
    if (slots.step) {
      if (grads.size() < static_cast<size_t>(GradFloats())) grads.assign(GradFloats(), 0.0f);
      g = grads.data() + ((16 - reinterpret_cast<uintptr_t>(grads.data()) / 4 % 16) % 16);
    }
    Model m;
    Prefetcher pf;
    int64_t finished = 0;
    // Each model is claimed one model ahead, so its data can be fetched during the one before.
    for (int64_t k = next.fetch_add(1); k < n_models; ++finished) {
      const int64_t after = next.fetch_add(1);
      pf.Clear();
      if (after < n_models) Queue(after, pf);
      Point(k, m, g);
      RunModel(net, m, lo, hi, eps, scratch, &pf);
      if (slots.step) Update(k, g);
      k = after;
    }
    _mm_sfence();  // the non-temporal stores are visible before the models count as done
    if (finished && done.fetch_add(finished) + finished == n_models) {
      std::lock_guard<std::mutex> lock(mu);
      cv.notify_all();
    }
  }
};

// Checks the buffers against the network and the slots, then runs every model.
ffi::Error Run(ffi::ThreadPool pool, Slots slots, const Opt& opt, float lo, float hi, float eps,
               ffi::RemainingArgs args, ffi::RemainingRets rets) {
  const size_t n_args = args.size();
  const int L = (slots.leaves - 2) / 4;
  if (L > kMaxLayers) return Fail("too many hidden layers");

  auto x_or = args.get<ffi::AnyBuffer>(0);
  if (!x_or.has_value()) return x_or.error();
  const auto xd = x_or->dimensions();
  if (xd.size() < 2) return Fail("x must be (..., B, D)");
  const int lead = static_cast<int>(xd.size()) - 2;
  int64_t n_models = 1;
  for (int i = 0; i < lead; ++i) n_models *= xd[i];
  Net net;
  net.L = L;
  net.B = static_cast<int>(xd[lead]);
  net.D = static_cast<int>(xd[lead + 1]);
  if (net.B % 8) return Fail("the batch must be a multiple of 8");

  std::vector<Buf> in(n_args), out(rets.size());
  for (size_t i = 0; i < n_args; ++i) {
    auto a = args.get<ffi::AnyBuffer>(i);
    if (!a.has_value()) return a.error();
    if (a->element_type() != ffi::DataType::F32) return Fail("arguments must be float32");
    const auto d = a->dimensions();
    int64_t lead_n = 1;
    for (int k = 0; k < lead && k < static_cast<int>(d.size()); ++k) lead_n *= d[k];
    if (static_cast<int>(d.size()) < lead || lead_n != n_models)
      return Fail("arguments must share the leading model axes");
    in[i].data = static_cast<float*>(a->untyped_data());
    in[i].per_model = n_models ? static_cast<int64_t>(a->element_count()) / n_models : 0;
  }
  for (size_t i = 0; i < rets.size(); ++i) {
    auto r = rets.get<ffi::AnyBuffer>(i);
    if (!r.has_value()) return r.error();
    if ((*r)->element_type() != ffi::DataType::F32) return Fail("results must be float32");
    out[i].data = static_cast<float*>((*r)->untyped_data());
    out[i].per_model = n_models ? static_cast<int64_t>((*r)->element_count()) / n_models : 0;
  }
  // Shapes: widths from the LayerNorm scales, the actions from y, everything checked by size.
  const int64_t B = net.B;
  if (in[1].per_model % B || in[2].per_model != B) return Fail("y or w has the wrong shape");
  net.A = static_cast<int>(in[1].per_model / B);
  const size_t P = slots.params_in;
  for (int l = 0; l < L; ++l) net.H[l] = static_cast<int>(in[P + 4 * l + 2].per_model);
  net.H[L] = 2 * net.A;
  for (int l = 0; l <= L; ++l) {
    const int64_t width = net.H[l], fan_in = l == 0 ? net.D : net.H[l - 1];
    const size_t base = P + 4 * l;
    const bool ok = in[base].per_model == fan_in * width && in[base + 1].per_model == width &&
                    (l == L || (in[base + 2].per_model == width &&
                                in[base + 3].per_model == width));
    if (!ok || width < 1) return Fail("layer " + std::to_string(l) + " has the wrong shape");
  }
  if (out[0].per_model != 1) return Fail("the loss must have one element per model");
  for (int j = 0; j < slots.leaves; ++j) {
    const int64_t n = in[P + j].per_model;
    bool ok = out[slots.params_out + j].per_model == n;
    if (slots.step)
      ok = ok && in[slots.m_in + j].per_model == n && in[slots.v_in + j].per_model == n &&
           out[slots.m_out + j].per_model == n && out[slots.v_out + j].per_model == n;
    if (!ok) return Fail("leaf " + std::to_string(j) + " has a result of the wrong shape");
  }
  if (slots.step) {
    if (in[3].per_model != 2) return Fail("bc must hold 2 numbers per model");
    for (int i = 0; i < slots.n_stats_in; ++i)
      if (in[slots.stats_in + i].per_model != slots.leaves) return Fail("a statistic per leaf");
    for (int i = 0; i < slots.n_stats_out; ++i)
      if (out[slots.stats_out + i].per_model != slots.leaves) return Fail("a statistic per leaf");
  }
  if (n_models == 0) return ffi::Error::Success();

  // Workers take models one at a time from a shared counter; the calling thread works too and
  // then waits only for models already taken, so a worker that starts late finds none left and
  // returns (the job is shared, so it outlives this call for such a worker).
  auto job = std::make_shared<Job>();
  job->net = net;
  job->slots = slots;
  job->opt = opt;
  job->lo = lo;
  job->hi = hi;
  job->eps = eps;
  job->n_models = n_models;
  job->in = std::move(in);
  job->out = std::move(out);
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), n_models) - 1;
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([job]() { job->Work(); });
  job->Work();
  std::unique_lock<std::mutex> lock(job->mu);
  job->cv.wait(lock, [&] { return job->done.load() == n_models; });
  return ffi::Error::Success();
}

ffi::Error GradImpl(ffi::ThreadPool pool, float lo, float hi, float eps, ffi::RemainingArgs args,
                    ffi::RemainingRets rets) {
  const size_t n_args = args.size();
  if (n_args < 3 + 6 || (n_args - 5) % 4 != 0) return Fail("wrong number of arguments");
  if (rets.size() != n_args - 2) return Fail("wrong number of results");
  Slots slots;
  slots.leaves = static_cast<int>(n_args - 3);
  return Run(pool, slots, Opt(), lo, hi, eps, args, rets);
}

ffi::Error StepImpl(ffi::ThreadPool pool, float lo, float hi, float ln_eps, int32_t mode,
                    int32_t rule, float b1, float b2, float one_minus_b1, float one_minus_b2,
                    float eps, float lr, float k_dof, float decay,
                    ffi::Span<const float> trigamma, ffi::RemainingArgs args,
                    ffi::RemainingRets rets) {
  if (mode < kAdam || mode > kAtAdam) return Fail("unknown optimizer mode");
  if (rule < 0 || rule > 1) return Fail("unknown weight rule");
  const int n_stats_in = mode == kAdam ? 0 : mode == kTAdam ? 1 : 3;
  const int n_stats_out = mode == kAdam ? 0 : mode == kTAdam ? 1 : 4;
  const size_t n_args = args.size();
  if (n_args < 4 + static_cast<size_t>(n_stats_in) + 3 * 6 ||
      (n_args - 4 - n_stats_in) % 3 != 0)
    return Fail("wrong number of arguments");
  Slots slots;
  slots.step = true;
  slots.leaves = static_cast<int>((n_args - 4 - n_stats_in) / 3);
  if ((slots.leaves - 2) % 4 != 0) return Fail("wrong number of arguments");
  if (rets.size() != 1 + 3 * static_cast<size_t>(slots.leaves) + n_stats_out)
    return Fail("wrong number of results");
  if (mode != kAdam && trigamma.size() != static_cast<size_t>(slots.leaves))
    return Fail("trigamma must hold one number per leaf");
  const size_t n = slots.leaves;
  slots.params_in = 4, slots.m_in = 4 + n, slots.v_in = 4 + 2 * n, slots.stats_in = 4 + 3 * n;
  slots.params_out = 1, slots.m_out = 1 + n, slots.v_out = 1 + 2 * n, slots.stats_out = 1 + 3 * n;
  slots.n_stats_in = n_stats_in, slots.n_stats_out = n_stats_out;
  Opt opt;
  opt.mode = mode, opt.rule = rule, opt.b1 = b1, opt.b2 = b2, opt.one_minus_b1 = one_minus_b1;
  opt.one_minus_b2 = one_minus_b2, opt.eps = eps, opt.lr = lr, opt.k_dof = k_dof;
  opt.decay = decay, opt.trigamma = trigamma.begin();
  return Run(pool, slots, opt, lo, hi, ln_eps, args, rets);
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(AtmomBcGrad, GradImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Attr<float>("log_std_min")
                                  .Attr<float>("log_std_max")
                                  .Attr<float>("eps")
                                  .RemainingArgs()
                                  .RemainingRets());

XLA_FFI_DEFINE_HANDLER_SYMBOL(AtmomBcStep, StepImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Attr<float>("log_std_min")
                                  .Attr<float>("log_std_max")
                                  .Attr<float>("ln_eps")
                                  .Attr<int32_t>("mode")
                                  .Attr<int32_t>("rule")
                                  .Attr<float>("b1")
                                  .Attr<float>("b2")
                                  .Attr<float>("one_minus_b1")
                                  .Attr<float>("one_minus_b2")
                                  .Attr<float>("eps")
                                  .Attr<float>("lr")
                                  .Attr<float>("k_dof")
                                  .Attr<float>("decay")
                                  .Attr<ffi::Span<const float>>("trigamma")
                                  .RemainingArgs()
                                  .RemainingRets());
