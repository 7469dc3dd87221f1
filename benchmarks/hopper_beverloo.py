"""Discharge of a flat-bottomed silo against its orifice's diameter, and Beverloo's law fitted to it.

    python benchmarks/hopper_beverloo.py [--orifices 4 5 6 7] [--steps 10000] [--seeds 8] [--quick]

The scene is `jaxrot/scenes/hopper.toml` with the orifice's diameter D set per run: a silo of radius 6
(diameters ~1, a Cundall-Strack spring, friction 0.5, g = 10) whose head is kept by pouring back what
leaves through the orifice. After `--settle` time units the discharged mass grows linearly; its slope is
the discharge rate W (a least-squares line through the removed mass sampled every 250 steps, its standard
error from the residuals). The bulk density rho_b is the mass of the spheres whose centres lie in the
silo's core (r < 4, 2 < z < 8) over that volume, averaged over the same samples. Beverloo's law
W = C rho_b sqrt(g) (D - k d)^(5/2), d the mean diameter, is a line in (W / (rho_b sqrt(g)))^(2/5)
against D: slope C^(2/5), intercept -C^(2/5) k d.

The flow is chaotic and the silo small, so one run's rates carry the noise of its realization: each orifice
runs from `--seeds` lattices (the scene file's seed 0, 1, ...: other jitters and radii), each seed gets its
own fit, and the table gives the seeds' mean and spread of W, C and k, and the fit of the mean rates.

Writes benchmarks/results/hopper_beverloo.{md,json,png} (--quick: orifices 5 and 6, 4000 steps, under
$TMPDIR).
"""

import argparse
import datetime
import json
import math
import os
import pathlib
import sys
import tempfile
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxrot  # noqa: E402
from jaxrot import config  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
SCENE = HERE.parent / "jaxrot" / "scenes" / "hopper.toml"
sys.path.insert(0, str(HERE))
from machine import cpu_model  # noqa: E402

SAMPLE = 250  # steps between samples of the removed mass
CORE = dict(radius=4.0, z=(2.0, 8.0))  # where the bulk density is measured


def hopper(orifice, seed=0):
    """(scene, state, params, gravity) of the scene file with an orifice of diameter `orifice` and its
    lattice drawn from `seed`."""
    c = config.load(SCENE)
    c.revolutions[0].profile[0][1] = orifice / 2
    c.seed = seed
    scene, x, v, params = config.build(c, SCENE.parent, SCENE)
    state = scene.init(x, v, params=params, active=config.start_active(c, scene.n))
    return scene, state, params, float(np.linalg.norm(c.gravity))


def bulk_density(scene, state):
    x = np.asarray(state.x)
    inside = np.asarray(state.pool.active) & (np.hypot(x[:, 0], x[:, 1]) < CORE["radius"]) \
        & (x[:, 2] > CORE["z"][0]) & (x[:, 2] < CORE["z"][1])
    return scene.mass[inside].sum() / (math.pi * CORE["radius"] ** 2 * (CORE["z"][1] - CORE["z"][0]))


