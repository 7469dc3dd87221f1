"""jaxrot's LAMMPS-compatible laws against LAMMPS itself, float64, on identical scenes.

    python benchmarks/peer/compare_laws.py [--quick] [--only I ...]

For each classic pair_style line (gran/hooke/history, gran/hertz/history, with
and without limit_damping) and each `pair_style granular` pair_coeff text (every
normal, damping, tangential, rolling and twisting sub-model jaxrot has),
`jaxrot.laws.from_lammps(text)` gives the law and its parameters, and the same
scene runs in both codes with LAMMPS' scheme: velocity Verlet with the
half-step velocities in the forces (`damping_velocity="half_step"`), the same
neighbour skin (rebuilt when a sphere has moved skin/2). Three scenes:

- a periodic gas of polydisperse spheres (radii 0.4-0.6, masses ~ R^3, so
  every pair has its own effective mass and radius): contacts form, slide,
  stick and break, and the lists rebuild;
- the same spheres settling into a bed on a floor (LAMMPS' fix wall/gran with
  the pair's law), for one law of each kind: lasting contacts, walls;
- two spheres held by cohesion, rolling and twisting against each other while
  they cross the periodic box: one contact through every rebuild.

Reported: the largest position difference (minimum image) relative to the
smallest radius, the largest velocity and spin differences relative to the
largest speed and spin, and the relative differences of the energies, at
several step counts; beside them, LAMMPS against itself from positions nudged
by 1e-15 (relative): the scene's own chaos, the floor of any agreement.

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
from lammps_peer import add_results_arguments, render_committed, run_lammps, write_results  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "..", "results")

# classic pair_style lines, then pair_style granular pair_coeff texts (every sub-model at least once)
STYLES = [
    "gran/hooke/history 2e5 NULL 50 NULL 0.5 1",
    "gran/hooke/history 2e5 NULL 50 NULL 0.5 1 limit_damping",
    "gran/hertz/history 2e6 NULL 50 NULL 0.5 1",
    "gran/hertz/history 2e6 NULL 50 NULL 0.5 1 limit_damping",
    "gran/hooke/history 2e5 1e5 20 5 0.3 0",  # a stiff tangential spring, no tangential damping
    "hooke 2e5 20 tangential linear_history 5e4 0.5 0.5 damping velocity",
    "hooke 2e5 50 tangential linear_nohistory 0.5 0.5 damping mass_velocity limit_damping",
    "hertz/material 1e6 200 0.3 tangential mindlin NULL 1.0 0.5",  # viscoelastic damping, LAMMPS' default
    "hertz/material 1e6 0.5 0.3 tangential mindlin_rescale NULL 1.0 0.5 damping tsuji rolling sds 500 20 0.1 "
    "twisting marshall",
    "hertz 2e6 50 tangential mindlin 5e5 0.5 0.4 damping mass_velocity rolling sds 1000 5 0.2 twisting sds 100 1 0.1",
    "dmt 1e6 50 0.3 0.5 tangential mindlin NULL 0.5 0.5 damping mass_velocity",
    # JKR cohesion strong enough that necks form, stretch past touching (pull-off distance ~3e-4) and break
    "jkr 1e6 50 0.3 5.0 tangential mindlin NULL 0.5 0.5 damping mass_velocity rolling sds 500 5 0.2",
]


# LAMMPS against itself with every position scaled by (1 + NUDGE): the growth of a roundoff-sized difference in
# the scene itself, the floor below which no two codes can agree (a granular flow is chaotic)
NUDGE = 1e-15
# the laws also run on a bed settling onto a floor (fix wall/gran): one of each normal, tangential, rolling, twisting.
# Not the classic styles: LAMMPS 22Jul2025's classic fix wall/gran hooke/history differs from its own granular wall
# with the same coefficients from the first step (the wall's tangential force lacks most of the spring's kt v_s dt),
# while jaxrot agrees with the granular wall to roundoff
BED_STYLES = [STYLES[i] for i in (5, 7, 8, 9, 10, 11)]


def peer_law(style):
    """run_lammps' keyword for a style: a classic pair_style line, or a pair granular pair_coeff text."""
    return {"pair_style": style} if style.startswith("gran/") else {"pair_coeff": style}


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


