// The backward-warp kernels, included by backward_warp.cpp once per instruction-set build
// (namespaces generic, avx2, avx512; see isa.h). The entry points are warp_forward_kernel and
// warp_backward, whose template arguments hold no comma, as FLOWDEPTH_OPS_KERNEL needs. The
// headers below are included by backward_warp.cpp before those namespaces (their include
// guards make these repeats no-ops); they are here so that the file also compiles on its own
// (editors, linters, tests/test_cpp_sources.py). So no #include here may name a header
// backward_warp.cpp does not include first.
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <type_traits>
#include <vector>

#include "common.h"
#include "warp_layout.h"

#ifndef FLOWDEPTH_OPS_WARP_KERNELS_INCLUDED
// Compiled on its own: the names the including namespace would see.
using namespace flowdepth_ops;
#endif

// One sample point: the index of its top-left tap (y0, x0) in the H*W plane and the
// fractional parts (fx, fy), from which the bilinear weights (1 - fx, fx) x (1 - fy, fy) and
// their derivatives are recomputed where needed. The low four flag bits say which of the taps
// (y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1) lie inside the image: only those are
// ever read, so NaN pixels elsewhere never leak in, and `base` may point outside the plane.
template <typename scalar_t>
struct Tap {
  int64_t base;
  scalar_t fx, fy;
  uint32_t flags;
};

constexpr uint32_t kAllInside = 0xF;
constexpr uint32_t kGradX = 0x10;  // d sample x / d u is 1 (0 where border mode clamps it)
constexpr uint32_t kGradY = 0x20;
constexpr uint32_t kNaN = 0x40;

template <typename scalar_t>
inline scalar_t clamp_coordinate(scalar_t p, int64_t size, bool* has_grad) {
  const scalar_t hi = scalar_t(size - 1);
  *has_grad = false;
  if (p <= 0) return 0;
  if (p >= hi) return hi;
  *has_grad = true;
  return p;
}

template <typename scalar_t>
inline Tap<scalar_t> make_tap(scalar_t px, scalar_t py, int64_t H, int64_t W, bool border) {
  Tap<scalar_t> t{0, 0, 0, 0};
  if (std::isnan(px) || std::isnan(py)) {
    t.flags = kNaN;
    return t;
  }
  uint32_t grad = kGradX | kGradY;
  if (border) {
    bool gx, gy;
    px = clamp_coordinate(px, W, &gx);
    py = clamp_coordinate(py, H, &gy);
    grad = (gx ? kGradX : 0) | (gy ? kGradY : 0);
  }
  // Points beyond one pixel outside the image touch no tap; checking first also keeps the
  // float->int conversion below defined for huge or infinite coordinates. A point at exactly -1
  // counts as outside. (grid_sample reaches it through a normalised grid, and float rounding
  // there decides whether it reads the weight-0 inside tap; that only shows when this tap is
  // NaN or Inf.)
  if (!(px > -1 && px < scalar_t(W) && py > -1 && py < scalar_t(H))) return t;
  const scalar_t fx = std::floor(px), fy = std::floor(py);
  const int64_t x0 = static_cast<int64_t>(fx), y0 = static_cast<int64_t>(fy);  // >= -1, < W/H
  const bool left = x0 >= 0, right = x0 + 1 < W, top = y0 >= 0, bottom = y0 + 1 < H;
  t.base = y0 * W + x0;
  t.fx = px - fx;
  t.fy = py - fy;
  t.flags = grad | uint32_t(top && left) | uint32_t(top && right) << 1 |
            uint32_t(bottom && left) << 2 | uint32_t(bottom && right) << 3;
  return t;
}

// Bilinear weights of the four taps, 0 for a tap outside the image.
template <typename scalar_t>
inline void tap_weights(const Tap<scalar_t>& t, scalar_t w[4]) {
  const scalar_t wx0 = 1 - t.fx, wy0 = 1 - t.fy;
  w[0] = (t.flags & 1) ? wy0 * wx0 : 0;
  w[1] = (t.flags & 2) ? wy0 * t.fx : 0;
  w[2] = (t.flags & 4) ? t.fy * wx0 : 0;
  w[3] = (t.flags & 8) ? t.fy * t.fx : 0;
}

