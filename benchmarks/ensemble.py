"""Ensembles: member-steps per second of a batched run, a naive vmap, a Python loop, and LAMMPS.

What it measures
    64 members of one periodic scene: an fcc packing of 7^3 cells (1,372 sites,
    nearest-neighbour spacing 0.99, so touching spheres of diameter 1 overlap
    by 0.01) with 372 random vacancies, leaving 1,000 spheres; unit masses;
    v ~ N(0, 0.05^2), omega ~ N(0, 0.1^2). Member m has its own vacancies and
    velocities (seed m) and its own mu (0.1 .. 1.0) and gamma_t (2 .. 8);
    k_n = 1e5, gamma_n = 5, dt = t_c/50, skin 0.1; float64.

    Variants, each advancing all 64 members by n steps from the same states:
      batched  `jaxrot.ensemble.run` (vmapped forces, each member rebuilds its list when it needs to)
      naive    `jax.jit(jax.vmap(lambda s, p: jaxrot.rollout(scene, s, p, n)))`
      loop     a Python loop of `jaxrot.run(scene, member_state, member_params, n)`
      lammps   the peer `benchmarks/peer/lammps_peer.py` (pair_style gran/hooke,
               2 OpenMP threads, members one after another), for a few members
               only, extrapolated to 64 (its setup is outside its timer).
    Every JAX variant is compiled first (a full call, timed as "first call").
    Then ROUNDS rounds time every variant once, in an order rotated each
    round; reported: medians of member-steps per second and the median over
    rounds of the ratio to the loop in the same round.

    Before timing: every batched member equals its loop run (max |dx|).

Also writes the README's mu sweep: one sphere hits a floor at 45 degrees; 41
members with mu in [0, 0.5] in one `ensemble.run`; its rebound spin against mu,
with the closed form of rigid-body impact theory.

Run:  python benchmarks/ensemble.py                 (about 20 min on 2 shared cores)
      python benchmarks/ensemble.py --quick         (8 members, 250 spheres: a smoke test)
Writes benchmarks/results/ensemble.{md,json} and ensemble_mu_sweep.png (--quick: under $TMPDIR).
"""

import argparse
import datetime
import json
import os
import pathlib
import platform
import statistics
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxrot  # noqa: E402
from jaxrot import ensemble  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "peer"))
from fcc import fcc_lattice  # noqa: E402
from lammps_peer import run_lammps  # noqa: E402


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 members of 250 spheres, 2 rounds")
    ap.add_argument("--members", type=int, default=64)
    ap.add_argument("--steps", type=int, default=1000, help="steps per timing of batched and loop")
    ap.add_argument("--naive-steps", type=int, default=20, help="steps per timing of the naive vmap")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--extra-capacity", type=int, default=8, help="neighbour slots of head-room per sphere")
    ap.add_argument("--lammps-members", type=int, default=4)
    ap.add_argument("--lammps-steps", type=int, default=1000)
    ap.add_argument("--lammps-threads", type=int, default=2)
    args = ap.parse_args(argv)
    if args.quick:
        args.members, args.steps, args.naive_steps, args.rounds, args.lammps_members = 8, 20, 10, 2, 2
    return args


