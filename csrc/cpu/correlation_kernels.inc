// Correlation kernels (forward, fused dual-head forward, both gradients), written once and
// compiled once per instruction set, the way multi-target SIMD libraries do it: correlation.cpp
// includes this file three times, inside namespace flowdepth_ops::<anonymous>::{generic, avx2,
// avx512}, each time under that instruction set's `#pragma GCC target` and with
// FLOWDEPTH_OPS_VECTOR_BYTES set to its vector width (16, 32, 64); the caller picks a variant at
// run time. The headers below are already included by correlation.cpp before those namespaces
// (their include guards make these repeats no-ops); they are here so that the file also
// compiles on its own (editors, linters, the syntax test in tests/test_cpp_sources.py), at the
// portable width. So no #include here may name a header correlation.cpp does not include first.
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#endif

#include "common.h"
#include "correlation_geometry.h"

#ifndef FLOWDEPTH_OPS_VECTOR_BYTES
// Compiled on its own: the portable width, and the names the including namespace would see.
#define FLOWDEPTH_OPS_VECTOR_BYTES 16
using namespace flowdepth_ops;
#endif
constexpr int kVectorBytes = FLOWDEPTH_OPS_VECTOR_BYTES;
#undef FLOWDEPTH_OPS_VECTOR_BYTES

// kVectorBytes / sizeof(T) lanes of T (GCC/Clang vector extension). Loads and stores go through
// memcpy, so pointers need no alignment; the compiler emits plain unaligned vector moves.
template <typename T>
struct Simd {
  typedef T vec __attribute__((vector_size(kVectorBytes)));
  static constexpr int64_t lanes = kVectorBytes / sizeof(T);
};
template <typename T>
using Vec = typename Simd<T>::vec;

