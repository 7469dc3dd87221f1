// The neighbour list's rows rebuilt as one compiled loop: an XLA FFI handler for the CPU.
//
// It computes what jaxrot.neighbors.rebuild computes on a cell grid (the pure-JAX reference):
// for every active sphere i, the active spheres j != i closer than `reach` (minimum image in a
// periodic box), and each pair's offset x_i - x_j. The spheres are counting-sorted into the grid's
// cells (no cell capacity: a crowded cell never overflows here) and each row searches the 27 cells
// around its sphere's cell, reading the positions in cell order; rows are split over XLA's
// intra-op threads (ffi_parts.h). A row's neighbours come first, in another order than the
// reference's (which order is immaterial: the lists hold the same pairs).
//
// Inputs:  x (N, 3); active (N,) int32, 0 = not listed (in no cell and no row). Under vmap every
//          input and output carries the members' leading dimensions, and the members run in turn.
// Attrs:   per_side (3 cells, each >= 3), side (3 cell edges), box (3 periodic lengths; 0 in free
//          space), reach: as jaxrot.neighbors.CellGrid and rebuild.
// Outputs: idx (N, K) int32, N = empty slot; offset (3, N, K), x_i - x_j for j = idx[i, k] (0 in an
//          empty slot); most: 0-d int32, the most neighbours of any row (> K: the list overflowed,
//          its rows then hold their first K).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include "ffi_parts.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// floor(x / side) modulo the cells per side, as CellGrid.cell_of (jnp.mod: non-negative).
// A position that is not finite (or absurdly far) goes to cell 0: the step flags it anyway, and
// converting it to an integer would be undefined.
template <typename T>
int64_t cell_index(T x, T side, int64_t per_side) {
  const T q = std::floor(x / side);
  if (!(std::abs(q) < T(1e15))) return 0;
  const int64_t c = static_cast<int64_t>(q) % per_side;
  return c < 0 ? c + per_side : c;
}

// v rounded to the nearest integer, half to even (jnp.round), for |v| < 2^22: adding and
// subtracting 1.5 2^(mantissa bits) rounds in the FPU's default mode, as nearbyint does, but
// inline (without SSE4.1 nearbyint is a library call, which was the loop's main cost).
template <typename T>
inline T round_even(T v) {
  constexpr T magic = T(1.5) * T(1LL << (std::numeric_limits<T>::digits - 1));
  return (v + magic) - magic;  // IEEE arithmetic (no -ffast-math): not folded to v
}

// d's nearest periodic image, as jaxrot.contacts.minimum_image, to the last bit: within half a
// box round(d / box) is 0 (half to even at 0.5) and the formula gives d, so only the rest divide.
template <typename T>
inline T nearest(T d, T box, T half_box) {
  return box > T(0) && std::abs(d) > half_box ? d - box * round_even(d / box) : d;
}

// The grid, the periodic box and the reach of one call.
template <typename T>
struct Grid {
  int64_t P[3];
  T side[3], box[3], half[3], reach2;
};