// The source row the next output row is likely to touch first: two below the bottom-most sample
// point of this row. As y grows, rows enter the window of the taps at its bottom edge whatever the
// flow's sign. -1 when no point of the row lies inside (NaN, or all above the image).
template <typename scalar_t>
inline int64_t next_source_row(scalar_t bottom_py, int64_t H) {
  if (!(bottom_py > -1)) return -1;
  const scalar_t capped = std::min(bottom_py, scalar_t(H - 1));
  return std::min<int64_t>(static_cast<int64_t>(capped) + 2, H - 1);
}

// Asks for the cache lines of `bytes` bytes at `row` (for writing with kWrite). At batch 4 the
// image leaves the caches, and the taps' scattered first touches of each new row miss one by
// one; fetching the row a whole output row ahead hides that (benchmarks/README.md).
template <bool kWrite = false>
inline void prefetch_row(const void* row, int64_t bytes) {
#if defined(__GNUC__)
  const char* p = static_cast<const char*>(row);
  for (int64_t offset = 0; offset < bytes; offset += 64) __builtin_prefetch(p + offset, kWrite);
#else
  (void)row, (void)bytes;
#endif
}

// image_t is x's element type; sample points, weights and sums are in its opmath type (float
// for bfloat16 images, whose outputs are rounded once), which is also the flow's.
template <typename image_t>
void warp_forward_kernel(const image_t* x, const at::opmath_type<image_t>* flow, image_t* out,
                         int64_t B, int64_t C, int64_t H, int64_t W, bool border) {
  using scalar_t = at::opmath_type<image_t>;
  const int64_t plane = H * W;
  at::parallel_for(0, B * H, row_grain(4 * C * W), [&](int64_t begin, int64_t end) {
    std::vector<Tap<scalar_t>> taps(W);
    std::vector<scalar_t> weights(4 * W);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const scalar_t* u = flow + b * 2 * plane + y * W;
      const scalar_t* v = u + plane;
      scalar_t bottom_py = -std::numeric_limits<scalar_t>::infinity();
      for (int64_t xi = 0; xi < W; ++xi) {
        const scalar_t py = scalar_t(y) + v[xi];
        bottom_py = std::fmax(bottom_py, py);
        taps[xi] = make_tap<scalar_t>(scalar_t(xi) + u[xi], py, H, W, border);
        tap_weights(taps[xi], &weights[4 * xi]);
      }
      const int64_t ahead = next_source_row(bottom_py, H);
      for (int64_t c = 0; c < C; ++c) {
        const image_t* src = x + (b * C + c) * plane;
        image_t* dst = out + (b * C + c) * plane + y * W;
        if (ahead >= 0) prefetch_row(src + ahead * W, W * int64_t(sizeof(image_t)));
        for (int64_t xi = 0; xi < W; ++xi) {
          const auto& t = taps[xi];
          const scalar_t* w = &weights[4 * xi];
          if ((t.flags & kAllInside) == kAllInside) {
            const image_t* s = src + t.base;
            dst[xi] = image_t(w[0] * scalar_t(s[0]) + w[1] * scalar_t(s[1]) +
                              w[2] * scalar_t(s[W]) + w[3] * scalar_t(s[W + 1]));
            continue;
          }
          const int64_t offset[4] = {0, 1, W, W + 1};
          scalar_t value = 0;
          for (int k = 0; k < 4; ++k) {
            if (t.flags >> k & 1) value += w[k] * scalar_t(src[t.base + offset[k]]);
          }
          dst[xi] = image_t((t.flags & kNaN) ? std::numeric_limits<scalar_t>::quiet_NaN() : value);
        }
      }
    }
  });
}

// A GroupVec may be wider than the build's vectors (8 doubles in the AVX2 build); GCC then warns
// that passing one by value has another ABI than in a wider build. Every function here is inline
// in its build's namespace and never called across builds, so that does not matter.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wpsabi"

// The interleaved layout of kWarpChannelBlock (G) channels: (H, W, G), channel k of pixel p at
// p * G + k, channels past the image's last one 0. One tap then reads G channels from one or two
// cache lines instead of G planes, and the loop over them is one vector operation. The
// arithmetic on each channel is the planar kernels', operation for operation, so both layouts
// give the same bits.
constexpr int64_t kGroup = kWarpChannelBlock;

// The G channels of one pixel as one vector (GCC/Clang vector extension; element-wise IEEE
// operations, so each lane rounds as the scalar code does). Loads and stores go through memcpy.
template <typename T>
struct Group {
  typedef T vec __attribute__((vector_size(kGroup * sizeof(T))));
};
template <typename T>
using GroupVec = typename Group<T>::vec;

