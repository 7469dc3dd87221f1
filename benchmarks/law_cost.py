"""What each contact law costs per step, against the lecture's law and against LAMMPS with the same law.

    python benchmarks/law_cost.py [--cells 20] [--steps 50] [--rounds 3] [--quick] [--kernels auto,jax] [--name law_cost]
    taskset -c 0 python benchmarks/law_cost.py --kernels auto --name law_cost_1core   (one core)
    python benchmarks/law_cost.py --scene S2 --steps 200 --kernels auto              (the gas: law_cost_gas)

The scene is the suite's S1 (`benchmarks/suite.py`): a dense periodic fcc
packing, nearest-neighbour distance 0.99 d (12 contacts per sphere, all
lasting), d = 1, m = 1, v ~ N(0, 0.01), omega ~ N(0, 0.02), fcc n_cells 20 =
32000 spheres, float32, skin 0.1. Each law runs with its own dt = t_c/50
(`law.contact_duration`): `jaxrot.run(scene, state, params, n,
chunk_steps=n)` after a compiling first run, on each path of `--kernels`:
"auto", the default (`Scene(pair_kernel="auto")`: the compiled kernel of the
lecture's law and of pair granular on a CPU, pure JAX for the others, the
path each row names), and "jax", pure JAX for every law; LAMMPS runs the same law
(`pair_style gran/...` or `pair_style granular`; 1 and 2 OpenMP threads) on
the same state. Rounds interleave every configuration in a rotated order;
reported are the medians over rounds of the time per step, of the ratio to
the lecture's law on the same path in the same round, and of LAMMPS' time
over jaxrot's (> 1: jaxrot faster) for the better of LAMMPS' 1 and 2 threads.

`--scene S2` takes the suite's gas instead: 32^3 = 32768 spheres at packing
fraction 0.3 in a periodic box, v, omega ~ N(0, 1) (`suite.make_scene("S2",
"32k")`; --quick: 16^3), contacts forming and breaking, the list rebuilding.

Writes benchmarks/results/<name>.{md,json}, name law_cost (law_cost_gas for S2) by default (--quick: 4000 spheres, 20 steps, 2
rounds, under $TMPDIR). The cores it may use are the process's (`taskset`), said in the md.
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

import jaxrot

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE / "peer"))
from fcc import fcc_lattice  # noqa: E402
from lammps_peer import run_lammps  # noqa: E402
from machine import cpu_model  # noqa: E402

# name -> LAMMPS text (None: the lecture's law, k_n = 1e5, gamma_n = gamma_t = 5, mu = 0.5, which LAMMPS runs as
# gran/hooke with gamma / m_eff)
LAWS = {
    "lecture (Haff-Werner, no history)": None,
    "gran/hooke/history": "gran/hooke/history 1e5 NULL 10 NULL 0.5 1",
    "granular hooke + linear_history": "hooke 1e5 10 tangential linear_history 2.857e4 0.5 0.5 damping mass_velocity",
    "granular Hertz-Mindlin (hertz/material, mindlin, tsuji)":
        "hertz/material 1e7 0.5 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji",
    "granular Hertz-Mindlin + rolling sds + twisting marshall":
        "hertz/material 1e7 0.5 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji rolling sds 500 20 0.1 "
        "twisting marshall",
}
LECTURE = jaxrot.ContactParams(k_n=1e5, gamma_n=5.0, gamma_t=5.0, mu=0.5)


def setup(name, text, x, v, omega, box, pair_kernel="auto"):
    if text is None:
        law, params = jaxrot.SpringDashpotHaffWerner(), LECTURE
    else:
        law, params = jaxrot.laws.from_lammps(text)
    dt = law.contact_duration(params, 1.0, 1.0, 0.5, 0.5) / 50
    scene = jaxrot.Scene(np.full(len(x), 0.5), np.ones(len(x)), box=box, dt=dt, law=law, skin=0.1,
                         damping_velocity="half_step", orientation=None, pair_kernel=pair_kernel)
    params = params.astype(np.float32)
    state = scene.init(x.astype(np.float32), v.astype(np.float32), omega.astype(np.float32), params=params)
    return scene, state, params, dt


def time_jaxrot(scene, state, params, n):
    t0 = time.perf_counter()
    out = jaxrot.run(scene, state, params, n_steps=n, chunk_steps=n)
    out.x.block_until_ready()
    return time.perf_counter() - t0


def time_lammps(text, x, v, omega, box, dt, n, threads):
    kw = dict(pair_style=text) if text and text.startswith("gran/") else dict(pair_coeff=text)
    if text is None:  # the lecture's law: gran/hooke with gamma / m_eff (m_eff = 1/2)
        kw = dict(pair_style=f"gran/hooke 1e5 0 {5 / 0.5!r} {5 / 0.5!r} 0.5 1")
    out = run_lammps(x, v, omega, 0.5, 1.0, box, 0, 0, 0, 0, dt, 0.1, n, threads=threads, warmup_steps=5, **kw)
    return out["wall_s"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cells", type=int, default=20)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--kernels", default="auto,jax", help="the jaxrot paths, comma-separated: auto, jax, cpu")
    ap.add_argument("--name", default=None, help="the results' file name (without .md, .json; default law_cost, "
                                                 "law_cost_gas for S2)")
    ap.add_argument("--scene", default="S1", choices=("S1", "S2"), help="the suite's dense packing or its gas")
    args = ap.parse_args()
    args.name = args.name or ("law_cost" if args.scene == "S1" else "law_cost_gas")
    kernels = args.kernels.split(",")
    if args.quick:
        args.cells, args.steps, args.rounds = 10, 20, 2
    out_dir = pathlib.Path(tempfile.gettempdir()) / "law_cost_quick" if args.quick else HERE / "results"
    out_dir.mkdir(parents=True, exist_ok=True)

    if args.scene == "S1":
        x, box = fcc_lattice(args.cells, 0.99)
        rng = np.random.default_rng(12345)
        v, omega = rng.normal(0.0, 0.01, x.shape), rng.normal(0.0, 0.02, x.shape)
        described = f"--cells {args.cells}", "(fcc, 12 lasting contacts each)", "dense S1"
    else:
        from suite import make_scene

        gas = make_scene("S2", "4k" if args.quick else "32k")
        x, v, omega, box = gas["x"], gas["v"], gas["omega"], gas["box"]
        described = "--scene S2", "(a gas at packing fraction 0.3: contacts form and break)", "gas S2"
    n = len(x)
    runs = {}
    for name, text in LAWS.items():
        for kernel in kernels:
            scene, state, params, dt = setup(name, text, x, v, omega, box, kernel)
            t0 = time.perf_counter()
            time_jaxrot(scene, state, params, args.steps)  # compiles
            runs[name, kernel] = dict(scene=scene, state=state, params=params, dt=dt, text=text,
                                      compile_s=time.perf_counter() - t0,
                                      contacts=float(jaxrot.contacts_per_sphere(scene, state)))
            print(f"{name} ({kernel} -> {scene.pair_kernel}): compiled + first run "
                  f"{runs[name, kernel]['compile_s']:.1f} s, {runs[name, kernel]['contacts']:.2f} contacts/sphere",
                  flush=True)

    configs = [(name, code) for name in LAWS for code in (*(f"jaxrot_{k}" for k in kernels), "lammps1", "lammps2")]
    times = {c: [] for c in configs}
    for r in range(args.rounds):
        order = configs[r % len(configs):] + configs[:r % len(configs)]
        for name, code in order:
            if code.startswith("jaxrot"):
                run = runs[name, code.split("_", 1)[1]]
                t = time_jaxrot(run["scene"], run["state"], run["params"], args.steps)
            else:
                run = runs[name, kernels[0]]
                t = time_lammps(run["text"], x, v, omega, box, run["dt"], args.steps, int(code[-1]))
            times[name, code].append(t / args.steps)
        print(f"round {r + 1}: " + ", ".join(f"{k[0][:12]}/{k[1]} {1e3 * v[-1]:.1f} ms" for k, v in times.items()),
              flush=True)

    lecture = next(iter(LAWS))
    rows = []
    for name in LAWS:
        best_lammps = [min(a, b) for a, b in zip(times[name, "lammps1"], times[name, "lammps2"])]
        for kernel in kernels:
            jr = times[name, f"jaxrot_{kernel}"]
            run = runs[name, kernel]
            rows.append(dict(
                law=name, text=run["text"], pair_kernel=kernel, path=run["scene"].pair_kernel,
                contacts_per_sphere=run["contacts"], ms_per_step=1e3 * statistics.median(jr),
                vs_lecture=statistics.median([a / b for a, b in zip(jr, times[lecture, f"jaxrot_{kernel}"])]),
                lammps_ms_1=1e3 * statistics.median(times[name, "lammps1"]),
                lammps_ms_2=1e3 * statistics.median(times[name, "lammps2"]),
                lammps_over_jaxrot=statistics.median([b / a for a, b in zip(jr, best_lammps)]),
                compile_s=run["compile_s"],
            ))
    meta = dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), cpu=cpu_model(),
                cores=os.cpu_count(), jax=jax.__version__,
                usable=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
                spheres=n, steps=args.steps, rounds=args.rounds, load=os.getloadavg())
    with open(out_dir / f"{args.name}.json", "w") as f:
        json.dump(dict(meta=meta, rows=rows), f, indent=1)
    lines = [
        f"# What each contact law costs per step ({described[2]}, float32)",
        "",
        f"`python benchmarks/law_cost.py {described[0]} --steps {args.steps} --rounds {args.rounds} "
        f"--kernels {args.kernels} --name {args.name}`, "
        f"{meta['date']}, {meta['cpu']}, {meta['usable']} of its {meta['cores']} cores usable, jax {meta['jax']}; {n} spheres "
        f"{described[1]}, {args.steps} steps per run, medians of {args.rounds} interleaved rounds; load "
        f"{[round(a, 2) for a in meta['load']]}. jaxrot: `jaxrot.run`, with `Scene(pair_kernel=...)` as the "
        "column says (auto: the default, which takes the path named in brackets: cpu, the compiled kernel; "
        "jax, pure JAX). LAMMPS: the same law, 1 and 2 OpenMP threads.",
        "",
        "| law | pair_kernel | contacts/sphere at the start | jaxrot ms/step | / lecture's law (same path) | LAMMPS 1 thread ms | "
        "LAMMPS 2 threads ms | LAMMPS / jaxrot (better LAMMPS) | jaxrot compile + first run s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ] + [f"| {r['law']} | {r['pair_kernel']} ({r['path']}) | {r['contacts_per_sphere']:.2f} | {r['ms_per_step']:.1f} | "
         f"{r['vs_lecture']:.2f} | "
         f"{r['lammps_ms_1']:.1f} | {r['lammps_ms_2']:.1f} | {r['lammps_over_jaxrot']:.2f} | {r['compile_s']:.0f} |"
         for r in rows]
    (out_dir / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
