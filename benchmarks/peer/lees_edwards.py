"""Lees-Edwards boundaries, jaxrot against LAMMPS' sheared triclinic box, float64.

    python benchmarks/peer/lees_edwards.py [--quick]

jaxrot: `Scene(box=..., lees_edwards=jaxrot.LeesEdwards(rate, flow="x", gradient="z"))`, LAMMPS' scheme
(`damping_velocity="half_step"`: velocity Verlet with the half-step velocities in the forces), the law from
`jaxrot.laws.from_lammps(<pair_coeff text>)`. LAMMPS 22 Jul 2025 (PyPI wheel, 1 thread, its library interface
in a child process): `region prism 0 Lx 0 Ly 0 Lz 0 0 0`, `boundary p p p`, `comm_modify vel yes`,
`pair_style granular` / `pair_coeff * * <text>`, `fix nve/sphere`, `fix deform 1 xz erate RATE remap v` (flip
on, the default), `neighbor <jaxrot's skin> bin`, `neigh_modify delay 0 every 1 check yes`, atom sorting off.
The tilt xz is the x offset of the box one edge Lz up (LAMMPS' `fix deform` page: erate's tilt grows as
rate * Lz * t, i.e. jaxrot's s(t) = U t, U = rate Lz; a flip, at |xz| > Lx / 2, changes it by Lx, the same
lattice of images).

What LAMMPS does when (read in the LAMMPS source, src/, of the current development version; the installed
22 Jul 2025 refuses `fix deform 0`, which later versions accept, and otherwise behaves as read: the tilts
recorded below):
    * `FixDeform::setmask` asks for END_OF_STEP when Nevery > 0; `FixDeform::end_of_step` (through
      `update_box` and `apply_strain`) sets the tilt target rate * h_zz * (ntimestep - beginstep) * dt (erate,
      no elongation) and `update_domain` writes it to `domain->xz` and calls `set_global_box`. In a step
      (`Verlet::run`: initial_integrate, then the ghosts' exchange or forward communication, force,
      final_integrate, end_of_step) the box of step n's forces is therefore the one end_of_step left at step
      n - 1: tilt s(n - 1) = U (n - 1) dt (s(0) at the setup's forces and at step 1). Later LAMMPS versions
      accept Nevery = 0, which moves the update to POST_INTEGRATE (`FixDeform::post_integrate`), before the
      forces, so that step n's forces see s(n) as jaxrot's do; 22 Jul 2025 answers "Fix deform Nevery must
      be > 0".
    * The ghosts: `AtomVec::pack_comm_vel` (every step's forward communication with `comm_modify vel yes`)
      puts a ghost one box up at x + (xz, yz, Lz) with the current `domain->xz`, and with `deform_vremap`
      (remap v) its velocity at v + h_rate[4] ê_x (dvx = pbc[0] h_rate[0] + pbc[5] h_rate[5] + pbc[4]
      h_rate[4]); `AtomVec::pack_border_vel` does the same at a rebuild (positions in lamda coordinates,
      turned back with the current tilt). h_rate[4] = rate * Lz (`FixDeform::init`), U to rounding.
    * Owned atoms are wrapped only at a rebuild: `Domain::pbc` (triclinic: lamda coordinates) moves an atom
      that left through a z face by one lamda edge, i.e. by (xz, 0, Lz) with the tilt of that step, and with
      `deform_vremap` its velocity by h_rate[4] along x. Between rebuilds an atom may sit outside the box.
So LAMMPS' images are one step behind jaxrot's (jaxrot's step n drifts, wraps and computes its forces with
s(n), `jaxrot.simulate.kick_drift`), with the same image velocity U: a contact through the face sees its
partner's image U dt further back along the flow, a force difference of order k_n U dt, so the trajectories
part at first order in dt. jaxrot's library is left as it is; this script shows the term: the codes'
difference falls in proportion to dt, and jaxrot given LAMMPS' ordering (a `LeesEdwards` whose `shift` at
step n is s(n - 1), made here, not in the library: every use of the slide goes through `shift`, and the list's
`slid` differences are unchanged) agrees with LAMMPS to roundoff.

Compared in canonical form: for each LAMMPS atom k = floor(z / Lz), z -= k Lz, x -= k xz (the box's tilt at
that step), v_x -= k h_rate, then x and y modulo the box (jaxrot's state is already so); a pair of copies on
opposite sides of a z face is brought together the same way before the difference. Reported: the largest
position, velocity and spin differences at several steps (absolute: radii 0.5, masses 1); beside them LAMMPS
against itself from positions scaled by (1 + 1e-15), the floor that the scene's own chaos sets.

Cases: (1) the two spheres of tests/test_lees_edwards.py colliding obliquely through the face (box 6 x 5 x 6,
rate 0.4, its law as LAMMPS text, 0.6 time units), at six dt from 2e-4 to 2.5e-5, and the same sweep for two
laws whose force is continuous where a contact starts and opens; (2) a sheared gas of 64 spheres (4^3 lattice
jittered, box 5^3, random velocities of unit spread on the shear's profile, total momentum zero),
`hertz/material` with `tangential mindlin`, contacts forming and breaking and the lists rebuilt, at dt and
dt / 2 for the same time, and four members of it for 40000 steps (steady shear: a statistical comparison).
For the gas also the shear stress sigma_xz each step: jaxrot's `jaxrot.stress`
(kinetic part with the velocities less rate (z - Lz / 2), contact part the law's forces at the state) against
LAMMPS' `compute pressure` with `compute temp/deform` (kinetic part `ke`, with the velocities less the
streaming velocity h_rate * lamda_z = rate z: the same as jaxrot's for xz while the total z momentum is zero)
and the pair part (`pair`, the virial sum of dx_a F_b over pairs, from the forces of the step: the half-step
velocities); jaxrot's contact part is shown as `jaxrot.stress` defines it (the step's end velocities) and with
the half-step velocities LAMMPS' forces saw. LAMMPS keeps the six components of a symmetric tensor; its pxz is
branch along x, force along z, jaxrot's sigma[0, 2] (the test's sigma_zx, branch along z, force along x, the
boundaries' work rate, is sigma[2, 0], reported beside it).

Writes benchmarks/results/lammps_lees_edwards.{json,md} (--render: the .md from the committed .json; --quick:
the two spheres at one dt and the gas for 1000 steps, nothing written; the whole script about 9 minutes on 2
shared cores). Needs `pip install lammps mpich`.
"""

