"""Oblique impacts of a Hertz-Mindlin sphere on a wall, jaxrot against LAMMPS, across the incidence angles.

    python benchmarks/peer/oblique_impacts.py [--quick]

One elastic sphere (radius 0.5, mass 1; `hertz/material 1e6 0 0.3 tangential mindlin NULL 0 0.3`,
undamped, mu = 0.3, kt = 8 G*) hits a floor at normal speed 1 and tangential speed tan(theta), without
spin, at dt = t_c / 200; LAMMPS runs the same with `fix wall/gran` on its `zplane` and its scheme
(`damping_velocity="half_step"`). Thornton et al.'s (2013) rebound curve: the tangential restitution of
the contact point and the rebound spin against the normalised angle psi = tan(theta) / (7/2 mu (1 + e)),
1 where the sphere slides throughout the contact. Beside each code's
values: the closed form of the sliding end (psi >= 1: v_t' = v_t - mu (1 + e) v_n, R omega' = 5/2 mu (1 + e)
v_n) and the difference between the codes. Between the ends (microslip: the spring sticks, then slips) the
curve has no closed form; LAMMPS is the reference there. Writes results/lammps_oblique.{json,md}
(--render: the .md from the committed .json).
"""

import argparse
import json
import math
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import jaxrot  # noqa: E402
from lammps_peer import add_results_arguments, render_committed, run_lammps, write_results  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "..", "results")
MU = 0.3
LAW = f"hertz/material 1e6 0 0.3 tangential mindlin NULL 0 {MU}"
R, M = 0.5, 1.0
ANGLES = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.05, 1.2, 1.5, 2.0, 3.0)  # tan(theta) / (7/2 mu (1+e))


def run(quick=False):
    law, params = jaxrot.laws.from_lammps(LAW)
    e_star = 1e6 / (2 * (1 - 0.3**2))
    overlap = (15 * M / (16 * e_star * math.sqrt(R))) ** 0.4  # the peak overlap at v_n = 1
    t_c = 2 * math.sqrt(math.pi) * math.gamma(1.4) / math.gamma(0.9) * overlap
    dt = t_c / 200
    box = np.array([40.0, 40.0, 4.0])
    scene = jaxrot.Scene([R], [M], walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], dt=dt, law=law, orientation=None,
                         damping_velocity="half_step", box=box)
    # the same start in both codes: 0.3 dt before touching, so that no step lands on it
    z0, n = R + 0.3 * dt, int(1.3 * t_c / dt)
    rows = []
    for psi in ANGLES[::4] if quick else ANGLES:
        tan = psi * 3.5 * MU * 2  # e = 1
        x, v, w = np.array([[20.0, 20.0, z0]]), np.array([[tan, 0.0, -1.0]]), np.zeros((1, 3))
        end = jaxrot.run(scene, scene.init(x, v, w, params=params), params, n)
        peer = run_lammps(x, v, w, np.array([R]), np.array([M]), box, 0, 0, 0, 0, dt, 0.1, n, floor=0.0,
                          pair_coeff=LAW)
        sliding = psi >= 1
        ours = {"v_t": float(end.v[0, 0]), "v_n": float(end.v[0, 2]), "spin": float(end.omega[0, 1]) * R}
        theirs = {"v_t": float(peer["v"][0, 0]), "v_n": float(peer["v"][0, 2]), "spin": float(peer["omega"][0, 1]) * R}
        rows.append({
            "psi": psi, "tan_theta": tan, "steps": n, "dt": dt,
            "jaxrot": ours, "lammps": theirs,
            # the contact point's tangential restitution, v_t' - R omega' over v_t (omega' about y: R omega_y adds)
            "e_t_jaxrot": (ours["v_t"] - ours["spin"]) / tan, "e_t_lammps": (theirs["v_t"] - theirs["spin"]) / tan,
            "closed_form": {"v_t": tan - 2 * MU, "spin": 5 * MU} if sliding else None,
            "difference": max(abs(ours[k] - theirs[k]) for k in ours),
            "lammps_version": peer["lammps_version"],
        })
        print(json.dumps(rows[-1]), flush=True)
    return rows


def render(rows, out):
    lines = [
        "# Oblique impacts of a Hertz-Mindlin sphere on a wall: jaxrot against LAMMPS",
        "",
        f"`python benchmarks/peer/oblique_impacts.py`, LAMMPS {rows[0]['lammps_version']}: `{LAW}` (undamped, "
        f"e = 1), a sphere of radius {R} and mass {M} at normal speed 1 and tangential speed tan(theta), no spin, "
        f"dt = t_c/200 ({rows[0]['steps']} steps), LAMMPS' `fix wall/gran` zplane and scheme. psi = tan(theta) / "
        "(7/2 mu (1 + e)): gross sliding from psi = 1 on, where the closed form is v_t' = v_t - 2 mu v_n and "
        "R omega' = 5 mu v_n. e_t: the contact point's tangential restitution (v_t' - R omega_y') / v_t. "
        "*Difference*: the largest of |v_t|, |v_n|, |R omega| between the codes.",
        "",
        "| psi | tan(theta) | jaxrot v_t' | LAMMPS v_t' | closed form | jaxrot R omega' | LAMMPS R omega' | "
        "closed form | e_t (jaxrot) | difference |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        c = r["closed_form"]
        lines.append(
            f"| {r['psi']:g} | {r['tan_theta']:.3g} | {r['jaxrot']['v_t']:.9f} | {r['lammps']['v_t']:.9f} | "
            f"{'' if c is None else format(c['v_t'], '.9f')} | {r['jaxrot']['spin']:.9f} | "
            f"{r['lammps']['spin']:.9f} | {'' if c is None else format(c['spin'], '.9f')} | "
            f"{r['e_t_jaxrot']:.6f} | {r['difference']:.1e} |")
    worst = max(r["difference"] for r in rows)
    lowest = min(rows, key=lambda r: r["e_t_jaxrot"])
    off = max((max(abs(r["jaxrot"][k] - r["closed_form"][k]) for k in ("v_t", "spin")) for r in rows
               if r["closed_form"]), default=float("nan"))
    lines += [
        "",
        f"The codes agree to {worst:.1e} at every angle, through sticking, microslip and sliding. The contact "
        f"point's restitution falls from near 1 (the spring gives back what it stores) to its least, "
        f"{lowest['e_t_jaxrot']:.3f} at psi = {lowest['psi']:g} (the spring's rebound reverses the contact "
        "point), and climbs back through 0 at psi = 1, where the sliding closed form takes over; both codes "
        f"meet that closed form within {off:.1e} (the scheme's error at t_c/200).",
    ]
    with open(os.path.join(out, "lammps_oblique.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="every fourth angle, nothing written")
    add_results_arguments(ap, RESULTS)
    args = ap.parse_args()
    if render_committed(args, "lammps_oblique", render):
        return
    rows = run(args.quick)
    if args.quick:
        return
    write_results(args.out, "lammps_oblique", rows, render)


if __name__ == "__main__":
    main()
