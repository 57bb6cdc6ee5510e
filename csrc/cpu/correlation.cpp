// PWC-Net cost volume on the CPU: forward and backward kernels.
//
// out[b, i*D + j, y, x] = (1/C) sum_c f1[b, c, y, x] * f2[b, c, y + dy_i, x + dx_j]
// with dy_i = (i - md) * dp, dx_j = (j - md) * dp and f2 zero outside the image.
//
// Every pass is parallel over (batch x rows) and each task owns whole output rows, so the
// sums are taken in one fixed order whatever the thread count (bitwise-identical results).
// f2 rows are copied into a zero-padded row buffer so the inner loops run over the full,
// contiguous W axis without bounds checks and vectorise; out-of-image f2 samples are real
// zeros, so NaN/Inf in f1 propagate exactly as in the padded reference.
#include <torch/library.h>

#include <vector>

#include "common.h"

namespace flowdepth_ops {
namespace {

constexpr int64_t kChannelBlock = 4;

struct CorrelationGeometry {
  int64_t batch, channels, height, width;
  int64_t max_displacement, dilation_patch;
  int64_t size() const { return 2 * max_displacement + 1; }
  int64_t reach() const { return max_displacement * dilation_patch; }
  int64_t padded_width() const { return width + 2 * reach(); }
  int64_t plane() const { return height * width; }
  // Offset into a padded row of the sample that displacement column j reads for x = 0.
  int64_t column_offset(int64_t j) const { return reach() + (j - max_displacement) * dilation_patch; }
  int64_t row_shift(int64_t i) const { return (i - max_displacement) * dilation_patch; }
};

CorrelationGeometry check_correlation_args(const at::Tensor& f1, const at::Tensor& f2,
                                           int64_t max_displacement, int64_t dilation_patch) {
  check_nchw(f1, "f1");
  check_nchw(f2, "f2");
  check_same_dtype(f1, "f1", f2, "f2");
  check_same_shape(f1, "f1", f2, "f2");
  TORCH_CHECK_VALUE(max_displacement >= 0, "max_displacement must be >= 0, got ",
                    max_displacement);
  TORCH_CHECK_VALUE(dilation_patch >= 1, "dilation_patch must be >= 1, got ", dilation_patch);
  TORCH_CHECK_VALUE(max_displacement <= (1 << 12) && dilation_patch <= (1 << 16),
                    "max_displacement (", max_displacement, ") and dilation_patch (",
                    dilation_patch, ") are too large");
  return {f1.size(0), f1.size(1), f1.size(2), f1.size(3), max_displacement, dilation_patch};
}

// Copies `row` (length W) into the middle of `padded`, or zeros when `row` is null.
template <typename scalar_t>
void fill_padded_row(scalar_t* padded, const scalar_t* row, const CorrelationGeometry& g) {
  std::fill(padded, padded + g.padded_width(), scalar_t(0));
  if (row != nullptr) std::copy(row, row + g.width, padded + g.reach());
}

// dst[x] += sum_j term(j, x) for x in [0, W), j in [0, D): x in chunks of kLanes held in
// registers across the D terms (one load/store of dst per chunk instead of per term).
constexpr int64_t kLanes = 16;

template <typename scalar_t, typename Term>
inline void accumulate_displacements(scalar_t* dst, int64_t W, int64_t D, const Term& term) {
  int64_t x0 = 0;
  for (; x0 + kLanes <= W; x0 += kLanes) {
    scalar_t sum[kLanes];
    for (int64_t k = 0; k < kLanes; ++k) sum[k] = dst[x0 + k];
    for (int64_t j = 0; j < D; ++j) {
      for (int64_t k = 0; k < kLanes; ++k) sum[k] += term(j, x0 + k);
    }
    for (int64_t k = 0; k < kLanes; ++k) dst[x0 + k] = sum[k];
  }
  for (int64_t x = x0; x < W; ++x) {
    scalar_t sum = dst[x];
    for (int64_t j = 0; j < D; ++j) sum += term(j, x);
    dst[x] = sum;
  }
}

template <typename scalar_t>
void correlation_forward_kernel(const scalar_t* f1, const scalar_t* f2, scalar_t* out,
                                const CorrelationGeometry& g) {
  const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
  const int64_t PW = g.padded_width();
  const scalar_t norm = scalar_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * C * W);
  at::parallel_for(0, g.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> acc(D * W);
    std::vector<scalar_t> padded(kChannelBlock * PW);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const scalar_t* f1b = f1 + b * C * g.plane();
      const scalar_t* f2b = f2 + b * C * g.plane();
      scalar_t* outb = out + b * D * D * g.plane();
      for (int64_t i = 0; i < D; ++i) {
        const int64_t y2 = y + g.row_shift(i);
        const bool inside = y2 >= 0 && y2 < H;
        std::fill(acc.begin(), acc.end(), scalar_t(0));
        for (int64_t c0 = 0; c0 < C; c0 += kChannelBlock) {
          const int64_t nc = std::min(kChannelBlock, C - c0);
          for (int64_t k = 0; k < nc; ++k) {
            const scalar_t* src = inside ? f2b + (c0 + k) * g.plane() + y2 * W : nullptr;
            fill_padded_row(padded.data() + k * PW, src, g);
          }
          const scalar_t* a0 = f1b + c0 * g.plane() + y * W;
          for (int64_t j = 0; j < D; ++j) {
            scalar_t* __restrict__ accj = acc.data() + j * W;
            const scalar_t* s0 = padded.data() + g.column_offset(j);
            if (nc == kChannelBlock) {
              const scalar_t* a1 = a0 + g.plane();
              const scalar_t* a2 = a1 + g.plane();
              const scalar_t* a3 = a2 + g.plane();
              const scalar_t* s1 = s0 + PW;
              const scalar_t* s2 = s1 + PW;
              const scalar_t* s3 = s2 + PW;
              for (int64_t x = 0; x < W; ++x) {
                accj[x] += a0[x] * s0[x] + a1[x] * s1[x] + a2[x] * s2[x] + a3[x] * s3[x];
              }
            } else {
              for (int64_t k = 0; k < nc; ++k) {
                const scalar_t* ak = a0 + k * g.plane();
                const scalar_t* sk = s0 + k * PW;
                for (int64_t x = 0; x < W; ++x) accj[x] += ak[x] * sk[x];
              }
            }
          }
        }
        for (int64_t j = 0; j < D; ++j) {
          scalar_t* dst = outb + (i * D + j) * g.plane() + y * W;
          const scalar_t* accj = acc.data() + j * W;
          for (int64_t x = 0; x < W; ++x) dst[x] = accj[x] / norm;
        }
      }
    }
  });
}