template <typename T>
inline Vec<T> load_lanes(const T* p) {
  Vec<T> v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

template <typename T>
inline void store_lanes(T* p, const Vec<T>& v) {
  std::memcpy(p, &v, sizeof(v));
}

// Writes the first n lanes of v to dst, converting to scalar_t (called as write_lanes<acc_t>).
template <typename acc_t, typename scalar_t>
inline void write_lanes(scalar_t* dst, const Vec<acc_t>& v, int64_t n) {
  if constexpr (std::is_same_v<scalar_t, acc_t>) {
    if (n == Simd<acc_t>::lanes) {
      store_lanes(dst, v);
      return;
    }
  }
  acc_t lanes[Simd<acc_t>::lanes];
  store_lanes(lanes, v);
  for (int64_t k = 0; k < n; ++k) dst[k] = scalar_t(lanes[k]);
}

// write_lanes for a cost volume, which a kernel writes once and never reads back: a whole
// vector of float32/float64 at a vector-aligned dst goes past the caches (a non-temporal store),
// so each output line is not first read into the cache to be overwritten; measured faster at
// every PWC-Net level, warm or cold, and for a consumer that reads the volume next
// (benchmarks/README.md). A kernel that streams calls end_streaming() before its task returns.
template <typename acc_t, typename scalar_t>
inline void write_cost_lanes(scalar_t* dst, const Vec<acc_t>& v, int64_t n) {
#if defined(__x86_64__) && defined(__GNUC__)
  constexpr bool vector_float = std::is_same_v<scalar_t, float> && std::is_same_v<acc_t, float>;
  constexpr bool vector_double = std::is_same_v<scalar_t, double> && std::is_same_v<acc_t, double>;
  if constexpr (vector_float || vector_double) {
    if (n == Simd<acc_t>::lanes && reinterpret_cast<uintptr_t>(dst) % kVectorBytes == 0) {
      if constexpr (vector_float && kVectorBytes == 64) {
        _mm512_stream_ps(dst, reinterpret_cast<const __m512&>(v));
      } else if constexpr (vector_float && kVectorBytes == 32) {
        _mm256_stream_ps(dst, reinterpret_cast<const __m256&>(v));
      } else if constexpr (vector_float) {
        _mm_stream_ps(dst, reinterpret_cast<const __m128&>(v));
      } else if constexpr (kVectorBytes == 64) {
        _mm512_stream_pd(dst, reinterpret_cast<const __m512d&>(v));
      } else if constexpr (kVectorBytes == 32) {
        _mm256_stream_pd(dst, reinterpret_cast<const __m256d&>(v));
      } else {
        _mm_stream_pd(dst, reinterpret_cast<const __m128d&>(v));
      }
      return;
    }
  }
#endif
  write_lanes<acc_t>(dst, v, n);
}

// Orders a task's non-temporal stores before whatever reads them next.
inline void end_streaming() {
#if defined(__x86_64__) && defined(__GNUC__)
  _mm_sfence();
#endif
}

// dst[0..n) = src[0..n) as acc_t and dst[n..size) = 0. When the types agree and n == size >= L
// it is whole lane vectors, the last one overlapping the one before: these copies run once per
// row, channel and lane chunk, on runs of one or two vectors, so loop overhead is what counts.
template <typename acc_t, typename scalar_t>
inline void copy_lanes(acc_t* dst, const scalar_t* src, int64_t n, int64_t size) {
  constexpr int64_t L = Simd<acc_t>::lanes;
  if constexpr (std::is_same_v<scalar_t, acc_t>) {
    if (n == size && n >= L) {
      int64_t t = 0;
      for (; t + L <= n; t += L) store_lanes(dst + t, load_lanes(src + t));
      if (t < n) store_lanes(dst + n - L, load_lanes(src + n - L));
      return;
    }
  }
  for (int64_t t = 0; t < n; ++t) dst[t] = acc_t(src[t]);
  for (int64_t t = n; t < size; ++t) dst[t] = acc_t(0);
}

// Displacement columns whose sums are held in registers at once: PWC-Net's 9 (max displacement
// 4) in one group. Larger patches run in groups of kColumnGroup.
constexpr int kColumnGroup = 9;

// sums[j] = sum_c a[c*a_stride ..] * s[c*s_stride + j*dp ..] over one lane vector, j < G.
// The G partial sums stay in registers while the channels stream by, in ascending order.
template <int G, typename acc_t>
inline void correlate_columns(const acc_t* a, int64_t a_stride, const acc_t* s, int64_t s_stride,
                              int64_t C, int64_t dp, Vec<acc_t>* sums) {
  Vec<acc_t> acc[G] = {};
  for (int64_t c = 0; c < C; ++c) {
    const Vec<acc_t> av = load_lanes(a + c * a_stride);
    const acc_t* sc = s + c * s_stride;
    for (int j = 0; j < G; ++j) acc[j] += av * load_lanes(sc + j * dp);
  }
  for (int j = 0; j < G; ++j) sums[j] = acc[j];
}

// Calls body(j0, std::integral_constant<int, G>{}) for the groups of displacement columns
// j0 .. j0 + G - 1 that cover D columns, so every group size is a compile-time constant.
template <typename Body>
inline void for_each_column_group(int64_t D, Body&& body) {
  int64_t j0 = 0;
  for (; j0 + kColumnGroup <= D; j0 += kColumnGroup) {
    body(j0, std::integral_constant<int, kColumnGroup>{});
  }
  switch (D - j0) {
#define FLOWDEPTH_OPS_GROUP_CASE(n) \
  case n:                           \
    return body(j0, std::integral_constant<int, n>{});
    FLOWDEPTH_OPS_GROUP_CASE(1)
    FLOWDEPTH_OPS_GROUP_CASE(2)
    FLOWDEPTH_OPS_GROUP_CASE(3)
    FLOWDEPTH_OPS_GROUP_CASE(4)
    FLOWDEPTH_OPS_GROUP_CASE(5)
    FLOWDEPTH_OPS_GROUP_CASE(6)
    FLOWDEPTH_OPS_GROUP_CASE(7)
    FLOWDEPTH_OPS_GROUP_CASE(8)
#undef FLOWDEPTH_OPS_GROUP_CASE
    default:
      return;
  }
}

// f2 row sets a task may keep (in bytes) so that each f2 row is converted once per task.
constexpr int64_t kRowCacheBytes = int64_t(4) << 20;

// The operands of one output row (b, y) of the cost volume, re-laid out so the channel loop of
// one lane chunk reads contiguous memory that stays in L1:
//   f1 chunk q: [c][lanes]            f1[b, c, y, q*L + l]           (zeros beyond W)
//   f2 chunk q: [c][lanes + 2*reach]  f2[b, c, y2, q*L + t - reach]  (zeros outside the image)
// so that displacement column j of lane l reads f2 chunk element t = l + j*dilation. Each f2 row
// is kept in a ring of slots keyed by (b, y2), so consecutive output rows convert it once.
// Out-of-image samples are real zeros: NaN/Inf in f1 propagate as in the zero-padded reference.
template <typename scalar_t, typename acc_t>
class RowCorrelator {
 public:
  static constexpr int64_t L = Simd<acc_t>::lanes;

  explicit RowCorrelator(const CorrelationGeometry& geometry)
      : g_(geometry),
        chunks_((geometry.width + L - 1) / L),
        halo_width_(L + 2 * geometry.reach()),
        f1_chunk_size_(geometry.channels * L),
        f2_chunk_size_(geometry.channels * halo_width_),
        f1_(chunks_ * f1_chunk_size_),
        current_(geometry.size()) {
    const int64_t row_bytes = chunks_ * f2_chunk_size_ * int64_t(sizeof(acc_t));
    const int64_t span = (geometry.size() - 1) * geometry.dilation_patch + 1;
    reuse_rows_ = span * row_bytes <= kRowCacheBytes;
    slots_ = reuse_rows_ ? span : geometry.size();
    f2_.resize(slots_ * chunks_ * f2_chunk_size_);
    slot_key_.assign(slots_, -1);
  }

  // Makes (b, y) the current output row: its f1 row and the D f2 rows it is correlated with.
  void prepare(const scalar_t* f1, const scalar_t* f2, int64_t b, int64_t y) {
    const int64_t C = g_.channels, W = g_.width;
    const scalar_t* f1b = f1 + (b * C) * g_.plane() + y * W;
    for (int64_t c = 0; c < C; ++c) {
      for (int64_t q = 0; q < chunks_; ++q) {
        acc_t* dst = f1_.data() + q * f1_chunk_size_ + c * L;
        copy_lanes(dst, f1b + c * g_.plane() + q * L, std::min(L, W - q * L), L);
      }
    }
    for (int64_t i = 0; i < g_.size(); ++i) {
      const int64_t y2 = y + g_.row_shift(i);
      const int64_t key = g_.row_key(b, y2);
      const int64_t slot = reuse_rows_ ? key % slots_ : i;
      acc_t* dst = f2_.data() + slot * chunks_ * f2_chunk_size_;
      if (slot_key_[slot] != key) {
        const bool inside = y2 >= 0 && y2 < g_.height;
        load_f2_row(dst, inside ? f2 + (b * C) * g_.plane() + y2 * W : nullptr);
        slot_key_[slot] = key;
      }
      current_[i] = dst;
    }
  }

  // Channel sums (not divided by C) of lane chunk q, displacement row i, columns j0 .. j0+G-1.
  template <int G>
  void columns(int64_t q, int64_t i, int64_t j0, Vec<acc_t>* sums) const {
    correlate_columns<G>(f1_.data() + q * f1_chunk_size_, L,
                         current_[i] + q * f2_chunk_size_ + j0 * g_.dilation_patch, halo_width_,
                         g_.channels, g_.dilation_patch, sums);
  }

  int64_t chunks() const { return chunks_; }

 private:
  // dst[q][c][t] = row_c[q*L + t - reach], zero outside [0, W) or when row is null.
  void load_f2_row(acc_t* dst, const scalar_t* row) {
    const int64_t C = g_.channels, W = g_.width, R = g_.reach();
    if (row == nullptr) {
      std::fill(dst, dst + chunks_ * f2_chunk_size_, acc_t(0));
      return;
    }
    for (int64_t c = 0; c < C; ++c) {
      const scalar_t* src = row + c * g_.plane();
      for (int64_t q = 0; q < chunks_; ++q) {
        acc_t* out = dst + q * f2_chunk_size_ + c * halo_width_;
        const int64_t x0 = q * L - R;
        if (x0 >= 0 && x0 + halo_width_ <= W) {
          copy_lanes(out, src + x0, halo_width_, halo_width_);
          continue;
        }
        // An edge chunk: samples t in [lo, hi) are inside the image, the rest is padding.
        const int64_t lo = std::clamp<int64_t>(-x0, 0, halo_width_);
        const int64_t hi = std::clamp<int64_t>(W - x0, lo, halo_width_);
        std::fill(out, out + lo, acc_t(0));
        copy_lanes(out + lo, src + x0 + lo, hi - lo, halo_width_ - lo);
      }
    }
  }

  const CorrelationGeometry& g_;
  int64_t chunks_, halo_width_, f1_chunk_size_, f2_chunk_size_, slots_ = 0;
  bool reuse_rows_ = false;
  std::vector<acc_t> f1_, f2_;
  std::vector<int64_t> slot_key_;
  std::vector<const acc_t*> current_;
};

template <typename scalar_t>
void correlation_forward_kernel(const scalar_t* f1, const scalar_t* f2, scalar_t* out,
                                const CorrelationGeometry& g, const CostLayout& layout) {
  using acc_t = at::opmath_type<scalar_t>;
  constexpr int64_t L = Simd<acc_t>::lanes;
  const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
  // A multiply instead of a divide per output: vector divides cost as much as the channel loop.
  const acc_t scale = acc_t(1) / acc_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * C * W);
  at::parallel_for(0, g.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    RowCorrelator<scalar_t, acc_t> rc(g);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      rc.prepare(f1, f2, b, y);
      for (int64_t i = 0; i < D; ++i) {
        for (int64_t q = 0; q < rc.chunks(); ++q) {
          const int64_t n = std::min(L, W - q * L);
          scalar_t* dst = out + layout.offset(b, i * D, y) + q * L;
          for_each_column_group(D, [&](int64_t j0, auto group) {
            constexpr int G = decltype(group)::value;
            Vec<acc_t> sums[G];
            rc.template columns<G>(q, i, j0, sums);
            for (int j = 0; j < G; ++j) {
              write_cost_lanes<acc_t>(dst + (j0 + j) * layout.displacement, sums[j] * scale, n);
            }
          });
        }
      }
    }
    end_streaming();
  });
}

