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

#include <type_traits>
#include <vector>

#include <ATen/OpMathType.h>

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
                                           int64_t max_displacement, int64_t dilation_patch,
                                           bool allow_bfloat16 = true) {
  check_nchw(f1, "f1", allow_bfloat16);
  check_nchw(f2, "f2", allow_bfloat16);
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
template <typename acc_t, typename scalar_t>
void fill_padded_row(acc_t* padded, const scalar_t* row, const CorrelationGeometry& g) {
  std::fill(padded, padded + g.padded_width(), acc_t(0));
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

// acc[j*W + x] += sum_{c < C} a[c][x] * f2[b, c, y + dy_i, x + dx_j] for one output row y and
// one displacement row i. `a` holds the C rows of f1 at y (already in acc_t). Channels are taken
// kChannelBlock at a time in a fixed order, so the sum order never depends on threading.
template <typename scalar_t, typename acc_t>
struct RowCorrelator {
  const CorrelationGeometry& g;
  std::vector<acc_t> padded;  // kChannelBlock zero-padded f2 rows

  explicit RowCorrelator(const CorrelationGeometry& geometry)
      : g(geometry), padded(kChannelBlock * geometry.padded_width()) {}

  void accumulate(acc_t* acc, const acc_t* const* a, const scalar_t* f2b, int64_t y,
                  int64_t i) {
    const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
    const int64_t PW = g.padded_width();
    const int64_t y2 = y + g.row_shift(i);
    if (y2 < 0 || y2 >= H) {
      // Every f2 sample is a padding zero: the sums are 0, or NaN where an f1 value is not
      // finite (as in the zero-padded reference), the same for all D displacements.
      for (int64_t x = 0; x < W; ++x) {
        acc_t z = acc_t(0);
        for (int64_t c = 0; c < C; ++c) z += a[c][x] * acc_t(0);
        for (int64_t j = 0; j < D; ++j) acc[j * W + x] += z;
      }
      return;
    }
    for (int64_t c0 = 0; c0 < C; c0 += kChannelBlock) {
      const int64_t nc = std::min(kChannelBlock, C - c0);
      for (int64_t k = 0; k < nc; ++k) {
        fill_padded_row(padded.data() + k * PW, f2b + (c0 + k) * g.plane() + y2 * W, g);
      }
      for (int64_t j = 0; j < D; ++j) {
        acc_t* __restrict__ accj = acc + j * W;
        const acc_t* s0 = padded.data() + g.column_offset(j);
        if (nc == kChannelBlock) {
          const acc_t* a0 = a[c0];
          const acc_t* a1 = a[c0 + 1];
          const acc_t* a2 = a[c0 + 2];
          const acc_t* a3 = a[c0 + 3];
          const acc_t* s1 = s0 + PW;
          const acc_t* s2 = s1 + PW;
          const acc_t* s3 = s2 + PW;
          for (int64_t x = 0; x < W; ++x) {
            accj[x] += a0[x] * s0[x] + a1[x] * s1[x] + a2[x] * s2[x] + a3[x] * s3[x];
          }
        } else {
          for (int64_t k = 0; k < nc; ++k) {
            const acc_t* ak = a[c0 + k];
            const acc_t* sk = s0 + k * PW;
            for (int64_t x = 0; x < W; ++x) accj[x] += ak[x] * sk[x];
          }
        }
      }
    }
  }
};

// Pointers to the C rows of f1 at row y, as acc_t: straight into f1 when scalar_t is acc_t,
// else converted into `storage` (bfloat16 -> float32 accumulation).
template <typename scalar_t, typename acc_t>
void f1_rows(const scalar_t* f1b, int64_t y, const CorrelationGeometry& g,
             std::vector<acc_t>& storage, std::vector<const acc_t*>& rows) {
  const int64_t C = g.channels, W = g.width;
  rows.resize(C);
  if constexpr (std::is_same_v<scalar_t, acc_t>) {
    for (int64_t c = 0; c < C; ++c) rows[c] = f1b + c * g.plane() + y * W;
  } else {
    storage.resize(C * W);
    for (int64_t c = 0; c < C; ++c) {
      const scalar_t* src = f1b + c * g.plane() + y * W;
      std::copy(src, src + W, storage.data() + c * W);
      rows[c] = storage.data() + c * W;
    }
  }
}

template <typename scalar_t>
void correlation_forward_kernel(const scalar_t* f1, const scalar_t* f2, scalar_t* out,
                                const CorrelationGeometry& g) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t D = g.size(), W = g.width, H = g.height, C = g.channels;
  const acc_t norm = acc_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * C * W);
  at::parallel_for(0, g.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    RowCorrelator<scalar_t, acc_t> correlator(g);
    std::vector<acc_t> acc(D * W), a_storage;
    std::vector<const acc_t*> a;
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      f1_rows(f1 + b * C * g.plane(), y, g, a_storage, a);
      const scalar_t* f2b = f2 + b * C * g.plane();
      scalar_t* outb = out + b * D * D * g.plane();
      for (int64_t i = 0; i < D; ++i) {
        std::fill(acc.begin(), acc.end(), acc_t(0));
        correlator.accumulate(acc.data(), a.data(), f2b, y, i);
        for (int64_t j = 0; j < D; ++j) {
          scalar_t* dst = outb + (i * D + j) * g.plane() + y * W;
          const acc_t* accj = acc.data() + j * W;
          for (int64_t x = 0; x < W; ++x) dst[x] = scalar_t(accj[x] / norm);
        }
      }
    }
  });
}

