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
};

// A cost volume the gradient kernels recompute row by row instead of reading a saved tensor:
// corr(first, second)[b, i*D + j, y, x] = (1/channels) sum_k first[b, k, y, x] *
// second[b, k, y + dy_i, x + dx_j]. Worth it for few channels (the dual-head masks, K = 2), where
// a saved volume would cost more memory traffic than the multiply-adds it spares.
template <typename scalar_t>
struct RecomputedCost {
  const scalar_t* first = nullptr;
  const scalar_t* second = nullptr;
  int64_t channels = 0;
};

// One term of a correlation gradient, the gradient of sum(grad * weight * corr(a, b)) / channels
// with respect to one operand: `other` is the other operand and `out` receives the gradient
// (`channels` planes per sample each). The weight is `weight` (null, or a tensor of grad's
// shape) or, when `recomputed.first` is set, that cost volume recomputed from its operands. The
// plain correlation has one term per gradient kernel; the dual-head one two (features weighted
// by the mask cost, masks by the feature cost), which the kernels compute from one read of grad.
template <typename scalar_t>
struct GradientTerm {
  const scalar_t* weight;
  const scalar_t* other;
  scalar_t* out;
  int64_t channels;
  RecomputedCost<scalar_t> recomputed = {};
};

}  // namespace flowdepth_ops