// The integer vector of GroupVec<T>'s shape, as __builtin_shuffle takes its lane indices.
template <typename T>
struct GroupIndex {
  typedef std::conditional_t<sizeof(T) == 4, int32_t, int64_t> vec
      __attribute__((vector_size(kGroup * sizeof(T))));
};

template <typename T>
inline GroupVec<T> load_group(const T* p) {
  GroupVec<T> v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

template <typename T>
inline void store_group(T* p, const GroupVec<T>& v) {
  std::memcpy(p, &v, sizeof(v));
}

// The G x G block rows[0..G) transposed in place: three rounds of interleaving row i with row
// i + G/2 (the perfect shuffle; for G = 8, 2^3 rounds transpose). Pure data movement, no rounding.
template <typename T>
inline void transpose_group(GroupVec<T> rows[kGroup]) {
  static_assert(kGroup == 8, "three interleaving rounds transpose 8 x 8");
  for (int round = 0; round < 3; ++round) {
    GroupVec<T> next[kGroup];
    for (int i = 0; i < kGroup / 2; ++i) {
      const GroupVec<T> a = rows[i], b = rows[i + kGroup / 2];
#if defined(__clang__)
      next[2 * i] = __builtin_shufflevector(a, b, 0, 8, 1, 9, 2, 10, 3, 11);
      next[2 * i + 1] = __builtin_shufflevector(a, b, 4, 12, 5, 13, 6, 14, 7, 15);
#else
      using Index = typename GroupIndex<T>::vec;
      next[2 * i] = __builtin_shuffle(a, b, Index{0, 8, 1, 9, 2, 10, 3, 11});
      next[2 * i + 1] = __builtin_shuffle(a, b, Index{4, 12, 5, 13, 6, 14, 7, 15});
#endif
    }
    for (int i = 0; i < kGroup; ++i) rows[i] = next[i];
  }
}

// grouped[xi * G + k] = planes[k * plane + xi] for xi < W, k < channels (<= G), converted to
// acc_t exactly (bfloat16 to float); 0 for the rest.
template <typename T, typename acc_t>
inline void group_row(const T* planes, int64_t plane, int64_t channels, int64_t W, acc_t* grouped) {
  int64_t x0 = 0;
  if (channels == kGroup) {
    for (; x0 + kGroup <= W; x0 += kGroup) {
      GroupVec<acc_t> rows[kGroup];
      for (int k = 0; k < kGroup; ++k) {
        if constexpr (std::is_same_v<T, acc_t>) {
          rows[k] = load_group(planes + k * plane + x0);
        } else {
          for (int j = 0; j < kGroup; ++j) rows[k][j] = acc_t(planes[k * plane + x0 + j]);
        }
      }
      transpose_group<acc_t>(rows);
      for (int j = 0; j < kGroup; ++j) store_group(grouped + (x0 + j) * kGroup, rows[j]);
    }
  }
  if (channels < kGroup) std::fill(grouped + x0 * kGroup, grouped + W * kGroup, acc_t(0));
  for (int64_t k = 0; k < channels; ++k) {
    const T* src = planes + k * plane;
    for (int64_t xi = x0; xi < W; ++xi) grouped[xi * kGroup + k] = acc_t(src[xi]);
  }
}

// planes[k * plane + xi] = grouped[xi * G + k] rounded to T, for xi < W, k < channels:
// group_row undone.
template <typename acc_t, typename T>
inline void ungroup_row(const acc_t* grouped, int64_t channels, int64_t W, T* planes,
                        int64_t plane) {
  int64_t x0 = 0;
  if (channels == kGroup) {
    for (; x0 + kGroup <= W; x0 += kGroup) {
      GroupVec<acc_t> rows[kGroup];
      for (int j = 0; j < kGroup; ++j) rows[j] = load_group(grouped + (x0 + j) * kGroup);
      transpose_group<acc_t>(rows);
      for (int k = 0; k < kGroup; ++k) {
        if constexpr (std::is_same_v<T, acc_t>) {
          store_group(planes + k * plane + x0, rows[k]);
        } else {
          for (int j = 0; j < kGroup; ++j) planes[k * plane + x0 + j] = T(rows[k][j]);
        }
      }
    }
  }
  for (int64_t k = 0; k < channels; ++k) {
    T* dst = planes + k * plane;
    for (int64_t xi = x0; xi < W; ++xi) dst[xi] = T(grouped[xi * kGroup + k]);
  }
}

// One (H, W, G) image per block of G channels: sample b's channels of x regrouped, in acc_t.
template <typename T, typename acc_t>
void group_sample(const T* x, int64_t C, int64_t H, int64_t W, acc_t* grouped) {
  const int64_t plane = H * W, blocks = (C + kGroup - 1) / kGroup;
  at::parallel_for(0, blocks * H, row_grain(kGroup * W), [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t block = row / H, y = row % H;
      const int64_t channels = std::min(kGroup, C - block * kGroup);
      group_row(x + block * kGroup * plane + y * W, plane, channels, W,
                grouped + (block * H + y) * W * kGroup);
    }
  });
}

