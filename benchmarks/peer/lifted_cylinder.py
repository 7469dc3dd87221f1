"""The lifted-cylinder angle of repose, jaxrot against LAMMPS: the same heaps, compared statistically.

    python benchmarks/peer/lifted_cylinder.py [--mu-roll 0.1 0.4] [--seeds 4] [--quick]

The scene is `jaxrot/scenes/lifted_cylinder.toml`, every number read from it at run time: a tube (its
`[[revolutions]]`, an open cylinder from its profile) stands on the floor (its `[[planes]]`), the spheres on
its loose lattice fall into it and settle, and from `start` on the tube rises at its `rigid` velocity; the
spheres run out under its rim and come to rest as a heap. Both codes run it in float64 with LAMMPS' scheme
(velocity Verlet with the half-step velocities in the forces: the file's `[physics] damping_velocity` set
to "half_step"), its dt and steps, jaxrot's default skin (half the largest radius) in both, the file's law
text as LAMMPS' `pair_style granular` pair_coeff with `rolling sds k_roll gamma_roll mu_roll` set to each
`--mu-roll`. LAMMPS (`lammps_peer.run_lammps`,
1 thread): the floor `fix wall/gran granular <law> zplane`, the tube `fix wall/gran/region granular <law>`
on `region cylinder z cx cy R lo hi side in open 1 open 2 move NULL NULL v_lift`, with
`variable lift equal (step*dt>start)*V*(step*dt-start)` (jaxrot's `Rigid(start=...)`: d = V (t - start)
for t > start, t = step dt at the force evaluation in both; `step*dt` rather than LAMMPS' `time`, which a
run restarted by `run ... pre no` re-bases with other roundoff).

The flow is chaotic, so the comparison is statistical: S members (seeds base, base+1, ...: the lattice's
jitter; the radii stay the scene file's, since one batched jaxrot scene carries one set of radii) run from
identical positions in both codes, jaxrot's as one batch of every (mu_roll, seed) member
(`jaxrot.ensemble.run`, mu_roll along the parameters' batch axis). On each final state: the angle of repose
(`jaxrot.heap_angle`, its defaults: 8 sectors, its standard error over them), the heap's peak height, the
fraction of spheres outside the tube's footprint (r > R), their mean distance from the axis, and the
kinetic energy (is the heap at rest?). Per code the members' mean and its standard error; the difference of
the means in units of the combined standard error.

Geometry, LAMMPS' region against jaxrot's `Revolution` (a two-sided shell, its rim a vertex):
    * Open faces make LAMMPS' region two-sided whatever `side` says: `Region::match` returns 1 when a face
      is open and `Region::surface` adds `surface_interior` and `surface_exterior` (read in
      src/region.cpp and src/region_cylinder.cpp of the stored LAMMPS source, an older copy; the installed
      22 Jul 2025 behaves so: `probes` below, `side in` and `side out` alike). Inside (r < R, lo <= z <= hi)
      the curved face pushes inward; outside, the exterior surface's nearest point is on the face (r > R)
      or, below the rim (z < lo, either side of R), the rim circle itself (`surface_exterior`'s open-face
      branch: d^2 = (r - R)^2 + (lo - z)^2): the same faces and rim vertex as the Revolution. The probes: a
      sphere at rest at eight places (inside, outside, under the rim inside and outside the footprint,
      above the rim, far below it) feels the same force in both codes (to roundoff).
    * What still differs, each shown by a three-sphere run along the still tube (`wall_runs`): (1) the
      outer face's curvature: LAMMPS' open-face exterior contact is flat (its radius 0, R_eff = R_i),
      jaxrot's band is convex there (R_eff = R_i / (1 + R_i / (2 R))), which changes only the rolling
      resistance's torque arm (R_eff) by ~R_i/(2R) = 5 %; a sphere rolling on the outer face agrees to
      roundoff without rolling resistance. (2) The history at the rim: LAMMPS keeps a wall contact's
      history per (sphere, region face): the inner face is face 2 of `surface_interior`, the rim vertex and
      the outer face are `surface_exterior`'s contact 0, so a contact that slides from the inner face down
      past the rim starts again with zero tangential and rolling history; jaxrot's one-segment profile is
      one contact column and keeps the history through it (`jaxrot.walls.carry_history`). With a
      history-free tangential law such a sphere agrees to roundoff. Neither can be set in the other code,
      so the comparison keeps them: the heap statistics test whether they matter beyond the members'
      spread. (3) The wall's velocity on the one step the lift starts: LAMMPS differences the region's
      displacement ((d_n - d_(n-1)) / dt), jaxrot differentiates its pose (V from t > start on); they
      agree on every other step.

Early agreement of one member (the scene file's seed): the largest position difference at a few step
counts, beside LAMMPS against itself from positions scaled by (1 + 1e-15) (the scene's own chaos,
compare_laws.py's floor), (a) with the file's law, (b) with its rolling part removed, (c) as (b) with
jaxrot's tube given LAMMPS' differenced wall velocity (a `Prescribed` pose of the same displacement whose
derivative is (d(t) - d(t - dt)) / dt: difference (3) removed). Where a row passes 10 times LAMMPS' own
difference, the interval is scanned at 50 points and then step by step: the step where the difference
first triples, its sphere and where it is; with rolling resistance, rolling_transfer.py's test at that
step (LAMMPS 22 Jul 2025 negates a contact's rolling history when a rebuild hands the contact to its other
atom; negating it in jaxrot's state one step before brings the step back).

Writes benchmarks/results/lammps_lifted_cylinder.{json,md} (--render: the .md from the committed .json;
--quick: two members, one mu_roll, 3000 steps, nothing written). Needs `pip install lammps mpich`.
"""