// Fused dual-head cost volume (docs/design.md §2.4): out = corr(f1, f2) * corr(m1, m2), each
// averaged over its own channels, in one pass over rows; `feature_cost` (may be null) receives
// corr(f1, f2) for the backward, laid out by rows (CostLayout::rows). Never forms the K*C product
// channels.
template <typename scalar_t>
void dual_head_correlation_kernel(const scalar_t* f1, const scalar_t* m1, const scalar_t* f2,
                                  const scalar_t* m2, scalar_t* out, scalar_t* feature_cost,
                                  const CorrelationGeometry& gf, const CorrelationGeometry& gm) {
  using acc_t = at::opmath_type<scalar_t>;
  constexpr int64_t L = Simd<acc_t>::lanes;
  const int64_t D = gf.size(), W = gf.width, H = gf.height, C = gf.channels, K = gm.channels;
  const acc_t feature_scale = acc_t(1) / acc_t(std::max<int64_t>(C, 1));
  const acc_t scale = feature_scale / acc_t(std::max<int64_t>(K, 1));
  const int64_t work = std::max<int64_t>(1, D * D * (C + K) * W);
  const auto out_layout = CostLayout::planes(gf), cost_layout = CostLayout::rows(gf);
  at::parallel_for(0, gf.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    RowCorrelator<scalar_t, acc_t> features(gf), masks(gm);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      features.prepare(f1, f2, b, y);
      masks.prepare(m1, m2, b, y);
      for (int64_t i = 0; i < D; ++i) {
        for (int64_t q = 0; q < features.chunks(); ++q) {
          const int64_t n = std::min(L, W - q * L);
          const int64_t at = out_layout.offset(b, i * D, y) + q * L;
          const int64_t cost_at = cost_layout.offset(b, i * D, y) + q * L;
          for_each_column_group(D, [&](int64_t j0, auto group) {
            constexpr int G = decltype(group)::value;
            Vec<acc_t> feature_sums[G], mask_sums[G];
            features.template columns<G>(q, i, j0, feature_sums);
            masks.template columns<G>(q, i, j0, mask_sums);
            for (int j = 0; j < G; ++j) {
              write_cost_lanes<acc_t>(out + at + (j0 + j) * out_layout.displacement,
                                      feature_sums[j] * mask_sums[j] * scale, n);
              if (feature_cost != nullptr) {
                write_cost_lanes<acc_t>(
                    feature_cost + cost_at + (j0 + j) * cost_layout.displacement,
                    feature_sums[j] * feature_scale, n);
              }
            }
          });
        }
      }
    }
    end_streaming();
  });
}

