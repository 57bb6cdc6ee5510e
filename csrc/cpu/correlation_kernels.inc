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
    const int64_t C = g_.channels, W = g_.width, R = g_.reach();
    const scalar_t* f1b = f1 + (b * C) * g_.plane() + y * W;
    for (int64_t c = 0; c < C; ++c) {
      for (int64_t q = 0; q < chunks_; ++q) {
        acc_t* dst = f1_.data() + q * f1_chunk_size_ + c * L;
        copy_lanes(dst, f1b + c * g_.plane() + q * L, std::min(L, W - q * L), L);
      }
    }
    for (int64_t i = 0; i < g_.size(); ++i) {
      const int64_t y2 = y + g_.row_shift(i);
      const int64_t key = b * (g_.height + 2 * R) + y2 + R;  // unique per (b, y2), y2 >= -R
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
                                const CorrelationGeometry& g) {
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
          scalar_t* dst = out + (b * D + i) * D * g.plane() + y * W + q * L;
          for_each_column_group(D, [&](int64_t j0, auto group) {
            constexpr int G = decltype(group)::value;
            Vec<acc_t> sums[G];
            rc.template columns<G>(q, i, j0, sums);
            for (int j = 0; j < G; ++j) {
              write_lanes<acc_t>(dst + (j0 + j) * g.plane(), sums[j] * scale, n);
            }
          });
        }
      }
    }
  });
}

// Fused dual-head cost volume (docs/design.md §2.4): out = corr(f1, f2) * corr(m1, m2), each
// averaged over its own channels, in one pass over rows; `feature_cost` (may be null) receives
// corr(f1, f2) for the backward. Never forms the K*C product channels.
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
  at::parallel_for(0, gf.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    RowCorrelator<scalar_t, acc_t> features(gf), masks(gm);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      features.prepare(f1, f2, b, y);
      masks.prepare(m1, m2, b, y);
      for (int64_t i = 0; i < D; ++i) {
        for (int64_t q = 0; q < features.chunks(); ++q) {
          const int64_t n = std::min(L, W - q * L);
          const int64_t offset = (b * D + i) * D * gf.plane() + y * W + q * L;
          for_each_column_group(D, [&](int64_t j0, auto group) {
            constexpr int G = decltype(group)::value;
            Vec<acc_t> feature_sums[G], mask_sums[G];
            features.template columns<G>(q, i, j0, feature_sums);
            masks.template columns<G>(q, i, j0, mask_sums);
            for (int j = 0; j < G; ++j) {
              const int64_t at = offset + (j0 + j) * gf.plane();
              write_lanes<acc_t>(out + at, feature_sums[j] * mask_sums[j] * scale, n);
              if (feature_cost != nullptr) {
                write_lanes<acc_t>(feature_cost + at, feature_sums[j] * feature_scale, n);
              }
            }
          });
        }
      }
    }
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

// The rows of a RecomputedCost a gradient kernel needs at one time: K rows of `first` (at the
// row whose gradient entries are read) and K zero-padded rows of `second` (at that row shifted
// by the displacement row), from which column(j) forms one row of the cost volume.
template <typename scalar_t>
class RecomputedRows {
 public:
  RecomputedRows(const RecomputedCost<scalar_t>& cost, const CorrelationGeometry& g)
      : cost_(cost),
        g_(g),
        first_(cost.channels),
        second_(cost.channels * g.padded_width(), scalar_t(0)),
        row_(g.width),
        scale_(scalar_t(1) / scalar_t(std::max<int64_t>(cost.channels, 1))) {}

  bool active() const { return cost_.first != nullptr; }

  void set_first_row(int64_t b, int64_t y) {
    for (int64_t k = 0; k < cost_.channels; ++k) {
      first_[k] = cost_.first + (b * cost_.channels + k) * g_.plane() + y * g_.width;
    }
  }

