"""What does a time step buy?  Error against dt and against cost, for each integration choice.

Integration choices (all combinations are timed; each problem runs the ones
that can change its answer, the others are identical by construction):
    orientation      "lecture" | "exponential"   (only q depends on it)
    damping_velocity "half_step" | "predicted"   (only the dashpot and the friction see it)
    dtype            float32 | float64

Problems with known answers (all float64 references are closed forms):
    impact    two unit spheres, head on, k_n = 1e4, damping ratio zeta = 0.1, 0.3, 0.6
              (lecture's unclamped law): relative error of the restitution e and
              of the contact duration t_c against tests/helpers.damped_impact.
    oblique   a solid sphere (m = 1, R = 0.5) hits a floor at v = (4, 0, -1),
              clamped normal force (e = 0.8 unclamped design, k_n, gamma_n from
              params_from_restitution with t_c = 0.01), mu = 0.3, gamma_t = 200,
              so it slides throughout the contact (checked on every frame). Then
              the tangential impulse is mu times the normal one, J_n = m v_n (1 + e):
                  omega_y' = 5 mu (1 + e) v_n / (2 R),   v_x' = v_x - mu (1 + e) v_n,
              e from the clamped closed form. Errors: relative, of omega_y' and of e.
    packing   undamped, frictionless fcc packing (108 spheres, spacing 0.99, periodic,
              k_n = 1e5, v ~ N(0, 2)) for 50 pair contact durations: max |E(t) - E(0)| / E(0)
              over 50 samples (energy evaluated in float64).
    spin      one sphere with constant omega = (3, 4, 12) (|omega| = 13) for t = 1:
              rotation angle between q and the exact exp(t/2 (0, omega)).

dt is given as a fraction of t_c (impact, oblique, packing) or as |omega| dt (spin).
For the impact and the oblique impact each error is the worst over a window of dt,
dt / t_c = f / (1 + u), u in WINDOW (0 to 0.2; below f t_c, so that t_c/10 stays allowed):
a collision's error depends on where its start and end fall between steps, and at a whole
number of steps per contact (f = 1/50, 1/100, ...) the two partly cancel, most for
"predicted". The contact starts 0.3 dt after a step here; the worst case over the start
phase too, which sets `recommend_dt`, is benchmarks/restitution_table.py (larger errors,
first order for both damping velocities).
The observed order of convergence is the least-squares slope of log(error) against
log(dt) over the points above the dtype's roundoff floor (1e-12 float64, 1e-5 float32).

Cost: time per step of each of the 8 combinations on a periodic fcc packing
(N = 864, full physics: k_n = 1e5, gamma_n = gamma_t = 5, mu = 0.5, dt = t_c/50),
ROUNDS interleaved rounds (order rotated each round), median, and the median
ratio to the default (lecture, half_step, same dtype) in the same round. The
Pareto plots put error against the cost of simulating one contact duration,
(t_c / dt) x time per step (for spin: one unit of time).

Run:  python benchmarks/accuracy.py          (19 min measured on 2 cores shared at load ~8)
      python benchmarks/accuracy.py --quick  (5 min at that load; writes under $TMPDIR/accuracy_quick/)
Writes benchmarks/results/accuracy.{md,json} and accuracy_dt.png, accuracy_pareto.png.
"""

import argparse
import datetime
import itertools
import json
import math
import os
import pathlib
import platform
import statistics
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)  # float32 runs pass float32 arrays

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "peer"))
sys.path.insert(0, str(HERE.parent / "tests"))

import jaxrot  # noqa: E402
from fcc import fcc_lattice  # noqa: E402
from helpers import damped_impact, head_on  # noqa: E402

ORIENTATIONS = ("lecture", "exponential")
DAMPING = ("half_step", "predicted")
DTYPES = ("float64", "float32")
FLOOR = {"float64": 1e-12, "float32": 1e-5}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="three dt per problem, small packing, 3 rounds")
    return ap.parse_args(argv)


def machine_info():
    import jaxlib

    from machine import cpu_model

    model = cpu_model()
    return {
        "cpu_model": model, "os_cpu_count": os.cpu_count(),
        "jax": jax.__version__, "jaxlib": jaxlib.__version__, "backend": jax.default_backend(),
        "python": platform.python_version(),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
    }


def fit_order(dts, errors, dtype):
    """Slope of log(error) vs log(dt) over the points above the roundoff floor; None if fewer than 2."""
    pts = [(d, e) for d, e in zip(dts, errors) if e > FLOOR[dtype]]
    if len(pts) < 2:
        return None
    d, e = np.log(np.array(pts)).T
    return float(np.polyfit(d, e, 1)[0])