// grad_f1[b, c, y, x] = (1/C) sum_{i,j} grad[b, i*D+j, y, x] * f2[b, c, y + dy_i, x + dx_j]
template <typename scalar_t>
void correlation_grad_f1_kernel(const scalar_t* grad, const scalar_t* f2, scalar_t* grad_f1,
                                const CorrelationGeometry& g) {
  const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
  const scalar_t norm = scalar_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * C * W);
  at::parallel_for(0, g.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> padded(g.padded_width());
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const scalar_t* gb = grad + b * D * D * g.plane() + y * W;
      const scalar_t* f2b = f2 + b * C * g.plane();
      scalar_t* gf1b = grad_f1 + b * C * g.plane() + y * W;
      for (int64_t c = 0; c < C; ++c) std::fill(gf1b + c * g.plane(), gf1b + c * g.plane() + W, 0);
      for (int64_t i = 0; i < D; ++i) {
        const int64_t y2 = y + g.row_shift(i);
        const bool inside = y2 >= 0 && y2 < H;
        for (int64_t c = 0; c < C; ++c) {
          fill_padded_row(padded.data(), inside ? f2b + c * g.plane() + y2 * W : nullptr, g);
          scalar_t* dst = gf1b + c * g.plane();
          accumulate_displacements(dst, W, D, [&](int64_t j, int64_t x) {
            return gb[(i * D + j) * g.plane() + x] * padded[g.column_offset(j) + x];
          });
        }
      }
      for (int64_t c = 0; c < C; ++c) {
        scalar_t* dst = gf1b + c * g.plane();
        for (int64_t x = 0; x < W; ++x) dst[x] /= norm;
      }
    }
  });
}

