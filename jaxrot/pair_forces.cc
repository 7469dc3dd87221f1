// The lecture's pair law (spring-dashpot normal force, Haff-Werner friction capped by mu |F_n|)
// summed over a dense neighbour list, as one compiled loop: an XLA FFI handler for the CPU.
//
// It computes what jaxrot.contacts.pair_contacts, jaxrot.laws.SpringDashpotHaffWerner and the
// sums over candidates in jaxrot.forces compute (jaxrot/compiled.py holds that pure-JAX reference),
// to roundoff: the same per-pair arithmetic, summed in another order. It evaluates each pair once
// (the list holds every pair in both rows; the row of the smaller index takes it and adds to both
// spheres), skips empty slots and non-touching pairs after the distance test, and keeps the
// intermediates in registers. Rows are split over XLA's intra-op threads, each adding into its
// own copy of the sums.
//
// Inputs:  x, v, omega (N, 3); radius (N,); idx (N, K) int32, N = empty slot;
//          k_n, gamma_n, gamma_t, mu: 0-d. Outputs: force, torque (N, 3) on each sphere from its
//          pairs; too_deep: 0-d int32, 1 if a contact's overlap exceeds max_overlap x the smaller radius.

#include <algorithm>
#include <atomic>
#include <memory>
#include <vector>
#include <cmath>
#include <cstdint>
#include <limits>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Options {
  bool periodic;
  double box[3];
  bool clamp;
  bool friction;
  bool contact_point;
  double max_overlap;
};

template <typename T>
T safe_sqrt(T s) { return s > T(0) ? std::sqrt(s) : T(0); }

// t rounded to the nearest integer, ties to even (as jnp.round), for |t| < 2^(digits - 2): adding
// and removing 1.5 x 2^(digits - 1) leaves no fraction bits in the default rounding mode. Inline,
// where std::nearbyint is a library call on baseline x86-64.
template <typename T>
T round_half_even(T t) {
  constexpr T magic = T(1.5) * T(1LL << (std::numeric_limits<T>::digits - 1));
  return std::abs(t) < magic / T(3) ? (t + magic) - magic : std::nearbyint(t);
}