# ---- the problems ---------------------------------------------------------------

K_IMPACT = 1e4


# dt / t_c = f / (1 + u) for these u: the errors depend on how a contact's start and end fall between
# steps, and at whole numbers of steps per contact (f = 1/50, 1/100, ...) they partly cancel
# (benchmarks/results/accuracy.md, "Why a window of dt"); each reported error is the worst over them
WINDOW = (0.0, 0.0371, 0.0883, 0.1437, 0.2011)


def impact(fraction, zeta, damping_velocity, dtype, window=WINDOW):
    gamma = 2 * 0.5 * zeta * math.sqrt(K_IMPACT / 0.5)
    e_exact, t_exact = damped_impact(K_IMPACT, gamma, 0.5, clamp=False)
    worst = {"restitution": 0.0, "duration": 0.0}
    for u in window:
        e, t_c, _, _ = head_on(fraction / (1 + u) * t_exact, K_IMPACT, gamma, clamp=False, dtype=np.dtype(dtype),
                               damping_velocity=damping_velocity)
        worst["restitution"] = max(worst["restitution"], abs(e / e_exact - 1))
        worst["duration"] = max(worst["duration"], abs(t_c / t_exact - 1))
    jax.clear_caches()  # each dt is a Scene of its own: without this the compiled programs fill the memory
    return worst


OBLIQUE = dict(R=0.5, m=1.0, v_t=4.0, v_n=1.0, mu=0.3, gamma_t=200.0, t_c=1e-2)


def oblique(fraction, damping_velocity, dtype, orientation="lecture", return_state=False, window=WINDOW):
    """Errors of the sliding oblique impact, the worst over dt = fraction t_c / (1 + u) for u in `window`;
    with return_state, of dt = fraction t_c alone, and its final state."""
    if return_state:
        return _oblique(fraction, damping_velocity, dtype, orientation, True)
    runs = [_oblique(fraction / (1 + u), damping_velocity, dtype, orientation) for u in window]
    jax.clear_caches()
    return {k: max(r[k] for r in runs) for k in runs[0]}


def _oblique(fraction, damping_velocity, dtype, orientation="lecture", return_state=False):
    o = OBLIQUE
    base = jaxrot.params_from_restitution(0.8, o["t_c"], o["m"])
    params = jaxrot.ContactParams(k_n=base.k_n, gamma_n=base.gamma_n, gamma_t=o["gamma_t"], mu=o["mu"])
    e_exact, t_exact = damped_impact(base.k_n, base.gamma_n, o["m"], clamp=True)
    dt = fraction * t_exact
    floor = jaxrot.Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene = jaxrot.Scene([o["R"]], [o["m"]], walls=[floor], dt=dt, clamp_normal=True,
                         damping_velocity=damping_velocity, orientation=orientation)
    gap = o["v_n"] * (0.5 * t_exact + 0.3 * dt)  # off the step grid, as in helpers.head_on
    x = np.array([[0.0, 0.0, o["R"] + gap]], dtype)
    v = np.array([[o["v_t"], 0.0, -o["v_n"]]], dtype)
    state = scene.init(x, v, params=params)
    n = int(round(2.5 * t_exact / dt))
    n -= n % 10
    final, traj = jaxrot.run(scene, state, params, n, record_every=1)
    slip = np.asarray(traj.v[:, 0, 0], float) - o["R"] * np.asarray(traj.omega[:, 0, 1], float)
    assert slip.min() > 0.5, "the sphere must slide throughout the contact for the closed form"
    assert float(final.x[0, 2]) > o["R"], "the contact must be over"
    j = o["mu"] * (1 + e_exact) * o["v_n"]  # tangential impulse / m
    omega_exact = 2.5 * j / o["R"]  # R J_t / I with I = 2/5 m R^2
    e = float(final.v[0, 2]) / o["v_n"]
    out = {"spin": abs(float(final.omega[0, 1]) / omega_exact - 1), "restitution": abs(e / e_exact - 1),
           "tangential": abs(float(final.v[0, 0]) / (o["v_t"] - j) - 1)}
    return (out, final) if return_state else out


def packing_setup(n_cells):
    x, box = fcc_lattice(n_cells, 0.99)
    rng = np.random.default_rng(7)
    v = rng.normal(0.0, 2.0, x.shape)
    v -= v.mean(0)
    params = jaxrot.ContactParams(k_n=1e5)
    return x, v, box, params


