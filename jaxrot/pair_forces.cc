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
// Inputs:  d, v, omega (N, 3), d the displacements since the list was built; radius (N,); idx (N, K)
//          int32, N = empty slot, each row's neighbours first (a row ends at its first empty slot);
//          offset (3, N, K), the pairs' separations x_i - x_j when the list was built (minimum image),
//          so that x_ij = offset + d_i - d_j (no periodic image to find here);
//          k_n, gamma_n, gamma_t, mu: 0-d. Outputs: force, torque (N, 3) on each sphere from its
//          pairs; overlap: 0-d int32, the overlap guard's bits (see evaluate). Under vmap every
//          input and output carries the members' leading dimensions (one call, members in turn).
//
// A second handler is the reverse pass (what jax.vjp of those sums gives): the same inputs plus
// the cotangents g_force, g_torque (N, 3); outputs g_x, g_v, g_omega (N, 3) and g_params (4,),
// the cotangents of k_n, gamma_n, gamma_t, mu. It re-evaluates each touching pair and applies the
// chain rule by hand (rows_vjp); no intermediates are stored between the passes.

#include <algorithm>
#include <atomic>
#include <memory>
#include <vector>
#include <cmath>
#include <cstdint>
#include <limits>
#include <thread>

#include "ffi_parts.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Options {
  bool clamp;
  bool friction;
  bool contact_point;
  double max_overlap;
  double dt;
  double unresolved_fraction;
};

template <typename T>
T safe_sqrt(T s) { return s > T(0) ? std::sqrt(s) : T(0); }

// The inputs both handlers share, decoded once per call.
template <typename T>
struct Pairs : jaxrot::List<T> {
  T k_n, gamma_n, gamma_t, mu;
  Options o;
};

// One touching pair (i, j) under the lecture's law: what the forward sums need (force f on i,
// torque arm x n x F_t) and what the backward pass reuses.
template <typename T>
struct Contact {
  T n[3], inv, overlap, r_i, r_j;  // unit normal j -> i, 1/|x_ij|, overlap, arms
  T vij[3], v_n, f_raw, f_n;       // relative velocity, x_hat . v_ij, normal force before/after the clamp
  T s[3], u[3], slip, cap, scale;  // spin R_i w_i + R_j w_j, surface velocity, |u|, mu |f_n|, |F_t| / |u|
  bool sliding;
  T t[3], c[3], f[3];              // F_t, n x F_t, the total force on i
};

