"""A plain `jax.vmap` of a user's own scan of `step`, against the same members one by one.

What it measures (issue 13, item 2)
    B members (default 8) of one periodic granular gas of N spheres (default
    512: an 8^3 simple-cubic lattice at packing fraction 0.3, jittered,
    v ~ N(0, 1), omega ~ N(0, 1); unit masses and diameters; k_n = 1e5,
    gamma_n = gamma_t = 5, dt = t_c/50, skin 0.1), differing in mu
    (0.1 .. 0.5), all from the same state. The user's function:

        def f(mu):
            params = dataclasses.replace(base, mu=mu)
            return lax.scan(lambda s, _: (step(s, params), None), state, None, length=n)[0]

    Variants, each advancing all B members by n steps:
      vmap    `jax.jit(jax.vmap(f))(mus)`: jaxrot's step under a plain vmap
      loop    `jax.jit(f)` called once per member, in a Python loop
      naive   the same vmap with the neighbour-list update replaced by a plain
              `lax.cond` (what a vmapped cond becomes: a select that rebuilds
              every member on every step), for reference
    Every variant is compiled first; then ROUNDS rounds time each once, in an
    order rotated each round. Reported: medians of member-steps per second and
    the median over rounds of the ratio to the loop in the same round.
    Before timing: how far the vmapped members are from the loop's runs (bit for
    bit in float64; in float32 XLA may round the batched arithmetic differently,
    and the collisions amplify it).

Run:  python benchmarks/vmap_step.py [--members 8] [--spheres 512] [--steps 2000] [--rounds 5] [--quick]
Writes benchmarks/results/vmap_step.{md,json} (--quick: under $TMPDIR).
"""

import argparse
import dataclasses
import datetime
import json
import math
import os
import pathlib
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxrot
from jaxrot import neighbors

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from machine import cpu_model  # noqa: E402


