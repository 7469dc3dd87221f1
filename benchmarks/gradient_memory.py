"""Peak memory and time of the gradient of a rollout versus the forward rollout, per checkpoint option.

What it measures
    A granular gas of N spheres (simple cubic start, packing fraction 0.3,
    periodic box, unit masses and diameters, Gaussian velocities from a fixed
    seed; k_n = 1e4, restitution 0.8, gamma_t = 20, mu = 0.3; dt = t_c/50) is
    advanced n steps by `jaxrot.rollout`. The loss is the final kinetic energy
    sum m v^2 / 2. Four configurations are measured:

        forward      jit(rollout -> loss)
        grad_none    jit(grad(loss)) w.r.t. all four ContactParams, checkpoint=None
        grad_step    the same, checkpoint="step"
        grad_block   the same, checkpoint=c with c the divisor of n closest to sqrt(n)

    Each configuration runs in a fresh subprocess (so its peak resident memory,
    `resource.getrusage(RUSAGE_SELF).ru_maxrss`, is its own): it builds the
    scene, records its RSS before compiling ("base"), compiles and runs once,
    then times REPS calls. Rounds interleave the configurations in a rotated
    order; reported are medians over rounds, and the ratio of each
    configuration's time to the forward time of the same round.

    --horizons: how the gradient of a trajectory loss grows with the horizon in
    a many-sphere scene (27 spheres, same gas), and what windowed fitting
    (`jaxrot.calibrate.windowed_residuals`, 100-step windows started from the
    observed states) does to it: |d loss / d gamma_n| against the horizon.

Run:   /tmp/venv/bin/python benchmarks/gradient_memory.py                    (N=1000, n=500 and 2000)
       /tmp/venv/bin/python benchmarks/gradient_memory.py --quick            (N=216, n=200: a smoke test)
Writes benchmarks/results/gradient_memory.{md,json} (--quick: under $TMPDIR).
"""

import argparse
import datetime
import json
import math
import os
import pathlib
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
CONFIGS = ("forward", "grad_none", "grad_step", "grad_block")


def block_length(n):
    divisors = [c for c in range(1, n + 1) if n % c == 0]
    return min(divisors, key=lambda c: abs(c - math.sqrt(n)))


def gas(n_side, packing=0.3, seed=0):
    import jax.numpy as jnp  # noqa: F401
    import numpy as np

    import jaxrot

    n = n_side**3
    spacing = (math.pi / 6 / packing) ** (1 / 3)
    grid = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = (grid + 0.5) * spacing
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 3))
    v -= v.mean(axis=0)
    t_c = math.pi * math.sqrt(0.5 / 1e4)
    params = jaxrot.params_from_restitution(0.8, t_c, 1.0, 1.0, gamma_t=20.0, mu=0.3)
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=n_side * spacing, dt=t_c / 50, capacity_multiplier=1.5)
    return scene, scene.init(x, v, params=params), params


def child(config, n_side, n_steps, reps):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxrot

    scene, state, params = gas(n_side)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def loss(p, checkpoint):
        final = jaxrot.rollout(scene, state, p, n_steps, checkpoint=checkpoint)
        return 0.5 * jnp.sum(final.v**2), final.error

    if config == "forward":
        f = jax.jit(lambda p: loss(p, None))
    else:
        checkpoint = {"grad_none": None, "grad_step": "step", "grad_block": block_length(n_steps)}[config]
        f = jax.jit(jax.grad(lambda p: loss(p, checkpoint), has_aux=True))
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(params))
    compile_s = time.perf_counter() - t0
    error = int(out[1])
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(params))
        times.append(time.perf_counter() - t0)
    leaves = [float(a) for a in jax.tree_util.tree_leaves(out[0])]
    print(json.dumps({
        "config": config, "n": scene.n, "n_steps": n_steps, "compile_and_first_s": compile_s,
        "seconds": statistics.median(times), "base_rss_mb": base_rss,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "error": error, "value": leaves,
    }))


