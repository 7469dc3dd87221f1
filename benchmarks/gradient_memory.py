"""Peak memory and time of the gradient of a rollout versus the forward rollout, per checkpoint option.

What it measures
    The issue's scene: a granular gas of N = 1,000 spheres (simple cubic start,
    packing fraction 0.3, periodic box, unit masses and diameters, Gaussian
    velocities from a fixed seed; k_n = 1e4, restitution 0.8, gamma_t = 20,
    mu = 0.3; dt = t_c/50) advanced n = 10,000 steps by `jaxrot.rollout`. The
    gas cools and clusters, so the neighbour list is given head-room for it
    (capacity 20 per sphere; `jaxrot.run` grows it to 17 over these 10,000
    steps); the error flags of every run are recorded and must be 0. The loss
    is the final kinetic energy sum m v^2 / 2; gradients are w.r.t. all four
    ContactParams. Configurations:

        forward       jit(rollout -> loss)
        grad_none     jit(grad(loss)), checkpoint=None (every step's intermediates)
        grad_step     checkpoint="step" (one state per step)
        grad_block    checkpoint=c, c = the divisor of n closest to sqrt(n)
        grad_nested   checkpoint=(c, 1): a state every c steps, each step recomputed

    checkpoint=None keeps ~6 MB per step here (XLA's scratch: 2.9 GB at 500
    steps), so at 10,000 steps it would need ~58 GB: it is measured at a short
    horizon only (--short, default 500 steps, with every other configuration).

    Each configuration runs in a fresh subprocess, so its peak resident memory
    (`ru_maxrss`) is its own: it builds the scene, records its RSS ("base"),
    compiles (recording XLA's own `memory_analysis().temp_size_in_bytes` of the
    compiled function, deterministic), runs once, then times REPS calls. The
    parent kills a child whose RSS passes --cap-mb (default 6000; the machine
    is shared). Rounds interleave the configurations in an order rotated per
    round; reported are medians over rounds of the time and of the ratio to the
    forward run of the same round and horizon, and the load average.

    --horizons: how the gradient of a trajectory loss grows with the horizon in
    a many-sphere scene (27 spheres, same gas), and what windowed fitting
    (`jaxrot.calibrate.windowed_residuals`, 100-step windows started from the
    observed states) does to it: |d loss / d gamma_n| against the horizon.

Run:   python benchmarks/gradient_memory.py                 (~30 min a round on 2 loaded, shared cores)
       python benchmarks/gradient_memory.py --quick         (N=216, 200 and 400 steps: a smoke test)
       python benchmarks/gradient_memory.py --horizons      (adds the horizon table)
       python benchmarks/gradient_memory.py --pair-kernels cpu --configs forward,grad_step,grad_nested \
           --rounds 3 --short 0 --reps 2 --name gradient_memory_cpu   (the issue's targets with the compiled kernel)
Writes benchmarks/results/<--name, default gradient_memory>.{md,json} (--quick: under $TMPDIR).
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
sys.path.insert(0, str(HERE))
CONFIGS = ("forward", "grad_none", "grad_step", "grad_block", "grad_nested")
CAPACITY = 20  # neighbour slots per sphere: room for the cooled, clustered gas


def block_length(n):
    divisors = [c for c in range(1, n + 1) if n % c == 0]
    return min(divisors, key=lambda c: abs(c - math.sqrt(n)))


def checkpoint_of(config, n_steps):
    return {"grad_none": None, "grad_step": "step", "grad_block": block_length(n_steps),
            "grad_nested": (block_length(n_steps), 1)}[config]


def gas(n_side, packing=0.3, seed=0, capacity=None, pair_kernel="jax"):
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
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=n_side * spacing, dt=t_c / 50, capacity_multiplier=1.5,
                          pair_kernel=pair_kernel)
    state = scene.init(x, v, params=params)
    if capacity is not None:
        extra = capacity - state.neighbors.idx.shape[1]
        if extra > 0:
            state = jaxrot.simulate.grow_neighbors(scene, state, extra)
    return scene, state, params


def child(config, n_side, n_steps, reps, dtype, pair_kernel="jax"):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxrot

    scene, state, params = gas(n_side, capacity=CAPACITY, pair_kernel=pair_kernel)
    if dtype == "float32":
        state = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a, state)
    params = params.astype(state.x.dtype)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def loss(p, checkpoint):
        final = jaxrot.rollout(scene, state, p, n_steps, checkpoint=checkpoint)
        return 0.5 * jnp.sum(final.v**2), final.error

    forward = jax.jit(lambda p: loss(p, None))
    if config == "forward":
        f = forward
    else:
        checkpoint = checkpoint_of(config, n_steps)
        f = jax.jit(jax.grad(lambda p: loss(p, checkpoint), has_aux=True))
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    compiled = f.lower(params).compile()
    compile_s = time.perf_counter() - t0
    temp_mb = compiled.memory_analysis().temp_size_in_bytes / 2**20
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(params))
    first_s = time.perf_counter() - t0
    error = int(out[1])
    # A gradient's process also times the forward run, alternating with it: the machine is shared
    # and its speed drifts over minutes, so the ratio of neighbouring calls is the robust one.
    paired = None if config == "forward" else forward.lower(params).compile()
    if paired is not None:
        jax.block_until_ready(paired(params))
    times, forward_times = [], []
    for _ in range(reps):
        if paired is not None:
            t0 = time.perf_counter()
            jax.block_until_ready(paired(params))
            forward_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(params))
        times.append(time.perf_counter() - t0)
    leaves = [float(a) for a in jax.tree_util.tree_leaves(out[0])]
    print(json.dumps({
        "config": config, "n": scene.n, "n_steps": n_steps, "dtype": dtype, "pair_kernel": pair_kernel,
        "checkpoint": repr(checkpoint_of(config, n_steps)) if config != "forward" else "",
        "capacity": int(state.neighbors.idx.shape[1]), "compile_s": compile_s, "first_call_s": first_s,
        "seconds": statistics.median(times), "times": times, "forward_times": forward_times,
        "paired_ratios": [t / f for t, f in zip(times, forward_times)], "base_rss_mb": base_rss,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "xla_temp_mb": temp_mb,
        "error": error, "value": leaves, "load_average": [load_start, os.getloadavg()[0]],
    }))


def _rss_mb(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def run_child(config, n_side, n_steps, reps, dtype, cap_mb, pair_kernel="jax"):
    """One configuration in a fresh process, killed if its resident memory passes cap_mb."""
    proc = subprocess.Popen(
        [sys.executable, __file__, "--child", config, str(n_side), str(n_steps), str(reps), dtype, pair_kernel],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    peak = 0.0
    killed = False
    while proc.poll() is None:
        rss = _rss_mb(proc.pid)
        peak = max(peak, rss)
        if rss > cap_mb:
            proc.kill()
            killed = True
            break
        time.sleep(0.1)
    stdout, stderr = proc.communicate()
    if killed:
        return {"config": config, "n_steps": n_steps, "dtype": dtype, "pair_kernel": pair_kernel,
                "failed": f"killed at RSS {peak:.0f} MB > cap {cap_mb} MB"}
    if proc.returncode:
        return {"config": config, "n_steps": n_steps, "dtype": dtype, "pair_kernel": pair_kernel,
                "failed": stderr[-2000:]}
    return json.loads(stdout.strip().splitlines()[-1])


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


def machine_info():
    from machine import cpu_model

    with open("/proc/meminfo") as f:
        mem_kb = int(f.readline().split()[1])
    return {"cpu": cpu_model(), "cpu_count": os.cpu_count(), "memory_gb": round(mem_kb / 2**20, 1),
            "python": platform.python_version(), "load_average_at_start": os.getloadavg()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", nargs=6, help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--side", type=int, default=10, help="spheres per box edge (N = side^3)")
    ap.add_argument("--steps", type=int, default=10000, help="the long horizon (all configurations but grad_none)")
    ap.add_argument("--short", type=int, default=500, help="the short horizon (every configuration)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=1, help="timed calls per process, after the first")
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--cap-mb", type=int, default=6000, help="kill a configuration whose RSS passes this")
    ap.add_argument("--horizons", action="store_true")
    ap.add_argument("--pair-kernels", default="jax", help="comma-separated Scene(pair_kernel=...) choices: jax, cpu")
    ap.add_argument("--name", default="gradient_memory", help="file stem of the results under benchmarks/results")
    ap.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated subset of " + ", ".join(CONFIGS))
    args = ap.parse_args(argv)
    if args.child:
        config, side, n_steps, reps, dtype, pair_kernel = args.child
        return child(config, int(side), int(n_steps), int(reps), dtype, pair_kernel)
    if args.quick:
        args.side, args.steps, args.short, args.rounds = 6, 400, 200, 1
    import jax

    results = {"command": "python benchmarks/gradient_memory.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "machine": machine_info(), "jax": jax.__version__, "dtype": args.dtype, "n": args.side**3,
               "capacity": CAPACITY, "runs": []}
    chosen = [c for c in CONFIGS if c in args.configs.split(",")]
    kernels = args.pair_kernels.split(",")
    plan = [(args.short, c, k) for c in chosen for k in kernels] if args.short > 0 else []
    plan += [(args.steps, c, k) for c in chosen if c != "grad_none" for k in kernels]
    for r in range(args.rounds):
        for n_steps in [n for n in (args.short, args.steps) if n > 0]:
            configs = [(c, kernel) for s, c, kernel in plan if s == n_steps]
            k = r % len(configs)
            for config, kernel in configs[k:] + configs[:k]:
                row = run_child(config, args.side, n_steps, args.reps, args.dtype, args.cap_mb, kernel)
                row["round"] = r
                results["runs"].append(row)
                print(json.dumps({k: v for k, v in row.items() if k != "value"}), flush=True)
    results["machine"]["load_average_at_end"] = os.getloadavg()
    if args.horizons:
        horizons(results)
    summarise(results)
    folder = HERE / "results" if not args.quick else pathlib.Path(tempfile.gettempdir()) / "gradient_memory_quick"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{args.name}.json").write_text(json.dumps(results, indent=1))
    (folder / f"{args.name}.md").write_text(markdown(results))
    print((folder / f"{args.name}.md").read_text())


def summarise(results):
    table = []
    kernels = sorted({r.get("pair_kernel", "jax") for r in results["runs"]}, key=lambda k: k != "jax")
    for n_steps, kernel in [(n, k) for n in sorted({r["n_steps"] for r in results["runs"]}) for k in kernels]:
        runs = [r for r in results["runs"] if r["n_steps"] == n_steps and r.get("pair_kernel", "jax") == kernel]
        fwd = {r["round"]: r["seconds"] for r in runs if r["config"] == "forward" and "seconds" in r}
        for config in CONFIGS:
            rs = [r for r in runs if r["config"] == config]
            if not rs:
                continue
            ok = [r for r in rs if "seconds" in r]
            if not ok:
                table.append({"n_steps": n_steps, "pair_kernel": kernel, "config": config,
                              "failed": rs[0]["failed"][-300:]})
                continue
            if all(r.get("paired_ratios") for r in ok):  # each against the forward runs of its own process
                ratios = [statistics.median(r["paired_ratios"]) for r in ok]
            else:
                ratios = [r["seconds"] / fwd[r["round"]] for r in ok if r["round"] in fwd]
            table.append({
                "n_steps": n_steps, "pair_kernel": kernel, "config": config, "checkpoint": ok[0]["checkpoint"],
                "rounds": len(ok),
                "seconds": statistics.median(r["seconds"] for r in ok),
                "ratio_to_forward": statistics.median(ratios) if ratios else None,
                "ratios": ratios,
                "peak_rss_mb": statistics.median(r["peak_rss_mb"] for r in ok),
                "above_base_mb": statistics.median(r["peak_rss_mb"] - r["base_rss_mb"] for r in ok),
                "xla_temp_mb": statistics.median(r["xla_temp_mb"] for r in ok),
                "error_flags": max(r["error"] for r in ok),
                "load_average": [min(min(r["load_average"]) for r in ok), max(max(r["load_average"]) for r in ok)],
                "failed_rounds": len(rs) - len(ok),
            })
    results["summary"] = table


def markdown(results):
    m = results["machine"]
    lines = [
        "# Gradient of a rollout: time and peak memory by checkpoint option",
        "",
        f"`{results['command']}`, {results['date']}; {m['cpu']}, {m['cpu_count']} cores shared with other users "
        f"(load average {m['load_average_at_start'][0]:.1f} at the start, {m['load_average_at_end'][0]:.1f} at the end), "
        f"{m['memory_gb']} GB; jax {results['jax']} (CPU), {results['dtype']}.",
        "",
        f"N = {results['n']} spheres (granular gas, packing 0.3, periodic, neighbour capacity {results['capacity']}), "
        "loss = final kinetic energy, gradient w.r.t. all four ContactParams. Each configuration in a fresh process; "
        "medians over interleaved rounds; \"/ forward\" is the median over rounds of each gradient process's "
        "ratio to the forward run timed alternately with it in the same process (median over its --reps pairs; "
        "older results without such pairs: to the forward run of the same round). Peak RSS is the process's maximum resident memory (base: after building the "
        "scene, before compiling, ~ the cost of importing jax); XLA temp is the compiled function's scratch "
        "memory by XLA's own memory analysis. pair kernel: `Scene(pair_kernel=...)`; each gradient's ratio is to "
        "the forward run with the same kernel (the forward rows time the forward process alone).",
        "",
        "| steps | pair kernel | configuration | checkpoint | time [s] | / forward (per round) | peak RSS [MB] "
        "| above base [MB] | XLA temp [MB] | load avg | error flags |",
        "|---:|---|---|---|---:|---|---:|---:|---:|---|---:|",
    ]
    for row in results["summary"]:
        kernel = row.get("pair_kernel", "jax")
        if row.get("failed"):
            lines.append(f"| {row['n_steps']} | {kernel} | {row['config']} | | failed: "
                         f"{row['failed'].splitlines()[-1]} | | | | | | |")
            continue
        per_round = ", ".join(f"{x:.2f}" for x in row["ratios"])
        lines.append(
            f"| {row['n_steps']} | {kernel} | {row['config']} | `{row['checkpoint']}` | {row['seconds']:.2f} | "
            f"**{row['ratio_to_forward']:.2f}** ({per_round}) | {row['peak_rss_mb']:.0f} | {row['above_base_mb']:.0f} | "
            f"{row['xla_temp_mb']:.0f} | {row['load_average'][0]:.1f}-{row['load_average'][1]:.1f} | {row['error_flags']} |"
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