// Evaluates pair (i, j) into p; false if it is not touching (then p is unspecified).
// ORs into `flags` bit 1 if the overlap exceeds max_overlap x the smaller radius, and bit 2 if such an
// overlap also changes by more than unresolved_fraction of itself in one step (|v_n| dt): the overlap
// guard of jaxrot.forces.overlap_flags.
template <typename T>
inline bool evaluate(const Pairs<T>& in, int64_t i, int64_t k, int64_t j, Contact<T>& p, int& flags) {
  const T *x = in.x, *v = in.v, *w = in.w;
  const Options& o = in.o;
  const int64_t slot = i * in.K + k, plane = in.n * in.K;
  T d[3];
  for (int c = 0; c < 3; ++c) d[c] = in.offset[c * plane + slot] + (x[3 * i + c] - x[3 * j + c]);
  const T sq = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
  p.r_i = in.radius[i];
  p.r_j = in.radius[j];
  const T reach = (p.r_i + p.r_j) * T(1.001);
  if (sq > reach * reach) return false;  // clearly apart: skip the square root (the exact test follows)
  const T r = safe_sqrt(sq);
  p.overlap = p.r_i + p.r_j - r;
  if (!(p.overlap > T(0))) return false;
  const bool deep = p.overlap > T(o.max_overlap) * std::min(p.r_i, p.r_j);
  if (o.contact_point) {
    p.r_i = p.r_i - T(0.5) * p.overlap;
    p.r_j = p.r_j - T(0.5) * p.overlap;
  }
  p.inv = r > T(0) ? T(1) / r : T(0);
  for (int c = 0; c < 3; ++c) {
    p.n[c] = d[c] * p.inv;
    p.vij[c] = v[3 * i + c] - v[3 * j + c];
  }
  p.v_n = p.n[0] * p.vij[0] + p.n[1] * p.vij[1] + p.n[2] * p.vij[2];
  if (deep) flags |= std::abs(p.v_n) * T(o.dt) > T(o.unresolved_fraction) * p.overlap ? 3 : 1;
  p.f_raw = in.k_n * p.overlap - in.gamma_n * p.v_n;
  p.f_n = o.clamp ? std::max(p.f_raw, T(0)) : p.f_raw;
  for (int c = 0; c < 3; ++c) p.f[c] = p.n[c] * p.f_n;
  if (!o.friction) return true;
  for (int c = 0; c < 3; ++c) p.s[c] = w[3 * i + c] * p.r_i + w[3 * j + c] * p.r_j;
  // v_surf = v_ij - n (n . v_ij) + n x spin
  const T* n = p.n;
  p.u[0] = p.vij[0] - n[0] * p.v_n + (n[1] * p.s[2] - n[2] * p.s[1]);
  p.u[1] = p.vij[1] - n[1] * p.v_n + (n[2] * p.s[0] - n[0] * p.s[2]);
  p.u[2] = p.vij[2] - n[2] * p.v_n + (n[0] * p.s[1] - n[1] * p.s[0]);
  p.slip = safe_sqrt(p.u[0] * p.u[0] + p.u[1] * p.u[1] + p.u[2] * p.u[2]);
  p.cap = in.mu * std::abs(p.f_n);
  p.sliding = (in.gamma_t * p.slip > p.cap) || (p.cap == T(0) && in.gamma_t > T(0));
  p.scale = p.sliding ? p.cap / (p.slip > T(0) ? p.slip : T(1)) : in.gamma_t;
  for (int c = 0; c < 3; ++c) {
    p.t[c] = p.u[c] * -p.scale;
    p.f[c] += p.t[c];
  }
  p.c[0] = n[1] * p.t[2] - n[2] * p.t[1];
  p.c[1] = n[2] * p.t[0] - n[0] * p.t[2];
  p.c[2] = n[0] * p.t[1] - n[1] * p.t[0];
  return true;
}

// Rows [begin, end): every pair (i, j) with j > i in row i, once, added to both spheres
// (Newton's third law: F_j = -F_i; the tangential force flips with the normal, so the torque on j
// is the same n x F_t with j's arm). The list holds every pair in both rows, so this visits each
// pair exactly once. Returns the overlap flags (see evaluate).
template <typename T>
int rows(const Pairs<T>& in, int64_t begin, int64_t end, T* force, T* torque) {
  int flags = 0;
  const int64_t n = in.n, K = in.K;
  Contact<T> p;
  for (int64_t i = begin; i < end; ++i) {
    T f[3] = {0, 0, 0}, tq[3] = {0, 0, 0};
    for (int64_t k = 0; k < K; ++k) {
      const int32_t j = in.idx[i * K + k];
      if (j >= n) break;      // an empty slot: the rest of the row is empty (rows are front-packed)
      if (j <= i) continue;   // the pair's other row, or itself
      if (!evaluate(in, i, k, j, p, flags)) continue;
      for (int c = 0; c < 3; ++c) {
        f[c] += p.f[c];
        force[3 * j + c] -= p.f[c];
      }
      if (in.o.friction) {  // torque from F_t acting at -arm n from each centre: (n x F_t) (-arm)
        for (int c = 0; c < 3; ++c) {
          tq[c] += p.c[c] * -p.r_i;
          torque[3 * j + c] += p.c[c] * -p.r_j;
        }
      }
    }
    for (int c = 0; c < 3; ++c) {
      force[3 * i + c] += f[c];
      torque[3 * i + c] += tq[c];
    }
  }
  return flags;
}

