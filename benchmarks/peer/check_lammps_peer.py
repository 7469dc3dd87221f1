"""Self-check of the LAMMPS peer.  Run with the Python that has lammps installed:

    python benchmarks/peer/check_lammps_peer.py [--quick]

1. Two-sphere head-on restitution vs the analytic spring-dashpot value, with and
   without LAMMPS's ``limit_damping`` (clamping of attractive normal force).
2. Contact force and torque at one state vs a numpy transcription of jaxrot's
   convention (unequal radii, spin, both the viscous and the Coulomb-capped regime).
3. S1-like fcc scene: contacts, energies after 100 steps, and throughput for
   N = 256 and 32000 on 1 and 2 OpenMP threads (interleaved repetitions).
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fcc import fcc_lattice  # noqa: E402
from lammps_peer import run_lammps  # noqa: E402

K_N, M, R = 1e5, 1.0, 0.5
M_EFF = M * M / (M + M)
T_CONTACT = np.pi / np.sqrt(K_N / M_EFF)  # undamped half period


def restitution_formulas(k, gamma, m_eff):
    beta = gamma / (2 * m_eff)
    wd = np.sqrt(k / m_eff - beta**2)
    e_free = np.exp(-beta * np.pi / wd)
    # Clamped: contact ends when k*delta + gamma*delta' = 0, before delta = 0.
    t = (np.pi - np.arctan2(2 * beta * wd, wd**2 - beta**2)) / wd
    e_clamped = -np.exp(-beta * t) * (np.cos(wd * t) - beta / wd * np.sin(wd * t))
    return e_free, e_clamped


def check_restitution(gamma_n=50.0, v0=0.1, gap=0.01):
    e_free, e_clamped = restitution_formulas(K_N, gamma_n, M_EFF)
    print(f"[1] head-on, k_n={K_N:g} gamma_n={gamma_n:g} m_eff={M_EFF:g}: "
          f"analytic e_unclamped={e_free:.5f}  e_clamped={e_clamped:.5f}")
    x = np.array([[5.0 - R - gap / 2, 5.0, 5.0], [5.0 + R + gap / 2, 5.0, 5.0]])
    v = np.array([[v0, 0, 0], [-v0, 0, 0]])
    for steps_per_contact in (50, 2000):
        dt = T_CONTACT / steps_per_contact
        n = int((gap / (2 * v0) + 3 * T_CONTACT) / dt)
        for limit in (False, True):
            for threads in (1, 2):
                out = run_lammps(x, v, np.zeros((2, 3)), R, M, [10.0, 10.0, 10.0], K_N, gamma_n, 0.0,
                                 0.0, dt, 0.1, n, threads=threads, limit_damping=limit)
                e = -(out["v"][0, 0] - out["v"][1, 0]) / (2 * v0)
                print(f"    dt=t_c/{steps_per_contact:<5d} limit_damping={limit!s:5} threads={threads}: "
                      f"e={e:.5f}  (vs unclamped {e / e_free - 1:+.2e}, vs clamped {e / e_clamped - 1:+.2e})")


def reference_contact(x, v, w, r, m, k_n, g_n, g_t, mu):
    """Contact force/torque on sphere 0 from sphere 1, jaxrot's convention, written here from scratch."""
    d = x[0] - x[1]
    dist = np.linalg.norm(d)
    n = d / dist
    delta = r[0] + r[1] - dist
    vrel = v[0] - v[1]
    vn = np.dot(vrel, n)
    fn = k_n * delta - g_n * vn  # delta_dot = -vn
    # relative velocity of the contact points: v_i + w_i x (-R_i n) - (v_j + w_j x (R_j n))
    vs = vrel - np.cross(r[0] * w[0] + r[1] * w[1], n)
    vt = vs - np.dot(vs, n) * n
    s = np.linalg.norm(vt)
    ft = -vt / s * min(g_t * s, mu * abs(fn)) if s > 0 else np.zeros(3)
    f0 = fn * n + ft
    t0 = np.cross(-r[0] * n, ft)
    t1 = np.cross(r[1] * n, -ft)
    return np.array([f0, -f0]), np.array([t0, t1])


def check_force_convention():
    rng = np.random.default_rng(1)
    r = np.array([0.5, 0.35])
    x = np.array([[3.0, 3.0, 3.0], 3.0 + rng.normal(size=3)])
    x[1] = x[0] + (x[1] - x[0]) / np.linalg.norm(x[1] - x[0]) * (r.sum() - 0.01)
    v = rng.normal(0.0, 0.5, (2, 3))
    w = rng.normal(0.0, 2.0, (2, 3))
    print("[2] one contact, unequal radii, spin; LAMMPS force/torque at the input state vs numpy reference")
    for label, g_t, mu in (("viscous", 5.0, 10.0), ("capped ", 500.0, 0.3)):
        out = run_lammps(x, v, w, r, M, [6.0, 6.0, 6.0], K_N, 20.0, g_t, mu, 1e-5, 0.1, 0)
        f_ref, t_ref = reference_contact(x, v, w, r, M, K_N, 20.0, g_t, mu)
        ef = np.abs(out["force"] - f_ref).max() / np.abs(f_ref).max()
        et = np.abs(out["torque"] - t_ref).max() / np.abs(t_ref).max()
        print(f"    {label}: max rel. error force {ef:.1e}, torque {et:.1e}")