// Writes `row` (length W), or zeros when `row` is null, into the middle of a padded row. The
// padding on both sides is zeroed once, when the buffer is allocated, and never written.
template <typename scalar_t>
void fill_padded_row(scalar_t* padded, const scalar_t* row, const CorrelationGeometry& g) {
  scalar_t* middle = padded + g.reach();
  if (row != nullptr) {
    std::copy(row, row + g.width, middle);
  } else {
    std::fill(middle, middle + g.width, scalar_t(0));
  }
}

// accumulate_channel_block on one vector of VB bytes of x per channel, at x0: the row's tail
// after its pairs of full vectors, in halving widths, so a row whose width is not a multiple of
// two vectors (the PWC-Net levels at 192x640 and below: W = 80, 40, 20, 10, ...) stays
// vectorised down to 16 bytes. Each x gets the same operations in the same order at any width.
template <int N, int VB, typename scalar_t>
inline void accumulate_tail_vector(scalar_t* const* dst, const scalar_t* const* a,
                                   const scalar_t* const* b, const int64_t* b_offset, int64_t D,
                                   int64_t x0) {
  typedef scalar_t V __attribute__((vector_size(VB)));
  V s[N];
  for (int k = 0; k < N; ++k) std::memcpy(&s[k], dst[k] + x0, VB);
  for (int64_t j = 0; j < D; ++j) {
    V av;
    std::memcpy(&av, a[j] + x0, VB);
    for (int k = 0; k < N; ++k) {
      V bv;
      std::memcpy(&bv, b[k] + b_offset[j] + x0, VB);
      s[k] += av * bv;
    }
  }
  for (int k = 0; k < N; ++k) std::memcpy(dst[k] + x0, &s[k], VB);
}