// The reverse pass of `rows`: given the cotangents g_force, g_torque (N, 3) of its sums, adds the
// cotangents of x, v, omega (N, 3) and of (k_n, gamma_n, gamma_t, mu) into g_x, g_v, g_w, g_p,
// pair by pair, with the derivative conventions of the pure-JAX reference under jax.vjp (zero
// derivative of |.| at zero slip and of the normal at coincident centres, 1/2 at the clamp's kink).
// With L = gF_i . F + gF_j . (-F) + gT_i . (-R_i c) + gT_j . (-R_j c), F = n f_n + F_t, c = n x F_t.
template <typename T>
void rows_vjp(const Pairs<T>& in, int64_t begin, int64_t end, const T* g_force, const T* g_torque, T* g_x,
              T* g_v, T* g_w, T* g_p) {
  int flags = 0;  // the forward pass reports them
  const int64_t n = in.n, K = in.K;
  const T *w = in.w, k_n = in.k_n, gamma_n = in.gamma_n, mu = in.mu;
  const Options& o = in.o;
  Contact<T> p;
  double g_kn = 0, g_gn = 0, g_gt = 0, g_mu = 0;  // sums over all pairs of a part: in double also for float32
  for (int64_t i = begin; i < end; ++i) {
    for (int64_t k = 0; k < K; ++k) {
      const int32_t j = in.idx[i * K + k];
      if (j >= n) break;
      if (j <= i) continue;
      if (!evaluate(in, i, k, j, p, flags)) continue;
      const T* nn = p.n;
      T gf[3], gn[3] = {0, 0, 0}, gv[3], gs[3] = {0, 0, 0};  // cotangents of F, n, v_ij, spin
      for (int c = 0; c < 3; ++c) gf[c] = g_force[3 * i + c] - g_force[3 * j + c];
      T g_fn = nn[0] * gf[0] + nn[1] * gf[1] + nn[2] * gf[2];
      T g_overlap = 0, g_vn = 0;
      for (int c = 0; c < 3; ++c) gn[c] = p.f_n * gf[c];
      if (o.friction) {
        T a[3], gt[3], gu[3];
        for (int c = 0; c < 3; ++c) a[c] = -(p.r_i * g_torque[3 * i + c] + p.r_j * g_torque[3 * j + c]);
        const T g_ri = -(g_torque[3 * i] * p.c[0] + g_torque[3 * i + 1] * p.c[1] + g_torque[3 * i + 2] * p.c[2]);
        const T g_rj = -(g_torque[3 * j] * p.c[0] + g_torque[3 * j + 1] * p.c[1] + g_torque[3 * j + 2] * p.c[2]);
        // c = n x t: g_n += t x a, g_t += a x n
        gn[0] += p.t[1] * a[2] - p.t[2] * a[1];
        gn[1] += p.t[2] * a[0] - p.t[0] * a[2];
        gn[2] += p.t[0] * a[1] - p.t[1] * a[0];
        gt[0] = gf[0] + (a[1] * nn[2] - a[2] * nn[1]);
        gt[1] = gf[1] + (a[2] * nn[0] - a[0] * nn[2]);
        gt[2] = gf[2] + (a[0] * nn[1] - a[1] * nn[0]);
        // t = -scale u
        const T g_scale = -(p.u[0] * gt[0] + p.u[1] * gt[1] + p.u[2] * gt[2]);
        for (int c = 0; c < 3; ++c) gu[c] = -p.scale * gt[c];
        if (p.sliding) {  // scale = cap / slip (slip taken as 1 where it is 0)
          const T denom = p.slip > T(0) ? p.slip : T(1);
          const T g_cap = g_scale / denom;
          if (p.slip > T(0)) {
            const T g_slip = -g_scale * p.cap / (p.slip * p.slip);
            for (int c = 0; c < 3; ++c) gu[c] += g_slip * p.u[c] / p.slip;
          }
          // cap = mu |f_n|
          g_mu += g_cap * std::abs(p.f_n);
          g_fn += g_cap * mu * (p.f_n >= T(0) ? T(1) : T(-1));  // d|f|/df = 1 at 0, as jnp.abs
        } else {
          g_gt += g_scale;
        }
        // u = v_ij - n (n . v_ij) + n x s
        const T n_gu = nn[0] * gu[0] + nn[1] * gu[1] + nn[2] * gu[2];
        for (int c = 0; c < 3; ++c) {
          gv[c] = gu[c] - nn[c] * n_gu;
          gn[c] += -p.v_n * gu[c] - n_gu * p.vij[c];
        }
        gn[0] += p.s[1] * gu[2] - p.s[2] * gu[1];
        gn[1] += p.s[2] * gu[0] - p.s[0] * gu[2];
        gn[2] += p.s[0] * gu[1] - p.s[1] * gu[0];
        gs[0] = gu[1] * nn[2] - gu[2] * nn[1];
        gs[1] = gu[2] * nn[0] - gu[0] * nn[2];
        gs[2] = gu[0] * nn[1] - gu[1] * nn[0];
        // s = w_i r_i + w_j r_j
        T g_arm_i = g_ri, g_arm_j = g_rj;
        for (int c = 0; c < 3; ++c) {
          g_w[3 * i + c] += p.r_i * gs[c];
          g_w[3 * j + c] += p.r_j * gs[c];
          g_arm_i += w[3 * i + c] * gs[c];
          g_arm_j += w[3 * j + c] * gs[c];
        }
        if (o.contact_point) g_overlap += T(-0.5) * (g_arm_i + g_arm_j);  // arms R - overlap / 2
      } else {
        for (int c = 0; c < 3; ++c) gv[c] = 0;
      }
      // f_n = max(f_raw, 0) with the clamp (derivative 1/2 at the kink, as jnp.maximum), f_raw = k_n overlap - gamma_n v_n
      T g_raw = g_fn;
      if (o.clamp) g_raw = p.f_raw > T(0) ? g_fn : (p.f_raw < T(0) ? T(0) : T(0.5) * g_fn);
      g_kn += g_raw * p.overlap;
      g_gn += -g_raw * p.v_n;
      g_overlap += g_raw * k_n;
      g_vn += -gamma_n * g_raw;
      // v_n = n . v_ij
      for (int c = 0; c < 3; ++c) {
        gn[c] += g_vn * p.vij[c];
        gv[c] += g_vn * nn[c];
      }
      // n = d / r, overlap = R_i + R_j - r: g_d = (g_n - n (n . g_n)) / r - g_overlap n
      const T n_gn = nn[0] * gn[0] + nn[1] * gn[1] + nn[2] * gn[2];
      for (int c = 0; c < 3; ++c) {
        const T gd = (gn[c] - nn[c] * n_gn) * p.inv - g_overlap * nn[c];
        g_x[3 * i + c] += gd;
        g_x[3 * j + c] -= gd;
        g_v[3 * i + c] += gv[c];
        g_v[3 * j + c] -= gv[c];
      }
    }
  }
  g_p[0] += T(g_kn);
  g_p[1] += T(g_gn);
  g_p[2] += T(g_gt);
  g_p[3] += T(g_mu);
}

