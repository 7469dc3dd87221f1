"""What a pool of waiting spheres costs (`jaxrot.pool`): a step of M active spheres alone, in a pool with
none waiting, and in pools with M and 3 M more waiting, with and without an inserter trying every 10 steps.

    python benchmarks/pool_cost.py [--spheres 2000] [--rounds 5] [--quick] [--pair-kernel auto|jax|cpu]

The active spheres: M of radii 0.4-0.5 on a loose lattice (spacing 1.02 diameters) in a box with a floor and
gravity, random velocities of 0.5, the lecture's law: a bed forming, contacts opening and closing. The
waiting spheres all wait at one point above the box; the inserter's region lies inside the bed, so each try
(every 10 steps) searches and finds no free site. Timed: a jitted `rollout` of 100 steps, float64, after a
compiling call and 500 steps of settling; rounds interleave the configurations, the medians over rounds are
reported, and the ratio to the M spheres alone.

Writes benchmarks/results/pool_cost.{md,json}, or pool_cost_<kernel>.{md,json} for a named pair kernel
(--quick: 500 spheres, 2 rounds, under $TMPDIR).
"""

import argparse
import datetime
import json
import os
import pathlib
import statistics
import sys
import tempfile
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxrot  # noqa: E402
from jaxrot.pool import Inserter, Outlet, Region  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from machine import cpu_model  # noqa: E402

PARAMS = jaxrot.ContactParams(k_n=2e4, gamma_n=5.0, gamma_t=5.0, mu=0.5)
STEPS = 100


def bed(m, rng):
    side = int(np.ceil(np.sqrt(m / 8)))
    k = np.arange(m)
    ijk = np.stack([k % side, (k // side) % side, k // (side * side)], axis=1)
    x = (ijk + 0.5) * 1.02 + rng.uniform(-0.005, 0.005, (m, 3))
    return x, side * 1.02


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spheres", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--pair-kernel", default="auto", choices=("auto", "jax", "cpu"), help="Scene(pair_kernel=...)")
    args = ap.parse_args()
    m = 500 if args.quick else args.spheres
    rounds = 2 if args.quick else args.rounds
    rng = np.random.default_rng(0)
    x, side = bed(m, rng)
    radius = rng.uniform(0.4, 0.5, m)
    v = rng.normal(0, 0.5, (m, 3))
    walls = jaxrot.box_walls([0, 0, 0], [side, side, 100.0])[:-1]
    region = Region([0, 0, 0.5], [side, side, 3.0])  # inside the bed: every site is taken, every try finds none
    far = Outlet(Region([-np.inf] * 3, [np.inf, np.inf, -50.0]))
    configs = {}
    for name, waiting, inserter in (("alone", None, False), ("pool, none waiting", 0, False),
                                    ("pool, M waiting", m, False), ("pool, 3 M waiting", 3 * m, False),
                                    ("pool, 3 M waiting, inserter", 3 * m, True)):
        if waiting is None:
            scene = jaxrot.Scene(radius, radius**3, walls=walls, gravity=[0, 0, -9.81], dt=2e-4,
                                 pair_kernel=args.pair_kernel)
            state = scene.init(x, v=v, params=PARAMS)
        else:
            r = np.concatenate([radius, rng.uniform(0.4, 0.5, waiting)])
            # an inserter always due, whose sites the bed fills: a try every 10 steps that inserts nothing
            ins = [Inserter(region, rate=1e6, every=10, start=0.0)] if inserter else []
            scene = jaxrot.Scene(r, r**3, walls=walls, gravity=[0, 0, -9.81], dt=2e-4, inserters=ins, outlets=[far],
                                 pair_kernel=args.pair_kernel)
            xs = np.concatenate([x, np.tile([side / 2, side / 2, 80.0], (waiting, 1))])
            vs = np.concatenate([v, np.zeros((waiting, 3))])
            active = np.arange(m + waiting) < m
            state = scene.init(xs, v=vs, params=PARAMS, active=active)
        fn = jax.jit(lambda s, scene=scene: jaxrot.rollout(scene, s, PARAMS, STEPS))
        t0 = time.perf_counter()
        state = fn(state)
        jax.block_until_ready(state.x)
        compile_s = time.perf_counter() - t0
        for _ in range(5):
            state = fn(state)
        configs[name] = dict(fn=fn, state=state, compile_s=compile_s, n=scene.n, times=[])
    names = list(configs)
    for r in range(rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            c = configs[name]
            t0 = time.perf_counter()
            s = c["fn"](c["state"])
            jax.block_until_ready(s.x)
            c["times"].append((time.perf_counter() - t0) / STEPS)
            c["state"] = s
    rows = []
    for name in names:
        c = configs[name]
        s = c["state"]
        active = m if s.pool is None else int(np.sum(np.asarray(s.pool.active)))
        rows.append(dict(config=name, spheres=c["n"], active=active, step_ms=1e3 * statistics.median(c["times"]),
                         compile_s=c["compile_s"], error=int(s.error)))
    alone = rows[0]["step_ms"]
    for row in rows:
        row["ratio"] = row["step_ms"] / alone
    out_dir = pathlib.Path(os.environ.get("TMPDIR", tempfile.gettempdir())) if args.quick else HERE / "results"
    meta = dict(date=datetime.date.today().isoformat(), cpu=cpu_model(), cores=os.cpu_count(), active=m,
                rounds=rounds, steps=STEPS, jax=jax.__version__, pair_kernel=args.pair_kernel,
                pair_kernel_taken=scene.pair_kernel)
    name = "pool_cost" if args.pair_kernel == "auto" else f"pool_cost_{args.pair_kernel}"
    (out_dir / f"{name}.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    lines = [
        "# The cost of waiting spheres (a pool)",
        "",
        f"`python benchmarks/pool_cost.py{'' if args.pair_kernel == 'auto' else ' --pair-kernel ' + args.pair_kernel}` "
        f"on {meta['cpu']} ({meta['cores']} cores), {meta['date']}, jax "
        f"{meta['jax']}: M = {m} active spheres forming a bed in a box under gravity, float64, the lecture's "
        f"law (pair forces and rebuilds {'compiled' if scene.pair_kernel == 'cpu' else 'in pure JAX'}: "
        f"pair_kernel={args.pair_kernel!r}); medians of {rounds} interleaved rounds of a jitted {STEPS}-step rollout. The waiting spheres wait "
        "at one point above the box. The inserter's row has an inserter always due, trying every 10 steps in a "
        "region inside the bed (every site taken: each try pays the search and inserts nothing).",
        "",
        "| configuration | spheres (N) | active at the end | ms / step | vs alone | compile (s) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['config']} | {r['spheres']} | {r['active']} | {r['step_ms']:.2f} | {r['ratio']:.2f} | "
                     f"{r['compile_s']:.1f} |")
    (out_dir / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
