// Bilinear backward warp on the CPU: forward, backward and validity mask.
//
// out[b, c, y, x] = bilinear sample of x[b, c] at (x + u, y + v), pixel centres at integer
// coordinates, the values of grid_sample(align_corners=True). "border" clamps the sample
// point into the image first (its derivative is 0 where clamped), "zeros" treats outside
// pixels as 0. A NaN sample point gives a NaN output, no gradient to x and a zero gradient
// to the flow (grid_sample itself can crash on NaN grids in border mode).
#include <torch/library.h>

#include <cmath>
#include <string_view>
#include <vector>

#include "common.h"

namespace flowdepth_ops {
namespace {

// The four bilinear taps of one sample point. Taps outside the image have weight 0 and
// index 0, so gathers need no branch.
template <typename scalar_t>
struct Taps {
  int64_t index[4];     // (y0, x0), (y0, x1), (y1, x0), (y1, x1) into the H*W plane
  scalar_t weight[4];   // bilinear weight, 0 for a tap outside the image
  scalar_t d_dx[4];     // d weight / d sample x (0 outside the image or where clamped)
  scalar_t d_dy[4];
  bool inside[4];       // only inside taps are read, so NaN pixels elsewhere never leak in
  bool is_nan;
};

template <typename scalar_t>
inline scalar_t clamp_coordinate(scalar_t p, int64_t size, scalar_t* grad_scale) {
  const scalar_t hi = scalar_t(size - 1);
  if (p <= 0) {
    *grad_scale = 0;
    return 0;
  }
  if (p >= hi) {
    *grad_scale = 0;
    return hi;
  }
  *grad_scale = 1;
  return p;
}

template <typename scalar_t>
inline Taps<scalar_t> compute_taps(scalar_t px, scalar_t py, int64_t H, int64_t W, bool border) {
  Taps<scalar_t> t{};
  t.is_nan = std::isnan(px) || std::isnan(py);
  scalar_t gsx = 1, gsy = 1;
  if (!t.is_nan && border) {
    px = clamp_coordinate(px, W, &gsx);
    py = clamp_coordinate(py, H, &gsy);
  }
  // Points beyond one pixel outside the image touch no tap; checking first also keeps the
  // float->int conversion below defined for huge or infinite coordinates.
  if (t.is_nan || !(px > -1 && px < scalar_t(W) && py > -1 && py < scalar_t(H))) return t;
  const scalar_t fx = std::floor(px), fy = std::floor(py);
  const int64_t x0 = static_cast<int64_t>(fx), y0 = static_cast<int64_t>(fy);
  const scalar_t wx1 = px - fx, wy1 = py - fy;
  const scalar_t wx0 = 1 - wx1, wy0 = 1 - wy1;
  const int64_t xs[4] = {x0, x0 + 1, x0, x0 + 1};
  const int64_t ys[4] = {y0, y0, y0 + 1, y0 + 1};
  const scalar_t w[4] = {wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1};
  const scalar_t ddx[4] = {-wy0, wy0, -wy1, wy1};
  const scalar_t ddy[4] = {-wx0, -wx1, wx0, wx1};
  for (int k = 0; k < 4; ++k) {
    const bool inside = xs[k] >= 0 && xs[k] < W && ys[k] >= 0 && ys[k] < H;
    t.inside[k] = inside;
    t.index[k] = inside ? ys[k] * W + xs[k] : 0;
    t.weight[k] = inside ? w[k] : 0;
    t.d_dx[k] = inside ? ddx[k] * gsx : 0;
    t.d_dy[k] = inside ? ddy[k] * gsy : 0;
  }
  return t;
}

bool parse_padding_mode(std::string_view padding_mode) {
  TORCH_CHECK_VALUE(padding_mode == "zeros" || padding_mode == "border",
                    "padding_mode must be 'zeros' or 'border', got '", padding_mode, "'");
  return padding_mode == "border";
}

void check_warp_args(const at::Tensor& x, const at::Tensor& flow) {
  check_nchw(x, "x");
  check_nchw(flow, "flow");
  check_same_dtype(x, "x", flow, "flow");
  TORCH_CHECK_VALUE(flow.size(1) == 2, "flow must have 2 channels (u, v), got shape ",
                    flow.sizes());
  check_same_batch_and_space(x, "x", flow, "flow");
}

template <typename scalar_t>
void warp_forward_kernel(const scalar_t* x, const scalar_t* flow, scalar_t* out, int64_t B,
                         int64_t C, int64_t H, int64_t W, bool border) {
  const int64_t plane = H * W;
  at::parallel_for(0, B * H, row_grain(4 * C * W), [&](int64_t begin, int64_t end) {
    std::vector<Taps<scalar_t>> taps(W);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const scalar_t* u = flow + b * 2 * plane + y * W;
      const scalar_t* v = u + plane;
      for (int64_t xi = 0; xi < W; ++xi) {
        taps[xi] = compute_taps<scalar_t>(scalar_t(xi) + u[xi], scalar_t(y) + v[xi], H, W, border);
      }
      for (int64_t c = 0; c < C; ++c) {
        const scalar_t* src = x + (b * C + c) * plane;
        scalar_t* dst = out + (b * C + c) * plane + y * W;
        for (int64_t xi = 0; xi < W; ++xi) {
          const auto& t = taps[xi];
          scalar_t value = 0;
          for (int k = 0; k < 4; ++k) {
            if (t.inside[k]) value += t.weight[k] * src[t.index[k]];
          }
          dst[xi] = t.is_nan ? std::numeric_limits<scalar_t>::quiet_NaN() : value;
        }
      }
    }
  });
}

// Gradients: grad_flow is a gather per pixel (parallel over rows); grad_x is a scatter, done
// per (b, c) plane by one task in a fixed pixel order, so it is race-free and deterministic.
template <typename scalar_t>
void warp_backward_kernel(const scalar_t* grad, const scalar_t* x, const scalar_t* flow,
                          scalar_t* grad_x, scalar_t* grad_flow, int64_t B, int64_t C, int64_t H,
                          int64_t W, bool border) {
  const int64_t plane = H * W;
  std::vector<Taps<scalar_t>> taps(B * plane);
  at::parallel_for(0, B * H, row_grain(16 * W), [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const scalar_t* u = flow + b * 2 * plane + y * W;
      const scalar_t* v = u + plane;
      Taps<scalar_t>* trow = taps.data() + row * W;
      for (int64_t xi = 0; xi < W; ++xi) {
        trow[xi] = compute_taps<scalar_t>(scalar_t(xi) + u[xi], scalar_t(y) + v[xi], H, W, border);
      }
    }
  });
  at::parallel_for(0, B * H, row_grain(8 * C * W), [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> gu(W), gv(W);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / H, y = row % H;
      const Taps<scalar_t>* trow = taps.data() + row * W;
      std::fill(gu.begin(), gu.end(), scalar_t(0));
      std::fill(gv.begin(), gv.end(), scalar_t(0));
      for (int64_t c = 0; c < C; ++c) {
        const scalar_t* src = x + (b * C + c) * plane;
        const scalar_t* g = grad + (b * C + c) * plane + y * W;
        for (int64_t xi = 0; xi < W; ++xi) {
          const auto& t = trow[xi];
          scalar_t sx = 0, sy = 0;
          for (int k = 0; k < 4; ++k) {
            if (!t.inside[k]) continue;
            sx += t.d_dx[k] * src[t.index[k]];
            sy += t.d_dy[k] * src[t.index[k]];
          }
          gu[xi] += g[xi] * sx;
          gv[xi] += g[xi] * sy;
        }
      }
      scalar_t* du = grad_flow + b * 2 * plane + y * W;
      std::copy(gu.begin(), gu.end(), du);
      std::copy(gv.begin(), gv.end(), du + plane);
    }
  });
  at::parallel_for(0, B * C, row_grain(4 * plane), [&](int64_t begin, int64_t end) {
    for (int64_t bc = begin; bc < end; ++bc) {
      const int64_t b = bc / C;
      const Taps<scalar_t>* tb = taps.data() + b * plane;
      const scalar_t* g = grad + bc * plane;
      scalar_t* dst = grad_x + bc * plane;
      std::fill(dst, dst + plane, scalar_t(0));
      for (int64_t p = 0; p < plane; ++p) {
        const auto& t = tb[p];
        for (int k = 0; k < 4; ++k) {
          if (t.inside[k]) dst[t.index[k]] += t.weight[k] * g[p];
        }
      }
    }
  });
}

