// Run-time choice between the portable, AVX2 and AVX-512 builds of a kernel family.
//
// A kernel file includes its kernels (a .inc file) once per build, in the namespaces generic,
// avx2 and avx512, the x86 ones (when FLOWDEPTH_OPS_HAVE_X86_VARIANTS is set) under
// `#pragma GCC target("avx2,fma")` and
// `#pragma GCC target("avx512f,avx512vl,avx512bw,avx512dq,avx2,fma")`, then calls them through
// FLOWDEPTH_OPS_KERNEL(name, args...), which runs the widest build this CPU supports and
// records which one ran (last_kernel_isa() in kernel_info.h reports it).
#pragma once

namespace flowdepth_ops {

enum class Isa { kGeneric, kAvx2, kAvx512 };

// The widest kernel build this CPU runs, capped by FLOWDEPTH_OPS_CPU_ISA ("generic", "avx2"
// or "avx512"; read on every call, for tests and comparisons).
Isa kernel_isa();

// Records that a kernel of build `isa` ran.
void ran(Isa isa);

}  // namespace flowdepth_ops

#if defined(__GNUC__) && defined(__x86_64__)
#define FLOWDEPTH_OPS_HAVE_X86_VARIANTS 1
#endif

#ifdef FLOWDEPTH_OPS_HAVE_X86_VARIANTS
#define FLOWDEPTH_OPS_KERNEL(name, ...)                     \
  switch (::flowdepth_ops::kernel_isa()) {                  \
    case ::flowdepth_ops::Isa::kAvx512:                     \
      ::flowdepth_ops::ran(::flowdepth_ops::Isa::kAvx512);  \
      avx512::name(__VA_ARGS__);                            \
      break;                                                \
    case ::flowdepth_ops::Isa::kAvx2:                       \
      ::flowdepth_ops::ran(::flowdepth_ops::Isa::kAvx2);    \
      avx2::name(__VA_ARGS__);                              \
      break;                                                \
    default:                                                \
      ::flowdepth_ops::ran(::flowdepth_ops::Isa::kGeneric); \
      generic::name(__VA_ARGS__);                           \
  }
#else
#define FLOWDEPTH_OPS_KERNEL(name, ...)                 \
  ::flowdepth_ops::ran(::flowdepth_ops::Isa::kGeneric); \
  generic::name(__VA_ARGS__)
#endif
