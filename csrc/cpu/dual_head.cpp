// Dual-head product Psi = M (x) Phi on the CPU: out[b, k*C + c] = masks[b, k] * features[b, c].
//
// Forward is parallel over output planes; the backward gathers per (batch x row), so each
// task owns its rows of both gradients and sums in a fixed order (deterministic). bfloat16:
// each product is rounded once; the backward sums float32 copies and rounds once.
#include <torch/library.h>

#include <vector>

#include "common.h"

namespace flowdepth_ops {
namespace {

void check_dual_head_args(const at::Tensor& features, const at::Tensor& masks) {
  check_nchw(features, "features", true);
  check_nchw(masks, "masks", true);
  check_same_dtype(masks, "masks", features, "features");
  check_same_batch_and_space(masks, "masks", features, "features");
}

template <typename scalar_t>
void dual_head_forward_kernel(const scalar_t* f, const scalar_t* m, scalar_t* out, int64_t B,
                              int64_t K, int64_t C, int64_t plane) {
  at::parallel_for(0, B * K * C, row_grain(plane), [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      const int64_t b = p / (K * C), k = (p / C) % K, c = p % C;
      const scalar_t* fp = f + (b * C + c) * plane;
      const scalar_t* mp = m + (b * K + k) * plane;
      scalar_t* dst = out + p * plane;
      for (int64_t i = 0; i < plane; ++i) dst[i] = mp[i] * fp[i];
    }
  });
}

template <typename scalar_t>
void dual_head_backward_kernel(const scalar_t* grad, const scalar_t* f, const scalar_t* m,
                               scalar_t* grad_f, scalar_t* grad_m, int64_t B, int64_t K, int64_t C,
                               int64_t H, int64_t W) {
  const int64_t plane = H * W;
  at::parallel_for(0, B * H, row_grain(2 * K * C * W), [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const scalar_t* gb = grad + b * K * C * plane + y * W;
      const scalar_t* fb = f + b * C * plane + y * W;
      const scalar_t* mb = m + b * K * plane + y * W;
      scalar_t* gfb = grad_f + b * C * plane + y * W;
      scalar_t* gmb = grad_m + b * K * plane + y * W;
      for (int64_t c = 0; c < C; ++c) std::fill(gfb + c * plane, gfb + c * plane + W, 0);
      for (int64_t k = 0; k < K; ++k) std::fill(gmb + k * plane, gmb + k * plane + W, 0);
      for (int64_t k = 0; k < K; ++k) {
        const scalar_t* mk = mb + k * plane;
        scalar_t* __restrict__ gmk = gmb + k * plane;
        for (int64_t c = 0; c < C; ++c) {
          const scalar_t* g = gb + (k * C + c) * plane;
          const scalar_t* fc = fb + c * plane;
          scalar_t* __restrict__ gfc = gfb + c * plane;
          for (int64_t x = 0; x < W; ++x) {
            gfc[x] += g[x] * mk[x];
            gmk[x] += g[x] * fc[x];
          }
        }
      }
    }
  });
}

at::Tensor dual_head_product_forward_cpu(const at::Tensor& features, const at::Tensor& masks) {
  check_dual_head_args(features, masks);
  const auto f = features.contiguous();
  const auto m = masks.contiguous();
  const int64_t B = f.size(0), C = f.size(1), K = m.size(1), H = f.size(2), W = f.size(3);
  auto out = at::empty({B, K * C, H, W}, f.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND(
      at::kBFloat16, f.scalar_type(), "dual_head_product_forward_cpu", [&] {
        dual_head_forward_kernel<scalar_t>(f.const_data_ptr<scalar_t>(),
                                           m.const_data_ptr<scalar_t>(),
                                           out.mutable_data_ptr<scalar_t>(), B, K, C, H * W);
      });
  return out;
}

std::tuple<at::Tensor, at::Tensor> dual_head_product_backward_cpu(const at::Tensor& grad_output,
                                                                  const at::Tensor& features,
                                                                  const at::Tensor& masks) {
  check_dual_head_args(features, masks);
  check_nchw(grad_output, "grad_output", true);
  check_same_dtype(grad_output, "grad_output", features, "features");
  if (features.scalar_type() == at::kBFloat16) {
    // float32 sums over the heads and channels, rounded once
    auto [grad_f, grad_m] = dual_head_product_backward_cpu(
        grad_output.to(at::kFloat), features.to(at::kFloat), masks.to(at::kFloat));
    return {grad_f.to(at::kBFloat16), grad_m.to(at::kBFloat16)};
  }
  const auto f = features.contiguous();
  const auto m = masks.contiguous();
  const int64_t B = f.size(0), C = f.size(1), K = m.size(1), H = f.size(2), W = f.size(3);
  TORCH_CHECK_VALUE(grad_output.sizes() == at::IntArrayRef({B, K * C, H, W}),
                    "grad_output must have shape (B, K*C, H, W) = (", B, ", ", K * C, ", ", H, ", ",
                    W, "), got ", grad_output.sizes());
  const auto go = grad_output.contiguous();
  auto grad_f = at::zeros(f.sizes(), f.options());
  auto grad_m = at::zeros(m.sizes(), m.options());
  if (B * H * W == 0) return {grad_f, grad_m};
  AT_DISPATCH_FLOATING_TYPES(f.scalar_type(), "dual_head_product_backward_cpu", [&] {
    dual_head_backward_kernel<scalar_t>(
        go.const_data_ptr<scalar_t>(), f.const_data_ptr<scalar_t>(), m.const_data_ptr<scalar_t>(),
        grad_f.mutable_data_ptr<scalar_t>(), grad_m.mutable_data_ptr<scalar_t>(), B, K, C, H, W);
  });
  return {grad_f, grad_m};
}

}  // namespace

TORCH_LIBRARY_IMPL(flowdepth_ops, CPU, m) {
  m.impl("dual_head_product_forward", &dual_head_product_forward_cpu);
  m.impl("dual_head_product_backward", &dual_head_product_backward_cpu);
}

}  // namespace flowdepth_ops