def advance(scene, state, params, steps):
    """(steps, state) after each of the step counts `steps` (increasing), run with `jaxrot.run`."""
    done = 0
    for target in steps:
        state = jaxrot.run(scene, state, params, n_steps=target - done, chunk_steps=min(500, target - done))
        done = target
        yield target, state


def lammps_and_nudged(x, *args, **kwargs):
    """`run_lammps` from x, and from x scaled by (1 + NUDGE): the run and its chaos floor."""
    return run_lammps(x, *args, **kwargs), run_lammps(x * (1 + NUDGE), *args, **kwargs)


def differences(state, peer, nudged, box, periodic, radius, mass):
    """The columns every scene reports: LAMMPS' contacts per sphere; positions (minimum image along the
    `periodic` axes) over the smallest radius, against LAMMPS and LAMMPS against its nudged run; velocities and
    spins over the largest; the kinetic energy, relative."""
    def nearest(d):
        d[:, periodic] -= box[periodic] * np.round(d[:, periodic] / box[periodic])
        return d

    x_peer = peer["x"] + peer["image"] * box
    dx = nearest(np.asarray(state.x) - x_peer)
    floor = nearest(nudged["x"] + nudged["image"] * box - x_peer)
    v, omega = np.asarray(state.v), np.asarray(state.omega)
    ke = 0.5 * np.sum(mass * np.sum(v**2, 1))
    return {
        "contacts_per_sphere_lammps": peer["contacts_per_sphere"],
        "x": float(np.max(np.abs(dx)) / radius.min()),
        "lammps_vs_nudged_lammps_x": float(np.max(np.abs(floor)) / radius.min()),
        "v": float(np.max(np.abs(v - peer["v"])) / np.max(np.abs(peer["v"]))),
        "omega": float(np.max(np.abs(omega - peer["omega"])) / np.max(np.abs(peer["omega"]))),
        "kinetic": float(abs(ke - peer["kinetic_energy"]) / peer["kinetic_energy"]),
    }


def rotational(state, peer, radius, mass):
    """The rotational energy's difference, relative."""
    re = 0.5 * np.sum(0.4 * mass * radius**2 * np.sum(np.asarray(state.omega) ** 2, 1))
    return float(abs(re - peer["rotational_energy"]) / peer["rotational_energy"])


def lightest_dt(law, params, mass, radius):
    """t_c / 50 for the lightest pair (law.contact_duration; Hertz at its dt_overlap)."""
    a, b = np.argsort(mass)[:2]
    return law.contact_duration(params, mass[a], mass[b], radius[a], radius[b]) / 50


def compare(style, steps, n, phi, seed, skin=0.2):
    """Rows for `style` on the periodic gas (`gas`)."""
    law, params = jaxrot.laws.from_lammps(style)
    x, v, omega, radius, mass, box = gas(n, phi, seed)
    dt = lightest_dt(law, params, mass, radius)
    scene = jaxrot.Scene(radius, mass, box=box, dt=dt, law=law, damping_velocity="half_step", skin=skin,
                         orientation=None)
    rows = []
    for target, state in advance(scene, scene.init(x, v, omega, params=params), params, steps):
        peer, nudged = lammps_and_nudged(x, v, omega, radius, mass, box, 0, 0, 0, 0, dt, skin, target,
                                         **peer_law(style))
        rows.append({
            "style": style, "steps": target, "n": n, "phi": phi, "dt": dt,
            **differences(state, peer, nudged, box, [0, 1, 2], radius, mass),
            "rotational": rotational(state, peer, radius, mass),
            "kinetic_lost": float(1 - peer["kinetic_energy"] / (0.5 * np.sum(mass * np.sum(v**2, 1)))),
            "lammps_version": peer["lammps_version"],
        })
        print(json.dumps(rows[-1]), flush=True)
    return rows