import argparse
import dataclasses
import datetime
import itertools
import json
import math
import os
import pathlib
import re
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import jaxrot  # noqa: E402
import jaxrot.config  # noqa: E402
from lammps_peer import add_results_arguments, git_commit, render_committed, run_lammps, write_results  # noqa: E402
from machine import cpu_model  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, "..", ".."))
RESULTS = os.path.join(HERE, "..", "results")
SCENE = pathlib.Path(ROOT) / "jaxrot" / "scenes" / "lifted_cylinder.toml"
STEM = "lammps_lifted_cylinder"
NUDGE = 1e-15  # compare_laws.NUDGE: LAMMPS against itself from x (1 + NUDGE)
EARLY = (200, 500, 1000, 2000, 3000, 4000)
ROLLING = re.compile(r"(rolling\s+sds\s+\S+\s+\S+\s+)(\S+)")
QUANTITIES = [  # key, label, format
    ("angle", "angle of repose (deg)", ".2f"),
    ("peak", "peak height", ".3f"),
    ("outside", "fraction outside r > R", ".3f"),
    ("mean_r", "mean distance from the axis", ".3f"),
    ("kinetic", "kinetic energy", ".2e"),
]


# ---- the scene ---------------------------------------------------------------

def config(seed=None, mu_roll=None, law=None):
    """The scene file's config with LAMMPS' scheme, and optionally another seed, mu_roll or law text."""
    cfg = jaxrot.config.load(SCENE)
    text = cfg.contact.lammps if law is None else law
    if mu_roll is not None:
        if not ROLLING.search(text):
            raise ValueError(f"the law {text!r} has no 'rolling sds k_roll gamma_roll mu_roll' to set mu_roll in")
        text = ROLLING.sub(lambda m: m.group(1) + repr(float(mu_roll)), text)
    return cfg.model_copy(update={
        "seed": cfg.seed if seed is None else int(seed),
        "contact": cfg.contact.model_copy(update={"lammps": text}),
        "physics": cfg.physics.model_copy(update={"damping_velocity": "half_step"}),
    })


def without_rolling(text):
    """The law text with its `rolling sds k_roll gamma_roll mu_roll` part removed."""
    return re.sub(r"\s*rolling\s+sds\s+\S+\s+\S+\s+\S+", "", text)


def build(cfg):
    return jaxrot.config.build(cfg, SCENE.parent, SCENE)


def tube_of(cfg):
    """The tube as LAMMPS needs it, from the file's one [[revolutions]]: axis point (cx, cy), radius R, the
    rim lo and top hi at t = 0, the lift speed V and its start."""
    if len(cfg.revolutions) != 1:
        raise ValueError(f"{SCENE} has {len(cfg.revolutions)} [[revolutions]]; the comparison needs the one tube")
    rev = cfg.revolutions[0]
    axis = np.asarray(rev.axis, float) / np.linalg.norm(rev.axis)
    profile = np.asarray(rev.profile, float)
    if not np.allclose(axis, (0, 0, 1)) or len(profile) != 2 or profile[0, 1] != profile[1, 1] or profile[0, 1] <= 0:
        raise ValueError("the tube must be a vertical open cylinder: axis (0, 0, 1), profile [[z0, R], [z1, R]]")
    motion = rev.motion
    if motion is None or motion.kind != "rigid" or any(motion.angular_velocity) or any(motion.velocity[:2]):
        raise ValueError("the tube must move with a rigid motion along its axis (velocity [0, 0, V])")
    lo, hi = sorted(profile[:, 0] + rev.point[2])
    return {"cx": rev.point[0], "cy": rev.point[1], "R": float(profile[0, 1]), "lo": float(lo), "hi": float(hi),
            "V": float(motion.velocity[2]), "start": float(motion.start)}


def floor_of(cfg):
    """The height of the file's floor: `floor`, or its one [[planes]] with normal +z."""
    if cfg.floor is not None and not cfg.planes:
        return float(cfg.floor)
    if len(cfg.planes) != 1 or cfg.planes[0].motion is not None or not np.allclose(
            np.asarray(cfg.planes[0].normal) / np.linalg.norm(cfg.planes[0].normal), (0, 0, 1)):
        raise ValueError("the comparison needs one still floor plane with normal +z")
    return float(cfg.planes[0].point[2])


def peer_options(cfg, tube, floor, x, moving=True):
    """run_lammps' keywords for the scene: the law, gravity, floor, the tube region and its lift variable,
    a closed box around the spheres (wide enough for the heap)."""
    t = tube
    move = " move NULL NULL v_lift" if moving else ""
    side = 4 * t["R"] + np.abs(x[:, :2] - (t["cx"], t["cy"])).max()
    top = max(x[:, 2].max() + 2.0, 2.0)
    return dict(
        pair_coeff=cfg.contact.lammps, gravity=cfg.gravity, floor=floor, boundary="f f f",
        box_lo=(t["cx"] - side, t["cy"] - side, floor),
        walls=[f"region cylinder z {t['cx']!r} {t['cy']!r} {t['R']!r} {t['lo']!r} {t['hi']!r} side in open 1 open 2"
               + move],
        variables=[f"lift equal (step*dt>{t['start']!r})*{t['V']!r}*(step*dt-{t['start']!r})"] if moving else [],
        box=np.array([2 * side, 2 * side, top]),
    )


def lammps(x, v, radius, mass, dt, skin, n, opts, **kw):
    opts = dict(opts)
    box = opts.pop("box")
    return run_lammps(x, v, np.zeros_like(x), radius, mass, box, 0, 0, 0, 0, dt, skin, n, **opts, **kw)


def no_overlap(x, radius):
    """The smallest gap between two spheres (all pairs; a few hundred spheres)."""
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) - radius[:, None] - radius[None]
    d[np.diag_indices(len(x))] = np.inf
    return float(d.min())


