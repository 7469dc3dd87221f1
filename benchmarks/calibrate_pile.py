"""Calibration of mu from the settled height of a pile: gradients (finite differences of the ensemble mean) against gradient-free Brent.

What it measures
    The settling pile of benchmarks/sensitivity_pile.py (side^3 spheres, default 216, dropped onto
    a floor, the lecture's law with k_n = 2e3, restitution 0.8, gamma_t = 20, mu = 0.3,
    dt = t_c / 50, float64, compiled pair kernel). The data: the mean potential energy per
    sphere O = g <z> after --steps (settled) of --data-members members (numpy seeds 5000, ...)
    at the true mu: an "experiment" whose microstates the model does not know. The model: the
    mean of --members other members (seeds 0, ...), the same members at every mu (common random
    numbers). Residual: (model mean - data) / data; loss: its square. Both fits start from mu
    30 % off (--start) and fit mu alone (gamma_n is barely seen by the settled height:
    benchmarks/results/sensitivity_pile.md).

    gradients  `jaxrot.calibrate.fit_ensemble_mean(method="fd")`: Levenberg-Marquardt in log mu
               with the Jacobian a central difference (h = 0.05 mu) of the first
               --gradient-members members' mean: past the pile's gradient horizon the members'
               reverse-mode gradients are noise, and the windowed estimate's slow variables
               (the kinetic energies) do not carry what mu does to a pile at rest.
    Brent      `scipy.optimize.minimize_scalar(method="bounded")` on the same loss in log mu over
               the guess's [1/2, 2]: in one dimension the strongest gradient-free baseline we know
               (CMA-ES, which the cooling gas's benchmark uses, is made for two or more).
               Given --budget evaluations (0: the gradient fit's total cost, rounded up).

    Cost unit: one forward run of the --members members (wall time measured here, after
    compilation); the Jacobian counts as its wall time in those units. "Reached 2 %": the first
    evaluation from which on the method's current point (the accepted iterate; Brent's best so
    far) stays within 2 % of the truth. Both methods'
    limit is the minimiser of the loss, which differs from the truth by the two ensembles' noise:
    the members' spread of O over sqrt(N) on each side, divided by d<O>/dmu (the table says how
    much that is here).

Run:  python benchmarks/calibrate_pile.py            (216 spheres, 4000 steps, 512 + 512 members; about 45 minutes)
      python benchmarks/calibrate_pile.py --quick    (64 spheres, 1000 steps, 32 + 32 members: a smoke test)
Writes benchmarks/results/calibrate_pile.{md,json} (--quick: under $TMPDIR).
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

from jaxrot import calibrate, sensitivity  # noqa: E402
from jaxrot.errors import SimulationError  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import sensitivity_pile as pile_bench  # noqa: E402  (the same pile)
from calibrate_cooling import fit_trace, reached, reached_text  # noqa: E402  (the same accounting)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--side", type=int, default=6)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--members", type=int, default=512)
    ap.add_argument("--gradient-members", type=int, default=128)
    ap.add_argument("--data-members", type=int, default=512)
    ap.add_argument("--start", type=float, default=0.7, help="guess / truth for mu")
    ap.add_argument("--budget", type=int, default=0, help="Brent's evaluations at most (0: the gradient fit's cost, rounded up)")
    ap.add_argument("--max-iter", type=int, default=6, help="Levenberg-Marquardt steps at most")
    ap.add_argument("--out", default=None)
    ap.add_argument("--render", metavar="JSON", help="rewrite the .md beside a results JSON, running nothing")
    ap.add_argument("--brent-from", metavar="JSON", help="take Brent's run from this earlier results JSON (same "
                                                         "arguments) instead of running it again")
    args = ap.parse_args(argv)
    if args.budget < 0:
        ap.error(f"--budget {args.budget}: give a number of evaluations > 0, or 0 for the gradient fit's cost")
    if args.quick:
        args.side, args.steps, args.members, args.gradient_members, args.data_members = 4, 1000, 32, 16, 32
    return args


class Budget(Exception):
    """Brent's evaluations ran out."""


