"""Calibration from an ensemble-mean bulk observable: gradients (the windowed estimator) against CMA-ES.

What it measures
    The cooling gas of benchmarks/sensitivity.py (side^3 spheres, default 216, packing 0.3,
    the lecture's law with k_n = 2e3, restitution 0.8 (gamma_n = 4.49), gamma_t = 20,
    mu = 0.3, dt = t_c / 50, float64, compiled pair kernel). The data: the mean translational
    and rotational kinetic energy per sphere, at every 100 steps up to --steps, of
    --data-members members (numpy seeds 5000, 5001, ...) at the true gamma_n and mu: an
    "experiment" whose microstates the model does not know. The model: the mean of --members
    other members (seeds 0, 1, ...), the same members at every parameter value (common random
    numbers). Residuals: model mean minus data, relative, at every 100 steps; loss: their mean
    square. Both fits start from gamma_n and mu 30 % off (--start) and fit both.

    gradients  `jaxrot.calibrate.fit_ensemble_mean`: Levenberg-Marquardt in log p with the
               windowed estimate's Jacobian (`jaxrot.sensitivity`, age 3, from the first
               --gradient-members members), recomputed only when a step fails.
    CMA-ES     `cma` (in `.[bench]`, or pip install cma) on the same loss in log p, sigma0 = 0.3, its default
               population (6 in 2D), up to --budget evaluations.

    Cost unit: one forward run of the --members members over --steps (wall time measured here,
    after compilation); a windowed estimate counts as its wall time in those units.
    "Reached 2 %": the first evaluation from which on the method's current point (the accepted
    iterate; CMA-ES's best so far) has both values within 2 % of the truth. The limit of both is
    the minimiser of the noisy loss, which differs from the truth by the noise of the two
    ensembles' means: the table gives where each ended.

Run:  python benchmarks/calibrate_cooling.py              (216 spheres, 4000 steps, 128 + 256 members)
      python benchmarks/calibrate_cooling.py --quick      (64 spheres, 800 steps: a smoke test)
      python benchmarks/calibrate_cooling.py --side 10 --steps 20000 --members 48 --gradient-members 4 \
          --data-members 96 --max-iter 4 --budget 0 --name calibrate_cooling_1000
                                                          (1000 spheres, 2e4 steps, CMA-ES on the gradient
                                                           fit's budget; about 40 minutes)
Writes benchmarks/results/calibrate_cooling.{md,json} (--name: NAME.{md,json}; --quick: under $TMPDIR).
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

from jaxrot import calibrate, sensitivity  # noqa: E402
from jaxrot.errors import SimulationError  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import sensitivity as gas_bench  # noqa: E402  (the same gas)

W = 100


def reached(trace, key, tol=0.02):
    """The `key` (cost, evaluation) of the first row from which every row's error is within tol, or None."""
    out = [i for i, row in enumerate(trace) if row["error"] > tol]
    last = out[-1] if out else -1
    return None if last == len(trace) - 1 else trace[last + 1][key]


def reached_text(trace, key):
    """`reached` for a table: 'not within the budget', or the value, marked where it is the run's last row."""
    x = reached(trace, key)
    if x is None:
        return "not within the budget"
    return f"{x:.1f}" + (" (its last evaluation)" if x == trace[-1][key] else "")


