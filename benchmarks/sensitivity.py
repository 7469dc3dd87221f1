"""Gradients of an ensemble mean in a chaotic cooling gas: the gradient horizon, and each estimator's bias and error.

What it measures
    A periodic granular gas cooling by its collisions (the lecture's law,
    `jaxrot.sensitivity`'s target case): side^3 spheres (default 6^3 = 216),
    R = 0.5, m = 1, on a cubic lattice at packing fraction 0.3, each
    displaced by U(-0.05, 0.05) per axis; v ~ N(0, 1) per component (the
    mean removed), omega = 0; k_n = 2e3, restitution 0.8
    (`params_from_restitution`, t_c = pi sqrt(m_eff / k_n)), gamma_t = 20,
    mu = 0.3; dt = t_c / 50; compiled pair kernel (`pair_kernel="cpu"`), float64.
    Member m's displacements and velocities come from numpy seed m. The
    observable is the translational kinetic energy per sphere of the final
    state, O = KE / N, and the derivative is d<O>/dmu.

    reference  d<O>/dmu of the mean of --ref-members members (seeds 1000, 1001, ...),
               common random numbers, from runs at mu (1 + d) for d = -2s, -s, s, 2s
               (s = --ref-step): the central differences at h = s mu and 2 s mu, and the
               least-squares slope through the four (each member's, then their mean: its
               standard error is sqrt(5) below the central difference's at h = s mu
               once the runs decorrelate), at every window boundary up to --steps.
    horizon    `gradient_horizon` on the --members estimator members (seeds 0, 1, ...):
               per-member reverse-mode gradients at 1, 2, 4, ... windows and at --steps,
               their spread, against the finite difference of the same members' mean.
    methods    `sensitivity(method=...)` with the same --members members:
               ad (the horizon's last row: the same computation), windowed for each
               --windows W, --link-growth tau and --ages A (links of W steps for tau = 0,
               else of W (1 + t / tau) steps, lengthening as the gas cools), fd (relative step --fd-step). Bias = estimate - reference
               (the least-squares slope), in units of the combined standard error and
               relative to the reference.
    cost       wall seconds, and as a multiple of one forward run of the --members
               members over --steps (measured after compilation; compilation excluded).

Run:  python benchmarks/sensitivity.py                   (216 spheres, 4000 steps, 128 + 32 members)
      python benchmarks/sensitivity.py --steps 20000     (the longer horizon)
      python benchmarks/sensitivity.py --quick           (64 spheres, 400 steps, 16 + 8 members: a smoke test)
Writes benchmarks/results/sensitivity.{md,json} (--quick: under $TMPDIR); the json is rewritten after each part.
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
import numpy as np  # noqa: E402

import jaxrot  # noqa: E402
from jaxrot import ensemble, sensitivity  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
R, M, K_N, RESTITUTION, GAMMA_T, MU, PACKING = 0.5, 1.0, 2e3, 0.8, 20.0, 0.3, 0.3


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--side", type=int, default=6, help="spheres per lattice side (N = side^3)")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--members", type=int, default=32, help="members of the estimators")
    ap.add_argument("--ref-members", type=int, default=128)
    ap.add_argument("--ref-step", type=float, default=0.1, help="relative step s of the reference (runs at +-s, +-2s)")
    ap.add_argument("--fd-step", type=float, default=0.05, help="relative FD step of the fd estimator")
    ap.add_argument("--windows", type=int, nargs="+", default=[100], help="W of the windowed estimator")
    ap.add_argument("--ages", type=int, nargs="+", default=[1, 2], help="ages A [links] of the windowed estimator")
    ap.add_argument("--link-growth", type=float, nargs="+", default=[0.0],
                    help="tau [steps]: links of W (1 + t / tau) steps (rounded to windows), as collisions slow in a "
                         "cooling gas; 0: links of W")
    ap.add_argument("--unit", type=int, default=100, help="the window of ad, fd and the reference")
    ap.add_argument("--no-horizon", action="store_true", help="skip the diagnostic and the ad method (long horizons)")
    ap.add_argument("--out", default=None, help="folder for the results (default benchmarks/results)")
    ap.add_argument("--render", default=None, help="only rewrite the .md from this .json")
    args = ap.parse_args(argv)
    if args.quick:
        args.side, args.steps, args.members, args.ref_members, args.windows, args.unit = 4, 400, 8, 16, [100], 100
    for w in args.windows:
        if w % args.unit:
            ap.error(f"--windows {w} is not a multiple of --unit {args.unit}")
    return args


def gas(side, seeds):
    """The scene and the batched member states (one per seed)."""
    n = side**3
    t_c = math.pi * math.sqrt(0.5 * M / K_N)
    params = jaxrot.params_from_restitution(RESTITUTION, t_c, M, M, gamma_t=GAMMA_T, mu=MU)
    spacing = (math.pi / 6 / PACKING) ** (1 / 3)
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x0 = (grid + 0.5) * spacing
    scene = jaxrot.Scene(np.full(n, R), np.full(n, M), box=side * spacing, dt=t_c / 50, pair_kernel="cpu")
    members = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        v = rng.standard_normal((n, 3))
        v -= v.mean(axis=0)
        members.append(scene.init(x0 + rng.uniform(-0.05, 0.05, x0.shape), v, params=params))
    return scene, ensemble.stack_states(scene, members), params


def forward_seconds(scene, states, params, n_steps, unit, observable):
    """Seconds of one forward run of the members over n_steps (compiled first)."""
    runner = sensitivity._Runner(scene, states, params, unit, observable, None, None, None)
    runner.trajectory(1, keep_states=False)
    t = time.perf_counter()
    runner.trajectory(n_steps // unit, keep_states=False)
    return time.perf_counter() - t


def timed(fn, *a, **kw):
    fn(*a, **kw)  # compile (a short call would compile the same programs; the full one is simplest)
    t = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t


def main(argv=None):
    args = parse_args(argv)
    if args.render:
        path = pathlib.Path(args.render)
        write_md(json.loads(path.read_text()), path.with_suffix(".md"))
        return
    out_dir = pathlib.Path(args.out) if args.out else (
        pathlib.Path(tempfile.gettempdir()) / "jaxrot-bench" if args.quick else HERE / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = "sensitivity" if args.steps == 4000 or args.quick else f"sensitivity_{args.steps}"
    results = {
        "command": " ".join(["python benchmarks/sensitivity.py"] + list(sys.argv[1:] if argv is None else argv)),
        "args": vars(args),
        "machine": {"cpu_count": os.cpu_count(), "load_at_start": os.getloadavg()[0], "jax": jax.__version__,
                    "backend": jax.default_backend(), "python": platform.python_version(),
                    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
    }

    def save():
        (out_dir / f"{stem}.json").write_text(json.dumps(results, indent=1, default=float))

    n = args.side**3
    observable_of = {}

    def observable(scene):
        if id(scene) not in observable_of:
            observable_of[id(scene)] = (scene, lambda s: jaxrot.energy(scene, s)["kinetic"] / scene.n)
        return observable_of[id(scene)][1]

    # ---- reference: finite difference of a large ensemble's mean ----
    scene, ref_states, params = gas(args.side, range(1000, 1000 + args.ref_members))
    obs = observable(scene)
    results["scene"] = {"spheres": n, "box": float(scene.box[0]), "dt": scene.dt, "mu": MU, "gamma_t": GAMMA_T,
                        "k_n": K_N, "gamma_n": float(params.gamma_n), "restitution": RESTITUTION,
                        "neighbour_capacity": int(ref_states.neighbors.idx.shape[-1])}
    t = time.perf_counter()
    runner = sensitivity._Runner(scene, ref_states, params, args.unit, obs, None, None, None)
    c = runner.m  # the observable's row of f
    shifts = np.array([-2, -1, 1, 2]) * args.ref_step
    runs = {}
    for d in shifts:
        e = np.zeros_like(runner.p)
        e[runner.names.index("mu")] = d * MU
        runs[d] = runner.trajectory(args.steps // args.unit, runner.p + e, keep_states=False)[1][1:, :, c]  # (K, B)
    h = args.ref_step * MU
    per_member = {
        f"FD h={args.ref_step:g} mu": (runs[shifts[2]] - runs[shifts[1]]) / (2 * h),
        f"FD h={2 * args.ref_step:g} mu": (runs[shifts[3]] - runs[shifts[0]]) / (4 * h),
        f"fit +-{args.ref_step:g}, +-{2 * args.ref_step:g} mu": sum(d * MU * runs[d] for d in shifts)
        / float(np.sum((shifts * MU) ** 2)),
    }
    steps_k = (args.unit * np.arange(1, args.steps // args.unit + 1)).tolist()
    reference = {}
    for label, q in reversed(list(per_member.items())):  # the fit first: the one the estimators are held to
        reference[label] = {"steps": steps_k, "fd": q.mean(axis=1).tolist(),
                            "fd_se": (q.std(axis=1, ddof=1) / math.sqrt(q.shape[1])).tolist()}
        print(f"reference {label}: {reference[label]['fd'][-1]:.5g} +- {reference[label]['fd_se'][-1]:.2g}", flush=True)
    results["reference"] = reference
    results["reference_seconds"] = time.perf_counter() - t
    save()
    del runner
    del ref_states
    ref = next(iter(reference.values()))
    ref_steps = np.array(ref["steps"])

    def ref_at(step):
        i = int(np.flatnonzero(ref_steps == step)[0])
        return ref["fd"][i], ref["fd_se"][i]

    # ---- the estimators' members ----
    scene, states, params = gas(args.side, range(args.members))
    obs = observable(scene)
    fwd = forward_seconds(scene, states, params, args.steps, args.unit, obs)
    results["forward_seconds"] = fwd
    print(f"forward run of {args.members} members x {args.steps} steps: {fwd:.1f} s", flush=True)

    # ---- the diagnostic ----
    hz = None
    if args.no_horizon:
        results["horizon"] = None
    t = time.perf_counter()
    if not args.no_horizon:
        hz = sensitivity.gradient_horizon(scene, states, params, args.steps, obs, wrt="mu", window=args.unit,
                                          fd_step=args.fd_step)
        seconds = time.perf_counter() - t  # includes compiling the window's reverse pass
        results["horizon"] = {"horizon_steps": hz.horizon, "steps": hz.steps.tolist(), "ad_mean": hz.ad_mean.tolist(),
                              "ad_std": hz.ad_std.tolist(), "ad_se": hz.ad_se.tolist(), "fd": hz.fd.tolist(),
                              "fd_se": hz.fd_se.tolist(), "value": hz.value.tolist(), "seconds": seconds,
                              "reference": [ref_at(int(s)) for s in hz.steps]}
        print(hz, flush=True)
        save()

    # ---- the estimators ----
    methods = []

    def record(label, r, seconds):
        est, se = r.gradient.mu, r.gradient_se.mu
        ref_fd, ref_se = ref_at(args.steps)
        row = {"method": label, "estimate": est, "se": se, "seconds": seconds, "cost_x_forward": seconds / fwd,
               "bias": est - ref_fd, "bias_in_se": (est - ref_fd) / math.hypot(se, ref_se),
               "bias_rel": (est - ref_fd) / abs(ref_fd),
               "within_10pct_plus_2se": abs(est - ref_fd) <= 0.1 * abs(ref_fd) + 2 * math.hypot(se, ref_se)}
        if r.method != "ad":
            row["at_steps"] = {"steps": r.steps.tolist(), "estimate": r.gradient_at_steps["mu"].tolist(),
                               "se": r.gradient_se_at_steps["mu"].tolist()}
        methods.append(row)
        results["methods"] = methods
        save()
        print(f"{label}: {est:.5g} +- {se:.2g} (reference {ref_fd:.5g} +- {ref_se:.2g}), {seconds:.0f} s = "
              f"{seconds / fwd:.1f} forward runs", flush=True)

    if hz is not None:
        ad_row = {"method": "ad", "estimate": hz.ad_mean[-1], "se": hz.ad_se[-1]}
        ref_fd, ref_se = ref_at(args.steps)
        ad_row.update(bias=ad_row["estimate"] - ref_fd, bias_in_se=(ad_row["estimate"] - ref_fd) / math.hypot(ad_row["se"], ref_se),
                      bias_rel=(ad_row["estimate"] - ref_fd) / abs(ref_fd),
                      within_10pct_plus_2se=abs(ad_row["estimate"] - ref_fd) <= 0.1 * abs(ref_fd) + 2 * math.hypot(ad_row["se"], ref_se))
        t = time.perf_counter()
        sensitivity.sensitivity(scene, states, params, args.steps, obs, method="ad", window=args.unit)
        ad_row["seconds"] = time.perf_counter() - t
        ad_row["cost_x_forward"] = ad_row["seconds"] / fwd
        methods.append(ad_row)
        print(f"ad: {ad_row['estimate']:.5g} +- {ad_row['se']:.2g}, {ad_row['seconds']:.0f} s", flush=True)

    r, sec = timed(sensitivity.sensitivity, scene, states, params, args.steps, obs, method="fd", window=args.unit,
                 wrt="mu", fd_step=args.fd_step)
    record(f"fd (h = {args.fd_step} mu)", r, sec)
    for w in args.windows:
        for growth in args.link_growth:
            ends, t_end = [], 0
            while t_end < args.steps:
                length = w * max(1, round(1 + t_end / growth)) if growth else w
                t_end = min(args.steps, t_end + length)
                ends.append(t_end)
            if len(ends) > 1 and ends[-1] - ends[-2] < w:  # keep whole windows
                ends.pop(-2)
            for age in args.ages:
                t = time.perf_counter()
                r = sensitivity.sensitivity(scene, states, params, args.steps, obs, method="windowed",
                                            window=args.unit, links=ends, age=age)
                label = f"windowed W={w} A={age}" + (f", links W (1 + t/{growth:g})" if growth else "")
                record(label, r, time.perf_counter() - t)
                methods[-1]["links"] = ends
                save()
    write_md(results, out_dir / f"{stem}.md")
    print(f"wrote {out_dir / stem}.md", flush=True)


def write_md(res, path):
    a, sc = res["args"], res["scene"]
    lines = [
        "# Sensitivity of an ensemble mean in a cooling gas: gradient horizon and estimators", "",
        f"Produced by: `{res['command']}`", "",
        f"Machine: {res['machine']['cpu_count']} cores, shared (load average at start {res['machine']['load_at_start']:.1f}); "
        f"jax {res['machine']['jax']} ({res['machine']['backend']}), Python {res['machine']['python']}; {res['machine']['date']}.", "",
        f"Scene: {sc['spheres']} spheres, R = 0.5, m = 1, periodic box {sc['box']:.4f} (packing 0.3, lattice start "
        f"displaced by U(-0.05, 0.05)), v ~ N(0, 1), omega = 0; k_n = {sc['k_n']:g}, e = {sc['restitution']} "
        f"(gamma_n = {sc['gamma_n']:.4g}), gamma_t = {sc['gamma_t']}, mu = {sc['mu']}, dt = t_c/50 = {sc['dt']:.4g}; "
        f"float64, pair_kernel = \"cpu\", neighbour capacity {sc['neighbour_capacity']}. "
        f"Observable O = KE/N (translational) of the final state; derivative d<O>/dmu.", "",
        f"Reference: d<O>/dmu of the mean of {a['ref_members']} members (seeds 1000..{999 + a['ref_members']}), common "
        f"random numbers, from runs at mu (1 + d), d = +-{a['ref_step']:g}, +-{2 * a['ref_step']:g}: the central differences "
        "at both steps and the least-squares slope through the four runs (each member's, then their mean); the estimators "
        f"are held to the slope. Estimators: {a['members']} other members (seeds 0..{a['members'] - 1}).", "",
        "## Reference (the large ensemble's mean: central differences and the least-squares slope)", "",
        "| steps | " + " | ".join(res["reference"]) + " |",
        "|---:|" + "---:|" * len(res["reference"]),
    ]
    refs = list(res["reference"].values())
    steps = refs[0]["steps"]
    show = [i for i, s in enumerate(steps) if s <= 1000 or s in (1600, 2000, 3200, 4000, 8000, 10000, 16000, 20000)
            or i == len(steps) - 1]
    hz = res.get("horizon")
    for i in show:
        lines.append(f"| {steps[i]} | " + " | ".join(f"{r['fd'][i]:.4g} +- {r['fd_se'][i]:.2g}" for r in refs) + " |")
    if hz:
        lines += ["", f"## Gradient horizon ({a['members']} members, per-member reverse mode against FD, h = {a['fd_step']} mu)", "",
                  f"Horizon (averaged AD usable: its SE at most twice that of the same members' FD, and agreeing with it within 2 SE): "
                  f"**{hz['horizon_steps']} steps**.", "",
                  "| steps | <O> | mean AD | member spread | SE of mean | FD (same members) | FD SE | reference FD | spread/abs(ref) |",
                  "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for i, s in enumerate(hz["steps"]):
            rf, rse = hz["reference"][i]
            lines.append(f"| {s} | {hz['value'][i]:.4g} | {hz['ad_mean'][i]:.4g} | {hz['ad_std'][i]:.3g} | {hz['ad_se'][i]:.3g} | "
                         f"{hz['fd'][i]:.4g} | {hz['fd_se'][i]:.2g} | {rf:.4g} +- {rse:.2g} | {hz['ad_std'][i] / abs(rf):.3g} |")
    if res.get("methods"):
        lines += ["", f"## Estimators at {a['steps']} steps ({a['members']} members) against each reference", "",
                  "Bias = estimate - reference; 'pass' = within 10% of abs(reference) plus 2 combined standard errors "
                  "(the issue's acceptance test).", "",
                  "| method | estimate | SE | SE/abs(ref) | " + " | ".join(
                      f"vs {h} ({r['fd'][-1]:.4g} +- {r['fd_se'][-1]:.2g}): bias/abs(ref), bias/SE, pass"
                      for h, r in res["reference"].items()) + " | wall s | x forward |",
                  "|---|---:|---:|---:|" + "---|" * len(refs) + "---:|---:|"]
        for m in res["methods"]:
            cells = []
            for r in refs:
                rf, rse = r["fd"][-1], r["fd_se"][-1]
                bias, comb = m["estimate"] - rf, math.hypot(m["se"], rse)
                ok = abs(bias) <= 0.1 * abs(rf) + 2 * comb
                cells.append(f"{bias / abs(rf):+.3f}, {bias / comb:+.2f}, {'yes' if ok else 'no'}")
            lines.append(f"| {m['method']} | {m['estimate']:.5g} | {m['se']:.2g} | {m['se'] / abs(refs[0]['fd'][-1]):.3g} | "
                         + " | ".join(cells)
                         + f" | {m['seconds']:.0f} | {m['cost_x_forward']:.1f} |")
        lines += ["", f"Forward run of {a['members']} members x {a['steps']} steps: {res['forward_seconds']:.1f} s "
                  "(the unit of 'x forward'; compilation excluded, except a windowed run's first window length).", "",
                  "### Windowed and fd estimates along the run (against the references)", "",
                  f"In brackets: (estimate - {next(iter(res['reference']))}) / abs(it).", "",
                  "| steps | " + " | ".join(f"ref {h}" for h in res["reference"]) + " | "
                  + " | ".join(m["method"] for m in res["methods"] if "at_steps" in m) + " |",
                  "|---:|" + "---:|" * (len(refs) + sum("at_steps" in m for m in res["methods"]))]
        for i in show:
            s = steps[i]
            cells = []
            for m in res["methods"]:
                if "at_steps" not in m:
                    continue
                st = m["at_steps"]["steps"]
                if s in st:
                    est, se, rf = m["at_steps"]["estimate"][st.index(s)], m["at_steps"]["se"][st.index(s)], refs[0]["fd"][i]
                    cells.append(f"{est:.4g} +- {se:.2g} ({(est - rf) / abs(rf):+.0%})")
                else:
                    cells.append("")
            lines.append(f"| {s} | " + " | ".join(f"{r['fd'][i]:.4g} +- {r['fd_se'][i]:.2g}" for r in refs) + " | "
                         + " | ".join(cells) + " |")
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
