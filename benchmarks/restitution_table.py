"""The worst restitution error of a damped head-on impact per dt / t_c: the table behind `recommend_dt`.

A collision's restitution error depends not only on dt / t_c but on where the
contact's start and end fall between steps. At a whole number of steps per
contact, with the contact always starting at the same point between steps, the
errors of the start and the end partly cancel and the scheme looks more
accurate than it is. So for each damping_velocity and each dt / t_c = f, this
measures the worst relative error over

    zeta  in (0.1, 0.3, 0.6)                          damping ratio
    u      in WINDOW                                   dt = f t_c / (1 + u), up to 17% below f t_c
    offset in PHASES                                   the contact starts 0.5 t_c + offset x dt after
                                                       the first step, so where it starts between two
                                                       steps varies with offset and with u

of two unit spheres (R = 0.5, m = 1) hitting head on at 1 m/s, the lecture's
(unclamped) spring-dashpot law, float64, against the closed form
e = exp(-beta t_c) (tests/helpers.damped_impact). All members run in one
`jaxrot.ensemble.run` per damping_velocity: dt is fixed and each member's
k_n, gamma_n give it its own t_c and zeta.

Run:    python benchmarks/restitution_table.py           (about a minute on 2 cores)
Writes benchmarks/results/restitution_table.{md,json}; `jaxrot.stability.RESTITUTION_ERROR_TABLE`
is its "worst" column.
"""

import datetime
import json
import math
import os
import pathlib
import platform
import sys

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

import jaxrot  # noqa: E402
from helpers import damped_impact  # noqa: E402
from jaxrot import ensemble  # noqa: E402

FRACTIONS = (1 / 10, 1 / 20, 1 / 50, 1 / 100, 1 / 200, 1 / 500, 1 / 1000)
ZETAS = (0.1, 0.3, 0.6)
WINDOW = (0.0, 0.0371, 0.0883, 0.1437, 0.2011)
PHASES = (0.05, 0.3, 0.55, 0.8)
DT, V0, M_EFF = 1e-5, 1.0, 0.5  # t_c = 0.1 ms to 10 ms: overlaps stay small (no guard warning)


def members(fractions=FRACTIONS, zetas=ZETAS, window=WINDOW, phases=PHASES):
    """[(f, zeta, u, phase)] and the per-member t_c, k_n, gamma_n (arrays) at dt = DT."""
    table = [(f, z, u, p) for f in fractions for z in zetas for u in window for p in phases]
    t_c = np.array([DT * (1 + u) / f * (1 + 1e-9) for f, _, u, _ in table])  # (1 + 1e-9): t_c/10 passes the check
    zeta = np.array([z for _, z, _, _ in table])
    omega_0 = np.pi / t_c / np.sqrt(1 - zeta**2)  # the damped frequency is pi / t_c
    return table, t_c, M_EFF * omega_0**2, 2 * M_EFF * zeta * omega_0


def errors(damping_velocity, **kw):
    """Relative restitution error of every member (`members(**kw)`), and the members."""
    table, t_c, k_n, gamma_n = members(**kw)
    scene = jaxrot.Scene([0.5, 0.5], [1.0, 1.0], dt=DT, damping_velocity=damping_velocity)
    starts = [scene.init([[0.0, 0, 0], [1.0 + V0 * (0.5 * tc + phase * DT), 0, 0]], [[V0 / 2, 0, 0], [-V0 / 2, 0, 0]])
              for tc, (_, _, _, phase) in zip(t_c, table)]
    params = jaxrot.ContactParams(k_n=k_n, gamma_n=gamma_n)
    final = ensemble.run(scene, ensemble.stack_states(scene, starts), params, int(math.ceil(2.5 * t_c.max() / DT)))
    e = np.asarray(final.v[:, 1, 0] - final.v[:, 0, 0]) / V0
    exact = np.array([damped_impact(k, g, M_EFF, clamp=False)[0] for k, g in zip(k_n, gamma_n)])
    return np.abs(e / exact - 1), table


def main():
    results = {}
    for dv in ("half_step", "predicted"):
        err, table = errors(dv)
        rows = []
        for f in FRACTIONS:
            pick = [i for i, m in enumerate(table) if m[0] == f]
            worst = max(pick, key=lambda i: err[i])
            at_grid = [i for i in pick if table[i][2] == 0.0 and table[i][3] == 0.3]  # the old fixed sampling
            rows.append(dict(fraction=f, worst=float(err[worst]), median=float(np.median(err[pick])),
                             worst_at=dict(zip(("zeta", "u", "offset"), table[worst][1:])),
                             worst_whole_steps_phase_0_3=float(max(err[i] for i in at_grid))))
        fs, ws = np.log([r["fraction"] for r in rows]), np.log([r["worst"] for r in rows])
        results[dv] = dict(rows=rows, order_of_worst=float(np.polyfit(fs, ws, 1)[0]))
    meta = dict(date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                jax=jax.__version__, python=platform.python_version(), cores=len(os.sched_getaffinity(0)),
                zetas=ZETAS, window=WINDOW, phases=PHASES)
    out = HERE / "results"
    (out / "restitution_table.json").write_text(json.dumps(dict(meta=meta, results=results), indent=1))
    lines = [
        "# Worst restitution error of a damped head-on impact, per dt / t_c",
        "",
        "Produced by: `python benchmarks/restitution_table.py` "
        f"({meta['date']}, jax {meta['jax']}, float64, CPU).",
        f"Worst over zeta in {ZETAS}, dt = f t_c / (1 + u) for u in {WINDOW}, and the contact starting",
        f"0.5 t_c + offset x dt after the first step, offset in {PHASES}; two unit spheres, the lecture's unclamped law.",
        "\"whole steps\": the worst over zeta alone at u = 0, offset = 0.3 (a whole number of steps per",
        "contact and one fixed start, the sampling that makes a scheme look more accurate than it is).",
        "",
        "| damping_velocity | dt / t_c | worst | median | worst at (zeta, u, offset) | whole steps |",
        "|---|---:|---:|---:|---|---:|",
    ]
    for dv, res in results.items():
        for r in res["rows"]:
            w = r["worst_at"]
            lines.append(f"| {dv} | 1/{round(1 / r['fraction'])} | {r['worst']:.3g} | {r['median']:.3g} | "
                         f"({w['zeta']}, {w['u']}, {w['offset']}) | {r['worst_whole_steps_phase_0_3']:.3g} |")
    lines += ["", "Fitted order of the worst error against dt / t_c: "
              + ", ".join(f"{dv} {res['order_of_worst']:.2f}" for dv, res in results.items()) + ".", ""]
    lines += ["`jaxrot.stability.RESTITUTION_ERROR_TABLE` (for `recommend_dt`):", "", "```python"]
    for dv, res in results.items():
        lines.append(f'"{dv}": (' + ", ".join(f"({r['fraction']:g}, {r['worst']:.3g})" for r in res["rows"]) + "),")
    lines += ["```", ""]
    (out / "restitution_table.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