// The rows of one member: x (N, 3), on (N,) -> row (N, K), off (3, N, K); returns the most
// neighbours of a row.
template <typename T>
int64_t member_rows(ffi::ThreadPool& pool, const Grid<T>& g, const T* x, const int32_t* on, int64_t n, int64_t K,
                    int32_t* row, T* off) {
  const int64_t* P = g.P;
  const T *side = g.side, *box = g.box, *half = g.half, reach2 = g.reach2;
  const int64_t cells = P[0] * P[1] * P[2];
  // counting sort of the active spheres by cell: members of cell c are order[start[c] .. start[c + 1])
  std::vector<int64_t> cell(n, -1), start(cells + 1, 0), order;
  for (int64_t i = 0; i < n; ++i) {
    if (!on[i]) continue;
    const T* p = x + 3 * i;
    cell[i] = cell_index(p[0], side[0], P[0]) +
              P[0] * (cell_index(p[1], side[1], P[1]) + P[1] * cell_index(p[2], side[2], P[2]));
    ++start[cell[i] + 1];
  }
  for (int64_t c = 0; c < cells; ++c) start[c + 1] += start[c];
  order.resize(start[cells]);
  {
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    for (int64_t i = 0; i < n; ++i)
      if (cell[i] >= 0) order[fill[cell[i]]++] = i;
  }

  // the positions in cell order, so that a cell's members are read one after another; rank: each
  // sphere's place in that order
  std::vector<T> sorted(3 * order.size());
  std::vector<int64_t> rank(n, -1);
  for (size_t m = 0; m < order.size(); ++m) {
    rank[order[m]] = static_cast<int64_t>(m);
    for (int a = 0; a < 3; ++a) sorted[3 * m + a] = x[3 * order[m] + a];
  }

  // rows in index order (each part writes its own rows, one after another), in parts over XLA's pool
  const int64_t count = jaxrot::parts_for(pool, n, 4096);
  std::vector<int64_t> most_of(count, 0);
  jaxrot::in_parts(pool, count, jaxrot::workers_for(pool, count), [&](int64_t part, int64_t) {
    int64_t most_here = 0;
    for (int64_t i = n * part / count; i < n * (part + 1) / count; ++i) {
      std::fill(row + i * K, row + (i + 1) * K, static_cast<int32_t>(n));
      for (int a = 0; a < 3; ++a) std::fill(off + a * n * K + i * K, off + a * n * K + (i + 1) * K, T(0));
      const int64_t mi = rank[i];
      if (mi < 0) continue;  // not listed
      // the three cells along each axis around i's (wrapped once here: divisions in the loop cost
      // more than the distance tests)
      int64_t around[3][3];
      for (int64_t axis = 0, rest = cell[i]; axis < 3; rest /= P[axis], ++axis) {
        const int64_t c = rest % P[axis];
        around[axis][0] = c == 0 ? P[axis] - 1 : c - 1;
        around[axis][1] = c;
        around[axis][2] = c == P[axis] - 1 ? 0 : c + 1;
      }
      const T* p = sorted.data() + 3 * mi;
      int64_t found = 0;
      for (int64_t a = 0; a < 3; ++a)
        for (int64_t b = 0; b < 3; ++b) {
          // a row of three cells along x: one run of the sorted order unless it wraps
          const int64_t base = P[0] * (around[1][b] + P[1] * around[2][a]), cx = around[0][1];
          int64_t runs[3][2], n_runs = 0;
          if (cx > 0 && cx < P[0] - 1) {
            runs[n_runs][0] = start[base + cx - 1], runs[n_runs][1] = start[base + cx + 2], ++n_runs;
          } else {
            for (int64_t e = 0; e < 3; ++e)
              runs[n_runs][0] = start[base + around[0][e]], runs[n_runs][1] = start[base + around[0][e] + 1], ++n_runs;
          }
          for (int64_t r = 0; r < n_runs; ++r)
            for (int64_t m = runs[r][0]; m < runs[r][1]; ++m) {
              if (m == mi) continue;
              const T* q = sorted.data() + 3 * m;
              const T d0 = nearest(p[0] - q[0], box[0], half[0]), d1 = nearest(p[1] - q[1], box[1], half[1]),
                      d2 = nearest(p[2] - q[2], box[2], half[2]);
              if (d0 * d0 + d1 * d1 + d2 * d2 < reach2) {
                if (found < K) {
                  row[i * K + found] = static_cast<int32_t>(order[m]);
                  off[i * K + found] = d0;
                  off[n * K + i * K + found] = d1;
                  off[2 * n * K + i * K + found] = d2;
                }
                ++found;
              }
            }
        }
      most_here = std::max(most_here, found);
    }
    most_of[part] = most_here;
    return 0;
  });
  return *std::max_element(most_of.begin(), most_of.end());
}

