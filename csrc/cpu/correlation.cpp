// PWC-Net cost volume on the CPU: forward and backward kernels.
//
// out[b, i*D + j, y, x] = (1/C) sum_c f1[b, c, y, x] * f2[b, c, y + dy_i, x + dx_j]
// with dy_i = (i - md) * dp, dx_j = (j - md) * dp and f2 zero outside the image.
//
// Every pass is parallel over (batch x rows) and each task owns whole output rows, so the
// sums are taken in one fixed order whatever the thread count (bitwise-identical results).
// The kernels (correlation_kernels.inc) read f2 through zero-padded row buffers, so the inner
// loops run over contiguous lane chunks of the W axis without bounds checks and vectorise;
// out-of-image f2 samples are real zeros, so NaN/Inf in f1 propagate exactly as in the padded
// reference. bfloat16 inputs (the plain and the dual-head cost volume) are summed in float32 and
// each output is rounded once; their backward runs the float32 kernels on float32 copies.

// Everything correlation_kernels.inc includes comes first, outside the ISA namespaces below.
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <string>
#include <type_traits>
#include <vector>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>  // the non-temporal stores of write_cost_lanes
#endif

#include "common.h"
#include "correlation_geometry.h"
#include "isa.h"

namespace flowdepth_ops {
namespace {

namespace generic {
#define FLOWDEPTH_OPS_VECTOR_BYTES 16
#include "correlation_kernels.inc"
}  // namespace generic

#ifdef FLOWDEPTH_OPS_HAVE_X86_VARIANTS
#pragma GCC push_options
#pragma GCC target("avx2,fma")
namespace avx2 {
#define FLOWDEPTH_OPS_VECTOR_BYTES 32
#include "correlation_kernels.inc"
}  // namespace avx2
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx512f,avx512vl,avx512bw,avx512dq,avx2,fma")
namespace avx512 {
#define FLOWDEPTH_OPS_VECTOR_BYTES 64
#include "correlation_kernels.inc"
}  // namespace avx512
#pragma GCC pop_options
#endif

CorrelationGeometry check_correlation_args(const at::Tensor& f1, const at::Tensor& f2,
                                           int64_t max_displacement, int64_t dilation_patch) {
  check_nchw(f1, "f1", true);
  check_nchw(f2, "f2", true);
  check_same_dtype(f2, "f2", f1, "f1");
  check_same_shape(f2, "f2", f1, "f1");
  TORCH_CHECK_VALUE(max_displacement >= 0, "max_displacement must be >= 0, got ", max_displacement);
  TORCH_CHECK_VALUE(dilation_patch >= 1, "dilation_patch must be >= 1, got ", dilation_patch);
  TORCH_CHECK_VALUE(max_displacement <= (1 << 12) && dilation_patch <= (1 << 16),
                    "max_displacement (", max_displacement, ") and dilation_patch (",
                    dilation_patch, ") are too large");
  return {f1.size(0), f1.size(1), f1.size(2), f1.size(3), max_displacement, dilation_patch};
}

// Checks that `t` has the cost-volume shape (B, D*D, H, W) of `g`.
void check_cost_volume_shape(const at::Tensor& t, const char* name, const CorrelationGeometry& g) {
  TORCH_CHECK_VALUE(t.sizes() == at::IntArrayRef({g.batch, g.size() * g.size(), g.height, g.width}),
                    name, " must have shape (B, D*D, H, W) = (", g.batch, ", ", g.size() * g.size(),
                    ", ", g.height, ", ", g.width, "), got ", t.sizes());
}

at::Tensor correlation_forward_cpu(const at::Tensor& f1, const at::Tensor& f2,
                                   int64_t max_displacement, int64_t dilation_patch) {
  const auto g = check_correlation_args(f1, f2, max_displacement, dilation_patch);
  const auto a = f1.contiguous();
  const auto b = f2.contiguous();
  auto out = at::empty({g.batch, g.size() * g.size(), g.height, g.width}, f1.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, f1.scalar_type(), "correlation_forward_cpu", [&] {
    FLOWDEPTH_OPS_KERNEL(correlation_forward_kernel<scalar_t>, a.const_data_ptr<scalar_t>(),
                         b.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(), g,
                         CostLayout::planes(g));
  });
  return out;
}

// (grad_f1, grad_f2) of sum(grad * corr(f1, f2)) for contiguous float32/float64 tensors.
std::tuple<at::Tensor, at::Tensor> correlation_gradients(const at::Tensor& grad,
                                                         const at::Tensor& f1, const at::Tensor& f2,
                                                         const CorrelationGeometry& g) {
  auto grad_f1 = at::empty(f1.sizes(), f1.options());
  auto grad_f2 = at::empty(f2.sizes(), f2.options());
  if (grad_f1.numel() == 0) return {grad_f1, grad_f2};
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "correlation_gradients", [&] {
    const GradientTerm<scalar_t> term{nullptr,
                                      f1.const_data_ptr<scalar_t>(),
                                      f2.const_data_ptr<scalar_t>(),
                                      grad_f1.mutable_data_ptr<scalar_t>(),
                                      grad_f2.mutable_data_ptr<scalar_t>(),
                                      g.channels};
    FLOWDEPTH_OPS_KERNEL(correlation_gradients_kernel<scalar_t>, grad.const_data_ptr<scalar_t>(),
                         &term, 1, g);
  });
  return {grad_f1, grad_f2};
}

std::tuple<at::Tensor, at::Tensor> correlation_backward_cpu(const at::Tensor& grad_output,
                                                            const at::Tensor& f1,
                                                            const at::Tensor& f2,
                                                            int64_t max_displacement,
                                                            int64_t dilation_patch) {
  const auto g = check_correlation_args(f1, f2, max_displacement, dilation_patch);
  check_nchw(grad_output, "grad_output", true);
  check_same_dtype(grad_output, "grad_output", f1, "f1");
  check_cost_volume_shape(grad_output, "grad_output", g);
  if (f1.scalar_type() == at::kBFloat16) {
    // float32 accumulation: run the float32 kernels on converted copies (the inputs are half
    // the size of their float32 copies, so this stays within the memory of a float32 call).
    auto [grad_f1, grad_f2] =
        correlation_backward_cpu(grad_output.to(at::kFloat), f1.to(at::kFloat), f2.to(at::kFloat),
                                 max_displacement, dilation_patch);
    return {grad_f1.to(at::kBFloat16), grad_f2.to(at::kBFloat16)};
  }
  return correlation_gradients(grad_output.contiguous(), f1.contiguous(), f2.contiguous(), g);
}

// An uninitialised cost volume of shape (B, D*D, H, W) laid out by rows (CostLayout::rows): the
// permuted view of a contiguous (B, H, D*D, W) tensor.
at::Tensor empty_cost_by_rows(const CorrelationGeometry& g, const at::TensorOptions& options) {
  return at::empty({g.batch, g.height, g.size() * g.size(), g.width}, options)
      .permute({0, 2, 1, 3});
}

// corr(f1, f2) laid out by rows, for contiguous float32/float64 tensors.
at::Tensor feature_cost_by_rows(const at::Tensor& f1, const at::Tensor& f2,
                                const CorrelationGeometry& g) {
  auto cost = empty_cost_by_rows(g, f1.options());
  if (cost.numel() == 0) return cost;
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "feature_cost_by_rows", [&] {
    FLOWDEPTH_OPS_KERNEL(correlation_forward_kernel<scalar_t>, f1.const_data_ptr<scalar_t>(),
                         f2.const_data_ptr<scalar_t>(), cost.mutable_data_ptr<scalar_t>(), g,
                         CostLayout::rows(g));
  });
  return cost;
}

