"""Gradients of an ensemble mean in a settling pile: per-member reverse mode, windowed and fd, against a large ensemble.

What it measures
    side^3 spheres (default 216), R = 0.5, m = 1, dropped from a loose lattice (spacing 1.1 across,
    1.3 up, the lowest layer 0.02 above the floor, each displaced by U(-0.05, 0.05), v ~ 0.5 N(0, 1)
    with the mean removed, omega = 0) onto a floor in a box periodic across (side x 1.1 wide), g = 10;
    the lecture's law with k_n = 2e3, restitution 0.8 (gamma_n = 4.49), gamma_t = 20, mu = 0.3,
    dt = t_c / 50, float64, compiled pair kernel. Member m's draws come from numpy seed m. The
    observable is the potential energy per sphere, O = g <z> [energy], after --steps (the pile has
    settled: the table gives its kinetic energy), and the derivatives are d<O>/dmu and d<O>/dgamma_n.

    reference  the least-squares slope through runs at p (1 + d), d = -0.2, -0.1, 0.1, 0.2, of
               --ref-members members (seeds 1000, ...), common random numbers, per parameter.
    methods    `jaxrot.sensitivity.sensitivity` with --members members (seeds 0, ...): "ad" (its
               per-member spread is the horizon's measure), "windowed" (the default age), and
               "fd" (h = 0.05 p).

Run:  python benchmarks/sensitivity_pile.py            (216 spheres, 4000 steps, 1024 + 32 members)
      python benchmarks/sensitivity_pile.py --quick    (64 spheres, 1000 steps, 32 + 8 members)
Writes benchmarks/results/sensitivity_pile.{md,json} (--quick: under $TMPDIR).
"""

import argparse
import datetime
import json
import math
import os
import pathlib
import platform
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxrot  # noqa: E402
from jaxrot import ensemble, sensitivity  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
R, M, K_N, RESTITUTION, GAMMA_T, MU, G = 0.5, 1.0, 2e3, 0.8, 20.0, 0.3, 10.0
W = 100
WRT = ("mu", "gamma_n")


