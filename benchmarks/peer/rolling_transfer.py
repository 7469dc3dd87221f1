"""Where the rolling laws part from LAMMPS 22 Jul 2025: the rolling and twisting histories at its rebuilds.

    python benchmarks/peer/rolling_transfer.py [--only I ...] [--steps 4000]

The gas of `compare_laws.py` with a law that has `rolling sds` agrees with LAMMPS to roundoff until a
step where the spins of a few spheres jump apart (`results/lammps_laws.md`). This script finds the first
step whose largest spin difference exceeds 1e-8 of the largest spin (bisection; the step before gives the
background: a jump, or the chaos's own growth), takes jaxrot's state one step before it, and negates the
rolling displacement xi_r and the twist angle of sets of the contacts around the spheres that differ
(every subset of the contacts of those spheres, up to 2^12): if one set's negation, and nothing else,
brings jaxrot's next step back to the background, then at that step LAMMPS negated those contacts'
histories. That is what fix neigh/history does where a contact's owning atom changes in a rebuilt list
(ownership itself is not inspected here): it hands the history to the other atom negated, right for the
tangential displacement (xi_ji = -xi_ij) and wrong for the rolling and twisting ones (v_r = R_eff
(omega_i - omega_j) x n_ij and (omega_i - omega_j) . n_ij are the same seen from either sphere). jaxrot
carries every contact's history across rebuilds as it is. Writes results/lammps_rolling_transfer.{json,md} (--render:
the .md from the committed .json).
"""

import argparse
import itertools
import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import compare_laws as cl  # noqa: E402
from lammps_peer import add_results_arguments, render_committed, write_results  # noqa: E402
from jaxrot.vector import Vec3  # noqa: E402

ROLLING = [i for i, s in enumerate(cl.STYLES) if " rolling sds" in s]
THRESHOLD = 1e-8  # of the largest spin: far above the roundoff of the rows that agree (1e-12 - 1e-9)
EVERY = 100  # jaxrot's states kept every EVERY steps, to replay from


def spin_difference(state, peer):
    """Per sphere |omega - omega_LAMMPS|, over LAMMPS' largest spin."""
    return np.abs(np.asarray(state.omega) - peer["omega"]).max(1) / np.abs(peer["omega"]).max()