// Row y of one block's warp, interleaved: out[xi * G + k] samples channel k at taps[xi].
template <typename scalar_t>
inline void warp_grouped_row(const scalar_t* src, const Tap<scalar_t>* taps,
                             const scalar_t* weights, int64_t W, scalar_t* out) {
  for (int64_t xi = 0; xi < W; ++xi) {
    const auto& t = taps[xi];
    const scalar_t* w = &weights[4 * xi];
    scalar_t* o = out + xi * kGroup;
    if ((t.flags & kAllInside) == kAllInside) {
      const scalar_t* s00 = src + t.base * kGroup;
      const scalar_t* s10 = s00 + W * kGroup;
      store_group(o, w[0] * load_group(s00) + w[1] * load_group(s00 + kGroup) +
                         w[2] * load_group(s10) + w[3] * load_group(s10 + kGroup));
      continue;
    }
    const int64_t offset[4] = {0, 1, W, W + 1};
    GroupVec<scalar_t> value{};
    for (int tap = 0; tap < 4; ++tap) {
      if (t.flags >> tap & 1) value += w[tap] * load_group(src + (t.base + offset[tap]) * kGroup);
    }
    if (t.flags & kNaN) value = GroupVec<scalar_t>{} + std::numeric_limits<scalar_t>::quiet_NaN();
    store_group(o, value);
  }
}

// warp_forward_kernel on x regrouped one sample at a time into (H, W, G) blocks (a temporary
// of one sample's size); each output row's taps serve every block.
template <typename image_t>
void warp_forward_grouped_kernel(const image_t* x, const at::opmath_type<image_t>* flow,
                                 image_t* out, int64_t B, int64_t C, int64_t H, int64_t W,
                                 bool border) {
  using scalar_t = at::opmath_type<image_t>;
  const int64_t plane = H * W, blocks = (C + kGroup - 1) / kGroup;
  std::unique_ptr<scalar_t[]> grouped(new scalar_t[blocks * plane * kGroup]);
  for (int64_t b = 0; b < B; ++b) {
    group_sample(x + b * C * plane, C, H, W, grouped.get());
    at::parallel_for(0, H, row_grain(4 * C * W), [&](int64_t begin, int64_t end) {
      std::vector<Tap<scalar_t>> taps(W);
      std::vector<scalar_t> weights(4 * W);
      std::vector<scalar_t> row_out(W * kGroup);
      for (int64_t y = begin; y < end; ++y) {
        const scalar_t* u = flow + b * 2 * plane + y * W;
        const scalar_t* v = u + plane;
        for (int64_t xi = 0; xi < W; ++xi) {
          taps[xi] = make_tap<scalar_t>(scalar_t(xi) + u[xi], scalar_t(y) + v[xi], H, W, border);
          tap_weights(taps[xi], &weights[4 * xi]);
        }
        for (int64_t block = 0; block < blocks; ++block) {
          warp_grouped_row(grouped.get() + block * plane * kGroup, taps.data(), weights.data(), W,
                           row_out.data());
          ungroup_row(row_out.data(), std::min(kGroup, C - block * kGroup), W,
                      out + (b * C + block * kGroup) * plane + y * W, plane);
        }
      }
    });
  }
}