// The shapes both handlers take (x (..., N, 3), active (..., N), idx (..., N, K), most (...): the
// leading dimensions are the members of a vmap, vmap_method="broadcast_all", each rebuilt in turn)
// and the grid of their attributes; an error naming `who` if they do not fit.
template <typename T>
ffi::Error decode(const char* who, ffi::Span<const int64_t> x_dims, int64_t x_count, int64_t active_count,
                  ffi::Span<const int64_t> idx_dims, int64_t members, ffi::Span<const int64_t> per_side,
                  ffi::Span<const double> side, ffi::Span<const double> box, double reach, int64_t& n, int64_t& K,
                  Grid<T>& g) {
  const size_t r = x_dims.size();
  if (!(r >= 2 && idx_dims.size() == r && x_dims[r - 1] == 3 && idx_dims[r - 2] == x_dims[r - 2] &&
        per_side.size() == 3 && side.size() == 3 && box.size() == 3)) {
    return ffi::Error::InvalidArgument(std::string(who) + ": expected x (..., N, 3), idx (..., N, K), 3 cells per side");
  }
  n = x_dims[r - 2];
  K = idx_dims[r - 1];
  if (!(x_count == members * 3 * n && active_count == members * n)) {
    return ffi::Error::InvalidArgument(std::string(who) + ": x, active and the outputs have different members");
  }
  for (int a = 0; a < 3; ++a) {
    g.P[a] = per_side[a];
    g.side[a] = T(side[a]);
    g.box[a] = T(box[a]);
    g.half[a] = g.box[a] / 2;
  }
  g.reach2 = T(reach * reach);
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error NeighborRows(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<ffi::S32> active, ffi::ResultBuffer<ffi::S32> idx,
                        ffi::ResultBuffer<DT> offset, ffi::ResultBuffer<ffi::S32> most,
                        ffi::Span<const int64_t> per_side, ffi::Span<const double> side, ffi::Span<const double> box,
                        double reach) {
  using T = ffi::NativeType<DT>;
  const int64_t members = static_cast<int64_t>(most->element_count());
  int64_t n, K;
  Grid<T> g;
  const ffi::Error shapes = decode<T>("jaxrot neighbour rows", x.dimensions(), x.element_count(),
                                      active.element_count(), idx->dimensions(), members, per_side, side, box, reach,
                                      n, K, g);
  if (shapes.failure()) return shapes;
  for (int64_t b = 0; b < members; ++b) {
    const int64_t found = member_rows<T>(pool, g, x.typed_data() + b * 3 * n, active.typed_data() + b * n, n, K,
                                         idx->typed_data() + b * n * K, offset->typed_data() + b * 3 * n * K);
    most->typed_data()[b] = static_cast<int32_t>(std::min<int64_t>(found, INT32_MAX));
  }
  return ffi::Error::Success();
}

// The list's update in place, each member on its own: it needs a rebuild when a sphere has moved
// more than the half skin since the rows were built (the largest |x - reference|^2, nearest image,
// above `moved2`, neighbors.needs_rebuild's test) or `forced` is set (its pool's active spheres
// changed); then its rows are rebuilt (as NeighborRows) into scratch and copied over idx and offset
// if they fit (most <= K), and its reference positions become x. The other members', and an
// overflowing member's, rows and reference positions are left as they were. idx, offset and
// reference are the inputs idx_in, offset_in and reference_in themselves (the call aliases them), so
// a step that needs no rebuild writes nothing: no conditional, no copy of the (N, K) list, and the
// test costs one pass over x here rather than a pass of XLA's. most: the rebuilt rows' most
// neighbours (0 where not needed); need: 1 where a rebuild was needed.
template <ffi::DataType DT>
ffi::Error NeighborUpdate(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<ffi::S32> active,
                          ffi::Buffer<ffi::S32> forced, ffi::Buffer<DT> reference_in, ffi::Buffer<ffi::S32> idx_in,
                          ffi::Buffer<DT> offset_in, ffi::ResultBuffer<ffi::S32> idx, ffi::ResultBuffer<DT> offset,
                          ffi::ResultBuffer<DT> reference, ffi::ResultBuffer<ffi::S32> most,
                          ffi::ResultBuffer<ffi::S32> need, ffi::Span<const int64_t> per_side,
                          ffi::Span<const double> side, ffi::Span<const double> box, double reach, double moved2) {
  using T = ffi::NativeType<DT>;
  const int64_t members = static_cast<int64_t>(most->element_count());
  int64_t n, K;
  Grid<T> g;
  const ffi::Error shapes = decode<T>("jaxrot neighbour update", x.dimensions(), x.element_count(),
                                      active.element_count(), idx->dimensions(), members, per_side, side, box, reach,
                                      n, K, g);
  if (shapes.failure()) return shapes;
  if (static_cast<int64_t>(forced.element_count()) != members ||
      static_cast<int64_t>(need->element_count()) != members ||
      static_cast<int64_t>(reference_in.element_count()) != members * 3 * n) {
    return ffi::Error::InvalidArgument(
        "jaxrot neighbour update: forced, need, the reference positions and the outputs have different members");
  }
  int32_t* rows = idx->typed_data();
  T* offsets = offset->typed_data();
  T* ref = reference->typed_data();
  if (rows != idx_in.typed_data()) std::copy(idx_in.typed_data(), idx_in.typed_data() + members * n * K, rows);
  if (offsets != offset_in.typed_data())
    std::copy(offset_in.typed_data(), offset_in.typed_data() + members * 3 * n * K, offsets);
  if (ref != reference_in.typed_data())
    std::copy(reference_in.typed_data(), reference_in.typed_data() + members * 3 * n, ref);
  const T limit = T(moved2);
  std::vector<int32_t> new_rows;
  std::vector<T> new_offsets;
  for (int64_t b = 0; b < members; ++b) {
    const T* xb = x.typed_data() + b * 3 * n;
    T* rb = ref + b * 3 * n;
    T most_moved = T(0);
    for (int64_t i = 0; i < n; ++i) {
      T d2 = T(0);
      for (int c = 0; c < 3; ++c) {
        const T d = nearest(xb[3 * i + c] - rb[3 * i + c], g.box[c], g.half[c]);
        d2 += d * d;
      }
      // a NaN move stays NaN (as jnp.max keeps it): no rebuild at positions that are not finite
      if (std::isnan(d2) || d2 > most_moved) most_moved = d2;
      if (std::isnan(most_moved)) break;
    }
    const bool needed = forced.typed_data()[b] != 0 || most_moved > limit;
    need->typed_data()[b] = needed ? 1 : 0;
    most->typed_data()[b] = 0;
    if (!needed) continue;
    new_rows.resize(n * K);
    new_offsets.resize(3 * n * K);
    const int64_t found = member_rows<T>(pool, g, xb, active.typed_data() + b * n, n, K, new_rows.data(),
                                         new_offsets.data());
    most->typed_data()[b] = static_cast<int32_t>(std::min<int64_t>(found, INT32_MAX));
    if (found > K) continue;  // no longer fits: the old rows stay (the step is flagged)
    std::copy(new_rows.begin(), new_rows.end(), rows + b * n * K);
    std::copy(new_offsets.begin(), new_offsets.end(), offsets + b * 3 * n * K);
    std::copy(xb, xb + 3 * n, rb);
  }
  return ffi::Error::Success();
}

}  // namespace