# ---- measurements --------------------------------------------------------------

def measure(x, v, radius, mass, tube, floor, t_end):
    """The heap's numbers on one final state."""
    x, v = np.asarray(x, float), np.asarray(v, float)
    d = x - (tube["cx"], tube["cy"], floor)
    r = np.hypot(d[:, 0], d[:, 1])
    try:
        angle, error, sectors = jaxrot.heap_angle(x, radius, center=(tube["cx"], tube["cy"], floor))
        sectors = [float(s) for s in sectors]
    except ValueError:  # a bed that is no heap yet (--quick's short run)
        angle, error, sectors = math.nan, math.nan, []
    rim = tube["lo"] + tube["V"] * max(t_end - tube["start"], 0.0)
    # the distance of each centre from the lifted tube's profile, in the meridian plane
    z = np.clip(x[:, 2], rim, rim + tube["hi"] - tube["lo"])
    gap = np.hypot(r - tube["R"], x[:, 2] - z)
    return {
        "angle": float(angle), "angle_se_sectors": float(error), "sectors": sectors,
        "peak": float(np.max(d[:, 2] + radius)), "outside": float(np.mean(r > tube["R"])),
        "mean_r": float(r.mean()), "kinetic": float(0.5 * np.sum(mass * np.sum(v**2, 1))),
        "max_speed": float(np.linalg.norm(v, axis=1).max()), "touching_tube": int(np.sum(gap < radius)),
        "rim": float(rim),
    }


