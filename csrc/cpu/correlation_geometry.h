// Shapes and index arithmetic of the correlation cost volume, shared by its kernel variants.
#pragma once

#include <cstdint>

namespace flowdepth_ops {

constexpr int64_t kChannelBlock = 4;

struct CorrelationGeometry {
  int64_t batch, channels, height, width;
  int64_t max_displacement, dilation_patch;
  int64_t size() const { return 2 * max_displacement + 1; }
  int64_t reach() const { return max_displacement * dilation_patch; }
  int64_t padded_width() const { return width + 2 * reach(); }
  int64_t plane() const { return height * width; }
  // Offset into a padded row of the sample that displacement column j reads for x = 0.
  int64_t column_offset(int64_t j) const {
    return reach() + (j - max_displacement) * dilation_patch;
  }
  int64_t row_shift(int64_t i) const { return (i - max_displacement) * dilation_patch; }
  // A key unique per (sample b, row y) for y in [-reach, height + reach), consecutive in y: the
  // row caches' slot keys.
  int64_t row_key(int64_t b, int64_t y) const { return b * (height + 2 * reach()) + y + reach(); }
};

// Where a cost volume keeps entry (b, i*D + j, y, x): the NCHW tensor (B, D*D, H, W) the ops
// return (`planes`), or a (B, H, D*D, W) block per sample (`rows`), in which the D*D rows of one
// image row are contiguous. The dual-head forward saves its feature cost by rows, so the backward,
// which reads all of an image row's displacements at once, streams it instead of reading D*D
// rows a plane apart.
struct CostLayout {
  int64_t batch, displacement, row;
  static CostLayout planes(const CorrelationGeometry& g) {
    return {g.size() * g.size() * g.plane(), g.plane(), g.width};
  }
  static CostLayout rows(const CorrelationGeometry& g) {
    return {g.size() * g.size() * g.plane(), g.width, g.size() * g.size() * g.width};
  }
  int64_t offset(int64_t b, int64_t d, int64_t y) const {
    return b * batch + d * displacement + y * row;
  }
};

// A cost volume the gradient kernels recompute row by row instead of reading a saved tensor:
// corr(first, second)[b, i*D + j, y, x] = (1/channels) sum_k first[b, k, y, x] *
// second[b, k, y + dy_i, x + dx_j]. Worth it for few channels (the dual-head masks, K = 2), where
// a saved volume would cost more memory traffic than the multiply-adds it spares. `used` says
// whether a term has one: with zero channels (no mask heads) the operands' pointers may be null
// and the cost is 0, which must still weigh the gradient.
template <typename scalar_t>
struct RecomputedCost {
  const scalar_t* first = nullptr;
  const scalar_t* second = nullptr;
  int64_t channels = 0;
  bool used = false;
};

// One term of the correlation gradients: the gradients of sum(grad * weight * corr(first,
// second)) with respect to `first` (into grad_first) and `second` (into grad_second), `channels`
// planes per sample each. The weight is `weight` (null, or a cost volume laid out by rows) or, when
// `recomputed.first` is set, that cost volume recomputed from its operands. The plain correlation
// has one term; the dual-head one two (features weighted by the mask cost, masks by the feature
// cost), which the gradient kernel computes from one read of grad.
template <typename scalar_t>
struct GradientTerm {
  const scalar_t* weight;
  const scalar_t* first;
  const scalar_t* second;
  scalar_t* grad_first;
  scalar_t* grad_second;
  int64_t channels;
  RecomputedCost<scalar_t> recomputed = {};
};

}  // namespace flowdepth_ops