import argparse
import dataclasses
import datetime
import functools
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, "..", ".."))
RESULTS = os.path.join(HERE, "..", "results")
STEM = "lammps_lees_edwards"
NUDGE = 1e-15  # compare_laws.NUDGE: LAMMPS against itself from x (1 + NUDGE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, ".."))
from lammps_peer import (_import_lammps, _num, add_results_arguments, git_commit, render_committed,  # noqa: E402
                         write_results)

# the two spheres: tests/test_lees_edwards.py (_two_spheres, SHEARED); the law's coefficients as LAMMPS reads them
PAIR = dict(box=[6.0, 5.0, 6.0], rate=0.4, dt=2e-4, steps=3000, every=100,
            x=[[2.0, 2.5, 5.6], [1.3, 2.3, 0.35]], v=[[0.0, 0.1, 1.0], [0.3, 0.0, -0.5]],
            omega=[[0.0, 2.0, 0.0], [1.0, 0.0, -1.0]],
            law="hooke 2e4 20 tangential linear_nohistory 0.5 0.5 damping velocity")
# the gas: tests/test_lees_edwards.py's _sheared_gas (4^3 spheres, box 5^3, seed 11), inelastic Hertz-Mindlin
GAS = dict(side=5.0, n_side=4, rate=1.0, speed=1.0, seed=11, dt=2e-4, steps=4000, every=250,
           law="hertz/material 1e6 0.5 0.3 tangential mindlin NULL 1.0 0.5 damping tsuji")
PAIR_DTS = (2e-4, 1.5e-4, 1e-4, 7.5e-5, 5e-5, 2.5e-5)  # the two spheres' dt sweep (the same time)
# the same sweep with laws whose force is continuous where a contact starts or opens (differences only)
PAIR_VARIANTS = (PAIR["law"] + " limit_damping", "hooke 2e4 0 tangential linear_history 5e3 0 0.5")
ENSEMBLE = dict(seeds=(11, 12, 13, 14), steps=40000)  # the steady-shear statistics


# ---- LAMMPS ------------------------------------------------------------------------

def run_lammps(x, v, omega, radius, mass, box, rate, law, dt, skin, n_steps, snapshots, python=None):
    """The sheared box in LAMMPS (a child process, 1 thread): {step: canonical-form (x, v, omega), the tilt,
    LAMMPS' wrapped-or-not raw x}, the stress series (every step's pxx..pyz of `compute pressure` pair and
    kinetic (temp/deform) parts, and the tilt), the neighbour builds, the version."""
    job = dict(x=np.asarray(x, float), v=np.asarray(v, float), omega=np.asarray(omega, float),
               radius=np.broadcast_to(np.asarray(radius, float), (len(x),)).copy(),
               mass=np.broadcast_to(np.asarray(mass, float), (len(x),)).copy(), box=np.asarray(box, float),
               rate=float(rate), law=str(law), dt=float(dt), skin=float(skin), n_steps=int(n_steps),
               snapshots=np.asarray(sorted(snapshots), np.int64))
    python = python or os.environ.get("LAMMPS_PEER_PYTHON") or sys.executable
    env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    with tempfile.TemporaryDirectory(prefix="lammps_le_") as tmp:
        np.savez(os.path.join(tmp, "job.npz"), **job)
        proc = subprocess.run([python, os.path.abspath(__file__), "--child", tmp], env=env, capture_output=True,
                              text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"LAMMPS child failed (rc {proc.returncode}):\n{proc.stdout[-4000:]}\n"
                               f"{proc.stderr[-4000:]}")
        with np.load(os.path.join(tmp, "result.npz")) as f:
            out = {k: f[k] for k in f.files}
    snaps = {}
    for k in job["snapshots"]:
        snaps[int(k)] = {name: out[f"{name}_{k}"] for name in ("x", "v", "omega", "raw_x")}
        snaps[int(k)]["tilt"] = float(out[f"tilt_{k}"])
        snaps[int(k)]["nbuild"] = int(out[f"nbuild_{k}"])
    return {"snapshots": snaps, "stress": out["stress"], "h_rate": float(out["h_rate"]),
            "version": int(out["version"]), "wall_s": float(out["wall_s"])}


