// LAMMPS' granular laws summed over a dense neighbour list with their per-contact history, as one
// compiled loop: XLA FFI handlers for the CPU. Pair granular (jaxrot.laws.Granular) and, as a branch
// of its own (gran_history), gran/hooke/history and gran/hertz/history (jaxrot.laws.GranHistory).
// Two handlers share the law (touch): GranularForces takes the neighbour list's pairs and computes
// their geometry; GranularBlock takes candidates whose geometry is given (the walls' block,
// jaxrot.contacts.Contacts).
//
// It computes what jaxrot.contacts.pair_contacts, the law's block and forget and the sums over
// candidates in jaxrot.forces compute (the pure-JAX reference, jaxrot.forces.reference_pair_sums;
// GranularBlock's is reference_block_sums), to roundoff, slot by slot: row i evaluates each of its
// slots (i, j) and adds the force on i only, so the rows own their outputs (no scatter, no per-thread
// sums) and every slot's history is updated where it lies, as the reference does. Slots not in
// contact get a zero history (forget); a row's empty slots are not visited: their history is zero
// on input (the remap's and this loop's invariant) and stays so, as the reference writes it.
//
// The sub-models it takes (the rest stay in pure JAX: jaxrot.compiled_granular.unsupported says which):
//   normal: hooke, hertz, hertz/material, dmt; damping: velocity, mass_velocity, viscoelastic, tsuji;
//   tangential: linear_nohistory, linear_history, mindlin, mindlin_rescale (kt from E, nu or given);
//   rolling: none, sds, constant, epsd2; twisting: none, sds, marshall; limit_damping; no smoothing.
//
// Inputs:  d, v, omega (N, 3), d the displacements since the list was built; radius (N,);
//          idx (N, K) int32, N = empty slot, each row's neighbours first; offset (3, N, K), the pairs'
//          separations x_i - x_j at the rebuild, so x_ij = offset + d_i - d_j; mass (N,); params
//          (tables, 14), the GranularParams fields in their order (GranParams (tables, 5) with law = 1), a
//          row per species pair (one row without species); pair (N, K) int32, each slot's row in params
//          (a S + b for species a and b), or empty with one row; dt 0-d, the step the history advances by;
//          the history: shear x, y, z, a_prev, roll x, y, z, twist, each (N, K), or empty where the
//          options carry none. Outputs: force, torque (N, 3); the overlap guard's bits (0-d int32);
//          the new history (same shapes). Under vmap every input and output carries the members'
//          leading dimensions (one call, members in turn).
// GranularBlock's inputs: normal, v_ij, spin, omega_ij (3, N, C) and overlap, arm, radius_i,
//          radius_eff, mass_eff, size (N, C), the Contacts fields of C candidates per sphere (overlap
//          0 where the candidate is not a contact), then params, pair (N, C), dt and the history (N, C)
//          as above;
//          its outputs as GranularForces'. The option wall (which GranularForces' pairs ignore): the
//          candidates are walls (pair granular's lever arm R_i, not R_i - delta/2).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "ffi_parts.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kParams = 14;  // GranularParams: kn E nu cohesion damp kt xt mu k_roll gamma_roll mu_roll
                             // k_twist gamma_twist mu_twist
constexpr int kGranParams = 5;  // GranParams: kn kt gamman gammat xmu
constexpr int kHistory = 8;  // shear x y z, a_prev, roll x y z, twist
constexpr double kPi = 3.14159265358979323846;
constexpr double kEpsilon = 1e-10;  // LAMMPS': below it a history vector already lies in the tangent plane

enum Normal { HOOKE = 0, HERTZ = 1, HERTZ_MATERIAL = 2, DMT = 3 };
enum Damping { VELOCITY = 0, MASS_VELOCITY = 1, VISCOELASTIC = 2, TSUJI = 3 };
enum Tangential { NO_HISTORY = 0, LINEAR_HISTORY = 1, MINDLIN = 2, MINDLIN_RESCALE = 3 };
enum Rolling { ROLL_NONE = 0, ROLL_SDS = 1, ROLL_CONSTANT = 2, ROLL_EPSD2 = 3 };
enum Twisting { TWIST_NONE = 0, TWIST_SDS = 1, TWIST_MARSHALL = 2 };
enum LawKind { GRANULAR = 0, GRAN_HISTORY = 1 };  // pair granular, or gran/hooke/history and gran/hertz/history

// The handlers' attributes (decoded by name: XLA_FFI_REGISTER_STRUCT_ATTR_DECODING below).
struct Options {
  int64_t law, normal, damping, tangential, rolling, twisting;
  bool kt_from_material, limit_damping, contact_point, update, wall;
  double max_overlap, flag_dt, unresolved_fraction;
};