// The tail of a row from x0 to W in vectors of VB, VB/2, ... bytes (at most one of each, as what
// is left after the pairs of full vectors is shorter than two); returns where it stopped.
template <int N, int VB, typename scalar_t>
inline int64_t accumulate_tail(scalar_t* const* dst, const scalar_t* const* a,
                               const scalar_t* const* b, const int64_t* b_offset, int64_t D,
                               int64_t x0, int64_t W) {
  constexpr int64_t lanes = VB / int64_t(sizeof(scalar_t));
  if constexpr (VB >= 16 && lanes >= 2) {
    if (x0 + lanes <= W) {
      accumulate_tail_vector<N, VB>(dst, a, b, b_offset, D, x0);
      x0 += lanes;
    }
    return accumulate_tail<N, VB / 2>(dst, a, b, b_offset, D, x0, W);
  }
  return x0;
}

// dst[k][x] += sum_{j < D} a[j][x] * b[k][x + b_offset[j]] for the N channels k and x in
// [0, W): one load of a[j][x] feeds all the channels, and two lane vectors of x per channel stay
// in registers across the D terms (j ascending: a fixed summation order, whatever N).
template <int N, typename scalar_t>
inline void accumulate_channel_block(scalar_t* const* dst, const scalar_t* const* a,
                                     const scalar_t* const* b, const int64_t* b_offset, int64_t D,
                                     int64_t W) {
  using V = Vec<scalar_t>;
  constexpr int64_t L = Simd<scalar_t>::lanes;
  int64_t x0 = 0;
  for (; x0 + 2 * L <= W; x0 += 2 * L) {
    V s[N][2];
    for (int k = 0; k < N; ++k) {
      s[k][0] = load_lanes(dst[k] + x0);
      s[k][1] = load_lanes(dst[k] + x0 + L);
    }
    for (int64_t j = 0; j < D; ++j) {
      const V a0 = load_lanes(a[j] + x0);
      const V a1 = load_lanes(a[j] + x0 + L);
      for (int k = 0; k < N; ++k) {
        const scalar_t* bk = b[k] + b_offset[j] + x0;
        s[k][0] += a0 * load_lanes(bk);
        s[k][1] += a1 * load_lanes(bk + L);
      }
    }
    for (int k = 0; k < N; ++k) {
      store_lanes(dst[k] + x0, s[k][0]);
      store_lanes(dst[k] + x0 + L, s[k][1]);
    }
  }
  x0 = accumulate_tail<N, kVectorBytes>(dst, a, b, b_offset, D, x0, W);
  for (int64_t x = x0; x < W; ++x) {
    for (int k = 0; k < N; ++k) {
      scalar_t sum = dst[k][x];
      for (int64_t j = 0; j < D; ++j) sum += a[j][x] * b[k][b_offset[j] + x];
      dst[k][x] = sum;
    }
  }
}

// accumulate_channel_block over the first n (1 .. kChannelBlock) channels of a block, so a
// term's last, partial block (or the K = 2 masks) costs only its real channels.
template <typename scalar_t>
inline void accumulate_channels(scalar_t* const* dst, const scalar_t* const* a,
                                const scalar_t* const* b, const int64_t* b_offset, int64_t D,
                                int64_t W, int64_t n) {
  static_assert(kChannelBlock == 4, "the cases below are written for blocks of 4 channels");
  switch (n) {
    case 4:
      return accumulate_channel_block<4>(dst, a, b, b_offset, D, W);
    case 3:
      return accumulate_channel_block<3>(dst, a, b, b_offset, D, W);
    case 2:
      return accumulate_channel_block<2>(dst, a, b, b_offset, D, W);
    default:
      return accumulate_channel_block<1>(dst, a, b, b_offset, D, W);
  }
}

// Zero-padded copies of one operand's rows: all `channels` planes of row y of sample b, each plane
// a row of padded_width entries with the W samples at offset reach. The copies live in a ring of
// slots keyed by (b, y), so a row the gradient sweep reads at several positions is copied once;
// when the slots asked for do not fit in kRowCacheBytes, at most one per displacement row is kept
// and the caller's hint picks it (a row is then copied each time it is asked for). Rows outside
// the image are zeros.
template <typename scalar_t>
class PaddedRows {
 public:
  PaddedRows(const scalar_t* source, int64_t channels, int64_t slots, const CorrelationGeometry& g)
      : source_(source), channels_(channels), g_(g) {
    const int64_t row_bytes = channels * g.padded_width() * int64_t(sizeof(scalar_t));
    keyed_ = slots * row_bytes <= kRowCacheBytes;
    slots_ = std::max<int64_t>(1, keyed_ ? slots : std::min(slots, g.size()));
    rows_.assign(slots_ * channels * g.padded_width(), scalar_t(0));
    slot_key_.assign(slots_, -1);
  }

