"""Command line: `jaxrot run` runs the default scene (spheres settling into a box).

    jaxrot run [--spheres N] [--steps S] [--float32]
"""

import argparse
import math
import sys
import time

import numpy as np


def settling_scene(n_spheres=2000, seed=0):
    """Polydisperse spheres on a loose lattice above the floor of an open box, under gravity.

    Returns (scene, x, params). Radii 0.4..0.5, density 1, a box of side about
    sqrt(n)/2 diameters, restitution 0.5 and a contact duration of 10 ms for the
    lightest pair; dt is a fiftieth of it, so 8000 steps cover the 1.6 s of the fall.
    """
    import jaxrot

    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.4, 0.5, n_spheres)
    mass = 4 / 3 * math.pi * radius**3
    per_side = max(2, int(math.ceil(math.sqrt(n_spheres / 8))))
    layers = int(math.ceil(n_spheres / per_side**2))
    spacing = 1.1
    i = np.arange(n_spheres)
    lattice = np.stack([i % per_side, (i // per_side) % per_side, i // per_side**2], axis=1)
    x = (lattice + 0.5) * spacing + rng.uniform(-0.04, 0.04, (n_spheres, 3))
    x[:, 2] += 0.1
    side = per_side * spacing
    walls = [w for w in jaxrot.box_walls((0, 0, 0), (side, side, layers * spacing * 2)) if w.normal[2] >= 0]
    lightest = np.sort(mass)[:2]
    params = jaxrot.params_from_restitution(0.5, 1e-2, lightest[0], lightest[1], gamma_t=0.5, mu=0.5)
    t_c = jaxrot.contact_duration(params, lightest[0], lightest[1])
    scene = jaxrot.Scene(radius, mass, walls=walls, gravity=(0, 0, -9.81), dt=float(t_c) / 50)
    return scene, x, params


def _run(args):
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    import jaxrot

    scene, x, params = settling_scene(args.spheres)
    dtype = np.float32 if args.float32 else np.float64
    state = scene.init(x.astype(dtype), params=params)
    before = jaxrot.energy(scene, state, params)

    t0 = time.perf_counter()
    warm = jaxrot.run(scene, state, params, args.chunk, chunk_steps=args.chunk)  # compiles
    warm.x.block_until_ready()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    final = jaxrot.run(scene, warm, params, args.steps, chunk_steps=args.chunk)
    final.x.block_until_ready()
    wall = time.perf_counter() - t0
    after = jaxrot.energy(scene, final, params)

    total_steps = args.steps + args.chunk
    print(f"{scene}")
    print(f"{scene.n} spheres, {total_steps} steps of dt = {scene.dt:.3g} (t = {total_steps * scene.dt:.3g})")
    print(f"first chunk (with compilation): {compile_s:.2f} s")
    print(f"particle-steps per second: {scene.n * args.steps / wall:,.0f} ({wall:.2f} s for {args.steps} steps)")
    print(f"contacts per sphere at the end: {float(jaxrot.contacts_per_sphere(scene, final)):.2f}")
    print("energy budget          start            end")
    for key in before:
        print(f"  {key:<13} {float(before[key]):>14.6g} {float(after[key]):>14.6g}")
    print(f"  {'dissipated':<13} {'':>14} {float(before['total'] - after['total']):>14.6g}")
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(prog="jaxrot", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the default scene: spheres settling into a box under gravity")
    run.add_argument("--spheres", type=int, default=2000, help="number of spheres (default 2000)")
    run.add_argument("--steps", type=int, default=8000, help="timed steps after the first chunk (default 8000)")
    run.add_argument("--chunk", type=int, default=500, help="steps per compiled chunk (default 500)")
    run.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    args = parser.parse_args(argv)
    if args.spheres < 1 or args.steps < 1 or args.chunk < 1:
        parser.error("--spheres, --steps and --chunk must be positive")
    if args.steps % args.chunk:
        parser.error(f"--steps ({args.steps}) must be a multiple of --chunk ({args.chunk})")
    return _run(args)


if __name__ == "__main__":
    sys.exit(main())