def mean_se(values):
    a = np.asarray(values, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else math.nan


def summary(ours, theirs):
    out = {}
    for key, _, _ in QUANTITIES:
        mj, sj = mean_se([m[key] for m in ours])
        ml, sl = mean_se([m[key] for m in theirs])
        combined = math.hypot(sj, sl)
        out[key] = {"jaxrot": [mj, sj], "lammps": [ml, sl], "difference": mj - ml,
                    "in_se": (mj - ml) / combined if combined > 0 else math.nan}
    return out


# ---- the geometry checks -------------------------------------------------------

def probes(cfg, tube, sides=("in", "out")):
    """One sphere (radius 0.5, mass 1, moving at (0.3, -0.2, 0.1)) at eight places around the still tube (its
    rim raised by 1), no gravity: the force at the input state in both codes, LAMMPS' region `side in` and
    `side out`."""
    law, params = jaxrot.laws.from_lammps(cfg.contact.lammps)
    t, a = tube, 0.5
    lo, R = t["lo"] + 1.0, t["R"]  # probes around the rim lifted by 1 (the region too): room below it
    wall = jaxrot.walls.Revolution((t["cx"], t["cy"], 1.0), (0, 0, 1), [[t["lo"], t["R"]], [t["hi"], t["R"]]])
    scene = jaxrot.Scene([a], [1.0], walls=[wall], dt=1e-3, law=law, orientation=None,
                         damping_velocity="half_step", max_overlap=0.9)
    places = [
        ("inner face", (R - 0.3, 0, lo + 2)), ("outer face", (R + 0.3, 0, lo + 2)),
        ("under the rim, inside", (R - 0.2, 0, lo - 0.3)), ("under the rim, outside", (R + 0.2, 0, lo - 0.3)),
        ("just above the rim, inside", (R - 0.2, 0, lo + 0.1)), ("just above the rim, outside", (R + 0.2, 0, lo + 0.1)),
        ("far under the rim", (R - 0.2, 0, lo - 0.8)), ("under the rim, oblique", (0.6 * R, 0.82 * R, lo - 0.2)),
    ]
    rows = []
    for name, p in places:
        x = np.array([p], float) + (t["cx"], t["cy"], 0.0)
        v = np.array([[0.3, -0.2, 0.1]])
        ours = np.asarray(scene.init(x, v, params=params).force[0])
        row = {"place": name, "x": [float(c) for c in x[0]], "jaxrot": ours.tolist()}
        for side in sides:
            peer = run_lammps(x, v, np.zeros((1, 3)), [a], [1.0], [60, 60, 60], 0, 0, 0, 0, 1e-3, 0.2, 0,
                              pair_coeff=cfg.contact.lammps, boundary="f f f",
                              box_lo=(t["cx"] - 30, t["cy"] - 30, -30),
                              walls=[f"region cylinder z {t['cx']!r} {t['cy']!r} {R!r} {lo!r} {t['hi'] + 1.0!r} "
                                     f"side {side} open 1 open 2"])
            row[f"lammps_side_{side}"] = peer["force"][0].tolist()
        row["difference"] = float(max(np.abs(ours - row[f"lammps_side_{s}"]).max() for s in sides))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def wall_runs(cfg, tube, dt, n=2000, laws=None):
    """Three spheres at the still tube (no floor), pushed by a sideways gravity (20, 0, -1): one rolling along
    the inner face, one along the outer face, one sliding down the inner face and out under the rim; the
    largest position difference of each after n steps, for the scene's law and for laws without rolling
    and without tangential history."""
    t = tube
    text = cfg.contact.lammps
    laws = laws or [("the scene's law", text), ("without rolling", without_rolling(text)),
                    ("without rolling, tangential linear_nohistory",
                     re.sub(r"tangential\s+linear_history\s+\S+\s+(\S+\s+\S+)", r"tangential linear_nohistory \1",
                            without_rolling(text)))]
    R, lo = t["R"], t["lo"]
    c = np.array([t["cx"], t["cy"], 0.0])
    s = math.sqrt(0.5)
    x = c + np.array([[R - 0.48, 0, lo + 12], [-(R + 0.48), 0, lo + 12], [s * (R - 0.48), s * (R - 0.48), lo + 0.4]])
    v = np.array([[0, 0.3, 0], [0, 0.3, 0], [-0.3 * s, 0.3 * s, 0]])
    radius, mass, g = np.full(3, 0.5), np.ones(3), (20.0, 0.0, -1.0)
    wall = jaxrot.walls.Revolution((t["cx"], t["cy"], 0.0), (0, 0, 1), [[t["lo"], t["R"]], [t["hi"], t["R"]]])
    rows = []
    for name, law_text in laws:
        law, params = jaxrot.laws.from_lammps(law_text)
        scene = jaxrot.Scene(radius, mass, walls=[wall], dt=dt, law=law, orientation=None,
                             damping_velocity="half_step", gravity=g)
        end = jaxrot.run(scene, scene.init(x, v, params=params), params, n)
        peer = run_lammps(x, v, np.zeros((3, 3)), radius, mass, [80, 80, 80], 0, 0, 0, 0, dt, scene.skin, n,
                          pair_coeff=law_text, gravity=g, boundary="f f f", box_lo=c - 40,
                          walls=[f"region cylinder z {t['cx']!r} {t['cy']!r} {R!r} {lo!r} {t['hi']!r} "
                                 "side in open 1 open 2"])
        dx = np.abs(np.asarray(end.x) - peer["x"]).max(1)
        row = {"law": name, "text": law_text, "steps": n, "inner_face": float(dx[0]), "outer_face": float(dx[1]),
               "rim": float(dx[2]), "rim_z_end": float(np.asarray(end.x)[2, 2])}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


# ---- the early agreement -------------------------------------------------------

def lammps_velocity_lift(tube, dt):
    """jaxrot's tube lift with LAMMPS' wall velocity: the pose of `Rigid(start=...)`, d = V (t - start) for
    t > start (the same arithmetic as the LAMMPS variable), with the velocity the finite difference
    (d(t) - d(t - dt)) / dt that LAMMPS' Region::set_velocity takes (a `Prescribed` motion whose pose has that
    derivative); it differs from V only on the step the lift starts."""
    V, start = tube["V"], tube["start"]

    @jax.custom_jvp
    def lift(t):
        return (t > start) * V * (t - start)

    @lift.defjvp
    def _(primals, tangents):
        (t,), (t_dot,) = primals, tangents
        return lift(t), (lift(t) - lift(t - dt)) / dt * t_dot

    def pose(t, args):
        z = lift(t)
        return jnp.stack([0 * z, 0 * z, z]), jnp.array([1.0, 0.0, 0.0, 0.0], z.dtype)

    return jaxrot.walls.motion.Prescribed(pose, {}, center=(tube["cx"], tube["cy"], 0.0))


def early_variants(quick=False):
    """(name, law text, jaxrot's tube moved with LAMMPS' wall velocity) of the early check."""
    text = config().contact.lammps
    if quick:
        return [("the scene's law", text, False)]
    return [("the scene's law", text, False), ("without rolling", without_rolling(text), False),
            ("without rolling, LAMMPS' wall velocity in jaxrot", without_rolling(text), True)]


def member_zero(text, lammps_lift):
    """The scene file's member with the law `text`: (scene, x, v, params, tube, LAMMPS options)."""
    cfg = config(law=text)
    scene, x, v, params = build(cfg)
    x, v = np.asarray(x), np.asarray(v)
    tube, floor = tube_of(cfg), floor_of(cfg)
    if lammps_lift:
        walls = [dataclasses.replace(w, motion=lammps_velocity_lift(tube, scene.dt))
                 if isinstance(w, jaxrot.walls.Revolution) else w for w in scene.walls]
        scene = jaxrot.Scene(scene.radius, scene.mass, walls=walls, gravity=cfg.gravity, dt=scene.dt, law=scene.law,
                             orientation=scene.orientation, damping_velocity=scene.damping_velocity, skin=scene.skin)
    return scene, x, v, params, tube, peer_options(cfg, tube, floor, x)


def trace(scene, params, x, v, tube, opts, steps, state, done, nudged=True):
    """jaxrot from `state` (at step `done`) and LAMMPS from the start, compared after each of `steps`: rows of
    the largest position difference, its sphere and where that sphere is (r, z, the rim's height), and with
    `nudged` LAMMPS against itself from x (1 + NUDGE); and jaxrot's states at those steps."""
    peer = lammps(x, v, scene.radius, scene.mass, scene.dt, scene.skin, steps[-1], opts, snapshots=steps)
    floor = (lammps(x * (1 + NUDGE), v, scene.radius, scene.mass, scene.dt, scene.skin, steps[-1], opts,
                    snapshots=steps) if nudged else None)
    rows, states = [], {}
    for k in steps:
        state = jaxrot.run(scene, state, params, k - done, chunk_steps=min(500, k - done))
        done, states[k] = k, state
        ours = np.asarray(state.x)
        d = np.abs(ours - peer["snapshots"][k]).max(1)
        i = int(d.argmax())
        t = k * scene.dt
        rows.append({"steps": k, "t": t, "x": float(d.max()), "sphere": i,
                     "r": float(np.hypot(*(ours[i, :2] - (tube["cx"], tube["cy"])))), "z": float(ours[i, 2]),
                     "rim": tube["lo"] + tube["V"] * max(t - tube["start"], 0.0)})
        if nudged:
            rows[-1]["lammps_vs_nudged_lammps_x"] = float(np.abs(floor["snapshots"][k] - peer["snapshots"][k]).max())
    return rows, states


def spins(state, peer):
    """Per sphere |omega - omega_LAMMPS| over LAMMPS' largest spin (rolling_transfer.spin_difference)."""
    return np.abs(np.asarray(state.omega) - peer["omega"]).max(1) / np.abs(peer["omega"]).max()


def rolling_event(scene, params, x, v, opts, state, done, first, threshold=1e-8):
    """The step j <= `first` (a step whose positions have parted; jaxrot's `state` is at step `done`) at which the
    spins first differ by more than `threshold` of the largest, and rolling_transfer.py's test: the set of
    contacts of the differing spheres whose rolling displacement, negated in jaxrot's state of step j - 1,
    brings jaxrot's step j back to LAMMPS'."""
    step = jaxrot.make_step(scene)
    kept = {done: state}
    for k in range(done + 1, first + 1):
        kept[k] = step(kept[k - 1], params)
    if int(kept[first].error) & jaxrot.errors.FATAL:
        return {"error": jaxrot.errors.describe(int(kept[first].error))}
    peer = {}

    def at(k):
        if k not in peer:
            peer[k] = lammps(x, v, scene.radius, scene.mass, scene.dt, scene.skin, k, opts)
        return peer[k]

    j = next((k for k in range(done + 1, first + 1) if spins(kept[k], at(k)).max() > threshold), None)
    if j is None:
        return {"first_position_step": first, "spin_step": None}
    before, after = kept[j - 1], kept[j]
    differ = spins(after, at(j))
    pair_history, wall_history = before.history
    idx = np.asarray(before.neighbors.idx)
    n = scene.n
    rolling = np.any([np.asarray(c) != 0 for c in pair_history["roll"]], axis=0)
    spheres = np.flatnonzero(differ > threshold)
    contacts = sorted({(min(int(a), int(b)), max(int(a), int(b))) for a in spheres
                       for slot, b in enumerate(idx[a]) if b < n and rolling[a, slot]})

    def negated(pairs):
        sign = np.ones(idx.shape)
        for a, b in pairs:
            sign[a, idx[a] == b] = -1.0
            sign[b, idx[b] == a] = -1.0
        flipped = {"roll": jaxrot.vector.Vec3(*(c * sign for c in pair_history["roll"]))}
        return float(spins(step(before.replace(history=({**pair_history, **flipped}, wall_history)), params),
                           at(j)).max())

    best = (float(differ.max()), ())
    if len(contacts) <= 12:
        for size in range(1, len(contacts) + 1):
            for pairs in itertools.combinations(contacts, size):
                best = min(best, (negated(pairs), pairs))
    rebuilt = not np.array_equal(np.asarray(before.neighbors.reference_position),
                                 np.asarray(after.neighbors.reference_position))
    return {"first_position_step": first, "spin_step": j,
            "spin_difference_before": float(spins(before, at(j - 1)).max()),
            "spin_difference": float(differ.max()), "spheres": spheres.tolist(),
            "contacts_searched": [list(c) for c in contacts], "negated": [list(c) for c in best[1]],
            "spin_difference_negated": best[0], "rebuilt": rebuilt}


def early(steps, quick=False, only=None):
    """The scene file's member (its seed and law) in both codes, for each of `early_variants`: the largest
    position difference after each of `steps` beside LAMMPS against itself from x (1 + NUDGE); then, in the
    first interval where the difference passes 10 times LAMMPS' own (and 1e-9), where it parts: a scan at 50
    points, then step by step over the scan's first jump (a rise by 30 times), the first step that triples
    the difference, its sphere and where that sphere is; and
    for a law with rolling resistance, the rolling_transfer.py test at that step."""
    out = []
    for name, text, lammps_lift in [early_variants(quick)[k] for k in only] if only else early_variants(quick):
        t0 = time.perf_counter()
        scene, x, v, params, tube, opts = member_zero(text, lammps_lift)
        rows, states = trace(scene, params, x, v, tube, opts, list(steps), scene.init(x, v, params=params), 0)
        entry = {"law": name, "text": text, "lammps_wall_velocity": lammps_lift, "rows": rows,
                 "lift_step": math.floor(tube["start"] / scene.dt) + 1}
        for r in rows:
            print(json.dumps({"law": name, **r}), flush=True)
        parted = next((k for k, r in enumerate(rows)
                       if r["x"] > max(10 * r["lammps_vs_nudged_lammps_x"], 1e-9)), None)
        if parted is not None and not quick:
            lo = rows[parted - 1]["steps"] if parted else 0
            hi = rows[parted]["steps"]
            every = max(1, (hi - lo) // 50)
            state0 = states[lo] if lo else scene.init(x, v, params=params)
            scan, scan_states = trace(scene, params, x, v, tube, opts, list(range(lo + every, hi + 1, every)),
                                      state0, lo, nudged=False)
            jump = next((k for k in range(1, len(scan)) if scan[k]["x"] > 30 * scan[k - 1]["x"]), None)
            entry["scan"] = {"from": lo, "to": hi, "every": every}
            if jump is not None:
                a, b = scan[jump - 1]["steps"], scan[jump]["steps"]
                fine, _ = trace(scene, params, x, v, tube, opts, list(range(a + 1, b + 1)), scan_states[a], a,
                                nudged=False)
                previous = [scan[jump - 1]] + fine[:-1]
                k = next((k for k in range(len(fine)) if fine[k]["x"] > 3 * previous[k]["x"]), len(fine) - 1)
                entry["jump"] = {"before": previous[k], "at": fine[k], "steps": [previous[0]] + fine}
                if " rolling " in f" {text} ":
                    entry["rolling"] = rolling_event(scene, params, x, v, opts, scan_states[a], a, fine[k]["steps"])
            print(json.dumps({"law": name, **{key: entry.get(key) for key in ("scan", "jump", "rolling")}}), flush=True)
        entry["wall_s"] = time.perf_counter() - t0
        out.append(entry)
    return out


# ---- the statistical comparison --------------------------------------------------

def members(mu_rolls, n_seeds):
    """Every (mu_roll, seed) member: its config, start x, v, params; the scene is the first one's (the file's
    seed: radii, masses, dt)."""
    base = config()
    out = []
    for mu in mu_rolls:
        for k in range(n_seeds):
            cfg = config(seed=base.seed + k, mu_roll=mu)
            scene, x, v, params = build(cfg)
            out.append({"mu_roll": mu, "seed": cfg.seed, "cfg": cfg, "scene": scene, "x": np.asarray(x),
                        "v": np.asarray(v), "params": params})
    return out


def compare(mu_rolls, n_seeds, n_steps=None):
    ms = members(mu_rolls, n_seeds)
    scene = ms[0]["scene"]  # the file's seed: its radii for every member
    cfg0 = ms[0]["cfg"]
    n_steps = cfg0.time.steps if n_steps is None else n_steps
    tube, floor = tube_of(cfg0), floor_of(cfg0)
    radius, mass = np.asarray(scene.radius), np.asarray(scene.mass)
    for m in ms:
        gap = no_overlap(m["x"], radius)
        if gap <= 0:
            raise ValueError(f"seed {m['seed']}: its lattice overlaps the file seed's radii by {-gap:g}")
    t_end = n_steps * scene.dt
    # jaxrot: one batch, mu_roll on the parameters' batch axis
    states = jaxrot.ensemble.stack_states(scene, [scene.init(m["x"], m["v"], params=m["params"]) for m in ms])
    params = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(b, jnp.float64) for b in a]),
                                    *[m["params"] for m in ms])
    t0 = time.perf_counter()
    final = jaxrot.ensemble.run(scene, states, params, n_steps)
    jax.block_until_ready(final.x)
    t_jaxrot = time.perf_counter() - t0
    xs, vs = np.asarray(final.x), np.asarray(final.v)
    print(f"jaxrot: {len(ms)} members x {n_steps} steps in {t_jaxrot:.1f} s", flush=True)
    t_lammps = 0.0
    for b, m in enumerate(ms):
        opts = peer_options(m["cfg"], tube, floor, m["x"])
        t0 = time.perf_counter()
        peer = lammps(m["x"], m["v"], radius, mass, scene.dt, scene.skin, n_steps, opts)
        t_lammps += time.perf_counter() - t0
        m["jaxrot"] = measure(xs[b], vs[b], radius, mass, tube, floor, t_end)
        m["lammps"] = measure(peer["x"], peer["v"], radius, mass, tube, floor, t_end)
        m["lammps_version"] = peer["lammps_version"]
        print(json.dumps({"mu_roll": m["mu_roll"], "seed": m["seed"],
                          **{code: {k: m[code][k] for k, _, _ in QUANTITIES} for code in ("jaxrot", "lammps")}}),
              flush=True)
    groups = []
    for mu in mu_rolls:
        these = [m for m in ms if m["mu_roll"] == mu]
        groups.append({
            "mu_roll": mu, "law": these[0]["cfg"].contact.lammps,
            "members": [{"seed": m["seed"], "jaxrot": m["jaxrot"], "lammps": m["lammps"]} for m in these],
            "summary": summary([m["jaxrot"] for m in these], [m["lammps"] for m in these]),
        })
    setup = {"scene": os.path.relpath(SCENE, ROOT), "n": scene.n, "steps": n_steps, "dt": scene.dt,
             "t_end": t_end, "skin": scene.skin, "tube": tube, "floor": floor, "gravity": cfg0.gravity,
             "seeds": [m["seed"] for m in ms[:n_seeds]], "radius": [float(radius.min()), float(radius.max())],
             "lammps_version": ms[0]["lammps_version"]}
    return setup, groups, {"jaxrot_batch": t_jaxrot, "lammps_all_members": t_lammps, "members": len(ms)}


