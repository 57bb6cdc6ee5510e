// Every flowdepth_ops operator schema, in one place, plus the stub that makes the shared
// library importable as `flowdepth_ops._C` (importing it runs the registrations below and
// those of the per-device kernel files).
//
// Each differentiable op has a forward and a backward op; Python attaches the backward with
// torch.library.register_autograd and gives both a fake (meta) kernel.
#include <Python.h>
#include <torch/library.h>

#include "cpu/kernel_info.h"
#include "cpu/parallel_info.h"

extern "C" {
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {
      PyModuleDef_HEAD_INIT, "_C", "flowdepth_ops C++/OpenMP kernels (ops live in torch.ops)", -1,
      nullptr};
  return PyModule_Create(&module_def);
}
}

TORCH_LIBRARY(flowdepth_ops, m) {
  m.def(
      "correlation_forward(Tensor f1, Tensor f2, int max_displacement, int dilation_patch)"
      " -> Tensor");
  m.def(
      "correlation_backward(Tensor grad_output, Tensor f1, Tensor f2, int max_displacement,"
      " int dilation_patch) -> (Tensor, Tensor)");
  m.def(
      "dual_head_correlation_forward(Tensor f1, Tensor m1, Tensor f2, Tensor m2,"
      " int max_displacement, int dilation_patch, bool keep_feature_cost) -> (Tensor, Tensor)");
  m.def(
      "dual_head_correlation_backward(Tensor grad_output, Tensor f1, Tensor m1, Tensor f2,"
      " Tensor m2, Tensor feature_cost, int max_displacement, int dilation_patch)"
      " -> (Tensor, Tensor, Tensor, Tensor)");
  m.def("backward_warp_forward(Tensor x, Tensor flow, str padding_mode) -> Tensor");
  m.def(
      "backward_warp_backward(Tensor grad_output, Tensor x, Tensor flow, str padding_mode,"
      " bool[2] needs) -> (Tensor, Tensor)");
  m.def("backward_warp_mask(Tensor flow) -> Tensor");
  m.def("dual_head_product_forward(Tensor features, Tensor masks) -> Tensor");
  m.def(
      "dual_head_product_backward(Tensor grad_output, Tensor features, Tensor masks)"
      " -> (Tensor, Tensor)");
  // Diagnostic: distinct threads that at::parallel_for used (1 if built without OpenMP).
  m.def("_parallel_workers(int num_tasks) -> int", &flowdepth_ops::parallel_workers);
  // Diagnostic: the correlation kernel variant (FLOWDEPTH_OPS_CPU_ISA cap, CPU features) that
  // the latest call ran, "none" if none since the previous query.
  m.def("_last_kernel_isa() -> str", &flowdepth_ops::last_kernel_isa);
}