template <typename T>
T safe_sqrt(T s) { return s > T(0) ? std::sqrt(s) : T(0); }

template <typename T>
T norm3(const T* a) { return safe_sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]); }

template <typename T>
T dot3(const T* a, const T* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

template <typename T>
void cross3(const T* a, const T* b, T* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

template <typename T>
T inv_or_zero(T k) { return k != T(0) ? T(1) / k : T(0); }

// One species pair's parameters after LAMMPS' setup: the normal stiffness k ((4/3) E* for a material),
// kt (8 G* with kt_from_material), damp (tsuji's alpha(e)).
template <typename T>
struct Coefficients {
  T k, kt, damp, xt, mu, cohesion, k_roll, gamma_roll, mu_roll, k_twist, gamma_twist, mu_twist;
  T gamman, gammat;  // gran/*/history's (with k = kn, kt, mu = xmu)
};

// One member's law: its parameters per species pair, options and history buffers (the slots', or the
// candidates').
template <typename T>
struct Law {
  const T* hist[kHistory];  // nullptr where the options carry none
  T* out_hist[kHistory];
  T dt;
  std::vector<Coefficients<T>> table;  // [a S + b] for species a, b (one entry without species)
  const int32_t* pair = nullptr;       // each slot's entry, or nullptr: entry 0 for every slot
  Options o;
  const Coefficients<T>& at(int64_t slot) const { return table[pair ? pair[slot] : 0]; }
};

// One member's pairs: the list's inputs and the masses.
template <typename T>
struct Pairs : jaxrot::List<T>, Law<T> {
  const T* mass;
};

// One member's candidates with their geometry given (GranularBlock): (3, N, C) and (N, C) arrays.
template <typename T>
struct Block : Law<T> {
  int64_t n, C;
  const T *normal, *v_ij, *spin, *omega_ij, *overlap, *arm, *radius_i, *radius_eff, *mass_eff, *size;
};

// h turned into the plane normal to n keeping its length (zero if it lies along n): _rotate_rescale.
template <typename T>
void rotate_rescale(T* h, const T* n) {
  const T length = norm3(h);
  const T along = dot3(h, n);
  for (int c = 0; c < 3; ++c) h[c] -= n[c] * along;
  const T projected = norm3(h);
  const T s = projected > T(0) ? length / projected : T(0);
  for (int c = 0; c < 3; ++c) h[c] *= s;
}

// One history spring-dashpot (granular.py _spring_dashpot, smoothing 0): h grows by rate dt update,
// f = -k h - gamma rate capped at crit; at the cap h becomes the displacement whose force is the capped
// one; a zero h (before the cap) gives a zero force there.
template <typename T>
void spring_dashpot(T* h, const T* rate, T k, T gamma, T crit, T step, T* f) {
  T damping[3];
  for (int c = 0; c < 3; ++c) {
    h[c] = h[c] + rate[c] * step;
    damping[c] = rate[c] * -gamma;
    f[c] = h[c] * -k + damping[c];
  }
  const T fmag = norm3(f);
  const bool slip = fmag > crit;
  const bool held = norm3(h) != T(0);
  const T scale = slip ? crit / fmag : T(1);
  const T factor = (slip && !held) ? T(0) : scale;
  for (int c = 0; c < 3; ++c) f[c] *= factor;
  if (slip && held) {
    const T ik = -inv_or_zero(k);
    for (int c = 0; c < 3; ++c) h[c] = (f[c] - damping[c]) * ik;
  }
}

// One touching slot of gran/hooke/history or gran/hertz/history (jaxrot.laws.GranHistory.block): the
// Cundall-Strack spring h grows by v_s dt and loses its normal part; F_t = -p (kt h + m gammat v_s),
// at Coulomb slip scaled to xmu |F_n| with h reset to the displacement of the capped force. Adds the
// force and the torque -arm n x F_t on i into f_i, t_i; h is the slot's history (in: the old, out: new).
template <typename T>
void gran_history(const Coefficients<T>& p, bool hertz, bool limit_damping, T dt, T delta, T r_eff, T m, T v_n,
                  const T* nn, const T* v_s, T arm, T* h, T* f_i, T* t_i) {
  const T poly = hertz ? safe_sqrt(delta * r_eff) : T(1);
  T f_n = poly * (p.k * delta - m * p.gamman * v_n);
  if (limit_damping) f_n = std::max(f_n, T(0));
  for (int c = 0; c < 3; ++c) h[c] = h[c] + v_s[c] * dt;
  const bool held = norm3(h) != T(0);  // |h| before the projection, as LAMMPS tests it
  const T along = dot3(nn, h);
  for (int c = 0; c < 3; ++c) h[c] = h[c] - nn[c] * along;
  const T drag = m * p.gammat;
  T f_t[3];
  for (int c = 0; c < 3; ++c) f_t[c] = (h[c] * p.kt + v_s[c] * drag) * -poly;
  const T fs = norm3(f_t);
  const T cap = p.mu * std::abs(f_n);
  const bool slip = fs > cap;
  const T ratio = slip ? cap / (fs > T(0) ? fs : T(1)) : T(1);
  if (slip && held) {  // the displacement whose force is the capped one
    const T per = drag / (p.kt > T(0) ? p.kt : T(1));
    for (int c = 0; c < 3; ++c) {
      const T lag = v_s[c] * per;
      h[c] = (h[c] + lag) * ratio - lag;
    }
  }
  const T scale = (slip && !held) ? T(0) : ratio;
  T c_t[3];
  for (int c = 0; c < 3; ++c) f_t[c] *= scale;
  cross3(nn, f_t, c_t);
  for (int c = 0; c < 3; ++c) {
    f_i[c] += nn[c] * f_n + f_t[c];
    t_i[c] += c_t[c] * -arm;
  }
}

// The overlap guard's bits of one contact (1: an overlap beyond max_overlap x size, the smaller
// radius; 2: one that also changes by more than unresolved_fraction of itself in a step).
template <typename T>
int overlap_bits(const Options& o, T delta, T size, T v_n) {
  if (!(delta > T(o.max_overlap) * size)) return 0;
  return std::abs(v_n) * T(o.flag_dt) > T(o.unresolved_fraction) * delta ? 3 : 1;
}

// A candidate's new history (0 where forgotten), as the law's history keys hold it.
template <typename T>
struct Memory {
  T shear[3] = {0, 0, 0}, a_prev = 0, roll[3] = {0, 0, 0}, twist = 0;
};

// One touching candidate, history slot `slot`: adds the law's force and torque on i into f_i, t_i and
// fills its new history. delta: the overlap; nn: the unit normal from j to i; v_ij, w_ij: the relative
// velocity and spin; spin: the arms' R_i omega_i + R_j omega_j; v_n = nn . v_ij; arm: where F_t acts
// (forces' -arm n x F_t, gran/*/history's); lever: pair granular's (R_i - delta/2, a wall's R_i).
template <typename T>
void touch(const Law<T>& in, int64_t slot, T delta, T r_eff, T m, const T* nn, const T* v_ij, const T* w_ij,
           const T* spin, T v_n, T arm, T lever, T* f_i, T* t_i, Memory<T>& out) {
  const Options& o = in.o;
  const Coefficients<T>& p = in.at(slot);
  const T step = o.update ? in.dt : T(0);
  // the surface velocity v_t = v_ij - n v_n + n x spin
  T v_t[3], ns[3];
  cross3(nn, spin, ns);
  for (int c = 0; c < 3; ++c) v_t[c] = v_ij[c] - nn[c] * v_n + ns[c];
  if (o.law == GRAN_HISTORY) {
    for (int c = 0; c < 3; ++c) out.shear[c] = in.hist[c][slot];
    gran_history(p, o.normal == HERTZ, o.limit_damping, in.dt, delta, r_eff, m, v_n, nn, v_t, arm, out.shear, f_i,
                 t_i);
    return;
  }
  // normal: F_ne, the damping prefactor eta, F_n and the Coulomb limit F_crit
  const T a = safe_sqrt(delta * r_eff);
  T f_e = o.normal == HOOKE ? p.k * delta : p.k * a * delta;
  T pulloff = 0;
  if (o.normal == DMT) {
    pulloff = T(4.0 * kPi) * p.cohesion * r_eff;
    f_e = f_e - pulloff;
  }
  T eta;
  switch (o.damping) {
    case VELOCITY: eta = p.damp; break;
    case MASS_VELOCITY: eta = p.damp * m; break;
    case VISCOELASTIC: eta = p.damp * m * a; break;
    default: eta = p.damp * safe_sqrt(std::max(m * f_e / delta, T(0)));  // tsuji
  }
  T f_n = f_e - eta * v_n;
  if (o.limit_damping) f_n = std::max(f_n, T(0));
  const T crit = o.normal == DMT ? std::abs(f_e + T(2) * pulloff) : std::abs(f_n);
  const T eta_t = p.xt * eta;
  const T cap = p.mu * crit;
  T f_t[3];
  if (o.tangential == NO_HISTORY) {  // linear_nohistory
    const T speed = norm3(v_t);
    const T s = -(std::min(cap, eta_t * speed) * inv_or_zero(speed));
    for (int c = 0; c < 3; ++c) f_t[c] = v_t[c] * s;
  } else {
    T* h_s = out.shear;
    const T kk = o.tangential == LINEAR_HISTORY ? p.kt : p.kt * a;
    for (int c = 0; c < 3; ++c) h_s[c] = in.hist[c][slot];
    if (o.tangential == MINDLIN_RESCALE) {  // unloading shrinks the displacement with a
      const T prev = in.hist[3][slot];
      const T s = a < prev ? a / prev : T(1);
      for (int c = 0; c < 3; ++c) h_s[c] *= s;
      out.a_prev = o.update ? a : prev;
    }
    if (o.update && std::abs(dot3(h_s, nn)) * kk > T(kEpsilon) * cap) rotate_rescale(h_s, nn);
    spring_dashpot(h_s, v_t, kk, eta_t, cap, step, f_t);
  }
  T torque_ij[3], c_t[3];
  cross3(nn, f_t, c_t);
  for (int c = 0; c < 3; ++c) {
    f_i[c] += nn[c] * f_n + f_t[c];
    torque_ij[c] = c_t[c] * -lever;
  }
  if (o.rolling != ROLL_NONE) {
    T v_r[3], f_r[3], c_r[3];
    cross3(w_ij, nn, v_r);
    for (int c = 0; c < 3; ++c) v_r[c] *= r_eff;
    const T crit_r = p.mu_roll * crit;
    if (o.rolling == ROLL_CONSTANT) {
      const T s = -(crit_r * inv_or_zero(norm3(v_r)));
      for (int c = 0; c < 3; ++c) f_r[c] = v_r[c] * s;
    } else {
      T k_r = p.k_roll, gamma_r = p.gamma_roll;
      if (o.rolling == ROLL_EPSD2) {  // the normal stiffness dF_ne/ddelta sets the spring
        const T k_n = o.normal == HOOKE ? p.k : T(1.5) * p.k * a;
        k_r = T(2.25) * k_n * p.mu_roll * p.mu_roll;
        gamma_r = 0;
      }
      T* h_r = out.roll;
      for (int c = 0; c < 3; ++c) h_r[c] = in.hist[4 + c][slot];
      T old[3] = {h_r[0], h_r[1], h_r[2]};
      if (o.update && std::abs(dot3(h_r, nn)) * k_r > T(kEpsilon) * crit_r) rotate_rescale(h_r, nn);
      spring_dashpot(h_r, v_r, k_r, gamma_r, crit_r, step, f_r);
      if (!o.update) std::copy(old, old + 3, h_r);  // LAMMPS keeps the rolling history at setup
    }
    cross3(nn, f_r, c_r);
    for (int c = 0; c < 3; ++c) torque_ij[c] += c_r[c] * r_eff;
  }
  if (o.twisting != TWIST_NONE) {
    const T w_n = dot3(w_ij, nn);
    T k_tw = p.k_twist, g_tw = p.gamma_twist, mu_tw = p.mu_twist;
    if (o.twisting == TWIST_MARSHALL) {
      k_tw = T(0.5) * p.kt * a * a;
      g_tw = T(0.5) * eta_t * a * a;
      mu_tw = T(2.0 / 3.0) * p.mu * a;
    }
    const T angle = in.hist[7][slot] + w_n * step;
    const T m_tw = -k_tw * angle - g_tw * w_n;
    const T sign = w_n > T(0) ? T(1) : (w_n < T(0) ? T(-1) : T(0));
    const T m_crit = mu_tw * crit;
    const bool slip = std::abs(m_tw) > m_crit;
    out.twist = slip ? (m_crit * sign - g_tw * w_n) * inv_or_zero(k_tw) : angle;
    const T m_n = slip ? -m_crit * sign : m_tw;
    for (int c = 0; c < 3; ++c) torque_ij[c] += nn[c] * m_n;
  }
  for (int c = 0; c < 3; ++c) t_i[c] += torque_ij[c];
}

// Writes slot `slot`'s new history into the buffers the options carry.
template <typename T>
void store(const Law<T>& in, int64_t slot, const Memory<T>& h) {
  for (int c = 0; c < 3; ++c) {
    if (in.out_hist[c]) in.out_hist[c][slot] = h.shear[c];
    if (in.out_hist[4 + c]) in.out_hist[4 + c][slot] = h.roll[c];
  }
  if (in.out_hist[3]) in.out_hist[3][slot] = h.a_prev;
  if (in.out_hist[7]) in.out_hist[7][slot] = h.twist;
}

// Rows [begin, end): force and torque on each sphere from its slots, and each slot's new history.
// Returns the overlap guard's bits.
template <typename T>
int rows(const Pairs<T>& in, int64_t begin, int64_t end, T* force, T* torque) {
  const Options& o = in.o;
  const int64_t n = in.n, K = in.K, plane = n * K;
  int flags = 0;
  for (int64_t i = begin; i < end; ++i) {
    T f_i[3] = {0, 0, 0}, t_i[3] = {0, 0, 0};
    for (int64_t k = 0; k < K; ++k) {
      const int64_t slot = i * K + k;
      const int32_t j = in.idx[slot];
      // the rest of the row is empty (rows are front-packed), and an empty slot's history is zero
      // already: the remap starts every slot a rebuild fills from zero, and this loop leaves the empty
      // ones as they came (a history updated in place keeps them; else it starts as the input's copy)
      if (j >= n) break;
      Memory<T> h;  // forgotten unless the slot touches
      T x_ij[3];
      // (offset + d_i) - d_j, the reference's order: float32's overlap cancels in R_i + R_j - r
      for (int c = 0; c < 3; ++c) x_ij[c] = (in.offset[c * plane + slot] + in.x[3 * i + c]) - in.x[3 * j + c];
      const T r = safe_sqrt(dot3(x_ij, x_ij));
      const T r_i = in.radius[i], r_j = in.radius[j];
      const T delta = r_i + r_j - r;
      if (delta > T(0)) {
        const T inv = r > T(0) ? T(1) / r : T(0);
        T nn[3], v_ij[3], w_ij[3], spin[3];
        const T arm_i = o.contact_point ? r_i - T(0.5) * delta : r_i;
        const T arm_j = o.contact_point ? r_j - T(0.5) * delta : r_j;
        for (int c = 0; c < 3; ++c) {
          nn[c] = x_ij[c] * inv;
          v_ij[c] = in.v[3 * i + c] - in.v[3 * j + c];
          w_ij[c] = in.w[3 * i + c] - in.w[3 * j + c];
          spin[c] = in.w[3 * i + c] * arm_i + in.w[3 * j + c] * arm_j;
        }
        const T r_eff = r_i * r_j / (r_i + r_j);
        const T m_i = in.mass[i], m_j = in.mass[j];
        const T m = m_i * m_j / (m_i + m_j);
        const T v_n = dot3(nn, v_ij);
        flags |= overlap_bits(o, delta, std::min(r_i, r_j), v_n);
        touch(in, slot, delta, r_eff, m, nn, v_ij, w_ij, spin, v_n, arm_i, r_i - T(0.5) * delta, f_i, t_i, h);
      }
      store(in, slot, h);
    }
    for (int c = 0; c < 3; ++c) {
      force[3 * i + c] = f_i[c];
      torque[3 * i + c] = t_i[c];
    }
  }
  return flags;
}

// Rows [begin, end) of a block: force and torque on each sphere from its candidates, each candidate's
// new history, the overlap guard's bits.
template <typename T>
int block_rows(const Block<T>& in, int64_t begin, int64_t end, T* force, T* torque) {
  const int64_t C = in.C, plane = in.n * C;
  int flags = 0;
  for (int64_t i = begin; i < end; ++i) {
    T f_i[3] = {0, 0, 0}, t_i[3] = {0, 0, 0};
    for (int64_t k = 0; k < C; ++k) {
      const int64_t slot = i * C + k;
      const T delta = in.overlap[slot];
      Memory<T> h;
      if (delta > T(0)) {
        T nn[3], v_ij[3], w_ij[3], spin[3];
        for (int c = 0; c < 3; ++c) {
          nn[c] = in.normal[c * plane + slot];
          v_ij[c] = in.v_ij[c * plane + slot];
          w_ij[c] = in.omega_ij[c * plane + slot];
          spin[c] = in.spin[c * plane + slot];
        }
        const T v_n = dot3(nn, v_ij);
        const T r_i = in.radius_i[slot];
        flags |= overlap_bits(in.o, delta, in.size[slot], v_n);
        touch(in, slot, delta, in.radius_eff[slot], in.mass_eff[slot], nn, v_ij, w_ij, spin, v_n, in.arm[slot],
              in.o.wall ? r_i : r_i - T(0.5) * delta, f_i, t_i, h);
      }
      store(in, slot, h);
    }
    for (int c = 0; c < 3; ++c) {
      force[3 * i + c] = f_i[c];
      torque[3 * i + c] = t_i[c];
    }
  }
  return flags;
}

// A species pair's coefficients from its parameters p (the GranularParams fields in their order, or
// GranParams'), after LAMMPS' setup.
template <typename T>
Coefficients<T> coefficients(const Options& o, const T* p) {
  Coefficients<T> c{};
  if (o.law == GRAN_HISTORY) {
    c.k = p[0];
    c.kt = p[1];
    c.gamman = p[2];
    c.gammat = p[3];
    c.mu = p[4];
    return c;
  }
  const T kn = p[0], E = p[1], nu = p[2];
  c.cohesion = p[3];
  const bool material = o.normal == HERTZ_MATERIAL || o.normal == DMT;
  c.k = material ? T(4.0 / 3.0) * E / (T(2) * (T(1) - nu * nu)) : kn;
  c.kt = o.kt_from_material ? T(8) * E / (T(4) * (T(2) - nu) * (T(1) + nu)) : p[5];
  const T e = p[4];
  c.damp = o.damping != TSUJI ? e
      : T(1.2728) - T(4.2783) * e + T(11.087) * e * e - T(22.348) * e * e * e + T(27.467) * e * e * e * e -
        T(18.022) * e * e * e * e * e + T(4.8218) * e * e * e * e * e * e;
  c.xt = p[6];
  c.mu = p[7];
  c.k_roll = p[8];
  c.gamma_roll = p[9];
  c.mu_roll = p[10];
  c.k_twist = p[11];
  c.gamma_twist = p[12];
  c.mu_twist = p[13];
  return c;
}

int params_per_pair(const Options& o) { return o.law == GRAN_HISTORY ? kGranParams : kParams; }

// Member b's coefficients (params: (tables, P) per member, a row per species pair), its slots' species
// pairs (pair: per slot, or empty) and its history buffers (none where a buffer is empty).
template <ffi::DataType DT>
void set_law(Law<ffi::NativeType<DT>>& in, const Options& o, const ffi::Buffer<DT>& params,
             const ffi::Buffer<ffi::S32>& pair, const ffi::Buffer<DT>& dt, const ffi::Buffer<DT>* const* hist,
             ffi::ResultBuffer<DT>* const* outs, int64_t members, int64_t per, int64_t b) {
  for (int h = 0; h < kHistory; ++h) {
    const bool used = hist[h]->element_count() > 0;
    in.hist[h] = used ? hist[h]->typed_data() + b * per : nullptr;
    in.out_hist[h] = used ? (*outs[h])->typed_data() + b * per : nullptr;
    // the rows leave their empty slots unwritten: where XLA did not alias the output to the input,
    // the output starts as the input's copy (it always does through input_output_aliases)
    if (used && in.out_hist[h] != in.hist[h]) std::copy(in.hist[h], in.hist[h] + per, in.out_hist[h]);
  }
  in.dt = dt.typed_data()[b];
  in.o = o;
  const int64_t P = params_per_pair(o), tables = static_cast<int64_t>(params.element_count()) / (members * P);
  in.table.clear();
  for (int64_t a = 0; a < tables; ++a) in.table.push_back(coefficients(o, params.typed_data() + (b * tables + a) * P));
  in.pair = pair.element_count() > 0 ? pair.typed_data() + b * per : nullptr;
}

// The parameters', species pairs', dt's and history buffers' sizes for `members` members of `per`
// candidates each; every slot's species pair an entry of the table.
template <ffi::DataType DT>
ffi::Error check_law(const Options& o, const ffi::Buffer<DT>& params, const ffi::Buffer<ffi::S32>& pair,
                     const ffi::Buffer<DT>& dt, const ffi::Buffer<DT>* const* hist, ffi::ResultBuffer<DT>* const* outs,
                     int64_t members, int64_t per) {
  if (members == 0) return ffi::Error::Success();  // an empty batch: nothing to read
  const int64_t count = static_cast<int64_t>(params.element_count()), P = params_per_pair(o);
  if (!(count > 0 && count % (members * P) == 0 && static_cast<int64_t>(dt.element_count()) == members))
    return ffi::Error::InvalidArgument(
        "jaxrot granular forces: expected params (..., tables, P) and dt (...) per member");
  const int64_t tables = count / (members * P);
  const int64_t pairs = static_cast<int64_t>(pair.element_count());
  if (!((pairs == 0 && tables == 1) || pairs == members * per))
    return ffi::Error::InvalidArgument(
        "jaxrot granular forces: expected a species pair per candidate (..., N, K), or none with one table");
  const int32_t* code = pair.typed_data();
  for (int64_t s = 0; s < pairs; ++s)
    if (code[s] < 0 || code[s] >= tables)
      return ffi::Error::InvalidArgument("jaxrot granular forces: a species pair outside the parameter tables");
  for (int h = 0; h < kHistory; ++h) {
    const int64_t count = static_cast<int64_t>(hist[h]->element_count());
    if (!(count == 0 || count == members * per) || static_cast<int64_t>((*outs[h])->element_count()) != count)
      return ffi::Error::InvalidArgument(
          "jaxrot granular forces: a history input is neither (..., N, K) (a block's (..., N, C)) nor empty");
  }
  return ffi::Error::Success();
}

// One member's rows [0, n) in parts over XLA's threads (per: its candidates, which set the parts): the OR of
// the overlap bits that rows(begin, end) returns for each part.
template <typename Rows>
int in_row_parts(ffi::ThreadPool& pool, int64_t n, int64_t per, Rows rows) {
  const int64_t count = jaxrot::parts_for(pool, per, 16384);
  return jaxrot::in_parts(pool, count, jaxrot::workers_for(pool, count),
                          [&](int64_t part, int64_t) { return rows(n * part / count, n * (part + 1) / count); });
}

template <ffi::DataType DT>
ffi::Error GranularForces(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> omega,
                          ffi::Buffer<DT> radius, ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> offset,
                          ffi::Buffer<DT> mass, ffi::Buffer<DT> params, ffi::Buffer<ffi::S32> pair,
                          ffi::Buffer<DT> dt,
                          ffi::Buffer<DT> h0, ffi::Buffer<DT> h1, ffi::Buffer<DT> h2, ffi::Buffer<DT> h3,
                          ffi::Buffer<DT> h4, ffi::Buffer<DT> h5, ffi::Buffer<DT> h6, ffi::Buffer<DT> h7,
                          ffi::ResultBuffer<DT> force, ffi::ResultBuffer<DT> torque,
                          ffi::ResultBuffer<ffi::S32> overlap, ffi::ResultBuffer<DT> o0, ffi::ResultBuffer<DT> o1,
                          ffi::ResultBuffer<DT> o2, ffi::ResultBuffer<DT> o3, ffi::ResultBuffer<DT> o4,
                          ffi::ResultBuffer<DT> o5, ffi::ResultBuffer<DT> o6, ffi::ResultBuffer<DT> o7, Options o) {
  using T = ffi::NativeType<DT>;
  int64_t n, K;
  const int64_t members = jaxrot::list_members<DT>(x, v, omega, radius, idx, offset, n, K);
  if (members == 0 || static_cast<int64_t>(mass.element_count()) != members * n)
    return ffi::Error::InvalidArgument(
        "jaxrot granular forces: expected x (..., N, 3), idx (..., N, K), mass (..., N)");
  const int64_t per = n * K;
  const ffi::Buffer<DT>* hist[kHistory] = {&h0, &h1, &h2, &h3, &h4, &h5, &h6, &h7};
  ffi::ResultBuffer<DT>* outs[kHistory] = {&o0, &o1, &o2, &o3, &o4, &o5, &o6, &o7};
  if (ffi::Error bad = check_law<DT>(o, params, pair, dt, hist, outs, members, per); bad.failure()) return bad;
  for (int64_t b = 0; b < members; ++b) {  // the members of a vmap one after another, each in parts
    Pairs<T> in;
    static_cast<jaxrot::List<T>&>(in) = jaxrot::list_member<DT>(x, v, omega, radius, idx, offset, n, K, b);
    in.mass = mass.typed_data() + b * n;
    set_law<DT>(in, o, params, pair, dt, hist, outs, members, per, b);
    T* f = force->typed_data() + b * 3 * n;
    T* t = torque->typed_data() + b * 3 * n;
    overlap->typed_data()[b] = in_row_parts(pool, n, per,
                                            [&](int64_t lo, int64_t hi) { return rows<T>(in, lo, hi, f, t); });
  }
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error GranularBlock(ffi::ThreadPool pool, ffi::Buffer<DT> normal, ffi::Buffer<DT> v_ij, ffi::Buffer<DT> spin,
                         ffi::Buffer<DT> omega_ij, ffi::Buffer<DT> overlap, ffi::Buffer<DT> arm,
                         ffi::Buffer<DT> radius_i, ffi::Buffer<DT> radius_eff, ffi::Buffer<DT> mass_eff,
                         ffi::Buffer<DT> size, ffi::Buffer<DT> params, ffi::Buffer<ffi::S32> pair,
                         ffi::Buffer<DT> dt,
                         ffi::Buffer<DT> h0, ffi::Buffer<DT> h1, ffi::Buffer<DT> h2, ffi::Buffer<DT> h3,
                         ffi::Buffer<DT> h4, ffi::Buffer<DT> h5, ffi::Buffer<DT> h6, ffi::Buffer<DT> h7,
                         ffi::ResultBuffer<DT> force, ffi::ResultBuffer<DT> torque,
                         ffi::ResultBuffer<ffi::S32> flags, ffi::ResultBuffer<DT> o0, ffi::ResultBuffer<DT> o1,
                         ffi::ResultBuffer<DT> o2, ffi::ResultBuffer<DT> o3, ffi::ResultBuffer<DT> o4,
                         ffi::ResultBuffer<DT> o5, ffi::ResultBuffer<DT> o6, ffi::ResultBuffer<DT> o7, Options o) {
  using T = ffi::NativeType<DT>;
  const auto sd = overlap.dimensions();
  const size_t r = sd.size();
  auto bad = [] {
    return ffi::Error::InvalidArgument("jaxrot granular block: expected (..., 3, N, C) vectors, (..., N, C) scalars");
  };
  if (r < 2) return bad();
  const int64_t n = sd[r - 2], C = sd[r - 1], per = n * C;
  int64_t members = 1;
  for (size_t a = 0; a + 2 < r; ++a) members *= sd[a];
  for (const ffi::Buffer<DT>* vec : {&normal, &v_ij, &spin, &omega_ij})
    if (static_cast<int64_t>(vec->element_count()) != members * 3 * per) return bad();
  for (const ffi::Buffer<DT>* scalar : {&arm, &radius_i, &radius_eff, &mass_eff, &size})
    if (static_cast<int64_t>(scalar->element_count()) != members * per) return bad();
  const ffi::Buffer<DT>* hist[kHistory] = {&h0, &h1, &h2, &h3, &h4, &h5, &h6, &h7};
  ffi::ResultBuffer<DT>* outs[kHistory] = {&o0, &o1, &o2, &o3, &o4, &o5, &o6, &o7};
  if (ffi::Error e = check_law<DT>(o, params, pair, dt, hist, outs, members, per); e.failure()) return e;
  for (int64_t b = 0; b < members; ++b) {
    Block<T> in;
    set_law<DT>(in, o, params, pair, dt, hist, outs, members, per, b);
    in.n = n;
    in.C = C;
    in.normal = normal.typed_data() + b * 3 * per;
    in.v_ij = v_ij.typed_data() + b * 3 * per;
    in.spin = spin.typed_data() + b * 3 * per;
    in.omega_ij = omega_ij.typed_data() + b * 3 * per;
    in.overlap = overlap.typed_data() + b * per;
    in.arm = arm.typed_data() + b * per;
    in.radius_i = radius_i.typed_data() + b * per;
    in.radius_eff = radius_eff.typed_data() + b * per;
    in.mass_eff = mass_eff.typed_data() + b * per;
    in.size = size.typed_data() + b * per;
    T* f = force->typed_data() + b * 3 * n;
    T* t = torque->typed_data() + b * 3 * n;
    flags->typed_data()[b] = in_row_parts(pool, n, per,
                                          [&](int64_t lo, int64_t hi) { return block_rows<T>(in, lo, hi, f, t); });
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_REGISTER_STRUCT_ATTR_DECODING(
    Options, ffi::StructMember<int64_t>("law"), ffi::StructMember<int64_t>("normal"),
    ffi::StructMember<int64_t>("damping"), ffi::StructMember<int64_t>("tangential"),
    ffi::StructMember<int64_t>("rolling"), ffi::StructMember<int64_t>("twisting"),
    ffi::StructMember<bool>("kt_from_material"), ffi::StructMember<bool>("limit_damping"),
    ffi::StructMember<bool>("contact_point"), ffi::StructMember<bool>("update"), ffi::StructMember<bool>("wall"),
    ffi::StructMember<double>("max_overlap"), ffi::StructMember<double>("flag_dt"),
    ffi::StructMember<double>("unresolved_fraction"));

// After either handler's own inputs: params, dt and the eight history buffers; the force, torque, the
// overlap guard's bits and the eight new histories; the options.
#define JAXROT_GRANULAR_LAW(DT)                                                                       \
      .Arg<ffi::Buffer<DT>>()       /* params */                                                      \
      .Arg<ffi::Buffer<ffi::S32>>() /* species pair per candidate */                                  \
      .Arg<ffi::Buffer<DT>>()       /* dt */                                                          \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()    \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()    \
      .Ret<ffi::Buffer<DT>>()       /* force */                                                       \
      .Ret<ffi::Buffer<DT>>()       /* torque */                                                      \
      .Ret<ffi::Buffer<ffi::S32>>() /* overlap flags */                                               \
      .Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>()    \
      .Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>()    \
      .Attrs<Options>()

#define JAXROT_GRANULAR_BINDING(DT) \
  ffi::Ffi::Bind() JAXROT_LIST_INPUTS(DT) .Arg<ffi::Buffer<DT>>() /* mass */ JAXROT_GRANULAR_LAW(DT)

#define JAXROT_BLOCK_BINDING(DT)                                                                      \
  ffi::Ffi::Bind().Ctx<ffi::ThreadPool>()                                                             \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()    \
      /* normal, v_ij, spin, omega_ij */                                                              \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()    \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()                                                  \
      /* overlap, arm, radius_i, radius_eff, mass_eff, size */ JAXROT_GRANULAR_LAW(DT)

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotGranularForcesF32, GranularForces<ffi::F32>, JAXROT_GRANULAR_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotGranularForcesF64, GranularForces<ffi::F64>, JAXROT_GRANULAR_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotGranularBlockF32, GranularBlock<ffi::F32>, JAXROT_BLOCK_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxrotGranularBlockF64, GranularBlock<ffi::F64>, JAXROT_BLOCK_BINDING(ffi::F64));