  // Row y2 of `second`, zeros when it lies outside the image.
  void set_second_row(int64_t b, int64_t y2) {
    const bool inside = y2 >= 0 && y2 < g_.height;
    for (int64_t k = 0; k < cost_.channels; ++k) {
      const scalar_t* src =
          inside ? cost_.second + (b * cost_.channels + k) * g_.plane() + y2 * g_.width : nullptr;
      fill_padded_row(second_.data() + k * g_.padded_width(), src, g_);
    }
  }

  // cost[x] = (1/K) sum_k first[k][x] * second[k][x + dx_j], k ascending (the order of the
  // forward kernel's channel loop), for the current rows.
  const scalar_t* column(int64_t j) {
    const int64_t W = g_.width, offset = g_.column_offset(j);
    scalar_t* cost = row_.data();
    std::fill(cost, cost + W, scalar_t(0));
    for (int64_t k = 0; k < cost_.channels; ++k) {
      const scalar_t* a = first_[k];
      const scalar_t* s = second_.data() + k * g_.padded_width() + offset;
      for (int64_t x = 0; x < W; ++x) cost[x] += a[x] * s[x];
    }
    for (int64_t x = 0; x < W; ++x) cost[x] *= scale_;
    return cost;
  }

 private:
  RecomputedCost<scalar_t> cost_;
  const CorrelationGeometry& g_;
  std::vector<const scalar_t*> first_;
  std::vector<scalar_t> second_, row_;
  scalar_t scale_;
};

// Per-task state of the gradient kernels: for each term, its weighted gradient rows a[j] of the
// current displacement row and, when its weight is recomputed, the rows that takes.
template <typename scalar_t>
struct WeightedRows {
  WeightedRows(const GradientTerm<scalar_t>* terms, int64_t count, const CorrelationGeometry& g,
               int64_t row_stride)
      : terms(terms),
        count(count),
        g(g),
        stride(row_stride),
        a(count * g.size()),
        products(count * g.size() * row_stride, scalar_t(0)) {
    recomputed.reserve(count);
    for (int64_t t = 0; t < count; ++t) recomputed.emplace_back(terms[t].recomputed, g);
  }

  // The rows of `first` (row y) and `second` (row y2) of every recomputed weight.
  void set_first_rows(int64_t b, int64_t y) {
    for (auto& rows : recomputed) {
      if (rows.active()) rows.set_first_row(b, y);
    }
  }
  void set_second_rows(int64_t b, int64_t y2) {
    for (auto& rows : recomputed) {
      if (rows.active()) rows.set_second_row(b, y2);
    }
  }

  // a[t*D + j] points at grad[at + j*plane ..] times term t's weight at the same place (at the
  // gradient row itself when the term has none). Each gradient row is read once for all the
  // terms. `into` is where, inside a product row of `stride` entries, the W products go.
  void weigh(const scalar_t* grad, int64_t at, int64_t into) {
    const int64_t D = g.size(), W = g.width;
    for (int64_t j = 0; j < D; ++j) {
      const int64_t row = at + j * g.plane();
      const scalar_t* gj = grad + row;
      for (int64_t t = 0; t < count; ++t) {
        const scalar_t* w = terms[t].weight != nullptr ? terms[t].weight + row
                            : recomputed[t].active()   ? recomputed[t].column(j)
                                                       : nullptr;
        scalar_t* product = products.data() + (t * D + j) * stride;
        if (w == nullptr && into == 0) {
          a[t * D + j] = gj;
          continue;
        }
        if (w != nullptr) {
          for (int64_t x = 0; x < W; ++x) product[into + x] = gj[x] * w[x];
        } else {
          std::copy(gj, gj + W, product + into);
        }
        a[t * D + j] = product;
      }
    }
  }

  const GradientTerm<scalar_t>* terms;
  int64_t count;
  const CorrelationGeometry& g;
  int64_t stride;
  std::vector<const scalar_t*> a;
  std::vector<scalar_t> products;
  std::vector<RecomputedRows<scalar_t>> recomputed;
};