  // The padded rows (b, y), y in [-reach, height + reach); `hint` < the number of displacement
  // rows names the slot when the ring does not fit.
  const scalar_t* rows(int64_t b, int64_t y, int64_t hint = 0) {
    const int64_t key = g_.row_key(b, y);
    const int64_t slot = keyed_ ? key % slots_ : hint % slots_;
    scalar_t* dst = rows_.data() + slot * channels_ * g_.padded_width();
    if (slot_key_[slot] != key) {
      const bool inside = y >= 0 && y < g_.height;
      for (int64_t c = 0; c < channels_; ++c) {
        const scalar_t* src =
            inside ? source_ + (b * channels_ + c) * g_.plane() + y * g_.width : nullptr;
        fill_padded_row(dst + c * g_.padded_width(), src, g_);
      }
      slot_key_[slot] = key;
    }
    return dst;
  }

 private:
  const scalar_t* source_;
  int64_t channels_;
  const CorrelationGeometry& g_;
  bool keyed_ = false;
  int64_t slots_ = 1;
  std::vector<scalar_t> rows_;
  std::vector<int64_t> slot_key_;
};

// The rows of a RecomputedCost a gradient kernel needs at one time: K rows of `first` (at the
// row whose gradient entries are read) and K zero-padded rows of `second` (at that row shifted
// by the displacement row, kept in a PaddedRows ring), from which column(j) forms one row of the
// cost volume.
template <typename scalar_t>
class RecomputedRows {
 public:
  RecomputedRows(const RecomputedCost<scalar_t>& cost, const CorrelationGeometry& g)
      : cost_(cost),
        g_(g),
        first_(cost.channels),
        second_(cost.second, cost.channels, 2 * g.reach() + 1, g),
        row_(g.width),
        scale_(scalar_t(1) / scalar_t(std::max<int64_t>(cost.channels, 1))) {}

  bool active() const { return cost_.used; }

  void set_first_row(int64_t b, int64_t y) {
    for (int64_t k = 0; k < cost_.channels; ++k) {
      first_[k] = cost_.first + (b * cost_.channels + k) * g_.plane() + y * g_.width;
    }
  }

  // Row y2 of `second`, zeros when it lies outside the image.
  void set_second_row(int64_t b, int64_t y2) { second_row_ = second_.rows(b, y2); }

  // cost[x] = (1/K) sum_k first[k][x] * second[k][x + dx_j], k ascending (the order of the
  // forward kernel's channel loop), for the current rows.
  const scalar_t* column(int64_t j) {
    const int64_t W = g_.width, offset = g_.column_offset(j);
    scalar_t* cost = row_.data();
    std::fill(cost, cost + W, scalar_t(0));
    for (int64_t k = 0; k < cost_.channels; ++k) {
      const scalar_t* a = first_[k];
      const scalar_t* s = second_row_ + k * g_.padded_width() + offset;
      for (int64_t x = 0; x < W; ++x) cost[x] += a[x] * s[x];
    }
    for (int64_t x = 0; x < W; ++x) cost[x] *= scale_;
    return cost;
  }

 private:
  RecomputedCost<scalar_t> cost_;
  const CorrelationGeometry& g_;
  std::vector<const scalar_t*> first_;
  PaddedRows<scalar_t> second_;
  const scalar_t* second_row_ = nullptr;
  std::vector<scalar_t> row_;
  scalar_t scale_;
};

// Applies `op` to the W entries of row (b, y) of each of the `channels` planes of `out`.
template <typename scalar_t, typename Op>
void for_each_output_row(scalar_t* out, int64_t channels, const CorrelationGeometry& g, int64_t b,
                         int64_t y, Op&& op) {
  scalar_t* rows = out + b * channels * g.plane() + y * g.width;
  for (int64_t c = 0; c < channels; ++c) op(rows + c * g.plane());
}

template <typename scalar_t>
void zero_output_row(scalar_t* out, int64_t channels, const CorrelationGeometry& g, int64_t b,
                     int64_t y) {
  for_each_output_row(out, channels, g, b, y,
                      [&](scalar_t* row) { std::fill(row, row + g.width, scalar_t(0)); });
}

// Divides row (b, y) of `out` by the channel count of the correlation it is the gradient of.
template <typename scalar_t>
void normalise_output_row(scalar_t* out, int64_t channels, const CorrelationGeometry& g, int64_t b,
                          int64_t y) {
  const scalar_t norm = scalar_t(std::max<int64_t>(channels, 1));
  for_each_output_row(out, channels, g, b, y, [&](scalar_t* row) {
    for (int64_t x = 0; x < g.width; ++x) row[x] /= norm;
  });
}

// Adds to row (b, y) of each of the `channels` planes of `out` sum_j a[j][x] *
// other[c][x + offset[j]], `other` being padded rows (PaddedRows::rows), kChannelBlock channels at
// a time.
template <typename scalar_t>
void accumulate_output_row(scalar_t* out, int64_t channels, const scalar_t* const* a,
                           const scalar_t* other, const int64_t* offset,
                           const CorrelationGeometry& g, int64_t b, int64_t y) {
  const int64_t PW = g.padded_width();
  scalar_t* out_row = out + b * channels * g.plane() + y * g.width;
  for (int64_t c0 = 0; c0 < channels; c0 += kChannelBlock) {
    const int64_t n = std::min(kChannelBlock, channels - c0);
    scalar_t* dst[kChannelBlock];
    const scalar_t* rows[kChannelBlock];
    for (int64_t k = 0; k < n; ++k) {
      dst[k] = out_row + (c0 + k) * g.plane();
      rows[k] = other + (c0 + k) * PW;
    }
    accumulate_channels(dst, a, rows, offset, g.size(), g.width, n);
  }
}