def machine_info():
    from machine import cpu_model

    model = cpu_model()
    return {
        "cpu": model, "cpu_count": os.cpu_count(), "affinity": len(os.sched_getaffinity(0)),
        "jax": jax.__version__, "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
        "python": platform.python_version(), "load_average_at_start": os.getloadavg(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


# ---- the scene ---------------------------------------------------------------


def make_members(n_members, n_cells, n_spheres, pair_kernel="jax"):
    x_sites, box = fcc_lattice(n_cells, 0.99)
    mu = np.linspace(0.1, 1.0, n_members)
    gamma_t = np.linspace(2.0, 8.0, n_members)
    params = jaxrot.ContactParams(k_n=1e5, gamma_n=5.0, gamma_t=jnp.asarray(gamma_t), mu=jnp.asarray(mu))
    t_c = float(jaxrot.contact_duration(params, 1.0, 1.0))
    scene = jaxrot.Scene(np.full(n_spheres, 0.5), np.ones(n_spheres), box=box, dt=t_c / 50, skin=0.1,
                         pair_kernel=pair_kernel)
    members = []
    for m in range(n_members):
        rng = np.random.default_rng(m)
        x = x_sites[np.sort(rng.choice(len(x_sites), n_spheres, replace=False))]
        members.append(dict(x=x, v=rng.normal(0, 0.05, (n_spheres, 3)), omega=rng.normal(0, 0.1, (n_spheres, 3))))
    return scene, params, members, box


def lammps_member(member, params_m, scene, box, n_steps, threads):
    return run_lammps(
        member["x"], member["v"], member["omega"], scene.radius, scene.mass, box,
        float(params_m.k_n), float(params_m.gamma_n), float(params_m.gamma_t), float(params_m.mu),
        scene.dt, scene.skin, n_steps, threads=threads,
    )


def benchmark(args):
    n_cells, n_spheres = (7, 1000) if not args.quick else (4, 250)
    scene, params, members, box = make_members(args.members, n_cells, n_spheres)
    scene_cpu = make_members(args.members, n_cells, n_spheres, pair_kernel="cpu")[0]  # same members and lists
    B, n, n_naive = args.members, args.steps, args.naive_steps
    inits = [scene.init(m["x"], m["v"], m["omega"], params=ensemble.member(params, i)) for i, m in enumerate(members)]
    # Head-room so that no variant overflows its neighbour list within the timed steps (an
    # overflow recomputes a chunk, which would time the recovery rather than the stepping);
    # the loop steps the very same member states, with the same capacity.
    states = ensemble.stack_states(scene, inits, extra_capacity=args.extra_capacity)
    singles = [ensemble.member(states, i) for i in range(B)]
    full_params = jax.tree_util.tree_map(lambda p: jnp.broadcast_to(p, (B,)), params)
    naive = jax.jit(jax.vmap(lambda s, p: jaxrot.rollout(scene, s, p, n_naive)))

    def run_batched(scene=scene):
        return ensemble.run(scene, states, params, n, chunk_steps=n).x.block_until_ready()

    def run_naive():
        return naive(states, full_params).x.block_until_ready()

    def run_loop(scene=scene):
        return [jaxrot.run(scene, s, ensemble.member(params, i), n, chunk_steps=n).x.block_until_ready()
                for i, s in enumerate(singles)]

    def run_peer():
        return [lammps_member(members[i], ensemble.member(params, i), scene, box, args.lammps_steps,
                              args.lammps_threads)["wall_s"] for i in range(args.lammps_members)]

    variants = {"batched": (run_batched, B * n), "naive": (run_naive, B * n_naive), "loop": (run_loop, B * n),
                "batched_cpu": (lambda: run_batched(scene_cpu), B * n), "loop_cpu": (lambda: run_loop(scene_cpu), B * n)}
    first_call = {}
    for name, (fn, _) in variants.items():
        t0 = time.perf_counter()
        out = fn()
        first_call[name] = time.perf_counter() - t0
        print(f"first call {name}: {first_call[name]:.1f} s", flush=True)
        if name.startswith("batched"):
            x_batched = np.asarray(out)
        if name.startswith("loop"):
            dx = max(float(np.max(np.abs(np.asarray(xl) - x_batched[i]))) for i, xl in enumerate(out))
            print(f"max |x_batched - x_loop| ({name}) = {dx:.2e}", flush=True)
            assert dx < 1e-9, dx
            if name == "loop":
                dx_jax = dx
                x_loop_jax = [np.asarray(xl) for xl in out]
            else:  # the compiled kernel against the pure-JAX forces, after the same steps
                dx_kernel = max(float(np.max(np.abs(np.asarray(xl) - x_loop_jax[i]))) for i, xl in enumerate(out))
                print(f"max |x_cpu_kernel - x_jax| = {dx_kernel:.2e}", flush=True)

    rates = {name: [] for name in (*variants, "lammps")}
    ratios = {name: [] for name in (*variants, "lammps")}
    names = list(variants) + ["lammps"]
    for r in range(args.rounds):
        order = names[r % len(names):] + names[:r % len(names)]
        rate = {}
        for name in order:
            if name == "lammps":
                walls = run_peer()
                rate[name] = args.lammps_steps * len(walls) / sum(walls)  # member-steps/s, one after another
            else:
                fn, member_steps = variants[name]
                t0 = time.perf_counter()
                fn()
                rate[name] = member_steps / (time.perf_counter() - t0)
        for name in names:
            rates[name].append(rate[name])
            ratios[name].append(rate[name] / rate["loop_cpu" if name.endswith("_cpu") else "loop"])
        print(f"round {r}: " + ", ".join(f"{k} {v:.1f}" for k, v in rate.items()), flush=True)

    contacts = float(jnp.mean(jaxrot.contacts_per_sphere(scene, singles[0])))
    return dict(
        members=B, spheres=n_spheres, steps=n, naive_steps=n_naive, rounds=args.rounds, dt=scene.dt,
        lammps_members=args.lammps_members, lammps_steps=args.lammps_steps, lammps_threads=args.lammps_threads,
        capacity=int(states.neighbors.idx.shape[-1]), extra_capacity=args.extra_capacity, contacts_per_sphere=contacts, max_dx_batched_loop=dx_jax,
        max_dx_kernel_jax=dx_kernel,
        first_call_s=first_call, member_steps_per_s=rates, ratio_to_loop=ratios,
        median_member_steps_per_s={k: statistics.median(v) for k, v in rates.items()},
        median_ratio_to_loop={k: statistics.median(v) for k, v in ratios.items()},
    )


# ---- the mu sweep of the README ---------------------------------------------


def mu_sweep(out_png):
    """Rebound spin of a sphere hitting a floor at 45 degrees, one ensemble member per mu."""
    radius, mass, e, t_c = 0.5, 1.0, 0.8, 0.01
    mu = np.linspace(0.0, 0.5, 41)
    # gamma_t large enough that a sticking contact stops slipping early in the contact
    params = jaxrot.params_from_restitution(e, t_c, mass, gamma_t=900.0, mu=jnp.asarray(mu))  # below the chatter limit at this dt
    floor = jaxrot.Plane(point=(0, 0, 0), normal=(0, 0, 1))
    scene = jaxrot.Scene([radius], [mass], walls=[floor], dt=t_c / 50, clamp_normal=True)
    v_t, v_n = 1.0, 1.0
    state = scene.init(np.array([[0.0, 0, radius + 0.01]]), np.array([[v_t, 0, -v_n]]))
    final = ensemble.run(scene, state, params, 300)
    spin = np.asarray(final.omega[:, 0, 1]) * radius / v_t       # R omega_y / v_t after the rebound
    rebound = np.asarray(final.v[:, 0, 2])                       # v_z' > 0
    # Rigid-body impact: sliding throughout gives R omega = 5/2 mu J_n / m with J_n = m (v_z' + v_n);
    # once the contact point sticks, R omega = 5/7 v_t (rolling).
    closed = np.minimum(2.5 * mu * (rebound + v_n) / v_t, 5.0 / 7.0)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=120)
    ax.plot(mu, closed, "-", color="0.6", lw=3, label=r"rigid-body impact: min($\frac{5}{2}\mu\,J_n/m$, $\frac{5}{7}v_t$)")
    ax.plot(mu, spin, "o", ms=3.5, color="C0", label="jaxrot.ensemble.run, 41 members")
    ax.set_xlabel(r"friction coefficient $\mu$")
    ax.set_ylabel(r"rebound spin $R\,\omega_y / v_t$")
    ax.set_title("Oblique impact on a floor at 45°, e = 0.8")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out_png)
    sliding = mu < 0.12
    return dict(
        mu=mu.tolist(), spin=spin.tolist(), closed_form=closed.tolist(),
        max_dev_sliding=float(np.max(np.abs(spin - closed)[sliding])),
        spin_at_mu_max=float(spin[-1]), restitution=float(np.mean(rebound) / v_n),
    )