def contacts_brute_force(x, radius, box):
    d = x[:, None, :] - x[None, :, :]
    d -= box * np.round(d / box)
    dist = np.linalg.norm(d, axis=-1)
    np.fill_diagonal(dist, np.inf)
    return (dist < radius[:, None] + radius[None, :]).sum() / len(x)


def s1_scene(n_cells, seed=0):
    x, box = fcc_lattice(n_cells, 0.99)
    rng = np.random.default_rng(seed)
    v = rng.normal(0.0, 0.01, x.shape)
    w = rng.normal(0.0, 0.02, x.shape)
    return x, v, w, box


S1 = dict(k_n=K_N, gamma_n=5.0, gamma_t=5.0, mu=0.5, dt=T_CONTACT / 50, skin=0.1)


def check_s1_physics():
    x, v, w, box = s1_scene(4)
    n = len(x)
    out = run_lammps(x, v, w, R, M, box, n_steps=100, **S1)
    ke0 = 0.5 * M * np.sum(v**2)
    re0 = 0.5 * 0.4 * M * R**2 * np.sum(w**2)
    print(f"[3a] S1 fcc 4x4x4 (N={n}), nn distance 0.99, d=1, k_n={K_N:g}, gamma_n=gamma_t=5, mu=0.5, "
          f"dt=t_c/50={S1['dt']:.4e}")
    print(f"     contacts_per_sphere={out['contacts_per_sphere']:.3f} "
          f"(numpy brute force {contacts_brute_force(out['x'], np.full(n, R), box):.3f})")
    print(f"     KE: {ke0:.6e} -> {out['kinetic_energy']:.6e}   RE: {re0:.6e} -> {out['rotational_energy']:.6e}"
          f"   (after 100 steps)")


def check_s1_timing(reps=5, quick=False):
    print(f"[3b] throughput, particle-steps/s, median [min, max] of {reps} interleaved repetitions")
    for n_cells, n_steps in ((4, 5000), (20, 200)):
        if quick and n_cells > 4:
            continue
        x, v, w, box = s1_scene(n_cells)
        rates, cores = {1: [], 2: []}, {1: [], 2: []}
        load0 = os.getloadavg()[0]
        for _ in range(reps):
            for threads in (1, 2):
                out = run_lammps(x, v, w, R, M, box, n_steps=n_steps, warmup_steps=20,
                                 threads=threads, **S1)
                rates[threads].append(out["particle_steps_per_s"])
                cores[threads].append(out["cpu_s"] / out["wall_s"])
        for threads, rs in rates.items():
            print(f"     N={len(x):6d} steps={n_steps:5d} threads={threads}: {np.median(rs):.3e} "
                  f"[{min(rs):.3e}, {max(rs):.3e}]  cpu/wall={np.median(cores[threads]):.2f}  "
                  f"contacts/sphere={out['contacts_per_sphere']:.2f}")
        print(f"     (1-min load average {load0:.2f} before, {os.getloadavg()[0]:.2f} after; "
              f"2 shared cores, so other jobs show up directly in these numbers)")


def check_gravity_and_2d():
    g = np.array([0.0, -9.81, 0.0])
    out = run_lammps([[1.0, 1.0, 1.0]], [[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], R, 2.0, [5.0, 5.0, 5.0],
                     K_N, 0.0, 0.0, 0.5, 1e-3, 0.1, 100, gravity=g)
    print(f"[4] free fall 100 steps of 1e-3: v_y={out['v'][0, 1]:.6f} (exact {g[1] * 0.1:.6f})")
    x, box = fcc_lattice(4, 0.99)
    x2 = x[np.isclose(x[:, 2], x[0, 2])] * [1, 1, 0]  # one fcc (100) layer: square lattice
    out = run_lammps(x2, np.zeros_like(x2), np.zeros_like(x2), R, M, box, n_steps=10, dimension=2, **S1)
    print(f"    2d square layer (N={len(x2)}): contacts_per_sphere={out['contacts_per_sphere']:.2f} (expect 4)")


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    check_restitution()
    check_force_convention()
    check_gravity_and_2d()
    check_s1_physics()
    check_s1_timing(reps=2 if quick else 5, quick=quick)