// Zeroes the rows (b, y) of every term's output.
template <typename scalar_t>
void zero_output_rows(const GradientTerm<scalar_t>* terms, int64_t count,
                      const CorrelationGeometry& g, int64_t b, int64_t y) {
  for (int64_t t = 0; t < count; ++t) {
    scalar_t* out = terms[t].out + b * terms[t].channels * g.plane() + y * g.width;
    for (int64_t c = 0; c < terms[t].channels; ++c) {
      std::fill(out + c * g.plane(), out + c * g.plane() + g.width, scalar_t(0));
    }
  }
}

// Divides the rows (b, y) of every term's output by its channel count.
template <typename scalar_t>
void normalise_output_rows(const GradientTerm<scalar_t>* terms, int64_t count,
                           const CorrelationGeometry& g, int64_t b, int64_t y) {
  for (int64_t t = 0; t < count; ++t) {
    const int64_t C = terms[t].channels;
    const scalar_t norm = scalar_t(std::max<int64_t>(C, 1));
    scalar_t* out = terms[t].out + b * C * g.plane() + y * g.width;
    for (int64_t c = 0; c < C; ++c) {
      scalar_t* dst = out + c * g.plane();
      for (int64_t x = 0; x < g.width; ++x) dst[x] /= norm;
    }
  }
}

// Adds to the rows `out_row` (b, row) of term t's output sum_j a[j][x] * other[c, other_row,
// x + offset[j]] for every channel c, kChannelBlock channels at a time through zero-padded
// copies of the other operand's rows (zeros where other_row is null).
template <typename scalar_t>
void accumulate_term(const GradientTerm<scalar_t>& term, const scalar_t* const* a,
                     const scalar_t* other_row, scalar_t* out_row, const int64_t* offset,
                     scalar_t* padded, const CorrelationGeometry& g) {
  const int64_t C = term.channels, PW = g.padded_width();
  for (int64_t c0 = 0; c0 < C; c0 += kChannelBlock) {
    const int64_t n = std::min(kChannelBlock, C - c0);
    scalar_t* dst[kChannelBlock];
    const scalar_t* rows[kChannelBlock];
    for (int64_t k = 0; k < n; ++k) {
      const int64_t c = c0 + k;
      fill_padded_row(padded + k * PW, other_row != nullptr ? other_row + c * g.plane() : nullptr,
                      g);
      dst[k] = out_row + c * g.plane();
      rows[k] = padded + k * PW;
    }
    accumulate_channels(dst, a, rows, offset, g.size(), g.width, n);
  }
}

// The multiply-adds of one output row, for row_grain.
template <typename scalar_t>
int64_t gradient_work(const GradientTerm<scalar_t>* terms, int64_t count,
                      const CorrelationGeometry& g) {
  int64_t channels = 0;
  for (int64_t t = 0; t < count; ++t) channels += terms[t].channels + terms[t].recomputed.channels;
  return std::max<int64_t>(1, g.size() * g.size() * channels * g.width);
}