// Rows [begin, end): every pair (i, j) with j > i in row i, once, added to both spheres
// (Newton's third law: F_j = -F_i; the tangential force flips with the normal, so the torque on j
// is the same n x F_t with j's arm). The list holds every pair in both rows, so this visits each
// pair exactly once. Returns whether an overlap was too deep.
template <typename T>
bool rows(int64_t begin, int64_t end, int64_t n, int64_t K, const T* x, const T* v, const T* w,
          const T* radius, const int32_t* idx, T k_n, T gamma_n, T gamma_t, T mu, const Options& o,
          T* force, T* torque) {
  bool too_deep = false;
  const T L[3] = {T(o.box[0]), T(o.box[1]), T(o.box[2])};
  // Multiplying by 1/L instead of dividing by L can change the rounded quotient only where it is
  // within an ulp of a half-integer, i.e. for pairs about half a box apart, which are never in
  // contact (the box exceeds twice the list's reach): the contacts' images are the same.
  const T inv_L[3] = {T(1) / L[0], T(1) / L[1], T(1) / L[2]};
  for (int64_t i = begin; i < end; ++i) {
    T f[3] = {0, 0, 0}, tq[3] = {0, 0, 0};
    const T xi[3] = {x[3 * i], x[3 * i + 1], x[3 * i + 2]};
    for (int64_t k = 0; k < K; ++k) {
      const int32_t j = idx[i * K + k];
      if (j <= i || j >= n) continue;  // the pair's other row, itself, or an empty slot
      T d[3];
      for (int c = 0; c < 3; ++c) {
        d[c] = xi[c] - x[3 * j + c];
        if (o.periodic) d[c] = d[c] - L[c] * round_half_even(d[c] * inv_L[c]);  // the minimum image
      }
      const T s = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
      T r_i = radius[i], r_j = radius[j];
      const T reach = (r_i + r_j) * T(1.001);
      if (s > reach * reach) continue;  // clearly apart: skip the square root (the exact test follows)
      const T r = safe_sqrt(s);
      const T overlap = r_i + r_j - r;
      if (!(overlap > T(0))) continue;  // not touching
      const T size = std::min(r_i, r_j);
      if (overlap > T(o.max_overlap) * size) too_deep = true;
      if (o.contact_point) {
        r_i = r_i - T(0.5) * overlap;
        r_j = r_j - T(0.5) * overlap;
      }
      const T inv = r > T(0) ? T(1) / r : T(0);
      const T nx = d[0] * inv, ny = d[1] * inv, nz = d[2] * inv;
      const T vx = v[3 * i] - v[3 * j], vy = v[3 * i + 1] - v[3 * j + 1], vz = v[3 * i + 2] - v[3 * j + 2];
      const T v_n = nx * vx + ny * vy + nz * vz;
      T f_n = k_n * overlap - gamma_n * v_n;
      if (o.clamp) f_n = std::max(f_n, T(0));
      T fx = nx * f_n, fy = ny * f_n, fz = nz * f_n;
      if (o.friction) {
        const T sx = w[3 * i] * r_i + w[3 * j] * r_j;
        const T sy = w[3 * i + 1] * r_i + w[3 * j + 1] * r_j;
        const T sz = w[3 * i + 2] * r_i + w[3 * j + 2] * r_j;
        // v_surf = v_ij - n (n . v_ij) + n x spin
        const T ux = vx - nx * v_n + (ny * sz - nz * sy);
        const T uy = vy - ny * v_n + (nz * sx - nx * sz);
        const T uz = vz - nz * v_n + (nx * sy - ny * sx);
        const T slip = safe_sqrt(ux * ux + uy * uy + uz * uz);
        const T cap = mu * std::abs(f_n);
        const bool sliding = (gamma_t * slip > cap) || (cap == T(0) && gamma_t > T(0));
        const T scale = sliding ? cap / (slip > T(0) ? slip : T(1)) : gamma_t;
        const T tx = ux * -scale, ty = uy * -scale, tz = uz * -scale;
        fx = fx + tx;
        fy = fy + ty;
        fz = fz + tz;
        // torque from F_t acting at -arm n from each centre: (n x F_t) (-arm)
        const T cx = ny * tz - nz * ty, cy = nz * tx - nx * tz, cz = nx * ty - ny * tx;
        tq[0] += cx * -r_i;
        tq[1] += cy * -r_i;
        tq[2] += cz * -r_i;
        torque[3 * j] += cx * -r_j;
        torque[3 * j + 1] += cy * -r_j;
        torque[3 * j + 2] += cz * -r_j;
      }
      f[0] += fx;
      f[1] += fy;
      f[2] += fz;
      force[3 * j] -= fx;
      force[3 * j + 1] -= fy;
      force[3 * j + 2] -= fz;
    }
    for (int c = 0; c < 3; ++c) {
      force[3 * i + c] += f[c];
      torque[3 * i + c] += tq[c];
    }
  }
  return too_deep;
}

// Work split into parts that the calling thread and XLA's intra-op thread pool claim one by one.
// The caller claims parts too and returns once every claimed part is done, so it never waits for a
// task that has not started (a busy or one-thread pool cannot deadlock it); a task that starts late
// finds no part left and touches nothing but this shared counter.
struct Parts {
  explicit Parts(int64_t count) : count(count) {}
  const int64_t count;
  std::atomic<int64_t> next{0}, done{0};
  std::atomic<bool> flag{false};
};