def packing(fraction, dtype, n_cells=3, periods=50, samples=50):
    x, v, box, params = packing_setup(n_cells)
    t_c = float(jaxrot.contact_duration(params, 1.0, 1.0))
    dt = fraction * t_c
    n = len(x)
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=box, dt=dt, friction=False, orientation=None, skin=0.1)
    state = scene.init(x.astype(dtype), v.astype(dtype), params=params)

    def e64(s):
        s64 = s.replace(x=s.x.astype(np.float64), v=s.v.astype(np.float64), omega=s.omega.astype(np.float64))
        return float(jaxrot.energy(scene, s64, params)["total"])

    e0 = e64(state)
    per_sample = max(1, int(round(periods / fraction / samples)))
    worst = 0.0
    for _ in range(samples):
        state = jaxrot.run(scene, state, params, per_sample, chunk_steps=per_sample)
        worst = max(worst, abs(e64(state) / e0 - 1))
    return {"energy": worst, "contacts_per_sphere": float(jaxrot.contacts_per_sphere(scene, state))}


OMEGA = np.array([3.0, 4.0, 12.0])


def spin(omega_dt, orientation, dtype, t_end=1.0):
    w = float(np.linalg.norm(OMEGA))
    dt = omega_dt / w
    n = int(round(t_end / dt))
    scene = jaxrot.Scene([0.5], [1.0], dt=dt, orientation=orientation)
    state = scene.init(np.zeros((1, 3), dtype), omega=OMEGA[None].astype(dtype))
    final = jaxrot.run(scene, state, jaxrot.ContactParams(k_n=1.0), n, chunk_steps=n)  # one sphere: no contacts
    exact = jaxrot.quaternion.from_axis_angle(OMEGA, w * n * dt)
    q = np.asarray(final.q[0], np.float64)
    rel = jaxrot.quaternion.multiply(jaxrot.quaternion.conjugate(exact), q)
    return {"angle": float(jaxrot.quaternion.rotation_angle(rel)), "dt_over_t": dt}


# ---- cost -------------------------------------------------------------------------


def timings(n_cells, n_steps, rounds):
    x, box = fcc_lattice(n_cells, 0.99)
    n = len(x)
    rng = np.random.default_rng(12345)
    v, omega = rng.normal(0.0, 0.01, (n, 3)), rng.normal(0.0, 0.02, (n, 3))
    params = jaxrot.ContactParams(k_n=1e5, gamma_n=5.0, gamma_t=5.0, mu=0.5)
    dt = float(jaxrot.contact_duration(params, 1.0, 1.0)) / 50
    combos = list(itertools.product(ORIENTATIONS, DAMPING, DTYPES))
    scenes, states, times = {}, {}, {c: [] for c in combos}
    for c in combos:
        orientation, dv, dtype = c
        scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=box, dt=dt, orientation=orientation,
                             damping_velocity=dv, skin=0.1)
        state = scene.init(x.astype(dtype), v.astype(dtype), omega.astype(dtype), params=params)
        jaxrot.run(scene, state, params, n_steps, chunk_steps=n_steps).x.block_until_ready()  # compile
        scenes[c], states[c] = scene, state
    for r in range(rounds):
        order = combos[r % len(combos):] + combos[: r % len(combos)]
        for c in order:
            t = time.perf_counter()
            final = jaxrot.run(scenes[c], states[c], params, n_steps, chunk_steps=n_steps)
            final.x.block_until_ready()
            times[c].append(time.perf_counter() - t)
            assert int(final.error) == 0 and np.all(np.isfinite(np.asarray(final.x)))
    out = {}
    for c in combos:
        peer = times[("lecture", "half_step", c[2])]
        out["/".join(c)] = {
            "median_s_per_step": statistics.median(times[c]) / n_steps,
            "min_s_per_step": min(times[c]) / n_steps,
            "max_s_per_step": max(times[c]) / n_steps,
            "ratio_to_default_same_dtype": statistics.median(a / b for a, b in zip(times[c], peer)),
        }
    return {"n": n, "n_steps_per_timing": n_steps, "rounds": rounds, "variants": out}


# ---- the sweep ----------------------------------------------------------------------