def run_child(config, n_side, n_steps, reps):
    out = subprocess.run(
        [sys.executable, __file__, "--child", config, str(n_side), str(n_steps), str(reps)],
        capture_output=True, text=True, check=False,
    )
    if out.returncode:
        return {"config": config, "n_steps": n_steps, "failed": out.stderr[-2000:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def horizons(out):
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import jaxrot
    from jaxrot import calibrate

    scene, state, params = gas(3, packing=0.3, seed=1)
    every, window = 10, 10  # frames of 10 steps, windows of 100 steps
    longest = 3200
    _, traj = jaxrot.run(scene, state, params, longest, record_every=every)
    first = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], jaxrot.Trajectory.of(state))
    frames = jaxrot.Trajectory.concatenate([first, traj])
    observed = jax.tree_util.tree_map(lambda a: a + 0.0, frames)
    # observations: the true run's positions; the gradient is taken at gamma_n 10% off
    off = jaxrot.ContactParams(params.k_n, 1.1 * params.gamma_n, params.gamma_t, params.mu)
    rows = []
    for horizon in (100, 200, 400, 800, 1600, 3200):
        n_frames = horizon // every
        sub = jax.tree_util.tree_map(lambda a: a[1:n_frames + 1], observed)
        res = calibrate.trajectory_residuals(scene, state, sub, horizon, every, fields="x")
        g_full = jax.grad(lambda p: calibrate.mean_squared(res)(p)[0])(off).gamma_n
        sub_w = jax.tree_util.tree_map(lambda a: a[:n_frames + 1], observed)
        res_w = calibrate.windowed_residuals(scene, sub_w, every, window, fields="x")
        g_win = jax.grad(lambda p: calibrate.mean_squared(res_w)(p)[0])(off).gamma_n
        rows.append({"horizon_steps": horizon, "grad_full": abs(float(g_full)), "grad_windowed": abs(float(g_win))})
        print(rows[-1], flush=True)
    out["horizons"] = {"scene": "27-sphere gas, packing 0.3, gradient at gamma_n 10% above the truth of "
                       "mean((x_sim - x_obs)^2) over frames every 10 steps; windows of 100 steps",
                       "rows": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--side", type=int, default=10, help="spheres per box edge (N = side^3)")
    ap.add_argument("--steps", type=int, nargs="+", default=[500, 2000])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--no-horizons", action="store_true")
    args = ap.parse_args(argv)
    if args.child:
        config, side, n_steps, reps = args.child
        return child(config, int(side), int(n_steps), int(reps))
    if args.quick:
        args.side, args.steps, args.rounds, args.reps = 6, [200], 1, 1
    results = {"command": "python benchmarks/gradient_memory.py " + " ".join(argv or sys.argv[1:]),
               "date": datetime.datetime.now().isoformat(timespec="seconds"),
               "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared)",
               "dtype": "float64", "n": args.side**3, "runs": []}
    for n_steps in args.steps:
        for r in range(args.rounds):
            order = CONFIGS[r % 4:] + CONFIGS[:r % 4]
            for config in order:
                row = run_child(config, args.side, n_steps, args.reps)
                row["round"] = r
                results["runs"].append(row)
                print(json.dumps({k: v for k, v in row.items() if k != "value"}), flush=True)
    if not args.no_horizons:
        horizons(results)
    summarise(results)
    folder = HERE / "results" if not args.quick else pathlib.Path(tempfile.gettempdir()) / "gradient_memory_quick"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "gradient_memory.json").write_text(json.dumps(results, indent=1))
    (folder / "gradient_memory.md").write_text(markdown(results))
    print((folder / "gradient_memory.md").read_text())


def summarise(results):
    table = []
    for n_steps in sorted({r["n_steps"] for r in results["runs"]}):
        runs = [r for r in results["runs"] if r["n_steps"] == n_steps and "seconds" in r]
        fwd = {r["round"]: r["seconds"] for r in runs if r["config"] == "forward"}
        for config in CONFIGS:
            rs = [r for r in runs if r["config"] == config]
            if not rs:
                table.append({"n_steps": n_steps, "config": config, "failed": True})
                continue
            ratios = [r["seconds"] / fwd[r["round"]] for r in rs if r["round"] in fwd]
            table.append({
                "n_steps": n_steps, "config": config,
                "seconds": statistics.median(r["seconds"] for r in rs),
                "ratio_to_forward": statistics.median(ratios) if ratios else None,
                "peak_rss_mb": statistics.median(r["peak_rss_mb"] for r in rs),
                "above_base_mb": statistics.median(r["peak_rss_mb"] - r["base_rss_mb"] for r in rs),
                "error_flags": max(r["error"] for r in rs),
            })
    results["summary"] = table


def markdown(results):
    lines = [
        "# Gradient of a rollout: time and peak memory by checkpoint option",
        "",
        f"`{results['command']}` on {results['date']}, {results['machine']}, {results['dtype']}, "
        f"N = {results['n']} spheres (granular gas, packing 0.3, periodic). Medians over interleaved rounds, "
        "each configuration in a fresh process; time ratio against the forward run of the same round.",
        "",
        "| steps | configuration | time [s] | / forward | peak RSS [MB] | above base [MB] |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for row in results["summary"]:
        if row.get("failed"):
            lines.append(f"| {row['n_steps']} | {row['config']} | failed | | | |")
            continue
        lines.append(
            f"| {row['n_steps']} | {row['config']} | {row['seconds']:.3f} | {row['ratio_to_forward']:.2f} | "
            f"{row['peak_rss_mb']:.0f} | {row['above_base_mb']:.0f} |"
        )
    if "horizons" in results:
        lines += ["", "## Gradient growth with the horizon, and windowed fitting", "",
                  results["horizons"]["scene"] + ".", "",
                  "| horizon [steps] | full-horizon abs(dL/dgamma_n) | windowed abs(dL/dgamma_n) |", "|---:|---:|---:|"]
        for row in results["horizons"]["rows"]:
            lines.append(f"| {row['horizon_steps']} | {row['grad_full']:.3e} | {row['grad_windowed']:.3e} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