// Fused dual-head cost volume (DESIGN 2.4): out = corr(f1, f2) * corr(m1, m2), each averaged
// over its own channels, in one pass over rows; `feature_cost` (may be null) receives corr(f1, f2)
// for the backward. Never forms the K*C product channels.
template <typename scalar_t>
void dual_head_correlation_kernel(const scalar_t* f1, const scalar_t* m1, const scalar_t* f2,
                                  const scalar_t* m2, scalar_t* out, scalar_t* feature_cost,
                                  const CorrelationGeometry& gf, const CorrelationGeometry& gm) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t D = gf.size(), W = gf.width, H = gf.height, C = gf.channels, K = gm.channels;
  const acc_t norm = acc_t(std::max<int64_t>(C, 1)) * acc_t(std::max<int64_t>(K, 1));
  const acc_t feature_norm = acc_t(std::max<int64_t>(C, 1));
  const int64_t work = std::max<int64_t>(1, D * D * (C + K) * W);
  at::parallel_for(0, gf.batch * H, row_grain(work), [&](int64_t begin, int64_t end) {
    RowCorrelator<scalar_t, acc_t> features(gf), masks(gm);
    std::vector<acc_t> acc_f(D * W), acc_m(D * W), fs, ms;
    std::vector<const acc_t*> a, am;
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      f1_rows(f1 + b * C * gf.plane(), y, gf, fs, a);
      f1_rows(m1 + b * K * gm.plane(), y, gm, ms, am);
      for (int64_t i = 0; i < D; ++i) {
        std::fill(acc_f.begin(), acc_f.end(), acc_t(0));
        std::fill(acc_m.begin(), acc_m.end(), acc_t(0));
        features.accumulate(acc_f.data(), a.data(), f2 + b * C * gf.plane(), y, i);
        masks.accumulate(acc_m.data(), am.data(), m2 + b * K * gm.plane(), y, i);
        for (int64_t j = 0; j < D; ++j) {
          const int64_t offset = (b * D * D + i * D + j) * gf.plane() + y * W;
          const acc_t* fj = acc_f.data() + j * W;
          const acc_t* mj = acc_m.data() + j * W;
          scalar_t* dst = out + offset;
          for (int64_t x = 0; x < W; ++x) dst[x] = scalar_t(fj[x] * mj[x] / norm);
          if (feature_cost != nullptr) {
            scalar_t* fc = feature_cost + offset;
            for (int64_t x = 0; x < W; ++x) fc[x] = scalar_t(fj[x] / feature_norm);
          }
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
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, f1.scalar_type(), "correlation_forward_cpu", [&] {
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
  check_nchw(grad_output, "grad_output", true);
  check_same_dtype(f1, "f1", grad_output, "grad_output");
  TORCH_CHECK_VALUE(grad_output.sizes() == at::IntArrayRef({g.batch, g.size() * g.size(),
                                                            g.height, g.width}),
                    "grad_output must have shape (B, D*D, H, W) = (", g.batch, ", ",
                    g.size() * g.size(), ", ", g.height, ", ", g.width, "), got ",
                    grad_output.sizes());
  if (f1.scalar_type() == at::kBFloat16) {
    // float32 accumulation: run the float32 kernels on converted copies (the inputs are half
    // the size of their float32 copies, so this stays within the memory of a float32 call).
    auto [grad_f1, grad_f2] =
        correlation_backward_cpu(grad_output.to(at::kFloat), f1.to(at::kFloat),
                                 f2.to(at::kFloat), max_displacement, dilation_patch);
    return {grad_f1.to(at::kBFloat16), grad_f2.to(at::kBFloat16)};
  }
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

// (out, feature_cost): out = corr(f1, f2) * corr(m1, m2); feature_cost = corr(f1, f2) when
// keep_feature_cost (the backward needs it), else an empty tensor.
std::tuple<at::Tensor, at::Tensor> dual_head_correlation_forward_cpu(
    const at::Tensor& f1, const at::Tensor& m1, const at::Tensor& f2, const at::Tensor& m2,
    int64_t max_displacement, int64_t dilation_patch, bool keep_feature_cost) {
  const auto gf = check_correlation_args(f1, f2, max_displacement, dilation_patch, false);
  const auto gm = check_correlation_args(m1, m2, max_displacement, dilation_patch, false);
  check_same_dtype(f1, "f1", m1, "m1");
  check_same_batch_and_space(f1, "f1", m1, "m1");
  const auto a = f1.contiguous(), b = f2.contiguous();
  const auto ma = m1.contiguous(), mb = m2.contiguous();
  const std::vector<int64_t> shape{gf.batch, gf.size() * gf.size(), gf.height, gf.width};
  auto out = at::empty(shape, f1.options());
  auto feature_cost = keep_feature_cost ? at::empty(shape, f1.options()) : at::empty({0}, f1.options());
  if (out.numel() == 0) return {out, feature_cost};
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "dual_head_correlation_forward_cpu", [&] {
    dual_head_correlation_kernel<scalar_t>(
        a.const_data_ptr<scalar_t>(), ma.const_data_ptr<scalar_t>(), b.const_data_ptr<scalar_t>(),
        mb.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(),
        keep_feature_cost ? feature_cost.mutable_data_ptr<scalar_t>() : nullptr, gf, gm);
  });
  return {out, feature_cost};
}

}  // namespace

TORCH_LIBRARY_IMPL(flowdepth_ops, CPU, m) {
  m.impl("correlation_forward", &correlation_forward_cpu);
  m.impl("correlation_backward", &correlation_backward_cpu);
  m.impl("dual_head_correlation_forward", &dual_head_correlation_forward_cpu);
}

}  // namespace flowdepth_ops