def _child(job):
    """Build and run the sheared box in this process; the result dict."""
    lammps = _import_lammps()
    n = len(job["x"])
    box = job["box"]
    lmp = lammps.lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
    lmp.commands_list([
        "units lj", "atom_style sphere", "atom_modify map array sort 0 0.0", "boundary p p p",
        "comm_modify vel yes",
        f"region box prism 0 {_num(box[0])} 0 {_num(box[1])} 0 {_num(box[2])} 0 0 0",
        "create_box 1 box",
    ])
    x = np.mod(job["x"], box)
    if lmp.create_atoms(n, list(range(1, n + 1)), [1] * n, x.ravel().tolist(), job["v"].ravel().tolist()) != n:
        raise RuntimeError("create_atoms lost atoms")
    order = lmp.numpy.extract_atom("id")[:n] - 1
    lmp.numpy.extract_atom("radius")[:n] = job["radius"][order]
    lmp.numpy.extract_atom("rmass")[:n] = job["mass"][order]
    lmp.numpy.extract_atom("omega")[:n] = job["omega"][order]
    total = int(job["n_steps"])
    stress_file = os.path.join(os.path.dirname(job["_path"]), "stress.txt")
    lmp.commands_list([
        "pair_style granular", f"pair_coeff * * {job['law']}",
        f"neighbor {_num(job['skin'])} bin", "neigh_modify delay 0 every 1 check yes",
        f"timestep {_num(job['dt'])}",
        "fix integrate all nve/sphere",
        f"fix shear all deform 1 xz erate {_num(job['rate'])} remap v",
        "compute tdef all temp/deform",
        "compute pk all pressure tdef ke",
        "compute pp all pressure NULL pair",
        "variable tilt equal xz",
        # after fix deform (fixes run in order at end_of_step): the tilt of the step's end, s(n)
        f"fix series all ave/time 1 1 1 c_pk[*] c_pp[*] v_tilt file {stress_file} format ' %.17g'",
        "thermo 0", "thermo_style custom step nbuild",
        # one run of `total` steps for fix deform (start/stop), cut into segments at the snapshots
        f"run 0 start 0 stop {total} post no",
    ])
    get = lambda name: np.array(lmp.numpy.extract_atom(name)[:n])[np.argsort(lmp.numpy.extract_atom("id")[:n])]  # noqa
    h_rate = float(job["rate"]) * box[2]  # FixDeform::init: h_rate[4] = rate * h_zz (erate, no elongation)
    out, done = {}, 0
    t0 = time.perf_counter()
    for k in [int(s) for s in job["snapshots"]]:
        lmp.command(f"run {k - done} start 0 stop {total} pre no post no")
        done = k
        tilt = float(lmp.extract_box()[4])
        raw, v, w = get("x"), get("v"), get("omega")
        cx, cv = canonical_lammps(raw, v, box, tilt, h_rate)
        out.update({f"x_{k}": cx, f"v_{k}": cv, f"omega_{k}": w, f"raw_x_{k}": raw, f"tilt_{k}": tilt,
                    f"nbuild_{k}": int(lmp.get_thermo("nbuild"))})
    out["wall_s"] = time.perf_counter() - t0
    lmp.command("unfix series")  # flush the file
    out["stress"] = np.loadtxt(stress_file, comments="#")
    out["h_rate"] = h_rate
    out["version"] = lmp.version()
    lmp.close()
    return out


def canonical_lammps(x, v, box, tilt, u):
    """LAMMPS' positions and velocities in jaxrot's canonical form: the boxes k = floor(z / Lz) up moved back
    by k (tilt, Lz) and k u along x, then x and y modulo the box."""
    x, v = np.array(x, float), np.array(v, float)
    k = np.floor(x[:, 2] / box[2])
    x[:, 2] -= k * box[2]
    x[:, 0] -= k * tilt
    v[:, 0] -= k * u
    x[:, :2] = np.mod(x[:, :2], box[:2])
    return x, v


# ---- jaxrot ------------------------------------------------------------------------

def jaxrot_modules():
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxrot

    return jax, jnp, jaxrot


def lagged_lees_edwards(rate):
    """A `LeesEdwards` with LAMMPS' ordering: the slide at step n is s(n - 1), one step behind (built here for
    the comparison only; jaxrot's library is unchanged)."""
    _, jnp, jaxrot = jaxrot_modules()

    @dataclasses.dataclass(frozen=True)
    class LaggedLeesEdwards(jaxrot.LeesEdwards):
        def shift(self, box, dt, step, dtype):
            return super().shift(box, dt, jnp.asarray(step) - 1, dtype)

    return LaggedLeesEdwards(rate, flow="x", gradient="z")


@functools.lru_cache(maxsize=None)
def _program(n, box, rate, law_text, dt, every, lagged):
    """(scene, params, the jitted `every`-step scan that records each step's stress parts and the list's
    build step, the jitted stress parts) for n spheres of radius 0.5 and mass 1: one compilation per scene."""
    jax, jnp, jaxrot = jaxrot_modules()
    law, params = jaxrot.laws.from_lammps(law_text)
    le = lagged_lees_edwards(rate) if lagged else jaxrot.LeesEdwards(rate, flow="x", gradient="z")
    box = np.asarray(box, float)
    scene = jaxrot.Scene(np.full(n, 0.5), np.ones(n), box=box, dt=dt, law=law, lees_edwards=le,
                         damping_velocity="half_step")
    step = jaxrot.make_step(scene)
    volume = float(np.prod(box))
    m = jnp.asarray(scene.mass)
    inertia = jnp.asarray(scene.inertia)

    def kinetic(s):
        vp = s.v.at[:, 0].add(-rate * (s.x[:, 2] - 0.5 * box[2]))
        return jnp.einsum("i,ia,ib->ab", m, vp, vp) / volume

    def parts(s):
        total = jaxrot.stress(scene, s, params)
        # the velocities the step's forces saw (LAMMPS' virial): v - dt/2 F/m at the step's end
        half = s.replace(v=s.v - 0.5 * dt * s.force / m[:, None],
                         omega=s.omega - 0.5 * dt * s.torque / inertia[:, None])
        return jnp.stack([total, total - kinetic(s), jaxrot.stress(scene, half, params) - kinetic(half)])

    @jax.jit
    def advance(s):
        def body(s, _):
            s = step(s, params)
            return s, (parts(s), s.neighbors.built_at)

        return jax.lax.scan(body, s, None, length=every)

    return scene, params, advance, jax.jit(parts)