def main(argv=None):
    args = parse_args(argv)
    if args.render:
        path = pathlib.Path(args.render)
        return write_md(json.loads(path.read_text()), path.with_suffix(".md"))
    out_dir = pathlib.Path(args.out) if args.out else (
        pathlib.Path(tempfile.gettempdir()) / "jaxrot-bench" if args.quick else HERE / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    g = pile_bench.G * pile_bench.M

    def height(s):  # O = g <z> per sphere [energy]
        return g * jnp.mean(s.x[:, 2])

    scene, data_states, params = pile_bench.pile(args.side, range(5000, 5000 + args.data_members))
    _, states, _ = pile_bench.pile(args.side, range(args.members))
    truth = float(params.mu)
    guess = args.start * truth
    n = args.steps  # one window: the settled height alone is fitted
    _, target, target_se = sensitivity.ensemble_mean(scene, data_states, params, n, height, n)
    del data_states
    gradient_states = jax.tree_util.tree_map(lambda a: a[:args.gradient_members], states)

    # the cost unit: one forward run of the model members, compiled first (by two members: on the CPU the
    # members run one at a time, so any number of them reuses its programs)
    two = jax.tree_util.tree_map(lambda a: a[:2], states)
    sensitivity.ensemble_mean(scene, two, params, n, height, n)
    t = time.perf_counter()
    _, at_truth, at_truth_se = sensitivity.ensemble_mean(scene, states, params, n, height, n)
    forward = time.perf_counter() - t
    spread = float(at_truth_se[0]) * math.sqrt(args.members)
    print(f"forward run of {args.members} members x {n} steps: {forward:.1f} s; O data {target[0]:.5g} +- "
          f"{target_se[0]:.2g}, model at the truth {at_truth[0]:.5g} +- {at_truth_se[0]:.2g}", flush=True)

    # d<O>/dmu of this pile from benchmarks/results/sensitivity_pile.json's 512-member reference (where the
    # loss's minimiser lies: the truth + (data - model at the truth) / slope)
    ref = HERE / "results" / "sensitivity_pile.json"
    slope = json.loads(ref.read_text())["reference"]["mu"]["value"] if ref.exists() and not args.quick else None

    def error(mu):
        return abs(mu / truth - 1)

    # ---- gradients ----
    t = time.perf_counter()
    # the data's standard error goes in: the fit stops at the two means' noise and says its standard error
    fit = calibrate.fit_ensemble_mean(scene, states, params, n, height, target, {"mu": guess}, window=n,
                                      gradient_states=gradient_states, method="fd", max_iter=args.max_iter,
                                      target_se=target_se)
    ours_seconds = time.perf_counter() - t
    trace, cost = fit_trace(fit, forward, lambda p: error(p["mu"]))
    ours = {"mu": fit.params["mu"], "error": error(fit.params["mu"]), "loss": fit.loss, "reason": fit.reason,
            "forward_runs": fit.forward_runs, "jacobians": fit.jacobians, "cost": cost, "reached_2pct": reached(trace, "cost"),
            "mu_se": fit.params_se["mu"],
            "jacobian_cost": [h["seconds"] / forward for h in fit.history if h["kind"] == "jacobian"],
            "seconds": ours_seconds, "trace": trace}
    print(f"gradients: mu = {fit.params['mu']:.5g} (error {ours['error']:.2%}), {fit.forward_runs} forward runs + "
          f"{fit.jacobians} Jacobians = {cost:.1f} forward runs; reached 2 % after {ours['reached_2pct']}", flush=True)
    runs = sorted((h["params"]["mu"], h["loss"]) for h in fit.history if h["kind"] == "forward" and h["loss"] < math.inf)

    # ---- Brent ----
    if args.brent_from:
        earlier = json.loads(pathlib.Path(args.brent_from).read_text())
        baseline = dict(earlier["brent"])  # where it was run: kept through further --brent-from runs
        baseline.setdefault("taken_from", f"the run of {earlier['machine']['date']} ({args.brent_from})")
    else:
        baseline = run_brent(args, scene, states, params, n, height, target, guess, error, cost)
    results = {
        "command": " ".join(["python benchmarks/calibrate_pile.py"] + list(sys.argv[1:] if argv is None else argv)),
        "args": vars(args), "truth": truth, "guess": guess, "forward_seconds": forward,
        "target": float(target[0]), "target_se": float(target_se[0]),
        "model_at_truth": float(at_truth[0]), "model_at_truth_se": float(at_truth_se[0]), "member_spread": spread,
        "reference_slope": slope,
        "machine": {"cpu_count": os.cpu_count(), "load_at_start": load, "jax": jax.__version__,
                    "python": platform.python_version(),
                    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
        "gradients": ours, "brent": baseline, "forward_points": runs,
    }
    (out_dir / "calibrate_pile.json").write_text(json.dumps(results, indent=1, default=float))
    write_md(results, out_dir / "calibrate_pile.md")
    print(f"wrote {out_dir / 'calibrate_pile.md'}", flush=True)


def run_brent(args, scene, states, params, n, height, target, guess, error, cost):
    """Brent's bounded search on the same loss in log mu, each evaluation one forward run of the model members."""
    from scipy.optimize import minimize_scalar

    budget = args.budget or math.ceil(cost)
    evals, best, brent_trace = 0, (math.inf, None), []

    def loss_of(u):
        nonlocal evals, best
        if evals == budget:
            raise Budget
        mu = float(math.exp(u))
        try:
            _, mean, _ = sensitivity.ensemble_mean(scene, states, calibrate.replace_params({"mu": mu}, params), n,
                                                   height, n)
            loss = float(((mean[0] - target[0]) / abs(target[0])) ** 2)
        except (SimulationError, ValueError):  # a flag raised, or the law refused the value: as the gradient fit
            loss = math.inf
        evals += 1
        if loss < best[0]:
            best = (loss, mu)
        brent_trace.append({"evaluation": evals, "mu": mu, "loss": loss, "best": best[1],
                     "error": math.inf if best[1] is None else error(best[1])})
        print(f"  Brent {evals}: mu = {mu:.5g}, loss {loss:.3g}", flush=True)
        return loss

    t = time.perf_counter()
    try:
        minimize_scalar(loss_of, bounds=(math.log(guess / 2), math.log(2 * guess)), method="bounded",
                        options={"xatol": 1e-3})
    except Budget:
        pass
    brent_seconds = time.perf_counter() - t
    reached_brent = reached(brent_trace, "evaluation")
    baseline = {"mu": best[1], "error": error(best[1]), "loss": best[0], "evaluations": evals, "budget": budget,
                "reached_2pct": reached_brent, "seconds": brent_seconds, "trace": brent_trace}
    print(f"Brent: mu = {best[1]:.5g} (error {baseline['error']:.2%}), {evals} evaluations; reached 2 % after "
          f"{reached_brent}", flush=True)
    return baseline


def write_md(res, path):
    a, g, b = res["args"], res["gradients"], res["brent"]
    lines = [
        "# Calibration of mu from the settled height of a pile: gradients against Brent", "",
        f"Produced by: `{res['command']}`", "",
        f"Machine: {res['machine']['cpu_count']} cores, shared (load average at start {res['machine']['load_at_start']:.1f}); "
        f"jax {res['machine']['jax']}, Python {res['machine']['python']}; {res['machine']['date']}.", "",
        f"A pile of {a['side'] ** 3} spheres dropped onto a floor (benchmarks/sensitivity_pile.py's scene), "
        f"O = g <z> per sphere after {a['steps']} steps (settled). Data: the mean of {a['data_members']} members at "
        f"mu = {res['truth']:.4g}: O = {res['target']:.5g} +- {res['target_se']:.2g}. Model: the mean of "
        f"{a['members']} other members (common random numbers); at the truth O = {res['model_at_truth']:.5g} +- "
        f"{res['model_at_truth_se']:.2g} (the members spread {res['member_spread']:.3g}). Both fit mu from "
        f"{res['guess']:.4g} ({abs(res['guess'] / res['truth'] - 1):.0%} off) to the same loss (squared relative "
        "residual).", "",
        f"Cost unit: one forward run of the {a['members']} model members ({res['forward_seconds']:.1f} s here, "
        "after compilation).", "",
        "| method | mu | error vs truth | cost to reach 2 % [forward runs] | total cost [forward runs] | what it ran |",
        "|---|---:|---:|---:|---:|---|",
        f"| gradients (`fit_ensemble_mean(method=\"fd\")`, h = 0.05 mu, {a['gradient_members']} members) | "
        f"{g['mu']:.5g}" + ("" if "mu_se" not in g else f" +- {g['mu_se']:.2g}")
        + f" | {g['error']:.2%} | {reached_text(g['trace'], 'cost')} | {g['cost']:.1f} | "
        f"{g['forward_runs']} forward runs, {g['jacobians']} Jacobian(s) of "
        f"{', '.join(f'{x:.1f}' for x in g['jacobian_cost'])} forward runs each; stopped: {g['reason']} |",
        f"| Brent (`scipy.optimize.minimize_scalar`, bounded, log mu in [guess/2, 2 guess]) | {b['mu']:.5g} | "
        f"{b['error']:.2%} | {reached_text(b['trace'], 'evaluation')} | {b['evaluations']} | {b['evaluations']} evaluations "
        f"(budget {b['budget']}), {b['seconds']:.0f} s |",
        "",
        "Brent's cost is its evaluations (counted); the gradient fit's is timed. The loss's minimiser, where "
        "both methods go, is off the truth by the noise of the two ensembles' means "
        f"(+- {res['member_spread']:.3g} sqrt(2 / N) in O for N members on each side)"
        + ("." if not res.get("reference_slope") else
           f": with d<O>/dmu = {res['reference_slope']:.3g} (results/sensitivity_pile.json) it lies near mu = "
           f"{res['truth'] + (res['target'] - res['model_at_truth']) / res['reference_slope']:.4g}, "
           f"{abs((res['target'] - res['model_at_truth']) / res['reference_slope'] / res['truth']):.1%} from the "
           f"truth, and +- {res['member_spread'] * math.sqrt(2 / a['members']) / res['reference_slope'] / res['truth']:.1%} "
           "(one standard deviation) is where N members on each side leave it.")
        + ("" if "mu_se" not in g else " The gradient fit is given the data's standard error (target_se): it stops "
           "('noise') once a step is within the two means' noise, and its +- is that noise's standard error.")
        + ("" if "taken_from" not in b else f" Brent's run is taken from {b['taken_from']} (--brent-from): the same "
           "data, model members and loss, not run again."),
        "",
        "## The gradient fit, evaluation by evaluation", "",
        "| kind | cost so far | mu | loss | error of the current iterate |",
        "|---|---:|---:|---:|---:|",
    ]
    for t in g["trace"]:
        loss = "" if t["loss"] is None else f"{t['loss']:.3g}"
        lines.append(f"| {t['kind']} | {t['cost']:.1f} | {t['params']['mu']:.5g} | {loss} | {t['error']:.2%} |")
    lines += ["", "## Brent, evaluation by evaluation", "", "| evaluation | mu | loss | error of the best so far |",
              "|---:|---:|---:|---:|"]
    for t in b["trace"]:
        lines.append(f"| {t['evaluation']} | {t['mu']:.5g} | {t['loss']:.3g} | {t['error']:.2%} |")
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
