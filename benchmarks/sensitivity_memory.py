"""Peak memory and time of the windowed sensitivity estimate against the horizon.

What it measures
    The cooling gas of benchmarks/sensitivity.py (side^3 spheres, default 1000, packing 0.3,
    periodic, the lecture's law, dt = t_c/50, float64, compiled pair kernel), d<KE/N>/dparams by
    `jaxrot.sensitivity.sensitivity(method="windowed")` (window 100, the default age 3), for each
    (members, steps) configuration, each in a fresh process: its peak resident memory (ru_maxrss,
    and the same after building the scene, before compiling: "base"), its wall time, and the
    forward run of the same members and steps in the same process, the unit of "x forward"
    (both compiled first; the peak includes compilation). The estimate streams (it keeps the
    states of the last `age` links), so the peak should not grow with the horizon.

Run:  python benchmarks/sensitivity_memory.py                  (1000 spheres; 32 x 2000, 8 x 2000 and 8 x 20000
                                                               members x steps; about 20 minutes)
      python benchmarks/sensitivity_memory.py --quick          (216 spheres; 4 x 200, 4 x 1000)
Writes benchmarks/results/sensitivity_memory.{md,json} (--quick: under $TMPDIR).
"""

import argparse
import datetime
import json
import os
import pathlib
import platform
import resource
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent


def child(side, members, steps):
    """One configuration, in this process; prints its result as one JSON line."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxrot
    from jaxrot import sensitivity

    sys.path.insert(0, str(HERE))
    from sensitivity import forward_seconds, gas

    scene, states, params = gas(side, range(members))
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def kinetic(s):
        return jaxrot.energy(scene, s)["kinetic"] / scene.n

    forward = forward_seconds(scene, states, params, steps, 100, kinetic)
    two = jax.tree_util.tree_map(lambda a: a[:2], states)
    sensitivity.sensitivity(scene, two, params, 200, kinetic, method="windowed", window=100)  # compile
    t = time.perf_counter()
    r = sensitivity.sensitivity(scene, states, params, steps, kinetic, method="windowed", window=100)
    seconds = time.perf_counter() - t
    print(json.dumps({"side": side, "members": members, "steps": steps, "base_mb": base,
                      "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "seconds": seconds, "forward_seconds": forward,
                      "d_dmu": float(r.gradient.mu), "d_dmu_se": float(r.gradient_se.mu)}))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--side", type=int, default=10)
    ap.add_argument("--configs", nargs="+", default=["32x2000", "8x2000", "8x20000"], help="MEMBERSxSTEPS")
    ap.add_argument("--out", default=None)
    ap.add_argument("--child", nargs=3, type=int, help=argparse.SUPPRESS)
    ap.add_argument("--render", metavar="JSON", help="rewrite the .md beside a results JSON, running nothing")
    args = ap.parse_args(argv)
    if args.render:
        path = pathlib.Path(args.render)
        return write_md(json.loads(path.read_text()), path.with_suffix(".md"))
    if args.child:
        return child(*args.child)
    if args.quick:
        args.side, args.configs = 6, ["4x200", "4x1000"]
    out_dir = pathlib.Path(args.out) if args.out else (
        pathlib.Path(tempfile.gettempdir()) / "jaxrot-bench" if args.quick else HERE / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    machine = {"cpu_count": os.cpu_count(), "load_at_start": os.getloadavg()[0], "python": platform.python_version(),
               "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    rows = []
    for config in args.configs:
        members, steps = (int(v) for v in config.split("x"))
        p = subprocess.run([sys.executable, __file__, "--child", str(args.side), str(members), str(steps)],
                           capture_output=True, text=True)
        if p.returncode:
            sys.exit(f"configuration {config} failed:\n{p.stderr[-3000:]}")
        rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    res = {"command": " ".join(["python benchmarks/sensitivity_memory.py"] + list(sys.argv[1:] if argv is None else argv)),
           "machine": machine, "rows": rows}
    (out_dir / "sensitivity_memory.json").write_text(json.dumps(res, indent=1))
    write_md(res, out_dir / "sensitivity_memory.md")


def write_md(res, path):
    rows = res["rows"]
    m = res["machine"]
    load = (f"load average at start {m['load_at_start']:.1f}; {m['date']}" if "load_at_start" in m
            else f"load average {m['load_at_end']:.1f} at the end of the run, {m['date']}")
    lines = ["# Memory and time of the windowed sensitivity estimate against the horizon", "",
             f"Produced by: `{res['command']}`", "",
             f"Machine: {m['cpu_count']} cores, shared ({load}); Python {m['python']}.", "",
             "Cooling gas of benchmarks/sensitivity.py, d<KE/N>/dparams by `sensitivity(method=\"windowed\")` "
             "(window 100, age 3), each configuration in a fresh process. Peak RSS: the process's maximum "
             "resident memory; base: the same after building the scene (jax imported, nothing compiled). "
             "'x forward': the estimate's wall time (compiled first) over a forward run of the same "
             "members and steps in the same process.", "",
             "| spheres | members | steps | peak RSS [MB] | base [MB] | estimate [s] | forward [s] | x forward | d<KE/N>/dmu |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['side'] ** 3} | {r['members']} | {r['steps']} | {r['peak_mb']:.0f} | {r['base_mb']:.0f} | "
                     f"{r['seconds']:.0f} | {r['forward_seconds']:.1f} | {r['seconds'] / r['forward_seconds']:.1f} | "
                     f"{r['d_dmu']:.4g} +- {r['d_dmu_se']:.2g} |")
    # what the horizon and the members add: the peak above base, between rows that differ in one of them
    above = {(r["members"], r["steps"]): r["peak_mb"] - r["base_mb"] for r in rows}
    notes = []
    for (b, n), extra in above.items():
        for (b2, n2), extra2 in above.items():
            if b2 == b and n2 > n:
                notes.append(f"{b} members, {n} -> {n2} steps: the peak above base {extra:.0f} -> {extra2:.0f} MB")
            if n2 == n and b2 > b:
                notes.append(f"{n} steps, {b} -> {b2} members: {extra:.0f} -> {extra2:.0f} MB "
                             f"({(extra2 - extra) / (b2 - b):.1f} MB per member)")
    if notes:
        lines += ["", "Above base: " + "; ".join(notes) + "."]
    path.write_text("\n".join(lines) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