// (out, feature_cost): out = corr(f1, f2) * corr(m1, m2); feature_cost = corr(f1, f2), laid out
// by rows, when keep_feature_cost (the backward needs it), else an empty tensor.
std::tuple<at::Tensor, at::Tensor> dual_head_correlation_forward_cpu(
    const at::Tensor& f1, const at::Tensor& m1, const at::Tensor& f2, const at::Tensor& m2,
    int64_t max_displacement, int64_t dilation_patch, bool keep_feature_cost) {
  const auto gf = check_correlation_args(f1, f2, max_displacement, dilation_patch);
  const auto gm = check_correlation_args(m1, m2, max_displacement, dilation_patch);
  check_same_dtype(m1, "m1", f1, "f1");
  check_same_batch_and_space(m1, "m1", f1, "f1");
  const auto a = f1.contiguous(), b = f2.contiguous();
  const auto ma = m1.contiguous(), mb = m2.contiguous();
  const std::vector<int64_t> shape{gf.batch, gf.size() * gf.size(), gf.height, gf.width};
  auto out = at::empty(shape, f1.options());
  auto feature_cost =
      keep_feature_cost ? empty_cost_by_rows(gf, f1.options()) : at::empty({0}, f1.options());
  if (out.numel() == 0) return {out, feature_cost};
  AT_DISPATCH_FLOATING_TYPES_AND(
      at::kBFloat16, f1.scalar_type(), "dual_head_correlation_forward_cpu", [&] {
        FLOWDEPTH_OPS_KERNEL(
            dual_head_correlation_kernel<scalar_t>, a.const_data_ptr<scalar_t>(),
            ma.const_data_ptr<scalar_t>(), b.const_data_ptr<scalar_t>(),
            mb.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(),
            keep_feature_cost ? feature_cost.mutable_data_ptr<scalar_t>() : nullptr, gf, gm);
      });
  return {out, feature_cost};
}

