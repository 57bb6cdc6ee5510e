// Diagnostics of the CPU thread pool as the extension sees it.
#pragma once

#include <cstdint>

namespace flowdepth_ops {

// Runs at::parallel_for over `num_tasks` one-item tasks and returns how many distinct
// threads executed them: 1 when the extension was built without OpenMP.
int64_t parallel_workers(int64_t num_tasks);

}  // namespace flowdepth_ops