// The taps of every output pixel of the batch, (B, H, W), and, where `ahead` is not null, each
// output row's next_source_row in ahead[b * H + y].
template <typename scalar_t>
std::unique_ptr<Tap<scalar_t>[]> batch_taps(const scalar_t* flow, int64_t B, int64_t H, int64_t W,
                                            bool border, int64_t* ahead) {
  const int64_t plane = H * W;
  std::unique_ptr<Tap<scalar_t>[]> taps(new Tap<scalar_t>[B * plane]);
  at::parallel_for(0, B * H, row_grain(16 * W), [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const scalar_t* u = flow + b * 2 * plane + y * W;
      const scalar_t* v = u + plane;
      Tap<scalar_t>* trow = taps.get() + row * W;
      scalar_t bottom_py = -std::numeric_limits<scalar_t>::infinity();
      for (int64_t xi = 0; xi < W; ++xi) {
        const scalar_t py = scalar_t(y) + v[xi];
        bottom_py = std::fmax(bottom_py, py);
        trow[xi] = make_tap<scalar_t>(scalar_t(xi) + u[xi], py, H, W, border);
      }
      if (ahead != nullptr) ahead[row] = next_source_row(bottom_py, H);
    }
  });
  return taps;
}

// grad_flow = the blocks' partial sums (blocks, B, 2, H, W) added in block order.
template <typename scalar_t>
void sum_block_partials(scalar_t* grad_flow, const scalar_t* partial, int64_t B, int64_t H,
                        int64_t W, int64_t blocks) {
  const int64_t plane = H * W;
  at::parallel_for(0, B * 2 * H, row_grain(blocks * W), [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      scalar_t* dst = grad_flow + row * W;
      const scalar_t* part = partial + row * W;
      std::copy(part, part + W, dst);
      for (int64_t block = 1; block < blocks; ++block) {
        const scalar_t* p = part + block * B * 2 * plane;
        for (int64_t xi = 0; xi < W; ++xi) dst[xi] += p[xi];
      }
    }
  });
}

// Gradients: the taps of the whole batch first, then one task per (b, block of kWarpChannelBlock
// channels) visiting every pixel in a fixed order: it alone scatters into its grad_x planes
// (race-free, deterministic) and gathers its channels' part of grad_flow, which a last pass
// sums over blocks in block order. kWantX / kWantFlow drop the half nobody asked for (an image
// warped by a trained flow needs no grad_x, a warp by a detached flow no grad_flow); the pass
// that remains is the same code, so its values do not depend on the other.
template <typename scalar_t, bool kWantX, bool kWantFlow>
void warp_backward_kernel(const scalar_t* grad, const scalar_t* x, const scalar_t* flow,
                          scalar_t* grad_x, scalar_t* grad_flow, scalar_t* partial, int64_t B,
                          int64_t C, int64_t H, int64_t W, bool border) {
  const int64_t plane = H * W;
  const int64_t blocks = (C + kWarpChannelBlock - 1) / kWarpChannelBlock;
  std::vector<int64_t> ahead(B * H);  // next_source_row of each output row
  const auto taps = batch_taps(flow, B, H, W, border, ahead.data());
  at::parallel_for(0, B * blocks, 1, [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> acc_u(W), acc_v(W);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / blocks, block = task % blocks;
      const int64_t c_begin = block * kWarpChannelBlock;
      const int64_t c_end = std::min(C, c_begin + kWarpChannelBlock);
      if constexpr (kWantX) {
        std::fill(grad_x + (b * C + c_begin) * plane, grad_x + (b * C + c_end) * plane,
                  scalar_t(0));
      }
      scalar_t* out_u = !kWantFlow    ? nullptr
                        : blocks == 1 ? grad_flow + b * 2 * plane
                                      : partial + (block * B + b) * 2 * plane;
      for (int64_t y = 0; y < H; ++y) {
        const Tap<scalar_t>* trow = taps.get() + b * plane + y * W;
        std::fill(acc_u.begin(), acc_u.end(), scalar_t(0));
        std::fill(acc_v.begin(), acc_v.end(), scalar_t(0));
        const int64_t next = ahead[b * H + y];
        for (int64_t c = c_begin; c < c_end; ++c) {
          const scalar_t* src = x + (b * C + c) * plane;
          const scalar_t* g = grad + (b * C + c) * plane + y * W;
          scalar_t* dst = kWantX ? grad_x + (b * C + c) * plane : nullptr;
          if (next >= 0) {
            if (kWantFlow) prefetch_row(src + next * W, W * int64_t(sizeof(scalar_t)));
            if (kWantX) prefetch_row<true>(dst + next * W, W * int64_t(sizeof(scalar_t)));
          }
          for (int64_t xi = 0; xi < W; ++xi) {
            const auto& t = trow[xi];
            const uint32_t inside = t.flags & kAllInside;
            if (inside == 0) continue;
            const scalar_t fx = t.fx, fy = t.fy, wx0 = 1 - fx, wy0 = 1 - fy;
            const scalar_t gv = g[xi];
            scalar_t s[4];
            if (inside == kAllInside) {
              if constexpr (kWantX) {
                scalar_t* d = dst + t.base;
                d[0] += wy0 * wx0 * gv;
                d[1] += wy0 * fx * gv;
                d[W] += fy * wx0 * gv;
                d[W + 1] += fy * fx * gv;
              }
              const scalar_t* p = src + t.base;
              s[0] = p[0], s[1] = p[1], s[2] = p[W], s[3] = p[W + 1];
            } else {
              const int64_t offset[4] = {0, 1, W, W + 1};
              const scalar_t w[4] = {wy0 * wx0, wy0 * fx, fy * wx0, fy * fx};
              for (int k = 0; k < 4; ++k) {
                const bool in = inside >> k & 1;
                s[k] = in ? src[t.base + offset[k]] : scalar_t(0);
                if (kWantX && in) dst[t.base + offset[k]] += w[k] * gv;
              }
            }
            if constexpr (kWantFlow) {
              acc_u[xi] += gv * (wy0 * (s[1] - s[0]) + fy * (s[3] - s[2]));
              acc_v[xi] += gv * (wx0 * (s[2] - s[0]) + fx * (s[3] - s[1]));
            }
          }
        }
        if constexpr (!kWantFlow) continue;
        scalar_t* du = out_u + y * W;
        for (int64_t xi = 0; xi < W; ++xi) {
          const uint32_t flags = trow[xi].flags;
          du[xi] = acc_u[xi] * scalar_t((flags & kGradX) ? 1 : 0);
          du[plane + xi] = acc_v[xi] * scalar_t((flags & kGradY) ? 1 : 0);
        }
      }
    }
  });
  if (!kWantFlow || blocks == 1) return;
  sum_block_partials(grad_flow, partial, B, H, W, blocks);
}

