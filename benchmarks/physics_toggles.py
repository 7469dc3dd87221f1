"""Does a jaxrot Scene compute only the physics it needs?  Time per step under the physics switches.

What it measures
    The same dense periodic fcc packing (diameter 1, nearest-neighbour spacing
    0.99, so every sphere touches its 12 neighbours; unit masses; small random
    v and omega from a fixed seed; k_n=1e5, gamma_n=gamma_t=5, mu=0.5;
    dt = t_c/50; skin 0.1) is stepped under five static variants of `Scene`:

        full         friction=True,  orientation="lecture"
        exp          friction=True,  orientation="exponential"
        no_q         friction=True,  orientation=None
        no_fric      friction=False, orientation="lecture"
        no_fric_no_q friction=False, orientation=None       (the cheapest)

    for N = 4,000 and 32,000 in float32 (and N = 4,000 in float64, in a child
    process with jax_enable_x64 on, unless --no-float64).

How
    Every variant is compiled first (the first `jaxrot.run(scene, state0,
    params, n, chunk_steps=n)` call, timed separately as "compile"). Then
    ROUNDS rounds each time every variant once, from the same initial state,
    for n steps (blocking on state.x), in an order rotated every round so the
    noise of a shared machine hits all variants alike. Reported per variant:
    median time per step, min-max spread, particle-steps per second, and the
    median over rounds of (variant time / full time in the same round).

    Sanity checks (asserted before anything is written): every final state has
    error 0 and finite positions; friction=False leaves omega bitwise equal to
    the initial omega; orientation=None leaves q bitwise equal to the initial q.

Run:  python benchmarks/physics_toggles.py            (about 8 min on 2 cores)
      python benchmarks/physics_toggles.py --quick    (N=500, float32, < 1 min)
Writes benchmarks/results/physics_toggles.{md,json,png} (--quick: the same files under $TMPDIR/physics_toggles_quick/).
"""

import argparse
import datetime
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "peer"))

VARIANTS = {  # name: (friction, orientation)
    "full": (True, "lecture"),
    "exp": (True, "exponential"),
    "no_q": (True, None),
    "no_fric": (False, "lecture"),
    "no_fric_no_q": (False, None),
}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N=500 float32 only, 3 rounds: a smoke test")
    ap.add_argument("--rounds", type=int, default=None, help="timing rounds per size (default 9, quick 3)")
    ap.add_argument("--no-float64", action="store_true", help="skip the float64 N=4000 child run")
    ap.add_argument("--child-float64", action="store_true", help=argparse.SUPPRESS)  # internal
    return ap.parse_args(argv)


def code_version():
    """Which jaxrot was measured: git HEAD, uncommitted changes under jaxrot/, a hash of the imported sources."""
    import hashlib

    import jaxrot

    pkg = pathlib.Path(jaxrot.__file__).parent
    digest = hashlib.sha256(b"".join(f.read_bytes() for f in sorted(pkg.glob("*.py")))).hexdigest()[:12]
    git = lambda *a: subprocess.run(["git", "-C", str(pkg.parent), *a], capture_output=True, text=True).stdout.strip()
    dirty = git("status", "--porcelain", "--", "jaxrot").split("\n")
    return {"jaxrot_path": str(pkg), "git_head": git("rev-parse", "--short", "HEAD"),
            "jaxrot_uncommitted": [d for d in dirty if d], "jaxrot_sources_sha256": digest}


def machine_info():
    import jax
    import jaxlib

    from machine import cpu_model

    model = cpu_model()
    return {
        "cpu_model": model,
        "os_cpu_count": os.cpu_count(),
        "sched_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "backend": jax.default_backend(),
        "python": platform.python_version(),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
    }