// Runs body(begin, end, sums) over the rows in parts on the calling thread and XLA's intra-op
// pool (ffi_parts.h). Each worker adds into its own zeroed `width` sums (a pair adds to both of its
// spheres, which other workers' rows may hold); returns the workers' sums added up, and the OR of
// what the body calls returned. Parallel only beyond a few tens of thousands of slots: a task
// hand-over costs microseconds.
template <typename T, typename Body>
int over_rows(ffi::ThreadPool& pool, int64_t n, int64_t K, int64_t width, std::vector<T>& total, Body body) {
  const int64_t count = jaxrot::parts_for(pool, n * K, 16384);
  const int64_t workers = jaxrot::workers_for(pool, count);
  total.assign(static_cast<size_t>(width), T(0));
  auto scratch = std::make_shared<std::vector<T>>(static_cast<size_t>(width * (workers - 1)), T(0));
  T* first = total.data();
  const int flags = jaxrot::in_parts(pool, count, workers, [=](int64_t part, int64_t worker) {
    T* sums = worker == 0 ? first : scratch->data() + width * (worker - 1);
    return body(n * part / count, n * (part + 1) / count, sums);
  });
  for (int64_t t = 1; t < workers; ++t) {
    const T* mine = scratch->data() + width * (t - 1);
    for (int64_t a = 0; a < width; ++a) total[a] += mine[a];
  }
  return flags;
}