// warp_backward_kernel with each task's channels interleaved: the task regroups its block of x
// (for grad_flow) into an (H, W, G) image, each grad row as it reaches it, and scatters grad_x
// into an (H, W, G) sum that it ungroups into its planes at the end. Pixels, taps and channels
// are visited in the planar kernel's order, so every sum is formed in the same order.
template <typename scalar_t, bool kWantX, bool kWantFlow>
void warp_backward_grouped_kernel(const scalar_t* grad, const scalar_t* x, const scalar_t* flow,
                                  scalar_t* grad_x, scalar_t* grad_flow, scalar_t* partial,
                                  int64_t B, int64_t C, int64_t H, int64_t W, bool border) {
  const int64_t plane = H * W;
  const int64_t blocks = (C + kGroup - 1) / kGroup;
  const auto taps = batch_taps(flow, B, H, W, border, static_cast<int64_t*>(nullptr));
  at::parallel_for(0, B * blocks, 1, [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> image(kWantFlow ? plane * kGroup : 0);
    std::vector<scalar_t> sums(kWantX ? plane * kGroup : 0);
    std::vector<scalar_t> grad_row(W * kGroup);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / blocks, block = task % blocks;
      const int64_t c_begin = block * kGroup;
      const int64_t channels = std::min(kGroup, C - c_begin);
      const scalar_t* x_planes = x + (b * C + c_begin) * plane;
      const scalar_t* grad_planes = grad + (b * C + c_begin) * plane;
      if constexpr (kWantFlow) {
        for (int64_t y = 0; y < H; ++y) {
          group_row(x_planes + y * W, plane, channels, W, image.data() + y * W * kGroup);
        }
      }
      if constexpr (kWantX) std::fill(sums.begin(), sums.end(), scalar_t(0));
      scalar_t* out_u = !kWantFlow    ? nullptr
                        : blocks == 1 ? grad_flow + b * 2 * plane
                                      : partial + (block * B + b) * 2 * plane;
      for (int64_t y = 0; y < H; ++y) {
        const Tap<scalar_t>* trow = taps.get() + b * plane + y * W;
        group_row(grad_planes + y * W, plane, channels, W, grad_row.data());
        for (int64_t xi = 0; xi < W; ++xi) {
          const auto& t = trow[xi];
          const uint32_t inside = t.flags & kAllInside;
          scalar_t acc_u = 0, acc_v = 0;
          if (inside != 0) {
            using V = GroupVec<scalar_t>;
            const scalar_t fx = t.fx, fy = t.fy, wx0 = 1 - fx, wy0 = 1 - fy;
            const scalar_t w[4] = {wy0 * wx0, wy0 * fx, fy * wx0, fy * fx};
            const int64_t at[4] = {t.base * kGroup, (t.base + 1) * kGroup, (t.base + W) * kGroup,
                                   (t.base + W + 1) * kGroup};
            const V gv = load_group(grad_row.data() + xi * kGroup);
            V s[4];
            for (int tap = 0; tap < 4; ++tap) {
              const bool in = inside >> tap & 1;
              if constexpr (kWantX) {
                if (in) {
                  scalar_t* d = sums.data() + at[tap];
                  store_group(d, load_group(d) + w[tap] * gv);
                }
              }
              if constexpr (kWantFlow) s[tap] = in ? load_group(image.data() + at[tap]) : V{};
            }
            if constexpr (kWantFlow) {
              const V term_u = gv * (wy0 * (s[1] - s[0]) + fy * (s[3] - s[2]));
              const V term_v = gv * (wx0 * (s[2] - s[0]) + fx * (s[3] - s[1]));
              for (int64_t k = 0; k < channels; ++k) acc_u += term_u[k], acc_v += term_v[k];
            }
          }
          if constexpr (kWantFlow) {
            scalar_t* du = out_u + y * W + xi;
            du[0] = acc_u * scalar_t((t.flags & kGradX) ? 1 : 0);
            du[plane] = acc_v * scalar_t((t.flags & kGradY) ? 1 : 0);
          }
        }
      }
      if constexpr (kWantX) {
        for (int64_t y = 0; y < H; ++y) {
          ungroup_row(sums.data() + y * W * kGroup, channels, W,
                      grad_x + (b * C + c_begin) * plane + y * W, plane);
        }
      }
    }
  });
  if (!kWantFlow || blocks == 1) return;
  sum_block_partials(grad_flow, partial, B, H, W, blocks);
}