// Gradients of dual_head_correlation: d(cf * cm) = cm * d(cf) + cf * d(cm), i.e. the correlation
// backward of (f1, f2) with the gradient weighted by the mask cost volume and that of (m1, m2)
// weighted by the feature cost volume, the weights applied as the gradient rows are read (no
// grad * cost temporaries) and all four gradients taken from one read of the gradient.
// `feature_cost` is the forward's (laid out by rows; another layout is copied), or empty to
// recompute it; the mask cost (K channels) is recomputed row by row inside the gradient kernel,
// never stored.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> dual_head_correlation_backward_cpu(
    const at::Tensor& grad_output, const at::Tensor& f1, const at::Tensor& m1, const at::Tensor& f2,
    const at::Tensor& m2, const at::Tensor& feature_cost, int64_t max_displacement,
    int64_t dilation_patch) {
  const auto gf = check_correlation_args(f1, f2, max_displacement, dilation_patch);
  const auto gm = check_correlation_args(m1, m2, max_displacement, dilation_patch);
  check_same_dtype(m1, "m1", f1, "f1");
  check_same_batch_and_space(m1, "m1", f1, "f1");
  check_nchw(grad_output, "grad_output", true);
  check_same_dtype(grad_output, "grad_output", f1, "f1");
  check_cost_volume_shape(grad_output, "grad_output", gf);
  const std::vector<int64_t> shape{gf.batch, gf.size() * gf.size(), gf.height, gf.width};
  const bool saved = feature_cost.numel() > 0;
  TORCH_CHECK_VALUE(!saved || feature_cost.sizes() == at::IntArrayRef(shape),
                    "feature_cost must be empty or have shape ", at::IntArrayRef(shape), ", got ",
                    feature_cost.sizes());
  if (f1.scalar_type() == at::kBFloat16) {
    // float32 gradients of float32 copies (the feature cost recomputed in float32), rounded once
    const auto up = [](const at::Tensor& t) { return t.to(at::kFloat); };
    auto [grad_f1, grad_m1, grad_f2, grad_m2] = dual_head_correlation_backward_cpu(
        up(grad_output), up(f1), up(m1), up(f2), up(m2),
        at::empty({0}, f1.options().dtype(at::kFloat)), max_displacement, dilation_patch);
    const auto down = [](const at::Tensor& t) { return t.to(at::kBFloat16); };
    return {down(grad_f1), down(grad_m1), down(grad_f2), down(grad_m2)};
  }
  const auto a = f1.contiguous(), b = f2.contiguous();
  const auto ma = m1.contiguous(), mb = m2.contiguous();
  auto grad_f1 = at::empty(a.sizes(), a.options()), grad_f2 = at::empty(b.sizes(), b.options());
  auto grad_m1 = at::empty(ma.sizes(), ma.options()), grad_m2 = at::empty(mb.sizes(), mb.options());
  if (grad_f1.numel() == 0 && grad_m1.numel() == 0) return {grad_f1, grad_m1, grad_f2, grad_m2};
  // By rows: a no-op for the forward's saved cost; other layouts are copied once.
  const auto feature_volume =
      saved ? feature_cost.permute({0, 2, 1, 3}).contiguous().permute({0, 2, 1, 3})
            : feature_cost_by_rows(a, b, gf);
  const auto go = grad_output.contiguous();
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "dual_head_correlation_backward_cpu", [&] {
    const RecomputedCost<scalar_t> by_mask{ma.const_data_ptr<scalar_t>(),
                                           mb.const_data_ptr<scalar_t>(), gm.channels, true};
    const GradientTerm<scalar_t> terms[] = {
        {nullptr, a.const_data_ptr<scalar_t>(), b.const_data_ptr<scalar_t>(),
         grad_f1.mutable_data_ptr<scalar_t>(), grad_f2.mutable_data_ptr<scalar_t>(), gf.channels,
         by_mask},
        {feature_volume.const_data_ptr<scalar_t>(), ma.const_data_ptr<scalar_t>(),
         mb.const_data_ptr<scalar_t>(), grad_m1.mutable_data_ptr<scalar_t>(),
         grad_m2.mutable_data_ptr<scalar_t>(), gm.channels}};
    FLOWDEPTH_OPS_KERNEL(correlation_gradients_kernel<scalar_t>, go.const_data_ptr<scalar_t>(),
                         terms, 2, gf);
  });
  return {grad_f1, grad_m1, grad_f2, grad_m2};
}

}  // namespace

TORCH_LIBRARY_IMPL(flowdepth_ops, CPU, m) {
  m.impl("correlation_forward", &correlation_forward_cpu);
  m.impl("correlation_backward", &correlation_backward_cpu);
  m.impl("dual_head_correlation_forward", &dual_head_correlation_forward_cpu);
  m.impl("dual_head_correlation_backward", &dual_head_correlation_backward_cpu);
}

}  // namespace flowdepth_ops