at::Tensor backward_warp_forward_cpu(const at::Tensor& x, const at::Tensor& flow,
                                     c10::string_view padding_mode) {
  check_warp_args(x, flow);
  const bool border = parse_padding_mode(std::string_view(padding_mode.data(), padding_mode.size()));
  const auto xc = x.contiguous();
  const auto fc = flow.contiguous();
  auto out = at::empty(xc.sizes(), xc.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "backward_warp_forward_cpu", [&] {
    warp_forward_kernel<scalar_t>(xc.const_data_ptr<scalar_t>(), fc.const_data_ptr<scalar_t>(),
                                  out.mutable_data_ptr<scalar_t>(), x.size(0), x.size(1),
                                  x.size(2), x.size(3), border);
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> backward_warp_backward_cpu(const at::Tensor& grad_output,
                                                              const at::Tensor& x,
                                                              const at::Tensor& flow,
                                                              c10::string_view padding_mode) {
  check_warp_args(x, flow);
  check_nchw(grad_output, "grad_output");
  check_same_dtype(x, "x", grad_output, "grad_output");
  check_same_shape(x, "x", grad_output, "grad_output");
  const bool border = parse_padding_mode(std::string_view(padding_mode.data(), padding_mode.size()));
  const auto go = grad_output.contiguous();
  const auto xc = x.contiguous();
  const auto fc = flow.contiguous();
  auto grad_x = at::zeros(xc.sizes(), xc.options());
  auto grad_flow = at::zeros(fc.sizes(), fc.options());
  if (fc.numel() == 0) return {grad_x, grad_flow};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "backward_warp_backward_cpu", [&] {
    warp_backward_kernel<scalar_t>(go.const_data_ptr<scalar_t>(), xc.const_data_ptr<scalar_t>(),
                                   fc.const_data_ptr<scalar_t>(),
                                   grad_x.mutable_data_ptr<scalar_t>(),
                                   grad_flow.mutable_data_ptr<scalar_t>(), x.size(0), x.size(1),
                                   x.size(2), x.size(3), border);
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