// The backward kernel of the layout asked for, computing exactly the gradients asked for (at
// least one of them).
template <typename scalar_t, bool kWantX, bool kWantFlow>
void warp_backward_layout(bool grouped, const scalar_t* grad, const scalar_t* x,
                          const scalar_t* flow, scalar_t* grad_x, scalar_t* grad_flow,
                          scalar_t* partial, int64_t B, int64_t C, int64_t H, int64_t W,
                          bool border) {
  if (grouped) {
    warp_backward_grouped_kernel<scalar_t, kWantX, kWantFlow>(grad, x, flow, grad_x, grad_flow,
                                                              partial, B, C, H, W, border);
  } else {
    warp_backward_kernel<scalar_t, kWantX, kWantFlow>(grad, x, flow, grad_x, grad_flow, partial, B,
                                                      C, H, W, border);
  }
}

template <typename scalar_t>
void warp_backward(bool grouped, const scalar_t* grad, const scalar_t* x, const scalar_t* flow,
                   scalar_t* grad_x, scalar_t* grad_flow, scalar_t* partial, int64_t B, int64_t C,
                   int64_t H, int64_t W, bool border, bool need_x, bool need_flow) {
  if (need_x && need_flow) {
    warp_backward_layout<scalar_t, true, true>(grouped, grad, x, flow, grad_x, grad_flow, partial,
                                               B, C, H, W, border);
  } else if (need_x) {
    warp_backward_layout<scalar_t, true, false>(grouped, grad, x, flow, grad_x, grad_flow, partial,
                                                B, C, H, W, border);
  } else {
    warp_backward_layout<scalar_t, false, true>(grouped, grad, x, flow, grad_x, grad_flow, partial,
                                                B, C, H, W, border);
  }
}

// The forward kernel of the layout asked for.
template <typename image_t>
void warp_forward(bool grouped, const image_t* x, const at::opmath_type<image_t>* flow,
                  image_t* out, int64_t B, int64_t C, int64_t H, int64_t W, bool border) {
  if (grouped) {
    warp_forward_grouped_kernel(x, flow, out, B, C, H, W, border);
  } else {
    warp_forward_kernel(x, flow, out, B, C, H, W, border);
  }
}

#pragma GCC diagnostic pop
