"""jaxrot's walls against LAMMPS' granular walls, float64, on identical scenes.

    python benchmarks/peer/compare_walls.py [--quick]

Each scene runs in both codes with LAMMPS' scheme (velocity Verlet, half-step
velocities in the forces: `damping_velocity="half_step"`, the same skin) and
the pair's law on the walls (`fix wall/gran granular <coeff> ...`, `fix
wall/gran/region granular <coeff> region ...`), for a linear history law and a
Hertz-Mindlin one (whose effective radius against a curved wall is LAMMPS'
R r_w / (R + r_w), r_w = -2 r_c inside a cylinder: `Cylinder.curvature_radius`):

- a silo: spheres thrown across a vertical cylinder (`zcylinder`) falling onto a floor;
- a vibrated bed: spheres on a floor moving with LAMMPS' `wiggle` (`Wiggle`);
- a conveyor: spheres landing on a floor sliding in its own plane, LAMMPS'
  `shear` (`Rigid(velocity=...)`);
- a rotating drum: spheres in a horizontal cylinder turning about its axis, a
  LAMMPS cylinder region with `rotate` (`Cylinder(..., motion=Rigid(angular_velocity=...))`).

Reported as in compare_laws.py: positions (minimum image along periodic axes)
over the smallest radius, velocities and spins over the largest, the kinetic
energy relative, and LAMMPS against itself from positions nudged by 1e-15
(the floor set by the scene's chaos). Both codes use the same coordinates
(the silo runs in free space in jaxrot, whose periodic box has its corner at
the origin, since a zcylinder's axis is x = y = 0): a shift of the origin
alone changes every drift's roundoff, which the chaos grows (measured: the
drum 50-200x above the floor with the region shifted by half the box, at it
without).

Writes benchmarks/results/lammps_walls.{json,md}. Needs `pip install lammps mpich`.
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
from compare_laws import NUDGE, RESULTS, advance, differences, lammps_and_nudged, lightest_dt  # noqa: E402

LAWS = [
    "hooke 2e5 20 tangential linear_history 5e4 0.5 0.5 damping velocity",
    "hertz/material 1e6 0.5 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji",
]
G = 50.0
W_DRUM = 1.5  # the drum's angular velocity
WIGGLE = (0.15, 0.4)  # amplitude, period
SHEAR = 1.0




def scene_setup(name, n, seed):
    """The scene `name`, a dict: x, v, omega, radius, mass, box, walls (jaxrot's), peer (run_lammps' walls and
    options), gravity, periodic (the periodic axes); the same coordinates in both codes."""
    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.4, 0.6, n)
    if name == "silo":  # in free space (jaxrot) / a closed box (LAMMPS): the zcylinder's axis is x = y = 0 in both
        r_c, side, height = 2.6, 7.0, 40.0
        pts = [(a, b) for a in (-1.25, 0, 1.25) for b in (-1.25, 0, 1.25) if a * a + b * b < 2.0**2]
        x = np.array([(a, b, 0.7 + 1.25 * k) for k in range(n // len(pts) + 1) for a, b in pts][:n])
        walls = [jaxrot.Plane((0, 0, 0), (0, 0, 1)), jaxrot.Cylinder((0, 0, 0), (0, 0, 1), r_c)]
        peer = dict(walls=["zplane 0 NULL", f"zcylinder {r_c}"], boundary="f f f", box_lo=(-side / 2, -side / 2, 0))
        gravity, periodic, box = (0, 0, -G), [], np.array([side, side, height])
    elif name in ("wiggle", "shear"):
        side, height = 4.5, 30.0
        per = int(side // 1.25)
        cells = [(i, j, k) for k in range(n // per**2 + 1) for j in range(per) for i in range(per)][:n]
        x = (np.array(cells, float) + 0.5) * [side / per, side / per, 1.25]
        x[:, 2] += 0.05 - 0.625 + 0.6
        if name == "wiggle":
            motion, text = jaxrot.walls.Wiggle((0, 0, WIGGLE[0]), WIGGLE[1]), f"wiggle z {WIGGLE[0]} {WIGGLE[1]}"
        else:
            motion, text = jaxrot.walls.Rigid(velocity=(SHEAR, 0, 0)), f"shear x {SHEAR}"
        walls = [jaxrot.Plane((0, 0, 0), (0, 0, 1), motion=motion)]
        peer = dict(walls=[f"zplane 0 NULL {text}"], boundary="p p f")
        gravity, periodic, box = (0, 0, -G), [0, 1], np.array([side, side, height])
    elif name == "drum":
        r_d, side, length = 3.0, 8.0, 4.0
        centre = np.array([side / 2, side / 2, 0.0])
        pts = [(a, b) for a in np.arange(-2.5, 2.6, 1.25) for b in np.arange(-2.5, 2.6, 1.25)
               if a * a + b * b < 2.3**2]
        x = np.array([(a, b, 0.5 + 1.25 * k) for k in range(3) for a, b in pts])[:n] + centre
        motion = jaxrot.walls.Rigid(angular_velocity=(0, 0, W_DRUM), center=centre)
        walls = [jaxrot.Cylinder(centre, (0, 0, 1), r_d, motion=motion)]
        a = side / 2  # the region on jaxrot's axis: the same coordinates in both codes
        peer = dict(walls=[f"region cylinder z {a} {a} {r_d} -1 {length + 1} side in open 1 open 2 "
                           f"rotate v_theta {a} {a} 0 0 0 1"],
                    variables=[f"theta equal {W_DRUM}*step*dt"], boundary="f f p")
        gravity, periodic, box = (0, -G, 0), [2], np.array([side, side, length])
    else:
        raise ValueError(name)
    n = len(x)
    radius = radius[:n]
    v = 0.1 * rng.normal(size=(n, 3))
    if name == "silo":  # across the silo: the spheres hit its wall before they settle
        v[:, :2] = 2.0 * rng.normal(size=(n, 2))
    return dict(x=x, v=v, omega=0.1 * rng.normal(size=(n, 3)), radius=radius,
                mass=(radius / 0.5) ** 3, box=box, walls=walls, peer=peer, gravity=np.array(gravity, float),
                periodic=periodic)


def compare(name, law_text, steps, n, seed=0, skin=0.2):
    """Rows for one scene and one law: the differences of compare_laws.differences after each of `steps`."""
    law, params = jaxrot.laws.from_lammps(law_text)
    s = scene_setup(name, n, seed)
    dt = lightest_dt(law, params, s["mass"], s["radius"])
    scene = jaxrot.Scene(s["radius"], s["mass"], box=None if name == "silo" else s["box"], dt=dt, law=law,
                         damping_velocity="half_step",
                         skin=skin, orientation=None, walls=s["walls"], gravity=s["gravity"])
    rows = []
    for target, state in advance(scene, scene.init(s["x"], s["v"], s["omega"], params=params), params, steps):
        args = (s["v"], s["omega"], s["radius"], s["mass"], s["box"], 0, 0, 0, 0, dt, skin, target)
        kw = dict(gravity=s["gravity"], pair_coeff=law_text, **s["peer"])
        peer, nudged = lammps_and_nudged(s["x"], *args, **kw)
        rows.append({
            "scene": name, "law": law_text, "steps": target, "n": len(s["x"]), "dt": dt,
            **differences(state, peer, nudged, s["box"], s["periodic"], s["radius"], s["mass"]),
            "lammps_version": peer["lammps_version"],
        })
        print(json.dumps(rows[-1]), flush=True)
    return rows


SCENES = ("silo", "wiggle", "shear", "drum")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="32 spheres, 1000 steps, nothing written")
    ap.add_argument("--only", nargs="*", choices=SCENES, help="the scenes to run (default all)")
    ap.add_argument("--out", default=RESULTS)
    args = ap.parse_args()
    n, steps = (32, (1000,)) if args.quick else (64, (1000, 2000, 4000, 8000))
    rows = []
    for name in args.only or SCENES:
        for law_text in LAWS:
            rows += compare(name, law_text, steps, n)
    if args.quick or args.only:
        return
    with open(os.path.join(args.out, "lammps_walls.json"), "w") as f:
        json.dump(rows, f, indent=1)
    lines = [
        "# jaxrot's walls against LAMMPS' granular walls (float64)",
        "",
        f"`python benchmarks/peer/compare_walls.py`, LAMMPS {rows[0]['lammps_version']}, both codes with LAMMPS' "
        "scheme (velocity Verlet, half-step velocities in the forces), skin 0.2, dt = t_c/50 of the lightest "
        "pair, radii 0.4-0.6, mass ~ R^3, gravity 50, the pair's law on the walls. Differences after `steps` "
        "steps: positions over the smallest radius (minimum image along periodic axes), velocities and spins over "
        "the largest, kinetic energy relative; *LAMMPS vs nudged LAMMPS*: LAMMPS against itself from positions "
        f"scaled by (1 + {NUDGE:g}), the floor set by the scene's own chaos.",
        "",
        "| scene | jaxrot walls | LAMMPS walls |",
        "|---|---|---|",
        "| silo | `Plane` floor, `Cylinder(r_c=2.6)` about the z axis, free space | `zplane 0 NULL`, `zcylinder 2.6`, "
        "a closed box |",
        f"| wiggle | `Plane(motion=Wiggle((0, 0, {WIGGLE[0]}), {WIGGLE[1]}))` | "
        f"`zplane 0 NULL wiggle z {WIGGLE[0]} {WIGGLE[1]}` |",
        f"| shear | `Plane(motion=Rigid(velocity=({SHEAR}, 0, 0)))` | `zplane 0 NULL shear x {SHEAR}` |",
        f"| drum | `Cylinder(r_c=3, motion=Rigid(angular_velocity=(0, 0, {W_DRUM})))`, gravity along -y, periodic "
        f"along the axis | region `cylinder z 4 4 3 -1 5 side in open 1 open 2 rotate v_theta 4 4 0 0 0 1`, "
        f"theta = {W_DRUM} t |",
        "",
        "| scene | law (pair_coeff) | steps | contacts/sphere | x | LAMMPS vs nudged LAMMPS, x | v | omega | "
        "kinetic |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ] + [f"| {r['scene']} | `{r['law']}` | {r['steps']} | {r['contacts_per_sphere_lammps']:.2f} | {r['x']:.1e} | "
         f"{r['lammps_vs_nudged_lammps_x']:.1e} | {r['v']:.1e} | {r['omega']:.1e} | {r['kinetic']:.1e} |"
         for r in rows]
    with open(os.path.join(args.out, "lammps_walls.md"), "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