def bench_size(n_cells, n_steps, rounds, dtype_name):
    """Build, compile, check and time every variant on one fcc scene; returns a dict of results."""
    import numpy as np

    import jaxrot
    from fcc import fcc_lattice

    dtype = np.dtype(dtype_name)
    x, box = fcc_lattice(n_cells, 0.99)
    n = x.shape[0]
    rng = np.random.default_rng(12345)
    v = rng.normal(0.0, 0.01, (n, 3))
    omega = rng.normal(0.0, 0.02, (n, 3))
    x, v, omega = (a.astype(dtype) for a in (x, v, omega))
    params = jaxrot.ContactParams(k_n=1e5, gamma_n=5.0, gamma_t=5.0, mu=0.5)
    dt = float(jaxrot.contact_duration(params, 1.0, 1.0)) / 50

    scenes, states, out = {}, {}, {}
    for name, (friction, orientation) in VARIANTS.items():
        scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=box, dt=dt,
                             friction=friction, orientation=orientation, skin=0.1)
        state0 = scene.init(x, v, omega, params=params)
        assert state0.x.dtype == dtype, (state0.x.dtype, dtype)
        t = time.perf_counter()
        final = jaxrot.run(scene, state0, params, n_steps, chunk_steps=n_steps)
        final.x.block_until_ready()
        scenes[name], states[name] = scene, state0
        out[name] = {"friction": friction, "orientation": orientation,
                     "compile_plus_first_run_s": time.perf_counter() - t, "times_s": []}

    # rounds, each timing every variant once, the order rotated each round
    names = list(VARIANTS)
    finals = {}
    for r in range(rounds):
        order = names[r % len(names):] + names[: r % len(names)]
        for name in order:
            t = time.perf_counter()
            final = jaxrot.run(scenes[name], states[name], params, n_steps, chunk_steps=n_steps)
            final.x.block_until_ready()
            out[name]["times_s"].append(time.perf_counter() - t)
            finals[name] = final

    # sanity checks on the final states
    q0, w0 = np.asarray(states["full"].q), np.asarray(states["full"].omega)
    for name, final in finals.items():
        friction, orientation = VARIANTS[name]
        assert int(final.error) == 0, (name, int(final.error))
        assert int(final.step) == n_steps, (name, int(final.step))
        assert np.all(np.isfinite(np.asarray(final.x))), name
        w_same = bool(np.array_equal(np.asarray(final.omega), w0))
        q_same = bool(np.array_equal(np.asarray(final.q), q0))
        assert w_same == (not friction), f"{name}: omega unchanged = {w_same}"
        assert q_same == (orientation is None), f"{name}: q unchanged = {q_same}"
        out[name].update(omega_unchanged=w_same, q_unchanged=q_same,
                         contacts_per_sphere_end=float(jaxrot.contacts_per_sphere(scenes[name], final)))
    # all variants share translational physics up to torques: positions stay close
    dx = float(np.max(np.abs(np.asarray(finals["full"].x) - np.asarray(finals["no_fric_no_q"].x))))

    full = out["full"]["times_s"]
    for name, res in out.items():
        ts = res["times_s"]
        med = statistics.median(ts) / n_steps
        res.update(
            median_s_per_step=med,
            min_s_per_step=min(ts) / n_steps,
            max_s_per_step=max(ts) / n_steps,
            particle_steps_per_s=n / med,
            ratio_to_full_median=statistics.median(t / f for t, f in zip(ts, full)),
            ratio_to_full_min=min(t / f for t, f in zip(ts, full)),
            ratio_to_full_max=max(t / f for t, f in zip(ts, full)),
            ratio_of_minima=min(ts) / min(full),  # robust to additive noise from other processes
        )
    return {
        "n": n, "n_cells": n_cells, "dtype": dtype_name, "n_steps_per_timing": n_steps, "rounds": rounds,
        "dt": dt, "box": float(box[0]), "neighbor_capacity": int(states["full"].neighbors.idx.shape[1]),
        "contacts_per_sphere_start": float(jaxrot.contacts_per_sphere(scenes["full"], states["full"])),
        "max_abs_dx_full_vs_cheapest": dx, "code": code_version(), "variants": out,
    }