# ---- report ----------------------------------------------------------------


def write(results, out_dir, command):
    b = results["benchmark"]
    med, ratio = b["median_member_steps_per_s"], b["median_ratio_to_loop"]
    m = results["machine"]
    rows = "\n".join(
        f"| {name} | {med[name]:.1f} | {med[name] * b['spheres']:.3g} | {ratio[name]:.2f} "
        f"[{min(b['ratio_to_loop'][name]):.2f}–{max(b['ratio_to_loop'][name]):.2f}] | "
        f"{b['first_call_s'].get(name, float('nan')):.1f} |"
        for name in ("batched", "naive", "loop", "batched_cpu", "loop_cpu", "lammps")
    )
    s = results["sweep"]
    text = f"""# Ensembles: member-steps per second

Produced by: `{command}`

Machine: {m['cpu']}, os.cpu_count() = {m['cpu_count']} (affinity {m['affinity']}), shared with other jobs
(load average at start {m['load_average_at_start'][0]:.1f}); jax {m['jax']} ({m['backend']}), Python {m['python']}; {m['date']}.

Scene: {b['members']} members, each {b['spheres']} spheres in a periodic box (fcc sites, spacing 0.99,
random vacancies and velocities per member, v ~ N(0, 0.05), omega ~ N(0, 0.1)), mu 0.1..1.0 and
gamma_t 2..8 across members, k_n = 1e5, gamma_n = 5, dt = t_c/50 = {b['dt']:.3g}, skin 0.1, float64;
{b['contacts_per_sphere']:.2f} contacts per sphere, neighbour-list capacity {b['capacity']}.

Steps per timing: batched and loop {b['steps']} steps of every member{' (the issue asks for 1,000)' if b['steps'] != 1000 else ''},
naive vmap {b['naive_steps']} (it is slow); {b['rounds']} interleaved rounds. All members start with
{b.get('extra_capacity', 0)} slots of head-room in their neighbour lists (`stack_states(..., extra_capacity)`),
so no variant overflows and recomputes during the timed steps; the loop steps the same member states.
LAMMPS (gran/hooke, {b['lammps_threads']} OpenMP threads, one member after another):
{b['lammps_members']} members of {b['lammps_steps']} steps each per round, extrapolated to all members
(its rate is per member-step and independent of the member count). Ratio = median over rounds of
(variant rate / loop rate in the same round; the `_cpu` variants over `loop_cpu`), [min–max]. Batched and
loop agree: max |x_batched − x_loop| = {b['max_dx_batched_loop']:.1e} after the first call (the `_cpu` pair is
asserted to agree to 1e-9 as well); the compiled kernel against the pure-JAX forces after the same steps:
max |x_cpu − x_jax| = {b.get('max_dx_kernel_jax', float('nan')):.1e}.

| variant | median member-steps/s | particle-steps/s | ratio to loop [min–max] | first call s |
|---|---:|---:|---:|---:|
{rows}

- batched: `jaxrot.ensemble.run` with its CPU default `group_size=1`: one compiled program steps the members
  one after another (`lax.map`), each rebuilding its neighbour list exactly when it needs to; pure-JAX pair forces.
- naive: `jax.jit(jax.vmap(lambda s, p: jaxrot.rollout(scene, s, p, n)))`; the batched predicate
  makes jax-md's conditional rebuild run on every step.
- loop: `jaxrot.run` on each member in turn.
- batched_cpu, loop_cpu: the same with `Scene(pair_kernel="cpu")`, the compiled pair forces
  (`jaxrot.compiled`); ratios against loop_cpu.
- lammps: `benchmarks/peer/lammps_peer.py`, setup outside its timer.

Estimated time for the issue's 64 members x 1,000 steps: batched {b['members'] * 1000 / med['batched']:.0f} s,
batched_cpu {b['members'] * 1000 / med['batched_cpu']:.0f} s,
loop {b['members'] * 1000 / med['loop']:.0f} s, naive {b['members'] * 1000 / med['naive']:.0f} s,
LAMMPS {b['members'] * 1000 / med['lammps']:.0f} s.

## mu sweep (README figure)

One sphere (R = 0.5, m = 1) hits a floor at 45° (v_t = v_n = 1), e = 0.8, t_c = 0.01, gamma_t = 900,
clamped normal force; 41 members with mu in [0, 0.5] in one `ensemble.run` of 300 steps.
Sliding regime (mu < 0.12): max |R omega / v_t − 5/2 mu (1 + e') v_n / v_t| = {s['max_dev_sliding']:.1e};
at mu = 0.5: R omega / v_t = {s['spin_at_mu_max']:.4f} (rolling 5/7 = {5 / 7:.4f}). Plot: `ensemble_mu_sweep.png`.
"""
    (out_dir / "ensemble.md").write_text(text)
    (out_dir / "ensemble.json").write_text(json.dumps(results, indent=1))
    print(text)


def main(argv=None):
    args = parse_args(argv)
    out_dir = HERE / "results" if not args.quick else pathlib.Path(tempfile.gettempdir()) / "ensemble_quick"
    out_dir.mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/ensemble.py" + (" " + " ".join(argv if argv else sys.argv[1:])).rstrip()
    results = {"machine": machine_info(), "command": command}
    results["sweep"] = mu_sweep(out_dir / "ensemble_mu_sweep.png")
    print("sweep:", {k: v for k, v in results["sweep"].items() if not isinstance(v, list)}, flush=True)
    results["benchmark"] = benchmark(args)
    write(results, out_dir, command.strip())


if __name__ == "__main__":
    main()