// grad_f2[b, c, y2, x2] = (1/C) sum_{i,j} grad[b, i*D+j, y, x] * f1[b, c, y, x]
// with (y, x) = (y2 - dy_i, x2 - dx_j) inside the image. Gathered per output row of grad_f2.
template <typename scalar_t>
void correlation_grad_f2_kernel(const scalar_t* grad, const scalar_t* f1, scalar_t* grad_f2,
                                const CorrelationGeometry& g) {
  const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
  const int64_t PW = g.padded_width(), R = g.reach();
  const scalar_t norm = scalar_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * C * W);
  at::parallel_for(0, g.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> grad_rows(D * PW);
    std::vector<scalar_t> f1_row(PW);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y2 = row % H;
      const scalar_t* gb = grad + b * D * D * g.plane();
      const scalar_t* f1b = f1 + b * C * g.plane();
      scalar_t* gf2b = grad_f2 + b * C * g.plane() + y2 * W;
      for (int64_t c = 0; c < C; ++c) std::fill(gf2b + c * g.plane(), gf2b + c * g.plane() + W, 0);
      for (int64_t i = 0; i < D; ++i) {
        const int64_t y = y2 - g.row_shift(i);
        if (y < 0 || y >= H) continue;
        for (int64_t j = 0; j < D; ++j) {
          fill_padded_row(grad_rows.data() + j * PW, gb + (i * D + j) * g.plane() + y * W, g);
        }
        for (int64_t c = 0; c < C; ++c) {
          fill_padded_row(f1_row.data(), f1b + c * g.plane() + y * W, g);
          scalar_t* dst = gf2b + c * g.plane();
          // x = x2 - dx_j sits at padded index R + x = x2 + (2R - column_offset(j)).
          accumulate_displacements(dst, W, D, [&](int64_t j, int64_t x2) {
            const int64_t p = x2 + 2 * R - g.column_offset(j);
            return grad_rows[j * PW + p] * f1_row[p];
          });
        }
      }
      for (int64_t c = 0; c < C; ++c) {
        scalar_t* dst = gf2b + c * g.plane();
        for (int64_t x = 0; x < W; ++x) dst[x] /= norm;
      }
    }
  });
}

at::Tensor correlation_forward_cpu(const at::Tensor& f1, const at::Tensor& f2,
                                   int64_t max_displacement, int64_t dilation_patch) {
  const auto g = check_correlation_args(f1, f2, max_displacement, dilation_patch);
  const auto a = f1.contiguous();
  const auto b = f2.contiguous();
  auto out = at::empty({g.batch, g.size() * g.size(), g.height, g.width}, f1.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "correlation_forward_cpu", [&] {
    correlation_forward_kernel<scalar_t>(a.const_data_ptr<scalar_t>(),
                                         b.const_data_ptr<scalar_t>(),
                                         out.mutable_data_ptr<scalar_t>(), g);
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> correlation_backward_cpu(const at::Tensor& grad_output,
                                                            const at::Tensor& f1,
                                                            const at::Tensor& f2,
                                                            int64_t max_displacement,
                                                            int64_t dilation_patch) {
  const auto g = check_correlation_args(f1, f2, max_displacement, dilation_patch);
  check_nchw(grad_output, "grad_output");
  check_same_dtype(f1, "f1", grad_output, "grad_output");
  TORCH_CHECK_VALUE(grad_output.sizes() == at::IntArrayRef({g.batch, g.size() * g.size(),
                                                            g.height, g.width}),
                    "grad_output must have shape (B, D*D, H, W) = (", g.batch, ", ",
                    g.size() * g.size(), ", ", g.height, ", ", g.width, "), got ",
                    grad_output.sizes());
  const auto go = grad_output.contiguous();
  const auto a = f1.contiguous();
  const auto b = f2.contiguous();
  auto grad_f1 = at::empty(a.sizes(), a.options());
  auto grad_f2 = at::empty(b.sizes(), b.options());
  if (grad_f1.numel() == 0) return {grad_f1, grad_f2};
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "correlation_backward_cpu", [&] {
    correlation_grad_f1_kernel<scalar_t>(go.const_data_ptr<scalar_t>(),
                                         b.const_data_ptr<scalar_t>(),
                                         grad_f1.mutable_data_ptr<scalar_t>(), g);
    correlation_grad_f2_kernel<scalar_t>(go.const_data_ptr<scalar_t>(),
                                         a.const_data_ptr<scalar_t>(),
                                         grad_f2.mutable_data_ptr<scalar_t>(), g);
  });
  return {grad_f1, grad_f2};
}

}  // namespace

TORCH_LIBRARY_IMPL(flowdepth_ops, CPU, m) {
  m.impl("correlation_forward", &correlation_forward_cpu);
  m.impl("correlation_backward", &correlation_backward_cpu);
}

}  // namespace flowdepth_ops