def bed(n, seed, side=4.5, height=30.0):
    """n spheres of radii 0.4-0.6 (mass ~ R^3) on a loose lattice (spacing 1.25) just above a floor at z = 0,
    in a box periodic in x and y (side) and tall in z (height, never reached), with small random velocities."""
    rng = np.random.default_rng(seed)
    per = int(side // 1.25)
    cells = [(i, j, k) for k in range(n // per**2 + 1) for j in range(per) for i in range(per)][:n]
    x = (np.array(cells, float) + 0.5) * [side / per, side / per, 1.25]
    x[:, 2] += 0.05 - 0.625 + 0.6
    radius = rng.uniform(0.4, 0.6, n)
    return x, 0.1 * rng.normal(size=(n, 3)), 0.1 * rng.normal(size=(n, 3)), radius, (radius / 0.5) ** 3, \
        np.array([side, side, height])


def settle(style, steps, n, seed, g=50.0, skin=0.2):
    """Rows for `style` on a bed falling onto a floor (`bed`) under gravity g: the differences of `compare`."""
    law, params = jaxrot.laws.from_lammps(style)
    x, v, omega, radius, mass, box = bed(n, seed)
    dt = lightest_dt(law, params, mass, radius)
    scene = jaxrot.Scene(radius, mass, box=box, dt=dt, law=law, damping_velocity="half_step", skin=skin,
                         orientation=None, walls=[jaxrot.Plane((0, 0, 0), (0, 0, 1))], gravity=(0, 0, -g))
    rows = []
    for target, state in advance(scene, scene.init(x, v, omega, params=params), params, steps):
        peer, nudged = lammps_and_nudged(x, v, omega, radius, mass, box, 0, 0, 0, 0, dt, skin, target,
                                         gravity=(0, 0, -g), floor=0.0, **peer_law(style))
        pe, pe_peer = (g * np.sum(mass * np.asarray(a)[:, 2]) for a in (state.x, peer["x"]))
        rows.append({
            "style": style, "steps": target, "n": n, "dt": dt,
            **differences(state, peer, nudged, box, [0, 1], radius, mass),
            "potential": float(abs(pe - pe_peer) / pe_peer),
        })
        print(json.dumps(rows[-1]), flush=True)
    return rows


# two species (alternate spheres) with their own coefficients; LAMMPS mixes the unlike pair (E* from E and nu,
# the rest geometric means), jaxrot by the law's rule (`jaxrot.materials.table`)
SPECIES = {(0, 0): "hertz/material 1e6 200 0.3 tangential mindlin 2e5 1.0 0.5 rolling sds 500 20 0.1",
           (1, 1): "hertz/material 4e6 100 0.2 tangential mindlin 5e5 0.5 0.3 rolling sds 200 10 0.3"}


def species_gas(steps, n, seed, skin=0.2):
    """Rows for the SPECIES gas (`gas`, species i % 2)."""
    law, params = jaxrot.laws.from_lammps(SPECIES)
    x, v, omega, radius, mass, box = gas(n, 0.3, seed)
    types = np.arange(n) % 2
    dt = min(law.contact_duration(jaxrot.materials.pair_params(params, a, b), 0.512, 0.512, 0.4, 0.4)
             for a, b in ((0, 0), (0, 1), (1, 1))) / 50  # the lightest pair: radius 0.4, mass 0.512
    scene = jaxrot.Scene(radius, mass, box=box, dt=dt, law=law, damping_velocity="half_step", skin=skin,
                         orientation=None, species=types)
    rows = []
    for target, state in advance(scene, scene.init(x, v, omega, params=params), params, steps):
        peer, nudged = lammps_and_nudged(x, v, omega, radius, mass, box, 0, 0, 0, 0, dt, skin, target,
                                         pair_coeff=SPECIES, types=types)
        rows.append({
            "style": " / ".join(f"{k}: {t}" for k, t in SPECIES.items()), "steps": target,
            **differences(state, peer, nudged, box, [0, 1, 2], radius, mass),
            "rotational": rotational(state, peer, radius, mass),
        })
        print(json.dumps(rows[-1]), flush=True)
    return rows


# a pair held together by DMT cohesion, rolling and twisting against each other while it crosses the
# periodic box: one contact that lasts the whole run, through every neighbour-list rebuild
HELD_PAIR = ("dmt 1e5 5 0.3 2.0 tangential mindlin NULL 0.5 0.5 damping mass_velocity rolling sds 500 5 0.3 "
             "twisting sds 50 0.5 0.3")


def held_pair(steps, dt=2e-4, skin=0.1):
    """Rows for HELD_PAIR: position and spin differences (over the radius and the largest spin) after `steps`."""
    law, params = jaxrot.laws.from_lammps(HELD_PAIR)
    radius, mass, box = np.full(2, 0.5), np.ones(2), np.full(3, 4.0)
    x = np.array([[1.0, 1.0, 1.0], [1.995, 1.0, 1.0]])
    v = np.array([[5.0, 3.5, 1.5]] * 2)
    omega = np.array([[2.0, 0.0, 3.0], [-2.0, 0.0, -3.0]])  # rolling about z, twisting about x
    scene = jaxrot.Scene(radius, mass, box=box, dt=dt, law=law, damping_velocity="half_step", skin=skin,
                         orientation=None)
    rows = []
    for target, state in advance(scene, scene.init(x, v, omega, params=params), params, steps):
        peer = run_lammps(x, v, omega, radius, mass, box, 0, 0, 0, 0, dt, skin, target, pair_coeff=HELD_PAIR)
        dx = np.asarray(state.x) - (peer["x"] + peer["image"] * box)
        dx -= box * np.round(dx / box)
        rows.append({"style": HELD_PAIR, "steps": target, "x": float(np.max(np.abs(dx)) / 0.5),
                     "omega": float(np.max(np.abs(np.asarray(state.omega) - peer["omega"])) / np.max(np.abs(omega))),
                     "contacts_per_sphere_lammps": peer["contacts_per_sphere"]})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="32 spheres, 1000 steps, nothing written")
    ap.add_argument("--only", type=int, nargs="*", help="the indices of STYLES to run (default all)")
    add_results_arguments(ap, RESULTS)
    args = ap.parse_args()
    if render_committed(args, "lammps_laws", render):
        return
    styles = STYLES if args.only is None else [STYLES[i] for i in args.only]
    n, steps = (32, (1000,)) if args.quick else (128, (1000, 2000, 4000))
    rows = []
    for style in styles:
        rows += compare(style, steps, n, phi=0.3, seed=0)
    if args.quick or args.only is not None:
        return
    beds = []
    for style in BED_STYLES:
        beds += settle(style, (2000, 3000, 4000), n, seed=0)
    held = held_pair((1000, 2000, 4000))
    mixed = species_gas((1000, 2000, 4000), n, seed=0)
    data = {"gas": rows, "bed": beds, "held_pair": held, "species": mixed}
    write_results(args.out, "lammps_laws", data, render)


def render(data, out):
    """Write lammps_laws.md from the rows of lammps_laws.json."""
    rows, beds, held, mixed = data["gas"], data["bed"], data["held_pair"], data["species"]
    n = rows[0]["n"]
    columns = ("| LAMMPS law (a pair_style line, or a pair_style granular pair_coeff) | steps | contacts/sphere | x "
               "| LAMMPS vs nudged LAMMPS, x | v | omega | kinetic | {} |")

    def table(rows, last, fmt):
        out = [columns.format(last), "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            out.append(f"| `{r['style']}` | {r['steps']} | {r['contacts_per_sphere_lammps']:.2f} | {r['x']:.1e} | "
                       f"{r['lammps_vs_nudged_lammps_x']:.1e} | {r['v']:.1e} | {r['omega']:.1e} | "
                       f"{r['kinetic']:.1e} | {fmt(r)} |")
        return out

    lines = [
        "# jaxrot's LAMMPS laws against LAMMPS (float64)",
        "",
        f"`python benchmarks/peer/compare_laws.py`, LAMMPS {rows[0]['lammps_version']}, both codes with LAMMPS' "
        "scheme (velocity Verlet, half-step velocities in the forces, `damping_velocity=\"half_step\"`), the same "
        "neighbour skin (0.2) and dt = t_c/50 of the lightest pair (`law.contact_duration`). Differences after "
        "`steps` steps: positions (minimum image) over the smallest radius; velocities and spins over the largest; "
        "energies relative. *LAMMPS vs nudged LAMMPS*: LAMMPS against itself started from positions scaled by "
        f"(1 + {NUDGE:g}), the floor set by the scene's own chaos: no two codes can agree better than that. "
        "jaxrot runs its default path, `Scene(pair_kernel=\"auto\")`: on a CPU the compiled kernel of LAMMPS' "
        "granular laws (`jaxrot.compiled_granular`, species tables included) for every law here but jkr, "
        "which runs in pure JAX.",
        "",
        f"## A periodic gas of {n} spheres",
        "",
        "Radii 0.4-0.6, mass ~ R^3, packing fraction 0.3, random speeds and spins ~1, seed 0: contacts form, "
        "slide, stick and break, and the lists rebuild.",
        "",
    ] + table(rows, "rotational", lambda r: f"{r['rotational']:.1e}") + [
        "",
        "Two of the gas's three laws with `rolling sds` agree to roundoff until a step at which a few spins "
        "jump apart. At that step both codes rebuild their lists, and negating the rolling displacement and "
        "twist angle of one "
        "contact in jaxrot's state one step before brings jaxrot's step back to LAMMPS' (the JKR gas from "
        "2e-4 to 7.5e-13). That is what LAMMPS 22 Jul 2025's fix neigh/history does when it hands a "
        "contact's history to its other atom (where the owning atom changes): it negates it, right for the "
        "tangential displacement and wrong for the rolling and twisting ones, which are the same seen from "
        "either sphere; jaxrot keeps them as they are (`benchmarks/peer/rolling_transfer.py`, "
        "`results/lammps_rolling_transfer.md`). The `hertz ... twisting sds` gas parts smoothly instead, with "
        "the scene's chaos (its nudged column). The bed's rolling rows part the same way (traced in the same "
        "file: the tsuji bed at step 1971, the JKR bed at 2219, each back to its background when one contact's "
        "rolling history is negated); the two species' rows are not traced.",
        "",
        f"## A bed of {n} spheres settling onto a floor (`fix wall/gran`)",
        "",
        "The same spheres on a loose lattice just above a floor at z = 0 (the pair's law, LAMMPS' `fix wall/gran "
        "... zplane`), periodic in x and y (4.5 x 4.5), gravity 50 down, small random speeds and spins: the "
        "bottom layer lands first and the bed packs, with lasting contacts. The classic styles are not here: "
        "LAMMPS' classic `fix wall/gran hooke/history` gives the wall's tangential force without most of the "
        "spring after the first step, unlike its own `fix wall/gran granular` with the same coefficients, which "
        "jaxrot matches to roundoff.",
        "",
    ] + table(beds, "potential", lambda r: f"{r['potential']:.1e}") + [
        "",
        "## Two species",
        "",
        "The gas above with alternate spheres of two materials, `pair_coeff 1 1` and `2 2` only (LAMMPS mixes "
        "`1 2`; jaxrot's `from_lammps({(0, 0): ..., (1, 1): ...})` by the law's rule, `jaxrot.materials`).",
        "",
    ] + table(mixed, "rotational", lambda r: f"{r['rotational']:.1e}") + [
        "",
        "## One contact through every rebuild",
        "",
        f"Two spheres held by DMT cohesion (`{HELD_PAIR}`), rolling and twisting against each other while they "
        "cross the periodic box (4 x 4 x 4, speed ~6, dt = 2e-4, skin 0.1). Differences: positions over the "
        "radius, spins over the largest initial spin.",
        "",
        "| steps | x | omega |",
        "|---:|---:|---:|",
    ] + [f"| {r['steps']} | {r['x']:.1e} | {r['omega']:.1e} |" for r in held]
    with open(os.path.join(out, "lammps_laws.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