def jaxrot_run(x, v, omega, box, rate, law_text, dt, n_steps, every, lagged=False):
    """jaxrot from the start (radii 0.5, masses 1): the states every `every` steps ({step: (x, v, omega, list
    rebuilds so far)}) and every step's stress (steps + 1, 3 parts, 3, 3): jaxrot.stress, its contact part, and
    the contact part with the half-step velocities."""
    jax, jnp, jaxrot = jaxrot_modules()
    box = np.asarray(box, float)
    scene, params, advance, parts = _program(len(x), tuple(box), float(rate), law_text, float(dt), int(every),
                                             bool(lagged))
    le = scene.lees_edwards
    state = scene.init(jnp.asarray(x, jnp.float64), jnp.asarray(v, jnp.float64), jnp.asarray(omega, jnp.float64),
                       params=params)
    series = [np.asarray(parts(state))[None]]
    snaps, built = {}, [int(state.neighbors.built_at)]
    t0 = time.perf_counter()
    for k in range(every, n_steps + 1, every):
        state, (stress, built_at) = advance(state)
        series.append(np.asarray(stress))
        built += np.asarray(built_at).tolist()
        snaps[k] = (np.asarray(state.x), np.asarray(state.v), np.asarray(state.omega), len(set(built)) - 1)
    if int(state.error) & jaxrot.errors.FATAL:
        raise RuntimeError(jaxrot.errors.describe(int(state.error)))
    return {"snapshots": snaps, "stress": np.concatenate(series), "wall_s": time.perf_counter() - t0,
            "skin": scene.skin, "u": float(le.velocity(box, dt, np.float64))}


# ---- the comparison -------------------------------------------------------------------

def difference(a, b, box, tilt, u):
    """Largest |a - b| of positions, velocities, spins; a, b canonical (x, v, omega); copies on opposite sides of
    a z face brought together (b moved by k (tilt, Lz), k U), then the minimum image along x and y."""
    (xa, va, wa), (xb, vb, wb) = a[:3], b[:3]
    xb, vb = np.array(xb, float), np.array(vb, float)
    k = np.round((xa[:, 2] - xb[:, 2]) / box[2])
    xb[:, 2] += k * box[2]
    xb[:, 0] += k * tilt
    vb[:, 0] += k * u
    d = xa - xb
    d[:, :2] -= box[:2] * np.round(d[:, :2] / box[:2])
    return float(np.abs(d).max()), float(np.abs(va - vb).max()), float(np.abs(np.asarray(wa) - wb).max())


def compare(ours, peer, nudged, box, u):
    rows = []
    for k in sorted(ours["snapshots"]):
        p = peer["snapshots"][k]
        lam = (p["x"], p["v"], p["omega"])
        dx, dv, dw = difference(ours["snapshots"][k], lam, box, p["tilt"], u)
        row = {"steps": k, "x": dx, "v": dv, "omega": dw, "lammps_builds": p["nbuild"],
               "jaxrot_builds": ours["snapshots"][k][3],
               "outside": int(np.sum((p["raw_x"][:, 2] < 0) | (p["raw_x"][:, 2] >= box[2])))}
        if nudged is not None:
            q = nudged["snapshots"][k]
            row["nudged"] = list(difference(lam, (q["x"], q["v"], q["omega"]), box, p["tilt"], u))
        rows.append(row)
    return rows


def tilt_check(peer, box, rate, dt):
    """The largest |xz(n) - s(n)| over the recorded steps, s(n) = rate Lz n dt reduced to (-Lx/2, Lx/2]."""
    steps = peer["stress"][:, 0]
    s = rate * box[2] * steps * dt
    s -= box[0] * np.round(s / box[0])
    d = peer["stress"][:, -1] - s
    d -= box[0] * np.round(d / box[0])
    return float(np.abs(d).max())


def stress_rows(ours, peer, every):
    """The stress quantities at every `every`-th step and their means over the run (steps 1..N), both codes."""
    n = len(ours["stress"]) - 1
    rows = [{"steps": k, **stress_means(ours, peer, k, k)} for k in range(every, n + 1, every)]
    return rows + [{"steps": "mean", **stress_means(ours, peer, 1, n)}]


def series_difference(ours, peer):
    """The largest |jaxrot - LAMMPS| over every step 1..N of kinetic xz, pair xz and the pair pressure (jaxrot's
    contact parts with the half-step velocities), and the largest |LAMMPS| of each."""
    n = len(ours["stress"]) - 1
    out = {}
    for key in ("kinetic_xz", "contact_half_xz", "contact_half_pressure"):
        d, top = 0.0, 0.0
        for k in range(1, n + 1):
            a, b = stress_means(ours, peer, k, k)[key]
            d, top = max(d, abs(a - b)), max(top, abs(b))
        out[key] = [d, top]
    return out


def gas_start(side, n_side, rate, speed, seed):
    """tests/test_lees_edwards.py's _sheared_gas start: (x, v) on the shear's profile, the mean velocity (the
    total momentum) removed before the profile is added."""
    rng = np.random.default_rng(seed)
    box = np.full(3, side)
    g = (np.arange(n_side) + 0.5) * side / n_side
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    x = x + rng.uniform(-0.05, 0.05, x.shape)
    v = speed * rng.normal(size=x.shape)
    v = v - v.mean(axis=0)
    v[:, 0] += rate * (x[:, 2] - 0.5 * side)
    return x, v, box


def one_case(name, x, v, omega, box, rate, law, dt, steps, every, nudged=True, lagged=True, stress=False):
    radius, mass = np.full(len(x), 0.5), np.ones(len(x))
    t0 = time.perf_counter()
    ours = jaxrot_run(x, v, omega, box, rate, law, dt, steps, every)
    snaps = list(range(every, steps + 1, every))
    peer = run_lammps(x, v, omega, radius, mass, box, rate, law, dt, ours["skin"], steps, snaps)
    floor = run_lammps(x * (1 + NUDGE), v, omega, radius, mass, box, rate, law, dt, ours["skin"], steps,
                       snaps) if nudged else None
    entry = {"case": name, "dt": dt, "steps": steps, "t_end": steps * dt, "n": len(x), "law": law, "rate": rate,
             "box": list(map(float, box)), "skin": ours["skin"], "u_jaxrot": ours["u"], "u_lammps": peer["h_rate"],
             "tilt_vs_s": tilt_check(peer, box, rate, dt), "lammps_version": peer["version"],
             "rows": compare(ours, peer, floor, box, peer["h_rate"]),
             "jaxrot_wall_s": ours["wall_s"], "lammps_wall_s": peer["wall_s"]}
    if lagged:
        lag = jaxrot_run(x, v, omega, box, rate, law, dt, steps, every, lagged=True)
        entry["lagged_rows"] = compare(lag, peer, None, box, peer["h_rate"])
        if stress:
            entry["lagged_stress_series"] = series_difference(lag, peer)
    if stress:
        entry["stress"] = stress_rows(ours, peer, every * 4)
    entry["wall_s"] = time.perf_counter() - t0
    for r in entry["rows"]:
        print(json.dumps({"case": name, "dt": dt, **r}), flush=True)
    for r in entry.get("lagged_rows", [])[-1:]:
        print(json.dumps({"case": name, "dt": dt, "lagged": True, **r}), flush=True)
    return entry