// The multiply-adds of one row of grad, for row_grain.
template <typename scalar_t>
int64_t gradient_work(const GradientTerm<scalar_t>* terms, int64_t count,
                      const CorrelationGeometry& g) {
  int64_t channels = 0;
  for (int64_t t = 0; t < count; ++t) {
    channels += 2 * terms[t].channels + terms[t].recomputed.channels;
  }
  return std::max<int64_t>(1, g.size() * g.size() * channels * g.width);
}

// Per-task state of correlation_gradients_kernel. For each term: its weighted gradient rows of the
// current (row, displacement row), zero-padded (the second operand's gradient reads them shifted),
// the rows that recompute its weight, and padded copies of its operands' rows.
template <typename scalar_t>
class GradientSweep {
 public:
  GradientSweep(const GradientTerm<scalar_t>* terms, int64_t count, const CorrelationGeometry& g)
      : terms_(terms),
        count_(count),
        g_(g),
        products_(count * g.size() * product_stride(g) + kAlignment, scalar_t(0)),
        first_a_(count * g.size()),
        second_a_(count * g.size()),
        first_offset_(g.size()),
        second_offset_(g.size()) {
    const int64_t D = g.size(), R = g.reach();
    // Row y + dy_i of `second` pairs with row y of `first`: x + dx_j sits at padded index
    // column_offset(j) + x; x = x2 - dx_j at padded index 2R - column_offset(j) + x2.
    for (int64_t j = 0; j < D; ++j) {
      second_offset_[j] = g.column_offset(j);
      first_offset_[j] = 2 * R - g.column_offset(j);
    }
    const int64_t span = 2 * R + 1;  // the rows y + dy_i of one sweep position, all distinct
    for (int64_t t = 0; t < count; ++t) {
      for (int64_t j = 0; j < D; ++j) {
        const scalar_t* product = product_row(t * D + j);
        first_a_[t * D + j] = product + R;
        second_a_[t * D + j] = product + first_offset_[j];
      }
      recomputed_.emplace_back(terms[t].recomputed, g);
      first_rows_.emplace_back(terms[t].first, terms[t].channels, 1, g);
      second_rows_.emplace_back(terms[t].second, terms[t].channels, span, g);
    }
  }

  // Rows [y0, y1) of sample b of every term's two gradients. Gradient row (b, i*D + j, y) feeds
  // row y of grad_first and row y + dy_i of grad_second; so the sweep also reads the rows of grad
  // up to reach beyond [y0, y1) (their grad_first rows belong to the neighbouring task), and runs
  // from the bottom row up, which gives every grad_second row its displacement rows in ascending
  // order: the fixed order of the sums, whatever the split into tasks.
  void run(const scalar_t* grad, int64_t b, int64_t y0, int64_t y1) {
    const int64_t D = g_.size(), H = g_.height, dp = g_.dilation_patch;
    const int64_t lo = std::max<int64_t>(0, y0 - g_.reach());
    const int64_t hi = std::min<int64_t>(H, y1 + g_.reach());
    for (int64_t y = hi - 1; y >= lo; --y) {
      const bool owns_first = y >= y0 && y < y1;
      if (owns_first) {
        for_each_term([&](const auto& term, int64_t) {
          zero_output_row(term.grad_first, term.channels, g_, b, y);
        });
      }
      set_first_rows(b, y);
      for (int64_t i = 0; i < D; ++i) {
        const int64_t y2 = y + g_.row_shift(i);
        const bool owns_second = y2 >= y0 && y2 < y1;
        if (!owns_first && !owns_second) continue;
        set_second_rows(b, y2);
        weigh(grad, b, i, y);
        // The first and last displacement rows of grad_second row y2 with y = y2 - dy_i inside.
        const bool opens = i == 0 || y + dp >= H, closes = i == D - 1 || y - dp < 0;
        for_each_term([&](const auto& term, int64_t t) {
          if (owns_first) {
            accumulate_output_row(term.grad_first, term.channels, first_a_.data() + t * D,
                                  second_rows_[t].rows(b, y2, i), second_offset_.data(), g_, b, y);
          }
          if (!owns_second) return;
          if (opens) zero_output_row(term.grad_second, term.channels, g_, b, y2);
          accumulate_output_row(term.grad_second, term.channels, second_a_.data() + t * D,
                                first_rows_[t].rows(b, y), first_offset_.data(), g_, b, y2);
          if (closes) normalise_output_row(term.grad_second, term.channels, g_, b, y2);
        });
      }
      if (owns_first) {
        for_each_term([&](const auto& term, int64_t) {
          normalise_output_row(term.grad_first, term.channels, g_, b, y);
        });
      }
    }
  }