// The shared inputs of member b of a call, or false if they do not have the shapes of
// jaxrot::list_members or the parameters are not one per member; `members` is their number.
template <ffi::DataType DT>
bool decode(ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> omega, ffi::Buffer<DT> radius,
            ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> offset, ffi::Buffer<DT> k_n, ffi::Buffer<DT> gamma_n, ffi::Buffer<DT> gamma_t,
            ffi::Buffer<DT> mu, const Options& o, int64_t b, Pairs<ffi::NativeType<DT>>& in, int64_t& members) {
  int64_t n, K;
  members = jaxrot::list_members<DT>(x, v, omega, radius, idx, offset, n, K);
  if (!(members > 0 && static_cast<int64_t>(k_n.element_count()) == members &&
        static_cast<int64_t>(gamma_n.element_count()) == members &&
        static_cast<int64_t>(gamma_t.element_count()) == members && static_cast<int64_t>(mu.element_count()) == members))
    return false;
  static_cast<jaxrot::List<ffi::NativeType<DT>>&>(in) = jaxrot::list_member<DT>(x, v, omega, radius, idx, offset, n, K, b);
  in.k_n = k_n.typed_data()[b];
  in.gamma_n = gamma_n.typed_data()[b];
  in.gamma_t = gamma_t.typed_data()[b];
  in.mu = mu.typed_data()[b];
  in.o = o;
  return true;
}

template <ffi::DataType DT>
ffi::Error PairForces(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> omega,
                      ffi::Buffer<DT> radius, ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> offset,
                      ffi::Buffer<DT> k_n, ffi::Buffer<DT> gamma_n, ffi::Buffer<DT> gamma_t, ffi::Buffer<DT> mu,
                      ffi::ResultBuffer<DT> force, ffi::ResultBuffer<DT> torque,
                      ffi::ResultBuffer<ffi::S32> overlap, bool clamp, bool friction, bool contact_point,
                      double max_overlap, double dt, double unresolved_fraction) {
  using T = ffi::NativeType<DT>;
  const Options o{clamp, friction, contact_point, max_overlap, dt, unresolved_fraction};
  Pairs<T> in;
  int64_t members = 1;
  std::vector<T> sums;  // force (3N), torque (3N)
  for (int64_t b = 0; b < members; ++b) {  // the members of a vmap one after another, each in parts
    if (!decode<DT>(x, v, omega, radius, idx, offset, k_n, gamma_n, gamma_t, mu, o, b, in, members)) {
      return ffi::Error::InvalidArgument("jaxrot pair forces: expected x (..., N, 3) and idx (..., N, K)");
    }
    const int64_t n = in.n;
    const int flags = over_rows<T>(pool, n, in.K, 6 * n, sums, [&](int64_t begin, int64_t end, T* out) {
      return rows<T>(in, begin, end, out, out + 3 * n);
    });
    std::copy(sums.begin(), sums.begin() + 3 * n, force->typed_data() + b * 3 * n);
    std::copy(sums.begin() + 3 * n, sums.end(), torque->typed_data() + b * 3 * n);
    overlap->typed_data()[b] = flags;
  }
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error PairForcesVjp(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> omega,
                         ffi::Buffer<DT> radius, ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> offset,
                         ffi::Buffer<DT> k_n, ffi::Buffer<DT> gamma_n, ffi::Buffer<DT> gamma_t, ffi::Buffer<DT> mu,
                         ffi::Buffer<DT> g_force, ffi::Buffer<DT> g_torque, ffi::ResultBuffer<DT> g_x,
                         ffi::ResultBuffer<DT> g_v, ffi::ResultBuffer<DT> g_omega, ffi::ResultBuffer<DT> g_params,
                         bool clamp, bool friction, bool contact_point, double max_overlap, double dt,
                         double unresolved_fraction) {
  using T = ffi::NativeType<DT>;
  Pairs<T> in;
  int64_t members = 1;
  if (!decode<DT>(x, v, omega, radius, idx, offset, k_n, gamma_n, gamma_t, mu,
                  {clamp, friction, contact_point, max_overlap, dt, unresolved_fraction}, 0, in, members) ||
      members != 1) {  // (reverse mode runs once per member: compiled._sequential)
    return ffi::Error::InvalidArgument("jaxrot pair forces vjp: expected x (N, 3) and idx (N, K)");
  }
  const int64_t n = in.n;
  const T *gfp = g_force.typed_data(), *gtp = g_torque.typed_data();
  std::vector<T> sums;  // g_x, g_v, g_omega (3N each), g_params (4)
  over_rows<T>(pool, n, in.K, 9 * n + 4, sums, [&](int64_t begin, int64_t end, T* out) {
    rows_vjp<T>(in, begin, end, gfp, gtp, out, out + 3 * n, out + 6 * n, out + 9 * n);
    return 0;
  });
  std::copy(sums.begin(), sums.begin() + 3 * n, g_x->typed_data());
  std::copy(sums.begin() + 3 * n, sums.begin() + 6 * n, g_v->typed_data());
  std::copy(sums.begin() + 6 * n, sums.begin() + 9 * n, g_omega->typed_data());
  std::copy(sums.begin() + 9 * n, sums.end(), g_params->typed_data());
  return ffi::Error::Success();
}

}  // namespace