def pair_case(dt, law=None):
    """The two spheres for PAIR's time at `dt`: every `every` steps at PAIR's dt, else at six times; with
    another `law`, the differences only (no ordering check, no nudged run)."""
    p = PAIR
    steps = int(round(p["steps"] * p["dt"] / dt))
    every = p["every"] if dt == p["dt"] else steps // 6
    return one_case("two spheres", np.array(p["x"]), np.array(p["v"]), np.array(p["omega"]), np.array(p["box"]),
                    p["rate"], law or p["law"], dt, steps, every, nudged=law is None and dt == p["dt"],
                    lagged=law is None)


def gas_case(scale, steps=None):
    g = GAS
    x, v, box = gas_start(g["side"], g["n_side"], g["rate"], g["speed"], g["seed"])
    dt = g["dt"] / scale
    steps = (steps or g["steps"]) * scale
    return one_case("sheared gas", x, v, np.zeros_like(x), box, g["rate"], g["law"], dt, steps, g["every"] * scale,
                    nudged=True, stress=scale == 1)


QUANTITIES = [  # key, label, LAMMPS' counterpart
    ("kinetic_xz", "kinetic xz", "ke pxz (temp/deform)"),
    ("contact_half_xz", "contact xz, half-step velocities", "pair pxz"),
    ("contact_xz", "contact xz, jaxrot.stress (the step's end velocities)", "pair pxz"),
    ("total_xz", "total xz, jaxrot.stress", "ke + pair pxz"),
    ("contact_half_zx", "contact zx, half-step velocities", None),
    ("contact_half_pressure", "contact pressure (trace / 3), half-step velocities", "pair (pxx + pyy + pzz) / 3"),
]


def stress_means(ours, peer, start, end):
    """Each quantity's mean over steps start..end in both codes ({key: (jaxrot, LAMMPS or None)})."""
    jx = ours["stress"][start:end + 1]
    lm = peer["stress"]
    lm = lm[np.isin(lm[:, 0].astype(int), np.arange(start, end + 1))]
    kin = jx[:, 0] - jx[:, 1]
    pair_p = lm[:, 7:10].sum(1) / 3
    values = {
        "kinetic_xz": (kin[:, 0, 2], lm[:, 5]), "contact_half_xz": (jx[:, 2, 0, 2], lm[:, 11]),
        "contact_xz": (jx[:, 1, 0, 2], lm[:, 11]), "total_xz": (jx[:, 0, 0, 2], lm[:, 5] + lm[:, 11]),
        "contact_half_zx": (jx[:, 2, 2, 0], None),
        "contact_half_pressure": (np.trace(jx[:, 2], axis1=1, axis2=2) / 3, pair_p),
    }
    return {k: (float(a.mean()), None if b is None else float(b.mean())) for k, (a, b) in values.items()}


