#include "parallel_info.h"

#include <ATen/Parallel.h>
#include <c10/util/Exception.h>

#include <atomic>
#include <chrono>
#include <thread>
#include <vector>

namespace flowdepth_ops {

int64_t parallel_workers(int64_t num_tasks) {
  TORCH_CHECK_VALUE(num_tasks >= 1 && num_tasks <= 4096, "num_tasks must be in [1, 4096], got ",
                    num_tasks);
  std::vector<std::atomic<int>> seen(static_cast<size_t>(at::get_num_threads()) + 1);
  at::parallel_for(0, num_tasks, 1, [&](int64_t begin, int64_t end) {
    // Long enough that one thread cannot drain every task before the others start.
    std::this_thread::sleep_for(std::chrono::milliseconds(2 * (end - begin)));
    const size_t id = std::min<size_t>(at::get_thread_num(), seen.size() - 1);
    seen[id].store(1);
  });
  int64_t workers = 0;
  for (const auto& flag : seen) workers += flag.load();
  return workers;
}

}  // namespace flowdepth_ops