#define JAXROT_NEIGHBOR_UPDATE_BINDING(DT)           \
  ffi::Ffi::Bind()                                   \
      .Ctx<ffi::ThreadPool>()                        \
      .Arg<ffi::Buffer<DT>>()         /* x */        \
      .Arg<ffi::Buffer<ffi::S32>>()   /* active */   \
      .Arg<ffi::Buffer<ffi::S32>>()   /* forced */   \
      .Arg<ffi::Buffer<DT>>()         /* reference_in */ \
      .Arg<ffi::Buffer<ffi::S32>>()   /* idx_in */   \
      .Arg<ffi::Buffer<DT>>()         /* offset_in */ \
      .Ret<ffi::Buffer<ffi::S32>>()   /* idx */      \
      .Ret<ffi::Buffer<DT>>()         /* offset */   \
      .Ret<ffi::Buffer<DT>>()         /* reference */ \
      .Ret<ffi::Buffer<ffi::S32>>()   /* most */     \
      .Ret<ffi::Buffer<ffi::S32>>()   /* need */     \
      .Attr<ffi::Span<const int64_t>>("per_side")    \
      .Attr<ffi::Span<const double>>("side")         \
      .Attr<ffi::Span<const double>>("box")          \
      .Attr<double>("reach")                         \
      .Attr<double>("moved2")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotNeighborUpdateF32, NeighborUpdate<ffi::F32>, JAXROT_NEIGHBOR_UPDATE_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotNeighborUpdateF64, NeighborUpdate<ffi::F64>, JAXROT_NEIGHBOR_UPDATE_BINDING(ffi::F64));

#define JAXROT_NEIGHBOR_ROWS_BINDING(DT)             \
  ffi::Ffi::Bind()                                   \
      .Ctx<ffi::ThreadPool>()                        \
      .Arg<ffi::Buffer<DT>>()         /* x */        \
      .Arg<ffi::Buffer<ffi::S32>>()   /* active */   \
      .Ret<ffi::Buffer<ffi::S32>>()   /* idx */      \
      .Ret<ffi::Buffer<DT>>()         /* offset */   \
      .Ret<ffi::Buffer<ffi::S32>>()   /* most */     \
      .Attr<ffi::Span<const int64_t>>("per_side")    \
      .Attr<ffi::Span<const double>>("side")         \
      .Attr<ffi::Span<const double>>("box")          \
      .Attr<double>("reach")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotNeighborRowsF32, NeighborRows<ffi::F32>, JAXROT_NEIGHBOR_ROWS_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotNeighborRowsF64, NeighborRows<ffi::F64>, JAXROT_NEIGHBOR_ROWS_BINDING(ffi::F64));