def gas_ensemble(seeds, steps, every=1000):
    """The gas from `seeds` (the lattice's jitter and the velocities) for `steps` steps in both codes, jaxrot with
    its own ordering: per member the stress means over the second half; over the members each code's mean and
    standard error, the difference in combined standard errors (the trajectories have long parted: a
    statistical comparison)."""
    g = GAS
    members, t_j, t_l = [], 0.0, 0.0
    for seed in seeds:
        x, v, box = gas_start(g["side"], g["n_side"], g["rate"], g["speed"], seed)
        ours = jaxrot_run(x, v, np.zeros_like(x), box, g["rate"], g["law"], g["dt"], steps, every)
        peer = run_lammps(x, v, np.zeros_like(x), np.full(len(x), 0.5), np.ones(len(x)), box, g["rate"], g["law"],
                          g["dt"], ours["skin"], steps, [steps])
        t_j, t_l = t_j + ours["wall_s"], t_l + peer["wall_s"]
        members.append({"seed": int(seed), "means": stress_means(ours, peer, steps // 2 + 1, steps),
                        "spin_y": [float(np.asarray(ours["snapshots"][steps][2])[:, 1].mean()),
                                   float(peer["snapshots"][steps]["omega"][:, 1].mean())],
                        "builds": [ours["snapshots"][steps][3], peer["snapshots"][steps]["nbuild"]]})
        print(json.dumps(members[-1]), flush=True)
    summary = {}
    for key, _, peer_label in QUANTITIES:
        a = np.array([m["means"][key][0] for m in members])
        row = {"jaxrot": [float(a.mean()), float(a.std(ddof=1) / np.sqrt(len(a)))]}
        if peer_label is not None:
            b = np.array([m["means"][key][1] for m in members])
            row["lammps"] = [float(b.mean()), float(b.std(ddof=1) / np.sqrt(len(b)))]
            row["in_se"] = (row["jaxrot"][0] - row["lammps"][0]) / float(np.hypot(row["jaxrot"][1], row["lammps"][1]))
        summary[key] = row
    return {"seeds": [int(s) for s in seeds], "steps": steps, "dt": g["dt"], "t_end": steps * g["dt"],
            "strain": g["rate"] * steps * g["dt"], "averaged_from": steps // 2 + 1, "members": members,
            "summary": summary, "jaxrot_wall_s": t_j, "lammps_wall_s": t_l}


# ---- the report ------------------------------------------------------------------------

def _e(value):
    return f"{value:.1e}"


def _rows_table(entry, steps=None):
    """The position, velocity and spin differences of one run at its snapshots (or the given steps)."""
    lagged = {r["steps"]: r for r in entry.get("lagged_rows", [])}
    out = ["| steps | t | rebuilds jaxrot / LAMMPS | jaxrot - LAMMPS: x, v, omega | jaxrot with LAMMPS' ordering - "
           "LAMMPS | LAMMPS - nudged LAMMPS |", "|---:|---:|---:|---|---|---|"]
    for r in entry["rows"]:
        if steps is not None and r["steps"] not in steps:
            continue
        lag = lagged.get(r["steps"])
        out.append(f"| {r['steps']} | {r['steps'] * entry['dt']:.3g} | {r['jaxrot_builds']} / {r['lammps_builds']} | "
                   f"{_e(r['x'])}, {_e(r['v'])}, {_e(r['omega'])} | "
                   + (f"{_e(lag['x'])}, {_e(lag['v'])}, {_e(lag['omega'])}" if lag else "-") + " | "
                   + (", ".join(_e(c) for c in r["nudged"]) if "nudged" in r else "-") + " |")
    return out


def _sweep_table(entries):
    """Per dt: the differences at the end, over dt, and jaxrot with LAMMPS' ordering against LAMMPS (the largest
    over the snapshots)."""
    out = ["| dt | steps | jaxrot - LAMMPS at the end: x, v, omega | the same over dt | jaxrot with LAMMPS' ordering "
           "- LAMMPS (largest over the run) |", "|---:|---:|---|---|---|"]
    for e in entries:
        r = e["rows"][-1]
        lag = [max(q[c] for q in e["lagged_rows"]) for c in ("x", "v", "omega")]
        out.append(f"| {e['dt']:g} | {e['steps']} | {_e(r['x'])}, {_e(r['v'])}, {_e(r['omega'])} | "
                   f"{r['x'] / e['dt']:.2f}, {r['v'] / e['dt']:.1f}, {r['omega'] / e['dt']:.1f} | "
                   f"{', '.join(_e(c) for c in lag)} |")
    return out


def _dt_table(entries, times):
    """The differences at the same times for each dt, and the ratio of successive dt's."""
    head = "| t | " + " | ".join(f"dt = {e['dt']:g}: x, v, omega" for e in entries) + " | ratios x (dt / (dt/2)) |"
    out = [head, "|---:|" + "---|" * len(entries) + "---|"]
    for t in times:
        cells, xs = [], []
        for e in entries:
            k = int(round(t / e["dt"]))
            r = next(r for r in e["rows"] if r["steps"] == k)
            cells.append(f"{_e(r['x'])}, {_e(r['v'])}, {_e(r['omega'])}")
            xs.append(r["x"])
        ratios = ", ".join(f"{a / b:.2f}" for a, b in zip(xs[:-1], xs[1:]))
        out.append(f"| {t:.3g} | " + " | ".join(cells) + f" | {ratios} |")
    return out


def _pair_note(pair, variants):
    """What the dt sweep shows, from its numbers."""
    per = np.array([e["rows"][-1]["v"] / e["dt"] for e in pair])
    lag = max(max(q[c] for q in e["lagged_rows"]) for e in pair for c in ("x", "v", "omega"))
    spread = "; ".join(f"`{w['law']}` {min(r['v'] / r['dt'] for r in w['rows']):.3g}-"
                       f"{max(r['v'] / r['dt'] for r in w['rows']):.3g}" for w in variants)
    return (f"The difference is first order: |dv| / dt stays between {per.min():.3g} and {per.max():.3g} over a "
            f"factor {pair[0]['dt'] / pair[-1]['dt']:g} in dt, and with LAMMPS' ordering jaxrot agrees with "
            f"LAMMPS to {lag:.1e} at every dt. |dv| / dt gathers near two values rather than one: the test's "
            "law's normal force jumps where the contact starts and where it opens (the dashpot's eta v_n, no "
            "limit_damping), so whether the image's U dt moves the contact's first or last step by one changes "
            "the impulse by about eta v_n dt, itself first order and larger. Laws whose force is continuous there "
            f"narrow the spread (|dv| / dt over the same dt: {spread}).")


def _gas_note(gas):
    lags = [max(max(q[c] for q in e["lagged_rows"]) for c in ("x", "v", "omega")) for e in gas]
    floors = [max(e["rows"][-1]["nudged"]) for e in gas]
    first = [e["rows"][1]["x"] for e in gas]
    return (f"Halving dt halves the difference at the first contacts through the faces (t = "
            f"{gas[0]['rows'][1]['steps'] * gas[0]['dt']:g}: {_e(first[0])} against {_e(first[1])}); later the "
            "gas's chaos (LAMMPS against its nudged self grows from 1e-15 to "
            f"{_e(floors[0])} by t = {gas[0]['t_end']:g}) and the contacts' first and last steps (as for the two "
            "spheres) mix the two runs' first-order terms, so the ratio wanders. With LAMMPS' ordering jaxrot "
            f"agrees with LAMMPS to {_e(lags[0])} at dt and {_e(lags[1])} at dt / 2 (the largest over the run, "
            f"positions, velocities and spins), LAMMPS against its nudged self {_e(floors[0])} and "
            f"{_e(floors[1])} at the end.")


def render(data, out):
    cases = data["cases"]
    pair = [c for c in cases if c["case"] == "two spheres"]
    gas = [c for c in cases if c["case"] == "sheared gas"]
    p0, g0 = pair[0], gas[0]
    lines = [
        "# Lees-Edwards boundaries: jaxrot against LAMMPS' sheared triclinic box",
        "",
        f"`python benchmarks/peer/lees_edwards.py` ({data['date']}, commit {data['commit']}, {data['machine']}; "
        f"LAMMPS {p0['lammps_version']}, 1 thread), float64, LAMMPS' scheme in both (velocity Verlet, the half-step "
        "velocities in the forces: jaxrot's `damping_velocity=\"half_step\"`), the same law text "
        "(`jaxrot.laws.from_lammps`), the same skin. jaxrot: `Scene(box=..., lees_edwards=jaxrot.LeesEdwards(rate, "
        "flow=\"x\", gradient=\"z\"))`; LAMMPS: a triclinic periodic box (`region prism`, tilt 0 at the start), "
        "`fix deform 1 xz erate RATE remap v`, `comm_modify vel yes`, `fix nve/sphere`, `pair_style granular`. "
        "The script's docstring explains every choice.",
        "",
        "## Which slide LAMMPS' forces see",
        "",
        "Read in LAMMPS' source (src/, the development version; the installed 22 Jul 2025 behaves so, as the runs "
        "below show):",
        "",
        "* `FixDeform::setmask` asks for END_OF_STEP (Nevery > 0); `FixDeform::end_of_step` -> `update_box` -> "
        "`apply_strain` sets the xz target rate * Lz * (ntimestep - beginstep) * dt and `update_domain` writes it "
        "to `domain->xz` (`set_global_box`). `Verlet::run` does initial_integrate, then the ghosts' communication, "
        "the forces, final_integrate, end_of_step: step n's forces see the tilt end_of_step left at step n - 1, "
        "**s(n - 1)** = U (n - 1) dt (and s(0) at the setup and at step 1). jaxrot's step n drifts, wraps and "
        "computes its forces with s(n) (`jaxrot.simulate.kick_drift`, `le.at(..., step + 1)`). Later LAMMPS "
        "versions take Nevery = 0, which moves the update to `FixDeform::post_integrate`, before the forces "
        "(s(n), as jaxrot); 22 Jul 2025 refuses it (\"Fix deform Nevery must be > 0\").",
        "* The ghosts (`AtomVec::pack_comm_vel` every step with `comm_modify vel yes`, `AtomVec::pack_border_vel` at "
        "a rebuild): one box up at x + (xz, yz, Lz) with the current `domain->xz`, and with `remap v` "
        "(`deform_vremap`) the velocity v + h_rate[4] ê_x; h_rate[4] = rate Lz (`FixDeform::init`), jaxrot's U to "
        f"rounding ({p0['u_lammps']!r} against jaxrot's phase velocity {p0['u_jaxrot']!r} here).",
        "* Owned atoms are wrapped only at a rebuild (`Domain::pbc`, lamda coordinates in a triclinic box): one "
        "that left through a z face moves by (xz, 0, Lz) of that step and, with `deform_vremap`, by h_rate[4] "
        "along x; between rebuilds it sits outside the box. jaxrot wraps at the step it crosses.",
        "",
        f"The recorded tilt after step n (`fix ave/time` after `fix deform`) equals s(n) = rate Lz n dt (modulo the "
        f"flips by Lx) to {max(c['tilt_vs_s'] for c in cases):.1e} in every run. So LAMMPS' images are one step "
        "behind jaxrot's with the same image velocity: a contact through a z face sees its partner's image U dt "
        "further back along the flow, a force difference of order k_n U dt. The codes part at first order in dt "
        "(the tables' ratios: about 2 when dt halves), and jaxrot given LAMMPS' ordering -- a `LeesEdwards` whose "
        "`shift` at step n is s(n - 1), made in this script only; the library is unchanged -- agrees with LAMMPS "
        "to roundoff.",
        "",
        "Differences are absolute (radii 0.5, masses 1), the largest over spheres and components, in canonical "
        "form (LAMMPS' atoms k = floor(z / Lz) boxes up moved back by k (xz, Lz) and k h_rate along x, then x and "
        "y modulo the box; copies on opposite sides of a face brought together). *LAMMPS - nudged LAMMPS*: "
        "LAMMPS against itself from positions scaled by (1 + 1e-15), the floor the scene's own chaos sets. "
        "Rebuilds: the neighbour lists built so far (jaxrot rebuilds at 2 max|d| + |slide| > skin, LAMMPS at max|d| "
        "> skin / 2 with its box-change check).",
        "",
        "## Two spheres colliding through the sliding face",
        "",
        f"tests/test_lees_edwards.py's first case: box {' x '.join(f'{b:g}' for b in p0['box'])}, rate {p0['rate']:g} "
        f"(U = {p0['u_jaxrot']:g}), sphere A at z = 5.6 moving up, B near the bottom: A meets B's image above the "
        f"top face, obliquely, with friction (`{p0['law']}`); {p0['steps']} steps of dt = {p0['dt']:g}.",
        "",
    ] + _rows_table(p0, {100, 200, 300, 500, 1000, 2000, 3000}) + [
        "",
        f"The same {p0['t_end']:g} time units at {len(pair)} values of dt:",
        "",
    ] + _sweep_table(pair) + [
        "",
        _pair_note(pair, data.get("pair_variants", [])),
        "",
        "## A sheared gas",
        "",
        f"{g0['n']} spheres (a 4^3 lattice jittered by 0.05, box {g0['box'][0]:g}^3, packing fraction "
        f"{g0['n'] * np.pi / 6 / np.prod(g0['box']):.2f}), velocities of unit spread on the shear's profile, total "
        f"momentum zero, no spin; rate {g0['rate']:g} (U = {g0['u_jaxrot']:g}), `{g0['law']}`; {g0['steps']} steps "
        f"of dt = {g0['dt']:g} (strain {g0['rate'] * g0['t_end']:g}).",
        "",
    ] + _rows_table(g0) + [
        "",
        "At dt and dt / 2 (the same times):",
        "",
    ] + _dt_table(gas, [r["steps"] * g0["dt"] for r in g0["rows"]][1::2]) + [
        "",
        _gas_note(gas),
        "",
        "### The shear stress",
        "",
        "jaxrot: `jaxrot.stress` (kinetic part with the velocities less rate (z - Lz / 2), contact part the law's "
        "forces at the state, dt = 0, with the step's end velocities), and its contact part with the half-step "
        "velocities the step's forces saw (v - dt/2 F/m). LAMMPS: `compute pressure tdef ke` with `compute tdef all "
        "temp/deform` (the velocities less the streaming velocity h_rate lamda_z = rate z: the same xz as jaxrot's "
        "profile while the total z momentum is zero, as here) and `compute pressure NULL pair` (the virial of the "
        "step's pair forces, from the half-step velocities), every step through `fix ave/time`. LAMMPS' pxz is "
        "the sum of dx F_z over pairs, jaxrot's sigma[0, 2] (branch along x, force along z); the boundaries' "
        "traction, the flux of x momentum across z planes (the test's sigma_zx, the work rate V rate sigma_zx), "
        "is sigma[2, 0], which LAMMPS' six-component tensor does not have (the two differ by the contacts' "
        "torques on the spheres, large while the spheres spin up).",
        "",
        "| step | kinetic xz: jaxrot / LAMMPS | contact xz: jaxrot.stress / half-step / LAMMPS pair | contact zx "
        "(half-step) | contact pressure: half-step / LAMMPS pair |",
        "|---|---|---|---:|---|",
    ]
    for r in g0["stress"]:
        f = lambda key, i=0: f"{r[key][i]:.5g}"  # noqa: E731
        lines.append(f"| {r['steps']} | {f('kinetic_xz')} / {f('kinetic_xz', 1)} | {f('contact_xz')} / "
                     f"{f('contact_half_xz')} / {f('contact_half_xz', 1)} | {f('contact_half_zx')} | "
                     f"{f('contact_half_pressure')} / {f('contact_half_pressure', 1)} |")
    rows = {r["steps"]: r for r in g0["rows"]}
    first = g0["stress"][0]["steps"]
    lines += ["", f"At step {first} the trajectories are still close ({_e(rows[first]['x'])} in position) and jaxrot's "
              "half-step contact part equals LAMMPS' pair part to the digits shown; later instants differ as the "
              "trajectories part (a contact's force changes by its whole value over a small change of its "
              "overlap); the run means agree to a few per mille to a per cent."]
    lag = g0.get("lagged_stress_series")
    if lag:
        last = max(g0["lagged_rows"], key=lambda r: r["steps"])
        lines += ["", "jaxrot with LAMMPS' ordering against LAMMPS, every step of the run: the largest difference "
                  f"of kinetic xz {_e(lag['kinetic_xz'][0])} (of values up to {lag['kinetic_xz'][1]:.2g}), of "
                  f"the pair xz {_e(lag['contact_half_xz'][0])} (up to {lag['contact_half_xz'][1]:.2g}), of the "
                  f"pair pressure {_e(lag['contact_half_pressure'][0])} (up to "
                  f"{lag['contact_half_pressure'][1]:.2g}); the positions differ by {_e(last['x'])} at the end, LAMMPS "
                  f"from its nudged start by {_e(rows[last['steps']]['nudged'][0])}."]
    ens = data.get("ensemble")
    if ens:
        lines += [
            "",
            f"### Steady shear, {len(ens['seeds'])} members",
            "",
            f"The gas from seeds {', '.join(map(str, ens['seeds']))} (jitter and velocities), {ens['steps']} steps of "
            f"dt = {ens['dt']:g} (strain {ens['strain']:g}), jaxrot with its own ordering; per member the mean over "
            f"steps {ens['averaged_from']}-{ens['steps']}, then over the members the mean ± its standard error (the "
            "trajectories have long parted: a statistical comparison).",
            "",
            "| quantity | jaxrot | LAMMPS | LAMMPS' quantity | difference in combined s.e. |",
            "|---|---:|---:|---|---:|",
        ]
        for key, label, peer_label in QUANTITIES:
            q = ens["summary"][key]
            pm = lambda c: f"{c[0]:.4g} ± {c[1]:.2g}"  # noqa: E731
            lines.append(f"| {label} | {pm(q['jaxrot'])} | {pm(q['lammps']) if 'lammps' in q else '-'} | "
                         f"{peer_label or '-'} | {q['in_se']:+.2f} |" if "lammps" in q else
                         f"| {label} | {pm(q['jaxrot'])} | - | - | - |")
        spins = np.array([m["spin_y"] for m in ens["members"]])
        lines += ["", f"Mean spin omega_y at the end (half the vorticity is rate / 2 = {GAS['rate'] / 2:g}): jaxrot "
                  f"{spins[:, 0].mean():.3f}, LAMMPS {spins[:, 1].mean():.3f} (member means)."]
    lines += ["", f"Time: the whole script {data.get('total_s', float('nan')):.0f} s."]
    with open(os.path.join(out, STEM + ".md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="the two spheres at one dt, the gas for 1000 steps, "
                                                         "nothing written")
    add_results_arguments(ap, RESULTS)
    args = ap.parse_args()
    if render_committed(args, STEM, render):
        return
    from machine import cpu_model

    t0 = time.perf_counter()
    data = {"date": datetime.date.today().isoformat(), "commit": git_commit(ROOT), "machine": cpu_model(), "cases": []}
    if args.quick:
        data["cases"] += [pair_case(PAIR["dt"]), gas_case(1, steps=1000)]
        print(f"total {time.perf_counter() - t0:.0f} s")
        return
    data["cases"] += [pair_case(dt) for dt in PAIR_DTS]
    data["pair_variants"] = [{"law": law, "rows": [dict(pair_case(dt, law)["rows"][-1], dt=dt) for dt in PAIR_DTS]}
                             for law in PAIR_VARIANTS]
    data["cases"] += [gas_case(s) for s in (1, 2)]
    data["ensemble"] = gas_ensemble(ENSEMBLE["seeds"], ENSEMBLE["steps"])
    data["total_s"] = time.perf_counter() - t0
    write_results(args.out, STEM, data, render)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child":  # child process: job.npz in, result.npz out
        path = os.path.join(sys.argv[2], "job.npz")
        with np.load(path) as f:
            job = {k: f[k] for k in f.files}
        job["law"] = str(job["law"])
        job["_path"] = path
        np.savez(os.path.join(sys.argv[2], "result.npz"), **_child(job))
    else:
        main()