def sweep(quick):
    fractions = [1 / 10, 1 / 50, 1 / 200] if quick else [1 / 10, 1 / 20, 1 / 50, 1 / 100, 1 / 200, 1 / 500]
    zetas = [0.3] if quick else [0.1, 0.3, 0.6]
    omega_dts = [0.3, 0.03, 0.003] if quick else [0.3, 0.1, 0.03, 0.01, 0.003, 0.001]
    curves = []  # one per (problem, quantity, variant)

    def add(problem, quantity, variant, dtype, xs, errs, xlabel, extra=None):
        curves.append({"problem": problem, "quantity": quantity, "variant": variant, "dtype": dtype,
                       "x": list(xs), "xlabel": xlabel, "error": list(errs),
                       "order": fit_order(xs, errs, dtype), **(extra or {})})

    for dv, dtype in itertools.product(DAMPING, DTYPES):
        for zeta in zetas:
            t0 = time.perf_counter()
            res = [impact(f, zeta, dv, dtype) for f in fractions]
            for q in ("restitution", "duration"):
                add(f"impact zeta={zeta}", q, f"{dv}/{dtype}", dtype, fractions, [r[q] for r in res], "dt/t_c")
            print(f"impact zeta={zeta} {dv} {dtype}: {time.perf_counter() - t0:.1f} s", flush=True)
        res = [oblique(f, dv, dtype) for f in fractions]
        for q in ("spin", "restitution", "tangential"):
            add("oblique", q, f"{dv}/{dtype}", dtype, fractions, [r[q] for r in res], "dt/t_c")
        print(f"oblique {dv} {dtype}", flush=True)
    # q never feeds back into the dynamics: both orientation updates give identical v, omega
    a = oblique(1 / 50, "half_step", "float64", "lecture", True)[1]
    b = oblique(1 / 50, "half_step", "float64", "exponential", True)[1]
    assert np.array_equal(np.asarray(a.v), np.asarray(b.v)) and np.array_equal(np.asarray(a.omega), np.asarray(b.omega))
    n_cells = 2 if quick else 3
    for dtype in DTYPES:
        res = [packing(f, dtype, n_cells=n_cells) for f in fractions]
        add("packing", "energy", f"any/{dtype}", dtype, fractions, [r["energy"] for r in res], "dt/t_c",
            {"contacts_per_sphere_end": [r["contacts_per_sphere"] for r in res]})
        print(f"packing {dtype}", flush=True)
    for orientation, dtype in itertools.product(ORIENTATIONS, DTYPES):
        res = [spin(w, orientation, dtype) for w in omega_dts]
        add("spin", "angle", f"{orientation}/{dtype}", dtype, omega_dts, [r["angle"] for r in res], "|omega| dt")
        print(f"spin {orientation} {dtype}", flush=True)
    return curves


def recommendation(curves):
    """Worst float64 error per (damping_velocity, quantity, dt/t_c) over the damping ratios and problems."""
    table = {}
    for c in curves:
        if c["dtype"] != "float64" or c["quantity"] not in ("restitution", "spin", "duration"):
            continue
        dv = c["variant"].split("/")[0]
        for f, e in zip(c["x"], c["error"]):
            key = (dv, c["quantity"], f)
            table[key] = max(table.get(key, 0.0), e)
    return table


def write_markdown(path, command, info, curves, cost, table):
    lines = [
        "# Error against dt and cost, per integration choice",
        "",
        f"Produced by: `{command}`",
        "",
        f"Machine: {info['cpu_model']}, os.cpu_count() = {info['os_cpu_count']}; jax {info['jax']}, "
        f"jaxlib {info['jaxlib']} ({info['backend']}), Python {info['python']}; {info['date']}.",
        "",
        "Problems, references and the fit are described in the docstring of benchmarks/accuracy.py. "
        "Errors are relative (angle in radians for spin); 'order' is the fitted slope of log error vs log dt "
        "above the roundoff floor (1e-12 float64, 1e-5 float32); '-' means the error sits at roundoff.",
        "",
    ]
    by_problem = {}
    for c in curves:
        by_problem.setdefault((c["problem"], c["quantity"], c["xlabel"], tuple(c["x"])), []).append(c)
    for (problem, quantity, xlabel, xs), cs in by_problem.items():
        lines += [f"## {problem}: {quantity}", "",
                  "| variant | " + " | ".join(f"{xlabel} = {x:.3g}" for x in xs) + " | order |",
                  "|---|" + "---:|" * (len(xs) + 1)]
        for c in cs:
            order = "-" if c["order"] is None else f"{c['order']:.2f}"
            lines.append(f"| {c['variant']} | " + " | ".join(f"{e:.2e}" for e in c["error"]) + f" | {order} |")
        lines.append("")
    lines += [
        f"## Cost: fcc packing, N = {cost['n']}, {cost['n_steps_per_timing']} steps per timing, "
        f"{cost['rounds']} interleaved rounds",
        "",
        "| orientation/damping_velocity/dtype | median ms/step | min–max ms/step | ratio to lecture/half_step (same dtype) |",
        "|---|---:|---:|---:|",
    ]
    for name, r in cost["variants"].items():
        lines.append(f"| {name} | {1e3 * r['median_s_per_step']:.3f} | {1e3 * r['min_s_per_step']:.3f}–"
                     f"{1e3 * r['max_s_per_step']:.3f} | {r['ratio_to_default_same_dtype']:.3f} |")
    lines += ["", "## Recommendation: worst float64 error over zeta and problems (impact, oblique)", "",
              "`jaxrot.stability.RESTITUTION_ERROR_TABLE` holds the restitution columns.", "",
              "| dt/t_c | " + " | ".join(f"{dv}: {q}" for dv in DAMPING for q in ("restitution", "duration", "spin"))
              + " |", "|---:|" + "---:|" * 6]
    for f in sorted({f for _, _, f in table}, reverse=True):
        lines.append(f"| {f:.3g} | " + " | ".join(f"{table.get((dv, q, f), float('nan')):.2e}"
                                                   for dv in DAMPING for q in ("restitution", "duration", "spin")) + " |")
    lines.append("")
    path.write_text("\n".join(lines))