def fit_trace(fit, forward, error):
    """The gradient fit's evaluations in units of the forward run `forward` [s]: rows (kind, cost so far,
    params, loss, error(params) of the accepted iterate, i.e. the lowest loss so far), and the total cost."""
    cost, trace, current, best_loss = 0.0, [], fit.history[0]["params"], math.inf
    for h in fit.history:
        cost += h["seconds"] / forward
        if h["kind"] == "forward" and h["loss"] < best_loss:  # accepted (or the first)
            best_loss, current = h["loss"], h["params"]
        trace.append({"kind": h["kind"], "cost": cost, "params": h["params"], "loss": h.get("loss"),
                      "error": error(current)})
    return trace, cost


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--side", type=int, default=6)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--members", type=int, default=128)
    ap.add_argument("--gradient-members", type=int, default=16)
    ap.add_argument("--data-members", type=int, default=256)
    ap.add_argument("--start", type=float, nargs=2, default=[1.3, 0.7], help="guess / truth for gamma_n and mu")
    ap.add_argument("--budget", type=int, default=120, help="CMA-ES evaluations at most (0: the gradient fit's total cost, rounded up)")
    ap.add_argument("--max-iter", type=int, default=12, help="Levenberg-Marquardt steps at most")
    ap.add_argument("--name", default="calibrate_cooling", help="the results' file name (no suffix)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--render", metavar="JSON", help="rewrite the .md beside a results JSON, running nothing")
    ap.add_argument("--cma-from", metavar="JSON", help="take CMA-ES's run from this earlier results JSON (same "
                                                       "arguments) instead of running it again")
    args = ap.parse_args(argv)
    if args.budget < 0:
        ap.error(f"--budget {args.budget}: give a number of evaluations > 0, or 0 for the gradient fit's cost")
    if args.quick:
        args.side, args.steps, args.members, args.gradient_members, args.data_members, args.budget = 4, 800, 16, 8, 16, 30
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.render:
        path = pathlib.Path(args.render)
        return write_md(json.loads(path.read_text()), path.with_suffix(".md"))
    out_dir = pathlib.Path(args.out) if args.out else (
        pathlib.Path(tempfile.gettempdir()) / "jaxrot-bench" if args.quick else HERE / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    scene, data_states, params = gas_bench.gas(args.side, range(5000, 5000 + args.data_members))
    _, states, _ = gas_bench.gas(args.side, range(args.members))
    n = scene.n
    inertia = jnp.asarray(np.asarray(scene.inertia))[:, None]

    def energies(s):
        return jnp.stack([0.5 * gas_bench.M * jnp.sum(s.v**2), 0.5 * jnp.sum(inertia * s.omega**2)]) / n

    truth = {"gamma_n": float(params.gamma_n), "mu": float(params.mu)}
    age = 3
    guess = {k: f * truth[k] for k, f in zip(truth, args.start)}
    names = tuple(truth)
    steps, target, target_se = sensitivity.ensemble_mean(scene, data_states, params, args.steps, energies, W)
    del data_states
    gradient_states = jax.tree_util.tree_map(lambda a: a[:args.gradient_members], states)

    # the cost unit: one forward run of the model members (compiled first)
    sensitivity.ensemble_mean(scene, states, params, W, energies, W)
    t = time.perf_counter()
    sensitivity.ensemble_mean(scene, states, params, args.steps, energies, W)
    forward = time.perf_counter() - t
    print(f"forward run of {args.members} members x {args.steps} steps: {forward:.1f} s", flush=True)

    def error(p):
        return max(abs(p[k] / truth[k] - 1) for k in names)

    # ---- gradients ----
    sensitivity.sensitivity(scene, gradient_states, params, 2 * W, energies, method="windowed", window=W)  # compile
    t = time.perf_counter()
    # the data's standard error goes in: the fit stops at the two means' noise and says its standard errors
    fit = calibrate.fit_ensemble_mean(scene, states, params, args.steps, energies, target, guess, window=W,
                                      gradient_states=gradient_states, age=age, max_iter=args.max_iter,
                                      target_se=target_se)
    ours_seconds = time.perf_counter() - t
    trace, cost = fit_trace(fit, forward, error)
    ours = {"params": fit.params, "error": error(fit.params), "loss": fit.loss, "reason": fit.reason,
            "forward_runs": fit.forward_runs, "jacobians": fit.jacobians, "cost": cost, "reached_2pct": reached(trace, "cost"),
            "params_se": fit.params_se,
            "jacobian_cost": [h["seconds"] / forward for h in fit.history if h["kind"] == "jacobian"],
            "seconds": ours_seconds, "trace": trace}
    print(f"gradients: {fit.params} (error {ours['error']:.2%}), {fit.forward_runs} forward runs + "
          f"{fit.jacobians} Jacobians = {cost:.1f} forward runs; reached 2 % after {ours['reached_2pct']}", flush=True)

    # ---- CMA-ES ----
    if args.cma_from:
        earlier = json.loads(pathlib.Path(args.cma_from).read_text())
        baseline = dict(earlier["cma"])  # where it was run: kept through further --cma-from runs
        baseline.setdefault("taken_from", f"the run of {earlier['machine']['date']} ({args.cma_from})")
        args.budget = earlier["args"]["budget"]
    else:
        baseline = run_cma(args, scene, states, params, target, energies, guess, names, error, forward, cost)
    results = {
        "command": " ".join(["python benchmarks/calibrate_cooling.py"] + list(sys.argv[1:] if argv is None else argv)),
        "args": vars(args), "truth": truth, "guess": guess, "forward_seconds": forward,
        "target_rel_se": np.atleast_1d((target_se / np.abs(target)).max(axis=0)).tolist(),
        "machine": {"cpu_count": os.cpu_count(), "load_at_start": os.getloadavg()[0], "jax": jax.__version__,
                    "python": platform.python_version(),
                    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
        "gradients": ours, "cma": baseline,
    }
    results["age"] = age
    (out_dir / f"{args.name}.json").write_text(json.dumps(results, indent=1, default=float))
    write_md(results, out_dir / f"{args.name}.md")
    print(f"wrote {out_dir / args.name}.md", flush=True)


def run_cma(args, scene, states, params, target, energies, guess, names, error, forward, cost):
    """CMA-ES on the same loss from the same guess, each evaluation one forward run of the model members."""
    import cma

    evals, best, cma_trace = 0, (math.inf, None), []

    def loss_of(u):
        nonlocal evals, best
        p = {k: float(math.exp(ui)) for k, ui in zip(names, u)}
        try:
            _, mean, _ = sensitivity.ensemble_mean(scene, states, calibrate.replace_params(p, params), args.steps,
                                                   energies, W)
            loss = float(np.mean(((mean - target) / np.abs(target)) ** 2))
        except (SimulationError, ValueError):  # a flag raised, or the law refused the values: as the gradient fit
            loss = math.inf
        evals += 1
        if loss < best[0]:
            best = (loss, p)
        cma_trace.append({"evaluation": evals, "params": p, "loss": loss, "best": best[1],
                     "error": math.inf if best[1] is None else error(best[1])})
        return loss

    if args.budget == 0:  # the same budget as the gradient fit
        args.budget = math.ceil(cost)
    t = time.perf_counter()
    es = cma.CMAEvolutionStrategy([math.log(guess[k]) for k in names], 0.3, {"seed": 1, "verbose": -9})
    while evals < args.budget and not es.stop():
        xs, losses = es.ask(), []
        for x in xs:
            if evals == args.budget:  # the budget ends within a generation: its best so far stands
                break
            losses.append(loss_of(x))
        if len(losses) == len(xs):
            es.tell(xs, losses)
    cma_seconds = time.perf_counter() - t
    reached_cma = reached(cma_trace, "evaluation")
    baseline = {"params": best[1], "error": error(best[1]), "loss": best[0], "evaluations": evals,
                "reached_2pct": reached_cma, "seconds": cma_seconds, "cost": cma_seconds / forward,
                "trace": cma_trace}
    print(f"CMA-ES: {best[1]} (error {baseline['error']:.2%}), {evals} evaluations; reached 2 % after "
          f"{reached_cma}", flush=True)
    return baseline


def write_md(res, path):
    a, g, c = res["args"], res["gradients"], res["cma"]
    names = tuple(res["truth"])
    fmt = lambda p: ", ".join(f"{k} = {v:.4g}" for k, v in p.items())  # noqa: E731
    se = res["target_rel_se"]
    title = "Calibration from an ensemble-mean cooling curve: gradients against CMA-ES"
    scene = (f"A periodic cooling gas of {a['side'] ** 3} spheres (benchmarks/sensitivity.py's scene), {a['steps']} steps. "
             f"Data: the mean translational and rotational kinetic energy per sphere every 100 steps of {a['data_members']} "
             f"members at the truth ({fmt(res['truth'])}; their means' relative standard error at most "
             f"{se[0]:.1%} and {se[1]:.1%}). Model: the mean of {a['members']} other "
             f"members (common random numbers). Both methods fit gamma_n and mu from {fmt(res['guess'])} "
             f"({max(abs(res['guess'][k] / res['truth'][k] - 1) for k in names):.0%} off) to the same loss "
             "(mean squared relative residual).")
    jacobian = f"windowed Jacobian from {a['gradient_members']} members"
    lines = [
        f"# {title}", "",
        f"Produced by: `{res['command']}`", "",
        f"Machine: {res['machine']['cpu_count']} cores, shared (load average at start {res['machine']['load_at_start']:.1f}); "
        f"jax {res['machine']['jax']}, Python {res['machine']['python']}; {res['machine']['date']}.", "",
        scene, "",
        f"Cost unit: one forward run of the {a['members']} model members over {a['steps']} steps "
        f"({res['forward_seconds']:.1f} s here, after compilation).", "",
        "| method | result | max error vs truth | cost to reach 2 % [forward runs] | total cost [forward runs] | what it ran |",
        "|---|---|---:|---:|---:|---|",
        f"| gradients (`fit_ensemble_mean`, {jacobian}) | {fmt(g['params'])}"
        + ("" if "params_se" not in g else " (standard errors " + ", ".join(
            f"{v:.2g}" for v in g["params_se"].values()) + ")") + " | "
        f"{g['error']:.2%} | {reached_text(g['trace'], 'cost')} | {g['cost']:.1f} | {g['forward_runs']} forward runs, "
        f"{g['jacobians']} Jacobian(s) of {', '.join(f'{x:.1f}' for x in g['jacobian_cost'])} forward runs each; "
        f"stopped: {g['reason']} |",
        f"| CMA-ES (`cma`, sigma0 0.3) | {fmt(c['params'])} | {c['error']:.2%} | {reached_text(c['trace'], 'evaluation')} | "
        f"{c['evaluations']} | {c['evaluations']} evaluations (budget {a['budget']}), {c['seconds']:.0f} s |",
        "",
        "CMA-ES's cost is its evaluations, each one forward run of the model members (counted, not timed); the "
        "gradient fit's is timed, its Jacobians in units of the forward run measured before it. 'Reach 2 %': the first point from which on the "
        "method's current estimate (the accepted iterate; CMA-ES's best so far) has "
        + ("both values" if len(names) > 1 else "its value") + " within 2 % of the truth."
        + ("" if "params_se" not in g else " The gradient fit is given the data's standard errors (target_se): it "
           "stops ('noise') once a step is within the two means' noise, and its standard errors are that noise's.")
        + ("" if "taken_from" not in c else f" CMA-ES's run is taken from {c['taken_from']} (--cma-from): the "
           "same data, model members and loss, not run again."),
        "",
        "## The gradient fit, evaluation by evaluation", "",
        "| kind | cost so far | " + " | ".join(names) + " | loss | max error of the current iterate |",
        "|---|---:|" + "---:|" * len(names) + "---:|---:|",
    ]
    for t in g["trace"]:
        loss = "" if t["loss"] is None else f"{t['loss']:.3g}"
        lines.append(f"| {t['kind']} | {t['cost']:.1f} | " + " | ".join(f"{t['params'][k]:.4g}" for k in names)
                     + f" | {loss} | {t['error']:.2%} |")
    # CMA-ES by generation (its default population in 2D is 6): the max error of its best so far
    by_generation = [row for row in c["trace"] if row["evaluation"] % 6 == 0 or row is c["trace"][-1]]
    lines += ["", "CMA-ES's best so far, max error vs truth, after evaluation: "
              + ", ".join(f"{row['evaluation']}: {row['error']:.1%}" for row in by_generation) + "."]
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