// grad_f1[b, c, y, x] = (1/C) sum_{i,j} grad[b, i*D+j, y, x] * f2[b, c, y + dy_i, x + dx_j]
// for each of the `count` terms (term.other = f2, term.out = grad_f1, the term's weight
// multiplying grad element-wise as it is read: the gradient of sum(grad * weight * out) without
// forming grad * weight). Each task reads its rows of grad once for all the terms.
template <typename scalar_t>
void correlation_grad_f1_kernel(const scalar_t* grad, const GradientTerm<scalar_t>* terms,
                                int64_t count, const CorrelationGeometry& g) {
  const int64_t D = g.size(), W = g.width, H = g.height;
  std::vector<int64_t> b_offset(D);
  for (int64_t j = 0; j < D; ++j) b_offset[j] = g.column_offset(j);
  at::parallel_for(0, g.batch * H, row_grain(gradient_work(terms, count, g)),
                   [&](int64_t begin, int64_t end) {
                     WeightedRows<scalar_t> weighted(terms, count, g, W);
                     std::vector<scalar_t> padded(kChannelBlock * g.padded_width(), scalar_t(0));
                     for (int64_t row = begin; row < end; ++row) {
                       const int64_t b = row / H, y = row % H;
                       const int64_t row_offset = b * D * D * g.plane() + y * W;
                       zero_output_rows(terms, count, g, b, y);
                       weighted.set_first_rows(b, y);
                       for (int64_t i = 0; i < D; ++i) {
                         const int64_t y2 = y + g.row_shift(i);
                         const bool inside = y2 >= 0 && y2 < H;
                         weighted.set_second_rows(b, y2);
                         weighted.weigh(grad, row_offset + i * D * g.plane(), 0);
                         for (int64_t t = 0; t < count; ++t) {
                           const auto& term = terms[t];
                           const int64_t C = term.channels;
                           const scalar_t* other_row =
                               inside ? term.other + b * C * g.plane() + y2 * W : nullptr;
                           accumulate_term(term, weighted.a.data() + t * D, other_row,
                                           term.out + b * C * g.plane() + y * W, b_offset.data(),
                                           padded.data(), g);
                         }
                       }
                       normalise_output_rows(terms, count, g, b, y);
                     }
                   });
}

// grad_f2[b, c, y2, x2] = (1/C) sum_{i,j} grad[b, i*D+j, y, x] * f1[b, c, y, x]
// with (y, x) = (y2 - dy_i, x2 - dx_j) inside the image, for each term (term.other = f1,
// term.out = grad_f2, the weight as in correlation_grad_f1_kernel). Gathered per output row of
// grad_f2; each task reads the grad rows it needs once for all the terms.
template <typename scalar_t>
void correlation_grad_f2_kernel(const scalar_t* grad, const GradientTerm<scalar_t>* terms,
                                int64_t count, const CorrelationGeometry& g) {
  const int64_t D = g.size(), W = g.width, H = g.height;
  const int64_t PW = g.padded_width(), R = g.reach();
  // x = x2 - dx_j sits at padded index R + x = x2 + (2R - column_offset(j)).
  std::vector<int64_t> offset(D);
  for (int64_t j = 0; j < D; ++j) offset[j] = 2 * R - g.column_offset(j);
  at::parallel_for(
      0, g.batch * H, row_grain(gradient_work(terms, count, g)), [&](int64_t begin, int64_t end) {
        // Product rows are padded: the gather reads them at x2 + offset[j].
        WeightedRows<scalar_t> weighted(terms, count, g, PW);
        std::vector<scalar_t> padded(kChannelBlock * PW, scalar_t(0));
        std::vector<const scalar_t*> a(count * D);
        for (int64_t row = begin; row < end; ++row) {
          const int64_t b = row / H, y2 = row % H;
          zero_output_rows(terms, count, g, b, y2);
          weighted.set_second_rows(b, y2);
          for (int64_t i = 0; i < D; ++i) {
            const int64_t y = y2 - g.row_shift(i);
            if (y < 0 || y >= H) continue;
            weighted.set_first_rows(b, y);
            weighted.weigh(grad, b * D * D * g.plane() + i * D * g.plane() + y * W, R);
            for (int64_t t = 0; t < count; ++t) {
              for (int64_t j = 0; j < D; ++j) a[t * D + j] = weighted.a[t * D + j] + offset[j];
            }
            for (int64_t t = 0; t < count; ++t) {
              const auto& term = terms[t];
              const int64_t C = term.channels;
              accumulate_term(term, a.data() + t * D, term.other + b * C * g.plane() + y * W,
                              term.out + b * C * g.plane() + y2 * W, offset.data(), padded.data(),
                              g);
            }
          }
          normalise_output_rows(terms, count, g, b, y2);
        }
      });
}