#define JAXROT_PAIR_INPUTS(DT)                    \
      JAXROT_LIST_INPUTS(DT)                      \
      .Arg<ffi::Buffer<DT>>()       /* k_n */     \
      .Arg<ffi::Buffer<DT>>()       /* gamma_n */ \
      .Arg<ffi::Buffer<DT>>()       /* gamma_t */ \
      .Arg<ffi::Buffer<DT>>()       /* mu */

#define JAXROT_PAIR_OPTIONS                       \
      .Attr<bool>("clamp")                        \
      .Attr<bool>("friction")                     \
      .Attr<bool>("contact_point")                \
      .Attr<double>("max_overlap")                \
      .Attr<double>("dt")                         \
      .Attr<double>("unresolved_fraction")

#define JAXROT_PAIR_FORCES_BINDING(DT)            \
  ffi::Ffi::Bind() JAXROT_PAIR_INPUTS(DT)         \
      .Ret<ffi::Buffer<DT>>()       /* force */   \
      .Ret<ffi::Buffer<DT>>()       /* torque */  \
      .Ret<ffi::Buffer<ffi::S32>>() /* overlap flags */ \
      JAXROT_PAIR_OPTIONS

#define JAXROT_PAIR_FORCES_VJP_BINDING(DT)        \
  ffi::Ffi::Bind() JAXROT_PAIR_INPUTS(DT)         \
      .Arg<ffi::Buffer<DT>>()       /* g_force */ \
      .Arg<ffi::Buffer<DT>>()       /* g_torque */ \
      .Ret<ffi::Buffer<DT>>()       /* g_x */     \
      .Ret<ffi::Buffer<DT>>()       /* g_v */     \
      .Ret<ffi::Buffer<DT>>()       /* g_omega */ \
      .Ret<ffi::Buffer<DT>>()       /* g_params: k_n, gamma_n, gamma_t, mu */ \
      JAXROT_PAIR_OPTIONS

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotPairForcesF32, PairForces<ffi::F32>, JAXROT_PAIR_FORCES_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotPairForcesF64, PairForces<ffi::F64>, JAXROT_PAIR_FORCES_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotPairForcesVjpF32, PairForcesVjp<ffi::F32>, JAXROT_PAIR_FORCES_VJP_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotPairForcesVjpF64, PairForcesVjp<ffi::F64>, JAXROT_PAIR_FORCES_VJP_BINDING(ffi::F64));