def write_markdown(path, command, info, sizes):
    lines = [
        "# Physics switches: time per step",
        "",
        f"Produced by: `{command}`",
        "",
        f"Machine: {info['cpu_model']}, os.cpu_count() = {info['os_cpu_count']} "
        f"(affinity {info['sched_affinity']}); jax {info['jax']}, jaxlib {info['jaxlib']} ({info['backend']}), "
        f"Python {info['python']}; {info['date']}.",
        "",
        "Code: " + "; ".join(
            f"N={s['n']:,} {s['dtype']}: git {s['code']['git_head']}, jaxrot sources sha256 "
            f"{s['code']['jaxrot_sources_sha256']}"
            + (f", uncommitted jaxrot changes: {', '.join(s['code']['jaxrot_uncommitted'])}"
               if s["code"]["jaxrot_uncommitted"] else ", jaxrot/ clean")
            for s in sizes) + ".",
        "",
        "Scene: periodic fcc, diameter 1, spacing 0.99, unit masses, v ~ N(0, 0.01), omega ~ N(0, 0.02), "
        "k_n=1e5, gamma_n=gamma_t=5, mu=0.5, dt=t_c/50, skin 0.1. Every timing is one "
        "`jaxrot.run(scene, state0, params, n, chunk_steps=n)` from the same state, after compilation; "
        "each round times every variant once, order rotated per round. "
        "Ratio = median over rounds of (variant / full in the same round), [min-max]; "
        "ratio of minima = fastest variant timing / fastest full timing.",
        "",
    ]
    for s in sizes:
        lines += [
            f"## N = {s['n']:,} ({s['dtype']}), {s['n_steps_per_timing']} steps per timing, {s['rounds']} rounds",
            "",
            f"Contacts per sphere: {s['contacts_per_sphere_start']:.3f} at start; neighbour-list capacity "
            f"{s['neighbor_capacity']}; max |x_full - x_cheapest| after the run {s['max_abs_dx_full_vs_cheapest']:.2g}.",
            "",
            "| variant | friction | orientation | median ms/step | min–max ms/step | particle-steps/s "
            "| ratio to full [min–max] | ratio of minima | compile+1st run s |",
            "|---|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for name, r in s["variants"].items():
            lines.append(
                f"| {name} | {r['friction']} | {r['orientation']} | {1e3 * r['median_s_per_step']:.3f} "
                f"| {1e3 * r['min_s_per_step']:.3f}–{1e3 * r['max_s_per_step']:.3f} "
                f"| {r['particle_steps_per_s']:.3g} "
                f"| {r['ratio_to_full_median']:.3f} [{r['ratio_to_full_min']:.3f}–{r['ratio_to_full_max']:.3f}] "
                f"| {r['ratio_of_minima']:.3f} | {r['compile_plus_first_run_s']:.1f} |"
            )
        lines.append("")
    lines += ["Sanity checks passed: error 0 and finite x for every variant; omega bitwise unchanged exactly "
              "when friction=False; q bitwise unchanged exactly when orientation=None.", ""]
    path.write_text("\n".join(lines))


def plot(path, sizes):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(VARIANTS)
    fig, ax = plt.subplots(figsize=(8, 4.2))
    width = 0.8 / len(names)
    for k, name in enumerate(names):
        med = [s["variants"][name]["ratio_to_full_median"] for s in sizes]
        lo = [med[i] - s["variants"][name]["ratio_to_full_min"] for i, s in enumerate(sizes)]
        hi = [s["variants"][name]["ratio_to_full_max"] - med[i] for i, s in enumerate(sizes)]
        xs = np.arange(len(sizes)) + (k - (len(names) - 1) / 2) * width
        ax.bar(xs, med, width, yerr=[lo, hi], capsize=3, label=name)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(sizes)), [f"N={s['n']:,}\n{s['dtype']}" for s in sizes])
    ax.set_ylabel("time per step / full physics")
    ax.set_title("jaxrot: cost of friction and orientation (median over rounds, min–max bars)")
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    args = parse_args()
    if args.child_float64:
        import jax

        jax.config.update("jax_enable_x64", True)
        json.dump(bench_size(10, 400, args.rounds or 9, "float64"), sys.stdout)
        return

    rounds = args.rounds or (3 if args.quick else 9)
    plan = [(5, 400)] if args.quick else [(10, 400), (20, 50)]  # (n_cells, steps per timing)
    info = machine_info()
    sizes = []
    for n_cells, n_steps in plan:
        print(f"n_cells={n_cells} ({4 * n_cells**3} spheres), float32 ...", flush=True)
        sizes.append(bench_size(n_cells, n_steps, rounds, "float32"))
    if not (args.quick or args.no_float64):
        print("n_cells=10, float64 (child process) ...", flush=True)
        child = subprocess.run([sys.executable, __file__, "--child-float64", "--rounds", str(rounds)],
                               capture_output=True, text=True, check=True)
        sizes.append(json.loads(child.stdout))

    # the smoke test must not overwrite the real results: it writes to the temp directory
    results = pathlib.Path(tempfile.gettempdir()) / "physics_toggles_quick" if args.quick else HERE / "results"
    results.mkdir(exist_ok=True)
    stem = "physics_toggles"
    command = " ".join(["python", "benchmarks/physics_toggles.py", *sys.argv[1:]])
    (results / f"{stem}.json").write_text(json.dumps({"command": command, "machine": info, "sizes": sizes}, indent=1))
    write_markdown(results / f"{stem}.md", command, info, sizes)
    plot(results / f"{stem}.png", sizes)
    print((results / f"{stem}.md").read_text())


if __name__ == "__main__":
    main()
