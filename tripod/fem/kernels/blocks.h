// The kernels' one threading pattern: the copies of a batch in blocks, one thread per core.
#pragma once

#include <algorithm>
#include <cstdint>
#include <thread>
#include <vector>

namespace tripod {

// Runs body(b0, nb, scratch) for the blocks of `block` copies of a batch of b_count, on one
// thread per core (at most one per block); thread w takes blocks w, w + T, … with `size`
// elements of T scratch of its own, so no two threads write the same output.
template <typename T, typename Body>
void ForBlocks(int64_t b_count, int64_t block, int64_t size, Body body) {
  const int64_t blocks = (b_count + block - 1) / block;
  const int64_t workers = std::max<int64_t>(
      1, std::min<int64_t>(blocks, std::thread::hardware_concurrency()));
  auto work = [&](int64_t w) {
    std::vector<T> s(size);
    for (int64_t k = w; k < blocks; k += workers)
      body(k * block, std::min(block, b_count - k * block), s.data());
  };
  std::vector<std::thread> pool;
  for (int64_t w = 1; w < workers; ++w) pool.emplace_back(work, w);
  work(0);
  for (auto& th : pool) th.join();
}

}  // namespace tripod
