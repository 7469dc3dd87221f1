"""Where a step's time goes around the neighbour-list update (issue 5's profile).

Times, on the suite's scenes (benchmarks/suite.py make_scene; float32, the
suite's parameters and Scene options), 100-step `lax.scan`s of four versions of
the step, interleaved over 5 rounds (medians):

    fixed        kick, drift, forces with the initial list: no update at all
    cheap cond   the same plus `lax.cond(needs_rebuild, <cheap branch>, identity)`
    jaxrot step  `jaxrot`'s step: `lax.cond(needs_rebuild, rebuild_neighbors, identity)`
    rebuild      one `rebuild_neighbors` call alone (ms per call)

and counts how many of the 100 steps really rebuilt.

Run:    python benchmarks/profile_neighbor_update.py S1 32k
Prints a markdown table row per scene (results: benchmarks/results/profile_neighbor_update.md).
"""

import dataclasses
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
sys.path.insert(0, __file__.rsplit("/", 1)[0] + "/peer")
import jaxrot  # noqa: E402
import suite  # noqa: E402
from jaxrot import simulate  # noqa: E402


def main(name, size, n=100, rounds=5):
    a = suite.make_scene(name, size)
    n_spheres = len(a["x"])
    params = jaxrot.ContactParams(k_n=1e5, gamma_n=5.0, gamma_t=5.0, mu=0.5)
    t_c = float(jaxrot.contact_duration(params, 1.0, 1.0))
    scene = jaxrot.Scene(np.full(n_spheres, 0.5), np.ones(n_spheres), box=a["box"], dt=t_c / 50, skin=0.1,
                         damping_velocity="half_step", orientation="lecture")
    state = scene.init(jnp.asarray(a["x"], jnp.float32), a["v"], a["omega"], params=params)

    def scan(update):
        def step(s, p):
            half = simulate.kick_drift(scene, s)
            return simulate.finish_step(scene, s, half, update(s.neighbors, half.x), p)
        return jax.jit(lambda s, p: jax.lax.scan(lambda c, _: (step(c, p), None), s, None, length=n)[0])

    cheap = lambda nb, x: jax.lax.cond(  # noqa: E731
        simulate.needs_rebuild(scene, nb, x), lambda: dataclasses.replace(nb, idx=nb.idx[::-1]), lambda: nb)
    fns = {
        "fixed": scan(lambda nb, x: nb),
        "cheap cond": scan(cheap),
        "jaxrot step": scan(lambda nb, x: simulate.update_neighbors(scene, nb, x)),
    }
    rebuild = jax.jit(lambda nb, x: simulate.rebuild_neighbors(scene, nb, x))
    final = fns["jaxrot step"](state, params)
    rebuilt = int(jnp.any(final.neighbors.reference_position != state.neighbors.reference_position))
    for f in fns.values():
        jax.block_until_ready(f(state, params))
    jax.block_until_ready(rebuild(state.neighbors, state.x))
    times = {k: [] for k in (*fns, "rebuild")}
    for _ in range(rounds):
        for k, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(state, params))
            times[k].append((time.perf_counter() - t0) / n * 1e3)
        t0 = time.perf_counter()
        jax.block_until_ready(rebuild(state.neighbors, state.x))
        times["rebuild"].append((time.perf_counter() - t0) * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    print("| scene | N | capacity | ms/step fixed | cheap cond | jaxrot step | one rebuild ms | list rebuilt in 100 steps | load |")
    print("|---|---:|---:|---:|---:|---:|---:|---|---|")
    print(f"| {name} | {n_spheres} | {state.neighbors.idx.shape[1]} | {med['fixed']:.2f} | {med['cheap cond']:.2f} | "
          f"{med['jaxrot step']:.2f} | {med['rebuild']:.1f} | {'yes' if rebuilt else 'no'} | "
          f"{', '.join(f'{x:.2f}' for x in __import__('os').getloadavg())} |")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
