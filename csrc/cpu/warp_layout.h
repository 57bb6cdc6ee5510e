// Work partition of the CPU backward-warp kernels, shared by backward_warp.cpp (which sizes the
// per-block partial sums) and its kernels (backward_warp_kernels.inc).
#pragma once

#include <cstdint>

namespace flowdepth_ops {

// Channels per backward task, and per pixel group of the grouped kernels. Fixed, so the
// grad_flow sum order never depends on the threads.
constexpr int64_t kWarpChannelBlock = 8;

}  // namespace flowdepth_ops
