// Bilinear backward warp on the CPU: forward, backward and validity mask.
//
// out[b, c, y, x] = bilinear sample of x[b, c] at (x + u, y + v), pixel centres at integer
// coordinates, the values of grid_sample(align_corners=True). "border" clamps the sample
// point into the image first (its derivative is 0 where clamped), "zeros" treats outside
// pixels as 0. A NaN sample point gives a NaN output, no gradient to x and a zero gradient
// to the flow (grid_sample itself can crash on NaN grids in border mode).
//
// Layout: each sample point becomes a compact Tap (top-left index, fractional parts, inside
// bitmask); points whose four taps are all inside take a branch-free path. Two kernel families
// compute the same values operation for operation, so they give the same bits:
// - planar (images, fewer than kWarpChannelBlock channels): the forward works row by row, one
//   row of taps reused for every channel plane. The backward stores the taps of the whole batch,
//   then runs one task per (batch, block of channels): it scatters grad_x for its own planes
//   only and gathers those channels' share of grad_flow in the same pass, and the shares are
//   summed over blocks in block order, so results never depend on the thread count.
// - grouped (features): the same loops on each block of kWarpChannelBlock channels regrouped
//   pixel by pixel, (H, W, block), so that one tap reads the block's channels as one vector
//   instead of one scalar from each of their planes. The forward regroups one sample of x at a
//   time; each backward task regroups its block of x, grad and grad_x. At the PWC-Net levels this
//   takes the warp to 0.4-0.55x the planar kernels' time (benchmarks/README.md).
//
// bfloat16 images: the forward samples them at float32 points with float32 weights and sums,
// rounding each output once; the backward runs the float32 kernels on float32 copies.
//
// The kernels (backward_warp_kernels.inc) are built portable, for AVX2 and for AVX-512, and
// the widest this CPU runs is chosen at run time (isa.h). The x86 builds are compiled without
// FMA contraction, so every build gives the same bits.
#include <ATen/OpMathType.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <string_view>
#include <type_traits>
#include <vector>

#include "common.h"
#include "isa.h"
#include "warp_layout.h"

