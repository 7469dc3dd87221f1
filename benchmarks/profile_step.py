"""Where a step's time goes, by part (issue 5's profile of the hot path).

On the suite's scenes (benchmarks/suite.py make_scene; the suite's parameters
and Scene options), times 100-step `lax.scan`s of nested parts of the step,
interleaved over rounds (medians), so that each part's cost is a difference:

    integrate    kick, drift and closing kick with no contact forces (params None)
    + forces     the same with the contact forces on the initial neighbour list
    + list       plus `needs_rebuild` and the rebuild's `lax.cond` (jaxrot's step)
    + guard      plus error flags and `keep_if_flagged`: `jaxrot.rollout`'s scan

It also reports the pair slots evaluated per second (N x capacity per step:
the dense list holds each pair in both rows) and the real contacts, so the
work can be set against LAMMPS', whose half list evaluates each pair once.

Run:    python benchmarks/profile_step.py S1 32k [float32|float64] [rounds] [jax|cpu]
        taskset -c 0 python benchmarks/profile_step.py S1 32k   (one core)
Prints a markdown table row (results: benchmarks/results/profile_step.md).
"""

import os
import statistics
import sys
import time

import jax
import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
sys.path.insert(0, __file__.rsplit("/", 1)[0] + "/peer")
if len(sys.argv) > 3 and sys.argv[3] == "float64":
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import jaxrot  # noqa: E402
import suite  # noqa: E402
from jaxrot import simulate  # noqa: E402


def main(name, size, dtype="float32", rounds=5, n=100, pair_kernel="jax"):
    a = suite.make_scene(name, size)
    n_spheres = len(a["x"])
    params = jaxrot.ContactParams(k_n=1e5, gamma_n=5.0, gamma_t=5.0, mu=0.5)
    t_c = float(jaxrot.contact_duration(params, 1.0, 1.0))
    scene = jaxrot.Scene(np.full(n_spheres, 0.5), np.ones(n_spheres), box=a["box"], dt=t_c / 50, skin=0.1,
                         damping_velocity="half_step", orientation="lecture", pair_kernel=pair_kernel)
    state = scene.init(jnp.asarray(a["x"], dtype), a["v"], a["omega"], params=params)

    def scan(step):
        return jax.jit(lambda s, p: jax.lax.scan(lambda c, _: (step(c, p), None), s, None, length=n)[0])

    class NoContacts:  # finish_step casts its params; these cast to None: gravity only, no contact forces
        def astype(self, dtype):
            return None

    def fixed(s, p, forces=True):
        half = simulate.kick_drift(scene, s)
        return simulate.finish_step(scene, s, half, s.neighbors, p if forces else NoContacts())

    fns = {
        "integrate": scan(lambda s, p: fixed(s, p, forces=False)),
        "+ forces": scan(fixed),
        "+ list": scan(lambda s, p: simulate._step(scene, s, p)),  # jaxrot's step, unguarded
        "+ guard": jax.jit(lambda s, p: simulate._scan(scene, s, p, 1, n, record=False)[0]),
    }
    for f in fns.values():
        jax.block_until_ready(f(state, params))
    times = {k: [] for k in fns}
    for r in range(rounds):
        order = list(fns)[r % len(fns):] + list(fns)[:r % len(fns)]
        for k in order:
            t0 = time.perf_counter()
            jax.block_until_ready(fns[k](state, params))
            times[k].append((time.perf_counter() - t0) / n * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    slots = n_spheres * state.neighbors.idx.shape[1]
    contacts = float(jnp.mean(jaxrot.contacts_per_sphere(scene, state)))
    force_ms = med["+ forces"] - med["integrate"]
    cores = len(os.sched_getaffinity(0))
    print("| scene | N | dtype | pair kernel | cores | capacity | contacts/sphere | integrate | + forces | + list | + guard "
          "| forces alone | pair slots/s | load |")
    print("|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    print(f"| {name} | {n_spheres} | {dtype} | {pair_kernel} | {cores} | {state.neighbors.idx.shape[1]} | {contacts:.2f} | "
          + " | ".join(f"{med[k]:.2f}" for k in fns)
          + f" | {force_ms:.2f} | {slots / force_ms * 1e3:.3g} | "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())} |")


if __name__ == "__main__":
    args = sys.argv[1:] + [None] * 5
    main(args[0], args[1], args[2] or "float32", int(args[3] or 5), pair_kernel=args[4] or "jax")
