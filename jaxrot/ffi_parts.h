// Work split into parts that the calling thread and XLA's intra-op thread pool claim one by one,
// for the compiled CPU kernels (pair_forces.cc, neighbor_rows.cc).
//
// The caller claims parts too and returns once every claimed part is done, so it never waits for a
// task that has not started (a busy or one-thread pool cannot deadlock it); a task that starts late
// finds no part left and touches nothing but the shared counter.

#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>

#include "xla/ffi/api/ffi.h"

// The inputs every pair kernel starts with: the thread pool, then x (the displacements since the list
// was built), v, omega (N, 3), radius (N,), idx (N, K) int32 and offset (3, N, K).
#define JAXROT_LIST_INPUTS(DT)                    \
      .Ctx<xla::ffi::ThreadPool>()                \
      .Arg<xla::ffi::Buffer<DT>>()       /* x */  \
      .Arg<xla::ffi::Buffer<DT>>()       /* v */  \
      .Arg<xla::ffi::Buffer<DT>>()       /* omega */ \
      .Arg<xla::ffi::Buffer<DT>>()       /* radius */ \
      .Arg<xla::ffi::Buffer<xla::ffi::S32>>() /* idx */ \
      .Arg<xla::ffi::Buffer<DT>>()       /* offset */

namespace jaxrot {

// One member's list inputs (JAXROT_LIST_INPUTS), the start of every pair kernel's inputs.
template <typename T>
struct List {
  int64_t n, K;
  const T *x, *v, *w, *radius;  // x: the displacements d since the list was built
  const int32_t* idx;
  const T* offset;  // (3, N, K): x_i - x_j at the rebuild (minimum image); x_ij = offset + d_i - d_j
};

// The members of a call -- the product of the leading (batch) dimensions, which every input carries
// alike (vmap_method="broadcast_all": the members of a vmap in one call) -- with N and K; 0 if x is not
// (..., N, 3), idx (..., N, K) and offset (..., 3, N, K), v and omega as x, radius (..., N).
template <xla::ffi::DataType DT>
int64_t list_members(const xla::ffi::Buffer<DT>& x, const xla::ffi::Buffer<DT>& v, const xla::ffi::Buffer<DT>& omega,
                     const xla::ffi::Buffer<DT>& radius, const xla::ffi::Buffer<xla::ffi::S32>& idx,
                     const xla::ffi::Buffer<DT>& offset, int64_t& n, int64_t& K) {
  const auto xd = x.dimensions(), id = idx.dimensions(), od = offset.dimensions();
  const size_t r = id.size();
  if (!(r >= 2 && xd.size() == r && od.size() == r + 1)) return 0;
  n = id[r - 2];
  K = id[r - 1];
  if (!(xd[r - 2] == n && xd[r - 1] == 3 && od[r - 2] == 3 && od[r - 1] == n && od[r] == K)) return 0;
  int64_t members = 1;
  for (size_t a = 0; a + 2 < r; ++a) members *= id[a];
  const bool fits = static_cast<int64_t>(x.element_count()) == members * 3 * n &&
                    static_cast<int64_t>(v.element_count()) == members * 3 * n &&
                    static_cast<int64_t>(omega.element_count()) == members * 3 * n &&
                    static_cast<int64_t>(radius.element_count()) == members * n &&
                    static_cast<int64_t>(offset.element_count()) == members * 3 * n * K;
  return fits ? members : 0;
}

// Member b's list inputs.
template <xla::ffi::DataType DT>
List<xla::ffi::NativeType<DT>> list_member(const xla::ffi::Buffer<DT>& x, const xla::ffi::Buffer<DT>& v,
                                           const xla::ffi::Buffer<DT>& omega, const xla::ffi::Buffer<DT>& radius,
                                           const xla::ffi::Buffer<xla::ffi::S32>& idx,
                                           const xla::ffi::Buffer<DT>& offset, int64_t n, int64_t K, int64_t b) {
  return {n, K, x.typed_data() + b * 3 * n, v.typed_data() + b * 3 * n, omega.typed_data() + b * 3 * n,
          radius.typed_data() + b * n, idx.typed_data() + b * n * K, offset.typed_data() + b * 3 * n * K};
}

struct Parts {
  explicit Parts(int64_t count) : count(count) {}
  const int64_t count;
  std::atomic<int64_t> next{0}, done{0};
  std::atomic<int> flags{0};
};

// How many parts to split `work` items into: one per `grain` items, at most four per pool thread,
// at least one (a task hand-over costs microseconds, so small calls stay on the caller).
inline int64_t parts_for(xla::ffi::ThreadPool& pool, int64_t work, int64_t grain) {
  return std::max<int64_t>(1, std::min<int64_t>(4 * std::max<int64_t>(1, pool.num_threads()), work / grain));
}

// How many workers (the caller and pool tasks) share `count` parts: at most the pool's threads.
inline int64_t workers_for(xla::ffi::ThreadPool& pool, int64_t count) {
  return std::min<int64_t>(std::max<int64_t>(1, pool.num_threads()), count);
}

// Runs body(part, worker) for every part in [0, count): worker 0 is the calling thread, workers
// 1 .. workers - 1 are pool tasks. Returns the OR of what the calls returned.
template <typename Body>
int in_parts(xla::ffi::ThreadPool& pool, int64_t count, int64_t workers, Body body) {
  auto parts = std::make_shared<Parts>(count);
  auto claim = [=](Parts& p, int64_t worker) {
    for (int64_t part; (part = p.next.fetch_add(1)) < p.count;) {
      p.flags.fetch_or(body(part, worker));
      p.done.fetch_add(1);
    }
  };
  for (int64_t t = 1; t < workers; ++t) pool.Schedule([parts, claim, t] { claim(*parts, t); });
  claim(*parts, 0);
  while (parts->done.load() < count) std::this_thread::yield();
  return parts->flags.load();
}

}  // namespace jaxrot