namespace flowdepth_ops {
namespace {

bool parse_padding_mode(std::string_view padding_mode) {
  TORCH_CHECK_VALUE(padding_mode == "zeros" || padding_mode == "border",
                    "padding_mode must be 'zeros' or 'border', got '", padding_mode, "'");
  return padding_mode == "border";
}

// x float32/float64 with a flow of its dtype, or a bfloat16 x with a bfloat16 or float32 flow.
void check_warp_args(const at::Tensor& x, const at::Tensor& flow) {
  check_nchw(x, "x", true);
  check_nchw(flow, "flow", true);
  if (!(x.scalar_type() == at::kBFloat16 && flow.scalar_type() == at::kFloat)) {
    check_same_dtype(flow, "flow", x, "x");
  }
  TORCH_CHECK_VALUE(flow.size(1) == 2, "flow must have 2 channels (u, v), got shape ",
                    flow.sizes());
  check_same_batch_and_space(flow, "flow", x, "x");
}

// Whether the grouped kernels run: from kWarpChannelBlock channels up, where one tap's channels
// fill a vector. Below that (images) the planar ones, which measured faster there
// (benchmarks/README.md). FLOWDEPTH_OPS_WARP_LAYOUT=planes|grouped forces one; read on every
// call, like FLOWDEPTH_OPS_CPU_ISA, for tests and comparisons.
bool grouped_layout(int64_t channels) {
  const char* requested = std::getenv("FLOWDEPTH_OPS_WARP_LAYOUT");
  if (requested != nullptr && std::strcmp(requested, "planes") == 0) return false;
  if (requested != nullptr && std::strcmp(requested, "grouped") == 0) return true;
  return channels >= kWarpChannelBlock;
}

#define FLOWDEPTH_OPS_WARP_KERNELS_INCLUDED 1
namespace generic {
#include "backward_warp_kernels.inc"
}  // namespace generic

#ifdef FLOWDEPTH_OPS_HAVE_X86_VARIANTS
// No FMA contraction: the wider builds then round exactly as the portable one, so a training
// run does not depend on the CPU it runs on.
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#pragma GCC optimize("fp-contract=off")
namespace avx2 {
#include "backward_warp_kernels.inc"
}  // namespace avx2
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx512f,avx512vl,avx512bw,avx512dq,avx2,fma")
#pragma GCC optimize("fp-contract=off")
namespace avx512 {
#include "backward_warp_kernels.inc"
}  // namespace avx512
#pragma GCC pop_options
#endif

at::Tensor backward_warp_forward_cpu(const at::Tensor& x, const at::Tensor& flow,
                                     c10::string_view padding_mode) {
  check_warp_args(x, flow);
  const bool border =
      parse_padding_mode(std::string_view(padding_mode.data(), padding_mode.size()));
  const auto xc = x.contiguous();
  // A bfloat16 image is sampled at float32 points (a bfloat16 flow is converted exactly).
  const auto fc = (x.scalar_type() == at::kBFloat16 ? flow.to(at::kFloat) : flow).contiguous();
  auto out = at::empty(xc.sizes(), xc.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, x.scalar_type(), "backward_warp_forward_cpu", [&] {
    using flow_t = at::opmath_type<scalar_t>;
    FLOWDEPTH_OPS_KERNEL(warp_forward<scalar_t>, grouped_layout(x.size(1)),
                         xc.const_data_ptr<scalar_t>(), fc.const_data_ptr<flow_t>(),
                         out.mutable_data_ptr<scalar_t>(), x.size(0), x.size(1), x.size(2),
                         x.size(3), border);
  });
  return out;
}

// needs = (grad_x wanted, grad_flow wanted); an unwanted gradient comes back empty (numel 0).
std::tuple<at::Tensor, at::Tensor> backward_warp_backward_cpu(const at::Tensor& grad_output,
                                                              const at::Tensor& x,
                                                              const at::Tensor& flow,
                                                              c10::string_view padding_mode,
                                                              std::array<bool, 2> needs) {
  check_warp_args(x, flow);
  check_nchw(grad_output, "grad_output", true);
  check_same_dtype(grad_output, "grad_output", x, "x");
  check_same_shape(grad_output, "grad_output", x, "x");
  const bool border =
      parse_padding_mode(std::string_view(padding_mode.data(), padding_mode.size()));
  if (x.scalar_type() == at::kBFloat16) {
    // float32 gradients of float32 copies, rounded once to the inputs' dtypes
    auto [grad_x, grad_flow] = backward_warp_backward_cpu(
        grad_output.to(at::kFloat), x.to(at::kFloat), flow.to(at::kFloat), padding_mode, needs);
    return {grad_x.to(at::kBFloat16), grad_flow.to(flow.scalar_type())};
  }
  const bool need_x = needs[0], need_flow = needs[1];
  const auto go = grad_output.contiguous();
  const auto xc = x.contiguous();
  const auto fc = flow.contiguous();
  // Every element of a wanted gradient is written by the kernel.
  auto grad_x = need_x ? at::empty(xc.sizes(), xc.options()) : at::empty({0}, xc.options());
  auto grad_flow = need_flow ? at::empty(fc.sizes(), fc.options()) : at::empty({0}, fc.options());
  if (!need_x && !need_flow) return {grad_x, grad_flow};
  if (fc.numel() == 0 || x.size(1) == 0) return {grad_x.zero_(), grad_flow.zero_()};
  const int64_t blocks = (x.size(1) + kWarpChannelBlock - 1) / kWarpChannelBlock;
  auto partial = at::empty(
      {need_flow && blocks > 1 ? blocks : 0, fc.size(0), 2, fc.size(2), fc.size(3)}, fc.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "backward_warp_backward_cpu", [&] {
    FLOWDEPTH_OPS_KERNEL(warp_backward<scalar_t>, grouped_layout(x.size(1)),
                         go.const_data_ptr<scalar_t>(), xc.const_data_ptr<scalar_t>(),
                         fc.const_data_ptr<scalar_t>(),
                         need_x ? grad_x.mutable_data_ptr<scalar_t>() : nullptr,
                         need_flow ? grad_flow.mutable_data_ptr<scalar_t>() : nullptr,
                         partial.mutable_data_ptr<scalar_t>(), x.size(0), x.size(1), x.size(2),
                         x.size(3), border, need_x, need_flow);
  });
  return {grad_x, grad_flow};
}

at::Tensor backward_warp_mask_cpu(const at::Tensor& flow) {
  check_nchw(flow, "flow");
  TORCH_CHECK_VALUE(flow.size(1) == 2, "flow must have 2 channels (u, v), got shape ",
                    flow.sizes());
  const auto fc = flow.contiguous();
  const int64_t B = fc.size(0), H = fc.size(2), W = fc.size(3);
  auto mask = at::empty({B, 1, H, W}, fc.options());
  if (mask.numel() == 0) return mask;
  AT_DISPATCH_FLOATING_TYPES(flow.scalar_type(), "backward_warp_mask_cpu", [&] {
    const scalar_t* f = fc.const_data_ptr<scalar_t>();
    scalar_t* m = mask.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end; ++row) {
        const int64_t b = row / H, y = row % H;
        const scalar_t* u = f + b * 2 * H * W + y * W;
        const scalar_t* v = u + H * W;
        for (int64_t xi = 0; xi < W; ++xi) {
          const scalar_t px = scalar_t(xi) + u[xi], py = scalar_t(y) + v[xi];
          const bool inside = px >= 0 && px <= scalar_t(W - 1) && py >= 0 && py <= scalar_t(H - 1);
          m[row * W + xi] = inside ? scalar_t(1) : scalar_t(0);
        }
      }
    });
  });
  return mask;
}

}  // namespace

TORCH_LIBRARY_IMPL(flowdepth_ops, CPU, m) {
  m.impl("backward_warp_forward", &backward_warp_forward_cpu);
  m.impl("backward_warp_backward", &backward_warp_backward_cpu);
  m.impl("backward_warp_mask", &backward_warp_mask_cpu);
}

}  // namespace flowdepth_ops