def gas(n_side, seed=2024):
    d = 1.0
    edge = d * (math.pi / 6 / 0.3) ** (1 / 3)
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    x = (g + 0.5) * edge + rng.uniform(-0.45 * (edge - d), 0.45 * (edge - d), g.shape)
    return x, rng.normal(0, 1, x.shape), rng.normal(0, 1, x.shape), np.full(3, n_side * edge)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--spheres", type=int, default=512, help="a cube number")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="4 members, 216 spheres, 200 steps, 2 rounds")
    ap.add_argument("--out", default=None)
    ap.add_argument("--pair-kernel", default="auto", choices=("auto", "jax", "cpu"),
                    help="Scene(pair_kernel=...): the default auto (the compiled kernel on a CPU), or jax; "
                         "results of a named one go to vmap_step_<kernel>.{md,json}")
    a = ap.parse_args(argv)
    if a.quick:
        a.members, a.spheres, a.steps, a.rounds = 4, 216, 200, 2
    out = pathlib.Path(a.out) if a.out else (
        pathlib.Path(tempfile.gettempdir()) / "vmap_step_quick" if a.quick else HERE / "results")
    out.mkdir(parents=True, exist_ok=True)

    n_side = round(a.spheres ** (1 / 3))
    x, v, omega, box = gas(n_side)
    n = len(x)
    base = jaxrot.ContactParams(k_n=1e5, gamma_n=5.0, gamma_t=5.0, mu=0.3)
    dt = float(jaxrot.contact_duration(base, 1.0, 1.0)) / 50
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=box, dt=dt, skin=0.1, pair_kernel=a.pair_kernel)
    state = scene.init(x.astype(np.float32), v, omega, params=base)
    step = jaxrot.make_step(scene)
    mus = jnp.linspace(0.1, 0.5, a.members, dtype=jnp.float32)

    def f(mu, step=step):
        params = dataclasses.replace(base, mu=mu)
        return jax.lax.scan(lambda s, _: (step(s, params), None), state, None, length=a.steps)[0]

    def naive_step(s, p):  # the update as a plain cond: under vmap it rebuilds every member every step
        half = jaxrot.simulate.kick_drift(scene, s)
        nb = jax.lax.cond(neighbors.needs_rebuild(scene, s.neighbors, half.x),
                          lambda: neighbors.rebuild(s.neighbors, half.x, scene.box, scene.cutoff + scene.skin,
                                                    kernel=scene.pair_kernel),
                          lambda: s.neighbors)
        return jaxrot.simulate.finish_step(scene, s, half, nb, p)

    vmapped = jax.jit(jax.vmap(f))
    single = jax.jit(f)
    naive = jax.jit(jax.vmap(lambda mu: f(mu, naive_step)))
    variants = {
        "vmap": lambda: vmapped(mus).x.block_until_ready(),
        "loop": lambda: [single(m).x.block_until_ready() for m in mus],
        "naive": lambda: naive(mus).x.block_until_ready(),
    }
    first = {}
    for k, fn in variants.items():
        t0 = time.perf_counter()
        fn()
        first[k] = time.perf_counter() - t0
    batched = vmapped(mus)
    alone = [np.asarray(single(m).x) for m in mus]
    equal = all(np.array_equal(np.asarray(batched.x[i]), x) for i, x in enumerate(alone))
    # float32 under vmap may round differently (XLA vectorises the batched shapes its own way), and
    # thousands of collisions amplify a last-bit difference: report its size, and the spread of the
    # members themselves (how far chaos takes runs that differ in mu) for scale
    deviation = max(float(np.max(np.abs(np.asarray(batched.x[i]) - x))) for i, x in enumerate(alone))
    spread = float(np.max(np.abs(alone[0] - alone[-1])))
    times = {k: [] for k in variants}
    for r in range(a.rounds):
        order = list(variants)[r % 3:] + list(variants)[:r % 3]
        for k in order:
            t0 = time.perf_counter()
            variants[k]()
            times[k].append(time.perf_counter() - t0)
    work = a.members * a.steps
    rate = {k: statistics.median(work / t for t in ts) for k, ts in times.items()}
    ratio = {k: statistics.median(times["loop"][r] / times[k][r] for r in range(a.rounds)) for k in variants}
    span = {k: (min(times["loop"][r] / times[k][r] for r in range(a.rounds)),
                max(times["loop"][r] / times[k][r] for r in range(a.rounds))) for k in variants}
    record = dict(
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        cpu=cpu_model(), cores=len(os.sched_getaffinity(0)), jax=jax.__version__, backend=jax.default_backend(),
        members=a.members, spheres=n, steps=a.steps, rounds=a.rounds, dtype="float32",
        pair_kernel=a.pair_kernel, pair_kernel_taken=scene.pair_kernel,
        member_steps_per_s=rate, ratio_to_loop=ratio, ratio_range=span, first_call_s=first,
        vmap_equals_loop_bitwise=bool(equal), max_position_deviation=deviation, members_spread=spread, load=list(os.getloadavg()),
    )
    name = "vmap_step" if a.pair_kernel == "auto" else f"vmap_step_{a.pair_kernel}"
    (out / f"{name}.json").write_text(json.dumps(record, indent=1))
    lines = [
        "# A plain jax.vmap of a scan of step against the members one by one (issue 13, item 2)",
        "",
        f"Produced by: `python benchmarks/vmap_step.py --members {a.members} --spheres {a.spheres} --steps {a.steps} "
        f"--rounds {a.rounds}" + ("" if a.pair_kernel == "auto" else f" --pair-kernel {a.pair_kernel}")
        + f"`, {record['date']}, {record['cpu']}, {record['cores']} cores, jax {jax.__version__} "
        f"({record['backend']}), float32; {a.members} members (mu 0.1..0.5) of a periodic gas of {n} spheres, "
        f"{a.steps} steps each; medians of {a.rounds} interleaved rounds; load {record['load']}. "
        f"Scene(pair_kernel={a.pair_kernel!r}): the pair forces and list rebuilds by "
        + ("the compiled CPU kernel" if scene.pair_kernel == "cpu" else "pure JAX") + ".",
        "",
        "| variant | member-steps/s | / loop (median of rounds) | range | first call (s) |",
        "|---|---:|---:|---|---:|",
    ]
    for k in variants:
        lines.append(f"| {k} | {rate[k]:.0f} | {ratio[k]:.2f} | {span[k][0]:.2f}-{span[k][1]:.2f} | {first[k]:.1f} |")
    lines += ["", f"vmapped members equal the loop's runs bit for bit: {equal}; largest position difference "
              f"{deviation:.3g} (between the first and the last member: {spread:.3g}).", ""]
    (out / f"{name}.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
