// Diagnostics of the CPU kernels as they run.
#pragma once

#include <string>

namespace flowdepth_ops {

// The kernel build ("generic", "avx2" or "avx512") that the latest correlation-family or
// backward-warp kernel call ran, or "none" when none ran since the previous query; each query
// forgets the answer.
std::string last_kernel_isa();

}  // namespace flowdepth_ops
