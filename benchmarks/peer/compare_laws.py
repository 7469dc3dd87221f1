"""jaxrot's LAMMPS-compatible laws against LAMMPS itself, float64, on identical scenes.

    python benchmarks/peer/compare_laws.py [--quick]

For each pair_style line (gran/hooke/history, gran/hertz/history, with and
without limit_damping), `jaxrot.laws.from_lammps(line)` gives the law and its
parameters, and the same periodic gas of polydisperse spheres (radii 0.4-0.6,
masses ~ R^3, so every pair has its own effective mass and radius) runs in
both codes with LAMMPS' scheme: velocity Verlet with the half-step velocities
in the forces (`damping_velocity="half_step"`), the same neighbour skin
(rebuilt when a sphere has moved skin/2). Contacts form, slide, stick and
break, and the lists rebuild, over the run. Reported: the largest position
difference (minimum image) relative to the smallest radius, the largest
velocity and spin differences relative to the largest speed and spin, and the
relative differences of the kinetic and rotational energies, at several step
counts.

Writes benchmarks/results/lammps_laws.{json,md}. Needs `pip install lammps mpich`.
"""

import argparse
import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import jaxrot  # noqa: E402
from lammps_peer import run_lammps  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "..", "results")

STYLES = [
    "gran/hooke/history 2e5 NULL 50 NULL 0.5 1",
    "gran/hooke/history 2e5 NULL 50 NULL 0.5 1 limit_damping",
    "gran/hertz/history 2e6 NULL 50 NULL 0.5 1",
    "gran/hertz/history 2e6 NULL 50 NULL 0.5 1 limit_damping",
    "gran/hooke/history 2e5 1e5 20 5 0.3 0",  # a stiff tangential spring, no tangential damping
]


def gas(n, phi, seed):
    """n spheres of radii 0.4-0.6 (mass ~ R^3) at random non-overlapping places in a periodic cube of
    packing fraction phi; speeds ~1 and spins ~1 in random directions."""
    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.4, 0.6, n)
    mass = (radius / 0.5) ** 3
    side = (np.sum(4 / 3 * np.pi * radius**3) / phi) ** (1 / 3)
    x = []
    while len(x) < n:
        p = rng.uniform(0, side, 3)
        i = len(x)
        ok = all(np.linalg.norm((p - q) - side * np.round((p - q) / side)) > radius[i] + radius[k] + 0.01
                 for k, q in enumerate(x))
        if ok:
            x.append(p)
    v = rng.normal(size=(n, 3))
    omega = rng.normal(size=(n, 3))
    return np.array(x), v, omega, radius, mass, np.full(3, side)


def compare(style, steps, n, phi, seed, skin=0.2):
    law, params = jaxrot.laws.from_lammps(style)
    x, v, omega, radius, mass, box = gas(n, phi, seed)
    # dt = t_c / 50 for the lightest pair (law.contact_duration; Hertz at its dt_overlap)
    light = np.argsort(mass)[:2]
    t_c = law.contact_duration(params, mass[light[0]], mass[light[1]], radius[light[0]], radius[light[1]])
    dt = t_c / 50
    scene = jaxrot.Scene(radius, mass, box=box, dt=dt, law=law, damping_velocity="half_step", skin=skin,
                         orientation=None)
    state = scene.init(x, v, omega, params=params)
    rows, done = [], 0
    for target in steps:
        state = jaxrot.run(scene, state, params, n_steps=target - done, chunk_steps=min(500, target - done))
        done = target
        ours = {"x": np.asarray(state.x), "v": np.asarray(state.v), "omega": np.asarray(state.omega)}
        peer = run_lammps(x, v, omega, radius, mass, box, 0, 0, 0, 0, dt, skin, target, pair_style=style)
        dx = ours["x"] - (peer["x"] + peer["image"] * box)
        dx -= box * np.round(dx / box)
        ke = 0.5 * np.sum(mass * np.sum(ours["v"] ** 2, 1))
        re = 0.5 * np.sum(0.4 * mass * radius**2 * np.sum(ours["omega"] ** 2, 1))
        rows.append({
            "style": style, "steps": target, "n": n, "phi": phi, "dt": dt,
            "contacts_per_sphere_lammps": peer["contacts_per_sphere"],
            "x": float(np.max(np.abs(dx)) / radius.min()),
            "v": float(np.max(np.abs(ours["v"] - peer["v"])) / np.max(np.abs(peer["v"]))),
            "omega": float(np.max(np.abs(ours["omega"] - peer["omega"])) / np.max(np.abs(peer["omega"]))),
            "kinetic": float(abs(ke - peer["kinetic_energy"]) / peer["kinetic_energy"]),
            "rotational": float(abs(re - peer["rotational_energy"]) / peer["rotational_energy"]),
            "kinetic_lost": float(1 - peer["kinetic_energy"] / (0.5 * np.sum(mass * np.sum(v**2, 1)))),
            "lammps_version": peer["lammps_version"],
        })
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one style, 32 spheres, 1000 steps")
    ap.add_argument("--out", default=RESULTS)
    args = ap.parse_args()
    styles, n, steps = (STYLES[:1], 32, (1000,)) if args.quick else (STYLES, 128, (1000, 2000, 4000))
    rows = []
    for style in styles:
        rows += compare(style, steps, n, phi=0.3, seed=0)
    if args.quick:
        return
    with open(os.path.join(args.out, "lammps_laws.json"), "w") as f:
        json.dump(rows, f, indent=1)
    lines = [
        "# jaxrot's LAMMPS laws against LAMMPS (float64)",
        "",
        f"`python benchmarks/peer/compare_laws.py`, LAMMPS {rows[0]['lammps_version']}. A periodic gas of {n} "
        "spheres (radii 0.4-0.6, mass ~ R^3, packing fraction 0.3, random speeds and spins ~1, seed 0), "
        "dt = t_c/50 of the lightest pair, skin 0.2, both codes with LAMMPS' scheme (half-step velocities in "
        "the forces). Differences after `steps` steps: positions (minimum image) over the smallest radius; "
        "velocities and spins over the largest; kinetic and rotational energies, relative.",
        "",
        "| pair_style | steps | contacts/sphere | x | v | omega | kinetic | rotational | KE lost |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| `{r['style']}` | {r['steps']} | {r['contacts_per_sphere_lammps']:.2f} | {r['x']:.1e} | "
                     f"{r['v']:.1e} | {r['omega']:.1e} | {r['kinetic']:.1e} | {r['rotational']:.1e} | "
                     f"{r['kinetic_lost']:.0%} |")
    with open(os.path.join(args.out, "lammps_laws.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