def pile(side, seeds):
    n = side**3
    t_c = math.pi * math.sqrt(0.5 * M / K_N)
    params = jaxrot.params_from_restitution(RESTITUTION, t_c, M, M, gamma_t=GAMMA_T, mu=MU)
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    x0 = grid * [1.1, 1.1, 1.3] + [0.55, 0.55, 0.52]
    scene = jaxrot.Scene(np.full(n, R), np.full(n, M), box=(1.1 * side, 1.1 * side, 40.0 + 1.3 * side),
                         walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], gravity=(0, 0, -G), dt=t_c / 50,
                         pair_kernel="cpu")
    members = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        v = 0.5 * rng.standard_normal((n, 3))
        members.append(scene.init(x0 + rng.uniform(-0.05, 0.05, x0.shape), v - v.mean(0), params=params))
    return scene, ensemble.stack_states(scene, members), params


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--side", type=int, default=6)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--members", type=int, default=32)
    ap.add_argument("--ref-members", type=int, default=1024)
    ap.add_argument("--out", default=None)
    ap.add_argument("--render", default=None, help="only rewrite the .md from this .json")
    args = ap.parse_args(argv)
    if args.render:
        path = pathlib.Path(args.render)
        return write_md(json.loads(path.read_text()), path.with_suffix(".md"))
    if args.quick:
        args.side, args.steps, args.members, args.ref_members = 4, 1000, 8, 32
    out_dir = pathlib.Path(args.out) if args.out else (
        pathlib.Path(tempfile.gettempdir()) / "jaxrot-bench" if args.quick else HERE / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {
        "command": " ".join(["python benchmarks/sensitivity_pile.py"] + list(sys.argv[1:] if argv is None else argv)),
        "args": vars(args),
        "machine": {"cpu_count": os.cpu_count(), "load_at_start": os.getloadavg()[0], "jax": jax.__version__,
                    "python": platform.python_version(),
                    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
    }

    scene, ref_states, params = pile(args.side, range(1000, 1000 + args.ref_members))

    def potential(s):
        return G * M * jnp.mean(s.x[:, 2])

    def kinetic(s):
        return jaxrot.energy(scene, s)["kinetic"] / scene.n

    # ---- reference ----
    t = time.perf_counter()
    runner = sensitivity._Runner(scene, ref_states, params, W, potential, None, None, None)
    k = args.steps // W
    shifts = np.array([-0.2, -0.1, 0.1, 0.2])
    reference = {}
    for name in WRT:
        j = runner.names.index(name)
        runs = {}
        for d in shifts:
            p = np.array(runner.p)
            p[j] *= 1 + d
            runs[d] = runner.trajectory(k, p, keep_states=False)[1][-1, :, runner.m]  # (B,) at the end
        h = float(runner.p[j])
        slope = sum(d * h * runs[d] for d in shifts) / float(np.sum((shifts * h) ** 2))
        reference[name] = {"value": float(slope.mean()), "se": float(slope.std(ddof=1) / math.sqrt(slope.size))}
        print(f"reference d<O>/d{name}: {reference[name]['value']:.5g} +- {reference[name]['se']:.2g}", flush=True)
    results["reference"] = reference
    results["reference_seconds"] = time.perf_counter() - t
    del runner, ref_states

    # ---- estimators ----
    scene, states, params = pile(args.side, range(args.members))
    _, ke, _ = sensitivity.ensemble_mean(scene, states, params, args.steps, kinetic, W)
    results["kinetic_per_sphere_end"] = float(ke[-1])
    sensitivity.ensemble_mean(scene, states, params, W, potential, W)  # compile
    t = time.perf_counter()
    steps, pe, pe_se = sensitivity.ensemble_mean(scene, states, params, args.steps, potential, W)
    forward = time.perf_counter() - t
    results.update(forward_seconds=forward, value=float(pe[-1]), value_se=float(pe_se[-1]),
                   value_start=float(pe[0]))
    print(f"<O> {pe[0]:.4g} at {W} steps -> {pe[-1]:.4g} +- {pe_se[-1]:.2g}; KE/N at the end {ke[-1]:.3g}; "
          f"forward {forward:.1f} s", flush=True)
    methods = []
    for method, kw in (("ad", {}), ("windowed", {}), ("fd", {"wrt": WRT, "fd_step": 0.05})):
        sensitivity.sensitivity(scene, jax.tree_util.tree_map(lambda a: a[:2], states), params, 2 * W, potential,
                                method=method, window=W, **kw)  # compile
        t = time.perf_counter()
        r = sensitivity.sensitivity(scene, states, params, args.steps, potential, method=method, window=W, **kw)
        row = {"method": method + (" (age 3)" if method == "windowed" else "") + (" (h = 0.05 p)" if method == "fd" else ""),
               "seconds": time.perf_counter() - t}
        row["cost_x_forward"] = row["seconds"] / forward
        for name in WRT:
            est, se = float(getattr(r.gradient, name)), float(getattr(r.gradient_se, name))
            ref = reference[name]
            comb = math.hypot(se, ref["se"])
            row[name] = {"estimate": est, "se": se, "bias_rel": (est - ref["value"]) / abs(ref["value"]),
                         "bias_in_se": (est - ref["value"]) / comb,
                         "pass": abs(est - ref["value"]) <= 0.1 * abs(ref["value"]) + 2 * comb}
            if r.per_member is not None and method == "ad":
                row[name]["member_spread"] = float(np.std(getattr(r.per_member, name), ddof=1))
        methods.append(row)
        print(row, flush=True)
    results["methods"] = methods
    (out_dir / "sensitivity_pile.json").write_text(json.dumps(results, indent=1, default=float))
    write_md(results, out_dir / "sensitivity_pile.md")
    print(f"wrote {out_dir / 'sensitivity_pile.md'}", flush=True)


def write_md(res, path):
    a = res["args"]
    lines = [
        "# Sensitivity of an ensemble mean in a settling pile: the final potential energy against mu and gamma_n", "",
        f"Produced by: `{res['command']}`", "",
        f"Machine: {res['machine']['cpu_count']} cores, shared (load average at start {res['machine']['load_at_start']:.1f}); "
        f"jax {res['machine']['jax']}, Python {res['machine']['python']}; {res['machine']['date']}.", "",
        f"Scene: {a['side'] ** 3} spheres dropped onto a floor (benchmarks/sensitivity_pile.py's docstring), {a['steps']} steps; "
        f"O = g <z> per sphere: {res['value_start']:.4g} after 100 steps, {res['value']:.4g} +- {res['value_se']:.2g} at the end, "
        f"where the kinetic energy per sphere is {res['kinetic_per_sphere_end']:.3g} (settled). "
        f"Reference: the least-squares slope through runs at p (1 +- 0.1), p (1 +- 0.2) of {a['ref_members']} members; "
        f"estimators: {a['members']} other members.", "",
        "| method | " + " | ".join(f"d<O>/d{n}: estimate +- SE (bias, in SE, pass)" for n in WRT) + " | member spread of AD / abs(ref) | wall s | x forward |",
        "|---|" + "---|" * len(WRT) + "---:|---:|---:|",
        "| reference | " + " | ".join(f"{res['reference'][n]['value']:.4g} +- {res['reference'][n]['se']:.2g}" for n in WRT)
        + " | | | |",
    ]
    for m in res["methods"]:
        cells = [f"{m[n]['estimate']:.4g} +- {m[n]['se']:.2g} ({m[n]['bias_rel']:+.1%}, {m[n]['bias_in_se']:+.1f}, "
                 f"{'yes' if m[n]['pass'] else 'no'}"
                 f"{', SE/abs(ref) = %.2g' % (m[n]['se'] / abs(res['reference'][n]['value'])) if m[n]['pass'] else ''})"
                 for n in WRT]
        spread = ", ".join(f"{m[n]['member_spread'] / abs(res['reference'][n]['value']):.2g}" for n in WRT
                           if "member_spread" in m[n])
        lines.append(f"| {m['method']} | " + " | ".join(cells) + f" | {spread} | {m['seconds']:.0f} | {m['cost_x_forward']:.1f} |")
    lines += ["", "'pass': within 10 % of abs(reference) plus two combined standard errors (the issue's acceptance test); "
              "a pass with a standard error near or above abs(reference) says little. 'windowed' carries aged "
              "sources through its default slow variables, the kinetic energies, which a pile coming to rest "
              "does not keep (what mu changed is in its positions).",
              f"Forward run of the {a['members']} members: {res['forward_seconds']:.1f} s (the unit of 'x forward').", ""]
    # how well the settled O can fix mu at all: fitting N members' mean to another N's observed mean
    # leaves an error of std sqrt(2 / N) in O, i.e. std sqrt(2 / N) / |dO/dmu| in mu
    std = res["value_se"] * math.sqrt(a["members"])
    slope = abs(res["reference"]["mu"]["value"])
    n_2pc = 2 * (std / (0.02 * MU * slope)) ** 2
    lines += [f"What the settled O can tell of mu: its members spread {std:.3g} (the {a['members']} members' SE times "
              f"sqrt({a['members']})), "
              f"and d<O>/dmu = {slope:.3g}, so the mean of N members fitted to another N's observed mean fixes mu "
              f"to +- {std:.3g} sqrt(2/N) / {slope:.3g}: +- {std * math.sqrt(2 / 128) / slope / MU:.0%} of mu = {MU} "
              f"with N = 128, and 2 % needs N = {n_2pc:.0f} on each side. A 2 % recovery of mu from this pile's "
              "height is a question of ensemble size, not of the gradient estimator."]
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