def plot(dt_path, pareto_path, curves, cost):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(c["problem"], c["quantity"]) for c in curves}, key=lambda p: (p[0].startswith("spin"), p))
    cols = 4
    rows = math.ceil(len(panels) / cols)
    for path, pareto in ((dt_path, False), (pareto_path, True)):
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
        for ax, (problem, quantity) in zip(axes.flat, panels):
            for c in curves:
                if (c["problem"], c["quantity"]) != (problem, quantity):
                    continue
                xs = np.array(c["x"])
                if pareto:
                    dv = c["variant"].split("/")[0]
                    orient = dv if dv in ORIENTATIONS else "lecture"
                    dv = dv if dv in DAMPING else "half_step"
                    per_step = cost["variants"][f"{orient}/{dv}/{c['dtype']}"]["median_s_per_step"]
                    xs = (1.0 / xs) * per_step * 1e3  # ms per contact duration (per unit |omega| t for spin)
                label = c["variant"] + ("" if c["order"] is None else f" (order {c['order']:.2f})")
                ls = "-" if c["dtype"] == "float64" else "--"
                ax.loglog(xs, np.maximum(c["error"], 1e-17), ls, marker="o", ms=3, label=label)
            ax.set_title(f"{problem}: {quantity}", fontsize=9)
            ax.set_xlabel("ms of compute per t_c (N=%d fcc step cost)" % cost["n"] if pareto else
                          ("|omega| dt" if problem == "spin" else "dt / t_c"), fontsize=8)
            ax.set_ylabel("relative error" if problem != "spin" else "angle error [rad]", fontsize=8)
            ax.legend(fontsize=6)
            ax.grid(True, which="both", lw=0.3)
        for ax in list(axes.flat)[len(panels):]:
            ax.axis("off")
        fig.suptitle("jaxrot accuracy: " + ("error vs compute per contact duration (Pareto)" if pareto
                                            else "error vs dt (fitted order in the legend)"))
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)


def main():
    args = parse_args()
    info = machine_info()
    t0 = time.perf_counter()
    curves = sweep(args.quick)
    print(f"sweep: {time.perf_counter() - t0:.0f} s; timing ...", flush=True)
    cost = timings(4 if args.quick else 6, 50 if args.quick else 200, 3 if args.quick else 7)
    table = recommendation(curves)
    results = pathlib.Path(tempfile.gettempdir()) / "accuracy_quick" if args.quick else HERE / "results"
    results.mkdir(exist_ok=True)
    command = " ".join(["python", "benchmarks/accuracy.py", *sys.argv[1:]])
    payload = {"command": command, "machine": info, "curves": curves, "cost": cost,
               "worst_float64_table": [{"damping_velocity": dv, "quantity": q, "dt_over_t_c": f, "error": e}
                                       for (dv, q, f), e in table.items()],
               "wall_s": time.perf_counter() - t0}
    (results / "accuracy.json").write_text(json.dumps(payload, indent=1))
    write_markdown(results / "accuracy.md", command, info, curves, cost, table)
    plot(results / "accuracy_dt.png", results / "accuracy_pareto.png", curves, cost)
    print((results / "accuracy.md").read_text())
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