def first_departure(k, n_steps, n=128, skin=0.2, where="gas"):
    """A dict for STYLES[k] on compare_laws' gas (or its bed settling onto a floor, where="bed"): the first
    step whose spins differ by THRESHOLD, and the set of contacts whose negated rolling displacement and
    twist angle bring jaxrot's step closest to LAMMPS' (searched if at most 12 contacts)."""
    style = cl.STYLES[k]
    law, params = cl.jaxrot.laws.from_lammps(style)
    if where == "gas":
        x, v, omega, radius, mass, box = cl.gas(n, 0.3, 0)
        extra, peer_extra = {}, {}
    else:  # compare_laws.settle's bed: a floor (fix wall/gran) and gravity 50
        x, v, omega, radius, mass, box = cl.bed(n, 0)
        extra = {"walls": [cl.jaxrot.Plane((0, 0, 0), (0, 0, 1))], "gravity": (0, 0, -50.0)}
        peer_extra = {"gravity": (0, 0, -50.0), "floor": 0.0}
    dt = cl.lightest_dt(law, params, mass, radius)
    scene = cl.jaxrot.Scene(radius, mass, box=box, dt=dt, law=law, damping_velocity="half_step", skin=skin,
                            orientation=None, **extra)
    step = jax.jit(cl.jaxrot.make_step(scene))
    state = scene.init(x, v, omega, params=params)
    kept = {0: state}
    for s in range(1, n_steps + 1):
        state = step(state, params)
        if s % EVERY == 0:
            kept[s] = state

    def ours(s):
        state = kept[s // EVERY * EVERY]
        for _ in range(s % EVERY):
            state = step(state, params)
        return state

    def peer(s):
        return cl.run_lammps(x, v, omega, radius, mass, box, 0, 0, 0, 0, dt, skin, s, **cl.peer_law(style),
                             **peer_extra)

    out = {"style": style, "scene": where, "n": n, "skin": skin, "steps_searched": n_steps}
    if spin_difference(ours(n_steps), peer(n_steps)).max() < THRESHOLD:
        return {**out, "first_step": None}
    lo, hi = 0, n_steps
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if spin_difference(ours(mid), peer(mid)).max() < THRESHOLD else (lo, mid)
    before, lammps = ours(hi - 1), peer(hi)
    after = step(before, params)
    differ = spin_difference(after, lammps)
    # both codes rebuild on the same rule (a sphere has moved skin/2 since the last rebuild)
    rebuilt = not np.array_equal(np.asarray(before.neighbors.reference_position),
                                 np.asarray(after.neighbors.reference_position))
    background = float(spin_difference(before, peer(hi - 1)).max())  # a jump, or the chaos's growth
    pair_history, wall_history = before.history
    idx = np.asarray(before.neighbors.idx)
    touching = np.any([np.asarray(c) != 0 for c in pair_history["roll"]], axis=0)  # contacts carry xi_r
    spheres = np.flatnonzero(differ > THRESHOLD)
    contacts = sorted({(min(int(a), int(b)), max(int(a), int(b))) for a in spheres
                       for slot, b in enumerate(idx[a]) if b < n and touching[a, slot]})

    def negated(pairs):
        sign = np.ones(idx.shape)
        for a, b in pairs:
            sign[a, idx[a] == b] = -1.0
            sign[b, idx[b] == a] = -1.0
        flipped = {"roll": Vec3(*(c * sign for c in pair_history["roll"]))}
        if "twist" in pair_history:  # the twist angle, (omega_i - omega_j) . n integrated, is symmetric too
            flipped["twist"] = pair_history["twist"] * sign
        state = before.replace(history=({**pair_history, **flipped}, wall_history))
        return float(spin_difference(step(state, params), lammps).max())

    best = (float(differ.max()), ())
    if len(contacts) <= 12:
        for r in range(1, len(contacts) + 1):
            for pairs in itertools.combinations(contacts, r):
                best = min(best, (negated(pairs), pairs))
    return {**out, "first_step": int(hi), "spin_difference_before": background,
            "spin_difference": float(differ.max()), "spheres": spheres.tolist(),
            "contacts_searched": [list(p) for p in contacts], "negated": [list(p) for p in best[1]],
            "spin_difference_negated": best[0], "rebuilt": rebuilt, "lammps_version": int(lammps["lammps_version"])}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", type=int, nargs="*", help=f"indices of compare_laws.STYLES (default {ROLLING})")
    ap.add_argument("--steps", type=int, default=4000)
    add_results_arguments(ap, cl.RESULTS)
    args = ap.parse_args()
    if render_committed(args, "lammps_rolling_transfer", render):
        return
    rows = []
    for where in ("gas", "bed"):
        for k in ROLLING if args.only is None else args.only:
            rows.append(first_departure(k, args.steps, where=where))
            print(json.dumps(rows[-1]), flush=True)
    if args.only is not None:
        return
    write_results(args.out, "lammps_rolling_transfer", rows, render)


def render(rows, out):
    """Write lammps_rolling_transfer.md from its rows."""
    version = next((r["lammps_version"] for r in rows if "lammps_version" in r), "")
    lines = [
        "# Where the rolling laws part from LAMMPS: the rolling and twisting histories at its re-neighbourings",
        "",
        f"`python benchmarks/peer/rolling_transfer.py`, LAMMPS {version}, the gas and the bed of `lammps_laws.md` "
        f"({rows[0]['n']} spheres, skin {rows[0]['skin']}). *First step*: the first whose spins differ by more "
        f"than {THRESHOLD:g} of the largest (bisection). *Negated*: the set of contacts (sphere indices) whose "
        "rolling displacement and twist angle, negated in jaxrot's state one step before, bring jaxrot's step "
        "closest to LAMMPS'; the spin differences (over the largest spin) of the step before, of the step, and "
        "of the step with that negation. *Rebuilt*: whether the lists were rebuilt at that step (both codes "
        "rebuild on the same rule).",
        "",
        "| LAMMPS law | scene | first step | rebuilt | spin difference: the step before | at the step | "
        "negated contacts | at the step, negated |",
        "|---|---|---:|---|---:|---:|---|---:|",
    ]
    for r in rows:
        if r["first_step"] is None:
            lines.append(f"| `{r['style']}` | {r.get('scene', 'gas')} | none in {r['steps_searched']} | | | | | |")
        else:
            pairs = ", ".join(f"{a}-{b}" for a, b in r["negated"]) or "none helps"
            lines.append(f"| `{r['style']}` | {r.get('scene', 'gas')} | {r['first_step']} | "
                         f"{'yes' if r['rebuilt'] else 'no'} | "
                         f"{r['spin_difference_before']:.1e} | "
                         f"{r['spin_difference']:.1e} | {pairs} | {r['spin_difference_negated']:.1e} |")
    lines += [
        "",
        "Where the negated set brings the step back to the difference of the step before, LAMMPS has negated "
        "those contacts' rolling displacement (and twist angle) at that step, a step at which the lists were "
        "rebuilt. That is what its fix neigh/history does when it hands a contact's history to the other atom "
        "(where the atom that owns the contact changes; ownership is not inspected here): right for the "
        "tangential displacement, wrong for the rolling and twisting ones, which are the same seen from either "
        "sphere. jaxrot keeps them as they are, so these rows of `lammps_laws.md` agree with LAMMPS up to the "
        "first such rebuild and not after. One to three contacts were searched and one negated in each row; the "
        "twist angle's negation is not tested apart from the rolling displacement's (the tsuji rows negate "
        "both, the JKR rows have no twisting). Where no set helps and the step before differs about as much, the "
        "difference grew smoothly: the scene's chaos (compare the nudged-LAMMPS column of `lammps_laws.md`), "
        "not an event.",
    ]
    with open(os.path.join(out, "lammps_rolling_transfer.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