# ---- the report ------------------------------------------------------------------

def t_95(dof):
    """Student's t two-sided 95 % point for `dof` degrees of freedom."""
    from scipy import stats

    return float(stats.t.ppf(0.975, dof))


def pm(pair, fmt):
    m, s = pair
    return f"{m:{fmt}} ± {s:{fmt}}"


def render(data, out):
    s = data["setup"]
    t = s["tube"]
    lines = [
        "# The lifted-cylinder angle of repose: jaxrot against LAMMPS",
        "",
        f"`python benchmarks/peer/lifted_cylinder.py` ({data['date']}, commit {data['commit']}, {data['machine']}; "
        f"LAMMPS {s['lammps_version']}, 1 thread): `{s['scene']}`, {s['n']} spheres of radii "
        f"{s['radius'][0]:.3f}-{s['radius'][1]:.3f} fall into a tube of radius {t['R']:g} (rim at z = {t['lo']:g} on "
        f"the floor z = {s['floor']:g}), settle, and from t = {t['start']:g} the tube rises at {t['V']:g}; "
        f"{s['steps']} steps of dt = {s['dt']:.6g} (t = {s['t_end']:.3g}, the rim then at "
        f"{t['lo'] + t['V'] * max(s['t_end'] - t['start'], 0):.3g}), float64, LAMMPS' scheme (half-step velocities "
        f"in the forces), skin {s['skin']:.3g}. LAMMPS: `fix wall/gran granular <law> zplane` and "
        f"`fix wall/gran/region` on `region cylinder z {t['cx']:g} {t['cy']:g} {t['R']:g} {t['lo']:g} {t['hi']:g} side "
        f"in open 1 open 2 move NULL NULL v_lift`, `lift = (step*dt > {t['start']:g}) {t['V']:g} (step*dt - "
        f"{t['start']:g})`. The script's docstring explains every choice.",
        "",
        "## The tube in both codes",
        "",
        "A sphere of radius 0.5 at rest (velocity (0.3, -0.2, 0.1), no gravity) by the still tube, its rim raised "
        "to z = 1: the force in jaxrot (`Revolution`) and in LAMMPS' open region with `side in` and `side out`. "
        "Open faces make LAMMPS' region two-sided (`Region::match` is 1, `surface` adds the interior and "
        "exterior contacts), and under the rim its exterior surface's nearest point is the rim circle: jaxrot's "
        "rim vertex.",
        "",
        "| place | x | jaxrot force | LAMMPS, side in | LAMMPS, side out | largest difference |",
        "|---|---|---|---|---|---:|",
    ]
    vec = lambda a: "(" + ", ".join(f"{c:.6g}" for c in a) + ")"  # noqa: E731
    for r in data["probes"]:
        lines.append(f"| {r['place']} | {vec(r['x'])} | {vec(r['jaxrot'])} | {vec(r['lammps_side_in'])} | "
                     f"{vec(r['lammps_side_out'])} | {r['difference']:.1e} |")
    if data.get("wall_runs"):
        w = data["wall_runs"]
        lines += [
            "",
            f"Three spheres along the still tube for {w[0]['steps']} steps of the scene's dt, pushed by gravity "
            "(20, 0, -1): rolling along the inner face, rolling along the outer face, sliding down the inner face "
            "and out under the rim. The largest position difference of each sphere between the codes:",
            "",
            "| law | inner face | outer face | down past the rim |",
            "|---|---:|---:|---:|",
        ] + [f"| {r['law']} (`{r['text']}`) | {r['inner_face']:.1e} | {r['outer_face']:.1e} | {r['rim']:.1e} |"
             for r in w] + [
            "",
            "The inner face agrees to roundoff with every law. The outer face parts only with rolling "
            "resistance: LAMMPS' exterior contact of an open region is flat (R_eff = R_i), jaxrot's band is convex "
            "there (R_eff = R_i / (1 + R_i/(2R)), 5 % less), and R_eff is the rolling torque's arm. Past the rim "
            "the codes part with a tangential history and agree to roundoff without one: LAMMPS keeps the history "
            "per region face (the inner face is `surface_interior`'s face 2, the rim and the outer face "
            "`surface_exterior`'s contact 0), so the contact restarts from zero history at the rim; jaxrot's "
            "one-segment profile is one contact column and carries it. Neither can be set in the other code; the "
            "heaps below keep both differences.",
        ]
    e = data["early"]
    lift = e[0]["lift_step"]
    lines += [
        "",
        "## Before chaos: one member",
        "",
        f"The scene file's seed, from identical positions: the largest position difference (absolute; the "
        f"diameters are ~1), beside LAMMPS against itself from positions scaled by (1 + {NUDGE:g}), the floor "
        f"that the scene's own chaos sets. The lift starts at step {lift} (the first with t > {t['start']:g}). "
        "*LAMMPS' wall velocity in jaxrot*: jaxrot's tube moved by the same displacement with LAMMPS' differenced "
        "velocity (d_n - d_(n-1)) / dt (a `Prescribed` pose with that derivative), V on every step but the lift's "
        "first.",
        "",
        "| law | steps | t | jaxrot - LAMMPS | LAMMPS - nudged LAMMPS |",
        "|---|---:|---:|---:|---:|",
    ] + [f"| {v['law']} | {r['steps']} | {r['t']:.3f} | {r['x']:.1e} | {r['lammps_vs_nudged_lammps_x']:.1e} |"
         for v in e for r in v["rows"]]
    parts = []
    for v in e:
        if "jump" not in v:
            continue
        b, a = v["jump"]["before"], v["jump"]["at"]
        text = (f"*{v['law']}*: the codes part at step {a['steps']} (t = {a['t']:.4f}): the largest difference "
                f"{b['x']:.1e} at step {b['steps']}, {a['x']:.1e} at {a['steps']}, sphere {a['sphere']} at "
                f"r = {a['r']:.4f}, z = {a['z']:.5f} (the rim at {a['rim']:.5f}).")
        roll = v.get("rolling") or {}
        if roll.get("spin_step"):
            pairs = ", ".join(f"{i}-{j}" for i, j in roll["negated"]) or "none"
            text += (f" Their spins part {a['steps'] - roll['spin_step']} steps earlier, at step "
                     f"{roll['spin_step']} (from "
                     f"{roll['spin_difference_before']:.1e} to {roll['spin_difference']:.1e} of the largest spin, "
                     f"spheres {', '.join(map(str, roll['spheres']))}; the lists were "
                     f"{'rebuilt' if roll['rebuilt'] else 'not rebuilt'} at that step). Negating the rolling "
                     f"displacement of contact {pairs} (of the {len(roll['contacts_searched'])} rolling contacts of "
                     f"those spheres) in jaxrot's state one step before brings jaxrot's step to "
                     f"{roll['spin_difference_negated']:.1e}: LAMMPS negated that contact's rolling history at the "
                     "rebuild, as its fix neigh/history does when it hands a contact to the other atom "
                     "(`rolling_transfer.py`, `results/lammps_rolling_transfer.md`); jaxrot keeps it.")
        elif a["steps"] == v["lift_step"] + 1:
            first = t["V"] * (v["lift_step"] * s["dt"] - t["start"]) / s["dt"]
            text += (f" That is the step after the lift's first ({v['lift_step']}), whose forces it is the first to "
                     f"feel: on that step LAMMPS' wall velocity is (d_n - d_(n-1)) / dt = {first:.4g}, jaxrot's "
                     f"V = {t['V']:g}; the sphere touches the tube.")
        elif a["z"] < a["rim"] and abs(a["r"] - t["R"]) < s["radius"][1]:
            text += (" The sphere touches the inner face, and its centre has just passed below the rim: LAMMPS' "
                     "contact moves from the inner face to the exterior rim contact, and starts again with zero "
                     "tangential history; jaxrot carries it.")
        parts.append(text)
    if parts:
        lines += [""] + [p for text in parts for p in (text, "")][:-1]
    lines += ["", "## The heaps", ""]
    for g in data["groups"]:
        n = len(g["members"])
        lines += [
            f"### mu_roll = {g['mu_roll']:g}",
            "",
            f"`{g['law']}`; {n} members (seeds {', '.join(str(m['seed']) for m in g['members'])}), each from "
            "identical positions in both codes. Angle: `jaxrot.heap_angle` (8 sectors; ± its standard error over "
            "the sectors); kinetic energy: sum 1/2 m v^2 at the end; touching: spheres within a radius of the "
            "lifted tube at the end.",
            "",
            "| seed | code | angle (deg) | peak height | outside r > R | mean r | kinetic energy | max speed | "
            "touching |",
            "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for m in g["members"]:
            for code, label in (("jaxrot", "jaxrot"), ("lammps", "LAMMPS")):
                q = m[code]
                lines.append(f"| {m['seed']} | {label} | {q['angle']:.2f} ± {q['angle_se_sectors']:.2f} | "
                             f"{q['peak']:.3f} | {q['outside']:.3f} | {q['mean_r']:.3f} | {q['kinetic']:.2e} | "
                             f"{q['max_speed']:.2e} | {q['touching_tube']} |")
        lines += [
            "",
            "| quantity | jaxrot mean ± s.e. | LAMMPS mean ± s.e. | difference | in combined s.e. |",
            "|---|---:|---:|---:|---:|",
        ]
        for key, label, fmt in QUANTITIES:
            q = g["summary"][key]
            lines.append(f"| {label} | {pm(q['jaxrot'], fmt)} | {pm(q['lammps'], fmt)} | {q['difference']:{fmt}} | "
                         f"{q['in_se']:+.2f} |")
        lines.append("")
    worst = max(((abs(g["summary"][k]["in_se"]), g["mu_roll"], k) for g in data["groups"] for k, _, _ in QUANTITIES
                 if k != "kinetic" and math.isfinite(g["summary"][k]["in_se"])), default=(math.nan, math.nan, "-"))
    n_members = len(data["groups"][0]["members"])
    def most(key):
        return max(q[c][key] for g in data["groups"] for q in g["members"] for c in ("jaxrot", "lammps"))

    touch = sum(q[c]["touching_tube"] for g in data["groups"] for q in g["members"] for c in ("jaxrot", "lammps"))
    touching = "no sphere touches the lifted tube" if touch == 0 else f"{touch} spheres in all still touch the tube"
    lines += [
        f"Over the mu_roll values and the heap's numbers (the angle, peak, fraction outside, mean r), the largest "
        f"difference of the means is {worst[0]:.2f} combined standard errors ({worst[2]} at mu_roll = {worst[1]:g}); "
        f"with {n_members} members a side, a difference of the means below about {t_95(2 * n_members - 2):.2g} "
        "combined s.e. is what the members' spread alone gives 95 % of the time (Student's t with about 2(S-1) "
        "degrees of freedom).",
        "",
        f"At the end the kinetic energy per sphere is at most {most('kinetic') / s['n']:.1e}"
        f" (a sphere of mass 1 falling one diameter gains {abs(s['gravity'][2]):g}), the largest speed of any sphere "
        f"{most('max_speed'):.2g}"
        f"; {touching}.",
        "",
        f"Time: jaxrot's batch of {data['timings']['members']} members {data['timings']['jaxrot_batch']:.0f} s, "
        f"LAMMPS' members one after another {data['timings']['lammps_all_members']:.0f} s; the whole script "
        f"{data['timings']['total']:.0f} s.",
    ]
    with open(os.path.join(out, STEM + ".md"), "w") as f:
        f.write("\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mu-roll", type=float, nargs="+", default=[0.1, 0.4], help="rolling friction values")
    ap.add_argument("--seeds", type=int, default=4, help="members per mu_roll")
    ap.add_argument("--steps", type=int, default=None, help="steps of the heap runs (default: the scene file's)")
    ap.add_argument("--quick", action="store_true", help="2 members, the first mu_roll, 3000 steps, nothing written")
    add_results_arguments(ap, RESULTS)
    args = ap.parse_args()
    if render_committed(args, STEM, render):
        return
    t0 = time.perf_counter()
    if args.quick:
        mu_rolls, seeds, steps = args.mu_roll[:1], min(args.seeds, 2), args.steps or 3000
    else:
        mu_rolls, seeds, steps = args.mu_roll, args.seeds, args.steps
    cfg = config()
    scene = build(cfg)[0]
    data = {"date": datetime.date.today().isoformat(), "commit": git_commit(ROOT), "machine": cpu_model()}
    data["probes"] = probes(cfg, tube_of(cfg), ("in",) if args.quick else ("in", "out"))
    data["wall_runs"] = [] if args.quick else wall_runs(cfg, tube_of(cfg), scene.dt)
    data["early"] = early(EARLY[:2] if args.quick else EARLY, args.quick)
    data["setup"], data["groups"], data["timings"] = compare(mu_rolls, seeds, steps)
    data["timings"]["total"] = time.perf_counter() - t0
    print(f"total {data['timings']['total']:.0f} s", flush=True)
    if args.quick:
        for g in data["groups"]:
            print(json.dumps({"mu_roll": g["mu_roll"], **{k: v["in_se"] for k, v in g["summary"].items()}}))
        return
    write_results(args.out, STEM, data, render)


if __name__ == "__main__":
    main()