template <ffi::DataType DT>
ffi::Error PairForces(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> omega,
                      ffi::Buffer<DT> radius, ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> k_n,
                      ffi::Buffer<DT> gamma_n, ffi::Buffer<DT> gamma_t, ffi::Buffer<DT> mu,
                      ffi::ResultBuffer<DT> force, ffi::ResultBuffer<DT> torque,
                      ffi::ResultBuffer<ffi::S32> too_deep, bool periodic, double box_x, double box_y,
                      double box_z, bool clamp, bool friction, bool contact_point, double max_overlap) {
  using T = ffi::NativeType<DT>;
  const auto dims = idx.dimensions();
  if (dims.size() != 2 || x.dimensions().size() != 2 || x.dimensions()[1] != 3 || x.dimensions()[0] != dims[0]) {
    return ffi::Error::InvalidArgument("jaxrot pair forces: expected x (N, 3) and idx (N, K)");
  }
  const int64_t n = dims[0], K = dims[1];
  const Options o{periodic, {box_x, box_y, box_z}, clamp, friction, contact_point, max_overlap};
  const T kn = k_n.typed_data()[0], gn = gamma_n.typed_data()[0], gt = gamma_t.typed_data()[0],
          m = mu.typed_data()[0];
  const T *xp = x.typed_data(), *vp = v.typed_data(), *wp = omega.typed_data(), *rp = radius.typed_data();
  const int32_t* ip = idx.typed_data();
  T *fp = force->typed_data(), *tp = torque->typed_data();
  std::fill(fp, fp + 3 * n, T(0));
  std::fill(tp, tp + 3 * n, T(0));
  // Parallel only beyond a few tens of thousands of slots: a task hand-over costs microseconds.
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t count = std::max<int64_t>(1, std::min<int64_t>(4 * threads, n * K / 16384));
  const int64_t workers = std::min(threads, count);
  // Worker 0 (the caller) adds into the outputs, worker t > 0 into its own zeroed copy, summed at
  // the end: a pair adds to both of its spheres, which other workers' rows may hold.
  auto scratch = std::make_shared<std::vector<T>>(static_cast<size_t>(6 * n * (workers - 1)), T(0));
  auto parts = std::make_shared<Parts>(count);
  auto claim = [=, &o](Parts& p, T* f_out, T* t_out) {
    for (int64_t part; (part = p.next.fetch_add(1)) < p.count;) {
      if (rows<T>(n * part / p.count, n * (part + 1) / p.count, n, K, xp, vp, wp, rp, ip, kn, gn, gt, m, o,
                  f_out, t_out)) {
        p.flag = true;
      }
      p.done.fetch_add(1);
    }
  };
  for (int64_t t = 1; t < workers; ++t) {
    T* mine = scratch->data() + 6 * n * (t - 1);
    pool.Schedule([parts, scratch, claim, mine, n] { claim(*parts, mine, mine + 3 * n); });
  }
  claim(*parts, fp, tp);
  while (parts->done.load() < count) std::this_thread::yield();
  for (int64_t t = 1; t < workers; ++t) {
    const T* mine = scratch->data() + 6 * n * (t - 1);
    for (int64_t a = 0; a < 3 * n; ++a) fp[a] += mine[a];
    for (int64_t a = 0; a < 3 * n; ++a) tp[a] += mine[3 * n + a];
  }
  too_deep->typed_data()[0] = parts->flag.load() ? 1 : 0;
  return ffi::Error::Success();
}

}  // namespace

#define JAXROT_PAIR_FORCES_BINDING(DT)     \
  ffi::Ffi::Bind()                         \
      .Ctx<ffi::ThreadPool>()                     \
      .Arg<ffi::Buffer<DT>>()       /* x */       \
      .Arg<ffi::Buffer<DT>>()       /* v */       \
      .Arg<ffi::Buffer<DT>>()       /* omega */   \
      .Arg<ffi::Buffer<DT>>()       /* radius */  \
      .Arg<ffi::Buffer<ffi::S32>>() /* idx */     \
      .Arg<ffi::Buffer<DT>>()       /* k_n */     \
      .Arg<ffi::Buffer<DT>>()       /* gamma_n */ \
      .Arg<ffi::Buffer<DT>>()       /* gamma_t */ \
      .Arg<ffi::Buffer<DT>>()       /* mu */      \
      .Ret<ffi::Buffer<DT>>()       /* force */   \
      .Ret<ffi::Buffer<DT>>()       /* torque */  \
      .Ret<ffi::Buffer<ffi::S32>>() /* too_deep */ \
      .Attr<bool>("periodic")                     \
      .Attr<double>("box_x")                      \
      .Attr<double>("box_y")                      \
      .Attr<double>("box_z")                      \
      .Attr<bool>("clamp")                        \
      .Attr<bool>("friction")                     \
      .Attr<bool>("contact_point")                \
      .Attr<double>("max_overlap")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotPairForcesF32, PairForces<ffi::F32>, JAXROT_PAIR_FORCES_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotPairForcesF64, PairForces<ffi::F64>, JAXROT_PAIR_FORCES_BINDING(ffi::F64));