def discharge(orifice, steps, settle, seed=0):
    """One orifice and seed: the samples (t, removed mass, bulk density), W and its standard error, rho_b."""
    scene, state, params, g = hopper(orifice, seed)
    t0 = time.perf_counter()
    samples = []
    for _ in range(steps // SAMPLE):
        state = jaxrot.run(scene, state, params, SAMPLE)
        samples.append((int(state.step) * scene.dt, float(state.pool.removed_mass[0]), bulk_density(scene, state),
                        int(np.sum(np.asarray(state.pool.active)))))
    wall = time.perf_counter() - t0
    t, m, rho, active = (np.array(a) for a in zip(*samples))
    steady = t >= settle
    if steady.sum() < 3:
        raise SystemExit(f"orifice {orifice}: fewer than 3 samples after t = {settle}; run more steps.")
    w, b = np.polyfit(t[steady], m[steady], 1)
    fit = np.polyval((w, b), t[steady])
    dof = steady.sum() - 2
    se = math.sqrt(np.sum((m[steady] - fit) ** 2) / max(dof, 1) / np.sum((t[steady] - t[steady].mean()) ** 2))
    return dict(orifice=orifice, seed=seed, W=w, W_se=se, rho_b=float(rho[steady].mean()), g=g,
                d=float(2 * scene.radius.mean()), dt=scene.dt, steps=steps, wall_s=wall,
                removed=int(state.pool.removed[0]), active_end=int(active[-1]), pool=scene.n, error=int(state.error),
                t=t.tolist(), mass=m.tolist())


def beverloo(rows):
    """C, k of the least-squares line (W / (rho_b sqrt g))^(2/5) = C^(2/5) (D - k d)."""
    d = np.mean([r["d"] for r in rows])
    D = np.array([r["orifice"] for r in rows])
    y = np.array([(r["W"] / (r["rho_b"] * math.sqrt(r["g"]))) ** 0.4 for r in rows])
    slope, intercept = np.polyfit(D, y, 1)
    return dict(C=slope**2.5, k=-intercept / (slope * d), d=d)


def mean_rows(runs, orifices):
    """One row per orifice: the seeds' mean W (with its spread, the standard deviation over seeds) and rho_b."""
    rows = []
    for D in orifices:
        each = [r for r in runs if r["orifice"] == D]
        W = np.array([r["W"] for r in each])
        rows.append(dict(orifice=D, W=float(W.mean()), W_sd=float(W.std(ddof=1)) if len(W) > 1 else 0.0,
                         rho_b=float(np.mean([r["rho_b"] for r in each])), g=each[0]["g"], d=each[0]["d"],
                         removed=float(np.mean([r["removed"] for r in each])), wall_s=float(np.mean([r["wall_s"] for r in each])),
                         active_end=[min(r["active_end"] for r in each), max(r["active_end"] for r in each)],
                         error=int(np.bitwise_or.reduce([r["error"] for r in each]))))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--orifices", type=float, nargs="+", default=[4.0, 5.0, 6.0, 7.0])
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--settle", type=float, default=2.5, help="time units before the rate is measured")
    ap.add_argument("--seeds", type=int, default=8, help="lattices per orifice (the scene file's seed 0, 1, ...)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.orifices, args.steps, args.settle, args.seeds = [5.0, 6.0], 4000, 1.0, 2
    runs = []
    for seed in range(args.seeds):
        for D in args.orifices:
            r = discharge(D, args.steps, args.settle, seed)
            runs.append(r)
            print(f"seed {seed}, D = {D:g}: W = {r['W']:.2f} +- {r['W_se']:.2f}, rho_b = {r['rho_b']:.3f}, "
                  f"{r['wall_s']:.0f} s", flush=True)
    rows = mean_rows(runs, args.orifices)
    fits = [beverloo([r for r in runs if r["seed"] == seed]) for seed in range(args.seeds)] if len(args.orifices) >= 2 else []
    fit = beverloo(rows) if len(rows) >= 2 else None
    spread = None
    if len(fits) > 1:
        C, k = np.array([f["C"] for f in fits]), np.array([f["k"] for f in fits])
        spread = dict(C_mean=float(C.mean()), C_sd=float(C.std(ddof=1)), k_mean=float(k.mean()), k_sd=float(k.std(ddof=1)),
                      C_range=[float(C.min()), float(C.max())], k_range=[float(k.min()), float(k.max())])

    out_dir = pathlib.Path(os.environ.get("TMPDIR", tempfile.gettempdir())) if args.quick else HERE / "results"
    meta = dict(date=datetime.date.today().isoformat(), cpu=cpu_model(), cores=os.cpu_count(), jax=jax.__version__,
                steps=args.steps, settle=args.settle, sample=SAMPLE, seeds=args.seeds)
    (out_dir / "hopper_beverloo.json").write_text(json.dumps(dict(meta=meta, runs=runs, rows=rows, fits=fits, fit=fit,
                                                                  spread=spread), indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    for r in runs:
        if r["seed"] == 0:
            a.plot(r["t"], r["mass"], label=f"D = {r['orifice']:g}")
    a.axvline(args.settle, color="0.6", lw=0.8)
    a.set(xlabel="t", ylabel="discharged mass", title="discharge (seed 0)")
    a.legend(fontsize=8)
    D = np.array([r["orifice"] for r in rows])
    W = np.array([r["W"] for r in rows])
    b.plot([r["orifice"] for r in runs], [r["W"] for r in runs], ".", color="0.6", label="each seed")
    b.errorbar(D, W, yerr=[r["W_sd"] for r in rows], fmt="o", label=f"mean of {args.seeds} seeds (± sd)")
    if fit:
        grid = np.linspace(fit["k"] * fit["d"], D.max() * 1.05, 100)
        rho_g = np.mean([r["rho_b"] * math.sqrt(r["g"]) for r in rows])
        b.plot(grid, fit["C"] * rho_g * (grid - fit["k"] * fit["d"]) ** 2.5, "-",
               label=f"Beverloo C = {fit['C']:.2f}, k = {fit['k']:.2f}")
    b.set(xlabel="orifice diameter D (sphere diameters ~1)", ylabel="W (mass / time)", title="Beverloo fit")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "hopper_beverloo.png", dpi=110)

    lines = [
        "# Silo discharge and Beverloo's law",
        "",
        f"`python benchmarks/hopper_beverloo.py` on {meta['cpu']} ({meta['cores']} cores), {meta['date']}, jax "
        f"{meta['jax']}: `jaxrot/scenes/hopper.toml` (a flat-bottomed silo of radius 6, spheres of diameter "
        f"0.9-1, a Cundall-Strack spring, friction 0.5, g = 10, its head kept by pouring back what leaves), "
        f"{args.steps} steps per orifice and seed, {args.seeds} seeds (lattices); the rate W is the slope of the "
        f"discharged mass after t = {args.settle:g}.",
        "",
        f"| orifice D | W (mass / time), mean ± sd over seeds | rho_b | spheres out | active at the end (of "
        f"{runs[0]['pool']}), least-most over seeds | run (s) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['orifice']:g} | {r['W']:.1f} ± {r['W_sd']:.1f} | {r['rho_b']:.3f} | {r['removed']:.0f} | "
                     f"{r['active_end'][0]}-{r['active_end'][1]} | {r['wall_s']:.0f} |")
    if fit:
        lines += ["", f"Beverloo fit of the mean rates: C = {fit['C']:.3f}, k = {fit['k']:.2f} (d = {fit['d']:.3f})."]
    if spread:
        lines += ["", f"Each seed's own fit: C = {spread['C_mean']:.3f} ± {spread['C_sd']:.3f} (sd; "
                      f"{spread['C_range'][0]:.3f} to {spread['C_range'][1]:.3f}), k = {spread['k_mean']:.2f} ± "
                      f"{spread['k_sd']:.2f} ({spread['k_range'][0]:.2f} to {spread['k_range'][1]:.2f}).",
                  "", "| seed | " + " | ".join(f"W at D = {D:g}" for D in args.orifices) + " | C | k |",
                  "|---:|" + "---:|" * (len(args.orifices) + 2)]
        for seed, f in enumerate(fits):
            W_seed = [r["W"] for r in runs if r["seed"] == seed]
            lines.append(f"| {seed} | " + " | ".join(f"{w:.1f}" for w in W_seed) + f" | {f['C']:.3f} | {f['k']:.2f} |")
    lines += [
        "",
        "Published for spheres: C = 0.55-0.65, k = 1-2, about 1.5 (Beverloo et al. 1961; Nedderman et al. 1982). "
        "This silo is small: its diameter (12) is 1.7-3 orifices where Beverloo's law is for silos wider than "
        "about 2.5 D, and its head (about 15) only a little over its diameter; the spheres start on a loose "
        "lattice whose collapse discharges faster (before the grey line). One seed's fit moves with its "
        "realization by the spread above (its rates' noise, amplified by the fit's 5/2 power), so the small "
        "system's C and k are those of the mean rates, with the seeds' spread as their uncertainty.",
        "",
        "![discharge and fit](hopper_beverloo.png)",
    ]
    (out_dir / "hopper_beverloo.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
