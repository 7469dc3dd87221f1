"""What the pure step's promises cost: the neighbour capacity bound, float32's compensated positions, the guard.

On the suite's scenes (benchmarks/suite.py `make_scene`: S1 dense fcc, S2 gas at
packing fraction 0.3; its parameters and Scene options), float32, times a
`lax.scan` of `jaxrot.make_step(scene)`'s step (the README's path) for `--steps`
steps, with both pair kernels, in these variants:

    default     what Scene.init gives: capacity from the geometric bound, x_lo on, the guarded step
    tight       Scene(capacity=k) with k the most neighbours any sphere had during the timed steps
                (a list grown just enough, as `run` grows one; a pure scan can overflow it), x_lo on
    no x_lo     the default with State.x_lo dropped (uncompensated float32 positions)
    unguarded   the default with the step that does not freeze at a fatal flag (`simulate._step`)

Variants of one scene run in one process, interleaved over `--rounds` rounds
(medians of ms per step; ratios to "default" taken within each round).

Run:    python benchmarks/pure_path_cost.py [--sizes 32k] [--scenes S1,S2] [--kernels jax,cpu] [--steps 200] [--rounds 5]
        taskset -c 0 python benchmarks/pure_path_cost.py ...   (one core)
Writes benchmarks/results/pure_path_cost.{md,json} (--out DIR elsewhere).
"""

import argparse
import datetime
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
VARIANTS = ("default", "tight", "no x_lo", "unguarded")


def worker(scene_name, size, kernel, steps, rounds):
    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(HERE / "peer"))
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxrot
    import suite
    from jaxrot import simulate

    s = suite.make_scene(scene_name, size)
    n = len(s["x"])
    params = jaxrot.ContactParams(k_n=suite.K_N, gamma_n=suite.GAMMA_N, gamma_t=suite.GAMMA_T, mu=suite.MU)

    def scene_with(**kw):
        return jaxrot.Scene(np.full(n, suite.RADIUS), np.full(n, suite.MASS), box=s["box"], dt=suite.DT,
                            skin=suite.SKIN, pair_kernel=kernel, **suite.SCENE_OPTIONS, **kw)

    def scanned(scene, step):
        return jax.jit(lambda st, p: jax.lax.scan(lambda c, _: (step(c, p), None), st, None, length=steps)[0])

    default = scene_with()
    state = default.init(jnp.asarray(s["x"], jnp.float32), s["v"], s["omega"], params=params)
    run_default = scanned(default, jaxrot.make_step(default))
    end = run_default(state, params)
    assert int(end.error) == 0, jaxrot.errors.describe(int(end.error))
    # the most neighbours any sphere had at the end and at the start (a gas's count only fluctuates)
    occupancy = max(int(jnp.max(jnp.sum(st.neighbors.idx < n, axis=1))) for st in (state, end))
    tight = scene_with(capacity=max(occupancy, 1))
    tight_state = tight.init(jnp.asarray(s["x"], jnp.float32), s["v"], s["omega"], params=params)
    fns = {
        "default": (run_default, state),
        "tight": (scanned(tight, jaxrot.make_step(tight)), tight_state),
        "no x_lo": (run_default, state.replace(x_lo=None)),
        "unguarded": (scanned(default, jax.jit(lambda st, p: simulate._step(default, st, p))), state),
    }
    first = {}
    for k, (f, st) in fns.items():
        t0 = time.perf_counter()
        out = f(st, params)
        jax.block_until_ready(out.x)
        first[k] = time.perf_counter() - t0
        if k == "tight":
            tight_ok = int(out.error) == 0
    times = {k: [] for k in fns}
    for r in range(rounds):
        order = list(fns)[r % len(fns):] + list(fns)[:r % len(fns)]
        for k in order:
            f, st = fns[k]
            t0 = time.perf_counter()
            jax.block_until_ready(f(st, params).x)
            times[k].append((time.perf_counter() - t0) / steps * 1e3)
    return dict(
        scene=scene_name, size=size, n=n, kernel=kernel, steps=steps, rounds=rounds,
        capacity_default=int(state.neighbors.idx.shape[1]), cell_capacity_default=state.neighbors.cell_list_capacity,
        capacity_tight=int(tight_state.neighbors.idx.shape[1]), tight_did_not_overflow=tight_ok,
        ms_per_step={k: statistics.median(v) for k, v in times.items()},
        ratio_to_default={k: statistics.median(t / d for t, d in zip(times[k], times["default"])) for k in fns},
        first_call_s=first, load=list(os.getloadavg()), cores=len(os.sched_getaffinity(0)),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="32k")
    ap.add_argument("--scenes", default="S1,S2")
    ap.add_argument("--kernels", default="jax,cpu")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        print("RESULT " + json.dumps(worker(*a.worker, a.steps, a.rounds)))
        return
    rows = []
    for size in a.sizes.split(","):
        for scene in a.scenes.split(","):
            for kernel in a.kernels.split(","):
                proc = subprocess.run([sys.executable, __file__, "--worker", scene, size, kernel, "--steps",
                                       str(a.steps), "--rounds", str(a.rounds)], capture_output=True, text=True)
                line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
                if not line:
                    raise SystemExit(f"{scene} {size} {kernel} failed:\n{proc.stderr[-3000:]}")
                rows.append(json.loads(line[0][7:]))
                print(rows[-1], flush=True)
    sys.path.insert(0, str(HERE))
    from machine import cpu_model

    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    git = subprocess.run(["git", "-C", str(HERE.parent), "rev-parse", "--short", "HEAD"], capture_output=True,
                         text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "-C", str(HERE.parent), "status", "--porcelain", "--", "jaxrot"],
                                capture_output=True, text=True).stdout.strip())
    record = dict(date=date, cpu=cpu_model(), git=git, jaxrot_uncommitted=dirty, rows=rows)
    (out / "pure_path_cost.json").write_text(json.dumps(record, indent=1))
    lines = [
        "# What the pure step's promises cost (issue 13)", "",
        f"Produced by: `python benchmarks/pure_path_cost.py --sizes {a.sizes} --scenes {a.scenes} --kernels "
        f"{a.kernels} --steps {a.steps} --rounds {a.rounds}`, {date}, {record['cpu']}, "
        f"{rows[0]['cores']} cores, jaxrot {git}{' (uncommitted changes)' if dirty else ''}; float32; a `lax.scan` "
        f"of `make_step`'s step, {a.steps} steps per repetition, medians of {a.rounds} interleaved rounds; "
        "ratios to `default` within each round (> 1: slower than the default).", "",
        "| scene | N | kernel | capacity (default / tight) | default ms/step | tight | no x_lo | unguarded | load |",
        "|---|---:|---|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        ms, q = r["ms_per_step"], r["ratio_to_default"]
        lines.append(
            f"| {r['scene']} | {r['n']} | {r['kernel']} | {r['capacity_default']} / {r['capacity_tight']} | "
            f"{ms['default']:.2f} | {ms['tight']:.2f} ({q['tight']:.2f}) | {ms['no x_lo']:.2f} ({q['no x_lo']:.2f}) | "
            f"{ms['unguarded']:.2f} ({q['unguarded']:.2f}) | {', '.join(f'{x:.1f}' for x in r['load'])} |"
        )
    (out / "pure_path_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
