// The run-time kernel build choice (isa.h) and its record (kernel_info.h).
#include "isa.h"

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <cstring>
#include <string>

#include "kernel_info.h"

namespace flowdepth_ops {

Isa kernel_isa() {
#ifdef FLOWDEPTH_OPS_HAVE_X86_VARIANTS
  static const Isa supported = [] {
    if (!__builtin_cpu_supports("avx2") || !__builtin_cpu_supports("fma")) return Isa::kGeneric;
    const bool avx512 = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
                        __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq");
    return avx512 ? Isa::kAvx512 : Isa::kAvx2;
  }();
  const char* requested = std::getenv("FLOWDEPTH_OPS_CPU_ISA");
  Isa cap = Isa::kAvx512;
  if (requested != nullptr && std::strcmp(requested, "generic") == 0) cap = Isa::kGeneric;
  if (requested != nullptr && std::strcmp(requested, "avx2") == 0) cap = Isa::kAvx2;
  return std::min(supported, cap);
#else
  return Isa::kGeneric;
#endif
}

namespace {
// The build the latest kernel call ran, -1 for none since the last query.
std::atomic<int> last_isa{-1};
}  // namespace

void ran(Isa isa) { last_isa.store(static_cast<int>(isa), std::memory_order_relaxed); }

std::string last_kernel_isa() {
  switch (last_isa.exchange(-1, std::memory_order_relaxed)) {
    case static_cast<int>(Isa::kAvx512):
      return "avx512";
    case static_cast<int>(Isa::kAvx2):
      return "avx2";
    case static_cast<int>(Isa::kGeneric):
      return "generic";
    default:
      return "none";
  }
}

}  // namespace flowdepth_ops