 private:
  template <typename Body>
  void for_each_term(Body&& body) {
    for (int64_t t = 0; t < count_; ++t) body(terms_[t], t);
  }

  // The rows of `first` (row y) and `second` (row y2) of every recomputed weight.
  void set_first_rows(int64_t b, int64_t y) {
    for (auto& rows : recomputed_) {
      if (rows.active()) rows.set_first_row(b, y);
    }
  }
  void set_second_rows(int64_t b, int64_t y2) {
    for (auto& rows : recomputed_) {
      if (rows.active()) rows.set_second_row(b, y2);
    }
  }

  // Product row (t, j) = gradient row (b, i*D + j, y) times term t's weight at the same place (a
  // copy of the gradient row when the term has none), at offset reach of its padded row. Each
  // gradient row is read once for all the terms.
  void weigh(const scalar_t* grad, int64_t b, int64_t i, int64_t y) {
    const int64_t D = g_.size(), W = g_.width, R = g_.reach();
    for (int64_t j = 0; j < D; ++j) {
      const scalar_t* gj = grad + grad_layout_.offset(b, i * D + j, y);
      const int64_t weight_at = weight_layout_.offset(b, i * D + j, y);
      for (int64_t t = 0; t < count_; ++t) {
        const scalar_t* w = terms_[t].weight != nullptr ? terms_[t].weight + weight_at
                            : recomputed_[t].active()   ? recomputed_[t].column(j)
                                                        : nullptr;
        scalar_t* product = product_row(t * D + j) + R;
        if (w != nullptr) {
          for (int64_t x = 0; x < W; ++x) product[x] = gj[x] * w[x];
        } else {
          std::copy(gj, gj + W, product);
        }
      }
    }
  }

  const GradientTerm<scalar_t>* terms_;
  int64_t count_;
  const CorrelationGeometry& g_;
  const CostLayout grad_layout_ = CostLayout::planes(g_), weight_layout_ = CostLayout::rows(g_);
  // Product rows start so that their W entries (at offset reach) are 64-byte aligned: weigh()
  // then writes whole cache lines, instead of splitting every vector store across two.
  static constexpr int64_t kAlignment = 64 / sizeof(scalar_t);
  static int64_t product_stride(const CorrelationGeometry& g) {
    return (g.padded_width() + 2 * kAlignment - 1) / kAlignment * kAlignment;
  }
  scalar_t* product_row(int64_t r) {
    const auto base = reinterpret_cast<std::uintptr_t>(products_.data());
    scalar_t* aligned = products_.data() + ((64 - base % 64) % 64) / sizeof(scalar_t);
    const int64_t shift = (kAlignment - g_.reach() % kAlignment) % kAlignment;
    return aligned + r * product_stride(g_) + shift;
  }

  std::vector<scalar_t> products_;
  std::vector<const scalar_t*> first_a_, second_a_;
  std::vector<int64_t> first_offset_, second_offset_;
  std::vector<RecomputedRows<scalar_t>> recomputed_;
  std::vector<PaddedRows<scalar_t>> first_rows_, second_rows_;
};

// Both gradients of sum(grad * weight * corr(first, second)) for each of the `count` terms, the
// weight multiplying grad element-wise as it is read (no grad * weight tensor):
//   grad_first[b, c, y, x]    = (1/C) sum_{i,j} grad[b, i*D+j, y, x] * second[b, c, y+dy_i, x+dx_j]
//   grad_second[b, c, y2, x2] = (1/C) sum_{i,j} grad[b, i*D+j, y, x] * first[b, c, y, x]
// with (y, x) = (y2 - dy_i, x2 - dx_j) inside the image. One pass over grad for both gradients
// and all the terms; each task owns whole rows of every output (GradientSweep::run).
template <typename scalar_t>
void correlation_gradients_kernel(const scalar_t* grad, const GradientTerm<scalar_t>* terms,
                                  int64_t count, const CorrelationGeometry& g) {
  const int64_t H = g.height;
  at::parallel_for(0, g.batch * H, row_grain(gradient_work(terms, count, g)),
                   [&](int64_t begin, int64_t end) {
                     GradientSweep<scalar_t> sweep(terms, count, g);
                     for (int64_t row = begin; row < end;) {
                       const int64_t b = row / H, y0 = row % H;
                       const int64_t y1 = std::min(H, y0 + (end - row));
                       sweep.run(grad, b, y0, y1);
                       row += y1 - y0;
                     }
                   });
}
